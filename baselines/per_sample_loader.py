"""A per-sample data path in the style of the reference CS-LSTM code, for `bench perf` only.

The reference implementation (Deo & Trivedi 2018) keeps one array of (frame, x, y) rows per track
and a table of samples (track, frame t, maneuvers, the vehicle in each of the 39 grid cells). Its
`Dataset.__getitem__` builds one sample at a time: it finds frame t in the ego's track and in the
track of every occupied grid cell by scanning the track's frame column, slices each history (and
the ego's future) with the downsampling stride, and subtracts the ego's position. Its
`collate_fn` then fills the batch tensors sample by sample and neighbour by neighbour, and a
`torch.utils.data.DataLoader` with worker processes runs both, ahead of the train loop.

`PerSampleDataset` does the same work, but writes our batch layout (`TensorBatch`), so the
same network step can be fed by either data path and timed. It scans each track once per lookup
where the reference scans up to four times (`np.where` / `np.argwhere` per use), so it is, if
anything, faster than the reference's data path: a ratio against it understates ours.
Its batches equal `WindowedSplit.gather`'s (tests/test_per_sample_loader.py), in the road frame.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from benchmark.errors import BenchError
from benchmark.training import TensorBatch

REFERENCE_WORKERS = 8       # the reference train loop's DataLoader(num_workers=8)


def per_track_tables(split) -> tuple[list[np.ndarray], np.ndarray]:
    """(tracks, samples) of a `WindowedSplit`, in the reference's layout.

    tracks[k] (n_k, 3) float64: frame, x m, y m of each row of track k (1-based ids: track k+1).
    samples (S, 4 + G) int64: ego track id, frame t, lateral and longitudinal maneuver (0-based),
    then the track id in each grid cell (0 where the cell is empty).
    """
    tr, ix = split.tracks, split.index
    if split.protocol.frame == "ego-heading":
        raise BenchError("the per-sample loader builds road-frame batches only (protocol frame 'road')")
    first = np.unique(tr.start)                                  # the first row of each track
    track_of_row = np.searchsorted(first, tr.start) + 1
    tracks = [np.column_stack([tr.frame[a:b + 1].astype(np.float64), tr.pos[a:b + 1]])
              for a, b in zip(first, tr.end[first])]
    s = split.positions
    nbr = np.asarray(ix.nbr_rows[s], dtype=np.int64)
    grid = np.where(nbr >= 0, track_of_row[np.maximum(nbr, 0)], 0)
    rows = np.asarray(ix.row[s], dtype=np.int64)
    samples = np.column_stack([track_of_row[rows], tr.frame[rows], ix.lat[s], ix.lon[s], grid]).astype(np.int64)
    return tracks, samples


class PerSampleDataset(Dataset):
    """One sample per `__getitem__` from per-track arrays (see the module docstring)."""

    def __init__(self, tracks: list[np.ndarray], samples: np.ndarray, hist_frames: int, fut_frames: int,
                 downsample: int):
        self.tracks, self.samples = tracks, samples
        self.hist_frames, self.fut_frames, self.ds = hist_frames, fut_frames, downsample
        self.hist_len = hist_frames // downsample + 1
        self.fut_len = fut_frames // downsample

    @classmethod
    def of_split(cls, split) -> PerSampleDataset:
        p = split.protocol
        return cls(*per_track_tables(split), p.hist_frames, p.fut_frames, p.downsample)

    def __len__(self) -> int:
        return len(self.samples)

    def _row_at(self, track: np.ndarray, t: int) -> int:
        hit = np.flatnonzero(track[:, 0] == t)
        return int(hit[0]) if hit.size else -1

    def _history(self, track_id: int, t: int, ref: np.ndarray) -> np.ndarray:
        """(H, 2) history of track_id up to frame t minus ref, or (0, 2) if it is not complete."""
        track = self.tracks[track_id - 1]
        i = self._row_at(track, t)
        if i < self.hist_frames:
            return np.empty((0, 2))
        return track[i - self.hist_frames:i + 1:self.ds, 1:3] - ref

    def __getitem__(self, idx: int):
        ego, t, lat, lon = (int(v) for v in self.samples[idx, :4])
        track = self.tracks[ego - 1]
        i = self._row_at(track, t)
        ref = track[i, 1:3]
        hist = self._history(ego, t, ref)
        fut = track[i + self.ds:min(len(track), i + self.fut_frames + 1):self.ds, 1:3] - ref
        nbrs = [self._history(int(k), t, ref) if k else np.empty((0, 2)) for k in self.samples[idx, 4:]]
        return hist, fut, nbrs, lat, lon

    def collate(self, samples: list) -> TensorBatch:
        """Fill the batch tensors sample by sample, neighbour by neighbour (as the reference's collate)."""
        b, g = len(samples), len(samples[0][2])
        hist = torch.zeros(b, self.hist_len, 2)
        fut = torch.zeros(b, self.fut_len, 2)
        fut_mask = torch.zeros(b, self.fut_len, dtype=torch.bool)
        nbrs = torch.zeros(b, g, self.hist_len, 2)
        nbr_mask = torch.zeros(b, g, dtype=torch.bool)
        lat = torch.zeros(b, dtype=torch.int64)
        lon = torch.zeros(b, dtype=torch.int64)
        for n, (h, f, neighbours, la, lo) in enumerate(samples):
            hist[n, :len(h)] = torch.from_numpy(h)
            fut[n, :len(f)] = torch.from_numpy(f)
            fut_mask[n, :len(f)] = True
            lat[n], lon[n] = la, lo
            for slot, nb in enumerate(neighbours):
                if len(nb):
                    nbrs[n, slot] = torch.from_numpy(nb)
                    nbr_mask[n, slot] = True
        return TensorBatch(hist=hist, fut=fut, fut_mask=fut_mask, nbrs=nbrs, nbr_mask=nbr_mask, lat=lat, lon=lon)


def per_sample_batches(split, batch_size: int, seed: int, workers: int):
    """An iterator over shuffled `TensorBatch`es of `split` (a `WindowedSplit`, or a
    `PerSampleDataset` already built from one) from a `DataLoader` with `workers` processes."""
    data = split if isinstance(split, PerSampleDataset) else PerSampleDataset.of_split(split)
    with warnings.catch_warnings():     # more workers than cores is the reference's own setting, on purpose
        warnings.filterwarnings("ignore", message="This DataLoader will create")
        return iter(DataLoader(data, batch_size=batch_size, shuffle=True, num_workers=workers,
                               collate_fn=data.collate, generator=torch.Generator().manual_seed(seed)))


def per_sample_training_rate(model, split, n_batches: int, seed: int = 0, workers: int = REFERENCE_WORKERS) -> float:
    """Samples/s of `model`'s training step fed by the per-sample loader with `workers` processes:
    the first batch (worker start-up, warm-up step) untimed, then `n_batches` steps."""
    hp = model.settings()
    if len(split) < hp["batch_size"] * (n_batches + 1):
        raise BenchError(f"{len(split)} samples are too few for {n_batches + 1} batches of {hp['batch_size']}")
    optimizer = torch.optim.Adam(model.network.parameters(), lr=hp["lr"])
    batches = per_sample_batches(split, hp["batch_size"], seed, workers)
    model.train_step(next(batches).to(model.device), optimizer, "nll", hp["grad_clip"])
    samples, started = 0, time.perf_counter()
    for _ in range(n_batches):
        inputs = next(batches).to(model.device)
        model.train_step(inputs, optimizer, "nll", hp["grad_clip"])
        samples += len(inputs)
    return samples / (time.perf_counter() - started)


def per_sample_loading_rate(split, batch_size: int, n_batches: int, seed: int = 0) -> float:
    """Samples/s of the per-sample loader alone, in this process (no worker, no step)."""
    batches = per_sample_batches(split, batch_size, seed, 0)
    next(batches)
    samples, started = 0, time.perf_counter()
    for _ in range(n_batches):
        samples += len(next(batches))
    return samples / (time.perf_counter() - started)
