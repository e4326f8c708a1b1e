"""The community's pre-windowed NGSIM `.mat` files: import (`ngsim-mat`) and export (CS-LSTM layout).

A directory holds `TrainSet.mat`, `ValSet.mat`, `TestSet.mat`, each with two variables:

- `traj` (N, C): one row per sample, ids 1-based, positions in feet.
- `tracks` cell array {dsId, vehId}: a (K, T) array per vehicle of that split (empty elsewhere),
  rows [frame; Local_X; Local_Y; ...] in feet.

Two column layouts are recognised by the number of `traj` columns (1-based, as MATLAB writes them):

- CS-LSTM, 47 columns (Deo & Trivedi, `preprocess_data.m`): 1 dsId, 2 vehId, 3 frame, 4 Local_X,
  5 Local_Y, 6 lane (US-101 lanes >= 6 collapsed to 6), 7 lateral (1 keep, 2 left, 3 right),
  8 longitudinal (1 normal, 2 brake), 9-47 the vehicle id in each of the 39 grid cells (0 empty).
  `tracks` cells are 3 x T [frame; X; Y].
- STDAN / HLTP, 50 columns, as documented in the header comments of the public loaders derived from
  STDAN (`NgsimDataset`, reading `traj[:, 9]`, `traj[:, 10]` and `traj[:, 11:]` 0-based): 1 dsId,
  2 vehId, 3 frame, 4 Local_X, 5 Local_Y, 6 velocity, 7 acceleration, 8 lane, 9 class,
  10 lateral, 11 longitudinal (three classes: 3 = accelerate), 12-50 grid vehicle ids. `tracks`
  cells are 7 x T [frame; X; Y; velocity; acceleration; lane; class].

MATLAB v5/v7 files are read with scipy, v7.3 files (HDF5 with a 512-byte MATLAB header) with h5py,
chosen per file by the HDF5 signature. The files' own splits, maneuver labels and neighbour grids
are used as given, so the adapter demands a protocol whose split and label rules say `from-file`.
Feet become metres in this module only (`FT`), in both directions.

What the import has to reconstruct, and how:

- a neighbour is kept when it has a point at the sample's frame in the SAME file's tracks with at
  least `hist_frames` rows before it, as the reference loader's `getHistory` demands 16 points;
- the keep / merge / left / right subsets (Hasan et al.) need a lane per track row. STDAN tracks
  hold it; CS-LSTM tracks do not, so each row takes the lane of its own `traj` row, and the rows
  without one (a track's first 30 rows and last two) take the lane of the nearest sample row of the
  same track. A lane change within a track's last two rows (0.2 s) is therefore not seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmark.data.base import DatasetAdapter, TrackData, require_dir
from benchmark.data.ngsim import LANES
from benchmark.data.schema import FLOAT_RANGES, INT_LIMIT, MAX_LANES
from benchmark.data.textfile import check_readable
from benchmark.errors import BadInput, BenchError, require
from benchmark.files import atomic_write
from benchmark.protocol import Protocol
from benchmark.units import FT
from benchmark.windowing import (
    SPLITS,
    SampleIndex,
    TrackArrays,
    build_track_arrays,
    check_frames_step_by_one,
    check_same_frame,
    collapse_lanes,
    lateral_labels,
    longitudinal_labels,
    maneuver_subsets,
    neighbour_grid,
    sample_rows,
)

SPLIT_FILES = ("TrainSet.mat", "ValSet.mat", "TestSet.mat")     # in SPLITS order
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
# the CS-LSTM pipeline numbers the six NGSIM files 1-3 US-101, 4-6 I-80
CSLSTM_LOCATIONS = {1: "us-101", 2: "us-101", 3: "us-101", 4: "i-80", 5: "i-80", 6: "i-80"}
FROM_FILE_RULES = ("split_rule", "lat_rule", "lon_rule")
_LOOKUP_CHUNK = 200_000      # samples per neighbour look-up chunk: bounds the (chunk, 39) key memory


@dataclass(frozen=True)
class Layout:
    """0-based `traj` column indices of one file layout; `track_lane` = lane row of a track cell."""

    name: str
    columns: int
    lane: int
    lat: int
    lon: int
    grid: int
    track_rows: int
    track_lane: int | None


CSLSTM = Layout("cs-lstm", 47, lane=5, lat=6, lon=7, grid=8, track_rows=3, track_lane=None)
STDAN = Layout("stdan", 50, lane=7, lat=9, lon=10, grid=11, track_rows=7, track_lane=5)
LAYOUTS = {layout.columns: layout for layout in (CSLSTM, STDAN)}


@dataclass
class MatSplit:
    """One split file. traj (N, C) float64; cells [(dsId, vehId, (K, T) float64 array)] non-empty."""

    path: Path
    traj: np.ndarray
    cells: list


# ---------------------------------------------------------------- reading


def is_hdf5(path: Path) -> bool:
    """True for a MATLAB v7.3 file: the HDF5 signature at byte 0 or after the 512-byte header."""
    check_readable(path)
    with open(path, "rb") as fh:
        head = fh.read(520)
    return head[:8] == HDF5_SIGNATURE or head[512:520] == HDF5_SIGNATURE


def numeric_matrix(values, path: Path, what: str) -> np.ndarray:
    """`values` as float64, or BadInput when MATLAB stored something else (text, a cell, a struct)."""
    array = np.asarray(values)
    if array.dtype.kind not in "biuf":
        raise BadInput(path, f"{what} is not a numeric matrix (found MATLAB data of type {array.dtype}); "
                       "expected numbers")
    return array.astype(np.float64)


def _cells_of(grid: np.ndarray, path: Path) -> list:
    """[(dsId, vehId, array)] for the non-empty cells of a (n_ds, n_veh) object array."""
    out = []
    for (ds, veh), value in np.ndenumerate(grid):
        value = np.asarray(value)
        if value.size:
            out.append((ds + 1, veh + 1, numeric_matrix(value, path, f"tracks{{{ds + 1},{veh + 1}}}")))
    return out


def read_v5(path: Path) -> MatSplit:
    import scipy.io

    try:
        content = scipy.io.loadmat(path, variable_names=["traj", "tracks"])
    except Exception as exc:  # scipy raises several types for a damaged or foreign file
        raise BadInput(path, f"not a readable MATLAB file: {exc}") from None
    traj, tracks = _require(path, content)
    if tracks.dtype != object:
        raise BadInput(path, "'tracks' is not a cell array", column="tracks")
    return MatSplit(path, numeric_matrix(traj, path, "'traj'"), _cells_of(tracks, path))


def read_v73(path: Path) -> MatSplit:
    """HDF5 stores MATLAB arrays transposed; a cell array is a dataset of object references."""
    h5py = require("h5py", "mat", "reading MATLAB v7.3 (HDF5) files")
    try:
        with h5py.File(path, "r") as f:
            return _read_hdf5(f, path)
    except (OSError, KeyError, TypeError, ValueError, AttributeError) as exc:
        # h5py raises these for a damaged file, a fake signature or an unexpected structure
        raise BadInput(path, f"not a readable MATLAB v7.3 (HDF5) file: {exc}") from None


def _read_hdf5(f, path: Path) -> MatSplit:
    import h5py

    traj, tracks = _require(path, f)
    if not isinstance(traj, h5py.Dataset) or not isinstance(tracks, h5py.Dataset):
        raise BadInput(path, "'traj' and 'tracks' must be MATLAB variables (HDF5 datasets), not groups")
    if traj.attrs.get("MATLAB_empty", 0):              # an empty array stores its dims instead
        traj_values = np.zeros(tuple(int(d) for d in traj[()]))
    else:
        traj_values = numeric_matrix(traj[()], path, "'traj'").T
    refs = tracks[()].T
    if refs.dtype != object:
        raise BadInput(path, "'tracks' is not a cell array of references", column="tracks")
    cells = []
    for (ds, veh), ref in np.ndenumerate(refs):
        item = f[ref]
        if item.attrs.get("MATLAB_empty", 0) or item.size == 0:
            continue
        cells.append((ds + 1, veh + 1, numeric_matrix(item[()], path, f"tracks{{{ds + 1},{veh + 1}}}").T))
    return MatSplit(path, traj_values, cells)


def _require(path, content):
    missing = [name for name in ("traj", "tracks") if name not in content]
    if missing:
        raise BadInput(path, f"missing variable(s) {missing}; expected 'traj' and 'tracks'")
    return content["traj"], content["tracks"]


def read_split(path: Path) -> MatSplit:
    """One split file, v7.3 (h5py) or older (scipy) as its signature says."""
    split = read_v73(path) if is_hdf5(path) else read_v5(path)
    if split.traj.ndim != 2:
        raise BadInput(path, f"'traj' has shape {split.traj.shape}; expected a 2-D matrix", column="traj")
    return split


def layout_of(splits: list[MatSplit]) -> Layout:
    """The one layout shared by the three files, from their `traj` column counts."""
    found = {}
    for split in splits:
        columns = split.traj.shape[1]
        if columns not in LAYOUTS:
            raise BadInput(split.path, f"'traj' has {columns} columns; expected 47 (CS-LSTM) or 50 "
                           "(STDAN / HLTP)", column="traj")
        found[split.path.name] = LAYOUTS[columns]
    if len(set(found.values())) > 1:
        described = ", ".join(f"{name} {layout.name}" for name, layout in found.items())
        raise BadInput(splits[0].path.parent, f"the split files mix layouts: {described}")
    return next(iter(found.values()))


# ---------------------------------------------------------------- building the index


def _integers(values, path, what, low=-INT_LIMIT, high=INT_LIMIT, first_column=None) -> np.ndarray:
    """`traj` columns (N,) or (N, C) -> int64, or BadInput naming the traj row (and column, when
    `first_column` gives the 1-based column of values[:, 0]) of the first value that is not a
    whole number within low..high."""
    rounded = np.rint(values)
    finite = np.isfinite(values)
    bad = np.flatnonzero(~finite | (rounded != values) | (np.where(finite, values, 0) < low)
                         | (np.where(finite, values, 0) > high))
    if bad.size:
        row, col = np.unravel_index(bad[0], values.shape) if values.ndim == 2 else (bad[0], 0)
        column = f", column {first_column + col}" if first_column is not None else ""
        raise BadInput(path, f"traj row {row + 1}{column}: {what} must be whole numbers in {low}..{high}; "
                       f"found {values.flat[bad[0]]:g} ({bad.size} such values)")
    return rounded.astype(np.int64)


@dataclass
class _Rows:
    """Concatenated track rows of every split, ordered by (split, dsId, vehId, frame)."""

    split: np.ndarray
    recording: np.ndarray
    vehicle: np.ndarray
    frame: np.ndarray
    pos: np.ndarray          # (R, 2) metres
    lane: np.ndarray         # (R,) 0 where unknown
    start: np.ndarray
    end: np.ndarray


def concatenate_tracks(splits: list[MatSplit], layout: Layout) -> _Rows:
    """Every split's track cells as one row table (feet -> metres), each cell one track, checked
    (check_track_values): whole frames stepping by 1, finite plausible positions, whole lanes."""
    parts = {name: [] for name in ("split", "recording", "vehicle", "frame", "x", "y", "lane")}
    for code, split in enumerate(splits):
        for ds, veh, cell in sorted(split.cells, key=lambda c: (c[0], c[1])):
            if cell.ndim != 2 or cell.shape[0] < layout.track_rows:
                raise BadInput(split.path, f"tracks{{{ds},{veh}}} has shape {cell.shape}; expected "
                               f"{layout.track_rows} x T ({layout.name} layout)", column="tracks")
            n = cell.shape[1]
            parts["split"].append(np.full(n, code, np.int8))
            parts["recording"].append(np.full(n, ds, np.int64))
            parts["vehicle"].append(np.full(n, veh, np.int64))
            parts["frame"].append(cell[0])
            parts["x"].append(cell[1])
            parts["y"].append(cell[2])
            lane = cell[layout.track_lane] if layout.track_lane is not None else np.zeros(n)
            parts["lane"].append(lane)
    if not parts["frame"]:
        raise BadInput(splits[0].path.parent, "no vehicle in any 'tracks' cell array")
    cat = {name: np.concatenate(values) for name, values in parts.items()}
    new_track = np.r_[True, (cat["vehicle"][1:] != cat["vehicle"][:-1])
                      | (cat["recording"][1:] != cat["recording"][:-1])
                      | (cat["split"][1:] != cat["split"][:-1])]
    starts = np.flatnonzero(new_track)
    lengths = np.diff(np.r_[starts, len(new_track)])
    start = np.repeat(starts, lengths)
    check_track_values(cat, start, splits, layout)
    frame, lane = cat["frame"].astype(np.int64), cat["lane"].astype(np.int64)
    pos = np.stack([cat["x"], cat["y"]], 1) * FT
    return _Rows(cat["split"], cat["recording"], cat["vehicle"], frame, pos, lane,
                 start, np.repeat(starts + lengths - 1, lengths))


def check_track_values(cat: dict, start: np.ndarray, splits: list[MatSplit], layout: Layout) -> None:
    """BadInput naming file, cell tracks{dsId,vehId} and its 1-based column (the point) of the first
    value out of place: a frame that is not a whole number in 0..INT_LIMIT or does not follow the
    previous one by exactly 1 (histories step by points), a position that is not finite or beyond
    the plausible range, a lane that is not a whole number in 0..MAX_LANES."""
    def fail(bad, what):
        i = int(bad[0])
        code, ds, veh = cat["split"][i], cat["recording"][i], cat["vehicle"][i]
        return BadInput(splits[code].path, f"tracks{{{ds},{veh}}}, column {i - start[i] + 1}: {what}")

    frame = cat["frame"]
    whole = np.isfinite(frame) & (np.rint(frame) == frame)
    bad = np.flatnonzero(~whole | (np.where(whole, frame, 0) < 0) | (np.where(whole, frame, 0) > INT_LIMIT))
    if bad.size:
        raise fail(bad, f"frame {frame[bad[0]]:g} is not a whole number in 0..{INT_LIMIT}")
    same = start[1:] != np.arange(1, len(frame))
    bad = np.flatnonzero(same & (frame[1:] != frame[:-1] + 1)) + 1
    if bad.size:
        raise fail(bad, f"frame {frame[bad[0]]:g} follows {frame[bad[0] - 1]:g}; a track's frames must step "
                   "by 1 (histories are taken by points)")
    low, high = FLOAT_RANGES["x"]
    for name in ("x", "y"):
        metres = cat[name] * FT
        bad = np.flatnonzero(~np.isfinite(metres) | (np.abs(metres) > high) | (metres < low))
        if bad.size:
            raise fail(bad, f"{'Local_X' if name == 'x' else 'Local_Y'} {cat[name][bad[0]]:g} ft is not a finite "
                       f"position within {high:g} m")
    lane = cat["lane"]
    whole = np.isfinite(lane) & (np.rint(lane) == lane)
    bad = np.flatnonzero(~whole | (np.where(whole, lane, 0) < 0) | (np.where(whole, lane, 0) > MAX_LANES))
    if bad.size:
        raise fail(bad, f"lane {lane[bad[0]]:g} is not a whole number in 0..{MAX_LANES} (row "
                   f"{layout.track_lane + 1} of the {layout.name} layout)")


class _RowLookup:
    """Row of (split, dsId, vehId, frame) through one sorted int64 key per track row."""

    def __init__(self, rows: _Rows):
        self.scale = np.array([rows.recording.max() + 1, rows.vehicle.max() + 1, rows.frame.max() + 2],
                              np.int64)
        if float(np.prod(self.scale.astype(float))) * len(SPLITS) >= 2.0 ** 62:
            raise BenchError("ngsim-mat: dsId, vehId and frame ranges too large for the row look-up key")
        self.keys = self.key(rows.split, rows.recording, rows.vehicle, rows.frame)

    def key(self, split, recording, vehicle, frame):
        d, v, f = self.scale
        return ((split.astype(np.int64) * d + recording) * v + vehicle) * f + frame

    def find(self, split, recording, vehicle, frame) -> np.ndarray:
        """Row pointers (same shape as the inputs), -1 where there is no such point."""
        outside = (recording < 0) | (recording >= self.scale[0]) | (vehicle <= 0)
        outside |= (vehicle >= self.scale[1]) | (frame < 0) | (frame >= self.scale[2])
        wanted = self.key(split, np.where(outside, 0, recording), np.where(outside, 0, vehicle),
                          np.where(outside, 0, frame))
        at = np.minimum(np.searchsorted(self.keys, wanted), len(self.keys) - 1)
        return np.where(~outside & (self.keys[at] == wanted), at, -1)


def _sample_rows(split: MatSplit, code: int, layout: Layout, lookup: _RowLookup):
    """(row pointers (N,), lat, lon (N,) 1-based, grid ids (N, G)) of one file's `traj` rows."""
    t = split.traj
    ds, veh, frame = (_integers(t[:, c], split.path, name, low, INT_LIMIT) for c, name, low in
                      ((0, "dsId (column 1)", 1), (1, "vehId (column 2)", 1), (2, "frames (column 3)", 0)))
    rows = lookup.find(np.full(len(t), code), ds, veh, frame)
    missing = np.flatnonzero(rows < 0)
    if missing.size:
        i = missing[0]
        raise BadInput(split.path, f"traj row {i + 1}: vehicle {veh[i]} of dsId {ds[i]} has no point at "
                       f"frame {frame[i]} in 'tracks' ({missing.size} such rows)")
    lat = _integers(t[:, layout.lat], split.path, f"lateral labels (column {layout.lat + 1})")
    lon = _integers(t[:, layout.lon], split.path, f"longitudinal labels (column {layout.lon + 1})")
    grid = _integers(t[:, layout.grid:], split.path, "grid vehicle ids (0 = empty cell)", 0,
                     first_column=layout.grid + 1)
    lane = _integers(t[:, layout.lane], split.path, f"lanes (column {layout.lane + 1})", 0, MAX_LANES)
    return rows, lat, lon, grid, lane


