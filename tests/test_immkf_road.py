"""immkf-road: lane-centre table, context_vehicles switch, filterpy agreement, analytic cases, fitting."""

import numpy as np
import pytest
from filterpy.kalman import IMMEstimator, KalmanFilter
from scipy.linalg import expm

from baselines.immkf_road import (
    MODES,
    IMMKFRoad,
    RoadParams,
    build_system,
    fit_params,
    forecast,
    lane_keeping_forecast,
    lane_targets,
    road_filter,
    road_forecast,
    spring_block,
)
from benchmark.contracts import ArraySampleSet, FitContext
from benchmark.data.ngsim import NgsimAdapter
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch
from benchmark.windowing import LANE_CENTRE_BIN_M, TrackArrays, build_index, lane_centres, split_sets

PROTOCOL = Protocol()
DT = PROTOCOL.dt
PARAMS = RoadParams(meas_std=(0.15, 0.3), lat_accel_std=(0.2, 0.6, 0.4), lon_accel_std=1.1,
                    lon_accel_step_std=0.4, keep_tau=0.8, change_tau=1.3, accel_tau=2.5,
                    stay_prob=(0.9, 0.85, 0.8, 0.8, 0.9), vel_mean=(0.1, 20.0), vel_std=(1.5, 8.0),
                    accel_std=(0.7, 2.5))


# ----------------------------------------------------------------------------- lane centres

def hand_tracks(rows):
    """TrackArrays from rows of (recording, vehicle, frame, x, y, lane, split); each vehicle one track."""
    a = np.array(rows, dtype=float)
    order = np.lexsort((a[:, 2], a[:, 1], a[:, 0]))
    a = a[order]
    rec, veh = a[:, 0].astype(np.int64), a[:, 1].astype(np.int64)
    new = np.r_[True, (rec[1:] != rec[:-1]) | (veh[1:] != veh[:-1])]
    start = np.maximum.accumulate(np.where(new, np.arange(len(a)), 0))
    end = np.r_[np.flatnonzero(new)[1:] - 1, len(a) - 1][np.cumsum(new) - 1]
    return TrackArrays(pos=a[:, 3:5], recording=rec, vehicle=veh, frame=a[:, 2].astype(np.int64),
                       lane=a[:, 5].astype(np.int64), start=start, end=end, split=a[:, 6].astype(np.int8))


def test_lane_centres_are_medians_of_training_rows_per_bin():
    rows = []
    # recording 1: lane 1 at x = 1.8 (+-0.1 noise) for y in 0..30, lane 2 at 5.5 for y in 0..30;
    # one test-split vehicle far off in lane 1 must not move the centre
    for i, y in enumerate(np.linspace(0, 29.9, 60)):
        rows.append((1, 1, i, 1.8 + (0.1 if i % 2 else -0.1), y, 1, 0))
        rows.append((1, 2, i, 5.5, y, 2, 0))
        rows.append((1, 3, i, 3.0, y, 1, 2))
    lanes = lane_centres(hand_tracks(rows))
    assert lanes.x.shape == (1, 2, 3)
    np.testing.assert_allclose(lanes.x[0, 0], 1.8, atol=1e-9)
    np.testing.assert_allclose(lanes.x[0, 1], 5.5)
    np.testing.assert_allclose(lanes.at(np.array([1, 1, 2]), np.array([5.0, 25.0, 5.0])),
                               [[1.8, 5.5], [1.8, 5.5], [np.nan, np.nan]])


def test_lane_centres_interpolate_bins_and_place_lanes_without_training_traffic():
    rows, frame = [], 0
    # lane 1: populated bins 0 (x = 1) and 3 (x = 4); lane 2 only in bin 0 (x = 5); lane 3 exists
    # in the table (a test vehicle) but has no training row: placed at lane 2 + the lane width there
    for y, x, lane in [(1.0, 1.0, 1), (31.0, 4.0, 1), (2.0, 5.0, 2)]:
        for _ in range(5):
            rows.append((1, lane, frame, x, y, lane, 0))
            frame += 1
    rows.append((1, 9, frame, 9.0, 5.0, 3, 2))
    lanes = lane_centres(hand_tracks(rows))
    assert lanes.x.shape == (1, 3, 4)
    np.testing.assert_allclose(lanes.x[0, 0], [1, 2, 3, 4])
    np.testing.assert_allclose(lanes.x[0, 1], [5, 5, 5, 5])
    np.testing.assert_allclose(lanes.x[0, 2], 2 * lanes.x[0, 1] - lanes.x[0, 0])
    assert LANE_CENTRE_BIN_M == 10.0


