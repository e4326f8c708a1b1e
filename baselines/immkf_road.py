"""`immkf-road`: an interacting-multiple-model Kalman filter that knows the road's lanes.

State per sample and mode, as in `immkf`: s = [x, vx, ax, y, vy, ay] (metres, m/s, m/s^2; x lateral,
y longitudinal, relative to the ego at t). Lane centres come from `Batch.lane_centres` (the
training traffic's median lateral position per lane along the road, benchmark.windowing.LaneCentres):
c0 is the known centre nearest to the ego at t (its current lane), cL and cR the centres of the
lanes to its left and right (c0 -/+ DEFAULT_LANE_WIDTH_M where the table knows none). Without any
known centre c0 = 0 (the ego's position at t), so "keep" holds the lateral position.

Modes (K = 5), each a linear Gaussian model with an affine term, x_{k+1} = F x_k + u + w_k:

- ``keep``      lateral position pulled to c0 by a critically damped spring,
                  x'' = -w^2 (x - c) - 2 w x',  w = 1 / ``keep_tau``,
                discretised exactly: [x, vx]_{k+1} = A [x - c, vx]_k + [c, 0] with
                A = exp(-w dt) [[1 + w dt, dt], [-w^2 dt, 1 - w dt]]; longitudinal constant velocity.
- ``keep-acc``  the same lateral model; longitudinal decaying acceleration
                a_{k+1} = exp(-dt / ``accel_tau``) a_k (immkf's `ca` model).
- ``left``, ``right``  the same spring toward cL / cR with w = 1 / ``change_tau`` (a lane change:
                from rest it covers 90 % of the way in 3.89 ``change_tau``, reported as
                ``change_duration_s``); longitudinal constant velocity.
- ``cv``        immkf's constant velocity on both axes (no road knowledge).

Process noise: white acceleration of std ``lat_accel_std`` (per lateral model class: keep, change,
cv) on [x, vx] with gain [dt^2 / 2, dt], ``lon_accel_std`` on [y, vy] for the constant-velocity
longitudinal models, ``lon_accel_step_std`` on [y, vy, ay] for ``keep-acc`` (filterpy's
``Q_discrete_white_noise`` patterns); position measured with white noise ``meas_std``. M[i, j]:
switching probability, ``stay_prob`` on the diagonal, the rest spread evenly.

Filtering and forecast follow `immkf` (filterpy's IMMEstimator order; per-model forecasts with the
mode probabilities propagated by M; the combined point forecast in extras["point"]); with the
affine term u every mode is filterpy's ``KalmanFilter`` with control input B u (tested). Fitting:
moment priors, then L-BFGS-B over the noise stds, time constants and stay probabilities on a seeded
training subsample, minimising the NLL of the training futures under the combined Gaussian (as
`immkf`'s default objective).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize

from baselines.immkf import (
    LOG_2PI,
    POSITION,
    STATE_DIM,
    FittedFilterState,
    JSONTuples,
    combined_forecast,
    gaussian_log_density,
    imm_mix,
    inv_2x2,
    matvec,
    measurement_and_prior,
    mixture_log_density,
    mode_update,
    moment_priors,
    transition_matrix,
)
from benchmark.contracts import Batch, FitContext, Prediction, Predictor, SampleSet
from benchmark.errors import BenchError
from benchmark.options import Option

MODES = ("keep", "keep-acc", "left", "right", "cv")
DEFAULT_LANE_WIDTH_M = 3.7
CHANGE_90_PERCENT = 3.8897        # w t at which a critically damped step response reaches 90 %


@dataclass(frozen=True)
class RoadParams(JSONTuples):
    """Everything that defines the filter. Pairs are (lateral, longitudinal); lat_accel_std is
    (keep, change, cv); stay_prob is per mode in MODES order."""

    meas_std: tuple = (0.1, 0.1)
    lat_accel_std: tuple = (0.3, 0.5, 0.5)
    lon_accel_std: float = 1.0
    lon_accel_step_std: float = 0.3
    keep_tau: float = 1.0
    change_tau: float = 1.5
    accel_tau: float = 2.0
    stay_prob: tuple = (0.95, 0.95, 0.95, 0.95, 0.95)
    init_probs: tuple = (0.3, 0.2, 0.15, 0.15, 0.2)
    vel_mean: tuple = (0.0, 15.0)
    vel_std: tuple = (1.0, 10.0)
    accel_std: tuple = (0.5, 2.0)
    pos_prior_std: float = 10.0


@dataclass(frozen=True)
class RoadSystem:
    """F (K, 6, 6), Q (K, 6, 6), G (K, 6): the affine term per metre of target lateral position
    (u = G * target), R (2, 2), M (K, K), init_probs (K,), prior_offset (6,), P0 (6, 6), dt s."""

    F: np.ndarray
    Q: np.ndarray
    G: np.ndarray
    R: np.ndarray
    M: np.ndarray
    init_probs: np.ndarray
    prior_offset: np.ndarray
    P0: np.ndarray
    dt: float


def spring_block(dt: float, tau: float) -> np.ndarray:
    """2x2 exact transition of the critically damped spring x'' = -w^2 x - 2 w x', w = 1 / tau."""
    w = 1.0 / tau
    return np.exp(-w * dt) * np.array([[1 + w * dt, dt], [-w * w * dt, 1 - w * dt]])


