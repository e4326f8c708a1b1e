"""Metric kernels on closed-form cases."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from benchmark import metrics


def test_gaussian_log_density_matches_scipy():
    rng = np.random.default_rng(1)
    mu, xy = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    sigma, rho = rng.uniform(0.2, 3, (50, 2)), rng.uniform(-0.9, 0.9, 50)
    got = metrics.gaussian_log_density(mu, sigma, rho, xy)
    for i in range(50):
        sx, sy = sigma[i]
        cov = [[sx * sx, rho[i] * sx * sy], [rho[i] * sx * sy, sy * sy]]
        assert got[i] == pytest.approx(multivariate_normal(mu[i], cov).logpdf(xy[i]), abs=1e-10)


def test_mixture_nll_of_two_equal_modes_equals_one_mode():
    mu = np.zeros((1, 2, 1, 2))
    sigma = np.ones((1, 2, 1, 2))
    rho = np.zeros((1, 2, 1))
    fut = np.zeros((1, 1, 2))
    nll = metrics.mixture_nll(mu, sigma, rho, np.array([[0.5, 0.5]]), fut)
    # standard bivariate normal at its mean: density 1 / (2 pi)
    assert nll[0, 0] == pytest.approx(np.log(2 * np.pi))


def test_mixture_nll_ignores_zero_probability_mode():
    mu = np.array([[[[0.0, 0.0]], [[100.0, 0.0]]]])
    sigma, rho = np.ones((1, 2, 1, 2)), np.zeros((1, 2, 1))
    nll = metrics.mixture_nll(mu, sigma, rho, np.array([[1.0, 0.0]]), np.zeros((1, 1, 2)))
    assert nll[0, 0] == pytest.approx(np.log(2 * np.pi))


def test_rmse_from_sums_and_point_horizons():
    # errors 3-4-5 triangle at every step for two samples, one masked at step 2
    sq = np.full((2, 3), 25.0)
    mask = np.array([[True, True, True], [True, True, False]])
    s, c = metrics.masked_sums(sq, mask)
    assert c.tolist() == [2, 2, 1]
    np.testing.assert_allclose(metrics.rmse_from_sums(s, c), [5, 5, 5])


def test_window_horizon_is_mean_of_step_rmse():
    per_step = np.arange(1.0, 11.0)                # RMSE 1..10 at steps 0..9
    assert metrics.at_horizons(per_step, (4, 9), "point").tolist() == [5.0, 10.0]
    assert metrics.at_horizons(per_step, (4, 9), "window").tolist() == [3.0, 8.0]


def test_select_mode_rules():
    probs = np.array([[0.2, 0.8], [0.6, 0.4]])
    modes = np.array([[0, 0], [1, 0]])
    assert metrics.select_mode(probs, "predicted").tolist() == [1, 0]
    assert metrics.select_mode(probs, "oracle", modes, np.array([0, 1]), np.array([0, 0])).tolist() == [0, 1]
    ade = np.array([[1.0, 2.0], [3.0, 0.5]])
    assert metrics.select_mode(probs, "best-of-k", ade=ade).tolist() == [0, 1]


def test_polar_error_frame():
    pred = np.array([[[0.0, 10.0]]])               # straight ahead, 10 m
    fut = np.array([[[10.0, 0.0]]])                # to the right, 10 m: same radius, 90 degrees
    assert metrics.frame_errors(pred, fut, "polar")[0, 0] == pytest.approx((np.pi / 2) ** 2)
    assert metrics.frame_errors(pred, fut, "cartesian")[0, 0] == pytest.approx(200.0)


def test_min_ade_and_fde():
    fut = np.array([[[0.0, 1.0], [0.0, 2.0], [0.0, 0.0]]])
    mask = np.array([[True, True, False]])
    mu = np.stack([fut[0] + [3.0, 4.0], fut[0]])[None]        # mode 0 off by 5 m, mode 1 exact
    assert metrics.mode_ade(mu, fut, mask)[0].tolist() == [5.0, 0.0]
    assert metrics.final_displacement(mu, fut, mask)[0].tolist() == [5.0, 0.0]


def test_bootstrap_interval_is_seeded_and_brackets_the_estimate():
    rng = np.random.default_rng(0)
    sq = rng.exponential(4.0, (500, 5))
    mask = np.ones_like(sq, bool)
    lo1, hi1 = metrics.bootstrap_rmse(sq, mask, (0, 4), "point", n_boot=100, seed=3)
    lo2, hi2 = metrics.bootstrap_rmse(sq, mask, (0, 4), "point", n_boot=100, seed=3)
    est = np.sqrt(sq.mean(0))[[0, 4]]
    assert np.array_equal(lo1, lo2) and np.array_equal(hi1, hi2)
    assert np.all(lo1 < est) and np.all(est < hi1)
    # constant errors: no spread at all
    lo, hi = metrics.bootstrap_rmse(np.full((20, 5), 9.0), np.ones((20, 5), bool), (4,), "point", 50)
    assert lo[0] == pytest.approx(3.0) and hi[0] == pytest.approx(3.0)


def test_nll_unit_shift_between_feet_and_metres():
    rng = np.random.default_rng(2)
    mu, fut = rng.normal(size=(4, 1, 3, 2)), rng.normal(size=(4, 3, 2))
    sigma, rho, probs = rng.uniform(0.5, 2, (4, 1, 3, 2)), np.zeros((4, 1, 3)), np.ones((4, 1))
    nll_m = metrics.mixture_nll(mu, sigma, rho, probs, fut)
    ft = 1 / 0.3048
    nll_ft = metrics.mixture_nll(mu * ft, sigma * ft, rho, probs, fut * ft)
    np.testing.assert_allclose(nll_ft - nll_m, 2 * np.log(ft), atol=1e-12)
    assert 2 * np.log(ft) == pytest.approx(2.376, abs=1e-3)


def test_mixture_nll_with_per_step_weights():
    mu = np.array([[[[0.0, 0.0], [0.0, 0.0]], [[9.0, 9.0], [9.0, 9.0]]]])   # (1, 2 modes, 2 steps, 2)
    sigma, rho, fut = np.ones((1, 2, 2, 2)), np.zeros((1, 2, 2)), np.zeros((1, 2, 2))
    step_probs = np.array([[[1.0, 0.0], [0.5, 0.5]]])                          # (1, T, K)
    nll = metrics.mixture_nll(mu, sigma, rho, step_probs, fut)
    far = np.exp(-81.0)                                                        # mode 2 density ratio
    assert nll[0, 0] == pytest.approx(np.log(2 * np.pi))
    assert nll[0, 1] == pytest.approx(np.log(2 * np.pi) - np.log(0.5 * (1 + far)))


def test_scoring_uses_a_models_own_point_forecast_under_predicted_mode():
    from benchmark.contracts import Prediction
    from benchmark.protocol import Protocol
    from benchmark.scoring import score_batch
    from benchmark.testing import synthetic_batch

    batch = synthetic_batch(3, noise_m=0.0)
    T = Protocol().fut_len
    mu = np.stack([batch.fut + 1.0, batch.fut - 1.0], 1).astype(np.float64)     # both modes off by (1, 1)
    pred = Prediction(mu, np.ones((3, 2, T, 2)), np.zeros((3, 2, T)), np.full((3, 2), 0.5),
                      extras={"point": batch.fut.astype(np.float64)})
    assert np.allclose(score_batch(pred, batch, Protocol()).sq, 0.0, atol=1e-9)
    pred.extras.pop("point")
    assert np.allclose(score_batch(pred, batch, Protocol()).sq, 2.0, atol=1e-5)


def test_cluster_bootstrap_resamples_vehicles_not_samples():
    # two vehicles of 500 identical samples each, squared errors 1 and 9: resampling vehicles gives
    # RMSE 1 (both draws A), sqrt(5) (A and B) or 3 (both B), so the 95 % interval is [1, 3];
    # resampling samples would give a narrow interval around sqrt(5)
    sq = np.r_[np.ones(500), np.full(500, 9.0)][:, None].repeat(5, 1)
    mask = np.ones_like(sq, bool)
    groups = np.r_[np.zeros(500), np.ones(500)]
    lo, hi = metrics.bootstrap_rmse(sq, mask, (4,), "point", n_boot=400, seed=0, groups=groups)
    assert lo[0] == pytest.approx(1.0) and hi[0] == pytest.approx(3.0)
    lo, hi = metrics.bootstrap_rmse(sq, mask, (4,), "point", n_boot=400, seed=0)
    assert hi[0] - lo[0] < 0.3