def _check_labels(labels, count, path, what, field):
    bad = np.flatnonzero((labels < 1) | (labels > count))
    if bad.size:
        raise BenchError(f"{path}: traj row {bad[0] + 1} has {what} label {labels[bad[0]]}; the protocol "
                         f"has {count} classes (1..{count} in the file); set {field} to match the file")


def grid_rows(grid_ids, egos, rows: _Rows, lookup: _RowLookup, hist_frames: int) -> np.ndarray:
    """(N, G) row of each grid vehicle at the sample's frame in the sample's split, or -1 when it
    is absent there or has fewer than `hist_frames` rows before that frame."""
    out = np.full(grid_ids.shape, -1, np.int64)
    for lo in range(0, len(grid_ids), _LOOKUP_CHUNK):
        ids = grid_ids[lo:lo + _LOOKUP_CHUNK]
        ego = egos[lo:lo + _LOOKUP_CHUNK, None]
        found = lookup.find(rows.split[ego], rows.recording[ego], ids, rows.frame[ego])
        enough = (found >= 0) & (found - rows.start[np.maximum(found, 0)] >= hist_frames)
        out[lo:lo + _LOOKUP_CHUNK] = np.where(enough, found, -1)
    check_same_frame(out, egos, rows)
    return out


def fill_track_lanes(lane: np.ndarray, start: np.ndarray, end: np.ndarray, known: np.ndarray):
    """Lanes of unknown rows from the nearest known row of the same track, earlier one first
    (forward fill, then backward fill for a track's leading rows); 0 in tracks with none known."""
    index = np.arange(len(lane))
    previous = np.maximum.accumulate(np.where(known, index, -1))
    following = np.minimum.accumulate(np.where(known, index, len(lane))[::-1])[::-1]
    source = np.where(previous >= start, previous, np.where(following <= end, following, -1))
    return np.where(source >= 0, lane[np.maximum(source, 0)], 0)


