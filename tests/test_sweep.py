"""`bench sweep`: grid expansion, the local and Ray executors against serial `bench run` calls,
failing cells, reruns and a driver killed mid-sweep."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchmark.cli import main
from benchmark.errors import BenchError
from benchmark.sweep import Cell, Sweep, expand, parse_seeds, read_sweep_file, run_sweep

ROOT = Path(__file__).resolve().parent.parent
IMM = {"immkf.max_evals": "3", "immkf.fit_samples": "50"}        # a cheap IMM-KF fit
METRIC_KEYS = ("config_key", "splits", "per_vehicle", "samples", "horizons_s", "protocol", "model_options")


def grid_args(data_dir, out, models="cv,immkf", seeds="0,1"):
    args = ["--models", models, "--datasets", "ngsim", "--data-dir", str(data_dir), "--seeds", seeds,
            "--out", str(out), "--bootstrap", "20", "--no-progress"]
    for key, value in IMM.items() if "immkf" in models else ():
        args += ["--set", f"{key}={value}"]
    return args


def serial_runs(data_dir, out, cells):
    """`bench run` once per cell, as a shell loop would."""
    for model, seed in cells:
        sets = [a for k, v in IMM.items() if k.startswith(model + ".") for a in ("--set", f"{k}={v}")]
        assert main(["run", "--models", model, "--dataset", "ngsim", "--data-dir", str(data_dir), "--seed",
                     str(seed), "--out", str(out), "--bootstrap", "20", "--no-progress"] + sets) == 0


def assert_same_results(a: Path, b: Path):
    names = sorted(p.name for p in a.glob("*.json"))
    assert names and names == sorted(p.name for p in b.glob("*.json"))
    for name in names:
        ra, rb = json.loads((a / name).read_text()), json.loads((b / name).read_text())
        for key in METRIC_KEYS:
            assert json.dumps(ra[key], sort_keys=True) == json.dumps(rb[key], sort_keys=True), (name, key)
        preds_a, preds_b = a / ra["predictions"], b / rb["predictions"]
        arrays = sorted(p.name for p in preds_a.glob("*.npy"))
        assert arrays == sorted(p.name for p in preds_b.glob("*.npy"))
        for array in arrays:
            assert (preds_a / array).read_bytes() == (preds_b / array).read_bytes(), (name, array)


FOUR = [("cv", 0), ("cv", 1), ("immkf", 0), ("immkf", 1)]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """Serial results of the four cells, computed once for the executor tests."""
    from tests.ngsim_fixture import standard_fixture

    base = tmp_path_factory.mktemp("serial")
    (base / "ngsim").mkdir()
    standard_fixture(base / "ngsim")
    before = os.environ.get("BENCH_CACHE")
    os.environ["BENCH_CACHE"] = str(base / "cache")
    try:
        serial_runs(base / "ngsim", base / "runs", FOUR)
    finally:
        os.environ.pop("BENCH_CACHE") if before is None else os.environ.__setitem__("BENCH_CACHE", before)
    return base


def test_seeds_and_grid_expansion():
    assert parse_seeds("0-4") == [0, 1, 2, 3, 4] and parse_seeds("0,2") == [0, 2] and parse_seeds([3]) == [3]
    for bad in ("-1", "x", "3-1", ""):
        with pytest.raises(BenchError, match="--seeds"):
            parse_seeds(bad)
    cells = expand({"models": "cv,immkf", "datasets": "ngsim", "seeds": "0-1", "set": {"immkf.max_evals": "3"},
                    "set_grid": {"horizon": ["point", "window"]}})
    assert len(cells) == 8
    assert {c.sets for c in cells if c.model == "cv"} == {(("horizon", "point"),), (("horizon", "window"),)}
    assert all(("immkf.max_evals", "3") in c.sets for c in cells if c.model == "immkf")
    with pytest.raises(BenchError, match="no model of this grid is named 'bat'"):
        expand({"models": "cv", "set": {"bat.epochs": "1"}})
    with pytest.raises(BenchError, match="only with one dataset"):
        expand({"models": "cv", "datasets": "ngsim,highd", "data_dir": "x"})


def test_sweep_file_grids_and_errors(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('dataset = "ngsim"\nprofile = "quick"\nout = "o"\n'
                    '[[grid]]\nmodels = ["cv"]\nseeds = [0]\n[[grid]]\nmodels = ["immkf"]\nseeds = "0-2"\n')
    cells, settings = read_sweep_file(path)
    assert [(c.model, c.seed) for c in cells] == [("cv", 0), ("immkf", 0), ("immkf", 1), ("immkf", 2)]
    assert settings == {"out": "o"}
    path.write_text('modles = ["cv"]\n')
    with pytest.raises(BenchError, match="unknown key"):
        read_sweep_file(path)
    path.write_text('models = [\n')
    with pytest.raises(BenchError, match="not valid TOML"):
        read_sweep_file(path)


def test_committed_converge_sweep_file_reads():
    cells, settings = read_sweep_file(ROOT / "leaderboards" / "sweeps" / "converge.toml")
    got = sorted((c.model, c.seed) for c in cells)
    assert got == sorted([(m, 0) for m in ("cv", "immkf", "immkf-road", "idm", "newell", "slstm", "cslstm-m")]
                         + [(m, s) for m in ("cslstm", "bat") for s in (0, 1, 2)])
    assert {(c.dataset, c.protocol, c.profile) for c in cells} == {("sim-us101", "deo2018", "converge")}
    assert settings["out"] == "leaderboards/runs"


def test_committed_ablation_sweep_file_leaves_the_full_bat_to_the_headline():
    cells, settings = read_sweep_file(ROOT / "leaderboards" / "sweeps" / "converge-ablations.toml")
    got = sorted((c.model, c.sets) for c in cells)
    assert got == sorted([(m, ()) for m in ("bat-cartesian", "bat-nobehavior", "bat-nointeraction", "bat-nopriority")]
                         + [("bat", (("bat.radius_ft", r),)) for r in ("0", "50")])
    assert {(c.dataset, c.protocol, c.profile, c.seed) for c in cells} == {("sim-us101", "deo2018", "converge", 0)}
    assert settings["out"] == "leaderboards/runs"


SEED_SWEEPS = {   # file -> its cells (model, sets, seed): seeds 1 and 2 of rows the headline sweep ran once
    "converge-ablations-seeds.toml": [(m, (), s) for m in ("bat-cartesian", "bat-nobehavior", "bat-nopriority")
                                      for s in (1, 2)],
    "converge-threshold-seeds.toml": [("bat", (("bat.radius_ft", r),), s) for r in ("0", "50") for s in (1, 2)],
    "converge-baselines-seeds.toml": [(m, (), s) for m in ("cslstm-m", "slstm") for s in (1, 2)],
}


@pytest.mark.parametrize("name", sorted(SEED_SWEEPS))
def test_committed_seed_sweep_files_add_seeds_1_and_2(name):
    cells, settings = read_sweep_file(ROOT / "leaderboards" / "sweeps" / name)
    assert sorted((c.model, c.sets, c.seed) for c in cells) == sorted(SEED_SWEEPS[name])
    assert {(c.dataset, c.protocol, c.profile) for c in cells} == {("sim-us101", "deo2018", "converge")}
    assert settings["out"] == "leaderboards/runs"


def test_committed_baseline_seed_sweep_starts_its_two_longest_cells_first():
    cells, _ = read_sweep_file(ROOT / "leaderboards" / "sweeps" / "converge-baselines-seeds.toml")
    assert [c.model for c in cells[:2]] == ["cslstm-m", "cslstm-m"]


def test_local_two_workers_equal_serial_runs_and_rerun_skips(serial, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep"] + grid_args(serial / "ngsim", out) + ["--workers", "2"]) == 0
    printed = capsys.readouterr().out
    assert "4 to run" in printed and "[4 done, 0 running, 0 failed, 0 waiting]" in printed
    assert_same_results(out, serial / "runs")
    assert len(list((out / "logs").glob("*.log"))) == 4
    stamps = {p.name: p.stat().st_mtime_ns for p in out.glob("*.json")}
    assert main(["sweep"] + grid_args(serial / "ngsim", out) + ["--workers", "2"]) == 0
    assert "4 already done, 0 to run" in capsys.readouterr().out
    assert stamps == {p.name: p.stat().st_mtime_ns for p in out.glob("*.json")}
    assert main(["sweep"] + grid_args(serial / "ngsim", out, seeds="0-2") + ["--dry-run"]) == 0
    listing = capsys.readouterr().out
    assert listing.count(": done") == 4 and listing.count(": to run") == 2
    assert "6 cells: 4 done, 2 to run" in listing and "est. " in listing and "(2 previous runs)" in listing


def test_failing_cell_is_reported_and_others_finish(ngsim_dir, tmp_path, capsys):
    out = tmp_path / "runs"
    blocked = out / "ngsim__cv__deo2018__quick__seed1.json"
    blocked.mkdir(parents=True)                 # a directory where cv seed 1 must write its result
    (blocked / "keep").write_text("")
    cells = [Cell("cv", "ngsim", 0, data_dir=str(ngsim_dir)), Cell("cv", "ngsim", 1, data_dir=str(ngsim_dir)),
             Cell("immkf", "ngsim", 0, tuple(sorted(IMM.items())), data_dir=str(ngsim_dir))]
    with pytest.raises(BenchError) as info:
        run_sweep(Sweep(cells=cells, out=out, n_boot=10, workers=2), progress=False)
    assert info.value.exit_code == 1 and "1 of 3 cells failed" in str(info.value)
    err = capsys.readouterr().err
    (line,) = [x for x in err.splitlines() if x.startswith("sweep: FAILED")]
    assert line.startswith("sweep: FAILED cv on ngsim, seed 1: ") and "(log: " in line
    finished = sorted(json.loads(p.read_text())["model"] + str(json.loads(p.read_text())["seed"])
                      for p in out.glob("*.json") if p.is_file())
    assert finished == ["cv0", "immkf0"]
    assert "== failed" in next((out / "logs").glob("*cv*seed1.log")).read_text()


def test_bench_run_jobs_equals_serial_runs(serial, tmp_path, capsys):
    """`bench run --jobs 2` runs its models as sweep cells: the same files as one `bench run` per model."""
    out = tmp_path / "jobs"
    sets = [a for k, v in IMM.items() for a in ("--set", f"{k}={v}")]
    common = ["--dataset", "ngsim", "--data-dir", str(serial / "ngsim"), "--out", str(out), "--bootstrap", "20",
              "--no-progress"] + sets
    for seed in (0, 1):
        assert main(["run", "--models", "cv,immkf", "--seed", str(seed), "--jobs", "2"] + common) == 0
    printed = capsys.readouterr().out
    assert "running 2 models in 2 worker processes" in printed and "| cv" in printed
    assert_same_results(out, serial / "runs")
    assert main(["run", "--models", "cv,immkf", "--jobs", "0"] + common) == 2
    assert "--jobs 0: expected 1 or more" in capsys.readouterr().err
    assert main(["run", "--models", "cv,immkf", "--jobs", "2", "--force"] + common) == 2
    assert "not with --force" in capsys.readouterr().err
    missing = common[:2] + ["--data-dir", str(tmp_path / "missing")] + common[4:]
    assert main(["run", "--models", "cv,immkf", "--jobs", "2"] + missing) == 2
    printed = capsys.readouterr()
    assert "missing: no such directory" in printed.err and "running" not in printed.out   # fails before announcing


def test_ray_local_cluster_equals_serial_runs(serial, tmp_path, capsys):
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'bat-bench[ray]')")
    try:
        path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"BENCH_CACHE": os.environ["BENCH_CACHE"], "PYTHONPATH": path}})
    except Exception as exc:                                    # no shared memory, sandboxed sockets...
        pytest.skip(f"Ray cannot start a local cluster on this machine: {exc}")
    try:
        out = tmp_path / "sweep"
        args = ["sweep"] + grid_args(serial / "ngsim", out) + ["--executor", "ray"]
        code = main(args)
        if code != 0 and "raylet died" in capsys.readouterr().err:
            # Ray's local node process crashed under a loaded machine (infrastructure, not a cell's
            # error): rerunning the same sweep is its documented recovery, and must finish the grid
            ray.shutdown()
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"BENCH_CACHE": os.environ["BENCH_CACHE"], "PYTHONPATH": path}})
            code = main(args)
        assert code == 0
        assert "0 running, 0 failed" in capsys.readouterr().out
    finally:
        ray.shutdown()
    assert_same_results(out, serial / "runs")
    assert len(list((out / "logs").glob("*.log"))) == 4


def test_ray_missing_names_the_extra(ngsim_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)                # as if not installed
    assert main(["sweep"] + grid_args(ngsim_dir, tmp_path / "o", models="cv") + ["--executor", "ray"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'bat-bench[ray]'" in err


def test_killed_driver_then_rerun_completes_the_grid(serial, tmp_path, capsys):
    out = tmp_path / "sweep"
    args = [sys.executable, "-m", "benchmark.cli", "sweep"] + grid_args(serial / "ngsim", out) + ["--workers", "1"]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    driver = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not list(out.glob("*.json")) and time.monotonic() < deadline and driver.poll() is None:
            time.sleep(0.05)
    finally:
        os.killpg(driver.pid, signal.SIGKILL)                   # the driver and its workers
        driver.wait()
    finished = len(list(out.glob("*.json")))
    assert 1 <= finished < 4, "the driver was to be killed mid-sweep"
    assert main(["sweep"] + grid_args(serial / "ngsim", out) + ["--workers", "1"]) == 0
    assert f"{finished} already done, {4 - finished} to run" in capsys.readouterr().out
    assert_same_results(out, serial / "runs")
    np.testing.assert_equal(len(list(out.glob("*.preds"))), 4)


def test_a_stored_result_that_no_longer_counts_is_said_to_be_replaced(serial, tmp_path, capsys, monkeypatch):
    """A result file of another world (e.g. another SUMO release simulates other traffic) or of
    other code is not silently overwritten: the dry run and the sweep say why it will be replaced."""
    import shutil

    out = tmp_path / "runs"
    shutil.copytree(serial / "runs", out)
    other_data = out / "ngsim__cv__deo2018__quick__seed0.json"
    other_code = out / "ngsim__cv__deo2018__quick__seed1.json"
    fingerprint = json.loads(other_data.read_text())["data_fingerprint"]
    for path, changes in ((other_data, {"data_fingerprint": "75d893d904a614f6deea"}), (other_code, {})):
        result = json.loads(path.read_text())
        result.update(changes, config_key="0" * 16)
        path.write_text(json.dumps(result))
    monkeypatch.setenv("BENCH_CACHE", str(serial / "cache"))
    assert main(["sweep"] + grid_args(serial / "ngsim", out, models="cv") + ["--dry-run"]) == 0
    listing = capsys.readouterr().out
    assert (f"seed0.json: to run; replaces a result made from other data (fingerprint 75d893d9, this data "
            f"{fingerprint[:8]})") in listing
    assert "seed1.json: to run; replaces a result of the same data made by other code or options" in listing
    assert main(["sweep"] + grid_args(serial / "ngsim", out, models="cv")) == 0
    printed = capsys.readouterr().out
    assert f"sweep: {other_data}: replaces a result made from other data" in printed
    assert json.loads(other_data.read_text())["data_fingerprint"] == fingerprint


@pytest.mark.parametrize("model, setting, says", [
    ("cv", "cv.nosuch=1", "model 'cv': unknown option 'nosuch'"),       # a model without a trainer
    ("cv", "minutes=abc", "sim-us101: --set minutes=abc: expected a number"),
    ("idm", "idm.desired_gap=banana", "option desired_gap=banana: expected one of fitted, current"),
    ("cv", "num_lat=0", "num_lat"),
])
def test_sweep_refuses_what_bench_run_refuses_before_any_work(model, setting, says, tmp_path, capsys,
                                                               monkeypatch):
    """A bad setting fails a sweep (dry run or not) with the line `bench run` gives, exit 2, before
    the world is simulated or an index is built."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("BENCH_CACHE", str(cache))
    common = ["--models", model, "--set", setting, "--out", str(tmp_path / "out"), "--no-progress"]
    assert main(["run"] + common) == 2
    refused = capsys.readouterr().err.strip().removeprefix("bench: error: ")
    assert says in refused
    for extra in (["--dry-run"], []):
        assert main(["sweep"] + common + extra) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.endswith(refused), (extra, err)
    assert not any(cache.rglob("*.npy")) and not (cache / "sim-us101").exists()


