"""Tests of the batched IMM Kalman filter baseline against filterpy and closed-form cases."""

from dataclasses import replace

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import IMMEstimator, KalmanFilter
from scipy.linalg import block_diag
from scipy.stats import multivariate_normal

from baselines.immkf import (
    IMMKF,
    FilterResult,
    IMMParams,
    build_system,
    combined_forecast,
    forecast_losses,
    forecast_nll,
    imm_filter,
    imm_forecast,
    mixture_log_density,
    moment_priors,
)
from baselines.perf import immkf_perf_figures
from benchmark.contracts import FitContext
from benchmark.errors import BenchError
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch, synthetic_split

PROTOCOL = Protocol()
DT = PROTOCOL.dt
PARAMS = IMMParams(meas_std=(0.15, 0.3), cv_accel_std=(0.4, 1.2), ca_accel_step_std=(0.2, 0.5),
                   stay_prob=(0.9, 0.8), vel_mean=(0.1, 20.0), vel_std=(1.5, 8.0),
                   accel_std=(0.7, 2.5), pos_prior_std=10.0, init_probs=(0.6, 0.4), accel_tau=(0.5, 3.0))
FAST_FIT = {"fit_samples": 150, "max_evals": 100}


def sample_tracks(seed: int = 3) -> np.ndarray:
    """(4, 16, 2) metres: cruise, lane change to the left, hard braking, noisy weave."""
    rng = np.random.default_rng(seed)
    t = np.arange(16) * DT
    cruise = np.stack([0.05 * t, 25.0 * t], 1)
    lane_change = np.stack([-3.7 / (1 + np.exp(-(t - 1.5) * 3)), 22.0 * t], 1)
    braking = np.stack([0.0 * t, 28.0 * t - 0.5 * 6.0 * t ** 2], 1)
    weave = np.stack([0.8 * np.sin(2 * t), 12.0 * t + 0.3 * t ** 2], 1)
    tracks = np.stack([cruise, lane_change, braking, weave]) + rng.normal(0, 0.1, (4, 16, 2))
    return tracks - tracks[:, -1:, :]


def reference_imm(params: IMMParams, z0: np.ndarray) -> IMMEstimator:
    """filterpy IMM built from filterpy's own noise helpers, independent of build_system."""
    f_cv = np.array([[1, DT, 0], [0, 1, 0], [0, 0, 0]], float)
    f_ca = [np.array([[1, DT, DT ** 2 / 2], [0, 1, DT], [0, 0, np.exp(-DT / tau)]])
            for tau in params.accel_tau]
    q_cv = [block_diag(Q_discrete_white_noise(2, DT, s ** 2), 0.0) for s in params.cv_accel_std]
    q_ca = [Q_discrete_white_noise(3, DT, s ** 2) for s in params.ca_accel_step_std]
    x0 = np.array([z0[0], params.vel_mean[0], 0, z0[1], params.vel_mean[1], 0.0]).reshape(6, 1)
    p0 = np.diag(np.square([params.pos_prior_std, params.vel_std[0], params.accel_std[0],
                            params.pos_prior_std, params.vel_std[1], params.accel_std[1]]))
    filters = []
    for F, Q in (((f_cv, f_cv), q_cv), (f_ca, q_ca)):
        kf = KalmanFilter(dim_x=6, dim_z=2)
        kf.F, kf.Q = block_diag(*F), block_diag(*Q)
        kf.H = np.array([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 1.0, 0, 0]])
        kf.R = np.diag(np.square(params.meas_std))
        kf.x, kf.P = x0.copy(), p0.copy()
        filters.append(kf)
    stay = np.asarray(params.stay_prob)
    M = np.array([[stay[0], 1 - stay[0]], [1 - stay[1], stay[1]]])
    return IMMEstimator(filters, np.asarray(params.init_probs), M)


def model(seed: int = 0, **options) -> IMMKF:
    return IMMKF(FitContext(PROTOCOL, seed=seed, options={**FAST_FIT, **options}))


@pytest.fixture(scope="module")
def fitted():
    """One fit on a small synthetic split (shared by several tests to keep the runtime low)."""
    return model(seed=0).fit(synthetic_split(300, PROTOCOL, seed=1), synthetic_split(100, PROTOCOL, seed=2))