def test_batches_carry_lane_offsets_from_the_track_table(ngsim_dir):
    data = NgsimAdapter().load(ngsim_dir, {}, progress=False)
    tracks, index = build_index(data, PROTOCOL)
    split = split_sets(tracks, index, PROTOCOL)["train"]
    batch = split.gather(np.arange(len(split)))
    assert batch.lane_centres.shape == (len(batch), int(tracks.lane.max()))
    lane = tracks.lane[index.row[split.positions]]
    own = batch.lane_centres[np.arange(len(batch)), lane - 1]
    # the fixture drives every vehicle on its lane's centre line, (lane - 0.5) * 12 ft
    np.testing.assert_allclose(own[np.isfinite(own)], 0.0, atol=1e-4)
    assert np.isfinite(own).mean() > 0.9
    ok = np.isfinite(batch.lane_centres[:, :2]).all(1)
    np.testing.assert_allclose(np.diff(batch.lane_centres[ok, :2], axis=1), 12 * 0.3048, atol=1e-4)


def test_context_vehicles_all_shows_other_splits_as_neighbours_only(ngsim_dir):
    data = NgsimAdapter().load(ngsim_dir, {}, progress=False)
    tr, same = build_index(data, PROTOCOL)
    _, every = build_index(data, PROTOCOL.replace(context_vehicles="all"))
    np.testing.assert_array_equal(same.row, every.row)
    np.testing.assert_array_equal(same.split, every.split)
    kept = same.nbr_rows >= 0
    np.testing.assert_array_equal(every.nbr_rows[kept], same.nbr_rows[kept])
    added = (every.nbr_rows >= 0) & ~kept
    assert added.any()
    ego_split = np.broadcast_to(tr.split[every.row][:, None], added.shape)[added]
    assert (tr.split[every.nbr_rows[added]] != ego_split).all()
    # ego 1 (train): vehicle 9 (val) now wins cell 30, as in the reference's grid before the split rule
    first = np.flatnonzero(tr.vehicle[every.row] == 1)[0]
    assert tr.vehicle[every.nbr_rows[first, 30]] == 9 and same.nbr_rows[first, 30] == -1


def test_unknown_context_rule_is_refused(ngsim_dir):
    from benchmark.errors import BenchError

    data = NgsimAdapter().load(ngsim_dir, {}, progress=False)
    with pytest.raises(BenchError, match="context_vehicles 'some' is not one of same-split, all"):
        build_index(data, PROTOCOL.replace(context_vehicles="some"))


# ----------------------------------------------------------------------------- model pieces

def test_spring_block_is_the_exact_discretisation():
    w = 1 / 0.7
    np.testing.assert_allclose(spring_block(DT, 0.7), expm(np.array([[0, 1], [-w * w, -2 * w]]) * DT), atol=1e-12)


def test_lane_targets_pick_the_nearest_known_centre_and_its_neighbours():
    centres = np.array([[-4.0, -0.3, 3.4, np.nan], [np.nan, np.nan, np.nan, np.nan], [0.2, 3.9, np.nan, np.nan]])
    t = lane_targets(centres, 3)
    np.testing.assert_allclose(t[0], [-0.3, -0.3, -4.0, 3.4, 0])
    np.testing.assert_allclose(t[1], [0, 0, -3.7, 3.7, 0])
    np.testing.assert_allclose(t[2], [0.2, 0.2, 0.2 - 3.7, 3.9, 0])
    np.testing.assert_allclose(lane_targets(None, 2)[:, 0], 0)


def track_set(seed=4):
    """(4, 16, 2) noisy tracks relative to the last point: cruise, lane change left, braking, weave."""
    rng = np.random.default_rng(seed)
    t = np.arange(16) * DT
    tracks = np.stack([np.stack([0.05 * t, 25 * t], 1),
                       np.stack([-3.7 / (1 + np.exp(-(t - 1.5) * 3)), 22 * t], 1),
                       np.stack([0 * t, 28 * t - 3 * t ** 2], 1),
                       np.stack([0.8 * np.sin(2 * t), 12 * t + 0.3 * t ** 2], 1)]) + rng.normal(0, 0.1, (4, 16, 2))
    return tracks - tracks[:, -1:]


