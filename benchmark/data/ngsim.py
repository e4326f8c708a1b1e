"""NGSIM US-101 / I-80 adapter: the original 18-column text files and the public CSV export.

Feet become metres here and nowhere else. Local_X / Local_Y (the vehicle's FRONT centre) become
x (lateral, grows to the right) and y (longitudinal, driving direction). Lanes are kept as given
(Lane_ID 1 = leftmost); collapsing auxiliary lanes is a protocol choice, not the adapter's.
"""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pandas as pd

from benchmark.data.base import DatasetAdapter, TrackData, require_dir
from benchmark.data.schema import sort_tracks, validate_tracks
from benchmark.data.textfile import (
    NO_QUOTES,
    check_field_counts,
    check_utf8,
    content_length,
    numeric_columns,
    read_bytes,
    read_csv_strict,
)
from benchmark.errors import BadInput, BenchError
from benchmark.units import FT

RAW_COLUMNS = ("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
               "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc",
               "Lane_ID", "Preceding", "Following", "Space_Headway", "Time_Headway")
NEEDED = ("Vehicle_ID", "Frame_ID", "Global_Time", "Local_X", "Local_Y", "v_Length", "v_Width",
          "v_Class", "v_Vel", "v_Acc", "Lane_ID")
LOCATIONS = ("us-101", "i-80")
# The six standard files in the CS-LSTM pipeline's recording order (1-6): (location, period).
STANDARD_PERIODS = {
    ("us-101", "0750-0805"): 1, ("us-101", "0805-0820"): 2, ("us-101", "0820-0835"): 3,
    ("i-80", "0400-0415"): 4, ("i-80", "0500-0515"): 5, ("i-80", "0515-0530"): 6,
}
_ORIGINAL_NAME = re.compile(r"^trajectories-(\d{4})(?:am|pm)?-(\d{4})(?:am|pm)?\.txt$", re.I)
_RENAMED = re.compile(r"^(us101|i80)-(\d{4})-(\d{4})\.txt$", re.I)
_LOCATION_OF_PERIOD = {period: loc for loc, period in STANDARD_PERIODS}


def recognise(path: Path):
    """(location, recording number) for a standard NGSIM file name, else None."""
    m = _RENAMED.match(path.name)
    if m:
        loc = "us-101" if m.group(1).lower() == "us101" else "i-80"
        return loc, STANDARD_PERIODS.get((loc, f"{m.group(2)}-{m.group(3)}"))
    m = _ORIGINAL_NAME.match(path.name)
    if m:
        period = f"{m.group(1)}-{m.group(2)}"
        loc = _LOCATION_OF_PERIOD.get(period)
        return (loc, STANDARD_PERIODS[(loc, period)]) if loc else None
    return None


INTEGER_COLUMNS = ("Vehicle_ID", "Frame_ID", "Lane_ID", "v_Class")
# Lane layouts (CONVENTIONS section 1): US-101 1-5 main, 6 auxiliary, 7 on-ramp, 8 off-ramp;
# I-80 1 HOV, 1-6 main, 7 on-ramp. Lane_ID 0 (no lane) does not occur in these files.
LANES = {"us-101": (1, 8), "i-80": (1, 7)}


def read_raw_txt(path: Path) -> pd.DataFrame:
    """One original 18-column whitespace-separated file as float64 columns named RAW_COLUMNS,
    plus `_line` (1-based line of each row). Every line must hold 18 finite numbers; Vehicle_ID,
    Frame_ID, Lane_ID and v_Class whole ones."""
    data = read_bytes(path)
    end = content_length(data)
    if end == 0:
        raise BadInput(path, "empty file; expected 18 whitespace-separated NGSIM columns", line=1)
    check_utf8(data, path)
    check_field_counts(data, end, path, len(RAW_COLUMNS), None, "whitespace-separated columns")
    raw = pd.read_csv(io.BytesIO(data), sep=r"\s+", header=None, names=list(RAW_COLUMNS), engine="c",
                      keep_default_na=False, na_values=[], comment=None, quoting=NO_QUOTES)
    raw["_line"] = np.arange(len(raw), dtype=np.int64) + 1       # no blank line before the content
    numeric_columns(raw, path, {c: k + 1 for k, c in enumerate(RAW_COLUMNS)}, INTEGER_COLUMNS)
    return raw


def read_csv_export(path: Path) -> pd.DataFrame:
    """The public CSV export (header, Location column) restricted to US-101 and I-80 rows, with
    the same checks as the text files (read_csv_strict: field counts, empty fields, numbers)."""
    def on_our_roads(raw):
        return raw["Location"].astype(str).str.strip().str.lower().isin(LOCATIONS).to_numpy()

    raw = read_csv_strict(path, NEEDED + ("Location",), NEEDED, integers=INTEGER_COLUMNS, keep=on_our_roads,
                          ignore_case=True)
    raw["Location"] = raw["Location"].str.lower()
    # The export repeats some rows verbatim: a row equal to an earlier one in every column read
    # here is dropped. Rows that share (Vehicle_ID, Frame_ID) in one period but differ elsewhere
    # are conflicting duplicates, refused per recording as in the text files.
    repeated = raw.duplicated(list(NEEDED) + ["Location"]).to_numpy()
    out = raw.loc[~repeated].reset_index(drop=True)
    out.attrs = raw.attrs
    return out


