"""Evaluation protocols: every choice that shapes the numbers, in one frozen dataclass.

The preset `deo2018` reproduces the CS-LSTM reference pipeline (Deo & Trivedi 2018) for NGSIM,
with the keep / merge / left / right test subsets of Hasan et al. A protocol is stored in full in
every result, and its name is printed in every table caption.

`round2024` is the roundabout protocol (rounD has no lanes); its rules are stated in
benchmark.windowing under "Roundabout rules".

Every field's type, range or set of values is declared once, in FIELD_OPTIONS, and checked with
the rules that tie fields together by `Protocol.validate` (called on every `--set` override and
by the runner before any data is loaded).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from benchmark.errors import BenchError, UnknownName
from benchmark.options import Option, parse_scalar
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
    # cross-validation folds (vehicle-id-fraction only): with split_folds K > 1 the ids of each
    # recording fall in 2K bins with edges round(j / 2K * max id); fold k (0 .. K-1) tests on bins
    # 2(K-k)-1 and 2(K-k), validates on the bin below (wrapping) and trains on the rest, so over the
    # K folds every vehicle is tested once (K = 5: 70 / 10 / 20 %, fold 0 = the reference split;
    # split_fractions must keep their default). 1 = the reference rule
    split_folds: int = 1
    split_fold: int = 0
    # training windows: every train_stride-th window of the train split (by frame: frame % stride
    # == 0); consecutive windows one frame apart are near-duplicates. 1 = every window (reference).
    # Validation keeps every window.
    train_stride: int = 1
    # scored windows: every test_stride-th window of the test split (frame % test_stride == 0);
    # 1 = every window (reference). The default run's demo scores every 10th (1 s apart).
    test_stride: int = 1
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
    # which vehicles may be neighbours: same-split (the reference's per-split track context: only
    # vehicles of the ego's split) | all (every vehicle on the road; only the split's own vehicles
    # are samples, so scoring is unchanged in kind)
    context_vehicles: str = "same-split"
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
        for name in ("train_stride", "test_stride"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise BenchError(f"protocol field {name} must be an integer >= 1, got {value!r}")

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
        """The fields (tuples as lists); a field added after results were stored (LATER_FIELDS) only
        when it differs from its default, so that every earlier result keeps its key."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if k not in LATER_FIELDS or v != LATER_FIELDS[k]}

    @classmethod
    def from_dict(cls, values: dict) -> Protocol:
        """The protocol stored in a result (`to_dict`), older spellings accepted; missing fields
        take their defaults (results written before the field existed)."""
        fields = {canonical_field(k): tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return cls(**fields)

    def replace(self, **changes) -> Protocol:
        return dataclasses.replace(self, **changes)

    def validate(self) -> Protocol:
        """This protocol, or BenchError naming the first field (or pair of fields) that is of the
        wrong type, out of range, not one of its values, or inconsistent with another."""
        def fail(what):
            raise BenchError(f"protocol {self.name}: {what}")

        for name, option in FIELD_OPTIONS.items():
            value = getattr(self, name)
            try:
                option.parse(value)
            except ValueError as exc:
                fail(f"{name}={_show(value)}: {exc}")
        if not self.name:
            fail("name is empty")
        if self.hist_frames < self.downsample or self.fut_frames < self.downsample:
            fail(f"hist_frames ({self.hist_frames}) and fut_frames ({self.fut_frames}) must be >= downsample "
                 f"({self.downsample}): a window needs two history points and one future point")
        steps = self.horizon_steps
        if (not isinstance(steps, tuple) or not steps
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in steps)):
            fail(f"horizon_steps={_show(steps)}: expected one or more integers")
        if not all(0 <= v < self.fut_len for v in steps) or list(steps) != sorted(set(steps)):
            fail(f"horizon_steps={_show(steps)}: expected increasing steps in 0..{self.fut_len - 1} "
                 f"(fut_frames {self.fut_frames} / downsample {self.downsample} = {self.fut_len} future steps)")
        fractions = self.split_fractions
        if (not isinstance(fractions, tuple) or len(fractions) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in fractions)):
            fail(f"split_fractions={_show(fractions)}: expected two numbers")
        if self.split_rule == "vehicle-id-fraction" and not 0 <= fractions[0] <= fractions[1] <= 1:
            fail(f"split_fractions={_show(fractions)}: expected 0 <= train <= validation <= 1 (cumulative "
                 "fractions of the vehicle ids; the rest is test)")
        if self.split_folds > 1 and self.split_rule != "vehicle-id-fraction":
            fail(f"split_folds={self.split_folds}: folds rotate the vehicle-id-fraction rule, not "
                 f"split_rule={self.split_rule}")
        if self.split_folds > 1 and fractions != Protocol.split_fractions:
            fail(f"split_fractions={_show(fractions)} with split_folds={self.split_folds}: the folds cut "
                 f"their own 2 x {self.split_folds} bins and do not read split_fractions; leave them at "
                 f"{_show(Protocol.split_fractions)}")
        if not 0 <= self.split_fold < self.split_folds:
            fail(f"split_fold={self.split_fold}: expected a fold in 0..{self.split_folds - 1} "
                 f"(split_folds={self.split_folds})")
        if self.num_lat != 3:
            fail(f"num_lat={self.num_lat}: every lateral rule gives 3 classes (keep, left, right)")
        if self.accel_ratio and self.accel_ratio <= self.brake_ratio:
            fail(f"accel_ratio ({self.accel_ratio}) must be 0 (no accelerate class) or above brake_ratio "
                 f"({self.brake_ratio})")
        if self.lon_rule == "from-file":
            if self.num_lon not in (2, 3):
                fail(f"num_lon={self.num_lon}: expected 2 or 3 longitudinal classes")
        elif self.num_lon != (3 if self.accel_ratio else 2):
            fail(f"num_lon={self.num_lon}: accel_ratio={self.accel_ratio} gives {3 if self.accel_ratio else 2} "
                 "longitudinal classes (normal, brake" + (", accelerate)" if self.accel_ratio else ")"))
        if self.subset_first > self.subset_last:
            fail(f"subset_first ({self.subset_first}) must be <= subset_last ({self.subset_last})")
        if self.neighbour_layout == "nearest-k":
            if self.grid_cells < 2:
                fail(f"grid_cells={self.grid_cells}: the nearest-k layout needs >= 2 cells")
            if self.neighbour_k > self.num_neighbours:
                fail(f"neighbour_k={self.neighbour_k}: at most the grid's {self.num_neighbours} slots")
        for name in ("lane_collapse", "merging_lane"):
            value = getattr(self, name)
            if not isinstance(value, dict) or not all(
                    isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool) and v >= 1
                    for k, v in value.items()):
                fail(f"{name}={_show(value)}: expected location:lane pairs with lanes >= 1")
        return self


