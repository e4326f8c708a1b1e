"""highD adapter (drone recordings of German motorways, 25 Hz, metres).

Each recording NN is three files: `NN_tracks.csv` (one row per vehicle and frame),
`NN_tracksMeta.csv` (one row per vehicle: class, drivingDirection) and `NN_recordingMeta.csv`
(frameRate, locationId, upperLaneMarkings / lowerLaneMarkings as y values joined by ';').

Image frame of the raw data: x grows to the right along the road, y grows DOWNWARD, and (x, y) is
the TOP-LEFT corner of the bounding box, whose `width` is the vehicle length (along x) and
`height` its width (along y). Traffic keeps right, so:

- drivingDirection 2 (lower carriageway) drives toward +x. The driver faces +x with image y
  pointing down, so the driver's right is +y and the left (the median) is the smallest y.
  Front centre = (x + width, y + height/2); longitudinal = x + width; lateral = yc - lower[0].
- drivingDirection 1 (upper carriageway) drives toward -x. Facing -x, the driver's right is -y
  (the top of the image) and the left (the median) is the largest y.
  Front centre = (x, y + height/2); longitudinal = -x; lateral = upper[-1] - yc.

Here yc = y + height/2 and lower[0] / upper[-1] are the carriageway's lane markings nearest the
median, so lateral is the distance in metres from the driver's left edge of the carriageway and
grows to the right, as NGSIM's Local_X. The longitudinal origin is the image's left edge (negative
values on the upper carriageway; only differences matter downstream).

Lanes: highD's `laneId` numbers the strips between all markings from the image top, 1 being the
strip above the first upper marking. With nu = len(upper) - 1 upper lanes, the upper carriageway
has laneIds 2 .. nu + 1 (top to bottom) and the lower one nu + 3 .. nu + 2 + nl. Numbered from
the driver's left: upper lane = nu + 2 - laneId (largest y first), lower lane = laneId - nu - 2.

Each direction becomes its own recording, 2*NN - 1 (direction 1) and 2*NN (direction 2), so that
neighbour grids never mix carriageways; vehicle ids stay highD ids. The protocol's split by
vehicle id then applies within each of them (whole vehicles, never single rows).

Resampling to 10 Hz: within each track, positions, speed and acceleration are interpolated
linearly at t = k * 0.1 s (t counted from the recording's first frame, so k = 0 is that frame),
for every k whose time lies inside the track. `frame` is then k (the 10 Hz frame index) and t is
k * 0.1 s. Discrete values (lane) are held from the latest native frame at or before t.
`speed` and `accel` are the velocity and acceleration components along the direction of travel.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from benchmark.data.base import DatasetAdapter, TrackData, require_dir
from benchmark.data.schema import RowOrigin, check_ranges, empty_tracks, sort_tracks, validate_tracks
from benchmark.data.textfile import read_csv_strict
from benchmark.errors import BadInput, BenchError

OUT_RATE_HZ = 10
TRACK_COLUMNS = ("frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity",
                 "xAcceleration", "yAcceleration", "frontSightDistance", "backSightDistance", "dhw",
                 "thw", "ttc", "precedingXVelocity", "precedingId", "followingId", "leftPrecedingId",
                 "leftAlongsideId", "leftFollowingId", "rightPrecedingId", "rightAlongsideId",
                 "rightFollowingId", "laneId")
TRACK_NEEDED = ("frame", "id", "x", "y", "width", "height", "xVelocity", "xAcceleration", "laneId")
META_NEEDED = ("id", "class", "drivingDirection")
RECORDING_NEEDED = ("id", "frameRate", "locationId", "upperLaneMarkings", "lowerLaneMarkings")
VCLASS = {"car": 2, "truck": 3, "bus": 3, "motorcycle": 1}
_FILE = re.compile(r"^(\d+)_tracks\.csv$")


def recording_files(data_dir, options: dict, dataset: str) -> list[tuple[int, Path, Path, Path]]:
    """[(NN, tracks, tracksMeta, recordingMeta)] for every NN_tracks.csv, optionally filtered.

    options["recordings"] = "1,4,7" keeps only those recording numbers.
    """
    root = require_dir(data_dir)
    found = {}
    for path in sorted(root.iterdir()):
        m = _FILE.match(path.name)
        if m:
            found[int(m.group(1))] = path
    if not found:
        raise BadInput(root, f"no {dataset} files (NN_tracks.csv with NN_tracksMeta.csv and "
                       "NN_recordingMeta.csv) in this directory")
    wanted = options.get("recordings")
    if wanted is not None:
        try:
            keep = {int(v) for v in str(wanted).split(",") if v.strip()}
        except ValueError:
            raise BenchError(f"--set recordings={wanted}: expected comma-separated numbers") from None
        absent = sorted(keep - set(found))
        if absent:
            raise BadInput(root, f"recordings {absent} not found; present: {sorted(found)}")
        found = {k: v for k, v in found.items() if k in keep}
    out = []
    for number, tracks in sorted(found.items()):
        stem = tracks.name[: -len("_tracks.csv")]
        meta, rec = tracks.with_name(f"{stem}_tracksMeta.csv"), tracks.with_name(f"{stem}_recordingMeta.csv")
        for path in (meta, rec):
            if not path.is_file():
                raise BadInput(path, f"missing file (needed with {tracks.name})")
        out.append((number, tracks, meta, rec))
    return out


def unique_ids(table: pd.DataFrame, key: str, path: Path) -> None:
    """BadInput naming the second line of an id that a one-row-per-track file lists twice."""
    again = np.flatnonzero(table[key].duplicated().to_numpy())
    if again.size:
        row = table.iloc[again[0]]
        first = table.loc[table[key] == row[key], "_line"].iloc[0]
        raise BadInput(path, f"{key} {int(row[key])} is listed again (first on line {first}); expected one "
                       "row per track", line=int(row["_line"]), column=table.attrs["column"][key])


def single_row(table: pd.DataFrame, path: Path) -> pd.Series:
    if len(table) != 1:
        raise BadInput(path, f"expected exactly one data row, found {len(table)}")
    return table.iloc[0]


def native_rate(value: float, path: Path) -> int:
    """The native frame rate as a positive whole number of Hz (exact integer resampling)."""
    if not value > 0 or value != round(value):
        raise BadInput(path, f"frameRate must be a positive whole number of Hz, found {value}", line=2)
    return int(value)


# ---------------------------------------------------------------- resampling (shared)

def check_contiguous(tracks: pd.DataFrame, path: Path, key: str) -> pd.DataFrame:
    """Sort rows by (`key`, frame) and require frames to step by exactly 1 within each track."""
    tracks = tracks.sort_values([key, "frame"], kind="stable").reset_index(drop=True)
    ids, frames = tracks[key].to_numpy(), tracks["frame"].to_numpy()
    same = ids[1:] == ids[:-1]
    bad = np.flatnonzero(same & (frames[1:] - frames[:-1] != 1)) + 1
    if bad.size:
        row = tracks.iloc[bad[0]]
        what = "repeats" if frames[bad[0]] == frames[bad[0] - 1] else "is not the previous frame + 1"
        raise BadInput(path, f"frame {int(row['frame'])} of track {int(row[key])} {what}",
                       line=int(row["_line"]))
    return tracks


def resample(tracks: pd.DataFrame, key: str, rate_hz: int, first_frame: int,
             linear: tuple, held: tuple, out_rate_hz: int = OUT_RATE_HZ) -> pd.DataFrame:
    """Tracks at `rate_hz` (contiguous frames, sorted by key, frame) -> rows at `out_rate_hz`.

    Output row k of a track has time t = k / out_rate_hz with t = 0 at `first_frame`, for every k
    whose t lies within the track; `linear` columns are interpolated linearly in time, `held`
    columns taken from the latest native row at or before t. Returns `key`, `frame` (= k), `t`
    (s) and the listed columns.
    """
    if len(tracks) == 0:
        return pd.DataFrame({c: [] for c in (key, "frame", "t") + linear + held})
    ids = tracks[key].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(ids)] - 1
    frames = tracks["frame"].to_numpy().astype(np.int64) - first_frame
    # k / out_rate >= frame / rate  <=>  k >= frame * out_rate / rate: exact integer arithmetic
    k_first = -(-frames[starts] * out_rate_hz // rate_hz)
    k_last = frames[ends] * out_rate_hz // rate_hz
    counts = np.maximum(k_last - k_first + 1, 0)
    track_of = np.repeat(np.arange(starts.size), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + k_first[track_of]
    # out_rate_hz * (native position of t measured from the track's first row), an integer
    offset = k * rate_hz - frames[starts][track_of] * out_rate_hz
    lower = starts[track_of] + offset // out_rate_hz
    frac = (offset % out_rate_hz) / out_rate_hz
    upper = np.minimum(lower + 1, ends[track_of])
    out = {key: ids[lower], "frame": k.astype(np.int64), "t": k / out_rate_hz}
    for col in linear:
        values = tracks[col].to_numpy(np.float64)
        out[col] = values[lower] + frac * (values[upper] - values[lower])
    for col in held:
        out[col] = tracks[col].to_numpy()[lower]
    return pd.DataFrame(out)


# ---------------------------------------------------------------- highD specifics

def lane_markings(text: str, path: Path, column: int) -> np.ndarray:
    """'8.5;12.6;16.4' -> increasing float array, or BadInput."""
    try:
        values = np.array([float(v) for v in str(text).split(";") if v.strip()])
    except ValueError:
        raise BadInput(path, f"lane markings must be numbers joined by ';', found {text!r}",
                       line=2, column=column) from None
    if values.size < 2 or not np.isfinite(values).all() or np.any(np.diff(values) <= 0):
        raise BadInput(path, f"expected at least two increasing lane markings, found {text!r}",
                       line=2, column=column)
    return values


def read_recording(number: int, tracks_path: Path, meta_path: Path, rec_path: Path) -> dict:
    """The three files of one recording, checked against each other."""
    rec = read_csv_strict(rec_path, RECORDING_NEEDED, ("id", "frameRate", "locationId"),
                          integers=("id", "locationId"))
    rec_row, column = single_row(rec, rec_path), rec.attrs["column"]
    if int(rec_row["id"]) != number:
        raise BadInput(rec_path, f"id {int(rec_row['id'])} does not match the file number {number}", line=2)
    meta = read_csv_strict(meta_path, META_NEEDED, ("id", "drivingDirection"), integers=("id",))
    unique_ids(meta, "id", meta_path)
    bad = np.flatnonzero(~meta["drivingDirection"].isin([1, 2]).to_numpy())
    if bad.size:
        raise BadInput(meta_path, "drivingDirection must be 1 or 2", line=int(meta["_line"].iloc[bad[0]]),
                       column=meta.attrs["column"]["drivingDirection"])
    tracks = read_csv_strict(tracks_path, TRACK_NEEDED, TRACK_NEEDED, expected_columns=len(TRACK_COLUMNS),
                             integers=("frame", "id", "laneId"))
    check_listed(tracks, meta, tracks_path, meta_path)
    return {
        "rate": native_rate(rec_row["frameRate"], rec_path),
        "location": int(rec_row["locationId"]),
        "upper": lane_markings(rec_row["upperLaneMarkings"], rec_path, column["upperLaneMarkings"]),
        "lower": lane_markings(rec_row["lowerLaneMarkings"], rec_path, column["lowerLaneMarkings"]),
        "meta": meta,
        "tracks": check_contiguous(tracks, tracks_path, "id"),
    }


def check_listed(tracks: pd.DataFrame, meta: pd.DataFrame, tracks_path: Path, meta_path: Path) -> None:
    """BadInput naming the first tracks row whose vehicle id tracksMeta does not list."""
    unlisted = np.flatnonzero(~np.isin(tracks["id"].to_numpy(), meta["id"].to_numpy()))
    if unlisted.size:
        row = tracks.iloc[unlisted[0]]
        raise BadInput(tracks_path, f"vehicle id {int(row['id'])} is not in {meta_path.name}",
                       line=int(row["_line"]), column=tracks.attrs["column"]["id"])


def vehicle_attributes(tracks: pd.DataFrame, meta: pd.DataFrame, tracks_path: Path, meta_path: Path):
    """(drivingDirection, vclass) for every track row, from tracksMeta (which lists every id)."""
    check_listed(tracks, meta, tracks_path, meta_path)
    pos = pd.Index(meta["id"].to_numpy()).get_indexer(tracks["id"].to_numpy())
    classes = meta["class"].str.lower().to_numpy()
    unknown = np.flatnonzero(~np.isin(classes, list(VCLASS)))
    if unknown.size:
        raise BadInput(meta_path, f"unknown class {meta['class'].iloc[unknown[0]]!r}; expected one of "
                       f"{sorted(VCLASS)}", line=int(meta["_line"].iloc[unknown[0]]),
                       column=meta.attrs["column"]["class"])
    vclass = pd.Series(classes).map(VCLASS).to_numpy(np.int64)
    return meta["drivingDirection"].to_numpy().astype(np.int64)[pos], vclass[pos]


def lanes_from_driver_left(lane_id: np.ndarray, direction: np.ndarray, upper: np.ndarray,
                           lower: np.ndarray, tracks: pd.DataFrame, path: Path) -> np.ndarray:
    """highD laneId -> lane numbered 1.. from the driver's left (see the module docstring)."""
    n_upper, n_lower = upper.size - 1, lower.size - 1
    lane = np.where(direction == 1, n_upper + 2 - lane_id, lane_id - n_upper - 2)
    n_lanes = np.where(direction == 1, n_upper, n_lower)
    bad = np.flatnonzero((lane < 1) | (lane > n_lanes))
    if bad.size:
        row = tracks.iloc[bad[0]]
        raise BadInput(path, f"laneId {int(row['laneId'])} is not a lane of drivingDirection "
                       f"{direction[bad[0]]} (upper laneIds 2..{n_upper + 1}, lower "
                       f"{n_upper + 3}..{n_upper + 2 + n_lower})", line=int(row["_line"]),
                       column=tracks.attrs["column"]["laneId"])
    return lane.astype(np.int64)


