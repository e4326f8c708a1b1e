"""newell: the delayed-leader forecast in closed-form cases, the relaxation, and recovery of known parameters."""

import json

import numpy as np
import pytest

from baselines.idm import leader_track
from baselines.newell import (
    Newell,
    NewellParams,
    fit_follow,
    leader_steps,
    longitudinal_forecast,
    predict_mean,
    relaxation_weights,
)
from benchmark.contracts import ArraySampleSet, FitContext
from benchmark.errors import BenchError
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch

PROTOCOL = Protocol()
DT, H, T = PROTOCOL.dt, PROTOCOL.hist_len, PROTOCOL.fut_len


def leader_path(speeds_before: np.ndarray, speed_after: float, start: float) -> np.ndarray:
    """(H + T,) positions of a leader at the history and future steps: history speeds per interval
    (H - 1,), then a constant speed; position `start` at the last history point (time t)."""
    steps = np.concatenate([speeds_before, np.full(T, speed_after)]) * DT
    y = np.concatenate([[0.0], np.cumsum(steps)])
    return y - y[H - 1] + start


def test_leader_steps_read_the_delayed_history_then_the_last_speed():
    y = np.arange(H, dtype=float)[None] ** 2                  # displacement 2h - 1 over interval h
    steps = leader_steps(y, 3, 6)
    # delayed steps 1..3 are the last three history intervals, then the last interval's displacement
    np.testing.assert_array_equal(steps[0], [25.0, 27.0, 29.0, 29.0, 29.0, 29.0])
    reversing = -np.arange(H, dtype=float)[None]
    assert (leader_steps(reversing, 2, 4)[0, 2:] == 0).all()    # clipped: a leader does not reverse


def test_delay_must_stay_within_the_history():
    y = np.zeros((1, H))
    for bad in (0, H):
        with pytest.raises(BenchError, match="delay_steps"):
            leader_steps(y, bad, T)


def test_follower_on_its_leaders_delayed_trajectory_is_forecast_exactly():
    k, gap = 7, 12.0
    rng = np.random.default_rng(1)
    speeds = rng.uniform(2.0, 14.0, H - 1)
    speeds[-1] = 9.0                          # the leader keeps its last history interval's speed after t
    leader = leader_path(speeds, 9.0, start=0.0)                               # (H + T,) over history and future
    ego = np.concatenate([np.full(k, np.nan), leader[:-k]]) - gap              # y(t') = yL(t' - tau) - d
    ego = ego - ego[H - 1]                                                     # relative to the ego at t
    ego_step = ego[H - 1] - ego[H - 2]
    pred = longitudinal_forecast(np.array([ego_step]), np.array([True]), (leader - ego[H - 1] - gap)[None, :H],
                                 k, 1e-9, DT, T)
    np.testing.assert_allclose(pred[0], ego[H:], atol=1e-9)


def test_without_a_leader_or_with_a_slow_relaxation_it_is_constant_velocity():
    leader = np.cumsum(np.random.default_rng(2).uniform(0, 3, (2, H)), 1)
    ego_step = np.array([1.5, 2.5])
    cv = ego_step[:, None] * np.arange(1, T + 1)
    none = longitudinal_forecast(ego_step, np.array([False, False]), leader, 5, 1.0, DT, T)
    np.testing.assert_array_equal(none, cv)
    slow = longitudinal_forecast(ego_step, np.array([True, True]), leader, 5, 1e12, DT, T)
    np.testing.assert_allclose(slow, cv, atol=1e-9)


def test_relaxation_weights_are_the_closed_form():
    w = relaxation_weights(2.0, DT, 3)
    np.testing.assert_allclose(w, 1 - np.exp(-np.array([0.1, 0.2, 0.3])), rtol=1e-12)


def simulated(k: int, relax_tau: float, n: int, seed: int):
    """Noise-free futures from the model behind leaders with random history speeds."""
    rng = np.random.default_rng(seed)
    speeds = np.clip(rng.uniform(2, 25, (n, 1)) + np.cumsum(rng.normal(0, 0.8, (n, H - 1)), 1), 0, None)
    leader = np.concatenate([np.zeros((n, 1)), np.cumsum(speeds * DT, 1)], 1)
    leader += rng.uniform(8, 40, (n, 1)) - leader[:, -1:]
    ego_step = rng.uniform(1, 25, n) * DT
    fut = longitudinal_forecast(ego_step, np.ones(n, bool), leader, k, relax_tau, DT, T)
    return ego_step, leader, fut


def test_fitting_recovers_known_delay_and_relaxation():
    ego_step, leader, fut = simulated(7, 1.5, 400, seed=3)
    k, relax_tau, mse, by_delay = fit_follow(ego_step, leader, fut, np.ones(fut.shape, bool), DT)
    assert k == 7
    assert relax_tau == pytest.approx(1.5, rel=1e-2)
    assert mse < 1e-6
    assert set(by_delay) == set(range(1, H))


def test_predict_mean_keeps_the_lane_laterally():
    batch = synthetic_batch(8, PROTOCOL, seed=0, neighbour_rate=0.0)
    batch.hist[:, :, 0] = 0.0
    batch.lane_centres = np.zeros((8, 3))
    has, track = leader_track(batch, PROTOCOL)
    mean = predict_mean(batch.hist, has, track[..., 1], batch.lane_centres, NewellParams(), DT, T)
    np.testing.assert_allclose(mean[..., 0], 0.0, atol=1e-12)            # at its lane centre, it stays there
    assert not has.any()


def test_predictor_fits_on_batches_and_reports_json():
    batch = synthetic_batch(300, PROTOCOL, seed=2)
    model = Newell(FitContext(PROTOCOL, options={"fit_samples": 200}))
    model.fit(ArraySampleSet(batch), ArraySampleSet(batch))
    pred = model.predict(ArraySampleSet(batch).gather(np.arange(20))).validate(n=20, steps=T)
    assert pred.mu.shape == (20, 1, T, 2)
    report = json.loads(json.dumps(model.report()))
    assert set(report["params"]) == {"delay_steps", "relax_tau", "lat_tau"}
    assert 1 <= report["params"]["delay_steps"] < H
    assert 0 < report["fit"]["leader_fraction"] < 1
    assert report["fit"]["fitted_follow"]


def test_unknown_option_and_bad_value_are_refused():
    with pytest.raises(BenchError, match="fit_samples"):
        Newell.check_options({"fit_samples": "0"})
    with pytest.raises(BenchError, match="no_leader"):
        Newell.check_options({"no_leader": "cv"})


def test_without_any_leader_in_training_it_warns_and_keeps_constant_velocity():
    batch = synthetic_batch(60, PROTOCOL, seed=4, neighbour_rate=0.0)
    model = Newell(FitContext(PROTOCOL, options={"fit_samples": 60}))
    with pytest.warns(UserWarning, match="no training sample has a visible leader"):
        model.fit(ArraySampleSet(batch), ArraySampleSet(batch))
    assert not model.report()["fit"]["fitted_follow"]
    mu = model.predict(ArraySampleSet(batch).gather(np.arange(5))).mu[:, 0, :, 1]
    hist = batch.hist[:5].astype(np.float64)
    np.testing.assert_allclose(mu, (hist[:, -1, 1] - hist[:, -2, 1])[:, None] * np.arange(1, T + 1), atol=1e-9)
