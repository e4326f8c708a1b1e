"""A dataset report over the canonical track table, for any dataset (`bench data stats`).

`dataset_stats(data)` returns a JSON-ready dict; `format_stats(stats)` prints it. Keys:

- recordings, rows, vehicles: counts ((recording, vehicle_id) pairs are vehicles).
- vehicle_hours: sum over vehicles of last t - first t, in hours.
- vehicle_km: sum over consecutive rows of a vehicle of |dy| (longitudinal travel), in km.
- lane_changes: consecutive rows of one vehicle whose lanes differ (both lanes known, != 0);
  lane_changes_per_vehicle_km = lane_changes / vehicle_km. Both None when no lanes are known.
- merges_from_ramp: vehicles first seen in their location's on-ramp lane (ON_RAMP_LANE) and
  later seen in one of its through lanes (THROUGH_LANES); ramp_vehicles: vehicles first seen on
  the ramp. Both None when no recording's location has a ramp lane (reported as 'n/a').
- speed_by_recording {recording: m/s}, speed_by_lane {lane: m/s}, speed_by_lane_and_recording
  {recording: {lane: m/s}}: means of the per-row speeds.
- style_mix {style: vehicles} over the vehicles in the table, or None, read from
  data.meta["vehicles"] = {recording key: {vehicle id: {"style": name, ...} or name}}, where the
  recording key is the recording's source file name (as in sim-us101's meta.json) or its number.
Keys that are numbers in the table (recording, lane) are strings in the dict, as JSON needs.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from benchmark.data.base import TrackData
from benchmark.errors import BadInput

# On-ramp lane and the lanes a merging vehicle joins, by location (NGSIM Lane_ID coding).
ON_RAMP_LANE = {"us-101": 7, "i-80": 7}
THROUGH_LANES = {"us-101": range(1, 7), "i-80": range(1, 7)}


def dataset_stats(data: TrackData) -> dict:
    """The report's numbers for one dataset (see the module docstring for every key)."""
    tracks = data.tracks
    same_vehicle = _same_vehicle_as_previous(tracks)
    stats = {"recordings": int(tracks["recording"].nunique()), "rows": len(tracks),
             "vehicles": int(same_vehicle.size - same_vehicle.sum())}
    stats.update(_exposure(tracks, same_vehicle))
    stats.update(_lane_changes(tracks, same_vehicle, stats["vehicle_km"]))
    stats.update(_ramp_merges(data))
    stats.update(_speeds(tracks))
    stats["style_mix"] = _style_mix(data)
    return stats


def _same_vehicle_as_previous(tracks: pd.DataFrame) -> np.ndarray:
    """Per row: True when the previous row belongs to the same vehicle (rows sorted by schema)."""
    rec, veh = tracks["recording"].to_numpy(), tracks["vehicle_id"].to_numpy()
    if len(tracks) == 0:
        return np.zeros(0, bool)
    return np.r_[False, (rec[1:] == rec[:-1]) & (veh[1:] == veh[:-1])]


def _exposure(tracks: pd.DataFrame, same_vehicle: np.ndarray) -> dict:
    t, y = tracks["t"].to_numpy(), tracks["y"].to_numpy()
    dt = np.diff(t, prepend=t[:1])[same_vehicle]
    dy = np.abs(np.diff(y, prepend=y[:1]))[same_vehicle]
    return {"vehicle_hours": float(dt.sum() / 3600.0), "vehicle_km": float(dy.sum() / 1000.0)}


def _lane_changes(tracks: pd.DataFrame, same_vehicle: np.ndarray, vehicle_km: float) -> dict:
    lane = tracks["lane"].to_numpy()
    if not (lane != 0).any():
        return {"lane_changes": None, "lane_changes_per_vehicle_km": None}
    previous = np.r_[0, lane[:-1]]
    changes = int((same_vehicle & (lane != previous) & (lane != 0) & (previous != 0)).sum())
    rate = changes / vehicle_km if vehicle_km > 0 else None
    return {"lane_changes": changes, "lane_changes_per_vehicle_km": rate}


def _ramp_merges(data: TrackData) -> dict:
    """Vehicles that start on an on-ramp lane, and those of them later seen in a through lane."""
    tracks = data.tracks
    locations = {int(r): data.location_of(r) for r in tracks["recording"].unique()}
    with_ramp = {r for r, loc in locations.items() if loc in ON_RAMP_LANE}
    if not with_ramp:
        return {"merges_from_ramp": None, "ramp_vehicles": None}
    rows = tracks[tracks["recording"].isin(with_ramp)]
    loc = rows["recording"].map(locations)
    ramp_lane = loc.map(ON_RAMP_LANE).to_numpy()
    first_lane = rows.groupby(["recording", "vehicle_id"])["lane"].transform("first").to_numpy()
    starts_on_ramp = first_lane == ramp_lane
    through = np.zeros(len(rows), bool)
    for name, lanes in THROUGH_LANES.items():
        through |= (loc.to_numpy() == name) & np.isin(rows["lane"].to_numpy(), list(lanes))
    keys = rows[["recording", "vehicle_id"]]
    ramp_vehicles = keys[starts_on_ramp].drop_duplicates()
    merged = keys[starts_on_ramp & through].drop_duplicates()
    return {"merges_from_ramp": len(merged), "ramp_vehicles": len(ramp_vehicles)}


