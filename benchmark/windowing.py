"""Windowing: a canonical track table + a protocol -> a sample index and per-row arrays.

Everything is vectorised over rows. Memory grows with raw rows: a sample stores a row pointer and
39 neighbour row pointers; histories and futures are gathered per batch by index arithmetic,
because the protocol (like the reference loader) steps through a track by rows.

Lane-grid rules (CONVENTIONS section 2, the CS-LSTM `preprocess_data.m`):
- lateral label from the lanes `lat_window` rows ahead of / behind the row;
- longitudinal label from the speed ratio over `lon_future` rows ahead and `lon_past` behind;
- neighbours at the same frame in the lanes left / same / right, |dy| < range, cell
  round((dy + range) / cell) (MATLAB round: halves away from zero); when two vehicles fall in one
  cell the one listed last in the reference (the higher vehicle id) wins;
- a neighbour counts only if it has a full history at that frame and (context_vehicles
  "same-split", the reference) is in the ego's split; under "all" any vehicle on the road counts.

Roundabout rules (rounD has no lanes; preset `round2024`; every rule here is a protocol field):
- ego-heading frame (`frame = "ego-heading"`): every batch's hist, fut and nbrs are rotated per
  sample so that the ego's heading at t points along +y and its right along +x (a rotation, no
  mirror). The heading of a row is the direction of the displacement p[r] - p[j], j the latest row
  of the same track with j <= r - heading_frames over which the vehicle travelled (path length) at
  least heading_min_travel_m. A slow or standing vehicle thus keeps the heading it had when it last
  moved (only its past is used). A vehicle that has not travelled heading_min_travel_m since its
  track began has no heading (NaN): its samples keep the track table's axes; it stands, so its
  history and future are ~0 in any frame.
- nearest-k neighbours (`neighbour_layout = "nearest-k"`): the vehicles of the same recording at the
  same frame closer than neighbour_radius_m (Euclidean, in the plane), eligible as for the grid
  (same split, full history; filtered BEFORE selection, so an unusable vehicle hides no other),
  the neighbour_k nearest of them. How grid-based models see them: each is put in one of the 39
  grid slots from its offset (dx, dy) in the batch frame: column left if dx < -band/2, same if
  |dx| <= band/2, right if dx > band/2 (band = neighbour_band_m, a lane width); cell
  round((dy + radius) / cell) with cell = 2 * radius / (grid_cells - 1), so the 13 cells span
  +-radius as the grid's span +-grid_range_m; flat slot = column * grid_cells + cell. When two
  vehicles fall in one slot the nearer wins (ties: the lower vehicle id); the other is dropped. A
  vehicle right beside the ego may occupy slot 19 (the ego's own cell in the lane grid).
- lateral label (`lat_rule = "heading-change"`): the ego's turn from row t to row
  min(last, t + lat_window), summed from the row-to-row heading changes (each wrapped to
  [-pi, pi), undefined headings add nothing, so turns beyond 180 degrees count): left (1) if more
  than +lat_turn_deg (counter-clockwise), right (2) if less than -lat_turn_deg, else keep (0).
  At a roundabout driven counter-clockwise, circulating reads as left, entering / exiting as right.
- longitudinal label (`lon_rule = "path-speed-ratio"`): the speed-ratio rule with speeds taken
  along the driven path (path length per row) instead of along y.
- maneuver subsets (`subset_rule = "lateral-label"`): keep / left / right = the lateral label
  (same rule and window); no sample is 'merge'.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np

from benchmark.contracts import Batch, SampleSet
from benchmark.errors import BenchError
from benchmark.protocol import Protocol
from benchmark.tracks import TrackData

SPLITS = ("train", "val", "test")
_CHUNK = 200_000  # samples per neighbour-search chunk: bounds the candidate-pair memory
_INT32_ROWS = 2**31 - 2**20  # row pointers are int32 below this many rows (room for row + window offsets)


def pointer_dtype(n_rows: int) -> np.dtype:
    """dtype of row pointers into a table of `n_rows` rows: int32 where it fits, else int64."""
    return np.dtype(np.int32) if n_rows < _INT32_ROWS else np.dtype(np.int64)


def recording_spans(recording: np.ndarray) -> list[tuple[int, int]] | None:
    """[(first row, end row)] of each recording's contiguous rows, or None if rows are not grouped by
    recording (sorted tables are: the adapters sort by recording, vehicle, frame)."""
    n = len(recording)
    if n == 0:
        return []
    change = np.flatnonzero(recording[1:] != recording[:-1]) + 1
    if len(np.unique(recording[np.r_[0, change]])) != len(change) + 1:
        return None
    bounds = np.r_[0, change, n]
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def matlab_round(values):
    """Round halves away from zero (MATLAB `round`), unlike numpy's round-half-to-even."""
    values = np.asarray(values, dtype=np.float64)
    return np.sign(values) * np.floor(np.abs(values) + 0.5)


@dataclass
class TrackArrays:
    """Per raw row (sorted by recording, vehicle, frame). R = number of rows.

    pos (R, 2) float64 m (x lateral, y longitudinal); recording, vehicle, frame (R,) int64;
    lane (R,) int64 after the protocol's lane collapse; start, end (R,) row pointers (int32 from
    `build_index` below 2**31 rows, see `pointer_dtype`; int64 accepted) = first and last row of the
    row's track; split (R,) int8 (0 train, 1 val, 2 test).
    """

    pos: np.ndarray
    recording: np.ndarray
    vehicle: np.ndarray
    frame: np.ndarray
    lane: np.ndarray
    start: np.ndarray
    end: np.ndarray
    split: np.ndarray


