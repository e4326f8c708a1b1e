"""Every setting is validated before any work (issue 13, item 3), full disks and read-only
folders are one line and leave nothing behind (item 5)."""

import dataclasses
import os
import shutil
import subprocess

import numpy as np
import pytest

from baselines.cv import ConstantVelocity
from benchmark import runner
from benchmark.cli import main
from benchmark.contracts import ArraySampleSet, FitContext
from benchmark.errors import BenchError
from benchmark.options import Option, parse_options
from benchmark.protocol import FIELD_OPTIONS, PRESETS, Protocol, with_overrides
from benchmark.testing import synthetic_batch


def one_error_line(err):
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("bench: error: "), err
    return lines[0]


@pytest.fixture
def no_loading(monkeypatch):
    """Fail the test if the run gets as far as loading data or fitting a model."""
    def refuse(*args, **kwargs):
        raise AssertionError("data was loaded before the settings were checked")

    monkeypatch.setattr(runner, "load_or_build", refuse)
    monkeypatch.setattr(ConstantVelocity, "fit", lambda *a, **k: refuse())


BAD_SETTINGS = [
    (["--set", "horizon=banana"], "--set horizon=banana: expected one of point, window"),
    (["--set", "mode=banana"], "--set mode=banana: expected one of predicted, oracle, best-of-k"),
    (["--set", "error_frame=banana"], "--set error_frame=banana: expected one of cartesian, polar"),
    (["--set", "split_rule=banana"], "--set split_rule=banana: expected one of"),
    (["--set", "hist_frames=0"], "--set hist_frames=0: expected an integer >= 1"),
    (["--set", "hist_frames=1"], "must be >= downsample"),
    (["--set", "downsample=0"], "--set downsample=0: expected an integer >= 1"),
    (["--set", "horizon_steps=99"], "horizon_steps=99: expected increasing steps in 0..24"),
    (["--set", "horizon_steps=-1"], "horizon_steps=-1: expected increasing steps in 0..24"),
    (["--set", "horizon_steps=9,4"], "horizon_steps=9,4: expected increasing steps"),
    (["--set", "horizon_steps=a"], "--set horizon_steps=a: expected an integer"),
    (["--set", "num_lat=1"], "num_lat=1: every lateral rule gives 3 classes"),
    (["--set", "num_lon=3"], "num_lon=3: accel_ratio=0.0 gives 2 longitudinal classes"),
    (["--set", "brake_ratio=nan"], "--set brake_ratio=nan: expected a finite number"),
    (["--set", "brake_ratio=-1"], "--set brake_ratio=-1: expected a number > 0"),
    (["--set", "split_fractions=0.8,0.7"], "expected 0 <= train <= validation <= 1"),
    (["--set", "split_fractions=0.7,1.5"], "expected 0 <= train <= validation <= 1"),
    (["--set", "lane_collapse=us-101:x"], "lane 'x' of us-101: expected an integer"),
    (["--set", "grid_cell_m=inf"], "--set grid_cell_m=inf: expected a finite number"),
    (["--set", "lat_turn_deg=200"], "--set lat_turn_deg=200: expected a number > 0 and <= 180"),
    (["--set", "context_vehicles=some"], "--set context_vehicles=some: expected one of same-split, all"),
    (["--models", "immkf", "--set", "immkf.max_evals=-5"],
     "model 'immkf': option max_evals=-5: expected an integer >= 1"),
    (["--models", "immkf", "--set", "immkf.fit_objective=rmse"], "fit_objective=rmse: expected one of"),
    (["--set", "cv.foo=1"], "model 'cv': unknown option 'foo'; valid options: none"),
    (["--models", "cslstm", "--set", "cslstm.epochs=0"], "option epochs=0: expected an integer >= 1"),
    (["--models", "cslstm", "--set", "cslstm.scheduler=step"], "option scheduler=step: expected one of"),
    (["--models", "cslstm", "--set", "cslstm.hidden_scale=0"], "option hidden_scale=0: expected a number > 0"),
    (["--models", "cslstm", "--set", "cslstm.lr=fast"], "option lr=fast: expected a number"),
    (["--models", "bat", "--set", "bat.radius_ft=-1"], "option radius_ft=-1: expected a number >= 0"),
    (["--models", "bat", "--set", "bat.fusion_size=0"], "option fusion_size=0: expected an integer >= 1"),
    (["--seed", "-1"], "--seed -1: expected an integer in 0..4294967295"),
    (["--seed", str(2 ** 40)], "expected an integer in 0.."),
    (["--models", ","], "--models '': expected one or more comma-separated model names"),
    (["--models", "cv,cv"], "a model is named twice"),
    (["--train-fraction", "0"], "--train-fraction 0.0: expected a number in (0, 1]"),
    (["--train-fraction", "-0.5"], "--train-fraction -0.5: expected a number in (0, 1]"),
    (["--train-fraction", "nan"], "--train-fraction nan: expected a number in (0, 1]"),
    (["--train-fraction", "1.5"], "--train-fraction 1.5: expected a number in (0, 1]"),
    (["--bootstrap", "-1"], "--bootstrap -1: expected an integer >= 0"),
    (["--dataset", "round"], "dataset 'round' has no lanes, but protocol 'deo2018' uses lane-based rules"),
    (["--dataset", "ngsim-mat"], "ngsim-mat files bring their own splits"),
    (["--dataset", "sim-us101", "--set", "seed=-1"], "sim-us101: --set seed=-1: expected an integer >= 0"),
    (["--dataset", "sim-us101", "--set", "noise=loud"], "sim-us101: --set noise=loud: expected one of"),
    (["--train-dataset", "sim-us101", "--train-set", "minutes=-1"],
     "sim-us101: --train-set minutes=-1: expected a number > 0"),
]


