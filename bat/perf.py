"""Speed of the batched DGG behaviour features against a per-sample, per-frame networkx loop.

Both sides get the same synthetic inputs: `benchmark.testing.synthetic_batch` windows (ego plus
its 39 grid neighbours, 16 history frames at 0.2 s), turned into graph nodes by
`bat.graph.batch_nodes`. Grid cell 19 (the ego's own cell, never filled in real data) is emptied,
because the synthetic generator can put a neighbour exactly on the ego there.

The networkx loop is slow, so it runs on the first `loop_samples` samples only and its time is
scaled per sample; the batched code runs on all `n_samples`. Each figure says so in its name.
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np

from bat.graph import (
    DEFAULT_RADIUS_M,
    MEASURES,
    _principal_projection,
    batch_nodes,
    behaviour_features,
    time_derivatives,
)
from benchmark.errors import require
from benchmark.perf import Figure, PerfSettings
from benchmark.perf_tools import best_time
from benchmark.protocol import Protocol, get_protocol
from benchmark.testing import synthetic_batch

DEO2018 = get_protocol("deo2018")
EGO_CELL = 19   # flat index of the ego's own cell in the 13 x 3 grid
LOOP_FLAVOURS = {
    "power": "networkx loop (eigenvector_centrality power iteration, default tol)",
    "eigh": "networkx loop with a per-frame numpy eigh eigenvector",
}


def graph_perf_figures(n_samples: int = 512, seed: int = 0, loop_samples: int = 16,
                       radius_m: float = DEFAULT_RADIUS_M, protocol: Protocol = DEO2018) -> list[Figure]:
    """Timings (microseconds per sample) and agreement of batched vs networkx, one Figure each.

    Timing entries {"name", "value", "unit", "baseline", "ratio"}: value = batched time, baseline =
    loop time, ratio = baseline / value (the speed-up), for both closeness modes and both loop
    flavours of the eigenvector (see `_eigenvector`). Agreement entries {"name", "value", "unit"}
    (no baseline: not a comparison): the largest |batched - loop| / max(1, |loop|) over all
    features of the looped samples.
    """
    pos, present = perf_inputs(n_samples, seed, protocol)
    loop_pos, loop_present = pos[:loop_samples], present[:loop_samples]
    figures = []
    for closeness in ("local", "component"):
        batched_s = best_time(functools.partial(behaviour_features, pos, present, radius_m, protocol.dt,
                                                 closeness))
        batched_us = 1e6 * batched_s / len(pos)
        batched = behaviour_features(loop_pos, loop_present, radius_m, protocol.dt, closeness)
        for eigen, loop_label in LOOP_FLAVOURS.items():
            start = time.perf_counter()
            reference = networkx_features(loop_pos, loop_present, radius_m, protocol.dt, closeness, eigen)
            loop_us = 1e6 * (time.perf_counter() - start) / len(loop_pos)
            label = f"BAT graph features ({closeness} closeness) vs {loop_label}"
            figures.append(Figure(
                f"{label}: batched numpy on {len(pos)} samples, loop timed on {len(loop_pos)} samples, both "
                "per sample", batched_us, "us/sample", baseline=loop_us, ratio=loop_us / batched_us))
            error = np.abs(batched.astype(np.float64) - reference) / np.maximum(1.0, np.abs(reference))
            figures.append(Figure(f"{label}: max |batched - loop| / max(1, |loop|) over {len(loop_pos)} samples",
                                  float(error.max()), "relative"))
    return figures


def graph_perf(settings: PerfSettings) -> list[Figure]:
    """The `graph` group of `bench perf`."""
    return graph_perf_figures(seed=settings.seed)


def perf_inputs(n_samples: int, seed: int, protocol: Protocol = DEO2018) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic graph nodes: pos (n, H, 1+G, 2) metres, present (n, H, 1+G) bool."""
    batch = synthetic_batch(n_samples, protocol, seed)
    nbr_mask = batch.nbr_mask.copy()
    nbr_mask[:, EGO_CELL] = False
    return batch_nodes(batch.hist, batch.nbrs, nbr_mask)


def networkx_features(pos: np.ndarray, present: np.ndarray, radius_m: float, dt: float,
                      closeness: str = "local", eigen: str = "eigh") -> np.ndarray:
    """The behaviour features the slow way: one networkx graph per sample and frame.

    Same shape and definitions as `bat.graph.behaviour_features`: (S, H, N, 9), here float64. The time
    derivatives reuse `bat.graph.time_derivatives` (a few array operations per sample).
    """
    S, H, N = present.shape
    out = np.zeros((S, H, N, 9))
    for s in range(S):
        measures = np.zeros((1, H, N, len(MEASURES)))
        for t in range(H):
            measures[0, t] = _frame_measures(pos[s, t], present[s, t], radius_m, closeness, eigen)
        measures[0, :, :, 0] = np.cumsum(measures[0, :, :, 0], axis=0) * present[s]
        ble, bie = time_derivatives(measures.reshape(1, H, -1), dt)
        features = np.concatenate([measures[0], ble.reshape(H, N, -1), bie.reshape(H, N, -1)], axis=-1)
        out[s] = features * present[s, :, :, None]
    return out


def _networkx():
    """networkx, imported when the slow reference loop runs (it is not a core dependency)."""
    return require("networkx", "dev", "the networkx reference of `bench perf --only graph`")


def _frame_measures(pos, present, radius_m, closeness, eigen):
    """One frame with networkx: pos (N, 2), present (N,) -> (N, 3) neighbour count, closeness, eigenvector."""
    nx = _networkx()
    graph = nx.Graph()
    graph.add_nodes_from((int(i), {"pos": tuple(pos[i])}) for i in np.flatnonzero(present))
    if radius_m > 0:
        graph.add_weighted_edges_from(
            (u, v, math.dist(graph.nodes[u]["pos"], graph.nodes[v]["pos"]))
            for u, v in nx.geometric_edges(graph, radius_m))
    values = np.zeros((len(pos), 3))
    if len(graph) == 0:
        return values
    for node, count in graph.degree():
        values[node, 0] = count
    if closeness == "local":
        for node, total in graph.degree(weight="weight"):
            values[node, 1] = values[node, 0] / total if total > 0 else 0.0
    else:
        for node, value in nx.closeness_centrality(graph, distance="weight").items():
            values[node, 1] = value
    if graph.number_of_edges() > 0:
        values[:, 2] = _eigenvector(graph, len(pos), eigen)
    return values


def _eigenvector(graph, n_nodes, eigen):
    """Eigenvector centrality of a frame with edges -> (n_nodes,), 0 for nodes without edges.

    eigen "power": networkx's own power iteration (defaults except max_iter), whose limit from the
    all-ones start is the batched definition; nodes without edges are left out, their limit is 0.
    eigen "eigh": networkx's adjacency matrix and numpy.linalg.eigh per frame with the batched tie
    rule: exact and much faster than the power iteration, so the harder baseline to beat.
    """
    nx = _networkx()
    linked = graph.subgraph([node for node, degree in graph.degree() if degree > 0])
    values = np.zeros(n_nodes)
    if eigen == "power":
        for node, value in nx.eigenvector_centrality(linked, weight="weight", max_iter=10000).items():
            values[node] = value
    else:
        nodes = list(linked)
        values[nodes] = _principal_projection(nx.to_numpy_array(linked, nodelist=nodes)[None])[0]
    return values
