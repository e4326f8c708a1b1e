"""`bench perf` harness: figures are measured, named and machine-readable."""

import json

from benchmark.cli import main


def test_core_perf_prints_json_lines(capsys):
    assert main(["perf", "--json", "--only", "core", "--rows", "20000"]) == 0
    figs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    names = " ".join(f["name"] for f in figs)
    assert "index build" in names and "batch gathering" in names and "peak resident memory" in names
    assert all(f["value"] > 0 and f["unit"] for f in figs)


def test_unknown_perf_group_exits_2(capsys):
    assert main(["perf", "--only", "nope"]) == 2
    assert "unknown perf group 'nope'" in capsys.readouterr().err