def build_system(params: RoadParams, dt: float) -> RoadSystem:
    K = len(MODES)
    F, Q, G = np.zeros((K, 6, 6)), np.zeros((K, 6, 6)), np.zeros((K, 6))
    gain2 = np.array([dt * dt / 2, dt])
    gain3 = np.array([dt * dt / 2, dt, 1.0])
    cv2 = np.array([[1.0, dt], [0.0, 1.0]])
    keep_std, change_std, cv_std = params.lat_accel_std
    lateral = {"keep": (spring_block(dt, params.keep_tau), keep_std),
               "keep-acc": (spring_block(dt, params.keep_tau), keep_std),
               "left": (spring_block(dt, params.change_tau), change_std),
               "right": (spring_block(dt, params.change_tau), change_std),
               "cv": (cv2, cv_std)}
    alpha = float(np.exp(-dt / params.accel_tau))
    for k, mode in enumerate(MODES):
        A, std = lateral[mode]
        F[k, :2, :2] = A
        Q[k, :2, :2] = np.outer(gain2, gain2) * std ** 2
        if mode != "cv":
            G[k, :2] = np.eye(2)[:, 0] - A[:, 0]          # (I - A) [c, 0] per metre of c
        if mode == "keep-acc":
            F[k, 3:, 3:] = [[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, alpha]]
            Q[k, 3:, 3:] = np.outer(gain3, gain3) * params.lon_accel_step_std ** 2
        else:
            F[k, 3:5, 3:5] = cv2
            Q[k, 3:5, 3:5] = np.outer(gain2, gain2) * params.lon_accel_std ** 2
    R, probs, offset, P0 = measurement_and_prior(params)
    return RoadSystem(F, Q, G, R, transition_matrix(params.stay_prob), probs, offset, P0, float(dt))


# ----------------------------------------------------------------------------- lane targets

def lane_targets(lane_centres: np.ndarray | None, n: int) -> np.ndarray:
    """(n, K) target lateral position of every mode: c0 for keep / keep-acc, cL, cR, 0 for cv.

    lane_centres (n, L) offsets from the ego at t (NaN = unknown) or None.
    """
    c0, left, right = np.zeros(n), np.full(n, -DEFAULT_LANE_WIDTH_M), np.full(n, DEFAULT_LANE_WIDTH_M)
    if lane_centres is not None and lane_centres.shape[1]:
        centres = np.asarray(lane_centres, dtype=np.float64)
        known = np.isfinite(centres)
        has = known.any(1)
        own = np.argmin(np.where(known, np.abs(centres), np.inf), 1)
        rows = np.arange(n)
        c0 = np.where(has, centres[rows, own], 0.0)
        L = centres.shape[1]
        left_known = has & (own > 0)
        left_c = centres[rows, np.maximum(own - 1, 0)]
        left = c0 - DEFAULT_LANE_WIDTH_M
        left = np.where(left_known & np.isfinite(left_c), left_c, left)
        right_c = centres[rows, np.minimum(own + 1, L - 1)]
        right = c0 + DEFAULT_LANE_WIDTH_M
        right = np.where(has & (own < L - 1) & np.isfinite(right_c), right_c, right)
    targets = np.stack([c0, c0, left, right, np.zeros(n)], 1)
    return targets


