"""`idm`: the Intelligent Driver Model rolled forward behind the same-lane leader.

Longitudinal (axis 1). The ego starts at y = 0 with the speed of its last history interval (as
`cv`); its acceleration is the IDM (Treiber, Hennecke & Helbing 2000) with exponent delta = 4:

    dv/dt = a [1 - (v / v0)^4 - (s* / s)^2],   s* = s0 + max(0, v T + v (v - vL) / (2 sqrt(a b)))

s = yL - y is the front-to-front distance to the leader (the batches carry no vehicle lengths, so
the fitted s0 includes the leader's length); without a leader the interaction term is dropped
(free road). The leader is the nearest vehicle ahead (dy > 0) in the ego's grid column (the middle
column, same lane) at t, predicted at constant velocity (its last history interval, clipped at 0);
`protocol.grid_range_m` bounds how far ahead one can be seen. With option ``leader=idm`` the leader
is instead rolled forward by the same IDM behind its own leader (the next vehicle ahead in that
column, at constant velocity), one level deep; a leader without one follows the no-leader rule.
With option ``desired_gap=current`` each follower's desired gap s* is scaled by a factor c fixed at
t, so that its IDM acceleration at t is zero (c = s sqrt(1 - (v / v0)^4) / s*, the free term
floored at FREE_FLOOR): a driver keeps the gap it keeps now, and responds only to how the gap and
the speeds change from there (with the default ``fitted`` every driver wants the fitted s*).
Integration: SUBSTEPS ballistic steps per window step (v clipped at 0, s floored at MIN_GAP_M);
the acceleration is floored at -MAX_BRAKE_MS2.

Lateral (axis 0): `immkf-road`'s lane-keeping model as a deterministic forecast, a critically damped
spring from the last history interval's lateral speed toward the nearest known lane centre
(`Batch.lane_centres`; the ego's position at t where none is known), with time constant
``lat_tau``.

Fitting. v0, T, s0, a, b by L-BFGS-B (log coordinates, bounded to physical ranges, BOUNDS;
finite differences) minimising the
mean squared longitudinal error over the observed future steps of a seeded training subsample;
``lat_tau`` by a bounded scalar search of the mean squared lateral error. The rule for samples
without a visible leader (option ``no_leader``: "idm" free road, or "cv" constant velocity, since the
leader may be just beyond the grid) is, unless given, the one of the two fits with the lower mean
squared longitudinal error on the validation split. Spread: per future step
the standard deviations and correlation of the training residuals about the forecast (moments about
zero, as `cv`), so the NLL is a real one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy.optimize import minimize, minimize_scalar

from baselines.immkf_road import FIT_OPTIONS, lane_keeping_forecast, lane_targets, profile_settings, subsample
from baselines.spread import SingleTrackPredictor
from benchmark.contracts import Batch, FitContext, SampleSet
from benchmark.errors import BenchError
from benchmark.options import Option

SUBSTEPS = 4
MIN_GAP_M = 0.1
MAX_BRAKE_MS2 = 9.0
FREE_FLOOR = 0.01      # desired_gap=current: a driver at or above v0 is treated as at 0.9975 v0


@dataclass(frozen=True)
class IDMParams:
    """v0 m/s desired speed, T s time headway, s0 m minimum front-to-front gap, a m/s^2 maximum
    acceleration, b m/s^2 comfortable deceleration, lat_tau s lane-keeping time constant."""

    v0: float = 30.0
    T: float = 1.5
    s0: float = 7.0
    a: float = 1.0
    b: float = 1.5
    lat_tau: float = 2.0

    def to_dict(self) -> dict:
        return asdict(self)


IDM_FIELDS = ("v0", "T", "s0", "a", "b")
# Physical ranges. Unbounded, the fit on the CommonRoad US-101 scenes ran T and s0 to ~0 (no
# interaction at all) and did worse on held-out vehicles than with these bounds.
BOUNDS = {"v0": (5.0, 45.0), "T": (0.5, 3.0), "s0": (3.0, 15.0), "a": (0.3, 3.0), "b": (0.5, 5.0)}
LAT_TAU_BOUNDS = (0.2, 30.0)


# ----------------------------------------------------------------------------- batch inputs

def leader_track(batch: Batch, protocol, rank: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(has (B,) bool, track (B, H, 2) m): the nearest neighbour ahead (dy > 0 at t) in the ego's
    grid column and its history, relative to the ego at t (zeros where there is none); rank 1 is
    the next one ahead of that, and so on."""
    cells = protocol.grid_cells
    middle = protocol.grid_lanes // 2
    slots = np.arange(middle * cells, (middle + 1) * cells)
    nbrs = np.asarray(batch.nbrs[:, slots], dtype=np.float64)            # (B, C, H, 2)
    present = np.asarray(batch.nbr_mask[:, slots])
    dy = nbrs[:, :, -1, 1]
    masked = np.where(present & (dy > 0), dy, np.inf)
    pick = np.argsort(masked, 1, kind="stable")[:, rank]
    rows = np.arange(len(batch))
    has = np.isfinite(masked[rows, pick])
    return has, np.where(has[:, None, None], nbrs[rows, pick], 0.0)


