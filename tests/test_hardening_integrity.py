"""Corrupt caches, corrupt stored predictions and malformed result files (issue 13, items 2 and 6).

Every corrupted cache entry must be found by its checksum, rebuilt after one warning and give the
same numbers as a clean run; every corrupted prediction or result file one line naming it, exit 2.
"""

import json
import os
import stat

import numpy as np
import pytest

from benchmark.cache import cache_root, load_or_build_row_features
from benchmark.cli import main
from benchmark.contracts import RowFeatureSpec
from benchmark.data import sumo_sim
from benchmark.errors import BadInput


def run_cv(ngsim_dir, out, *extra):
    return main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out", str(out),
                 "--no-progress", "--bootstrap", "5", "--force", *extra])


def overall(out):
    (path,) = out.glob("*.json")
    return json.loads(path.read_text())["splits"]["overall"]


def one_error_line(err):
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("bench: error: "), err
    return lines[0]


def zero_bytes(path, count=400):
    """Zero `count` bytes in the middle of the array data of an .npy file."""
    data = bytearray(path.read_bytes())
    start = max(128, (len(data) - count) // 2)
    assert len(data) >= start + count
    data[start:start + count] = bytes(count)
    path.write_bytes(bytes(data))


def truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])


@pytest.fixture
def clean_run(ngsim_dir, tmp_path, capsys):
    out = tmp_path / "runs"
    assert run_cv(ngsim_dir, out) == 0
    capsys.readouterr()
    (entry,) = (cache_root() / "index").iterdir()
    return out, entry, overall(out)


@pytest.mark.parametrize("damage", [
    ("index.row.npy", truncate),
    ("tracks.pos.npy", zero_bytes),
    ("tracks.frame.npy", lambda p: p.unlink()),
    ("meta.json", lambda p: p.write_text('{"key": ')),
])
def test_corrupt_index_cache_is_rebuilt_with_the_same_numbers(clean_run, ngsim_dir, capsys, damage):
    out, entry, before = clean_run
    name, how = damage
    if name == "tracks.pos.npy":
        assert np.abs(np.load(entry / name)).sum() > 0          # zeroing it changes the positions
    how(entry / name)
    assert run_cv(ngsim_dir, out) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "corrupt cache entry" in warnings[0], err
    assert overall(out) == before
    assert run_cv(ngsim_dir, out) == 0                                  # rebuilt: no warning now
    assert "warning" not in capsys.readouterr().err


def test_cache_build_removes_the_temporary_folder_of_a_killed_build(clean_run, ngsim_dir, capsys):
    out, entry, before = clean_run
    dead = entry.parent / f".{entry.name}.999999999-abc"          # no such process id
    dead.mkdir()
    (dead / "tracks.pos.npy").write_bytes(b"x" * 1000)
    assert run_cv(ngsim_dir, out, "--rebuild-cache") == 0
    assert not dead.exists() and overall(out) == before


class Builder:
    calls = 0

    def __call__(self, tracks, protocol, progress):
        Builder.calls += 1
        return np.stack([tracks.pos[:, 0], tracks.frame], 1).astype(np.float32)


@pytest.mark.parametrize("how", [zero_bytes, truncate])
def test_corrupt_row_features_are_rebuilt(tmp_path, capsys, how):
    from benchmark.windowing import TrackArrays

    class Tracks:
        pos = np.arange(400, dtype=np.float64).reshape(200, 2) + 1
        frame = np.arange(200)

    spec = RowFeatureSpec("t.x", "1", {}, 2, Builder())
    assert TrackArrays                    # the real type is duck-typed by the builder
    Builder.calls = 0
    first = np.array(load_or_build_row_features(tmp_path, Tracks, None, spec, progress=False))
    (path,) = (tmp_path / "features").glob("*.npy")
    how(path)
    again = np.array(load_or_build_row_features(tmp_path, Tracks, None, spec, progress=False))
    err = capsys.readouterr().err
    assert Builder.calls == 2 and err.count("warning") == 1 and "rebuilding" in err
    np.testing.assert_array_equal(again, first)


# --- stored predictions -----------------------------------------------------------------------------