@pytest.mark.parametrize("extra, message", BAD_SETTINGS, ids=[" ".join(e) for e, _ in BAD_SETTINGS])
def test_bad_setting_is_one_line_before_any_data_is_loaded(ngsim_dir, tmp_path, capsys, no_loading,
                                                           extra, message):
    args = ["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
            "--out", str(tmp_path / "runs"), "--no-progress"]
    # later flags win in argparse: the case's own --models / --dataset replace the defaults above
    assert main(args + extra) == 2
    line = one_error_line(capsys.readouterr().err)
    assert message in line
    assert not list((tmp_path / "runs").glob("*.json"))


def test_out_that_is_a_file(ngsim_dir, tmp_path, capsys, no_loading):
    target = tmp_path / "results.txt"
    target.write_text("x")
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
                 "--out", str(target), "--no-progress"]) == 2
    assert f"--out {target}: exists and is not a directory" in one_error_line(capsys.readouterr().err)


@pytest.fixture
def read_only_dir(tmp_path):
    """A folder nobody may write to: a read-only tmpfs mount (root ignores permission bits), or a
    folder with mode 0555 for an ordinary user."""
    folder = tmp_path / "ro"
    folder.mkdir()
    if os.geteuid() != 0:
        folder.chmod(0o555)
        yield folder
        folder.chmod(0o755)
        return
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(folder)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs: {done.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=False)


def test_read_only_out_is_one_line_before_loading(ngsim_dir, read_only_dir, capsys, no_loading):
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
                 "--out", str(read_only_dir / "runs"), "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"--out {read_only_dir / 'runs'}: not writable" in line


def test_too_small_train_fraction_is_refused_before_training(ngsim_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(ConstantVelocity, "fit", lambda *a, **k: pytest.fail("trained"))
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
                 "--out", str(tmp_path / "runs"), "--no-progress", "--train-fraction", "1e-6"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "--train-fraction 1e-06 keeps 0 of the" in line and "smallest usable fraction" in line


def test_cv_without_a_training_sample_reaching_a_step_is_one_line():
    protocol = Protocol()
    batch = synthetic_batch(8, protocol)
    batch.fut_mask[:, -3:] = False
    model = ConstantVelocity(FitContext(protocol, progress=False))
    with pytest.raises(BenchError, match="no training sample reaches future step 23 of 25"):
        model.fit(ArraySampleSet(batch), ArraySampleSet(batch))


# --- the parser itself ------------------------------------------------------------------------

def test_presets_are_valid_and_valid_overrides_pass():
    for protocol in PRESETS.values():
        assert protocol.validate() is protocol
    changed = with_overrides(PRESETS["deo2018"], {"horizon_steps": "4,9", "mode": "oracle", "brake_ratio": "0.7"})
    assert changed.horizon_steps == (4, 9) and changed.mode == "oracle" and changed.brake_ratio == 0.7


def test_every_scalar_protocol_field_is_checked_before_loading():
    # a field without an Option is checked only where the windowing reads it, after the data is loaded
    scalars = {f.name for f in dataclasses.fields(Protocol) if not isinstance(f.default, tuple)
               and f.default_factory is dataclasses.MISSING}
    assert scalars - set(FIELD_OPTIONS) == set()


def test_one_option_parser_types_ranges_and_none():
    declared = {"n": Option(int, low=1), "x": Option(float, low=0, above=True, high=2), "b": Option(bool),
                "s": Option(str, choices=("a", "b"), none=True)}
    assert parse_options("m", declared, {"n": "3", "x": "2", "b": "yes", "s": "none"}) == \
        {"n": 3, "x": 2.0, "b": True, "s": None}
    for given, message in [({"n": "0"}, "n=0: expected an integer >= 1"), ({"n": "1.5"}, "expected an integer"),
                           ({"x": "0"}, "expected a number > 0 and <= 2"), ({"x": "2.5"}, "<= 2"),
                           ({"b": "maybe"}, "expected true or false"), ({"s": "c"}, "expected one of a, b"),
                           ({"q": "1"}, "unknown option 'q'; valid options: b, n, s, x"),
                           ({"n": True}, "expected an integer")]:
        with pytest.raises(BenchError, match=message.replace("(", r"\(")):
            parse_options("m", declared, given)


# --- full disk (item 5) ---------------------------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs, or skip where it cannot be mounted."""
    folder = tmp_path / "small"
    folder.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=False)