@dataclass
class SampleIndex:
    """Per sample (S samples). row (S,) pointer into TrackArrays; split (S,) int8;
    lat, lon (S,) int8 0-based labels; subset (S,) int8 (keep, merge, left, right);
    nbr_rows (S, G) row pointer of each grid neighbour at t, or -1 (pointers are int32 from
    `build_index` below 2**31 rows, see `pointer_dtype`; int64 accepted);
    heading (S,) float64 the ego's heading at t, radians counter-clockwise from the track table's +x,
    NaN if undefined; empty unless the protocol's frame is "ego-heading"."""

    row: np.ndarray
    split: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    subset: np.ndarray
    nbr_rows: np.ndarray
    heading: np.ndarray = field(default_factory=lambda: np.zeros(0))


def track_bounds(recording: np.ndarray, vehicle: np.ndarray, dtype=np.int64):
    """First and last row of each row's track, (R,) each of `dtype`, for rows sorted by track."""
    n = len(recording)
    new = np.r_[True, (recording[1:] != recording[:-1]) | (vehicle[1:] != vehicle[:-1])]
    starts = np.flatnonzero(new).astype(dtype)
    del new
    lengths = np.diff(np.r_[starts, n])
    start = np.repeat(starts, lengths)
    end = np.repeat(starts + lengths - 1, lengths)
    return start, end


def collapse_lanes(lane: np.ndarray, locations: np.ndarray, protocol: Protocol) -> np.ndarray:
    """Lanes >= the location's collapse threshold become that threshold (US-101: 6)."""
    out = lane.copy()
    for loc, limit in protocol.lane_collapse.items():
        hit = (locations == loc) & (out >= limit)
        out[hit] = limit
    return out


def split_by_vehicle_id(recording, vehicle, protocol: Protocol, spans=None) -> np.ndarray:
    """0 train / 1 val / 2 test: id <= round(f1 * max id) of its recording, <= round(f2 * max);
    with protocol.split_folds > 1, fold protocol.split_fold of `fold_split`.

    spans: `recording_spans(recording)` if known (rows grouped by recording: no per-recording masks)."""
    split = np.zeros(len(recording), np.int8)
    f1, f2 = protocol.split_fractions
    parts = [slice(a, b) for a, b in spans] if spans is not None else \
        [recording == rec for rec in np.unique(recording)]
    for rows in parts:
        ids = vehicle[rows]
        top = ids.max()
        if protocol.split_folds > 1:
            split[rows] = fold_split(ids, top, protocol.split_folds, protocol.split_fold)
            continue
        ul1, ul2 = matlab_round(f1 * top), matlab_round(f2 * top)
        split[rows] = np.where(ids <= ul1, 0, np.where(ids <= ul2, 1, 2))
    return split


def fold_split(ids: np.ndarray, top: int, folds: int, fold: int) -> np.ndarray:
    """0 train / 1 val / 2 test of vehicle ids (>= 0) whose largest is `top` in fold `fold` of
    `folds`: 2 folds bins with edges round(j / (2 folds) * top), j = 1 .. 2 folds - 1 (MATLAB
    rounding, as the reference's round(0.7 * max id)), bin 1 from id 0; test = bins 2(folds - fold)
    - 1 and 2(folds - fold), val = the bin below them (bin 2 folds below bin 1), train = the rest.
    The bins partition the ids, so the folds' test parts tile them; with 5 folds, fold 0 is the
    reference's 70/10/20 split."""
    ids = np.asarray(ids, dtype=np.int64)
    edges = np.array([matlab_round(j / (2 * folds) * top) for j in range(1, 2 * folds)])
    bins = np.searchsorted(edges, ids, side="left") + 1           # 1 + the number of edges below id
    first_test = 2 * (folds - fold) - 1
    val_bin = first_test - 1 if first_test > 1 else 2 * folds
    test = (bins == first_test) | (bins == first_test + 1)
    return np.where(test, 2, np.where(bins == val_bin, 1, 0)).astype(np.int8)


def check_frames_step_by_one(tr: TrackArrays) -> None:
    """BenchError if a vehicle's frames do not step by 1: windows step through a track by rows, so
    a gap would stretch a history or a future. Adapters refuse gaps (benchmark.data.schema); a
    hand-made table validated with contiguous_frames=False is stopped here before windowing."""
    gap = np.flatnonzero((tr.start[1:] != np.arange(1, len(tr.frame))) & (tr.frame[1:] != tr.frame[:-1] + 1))
    if gap.size:
        i = gap[0] + 1
        raise BenchError(f"track table: recording {tr.recording[i]}, vehicle {tr.vehicle[i]}: frame {tr.frame[i]} "
                         f"follows {tr.frame[i - 1]}; windows step through a track by rows, so frames must step by 1")


def build_track_arrays(data: TrackData, protocol: Protocol) -> TrackArrays:
    """The per-row arrays; recording by recording where rows are grouped by recording."""
    t = data.tracks
    recording = t["recording"].to_numpy(np.int64)
    vehicle = t["vehicle_id"].to_numpy(np.int64)
    spans = recording_spans(recording)
    lane = np.array(t["lane"].to_numpy(np.int64), copy=True)
    if spans is None:
        locations = np.array([data.location_of(r) for r in np.unique(recording)], dtype=object)
        lane = collapse_lanes(lane, locations[np.searchsorted(np.unique(recording), recording)], protocol)
    else:
        for a, b in spans:                       # collapse_lanes for one location: lanes >= limit -> limit
            limit = protocol.lane_collapse.get(data.location_of(recording[a]))
            if limit is not None:
                np.minimum(lane[a:b], limit, out=lane[a:b])
    start, end = track_bounds(recording, vehicle, pointer_dtype(len(recording)))
    pos = np.empty((len(t), 2), np.float64)
    pos[:, 0], pos[:, 1] = t["x"].to_numpy(np.float64), t["y"].to_numpy(np.float64)
    return TrackArrays(
        pos=pos, recording=recording, vehicle=vehicle, frame=t["frame"].to_numpy(np.int64),
        lane=lane, start=start, end=end,
        split=split_by_vehicle_id(recording, vehicle, protocol, spans),
    )


