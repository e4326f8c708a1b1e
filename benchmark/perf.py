"""`bench perf`: performance figures, one group per entry point of the `bench.perf` group.

A group is a callable registered like a model, here or in a third-party package:

    [project.entry-points."bench.perf"]
    mygroup = "mypackage.perf:perf_figures"      # perf_figures(settings: PerfSettings) -> Iterable[Figure]

It returns (or yields) `Figure`s. Where two implementations are compared on the same work, a
figure carries the other one's value as `baseline` and `ratio` = value / baseline (or the
speed-up, as the figure's name says). A group that raises stops `bench perf` with a one-line
error naming the group (exit code 2): no figure is ever made up for a failure.

This module measures the core (group `core`: the sample index and batch gathering on generated
tracks) and imports no model package.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, fields

import numpy as np
import pandas as pd

from benchmark.data.base import TrackData
from benchmark.data.schema import sort_tracks, validate_tracks
from benchmark.errors import BenchError, UnknownName
from benchmark.protocol import Protocol
from benchmark.windowing import build_index, split_sets

ENTRY_POINT_GROUP = "bench.perf"


@dataclass(frozen=True)
class Figure(Mapping):
    """One measured figure. value and baseline are finite numbers in `unit`; note is free text.
    rounds, where two implementations were timed in turns: the ratio of each round's pair of passes
    (a shared machine's speed moves between rounds; their spread says how far `ratio` can be read).

    Also a read-only mapping of the keys `to_dict` gives (fig["value"], set(fig)), as figures were
    plain dicts before.
    """

    name: str
    value: float
    unit: str
    baseline: float | None = None
    ratio: float | None = None
    note: str | None = None
    rounds: tuple[float, ...] | None = None

    def __post_init__(self):
        for key in ("value", "baseline", "ratio"):
            number = getattr(self, key)
            if number is None and key != "value":
                continue
            if isinstance(number, bool) or not isinstance(number, int | float | np.number) \
                    or not math.isfinite(float(number)):
                raise BenchError(f"perf figure '{self.name}': {key} {number!r} is not a finite number")
            object.__setattr__(self, key, float(number))
        if not self.name or not self.unit:
            raise BenchError(f"perf figure {self.name!r}: name and unit must be non-empty")
        if (self.baseline is None) != (self.ratio is None):
            raise BenchError(f"perf figure '{self.name}': baseline and ratio go together")
        if self.rounds is not None:
            if self.ratio is None or not isinstance(self.rounds, list | tuple) or not self.rounds:
                raise BenchError(f"perf figure '{self.name}': rounds are a non-empty list of ratios, "
                                 "given with a ratio")
            if not all(isinstance(r, int | float | np.number) and not isinstance(r, bool)
                       and math.isfinite(float(r)) for r in self.rounds):
                raise BenchError(f"perf figure '{self.name}': rounds {list(self.rounds)!r} are not all finite numbers")
            object.__setattr__(self, "rounds", tuple(float(r) for r in self.rounds))

    def to_dict(self) -> dict:
        """{name, value, unit} plus baseline, ratio, note and rounds where set (the `--json` line)."""
        entry = {k: v for k, v in asdict(self).items() if v is not None or k in ("name", "value", "unit")}
        if "rounds" in entry:
            entry["rounds"] = list(entry["rounds"])
        return entry

    def __getitem__(self, key):
        return self.to_dict()[key]

    def __iter__(self):
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())

    @classmethod
    def from_dict(cls, entry: dict) -> Figure:
        """A Figure from a {name, value, unit, ...} dict (unknown keys are an error)."""
        known = {f.name for f in fields(cls)}
        extra = set(entry) - known
        if extra:
            raise BenchError(f"perf figure {entry.get('name')!r}: unknown keys {sorted(extra)}")
        return cls(**entry)

    def text(self) -> str:
        """The line `bench perf` prints without --json."""
        spread = ""
        if self.rounds:
            low, high, middle = min(self.rounds), max(self.rounds), float(np.median(self.rounds))
            spread = f", rounds {low:.2f}-{high:.2f}x (median {middle:.2f}x)"
        extra = f"  (baseline {self.baseline:.4g}, ratio {self.ratio:.2f}x{spread})" if self.ratio is not None else ""
        return f"{self.name}: {self.value:.4g} {self.unit}{extra}"


@dataclass(frozen=True)
class PerfSettings:
    """What `bench perf` passes to every group: rows of the generated indexing input, device, seed."""

    rows: int = 1_000_000
    device: str = "cpu"
    seed: int = 0


# ----------------------------------------------------------------------------------------------
# group "core": the sample index and batch gathering

def synthetic_tracks(rows: int, seed: int = 0, track_len: int = 400, recordings: int = 2) -> TrackData:
    """About `rows` rows of vehicles driving straight in five lanes at 10 Hz (perf input)."""
    rng = np.random.default_rng(seed)
    per_rec = max(1, rows // (recordings * track_len))
    parts = []
    for rec in range(1, recordings + 1):
        entry = np.sort(rng.integers(0, per_rec * 2, per_rec))   # ~15 m gaps per lane, NGSIM-like density
        lane = rng.integers(1, 6, per_rec)
        speed = rng.uniform(5, 25, per_rec)
        step = np.tile(np.arange(track_len), per_rec)
        parts.append(pd.DataFrame({
            "recording": rec, "vehicle_id": np.repeat(np.arange(1, per_rec + 1), track_len),
            "frame": np.repeat(entry, track_len) + step, "t": 0.0,
            "x": np.repeat((lane - 0.5) * 3.7, track_len),
            "y": step * 0.1 * np.repeat(speed, track_len), "lane": np.repeat(lane, track_len),
            "speed": np.repeat(speed, track_len), "accel": 0.0, "length": 4.5, "width": 1.8, "vclass": 2}))
    tracks = pd.concat(parts, ignore_index=True)
    del parts
    tracks["t"] = tracks["frame"] / 10.0
    tracks = tracks.astype({"recording": "int64", "vehicle_id": "int64", "frame": "int64", "lane": "int64",
                            "vclass": "int64", "accel": "float64", "length": "float64", "width": "float64"})
    recs = {r: {"location": "us-101"} for r in range(1, recordings + 1)}
    return TrackData(validate_tracks(sort_tracks(tracks)), recs)


def _status_kib(key: str) -> float | None:
    """A field of /proc/self/status in KiB (VmRSS, VmHWM), None where there is no such file."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return float(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak() -> bool:
    """Reset this process's peak resident memory (Linux clear_refs); False where not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _peak_mib() -> float:
    import resource

    hwm = _status_kib("VmHWM")
    return hwm / 1024 if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def kept_bytes(*objects) -> int:
    """Bytes of the numpy arrays held by the given dataclasses (TrackArrays, SampleIndex)."""
    return sum(getattr(obj, f.name).nbytes for obj in objects for f in fields(obj))


def core_figures(rows: int = 1_000_000, seed: int = 0) -> list[Figure]:
    """Index build rate, time, memory and kept bytes on `rows` generated rows; batch gathering rate."""
    data = synthetic_tracks(rows, seed)
    protocol = Protocol()
    peak_before = _peak_mib()
    rss_before = (_status_kib("VmRSS") or 0) / 1024
    reset = _reset_peak()
    start, cpu_start = time.perf_counter(), time.process_time()
    tracks, index = build_index(data, protocol)
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu_start
    build_peak = _peak_mib()
    n = len(tracks.frame)
    del data
    figs = [Figure(f"index build ({n:,} raw rows -> {len(index.row):,} samples)", n / seconds, "raw rows/s"),
            Figure(f"index build time for {n:,} raw rows", seconds, "s"),
            Figure(f"index build CPU time for {n:,} raw rows (this process, all threads; on a shared machine "
                   "closer to the idle wall time)", cpu_seconds, "s"),
            Figure("index bytes kept per raw row (track arrays + sample index)", kept_bytes(tracks, index) / n,
                   "B/row")]
    if reset:
        figs.append(Figure("index build memory above its input (peak resident during the build minus "
                           "resident before)", build_peak - rss_before, "MiB"))
    train = split_sets(tracks, index, protocol)["train"]
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(train))[:200_000]
    start = time.perf_counter()
    for i in range(0, len(order), 256):
        train.gather(order[i:i + 256])
    seconds = time.perf_counter() - start
    occupancy = float((index.nbr_rows >= 0).mean())
    figs.append(Figure(f"batch gathering (batch 256, shuffled, {occupancy:.0%} grid cells occupied)",
                       len(order) / seconds, "samples/s"))
    figs.append(Figure("peak resident memory of this process", max(peak_before, _peak_mib()), "MiB"))
    return figs


def core_perf(settings: PerfSettings) -> list[Figure]:
    """The `core` group."""
    return core_figures(settings.rows, settings.seed)


# ----------------------------------------------------------------------------------------------
# the registry

def groups() -> dict[str, Callable]:
    """{group name: loader} of the `bench.perf` entry points; `core` first, then by name.

    `core` is this module's own and is there even when the installed metadata predates the group.
    """
    from importlib.metadata import entry_points

    found = {ep.name: ep.load for ep in entry_points(group=ENTRY_POINT_GROUP)}
    found.setdefault("core", lambda: core_perf)
    return {name: found[name] for name in sorted(found, key=lambda n: (n != "core", n))}


def run_perf(rows: int = 1_000_000, only: str | None = None, device: str = "cpu",
             seed: int = 0) -> Iterator[Figure]:
    """Yield figures group by group (so a slow group does not hide the finished ones).

    A group that fails to load or raises stops the run with a BenchError naming it.
    """
    if rows < 1:
        raise BenchError(f"--rows {rows}: expected a positive number of rows")
    available = groups()
    chosen = list(available) if only is None else list(dict.fromkeys(g.strip() for g in only.split(",") if g.strip()))
    if not chosen:
        raise BenchError(f"--only {only!r}: expected one or more perf groups ({', '.join(available)})")
    for group in chosen:
        if group not in available:
            raise UnknownName("perf group", group, list(available))
    settings = PerfSettings(rows=rows, device=device, seed=seed)
    for group in chosen:
        yield from _run_group(group, available[group], settings)


def _run_group(group: str, loader: Callable, settings: PerfSettings) -> Iterator[Figure]:
    try:
        provider = loader()
        produced: Iterable = provider(settings)
        for fig in produced:
            if not isinstance(fig, Figure):
                raise BenchError(f"returned {fig!r}, not a benchmark.perf.Figure")
            yield fig
    except Exception as exc:  # one line naming the group; the cause is chained
        detail = str(exc) if isinstance(exc, BenchError) else f"{type(exc).__name__}: {exc}"
        raise BenchError(f"perf group '{group}' failed: {detail}") from exc
