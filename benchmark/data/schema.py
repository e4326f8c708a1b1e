"""The canonical track table shared by every dataset adapter.

One row per (recording, vehicle, frame). Units are SI and fixed here; adapters convert at their
boundary and nothing downstream converts again.

| column     | dtype   | unit / meaning                                                  |
|------------|---------|-----------------------------------------------------------------|
| recording  | int64   | recording number (1-based, in the dataset's standard order)     |
| vehicle_id | int64   | vehicle id, unique within a recording                           |
| frame      | int64   | frame number at the dataset's native rate                       |
| t          | float64 | seconds since the recording's first frame                       |
| x          | float64 | m, lateral, grows to the right of the driving direction         |
| y          | float64 | m, longitudinal, grows in the driving direction                 |
| lane       | int64   | lane number, 1 = leftmost (0 = no lane information)             |
| speed      | float64 | m/s                                                             |
| accel      | float64 | m/s^2                                                           |
| length     | float64 | m                                                               |
| width      | float64 | m                                                               |
| vclass     | int64   | 1 motorcycle, 2 car, 3 truck (NGSIM coding); 0 unknown          |

Rows are sorted by (recording, vehicle_id, frame), which makes every vehicle's rows contiguous.
"""

import numpy as np
import pandas as pd

from benchmark.errors import BadInput

TRACK_DTYPES = {
    "recording": "int64",
    "vehicle_id": "int64",
    "frame": "int64",
    "t": "float64",
    "x": "float64",
    "y": "float64",
    "lane": "int64",
    "speed": "float64",
    "accel": "float64",
    "length": "float64",
    "width": "float64",
    "vclass": "int64",
}
TRACK_COLUMNS = tuple(TRACK_DTYPES)
KEY = ["recording", "vehicle_id", "frame"]


def _rows(index, limit=5):
    shown = ", ".join(str(i) for i in index[:limit])
    return shown + (f" (+{len(index) - limit} more)" if len(index) > limit else "")


def validate_tracks(tracks: pd.DataFrame, source="track table") -> pd.DataFrame:
    """Check `tracks` against the schema; return it unchanged or raise BadInput naming rows.

    Checks: every column present with its dtype, finite positions, no duplicate
    (recording, vehicle_id, frame), and frames strictly increasing within each vehicle in row order.
    """
    missing = [c for c in TRACK_COLUMNS if c not in tracks.columns]
    if missing:
        raise BadInput(source, f"missing columns {missing}; expected {list(TRACK_COLUMNS)}")
    for col, dtype in TRACK_DTYPES.items():
        if str(tracks[col].dtype) != dtype:
            raise BadInput(source, f"expected dtype {dtype}, got {tracks[col].dtype}", column=col)
    for col in ("t", "x", "y"):
        bad = np.flatnonzero(~np.isfinite(tracks[col].to_numpy()))
        if bad.size:
            raise BadInput(source, f"non-finite {col} in rows {_rows(bad)}", column=col)
    dup = np.flatnonzero(tracks.duplicated(KEY, keep="first").to_numpy())
    if dup.size:
        raise BadInput(source, f"duplicate (recording, vehicle_id, frame) in rows {_rows(dup)}")
    rec, veh, frame = (tracks[c].to_numpy() for c in KEY)
    same_vehicle = (rec[1:] == rec[:-1]) & (veh[1:] == veh[:-1])
    bad = np.flatnonzero(same_vehicle & (frame[1:] <= frame[:-1])) + 1
    if bad.size:
        raise BadInput(source, f"frames not increasing within a vehicle in rows {_rows(bad)}")
    starts = np.r_[True, ~same_vehicle]
    key = rec[starts].astype(np.int64), veh[starts].astype(np.int64)
    pairs = pd.DataFrame({"r": key[0], "v": key[1]})
    split = np.flatnonzero(pairs.duplicated().to_numpy())
    if split.size:
        first_rows = np.flatnonzero(starts)[split]
        raise BadInput(source, f"a vehicle's rows are not contiguous (rows {_rows(first_rows)}); "
                       "sort by (recording, vehicle_id, frame)")
    return tracks


def empty_tracks() -> pd.DataFrame:
    """A zero-row table with the canonical columns and dtypes."""
    return pd.DataFrame({c: pd.Series(dtype=d) for c, d in TRACK_DTYPES.items()})


def sort_tracks(tracks: pd.DataFrame) -> pd.DataFrame:
    """Sort by (recording, vehicle_id, frame) with a fresh 0..N-1 index, columns in schema order."""
    out = tracks.loc[:, list(TRACK_COLUMNS)].sort_values(KEY, kind="stable")
    return out.reset_index(drop=True)
