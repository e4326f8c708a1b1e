"""`newell`: Newell's car-following model behind the same-lane leader, relaxed from the ego's own speed.

Newell (2002), "A simplified car-following theory: a lower order model": in congested traffic a
follower repeats its leader's trajectory, delayed by a time tau and shifted by a distance d,
y(t') = yL(t' - tau) - d. Over the next s seconds the ego then moves as its leader moved from
t - tau to t + s - tau: the first tau of that is in the leader's observed history, the rest is the
leader extrapolated at constant velocity (its last history interval, clipped at 0). d drops out.

The ego is rarely on its leader's delayed trajectory at t (the model holds in congestion only),
so the forecast starts from the ego's own speed and relaxes toward Newell's. Longitudinal (axis 1),
per window step s = 1..T of length dt:

    step(s) = w(s) dN(s) + (1 - w(s)) dE,   w(s) = 1 - exp(-s dt / relax_tau)

with dN(s) = yL(t + s dt - tau) - yL(t + (s - 1) dt - tau) the leader's displacement over the
delayed step and dE the ego's displacement over its last history interval; positions are the
cumulative sum from y = 0. relax_tau -> 0 gives Newell's model, relax_tau -> inf constant
velocity. The leader is `idm`'s: the nearest vehicle ahead in the ego's grid column at t. Without
one the ego keeps constant velocity.

Lateral (axis 0): `immkf-road`'s lane-keeping spring toward the nearest known lane centre, as `idm`.

Fitting, on a seeded training subsample: the delay tau = k dt for every k = 1 .. H - 1 (the
leader's position at t - tau must be observed), each with relax_tau by a bounded scalar search
(log scale) of the mean squared longitudinal error of the samples with a leader; the pair with the
lowest error is kept. lat_tau as `idm`. Spread: per future step, the residual moments of the
training split (`baselines.spread`), so the NLL is a real one.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from baselines.idm import ego_speeds, fit_lat_tau, leader_track
from baselines.immkf_road import lane_keeping_forecast, lane_targets, profile_settings, subsample
from baselines.spread import SingleTrackPredictor
from benchmark.contracts import Batch, FitContext, SampleSet
from benchmark.errors import BenchError
from benchmark.options import Option

RELAX_TAU_BOUNDS = (0.05, 100.0)


@dataclass(frozen=True)
class NewellParams:
    """delay_steps k (tau = k dt), relax_tau s (relaxation from the ego's speed), lat_tau s (lane keeping)."""

    delay_steps: int = 8
    relax_tau: float = 2.0
    lat_tau: float = 2.0

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------- forecast

def leader_steps(leader_y: np.ndarray, delay_steps: int, steps: int) -> np.ndarray:
    """(B, T) the leader's displacement over each delayed window step, metres.

    leader_y (B, H): the leader's longitudinal positions over the history, the last at t. Steps
    1..k come from the history (the leader between t - k dt and t), later ones from its last
    history interval, clipped at 0 (a leader does not reverse)."""
    history = leader_y.shape[1]
    if not 1 <= delay_steps < history:
        raise BenchError(f"newell: delay_steps={delay_steps}: expected 1 .. {history - 1} (the history has "
                         f"{history} points)")
    observed = np.diff(leader_y[:, history - 1 - delay_steps:], axis=1)           # (B, k)
    last = np.maximum(leader_y[:, -1] - leader_y[:, -2], 0.0)
    later = np.repeat(last[:, None], max(steps - delay_steps, 0), 1)
    return np.concatenate([observed, later], 1)[:, :steps]


def relaxation_weights(relax_tau: float, dt: float, steps: int) -> np.ndarray:
    """(T,) w(s) = 1 - exp(-s dt / relax_tau): the weight of Newell's step at window step s."""
    return 1.0 - np.exp(-np.arange(1, steps + 1) * dt / relax_tau)


def last_step(hist: np.ndarray) -> np.ndarray:
    """(B,) the ego's longitudinal displacement over its last history interval, metres (float64)."""
    h = np.asarray(hist, dtype=np.float64)
    return h[:, -1, 1] - h[:, -2, 1]


def relaxed_positions(ego_step: np.ndarray, has: np.ndarray, lead: np.ndarray, relax_tau: float,
                      dt: float) -> np.ndarray:
    """(B, T) positions from y = 0 relaxing from ego_step (B,) m per step toward the leader's delayed
    steps lead (B, T) (`leader_steps`) where has (B,) is set, constant velocity elsewhere."""
    ego = np.asarray(ego_step, dtype=np.float64)[:, None]
    w = relaxation_weights(relax_tau, dt, lead.shape[1])[None]
    follow = w * lead + (1.0 - w) * ego
    return np.cumsum(np.where(has[:, None], follow, ego), 1)


def longitudinal_forecast(ego_step: np.ndarray, has: np.ndarray, leader_y: np.ndarray, delay_steps: int,
                          relax_tau: float, dt: float, steps: int) -> np.ndarray:
    """(B, T) ego longitudinal positions from y = 0; ego_step (B,) m per window step at t, has (B,) bool."""
    return relaxed_positions(ego_step, has, leader_steps(leader_y, delay_steps, steps), relax_tau, dt)


def predict_mean(hist, has, leader_y, lane_centres, p: NewellParams, dt: float, steps: int) -> np.ndarray:
    """(B, T, 2) mean future positions relative to the ego at t."""
    h = np.asarray(hist, dtype=np.float64)
    lon = longitudinal_forecast(last_step(h), has, leader_y, p.delay_steps, p.relax_tau, dt, steps)
    vx = ego_speeds(h, dt)[0]
    c0 = lane_targets(lane_centres, len(h))[:, 0]
    return np.stack([lane_keeping_forecast(c0, vx, p.lat_tau, dt, steps), lon], -1)


# ----------------------------------------------------------------------------- fitting

def fit_follow(ego_step, leader_y, fut_y, fut_mask, dt: float) -> tuple[int, float, float, dict]:
    """(delay_steps, relax_tau s, mse m^2, {k: (relax_tau, mse)}) minimising the mean squared
    longitudinal error over the observed steps of samples that all have a leader."""
    steps = fut_y.shape[1]
    has = np.ones(len(ego_step), dtype=bool)
    by_delay = {}
    for k in range(1, leader_y.shape[1]):
        lead = leader_steps(leader_y, k, steps)                      # fixed while relax_tau is searched

        def loss(log_tau, lead=lead):
            pred = relaxed_positions(ego_step, has, lead, float(np.exp(log_tau)), dt)
            return float(((pred - fut_y) ** 2)[fut_mask].mean())

        result = minimize_scalar(loss, bounds=tuple(np.log(RELAX_TAU_BOUNDS)), method="bounded",
                                 options={"xatol": 1e-3})
        by_delay[k] = (float(np.exp(result.x)), float(result.fun))
    best = min(by_delay, key=lambda k: by_delay[k][1])
    return best, by_delay[best][0], by_delay[best][1], by_delay


# ----------------------------------------------------------------------------- predictor

PROFILE_FIT_SAMPLES = {"quick": 5000, "paper": 20000, "converge": 20000}


class Newell(SingleTrackPredictor):
    """Newell's delayed leader trajectory, relaxed from the ego's speed; lane keeping; spread fitted per step."""

    name = "newell"
    description = ("Newell's car-following behind the same-lane leader (the leader's trajectory delayed by a "
                   "fitted tau, relaxed from the ego's own speed), constant velocity without one, lane keeping "
                   "laterally; spread fitted on the training split")
    option_specs = {"fit_samples": Option(int, low=1, help="training samples the parameters are fitted on "
                                                           "(default 5,000 quick, 20,000 otherwise)")}
    tiny_options = {"fit_samples": 64}

    def __init__(self, context: FitContext):
        super().__init__(context)
        defaults = {profile: {"fit_samples": samples} for profile, samples in PROFILE_FIT_SAMPLES.items()}
        self.fit_samples = profile_settings(self, context, defaults)["fit_samples"]

    def inputs(self, batch: Batch):
        has, track = leader_track(batch, self.context.protocol)
        return batch.hist, has, track[..., 1], batch.lane_centres

    def fit(self, train: SampleSet, val: SampleSet) -> Newell:
        batch = subsample(train, self.fit_samples, self.context.seed, self.name)
        if not batch.fut_mask.any():
            raise BenchError(f"{self.name}: the training subsample has no observed future step to fit on")
        hist, has, leader_y, lanes = self.inputs(batch)
        h = np.asarray(hist, dtype=np.float64)
        fut = np.asarray(batch.fut, dtype=np.float64)
        report = {"train_samples": len(batch), "leader_fraction": float(has.mean())}
        follow = has & batch.fut_mask.any(1)
        if follow.any():
            k, relax_tau, lon_mse, by_delay = fit_follow(last_step(h[follow]), leader_y[follow],
                                                         fut[follow, :, 1], batch.fut_mask[follow], self.dt)
            report.update(train_lon_mse_with_leader=lon_mse,
                          by_delay={f"{d * self.dt:.1f} s": {"relax_tau": t, "lon_mse": m}
                                    for d, (t, m) in by_delay.items()})
        else:
            k, relax_tau = NewellParams.delay_steps, NewellParams.relax_tau
            warnings.warn(f"{self.name}: no training sample has a visible leader; delay and relaxation keep their "
                          f"defaults ({k * self.dt:.1f} s, {relax_tau} s)", stacklevel=2)
        report["fitted_follow"] = bool(follow.any())
        c0 = lane_targets(lanes, len(batch))[:, 0]
        lat_tau, lat_mse = fit_lat_tau(ego_speeds(h, self.dt)[0], c0, fut[..., 0], batch.fut_mask, self.dt)
        self.params = NewellParams(delay_steps=int(k), relax_tau=relax_tau, lat_tau=lat_tau)
        self.fit_spread(train)
        self.fit_report = dict(report, train_lat_mse=lat_mse)
        return self

    def mean(self, batch: Batch) -> np.ndarray:
        return predict_mean(*self.inputs(batch), self.params, self.dt, self.context.protocol.fut_len)

    def report(self) -> dict:
        if self.params is None:
            return {}
        return {"params": self.params.to_dict(), "delay_s": self.params.delay_steps * self.dt,
                "fit": dict(self.fit_report), "sigma_m": self.sigma.tolist(), "rho": self.rho.tolist()}

    def get_state(self) -> dict:
        return self.state()

    def set_state(self, state: dict) -> None:
        self.restore(state, NewellParams)