def check_from_file(protocol: Protocol):
    """BenchError unless the protocol takes splits and labels from the file."""
    not_from_file = [f"{name}={getattr(protocol, name)}" for name in FROM_FILE_RULES
                     if getattr(protocol, name) != "from-file"]
    if not_from_file:
        raise BenchError("ngsim-mat files bring their own splits and maneuver labels, but protocol "
                         f"'{protocol.name}' derives them ({', '.join(not_from_file)}); run with "
                         "--protocol from-file")


def check_protocol(protocol: Protocol, rows: _Rows, egos: np.ndarray):
    """BenchError unless the protocol takes splits and labels from the file and fits its windows."""
    check_from_file(protocol)
    past = egos - rows.start[egos]
    if past.size and past.min() < protocol.hist_frames:
        raise BenchError(f"protocol '{protocol.name}' needs {protocol.hist_frames} rows of history; "
                         f"some samples of these files have only {past.min()}")


def outside_layout(lane: np.ndarray, recording: np.ndarray, locations: dict):
    """(positions of lanes outside their road's layout, (R, 2) bounds per value): NGSIM's layouts
    (benchmark.data.ngsim.LANES) for US-101 and I-80, 0..MAX_LANES for other roads."""
    ids, inverse = np.unique(recording, return_inverse=True)
    bounds = np.array([LANES.get(locations.get(int(r), ""), (0, MAX_LANES)) for r in ids], np.int64)
    bounds = bounds.reshape(-1, 2)[inverse]
    return np.flatnonzero((lane < bounds[:, 0]) | (lane > bounds[:, 1])), bounds


