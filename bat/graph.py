"""BAT's dynamic geometric graph (DGG) and its behaviour features, batched with numpy.

Liao et al., "Behavior-aware human-like trajectory prediction" (AAAI 2024), eqs. 8 and 11-13.
Every function works on whole arrays of shape (S, H, N): S samples, H history frames, N nodes,
where node 0 is the ego and nodes 1..N-1 are its grid neighbours. Positions are metres; absent
nodes (`present` False) have no edges and get 0 in every feature. Computation is float64.

Definitions (each one is checked against networkx and hand-worked graphs in
tests/test_bat_graph.py):

- Edge (eq. 8): nodes i != j, both present, Euclidean distance d_ij <= r, and r > 0 (r = 0 is the
  paper's "no graph" ablation: no edges at all). The edge weight is the distance d_ij itself.
- Degree (eq. 11): J_i^t = |N_i(t)| + J_i^{t-1}, with N_i(t) the (open) set of i's neighbours at t,
  J_i^{-1} = 0 and |N_i(t)| = 0 while i is absent: the neighbour count accumulated over history.
- Closeness (eq. 12), two readings, chosen by `mode`:
  * "local" (default, the paper's formula): C_i = (|N_i| - 1) / sum_{j in N_i} d_ij read with N_i the
    CLOSED neighbourhood {i} and its neighbours (d_ii = 0), i.e. C_i = k_i / sum_j d_ij, the inverse
    mean distance to the direct neighbours. It equals networkx's `closeness_centrality(star_i,
    i, distance="weight", wf_improved=False)` on the star graph of i's own edges. A node without
    neighbours (|N_i| = 1, the 0/0 case) gets 0, as networkx gives it. The open reading
    (k_i - 1) / sum d would score a node with one neighbour the same 0 as an isolated node, so it
    is not used.
  * "component" (networkx's definition): shortest-path (Dijkstra) distances over the connected
    component, C_i = (n_i - 1) / sum_j sp_ij with n_i the size of i's component, times the
    Wasserman-Faust factor (n_i - 1) / (n - 1) when `wf_improved`, n = number of present nodes.
    It equals `networkx.closeness_centrality(G, distance="weight", wf_improved=...)`.
- Eigenvector (eq. 13): the principal eigenvector of the symmetric weighted adjacency A_ij = d_ij,
  unit Euclidean norm, non-negative. On a connected graph Perron-Frobenius makes it unique and
  positive; it equals `networkx.eigenvector_centrality_numpy(G, weight="weight")`. On a
  disconnected graph the principal eigenspace may be spanned by several components (exact ties of
  their spectral radius), so the value is defined as the normalised projection of the all-ones
  vector onto that eigenspace: the limit of networkx's power iteration `eigenvector_centrality`
  started from ones. Components whose spectral radius is below the largest get 0, and so do
  nodes without edges; a frame without any edge is 0 everywhere.
- BLE / BIE: |first| and |second| time derivative of each of the three measures by finite
  differences at `dt` seconds per frame (see `time_derivatives`). Absent frames count as 0.
"""

from __future__ import annotations

import numpy as np

from benchmark.errors import BenchError
from benchmark.units import FT

DEFAULT_RADIUS_M = 25 * FT    # the paper's r = 25 ft
EIGEN_TIE_RTOL = 1e-9         # eigenvalues within this relative gap of the largest count as tied
MIN_EDGE_M = 0.01             # length of an edge between two nodes recorded at the same point
CLOSENESS_MODES = ("local", "component")
MEASURES = ("degree", "closeness", "eigenvector")
FEATURE_NAMES = MEASURES + tuple(f"ble_{m}" for m in MEASURES) + tuple(f"bie_{m}" for m in MEASURES)


