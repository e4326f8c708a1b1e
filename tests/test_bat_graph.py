"""BAT's dynamic geometric graph: hand-worked graphs for eqs. 8, 11-13 and networkx on random graphs."""

import math

import networkx as nx
import numpy as np
import pytest

from bat.graph import (
    DEFAULT_RADIUS_M,
    FEATURE_NAMES,
    adjacency,
    batch_nodes,
    behaviour_features,
    closeness_centrality,
    degree_centrality,
    eigenvector_centrality,
    time_derivatives,
)
from bat.perf import graph_perf_figures
from benchmark.errors import BenchError
from benchmark.testing import synthetic_batch

R = 7.62  # 25 ft

# One frame, three nodes: d01 = 5 (3-4-5 triangle), d12 = sqrt(3² + 6²) = sqrt(45) ≈ 6.708 <= 7.62,
# d02 = 10 > 7.62. So the graph is the path 0 - 1 - 2 with weights 5 and sqrt(45).
PATH_POS = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 10.0]])
D12 = math.sqrt(45.0)


def frames(*positions, present=None):
    """Stack frames of (N, 2) positions into one sample: pos (1, H, N, 2), present (1, H, N)."""
    pos = np.stack(positions)[None]
    if present is None:
        present = np.ones(pos.shape[:3], bool)
    return pos, np.asarray(present, bool).reshape(pos.shape[:3])


def networkx_frame(pos, present, radius):
    """Reference graph of one frame built with plain Python: nodes = present indices."""
    graph = nx.Graph()
    nodes = [int(i) for i in np.flatnonzero(present)]
    graph.add_nodes_from(nodes)
    for a, i in enumerate(nodes):
        for j in nodes[a + 1:]:
            d = math.dist(pos[i], pos[j])
            if radius > 0 and d <= radius:
                graph.add_edge(i, j, weight=d)
    return graph


def random_nodes(seed, samples=4, history=5, nodes=14, box_m=25.0, present_rate=0.75):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, box_m, (samples, history, nodes, 2))
    present = rng.random((samples, history, nodes)) < present_rate
    present[..., 0] = True                                   # the ego
    return pos, present


# ---------------------------------------------------------------- hand-worked graphs, one per equation

def test_adjacency_eq8_edges_within_radius_weighted_by_distance():
    dist, edges = adjacency(*frames(PATH_POS), R)
    np.testing.assert_allclose(dist[0, 0], [[0, 5, 10], [5, 0, D12], [10, D12, 0]], rtol=1e-12)
    assert edges[0, 0].tolist() == [[False, True, False], [True, False, True], [False, True, False]]


def test_degree_eq11_accumulates_neighbour_counts_over_history():
    far = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0]])          # no edges
    triangle = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])       # all three pairs <= 5 m
    pos, present = frames(PATH_POS, far, triangle, PATH_POS)
    dist, edges = adjacency(pos, present, R)
    # per-frame counts: path (1, 2, 1), far (0, 0, 0), triangle (2, 2, 2), path (1, 2, 1)
    # J^t = |N(t)| + J^{t-1}: (1,2,1), (1,2,1), (3,4,3), (4,6,4)
    expected = [[1, 2, 1], [1, 2, 1], [3, 4, 3], [4, 6, 4]]
    np.testing.assert_array_equal(degree_centrality(edges, present)[0], expected)


def test_local_closeness_eq12_over_direct_neighbours():
    pos, present = frames(PATH_POS)
    dist, edges = adjacency(pos, present, R)
    # closed neighbourhood: C_i = (|N_i| - 1) / sum d = k_i / sum d
    # node 0: 1 / 5; node 1: 2 / (5 + sqrt 45); node 2: 1 / sqrt 45
    expected = [1 / 5, 2 / (5 + D12), 1 / D12]
    np.testing.assert_allclose(closeness_centrality(dist, edges, present)[0, 0], expected, rtol=1e-12)


def test_component_closeness_over_shortest_paths_with_wasserman_faust():
    # the path plus node 3 far away (isolated): n = 4 present nodes, the component has 3
    pos, present = frames(np.vstack([PATH_POS, [[50.0, 50.0]]]))
    dist, edges = adjacency(pos, present, R)
    sums = [5 + (5 + D12), 5 + D12, D12 + (5 + D12)]                # shortest paths, 0 -> 2 via 1
    plain = [2 / s for s in sums] + [0.0]                           # (n_i - 1) / sum; isolated -> 0
    got = closeness_centrality(dist, edges, present, mode="component", wf_improved=False)[0, 0]
    np.testing.assert_allclose(got, plain, rtol=1e-12)
    scaled = [c * 2 / 3 for c in plain]                             # x (n_i - 1) / (n - 1) = 2 / 3
    got = closeness_centrality(dist, edges, present, mode="component", wf_improved=True)[0, 0]
    np.testing.assert_allclose(got, scaled, rtol=1e-12)


