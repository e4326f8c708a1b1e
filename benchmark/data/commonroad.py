"""CommonRoad scenario adapter (XML read through commonroad-io), e.g. the 2018b NGSIM US-101 scenes.

Coordinates. A scene stores box centres in a rotated map frame (metres, x east, y north in the
map's own orientation). The road direction is the principal axis of the lanelet network's centre
lines (length-weighted over segments), signed along the lanelets' travel direction, which is the
direction their vertices run in. Longitudinal y = p . u and lateral x = p . r with r = (u_y, -u_x),
the unit vector to the right of u. A network whose lanelets do not all run along u (oncoming
lanes) is refused. p is the FRONT centre, NGSIM's reference point: centre + length/2 * heading.

Lanes. Lanelets joined by predecessor/successor links form one lane (a chain). Chains are ordered
left to right through the lanelets' same-direction left/right adjacencies: a chain's lane number
is 1 + the largest lane number among the chains directly to its left (1 for a chain with none),
so a ramp lanelet that only its successor declares adjacent still gets the next lane to the right.
A vehicle's lane at a step is the lane of the lanelet containing its box centre (the lowest lane
number if two contain it); 0 when no lanelet does.

Duplicates. Scenes of one location share a lanelet network (same map frame) and can overlap in
time, but a scene stores no absolute time (every US-101 scene starts at time step 0), and obstacle
ids are not a reliable identity across scenes (the US-101 set has scenes whose same-numbered
obstacles follow different trajectories). Scenes with an identical lanelet network are therefore
aligned by their trajectories: obstacle b of scene B is the same vehicle as obstacle a of scene A
at offset d when both have the same box size and, on every step they share (at least
MIN_OVERLAP_STEPS, or all of the shorter track's steps), b's centre at step s lies within
MATCH_TOL_M of a's centre at step s + d. The offset of the scene pair is the d supported by the
most vehicles, accepted with at least MIN_MATCHED_VEHICLES of them. Scenes linked by accepted
offsets form one recording (its frames are absolute time steps, the earliest scene starting at 0);
the matched obstacles become one track, each step taken from the first scene (by file name) that
has it. A pair offset that contradicts the offsets found along other links is not used for
merging and is counted in the recording's "contradicting_links". What cannot be determined:
absolute clock time, and overlaps between scenes on different lanelet networks (each US-101 map
has its own frame, with the planning problem's start at the origin, e.g. US101-3 vs US101-4):
those stay separate recordings.

Other columns: speed = the states' velocity (m/s); accel = its central difference over time
(one-sided at track ends), because the files' acceleration is not filled in for initial states;
vclass 2 car/taxi/priority vehicle, 3 truck/bus, 1 motorcycle; other obstacle types are dropped
and counted in TrackData.meta["dropped_obstacles"]. Vehicle ids are the obstacle id in the first
scene (by file name) that holds the vehicle; an id already taken in the recording is replaced by
the next free number. TrackData.meta["obstacles"] maps every (recording, vehicle id) back to its
(scene, obstacle id) pairs.
"""

from __future__ import annotations

import hashlib
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from benchmark.data.base import DatasetAdapter, TrackData, require_dir
from benchmark.data.schema import RowOrigin, check_ranges, sort_tracks, validate_tracks
from benchmark.data.textfile import check_readable
from benchmark.errors import BadInput, require

try:  # the `commonroad` extra; CommonRoadAdapter.load names it when missing
    import networkx as nx
except ModuleNotFoundError:
    nx = None

MATCH_TOL_M = 0.01
MIN_OVERLAP_STEPS = 3
MIN_MATCHED_VEHICLES = 2
VCLASS = {"CAR": 2, "TAXI": 2, "PRIORITY_VEHICLE": 2, "TRUCK": 3, "BUS": 3, "MOTORCYCLE": 1}
EXTRA = "commonroad"
NEEDS = ("commonroad.common.file_reader", "networkx", "shapely")     # modules the `commonroad` extra brings


@dataclass
class Scene:
    """One scenario file: its lanelet network and every vehicle state in the map frame.

    states columns: obstacle_id, step, cx, cy (box centre, m), heading (rad), speed (m/s),
    length, width (m), vclass.
    """

    path: Path
    map_name: str
    dt: float
    network: object
    signature: str
    states: pd.DataFrame
    dropped: dict = field(default_factory=dict)


