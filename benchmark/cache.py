"""Preprocessed arrays cached as memory-mappable .npy files.

The key hashes the index code version, the adapter's fingerprint (its version, options and the
raw files' contents) and every protocol field that shapes the index (scoring-only fields excluded).
A directory is written under a temporary name and renamed into place: an interrupted build
leaves no half-written cache.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import fields
from pathlib import Path

import numpy as np

from benchmark.files import atomic_dir, atomic_write
from benchmark.windowing import SampleIndex, TrackArrays

INDEX_VERSION = "1"
SCORING_ONLY = {"name", "description", "error_frame", "horizon", "mode", "horizon_steps"}


def cache_root() -> Path:
    return Path(os.environ.get("BENCH_CACHE", Path.home() / ".cache" / "bat-bench"))


def index_key(fingerprint: str, protocol) -> str:
    shaping = {k: v for k, v in protocol.to_dict().items() if k not in SCORING_ONLY}
    text = json.dumps({"v": INDEX_VERSION, "data": fingerprint, "protocol": shaping}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _save(directory: Path, tracks: TrackArrays, index: SampleIndex, meta: dict):
    for prefix, obj in (("tracks", tracks), ("index", index)):
        for f in fields(obj):
            np.save(directory / f"{prefix}.{f.name}.npy", getattr(obj, f.name))
    (directory / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))


def _load(directory: Path):
    def read(cls, prefix):
        return cls(**{f.name: np.load(directory / f"{prefix}.{f.name}.npy", mmap_mode="r")
                      for f in fields(cls)})
    meta = json.loads((directory / "meta.json").read_text())
    meta["cache_dir"] = str(directory)          # where row features of this index are cached
    return read(TrackArrays, "tracks"), read(SampleIndex, "index"), meta


def load_or_build(adapter, data_dir, options: dict, protocol, rebuild=False, progress=True):
    """(TrackArrays, SampleIndex, meta) from the cache, building them on a miss.

    meta: {"key", "fingerprint", "recordings", "rows", "cache_dir"}.
    """
    fingerprint = adapter.fingerprint(data_dir, options)
    key = index_key(fingerprint, protocol)
    directory = cache_root() / "index" / f"{adapter.name}-{key}"
    if directory.is_dir() and not rebuild:
        return _load(directory)
    tracks, index, recordings = adapter.index(data_dir, options, protocol, progress=progress)
    meta = {"key": key, "fingerprint": fingerprint, "rows": int(len(tracks.frame)),
            "recordings": {str(k): v for k, v in recordings.items()}}
    with atomic_dir(directory) as tmp:
        _save(tmp, tracks, index, meta)
    return _load(directory)


def row_features_key(spec) -> str:
    """Cache key of a RowFeatureSpec: its name, version and params."""
    text = json.dumps({"name": spec.name, "version": spec.version, "params": spec.params}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_or_build_row_features(cache_dir, tracks: TrackArrays, protocol, spec, rebuild=False,
                               progress=True) -> np.ndarray:
    """(R, C) float32 per-row features of `spec` for the index cached in `cache_dir` (memory-mapped).

    Built once by `spec.build(tracks, protocol, progress)` and stored beside the index as
    features/<name>-<key>.npy (written to a temporary file and renamed: never half-written).
    A stored array of the wrong shape or dtype is rebuilt.
    """
    import sys

    from benchmark.errors import BenchError
    from benchmark.results import safe_name

    path = Path(cache_dir) / "features" / f"{safe_name(spec.name)}-{row_features_key(spec)}.npy"
    expected = (len(tracks.frame), spec.columns)
    if path.is_file() and not rebuild:
        values = np.load(path, mmap_mode="r")
        if values.shape == expected and values.dtype == np.float32:
            return values
        print(f"bench: warning: {path}: cached row features of shape {values.shape} ({values.dtype}), "
              f"expected {expected} float32; rebuilding", file=sys.stderr)
    values = np.asarray(spec.build(tracks, protocol, progress))
    if values.shape != expected or values.dtype != np.float32 or not np.isfinite(values).all():
        raise BenchError(f"row features '{spec.name}' built with shape {values.shape} ({values.dtype}); "
                         f"expected {expected} finite float32")
    with atomic_write(path) as fh:
        np.save(fh, values)
    return np.load(path, mmap_mode="r")