# The type, range or values of every scalar field (tuple and dict fields: Protocol.validate).
_COUNT, _POSITIVE = Option(int, low=1), Option(float, low=0, above=True)
FIELD_OPTIONS: dict[str, Option] = {
    "name": Option(str), "description": Option(str),
    "rate_hz": _POSITIVE, "downsample": _COUNT, "hist_frames": _COUNT, "fut_frames": _COUNT,
    "min_past_rows": Option(int, low=0), "min_future_frames": Option(int, low=0),
    "split_rule": Option(str, choices=("vehicle-id-fraction", "from-file")),
    "split_folds": _COUNT, "split_fold": Option(int, low=0),
    "context_vehicles": Option(str, choices=("same-split", "all")),
    "train_stride": _COUNT, "test_stride": _COUNT,
    "neighbour_layout": Option(str, choices=("lane-grid", "nearest-k")),
    "grid_lanes": _COUNT, "grid_cells": _COUNT, "grid_cell_m": _POSITIVE, "grid_range_m": _POSITIVE,
    "neighbour_radius_m": _POSITIVE, "neighbour_k": _COUNT, "neighbour_band_m": _POSITIVE,
    "frame": Option(str, choices=("road", "ego-heading")),
    "heading_frames": _COUNT, "heading_min_travel_m": _POSITIVE,
    "lat_rule": Option(str, choices=("lane-window", "heading-change", "from-file")),
    "lat_window": _COUNT, "lat_turn_deg": Option(float, low=0, high=180, above=True),
    "lon_rule": Option(str, choices=("speed-ratio", "path-speed-ratio", "from-file")),
    "lon_past": _COUNT, "lon_future": _COUNT,
    "brake_ratio": _POSITIVE, "accel_ratio": Option(float, low=0),
    "num_lat": _COUNT, "num_lon": _COUNT,
    "subset_rule": Option(str, choices=("hasan-last-future-lane", "lateral-label")),
    "subset_first": _COUNT, "subset_last": _COUNT,
    "error_frame": Option(str, choices=("cartesian", "polar")),
    "horizon": Option(str, choices=("point", "window")),
    "mode": Option(str, choices=("predicted", "oracle", "best-of-k")),
}


