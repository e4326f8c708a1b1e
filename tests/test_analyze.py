"""`bench analyze behaviour`: the driver-style probe on hand-made worlds whose answer is known —
styles recoverable from speed (the probe finds them) and styles independent of everything (chance)."""

import numpy as np
import pandas as pd
import pytest

from bat import analysis
from benchmark.data.base import TrackData
from benchmark.data.schema import sort_tracks, validate_tracks
from benchmark.protocol import PRESETS
from benchmark.windowing import build_index, split_sets

STYLE_SPEED = {"aggressive": 30.0, "normal": 25.0, "cautious": 20.0}
N_VEHICLES, N_FRAMES = 400, 60


def world(recoverable: bool, seed: int = 0):
    """One recording, 3 lanes, N_VEHICLES cars entering every 2 frames, each at a constant speed;
    with `recoverable`, the speed is its style's (STYLE_SPEED, +-0.3 m/s), else drawn independently."""
    rng = np.random.default_rng(seed)
    styles = rng.choice(list(STYLE_SPEED), size=N_VEHICLES, p=[0.25, 0.5, 0.25])
    parts = []
    for k in range(N_VEHICLES):
        vid = k + 1
        speed = STYLE_SPEED[styles[k]] + rng.normal(0, 0.3) if recoverable else rng.uniform(20, 30)
        frames = np.arange(2 * k, 2 * k + N_FRAMES)
        t = frames / 10.0
        lane = k % 3 + 1
        parts.append(pd.DataFrame({
            "recording": 1, "vehicle_id": vid, "frame": frames, "t": t, "x": (lane - 0.5) * 3.7,
            "y": 10.0 * (k % 7) + speed * (t - t[0]), "lane": lane, "speed": speed, "accel": 0.0,
            "length": 4.5, "width": 1.8, "vclass": 2}))
    tracks = sort_tracks(pd.concat(parts, ignore_index=True))
    tracks = validate_tracks(tracks, "fixture", {1: (1, 3)})
    meta = {"vehicles": {"fixture.txt": {str(k + 1): {"style": str(s)} for k, s in enumerate(styles)}}}
    return TrackData(tracks, {1: {"location": "us-101", "source": "fixture.txt"}}, meta)


class SpeedStub:
    """Stands in for a trained BAT: a 'behaviour vector' that is the ego's last history speed."""

    def behaviour_vectors(self, batch):
        step = batch.hist[:, -1] - batch.hist[:, -2]
        return np.c_[np.hypot(step[:, 0], step[:, 1]), np.zeros(len(step))]


def table_of(data, predictor=None, learned=False):
    protocol = PRESETS["deo2018"]
    tracks, index = build_index(data, protocol)
    test = split_sets(tracks, index, protocol)["test"]
    return analysis.collect(data, test, predictor, radius_m=25 * 0.3048, learned=learned)


def test_styles_recoverable_from_speed_are_found():
    data = world(recoverable=True)
    table = table_of(data, SpeedStub(), learned=True)
    assert len(table.style) == 80                            # ids 321..400 are the test split
    assert table.classes == ("aggressive", "normal", "cautious")
    # mean speed over the vehicle's rows is its constant speed (the smoothing fit is exact on a line)
    truth = np.array([STYLE_SPEED[table.classes[s]] for s in table.style])
    assert np.abs(table.sets[analysis.KINEMATICS][:, 0] - truth).max() < 1.0
    assert table.sets[analysis.KINEMATICS][:, 1].max() < 1e-6          # constant speed: no variance
    assert (table.sets[analysis.KINEMATICS][:, 4] == 0).all()           # nobody changes lanes
    report = analysis.probe_report(table, folds=5, n_boot=200, seed=0)
    probes = report["probes"]
    assert probes[analysis.KINEMATICS]["accuracy"] >= 0.95
    assert probes[analysis.KINEMATICS]["macro_f1"] >= 0.95
    assert probes[analysis.LEARNED]["accuracy"] >= 0.95                 # the stub carries the speed too
    chance = probes[analysis.CHANCE]
    counts = np.array(report["class_counts"])
    assert chance["accuracy"] == pytest.approx(((counts / counts.sum()) ** 2).sum())
    assert chance["macro_f1"] == pytest.approx(1 / 3)
    assert probes[analysis.KINEMATICS]["accuracy_ci95"][0] > chance["accuracy_ci95"][1]
    m = np.array(probes[analysis.KINEMATICS]["confusion"])
    assert m.sum() == 80 and (m.sum(1) == counts).all()