# ---------------------------------------------------------------- reading

def open_scenario(path: Path):
    reader = require("commonroad.common.file_reader", EXTRA, "reading CommonRoad scenarios").CommonRoadFileReader
    check_readable(path)
    if path.stat().st_size == 0:
        raise BadInput(path, "empty file; expected a CommonRoad XML scenario", line=1)
    try:
        scenario, _ = reader(str(path)).open()
    except Exception as exc:  # the reader raises parse errors, assertions and KeyErrors alike
        position = getattr(exc, "position", None)
        line = position[0] if position else None
        raise BadInput(path, f"cannot be read as a CommonRoad scenario ({type(exc).__name__}: "
                       f"{str(exc).strip()[:200]})", line=line) from None
    return scenario


def obstacle_states(obstacle, path: Path) -> list[tuple]:
    """(obstacle_id, step, cx, cy, heading, speed) for the initial state and the trajectory."""
    shift = getattr(obstacle.obstacle_shape, "origin_x_shift", 0.0) or 0.0
    if shift != 0.0:
        raise BadInput(path, f"obstacle {obstacle.obstacle_id}: origin_x_shift {shift} is not supported "
                       "(positions are read as box centres)")
    trajectory = obstacle.prediction.trajectory.state_list if obstacle.prediction is not None else []
    out = []
    for state in [obstacle.initial_state] + list(trajectory):
        speed = getattr(state, "velocity", None)
        if speed is None or getattr(state, "orientation", None) is None:
            raise BadInput(path, f"obstacle {obstacle.obstacle_id} at time step {state.time_step}: "
                           "a state needs position, orientation and velocity",
                           line=state_line(path, obstacle.obstacle_id, state.time_step))
        out.append((obstacle.obstacle_id, state.time_step, *state.position, state.orientation, speed))
    return out


def state_line(path: Path, obstacle_id: int, step: int):
    """1-based line of the state of `obstacle_id` at time `step` in the XML text (the obstacle's
    own line if that state is not found there, None if the obstacle is not): for error messages."""
    text = path.read_bytes().decode("utf-8", "replace")
    start = re.search(rf'<(?:obstacle|dynamicObstacle)\s+id="{obstacle_id}"', text)
    if start is None:
        return None
    end = re.search(r"</(?:obstacle|dynamicObstacle)>", text[start.end():])
    block = text[start.end():start.end() + (end.start() if end else len(text))]
    state = re.search(rf"<time>\s*<exact>\s*{step}\s*</exact>", block)
    offset = start.start() if state is None else start.end() + state.start()
    return text.count("\n", 0, offset) + 1


def check_states(states: pd.DataFrame, path: Path) -> None:
    """BadInput naming obstacle, time step and XML line of the first state that is out of its
    physical range (benchmark.data.schema ranges: position, speed, box size), has a non-finite
    orientation, or breaks the obstacle's run of consecutive time steps."""
    table = pd.DataFrame({"obstacle_id": states.obstacle_id, "step": states.step, "x": states.cx,
                          "y": states.cy, "speed": states.speed, "length": states.length,
                          "width": states.width})
    origin = RowOrigin(table, path, key=(("obstacle", "obstacle_id"), ("time step", "step")),
                       line_of=lambda i: state_line(path, int(table.obstacle_id.iat[i]), int(table.step.iat[i])))
    check_ranges(table, origin)
    bad = np.flatnonzero(~np.isfinite(states.heading.to_numpy()))
    if bad.size:
        raise origin.error(bad, f"non-finite orientation ({states.heading.iat[bad[0]]})")
    ids, steps = states.obstacle_id.to_numpy(), states.step.to_numpy()
    bad = np.flatnonzero(steps < 0)
    if bad.size:
        raise origin.error(bad, "negative time step")
    same = ids[1:] == ids[:-1]
    bad = np.flatnonzero(same & (steps[1:] != steps[:-1] + 1)) + 1
    if bad.size:
        raise origin.error(bad, f"time step {steps[bad[0]]} follows {steps[bad[0] - 1]}; an obstacle's states "
                           "must be consecutive time steps")
    seen = pd.Series(ids[np.r_[True, ~same]]).duplicated().to_numpy()
    if seen.any():
        raise BadInput(path, f"obstacle id {ids[np.r_[True, ~same]][seen][0]} is used by two obstacles")