# Fields added after results had been stored, with their defaults: `Protocol.to_dict` leaves them
# out at these values, so that the results (and checkpoints) keyed before keep their keys.
LATER_FIELDS = {"split_folds": 1, "split_fold": 0}


def _show(value) -> str:
    if isinstance(value, tuple | list):
        return ",".join(str(v) for v in value)
    if isinstance(value, dict):
        return ",".join(f"{k}:{v}" for k, v in value.items())
    return str(value)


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


def parse_value(text: str, current: Any, name: str | None = None) -> Any:
    """Parse `text` as the protocol field `name` declares (FIELD_OPTIONS), else to the type of
    `current` (its present value); ValueError saying what was expected."""
    if name in FIELD_OPTIONS:
        return FIELD_OPTIONS[name].parse(text)
    if isinstance(current, tuple):
        kind = type(current[0]) if current else float
        try:
            return tuple(parse_scalar(v, kind) for v in text.split(",") if v.strip() != "")
        except ValueError as exc:
            raise ValueError(f"{exc} in each comma-separated item") from None
    if isinstance(current, dict):
        out = {}
        for pair in (p for p in text.split(",") if p.strip()):
            key, sep, lane = pair.partition(":")
            if not sep or not key.strip():
                raise ValueError("expected location:lane pairs, e.g. us-101:6")
            try:
                out[key.strip()] = parse_scalar(lane, int)
            except ValueError:
                raise ValueError(f"lane '{lane}' of {key.strip()}: expected an integer") from None
        return out
    return parse_scalar(text, type(current) if isinstance(current, bool | int | float) else str)


def with_overrides(protocol: Protocol, overrides: dict[str, str]) -> Protocol:
    """Apply `--set key=value` overrides that name protocol fields (others are ignored here) and
    validate the result: BenchError naming the override or the field that is wrong."""
    fields = {f.name: f for f in dataclasses.fields(protocol)}
    changes, given = {}, {}
    for key, text in overrides.items():
        name = canonical_field(key)
        if name not in fields:
            continue
        try:
            changes[name] = parse_value(text, getattr(protocol, name), name)
        except ValueError as exc:
            raise BenchError(f"--set {key}={text}: {exc}") from None
        given[name] = text
    if changes and "name" not in changes:
        # in the fields' declared order, not the command line's: the same protocol gets one name
        # (and so one result key and one leaderboard group) however its --set pairs are ordered
        named = [name for name in fields if name in changes]
        changes["name"] = protocol.name + "+" + ",".join(f"{k}={given[k]}" for k in named)
    return dataclasses.replace(protocol, **changes).validate()
