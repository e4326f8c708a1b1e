"""Damped constant velocity: the mean velocity of the last `window` history steps, extrapolated
with a per-step damping factor fitted on the training split; a Gaussian spread per future step."""

from __future__ import annotations

import numpy as np

from benchmark.contracts import Batch, Prediction, Predictor, SampleSet
from benchmark.errors import BenchError


class DampedVelocity(Predictor):
    name = "mymodel"                 # the entry point's name in pyproject.toml
    description = "damped constant velocity (the example plugin of docs/plugins.md)"

    def __init__(self, context):
        super().__init__(context)    # context.protocol, .seed, .options (from --set mymodel.KEY=VALUE)
        unknown = set(context.options) - {"window"}
        if unknown:
            raise BenchError(f"mymodel: unknown option(s) {', '.join(sorted(unknown))}; valid: window")
        self.window = int(context.options.get("window", 4))
        self.state: dict | None = None

    def mean(self, hist: np.ndarray, damping: float) -> np.ndarray:
        """(B, H, 2) history -> (B, T, 2) future positions, metres relative to the ego at t."""
        velocity = (hist[:, -1] - hist[:, -1 - self.window]) / self.window         # per step
        travelled = np.cumsum(damping ** np.arange(1, self.context.protocol.fut_len + 1))
        return hist[:, -1, None] + travelled[None, :, None] * velocity[:, None]

    def fit(self, train: SampleSet, val: SampleSet) -> DampedVelocity:
        b = train.gather(np.arange(len(train)))
        mask = b.fut_mask[..., None]
        errors = {d: (np.square(b.fut - self.mean(b.hist, d)) * mask).sum() for d in np.linspace(0.9, 1, 11)}
        damping = float(min(errors, key=errors.get))
        residual = (b.fut - self.mean(b.hist, damping)) * mask
        sigma = np.sqrt(np.square(residual).sum(0) / np.maximum(mask.sum(0), 1)) + 1e-3   # (T, 2)
        self.state = {"damping": damping, "sigma": sigma}
        return self

    def predict(self, batch: Batch) -> Prediction:
        if self.state is None:
            raise BenchError("mymodel: predict called before fit or load")
        mu = self.mean(batch.hist.astype(np.float64), self.state["damping"])[:, None]   # (N, 1, T, 2)
        n, T = len(batch), mu.shape[2]
        sigma = np.broadcast_to(self.state["sigma"], (n, 1, T, 2)).copy()
        return Prediction(mu=mu, sigma=sigma, rho=np.zeros((n, 1, T)), probs=np.ones((n, 1)))

    def get_state(self) -> dict:
        if self.state is None:
            raise BenchError("mymodel: nothing to save before fit")
        return dict(self.state)

    def set_state(self, state: dict) -> None:
        self.state = dict(state)