@pytest.mark.parametrize("model", ["cv", "cslstm"])
def test_sweep_file_with_an_unknown_profile_is_one_line_before_any_work(model, tmp_path, capsys, monkeypatch):
    """`bench run` refuses an unknown profile in argparse; a sweep file (or the runner's API) gets it
    from `validate`, for a model with a trainer and for one without."""
    assert_sweep_file_refused(f'[[grid]]\nmodels = ["{model}"]\nprofile = "nosuch"\n',
                              "--profile nosuch: expected one of quick, paper, converge", tmp_path, capsys, monkeypatch)


def assert_sweep_file_refused(body: str, says: str, tmp_path, capsys, monkeypatch):
    """A sweep file of `body` (after its `out` line) is refused by a dry run and by a run in one line
    ending with `says`, exit 2, before the world is simulated or anything is written."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("BENCH_CACHE", str(cache))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'out = "{tmp_path / "out"}"\n{body}')
    for extra in (["--dry-run"], []):
        assert main(["sweep", str(sweep_file), "--no-progress"] + extra) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and err.endswith(says), err
    assert not (cache / "sim-us101").exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize("line, says", [
    ('bootstrap = "abc"', "bootstrap = 'abc': expected an integer"),
    ("bootstrap = 2.5", "bootstrap = 2.5: expected an integer"),      # not truncated to 2
    ("workers = 1.5", "workers = 1.5: expected an integer"),
    ('cpus_per_cell = "2"', "cpus_per_cell = '2': expected an integer"),
    ("cpus_per_cell = 0", "--cpus-per-cell 0: expected 1 or more"),     # was taken as the default
    ("bootstrap = -1", "--bootstrap -1: expected an integer >= 0"),
])
def test_sweep_file_with_a_bad_count_is_one_line_before_any_work(line, says, tmp_path, capsys, monkeypatch):
    assert_sweep_file_refused(f'{line}\n[[grid]]\nmodels = ["cv"]\n', says, tmp_path, capsys, monkeypatch)


def test_a_set_grid_without_values_is_refused_not_dropped(tmp_path, capsys, monkeypatch):
    """`set_grid = {horizon = []}` is a product with no cell; it used to run the grid without the setting."""
    assert_sweep_file_refused('[[grid]]\nmodels = ["cv"]\nset_grid = {horizon = []}\n',
                              "set_grid horizon = []: no value (give one or more)", tmp_path, capsys, monkeypatch)


def test_transfer_cells_equal_bench_run_with_a_training_dataset(serial, tmp_path, capsys):
    """Cells trained on one dataset and scored on another write exactly what `bench run
    --train-dataset` writes, and a rerun skips them."""
    pytest.importorskip("commonroad")
    from tests.commonroad_fixture import write_scene

    cr = tmp_path / "cr"
    cr.mkdir()
    write_scene(cr)
    transfer = ["--train-dataset", "ngsim", "--train-data-dir", str(serial / "ngsim"), "--data-dir", str(cr)]
    os.environ["BENCH_CACHE"] = str(serial / "cache")
    try:
        for seed in (0, 1):
            assert main(["run", "--models", "cv", "--dataset", "commonroad", "--seed", str(seed), "--out",
                         str(tmp_path / "serial"), "--bootstrap", "20", "--no-progress", *transfer]) == 0
        args = ["sweep", "--models", "cv", "--datasets", "commonroad", "--seeds", "0,1", "--out",
                str(tmp_path / "swept"), "--bootstrap", "20", "--no-progress", *transfer]
        capsys.readouterr()
        assert main(args + ["--dry-run"]) == 0
        dry = capsys.readouterr().out
        assert "cv trained on ngsim on commonroad, seed 1" in dry and "2 to run" in dry
        assert "commonroad__cv__trained-on-ngsim__deo2018__quick__seed1.json" in dry
        assert main(args) == 0
        assert_same_results(tmp_path / "serial", tmp_path / "swept")
        capsys.readouterr()
        assert main(args + ["--dry-run"]) == 0
        assert "2 done, 0 to run" in capsys.readouterr().out
    finally:
        os.environ.pop("BENCH_CACHE")


def test_a_transfer_cell_looks_for_the_training_checkpoint_of_the_plain_run(serial, tmp_path, monkeypatch):
    """The checkpoint a transfer cell would resume is the plain training cell's (one training serves
    both), so the dry run reports that training's progress."""
    pytest.importorskip("commonroad")
    import benchmark.checkpoints
    from benchmark.sweep import plan
    from tests.commonroad_fixture import write_scene

    cr = tmp_path / "cr"
    cr.mkdir()
    write_scene(cr)
    monkeypatch.setenv("BENCH_CACHE", str(serial / "cache"))
    looked_in = []
    monkeypatch.setattr(benchmark.checkpoints, "saved_progress", lambda d: looked_in.append(Path(d).name))
    plain = Cell(model="cslstm", dataset="ngsim", data_dir=str(serial / "ngsim"))
    cross = Cell(model="cslstm", dataset="commonroad", data_dir=str(cr), train_dataset="ngsim",
                 train_data_dir=str(serial / "ngsim"))
    plans = plan(Sweep(cells=[plain, cross], out=tmp_path / "out"))
    assert plans[1].key != plans[0].key
    assert looked_in == [f"cslstm-{plans[0].key}"] * 2