def test_full_disk_is_one_line_and_leaves_nothing(ngsim_dir, small_disk, tmp_path, capsys):
    filler = small_disk / "filler"
    free = shutil.disk_usage(small_disk).free
    filler.write_bytes(b"\0" * max(0, free - 64 * 1024))       # 64 KiB left: less than the predictions
    out = small_disk / "runs"
    args = ["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out", str(out),
            "--no-progress", "--bootstrap", "5"]
    assert main(args) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "not enough free space for the predictions" in line and str(out) in line
    assert sorted(p.name for p in out.iterdir()) == []              # no result, no hidden partial folder
    filler.unlink()
    assert main(args) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["ngsim__cv__deo2018__quick__seed0.json", "ngsim__cv__deo2018__quick__seed0.preds"]


def test_write_error_midway_is_one_line_and_removes_the_partial_folder(ngsim_dir, tmp_path, capsys, monkeypatch):
    from benchmark import predictions

    def failing_append(self, values):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(predictions._ArrayFile, "append", failing_append)
    out = tmp_path / "runs"
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out", str(out),
                 "--no-progress", "--bootstrap", "5"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "cannot write the predictions (No space left on device)" in line
    assert list(out.iterdir()) == []


def test_stale_partial_predictions_of_a_killed_run_are_removed(ngsim_dir, tmp_path):
    out = tmp_path / "runs"
    out.mkdir()
    stale = out / ".ngsim__cv__deo2018__quick__seed0.preds.999999999-x1"     # no such process
    stale.mkdir()
    (stale / "mu.npy").write_bytes(b"\0" * 4096)
    alive = out / f".ngsim__cv__deo2018__quick__seed0.preds.{os.getppid()}-x2"  # a running process
    alive.mkdir()
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out", str(out),
                 "--no-progress", "--bootstrap", "5"]) == 0
    assert not stale.exists() and alive.exists()
    assert np.load(out / "ngsim__cv__deo2018__quick__seed0.preds" / "mu.npy").shape[0] > 0


def test_bat_perf_imports_without_networkx(monkeypatch):
    import importlib
    import sys

    monkeypatch.setitem(sys.modules, "networkx", None)        # import networkx -> ImportError
    monkeypatch.delitem(sys.modules, "bat.perf", raising=False)
    module = importlib.import_module("bat.perf")
    with pytest.raises(BenchError, match=r"pip install 'bat-bench\[dev\]'"):
        module._networkx()
    monkeypatch.delitem(sys.modules, "bat.perf")


BAD_DATA_COMMANDS = [
    (["stats", "--set", "speed=2"], "--set speed: not a ngsim option; valid options: location"),
    (["export", "--set", "speed=2"], "--set speed: not a protocol field, a ngsim option or MODEL.option"),
    (["export", "--set", "hist_frames=0"], "--set hist_frames=0: expected an integer >= 1"),
    (["export", "--set", "cv.lr=1"], "--set cv.lr: bench data export takes protocol fields and ngsim options"),
    (["export", "--out", "FILE"], "--out FILE: exists and is not a directory"),
    (["compare", "--out", "FILE"], "--out FILE: exists and is not a directory"),
]


