"""idm: analytic cases of the IDM rollout, the leader search, and recovery of known parameters."""

import json

import numpy as np
import pytest

from baselines.idm import (
    IDM,
    IDMParams,
    equilibrium_gap_scale,
    fit_idm,
    fit_lat_tau,
    idm_acceleration,
    idm_rollout,
    same_lane_leader,
)
from baselines.immkf_road import lane_keeping_forecast
from benchmark.contracts import ArraySampleSet, FitContext
from benchmark.errors import BenchError
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch

PROTOCOL = Protocol()
DT = PROTOCOL.dt
TRUTH = IDMParams(v0=24.0, T=1.2, s0=6.0, a=1.4, b=2.2)


def test_free_road_converges_to_the_desired_speed():
    p = IDMParams(v0=20.0, a=2.0)
    y = idm_rollout(np.array([5.0, 30.0]), np.zeros(2, bool), np.zeros(2), np.zeros(2), p, DT, 300)
    speed = np.diff(y, axis=1)[:, -1] / DT
    np.testing.assert_allclose(speed, 20.0, atol=0.05)
    assert (np.diff(y, axis=1)[0] > 0).all()


def test_follower_behind_a_stopped_leader_stops_before_it():
    p = IDMParams(v0=30.0, T=1.5, s0=2.0, a=1.0, b=2.0)
    gap = np.array([40.0, 80.0, 150.0])
    y = idm_rollout(np.array([15.0, 25.0, 30.0]), np.ones(3, bool), gap, np.zeros(3), p, DT, 300)
    assert (y < gap[:, None]).all()
    np.testing.assert_allclose(np.diff(y, axis=1)[:, -1], 0.0, atol=1e-3)       # stopped
    assert (gap - y[:, -1] > 1.0).all()


def test_follower_settles_at_the_equilibrium_gap_behind_a_constant_speed_leader():
    p = IDMParams(v0=30.0, T=1.5, s0=2.0, a=1.0, b=2.0)
    vl = 15.0
    y = idm_rollout(np.array([15.0]), np.ones(1, bool), np.array([60.0]), np.array([vl]), p, DT, 600)
    # equilibrium: 1 - (v/v0)^4 = (s*/s)^2 with s* = s0 + v T
    s_eq = (p.s0 + vl * p.T) / np.sqrt(1 - (vl / p.v0) ** 4)
    gap = 60.0 + vl * 600 * DT - y[0, -1]
    assert gap == pytest.approx(s_eq, rel=1e-3)


def test_idm_acceleration_matches_the_formula():
    p = IDMParams(v0=25.0, T=1.0, s0=3.0, a=1.5, b=2.5)
    v, gap, dv = 20.0, 30.0, 2.0
    s_star = 3.0 + 20.0 * 1.0 + 20.0 * 2.0 / (2 * np.sqrt(1.5 * 2.5))
    expected = 1.5 * (1 - (20 / 25) ** 4 - (s_star / 30) ** 2)
    assert idm_acceleration(np.array([v]), np.array([gap]), np.array([dv]), np.array([True]), p)[0] == \
        pytest.approx(expected, rel=1e-12)


def test_leader_is_the_nearest_vehicle_ahead_in_the_ego_column():
    batch = synthetic_batch(4, PROTOCOL, seed=0, neighbour_rate=0.0)
    G, cells = PROTOCOL.num_neighbours, PROTOCOL.grid_cells
    t = (np.arange(PROTOCOL.hist_len) - (PROTOCOL.hist_len - 1)) * DT

    def put(b, slot, dy, speed, dx=0.0):
        batch.nbr_mask[b, slot] = True
        batch.nbrs[b, slot] = np.stack([np.full_like(t, dx), dy + speed * t], 1)

    put(0, cells + 9, 20.0, 10.0)
    put(0, cells + 11, 25.0, 12.0)
    put(0, cells + 3, -20.0, 10.0)               # behind: not a leader
    put(1, 9, 10.0, 5.0, dx=-3.7)                # left column: not a leader
    put(2, cells + 8, 12.0, 8.0)
    has, gap, speed = same_lane_leader(batch, PROTOCOL)
    assert has.tolist() == [True, False, True, False]
    np.testing.assert_allclose(gap[[0, 2]], [20.0, 12.0], atol=1e-5)
    np.testing.assert_allclose(speed[[0, 2]], [10.0, 8.0], atol=1e-3)
    assert G == 39
    has2, gap2, speed2 = same_lane_leader(batch, PROTOCOL, rank=1)      # the leader's own leader
    assert has2.tolist() == [True, False, False, False]
    assert gap2[0] == pytest.approx(25.0, abs=1e-5) and speed2[0] == pytest.approx(12.0, abs=1e-3)