def batch_nodes(hist: np.ndarray, nbrs: np.ndarray, nbr_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Graph nodes of a `Batch`: the ego (node 0) followed by its G grid neighbours.

    hist (B, H, 2), nbrs (B, G, H, 2), nbr_mask (B, G) -> pos (B, H, 1+G, 2) metres and
    present (B, H, 1+G) bool (the ego is always present; a neighbour in all frames or none).
    """
    pos = np.concatenate([hist[:, :, None, :], nbrs.transpose(0, 2, 1, 3)], axis=2)
    ego = np.ones((len(hist), 1), bool)
    present = np.broadcast_to(np.concatenate([ego, nbr_mask.astype(bool)], 1)[:, None, :],
                              pos.shape[:3]).copy()
    return pos, present


def adjacency(pos: np.ndarray, present: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise distances and the DGG edge mask (eq. 8).

    pos (S, H, N, 2) metres, present (S, H, N) bool, radius_m >= 0 ->
    dist (S, H, N, N) float64 metres (0 on rows/columns of absent nodes), edges (S, H, N, N) bool,
    symmetric, no self loops. Two present nodes recorded at the same point (a data error, or a
    duplicated vehicle) are MIN_EDGE_M apart on their edge, so that closeness stays defined.
    """
    pos = _check_nodes(pos, present)
    _check_radius(radius_m)
    return _distances_and_edges(pos, present, radius_m)


def _distances_and_edges(pos, present, radius_m):
    """`adjacency` on checked inputs."""
    pair = present[..., :, None] & present[..., None, :]
    offset = pos[..., :, None, :] - pos[..., None, :, :]
    dist = np.where(pair, np.hypot(offset[..., 0], offset[..., 1]), 0.0)
    off_diagonal = ~np.eye(pos.shape[2], dtype=bool)
    edges = pair & off_diagonal & (dist <= radius_m) & (radius_m > 0)
    return np.where(edges, np.maximum(dist, MIN_EDGE_M), dist), edges


def degree_centrality(edges: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Eq. 11, neighbour counts accumulated over history: edges (S, H, N, N) -> (S, H, N) float64.

    Frame t holds the number of neighbours summed over frames 0..t; 0 where the node is absent.
    """
    counts = edges.sum(axis=-1, dtype=np.float64)
    return np.where(present, np.cumsum(counts, axis=1), 0.0)


def closeness_centrality(dist: np.ndarray, edges: np.ndarray, present: np.ndarray, mode: str = "local",
                         wf_improved: bool = True) -> np.ndarray:
    """Eq. 12 per frame: (S, H, N, N) distances and edges -> (S, H, N) float64, in 1/metres.

    mode "local": k_i / sum of the distances to i's k_i neighbours (0 when k_i = 0).
    mode "component": networkx's closeness over shortest paths in i's connected component, with
    the Wasserman-Faust factor when `wf_improved` (ignored by "local"). See the module docstring.
    """
    if mode == "local":
        count = edges.sum(axis=-1, dtype=np.float64)
        total = np.where(edges, dist, 0.0).sum(axis=-1)
        return np.divide(count, total, out=np.zeros_like(total), where=count > 0)
    if mode == "component":
        return _component_closeness(dist, edges, present, wf_improved)
    raise BenchError(f"unknown closeness mode '{mode}'; valid modes: {', '.join(CLOSENESS_MODES)}")


def eigenvector_centrality(dist: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Eq. 13 per frame: principal eigenvector of A_ij = d_ij on edges -> (S, H, N) float64.

    Unit Euclidean norm over the nodes of each frame that has an edge, 0 elsewhere; ties between
    components are resolved by projecting the all-ones vector (see the module docstring).
    Computed with numpy.linalg.eigh on each frame's nodes that have edges, grouped by their count.
    """
    S, H, N = edges.shape[:3]
    weights = np.where(edges, dist, 0.0).reshape(S * H, N, N)
    out = np.zeros((S * H, N))
    for frames, nodes in _groups_by_linked_nodes(edges.reshape(S * H, N, N)):
        sub = _take_square(weights[frames], nodes)
        out[frames[:, None], nodes] = _principal_projection(sub)
    return out.reshape(S, H, N)


def time_derivatives(values: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """BLE and BIE: |d/dt| and |d²/dt²| along axis 1 of values (S, H, N), dt seconds per frame.

    Second-order finite differences everywhere, exact for quadratics in time: the first
    derivative is central inside and 3-point one-sided at both ends (numpy.gradient, edge_order=2);
    the second is (f[t-1] - 2 f[t] + f[t+1]) / dt² inside and (2 f0 - 5 f1 + 4 f2 - f3) / dt² (and its
    mirror) at the ends. Needs H >= 4. Returns two (S, H, N) float64 arrays in units/s and units/s².
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 3 or values.shape[1] < 4:
        raise BenchError(f"time derivatives need values of shape (S, H>=4, N), got {values.shape}")
    if not (np.isfinite(dt) and dt > 0):
        raise BenchError(f"time step dt must be a positive number of seconds, got {dt}")
    first = np.gradient(values, dt, axis=1, edge_order=2)
    second = np.empty_like(values)
    second[:, 1:-1] = values[:, :-2] - 2 * values[:, 1:-1] + values[:, 2:]
    second[:, 0] = 2 * values[:, 0] - 5 * values[:, 1] + 4 * values[:, 2] - values[:, 3]
    second[:, -1] = 2 * values[:, -1] - 5 * values[:, -2] + 4 * values[:, -3] - values[:, -4]
    return np.abs(first), np.abs(second) / dt**2


def behaviour_features(pos: np.ndarray, present: np.ndarray, radius_m: float = DEFAULT_RADIUS_M,
                       dt: float = 0.2, closeness: str = "local") -> np.ndarray:
    """The 9 behaviour features per node and frame: pos (S, H, N, 2), present (S, H, N) -> (S, H, N, 9).

    Columns follow FEATURE_NAMES: degree, closeness, eigenvector, then the BLE (|d/dt|) of the
    three, then their BIE (|d²/dt²|). float32; 0 wherever the node is absent.

    Frames are grouped by their number m of present nodes and each group runs the public functions
    above on (f, m, m) arrays of its present nodes only: most grid cells are empty, so this is
    several times cheaper than working on all N x N pairs.
    """
    pos = _check_nodes(pos, present)
    _check_radius(radius_m)
    S, H, N = present.shape
    if closeness not in CLOSENESS_MODES:
        raise BenchError(f"unknown closeness mode '{closeness}'; valid modes: {', '.join(CLOSENESS_MODES)}")
    per_frame = np.zeros((S * H, N, len(MEASURES)))               # neighbour count, closeness, eigenvector
    flat_pos, flat_present = pos.reshape(S * H, N, 2), present.reshape(S * H, N)
    for frames, nodes in _groups_by_count(flat_present):
        group_pos = np.take_along_axis(flat_pos[frames], nodes[:, :, None], axis=1)[None]   # (1, f, m, 2)
        dist, edges = _distances_and_edges(group_pos, np.ones(group_pos.shape[:3], bool), radius_m)
        per_frame[frames[:, None], nodes] = _present_node_measures(dist, edges, closeness)
    measures = per_frame.reshape(S, H, N, len(MEASURES))            # 0 where absent, from the scatter
    measures[..., 0] = np.where(present, np.cumsum(measures[..., 0], axis=1), 0.0)   # eq. 11
    M = len(MEASURES)
    ble, bie = (d.reshape(S, H, N, M) for d in time_derivatives(measures.reshape(S, H, N * M), dt))
    features = np.concatenate([measures, ble, bie], axis=-1)
    return np.where(present[..., None], features, 0.0).astype(np.float32)


def _present_node_measures(dist, edges, closeness):
    """(1, f, m, m) distances and edges among present nodes -> (f, m, 3): count, closeness, eigenvector."""
    present = np.ones(edges.shape[:3], bool)
    return np.stack([
        edges[0].sum(axis=-1, dtype=np.float64),
        closeness_centrality(dist, edges, present, mode=closeness)[0],
        eigenvector_centrality(dist, edges)[0],
    ], axis=-1)


def _check_nodes(pos, present) -> np.ndarray:
    pos = np.asarray(pos, dtype=np.float64)
    if pos.ndim != 4 or pos.shape[-1] != 2:
        raise BenchError(f"graph positions must have shape (S, H, N, 2), got {pos.shape}")
    if not isinstance(present, np.ndarray) or present.dtype != bool or present.shape != pos.shape[:3]:
        shape = getattr(present, "shape", None)
        raise BenchError(f"graph `present` must be a bool array of shape {pos.shape[:3]}, got {shape}")
    bad = present & ~np.isfinite(pos).all(axis=-1)
    if bad.any():
        s, t, i = np.argwhere(bad)[0]
        raise BenchError(f"graph position of present node {i} in sample {s}, frame {t} is not finite")
    return pos


def _check_radius(radius_m):
    if not (np.isfinite(radius_m) and radius_m >= 0):
        raise BenchError(f"graph radius must be a finite number of metres >= 0, got {radius_m}")


def _groups_by_count(mask, min_count=2):
    """mask (F, N) bool -> yields (frames (f,) int, nodes (f, m) int) for each count m >= min_count:
    the frames with exactly m True entries and, per frame, their indices in increasing order."""
    count = mask.sum(axis=-1)
    order = np.argsort(~mask, axis=-1, kind="stable")               # True entries first
    for m in np.unique(count[count >= min_count]):
        frames = np.flatnonzero(count == m)
        yield frames, order[frames, :m]


def _groups_by_linked_nodes(edges):
    """edges (F, N, N) -> (frames, nodes) groups of the frames by their number m >= 2 of nodes with edges."""
    return _groups_by_count(edges.any(axis=-1))


def _take_square(matrices, nodes):
    """matrices (f, N, N), nodes (f, m) -> (f, m, m): the rows and columns listed in nodes."""
    rows = np.take_along_axis(matrices, nodes[:, :, None], axis=1)
    return np.take_along_axis(rows, nodes[:, None, :], axis=2)


def _principal_projection(weights):
    """weights (f, m, m) symmetric, non-negative -> (f, m): unit-norm projection of the all-ones vector
    onto the eigenspace of the largest eigenvalue (eigenvalues within EIGEN_TIE_RTOL count as equal)."""
    eigenvalues, vectors = np.linalg.eigh(weights)                  # ascending eigenvalues
    top = eigenvalues[:, -1:]
    in_top = eigenvalues >= top * (1 - EIGEN_TIE_RTOL)
    coefficients = vectors.sum(axis=1) * in_top                     # <v_k, 1> on the top eigenspace
    projection = np.einsum("fik,fk->fi", vectors, coefficients)
    # Non-negative in exact arithmetic (a sum of Perron vectors); clip rounding noise around 0.
    projection = np.clip(projection, 0.0, None)
    return projection / np.linalg.norm(projection, axis=-1, keepdims=True)


def _component_closeness(dist, edges, present, wf_improved):
    """networkx closeness on shortest paths: (S, H, N, N) -> (S, H, N) float64."""
    S, H, N = present.shape
    flat_edges = edges.reshape(S * H, N, N)
    lengths = np.where(flat_edges, dist.reshape(S * H, N, N), np.inf)
    out = np.zeros((S * H, N))
    n_present = present.reshape(S * H, N).sum(axis=-1)
    for frames, nodes in _groups_by_linked_nodes(flat_edges):
        paths = _shortest_paths(_take_square(lengths[frames], nodes))
        reachable = np.isfinite(paths)                              # includes the node itself
        others = reachable.sum(axis=-1) - 1.0
        closeness = others / np.where(reachable, paths, 0.0).sum(axis=-1)
        if wf_improved:
            closeness *= others / (n_present[frames, None] - 1)
        out[frames[:, None], nodes] = closeness
    return out.reshape(S, H, N)


def _shortest_paths(lengths):
    """Floyd-Warshall, batched over frames: edge lengths (f, m, m) with inf for no edge -> (f, m, m)."""
    paths = lengths.copy()
    m = paths.shape[-1]
    paths[:, np.arange(m), np.arange(m)] = 0.0
    for k in range(m):
        np.minimum(paths, paths[:, :, k:k + 1] + paths[:, k:k + 1, :], out=paths)
    return paths


# ---------------------------------------------------------------------------------------------
# The scene graph: every vehicle of the track table, per frame (computed once per dataset)

SCENE_MEASURES_VERSION = "1"


def scene_measures(recording: np.ndarray, frame: np.ndarray, pos: np.ndarray, radius_m: float = DEFAULT_RADIUS_M,
                   progress: bool = False) -> np.ndarray:
    """Per-frame graph measures of every row of a track table, over the whole scene of its frame.

    recording, frame (R,) int, pos (R, 2) metres -> (R, 3) float32: the row's neighbour count at
    that frame (eq. 8 edges: every other vehicle of the same recording and frame within
    `radius_m`), its local closeness (eq. 12, k / sum of edge lengths) and its eigenvector
    centrality (eq. 13) in the frame's graph G^t, with the same definitions (MIN_EDGE_M edges,
    tie rule, r = 0 = no edges) as `behaviour_features`, whose nodes are one sample's ego and its
    grid neighbours. The accumulated degree and the time derivatives depend on the history window,
    so they are taken per sample from these columns (`bat.model.window_features`).

    Vectorised: rows are sorted by (recording, frame, longitudinal position) and compared with the
    rows k places further on, for k = 1, 2, ... while any pair is still within `radius_m`
    longitudinally; the eigenvector is computed per connected component (scipy), batched by
    component size, and the frame's principal eigenspace is assembled from its components.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    _check_radius(radius_m)
    pos = np.asarray(pos, np.float64)
    R = len(frame)
    if pos.shape != (R, 2) or not np.isfinite(pos).all():
        raise BenchError(f"scene graph positions must be finite, of shape ({R}, 2); got {pos.shape}")
    out = np.zeros((R, len(MEASURES)))
    if R == 0 or radius_m == 0:
        return out.astype(np.float32)
    frame = np.asarray(frame, np.int64)
    combined = np.asarray(recording, np.int64) * (int(frame.max()) - int(frame.min()) + 1) + (frame - frame.min())
    _, frame_key = np.unique(combined, return_inverse=True)
    frame_key = frame_key.reshape(-1)
    order = np.lexsort((pos[:, 1], frame_key))
    key_s, pos_s = frame_key[order], pos[order]
    first, second, length = [], [], []
    active = np.arange(R - 1)
    k = 1
    while len(active):
        other = active + k
        inside = other < R
        active, other = active[inside], other[inside]
        near = (key_s[other] == key_s[active]) & (pos_s[other, 1] - pos_s[active, 1] <= radius_m)
        active, other = active[near], other[near]      # beyond k, a row not near at k is never near again
        d = np.hypot(*(pos_s[other] - pos_s[active]).T)
        edge = d <= radius_m
        first.append(order[active[edge]])
        second.append(order[other[edge]])
        length.append(np.maximum(d[edge], MIN_EDGE_M))
        k += 1
    i, j, d = (np.concatenate(x) for x in (first, second, length))
    count = np.bincount(i, minlength=R) + np.bincount(j, minlength=R)
    total = np.bincount(i, d, R) + np.bincount(j, d, R)
    out[:, 0] = count
    out[:, 1] = np.divide(count, total, out=np.zeros(R), where=count > 0)
    if len(i):
        adjacency = coo_matrix((d, (i, j)), shape=(R, R)).tocsr()
        _, component = connected_components(adjacency, directed=False)
        out[:, 2] = _scene_eigenvector(i, j, d, component, frame_key, count > 0, progress)
    return out.astype(np.float32)


def _scene_eigenvector(i, j, d, component, frame_key, linked, progress, max_bytes=64 << 20):
    """Eigenvector centrality (R,) of every row in its frame's graph, from per-component Perron pairs."""
    from tqdm.auto import tqdm

    R = len(component)
    rows = np.flatnonzero(linked)                     # rows with an edge: components of size >= 2
    comp_ids, comp_of_row = np.unique(component[rows], return_inverse=True)
    size = np.bincount(comp_of_row)
    by_comp = rows[np.argsort(comp_of_row, kind="stable")]          # rows grouped by component
    slot = np.full(R, -1)
    starts = np.r_[0, np.cumsum(size)[:-1]]
    slot[by_comp] = np.arange(len(by_comp)) - np.repeat(starts, size)   # place within the component
    comp_index = np.full(R, -1)
    comp_index[rows] = comp_of_row
    edge_comp = comp_index[i]
    radius = np.zeros(len(size))                       # spectral radius per component
    vector = np.zeros(R)                               # unit Perron vector entries, per row
    sizes = np.unique(size)
    bar = tqdm(total=len(size), desc="bat scene graph: eigenvectors", unit="component", disable=not progress,
               leave=False)
    for m in sizes:
        comps = np.flatnonzero(size == m)
        chunk = max(1, max_bytes // (8 * m * m))
        for lo in range(0, len(comps), chunk):
            part = comps[lo:lo + chunk]
            local = np.full(len(size), -1)
            local[part] = np.arange(len(part))
            e = local[edge_comp] >= 0
            A = np.zeros((len(part), m, m))
            c = local[edge_comp[e]]
            A[c, slot[i[e]], slot[j[e]]] = d[e]
            A[c, slot[j[e]], slot[i[e]]] = d[e]
            values, vectors = np.linalg.eigh(A)
            perron = np.abs(vectors[:, :, -1])          # Perron-Frobenius: one sign, simple root
            radius[part] = values[:, -1]
            members = by_comp[np.repeat(starts[part], m) + np.tile(np.arange(m), len(part))]
            vector[members] = perron.reshape(-1)
            bar.update(len(part))
    bar.close()
    # The frame's principal eigenspace is spanned by its components whose spectral radius ties the
    # largest; the value is the normalised projection of the all-ones vector onto it (module docstring).
    comp_frame = frame_key[by_comp[starts]]
    top = np.zeros(frame_key.max() + 1)
    np.maximum.at(top, comp_frame, radius)
    tied = radius >= top[comp_frame] * (1 - EIGEN_TIE_RTOL)
    ones_dot = np.bincount(comp_of_row, vector[rows], len(size)) * tied   # <v_c, 1> on tied components
    norm2 = np.zeros_like(top)
    np.add.at(norm2, comp_frame, ones_dot ** 2)
    out = np.zeros(R)
    scale = ones_dot / np.sqrt(np.where(norm2[comp_frame] > 0, norm2[comp_frame], 1.0))
    out[rows] = vector[rows] * scale[comp_of_row]
    return out