def check_lane_layouts(splits, per_split, rows: _Rows, layout: Layout, locations: dict) -> None:
    """BadInput naming the traj row (or, for STDAN, the track cell) of a lane outside its layout."""
    for split, part in zip(splits, per_split):
        bad, bounds = outside_layout(part[4], rows.recording[part[0]], locations)
        if bad.size:
            i = bad[0]
            raise BadInput(split.path, f"traj row {i + 1}, column {layout.lane + 1}: lane {part[4][i]} is outside "
                           f"the lanes {bounds[i, 0]}..{bounds[i, 1]} of dsId {rows.recording[part[0][i]]}")
    if layout.track_lane is not None:
        bad, bounds = outside_layout(rows.lane, rows.recording, locations)
        if bad.size:
            i = bad[0]
            raise BadInput(splits[rows.split[i]].path, f"tracks{{{rows.recording[i]},{rows.vehicle[i]}}}, column "
                           f"{i - rows.start[i] + 1}: lane {rows.lane[i]} is outside the lanes "
                           f"{bounds[i, 0]}..{bounds[i, 1]} of dsId {rows.recording[i]}")


def build_mat_index(splits: list[MatSplit], protocol: Protocol, locations: dict):
    """(TrackArrays, SampleIndex) of the three split files; `locations` {dsId: location}."""
    layout = layout_of(splits)
    rows = concatenate_tracks(splits, layout)
    lookup = _RowLookup(rows)
    per_split = [_sample_rows(s, code, layout, lookup) for code, s in enumerate(splits)]
    grids = [part[3] for part in per_split]
    for split, grid in zip(splits, grids):
        if grid.shape[1] != protocol.num_neighbours:
            raise BadInput(split.path, f"{grid.shape[1]} grid columns; the protocol has "
                           f"{protocol.num_neighbours} cells")
    check_lane_layouts(splits, per_split, rows, layout, locations)
    sample, lat, lon, grid, traj_lane = (np.concatenate([p[k] for p in per_split]) for k in range(5))
    for split, part in zip(splits, per_split):
        _check_labels(part[1], protocol.num_lat, split.path, "lateral", "num_lat")
        _check_labels(part[2], protocol.num_lon, split.path, "longitudinal", "num_lon")
    check_protocol(protocol, rows, sample)
    lane = rows.lane
    if layout.track_lane is None:          # CS-LSTM tracks hold no lanes: take them from traj
        lane = np.zeros(len(rows.frame), np.int64)
        lane[sample] = traj_lane
        known = np.zeros(len(lane), bool)
        known[sample] = True
        lane = fill_track_lanes(lane, rows.start, rows.end, known)
    recordings = np.unique(rows.recording)
    location_array = np.array([locations.get(int(r), "") for r in recordings], dtype=object)
    lane = collapse_lanes(lane, location_array[np.searchsorted(recordings, rows.recording)], protocol)
    tracks = TrackArrays(rows.pos, rows.recording, rows.vehicle, rows.frame, lane, rows.start, rows.end,
                         rows.split)
    subset = maneuver_subsets(sample, tracks, location_array, protocol)
    nbr_rows = grid_rows(grid, sample, rows, lookup, protocol.hist_frames)
    index = SampleIndex(sample, rows.split[sample], (lat - 1).astype(np.int8), (lon - 1).astype(np.int8),
                        subset, nbr_rows)
    return tracks, index