# ----------------------------------------------------------------------------- batched filter

def affine_predict(x, P, system: RoadSystem, u):
    """x <- F x + u, P <- F P F' + Q for every model; u (B, K, 6)."""
    x = matvec(system.F, x) + u
    P = system.F @ P @ np.swapaxes(system.F, -1, -2) + system.Q
    return x, P


def kf_update(x, P, z, R):
    """Every model's posterior after measuring the position z (B, 2), in the standard form
    P <- P - K S K' (filterpy's Joseph form gives the same up to rounding; tested); also the
    log-likelihood of z per model (B, K)."""
    innovation = z[:, None, :] - x[..., POSITION]
    PHt = P[..., POSITION]                                     # (B, K, 6, 2)
    S = PHt[..., POSITION, :] + R
    S_inv, log_det = inv_2x2(S)
    gain = PHt @ S_inv
    x = x + matvec(gain, innovation)
    P = P - gain @ np.swapaxes(PHt, -1, -2)
    mahalanobis = (innovation * matvec(S_inv, innovation)).sum(-1)
    return x, P, -0.5 * (mahalanobis + log_det) - LOG_2PI


def road_filter(z: np.ndarray, targets: np.ndarray, system: RoadSystem, record: bool = False):
    """IMM over measured positions z (B, H, 2) with per-sample mode targets (B, K).

    Returns (x (B, K, 6), P (B, K, 6, 6), mu (B, K), trace or None); the trace holds x_steps,
    P_steps, mu_steps after every update.
    """
    z = np.asarray(z, dtype=np.float64)
    B, K = len(z), len(MODES)
    u = targets[..., None] * system.G[None]
    x0 = np.zeros((B, STATE_DIM))
    x0[:, POSITION] = z[:, 0]
    x0 += system.prior_offset
    x = np.repeat(x0[:, None], K, axis=1)
    P = np.broadcast_to(system.P0, (B, K, STATE_DIM, STATE_DIM)).copy()
    mu = np.broadcast_to(system.init_probs, (B, K)).copy()
    steps = []
    for h in range(z.shape[1]):
        if h > 0:
            x, P = affine_predict(*imm_mix(x, P, mu, system.M), system, u)
        x, P, log_lik = kf_update(x, P, z[:, h], system.R)
        mu = mode_update(mu, system.M, log_lik)
        if record:
            steps.append((x, P, mu))
    trace = None
    if record:
        trace = {name: np.stack([s[i] for s in steps], 1) for i, name in enumerate(("x_steps", "P_steps", "mu_steps"))}
    return x, P, mu, trace


def road_forecast(x, P, mu, targets, system: RoadSystem, steps: int):
    """Per-model forecasts: mean (B, K, T, 2), cov (B, K, T, 2, 2) (+ R), step_probs (B, T, K)."""
    u = targets[..., None] * system.G[None]
    means, covs, probs = [], [], []
    for _ in range(steps):
        x, P = affine_predict(x, P, system, u)
        mu = mu @ system.M
        means.append(x[..., POSITION])
        covs.append(P[..., POSITION, :][..., POSITION] + system.R)
        probs.append(mu)
    return np.stack(means, 2), np.stack(covs, 2), np.stack(probs, 1)


def forecast(params: RoadParams, dt: float, hist, targets, steps: int):
    system = build_system(params, dt)
    x, P, mu, _ = road_filter(hist, targets, system)
    mean, cov, step_probs = road_forecast(x, P, mu, targets, system, steps)
    return mean, cov, step_probs, mu


def forecast_losses(params: RoadParams, dt: float, hist, targets, fut, fut_mask) -> dict:
    """Mean NLLs (nats) of the unmasked future points: "mixture" and "combined" (see immkf)."""
    mean, cov, step_probs, _ = forecast(params, dt, hist, targets, fut.shape[1])
    target = np.asarray(fut, dtype=np.float64)
    point, point_cov = combined_forecast(mean, cov, step_probs)
    return {"mixture": float(-mixture_log_density(mean, cov, step_probs, target)[fut_mask].mean()),
            "combined": float(-gaussian_log_density(point, point_cov, target)[fut_mask].mean())}