def reference_imm(system, targets, z0):
    """filterpy IMMEstimator whose filters carry the affine term as a control input B u, u = 1."""
    filters = []
    for k in range(len(MODES)):
        kf = KalmanFilter(dim_x=6, dim_z=2, dim_u=1)
        kf.F, kf.Q, kf.R = system.F[k].copy(), system.Q[k].copy(), system.R.copy()
        kf.H = np.array([[1.0, 0, 0, 0, 0, 0], [0, 0, 0, 1.0, 0, 0]])
        kf.B = (system.G[k] * targets[k]).reshape(6, 1)
        kf.x = (np.array([z0[0], 0, 0, z0[1], 0, 0]) + system.prior_offset).reshape(6, 1)
        kf.P = system.P0.copy()
        filters.append(kf)
    return IMMEstimator(filters, system.init_probs.copy(), system.M.copy())


def test_filter_and_forecast_match_filterpy_with_control_input():
    tracks = track_set()
    targets = lane_targets(np.array([[-3.6, 0.1, 3.8]] * 4), 4)
    system = build_system(PARAMS, DT)
    x, P, mu, trace = road_filter(tracks, targets, system, record=True)
    mean, cov, step_probs = road_forecast(x, P, mu, targets, system, 8)
    one = np.array([[1.0]])
    for i, track in enumerate(tracks):
        imm = reference_imm(system, targets[i], track[0])
        for h, z in enumerate(track):
            if h > 0:
                imm.predict(one)
            imm.update(z.reshape(2, 1))
            np.testing.assert_allclose(trace["mu_steps"][i, h], imm.mu, atol=1e-9)
            for k, kf in enumerate(imm.filters):
                np.testing.assert_allclose(trace["x_steps"][i, h, k], kf.x.ravel(), atol=1e-8)
                np.testing.assert_allclose(trace["P_steps"][i, h, k], kf.P, atol=1e-8)
        probs = imm.mu.copy()
        for s in range(8):
            probs = probs @ imm.M
            for k, kf in enumerate(imm.filters):
                kf.predict(one)
                np.testing.assert_allclose(mean[i, k, s], (kf.H @ kf.x).ravel(), atol=1e-8)
                np.testing.assert_allclose(cov[i, k, s], kf.H @ kf.P @ kf.H.T + kf.R, atol=1e-8)
            np.testing.assert_allclose(step_probs[i, s], probs, atol=1e-12)
    assert np.ptp(trace["mu_steps"][1, :, 2]) > 0.1      # the lane change moves the 'left' probability


def test_vehicle_at_its_lane_centre_stays_there():
    t = np.arange(16) * DT
    hist = np.stack([np.zeros(16), 20 * (t - t[-1])], 1)[None].repeat(3, 0)
    centres = np.array([[-3.7, 0.0, 3.7]] * 3)
    mean, _, _, _ = forecast(PARAMS, DT, hist, lane_targets(centres, 3), PROTOCOL.fut_len)
    # within a millimetre: mixing with the lane-change modes during the history nudges it by ~1e-5 m
    for k in (MODES.index("keep"), MODES.index("keep-acc"), MODES.index("cv")):
        np.testing.assert_allclose(mean[:, k, :, 0], 0.0, atol=1e-3)
    np.testing.assert_allclose(lane_keeping_forecast(np.zeros(2), np.zeros(2), 1.0, DT, 25), 0.0)


def test_lane_keeping_converges_to_the_centre_and_lane_change_reaches_the_next_lane():
    x = lane_keeping_forecast(np.array([1.2, -0.8]), np.array([0.5, 0.0]), 0.6, DT, 25)
    w = 1 / 0.6
    for i, (c, v) in enumerate([(1.2, 0.5), (-0.8, 0.0)]):          # the ODE's exact solution
        exact = [c + (expm(np.array([[0, 1], [-w * w, -2 * w]]) * s * DT) @ [-c, v])[0] for s in range(1, 26)]
        np.testing.assert_allclose(x[i], exact, atol=1e-12)
    np.testing.assert_allclose(x[:, -1], [1.2, -0.8], atol=3e-3)
    # off-centre at rest: keep converges to its lane's centre, left / right to the adjacent ones
    hist = np.zeros((1, 16, 2))
    hist[0, :, 1] = 20 * (np.arange(16) - 15) * DT
    params = RoadParams(meas_std=(0.01, 0.01), vel_std=(0.01, 8.0))
    mean, _, _, _ = forecast(params, DT, hist, lane_targets(np.array([[-3.7, 0.9, 4.6]]), 1), 25)
    assert abs(mean[0, MODES.index("keep"), -1, 0] - 0.9) < 0.05
    assert (np.diff(mean[0, MODES.index("keep"), :, 0]) > 0).all()
    # change_tau 1.5 s: after 5 s the spring has covered most of the way to the next lane
    assert 3.5 < mean[0, MODES.index("right"), -1, 0] < 4.6
    assert -3.7 < mean[0, MODES.index("left"), -1, 0] < -2.6