class NgsimMatAdapter(DatasetAdapter):
    """Pre-windowed CS-LSTM / STDAN `.mat` files; see the module docstring for the layouts.

    Option `location` (us-101, i-80, ...) names the road of every recording; without it dsIds 1-6
    follow the CS-LSTM numbering (1-3 US-101, 4-6 I-80) and other dsIds have no merging lane.
    """

    name = "ngsim-mat"
    description = ("CS-LSTM / STDAN pre-windowed TrainSet/ValSet/TestSet.mat (v5 or v7.3), "
                   "splits and labels as given")
    version = "1"
    option_names = ("location",)
    rate_hz = 10.0
    prewindowed = True
    reported_as = ("NGSIM", "reported")

    def check_protocol(self, protocol) -> None:
        check_from_file(protocol)

    def files(self, data_dir, options):
        root = require_dir(data_dir)
        missing = [name for name in SPLIT_FILES if not (root / name).is_file()]
        if missing:
            raise BadInput(root, f"missing {', '.join(missing)}; expected {', '.join(SPLIT_FILES)}")
        return [root / name for name in SPLIT_FILES]

    def load(self, data_dir, options, progress=True) -> TrackData:
        raise BenchError("ngsim-mat files are pre-windowed (samples, labels and grids, no per-row speeds "
                         "or vehicle sizes): they can be run and exported, not loaded as a track table")

    def index(self, data_dir, options, protocol, progress=False):
        """(TrackArrays, SampleIndex, recordings) straight from the files (the protocol's split and
        label rules must be 'from-file')."""
        from tqdm import tqdm

        paths = self.files(data_dir, options)
        splits = [read_split(p) for p in tqdm(paths, desc="reading .mat", disable=not progress)]
        rec_ids = np.unique(np.concatenate([s.traj[:, 0] for s in splits])).astype(np.int64)
        if "location" in options:
            locations = {int(r): options["location"] for r in rec_ids}
        else:
            locations = {int(r): CSLSTM_LOCATIONS.get(int(r), "") for r in rec_ids}
        tracks, index = build_mat_index(splits, protocol, locations)
        source = ", ".join(p.name for p in paths)
        recordings = {int(r): {"location": locations[int(r)], "source": source} for r in rec_ids}
        return tracks, index, recordings


