"""End to end: `bench run` on the hand-made NGSIM fixture, results JSON, leaderboard, list."""

import json

import pytest

from benchmark.cli import main


def test_run_writes_results_and_tables(ngsim_dir, tmp_path, capsys):
    out = tmp_path / "runs"
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
                 "--out", str(out), "--no-progress", "--bootstrap", "20"]) == 0
    printed = capsys.readouterr().out
    assert "RMSE per horizon (overall)" in printed and "protocol deo2018" in printed
    (path,) = out.glob("*.json")
    result = json.loads(path.read_text())
    assert result["model"] == "cv" and result["dataset"] == "ngsim"
    assert result["protocol"]["name"] == "deo2018" and result["protocol"]["grid_cells"] == 13
    assert result["horizons_s"] == [1.0, 2.0, 3.0, 4.0, 5.0]
    overall = result["splits"]["overall"]
    assert overall["n"] == [(120 - 10 * h) + (170 - 10 * h) for h in range(1, 6)]
    parts = [result["splits"][s]["n"] for s in ("keep", "merge", "left", "right")]
    assert [sum(col) for col in zip(*parts)] == overall["n"]          # the subsets partition
    assert result["splits"]["merge"]["n_samples"] == 50               # vehicle 11, rows 30..79
    for key in ("git_commit", "versions"):
        assert key in result["provenance"]
    assert result["train_seconds"] >= 0 and result["data_fingerprint"]

    board = tmp_path / "boards"
    assert main(["leaderboard", "--runs", str(out), "--out", str(board)]) == 0
    md = (board / "ngsim__deo2018__quick.md").read_text()
    assert "IMM-KF (reported)" in md and "| cv" in md and "N = 270, 250, 230, 210, 190" in md
    tex = (board / "ngsim__deo2018__quick.tex").read_text()
    assert r"\toprule" in tex and r"\caption{" in tex


def test_rerun_reuses_finished_results(ngsim_dir, tmp_path, capsys):
    args = ["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
            "--out", str(tmp_path / "r"), "--no-progress", "--bootstrap", "5"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 0
    assert "reusing" in capsys.readouterr().out


@pytest.mark.parametrize("args, message", [
    (["run", "--models", "nope", "--dataset", "ngsim"], "unknown model 'nope'; valid models:"),
    (["run", "--models", "cv", "--dataset", "nope"], "unknown dataset 'nope'; valid datasets:"),
    (["run", "--models", "cv", "--dataset", "ngsim", "--protocol", "nope"],
     "unknown protocol 'nope'; valid protocols: bat2024, deo2018, from-file"),
    (["run", "--models", "cv", "--dataset", "ngsim", "--set", "bogus=1"],
     "--set bogus: not a protocol field"),
])
def test_unknown_names_exit_2(args, message, capsys):
    assert main(args + ["--no-progress"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


@pytest.mark.parametrize("model, setting, message", [
    ("idm", "idm.leader=ca", "model 'idm': option leader=ca: expected one of cv, idm"),
    ("idm", "idm.fit_samples=0", "model 'idm': option fit_samples=0: expected an integer >= 1"),
    ("immkf-road", "immkf-road.fit_objective=nll", "option fit_objective=nll: expected one of combined, mixture"),
])
def test_bad_physics_option_exits_2_before_the_data_is_read(model, setting, message, tmp_path, capsys):
    missing = tmp_path / "no-such-data"             # reading it would fail with another message
    args = ["run", "--models", model, "--dataset", "ngsim", "--data-dir", str(missing), "--set", setting,
            "--out", str(tmp_path / "r"), "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_protocol_override_changes_name_and_cache(ngsim_dir, tmp_path, capsys):
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out",
                 str(tmp_path / "r"), "--no-progress", "--bootstrap", "5", "--set", "horizon=window"]) == 0
    (path,) = (tmp_path / "r").glob("*.json")
    assert json.loads(path.read_text())["protocol"]["name"] == "deo2018+horizon=window"


def test_list_protocols_prints_parameters(capsys):
    assert main(["list", "protocols"]) == 0
    out = capsys.readouterr().out
    assert "deo2018" in out and "grid_cell_m = 4.572" in out


def test_list_models_with_options_shows_every_declared_option(capsys):
    from benchmark import registry

    assert main(["list", "models", "--options"]) == 0
    out = capsys.readouterr().out
    blocks = {}
    for line in out.splitlines():
        if not line.startswith(" "):
            current = line.split()[0]
            blocks[current] = []
        else:
            blocks[current].append(line.strip())
    assert set(blocks) == set(registry.names("model"))
    for name, lines in blocks.items():
        declared = registry.load("model", name).declared_options()
        listed = [line.split()[0] for line in lines[1:]] if declared else []
        assert listed == list(declared or {}), name
    assert any(line.startswith("desired_gap") and "one of fitted, current" in line for line in blocks["idm"])
    assert blocks["idm"][0] == "options (--set idm.KEY=VALUE):"


def test_list_options_of_datasets_is_one_clear_error(capsys):
    assert main(["list", "datasets", "--options"]) == 2
    err = capsys.readouterr().err
    assert "--options lists the options of models only" in err and err.count("\n") == 1