def test_train_settings_of_a_sweep_need_a_training_dataset():
    with pytest.raises(BenchError, match="need train_dataset"):
        expand({"models": "cv", "train_set": {"noise": "none"}})


def test_committed_transfer_sweep_scores_converged_networks_on_the_real_scenes():
    cells, settings = read_sweep_file(ROOT / "leaderboards" / "sweeps" / "converge-transfer.toml")
    assert {(c.train_dataset, c.dataset, c.protocol, c.profile) for c in cells} == \
        {("sim-us101", "commonroad", "deo2018", "converge")}
    got = {(c.model, c.seed) for c in cells if not c.sets}
    assert {(m, s) for m in ("bat", "cslstm", "cslstm-m", "slstm") for s in (0, 1, 2)} <= got
    assert settings["out"] == "leaderboards/runs"


@pytest.mark.parametrize("flags, says", [
    (["--address", "auto"], "--address auto: a setting of the Ray executor (--executor ray)"),
    (["--cpus-per-cell", "2"], "--cpus-per-cell 2: a setting of the Ray executor (--executor ray)"),
    (["--cache-dir", "FILE"], "--cache-dir FILE: exists and is not a directory"),
    (["--logs", "FILE"], "--logs FILE: exists and is not a directory"),
])
def test_sweep_flag_that_would_not_be_used_is_one_line_before_any_work(flags, says, tmp_path, capsys, monkeypatch):
    """Given with the local executor, a Ray flag would be dropped; a cache or log folder that is a
    file would fail only once the cells ran."""
    cache, a_file = tmp_path / "cache", tmp_path / "notes.txt"
    a_file.write_text("x")
    monkeypatch.setenv("BENCH_CACHE", str(cache))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'out = "{tmp_path / "out"}"\n[[grid]]\nmodels = ["cv"]\n')
    flags = [str(a_file) if f == "FILE" else f for f in flags]
    for extra in (["--dry-run"], []):
        assert main(["sweep", str(sweep_file), "--no-progress", *flags, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and says.replace("FILE", str(a_file)) in err, err
    assert not (cache / "sim-us101").exists() and not (tmp_path / "out").exists()


def test_a_sweep_file_may_hold_ray_settings_for_its_ray_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache"))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'out = "{tmp_path / "out"}"\ncpus_per_cell = 2\n[[grid]]\nmodels = ["cv"]\n')
    assert main(["sweep", str(sweep_file), "--dry-run", "--no-progress"]) == 0
    assert "1. cv on sim-us101, seed 0" in capsys.readouterr().out


@pytest.mark.parametrize("line, says", [
    ('models = ["cv", "cv"]', "models cv,cv: cv is named twice"),
    ('models = ["cv"]\ndatasets = "ngsim,ngsim"', "datasets ngsim,ngsim: ngsim is named twice"),
])
def test_a_name_given_twice_in_a_grid_is_refused_as_bench_run_refuses_it(line, says, tmp_path, capsys, monkeypatch):
    assert_sweep_file_refused(f"[[grid]]\n{line}\n", says, tmp_path, capsys, monkeypatch)


def test_a_sweeps_cache_dir_stands_in_for_an_unusable_bench_cache(tmp_path, capsys, monkeypatch):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    monkeypatch.setenv("BENCH_CACHE", str(a_file))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'out = "{tmp_path / "out"}"\n[[grid]]\nmodels = ["cv"]\n')
    assert main(["sweep", str(sweep_file), "--dry-run", "--no-progress"]) == 2
    assert "(set by BENCH_CACHE)" in capsys.readouterr().err
    assert main(["sweep", str(sweep_file), "--dry-run", "--no-progress", "--cache-dir", str(tmp_path / "c")]) == 0
    assert "1. cv on sim-us101, seed 0" in capsys.readouterr().out
