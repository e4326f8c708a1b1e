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
- a neighbour counts only if it is in the ego's split and has a full history at that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from benchmark.contracts import Batch, SampleSet
from benchmark.data.base import TrackData
from benchmark.protocol import Protocol

SPLITS = ("train", "val", "test")
_CHUNK = 200_000  # samples per neighbour-search chunk: bounds the candidate-pair memory


def matlab_round(values):
    """Round halves away from zero (MATLAB `round`), unlike numpy's round-half-to-even."""
    values = np.asarray(values, dtype=np.float64)
    return np.sign(values) * np.floor(np.abs(values) + 0.5)


@dataclass
class TrackArrays:
    """Per raw row (sorted by recording, vehicle, frame). R = number of rows.

    pos (R, 2) float64 m (x lateral, y longitudinal); recording, vehicle, frame (R,) int64;
    lane (R,) int64 after the protocol's lane collapse; start, end (R,) int64 = first and last row
    of the row's track; split (R,) int8 (0 train, 1 val, 2 test).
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
    """Per sample (S samples). row (S,) int64 pointer into TrackArrays; split (S,) int8;
    lat, lon (S,) int8 0-based labels; subset (S,) int8 (keep, merge, left, right);
    nbr_rows (S, G) int64 row pointer of each grid neighbour at t, or -1."""

    row: np.ndarray
    split: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    subset: np.ndarray
    nbr_rows: np.ndarray


def track_bounds(recording: np.ndarray, vehicle: np.ndarray):
    """First and last row of each row's track, (R,) each, for rows sorted by track."""
    n = len(recording)
    new = np.r_[True, (recording[1:] != recording[:-1]) | (vehicle[1:] != vehicle[:-1])]
    starts = np.flatnonzero(new)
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


def split_by_vehicle_id(recording, vehicle, protocol: Protocol) -> np.ndarray:
    """0 train / 1 val / 2 test: id <= round(f1 * max id) of its recording, <= round(f2 * max)."""
    split = np.zeros(len(recording), np.int8)
    f1, f2 = protocol.split_fractions
    for rec in np.unique(recording):
        rows = recording == rec
        top = vehicle[rows].max()
        ul1, ul2 = matlab_round(f1 * top), matlab_round(f2 * top)
        ids = vehicle[rows]
        split[rows] = np.where(ids <= ul1, 0, np.where(ids <= ul2, 1, 2))
    return split


