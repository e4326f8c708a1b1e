"""The contracts between the core and every model: `Batch` in, `Prediction` out.

A model never sees raw files or track tables. It receives `Batch` objects gathered by the
protocol's windowing (positions in metres relative to the ego at the prediction time t, axis 0 =
lateral x, axis 1 = longitudinal y) and returns a `Prediction`: a Gaussian mixture per future step.
"""

from __future__ import annotations

import pickle
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


@dataclass
class Batch:
    """B samples gathered from a sample index (all numpy arrays).

    hist     (B, H, 2) float32  ego history, metres relative to the ego at t (last point = 0)
    fut      (B, T, 2) float32  ego future at the protocol's steps, same frame; 0 where masked
    fut_mask (B, T)    bool     True where the future step exists
    nbrs     (B, G, H, 2) float32 neighbour histories relative to the EGO at t; 0 where masked
    nbr_mask (B, G)    bool     True where grid cell g holds a neighbour with a full history
    lat      (B,)      int64    lateral maneuver label, 0-based (0 keep, 1 left, 2 right)
    lon      (B,)      int64    longitudinal maneuver label, 0-based (0 normal, 1 brake, 2 accel)
    subset   (B,)      int8     maneuver subset code (see benchmark.protocol.SUBSETS)
    ids      (B, 3)    int64    (recording, vehicle_id, frame) of the ego at t
    index    (B,)      int64    position of each sample in its sample set
    row_features {name: (B, 1+G, H, C) float32}  per-row features a model asked for (see
             `RowFeatureSpec`) of the ego (index 0) and its G neighbour slots at the H history
             points; 0 where a slot is empty. Empty unless the sample set has them attached.
    lane_centres (B, L) float32 or None  lateral offset (metres, axis 0) from the ego at t to the
             centre of each lane at the ego's longitudinal position, lane l (1 = leftmost) at
             index l-1; NaN where unknown (see benchmark.windowing.LaneCentres). None when the
             sample set knows no road (synthetic batches).
    """

    hist: np.ndarray
    fut: np.ndarray
    fut_mask: np.ndarray
    nbrs: np.ndarray
    nbr_mask: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    subset: np.ndarray
    ids: np.ndarray
    index: np.ndarray
    row_features: dict = field(default_factory=dict)
    lane_centres: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.hist)


@dataclass(frozen=True)
class RowFeatureSpec:
    """Features of every track-table row that a model needs, computed once and cached with the index.

    Some inputs depend only on a row (a vehicle at a frame) and the scene around it, not on the
    sample that uses it (e.g. a vehicle's graph centralities at a frame): computing them once per
    dataset and protocol, instead of in every batch of every epoch, is what keeps such a model's
    data step cheap. Batches then carry `row_features[name]` (see `Batch`).

    name     unique key, prefixed by the model's package (e.g. "bat.graph")
    version  bump whenever `build` would produce different arrays
    params   everything besides the data and the protocol that shapes the arrays (JSON-able);
             with `name` and `version` it keys the cache entry
    columns  number of feature columns C
    build    build(tracks, protocol, progress) -> (R, C) float32: `tracks` is the index's
             `benchmark.windowing.TrackArrays` (R rows, every split), `progress` a bool (show a bar)
    """

    name: str
    version: str
    params: dict
    columns: int
    build: Callable[..., np.ndarray]


class PredictionError(ValueError):
    """A model returned arrays that break the Prediction contract."""