@pytest.mark.parametrize("how", [zero_bytes, truncate, lambda p: p.unlink()])
@pytest.mark.parametrize("command", ["rescore", "audit"])
def test_corrupt_stored_predictions_are_one_line(clean_run, capsys, how, command, tmp_path):
    out, _, before = clean_run
    (preds,) = out.glob("*.preds")
    how(preds / "mu.npy")
    tables = ["--out", str(tmp_path / "tables")] if command == "audit" else []
    assert main([command, "--runs", str(out), *tables]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "mu.npy" in line and "corrupted" in line
    assert overall(out) == before                                    # the result is left as it was
    assert not (tmp_path / "tables").exists()                        # no empty tables folder either


def test_intact_predictions_rescore_to_the_same_numbers(clean_run, capsys):
    out, _, before = clean_run
    assert main(["rescore", "--runs", str(out), "--bootstrap", "5"]) == 0
    # stored as float32, so equal to the run's own float64 scoring to float32 precision
    np.testing.assert_allclose(overall(out)["rmse_m"], before["rmse_m"], rtol=1e-6)


# --- result files -------------------------------------------------------------------------------

def _break_missing(result):
    del result["splits"]
    return json.dumps(result)


def _break_kind(result):
    result["kind"] = "something-else"
    return json.dumps(result)


def _break_type(result):
    result["seed"] = "zero"
    return json.dumps(result)


def _break_truncated(result):
    text = json.dumps(result, indent=1)
    return text[:len(text) // 2]


def _break_list(result):
    return json.dumps([result])


def _break_horizons(result):
    result["splits"]["overall"]["rmse_m"] = result["splits"]["overall"]["rmse_m"][:2]
    return json.dumps(result)


BREAKS = {"missing field": (_break_missing, "without the field 'splits'"),
          "wrong kind": (_break_kind, "not a bench result"),
          "wrong type": (_break_type, "field 'seed' is a str"),
          "truncated": (_break_truncated, "truncated"),
          "not an object": (_break_list, "not a bench result"),
          "short rmse": (_break_horizons, "2 values for 5 horizons")}


@pytest.mark.parametrize("command", ["leaderboard", "audit", "rescore", "plot-rmse", "plot-heatmap"])
@pytest.mark.parametrize("case", sorted(BREAKS))
def test_bad_result_file_is_one_line_naming_it(clean_run, tmp_path, capsys, command, case):
    out, _, _ = clean_run
    (path,) = out.glob("*.json")
    breaker, message = BREAKS[case]
    path.write_text(breaker(json.loads(path.read_text())))
    args = {"leaderboard": ["leaderboard", "--runs", str(out), "--out", str(tmp_path / "boards")],
            "audit": ["audit", "--runs", str(out)],
            "rescore": ["rescore", "--runs", str(out)],
            "plot-rmse": ["plot", "rmse", "--runs", str(out), "--out", str(tmp_path / "plots")],
            "plot-heatmap": ["plot", "heatmap", "--result", str(path), "--out", str(tmp_path / "plots")]}[command]
    pytest.importorskip("matplotlib") if command.startswith("plot") else None
    assert main(args) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(path) in line and message in line


@pytest.mark.parametrize("command", ["leaderboard", "rescore"])
def test_negative_bootstrap_is_one_line_before_any_file_is_read_or_written(clean_run, tmp_path, capsys, command):
    out, _, _ = clean_run
    (path,) = out.glob("*.json")
    before = path.read_bytes()
    args = {"leaderboard": ["leaderboard", "--runs", str(out), "--out", str(tmp_path / "boards")],
            "rescore": ["rescore", "--runs", str(out)]}[command]
    assert main(args + ["--bootstrap", "-1"]) == 2
    assert one_error_line(capsys.readouterr().err) == "bench: error: --bootstrap -1: expected an integer >= 0"
    assert path.read_bytes() == before and not (tmp_path / "boards").exists()


def test_result_files_have_normal_permissions(ngsim_dir, tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "runs"
        assert run_cv(ngsim_dir, out) == 0
    finally:
        os.umask(old)
    (path,) = out.glob("*.json")
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


# --- the simulated dataset's meta.json ------------------------------------------------------------

def test_corrupt_sim_meta_in_a_given_folder_is_one_line(tmp_path, capsys):
    folder = tmp_path / "sim"
    folder.mkdir()
    (folder / "meta.json").write_text('{"seed": 0, "minutes"')
    assert main(["run", "--models", "cv", "--dataset", "sim-us101", "--data-dir", str(folder),
                 "--out", str(tmp_path / "runs"), "--no-progress"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert str(folder / "meta.json") in line and "not valid JSON" in line


def test_corrupt_sim_meta_in_the_cache_is_simulated_again(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_simulate(out_dir, minutes, seed, progress=True):
        calls.append(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        meta = {"minutes": minutes, "seed": seed, "model_hash": sumo_sim.model_hash(),
                "sumo_version": sumo_sim.sumo_version(sumo_sim.sumo_binaries()["sumo"])}
        (out_dir / "meta.json").write_text(json.dumps(meta))

    monkeypatch.setattr(sumo_sim, "simulate", fake_simulate)
    adapter = sumo_sim.SimUs101Adapter()
    options = {"minutes": "1", "seed": "2"}
    folder = adapter._ensure_simulated(None, options, progress=False)
    (folder / "meta.json").write_bytes(b"\x00" * 50)
    again = adapter._ensure_simulated(None, options, progress=False)
    assert again == folder and len(calls) == 2
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "simulating the data again" in err
    with pytest.raises(BadInput, match="not valid JSON"):
        (folder / "meta.json").write_text("{")
        adapter._ensure_simulated(folder, options, progress=False)