def build_track_arrays(data: TrackData, protocol: Protocol) -> TrackArrays:
    t = data.tracks
    recording = t["recording"].to_numpy(np.int64)
    vehicle = t["vehicle_id"].to_numpy(np.int64)
    locations = np.array([data.location_of(r) for r in np.unique(recording)], dtype=object)
    loc_of_row = locations[np.searchsorted(np.unique(recording), recording)]
    start, end = track_bounds(recording, vehicle)
    return TrackArrays(
        pos=np.stack([t["x"].to_numpy(np.float64), t["y"].to_numpy(np.float64)], 1),
        recording=recording, vehicle=vehicle, frame=t["frame"].to_numpy(np.int64),
        lane=collapse_lanes(t["lane"].to_numpy(np.int64), loc_of_row, protocol),
        start=start, end=end,
        split=split_by_vehicle_id(recording, vehicle, protocol),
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


def longitudinal_labels(rows, tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """0 normal, 1 brake, 2 accelerate (only if accel_ratio > 0), from vFut / vHist, (S,) int8.

    Division follows IEEE semantics like the reference: 0/0 is NaN (normal), x/0 is +-inf.
    """
    ub = np.minimum(tr.end[rows], rows + protocol.lon_future)
    lb = np.maximum(tr.start[rows], rows - protocol.lon_past)
    y = tr.pos[:, 1]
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


def sample_rows(tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """Rows that are samples: the track's (min_past_rows+1)-th frame <= t < last frame - m."""
    rows = np.arange(len(tr.frame))
    long_enough = tr.end - tr.start >= protocol.min_past_rows
    past_row = np.minimum(tr.start + protocol.min_past_rows, tr.end)
    ok = long_enough & (tr.frame[past_row] <= tr.frame)
    ok &= tr.frame[tr.end] > tr.frame + protocol.min_future_frames
    return rows[ok]


def _ragged_arange(starts, counts):
    """Concatenation of arange(s, s + c) for each (s, c), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offsets = np.repeat(np.cumsum(counts) - counts, counts)
    return np.repeat(starts, counts) + (np.arange(total) - offsets)


class _NeighbourSearch:
    """Rows sorted by (recording, frame, lane, y), searchable by a combined float key."""

    def __init__(self, tr: TrackArrays, protocol: Protocol):
        self.tr, self.protocol = tr, protocol
        pair = tr.recording * (tr.frame.max() + 1) + tr.frame
        _, self.rf = np.unique(pair, return_inverse=True)
        self.lanes = int(tr.lane.max()) + 3                   # room for lane - 1 and lane + 1
        y = tr.pos[:, 1]
        self.y0 = y.min()
        self.width = float(y.max() - self.y0) + 2 * protocol.grid_range_m + 1.0
        code = self.rf * self.lanes + (tr.lane + 1)
        self.order = np.lexsort((y, code))
        self.keys = code[self.order] * self.width + (y[self.order] - self.y0)

    def candidates(self, rows, lane_offset):
        """(ego row, candidate row) pairs in lane + offset at the same frame, |dy| within range+eps."""
        tr, r = self.tr, self.protocol.grid_range_m
        code = self.rf[rows] * self.lanes + (tr.lane[rows] + 1 + lane_offset)
        centre = code * self.width + (tr.pos[rows, 1] - self.y0)
        lo = np.searchsorted(self.keys, centre - r - 1e-6, "left")
        hi = np.searchsorted(self.keys, centre + r + 1e-6, "right")
        counts = hi - lo
        ego = np.repeat(rows, counts)
        return ego, self.order[_ragged_arange(lo, counts)]


def neighbour_grid(rows, tr: TrackArrays, protocol: Protocol, search=None) -> np.ndarray:
    """(S, G) row pointer of the neighbour in each grid cell at the sample's frame, or -1."""
    search = search or _NeighbourSearch(tr, protocol)
    cells, r, c = protocol.grid_cells, protocol.grid_range_m, protocol.grid_cell_m
    grid = np.full((len(rows), protocol.num_neighbors), -1, np.int64)
    position = np.empty(len(tr.frame), np.int64)
    for chunk_start in range(0, len(rows), _CHUNK):
        chunk = rows[chunk_start:chunk_start + _CHUNK]
        position[chunk] = np.arange(chunk_start, chunk_start + len(chunk))
        slots, egos, cands = [], [], []
        for column, offset in enumerate((-1, 0, 1)):
            ego, cand = search.candidates(chunk, offset)
            dy = tr.pos[cand, 1] - tr.pos[ego, 1]
            keep = np.abs(dy) < r - 1e-9
            if offset == 0:
                keep &= dy != 0                                 # the reference skips y == 0
            ego, cand, dy = ego[keep], cand[keep], dy[keep]
            # snap to 1e-6 cells first: (dy + r) / c carries float noise from the ft -> m conversion
            cell = matlab_round(np.round((dy + r) / c, 6)).astype(np.int64)
            slots.append(column * cells + cell)
            egos.append(ego)
            cands.append(cand)
        slot, ego, cand = np.concatenate(slots), np.concatenate(egos), np.concatenate(cands)
        if len(ego) == 0:
            continue
        # one vehicle per cell: the highest vehicle id wins, as the last write in the reference
        order = np.lexsort((tr.vehicle[cand], slot, ego))
        ego, slot, cand = ego[order], slot[order], cand[order]
        last = np.r_[(ego[1:] != ego[:-1]) | (slot[1:] != slot[:-1]), True]
        grid[position[ego[last]], slot[last]] = cand[last]
    return grid


def eligible_neighbours(grid, rows, tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """Blank out neighbours from another split or without a full history at t."""
    present = grid >= 0
    safe = np.where(present, grid, 0)
    ok = present & (tr.split[safe] == tr.split[rows][:, None])
    ok &= safe - tr.start[safe] >= protocol.hist_frames
    return np.where(ok, grid, -1)


def build_index(data: TrackData, protocol: Protocol, progress: bool = False):
    """(TrackArrays, SampleIndex) for every sample of every split."""
    from tqdm import tqdm

    steps = tqdm(total=4, desc="indexing", disable=not progress)
    tr = build_track_arrays(data, protocol)
    rows = sample_rows(tr, protocol)
    steps.update()
    locations = np.array([data.location_of(r) for r in np.unique(tr.recording)], dtype=object)
    lat, lon = lateral_labels(rows, tr, protocol), longitudinal_labels(rows, tr, protocol)
    subset = maneuver_subsets(rows, tr, locations, protocol)
    steps.update()
    grid = neighbour_grid(rows, tr, protocol)
    steps.update()
    grid = eligible_neighbours(grid, rows, tr, protocol)
    steps.update()
    steps.close()
    return tr, SampleIndex(rows, tr.split[rows], lat, lon, subset, grid)


class WindowedSplit(SampleSet):
    """The samples of one split, gathering batches from the shared arrays."""

    def __init__(self, tracks: TrackArrays, index: SampleIndex, positions: np.ndarray, protocol: Protocol):
        self.tracks, self.index, self.positions, self.protocol = tracks, index, positions, protocol
        ds = protocol.downsample
        self.hist_offsets = np.arange(-protocol.hist_frames, 1, ds)
        self.fut_offsets = np.arange(ds, protocol.fut_frames + 1, ds)

    def __len__(self) -> int:
        return len(self.positions)

    def subset(self, keep: np.ndarray) -> WindowedSplit:
        """The same split restricted to positions `keep` (e.g. a training fraction)."""
        return WindowedSplit(self.tracks, self.index, self.positions[keep], self.protocol)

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
        ids = np.stack([tr.recording[rows], tr.vehicle[rows], tr.frame[rows]], 1)
        return Batch(hist.astype(np.float32), fut.astype(np.float32), fut_mask, nbrs, nbr_mask,
                     ix.lat[s].astype(np.int64), ix.lon[s].astype(np.int64), ix.subset[s], ids, idx)


def split_sets(tracks: TrackArrays, index: SampleIndex, protocol: Protocol) -> dict:
    """{'train' | 'val' | 'test': WindowedSplit}."""
    return {name: WindowedSplit(tracks, index, np.flatnonzero(index.split == code), protocol)
            for code, name in enumerate(SPLITS)}
