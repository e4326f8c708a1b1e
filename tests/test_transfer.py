"""Train on one dataset, test on another (`bench run --train-dataset`): two different hand-made
fixtures under one protocol, and the refusal of pairs one protocol cannot bridge."""

import json
from pathlib import Path

import pytest

from benchmark.cli import main
from tests.commonroad_fixture import scene_text, write_scene

pytest.importorskip("commonroad")
MODELS = "cv"


@pytest.fixture
def cr_dir(tmp_path):
    d = tmp_path / "cr"
    d.mkdir()
    write_scene(d)
    return d


def run(args, out):
    return main(["run", "--models", MODELS, *args, "--out", str(out), "--no-progress", "--bootstrap", "5"])


def results_of(out):
    return {p.name: json.loads(p.read_text()) for p in sorted(out.glob("*.json"))}


def test_train_on_ngsim_score_on_commonroad(ngsim_dir, cr_dir, tmp_path, capsys):
    native_a, native_b, cross = tmp_path / "a", tmp_path / "b", tmp_path / "ab"
    assert run(["--dataset", "ngsim", "--data-dir", str(ngsim_dir)], native_a) == 0
    assert run(["--dataset", "commonroad", "--data-dir", str(cr_dir)], native_b) == 0
    assert run(["--train-dataset", "ngsim", "--train-data-dir", str(ngsim_dir),
                "--dataset", "commonroad", "--data-dir", str(cr_dir)], cross) == 0
    printed = capsys.readouterr().out
    assert "cv [trained on ngsim]" in printed
    a, b, ab = (results_of(d) for d in (native_a, native_b, cross))
    assert set(ab) == {f"commonroad__{m}__trained-on-ngsim__deo2018__quick__seed0.json" for m in MODELS.split(",")}
    for model in MODELS.split(","):
        ra = a[f"ngsim__{model}__deo2018__quick__seed0.json"]
        rb = b[f"commonroad__{model}__deo2018__quick__seed0.json"]
        rab = ab[f"commonroad__{model}__trained-on-ngsim__deo2018__quick__seed0.json"]
        # both datasets and both fingerprints, and which split came from where
        assert rab["dataset"] == "commonroad" and rab["train_dataset"] == "ngsim"
        assert rab["data_fingerprint"] == rb["data_fingerprint"] != rab["train_data_fingerprint"]
        assert rab["train_data_fingerprint"] == ra["data_fingerprint"]
        assert rab["train_data_dir"] == str(ngsim_dir) and rab["data_dir"] == str(cr_dir)
        assert rab["samples"]["train"] == ra["samples"]["train"] and rab["samples"]["val"] == ra["samples"]["val"]
        assert rab["samples"]["test"] == rb["samples"]["test"]
        assert rab["splits"]["overall"]["n"] == rb["splits"]["overall"]["n"]
        assert rab["config_key"] not in (ra["config_key"], rb["config_key"])
        assert "train_dataset" not in ra and "train_dataset" not in rb
    # constant velocity's point forecast needs no training: the same RMSE on commonroad whichever data
    # it was fitted on
    cv_ab = ab["commonroad__cv__trained-on-ngsim__deo2018__quick__seed0.json"]["splits"]["overall"]
    cv_b = b["commonroad__cv__deo2018__quick__seed0.json"]["splits"]["overall"]
    assert cv_ab["rmse_m"] == pytest.approx(cv_b["rmse_m"], rel=1e-9)
    from benchmark.predictions import load_predictions

    p_ab = load_predictions(cross / "commonroad__cv__trained-on-ngsim__deo2018__quick__seed0.preds")
    p_b = load_predictions(native_b / "commonroad__cv__deo2018__quick__seed0.preds")
    p_a = load_predictions(native_a / "ngsim__cv__deo2018__quick__seed0.preds")
    assert (p_ab["ids"] == p_b["ids"]).all() and (p_ab["mu"] == p_b["mu"]).all()     # commonroad's test samples
    assert (p_ab["sigma"][0] == p_a["sigma"][0]).all()                               # the spread fitted on ngsim
    # a rerun reuses the transfer results
    assert run(["--train-dataset", "ngsim", "--train-data-dir", str(ngsim_dir),
                "--dataset", "commonroad", "--data-dir", str(cr_dir)], cross) == 0
    assert capsys.readouterr().out.count("reusing") == len(MODELS.split(","))

    # leaderboards: the transfer rows sit in commonroad's table labelled "trained on ngsim", and the
    # transfer table sets the three settings side by side
    runs = tmp_path / "all"
    runs.mkdir()
    for d in (native_a, native_b, cross):
        for p in d.glob("*.json"):
            (runs / p.name).write_text(p.read_text())
    boards = tmp_path / "boards"
    assert main(["leaderboard", "--runs", str(runs), "--out", str(boards)]) == 0
    md = (boards / "commonroad__deo2018__quick.md").read_text()
    assert "| cv [trained on ngsim]" in md and "| cv  " in md
    table = (boards / "ngsim_to_commonroad__deo2018__quick.md").read_text()
    for setting in ("| ngsim → ngsim ", "| ngsim → commonroad ", "| commonroad → commonroad ", "Kendall tau"):
        assert setting in table
    assert ab["commonroad__cv__trained-on-ngsim__deo2018__quick__seed0.json"]["train_data_fingerprint"] in table
    assert (boards / "ngsim_to_commonroad__deo2018__quick.tex").exists()