def same_lane_leader(batch: Batch, protocol, rank: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(has (B,) bool, gap (B,) m, speed (B,) m/s) of the nearest neighbour ahead in the ego's column
    (rank 0; `leader_track`), gap measured from the ego."""
    has, track = leader_track(batch, protocol, rank)
    gap = np.where(has, track[:, -1, 1], np.inf)
    speed = (track[:, -1, 1] - track[:, -2, 1]) / protocol.dt
    return has, gap, np.where(has, np.maximum(speed, 0.0), 0.0)


def ego_speeds(hist: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(lateral, longitudinal) speed (B,) each from the last history interval, m/s."""
    h = np.asarray(hist, dtype=np.float64)
    v = (h[:, -1] - h[:, -2]) / dt
    return v[:, 0], v[:, 1]


# ----------------------------------------------------------------------------- dynamics

def desired_gap(v, dv, p: IDMParams):
    """The IDM's desired gap s* (m) at speed v and approach rate dv = v - vL."""
    return p.s0 + np.maximum(0.0, v * p.T + v * dv / (2.0 * np.sqrt(p.a * p.b)))


def idm_acceleration(v, gap, dv, has_leader, p: IDMParams, gap_scale=None):
    """IDM acceleration (m/s^2) at speed v, gap to the leader, approach rate dv = v - vL; gap_scale
    (B,) multiplies the desired gap (`equilibrium_gap_scale`), None leaves it as fitted."""
    free = 1.0 - (np.maximum(v, 0.0) / p.v0) ** 4
    s_star = desired_gap(v, dv, p)
    if gap_scale is not None:
        s_star = gap_scale * s_star
    interaction = np.where(has_leader, (s_star / np.maximum(gap, MIN_GAP_M)) ** 2, 0.0)
    return np.maximum(p.a * (free - interaction), -MAX_BRAKE_MS2)


def equilibrium_gap_scale(v, gap, v_ahead, has_ahead, p: IDMParams) -> np.ndarray:
    """(B,) factor c on the desired gap that makes the IDM acceleration zero at this state:
    a [1 - (v / v0)^4 - (c s* / s)^2] = 0, the free term floored at FREE_FLOOR; 1 without a leader."""
    free = np.maximum(1.0 - (np.maximum(v, 0.0) / p.v0) ** 4, FREE_FLOOR)
    gap = np.where(has_ahead, np.maximum(gap, MIN_GAP_M), 1.0)
    scale = gap * np.sqrt(free) / desired_gap(v, v - v_ahead, p)
    return np.where(has_ahead, scale, 1.0)


def idm_rollout(v0, has_leader, gap0, leader_speed, p: IDMParams, dt: float, steps: int,
                no_leader: str = "idm", second=None, gap_rule: str = "fitted") -> np.ndarray:
    """(B, T) ego longitudinal positions at the window steps from y = 0, speed v0 (B,) at t.

    no_leader: "idm" (free-road IDM) or "cv" (constant velocity) for samples without a leader.
    second: None (the leader keeps constant velocity) or (has (B,), gap (B,) m from the ego,
    speed (B,) m/s) of the leader's own leader, which keeps constant velocity while the leader
    follows it by the same IDM (and the no-leader rule where it has none).
    gap_rule: "fitted" (every follower wants s*) or "current" (each follower's s* scaled by
    `equilibrium_gap_scale` at t, the ego's and, one level deep, the leader's)."""
    h = dt / SUBSTEPS
    v = np.asarray(v0, dtype=np.float64).copy()
    y = np.zeros_like(v)
    leader = np.where(has_leader, gap0, 0.0).astype(np.float64)
    vl = np.asarray(leader_speed, dtype=np.float64).copy()
    scale = scale_l = None
    if gap_rule == "current":
        scale = equilibrium_gap_scale(v, leader, vl, has_leader, p)
    if second is not None:
        has2 = np.asarray(second[0], bool) & np.asarray(has_leader, bool)
        ahead = np.where(has2, second[1], 0.0).astype(np.float64)
        v2 = np.asarray(second[2], dtype=np.float64)
        if gap_rule == "current":
            scale_l = equilibrium_gap_scale(vl, ahead - leader, v2, has2, p)
    out = np.empty((len(v), steps))
    for step in range(steps):
        for _ in range(SUBSTEPS):
            acc = _step_acceleration(v, leader - y, vl, has_leader, p, no_leader, scale)
            v, y = _advance(v, y, acc, h)
            if second is None:
                leader = leader + vl * h
            else:
                acc_l = _step_acceleration(vl, ahead - leader, v2, has2, p, no_leader, scale_l)
                vl, leader = _advance(vl, leader, np.where(has_leader, acc_l, 0.0), h)
                ahead = ahead + v2 * h
        out[:, step] = y
    return out


def _step_acceleration(v, gap, v_ahead, has_ahead, p: IDMParams, no_leader: str, gap_scale=None):
    acc = idm_acceleration(v, gap, v - v_ahead, has_ahead, p, gap_scale)
    return np.where(has_ahead, acc, 0.0) if no_leader == "cv" else acc


def _advance(v, y, acc, h):
    """(speed, position) after one ballistic substep of length h s (speed clipped at 0)."""
    v_new = np.maximum(v + acc * h, 0.0)
    return v_new, y + 0.5 * (v + v_new) * h


def predict_mean(hist, has, gap, speed, lane_centres, p: IDMParams, dt: float, steps: int,
                 no_leader: str = "idm", second=None, gap_rule: str = "fitted") -> np.ndarray:
    """(B, T, 2) mean future positions relative to the ego at t (second, gap_rule: `idm_rollout`)."""
    vx, vy = ego_speeds(hist, dt)
    lon = idm_rollout(vy, has, gap, speed, p, dt, steps, no_leader, second, gap_rule)
    c0 = lane_targets(lane_centres, len(hist))[:, 0]
    lat = lane_keeping_forecast(c0, vx, p.lat_tau, dt, steps)
    return np.stack([lat, lon], -1)


# ----------------------------------------------------------------------------- fitting

def _to_vector(p: IDMParams) -> np.ndarray:
    return np.log([getattr(p, f) for f in IDM_FIELDS])


def _from_vector(theta, base: IDMParams) -> IDMParams:
    return replace(base, **{f: float(np.exp(v)) for f, v in zip(IDM_FIELDS, theta, strict=True)})


def fit_idm(v_ego, has, gap, speed, fut_y, fut_mask, dt: float, start: IDMParams = IDMParams(),
            max_evals: int = 400, no_leader: str = "idm", second=None,
            gap_rule: str = "fitted") -> tuple[IDMParams, float]:
    """IDM parameters minimising the mean squared longitudinal error; (params, mse m^2)."""
    steps = fut_y.shape[1]

    def loss(theta):
        pred = idm_rollout(v_ego, has, gap, speed, _from_vector(theta, start), dt, steps, no_leader, second,
                           gap_rule)
        value = float(((pred - fut_y) ** 2)[fut_mask].mean())
        return value if np.isfinite(value) else 1e9

    bounds = [tuple(np.log(BOUNDS[f])) for f in IDM_FIELDS]
    theta0 = np.clip(_to_vector(start), [lo for lo, _ in bounds], [hi for _, hi in bounds])
    result = minimize(loss, theta0, method="L-BFGS-B", bounds=bounds, options={"maxfun": max_evals})
    return _from_vector(result.x, start), float(result.fun)


def fit_lat_tau(vx, c0, fut_x, fut_mask, dt: float) -> tuple[float, float]:
    """Lane-keeping time constant minimising the mean squared lateral error; (tau, mse m^2)."""
    steps = fut_x.shape[1]

    def loss(log_tau):
        pred = lane_keeping_forecast(c0, vx, float(np.exp(log_tau)), dt, steps)
        return float(((pred - fut_x) ** 2)[fut_mask].mean())

    result = minimize_scalar(loss, bounds=tuple(np.log(LAT_TAU_BOUNDS)), method="bounded",
                             options={"xatol": 1e-3})
    return float(np.exp(result.x)), float(result.fun)


# ----------------------------------------------------------------------------- predictor

PROFILE_DEFAULTS = {"quick": {"fit_samples": 5000, "max_evals": 400},
                    "paper": {"fit_samples": 20000, "max_evals": 800}}
# no training loop to converge: under the converge profile it is fitted as under paper
PROFILE_DEFAULTS["converge"] = PROFILE_DEFAULTS["paper"]
NO_LEADER_RULES = ("idm", "cv")
LEADER_MODELS = ("cv", "idm")
GAP_RULES = ("fitted", "current")
# options that shape the fitted state: a state saved under one value cannot be loaded under another
STATE_OPTIONS = {"leader": "cv", "desired_gap": "fitted"}


class IDM(SingleTrackPredictor):
    """IDM behind the same-lane leader (CV leader, or IDM one level deep), lane keeping laterally,
    spread fitted per step."""

    name = "idm"
    description = ("Intelligent Driver Model behind the same-lane leader (constant-velocity leader, free road "
                   "without one), lane keeping laterally; IDM parameters and spread fitted on the training split")
    option_specs = {**FIT_OPTIONS,
                    "no_leader": Option(str, choices=NO_LEADER_RULES, help="rule for samples without a leader "
                                        "(default: the one of the two fits better on the validation split)"),
                    "leader": Option(str, choices=LEADER_MODELS, help="how the leader moves: constant velocity "
                                     "(default) or the same IDM behind its own leader"),
                    "desired_gap": Option(str, choices=GAP_RULES, help="every driver wants the fitted desired "
                                          "gap (default), or each keeps its current gap (s* scaled per "
                                          "sample so that its acceleration at t is zero)")}
    tiny_options = {"fit_samples": 64, "max_evals": 30}

    def __init__(self, context: FitContext):
        super().__init__(context)
        self.settings = profile_settings(self, context, {k: dict(v, no_leader="", **STATE_OPTIONS)
                                                         for k, v in PROFILE_DEFAULTS.items()})
        self.no_leader = "idm"

    def leaders(self, batch: Batch):
        """(has, gap, speed, second) of `idm_rollout`: the leader and, under leader=idm, its own."""
        protocol = self.context.protocol
        has, gap, speed = same_lane_leader(batch, protocol)
        second = same_lane_leader(batch, protocol, rank=1) if self.settings["leader"] == "idm" else None
        return has, gap, speed, second

    def inputs(self, batch: Batch):
        has, gap, speed, second = self.leaders(batch)
        return batch.hist, has, gap, speed, batch.lane_centres, second

    def fit(self, train: SampleSet, val: SampleSet) -> IDM:
        batch = subsample(train, self.settings["fit_samples"], self.context.seed, self.name)
        if not batch.fut_mask.any():
            raise BenchError(f"{self.name}: the training subsample has no observed future step to fit on")
        hist, has, gap, speed, lanes, second = self.inputs(batch)
        vx, vy = ego_speeds(hist, self.dt)
        fut = np.asarray(batch.fut, dtype=np.float64)
        # the no-leader rule ("idm": free road; "cv": constant velocity, the leader being possibly
        # just beyond the grid) is chosen on the validation split unless given as an option
        choices = [self.settings["no_leader"]] if self.settings["no_leader"] else list(NO_LEADER_RULES)
        check = subsample(val, self.settings["fit_samples"], self.context.seed, self.name) if len(val) else batch
        v_has, v_gap, v_speed, v_second = self.leaders(check)
        v_vy = ego_speeds(check.hist, self.dt)[1]
        v_fut = np.asarray(check.fut[..., 1], dtype=np.float64)
        fits = {}
        for rule in choices:
            params, lon_mse = fit_idm(vy, has, gap, speed, fut[..., 1], batch.fut_mask, self.dt,
                                      max_evals=self.settings["max_evals"], no_leader=rule, second=second,
                                      gap_rule=self.settings["desired_gap"])
            pred = idm_rollout(v_vy, v_has, v_gap, v_speed, params, self.dt, v_fut.shape[1], rule, v_second,
                               self.settings["desired_gap"])
            fits[rule] = (params, lon_mse, float(((pred - v_fut) ** 2)[check.fut_mask].mean()))
        self.no_leader = min(fits, key=lambda rule: fits[rule][2])
        params, lon_mse, _ = fits[self.no_leader]
        c0 = lane_targets(lanes, len(batch))[:, 0]
        lat_tau, lat_mse = fit_lat_tau(vx, c0, fut[..., 0], batch.fut_mask, self.dt)
        self.params = replace(params, lat_tau=lat_tau)
        self.fit_spread(train)
        self.fit_report = {"train_samples": len(batch), "leader_fraction": float(has.mean()),
                           "train_lon_mse": lon_mse, "train_lat_mse": lat_mse, "no_leader": self.no_leader,
                           "check_split": "val" if len(val) else "train",
                           "check_lon_mse": {rule: fit[2] for rule, fit in fits.items()},
                           "params_by_rule": {rule: fit[0].to_dict() for rule, fit in fits.items()}}
        if second is not None:
            self.fit_report["second_leader_fraction"] = float((second[0] & has).mean())
        return self

    def mean(self, batch: Batch) -> np.ndarray:
        hist, has, gap, speed, lanes, second = self.inputs(batch)
        return predict_mean(hist, has, gap, speed, lanes, self.params, self.dt, self.context.protocol.fut_len,
                            self.no_leader, second, self.settings["desired_gap"])

    def report(self) -> dict:
        if self.params is None:
            return {}
        # an option that shapes the state enters the report only when it is not its default, so the
        # reports of results from before the option existed are what the code writes today
        shaping = {k: self.settings[k] for k, default in STATE_OPTIONS.items() if self.settings[k] != default}
        return {"params": self.params.to_dict(), "delta": 4, "no_leader": self.no_leader, **shaping,
                "fit": dict(self.fit_report), "sigma_m": self.sigma.tolist(), "rho": self.rho.tolist()}

    def get_state(self) -> dict:
        return self.state(no_leader=self.no_leader, **{k: self.settings[k] for k in STATE_OPTIONS})

    def set_state(self, state: dict) -> None:
        for option, default in STATE_OPTIONS.items():
            saved = state.get(option, default)
            if saved != self.settings[option]:
                raise BenchError(f"{self.name}: state saved with {option}={saved}, this predictor has "
                                 f"{option}={self.settings[option]}")
        self.restore(state, IDMParams)
        self.no_leader = state["no_leader"]