# ----------------------------------------------------------------------------- fitting

def simulate(params: RoadParams, n: int, seed: int, H=16, T=25):
    """Samples drawn from the model itself (Markov modes, process and measurement noise)."""
    rng = np.random.default_rng(seed)
    system = build_system(params, DT)
    centres = np.stack([rng.uniform(-0.6, 0.6, n) - 3.7, rng.uniform(-0.6, 0.6, n),
                        rng.uniform(-0.6, 0.6, n) + 3.7], 1)
    x = np.zeros((n, 6))
    x[:, 1] = rng.normal(0, 0.3, n)
    x[:, 4] = rng.uniform(10, 30, n)
    x[:, 0] = centres[:, 1] + rng.normal(0, 0.3, n)
    mode = rng.choice(len(MODES), n, p=system.init_probs)
    targets = lane_targets(centres, n)
    chol = [np.linalg.cholesky(q + 1e-12 * np.eye(6)) for q in system.Q]
    z = np.empty((n, H + T, 2))
    for step in range(H + T):
        if step:
            u = np.random.default_rng(seed + step).random(n)
            mode = (np.cumsum(system.M[mode], 1) < u[:, None]).sum(1)
            noise = np.einsum("nij,nj->ni", np.stack(chol)[mode], rng.normal(size=(n, 6)))
            affine = system.G[mode] * targets[np.arange(n), mode][:, None]
            x = np.einsum("nij,nj->ni", system.F[mode], x) + affine + noise
        z[:, step] = x[:, [0, 3]] + rng.normal(size=(n, 2)) * params.meas_std
    ref = z[:, H - 1].copy()
    z -= ref[:, None]
    return z[:, :H], z[:, H:], centres - ref[:, :1]


def test_fitting_recovers_the_parameters_of_simulated_data():
    truth = RoadParams(meas_std=(0.1, 0.2), lat_accel_std=(0.15, 0.3, 0.3), lon_accel_std=0.8,
                       lon_accel_step_std=0.3, keep_tau=0.8, change_tau=1.5, accel_tau=2.0,
                       stay_prob=(0.999, 0.5, 0.5, 0.5, 0.5), init_probs=(1.0, 1e-9, 1e-9, 1e-9, 1e-9))
    hist, fut, centres = simulate(truth, 150, seed=7, T=10)
    mask = np.ones(fut.shape[:2], bool)
    start = RoadParams(init_probs=truth.init_probs)
    fitted, _ = fit_params(hist, lane_targets(centres, len(hist)), fut, mask, DT, start=start, max_evals=200)
    assert fitted.keep_tau == pytest.approx(truth.keep_tau, rel=0.25)
    assert fitted.lon_accel_std == pytest.approx(truth.lon_accel_std, rel=0.25)
    assert fitted.meas_std == pytest.approx(truth.meas_std, rel=0.2)


def test_predictor_fits_reports_and_uses_lane_centres():
    batch = synthetic_batch(200, PROTOCOL, seed=3)
    batch.lane_centres = np.tile(np.array([-3.7, 0.0, 3.7], np.float32), (200, 1))
    model = IMMKFRoad(FitContext(PROTOCOL, options={"fit_samples": 100, "max_evals": 30}))
    model.fit(ArraySampleSet(batch), ArraySampleSet(batch))
    pred = model.predict(ArraySampleSet(batch).gather(np.arange(10)))
    pred.validate(n=10, steps=PROTOCOL.fut_len)
    report = model.report()
    assert set(report["params"]) >= {"keep_tau", "change_tau", "stay_prob"}
    assert report["fit"]["lane_known_fraction"] == 1.0
    import json
    json.dumps(report)


def test_perf_figures_give_prediction_rates_beside_the_immkf():
    from baselines.perf import physics_prediction_figures

    figures = physics_prediction_figures(n_samples=64, repeats=1)
    assert [f.name.split()[0] for f in figures] == ["immkf", "immkf-road", "idm", "newell"]
    assert all(f.unit == "samples/s" and f.value > 0 for f in figures)