# ----------------------------------------------------------------------------- fitting

STD_BOUNDS, TAU_BOUNDS, STAY_BOUNDS = (1e-3, 30.0), (0.1, 30.0), (0.5, 0.999)


def params_to_vector(p: RoadParams) -> np.ndarray:
    stds = np.log(np.concatenate([p.meas_std, p.lat_accel_std, [p.lon_accel_std, p.lon_accel_step_std]]))
    taus = np.log([p.keep_tau, p.change_tau, p.accel_tau])
    stay = np.asarray(p.stay_prob)
    return np.concatenate([stds, taus, np.log(stay / (1 - stay))])


def vector_to_params(theta: np.ndarray, base: RoadParams) -> RoadParams:
    stds, taus = np.exp(theta[:7]), np.exp(theta[7:10])
    stay = 1.0 / (1.0 + np.exp(-theta[10:]))
    f = lambda values: tuple(float(v) for v in values)
    return replace(base, meas_std=f(stds[:2]), lat_accel_std=f(stds[2:5]), lon_accel_std=float(stds[5]),
                   lon_accel_step_std=float(stds[6]), keep_tau=float(taus[0]), change_tau=float(taus[1]),
                   accel_tau=float(taus[2]), stay_prob=f(stay))


def search_bounds() -> list:
    logit = lambda p: float(np.log(p / (1 - p)))
    return ([tuple(np.log(STD_BOUNDS))] * 7 + [tuple(np.log(TAU_BOUNDS))] * 3
            + [(logit(STAY_BOUNDS[0]), logit(STAY_BOUNDS[1]))] * len(MODES))


def fit_params(hist, targets, fut, fut_mask, dt: float, start: RoadParams = RoadParams(),
               max_evals: int = 300, objective: str = "combined") -> tuple[RoadParams, float]:
    """Moment priors, then bounded L-BFGS-B on the chosen forecast loss; (params, loss)."""
    base = replace(start, **moment_priors(hist, dt))

    def loss(theta):
        value = forecast_losses(vector_to_params(theta, base), dt, hist, targets, fut, fut_mask)[objective]
        return value if np.isfinite(value) else 1e6

    bounds = search_bounds()
    theta0 = np.clip(params_to_vector(base), [lo for lo, _ in bounds], [hi for _, hi in bounds])
    result = minimize(loss, theta0, method="L-BFGS-B", bounds=bounds, options={"maxfun": max_evals})
    return vector_to_params(result.x, base), float(result.fun)


def lane_keeping_forecast(offset: np.ndarray, vx: np.ndarray, tau: float, dt: float, steps: int) -> np.ndarray:
    """(B, T) lateral positions of the deterministic ``keep`` model from x = 0, x' = vx at t
    toward the lane centre at `offset` (B,) metres (closed form of the critically damped spring)."""
    w = 1.0 / tau
    t = (np.arange(steps) + 1) * dt
    decay = np.exp(-w * t)[None]
    dev0 = -np.asarray(offset, dtype=np.float64)[:, None]        # x - c at t
    dev = decay * (dev0 + (np.asarray(vx, dtype=np.float64)[:, None] + w * dev0) * t[None])
    return offset[:, None] + dev


# ----------------------------------------------------------------------------- predictor

PROFILE_DEFAULTS = {"quick": {"fit_samples": 600, "max_evals": 150},
                    "paper": {"fit_samples": 4000, "max_evals": 600}}
# no training loop to converge: under the converge profile it is fitted as under paper
PROFILE_DEFAULTS["converge"] = PROFILE_DEFAULTS["paper"]
FIT_OBJECTIVES = ("combined", "mixture")
FIT_OPTIONS = {"fit_samples": Option(int, low=1, help="training samples the parameters are fitted on "
                                                      "(default by profile)"),
               "max_evals": Option(int, low=1, help="objective evaluations of the L-BFGS-B fit (default by profile)")}


