"""Preprocessed arrays cached as memory-mappable .npy files.

The key hashes the index code version, the adapter's fingerprint (its version, options and the
raw files' contents) and every protocol field that shapes the index (scoring-only fields excluded).
A directory is written under a temporary name and renamed into place: an interrupted build
leaves no half-written cache (and its temporary directory is removed by the next build).

meta.json stores the size and CRC-32 of every array (benchmark.storage); both are checked on every
load. An entry that fails the check (truncated, overwritten, missing file, unreadable meta.json)
gives one warning and is rebuilt. Row features carry the same record in a sidecar .json.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np

from benchmark.errors import BenchError
from benchmark.files import atomic_dir, atomic_write
from benchmark.storage import check_files, check_writable_dir, describe, file_record, record_files
from benchmark.windowing import SampleIndex, TrackArrays

INDEX_VERSION = "1"
SCORING_ONLY = {"name", "description", "error_frame", "horizon", "mode", "horizon_steps"}


def cache_root() -> Path:
    """BENCH_CACHE, or ~/.cache/bat-bench where it is unset or empty (an empty value is not the
    current folder)."""
    return Path(os.environ.get("BENCH_CACHE") or Path.home() / ".cache" / "bat-bench")


def check_cache_root() -> Path:
    """`cache_root()`, once it is known to be (or to be creatable as) a writable directory; else a
    BenchError in one line that names BENCH_CACHE when the folder came from it."""
    root = cache_root()
    try:
        check_writable_dir(root, flag="cache folder")
    except BenchError as exc:
        raise BenchError(f"{exc} (set by BENCH_CACHE)" if os.environ.get("BENCH_CACHE") else str(exc)) from None
    return root


def index_key(fingerprint: str, protocol) -> str:
    shaping = {k: v for k, v in protocol.to_dict().items() if k not in SCORING_ONLY}
    text = json.dumps({"v": INDEX_VERSION, "data": fingerprint, "protocol": shaping}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class CorruptCache(Exception):
    """A cache entry that does not match what was written; the message says what differs."""


def warn(text: str) -> None:
    print(f"bench: warning: {text}", file=sys.stderr)


def _save(directory: Path, tracks: TrackArrays, index: SampleIndex, meta: dict):
    names = []
    for prefix, obj in (("tracks", tracks), ("index", index)):
        for f in fields(obj):
            name = f"{prefix}.{f.name}.npy"
            np.save(directory / name, getattr(obj, f.name))
            names.append(name)
    meta = dict(meta, checksums=record_files(directory, names))
    (directory / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))


def _load(directory: Path):
    """(tracks, index, meta) of a cache entry; CorruptCache unless every array matches its record."""
    try:
        meta = json.loads((directory / "meta.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorruptCache(f"meta.json is unreadable ({getattr(exc, 'msg', None) or exc})") from None
    if not isinstance(meta, dict):
        raise CorruptCache("meta.json is not an object")
    problem = check_files(directory, meta.get("checksums"))
    if problem:
        raise CorruptCache(describe(problem))
    expected = {f"{prefix}.{f.name}.npy" for prefix, cls in (("tracks", TrackArrays), ("index", SampleIndex))
                for f in fields(cls)}
    if set(meta["checksums"]) != expected:
        raise CorruptCache("its arrays are not the ones this version stores")

    def read(cls, prefix):
        return cls(**{f.name: np.load(directory / f"{prefix}.{f.name}.npy", mmap_mode="r")
                      for f in fields(cls)})
    try:
        tracks, index = read(TrackArrays, "tracks"), read(SampleIndex, "index")
    except (OSError, ValueError) as exc:
        raise CorruptCache(f"an array cannot be read ({exc})") from None
    meta.pop("checksums")
    meta["cache_dir"] = str(directory)          # where row features of this index are cached
    return tracks, index, meta


def load_or_build(adapter, data_dir, options: dict, protocol, rebuild=False, progress=True):
    """(TrackArrays, SampleIndex, meta) from the cache, building them on a miss.

    meta: {"key", "fingerprint", "recordings", "rows", "cache_dir"}. A corrupt entry is rebuilt
    after one warning.
    """
    fingerprint = adapter.fingerprint(data_dir, options)
    key = index_key(fingerprint, protocol)
    directory = cache_root() / "index" / f"{adapter.name}-{key}"
    if directory.is_dir() and not rebuild:
        try:
            return _load(directory)
        except CorruptCache as exc:
            warn(f"{directory}: corrupt cache entry ({exc}); rebuilding it")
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
    features/<name>-<key>.npy (written to a temporary file and renamed: never half-written) with
    its size and CRC-32 in features/<name>-<key>.json. A stored array that does not match its
    record, or of the wrong shape or dtype, is rebuilt after one warning.
    """
    from benchmark.errors import BenchError
    from benchmark.results import safe_name

    path = Path(cache_dir) / "features" / f"{safe_name(spec.name)}-{row_features_key(spec)}.npy"
    record_path = path.with_suffix(".json")
    expected = (len(tracks.frame), spec.columns)
    if path.is_file() and not rebuild:
        problem = _row_features_problem(path, record_path, expected)
        if problem is None:
            return np.load(path, mmap_mode="r")
        warn(f"{path}: {problem}; rebuilding")
    values = np.asarray(spec.build(tracks, protocol, progress))
    if values.shape != expected or values.dtype != np.float32 or not np.isfinite(values).all():
        raise BenchError(f"row features '{spec.name}' built with shape {values.shape} ({values.dtype}); "
                         f"expected {expected} finite float32")
    with atomic_write(path) as fh:
        np.save(fh, values)
    with atomic_write(record_path, "w") as fh:       # after the array: a missing record means rebuild
        json.dump(file_record(path), fh)
    return np.load(path, mmap_mode="r")


def _row_features_problem(path: Path, record_path: Path, expected: tuple) -> str | None:
    """None if the stored row features match their record, shape and dtype; else what is wrong."""
    try:
        record = json.loads(record_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return f"cached row features without a readable checksum record ({record_path.name})"
    problem = check_files(path.parent, {path.name: record})
    if problem:
        return f"cached row features: {describe(problem)}"
    try:
        values = np.load(path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        return f"cached row features cannot be read ({exc})"
    if values.shape != expected or values.dtype != np.float32:
        return (f"cached row features of shape {values.shape} ({values.dtype}), expected {expected} float32")
    return None
