"""Audit and paired comparison on a hand-made stored prediction, answers worked out by hand."""

import json
import math

import numpy as np
import pytest

from benchmark.audit import audit, compare, protocol_of
from benchmark.cli import main
from benchmark.contracts import Batch, Prediction
from benchmark.predictions import PredictionWriter
from benchmark.protocol import Protocol

T = 25
RTOL = 1e-5  # predictions are stored as float32
STEPS = np.arange(T)


def hand_made(tmp_path, name="m", lateral=3.0, grow=0.1, maneuvers=True):
    """Two samples driving straight at 10 m/s (y = 2 (s + 1) at step s, x = 0).

    Mode 0 = (keep, normal), probability 0.7: y too long by grow * (s + 1).
    Mode 1 = (left, normal), probability 0.3: x off by `lateral` m.
    Sample 0 is a keep, sample 1 a left change (lat label 1).
    """
    y = 2.0 * (STEPS + 1)
    fut = np.stack([np.zeros(T), y], -1)[None].repeat(2, 0)
    mode0 = fut + np.stack([np.zeros(T), grow * (STEPS + 1)], -1)
    mode1 = fut + np.array([lateral, 0.0])
    mu = np.stack([mode0, mode1], 1)
    pred = Prediction(mu, np.ones((2, 2, T, 2)), np.zeros((2, 2, T)), np.array([[0.7, 0.3]] * 2),
                      mode_maneuvers=np.array([[0, 0], [1, 0]]) if maneuvers else None)
    batch = Batch(np.zeros((2, 16, 2), np.float32), fut.astype(np.float32), np.ones((2, T), bool),
                  np.zeros((2, 39, 16, 2), np.float32), np.zeros((2, 39), bool), np.array([0, 1]),
                  np.array([0, 0]), np.array([0, 2], np.int8), np.array([[1, 1, 40], [1, 2, 40]]), np.arange(2))
    path = tmp_path / f"{name}.json"
    writer = PredictionWriter(tmp_path / f"{name}.preds", 2)
    writer.add(pred, batch)
    writer.close()
    result = {"kind": "bench-result", "model": name, "variant": "", "dataset": "hand", "profile": "quick",
              "seed": 0, "protocol": Protocol().to_dict(), "horizons_s": Protocol().horizons_s,
              "predictions": f"{name}.preds", "splits": {"overall": {"rmse_m": [0, 0, 0, 0, 0]}}}
    path.write_text(json.dumps(result))
    return result


def by_switch(rows):
    return {r["switch"]: r["rmse"] for r in rows}


def test_audit_switches_worked_by_hand(tmp_path):
    rows = by_switch(audit([hand_made(tmp_path)], tmp_path))
    s = np.array([4, 9, 14, 19, 24])
    # predicted = mode 0 for both: error grow * (s + 1) at step s -> 0.5, 1.0, ... 2.5
    np.testing.assert_allclose(rows["as run"], 0.1 * (s + 1), rtol=RTOL)
    # oracle: sample 0 mode 0 (error 0.1 (s+1)), sample 1 mode 1 (error 3): sqrt((e^2 + 9) / 2)
    np.testing.assert_allclose(rows["mode=oracle"], np.sqrt(((0.1 * (s + 1)) ** 2 + 9) / 2), rtol=RTOL)
    # best-of-k: the smaller error per sample = mode 0 for both while 0.1 (s + 1) < 3
    np.testing.assert_allclose(rows["mode=best-of-k"], 0.1 * (s + 1), rtol=RTOL)
    # window: mean of the per-step RMSE 0.1 (s+1) over each block of five steps = 0.3, 0.8, ...
    np.testing.assert_allclose(rows["horizon=window"], [0.3, 0.8, 1.3, 1.8, 2.3], rtol=RTOL)
    # polar on mode 0: same direction (theta equal), only rho differs by 0.1 (s + 1)
    np.testing.assert_allclose(rows["error_frame=polar"], 0.1 * (s + 1), rtol=RTOL)