def test_eigenvector_eq13_principal_eigenvector_of_weighted_path():
    pos, present = frames(PATH_POS)
    dist, edges = adjacency(pos, present, R)
    # A = [[0, a, 0], [a, 0, b], [0, b, 0]], a = 5, b = sqrt 45: top eigenvalue s = sqrt(a² + b²) = sqrt 70
    # with eigenvector (a, s, b); its norm is sqrt(a² + s² + b²) = s sqrt 2.
    a, b = 5.0, D12
    s = math.sqrt(a * a + b * b)
    expected = np.array([a, s, b]) / (s * math.sqrt(2))
    np.testing.assert_allclose(eigenvector_centrality(dist, edges)[0, 0], expected, rtol=1e-12)


def test_eigenvector_on_disconnected_graphs_by_hand():
    pair = np.array([[0.0, 0.0], [0.0, 3.0]])
    # two pairs at distance 3 (tie, spectral radius 3 each) and one isolated node:
    # projection of ones onto span{(1,1,0,0,0)/sqrt2, (0,0,1,1,0)/sqrt2} is (1,1,1,1,0), norm 2
    tie = np.vstack([pair, pair + [30, 0], [[60.0, 0.0]]])
    # pairs at distance 3 and 4: only the radius-4 pair is principal, (0, 0, 1, 1, 0) / sqrt 2
    gap = np.vstack([pair, np.array([[0.0, 0.0], [0.0, 4.0]]) + [30, 0], [[60.0, 0.0]]])
    no_edges = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0], [60.0, 0.0], [80.0, 0.0]])
    dist, edges = adjacency(*frames(tie, gap, no_edges), R)
    got = eigenvector_centrality(dist, edges)[0]
    np.testing.assert_allclose(got[0], [0.5, 0.5, 0.5, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(got[1], [0, 0, 1 / math.sqrt(2), 1 / math.sqrt(2), 0], atol=1e-12)
    np.testing.assert_array_equal(got[2], 0.0)


def test_eigenvector_tie_rule_is_the_limit_of_networkx_power_iteration():
    rng = np.random.default_rng(3)
    component = rng.uniform(0, 6, (5, 2))
    for other in (component + [40, 0], 0.5 * component + [40, 0]):   # exact tie / smaller radius
        pos = np.vstack([component, other])
        dist, edges = adjacency(*frames(pos), R)
        graph = networkx_frame(pos, np.ones(len(pos), bool), R)
        assert nx.number_connected_components(graph) == 2 and min(d for _, d in graph.degree()) > 0
        reference = nx.eigenvector_centrality(graph, weight="weight", max_iter=20000, tol=1e-14)
        got = eigenvector_centrality(dist, edges)[0, 0]
        np.testing.assert_allclose(got, [reference[i] for i in range(len(pos))], atol=1e-9)


# ---------------------------------------------------------------- networkx on random graphs

def test_degree_and_closeness_match_networkx_on_random_graphs():
    pos, present = random_nodes(seed=0)
    dist, edges = adjacency(pos, present, R)
    degree = degree_centrality(edges, present)
    local = closeness_centrality(dist, edges, present, mode="local")
    component = {wf: closeness_centrality(dist, edges, present, mode="component", wf_improved=wf)
                 for wf in (True, False)}
    sizes = set()
    for s in range(pos.shape[0]):
        running = np.zeros(pos.shape[2])
        for t in range(pos.shape[1]):
            graph = networkx_frame(pos[s, t], present[s, t], R)
            sizes.update(len(c) for c in nx.connected_components(graph))
            for node, count in graph.degree():
                running[node] += count
            np.testing.assert_array_equal(degree[s, t], np.where(present[s, t], running, 0))
            for wf, values in component.items():
                reference = nx.closeness_centrality(graph, distance="weight", wf_improved=wf)
                np.testing.assert_allclose([values[s, t, i] for i in graph], list(reference.values()),
                                           rtol=1e-12, atol=1e-15)
            for i in graph:
                star = nx.Graph()
                star.add_node(i)
                star.add_weighted_edges_from((i, j, attrs["weight"]) for j, attrs in graph[i].items())
                expected = nx.closeness_centrality(star, u=i, distance="weight", wf_improved=False)
                assert local[s, t, i] == pytest.approx(expected, rel=1e-12, abs=1e-15)
    assert max(sizes) >= 4 and 1 in sizes                  # the fixture has real components and isolates


def test_eigenvector_matches_networkx_numpy_on_connected_random_graphs():
    pos, present = random_nodes(seed=1, samples=6, box_m=9.0)
    dist, edges = adjacency(pos, present, R)
    got = eigenvector_centrality(dist, edges)
    compared = 0
    for s, t in np.ndindex(*pos.shape[:2]):
        graph = networkx_frame(pos[s, t], present[s, t], R)
        if len(graph) < 3 or not nx.is_connected(graph):
            continue
        reference = nx.eigenvector_centrality_numpy(graph, weight="weight")
        np.testing.assert_allclose([got[s, t, i] for i in graph], list(reference.values()), atol=1e-10)
        compared += 1
    assert compared >= 20


def test_eigenvector_matches_networkx_power_iteration_on_random_graphs():
    pos, present = random_nodes(seed=2, samples=3, history=4, nodes=10, box_m=20.0)
    dist, edges = adjacency(pos, present, R)
    got = eigenvector_centrality(dist, edges)
    compared = disconnected = 0
    for s, t in np.ndindex(*pos.shape[:2]):
        graph = networkx_frame(pos[s, t], present[s, t], R)
        linked = graph.subgraph([n for n, d in graph.degree() if d > 0])    # isolated nodes: limit 0
        if linked.number_of_edges() == 0:
            continue
        try:
            reference = nx.eigenvector_centrality(linked, weight="weight", max_iter=3000, tol=1e-13)
        except nx.PowerIterationFailedConvergence:
            continue                                        # a near tie: the power iteration is too slow
        expected = np.zeros(pos.shape[2])
        expected[list(reference)] = list(reference.values())
        np.testing.assert_allclose(got[s, t], expected, atol=1e-7)
        compared += 1
        disconnected += nx.number_connected_components(linked) > 1
    assert compared >= 8 and disconnected >= 2


# ---------------------------------------------------------------- special cases

def test_radius_zero_has_no_edges_and_zero_features():
    pos, present = random_nodes(seed=4)
    pos[:, :, 1] = pos[:, :, 0]                                      # coincident nodes: still no edge
    dist, edges = adjacency(pos, present, 0.0)
    assert not edges.any()
    assert not behaviour_features(pos, present, radius_m=0.0).any()


def test_absent_nodes_have_no_edges_zero_features_and_no_influence():
    pos, present = random_nodes(seed=5, history=6)
    present[:, :, 3] = False
    pos[:, :, 3] = pos[:, :, 1]                                      # on top of a present node
    pos[0, 2, 4] = np.nan                                            # garbage where absent is fine
    present[0, 2, 4] = False
    features = behaviour_features(pos, present)
    assert not features[:, :, 3].any() and not features[0, 2, 4].any()
    dist, edges = adjacency(pos, present, R)
    assert not edges[:, :, 3].any() and not edges[:, :, :, 3].any()
    kept = [i for i in range(pos.shape[2]) if i != 3]
    without = behaviour_features(pos[:, :, kept], present[:, :, kept])
    np.testing.assert_array_equal(features[:, :, kept], without)


def test_behaviour_features_stack_the_public_measures_and_their_derivatives():
    pos, present = random_nodes(seed=6, history=6)
    for closeness in ("local", "component"):
        features = behaviour_features(pos, present, R, dt=0.2, closeness=closeness)
        assert features.shape == pos.shape[:3] + (9,) and features.dtype == np.float32
        assert len(FEATURE_NAMES) == 9
        dist, edges = adjacency(pos, present, R)
        measures = [degree_centrality(edges, present),
                    closeness_centrality(dist, edges, present, mode=closeness),
                    eigenvector_centrality(dist, edges)]
        for k, values in enumerate(measures):
            ble, bie = time_derivatives(np.where(present, values, 0.0), 0.2)
            for column, expected in ((k, values), (3 + k, ble), (6 + k, bie)):
                np.testing.assert_allclose(features[..., column], np.where(present, expected, 0),
                                           rtol=1e-6, atol=1e-6, err_msg=FEATURE_NAMES[column])


def test_time_derivatives_exact_on_a_quadratic():
    dt = 0.2
    t = np.arange(16) * dt
    values = (2.0 + 3.0 * t - 4.0 * t**2)[None, :, None]             # f' = 3 - 8t, f'' = -8
    ble, bie = time_derivatives(values, dt)
    np.testing.assert_allclose(ble[0, :, 0], np.abs(3.0 - 8.0 * t), atol=1e-10)
    np.testing.assert_allclose(bie[0, :, 0], 8.0, atol=1e-9)


def test_time_derivatives_stencils_on_a_cubic_by_hand():
    values = (np.arange(5.0) ** 3)[None, :, None]                    # 0 1 8 27 64, dt = 1
    ble, bie = time_derivatives(values, 1.0)
    # first: ends (-3 f0 + 4 f1 - f2) / 2 = (0 + 4 - 8) / 2 = -2 and (3*64 - 4*27 + 8) / 2 = 46;
    # inside (f[t+1] - f[t-1]) / 2 = 3t² + 1 -> 4, 13, 28
    np.testing.assert_allclose(ble[0, :, 0], [2, 4, 13, 28, 46])
    # second: inside f[t-1] - 2 f[t] + f[t+1] = 6t -> 6, 12, 18; ends 2f0 - 5f1 + 4f2 - f3 = 0 and
    # 2*64 - 5*27 + 4*8 - 1 = 24 (both exact for a cubic: f'' = 6t)
    np.testing.assert_allclose(bie[0, :, 0], [0, 6, 12, 18, 24])


def test_batch_nodes_puts_the_ego_first():
    batch = synthetic_batch(3, seed=0)
    pos, present = batch_nodes(batch.hist, batch.nbrs, batch.nbr_mask)
    assert pos.shape == (3, 16, 40, 2) and present.shape == (3, 16, 40)
    np.testing.assert_array_equal(pos[:, :, 0], batch.hist)
    np.testing.assert_array_equal(pos[:, 5, 1:], batch.nbrs[:, :, 5])
    assert present[:, :, 0].all() and (present[:, 7, 1:] == batch.nbr_mask).all()


def test_coincident_present_nodes_are_one_centimetre_apart():
    # two nodes recorded at the same point (a data error) get an edge of MIN_EDGE_M, not a crash:
    # nodes 0 and 1 coincide, node 2 is 3 m away: closeness of node 2 = (|N| - 1) / sum d with
    # N = {2, 0, 1} (N includes the node itself, bat.graph's local reading) = 2 / (3 + 3)
    pos = np.zeros((1, 4, 3, 2))
    pos[:, :, 2, 0] = 3.0
    present = np.ones((1, 4, 3), bool)
    dist, edges = adjacency(pos, present, R)
    assert edges[0, 0, 0, 1] and dist[0, 0, 0, 1] == pytest.approx(0.01)
    features = behaviour_features(pos, present, R)
    assert np.isfinite(features).all()
    assert features[0, 0, 2, 1] == pytest.approx(2 / 6.0)


@pytest.mark.parametrize("case", ["shape", "dtype", "nan", "radius", "short", "mode"])
def test_bad_inputs_raise_bench_error(case):
    pos, present = random_nodes(seed=7)
    with pytest.raises(BenchError):
        if case == "shape":
            behaviour_features(pos, present[:, :, :-1])
        elif case == "dtype":
            behaviour_features(pos, present.astype(int))
        elif case == "nan":
            pos[0, 0, 0, 1] = np.nan
            behaviour_features(pos, present)
        elif case == "radius":
            adjacency(pos, present, -1.0)
        elif case == "short":
            behaviour_features(pos[:, :3], present[:, :3])
        else:
            behaviour_features(pos, present, closeness="global")


def test_perf_figures_report_speed_and_agreement():
    figures = graph_perf_figures(n_samples=8, loop_samples=1)
    assert len(figures) == 8
    timings = [f for f in figures if f["unit"] == "us/sample"]
    assert all(set(f) == {"name", "value", "unit", "baseline", "ratio"} for f in timings)
    assert all(set(f) == {"name", "value", "unit"} for f in figures if f not in timings)
    assert len(timings) == 4 and all(f["ratio"] == f["baseline"] / f["value"] > 0 for f in timings)
    exact = [f for f in figures if f["unit"] == "relative" and "eigh" in f["name"]]
    assert len(exact) == 2 and all(f["value"] < 1e-6 for f in exact)
    assert DEFAULT_RADIUS_M == pytest.approx(R, abs=1e-9)
