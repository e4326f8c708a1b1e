"""The committed tables in leaderboards/ are exactly what `bench leaderboard` renders from the
committed results in leaderboards/runs/ (so nobody edits a table by hand)."""

from pathlib import Path

import pytest

from benchmark.leaderboard import folder_references, write_leaderboards
from benchmark.results import load_results

ROOT = Path(__file__).resolve().parent.parent / "leaderboards"


@pytest.mark.skipif(not (ROOT / "runs").is_dir(), reason="no committed results")
def test_committed_tables_rerender_byte_for_byte(tmp_path):
    results = load_results(ROOT / "runs")
    assert results, "leaderboards/runs holds no results"
    written = write_leaderboards(results, tmp_path, references=folder_references(ROOT))
    assert written
    for path in written:
        committed = ROOT / path.name
        assert committed.exists(), f"{committed.name} is not committed (run `bench leaderboard`)"
        assert committed.read_bytes() == path.read_bytes(), f"{committed.name} differs from a fresh render"


@pytest.mark.skipif(not (ROOT / "runs").is_dir(), reason="no committed results")
def test_committed_results_cover_every_registered_model():
    from benchmark import registry

    results = load_results(ROOT / "runs")
    assert {r["model"] for r in results} == set(registry.names("model"))     # every model somewhere
    sim = {r["model"] for r in results if r["dataset"] == "sim-us101" and r["profile"] == "quick"}
    assert sim >= set(registry.default_models())                             # the default run's table


FOLDS = ROOT / "folds"


@pytest.mark.skipif(not (FOLDS / "runs").is_dir(), reason="no committed fold results")
def test_committed_folds_table_rerenders_byte_for_byte():
    """leaderboards/folds/folds.md is `bench analyze folds --runs leaderboards/folds/runs` (its defaults)."""
    from benchmark.folds import pool_folds, render_pooled

    text = render_pooled(pool_folds(load_results(FOLDS / "runs")), "cv", 1000)
    assert (FOLDS / "folds.md").read_text() == text
