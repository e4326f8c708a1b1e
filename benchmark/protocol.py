"""Evaluation protocols: every choice that shapes the numbers, in one frozen dataclass.

The preset `deo2018` reproduces the CS-LSTM reference pipeline (Deo & Trivedi 2018) for NGSIM,
with the keep / merge / left / right test subsets of Hasan et al. A protocol is stored in full in
every result, and its name is printed in every table caption.

`round2024` is the roundabout protocol (rounD has no lanes); its rules are stated in
benchmark.windowing under "Roundabout rules".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from benchmark.errors import BenchError, UnknownName
from benchmark.units import FT

SUBSETS = ("keep", "merge", "left", "right")  # codes 0..3 in the sample index


@dataclass(frozen=True)
class Protocol:
    """Windowing, labelling, splitting and scoring rules. Lengths in metres, times in frames.

    Frames are at the dataset's native rate `rate_hz`; windows step by `downsample` frames.
    """

    name: str = "deo2018"
    description: str = "CS-LSTM reference protocol (Deo & Trivedi 2018), NGSIM"
    rate_hz: float = 10.0
    downsample: int = 2
    hist_frames: int = 30          # t_h: history covers t - hist_frames .. t
    fut_frames: int = 50           # t_f: future covers t + downsample .. t + fut_frames
    horizon_steps: tuple = (4, 9, 14, 19, 24)   # 0-based future steps reported as 1..5 s
    # sample filter: track's (min_past_rows+1)-th frame <= t and its last frame > t + min_future_frames
    min_past_rows: int = 30
    min_future_frames: int = 1
    # split by vehicle id within each recording: id <= round(f1*max) train, <= round(f2*max) val
    split_rule: str = "vehicle-id-fraction"
    split_fractions: tuple = (0.7, 0.8)
    # training windows: every train_stride-th window of the train split (by frame: frame % stride
    # == 0); consecutive windows one frame apart are near-duplicates. 1 = every window (reference).
    # Validation and test keep every window.
    train_stride: int = 1
    # neighbour slots: grid_lanes columns (left, same, right) x grid_cells longitudinal cells.
    # lane-grid: by lane id and dy (grid_cell_m cells over +-grid_range_m);
    # nearest-k: the neighbour_k nearest vehicles closer than neighbour_radius_m (Euclidean), column by
    # lateral band (|dx| <= neighbour_band_m / 2 = same), cell by dy over +-neighbour_radius_m
    neighbour_layout: str = "lane-grid"     # lane-grid | nearest-k
    grid_lanes: int = 3
    grid_cells: int = 13
    grid_cell_m: float = 15 * FT
    grid_range_m: float = 90 * FT
    neighbour_radius_m: float = 30.0
    neighbour_k: int = 39
    neighbour_band_m: float = 3.5
    # coordinate frame of every batch: road (the track table's axes) | ego-heading (ego's heading at
    # t along +y, its right along +x). Heading: direction of the ego's displacement from the latest
    # row >= heading_frames rows back over which it travelled >= heading_min_travel_m
    frame: str = "road"
    heading_frames: int = 2
    heading_min_travel_m: float = 0.5
    # lateral label: lane-window (lane change within +-lat_window rows) | heading-change (turn over
    # rows t .. t + lat_window beyond +-lat_turn_deg: left if counter-clockwise);
    # longitudinal: speed-ratio (speeds along y) | path-speed-ratio (speeds along the driven path)
    lat_rule: str = "lane-window"
    lat_window: int = 40
    lat_turn_deg: float = 30.0
    lon_rule: str = "speed-ratio"
    lon_past: int = 30
    lon_future: int = 50
    brake_ratio: float = 0.8
    accel_ratio: float = 0.0       # 0 = no accelerate class; 1.25 in STDAN / BAT
    num_lat: int = 3
    num_lon: int = 2
    # lanes: every lane >= collapse_from becomes collapse_from, for the named locations
    lane_collapse: dict = field(default_factory=lambda: {"us-101": 6})
    merging_lane: dict = field(default_factory=lambda: {"us-101": 6, "i-80": 7})
    # maneuver subsets: hasan-last-future-lane (Hasan et al.: lane of the last row among rows
    # t+2 .. t+51 vs lane at t) | lateral-label (keep / left / right = the lateral label; no merge)
    subset_rule: str = "hasan-last-future-lane"
    subset_first: int = 2
    subset_last: int = 51
    # scoring
    error_frame: str = "cartesian"     # cartesian | polar
    horizon: str = "point"             # point | window
    mode: str = "predicted"            # predicted | oracle | best-of-k

    def __post_init__(self):
        if not (isinstance(self.train_stride, int) and self.train_stride >= 1):
            raise BenchError(f"protocol field train_stride must be an integer >= 1, got {self.train_stride!r}")

    @property
    def hist_len(self) -> int:
        return self.hist_frames // self.downsample + 1

    @property
    def fut_len(self) -> int:
        return self.fut_frames // self.downsample

    @property
    def num_neighbours(self) -> int:
        return self.grid_lanes * self.grid_cells

    @property
    def dt(self) -> float:
        """Seconds between two consecutive window points."""
        return self.downsample / self.rate_hz

    @property
    def horizons_s(self) -> list:
        return [round((s + 1) * self.dt, 6) for s in self.horizon_steps]

    @property
    def neighbour_cell_m(self) -> float:
        """Longitudinal slot size of the nearest-k layout: grid_cells cells span +-neighbour_radius_m."""
        return 2 * self.neighbour_radius_m / (self.grid_cells - 1)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict) -> Protocol:
        """The protocol stored in a result (`to_dict`), older spellings accepted; missing fields
        take their defaults (results written before the field existed)."""
        fields = {canonical_field(k): tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return cls(**fields)

    def replace(self, **changes) -> Protocol:
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, Protocol] = {
    "deo2018": Protocol(),
    "bat2024": Protocol(
        name="bat2024", description="BAT paper's stated setup (Liao et al. 2024): 3 lateral x 3 longitudinal "
        "maneuvers (brake < 0.8, accelerate > 1.25 speed ratio), t_h 3 s, t_f 5 s",
        accel_ratio=1.25, num_lon=3),
    "round2024": Protocol(
        name="round2024", description="BAT paper's rounD setup (t_h 2 s, t_f 4 s, 1-4 s horizons, 3 x 3 "
        "maneuvers) without lanes: 39 nearest neighbours within 30 m slotted by 3.5 m lateral bands x 5 m "
        "cells, ego-heading frame, lateral label = heading change over 4 s beyond +-30 deg, "
        "subsets keep / left / right from it",
        accel_ratio=1.25, num_lon=3, hist_frames=20, fut_frames=40, min_past_rows=20,
        horizon_steps=(4, 9, 14, 19), neighbour_layout="nearest-k", frame="ego-heading",
        lat_rule="heading-change", lon_rule="path-speed-ratio", subset_rule="lateral-label",
        lane_collapse={}, merging_lane={}),
    "hasan2021": Protocol(
        name="hasan2021", description="Hasan et al. evaluation (the code BAT's first release was built on): "
        "deo2018 windows and labels, horizon RMSE averaged over each 1 s window",
        horizon="window"),
}
PRESETS["from-file"] = Protocol(
    name="from-file", description="splits, maneuver labels and neighbour grids as given by pre-windowed "
    "CS-LSTM-layout .mat files (t_h 30, t_f 50, d_s 2 rows; keep/merge/left/right from the files' lanes)",
    split_rule="from-file", lat_rule="from-file", lon_rule="from-file")
PRESETS["from-file-stdan"] = PRESETS["from-file"].replace(
    name="from-file-stdan", description="as from-file, for STDAN / HLTP-layout files (3 longitudinal classes)",
    num_lon=3)

# The released BAT evaluation, as switches over any preset (see `bench audit`).
AS_RELEASED = {"mode": "oracle", "error_frame": "polar", "horizon": "window"}


# Older field spellings, still accepted in `--set` and in stored results.
FIELD_ALIASES = {"neighbor_layout": "neighbour_layout", "neighbor_radius_m": "neighbour_radius_m",
                 "neighbor_k": "neighbour_k", "neighbor_band_m": "neighbour_band_m"}


def canonical_field(name: str) -> str:
    """The current name of a protocol field given under an older spelling (else `name`)."""
    return FIELD_ALIASES.get(name, name)


def get_protocol(name: str) -> Protocol:
    if name not in PRESETS:
        raise UnknownName("protocol", name, PRESETS)
    return PRESETS[name]


def parse_value(text: str, current: Any) -> Any:
    """Parse `text` to the type of `current` (a protocol field's present value)."""
    if isinstance(current, bool):
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ValueError("expected true or false")
    if isinstance(current, int):
        return int(text)
    if isinstance(current, float):
        return float(text)
    if isinstance(current, tuple):
        kind = type(current[0]) if current else float
        return tuple(kind(v) for v in text.split(",") if v != "")
    if isinstance(current, dict):
        pairs = [p.split(":") for p in text.split(",") if p]
        return {k: int(v) for k, v in pairs}
    return text


def with_overrides(protocol: Protocol, overrides: dict[str, str]) -> Protocol:
    """Apply `--set key=value` overrides that name protocol fields; others are ignored here."""
    fields = {f.name: f for f in dataclasses.fields(protocol)}
    changes, given = {}, {}
    for key, text in overrides.items():
        name = canonical_field(key)
        if name not in fields:
            continue
        try:
            changes[name] = parse_value(text, getattr(protocol, name))
        except ValueError as exc:
            raise BenchError(f"--set {key}={text}: {exc}") from None
        given[name] = text
    if changes and "name" not in changes:
        changes["name"] = protocol.name + "+" + ",".join(f"{k}={given[k]}" for k in changes)
    return dataclasses.replace(protocol, **changes)
