"""`bench perf`: performance figures of the core and of the models that report their own.

Each figure is a dict {name, value, unit} plus {baseline, ratio} where two implementations are
compared on the same work.
"""

from __future__ import annotations

import resource
import time

import numpy as np
import pandas as pd

from benchmark.data.base import TrackData
from benchmark.data.schema import sort_tracks, validate_tracks
from benchmark.protocol import Protocol
from benchmark.windowing import build_index, split_sets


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
    tracks["t"] = tracks["frame"] / 10.0
    tracks = tracks.astype({"recording": "int64", "vehicle_id": "int64", "frame": "int64", "lane": "int64",
                            "vclass": "int64", "accel": "float64", "length": "float64", "width": "float64"})
    recs = {r: {"location": "us-101"} for r in range(1, recordings + 1)}
    return TrackData(validate_tracks(sort_tracks(tracks)), recs)


def core_figures(rows: int = 1_000_000) -> list[dict]:
    data = synthetic_tracks(rows)
    protocol = Protocol()
    start = time.perf_counter()
    tracks, index = build_index(data, protocol)
    seconds = time.perf_counter() - start
    n = len(tracks.frame)
    figs = [{"name": f"index build ({n:,} raw rows -> {len(index.row):,} samples)", "value": n / seconds,
             "unit": "raw rows/s"},
            {"name": f"index build time for {n:,} raw rows", "value": seconds, "unit": "s"}]
    train = split_sets(tracks, index, protocol)["train"]
    rng = np.random.default_rng(0)
    order = rng.permutation(len(train))[:200_000]
    start = time.perf_counter()
    for i in range(0, len(order), 256):
        train.gather(order[i:i + 256])
    seconds = time.perf_counter() - start
    occupancy = float((index.nbr_rows >= 0).mean())
    figs.append({"name": f"batch gathering (batch 256, shuffled, {occupancy:.0%} grid cells occupied)",
                 "value": len(order) / seconds, "unit": "samples/s"})
    figs.append({"name": "peak resident memory of this process", "value":
                 resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "unit": "MiB"})
    return figs


def _optional(module: str, function: str):
    """Figures of a model package that provides them; a clear figure when it fails."""
    import importlib

    try:
        return getattr(importlib.import_module(module), function)()
    except Exception as exc:  # noqa: BLE001 - one failing group must not hide the others' figures
        return [{"name": f"{module}.{function} unavailable: {exc}", "value": float("nan"), "unit": "-"}]


GROUPS = {
    "core": None,
    "immkf": ("baselines.immkf", "immkf_perf_figures"),
    "graph": ("bat.perf", "graph_perf_figures"),
    "neural": ("baselines.neural_perf", "baseline_perf_figures"),
    "bat": ("bat.perf_model", "bat_perf_figures"),
}


def run_perf(rows: int = 1_000_000, only: str | None = None):
    """Yield figures group by group (so a slow group does not hide the finished ones)."""
    chosen = only.split(",") if only else list(GROUPS)
    for group in chosen:
        if group not in GROUPS:
            from benchmark.errors import UnknownName
            raise UnknownName("perf group", group, GROUPS)
        if group == "core":
            yield from core_figures(rows)
        else:
            yield from _optional(*GROUPS[group])
