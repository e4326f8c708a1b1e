"""Stored test predictions: one directory of .npy arrays per result, so scoring can be redone
(other mode selection, error frame or horizon rule) without retraining.

Layout of `<result>.preds/`: ids (N, 3) int64; lat, lon (N,) int64; subset (N,) int8;
fut (N, T, 2), fut_mask (N, T); hist (N, H, 2); nbr_pos (N, G, 2) neighbour positions at t and
nbr_mask (N, G); mu, sigma (N, K, T, 2), rho (N, K, T), probs (N, K) float32; optional
lat_probs, lon_probs; every array of Prediction.extras under its own name (step_probs, point,
attention, filtered_probs, ...); mode_maneuvers (K, 2); checksums.json, the size and CRC-32 of
every array (benchmark.storage).

Arrays are appended to their files batch by batch (plain writes, not memory maps: a full disk is
an error, not a bus error) into a temporary sibling directory (benchmark.files), which is renamed
into place when complete. The size of the whole directory is known at the first batch; it is
checked against the free space, and the files are allocated, before anything is written. A
temporary directory left by a killed run is removed by the next writer of the same result.

`load_predictions` checks every array against checksums.json: a corrupted, truncated or missing
array is BadInput (one line naming the file).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import sys
import zlib
from pathlib import Path

import numpy as np

from benchmark.contracts import Batch, Prediction
from benchmark.errors import BadInput, BenchError
from benchmark.files import replace_dir, temporary_sibling_dir
from benchmark.storage import check_files, check_free_space, file_record, write_error

CHECKSUMS = "checksums.json"

OPTIONAL = ("lat_probs", "lon_probs")
# the arrays that are not a model's extras: every other array of a directory is one
STORED = ("ids", "lat", "lon", "subset", "fut", "fut_mask", "hist", "nbr_pos", "nbr_mask", "mu", "sigma", "rho",
          "probs", *OPTIONAL, "mode_maneuvers")


def preds_dir(result_json: Path) -> Path:
    return Path(result_json).with_suffix(".preds")


def _arrays(pred: Prediction, batch: Batch) -> dict:
    out = {"ids": batch.ids, "lat": batch.lat, "lon": batch.lon, "subset": batch.subset,
           "fut": batch.fut, "fut_mask": batch.fut_mask, "hist": batch.hist,
           "nbr_pos": batch.nbrs[:, :, -1], "nbr_mask": batch.nbr_mask,
           "mu": pred.mu, "sigma": pred.sigma, "rho": pred.rho, "probs": pred.probs}
    for name in OPTIONAL:
        if getattr(pred, name) is not None:
            out[name] = getattr(pred, name)
    for name, value in pred.extras.items():
        if name in STORED:
            raise BenchError(f"a model returned an extra named '{name}', the name of a stored array; rename it")
        out[name] = value
    return {k: (np.asarray(v, np.float32) if np.asarray(v).dtype.kind == "f" else np.asarray(v))
            for k, v in out.items()}


class _ArrayFile:
    """One .npy file written sequentially, its CRC-32 kept as it goes."""

    def __init__(self, path: Path, dtype: np.dtype, shape: tuple):
        self.path, self.dtype, self.shape = path, np.dtype(dtype), shape
        header = _npy_header(self.dtype, shape)
        self.size = len(header) + int(np.prod(shape, dtype=np.int64)) * self.dtype.itemsize
        self.fh = open(path, "wb")
        self.crc = 0
        self._write(header)

    def allocate(self):
        """Reserve the file's blocks now, so that a full disk shows before any array is written."""
        if hasattr(os, "posix_fallocate"):
            try:
                os.posix_fallocate(self.fh.fileno(), 0, self.size)
            except OSError as exc:
                if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                    raise                   # else not supported by this file system: write as we go

    def _write(self, data):
        self.fh.write(data)
        self.crc = zlib.crc32(data, self.crc)

    def append(self, values: np.ndarray):
        self._write(memoryview(np.ascontiguousarray(values, dtype=self.dtype)).cast("B"))

    def close(self) -> dict:
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()
        return {"size": self.size, "crc32": f"{self.crc & 0xFFFFFFFF:08x}"}


def _npy_header(dtype: np.dtype, shape: tuple) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": tuple(shape)})
    return buf.getvalue()


