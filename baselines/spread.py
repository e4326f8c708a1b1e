"""The Gaussian spread of a deterministic forecast, fitted per future step on its training residuals,
and the base class of the one-track physics predictors.

Shared by the physics predictors that forecast one track (`idm`, `newell`): the standard deviations
and correlation of truth - forecast over the observed training steps, as moments about zero (the
Gaussian is centred on the forecast, so any bias belongs in its spread), so their NLL is a real one.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from benchmark.contracts import Batch, FitContext, Prediction, Predictor, SampleSet
from benchmark.errors import BenchError

MIN_SIGMA_M = 1e-3


def residual_spread(train: SampleSet, mean: Callable[[Batch], np.ndarray], steps: int,
                    name: str) -> tuple[np.ndarray, np.ndarray]:
    """(sigma (T, 2) m, rho (T,)) of the residuals fut - mean(batch) over every training sample.

    mean(batch) -> (B, T, 2) float64 forecast, metres relative to the ego at t."""
    s2, cross, count = np.zeros((steps, 2)), np.zeros(steps), np.zeros(steps)
    for batch in train.batches(8192):
        r = np.asarray(batch.fut, dtype=np.float64) - mean(batch)
        m = batch.fut_mask
        s2 += (r ** 2 * m[..., None]).sum(0)
        cross += (r[..., 0] * r[..., 1] * m).sum(0)
        count += m.sum(0)
    if not count.all():
        raise BenchError(f"{name}: the training split has no sample reaching some future step")
    sigma = np.maximum(np.sqrt(s2 / count[:, None]), MIN_SIGMA_M)
    rho = np.clip(cross / count / (sigma[:, 0] * sigma[:, 1]), -0.99, 0.99)
    return sigma, rho


def single_track_prediction(mu: np.ndarray, sigma: np.ndarray, rho: np.ndarray) -> Prediction:
    """A one-mode Prediction: mean mu (B, T, 2), the same spread sigma (T, 2), rho (T,) for every sample."""
    n = len(mu)
    return Prediction(mu[:, None], np.broadcast_to(sigma, (n, 1) + sigma.shape).copy(),
                      np.broadcast_to(rho, (n, 1, len(rho))).copy(), np.ones((n, 1)))


class SingleTrackPredictor(Predictor):
    """The shared parts of a physics predictor that forecasts one track with a fitted per-step spread.

    A subclass implements `mean(batch)` -> (B, T, 2) metres, sets `self.params` (a dataclass with
    `to_dict`) in `fit` and then calls `fit_spread`; `state` / `restore` carry what every such
    model saves."""

    def __init__(self, context: FitContext):
        super().__init__(context)
        self.params = None
        self.sigma = None
        self.rho = None
        self.fit_report: dict = {}

    @property
    def dt(self) -> float:
        return float(self.context.protocol.dt)

    def mean(self, batch: Batch) -> np.ndarray:
        raise NotImplementedError

    def fit_spread(self, train: SampleSet) -> None:
        self.sigma, self.rho = residual_spread(train, self.mean, self.context.protocol.fut_len, self.name)

    def predict(self, batch: Batch) -> Prediction:
        if self.params is None:
            raise BenchError(f"{self.name}: predict called before fit or load")
        return single_track_prediction(self.mean(batch), self.sigma, self.rho)

    def state(self, **extra) -> dict:
        if self.params is None:
            raise BenchError(f"{self.name}: nothing to save before fit")
        return {"params": self.params.to_dict(), "sigma": self.sigma, "rho": self.rho, "dt": self.dt,
                "fit_report": dict(self.fit_report), **extra}

    def restore(self, state: dict, params_class) -> None:
        if not np.isclose(state["dt"], self.dt):
            raise BenchError(f"{self.name}: saved for dt = {state['dt']} s, protocol has dt = {self.dt} s")
        self.params = params_class(**state["params"])
        self.sigma, self.rho, self.fit_report = state["sigma"], state["rho"], dict(state["fit_report"])