def test_styles_independent_of_everything_give_chance():
    data = world(recoverable=False)
    report = analysis.probe_report(table_of(data, SpeedStub(), learned=True), folds=5, n_boot=200, seed=0)
    chance = report["probes"][analysis.CHANCE]
    for name in (analysis.KINEMATICS, analysis.GRAPH, analysis.LEARNED, analysis.COMBINED):
        r = report["probes"][name]
        assert r["macro_f1"] < 0.5, name
        # no better than always answering the majority class, and within the interval of guessing
        assert r["accuracy"] <= report["majority_accuracy"] + 0.05, name
        assert r["macro_f1"] <= chance["macro_f1_ci95"][1] + 0.1, name


def test_accuracy_and_macro_f1_by_hand():
    y = np.array([0, 0, 0, 1, 1, 2])
    pred = np.array([0, 0, 1, 1, 2, 2])
    acc, f1 = analysis.accuracy_f1(y, pred, 3)
    assert acc == pytest.approx(4 / 6)
    # class 0: tp 2, fp 0, fn 1 -> 0.8; class 1: tp 1, fp 1, fn 1 -> 0.5; class 2: tp 1, fp 1, fn 0 -> 2/3
    assert f1 == pytest.approx((0.8 + 0.5 + 2 / 3) / 3)
    assert analysis.confusion(y, pred, 3).tolist() == [[2, 1, 0], [0, 1, 1], [0, 0, 1]]


def test_softmax_fit_minimises_its_stated_objective():
    from scipy.special import log_softmax

    rng = np.random.default_rng(1)
    X = rng.normal(size=(120, 3))
    y = np.argmax(X @ rng.normal(size=(3, 3)) + rng.normal(scale=0.5, size=(120, 3)), 1)
    W = analysis.fit_softmax(X, y, 3, C=1.0)

    def objective(W):                      # written out again: summed cross-entropy + |weights|^2 / 2
        logp = log_softmax(np.c_[X, np.ones(len(X))] @ W, axis=1)
        return -logp[np.arange(len(y)), y].sum() + 0.5 * (W[:-1] ** 2).sum()

    best = objective(W)
    for _ in range(50):
        assert objective(W + 1e-3 * rng.normal(size=W.shape)) >= best - 1e-9
    assert (analysis.predict_softmax(W, X) == y).mean() > 0.7


def test_folds_stratified_and_by_vehicle():
    y = np.array([0] * 10 + [1] * 20 + [2] * 5)
    fold = analysis.stratified_folds(y, 5, seed=3)
    for f in range(5):
        assert np.bincount(y[fold == f], minlength=3).tolist() == [2, 4, 1]


def test_dataset_without_styles_is_refused():
    from benchmark.errors import BenchError

    data = world(recoverable=True)
    data.meta = {}
    with pytest.raises(BenchError, match="no driver styles"):
        analysis.driver_styles(data)


def test_cli_dispatches_registered_analyses(capsys):
    from benchmark.cli import main

    assert main(["analyze", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown analysis 'nope'; valid analyses: " in err and "behaviour" in err and err.count("\n") == 1
    with pytest.raises(SystemExit) as done:
        main(["analyze", "behaviour", "--help"])
    assert done.value.code == 0
    assert "--no-learned" in capsys.readouterr().out


@pytest.mark.parametrize("model", ["cslstm", "bat-nobehavior"])
def test_a_model_without_a_learned_behaviour_vector_is_refused_before_any_work(model, tmp_path, capsys,
                                                                               monkeypatch):
    """Without --no-learned the probe needs the model's learned vector: a model without one used to be
    trained (bat-nobehavior, then failing) or probed without it; now one line before the data is made."""
    from benchmark import runner
    from benchmark.cli import main

    monkeypatch.setattr(runner, "prepare_run", lambda *a, **k: pytest.fail("data prepared before the check"))
    assert main(["analyze", "behaviour", "--model", model, "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--model {model}: has no learned behaviour vector" in err and "--no-learned" in err
    assert not (tmp_path / "out").exists()
