"""`bench reproduce`: the suites' run configurations and one suite end to end on the fixture."""

import json

from bat.suites import BASELINES
from benchmark.cli import main
from benchmark.reproduce import suite_configs
from benchmark.runner import RunConfig


def test_suite_configurations():
    base = RunConfig(models=[], dataset="d", protocol="bat2024")
    table1 = suite_configs("table1", base)
    assert [c.models for c in table1] == [BASELINES, ["bat"]] and table1[1].train_fraction == 0.25
    assert all(c.protocol == "bat2024" and c.dataset == "d" for c in table1)


def test_threshold_suite_end_to_end(ngsim_dir, tmp_path, capsys):
    runs, tables = tmp_path / "runs", tmp_path / "tables"
    assert main(["reproduce", "threshold", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out", str(runs),
                 "--tables", str(tables), "--bootstrap", "20", "--no-progress"]) == 0
    results = [json.loads(p.read_text()) for p in sorted(runs.glob("*.json"))]
    assert sorted(r["variant"] for r in results) == ["radius_ft=0", "radius_ft=25", "radius_ft=50"]
    assert all(r["protocol"]["name"] == "bat2024" for r in results)
    (md,) = tables.glob("*.md")
    text = md.read_text()
    assert "protocol bat2024" in text and "bat [radius_ft=0]" in text and "Paired differences" in text
    capsys.readouterr()
    assert main(["plot", "threshold", "--runs", str(runs), "--out", str(tmp_path / "plots")]) == 0
    assert any(p.suffix == ".png" for p in (tmp_path / "plots").iterdir())