def network_signature(network) -> str:
    """Hash of the lanelets' ids and centre lines to the millimetre: equal maps, equal frames."""
    h = hashlib.sha1()
    for lanelet in sorted(network.lanelets, key=lambda ll: ll.lanelet_id):
        h.update(str(lanelet.lanelet_id).encode())
        h.update(np.round(lanelet.center_vertices * 1000).astype(np.int64).tobytes())
    return h.hexdigest()[:16]


def read_scene(path: Path) -> Scene:
    scenario = open_scenario(path)
    rows, dropped = [], Counter()
    for obstacle in scenario.dynamic_obstacles:
        kind = obstacle.obstacle_type.name
        if kind not in VCLASS:
            dropped[kind] += 1
            continue
        shape = obstacle.obstacle_shape
        if not hasattr(shape, "length"):
            raise BadInput(path, f"obstacle {obstacle.obstacle_id}: expected a rectangle shape")
        rows += [r + (shape.length, shape.width, VCLASS[kind]) for r in obstacle_states(obstacle, path)]
    states = pd.DataFrame(rows, columns=["obstacle_id", "step", "cx", "cy", "heading", "speed",
                                         "length", "width", "vclass"])
    check_states(states, path)
    sid = scenario.scenario_id
    return Scene(path, f"{sid.country_id}_{sid.map_name}-{sid.map_id}", float(scenario.dt),
                 scenario.lanelet_network, network_signature(scenario.lanelet_network),
                 states.astype({"obstacle_id": np.int64, "step": np.int64, "vclass": np.int64}),
                 dict(dropped))


# ---------------------------------------------------------------- road frame and lanes