@pytest.mark.parametrize("extra, message", BAD_DATA_COMMANDS, ids=[" ".join(e) for e, _ in BAD_DATA_COMMANDS])
def test_bad_data_command_setting_is_one_line_before_the_data_is_read(ngsim_dir, tmp_path, capsys, monkeypatch,
                                                                      extra, message):
    from benchmark.data.ngsim import NgsimAdapter

    def refuse(*args, **kwargs):
        raise AssertionError("the data was read before the settings were checked")

    monkeypatch.setattr(NgsimAdapter, "load", refuse)
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    command, rest = extra[0], [str(a_file) if v == "FILE" else v for v in extra[1:]]
    args = {"stats": ["data", "stats"],
            "export": ["data", "export", "--format", "cslstm-mat", "--out", str(tmp_path / "mat")],
            "compare": ["data", "compare", "--against", "ngsim", "--against-dir", str(ngsim_dir),
                        "--out", str(tmp_path / "cmp")]}[command]
    assert main(args + ["--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--no-progress"] + rest) == 2
    assert message.replace("FILE", str(a_file)) in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "mat").exists() and not (tmp_path / "cmp").exists()


OUT_FLAGS = {
    "leaderboard": ["leaderboard", "--runs", "RUNS", "--out", "FILE"],
    "audit": ["audit", "--runs", "RUNS", "--out", "FILE"],
    "plot": ["plot", "rmse", "--runs", "RUNS", "--out", "FILE"],
    "analyze folds": ["analyze", "folds", "--runs", "RUNS", "--out", "FILE"],
    "analyze behaviour": ["analyze", "behaviour", "--dataset", "ngsim", "--data-dir", "NGSIM", "--out", "FILE"],
    "reproduce": ["reproduce", "table3", "--dataset", "ngsim", "--data-dir", "NGSIM", "--out", "RUNS",
                  "--tables", "FILE"],
}


@pytest.mark.parametrize("command", sorted(OUT_FLAGS))
def test_an_output_folder_that_is_a_file_is_one_line_before_any_work(command, ngsim_dir, tmp_path, capsys,
                                                                    no_loading, monkeypatch):
    """Refused before any result is read or model trained: the results folder given is empty, so a
    command that read it first would answer with another line."""
    monkeypatch.setattr("benchmark.reproduce.run", lambda *a, **k: pytest.fail("a run started before --tables "
                                                                              "was checked"))
    a_file, runs = tmp_path / "notes.txt", tmp_path / "runs"
    a_file.write_text("x")
    runs.mkdir()
    places = {"FILE": a_file, "RUNS": runs, "NGSIM": ngsim_dir}
    assert main([str(places.get(v, v)) for v in OUT_FLAGS[command]]) == 2
    flag = "--tables" if command == "reproduce" else "--out"
    assert one_error_line(capsys.readouterr().err) == f"bench: error: {flag} {a_file}: exists and is not a directory"
    assert not any(runs.iterdir())


READER_MISUSES = [
    (["perf", "--only", ","], "--only ',': expected one or more perf groups"),
    (["perf", "--only", ""], "--only '': expected one or more perf groups"),
    (["leaderboard", "--runs", "RUNS", "--out", "OUT", "--reference", ","],
     "--reference ',': expected one or more model names"),
    (["plot", "heatmap", "--result", "MISSING", "--split", "keep", "--out", "OUT"],
     "bench plot heatmap: --split is read by rmse, threshold only"),
    (["plot", "attention", "--result", "MISSING", "--runs", "RUNS", "--out", "OUT"],
     "bench plot attention: --runs is read by curves, rmse, threshold only"),
    (["plot", "rmse", "--runs", "RUNS", "--sample", "3", "--out", "OUT"],
     "bench plot rmse: --sample is read by attention, heatmap only"),
    (["plot", "curves", "--runs", "RUNS", "--split", "keep", "--out", "OUT"],
     "bench plot curves: --split is read by rmse, threshold only"),
    (["plot", "threshold", "--runs", "RUNS", "--rule", "keep", "--out", "OUT"],
     "bench plot threshold: --rule is read by attention, heatmap only"),
    (["plot", "heatmap", "--result", "MISSING", "--rule", "bogus", "--out", "OUT"],
     "unknown sample rule 'bogus'; valid sample rules: any, keep, lane-change"),
    (["plot", "heatmap", "--result", "MISSING", "--sample", "-2", "--out", "OUT"],
     "--sample -2: expected a sample index >= 0"),
    (["plot", "heatmap", "--result", "MISSING", "--sample", "2", "--rule", "any", "--out", "OUT"],
     "--sample picks the sample, --rule picks one for you; give one of them"),
    (["leaderboard", "--runs", "FILE", "--out", "OUT"], "FILE: not a directory (expected stored results"),
    (["audit", "--runs", "FILE"], "FILE: not a directory (expected stored results"),
    (["plot", "rmse", "--runs", "FILE", "--out", "OUT"], "FILE: not a directory (expected stored results"),
    (["analyze", "folds", "--runs", "FILE", "--out", "OUT"], "FILE: not a directory (expected stored results"),
]


