"""Stored test predictions: one directory of .npy arrays per result, so scoring can be redone
(other mode selection, error frame or horizon rule) without retraining.

Layout of `<result>.preds/`: ids (N, 3) int64; lat, lon (N,) int64; subset (N,) int8;
fut (N, T, 2), fut_mask (N, T); hist (N, H, 2); nbr_pos (N, G, 2) neighbour positions at t and
nbr_mask (N, G); mu, sigma (N, K, T, 2), rho (N, K, T), probs (N, K) float32; optional
lat_probs, lon_probs; every array of Prediction.extras under its own name (step_probs, point,
attention, filtered_probs, ...); mode_maneuvers (K, 2). Arrays are streamed to
memory-mapped files batch by batch and the directory is renamed into place when complete.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from benchmark.contracts import Batch, Prediction
from benchmark.errors import BenchError
from benchmark.files import replace_dir, temporary_sibling_dir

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


class PredictionWriter:
    """Stream batches of (Prediction, Batch) into `<result>.preds/` for n samples in total."""

    def __init__(self, target: Path, n: int):
        self.target, self.n, self.filled, self.files = Path(target), n, 0, {}
        self.tmp = temporary_sibling_dir(self.target)
        self.mode_maneuvers = None

    def add(self, pred: Prediction, batch: Batch):
        arrays = _arrays(pred, batch)
        if not self.files:
            for k, v in arrays.items():
                self.files[k] = np.lib.format.open_memmap(self.tmp / f"{k}.npy", mode="w+", dtype=v.dtype,
                                                         shape=(self.n,) + v.shape[1:])
        stop = self.filled + len(batch)
        for k, v in arrays.items():
            self.files[k][self.filled:stop] = v
        self.filled = stop
        self.mode_maneuvers = pred.mode_maneuvers

    def close(self):
        if self.filled != self.n:
            raise RuntimeError(f"prediction writer got {self.filled} of {self.n} samples")
        for f in self.files.values():
            f.flush()
        self.files.clear()
        if self.mode_maneuvers is not None:
            np.save(self.tmp / "mode_maneuvers.npy", np.asarray(self.mode_maneuvers))
        replace_dir(self.tmp, self.target)

    def abort(self):
        self.files.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)


def load_predictions(directory: Path) -> dict:
    """{name: array} (memory-mapped) of a stored predictions directory."""
    return {p.stem: np.load(p, mmap_mode="r") for p in sorted(Path(directory).glob("*.npy"))}


def as_prediction(arrays: dict, rows=slice(None)) -> Prediction:
    extras = {k: np.asarray(arrays[k][rows]) for k in arrays if k not in STORED}
    return Prediction(*(np.asarray(arrays[k][rows], np.float64) for k in ("mu", "sigma", "rho", "probs")),
                      lat_probs=np.asarray(arrays["lat_probs"][rows]) if "lat_probs" in arrays else None,
                      lon_probs=np.asarray(arrays["lon_probs"][rows]) if "lon_probs" in arrays else None,
                      mode_maneuvers=np.asarray(arrays["mode_maneuvers"]) if "mode_maneuvers" in arrays else None,
                      extras=extras)