def test_filter_matches_filterpy_imm_estimator():
    tracks = sample_tracks()
    ours = imm_filter(tracks, build_system(PARAMS, DT), record=True).trace
    for i, track in enumerate(tracks):
        imm = reference_imm(PARAMS, track[0])
        for h, z in enumerate(track):
            if h > 0:
                imm.predict()
            imm.update(z.reshape(2, 1))
            np.testing.assert_allclose(ours["x_imm"][i, h], imm.x_post.ravel(), rtol=0, atol=1e-9)
            np.testing.assert_allclose(ours["P_imm"][i, h], imm.P_post, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ours["mu_steps"][i, h], imm.mu, rtol=0, atol=1e-9)
            for k, kf in enumerate(imm.filters):
                np.testing.assert_allclose(ours["x_steps"][i, h, k], kf.x.ravel(), rtol=0, atol=1e-9)
                np.testing.assert_allclose(ours["P_steps"][i, h, k], kf.P, rtol=0, atol=1e-9)
    # the manoeuvring tracks must actually move the mode probabilities away from the prior
    assert np.ptp(ours["mu_steps"][:, :, 0]) > 0.2


def test_mixing_forecast_matches_filterpy_with_propagated_mode_probabilities():
    tracks = sample_tracks()[:2]
    system = build_system(PARAMS, DT)
    mean, cov, step_probs = imm_forecast(imm_filter(tracks, system), system, steps=6, mixing=True)
    for i, track in enumerate(tracks):
        imm = filtered_reference(track)
        for s in range(6):
            imm.predict()
            # filterpy keeps stale mixing weights without update(): propagate them by hand
            imm.mu = imm.mu @ imm.M
            imm._compute_mixing_probabilities()
            for k, kf in enumerate(imm.filters):
                np.testing.assert_allclose(mean[i, k, s], (kf.H @ kf.x).ravel(), atol=1e-9)
                np.testing.assert_allclose(cov[i, k, s], kf.H @ kf.P @ kf.H.T + kf.R, atol=1e-9)
            np.testing.assert_allclose(step_probs[i, s], imm.mu, atol=1e-12)


def filtered_reference(track: np.ndarray) -> IMMEstimator:
    imm = reference_imm(PARAMS, track[0])
    imm.update(track[0].reshape(2, 1))
    for z in track[1:]:
        imm.predict()
        imm.update(z.reshape(2, 1))
    return imm


def test_default_forecast_is_each_filterpy_model_predicting_alone():
    tracks = sample_tracks()[1:3]
    system = build_system(PARAMS, DT)
    mean, cov, step_probs = imm_forecast(imm_filter(tracks, system), system, steps=PROTOCOL.fut_len)
    for i, track in enumerate(tracks):
        imm = filtered_reference(track)
        probs = imm.mu.copy()
        for s in range(PROTOCOL.fut_len):
            probs = probs @ imm.M
            for k, kf in enumerate(imm.filters):
                kf.predict()
                np.testing.assert_allclose(mean[i, k, s], (kf.H @ kf.x).ravel(), atol=1e-9)
                np.testing.assert_allclose(cov[i, k, s], kf.H @ kf.P @ kf.H.T + kf.R, atol=1e-9)
            np.testing.assert_allclose(step_probs[i, s], probs, atol=1e-12)


def test_step_probs_follow_the_markov_chain():
    tracks = sample_tracks()
    system = build_system(PARAMS, DT)
    filtered = imm_filter(tracks, system)
    _, _, step_probs = imm_forecast(filtered, system, steps=PROTOCOL.fut_len)
    for s in (0, 9, 24):
        expected = filtered.mu @ np.linalg.matrix_power(system.M, s + 1)
        np.testing.assert_allclose(step_probs[:, s], expected, atol=1e-12)