def _speeds(tracks: pd.DataFrame) -> dict:
    def as_dict(series: pd.Series) -> dict:
        return {str(k): float(v) for k, v in series.items()}

    by_both = tracks.groupby(["recording", "lane"])["speed"].mean().unstack()
    return {
        "speed_by_recording": as_dict(tracks.groupby("recording")["speed"].mean()),
        "speed_by_lane": as_dict(tracks.groupby("lane")["speed"].mean()),
        "speed_by_lane_and_recording": {str(r): as_dict(row.dropna()) for r, row in by_both.iterrows()},
    }


def _style_mix(data: TrackData) -> dict | None:
    """{style: vehicles} for the vehicles present in the table, from data.meta['vehicles']."""
    per_recording = data.meta.get("vehicles") if data.meta else None
    if not per_recording:
        return None
    number_of = {info.get("source"): int(r) for r, info in data.recordings.items()}
    present = data.tracks[["recording", "vehicle_id"]].drop_duplicates()
    labelled = []
    for key, vehicles in per_recording.items():
        recording = _recording_number(key, number_of, set(data.recordings))
        ids = np.fromiter((int(v) for v in vehicles), np.int64, len(vehicles))
        styles = [s["style"] if isinstance(s, dict) else s for s in vehicles.values()]
        labelled.append(pd.DataFrame({"recording": recording, "vehicle_id": ids, "style": styles}))
    table = present.merge(pd.concat(labelled, ignore_index=True), on=["recording", "vehicle_id"])
    return {str(k): int(v) for k, v in table["style"].value_counts().sort_index().items()}


def _recording_number(key, number_of: dict, numbers: set) -> int:
    if key in number_of:
        return number_of[key]
    if str(key).isdigit() and int(key) in numbers:
        return int(key)
    raise BadInput("dataset meta", f"vehicles: '{key}' is neither a recording's source file nor its number")


# ---------------------------------------------------------------------------------------------

def _number(value, fmt: str) -> str:
    return "n/a" if value is None else format(value, fmt)


def format_stats(stats: dict) -> str:
    """The report as text: totals, ramp merges, a lane x recording speed table and the style mix."""
    from tabulate import tabulate

    lines = [
        f"recordings        {stats['recordings']}",
        f"rows              {stats['rows']}",
        f"vehicles          {stats['vehicles']}",
        f"vehicle-hours     {stats['vehicle_hours']:.2f}",
        f"vehicle-km        {stats['vehicle_km']:.1f}",
        f"lane changes      {_number(stats['lane_changes'], 'd')} "
        f"({_number(stats['lane_changes_per_vehicle_km'], '.2f')} per vehicle-km)",
        _merge_line(stats),
        "",
        "mean speed (m/s) by lane and recording:",
        _speed_table(stats, tabulate),
    ]
    mix = stats.get("style_mix")
    if mix:
        total = sum(mix.values())
        lines += ["", "driver styles (ground truth):"]
        lines += [f"  {style:<12}{count:>7}  {100.0 * count / total:5.1f} %" for style, count in mix.items()]
    return "\n".join(lines)


def _merge_line(stats: dict) -> str:
    if stats["merges_from_ramp"] is None:
        return "merges from ramp  n/a (no recording's location has an on-ramp lane)"
    return (f"merges from ramp  {stats['merges_from_ramp']} of {stats['ramp_vehicles']} vehicles "
            "first seen on the on-ramp")


def _speed_table(stats: dict, tabulate) -> str:
    lanes = sorted(stats["speed_by_lane"], key=int)
    rows = []
    for rec, by_lane in sorted(stats["speed_by_lane_and_recording"].items(), key=lambda kv: int(kv[0])):
        cells = [_number(by_lane.get(lane), ".1f") for lane in lanes]
        rows.append([rec, *cells, f"{stats['speed_by_recording'][rec]:.1f}"])
    rows.append(["all", *[f"{stats['speed_by_lane'][lane]:.1f}" for lane in lanes], ""])
    headers = ["recording", *[f"lane {lane}" if lane != "0" else "no lane" for lane in lanes], "all lanes"]
    return tabulate(rows, headers=headers, tablefmt="simple")
