"""The Gaussian spread of a deterministic forecast, fitted per future step on its training residuals.

Shared by the physics predictors that forecast one track (`idm`, `newell`): the standard deviations
and correlation of truth - forecast over the observed training steps, as moments about zero (the
Gaussian is centred on the forecast, so any bias belongs in its spread), so their NLL is a real one.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from benchmark.contracts import Batch, Prediction, SampleSet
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
