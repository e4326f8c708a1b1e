"""rounD adapter (drone recordings of German roundabouts, 25 Hz, metres).

Each recording NN is `NN_tracks.csv` (one row per track and frame: centre, heading in degrees,
length, velocities, longitudinal velocity/acceleration), `NN_tracksMeta.csv` (one row per track:
class) and `NN_recordingMeta.csv` (locationId, frameRate).

A roundabout has no lanes and no single driving direction, so the canonical x / y here are the
recording's local metric frame (x east, y north, as in the raw data; lateral/longitudinal only
relative to each vehicle's heading) and lane = 0: neighbours must come by distance, which is the
protocol's choice. Positions are moved from the box centre to the FRONT centre, the reference
point of NGSIM: centre + length/2 * (cos heading, sin heading), heading counter-clockwise from +x.

Only motor vehicles are kept: car, van (vclass 2), truck, bus (3), motorcycle (1). Pedestrians
and bicycles are dropped, and so are trailers: rounD tracks a trailer as a second box behind its
towing truck, which would otherwise appear as a phantom neighbour glued to the truck. The number
of tracks dropped per class is in TrackData.meta["dropped_tracks"].

Resampling to 10 Hz is the one of the highD adapter (benchmark.data.highd.resample): linear in
time at t = k * 0.1 s from the recording's first frame, frame = k. `speed` and `accel` are
lonVelocity and lonAcceleration (signed, along the heading). Recording numbers are rounD's
recordingId; vehicle ids are rounD trackIds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from benchmark.data.base import DatasetAdapter, TrackData
from benchmark.data.highd import (
    OUT_RATE_HZ,
    check_contiguous,
    native_rate,
    recording_files,
    resample,
    single_row,
    unique_ids,
)
from benchmark.data.schema import RowOrigin, check_ranges, empty_tracks, sort_tracks, validate_tracks
from benchmark.data.textfile import read_csv_strict
from benchmark.errors import BadInput, BenchError

TRACK_COLUMNS = ("recordingId", "trackId", "frame", "trackLifetime", "xCenter", "yCenter", "heading",
                 "width", "length", "xVelocity", "yVelocity", "xAcceleration", "yAcceleration",
                 "lonVelocity", "latVelocity", "lonAcceleration", "latAcceleration")
TRACK_NEEDED = ("recordingId", "trackId", "frame", "xCenter", "yCenter", "heading", "width", "length",
                "lonVelocity", "lonAcceleration")
META_NEEDED = ("recordingId", "trackId", "class")
RECORDING_NEEDED = ("recordingId", "locationId", "frameRate")
MOTOR_VCLASS = {"car": 2, "van": 2, "truck": 3, "bus": 3, "motorcycle": 1}
NOT_MOTOR = ("pedestrian", "bicycle", "trailer")


def track_classes(meta: pd.DataFrame, meta_path: Path) -> pd.Series:
    """Lower-case class of every track, indexed by trackId; BadInput for an unknown class."""
    classes = meta["class"].str.lower()
    unknown = np.flatnonzero(~classes.isin(list(MOTOR_VCLASS) + list(NOT_MOTOR)).to_numpy())
    if unknown.size:
        raise BadInput(meta_path, f"unknown class {meta['class'].iloc[unknown[0]]!r}; expected one of "
                       f"{sorted(list(MOTOR_VCLASS) + list(NOT_MOTOR))}",
                       line=int(meta["_line"].iloc[unknown[0]]), column=meta.attrs["column"]["class"])
    return pd.Series(classes.to_numpy(), index=meta["trackId"].astype(np.int64).to_numpy())


def check_recording_id(table: pd.DataFrame, number: int, path: Path) -> None:
    bad = np.flatnonzero(table["recordingId"].to_numpy() != number)
    if bad.size:
        raise BadInput(path, f"recordingId {table['recordingId'].iloc[bad[0]]:g} does not match the "
                       f"file number {number}", line=int(table["_line"].iloc[bad[0]]),
                       column=table.attrs["column"]["recordingId"])


def read_recording(number: int, tracks_path: Path, meta_path: Path, rec_path: Path) -> dict:
    """The three files of one recording, checked against each other."""
    rec = single_row(read_csv_strict(rec_path, RECORDING_NEEDED, RECORDING_NEEDED,
                                     integers=("recordingId", "locationId")), rec_path)
    if int(rec["recordingId"]) != number:
        raise BadInput(rec_path, f"recordingId {int(rec['recordingId'])} does not match the file "
                       f"number {number}", line=2)
    meta = read_csv_strict(meta_path, META_NEEDED, ("recordingId", "trackId"),
                           integers=("recordingId", "trackId"))
    check_recording_id(meta, number, meta_path)
    unique_ids(meta, "trackId", meta_path)
    tracks = read_csv_strict(tracks_path, TRACK_NEEDED, TRACK_NEEDED, expected_columns=len(TRACK_COLUMNS),
                             integers=("recordingId", "trackId", "frame"))
    check_recording_id(tracks, number, tracks_path)
    return {"rate": native_rate(rec["frameRate"], rec_path), "location": int(rec["locationId"]),
            "classes": track_classes(meta, meta_path), "tracks": tracks}


def motor_vehicle_rows(raw: dict, tracks_path: Path, meta_path: Path) -> tuple[pd.DataFrame, dict]:
    """Native-rate rows of motor vehicles with the front centre; also {class: tracks dropped}."""
    tracks, classes = raw["tracks"], raw["classes"]
    ids = tracks["trackId"].to_numpy().astype(np.int64)
    known = np.isin(ids, classes.index.to_numpy())
    if not known.all():
        row = tracks.iloc[np.flatnonzero(~known)[0]]
        raise BadInput(tracks_path, f"trackId {int(row['trackId'])} is not in {meta_path.name}",
                       line=int(row["_line"]), column=tracks.attrs["column"]["trackId"])
    cls = classes.reindex(ids).to_numpy()
    keep = np.isin(cls, list(MOTOR_VCLASS))
    dropped = classes[~classes.isin(list(MOTOR_VCLASS))].value_counts().to_dict()
    tr = tracks[keep]
    heading = np.deg2rad(tr["heading"].to_numpy())
    half = tr["length"].to_numpy() / 2
    rows = pd.DataFrame({
        "id": ids[keep],
        "frame": tr["frame"].to_numpy().astype(np.int64),
        "_line": tr["_line"].to_numpy(),
        "x": tr["xCenter"].to_numpy() + half * np.cos(heading),
        "y": tr["yCenter"].to_numpy() + half * np.sin(heading),
        "speed": tr["lonVelocity"].to_numpy(),
        "accel": tr["lonAcceleration"].to_numpy(),
        "length": tr["length"].to_numpy(),
        "width": tr["width"].to_numpy(),
        "vclass": pd.Series(cls[keep]).map(MOTOR_VCLASS).to_numpy(np.int64),
        "lane": np.zeros(int(keep.sum()), np.int64),
    })
    check_ranges(rows, RowOrigin(rows, tracks_path), lanes={})
    return check_contiguous(rows, tracks_path, "id"), {str(k): int(v) for k, v in dropped.items()}


# Protocol rules that need lane ids: (field, value).
LANE_RULES = (("neighbour_layout", "lane-grid"), ("lat_rule", "lane-window"), ("subset_rule", "hasan-last-future-lane"))


class RoundAdapter(DatasetAdapter):
    name = "round"
    description = "rounD roundabout drone data (NN_tracks.csv + metadata), motor vehicles, 10 Hz, no lanes"
    version = "1"
    option_names = ("recordings",)
    reported_as = ("RounD", "reported")
    rate_hz = 10.0                 # resampled
    has_lanes = False

    def check_protocol(self, protocol) -> None:
        """A roundabout has no lanes: every lane-based rule is refused before loading."""
        lane_based = [f"{name}={getattr(protocol, name)}" for name, value in LANE_RULES
                      if getattr(protocol, name) == value]
        if lane_based:
            raise BenchError(f"dataset '{self.name}' has no lanes, but protocol '{protocol.name}' uses lane-based "
                             f"rules ({', '.join(lane_based)}); use --protocol round2024")

    def files(self, data_dir, options):
        return [p for group in recording_files(data_dir, options, "rounD") for p in group[1:]]

    def load(self, data_dir, options, progress=True):
        from tqdm import tqdm

        parts, recordings, dropped, sources = [], {}, {}, []
        groups = recording_files(data_dir, options, "rounD")
        for number, tracks_path, meta_path, rec_path in tqdm(groups, desc="reading rounD",
                                                              disable=not progress):
            raw = read_recording(number, tracks_path, meta_path, rec_path)
            first = int(raw["tracks"]["frame"].min())
            rows, dropped[number] = motor_vehicle_rows(raw, tracks_path, meta_path)
            out = resample(rows, "id", raw["rate"], first, ("x", "y", "speed", "accel"),
                           ("lane", "length", "width", "vclass", "_line"))
            out["recording"] = np.int64(number)
            out["_file"] = len(sources)
            sources.append(tracks_path)
            parts.append(out.rename(columns={"id": "vehicle_id"}))
            recordings[number] = {"location": f"round-{raw['location']}", "source": tracks_path.name,
                                  "native_rate_hz": raw["rate"], "first_native_frame": first}
        tracks = sort_tracks(pd.concat(parts, ignore_index=True)) if parts else empty_tracks()
        meta = {"rate_hz": float(OUT_RATE_HZ), "lanes": False, "dropped_tracks": dropped,
                "resampling": "linear interpolation at t = k*0.1 s"}
        no_lanes = {number: (0, 0) for number in recordings}           # a roundabout has no lanes
        return TrackData(validate_tracks(tracks, str(data_dir), no_lanes, sources), recordings, meta)