def lateral_labels(rows, tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """0 keep, 1 left, 2 right from the lanes `lat_window` rows ahead and behind (S,) int8."""
    w = protocol.lat_window
    ub = np.minimum(tr.end[rows], rows + w)
    lb = np.maximum(tr.start[rows], rows - w)
    lane, ahead, behind = tr.lane[rows], tr.lane[ub], tr.lane[lb]
    right = (ahead > lane) | (lane > behind)
    left = (ahead < lane) | (lane < behind)
    return np.where(right, 2, np.where(left, 1, 0)).astype(np.int8)


def longitudinal_labels(rows, tr: TrackArrays, protocol: Protocol, along=None) -> np.ndarray:
    """0 normal, 1 brake, 2 accelerate (only if accel_ratio > 0), from vFut / vHist, (S,) int8.

    Speeds are differences of `along` (R,) metres per row: y by default, the path length under
    lon_rule "path-speed-ratio". Division follows IEEE semantics like the reference: 0/0 is NaN
    (normal), x/0 is +-inf.
    """
    ub = np.minimum(tr.end[rows], rows + protocol.lon_future)
    lb = np.maximum(tr.start[rows], rows - protocol.lon_past)
    y = tr.pos[:, 1] if along is None else along
    edge = (ub == rows) | (lb == rows)
    with np.errstate(divide="ignore", invalid="ignore"):
        v_hist = (y[rows] - y[lb]) / (rows - lb)
        v_fut = (y[ub] - y[rows]) / (ub - rows)
        ratio = v_fut / v_hist
    label = np.where(ratio < protocol.brake_ratio, 1, 0)
    if protocol.accel_ratio > 0:
        label = np.where(ratio > protocol.accel_ratio, 2, label)
    return np.where(edge, 0, label).astype(np.int8)


def maneuver_subsets(rows, tr: TrackArrays, locations: np.ndarray, protocol: Protocol) -> np.ndarray:
    """0 keep, 1 merge, 2 left, 3 right (Hasan et al.), (S,) int8.

    Future rows are rows+first .. min(end, rows+last); with fewer than two the sample is 'keep';
    else the last one's lane is compared with the current lane. 'merge' = a left change that
    starts in the location's merging lane.
    """
    last = np.minimum(tr.end[rows], rows + protocol.subset_last)
    enough = last - (rows + protocol.subset_first) + 1 >= 2
    lane, future_lane = tr.lane[rows], tr.lane[last]
    merging = np.array([protocol.merging_lane.get(loc, -1) for loc in locations], np.int64)
    in_merging_lane = lane == merging[np.searchsorted(np.unique(tr.recording), tr.recording[rows])]
    left = enough & (future_lane < lane)
    right = enough & (future_lane > lane)
    return np.select([left & in_merging_lane, left, right], [1, 2, 3], 0).astype(np.int8)


def path_length(tr: TrackArrays) -> np.ndarray:
    """(R,) metres driven since the track's first row (sum of the row-to-row displacements)."""
    step = np.r_[0.0, np.hypot(*np.diff(tr.pos, axis=0).T)]
    travelled = np.cumsum(np.where(tr.start == np.arange(len(step)), 0.0, step))
    return travelled - travelled[tr.start]


def row_headings(tr: TrackArrays, travelled: np.ndarray, protocol: Protocol) -> np.ndarray:
    """(R,) heading of every row, radians counter-clockwise from +x, NaN if undefined.

    Direction of p[r] - p[j], j the latest row of the track with j <= r - heading_frames and
    travelled[r] - travelled[j] >= heading_min_travel_m (see the module's roundabout rules).
    """
    rows = np.arange(len(travelled))
    need = protocol.heading_min_travel_m
    track = np.cumsum(tr.start == rows) - 1
    # one increasing key over all tracks: the latest row travelled `need` back is one searchsorted
    key = track * (travelled.max() + need + 1.0) + travelled
    back = np.searchsorted(key, key - need + 1e-9, side="right") - 1
    back = np.minimum(back, rows - protocol.heading_frames)
    safe = np.maximum(back, 0)
    known = (back >= tr.start) & (travelled - travelled[safe] >= need - 1e-9)
    d = tr.pos - tr.pos[safe]
    return np.where(known, np.arctan2(d[:, 1], d[:, 0]), np.nan)


def wrap_angle(angle):
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def cumulative_turn(tr: TrackArrays, heading: np.ndarray) -> np.ndarray:
    """(R,) radians turned since the track's first row, counter-clockwise positive.

    Sums the wrapped row-to-row heading changes, so a turn beyond 180 degrees keeps its sign;
    a change touching an undefined (NaN) heading counts as 0.
    """
    change = np.nan_to_num(wrap_angle(np.diff(heading)), nan=0.0)
    enters_new_track = tr.start[1:] == np.arange(1, len(heading))
    turned = np.cumsum(np.r_[0.0, np.where(enters_new_track, 0.0, change)])
    return turned - turned[tr.start]


def turn_labels(rows, tr: TrackArrays, turned: np.ndarray, protocol: Protocol) -> np.ndarray:
    """0 keep, 1 left, 2 right from the turn over rows t .. min(last, t + lat_window), (S,) int8."""
    ahead = np.minimum(tr.end[rows], rows + protocol.lat_window)
    turn = turned[ahead] - turned[rows]
    limit = np.deg2rad(protocol.lat_turn_deg)
    return np.where(turn > limit, 1, np.where(turn < -limit, 2, 0)).astype(np.int8)


def subsets_from_lateral(lat: np.ndarray) -> np.ndarray:
    """Subset codes keep 0 / left 2 / right 3 from lateral labels keep 0 / left 1 / right 2."""
    return np.array([0, 2, 3], np.int8)[lat]


def to_heading_frame(offsets: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Offsets (..., 2) rotated so that `heading` points along +y and its right along +x.

    heading (radians counter-clockwise from +x) broadcasts against offsets[..., 0]; where it is
    NaN the offsets are returned unchanged (float64).
    """
    unknown = np.isnan(heading)
    cos = np.where(unknown, 0.0, np.cos(np.where(unknown, 0.0, heading)))
    sin = np.where(unknown, 1.0, np.sin(np.where(unknown, 0.0, heading)))
    x, y = offsets[..., 0], offsets[..., 1]
    return np.stack([x * sin - y * cos, x * cos + y * sin], -1)


def sample_rows(tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """Rows that are samples: the track's (min_past_rows+1)-th frame <= t < last frame - m."""
    long_enough = tr.end - tr.start >= protocol.min_past_rows
    past_row = np.minimum(tr.start + protocol.min_past_rows, tr.end)
    ok = long_enough & (tr.frame[past_row] <= tr.frame)
    del long_enough, past_row
    ok &= tr.frame[tr.end] > tr.frame + protocol.min_future_frames
    return np.flatnonzero(ok).astype(pointer_dtype(len(tr.frame)), copy=False)


def _ragged_arange(starts, counts):
    """Concatenation of arange(s, s + c) for each (s, c), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offsets = np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(starts, counts) + (np.arange(total) - offsets)


class _NeighbourSearch:
    """Rows first..end-1 (all rows by default; one recording's when built per recording) sorted by
    (recording, frame, lane, y), searchable by a combined float key. Searched rows must be in the span."""

    def __init__(self, tr: TrackArrays, protocol: Protocol, span: tuple[int, int] | None = None):
        self.tr, self.protocol = tr, protocol
        self.first, end = span if span is not None else (0, len(tr.frame))
        part = slice(self.first, end)
        recording, frame, lane = tr.recording[part], tr.frame[part], tr.lane[part]
        pair = recording * (frame.max() + 1) + frame
        _, self.rf = np.unique(pair, return_inverse=True)
        del pair
        self.lanes = int(lane.max()) + 3                   # room for lane - 1 and lane + 1
        y = tr.pos[part, 1]
        self.y0 = y.min()
        self.width = float(y.max() - self.y0) + 2 * protocol.grid_range_m + 1.0
        code = self.rf * self.lanes + (lane + 1)
        order = np.lexsort((y, code))
        self.keys = code[order] * self.width + (y[order] - self.y0)
        self.order = (order + self.first).astype(pointer_dtype(len(tr.frame)), copy=False)

    def candidate_pairs(self, rows, lane_offset):
        """(i, candidate row) pairs, i indexing `rows`: candidates in lane + offset at the same frame,
        |dy| within range+eps."""
        tr, r = self.tr, self.protocol.grid_range_m
        code = self.rf[rows - self.first] * self.lanes + (tr.lane[rows] + 1 + lane_offset)
        centre = code * self.width + (tr.pos[rows, 1] - self.y0)
        lo = np.searchsorted(self.keys, centre - r - 1e-6, "left")
        hi = np.searchsorted(self.keys, centre + r + 1e-6, "right")
        counts = hi - lo
        return np.repeat(np.arange(len(rows)), counts), self.order[_ragged_arange(lo, counts)]

    def candidates(self, rows, lane_offset):
        """(ego row, candidate row) pairs in lane + offset at the same frame, |dy| within range+eps."""
        i, cand = self.candidate_pairs(rows, lane_offset)
        return np.asarray(rows)[i], cand


def _searches(rows, tr: TrackArrays, protocol: Protocol, search=None):
    """[(samples a..b of `rows`, a maker of their _NeighbourSearch)]: one per recording where the rows (sorted)
    and the table are grouped by recording, else one over everything (or `search` if given)."""
    spans = recording_spans(tr.recording) if search is None else None
    if spans is None or len(spans) < 2 or np.any(np.diff(rows) < 0):
        return [((0, len(rows)), (lambda: search) if search is not None else
                 functools.partial(_NeighbourSearch, tr, protocol))]
    out = []
    for first, end in spans:
        a, b = np.searchsorted(rows, [first, end])
        if b > a:
            out.append(((int(a), int(b)), functools.partial(_NeighbourSearch, tr, protocol, (first, end))))
    return out


def neighbour_grid(rows, tr: TrackArrays, protocol: Protocol, search=None, eligible: bool = False) -> np.ndarray:
    """(S, G) row pointer of the neighbour in each grid cell at the sample's frame, or -1.

    eligible: also blank out neighbours that `eligible_neighbours` would (done per chunk, so no
    second (S, G) array). Built recording by recording where rows are grouped by recording.
    """
    cells, r, c = protocol.grid_cells, protocol.grid_range_m, protocol.grid_cell_m
    G = protocol.num_neighbours
    grid = np.full((len(rows), G), -1, pointer_dtype(len(tr.frame)))
    rows = np.asarray(rows)
    for (a, b), make in _searches(rows, tr, protocol, search):
        search_here = make()
        for chunk_start in range(a, b, _CHUNK):
            chunk = rows[chunk_start:min(chunk_start + _CHUNK, b)]
            _grid_chunk(grid, chunk_start, chunk, tr, protocol, search_here, cells, r, c, eligible)
        del search_here
    return grid


def _grid_chunk(grid, chunk_start, chunk, tr, protocol, search, cells, r, c, eligible):
    """Fill grid[chunk_start:chunk_start + len(chunk)] (see neighbour_grid)."""
    G = grid.shape[1]
    slots, egos, cands = [], [], []
    for column, offset in enumerate((-1, 0, 1)):
        i, cand = search.candidate_pairs(chunk, offset)
        dy = tr.pos[cand, 1] - tr.pos[chunk[i], 1]
        keep = np.abs(dy) < r - 1e-9
        if offset == 0:
            keep &= dy != 0                                 # the reference skips y == 0
        i, cand, dy = i[keep], cand[keep], dy[keep]
        # snap to 1e-6 cells first: (dy + r) / c carries float noise from the ft -> m conversion
        cell = matlab_round(np.round((dy + r) / c, 6)).astype(np.int64)
        slots.append(column * cells + cell)
        egos.append(i)
        cands.append(cand)
    slot, ego, cand = np.concatenate(slots), np.concatenate(egos), np.concatenate(cands)
    del slots, egos, cands
    if len(ego) == 0:
        return
    # one vehicle per cell: the highest vehicle id wins, as the last write in the reference
    width = max(G, int(slot.max()) + 1)               # a slot >= G fails below, as an index, like before
    flat = ego * width + slot
    order = np.lexsort((tr.vehicle[cand], flat))
    flat, cand = flat[order], cand[order]
    last = np.r_[flat[1:] != flat[:-1], True]
    flat, cand = flat[last], cand[last]
    ego, slot = flat // width, flat % width
    _check_pairs(cand, chunk[ego], tr)
    if eligible:
        ok = usable_neighbour(cand, chunk[ego], tr, protocol)
        ego, slot, cand = ego[ok], slot[ok], cand[ok]
    grid[chunk_start + ego, slot] = cand


def check_same_frame(grid: np.ndarray, rows: np.ndarray, tr: TrackArrays) -> None:
    """AssertionError unless every neighbour pointer of grid (S, G) (-1 = none) is a row of its
    sample's own recording and frame. A cheap guard: the searches encode (recording, frame, lane)
    in one key, and a value outside the schema's ranges would make keys of two frames overlap."""
    present = grid >= 0
    if not present.any():
        return
    ego = np.broadcast_to(np.asarray(rows)[:, None], grid.shape)[present]
    _check_pairs(grid[present], ego, tr)


def _check_pairs(nbr: np.ndarray, ego: np.ndarray, tr: TrackArrays) -> None:
    """check_same_frame on (neighbour row, sample row) pairs."""
    wrong = np.flatnonzero((tr.frame[nbr] != tr.frame[ego]) | (tr.recording[nbr] != tr.recording[ego]))
    if wrong.size:
        i = wrong[0]
        raise AssertionError(f"neighbour search: {wrong.size} of {nbr.size} neighbour pointers are at another "
                             f"recording or frame than their sample (first: row {nbr[i]} at recording "
                             f"{tr.recording[nbr[i]]}, frame {tr.frame[nbr[i]]} for a sample at recording "
                             f"{tr.recording[ego[i]]}, frame {tr.frame[ego[i]]})")


def usable_neighbour(cand, ego, tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """True where row `cand` has a full history and, under context_vehicles "same-split", is in the
    split of row `ego` (broadcasts)."""
    full_history = cand - tr.start[cand] >= protocol.hist_frames
    if protocol.context_vehicles == "all":
        return full_history
    return (tr.split[cand] == tr.split[ego]) & full_history


def eligible_neighbours(grid, rows, tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """Blank out neighbours from another split or without a full history at t."""
    present = grid >= 0
    safe = np.where(present, grid, 0)
    ok = present & usable_neighbour(safe, rows[:, None], tr, protocol)
    return np.where(ok, grid, -1)


def first_of_groups(*keys) -> np.ndarray:
    """Boolean mask of the first element of each run of equal `keys` tuples (arrays already sorted)."""
    change = np.zeros(len(keys[0]), bool)
    change[:1] = True
    for k in keys:
        change[1:] |= k[1:] != k[:-1]
    return change


def nearest_neighbours(rows, tr: TrackArrays, heading: np.ndarray, protocol: Protocol) -> np.ndarray:
    """(S, G) row pointer of the nearest-k neighbour in each slot at the sample's frame, or -1.

    heading (S,) radians of the egos (used when the frame is "ego-heading"); rules in the module
    docstring. Vehicles of any lane count; the search reuses the lane-grid one with one lane.
    """
    radius = protocol.neighbour_radius_m
    one_lane = dataclasses.replace(tr, lane=np.zeros_like(tr.lane))
    search = _NeighbourSearch(one_lane, protocol.replace(grid_range_m=radius))
    grid = np.full((len(rows), protocol.num_neighbours), -1, np.int64)
    ego_of_row = np.empty(len(tr.frame), np.int64)
    for chunk_start in range(0, len(rows), _CHUNK):
        chunk = np.arange(chunk_start, min(chunk_start + _CHUNK, len(rows)))
        ego_of_row[rows[chunk]] = chunk
        ego_row, cand = search.candidates(rows[chunk], 0)
        ego = ego_of_row[ego_row]
        offset = tr.pos[cand] - tr.pos[ego_row]
        dist = np.hypot(offset[:, 0], offset[:, 1])
        keep = (cand != ego_row) & (dist < radius) & usable_neighbour(cand, ego_row, tr, protocol)
        ego, cand, offset, dist = ego[keep], cand[keep], offset[keep], dist[keep]
        # the neighbour_k nearest per ego (ties: lower vehicle id)
        order = np.lexsort((tr.vehicle[cand], dist, ego))
        ego, cand, offset, dist = ego[order], cand[order], offset[order], dist[order]
        first = np.flatnonzero(first_of_groups(ego))
        rank = np.arange(len(ego)) - np.repeat(first, np.diff(np.r_[first, len(ego)]))
        near = rank < protocol.neighbour_k
        ego, cand, offset = ego[near], cand[near], offset[near]
        if protocol.frame == "ego-heading":
            offset = to_heading_frame(offset, heading[ego])
        slot = neighbour_slots(offset, protocol)
        # still sorted by (ego, distance, id): a stable sort by (ego, slot) keeps the nearest first
        order = np.lexsort((slot, ego))
        ego, slot, cand = ego[order], slot[order], cand[order]
        win = first_of_groups(ego, slot)
        grid[ego[win], slot[win]] = cand[win]
    check_same_frame(grid, rows, tr)
    return grid


def neighbour_slots(offset: np.ndarray, protocol: Protocol) -> np.ndarray:
    """Grid slot (N,) int64 of nearest-k offsets (N, 2) = (dx lateral, dy longitudinal) metres."""
    half_band, radius = protocol.neighbour_band_m / 2, protocol.neighbour_radius_m
    column = np.where(offset[:, 0] < -half_band, 0, np.where(offset[:, 0] > half_band, 2, 1))
    cell = matlab_round(np.round((offset[:, 1] + radius) / protocol.neighbour_cell_m, 6)).astype(np.int64)
    return column * protocol.grid_cells + cell


LAYOUTS, FRAMES = ("lane-grid", "nearest-k"), ("road", "ego-heading")
LAT_RULES, LON_RULES = ("lane-window", "heading-change"), ("speed-ratio", "path-speed-ratio")
SUBSET_RULES = ("hasan-last-future-lane", "lateral-label")
CONTEXT_VEHICLES = ("same-split", "all")


def check_rules(protocol: Protocol) -> None:
    """BenchError naming the first protocol rule this windowing does not implement."""
    for name, valid in (("neighbour_layout", LAYOUTS), ("frame", FRAMES), ("lat_rule", LAT_RULES),
                        ("lon_rule", LON_RULES), ("subset_rule", SUBSET_RULES),
                        ("context_vehicles", CONTEXT_VEHICLES)):
        if getattr(protocol, name) not in valid:
            raise BenchError(f"protocol {protocol.name}: {name} '{getattr(protocol, name)}' is not one of "
                             f"{', '.join(valid)}")
    if protocol.neighbour_layout == "nearest-k":
        if not 0 < protocol.neighbour_k <= protocol.num_neighbours:
            raise BenchError(f"protocol {protocol.name}: neighbour_k {protocol.neighbour_k} must be in "
                             f"1..{protocol.num_neighbours} (the grid's slots)")
        if protocol.neighbour_radius_m <= 0 or protocol.neighbour_band_m <= 0 or protocol.grid_cells < 2:
            raise BenchError(f"protocol {protocol.name}: neighbour_radius_m, neighbour_band_m must be > 0 "
                             "and grid_cells >= 2")
    if protocol.heading_frames < 1 or protocol.heading_min_travel_m <= 0:
        raise BenchError(f"protocol {protocol.name}: heading_frames must be >= 1 and "
                         "heading_min_travel_m > 0")


def build_index(data: TrackData, protocol: Protocol, progress: bool = False):
    """(TrackArrays, SampleIndex) for every sample of every split."""
    from tqdm import tqdm

    check_rules(protocol)
    steps = tqdm(total=4, desc="indexing", disable=not progress)
    tr = build_track_arrays(data, protocol)
    check_frames_step_by_one(tr)
    rows = sample_rows(tr, protocol)
    needs_heading = protocol.frame == "ego-heading" or protocol.lat_rule == "heading-change"
    needs_path = needs_heading or protocol.lon_rule == "path-speed-ratio"
    travelled = path_length(tr) if needs_path else None
    heading = row_headings(tr, travelled, protocol) if needs_heading else None
    steps.update()
    lat, lon, subset = maneuver_labels(data, rows, tr, travelled, heading, protocol)
    steps.update()
    sample_heading = heading[rows] if heading is not None else np.full(len(rows) if needs_heading else 0, np.nan)
    del travelled, heading                  # per-row temporaries: freed before the neighbour search
    if protocol.neighbour_layout == "nearest-k":
        if not needs_heading:
            sample_heading = np.full(len(rows), np.nan)
        grid = nearest_neighbours(rows, tr, sample_heading, protocol)
        steps.update()
        grid = eligible_neighbours(grid, rows, tr, protocol)
    else:                                   # eligibility applied chunk by chunk inside
        grid = neighbour_grid(rows, tr, protocol, eligible=True)
        steps.update()
    steps.update()
    steps.close()
    if protocol.frame != "ego-heading":
        sample_heading = np.zeros(0)
    return tr, SampleIndex(rows, tr.split[rows], lat, lon, subset, grid, sample_heading)


def maneuver_labels(data: TrackData, rows, tr: TrackArrays, travelled, heading, protocol: Protocol):
    """(lat, lon, subset) (S,) int8 each, by the protocol's lat_rule, lon_rule and subset_rule."""
    if protocol.lat_rule == "heading-change":
        lat = turn_labels(rows, tr, cumulative_turn(tr, heading), protocol)
    else:
        lat = lateral_labels(rows, tr, protocol)
    along = travelled if protocol.lon_rule == "path-speed-ratio" else None
    lon = longitudinal_labels(rows, tr, protocol, along)
    if protocol.subset_rule == "lateral-label":
        return lat, lon, subsets_from_lateral(lat)
    locations = np.array([data.location_of(r) for r in np.unique(tr.recording)], dtype=object)
    return lat, lon, maneuver_subsets(rows, tr, locations, protocol)


LANE_CENTRE_BIN_M = 10.0     # longitudinal bin of the lane-centre table
LANE_CENTRE_MIN_ROWS = 5     # training rows a bin needs for its own median


@dataclass
class LaneCentres:
    """Lateral position of every lane's centre along the road, per recording, from the traffic.

    The centre of lane l at longitudinal y is the median x of the training split's rows in lane l
    (after the protocol's lane collapse) within the LANE_CENTRE_BIN_M bin holding y. A bin with
    fewer than LANE_CENTRE_MIN_ROWS rows is interpolated linearly along y between the lane's
    populated bins, and beyond its first (last) populated bin takes that bin's centre. A lane of
    the recording (1 .. its highest lane number in the table) with no populated bin is placed
    linearly in the lane number from the lanes known at that bin (interpolated between them,
    extrapolated beyond them at their mean lane width); with fewer than two known lanes it stays
    unknown (NaN), as does every lane above the recording's highest. Only training rows' positions
    are used, so no evaluated vehicle shapes the road geometry. Rows without lane information
    (lane 0) are ignored.

    recordings (N,) int64 sorted; y0 (N,) metres, start of bin 0 per recording;
    x (N, L, Y) float64 metres, NaN where unknown; L = highest lane number, lane l at index l-1.
    """

    recordings: np.ndarray
    y0: np.ndarray
    x: np.ndarray

    @property
    def num_lanes(self) -> int:
        return self.x.shape[1]

    def at(self, recording: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(B, L) centre x of every lane at (recording, y) of B points; NaN where unknown."""
        rec = np.searchsorted(self.recordings, recording)
        known = (rec < len(self.recordings)) & (self.recordings[np.minimum(rec, len(self.recordings) - 1)]
                                                == recording)
        rec = np.minimum(rec, len(self.recordings) - 1)
        out = np.full((len(y), self.num_lanes), np.nan)
        if self.x.size == 0:
            return out
        b = np.floor((y - self.y0[rec]) / LANE_CENTRE_BIN_M).astype(np.int64)
        inside = known & (b >= 0) & (b < self.x.shape[2])
        out[inside] = self.x[rec[inside], :, b[inside]]
        return out


def lane_centres(tr: TrackArrays) -> LaneCentres:
    """The LaneCentres of a track table (see LaneCentres)."""
    recordings = np.unique(tr.recording)
    lanes = int(tr.lane.max()) if len(tr.lane) else 0
    rec = np.searchsorted(recordings, tr.recording)
    starts = np.searchsorted(tr.recording, recordings)          # rows are sorted by recording
    y0 = np.minimum.reduceat(tr.pos[:, 1], starts) if len(recordings) else np.zeros(0)
    b = np.floor((tr.pos[:, 1] - y0[rec]) / LANE_CENTRE_BIN_M).astype(np.int64)
    bins = int(b.max()) + 1 if len(b) else 0
    x = np.full((len(recordings), lanes, bins), np.nan)
    use = (tr.split == 0) & (tr.lane > 0)
    if lanes == 0 or not use.any():
        return LaneCentres(recordings, y0, x)
    cell = (rec[use] * lanes + tr.lane[use] - 1) * bins + b[use]
    order = np.lexsort((tr.pos[use, 0], cell))
    cell, xs = cell[order], tr.pos[use, 0][order]
    first = np.flatnonzero(first_of_groups(cell))
    count = np.diff(np.r_[first, len(cell)])
    mid_lo, mid_hi = first + (count - 1) // 2, first + count // 2
    median = 0.5 * (xs[mid_lo] + xs[mid_hi])
    enough = count >= LANE_CENTRE_MIN_ROWS
    flat = x.reshape(-1)
    flat[cell[first][enough]] = median[enough]
    grid = np.arange(bins)
    for r in range(len(recordings)):
        for lane in range(lanes):
            row = x[r, lane]
            good = np.flatnonzero(np.isfinite(row))
            if len(good):
                row[:] = np.interp(grid, good, row[good])
    # lanes of a recording without training traffic: linear in the lane number from the others
    top = np.maximum.reduceat(tr.lane, starts)
    for r in range(len(recordings)):
        block = x[r, :top[r]]
        for column in np.flatnonzero(np.isnan(block).any(0)):
            known = np.flatnonzero(np.isfinite(block[:, column]))
            if len(known) < 2:
                continue
            values = block[known, column]
            width = (values[-1] - values[0]) / (known[-1] - known[0])
            lane = np.arange(len(block))
            filled = np.interp(lane, known, values)
            filled = np.where(lane < known[0], values[0] + (lane - known[0]) * width, filled)
            block[:, column] = np.where(lane > known[-1], values[-1] + (lane - known[-1]) * width, filled)
    return LaneCentres(recordings, y0, x)


class WindowedSplit(SampleSet):
    """The samples of one split, gathering batches from the shared arrays."""

    def __init__(self, tracks: TrackArrays, index: SampleIndex, positions: np.ndarray, protocol: Protocol,
                 row_features: dict | None = None, lanes: LaneCentres | None = None):
        self.tracks, self.index, self.positions, self.protocol = tracks, index, positions, protocol
        self.row_features = dict(row_features or {})
        self._lanes = lanes
        ds = protocol.downsample
        self.hist_offsets = np.arange(-protocol.hist_frames, 1, ds)
        self.fut_offsets = np.arange(ds, protocol.fut_frames + 1, ds)

    def with_row_features(self, features: dict) -> WindowedSplit:
        """The same samples, whose batches also carry `features` {name: (R, C) per-row array}."""
        for name, values in features.items():
            if values.ndim != 2 or len(values) != len(self.tracks.frame):
                raise BenchError(f"row features '{name}' have shape {values.shape}; expected "
                                 f"({len(self.tracks.frame)}, C), one row per track-table row")
        return WindowedSplit(self.tracks, self.index, self.positions, self.protocol,
                             {**self.row_features, **features}, self.lanes)

    @property
    def lanes(self) -> LaneCentres:
        """The lane-centre table of the track table (built on first use; split_sets shares one)."""
        if self._lanes is None:
            self._lanes = lane_centres(self.tracks)
        return self._lanes

    def gather_lane_centres(self, rows: np.ndarray) -> np.ndarray:
        """(B, L) float32 lateral offset from the ego at t to each lane's centre at the ego's y
        (lane l at index l-1), NaN where unknown and everywhere in the ego-heading frame."""
        tr, lanes = self.tracks, self.lanes
        if self.protocol.frame == "ego-heading":
            return np.full((len(rows), lanes.num_lanes), np.nan, np.float32)
        centre = lanes.at(tr.recording[rows], tr.pos[rows, 1])
        return (centre - tr.pos[rows, 0][:, None]).astype(np.float32)

    def gather_row_features(self, rows: np.ndarray, nbr: np.ndarray) -> dict:
        """{name: (B, 1+G, H, C) float32} of the ego rows (B,) and neighbour rows (B, G) (-1 = none)
        over the history offsets; zeros for empty neighbour slots."""
        vehicles = np.concatenate([rows[:, None], nbr], 1)                       # (B, 1+G)
        present = vehicles >= 0
        history = vehicles[present][:, None] + self.hist_offsets                 # (P, H)
        out = {}
        for name, values in self.row_features.items():
            block = np.zeros(vehicles.shape + (len(self.hist_offsets), values.shape[1]), np.float32)
            block[present] = values[history]
            out[name] = block
        return out

    def __len__(self) -> int:
        return len(self.positions)

    def gather(self, indices) -> Batch:
        idx = np.asarray(indices, np.int64)
        s = self.positions[idx]
        tr, ix = self.tracks, self.index
        rows = ix.row[s]
        ref = tr.pos[rows]                                               # (B, 2)
        hist = tr.pos[rows[:, None] + self.hist_offsets] - ref[:, None]
        fut_rows = rows[:, None] + self.fut_offsets
        fut_mask = fut_rows <= tr.end[rows][:, None]
        fut = tr.pos[np.minimum(fut_rows, tr.end[rows][:, None])] - ref[:, None]
        fut[~fut_mask] = 0.0
        nbr = ix.nbr_rows[s]
        nbr_mask = nbr >= 0
        nbrs = np.zeros(nbr.shape + (len(self.hist_offsets), 2), np.float32)
        b, g = np.nonzero(nbr_mask)
        nbrs[b, g] = tr.pos[nbr[b, g][:, None] + self.hist_offsets] - ref[b][:, None]
        if self.protocol.frame == "ego-heading":
            hist, fut, nbrs = self.rotated(s, hist, fut, nbrs)
        ids = np.stack([tr.recording[rows], tr.vehicle[rows], tr.frame[rows]], 1)
        return Batch(hist.astype(np.float32), fut.astype(np.float32), fut_mask, nbrs, nbr_mask,
                     ix.lat[s].astype(np.int64), ix.lon[s].astype(np.int64), ix.subset[s], ids, idx,
                     row_features=self.gather_row_features(rows, nbr) if self.row_features else {},
                     lane_centres=self.gather_lane_centres(rows))

    def rotated(self, samples, hist, fut, nbrs):
        """hist (B, H, 2), fut (B, T, 2), nbrs (B, G, H, 2) in each ego's heading frame at t."""
        heading = self.index.heading
        if len(heading) != len(self.index.row):
            raise BenchError(f"protocol {self.protocol.name} asks for the ego-heading frame, but this sample "
                             "index has no headings (it was not built by benchmark.windowing.build_index)")
        h = np.asarray(heading[samples])
        return (to_heading_frame(hist, h[:, None]), to_heading_frame(fut, h[:, None]),
                to_heading_frame(nbrs, h[:, None, None]).astype(np.float32))


def split_sets(tracks: TrackArrays, index: SampleIndex, protocol: Protocol) -> dict:
    """{'train' | 'val' | 'test': WindowedSplit}; the train split keeps every
    `protocol.train_stride`-th window (frame % train_stride == 0), the test split every
    `protocol.test_stride`-th. The splits share one lane-centre table."""
    lanes = lane_centres(tracks)
    sets = {}
    for code, name in enumerate(SPLITS):
        positions = np.flatnonzero(index.split == code)
        stride = {"train": protocol.train_stride, "test": protocol.test_stride}.get(name, 1)
        if stride > 1:
            positions = positions[tracks.frame[index.row[positions]] % stride == 0]
        sets[name] = WindowedSplit(tracks, index, positions, protocol, lanes=lanes)
    return sets
