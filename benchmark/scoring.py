"""Scoring a model's test predictions under a protocol, per maneuver subset.

`score_batch` turns one batch's Prediction into per-sample arrays; `summarise` reduces them with
the metric kernels to the result layout {subset: {n, rmse_m, nll, ...}} with lists aligned with
the protocol's horizons.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from benchmark import metrics
from benchmark.contracts import POLAR_EXTRAS, Batch, Prediction
from benchmark.protocol import SUBSETS, Protocol


@dataclass
class SampleScores:
    """Per-sample arrays for N samples and T steps (float64 / bool / int8).

    sq (N, T) squared error of the scored mode in the protocol's error frame; nll (N, T) mixture
    NLL in nats (m^-2); mask (N, T); subset (N,); min_ade, min_fde (N,) over all K modes;
    lat_hit, lon_hit (N,) maneuver classification hits (NaN when the model predicts none);
    vehicle (N,) int64 cluster id of the ego (recording, vehicle), for the cluster bootstrap.
    """

    sq: np.ndarray
    nll: np.ndarray
    mask: np.ndarray
    subset: np.ndarray
    min_ade: np.ndarray
    min_fde: np.ndarray
    lat_hit: np.ndarray
    lon_hit: np.ndarray
    vehicle: np.ndarray

    @classmethod
    def concatenate(cls, parts):
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))

    def by_subset(self):
        """(subset name, the scores of its samples) for each maneuver subset, in SUBSETS order."""
        for code, name in enumerate(SUBSETS):
            keep = self.subset == code
            yield name, SampleScores(*(getattr(self, f.name)[keep] for f in fields(SampleScores)))


def score_batch(pred: Prediction, batch: Batch, protocol: Protocol) -> SampleScores:
    return score_arrays(pred, batch.fut, batch.fut_mask, batch.lat, batch.lon, batch.subset, protocol, batch.ids)


def vehicle_key(ids) -> np.ndarray:
    """(N,) one int64 per (recording, vehicle) from ids (N, 3) = (recording, vehicle_id, frame)."""
    ids = np.asarray(ids, np.int64)
    return ids[:, 0] * (1 << 32) + ids[:, 1]


def score_arrays(pred: Prediction, fut, fut_mask, lat, lon, subset, protocol: Protocol, ids) -> SampleScores:
    """Per-sample scores of `pred` against fut (N, T, 2) / fut_mask (N, T) with labels lat, lon,
    subset (N,) and sample ids (N, 3)."""
    n = len(fut)
    pred.validate(n=n, steps=protocol.fut_len)
    fut, mask = np.asarray(fut, np.float64), np.asarray(fut_mask, bool)
    mu = pred.mu.astype(np.float64)
    ade = metrics.mode_ade(mu, fut, mask)
    mode = metrics.select_mode(pred.probs, protocol.mode, pred.mode_maneuvers, lat, lon, ade)
    chosen = mu[np.arange(n), mode]
    if protocol.mode == "predicted" and "point" in pred.extras:
        chosen = np.asarray(pred.extras["point"], np.float64)
    weights = np.asarray(pred.extras.get("step_probs", pred.probs), np.float64)   # per-step weights where given
    if pred.is_polar:
        nll = polar_mixture_nll(*(np.asarray(pred.extras[k], np.float64) for k in POLAR_EXTRAS), weights, fut)
    else:
        nll = metrics.mixture_nll(mu, pred.sigma.astype(np.float64), pred.rho.astype(np.float64), weights, fut)

    def hits(probs, labels):
        return np.full(n, np.nan) if probs is None else (probs.argmax(1) == labels).astype(float)

    return SampleScores(
        sq=metrics.frame_errors(chosen, fut, protocol.error_frame), nll=nll, mask=mask,
        subset=np.asarray(subset), min_ade=ade.min(1), min_fde=metrics.final_displacement(mu, fut, mask).min(1),
        lat_hit=hits(pred.lat_probs, lat), lon_hit=hits(pred.lon_probs, lon), vehicle=vehicle_key(ids))


# Below this distance from the ego at t the polar density's 1/rho factor is evaluated at RHO_FLOOR_M:
# p(x, y) = p(rho, theta) / rho diverges at the origin, where a stopped vehicle's future can sit.
RHO_FLOOR_M = 0.01


def polar_mixture_nll(mu, sigma, rho, probs, fut):
    """Per-step NLL (N, T), nats with densities in m^-2, of a mixture of Gaussians in polar coordinates.

    mu (N, K, T, 2) = (rho m, theta rad), sigma (N, K, T, 2) (m, rad), rho (N, K, T) the correlation,
    probs (N, K) or (N, T, K), fut (N, T, 2) Cartesian metres. Exact change of variables, no sampling:
    (x, y) = (r cos theta, r sin theta) has Jacobian r, so p(x, y) = p(r, theta) / r, with r = |fut| and
    theta = atan2(y, x) in (-pi, pi]; the 1/r factor is common to every mode. r is floored at
    RHO_FLOOR_M. The polar density is a Gaussian on (r, theta); its mass outside r > 0,
    theta in (-pi, pi] is the model's to keep negligible (angle origin away from the futures).
    """
    target = metrics.polar(np.asarray(fut, np.float64))
    nll = metrics.mixture_nll(mu, sigma, rho, probs, target)
    return nll + np.log(np.maximum(target[..., 0], RHO_FLOOR_M))


def _clean(values):
    return [None if not np.isfinite(v) else round(float(v), 6) for v in values]


def horizon_sums_summary(sq_sum, nll_sum, count, steps, rule: str):
    """(n per horizon, RMSE (H,) m, NLL (H,) nats) from per-step sums of squared errors and NLL
    and per-step counts (T,); NaN where a step has no sample."""
    count = np.asarray(count)
    with np.errstate(invalid="ignore", divide="ignore"):
        nll_step = np.where(count > 0, np.asarray(nll_sum) / np.maximum(count, 1), np.nan)
    n = [int(count[window].min()) for window in metrics.horizon_windows(steps, rule)]
    rmse = metrics.at_horizons(metrics.rmse_from_sums(np.asarray(sq_sum), count), steps, rule)
    return n, rmse, metrics.at_horizons(nll_step, steps, rule)


def summarise_group(s: SampleScores, protocol: Protocol, n_boot: int, seed: int) -> dict:
    steps, rule = protocol.horizon_steps, protocol.horizon
    sq_sum, count = metrics.masked_sums(s.sq, s.mask)
    nll_sum, _ = metrics.masked_sums(s.nll, s.mask)
    n_per_horizon, rmse, nll = horizon_sums_summary(sq_sum, nll_sum, count, steps, rule)
    low, high = metrics.bootstrap_rmse(s.sq, s.mask, steps, rule, n_boot, seed, groups=s.vehicle)
    n = len(s.sq)
    out = {
        "n": n_per_horizon,
        "n_samples": n,
        "rmse_m": _clean(rmse),
        "rmse_ci95": [_clean(low), _clean(high)],        # cluster bootstrap over vehicles
        "n_vehicles": int(len(np.unique(s.vehicle))),
        "nll": _clean(nll),
        "min_ade_m": _clean([s.min_ade.mean() if n else np.nan])[0],
        "min_fde_m": _clean([s.min_fde.mean() if n else np.nan])[0],
        "sums": {"sq_err": _clean(sq_sum), "nll": _clean(nll_sum), "count": [int(c) for c in count]},
    }
    for name, hit in (("lat_accuracy", s.lat_hit), ("lon_accuracy", s.lon_hit)):
        if n and np.isfinite(hit).all():
            out[name] = round(float(hit.mean()), 6)
    return out


def summarise(s: SampleScores, protocol: Protocol, n_boot: int = 200, seed: int = 0) -> dict:
    """{'overall' | 'keep' | 'merge' | 'left' | 'right': summary}; the four subsets partition overall."""
    out = {"overall": summarise_group(s, protocol, n_boot, seed)}
    for name, part in s.by_subset():
        out[name] = summarise_group(part, protocol, n_boot, seed)
    return out