def road_axes(network, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(u, r): unit vectors along travel and to its right, from the centre lines' segments."""
    segments = np.concatenate([np.diff(ll.center_vertices, axis=0) for ll in network.lanelets])
    lengths = np.linalg.norm(segments, axis=1)
    segments, lengths = segments[lengths > 0], lengths[lengths > 0]
    if segments.size == 0:
        raise BadInput(path, "the lanelet network has no centre-line segments")
    scatter = (segments / lengths[:, None]).T @ (segments * 1.0)       # sum of d d^T / |d|
    axis = np.linalg.eigh(scatter)[1][:, -1]
    u = axis if segments.sum(0) @ axis > 0 else -axis
    for lanelet in network.lanelets:
        run = lanelet.center_vertices[-1] - lanelet.center_vertices[0]
        if run @ u <= 0:
            raise BadInput(path, f"lanelet {lanelet.lanelet_id} runs against the road direction; "
                           "networks with oncoming lanes are not supported")
    return u, np.array([u[1], -u[0]])


def lane_numbers(network, path: Path) -> dict[int, int]:
    """{lanelet id: lane number from the left}; see the module docstring."""
    links = nx.Graph()
    ids = [ll.lanelet_id for ll in network.lanelets]
    links.add_nodes_from(ids)
    links.add_edges_from((ll.lanelet_id, s) for ll in network.lanelets for s in ll.successor if s in ids)
    chain = {lid: k for k, members in enumerate(nx.connected_components(links)) for lid in members}
    left_of = nx.DiGraph()                           # edge a -> b: chain a lies directly left of b
    left_of.add_nodes_from(set(chain.values()))
    for ll in network.lanelets:
        if ll.adj_left is not None and ll.adj_left_same_direction and ll.adj_left in chain:
            left_of.add_edge(chain[ll.adj_left], chain[ll.lanelet_id])
        if ll.adj_right is not None and ll.adj_right_same_direction and ll.adj_right in chain:
            left_of.add_edge(chain[ll.lanelet_id], chain[ll.adj_right])
    if not nx.is_directed_acyclic_graph(left_of):
        raise BadInput(path, "the lanelets' left/right adjacencies contradict each other")
    lane = {}
    for node in nx.topological_sort(left_of):
        lane[node] = 1 + max((lane[p] for p in left_of.predecessors(node)), default=0)
    return {lid: lane[c] for lid, c in chain.items()}


def lanes_at(points: np.ndarray, network, lane_of: dict[int, int]) -> np.ndarray:
    """Lane number of the lanelet containing each point (N, 2) (boundary included); 0 outside."""
    import shapely

    best = np.full(len(points), np.iinfo(np.int64).max)
    for lanelet in network.lanelets:
        inside = shapely.intersects_xy(lanelet.polygon.shapely_object, points[:, 0], points[:, 1])
        best = np.where(inside, np.minimum(best, lane_of[lanelet.lanelet_id]), best)
    return np.where(best == np.iinfo(np.int64).max, 0, best).astype(np.int64)


# ---------------------------------------------------------------- alignment of overlapping scenes

def matched_pairs(a: pd.DataFrame, b: pd.DataFrame) -> pd.DataFrame:
    """Obstacle pairs (a_id, b_id, offset) whose trajectories coincide with b at step s = a at s + offset.

    Candidates come from each track's first state found among the other scene's states (same box
    size, centre within MATCH_TOL_M); each is then checked on every shared step.
    """
    from scipy.spatial import cKDTree

    found = []
    for first_of, other, flip in ((b, a, False), (a, b, True)):
        firsts = first_of.sort_values("step").drop_duplicates("obstacle_id")
        hits = cKDTree(other[["cx", "cy"]].to_numpy()).query_ball_point(
            firsts[["cx", "cy"]].to_numpy(), MATCH_TOL_M)
        for (_, first), rows in zip(firsts.iterrows(), hits, strict=True):
            for row in other.iloc[rows].itertuples():
                if abs(row.length - first.length) < 1e-3 and abs(row.width - first.width) < 1e-3:
                    d = row.step - first.step
                    found.append((row.obstacle_id, first.obstacle_id, d) if not flip
                                 else (first.obstacle_id, row.obstacle_id, -d))
    pairs = pd.DataFrame(sorted(set(found)), columns=["a_id", "b_id", "offset"])
    verified = np.array([coincide(a, b, p) for p in pairs.itertuples()], dtype=bool)
    return pairs.loc[verified].reset_index(drop=True)


def coincide(a: pd.DataFrame, b: pd.DataFrame, pair) -> bool:
    ta = a[a.obstacle_id == pair.a_id].assign(step=lambda s: s.step - pair.offset)
    tb = b[b.obstacle_id == pair.b_id]
    both = ta.merge(tb, on="step")
    if len(both) < min(MIN_OVERLAP_STEPS, len(ta), len(tb)):
        return False
    gap = np.hypot(both.cx_x - both.cx_y, both.cy_x - both.cy_y)
    return bool(gap.max() <= MATCH_TOL_M)


def scene_links(scenes: list[Scene]) -> nx.Graph:
    """Graph of scene indices; edge (i, j), i < j, carries offset d: scene j's step s is the same
    instant as scene i's step s + d, and the matched obstacle pairs."""
    links = nx.Graph()
    links.add_nodes_from(range(len(scenes)))
    for i, a in enumerate(scenes):
        for j in range(i + 1, len(scenes)):
            b = scenes[j]
            if a.signature != b.signature:
                continue
            pairs = matched_pairs(a.states, b.states)
            if pairs.empty:
                continue
            offset, support = Counter(pairs.offset).most_common(1)[0]
            if support >= MIN_MATCHED_VEHICLES:
                links.add_edge(i, j, offset=int(offset), pairs=pairs[pairs.offset == offset])
    return links


def absolute_offsets(links: nx.Graph, component: set) -> dict[int, int]:
    """{scene index: steps to add to its time steps}, the earliest scene starting at 0."""
    root = min(component)
    offsets = {root: 0}
    for i, j in nx.bfs_edges(links, root):
        d = links.edges[i, j]["offset"]              # off[higher index] = off[lower index] + d
        offsets[j] = offsets[i] + (d if i < j else -d)
    low = min(offsets.values())
    return {k: v - low for k, v in offsets.items()}


# ---------------------------------------------------------------- one recording

def merged_states(scenes: list[Scene], links: nx.Graph, offsets: dict[int, int]):
    """(states with absolute steps and a track key, duplicates kept once;
    nodes: one row per (scene, obstacle_id) with its track; number of contradicting links)."""
    same, contradicting = nx.utils.UnionFind(), 0
    for i, j, edge in links.subgraph(offsets).edges(data=True):
        lo, hi = min(i, j), max(i, j)
        if offsets[hi] - offsets[lo] != edge["offset"]:
            contradicting += 1
            continue
        for p in edge["pairs"].itertuples():
            same.union((lo, p.a_id), (hi, p.b_id))
    parts = [scenes[k].states.assign(scene=k, abs_step=lambda s, k=k: s.step + offsets[k])
             for k in sorted(offsets)]
    states = pd.concat(parts, ignore_index=True)
    nodes = states[["scene", "obstacle_id"]].drop_duplicates().reset_index(drop=True)
    roots = [same[(s, o)] for s, o in zip(nodes.scene, nodes.obstacle_id, strict=True)]
    nodes["track"] = pd.factorize(pd.Series([f"{r[0]}:{r[1]}" for r in roots]))[0]
    states = states.merge(nodes, on=["scene", "obstacle_id"], how="left")
    states = states.sort_values(["track", "abs_step", "scene"], kind="stable")
    states = states.drop_duplicates(["track", "abs_step"], keep="first").reset_index(drop=True)
    return states, nodes, contradicting


def vehicle_ids(nodes: pd.DataFrame) -> pd.Series:
    """{track: vehicle id}: the obstacle id in the track's first scene, or the next free id if taken."""
    first = nodes.sort_values(["scene", "obstacle_id"]).drop_duplicates("track")
    taken = first.obstacle_id.duplicated().to_numpy()
    new = first.obstacle_id.to_numpy().copy()
    new[taken] = first.obstacle_id.max() + 1 + np.arange(taken.sum())
    return pd.Series(new, index=first.track.to_numpy())


def number_by_entry(tracks: pd.DataFrame):
    """Vehicle ids 1..N per recording in order of entry (first frame, then obstacle id), as NGSIM
    numbers its vehicles; obstacle ids are arbitrary, and the protocol splits by id fraction.
    Returns the renumbered, re-sorted table and {(recording, old id): new id}."""
    first = tracks.groupby(["recording", "vehicle_id"], sort=False)["frame"].min().reset_index()
    first = first.sort_values(["recording", "frame", "vehicle_id"])
    first["new"] = first.groupby("recording").cumcount() + 1
    mapping = {(int(r), int(v)): int(n) for r, v, n in zip(first.recording, first.vehicle_id, first.new)}
    new = pd.MultiIndex.from_frame(tracks[["recording", "vehicle_id"]]).map(
        lambda key: mapping[(int(key[0]), int(key[1]))])
    return sort_tracks(tracks.assign(vehicle_id=np.asarray(new, np.int64))), mapping


def central_difference(values: np.ndarray, tracks: np.ndarray, dt: float) -> np.ndarray:
    """d values / dt within each track (rows sorted by track, time); one-sided at the ends."""
    if values.size == 0:
        return values.copy()
    nxt, prv = np.r_[values[1:], values[-1]], np.r_[values[0], values[:-1]]
    has_next = np.r_[tracks[1:] == tracks[:-1], False]
    has_prev = np.r_[False, tracks[1:] == tracks[:-1]]
    nxt, prv = np.where(has_next, nxt, values), np.where(has_prev, prv, values)
    span = (has_next.astype(int) + has_prev.astype(int)) * dt
    return np.divide(nxt - prv, span, out=np.zeros_like(values), where=span > 0)


def recording_tracks(scenes: list[Scene], states: pd.DataFrame, vid: np.ndarray, number: int,
                     dt: float) -> pd.DataFrame:
    """Canonical rows of one recording; all its scenes share one lanelet network, hence one frame."""
    scene = scenes[int(states.scene.min())]
    u, r = road_axes(scene.network, scene.path)
    heading = states.heading.to_numpy()
    half = states.length.to_numpy() / 2
    front = np.stack([states.cx + half * np.cos(heading), states.cy + half * np.sin(heading)], 1)
    centres = states[["cx", "cy"]].to_numpy()
    out = pd.DataFrame({
        "recording": np.int64(number), "vehicle_id": vid.astype(np.int64),
        "frame": states.abs_step.to_numpy(np.int64), "t": states.abs_step.to_numpy() * dt,
        "x": front @ r, "y": front @ u,
        "lane": lanes_at(centres, scene.network, lane_numbers(scene.network, scene.path)),
        "speed": states.speed.to_numpy(np.float64),
        "accel": central_difference(states.speed.to_numpy(np.float64), states.track.to_numpy(), dt),
        "length": states.length.to_numpy(np.float64), "width": states.width.to_numpy(np.float64),
        "vclass": states.vclass.to_numpy(np.int64),
        "_file": states.scene.to_numpy(np.int64),            # provenance: the scene a state came from
    })
    return out


class CommonRoadAdapter(DatasetAdapter):
    allow_unusable_recordings = True      # some scenes are shorter than a 3 s history + future
    name = "commonroad"
    description = "CommonRoad XML scenarios (e.g. NGSIM US-101 2018b), overlapping scenes merged"
    version = "2"
    option_names = ()
    reported_as = ("NGSIM", "reported on NGSIM")      # e.g. the NGSIM US-101 scenes of CommonRoad

    def files(self, data_dir, options):
        root = require_dir(data_dir)
        found = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() == ".xml")
        if not found:
            raise BadInput(root, "no CommonRoad scenarios (*.xml) in this directory")
        return found

    def frame_rate_hz(self, data_dir, options):
        """1 / timeStepSize of the scenes' root elements (read from each file's first 4 KB), or
        None if they differ or one does not state it (load then says which)."""
        steps = set()
        for path in self.files(data_dir, options):
            try:
                with open(path, "rb") as fh:
                    head = fh.read(4096).decode("utf-8", "replace")
            except OSError:
                return None
            found = re.search(r'<commonRoad\b[^>]*\btimeStepSize="([0-9.eE+-]+)"', head)
            if found is None:
                return None
            steps.add(round(float(found.group(1)), 9))
        return 1.0 / steps.pop() if len(steps) == 1 and min(steps) > 0 else None

    def load(self, data_dir, options, progress=True):
        from tqdm import tqdm

        for module in NEEDS:
            require(module, EXTRA, "the commonroad dataset")
        scenes = [read_scene(p) for p in tqdm(self.files(data_dir, options), desc="reading CommonRoad",
                                               disable=not progress)]
        rates = {round(s.dt, 9) for s in scenes}
        if len(rates) > 1:
            raise BadInput(data_dir, f"scenes have different time steps {sorted(rates)} s; "
                           "load one rate at a time")
        dt = scenes[0].dt
        links = scene_links(scenes)
        parts, recordings, obstacles = [], {}, {}
        components = sorted(nx.connected_components(links), key=min)
        for number, component in enumerate(components, 1):
            offsets = absolute_offsets(links, component)
            states, nodes, contradicting = merged_states(scenes, links, offsets)
            ids = vehicle_ids(nodes)
            parts.append(recording_tracks(scenes, states, ids.reindex(states.track).to_numpy(), number, dt))
            origin = nodes.assign(vehicle_id=ids.reindex(nodes.track).to_numpy())
            names = {k: scenes[k].path.name for k in offsets}
            recordings[number] = {
                "location": scenes[min(component)].map_name.lower(), "source": names[min(component)],
                "scenes": [names[k] for k in sorted(offsets)],
                "offset_steps": {names[k]: offsets[k] for k in sorted(offsets)},
                "duplicates_merged": int(len(nodes) - nodes.track.nunique()),
                "contradicting_links": contradicting,
                "num_lanes": max(lane_numbers(scenes[min(component)].network, scenes[min(component)].path).values(),
                                 default=0)}
            obstacles[number] = {
                int(v): [(names[s], int(o)) for s, o in zip(g.scene, g.obstacle_id, strict=True)]
                for v, g in origin.sort_values("scene").groupby("vehicle_id")}
        tracks, renumber = number_by_entry(sort_tracks(pd.concat(parts, ignore_index=True)))
        obstacles = {rec: {renumber[(rec, v)]: o for v, o in obs.items()} for rec, obs in obstacles.items()}
        meta = {"rate_hz": 1.0 / dt, "obstacles": obstacles,
                "dropped_obstacles": {s.path.name: s.dropped for s in scenes if s.dropped}}
        lanes = {number: (0, info["num_lanes"]) for number, info in recordings.items()}   # 0: off the lanelets
        return TrackData(validate_tracks(tracks, str(data_dir), lanes, [s.path for s in scenes]), recordings, meta)