def test_mixture_log_density_matches_scipy():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(2, 2, 3, 2))
    a = rng.normal(size=(2, 2, 3, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(2)
    probs = rng.dirichlet([1, 1], size=(2, 3))
    target = rng.normal(size=(2, 3, 2))
    ours = mixture_log_density(mean, cov, probs, target)
    for b in range(2):
        for t in range(3):
            dens = sum(probs[b, t, k] * multivariate_normal(mean[b, k, t], cov[b, k, t]).pdf(target[b, t])
                       for k in range(2))
            assert ours[b, t] == pytest.approx(np.log(dens), abs=1e-10)


def test_constant_velocity_forecast_is_near_exact():
    batch = synthetic_batch(50, PROTOCOL, seed=4, noise_m=0.0)
    predictor = model()
    predictor.set_state({"params": PARAMS.to_dict(), "dt": DT, "fit_report": {},
                         "settings": {**predictor.settings}})
    pred = predictor.predict(batch)
    # cars travel up to 150 m in 5 s: CV extrapolates the line to a centimetre; CA, whose
    # acceleration estimate carries a little prior bias, to 10 cm, far inside its own spread
    error = np.linalg.norm(pred.mu - batch.fut[:, None], axis=-1)             # (N, K, T)
    assert error[:, 0].max() < 0.01
    assert error[:, 1].max() < 0.1
    assert (error / np.linalg.norm(pred.sigma, axis=-1)).max() < 0.01


def test_fit_recovers_the_synthetic_noise_and_predicts_valid_mixtures(fitted):
    # synthetic_split: constant velocity plus 0.05 m white noise on every point, past and future
    assert fitted.params.meas_std == pytest.approx((0.05, 0.05), rel=0.3)
    assert fitted.fit_report["val_combined_nll"] < 0     # a sharp density (m^-2) on held-out samples
    assert fitted.fit_report["val_mixture_nll"] < 0
    batch = synthetic_batch(40, PROTOCOL, seed=5)
    pred = fitted.predict(batch).validate(n=40, steps=PROTOCOL.fut_len)
    assert pred.mu.shape == (40, 2, PROTOCOL.fut_len, 2)
    assert pred.extras["step_probs"].shape == (40, PROTOCOL.fut_len, 2)
    np.testing.assert_allclose(pred.probs, pred.extras["step_probs"].mean(1))
    np.testing.assert_allclose(pred.extras["step_probs"].sum(-1), 1.0)
    assert np.all(pred.sigma[:, :, 1:] >= pred.sigma[:, :, :-1] - 1e-12)   # uncertainty grows


def test_fit_does_at_least_as_well_as_the_generating_model(fitted):
    """The fitted combined NLL on the fit subsample is no worse than the truth's (and the start's)."""
    train = fitted._subsample(synthetic_split(300, PROTOCOL, seed=1), FAST_FIT["fit_samples"], seed=0)
    start = replace(IMMParams(), **moment_priors(train.hist, DT))
    truth = replace(start, meas_std=(0.05, 0.05), cv_accel_std=(1e-3, 1e-3), ca_accel_step_std=(1e-3, 1e-3))

    def combined_nll(params):
        return forecast_losses(params, DT, train.hist, train.fut, train.fut_mask)["combined"]

    assert fitted.fit_report["objective"] == "combined"
    assert fitted.fit_report["train_loss"] <= combined_nll(truth) < combined_nll(start)
    assert fitted.fit_report["train_loss"] == pytest.approx(combined_nll(fitted.params))


def test_point_forecast_beats_last_difference_constant_velocity(fitted):
    """On held-out CV tracks with 0.05 m noise the filtered point forecast beats differencing."""
    batch = synthetic_batch(200, PROTOCOL, seed=9)
    pred = fitted.predict(batch)
    weighted = np.einsum("ntk,nktd->ntd", pred.extras["step_probs"], pred.mu)
    np.testing.assert_allclose(pred.extras["point"], weighted, atol=1e-12)
    steps = np.arange(1, PROTOCOL.fut_len + 1)[None, :, None]
    last_difference = batch.hist[:, -1:] + steps * (batch.hist[:, -1:] - batch.hist[:, -2:-1])
    rmse_imm = np.sqrt(((pred.extras["point"] - batch.fut) ** 2).sum(-1).mean(0))
    rmse_cv = np.sqrt(((last_difference - batch.fut) ** 2).sum(-1).mean(0))
    assert np.all(rmse_imm < rmse_cv)


@pytest.mark.parametrize("objective", ["mixture", "both"])
def test_other_objectives_report_the_loss_they_minimise(objective):
    train, val = synthetic_split(200, PROTOCOL, seed=1), synthetic_split(20, PROTOCOL, seed=2)
    fit = model(seed=0, fit_samples=60, max_evals=40, fit_objective=objective).fit(train, val)
    used = fit._subsample(train, 60, seed=0)
    mixture_nll = forecast_nll(fit.params, DT, used.hist, used.fut, used.fut_mask)
    combined_nll = forecast_losses(fit.params, DT, used.hist, used.fut, used.fut_mask)["combined"]
    expected = mixture_nll if objective == "mixture" else mixture_nll + combined_nll
    assert fit.fit_report["objective"] == objective
    assert fit.fit_report["train_loss"] == pytest.approx(expected)


def test_decaying_acceleration_forecast_matches_the_closed_form():
    """From x = [0, v, a] the ca mean follows a_k = alpha^k a, v_k = v + dt a (1 - alpha^k) / (1 - alpha)."""
    params = replace(PARAMS, accel_tau=(0.7, 2.0))
    system = build_system(params, DT)
    x = np.zeros((1, 2, 6))
    x[0, :, [1, 2, 4, 5]] = [[0.5], [1.0], [20.0], [-2.0]]
    P = np.broadcast_to(np.eye(6), (1, 2, 6, 6)).copy()
    result = FilterResult(x, P, np.array([[0.0, 1.0]]))
    mean, _, _ = imm_forecast(result, system, steps=PROTOCOL.fut_len)
    k = np.arange(PROTOCOL.fut_len + 1)[:, None]
    alpha = np.exp(-DT / np.asarray(params.accel_tau))
    v0, a0 = np.array([0.5, 20.0]), np.array([1.0, -2.0])
    accel = alpha ** k * a0
    vel = v0 + DT * a0 * (1 - alpha ** k) / (1 - alpha)
    pos = np.cumsum(vel[:-1] * DT + accel[:-1] * DT ** 2 / 2, axis=0)
    np.testing.assert_allclose(mean[0, 1], pos, atol=1e-9)
    # the displacement owed to the acceleration stays below a tau^2 per unit of time ahead
    excess = np.abs(pos - v0 * DT * k[1:])
    assert np.all(excess <= np.abs(a0) * np.asarray(params.accel_tau) * DT * k[1:] + 1e-12)


def test_combined_forecast_is_the_mixture_moments():
    rng = np.random.default_rng(1)
    mean = rng.normal(size=(2, 3, 4, 2))
    a = rng.normal(size=(2, 3, 4, 2, 2))
    cov = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(2)
    probs = rng.dirichlet([1, 1, 1], size=(2, 4))
    point, point_cov = combined_forecast(mean, cov, probs)
    for b in range(2):
        for t in range(4):
            w = probs[b, t]
            m = sum(w[k] * mean[b, k, t] for k in range(3))
            second = sum(w[k] * (cov[b, k, t] + np.outer(mean[b, k, t], mean[b, k, t])) for k in range(3))
            np.testing.assert_allclose(point[b, t], m, atol=1e-12)
            np.testing.assert_allclose(point_cov[b, t], second - np.outer(m, m), atol=1e-12)


def test_fit_is_deterministic_under_a_seed():
    train, val = synthetic_split(200, PROTOCOL, seed=1), synthetic_split(20, PROTOCOL, seed=2)
    small = {"fit_samples": 60, "max_evals": 30}
    first, again = (model(seed=5, **small).fit(train, val) for _ in range(2))
    assert again.params == first.params
    other_seed = model(seed=6, **small).fit(train, val)
    assert other_seed.params != first.params          # the seed picks the fit subsample


def test_forecast_with_mixing_is_valid(fitted):
    state = fitted.get_state()
    state["settings"]["forecast_mixing"] = True
    plain = model()
    plain.set_state(state)
    batch = synthetic_batch(10, PROTOCOL, seed=8)
    pred = plain.predict(batch).validate(n=10, steps=PROTOCOL.fut_len)
    assert not np.allclose(pred.sigma, fitted.predict(batch).sigma)


def test_bad_input_and_misuse_raise_bench_errors(fitted):
    bad = synthetic_batch(2, PROTOCOL)
    bad.hist[0, 3, 1] = np.nan
    with pytest.raises(BenchError, match="non-finite"):
        fitted.predict(bad)
    short = synthetic_batch(2, PROTOCOL.replace(hist_frames=10))
    with pytest.raises(BenchError, match="hist must be"):
        fitted.predict(short)
    with pytest.raises(BenchError, match="unknown option"):
        model(bogus=1)
    with pytest.raises(BenchError, match="expected an integer"):
        model(fit_samples="many")
    with pytest.raises(BenchError, match="fit_objective"):
        model(fit_objective="rmse")
    other_rate = IMMKF(FitContext(PROTOCOL.replace(downsample=1)))
    with pytest.raises(BenchError, match="dt"):
        other_rate.set_state(fitted.get_state())


def test_perf_figures_report_the_filterpy_ratio():
    figures = immkf_perf_figures(n_samples=400, loop_samples=10, repeats=1)
    (entry,) = figures
    assert set(entry) >= {"name", "value", "unit", "baseline", "ratio"}
    assert entry["unit"] == "samples/s"
    assert entry["ratio"] == pytest.approx(entry["value"] / entry["baseline"])
    assert entry["ratio"] > 1