class PredictionWriter:
    """Stream batches of (Prediction, Batch) into `<result>.preds/` for n samples in total.

    Every OSError (full disk, read-only or vanished folder) becomes one BenchError naming the
    folder; `abort` removes the temporary directory.
    """

    def __init__(self, target: Path, n: int):
        self.target, self.n, self.filled, self.files = Path(target), n, 0, {}
        try:
            self.tmp = temporary_sibling_dir(self.target)
        except OSError as exc:
            raise write_error(self.target.parent, exc) from None
        self.mode_maneuvers = None

    def add(self, pred: Prediction, batch: Batch):
        try:
            self._add(pred, batch)
        except OSError as exc:
            raise write_error(self.target, exc, "cannot write the predictions") from None

    def _add(self, pred, batch):
        arrays = _arrays(pred, batch)
        if not self.files:
            shapes = {k: (self.n,) + v.shape[1:] for k, v in arrays.items()}
            need = sum(len(_npy_header(v.dtype, shapes[k])) + int(np.prod(shapes[k])) * v.dtype.itemsize
                       for k, v in arrays.items())
            check_free_space(self.target.parent, need, f"the predictions {self.target.name}")
            for k, v in arrays.items():
                self.files[k] = _ArrayFile(self.tmp / f"{k}.npy", v.dtype, shapes[k])
            for f in self.files.values():
                f.allocate()
        stop = self.filled + len(batch)
        if stop > self.n or set(arrays) != set(self.files):
            raise BenchError(f"prediction writer: batch of {len(batch)} with arrays {sorted(arrays)} does not "
                             f"fit the {self.n} samples with arrays {sorted(self.files)}")
        for k, v in arrays.items():
            self.files[k].append(v)
        self.filled = stop
        self.mode_maneuvers = pred.mode_maneuvers

    def close(self):
        if self.filled != self.n:
            raise RuntimeError(f"prediction writer got {self.filled} of {self.n} samples")
        try:
            records = {f"{k}.npy": f.close() for k, f in self.files.items()}
            self.files.clear()
            if self.mode_maneuvers is not None:
                path = self.tmp / "mode_maneuvers.npy"
                np.save(path, np.asarray(self.mode_maneuvers))
                records[path.name] = file_record(path)
            (self.tmp / CHECKSUMS).write_text(json.dumps(records, indent=1, sort_keys=True) + "\n")
            replace_dir(self.tmp, self.target)
        except OSError as exc:
            raise write_error(self.target, exc, "cannot write the predictions") from None

    def abort(self):
        for f in self.files.values():
            try:
                f.fh.close()
            except OSError:
                pass
        self.files.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)


_UNVERIFIED_WARNED: set = set()


def load_predictions(directory: Path) -> dict:
    """{name: array} (memory-mapped) of a stored predictions directory, each array checked against
    checksums.json (BadInput naming the file that differs). Directories written before checksums
    were stored are read after one warning."""
    directory = Path(directory)
    record_path = directory / CHECKSUMS
    if record_path.is_file():
        try:
            records = json.loads(record_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise BadInput(record_path, f"unreadable ({getattr(exc, 'msg', None) or exc}); "
                           "rerun `bench run --force` for this result") from None
        problem = check_files(directory, records)
        if problem:
            name, what = problem
            raise BadInput(directory / name if name else record_path, f"stored predictions corrupted: {what}; "
                           "rerun `bench run --force` for this result")
        names = sorted(records)
    else:
        if str(directory) not in _UNVERIFIED_WARNED:
            _UNVERIFIED_WARNED.add(str(directory))
            print(f"bench: warning: {directory}: no {CHECKSUMS} (written before checksums were stored); "
                  "its arrays are not verified", file=sys.stderr)
        names = [p.name for p in sorted(directory.glob("*.npy"))]
    arrays = {}
    for name in names:
        try:
            arrays[Path(name).stem] = np.load(directory / name, mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise BadInput(directory / name, f"stored predictions unreadable ({exc})") from None
    lengths = {k: len(v) for k, v in arrays.items() if k != "mode_maneuvers" and v.ndim}
    if len(set(lengths.values())) > 1 or "fut" not in arrays or "mu" not in arrays:
        raise BadInput(directory, f"stored predictions inconsistent (arrays and lengths {lengths})")
    return arrays


def as_prediction(arrays: dict, rows=slice(None)) -> Prediction:
    extras = {k: np.asarray(arrays[k][rows]) for k in arrays if k not in STORED}
    return Prediction(*(np.asarray(arrays[k][rows], np.float64) for k in ("mu", "sigma", "rho", "probs")),
                      lat_probs=np.asarray(arrays["lat_probs"][rows]) if "lat_probs" in arrays else None,
                      lon_probs=np.asarray(arrays["lon_probs"][rows]) if "lon_probs" in arrays else None,
                      mode_maneuvers=np.asarray(arrays["mode_maneuvers"]) if "mode_maneuvers" in arrays else None,
                      extras=extras)