def test_several_seeds_of_one_model_are_named_by_seed(tmp_path):
    seeds = []
    for seed in (0, 2):
        result = hand_made(tmp_path, name=f"m{seed}")
        seeds.append(dict(result, model="m", seed=seed))
    models = {r["model"] for r in audit(seeds + [hand_made(tmp_path, name="other")], tmp_path)}
    assert models == {"m seed 0", "m seed 2", "other"}


def test_as_released_combination_worked_by_hand(tmp_path):
    rows = by_switch(audit([hand_made(tmp_path)], tmp_path))
    per_step = []
    for k in range(T):
        y = 2.0 * (k + 1)
        e0 = (0.1 * (k + 1)) ** 2                                # mode 0: radial error only
        d_rho = math.hypot(3.0, y) - y                           # mode 1: 3 m to the side
        d_theta = math.atan2(y, 3.0) - math.pi / 2
        per_step.append(math.sqrt((e0 + d_rho ** 2 + d_theta ** 2) / 2))
    expected = [np.mean(per_step[a:a + 5]) for a in range(0, 25, 5)]
    np.testing.assert_allclose(rows["as released"], expected, rtol=1e-5)  # stored as float32


def test_oracle_does_not_apply_to_modes_without_maneuvers(tmp_path):
    result = hand_made(tmp_path, maneuvers=False)
    rows = by_switch(audit([result], tmp_path))
    assert rows["mode=oracle"] is None and rows["as released"] is None


def test_paired_comparison_of_two_models(tmp_path):
    a = hand_made(tmp_path, "a", grow=0.2)
    b = hand_made(tmp_path, "b", grow=0.1)
    c = compare(a, b, tmp_path, n_boot=50)
    s = np.array([4, 9, 14, 19, 24])
    # both samples identical within a model, so every resample gives the same difference
    np.testing.assert_allclose(c["diff"], 0.1 * (s + 1), rtol=RTOL)
    np.testing.assert_allclose(c["low"], c["diff"])
    np.testing.assert_allclose(c["high"], c["diff"])


def test_audit_cli_writes_tables(tmp_path, capsys):
    hand_made(tmp_path)
    assert main(["audit", "--runs", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "as released" in out and "mode=oracle" in out
    assert (tmp_path / "audit__hand__deo2018__quick.tex").read_text().startswith("\\begin{table}")


def test_protocol_round_trips_through_result_json():
    p = Protocol(horizon_steps=(4, 9))
    assert protocol_of({"protocol": json.loads(json.dumps(p.to_dict()))}) == p


@pytest.mark.parametrize("suite", ["table9"])
def test_unknown_suite_exits_2(suite, capsys):
    assert main(["reproduce", suite, "--no-progress"]) == 2
    assert "unknown suite 'table9'" in capsys.readouterr().err


def test_rescore_rewrites_the_splits_from_stored_predictions(tmp_path, capsys):
    hand_made(tmp_path)
    assert main(["rescore", "--runs", str(tmp_path), "--bootstrap", "10"]) == 0
    result = json.loads((tmp_path / "m.json").read_text())
    s = np.array([4, 9, 14, 19, 24])
    np.testing.assert_allclose(result["splits"]["overall"]["rmse_m"], 0.1 * (s + 1), rtol=RTOL)
    assert result["splits"]["overall"]["n_vehicles"] == 2 and "rescored" in result
    subsets = result["per_vehicle_subsets"]          # added from the stored predictions
    assert sum(len(subsets[name]["rows"]) for name in subsets) >= 2
    assert sum(int(row.split()[-1]) for name in subsets for row in subsets[name]["rows"]) == \
        result["splits"]["overall"]["n"][-1]
    assert main(["rescore", "--runs", str(tmp_path / "m.json"), "--bootstrap", "10"]) == 0    # one file
    assert "rescored" in capsys.readouterr().out
