"""Metric kernels: pure functions over arrays that return sums and counts.

Shapes: N samples, K modes, T future steps. Positions in metres. Sums and counts add exactly
across batches and subsets; ratios (RMSE, mean NLL) are taken only at the end.
"""

from __future__ import annotations

import warnings

import numpy as np

LOG_2PI = np.log(2 * np.pi)


def gaussian_log_density(mu, sigma, rho, xy):
    """log N(xy; mu, sigma, rho) of a bivariate Gaussian, in log m^-2.

    mu, xy (..., 2); sigma (..., 2) standard deviations; rho (...). Returns (...).
    Same as the CONVENTIONS formula with sX = 1/sigma_x, sY = 1/sigma_y (inverse std devs).
    """
    d = (xy - mu) / sigma
    one_minus = 1.0 - rho ** 2
    quad = (d[..., 0] ** 2 + d[..., 1] ** 2 - 2 * rho * d[..., 0] * d[..., 1]) / one_minus
    return -LOG_2PI - np.log(sigma[..., 0]) - np.log(sigma[..., 1]) - 0.5 * np.log(one_minus) - 0.5 * quad


def mixture_nll(mu, sigma, rho, probs, fut):
    """Per-step negative log-likelihood of the mixture, nats with densities in m^-2, (N, T).

    mu, sigma (N, K, T, 2); rho (N, K, T); fut (N, T, 2); probs (N, K), or (N, T, K) for
    mixture weights that change along the horizon (e.g. IMM mode probabilities).
    """
    log_n = gaussian_log_density(mu, sigma, rho, fut[:, None])                    # (N, K, T)
    weights = probs[:, :, None] if probs.ndim == 2 else probs.transpose(0, 2, 1)
    with np.errstate(divide="ignore"):
        log_w = np.log(weights) + log_n
    top = log_w.max(1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    return -(top[:, 0] + np.log(np.exp(log_w - top).sum(1)))


def squared_errors(pred_xy, fut):
    """Squared Euclidean error per step, (N, T); pred_xy, fut (N, T, 2)."""
    return ((pred_xy - fut) ** 2).sum(-1)


def polar(xy):
    """(rho, theta) with theta = atan2(y, x), for positions relative to the ego at t. (..., 2)."""
    return np.stack([np.hypot(xy[..., 0], xy[..., 1]), np.arctan2(xy[..., 1], xy[..., 0])], -1)


def frame_errors(pred_xy, fut, frame: str):
    """Squared error per step in the protocol's error frame, (N, T).

    'cartesian': metres^2. 'polar': (d rho)^2 + (d theta)^2, metres and radians mixed, the
    released BAT code's convention, offered only so its effect can be measured.
    """
    if frame == "cartesian":
        return squared_errors(pred_xy, fut)
    if frame == "polar":
        return squared_errors(polar(pred_xy), polar(fut))
    raise ValueError(f"unknown error frame '{frame}'")


def mode_ade(mu, fut, fut_mask):
    """Average displacement error of every mode over the valid steps, (N, K)."""
    dist = np.sqrt(((mu - fut[:, None]) ** 2).sum(-1))                           # (N, K, T)
    valid = fut_mask[:, None, :]
    return (dist * valid).sum(-1) / np.maximum(valid.sum(-1), 1)


def final_displacement(mu, fut, fut_mask):
    """Displacement error of every mode at each sample's last valid step, (N, K)."""
    last = fut_mask.shape[1] - 1 - np.argmax(fut_mask[:, ::-1], axis=1)           # (N,)
    n = np.arange(len(fut))
    return np.sqrt(((mu[n, :, last] - fut[n, None, last]) ** 2).sum(-1))


def select_mode(probs, rule: str, mode_maneuvers=None, lat=None, lon=None, ade=None):
    """Index of the scored mode per sample, (N,).

    'predicted': highest predicted probability (for a lat x lon mixture this is the mode of
    argmax lat x argmax lon). 'oracle': the mode of the ground-truth maneuver (the released BAT
    evaluation). 'best-of-k': the mode with the lowest ADE.
    """
    if rule == "predicted" or probs.shape[1] == 1:
        return probs.argmax(1)
    if rule == "oracle":
        if mode_maneuvers is None:
            raise ValueError("oracle mode selection needs Prediction.mode_maneuvers")
        match = (mode_maneuvers[None, :, 0] == lat[:, None]) & (mode_maneuvers[None, :, 1] == lon[:, None])
        if not match.any(1).all():
            raise ValueError("a ground-truth maneuver has no mode")
        return match.argmax(1)
    if rule == "best-of-k":
        return ade.argmin(1)
    raise ValueError(f"unknown mode selection '{rule}'")


def masked_sums(values, mask):
    """(sum over samples of values where mask, count where mask), each (T,)."""
    return np.where(mask, values, 0.0).sum(0), mask.sum(0)


def rmse_from_sums(sq_sum, count):
    """sqrt(sum / count) per step; NaN where count is 0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.where(count > 0, sq_sum / np.maximum(count, 1), np.nan))


def horizon_windows(steps, rule: str) -> list[slice]:
    """The future steps each horizon covers: 'point' the horizon step itself, 'window' the steps
    after the previous horizon up to and including this one (the Hasan et al. convention)."""
    if rule == "point":
        return [slice(s, s + 1) for s in steps]
    if rule == "window":
        bounds = [-1] + list(steps)
        return [slice(a + 1, b + 1) for a, b in zip(bounds[:-1], bounds[1:])]
    raise ValueError(f"unknown horizon rule '{rule}'")


def at_horizons(per_step, steps, rule: str):
    """Per-step values (T,) -> one value per horizon.

    'point': the value at each horizon step. 'window': the mean over the steps since the previous
    horizon (the Hasan et al. convention, which averages away the end-of-window error).
    """
    per_step = np.asarray(per_step, dtype=np.float64)
    windows = horizon_windows(steps, rule)
    if rule == "point":
        return per_step[list(steps)]
    return np.array([np.nanmean(per_step[window]) for window in windows])


def resample_weights(rng, groups):
    """Per-sample weights of one cluster-bootstrap draw: clusters drawn with replacement, (N,).

    groups (N,) int cluster of each sample (e.g. its vehicle). Consecutive samples of one vehicle
    are strongly correlated; resampling single samples would give far too narrow intervals.
    """
    _, cluster = np.unique(groups, return_inverse=True)
    n_clusters = cluster.max() + 1
    drawn = np.bincount(rng.integers(0, n_clusters, n_clusters), minlength=n_clusters)
    return drawn[cluster].astype(np.float64)


def bootstrap_rmse(sq, mask, steps, rule: str, n_boot: int = 200, seed: int = 0, level: float = 0.95,
                   groups=None):
    """Percentile bootstrap interval of the horizon RMSE. Two arrays (H,).

    sq, mask (N, T) per-sample squared errors and validity; groups (N,) cluster labels to resample
    (default: every sample its own cluster). Same seed, same interval.
    """
    n = len(sq)
    if n == 0:
        nan = np.full(len(steps), np.nan)
        return nan, nan
    rng = np.random.default_rng(seed)
    groups = np.arange(n) if groups is None else np.asarray(groups)
    if rule == "point":                     # only the horizon columns matter
        sq, mask, steps = sq[:, list(steps)], mask[:, list(steps)], range(len(steps))
    sq0 = np.where(mask, sq, 0.0)
    mask = mask.astype(np.float64)
    draws = np.empty((n_boot, len(steps)))
    for b in range(n_boot):
        weights = resample_weights(rng, groups)
        draws[b] = at_horizons(rmse_from_sums(weights @ sq0, weights @ mask), steps, rule)
    return _interval(draws, level)


def _interval(draws, level):
    """Percentile interval per column; NaN (no warning) where a column has no finite draw."""
    alpha = (1 - level) / 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)        # all-NaN columns: empty horizons
        return np.nanquantile(draws, alpha, axis=0), np.nanquantile(draws, 1 - alpha, axis=0)


def paired_bootstrap_diff(sq_a, sq_b, mask, steps, rule: str, n_boot: int = 1000, seed: int = 0,
                          level: float = 0.95, groups=None):
    """RMSE(a) - RMSE(b) per horizon on the same samples, with a paired percentile interval.

    sq_a, sq_b (N, T) per-sample squared errors of two models on identical samples; mask (N, T);
    groups (N,) clusters to resample (vehicles). Each draw weights both models' samples alike.
    Returns three (H,).
    """
    def rmse(weights, sq):
        return at_horizons(rmse_from_sums(weights @ np.where(mask, sq, 0.0), weights @ mask), steps, rule)

    n = len(sq_a)
    mask = np.asarray(mask, np.float64)
    diff = rmse(np.ones(n), sq_a) - rmse(np.ones(n), sq_b)
    rng = np.random.default_rng(seed)
    groups = np.arange(n) if groups is None else np.asarray(groups)
    draws = np.empty((n_boot, len(steps)))
    for b in range(n_boot):
        w = resample_weights(rng, groups)
        draws[b] = rmse(w, sq_a) - rmse(w, sq_b)
    return (diff, *_interval(draws, level))