# ---------------------------------------------------------------- export


def traj_rows(rows, tr: TrackArrays, protocol: Protocol) -> np.ndarray:
    """(S, 47) float64 CS-LSTM `traj` rows of samples `rows`: ids, frame, feet, collapsed lane,
    1-based labels and the vehicle id of each grid cell before split / history eligibility."""
    grid = neighbour_grid(rows, tr, protocol)
    grid_ids = np.where(grid >= 0, tr.vehicle[np.maximum(grid, 0)], 0)
    head = np.column_stack([tr.recording[rows], tr.vehicle[rows], tr.frame[rows],
                            tr.pos[rows] / FT, tr.lane[rows],
                            lateral_labels(rows, tr, protocol) + 1,
                            longitudinal_labels(rows, tr, protocol) + 1])
    return np.hstack([head.astype(np.float64), grid_ids.astype(np.float64)])


def tracks_cells(tr: TrackArrays, split_code: int) -> np.ndarray:
    """(max dsId, max vehId) object array of single 3 x T [frame; X; Y] (feet) for the split's
    vehicles, empty (0 x 0) elsewhere, as MATLAB grows `tracks{dsId, vehId}`."""
    mine = np.flatnonzero(tr.split == split_code)
    if mine.size == 0:
        return np.empty((0, 0), object)
    firsts = mine[tr.start[mine] == mine]
    cells = np.empty((int(tr.recording[mine].max()), int(tr.vehicle[mine].max())), object)
    cells.fill(np.zeros((0, 0)))
    for first in firsts:                       # one assignment per vehicle, not per row
        span = slice(first, tr.end[first] + 1)
        block = np.vstack([tr.frame[span], tr.pos[span].T / FT]).astype(np.float32)
        cells[tr.recording[first] - 1, tr.vehicle[first] - 1] = block
    return cells


