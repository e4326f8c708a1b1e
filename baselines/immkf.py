"""`immkf`: an interacting-multiple-model (IMM) Kalman filter baseline, batched in numpy.

Models. Every sample carries one shared state per model, s = [x, vx, ax, y, vy, ay] (metres,
m/s, m/s^2; x lateral, y longitudinal). Two kinematic models act on it, axis by axis:

- ``cv`` constant velocity, embedded in the CA state with zeroed acceleration rows: the transition
  sets a = 0, and the process noise is a piecewise-constant white acceleration of std
  ``cv_accel_std`` per axis (filterpy's ``Q_discrete_white_noise(2, dt, var)`` on [p, v]).
- ``ca`` decaying (Singer-type) acceleration: a_{k+1} = alpha a_k + w_k with
  alpha = exp(-dt / ``accel_tau``) per axis, so a forecast extrapolates an acceleration that fades
  with time constant tau instead of 0.5 a t^2 for 5 s (tau = inf is constant acceleration); w_k
  enters as a white acceleration increment per step of std ``ca_accel_step_std`` (the
  ``Q_discrete_white_noise(3, dt, var)`` pattern on [p, v, a]).

Both observe the position with white noise of std ``meas_std`` per axis. ``M[i, j]`` is the
probability of switching from model i to model j within one step (filterpy's convention). No
lane-change model is included: nothing here shows that one earns its place (see the report).

Filtering follows filterpy's ``IMMEstimator`` exactly (tested to 1e-9): the state prior sits on
the first history point with a diffuse position std ``pos_prior_std`` and velocity/acceleration
priors estimated on the training split; then ``update(z_0)``, and ``predict(); update(z_h)`` for
h = 1..H-1. The one deliberate difference: mode probabilities are updated in log space, where
filterpy floors each likelihood at the smallest float (identical whenever nothing underflows).

Forecast. From the filtered model-conditioned posteriors each model forecasts on its own for
every future step s (repeated predict, no measurements) while the mode probabilities propagate by
``mu_s = mu_{s-1} M`` (CONVENTIONS.md section 5). Component k at step s is model k's Gaussian of
the position, with covariance H P H' + R (the future is scored against measured positions, so the
measurement noise belongs to it), and weight mu_s[k]: a real mixture density, so its NLL is real.
``forecast_mixing=True`` instead keeps the IMM interaction going through the forecast (mix the
posteriors with the mixing weights of the current mode probabilities before every predict), which
makes component k the moment-matched p(position_s | mode_s = k). In a check on windows cut from
the CommonRoad US-101 scenes the plain per-model forecast had the lower NLL, both on the fit
windows and on held-out scenes, hence the default.

The contract holds one weight vector per sample: ``Prediction.probs`` is the mean of the step
weights over the T steps (the single vector that minimises the summed KL divergence
sum_s KL(mu_s || p)); the exact step weights are in ``extras["step_probs"]`` (N, T, K) and the
filtered mode probabilities at t in ``extras["filtered_probs"]`` (N, K).

The IMM's point forecast ``extras["point"]`` (N, T, 2) is the probability-weighted mean of the
components; with the law-of-total-covariance spread it forms the combined (moment-matched)
Gaussian, the IMM's classical single output (``combined_forecast``).

Fitting (``IMMKF.fit``). (1) Moment estimates on the training histories give the priors of the
first state: mean and std of the velocity over the first four intervals, and the std of the
acceleration between the first and last four intervals. (2) The six noise stds, the two diagonal
entries of M and the two ``accel_tau`` are fitted on a training subsample drawn with
``context.seed`` by scipy's L-BFGS-B (finite-difference gradients; deterministic) in bounded
log / logit coordinates, minimising the mean forecast NLL of the training futures (masked steps
excluded) under option ``fit_objective``:

- ``combined`` (default): the NLL under the combined Gaussian around the point forecast. It
  charges the point forecast's error directly, so every component's mean has to be useful.
- ``mixture``: the NLL under the K-component mixture (the benchmark's NLL). It lets the ``ca``
  component become a broad catch-all whose mean follows noise; on sim-us101 that fit had the lower
  mixture NLL but a point forecast worse than constant velocity at every horizon, which is why
  it is not the default.
- ``both``: the sum of the two, a compromise that keeps most of the mixture NLL; its search is
  slower to settle (on sim-us101 its 1 s point error was above constant velocity's at
  max_evals=300 and below it at 900).

The fitted values are predictive, not physical, noise levels: the objective only sees forecasts.
``fit_report`` keeps the minimised loss and both validation NLLs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy.optimize import minimize

from benchmark.contracts import Batch, FitContext, Prediction, Predictor, SampleSet
from benchmark.errors import BenchError
from benchmark.options import Option
from benchmark.options import parse_options as parse_named_options

STATE_DIM = 6
AXIS_SLOTS = ((0, 1, 2), (3, 4, 5))      # [p, v, a] indices of the lateral and longitudinal axes
POSITION = [0, 3]                        # the measured slots (x, y)
MODEL_NAMES = ("cv", "ca")
LOG_2PI = np.log(2.0 * np.pi)


class JSONTuples:
    """to_dict / from_dict for a parameter dataclass whose tuple fields travel as JSON lists."""

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict):
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items()})


@dataclass(frozen=True)
class IMMParams(JSONTuples):
    """Everything that defines the filter; pairs are (lateral, longitudinal).

    meas_std m, cv_accel_std m/s^2, ca_accel_step_std m/s^2 per step, stay_prob = diag(M) per model,
    vel_mean / vel_std m/s and accel_std m/s^2 of the prior at the first history point,
    pos_prior_std m (diffuse: the first update sets the position), init_probs per model,
    accel_tau s: time constant of the decaying acceleration of the ``ca`` model.
    """

    meas_std: tuple = (0.1, 0.1)
    cv_accel_std: tuple = (0.3, 1.0)
    ca_accel_step_std: tuple = (0.1, 0.3)
    stay_prob: tuple = (0.95, 0.95)
    vel_mean: tuple = (0.0, 15.0)
    vel_std: tuple = (1.0, 10.0)
    accel_std: tuple = (0.5, 2.0)
    pos_prior_std: float = 10.0
    init_probs: tuple = (0.5, 0.5)
    accel_tau: tuple = (2.0, 2.0)



@dataclass(frozen=True)
class IMMSystem:
    """The matrices of a K-model IMM over the 6-d state (numpy float64).

    F (K, 6, 6), Q (K, 6, 6), H (2, 6) position selector, R (2, 2) m^2, M (K, K) row-stochastic,
    init_probs (K,), prior_offset (6,) = prior state minus the first position, P0 (6, 6), dt s.
    """

    F: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: np.ndarray
    M: np.ndarray
    init_probs: np.ndarray
    prior_offset: np.ndarray
    P0: np.ndarray
    dt: float


# ----------------------------------------------------------------------------- model matrices

def kinematic_blocks(dt: float, accel_tau: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per-axis (F, unit Q) 3x3 blocks over [p, v, a] for each model; Q scales by a variance.

    The `ca` acceleration decays as a_{k+1} = alpha a_k + w_k, alpha = exp(-dt / accel_tau)
    (a discrete Singer model; accel_tau = inf is constant acceleration).
    """
    alpha = float(np.exp(-dt / accel_tau))
    f_cv = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    f_ca = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, alpha]])
    gain_cv = np.array([dt * dt / 2, dt, 0.0])        # piecewise-constant acceleration
    gain_ca = np.array([dt * dt / 2, dt, 1.0])        # acceleration increment per step
    return {"cv": (f_cv, np.outer(gain_cv, gain_cv)), "ca": (f_ca, np.outer(gain_ca, gain_ca))}