def profile_settings(cls, context: FitContext, defaults: dict) -> dict:
    """The profile's defaults updated by the model's options, typed and checked by its declared
    `option_specs` (the check the runner makes before any data is loaded)."""
    if context.profile not in defaults:
        raise BenchError(f"{cls.name}: unknown profile '{context.profile}'; valid: {', '.join(defaults)}")
    return dict(defaults[context.profile]) | cls.check_options(context.options)


def subsample(samples: SampleSet, limit: int, seed: int, name: str) -> Batch:
    if len(samples) == 0:
        raise BenchError(f"{name}: cannot fit on an empty training split")
    idx = np.arange(len(samples))
    if len(samples) > limit:
        idx = np.sort(np.random.default_rng(seed).choice(len(samples), limit, replace=False))
    return samples.gather(idx)


class IMMKFRoad(FittedFilterState, Predictor):
    """Road-aware IMM: lane keeping, lane changes left / right, CV and decaying acceleration."""

    name = "immkf-road"
    params_class = RoadParams
    description = ("IMM Kalman filter with lane-keeping, lane-change left/right (to the lane centres), "
                   "CV and decaying-acceleration modes; noise, time constants and switching fitted")
    option_specs = {**FIT_OPTIONS, "fit_objective": Option(str, choices=FIT_OBJECTIVES,
                                                           help="what the fit minimises (default combined)")}
    tiny_options = {"fit_samples": 64, "max_evals": 20}

    def __init__(self, context: FitContext):
        super().__init__(context)
        self.settings = profile_settings(self, context, {k: dict(v, fit_objective="combined")
                                                         for k, v in PROFILE_DEFAULTS.items()})
        self.params: RoadParams | None = None
        self.fit_report: dict = {}

    @property
    def dt(self) -> float:
        return float(self.context.protocol.dt)

    def fit(self, train: SampleSet, val: SampleSet) -> IMMKFRoad:
        batch = subsample(train, self.settings["fit_samples"], self.context.seed, self.name)
        if not batch.fut_mask.any():
            raise BenchError(f"{self.name}: the training subsample has no observed future step to fit on")
        targets = lane_targets(batch.lane_centres, len(batch))
        self.params, loss = fit_params(batch.hist, targets, batch.fut, batch.fut_mask, self.dt,
                                       max_evals=self.settings["max_evals"], objective=self.settings["fit_objective"])
        self.fit_report = {"objective": self.settings["fit_objective"], "train_loss": loss,
                           "train_samples": len(batch),
                           "lane_known_fraction": float(np.mean(_lane_known(batch.lane_centres, len(batch))))}
        if len(val):
            v = subsample(val, self.settings["fit_samples"], self.context.seed, self.name)
            losses = forecast_losses(self.params, self.dt, v.hist, lane_targets(v.lane_centres, len(v)), v.fut,
                                     v.fut_mask)
            self.fit_report |= {f"val_{k}_nll": losses[k] for k in losses}
        return self

    def predict(self, batch: Batch) -> Prediction:
        if self.params is None:
            raise BenchError(f"{self.name}: predict called before fit or load")
        targets = lane_targets(batch.lane_centres, len(batch))
        mean, cov, step_probs, filtered = forecast(self.params, self.dt, batch.hist, targets,
                                                   self.context.protocol.fut_len)
        sigma = np.sqrt(np.stack([cov[..., 0, 0], cov[..., 1, 1]], -1))
        rho = np.clip(cov[..., 0, 1] / (sigma[..., 0] * sigma[..., 1]), -0.999, 0.999)
        point, _ = combined_forecast(mean, cov, step_probs)
        return Prediction(mu=mean, sigma=sigma, rho=rho, probs=step_probs.mean(1),
                          extras={"step_probs": step_probs, "filtered_probs": filtered, "point": point})

    def report(self) -> dict:
        if self.params is None:
            return {}
        return {"modes": list(MODES), "params": self.params.to_dict(),
                "change_duration_s": CHANGE_90_PERCENT * self.params.change_tau, "fit": dict(self.fit_report)}



def _lane_known(lane_centres, n) -> np.ndarray:
    if lane_centres is None or not lane_centres.shape[1]:
        return np.zeros(n, bool)
    return np.isfinite(lane_centres).any(1)