def platoon_ode(p: IDMParams, v_ahead: float):
    """d/dt of (y ego, v ego, y leader, v leader) with the leader's leader at constant speed."""
    def rhs(t, z, start_ahead):
        y, v, yl, vl = z
        ahead = start_ahead + v_ahead * t
        acc = idm_acceleration(np.array([v]), np.array([yl - y]), np.array([v - vl]), np.array([True]), p)[0]
        acc_l = idm_acceleration(np.array([vl]), np.array([ahead - yl]), np.array([vl - v_ahead]),
                                 np.array([True]), p)[0]
        return [v, acc, vl, acc_l]
    return rhs


def test_leader_one_level_deep_converges_to_scipy_integration_of_a_three_car_platoon(monkeypatch):
    from scipy.integrate import solve_ivp

    import baselines.idm

    p = IDMParams(v0=30.0, T=1.2, s0=4.0, a=1.2, b=2.0)
    v, gap, vl, gap2, v2 = 20.0, 30.0, 18.0, 55.0, 12.0
    steps = PROTOCOL.fut_len
    times = DT * np.arange(1, steps + 1)
    ref = solve_ivp(platoon_ode(p, v2), (0, times[-1]), [0.0, v, gap, vl], t_eval=times, args=(gap2,),
                    rtol=1e-10, atol=1e-10)
    assert ref.y[3].min() > 1.0                                           # nobody stops: a smooth ODE

    def rollout():
        return idm_rollout(np.array([v]), np.array([True]), np.array([gap]), np.array([vl]), p, DT, steps,
                           second=(np.array([True]), np.array([gap2]), np.array([v2])))[0]

    y = rollout()
    error = np.abs(y - ref.y[0]).max()
    assert error < 0.15                                                   # 4 ballistic substeps, over 5 s
    monkeypatch.setattr(baselines.idm, "SUBSTEPS", 40)
    assert np.abs(rollout() - ref.y[0]).max() < error / 7                 # first order in the substep
    cv_leader = idm_rollout(np.array([v]), np.array([True]), np.array([gap]), np.array([vl]), p, DT, steps)[0]
    assert y[-1] < cv_leader[-1] - 1.0          # the leader brakes for the slower car ahead: so does the ego


def test_leader_without_its_own_leader_keeps_the_no_leader_rule():
    p = IDMParams(v0=30.0, T=1.2, s0=4.0, a=1.2, b=2.0)
    v, has, gap, vl = np.array([20.0, 15.0]), np.array([True, False]), np.array([30.0, 0.0]), np.array([18.0, 0.0])
    none_ahead = (np.zeros(2, bool), np.zeros(2), np.zeros(2))
    cv_leader = idm_rollout(v, has, gap, vl, p, DT, 25, no_leader="cv")
    np.testing.assert_array_equal(idm_rollout(v, has, gap, vl, p, DT, 25, "cv", second=none_ahead), cv_leader)
    free_leader = idm_rollout(v, has, gap, vl, p, DT, 25, "idm", second=none_ahead)
    assert free_leader[0, -1] > idm_rollout(v, has, gap, vl, p, DT, 25, "idm")[0, -1]   # leader speeds up
    np.testing.assert_array_equal(free_leader[1], idm_rollout(v, has, gap, vl, p, DT, 25, "idm")[1])


