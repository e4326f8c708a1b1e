"""The example external model package (examples/bench-plugin-example), registered through its
entry point exactly as `pip install` would, passes check_predictor and runs in `bench run`.

Instead of a slow `pip install -e` into a virtual environment, the fixture puts the package's
source and a `.dist-info` with the package's own entry points (read from its pyproject.toml) on
sys.path: importlib.metadata then finds them as it finds those of an installed distribution.
"""

from __future__ import annotations

import json
import sys
import tomllib
from pathlib import Path

import pytest

from benchmark import registry
from benchmark.cli import main
from benchmark.testing import check_predictor

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "bench-plugin-example"


@pytest.fixture
def installed_example(tmp_path, monkeypatch):
    """The example package as an installed distribution, for the duration of one test."""
    project = tomllib.loads((EXAMPLE / "pyproject.toml").read_text())["project"]
    dist = tmp_path / "site" / f"{project['name'].replace('-', '_')}-{project['version']}.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {project['name']}\nVersion: {project['version']}\n")
    lines = [f"[{group}]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items())
             for group, eps in project["entry-points"].items()]
    (dist / "entry_points.txt").write_text("\n".join(lines))
    monkeypatch.syspath_prepend(str(EXAMPLE / "src"))
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    registry._entry_points.cache_clear()
    yield project["entry-points"]["bench.models"]
    registry._entry_points.cache_clear()
    for name in [m for m in sys.modules if m.startswith("bench_plugin_example")]:
        monkeypatch.delitem(sys.modules, name)


def test_the_example_registers_mymodel_and_keeps_the_contract(installed_example):
    assert installed_example == {"mymodel": "bench_plugin_example.model:DampedVelocity"}
    assert "mymodel" in registry.names("model")
    check_predictor(registry.model("mymodel"))


def test_the_examples_own_test_passes(installed_example):
    sys.path.insert(0, str(EXAMPLE / "tests"))
    try:
        import test_mymodel

        test_mymodel.test_mymodel_keeps_the_model_contract()
    finally:
        sys.path.remove(str(EXAMPLE / "tests"))
        sys.modules.pop("test_mymodel", None)


def test_bench_run_trains_and_scores_mymodel(installed_example, ngsim_dir, tmp_path, capsys):
    out = tmp_path / "runs"
    code = main(["run", "--models", "mymodel", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
                 "--out", str(out), "--no-progress", "--bootstrap", "10", "--set", "mymodel.window=3"])
    assert code == 0, capsys.readouterr().err
    (path,) = out.glob("*mymodel*.json")
    result = json.loads(path.read_text())
    assert result["model"] == "mymodel" and result["model_options"] == {"window": "3"}
    assert all(v is not None and v > 0 for v in result["splits"]["overall"]["rmse_m"])
    assert "mymodel" in capsys.readouterr().out


def test_an_unknown_option_of_the_plugin_is_one_line(installed_example, ngsim_dir, tmp_path, capsys):
    code = main(["run", "--models", "mymodel", "--dataset", "ngsim", "--data-dir", str(ngsim_dir),
                 "--out", str(tmp_path / "runs"), "--no-progress", "--set", "mymodel.windw=3"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "unknown option(s) windw" in err
