"""`bench perf` harness: figures are measured, named, machine-readable, and failures are loud."""

import json
import math

import pytest

from benchmark import perf
from benchmark.cli import main
from benchmark.errors import BenchError
from benchmark.perf import Figure, PerfSettings


def test_core_perf_prints_every_core_figure_as_json(capsys):
    assert main(["perf", "--json", "--only", "core", "--rows", "20000"]) == 0
    figs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    names = [f["name"] for f in figs]
    for part in ("index build (", "index build time", "index build CPU time", "bytes kept per raw row",
                 "batch gathering",
                 "peak resident memory of this process"):
        assert sum(part in name for name in names) == 1, part
    assert all(f["unit"] and math.isfinite(f["value"]) and f["value"] >= 0 for f in figs)
    # the memory a build adds above the process's earlier peak can be 0 (a test process that has
    # already held more); every rate, time and size is positive
    assert all(f["value"] > 0 for f in figs if "memory above its input" not in f["name"])


def test_core_perf_text_lines(capsys):
    assert main(["perf", "--only", "core", "--rows", "20000"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all(": " in line for line in lines)


def test_unknown_perf_group_exits_2(capsys):
    assert main(["perf", "--only", "nope"]) == 2
    assert "unknown perf group 'nope'" in capsys.readouterr().err


def test_figure_refuses_nan_and_half_comparisons():
    with pytest.raises(BenchError, match="not a finite number"):
        Figure("x", float("nan"), "s")
    with pytest.raises(BenchError, match="baseline and ratio"):
        Figure("x", 1.0, "s", baseline=2.0)
    fig = Figure("x", 3, "samples/s", baseline=2, ratio=1.5)
    assert fig.to_dict() == {"name": "x", "value": 3.0, "unit": "samples/s", "baseline": 2.0, "ratio": 1.5}
    assert fig["ratio"] == 1.5 and set(Figure("y", 1, "s")) == {"name", "value", "unit"}


def test_figure_rounds_are_finite_ratios_beside_a_ratio_and_print_their_spread():
    fig = Figure("x", 3, "samples/s", baseline=2, ratio=1.5, rounds=[1.25, 1.5, 2])
    assert fig.rounds == (1.25, 1.5, 2.0) and fig.to_dict()["rounds"] == [1.25, 1.5, 2.0]
    assert Figure.from_dict(fig.to_dict()) == fig
    assert fig.text() == "x: 3 samples/s  (baseline 2, ratio 1.50x, rounds 1.25-2.00x (median 1.50x))"
    for bad, match in (({"rounds": [1.0]}, "given with a ratio"),
                       ({"baseline": 2, "ratio": 1.5, "rounds": []}, "non-empty"),
                       ({"baseline": 2, "ratio": 1.5, "rounds": 1.5}, "non-empty"),
                       ({"baseline": 2, "ratio": 1.5, "rounds": [1.0, float("inf")]}, "not all finite"),
                       ({"baseline": 2, "ratio": 1.5, "rounds": [True]}, "not all finite")):
        with pytest.raises(BenchError, match=match):
            Figure("x", 3, "samples/s", **bad)


def _registered(monkeypatch, **providers):
    monkeypatch.setattr(perf, "groups", lambda: {name: (lambda p=p: p) for name, p in providers.items()})


def test_a_failing_group_fails_loudly_after_the_figures_before_it(monkeypatch, capsys):
    def broken(settings):
        yield Figure("first", 1.0, "s")
        raise ZeroDivisionError("division by zero")

    _registered(monkeypatch, ok=lambda s: [Figure("fine", 2.0, "s")], broken=broken)
    assert main(["perf", "--only", "ok,broken"]) == 2
    captured = capsys.readouterr()
    assert captured.out.splitlines() == ["fine: 2 s", "first: 1 s"]
    assert captured.err.strip() == "bench: error: perf group 'broken' failed: ZeroDivisionError: division by zero"


def test_a_group_must_yield_figures(monkeypatch):
    _registered(monkeypatch, old=lambda s: [{"name": "x", "value": float("nan"), "unit": "-"}])
    with pytest.raises(BenchError, match="perf group 'old' failed: returned .* not a benchmark.perf.Figure"):
        list(perf.run_perf(only="old"))


def test_groups_get_the_settings(monkeypatch):
    seen = []
    _registered(monkeypatch, probe=lambda s: seen.append(s) or [Figure("rows", s.rows, "rows")])
    assert [f.value for f in perf.run_perf(rows=123, only="probe")] == [123.0]
    assert seen == [PerfSettings(rows=123, device="cpu", seed=0)]


def test_core_and_registered_groups_are_entry_points():
    names = list(perf.groups())
    assert names[0] == "core"
    from importlib.metadata import entry_points

    assert {ep.name for ep in entry_points(group="bench.perf")} <= set(names)


def test_core_imports_no_model_package():
    import ast
    from pathlib import Path

    root = Path(perf.__file__).parent
    for path in (root / "perf.py", root / "perf_tools.py", root / "prefetch.py"):
        tree = ast.parse(path.read_text())
        modules = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        modules += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in modules if m.split(".")[0] in ("baselines", "bat")], path