def test_same_data_is_a_plain_run(ngsim_dir, tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "--models", "cv", "--train-dataset", "ngsim", "--train-data-dir", str(ngsim_dir),
                 "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out", str(out), "--no-progress",
                 "--bootstrap", "5"]) == 0
    assert "a plain run" in capsys.readouterr().out
    (path,) = out.glob("*.json")
    assert path.name == "ngsim__cv__deo2018__quick__seed0.json"
    assert "train_dataset" not in json.loads(path.read_text())


def refused(args, capsys, monkeypatch):
    """The one-line error of a transfer run that must stop before any data is read."""
    import benchmark.runner

    def no_loading(*a, **k):
        raise AssertionError("data was loaded before the pair was refused")

    monkeypatch.setattr(benchmark.runner, "load_or_build", no_loading)
    assert main(["run", "--models", "cv", *args, "--out", "unused", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bench: error: ") and err.count("\n") == 1
    return err


def test_grid_protocol_on_round_is_refused_before_loading(ngsim_dir, tmp_path, capsys, monkeypatch):
    missing = tmp_path / "not-there"              # never looked at: the refusal comes first
    err = refused(["--train-dataset", "round", "--train-data-dir", str(missing),
                   "--dataset", "ngsim", "--data-dir", str(ngsim_dir)], capsys, monkeypatch)
    assert "protocol deo2018 needs lane ids" in err and "training dataset round has none" in err
    err = refused(["--train-dataset", "ngsim", "--train-data-dir", str(ngsim_dir),
                   "--dataset", "round", "--data-dir", str(missing)], capsys, monkeypatch)
    # the test dataset is checked against the protocol as in a plain run (its own one-line refusal)
    assert "dataset 'round' has no lanes" in err and "round2024" in err


def test_other_frame_rate_is_refused(ngsim_dir, tmp_path, capsys, monkeypatch):
    fast = tmp_path / "cr25"
    fast.mkdir()
    (fast / "USA_Test-1_1_T-1.xml").write_text(scene_text().replace('timeStepSize="0.1"', 'timeStepSize="0.04"'))
    err = refused(["--train-dataset", "ngsim", "--train-data-dir", str(ngsim_dir),
                   "--dataset", "commonroad", "--data-dir", str(fast)], capsys, monkeypatch)
    assert "test dataset commonroad runs at 25 Hz and protocol deo2018 at 10 Hz" in err


def test_from_file_protocol_needs_prewindowed_data(ngsim_dir, cr_dir, capsys, monkeypatch):
    err = refused(["--train-dataset", "ngsim", "--train-data-dir", str(ngsim_dir), "--dataset", "commonroad",
                   "--data-dir", str(cr_dir), "--protocol", "from-file"], capsys, monkeypatch)
    assert "takes splits and labels from pre-windowed files; ngsim is not pre-windowed" in err


@pytest.mark.parametrize("args, message", [
    (["--train-set", "noise=none"], "--train-set noise: not a ngsim option"),
    (["--set", "location=us-101"], "--set location: not a protocol field, a commonroad option"),
])
def test_options_go_to_their_dataset(args, message, ngsim_dir, cr_dir, capsys, monkeypatch):
    err = refused(["--train-dataset", "ngsim", "--train-data-dir", str(ngsim_dir), "--dataset", "commonroad",
                   "--data-dir", str(cr_dir), *args], capsys, monkeypatch)
    assert message in err


def test_train_options_need_a_train_dataset(ngsim_dir, capsys, monkeypatch):
    err = refused(["--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--train-set", "location=us-101"],
                  capsys, monkeypatch)
    assert "--train-set need --train-dataset" in err


COMMITTED = Path(__file__).resolve().parent.parent / "leaderboards" / "transfer"


@pytest.mark.skipif(not (COMMITTED / "runs").is_dir(), reason="no committed transfer results")
def test_committed_transfer_tables_rerender_byte_for_byte(tmp_path):
    from benchmark.leaderboard import write_leaderboards
    from benchmark.results import load_results

    results = load_results(COMMITTED / "runs")
    assert any(r.get("train_dataset") for r in results)
    for path in write_leaderboards(results, tmp_path):
        committed = COMMITTED / path.name
        assert committed.exists(), f"{committed.name} is not committed (bench leaderboard --runs "\
                                   "leaderboards/transfer/runs --out leaderboards/transfer)"
        assert committed.read_bytes() == path.read_bytes(), f"{committed.name} differs from a fresh render"


def made_result(model, seed, rmse, trained_on, scored_on, variant=""):
    """The fields of a stored result the transfer table reads, for a hand-made table."""
    result = {"model": model, "variant": variant, "seed": seed, "dataset": scored_on, "profile": "converge",
              "protocol": {"name": "deo2018", "error_frame": "cartesian", "horizon": "point", "mode": "predicted"},
              "horizons_s": [1.0, 5.0], "data_fingerprint": f"fp-{scored_on}",
              "splits": {"overall": {"rmse_m": rmse, "n": [10, 4]}}}
    if trained_on != scored_on:
        result.update(train_dataset=trained_on, train_data_fingerprint=f"fp-{trained_on}")
    return result


def test_transfer_table_averages_each_models_seeds_and_ranks_the_means():
    from benchmark.transfer import render_transfer, transfer_groups

    results = [made_result("bat", 0, [1.0, 4.0], "a", "a"), made_result("bat", 1, [2.0, 6.0], "a", "a"),
               made_result("cs", 0, [1.2, 4.5], "a", "a"),
               made_result("bat", 1, [3.0, 9.0], "a", "b"), made_result("bat", 2, [5.0, 7.0], "a", "b"),
               made_result("cs", 0, [3.5, 7.5], "a", "b"), made_result("cs", 0, [9.0, 9.0], "a", "b", "x=1")]
    (key, settings), = transfer_groups(results).items()
    assert key == ("a", "b", "deo2018", "converge")
    assert [r["seed"] for r in settings["AB"][("bat", "")]] == [1, 2]
    rows = {tuple(c.strip() for c in line.split("|")[1:4]): [c.strip() for c in line.split("|")[4:6]]
            for line in render_transfer(key, settings, "md").splitlines() if line.startswith("| a →")}
    # bat on a: (1 + 2) / 2 = 1.5 and (4 + 6) / 2 = 5.0, behind cs's single seed (cs [x=1] has no row on a)
    assert rows[("a → a", "bat", "2 (0–1)")] == ["1.50 (2)", "5.00 (2)"]
    assert rows[("a → a", "cs", "1 seed")] == ["**1.20 (1)**", "**4.50 (1)**"]
    assert rows[("a → a", "cs [x=1]", "–")] == ["–", "–"]
    # bat on b: (3 + 5) / 2 = 4.0 behind cs's 3.5 at 1 s, (9 + 7) / 2 = 8.0 behind its 7.5 at 5 s
    assert rows[("a → b", "bat", "2 (1–2)")] == ["4.00 (2)", "8.00 (2)"]
    assert rows[("a → b", "cs", "1 seed")] == ["**3.50 (1)**", "**7.50 (1)**"]
    assert rows[("a → b", "cs [x=1]", "1 seed")] == ["9.00 (3)", "9.00 (3)"]