def per_axis(blocks: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(6, 6) block-diagonal matrix from a (lateral, longitudinal) pair of 3x3 blocks."""
    out = np.zeros((STATE_DIM, STATE_DIM))
    for slots, block in zip(AXIS_SLOTS, blocks, strict=True):
        out[np.ix_(slots, slots)] = block
    return out


def transition_matrix(stay_prob) -> np.ndarray:
    """(K, K) switching matrix: M[i, i] = stay_prob[i], the rest spread evenly over the others."""
    stay = np.asarray(stay_prob, dtype=float)
    k = len(stay)
    off = (1.0 - stay) / (k - 1)
    return np.where(np.eye(k, dtype=bool), stay[:, None], off[:, None])


def measurement_and_prior(params) -> tuple:
    """R (2, 2) m^2, init_probs (K,) normalised, prior_offset (6,) and P0 (6, 6) of a parameter
    record with meas_std, init_probs, vel_mean, pos_prior_std, vel_std and accel_std."""
    R = np.diag(np.square(params.meas_std)).astype(float)
    offset = np.zeros(STATE_DIM)
    offset[[1, 4]] = params.vel_mean
    prior_std = np.empty(STATE_DIM)
    prior_std[[0, 3]] = params.pos_prior_std
    prior_std[[1, 4]] = params.vel_std
    prior_std[[2, 5]] = params.accel_std
    probs = np.asarray(params.init_probs, dtype=float)
    return R, probs / probs.sum(), offset, np.diag(prior_std ** 2)


def build_system(params: IMMParams, dt: float) -> IMMSystem:
    """The IMM matrices of `params` at a step of `dt` seconds."""
    blocks = [kinematic_blocks(dt, tau) for tau in params.accel_tau]      # lateral, longitudinal
    noise = {"cv": np.asarray(params.cv_accel_std), "ca": np.asarray(params.ca_accel_step_std)}
    F = np.stack([per_axis([axis[m][0] for axis in blocks]) for m in MODEL_NAMES])
    Q = np.stack([per_axis([axis[m][1] * s ** 2 for axis, s in zip(blocks, noise[m], strict=True)])
                  for m in MODEL_NAMES])
    H = np.zeros((2, STATE_DIM))
    H[0, 0] = H[1, 3] = 1.0
    R, probs, offset, P0 = measurement_and_prior(params)
    return IMMSystem(F, Q, H, R, transition_matrix(params.stay_prob), probs, offset, P0, float(dt))


# ----------------------------------------------------------------------------- batched filter
# Shapes: B samples, K models; x (B, K, 6), P (B, K, 6, 6), mode probabilities mu (B, K).

def kf_predict(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray):
    """Every model's prior: x <- F x, P <- F P F' + Q (F, Q of shape (K, 6, 6))."""
    x = matvec(F, x)
    P = F @ P @ np.swapaxes(F, -1, -2) + Q
    return x, P


def kf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray):
    """Every model's posterior after measuring the position z (B, 2); Joseph form as in filterpy.

    The measurement matrix H picks the position slots (0, 3); it is applied by indexing.
    Returns x (B, K, 6), P (B, K, 6, 6) and the log-likelihood of z per model (B, K).
    """
    innovation = z[:, None, :] - x[..., POSITION]              # (B, K, 2)
    PHt = P[..., POSITION]                                     # (B, K, 6, 2)
    S = PHt[..., POSITION, :] + R                              # (B, K, 2, 2)
    S_inv, log_det = inv_2x2(S)
    gain = PHt @ S_inv                                         # (B, K, 6, 2)
    x = x + matvec(gain, innovation)
    I_KH = np.broadcast_to(np.eye(STATE_DIM), P.shape).copy()
    I_KH[..., POSITION] -= gain
    P = I_KH @ P @ np.swapaxes(I_KH, -1, -2) + gain @ (R @ np.swapaxes(gain, -1, -2))
    mahalanobis = (innovation * matvec(S_inv, innovation)).sum(-1)
    return x, P, -0.5 * (mahalanobis + log_det + 2 * LOG_2PI)


def matvec(A: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product A (..., m, n) v (..., n) -> (..., m)."""
    return (A @ v[..., None])[..., 0]


def inv_2x2(S: np.ndarray):
    """Inverse and log-determinant of symmetric positive-definite 2x2 matrices S (..., 2, 2)."""
    a, b, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * d - b * b
    inv = np.stack([np.stack([d, -b], -1), np.stack([-b, a], -1)], -2) / det[..., None, None]
    return inv, np.log(det)


def imm_mix(x: np.ndarray, P: np.ndarray, mu: np.ndarray, M: np.ndarray):
    """Mixed initial conditions per model j: weights omega[b, i, j] = M[i, j] mu[b, i] / cbar[b, j]."""
    cbar = mu @ M                                              # (B, K)
    omega = M[None] * mu[:, :, None] / cbar[:, None, :]        # (B, K_from, K_to)
    omega_t = np.swapaxes(omega, 1, 2)                         # (B, K_to, K_from)
    x_mixed = omega_t @ x
    spread = x[:, None, :, :] - x_mixed[:, :, None, :]         # (B, K_to, K_from, 6)
    B, K = mu.shape
    P_mixed = (omega_t @ P.reshape(B, K, -1)).reshape(P.shape) + np.swapaxes(
        omega_t[..., None] * spread, -1, -2) @ spread
    return x_mixed, P_mixed


def imm_combine(x: np.ndarray, P: np.ndarray, mu: np.ndarray):
    """The IMM's overall estimate: moment-matched mixture, x (B, 6), P (B, 6, 6)."""
    x_all = np.einsum("bk,bkd->bd", mu, x)
    spread = x - x_all[:, None, :]
    P_all = np.einsum("bk,bkde->bde", mu, P) + np.einsum("bk,bkd,bke->bde", mu, spread, spread)
    return x_all, P_all


def mode_update(mu: np.ndarray, M: np.ndarray, log_lik: np.ndarray) -> np.ndarray:
    """Posterior mode probabilities proportional to (mu M) * likelihood, computed in log space."""
    log_post = np.log(mu @ M) + log_lik
    log_post -= log_post.max(1, keepdims=True)
    post = np.exp(log_post)
    return post / post.sum(1, keepdims=True)


@dataclass
class FilterResult:
    """Filtered model-conditioned posteriors after the last measurement.

    x (B, K, 6), P (B, K, 6, 6), mu (B, K); with record=True also per history step h:
    x_steps (B, H, K, 6), P_steps (B, H, K, 6, 6), mu_steps (B, H, K) and the combined IMM
    estimate x_imm (B, H, 6), P_imm (B, H, 6, 6), all after update h.
    """

    x: np.ndarray
    P: np.ndarray
    mu: np.ndarray
    trace: dict | None = None


def initial_state(z0: np.ndarray, system: IMMSystem):
    """Prior of every model at the first measurement z0 (B, 2): x (B, K, 6), P (B, K, 6, 6)."""
    K = len(system.M)
    x0 = z0 @ system.H + system.prior_offset                  # position slots take z0
    x = np.repeat(x0[:, None, :], K, axis=1)
    P = np.broadcast_to(system.P0, (len(z0), K, STATE_DIM, STATE_DIM)).copy()
    return x, P


def imm_filter(z: np.ndarray, system: IMMSystem, record: bool = False) -> FilterResult:
    """Run the IMM over measured positions z (B, H, 2) in metres; one update per point."""
    z = np.asarray(z, dtype=np.float64)
    x, P = initial_state(z[:, 0], system)
    mu = np.broadcast_to(system.init_probs, (len(z), len(system.M))).copy()
    steps = []
    for h in range(z.shape[1]):
        if h > 0:
            x, P = kf_predict(*imm_mix(x, P, mu, system.M), system.F, system.Q)
        x, P, log_lik = kf_update(x, P, z[:, h], system.R)
        mu = mode_update(mu, system.M, log_lik)
        if record:
            steps.append((x, P, mu, *imm_combine(x, P, mu)))
    trace = None
    if record:
        names = ("x_steps", "P_steps", "mu_steps", "x_imm", "P_imm")
        trace = {name: np.stack([step[i] for step in steps], 1) for i, name in enumerate(names)}
    return FilterResult(x, P, mu, trace)


def imm_forecast(result: FilterResult, system: IMMSystem, steps: int, mixing: bool = False):
    """Mixture forecast of the position for `steps` future points after the last measurement.

    Returns mean (B, K, T, 2) m, cov (B, K, T, 2, 2) m^2 (forecast covariance plus measurement
    noise) and step_probs (B, T, K): mode probabilities propagated by mu_s = mu_{s-1} M.
    """
    x, P, mu = result.x, result.P, result.mu
    means, covs, probs = [], [], []
    for _ in range(steps):
        if mixing:
            x, P = imm_mix(x, P, mu, system.M)
        x, P = kf_predict(x, P, system.F, system.Q)
        mu = mu @ system.M
        means.append(x[..., POSITION])
        covs.append(P[..., POSITION, :][..., POSITION] + system.R)
        probs.append(mu)
    return np.stack(means, 2), np.stack(covs, 2), np.stack(probs, 1)


def mixture_log_density(mean, cov, step_probs, target):
    """log p(target) per sample and step (B, T) under the forecast mixture (see imm_forecast).

    target (B, T, 2) metres.
    """
    cov_inv, log_det = inv_2x2(cov)
    diff = target[:, None, :, :] - mean                        # (B, K, T, 2)
    mahalanobis = np.einsum("bkti,bktij,bktj->bkt", diff, cov_inv, diff)
    log_comp = -0.5 * (mahalanobis + log_det) - LOG_2PI + np.log(np.swapaxes(step_probs, 1, 2))
    peak = log_comp.max(1)
    return peak + np.log(np.exp(log_comp - peak[:, None]).sum(1))


def combined_forecast(mean, cov, step_probs):
    """The IMM's combined forecast: the moment-matched Gaussian of the mixture at every step.

    mean (B, K, T, 2), cov (B, K, T, 2, 2), step_probs (B, T, K) -> point (B, T, 2) m (the
    probability-weighted mean) and point_cov (B, T, 2, 2) m^2 (law of total covariance).
    """
    weights = np.swapaxes(step_probs, 1, 2)[..., None]         # (B, K, T, 1)
    point = (weights * mean).sum(1)
    spread = mean - point[:, None]
    outer = spread[..., :, None] * spread[..., None, :]
    return point, (weights[..., None] * (cov + outer)).sum(1)


def gaussian_log_density(mean, cov, target):
    """log N(target; mean, cov) per sample and step (B, T); mean, target (B, T, 2), cov (B, T, 2, 2)."""
    cov_inv, log_det = inv_2x2(cov)
    diff = target - mean
    return -0.5 * (np.einsum("bti,btij,btj->bt", diff, cov_inv, diff) + log_det) - LOG_2PI


FIT_OBJECTIVES = ("combined", "mixture", "both")


def forecast_losses(params: IMMParams, dt: float, hist, fut, fut_mask, mixing: bool = False) -> dict:
    """Mean negative log-likelihoods (nats, densities in m^-2) of the unmasked future points.

    "mixture": under the K-component forecast mixture (the benchmark's NLL); "combined": under
    the single moment-matched Gaussian around the point forecast (see combined_forecast);
    "both": their sum.
    """
    system = build_system(params, dt)
    mean, cov, step_probs = imm_forecast(imm_filter(hist, system), system, fut.shape[1], mixing)
    target = np.asarray(fut, dtype=np.float64)
    point, point_cov = combined_forecast(mean, cov, step_probs)
    losses = {"mixture": float(-mixture_log_density(mean, cov, step_probs, target)[fut_mask].mean()),
              "combined": float(-gaussian_log_density(point, point_cov, target)[fut_mask].mean())}
    return losses | {"both": losses["mixture"] + losses["combined"]}


def forecast_nll(params: IMMParams, dt: float, hist, fut, fut_mask, mixing: bool = False) -> float:
    """Mean negative log-likelihood of the unmasked future points under the forecast mixture."""
    return forecast_losses(params, dt, hist, fut, fut_mask, mixing)["mixture"]


# ----------------------------------------------------------------------------- fitting

def moment_priors(hist: np.ndarray, dt: float) -> dict:
    """Velocity and acceleration priors at the first history point from hist (B, H, 2) m.

    Velocity = mean over the first four intervals; acceleration = change between the mean
    velocities of the first and last four intervals divided by the time between their centres.
    """
    span = min(4, hist.shape[1] - 1)
    if span < 1:
        raise BenchError("immkf needs histories of at least 2 points")
    hist = np.asarray(hist, dtype=np.float64)
    v_early = (hist[:, span] - hist[:, 0]) / (span * dt)
    v_late = (hist[:, -1] - hist[:, -1 - span]) / (span * dt)
    centres_apart = (hist.shape[1] - 1 - span) * dt
    accel = (v_late - v_early) / centres_apart if centres_apart > 0 else np.zeros_like(v_early)
    return {"vel_mean": _floats(v_early.mean(0)), "vel_std": _floats(v_early.std(0) + 1e-3),
            "accel_std": _floats(accel.std(0) + 1e-3)}


def _floats(values) -> tuple:
    return tuple(float(v) for v in values)


def params_to_vector(params: IMMParams) -> np.ndarray:
    """Search coordinates: log of the six noise stds, logit of the two stay probabilities, log tau."""
    stds = np.log(np.concatenate([params.meas_std, params.cv_accel_std, params.ca_accel_step_std]))
    stay = np.asarray(params.stay_prob)
    return np.concatenate([stds, np.log(stay / (1 - stay)), np.log(params.accel_tau)])


def vector_to_params(theta: np.ndarray, base: IMMParams) -> IMMParams:
    stds = np.exp(theta[:6])
    stay = 1.0 / (1.0 + np.exp(-theta[6:8]))
    return replace(base, meas_std=_floats(stds[0:2]), cv_accel_std=_floats(stds[2:4]),
                   ca_accel_step_std=_floats(stds[4:6]), stay_prob=_floats(stay),
                   accel_tau=_floats(np.exp(theta[8:10])))


TAU_BOUNDS_S = (0.05, 100.0)


def search_bounds() -> list[tuple[float, float]]:
    """Bounds: stds in [1e-3, 30], stay probabilities in [0.5, 0.999], accel_tau in TAU_BOUNDS_S."""
    return ([(np.log(1e-3), np.log(30.0))] * 6 + [(0.0, np.log(0.999 / 0.001))] * 2
            + [tuple(np.log(TAU_BOUNDS_S))] * 2)


def fit_params(hist, fut, fut_mask, dt: float, start: IMMParams = IMMParams(), mixing: bool = False,
               max_evals: int = 300, objective: str = "combined") -> tuple[IMMParams, float]:
    """Moment priors, then a bounded L-BFGS-B search of one of the forecast_losses.

    Returns (params, the minimised loss on the fit samples). Gradients are finite differences,
    so `max_evals` (which caps the filter runs) buys about max_evals / 11 iterations; the search
    is deterministic.
    """
    if objective not in FIT_OBJECTIVES:
        raise BenchError(f"immkf: unknown fit objective '{objective}'; valid: {', '.join(FIT_OBJECTIVES)}")
    base = replace(start, **moment_priors(hist, dt))

    def loss(theta):
        value = forecast_losses(vector_to_params(theta, base), dt, hist, fut, fut_mask, mixing)[objective]
        return value if np.isfinite(value) else np.inf

    bounds = search_bounds()
    theta0 = np.clip(params_to_vector(base), [lo for lo, _ in bounds], [hi for _, hi in bounds])
    result = minimize(loss, theta0, method="L-BFGS-B", bounds=bounds, options={"maxfun": max_evals})
    return vector_to_params(result.x, base), float(result.fun)


# ----------------------------------------------------------------------------- predictor

PROFILE_DEFAULTS = {"quick": {"fit_samples": 2000, "max_evals": 300},
                    "paper": {"fit_samples": 20000, "max_evals": 600}}
# a filter has no training loop to converge: under the converge profile it is fitted as under paper
PROFILE_DEFAULTS["converge"] = PROFILE_DEFAULTS["paper"]
OPTION_SPECS = {"fit_samples": Option(int, low=1), "max_evals": Option(int, low=1),
                "forecast_mixing": Option(bool), "fit_objective": Option(str, choices=FIT_OBJECTIVES)}


def parse_options(options: dict, profile: str) -> dict:
    """Model options (`--set immkf.key=value`) over the profile's defaults; BenchError if unknown
    or out of range."""
    if profile not in PROFILE_DEFAULTS:
        raise BenchError(f"immkf: unknown profile '{profile}'; valid: {', '.join(PROFILE_DEFAULTS)}")
    settings = dict(PROFILE_DEFAULTS[profile], forecast_mixing=False, fit_objective="combined")
    settings.update(parse_named_options("immkf", OPTION_SPECS, options))
    return settings


class FittedFilterState:
    """get_state / set_state of a fitted filter predictor: its `params` (a JSONTuples record of
    class `params_class`), `settings` and `fit_report`, saved with the protocol's dt and refused
    for another dt."""

    params_class: type

    def get_state(self) -> dict:
        if self.params is None:
            raise BenchError(f"{self.name}: nothing to save before fit")
        return {"params": self.params.to_dict(), "dt": self.dt, "settings": dict(self.settings),
                "fit_report": dict(self.fit_report)}

    def set_state(self, state: dict) -> None:
        if not np.isclose(state["dt"], self.dt):
            raise BenchError(f"{self.name}: saved for dt = {state['dt']} s, protocol has dt = {self.dt} s")
        self.params = self.params_class.from_dict(state["params"])
        self.settings = dict(state["settings"])
        self.fit_report = dict(state["fit_report"])


class IMMKF(FittedFilterState, Predictor):
    """CV + CA interacting-multiple-model Kalman filter over the ego history (see module doc)."""

    name = "immkf"
    in_default_run = True
    params_class = IMMParams
    description = "IMM Kalman filter (CV + CA), noise and switching fitted on the training split"
    option_specs = OPTION_SPECS
    tiny_options = {"fit_samples": "100", "max_evals": "40"}     # a short search for contract checks

    def __init__(self, context: FitContext):
        super().__init__(context)
        self.settings = parse_options(context.options, context.profile)
        self.params: IMMParams | None = None
        self.fit_report: dict = {}

    @property
    def dt(self) -> float:
        return float(self.context.protocol.dt)

    def fit(self, train: SampleSet, val: SampleSet) -> IMMKF:
        fit_set = self._subsample(train, self.settings["fit_samples"], self.context.seed)
        self._check_hist(fit_set.hist)
        if not fit_set.fut_mask.any():
            raise BenchError("immkf: the training subsample has no observed future step to fit on")
        mixing = self.settings["forecast_mixing"]
        self.params, train_loss = fit_params(
            fit_set.hist, fit_set.fut, fit_set.fut_mask, self.dt, mixing=mixing,
            max_evals=self.settings["max_evals"], objective=self.settings["fit_objective"])
        self.fit_report = {"objective": self.settings["fit_objective"], "train_loss": train_loss,
                           "train_samples": len(fit_set)}
        if len(val):
            val_set = self._subsample(val, self.settings["fit_samples"], self.context.seed)
            losses = forecast_losses(self.params, self.dt, val_set.hist, val_set.fut, val_set.fut_mask,
                                     mixing)
            self.fit_report |= {f"val_{name}_nll": losses[name] for name in ("mixture", "combined")}
        return self

    @staticmethod
    def _subsample(samples: SampleSet, limit: int, seed: int) -> Batch:
        if len(samples) == 0:
            raise BenchError("immkf: cannot fit on an empty training split")
        rng = np.random.default_rng(seed)
        idx = np.arange(len(samples))
        if len(samples) > limit:
            idx = np.sort(rng.choice(len(samples), limit, replace=False))
        return samples.gather(idx)

    def _check_hist(self, hist: np.ndarray) -> None:
        expected = self.context.protocol.hist_len
        if hist.ndim != 3 or hist.shape[1:] != (expected, 2):
            raise BenchError(f"immkf: hist must be (B, {expected}, 2), got {hist.shape}")
        if not np.all(np.isfinite(hist)):
            raise BenchError("immkf: hist holds non-finite positions")

    def predict(self, batch: Batch) -> Prediction:
        if self.params is None:
            raise BenchError("immkf: predict called before fit or load")
        self._check_hist(batch.hist)
        system = build_system(self.params, self.dt)
        filtered = imm_filter(batch.hist, system)
        mean, cov, step_probs = imm_forecast(filtered, system, self.context.protocol.fut_len,
                                             self.settings["forecast_mixing"])
        sigma = np.sqrt(np.stack([cov[..., 0, 0], cov[..., 1, 1]], -1))
        rho = cov[..., 0, 1] / (sigma[..., 0] * sigma[..., 1])
        point, _ = combined_forecast(mean, cov, step_probs)
        return Prediction(mu=mean, sigma=sigma, rho=rho, probs=step_probs.mean(1),
                          extras={"step_probs": step_probs, "filtered_probs": filtered.mu, "point": point})