def to_travel_frame(raw: dict, tracks_path: Path, meta_path: Path) -> pd.DataFrame:
    """Native-rate rows in travel coordinates: id, frame, direction, x, y, lane, speed, accel, ..."""
    tr = raw["tracks"]
    direction, vclass = vehicle_attributes(tr, raw["meta"], tracks_path, meta_path)
    forward = np.where(direction == 2, 1.0, -1.0)           # +x for direction 2, -x for 1
    x, y, length, width = (tr[c].to_numpy() for c in ("x", "y", "width", "height"))
    y_centre = y + width / 2
    rows = pd.DataFrame({
        "id": tr["id"].to_numpy().astype(np.int64),
        "frame": tr["frame"].to_numpy().astype(np.int64),
        "_line": tr["_line"].to_numpy(),
        "direction": direction,
        "x": np.where(direction == 2, y_centre - raw["lower"][0], raw["upper"][-1] - y_centre),
        # front centre: x + length when driving +x, x itself when driving -x
        "y": forward * (x + length / 2) + length / 2,
        "lane": lanes_from_driver_left(tr["laneId"].to_numpy().astype(np.int64), direction,
                                       raw["upper"], raw["lower"], tr, tracks_path),
        "speed": forward * tr["xVelocity"].to_numpy(),
        "accel": forward * tr["xAcceleration"].to_numpy(),
        "length": length,
        "width": width,
        "vclass": vclass,
    })
    check_ranges(rows, RowOrigin(rows, tracks_path))
    return rows


