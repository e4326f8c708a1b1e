"""Packaging: a wheel carries the paper's reported numbers, a missing optional dependency names
its extra in one line, and torch is a range that the tested version (installed first by CI) meets."""

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import benchmark
from benchmark.cli import main
from benchmark.errors import BenchError, MissingDependency
from benchmark.leaderboard import REPORTED_DIR, read_reported
from tests import bad_input_corpus as corpus

ROOT = Path(__file__).resolve().parents[1]
TESTED_TORCH = "2.13.0"


# ---------------------------------------------------------------- reported numbers as package data

def test_checkout_reads_leaderboards_reported():
    assert REPORTED_DIR == ROOT / "leaderboards" / "reported"
    assert read_reported("table1")[0]["dataset"] == "NGSIM"


def test_missing_reported_numbers_fail_in_one_line(tmp_path):
    with pytest.raises(BenchError) as info:
        read_reported("table1", tmp_path)
    assert str(info.value).startswith(f"{tmp_path}: no bat2024_table1_*.csv") and "\n" not in str(info.value)


def test_non_editable_install_finds_the_reported_numbers(tmp_path):
    """Build a wheel from a copy of the sources, install it with pip (no dependencies, into a
    target folder) and read the reported rows from the installed package, away from the checkout."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "MANIFEST.in", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for package in ("benchmark", "baselines", "bat"):
        shutil.copytree(ROOT / package, src / package, ignore=shutil.ignore_patterns("__pycache__", "_reported"))
    shutil.copytree(ROOT / "leaderboards" / "reported", src / "leaderboards" / "reported")
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run(pip + ["wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp_path / "dist"), str(src)],
                   check=True, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("bat_bench-*.whl")
    site = tmp_path / "site"
    subprocess.run(pip + ["install", "--no-deps", "--no-index", "--target", str(site), str(wheel)], check=True,
                   capture_output=True)
    probe = ("import benchmark, benchmark.leaderboard as lb; print(benchmark.__file__); print(lb.REPORTED_DIR); "
             "print(len(lb.read_reported('table1')), len(lb.read_reported('table2')), len(lb.read_reported('table3')))")
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[0].startswith(str(site)) and out[1] == str(site / "benchmark" / "_reported")
    assert out[2].split() == [str(len(read_reported(t))) for t in ("table1", "table2", "table3")]
    # without the shipped copy: one line naming where the numbers should be, not tables without them
    shutil.rmtree(site / "benchmark" / "_reported")
    done = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert done.returncode != 0 and "no bat2024_table1_*.csv" in done.stderr


# ---------------------------------------------------------------- optional dependencies

def hide(monkeypatch, *names):
    """Make `import name` (and its submodules) fail as if the package were not installed."""
    for loaded in list(sys.modules):
        if any(loaded == n or loaded.startswith(n + ".") for n in names):
            monkeypatch.delitem(sys.modules, loaded)
    for name in names:
        monkeypatch.setitem(sys.modules, name, None)


def run_one_line(args, capsys) -> str:
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("module", ["commonroad", "networkx", "shapely"])
def test_commonroad_without_its_extra(module, tmp_path, monkeypatch, capsys):
    d = corpus.make_fixture("commonroad", tmp_path / "data")
    hide(monkeypatch, module)
    err = run_one_line(["run", "--models", "cv", "--dataset", "commonroad", "--data-dir", str(d), "--no-progress",
                        "--out", str(tmp_path / "runs")], capsys)
    assert "pip install 'bat-bench[commonroad]'" in err


def test_mat_v73_without_h5py(tmp_path, monkeypatch, capsys):
    d = corpus.make_fixture("ngsim-mat-v73", tmp_path / "data")
    hide(monkeypatch, "h5py")
    err = run_one_line(["run", "--models", "cv", "--dataset", "ngsim-mat", "--data-dir", str(d), "--protocol",
                        "from-file", "--no-progress", "--out", str(tmp_path / "runs")], capsys)
    assert "reading MATLAB v7.3 (HDF5) files needs the Python module 'h5py'" in err
    assert "pip install 'bat-bench[mat]'" in err


def test_simulation_without_sumo(tmp_path, monkeypatch, capsys):
    hide(monkeypatch, "sumo")
    monkeypatch.setenv("PATH", str(tmp_path))                  # no system `sumo` either
    err = run_one_line(["run", "--models", "cv", "--no-progress", "--out", str(tmp_path / "runs")], capsys)
    assert "pip install 'bat-bench[sim]'" in err


def test_plots_without_matplotlib(tmp_path, monkeypatch, capsys):
    hide(monkeypatch, "matplotlib")
    monkeypatch.delitem(sys.modules, "benchmark.plots", raising=False)     # imported afresh by `bench plot`
    monkeypatch.delattr(benchmark, "plots", raising=False)
    (tmp_path / "runs").mkdir()
    err = run_one_line(["plot", "rmse", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "plots")], capsys)
    assert "bench plot needs the Python module 'matplotlib'" in err and "pip install 'bat-bench[plot]'" in err


def test_every_extra_named_exists():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for extra in ("sim", "mat", "commonroad", "plot"):
        assert extra in extras and set(extras[extra]) <= set(extras["dev"]) | {"eclipse-sumo==1.28.0"}, extra
    assert issubclass(MissingDependency, BenchError)


# ---------------------------------------------------------------- torch: a range, the tested version first

def test_torch_is_a_range_the_tested_version_meets():
    from packaging.requirements import Requirement

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (torch,) = [Requirement(d) for d in deps if Requirement(d).name == "torch"]
    assert "==" not in str(torch.specifier)
    assert torch.specifier.contains(TESTED_TORCH)


def test_ci_and_tox_install_the_tested_torch_with_the_project():
    ci = [s.strip() for s in (ROOT / ".ci" / "run").read_text().splitlines() if "pip install" in s]
    assert ci and all(f"torch=={TESTED_TORCH}" in s and "-e '.[dev]'" in s for s in ci), ci
    assert f"deps = torch=={TESTED_TORCH}" in (ROOT / "tox.ini").read_text()


def test_the_pinned_sumo_is_the_one_the_simulator_expects():
    """pyproject pins the SUMO release the committed sim-us101 world was simulated with."""
    from benchmark.data.sumo_sim import PINNED_SUMO

    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert f"eclipse-sumo=={PINNED_SUMO}" in dependencies