def _check_exportable(tr: TrackArrays):
    if tr.recording.min() < 1 or tr.vehicle.min() < 1:
        raise BenchError("cslstm-mat export: the layout indexes tracks{dsId, vehId}, so recording "
                         f"numbers and vehicle ids must be >= 1 (found {tr.recording.min()}, "
                         f"{tr.vehicle.min()})")
    cells = float(tr.recording.max()) * float(tr.vehicle.max())
    if cells > 5e7:
        raise BenchError(f"cslstm-mat export: a {tr.recording.max()} x {tr.vehicle.max()} tracks cell "
                         "array is too large; renumber the vehicles of this dataset first")


def export_cslstm_mat(data: TrackData, protocol: Protocol, out_dir: Path) -> list[Path]:
    """Write the windowed `data` as CS-LSTM `TrainSet/ValSet/TestSet.mat` (MATLAB v5 via scipy).

    `traj` (S, 47) and the `tracks` cells are single precision like the reference (about 1e-3 ft
    of rounding at 10,000 ft). Rows: the samples of each split after the edge filter, in
    (recording, vehicle, frame) order. Returns the three paths.
    """
    import scipy.io

    tr = build_track_arrays(data, protocol)
    check_frames_step_by_one(tr)
    _check_exportable(tr)
    rows = sample_rows(tr, protocol)
    table = traj_rows(rows, tr, protocol)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for code, name in enumerate(SPLIT_FILES):
        mine = tr.split[rows] == code
        path = out_dir / name
        with atomic_write(path) as fh:
            scipy.io.savemat(fh, {"traj": table[mine].astype(np.float32), "tracks": tracks_cells(tr, code)},
                             do_compression=True)
        paths.append(path)
    return paths