class HighDAdapter(DatasetAdapter):
    name = "highd"
    description = "highD German motorway drone data (NN_tracks.csv + metadata), resampled to 10 Hz"
    version = "1"
    option_names = ("recordings",)
    reported_as = ("HighD", "reported")
    rate_hz = 10.0                 # resampled

    def files(self, data_dir, options):
        return [p for group in recording_files(data_dir, options, "highD") for p in group[1:]]

    def load(self, data_dir, options, progress=True):
        from tqdm import tqdm

        parts, recordings, sources = [], {}, []
        groups = recording_files(data_dir, options, "highD")
        for number, tracks_path, meta_path, rec_path in tqdm(groups, desc="reading highD",
                                                              disable=not progress):
            raw = read_recording(number, tracks_path, meta_path, rec_path)
            rows = to_travel_frame(raw, tracks_path, meta_path)
            first = int(rows["frame"].min())
            out = resample(rows, "id", raw["rate"], first, ("x", "y", "speed", "accel"),
                           ("direction", "lane", "length", "width", "vclass", "_line"))
            out["recording"] = 2 * number - 2 + out.pop("direction")
            out["_file"] = len(sources)
            sources.append(tracks_path)
            parts.append(out.rename(columns={"id": "vehicle_id"}))
            for direction, markings in ((1, raw["upper"]), (2, raw["lower"])):
                recordings[2 * number - 2 + direction] = {
                    "location": f"highd-{raw['location']}", "source": tracks_path.name,
                    "highd_recording": number, "driving_direction": direction,
                    "num_lanes": int(markings.size - 1), "native_rate_hz": raw["rate"],
                    "first_native_frame": first}
        tracks = sort_tracks(pd.concat(parts, ignore_index=True)) if parts else empty_tracks()
        meta = {"rate_hz": float(OUT_RATE_HZ),
                "resampling": "linear interpolation at t = k*0.1 s; lane held from the previous frame"}
        lanes = {number: (1, info["num_lanes"]) for number, info in recordings.items()}
        return TrackData(validate_tracks(tracks, str(data_dir), lanes, sources), recordings, meta)