def split_periods(rows: pd.DataFrame) -> pd.Series:
    """Period number (1, 2, ... in time order) of each row of one location of the CSV export.

    Frame_ID restarts in every 15-minute file, so Global_Time - 100 ms * Frame_ID is one
    constant per original file: rows are grouped by that offset (to within a minute).
    """
    offset = (rows["Global_Time"] - 100.0 * rows["Frame_ID"]).to_numpy()
    levels = np.unique(np.round(offset / 60000.0))
    starts = levels[np.r_[True, np.diff(levels) > 1]]
    return pd.Series(np.searchsorted(starts, np.round(offset / 60000.0), side="right"), index=rows.index)


def to_canonical(raw: pd.DataFrame, recording: int, file_index: int = 0) -> pd.DataFrame:
    """NGSIM rows (feet) of one recording -> canonical rows (metres, seconds), with the provenance
    columns `_file` (= file_index) and `_line` (benchmark.data.schema.validate_tracks)."""
    frame = raw["Frame_ID"].to_numpy().astype(np.int64)
    return pd.DataFrame({
        "recording": np.full(len(raw), recording, np.int64),
        "vehicle_id": raw["Vehicle_ID"].to_numpy().astype(np.int64),
        "frame": frame,
        "t": (frame - frame.min()) / 10.0 if len(frame) else frame.astype(float),
        "x": raw["Local_X"].to_numpy() * FT,
        "y": raw["Local_Y"].to_numpy() * FT,
        "lane": raw["Lane_ID"].to_numpy().astype(np.int64),
        "speed": raw["v_Vel"].to_numpy() * FT,
        "accel": raw["v_Acc"].to_numpy() * FT,
        "length": raw["v_Length"].to_numpy() * FT,
        "width": raw["v_Width"].to_numpy() * FT,
        "vclass": raw["v_Class"].to_numpy().astype(np.int64),
        "_file": np.full(len(raw), file_index, np.int64),
        "_line": raw["_line"].to_numpy(np.int64),
    })


class NgsimAdapter(DatasetAdapter):
    name = "ngsim"
    description = "NGSIM US-101 and I-80: original trajectories-*.txt, CS-LSTM renamed files, CSV export"
    version = "1"
    option_names = ("location",)
    reported_as = ("NGSIM", "reported")
    rate_hz = 10.0

    def files(self, data_dir, options):
        root = require_dir(data_dir)
        found = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in (".txt", ".csv"))
        if not found:
            raise BadInput(root, "no NGSIM files (*.txt trajectories or the *.csv export) in this directory")
        return found

    def _recordings_of(self, path: Path, options: dict):
        """[(recording number, location, raw rows)] for one file."""
        if path.suffix.lower() == ".csv":
            rows = read_csv_export(path)
            out = []
            for loc_index, loc in enumerate(LOCATIONS):
                part = rows[rows["Location"] == loc]
                if len(part):
                    period = split_periods(part)
                    out += [(3 * loc_index + int(p), loc, part[period == p]) for p in np.unique(period)]
            if not out:
                raise BadInput(path, "no us-101 or i-80 rows in the Location column")
            return out
        known = recognise(path)
        location = options.get("location")
        if known is None and location is None:
            raise BadInput(path, "not a standard NGSIM file name (e.g. trajectories-0750am-0805am.txt "
                           "or us101-0750-0805.txt); name the road with --set location=us-101|i-80")
        if location is not None and location not in LOCATIONS:
            raise BenchError(f"--set location={location}: expected one of {', '.join(LOCATIONS)}")
        loc, number = known if known else (location, None)
        return [(number, loc, read_raw_txt(path))]

    def load(self, data_dir, options, progress=True):
        from tqdm import tqdm

        parts, recordings, unnamed = [], {}, []
        paths = self.files(data_dir, options)
        for file_index, path in enumerate(tqdm(paths, desc="reading NGSIM", disable=not progress)):
            for number, loc, raw in self._recordings_of(path, options):
                if number is None:
                    unnamed.append((file_index, path, loc, raw))
                    continue
                self._add(parts, recordings, number, loc, path, raw, file_index)
        next_number = max(list(recordings) + [6]) + 1
        for offset, (file_index, path, loc, raw) in enumerate(unnamed):
            self._add(parts, recordings, next_number + offset, loc, path, raw, file_index)
        tracks = sort_tracks(pd.concat(parts, ignore_index=True))
        lanes = {number: LANES[info["location"]] for number, info in recordings.items()}
        return TrackData(validate_tracks(tracks, str(data_dir), lanes, paths), recordings)

    @staticmethod
    def _add(parts, recordings, number, loc, path, raw, file_index):
        if number in recordings:
            raise BadInput(path, f"recording {number} ({loc}) also comes from {recordings[number]['source']}")
        if len(raw) == 0:
            raise BadInput(path, "no rows for a usable vehicle")
        low = np.flatnonzero(raw["Vehicle_ID"].to_numpy() < 1)
        if low.size:
            row = raw.iloc[low[0]]
            raise BadInput(path, f"Vehicle_ID {row['Vehicle_ID']:g}: NGSIM numbers its vehicles from 1",
                           line=int(row["_line"]))
        key = ["Vehicle_ID", "Frame_ID"]
        dup = np.flatnonzero(raw.duplicated(key).to_numpy())
        if dup.size:
            row = raw.iloc[dup[0]]
            first = raw.loc[(raw[key] == row[key]).all(axis=1), "_line"].iloc[0]
            raise BadInput(path, f"duplicate (Vehicle_ID, Frame_ID) row: vehicle {int(row['Vehicle_ID'])} at frame "
                           f"{int(row['Frame_ID'])} is also on line {first}", line=int(row["_line"]))
        recordings[number] = {"location": loc, "source": path.name}
        parts.append(to_canonical(raw, number, file_index))