@dataclass
class Prediction:
    """A K-mode bivariate Gaussian mixture per future step for N samples.

    mu        (N, K, T, 2) float  mean position, metres, same frame as Batch.fut
    sigma     (N, K, T, 2) float  standard deviations (> 0), metres
    rho       (N, K, T)    float  correlation in (-1, 1)
    probs     (N, K)       float  mode probabilities, each row sums to 1
    lat_probs (N, L)       float  optional predicted lateral maneuver probabilities
    lon_probs (N, M)       float  optional predicted longitudinal maneuver probabilities
    mode_maneuvers (K, 2)  int    optional (lat, lon) class of each mode, 0-based
    extras    dict                optional per-sample arrays: "step_probs" (N, T, K) mode weights per
                                  step (used for NLL when present); "point" (N, T, 2) the model's own
                                  point forecast when it is not one mode (the IMM combined estimate),
                                  scored under mode selection 'predicted'; "attention" (N, G); a
                                  polar Gaussian (below), ...
    A model whose Gaussians live in polar coordinates, rho = |p| and theta = atan2(y, x) of the
    position p = (x, y) in the Batch frame, returns them as extras "polar_mu" (N, K, T, 2) (rho m,
    theta rad), "polar_sigma" (N, K, T, 2) (m, rad, > 0) and "polar_rho" (N, K, T) in (-1, 1), and
    mu as the Cartesian point of each polar mean. The NLL is then scored exactly from the polar
    density, p(x, y) = p(rho, theta) / rho (`benchmark.scoring.polar_mixture_nll`); sigma and rho
    are only the linearised Cartesian spread (for plots), never scored.
    """

    mu: np.ndarray
    sigma: np.ndarray
    rho: np.ndarray
    probs: np.ndarray
    lat_probs: np.ndarray | None = None
    lon_probs: np.ndarray | None = None
    mode_maneuvers: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        self.validate()

    @property
    def shape(self):
        """(N, K, T)."""
        return self.mu.shape[:3]

    def validate(self, n: int | None = None, steps: int | None = None) -> Prediction:
        """Raise PredictionError unless every array has the documented shape and range."""
        if self.mu.ndim != 4 or self.mu.shape[-1] != 2:
            raise PredictionError(f"mu must be (N, K, T, 2), got {self.mu.shape}")
        N, K, T = self.mu.shape[:3]
        if n is not None and N != n:
            raise PredictionError(f"expected {n} samples, got {N}")
        if steps is not None and T != steps:
            raise PredictionError(f"expected {steps} future steps, got {T}")
        _expect(self.sigma, (N, K, T, 2), "sigma")
        _expect(self.rho, (N, K, T), "rho")
        _expect(self.probs, (N, K), "probs")
        for name in ("mu", "sigma", "rho", "probs"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise PredictionError(f"{name} has non-finite values")
        if np.any(self.sigma <= 0):
            raise PredictionError("sigma must be > 0")
        if np.any(np.abs(self.rho) >= 1):
            raise PredictionError("rho must lie in (-1, 1)")
        if np.any(self.probs < 0) or not np.allclose(self.probs.sum(1), 1.0, atol=1e-4):
            raise PredictionError("probs must be >= 0 and sum to 1 over modes")
        for name in ("lat_probs", "lon_probs"):
            p = getattr(self, name)
            if p is not None and (p.ndim != 2 or len(p) != N or not np.allclose(p.sum(1), 1, atol=1e-4)):
                raise PredictionError(f"{name} must be (N, C) rows summing to 1")
        if self.mode_maneuvers is not None:
            _expect(self.mode_maneuvers, (K, 2), "mode_maneuvers")
        self._validate_polar(N, K, T)
        return self

    def _validate_polar(self, N, K, T):
        present = [k for k in POLAR_EXTRAS if k in self.extras]
        if not present:
            return
        if len(present) != len(POLAR_EXTRAS):
            raise PredictionError(f"a polar Gaussian needs all of {', '.join(POLAR_EXTRAS)}; got {', '.join(present)}")
        mu, sigma, rho = (np.asarray(self.extras[k]) for k in POLAR_EXTRAS)
        _expect(mu, (N, K, T, 2), "polar_mu")
        _expect(sigma, (N, K, T, 2), "polar_sigma")
        _expect(rho, (N, K, T), "polar_rho")
        if not (np.isfinite(mu).all() and np.isfinite(sigma).all() and np.isfinite(rho).all()):
            raise PredictionError("the polar Gaussian has non-finite values")
        if np.any(sigma <= 0) or np.any(np.abs(rho) >= 1):
            raise PredictionError("polar_sigma must be > 0 and polar_rho in (-1, 1)")

    @property
    def is_polar(self) -> bool:
        """True when the Gaussians are polar (extras polar_mu / polar_sigma / polar_rho)."""
        return all(k in self.extras for k in POLAR_EXTRAS)

    @classmethod
    def concatenate(cls, parts: list[Prediction]) -> Prediction:
        """Join predictions of consecutive batches along the sample axis."""
        def cat(name):
            arrs = [getattr(p, name) for p in parts]
            return None if arrs[0] is None else np.concatenate(arrs)
        extras = {k: np.concatenate([p.extras[k] for p in parts]) for k in parts[0].extras}
        return cls(cat("mu"), cat("sigma"), cat("rho"), cat("probs"), cat("lat_probs"),
                   cat("lon_probs"), parts[0].mode_maneuvers, extras)


POLAR_EXTRAS = ("polar_mu", "polar_sigma", "polar_rho")


def _expect(arr, shape, name):
    if arr.shape != shape:
        raise PredictionError(f"{name} must have shape {shape}, got {arr.shape}")


class SampleSet(ABC):
    """A split (train, val or test) of windowed samples that can gather batches."""

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def gather(self, indices: np.ndarray) -> Batch:
        """Batch of the samples at `indices` (positions 0..len-1)."""

    def batches(self, batch_size: int, shuffle: bool = False,
                rng: np.random.Generator | None = None) -> Iterator[Batch]:
        """Every sample once, in order or shuffled with `rng`; the last batch may be smaller."""
        order = np.arange(len(self))
        if shuffle:
            order = (rng or np.random.default_rng()).permutation(order)
        for start in range(0, len(order), batch_size):
            yield self.gather(order[start:start + batch_size])


# How long a model may fit: the quick default, the paper's settings, or until converged.
PROFILES = ("quick", "paper", "converge")


@dataclass
class FitContext:
    """What a model may know about the run besides its data.

    protocol: benchmark.protocol.Protocol; profile: one of PROFILES; device: torch device string;
    workdir: a directory for checkpoints that survives an interrupted run (resume from it);
    options: model options from `--set MODEL.key=value` (already stripped of the prefix).
    """

    protocol: Any
    profile: str = "quick"
    device: str = "cpu"
    seed: int = 0
    workdir: Path | None = None
    progress: bool = True
    train_fraction: float = 1.0
    options: dict = field(default_factory=dict)


class Predictor(ABC):
    """The estimator contract (scikit-learn style): construct, `fit`, then `predict`.

    Subclasses set `name` and `description`, implement fit / predict / get_state / set_state.
    Construction takes the FitContext so `predict` works after `load` without a `fit`.
    """

    name: str = "?"
    description: str = ""
    # part of every result's configuration key: bump it when a change to the model moves its numbers
    version: str = "1"
    # options that make the model small and fast enough for the registry-driven test
    tiny_options: dict = {}
    # True: trained by a plain `bench run` (no --models); ablations and variants leave it False
    in_default_run: bool = False
    # the options the model takes, {name: benchmark.options.Option} (types, ranges, choices);
    # None = not declared: options are passed on unchecked
    option_specs: dict | None = None

    def __init__(self, context: FitContext):
        self.context = context

    @classmethod
    def declared_options(cls) -> dict | None:
        """{name: Option} of every option the model accepts (None: not declared)."""
        return cls.option_specs

    @classmethod
    def check_options(cls, options: dict) -> dict:
        """The typed `options`, or BenchError naming an unknown option or a bad value. The runner
        calls it before any data is loaded."""
        from benchmark.options import parse_options

        declared = cls.declared_options()
        return dict(options) if declared is None else parse_options(f"model '{cls.name}'", declared, options)

    @abstractmethod
    def fit(self, train: SampleSet, val: SampleSet) -> Predictor: ...

    @abstractmethod
    def predict(self, batch: Batch) -> Prediction: ...

    @abstractmethod
    def get_state(self) -> dict:
        """Everything `set_state` needs to reproduce predictions (picklable)."""

    @abstractmethod
    def set_state(self, state: dict) -> None: ...

    def training_report(self) -> dict | None:
        """How the last `fit` went (steps, epochs, wall seconds, validation curve, stopping reason),
        stored in the result JSON as `training`; None for models without a training loop."""
        return None

    def report(self) -> dict:
        """What the fit found, JSON-able (e.g. fitted parameters); stored in the result as
        "model_report". Empty by default."""
        return {}

    def row_feature_specs(self) -> list[RowFeatureSpec]:
        """The per-row features this model reads from `Batch.row_features` (none by default).

        The runner builds (or loads) each one from the index cache and attaches it to the sample
        sets it passes to `fit` and `predict`.
        """
        return []

    def save(self, path: Path) -> None:
        from benchmark.files import atomic_write

        with atomic_write(path) as fh:
            pickle.dump({"model": self.name, "state": self.get_state()}, fh)

    def load(self, path: Path) -> Predictor:
        with open(path, "rb") as fh:
            blob = pickle.load(fh)
        if blob["model"] != self.name:
            raise ValueError(f"{path} holds a '{blob['model']}' model, not '{self.name}'")
        self.set_state(blob["state"])
        return self


class SubsetSampleSet(SampleSet):
    """The samples of `base` at `positions`, as a SampleSet of its own."""

    def __init__(self, base: SampleSet, positions: np.ndarray):
        self.base, self.positions = base, np.asarray(positions, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.positions)

    def gather(self, indices: np.ndarray) -> Batch:
        return self.base.gather(self.positions[np.asarray(indices, dtype=np.int64)])


def random_fraction(samples: SampleSet, fraction: float, seed: int) -> SampleSet:
    """A seeded random `fraction` of `samples` in their original order (the whole set at 1)."""
    from benchmark.errors import BenchError

    if not 0 < fraction <= 1:
        raise BenchError(f"--train-fraction {fraction}: expected a number in (0, 1]")
    if fraction == 1:
        return samples
    count = max(1, int(round(fraction * len(samples))))
    keep = np.sort(np.random.default_rng(seed).permutation(len(samples))[:count])
    return SubsetSampleSet(samples, keep)


class ArraySampleSet(SampleSet):
    """A SampleSet held as one in-memory Batch (for tests and small synthetic data)."""

    def __init__(self, batch: Batch):
        self.batch = batch

    def __len__(self) -> int:
        return len(self.batch)

    def gather(self, indices: np.ndarray) -> Batch:
        idx = np.asarray(indices, dtype=np.int64)
        arrays = {f: getattr(self.batch, f)[idx] for f in Batch.__dataclass_fields__
                  if f not in ("index", "row_features") and getattr(self.batch, f) is not None}
        features = {name: values[idx] for name, values in self.batch.row_features.items()}
        return Batch(**arrays, index=idx, row_features=features)
