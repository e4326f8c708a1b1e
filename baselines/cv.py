"""Constant-velocity baseline: extrapolate the last history velocity.

Its Gaussian spread is fitted on the training split: per future step, the standard deviations
and correlation of the residuals (truth - extrapolation) over the valid training samples, so its
NLL is a real one.
"""

from __future__ import annotations

import numpy as np

from benchmark.contracts import Batch, Prediction, Predictor, SampleSet
from benchmark.errors import BenchError

MIN_SIGMA_M = 1e-3


class ConstantVelocity(Predictor):
    name = "cv"
    in_default_run = True
    description = "constant velocity from the last two history points, spread fitted per step"
    option_specs: dict = {}                  # no options

    def __init__(self, context):
        super().__init__(context)
        self.sigma = None       # (T, 2) metres
        self.rho = None         # (T,)

    def extrapolate(self, hist: np.ndarray) -> np.ndarray:
        """(B, H, 2) history -> (B, T, 2) mean future, metres relative to the ego at t."""
        velocity = hist[:, -1] - hist[:, -2]                                   # per window step
        steps = np.arange(1, self.context.protocol.fut_len + 1)
        return hist[:, -1][:, None] + steps[None, :, None] * velocity[:, None]

    def fit(self, train: SampleSet, val: SampleSet) -> ConstantVelocity:
        T = self.context.protocol.fut_len
        s2, cross, count = np.zeros((T, 2)), np.zeros(T), np.zeros(T)
        for batch in train.batches(8192):
            r = (batch.fut - self.extrapolate(batch.hist)).astype(np.float64)
            m = batch.fut_mask[..., None]
            s2 += (r ** 2 * m).sum(0)
            cross += (r[..., 0] * r[..., 1] * batch.fut_mask).sum(0)
            count += batch.fut_mask.sum(0)
        if not count.all():
            missing = np.flatnonzero(count == 0)
            raise BenchError(f"cv: no training sample reaches future step {missing[0] + 1} of {T} (of "
                             f"{len(train)} training samples, none has a ground truth there); use more "
                             "training data (--train-fraction) or a shorter fut_frames")
        # moments about zero, not about the residual mean: the Gaussian is centred on the
        # extrapolation, so any bias belongs in its spread
        self.sigma = np.maximum(np.sqrt(s2 / count[:, None]), MIN_SIGMA_M)
        cov = cross / count
        self.rho = np.clip(cov / (self.sigma[:, 0] * self.sigma[:, 1]), -0.99, 0.99)
        return self

    def predict(self, batch: Batch) -> Prediction:
        if self.sigma is None:
            raise BenchError("cv: predict called before fit or load")
        n = len(batch)
        mu = self.extrapolate(batch.hist.astype(np.float64))[:, None]
        sigma = np.broadcast_to(self.sigma, (n, 1) + self.sigma.shape).copy()
        rho = np.broadcast_to(self.rho, (n, 1, len(self.rho))).copy()
        return Prediction(mu, sigma, rho, np.ones((n, 1)))

    def get_state(self) -> dict:
        if self.sigma is None:
            raise BenchError("cv: nothing to save before fit")
        return {"sigma": self.sigma, "rho": self.rho}

    def set_state(self, state: dict) -> None:
        self.sigma, self.rho = state["sigma"], state["rho"]