@pytest.mark.parametrize("args, message", READER_MISUSES, ids=[" ".join(a) for a, _ in READER_MISUSES])
def test_reading_command_misuse_is_one_line_before_anything_is_read(args, message, tmp_path, capsys):
    """RUNS holds one unreadable result and MISSING does not exist: a command that read either before
    checking its flags would answer with that file's error instead."""
    pytest.importorskip("matplotlib") if args[0] == "plot" else None
    runs, a_file = tmp_path / "runs", tmp_path / "notes.txt"
    runs.mkdir()
    (runs / "broken.json").write_text("{")
    a_file.write_text("x")
    places = {"RUNS": runs, "FILE": a_file, "MISSING": tmp_path / "missing.json", "OUT": tmp_path / "out"}
    assert main([str(places.get(v, v)) for v in args]) == 2
    assert message.replace("FILE", str(a_file)) in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "out").exists()


def test_a_bench_cache_that_is_a_file_is_one_line_before_loading(ngsim_dir, tmp_path, capsys, no_loading,
                                                                 monkeypatch):
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    monkeypatch.setenv("BENCH_CACHE", str(a_file))
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
                 "--out", str(tmp_path / "runs"), "--no-progress"]) == 2
    assert one_error_line(capsys.readouterr().err) == (f"bench: error: cache folder {a_file}: exists and is not "
                                                       "a directory (set by BENCH_CACHE)")
    assert not (tmp_path / "runs").exists()


def test_an_empty_bench_cache_is_the_default_folder_not_the_current_one(tmp_path, monkeypatch):
    from benchmark.cache import cache_root

    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("BENCH_CACHE", "")
    assert cache_root() == tmp_path / ".cache" / "bat-bench"
    monkeypatch.delenv("BENCH_CACHE")
    assert cache_root() == tmp_path / ".cache" / "bat-bench"


@pytest.mark.parametrize("device, cuda_devices, message", [
    ("cpu", 0, None), ("cuda", 2, None), ("cuda:1", 2, None),
    ("cuda:2", 2, "--device cuda:2: torch sees 2 CUDA device(s), cuda:0..cuda:1"),
    ("cuda:abc", 2, "--device cuda:abc: expected cpu or cuda[:N]"),
    ("cuda:", 2, "--device cuda:: expected cpu or cuda[:N]"),
    ("cudax", 2, "--device cudax: expected cpu or cuda[:N]"),
    ("CPU", 0, "--device CPU: expected cpu or cuda[:N]"),
    ("cuda:0", 0, "--device cuda:0: torch reports no CUDA device on this machine"),
])
def test_device_names_are_checked_before_torch_is_asked_for_them(device, cuda_devices, message, monkeypatch):
    import torch

    from benchmark.cli import check_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda_devices > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: cuda_devices)
    if message is None:
        check_device(device)
    else:
        with pytest.raises(BenchError) as caught:
            check_device(device)
        assert str(caught.value) == message


def test_a_bad_setting_of_the_default_run_reads_as_in_a_serial_run(ngsim_dir, tmp_path, capsys, no_loading):
    """The default run trains its models in worker processes, as the cells of a local sweep; a bad
    setting is still named as the flag the user gave, not as one of those cells."""
    assert main(["run", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--set", "horizon=banana",
                 "--out", str(tmp_path / "runs"), "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == "bench: error: --set horizon=banana: expected one of point, window"


def test_a_missing_directory_is_named_by_the_flag_that_gives_it(ngsim_dir, tmp_path, capsys, no_loading):
    """The reference dataset of `bench data compare` comes from --against-dir, the training dataset
    of a transfer run from --train-data-dir: neither is reported as --data-dir."""
    assert main(["data", "compare", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--against", "ngsim",
                 "--out", str(tmp_path / "cmp"), "--no-progress"]) == 2
    assert one_error_line(capsys.readouterr().err) == ("bench: error: --against-dir: this dataset needs "
                                                       "--against-dir DIR (a directory of raw files)")
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--train-dataset",
                 "highd", "--out", str(tmp_path / "runs"), "--no-progress"]) == 2
    assert one_error_line(capsys.readouterr().err) == ("bench: error: --train-data-dir: this dataset needs "
                                                       "--train-data-dir DIR (a directory of raw files)")
    assert not (tmp_path / "cmp").exists() and not (tmp_path / "runs").exists()