def simulated(params: IDMParams, n: int, seed: int):
    """Noise-free samples from the model: half free road, half behind a constant-speed leader."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(5, 32, n)
    has = rng.random(n) < 0.6
    gap = rng.uniform(8, 60, n)
    vl = np.clip(v + rng.normal(0, 4, n), 0, None)
    fut = idm_rollout(v, has, gap, vl, params, DT, PROTOCOL.fut_len)
    return v, has, gap, vl, fut


def test_fitting_recovers_known_idm_parameters():
    v, has, gap, vl, fut = simulated(TRUTH, 600, seed=3)
    fitted, mse = fit_idm(v, has, gap, vl, fut, np.ones(fut.shape, bool), DT, max_evals=600)
    for name in ("v0", "T", "s0", "a", "b"):
        assert getattr(fitted, name) == pytest.approx(getattr(TRUTH, name), rel=0.03), name
    assert mse < 1e-3


def test_fitting_recovers_the_lane_keeping_time_constant():
    rng = np.random.default_rng(0)
    c0, vx = rng.uniform(-1, 1, 300), rng.normal(0, 0.4, 300)
    fut = lane_keeping_forecast(c0, vx, 1.7, DT, PROTOCOL.fut_len)
    tau, _ = fit_lat_tau(vx, c0, fut, np.ones(fut.shape, bool), DT)
    assert tau == pytest.approx(1.7, rel=1e-3)


def test_predictor_fits_on_batches_and_reports_json():
    batch = synthetic_batch(300, PROTOCOL, seed=2)
    model = IDM(FitContext(PROTOCOL, options={"fit_samples": 200, "max_evals": 40}))
    model.fit(ArraySampleSet(batch), ArraySampleSet(batch))
    pred = model.predict(ArraySampleSet(batch).gather(np.arange(20))).validate(n=20, steps=PROTOCOL.fut_len)
    assert pred.mu.shape == (20, 1, PROTOCOL.fut_len, 2)
    report = json.loads(json.dumps(model.report()))
    assert set(report["params"]) == {"v0", "T", "s0", "a", "b", "lat_tau"}
    assert 0 < report["fit"]["leader_fraction"] < 1
    assert "leader" not in report and "second_leader_fraction" not in report["fit"]


@pytest.mark.parametrize("option, value", [("leader", "idm"), ("desired_gap", "current")])
def test_predictor_with_an_option_that_shapes_its_state(option, value):
    batch = synthetic_batch(300, PROTOCOL, seed=2)
    options = {"fit_samples": 200, "max_evals": 30, option: value}
    model = IDM(FitContext(PROTOCOL, options=options)).fit(ArraySampleSet(batch), ArraySampleSet(batch))
    sample = ArraySampleSet(batch).gather(np.arange(20))
    model.predict(sample).validate(n=20, steps=PROTOCOL.fut_len)
    report = model.report()
    assert report[option] == value
    if option == "leader":
        assert 0 <= report["fit"]["second_leader_fraction"] <= report["fit"]["leader_fraction"]
    state = model.get_state()
    plain = IDM(FitContext(PROTOCOL, options={"fit_samples": 200, "max_evals": 30}))
    with pytest.raises(BenchError, match=f"{option}={value}"):
        plain.set_state(state)
    again = IDM(FitContext(PROTOCOL, options=options))
    again.set_state(state)
    np.testing.assert_array_equal(again.predict(sample).mu, model.predict(sample).mu)


def test_unknown_leader_model_is_one_clear_error():
    with pytest.raises(BenchError, match="option leader=ca: expected one of cv, idm"):
        IDM(FitContext(PROTOCOL, options={"leader": "ca"}))


# ----------------------------------------------------------------------------- desired_gap=current

def test_current_gap_keeps_a_follower_at_its_leaders_speed_at_any_gap():
    p = IDMParams(v0=30.0, T=1.2, s0=4.0, a=1.2, b=2.0)
    gap = np.array([8.0, 30.0, 120.0])
    v = np.full(3, 15.0)
    cv = 15.0 * DT * np.arange(1, 26)
    current = idm_rollout(v, np.ones(3, bool), gap, v, p, DT, 25, gap_rule="current")
    np.testing.assert_allclose(current, np.broadcast_to(cv, (3, 25)), rtol=0, atol=1e-9)
    fitted = idm_rollout(v, np.ones(3, bool), gap, v, p, DT, 25)
    assert fitted[0, -1] < cv[-1] - 1.0 and fitted[2, -1] > cv[-1] + 1.0     # not a trivial case


def test_current_gap_keeps_a_platoon_at_one_speed_one_level_deep():
    p = IDMParams(v0=30.0, T=1.2, s0=4.0, a=1.2, b=2.0)
    v, gap, gap2 = np.full(2, 18.0), np.array([9.0, 40.0]), np.array([20.0, 120.0])
    second = (np.ones(2, bool), gap2, v)
    y = idm_rollout(v, np.ones(2, bool), gap, v, p, DT, 25, second=second, gap_rule="current")
    np.testing.assert_allclose(y, np.broadcast_to(18.0 * DT * np.arange(1, 26), (2, 25)), rtol=0, atol=1e-9)
    fitted = idm_rollout(v, np.ones(2, bool), gap, v, p, DT, 25, second=second)
    assert np.abs(fitted - y).max() > 1.0                      # the fitted gap moves both platoons


def test_current_gap_scale_zeroes_the_acceleration_at_t():
    p = IDMParams(v0=30.0, T=1.2, s0=4.0, a=1.2, b=2.0)
    rng = np.random.default_rng(1)
    v, gap, vl = rng.uniform(0, 29, 50), rng.uniform(2, 80, 50), rng.uniform(0, 30, 50)
    has = rng.random(50) < 0.8
    scale = equilibrium_gap_scale(v, gap, vl, has, p)
    s_star = p.s0 + np.maximum(0.0, v * p.T + v * (v - vl) / (2 * np.sqrt(p.a * p.b)))
    np.testing.assert_allclose(scale[has], gap[has] * np.sqrt(1 - (v[has] / p.v0) ** 4) / s_star[has], rtol=1e-12)
    assert (scale[~has] == 1.0).all()
    acc = idm_acceleration(v, gap, v - vl, has, p, scale)
    np.testing.assert_allclose(acc[has], 0.0, atol=1e-12)
    # at or above v0 the free term is floored, so the scale stays positive and finite
    fast = equilibrium_gap_scale(np.array([30.0, 40.0]), np.array([50.0, 50.0]), np.array([30.0, 40.0]),
                                 np.ones(2, bool), p)
    assert np.isfinite(fast).all() and (fast > 0).all()


def scaled_pair_ode(p: IDMParams, v_leader: float, scale: float):
    """d/dt of (y ego, v ego) behind a constant-speed leader, desired gap scaled by `scale`."""
    def rhs(t, z, gap0):
        y, v = z
        gap = gap0 + v_leader * t - y
        return [v, idm_acceleration(np.array([v]), np.array([gap]), np.array([v - v_leader]), np.array([True]),
                                    p, np.array([scale]))[0]]
    return rhs


def test_current_gap_converges_to_scipy_integration_behind_a_slower_leader(monkeypatch):
    from scipy.integrate import solve_ivp

    import baselines.idm

    p = IDMParams(v0=30.0, T=1.2, s0=4.0, a=1.2, b=2.0)
    v, gap, vl = 20.0, 40.0, 14.0
    scale = (gap * np.sqrt(1 - (v / p.v0) ** 4)) / (p.s0 + v * p.T + v * (v - vl) / (2 * np.sqrt(p.a * p.b)))
    times = DT * np.arange(1, PROTOCOL.fut_len + 1)
    ref = solve_ivp(scaled_pair_ode(p, vl, scale), (0, times[-1]), [0.0, v], t_eval=times, args=(gap,),
                    rtol=1e-10, atol=1e-10)

    def rollout():
        return idm_rollout(np.array([v]), np.array([True]), np.array([gap]), np.array([vl]), p, DT,
                           PROTOCOL.fut_len, gap_rule="current")[0]

    y = rollout()
    error = np.abs(y - ref.y[0]).max()
    assert error < 0.15
    monkeypatch.setattr(baselines.idm, "SUBSTEPS", 40)
    assert np.abs(rollout() - ref.y[0]).max() < error / 7                 # first order in the substep
    assert y[-1] < v * times[-1] - 1.0 and (y < gap + vl * times).all()    # it slows, behind the leader


def test_current_gap_fit_recovers_what_the_data_determine():
    """Under desired_gap=current a common factor k on s0 and T (b divided by k^2) leaves every
    forecast unchanged, so the fit can recover v0, a, T / s0 and s0 sqrt(b), not s0 itself."""
    rng = np.random.default_rng(3)
    v, has, gap = rng.uniform(5, 32, 600), rng.random(600) < 0.6, rng.uniform(8, 60, 600)
    vl = np.clip(v + rng.normal(0, 4, 600), 0, None)
    fut = idm_rollout(v, has, gap, vl, TRUTH, DT, PROTOCOL.fut_len, gap_rule="current")
    fitted, mse = fit_idm(v, has, gap, vl, fut, np.ones(fut.shape, bool), DT, max_evals=600, gap_rule="current")
    assert mse < 1e-6
    assert fitted.v0 == pytest.approx(TRUTH.v0, rel=1e-3) and fitted.a == pytest.approx(TRUTH.a, rel=1e-3)
    assert fitted.T / fitted.s0 == pytest.approx(TRUTH.T / TRUTH.s0, rel=1e-3)
    assert fitted.s0 * np.sqrt(fitted.b) == pytest.approx(TRUTH.s0 * np.sqrt(TRUTH.b), rel=1e-3)
    k = 1.7
    other = IDMParams(v0=TRUTH.v0, T=k * TRUTH.T, s0=k * TRUTH.s0, a=TRUTH.a, b=TRUTH.b / k ** 2)
    np.testing.assert_allclose(idm_rollout(v, has, gap, vl, other, DT, 25, gap_rule="current"), fut, atol=1e-9)


def test_unknown_gap_rule_is_one_clear_error():
    with pytest.raises(BenchError, match="option desired_gap=now: expected one of fitted, current"):
        IDM(FitContext(PROTOCOL, options={"desired_gap": "now"}))
