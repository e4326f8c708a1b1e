"""BAT's suites and figures live in the bat package and reach the core through entry points."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from bat import figures, suites
from bat.predictor import FIRST_IMPLEMENTATION
from benchmark import registry
from benchmark.errors import BenchError
from benchmark.reproduce import suite_configs
from benchmark.runner import RunConfig
from tests.test_plots import assert_figure_files, make_result, record_axes


def test_bat_suites_are_registered_and_run_bat_under_bat2024():
    assert {"table3", "threshold", "fraction"} <= set(registry.names("suite"))
    base = RunConfig(models=[], dataset="d", protocol="deo2018", sets={"bat.epochs": "1"})
    table3 = suite_configs("table3", base)
    assert table3[0].models == suites.ABLATIONS
    first = [{k[4:]: v for k, v in c.sets.items() if k != "bat.epochs"} for c in table3[1:]]
    assert first == [{k: v} for k, v in FIRST_IMPLEMENTATION.items()] + [FIRST_IMPLEMENTATION]
    assert [c.sets["bat.radius_ft"] for c in suite_configs("threshold", base)] == ["0", "25", "50"]
    assert [c.train_fraction for c in suite_configs("fraction", base)] == [0.25, 0.5, 1.0]
    for name in ("table3", "threshold", "fraction"):
        configs = suite_configs(name, base)
        assert all(c.protocol == "bat2024" and c.dataset == "d" and c.sets["bat.epochs"] == "1" for c in configs)


def test_reported_ablations_follow_the_group_dataset():
    text = suites.reported_ablations(("sim-us101", "bat2024", "quick"), "md")
    assert text.startswith("### Reported ablations") and "B no behavior" in text
    assert suites.reported_ablations(("mocad", "bat2024", "quick"), "md") == ""


def test_threshold_figure_is_registered_and_uses_radius_options_and_the_default(tmp_path):
    assert registry.load("figure", "threshold") is figures.plot_threshold
    results = [make_result("bat", {"radius_ft": "0"}), make_result("bat"),
               make_result("bat", {"radius_ft": 50.0}), make_result("cv")]
    assert list(figures.threshold_results(results)) == [0.0, 25.0, 50.0]     # plain bat = its 25 ft default
    assert_figure_files(figures.plot_threshold(results, tmp_path / "threshold"), "threshold")


def test_threshold_figure_needs_two_thresholds(tmp_path):
    with pytest.raises(BenchError, match="at least two radius_ft values.*found: 50"):
        figures.plot_threshold([make_result("bat", {"radius_ft": "50"}), make_result("cv")], tmp_path / "t")
    with pytest.raises(BenchError, match="two bat results with radius_ft = 0 and seed 1"):
        figures.plot_threshold([make_result("bat", {"radius_ft": "0"}, seed=1), make_result("bat"),
                                make_result("bat", {"radius_ft": 0}, seed=1)], tmp_path / "t")
    with pytest.raises(BenchError, match="differ in more than radius_ft and seed"):
        figures.plot_threshold([make_result("bat", {"radius_ft": "0"}),
                                make_result("bat", {"radius_ft": "50", "epochs": "3"})], tmp_path / "t")


def test_threshold_figure_draws_a_threshold_with_seeds_as_their_mean(tmp_path, monkeypatch):
    """Three seeds of the default threshold: one bar per horizon at the mean over the seeds with the
    seed-aware leaderboard's two-level interval; the one-seed threshold keeps its vehicle interval."""
    from benchmark.leaderboard import seed_bootstrap
    from tests.test_leaderboard_seeds import BAT

    seeds = [dict(r, model_options={}, train_fraction=1.0) for r in BAT]
    single = dict(seeds[1], model_options={"radius_ft": "0"}, splits={"overall": {
        "n": [6, 4], "rmse_m": [1.0, 2.0], "rmse_ci95": [[0.8, 1.7], [1.3, 2.4]]}})
    axes = record_axes(monkeypatch)
    assert_figure_files(figures.plot_threshold(seeds[::-1] + [single], tmp_path / "seeds"), "seeds")
    bars = {c.get_label(): c for c in axes[0].containers if c.get_label().startswith("r = ")}
    assert sorted(bars) == ["r = 0 ft (0.0 m), seed 1", "r = 25 ft (7.6 m), mean of 3 (0–2) seeds"]
    mean, low, high = seed_bootstrap(BAT)
    pooled = bars["r = 25 ft (7.6 m), mean of 3 (0–2) seeds"]
    np.testing.assert_allclose([b.get_height() for b in pooled], mean)
    expected = [np.mean([r["splits"]["overall"]["rmse_m"][h] for r in BAT]) for h in range(2)]
    np.testing.assert_allclose(mean, expected)
    np.testing.assert_allclose([b.get_height() for b in bars["r = 0 ft (0.0 m), seed 1"]], [1.0, 2.0])
    np.testing.assert_allclose(figures.threshold_bar(seeds, "overall"), [mean, low, high])
    np.testing.assert_allclose(figures.threshold_bar([single], "overall"), [[1.0, 2.0], [0.8, 1.7], [1.3, 2.4]])


def test_core_modules_that_held_bat_code_import_nothing_from_bat():
    core = Path(__file__).resolve().parents[1] / "benchmark"
    for name in ("reproduce.py", "plots.py", "leaderboard.py", "scoring.py", "contracts.py", "registry.py"):
        tree = ast.parse((core / name).read_text())
        imported = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in imported if m == "bat" or m.startswith("bat.")], name


def test_leaderboard_caption_names_the_maneuver_classes_of_each_row():
    from benchmark.leaderboard import caption

    def result(model, num_lon, maneuvers):
        overall = {"n": [10], **({"lat_accuracy": 0.5} if maneuvers else {})}
        return {"model": model, "dataset": "d", "profile": "quick", "seed": 0, "splits": {"overall": overall},
                "protocol": {"name": "p", "error_frame": "cartesian", "horizon": "point", "mode": "predicted",
                             "hist_frames": 30, "fut_frames": 50, "rate_hz": 10, "num_lat": 3, "num_lon": num_lon}}

    text = caption([result("bat", 3, True), result("cslstm-m", 3, True), result("cv", 3, False)], "RMSE", "m")
    assert text.endswith("maneuver classes (lateral x longitudinal): 3 x 3 for bat, cslstm-m; none for cv.")
