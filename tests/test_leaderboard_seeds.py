"""Seed-aware leaderboards: means over seeds, two-level bootstrap intervals and paired comparisons,
checked on hand-made results against values computed here with plain loops."""

import json
import math
import re

import numpy as np
import pytest

from benchmark.cli import main
from benchmark.errors import BenchError
from benchmark.leaderboard import paired_bootstrap, render_group, seed_bootstrap
from benchmark.protocol import SUBSETS
from benchmark.results import read_vehicle_sums

HORIZON_STEPS = [4, 9]
VEHICLES = [11, 12, 13]


def hand_result(model, seed, per_vehicle_sq, counts=None):
    """A result of 3 test vehicles and 2 horizons (point rule): per_vehicle_sq[v] = [sq at 1 s, 2 s]."""
    counts = counts or [[2, 1], [1, 1], [3, 2]]
    sq_tot = [sum(v[h] for v in per_vehicle_sq) for h in range(2)]
    n_tot = [sum(c[h] for c in counts) for h in range(2)]
    rmse = [round(math.sqrt(s / n), 6) for s, n in zip(sq_tot, n_tot)]
    ci = [[r - 0.1 for r in rmse], [r + 0.1 for r in rmse]]
    split = {"n": n_tot, "n_samples": 6, "rmse_m": rmse, "rmse_ci95": ci,
             "nll": [1.0 + seed, 2.0], "sums": {}}
    return {"kind": "bench-result", "model": model, "variant": "", "dataset": "toy", "seed": seed,
            "profile": "quick", "horizons_s": [1.0, 2.0],
            "protocol": {"name": "deo2018", "error_frame": "cartesian", "horizon": "point", "mode": "predicted",
                         "hist_frames": 30, "fut_frames": 50, "rate_hz": 10, "horizon_steps": HORIZON_STEPS},
            "splits": {"overall": split} | {s: split for s in SUBSETS},
            "per_vehicle": {"steps": HORIZON_STEPS, "rows": [" ".join(map(str, [v] + sq + c))
                                                             for v, sq, c in zip(VEHICLES, per_vehicle_sq, counts)]},
            "_sq": per_vehicle_sq, "_count": counts}


def rmse_by_loops(result, weights):
    """Horizon RMSE of one result under vehicle weights {vehicle: weight}, by plain loops."""
    out = []
    for h in range(len(HORIZON_STEPS)):
        sq = sum(weights[v] * result["_sq"][i][h] for i, v in enumerate(VEHICLES))
        n = sum(weights[v] * result["_count"][i][h] for i, v in enumerate(VEHICLES))
        out.append(math.sqrt(sq / n))
    return out


def percentile(values, q):
    """Linear-interpolation percentile of a list, written out."""
    xs = sorted(values)
    pos = q * (len(xs) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


BAT = [hand_result("bat", s, [[1.0 + s, 4.0], [0.5, 2.0 + s], [3.0, 9.0 - s]]) for s in range(3)]
CV = hand_result("cv", 0, [[4.0, 16.0], [2.0, 8.0], [9.0, 30.0]])


def test_two_level_bootstrap_matches_loops():
    n_boot = 7
    mean, low, high = seed_bootstrap(BAT, n_boot=n_boot, seed=5)
    rng = np.random.default_rng(5)
    draws = []
    for _ in range(n_boot):                         # seeds first, then vehicles, as documented
        seeds = [int(i) for i in rng.integers(0, 3, 3)]
        picks = [int(i) for i in rng.integers(0, 3, 3)]
        weights = {v: picks.count(i) for i, v in enumerate([11, 12, 13])}
        per_seed = [rmse_by_loops(BAT[s], weights) for s in seeds]
        draws.append([sum(r[h] for r in per_seed) / 3 for h in range(2)])
    for h in range(2):
        assert mean[h] == pytest.approx(sum(r["splits"]["overall"]["rmse_m"][h] for r in BAT) / 3, abs=1e-12)
        assert low[h] == pytest.approx(percentile([d[h] for d in draws], 0.025), abs=1e-12)
        assert high[h] == pytest.approx(percentile([d[h] for d in draws], 0.975), abs=1e-12)


def test_paired_bootstrap_matches_loops():
    n_boot = 6
    diff, low, high = paired_bootstrap([CV], BAT, n_boot=n_boot, seed=3)
    full = {v: 1 for v in (11, 12, 13)}
    expected = [rmse_by_loops(CV, full)[h] - sum(rmse_by_loops(b, full)[h] for b in BAT) / 3 for h in range(2)]
    rng = np.random.default_rng(3)
    draws = []
    for _ in range(n_boot):                         # A's seeds, B's seeds, then vehicles for both
        seeds_a = [int(i) for i in rng.integers(0, 1, 1)]
        seeds_b = [int(i) for i in rng.integers(0, 3, 3)]
        picks = [int(i) for i in rng.integers(0, 3, 3)]
        w = {v: picks.count(i) for i, v in enumerate([11, 12, 13])}
        a = [rmse_by_loops([CV][s], w) for s in seeds_a]
        b = [rmse_by_loops(BAT[s], w) for s in seeds_b]
        draws.append([sum(r[h] for r in a) / len(a) - sum(r[h] for r in b) / len(b) for h in range(2)])
    for h in range(2):
        assert diff[h] == pytest.approx(expected[h], abs=1e-12)
        assert low[h] == pytest.approx(percentile([d[h] for d in draws], 0.025), abs=1e-12)
        assert high[h] == pytest.approx(percentile([d[h] for d in draws], 0.975), abs=1e-12)


def test_seeded_table_means_seeds_and_separability():
    copy = [dict(r, model="bat-copy") for r in BAT]
    text = render_group(BAT + copy + [CV], "md", reference="bat", n_boot=200)
    rmse_table = re.sub(r" +", " ", text.split("### RMSE per horizon on the maneuver subsets")[0])
    assert "two-level percentile bootstrap, 200 draws resampling the seeds, then the test vehicles" in rmse_table
    assert "seeds 0, 1, 2" in rmse_table and "bat: 3 (0–2); bat-copy: 3 (0–2); cv: 1 seed" in rmse_table
    mean, low, high = seed_bootstrap(BAT, n_boot=200)
    assert f"| bat | 3 (0–2) | **{mean[0]:.2f} [{low[0]:.2f}, {high[0]:.2f}]**" in rmse_table
    ci = CV["splits"]["overall"]["rmse_ci95"]             # the single-seed row keeps its vehicle bootstrap
    assert f"| cv | 1 seed | {CV['splits']['overall']['rmse_m'][0]:.2f} [{ci[0][0]:.2f}, {ci[1][0]:.2f}]" \
        in rmse_table
    n_row = next(line for line in rmse_table.splitlines() if line.startswith("| N (test samples)"))
    assert [c.strip() for c in n_row.split("|")[2:5]] == ["7 runs", "6", "4"]
    paired = text.split("### RMSE difference to bat per horizon (overall)")[1]
    rows = {line.split("|")[1].strip(): line for line in paired.splitlines() if line.startswith("| ")}
    # the same three runs again: no difference, and seed resampling alone cannot separate them
    assert rows["bat-copy"].count("| +0.00 [-") == 2 and "*" not in rows["bat-copy"]
    assert rows["cv"].count(" *") == 2                      # cv is worse on every vehicle: separable
    assert "* = separable (the interval excludes 0)" in paired


def test_single_seed_groups_keep_todays_tables():
    text = render_group([BAT[0], CV], "md")
    assert "seeds" not in text.split("\n\n")[1] and "| bat " in text and "two-level" not in text


def test_seeded_group_without_per_vehicle_sums_names_the_result():
    old = [{k: v for k, v in r.items() if k != "per_vehicle"} for r in BAT]
    with pytest.raises(BenchError, match="bat seed 0 .toy.: the result stores no per-vehicle error sums"):
        render_group(old, "md")


def test_leaderboard_cli_reference(tmp_path, capsys):
    runs = tmp_path / "runs"
    runs.mkdir()
    for r in BAT + [CV]:
        (runs / f"{r['model']}{r['seed']}.json").write_text(json.dumps(r))
    assert main(["leaderboard", "--runs", str(runs), "--out", str(tmp_path / "b"), "--reference", "bat",
                 "--bootstrap", "50"]) == 0
    md = (tmp_path / "b" / "toy__deo2018__quick.md").read_text()
    assert "RMSE difference to bat per horizon" in md and "| bat (reference)" in md
    tex = (tmp_path / "b" / "toy__deo2018__quick.tex").read_text()
    assert "RMSE difference to bat" in tex
    capsys.readouterr()
    assert main(["leaderboard", "--runs", str(runs), "--out", str(tmp_path / "b"), "--reference", "nope"]) == 2
    assert "--reference nope: no stored result of that model" in capsys.readouterr().err
    assert main(["leaderboard", "--runs", str(runs), "--out", str(tmp_path / "c"), "--reference", "bat,cv",
                 "--bootstrap", "50"]) == 0
    md = (tmp_path / "c" / "toy__deo2018__quick.md").read_text()
    assert "RMSE difference to bat per horizon" in md and "RMSE difference to cv per horizon" in md


def test_the_folders_settings_file_names_the_reference_per_profile(tmp_path, capsys):
    """Without --reference, OUT/leaderboards.toml's [reference] table decides, per profile, which
    groups get the paired table: a plain re-render of the folder reproduces it."""
    runs, out = tmp_path / "runs", tmp_path / "tables"
    runs.mkdir()
    out.mkdir()
    for r in BAT + [CV]:
        (runs / f"{r['model']}{r['seed']}.json").write_text(json.dumps(r))
    args = ["leaderboard", "--runs", str(runs), "--out", str(out), "--bootstrap", "50"]
    assert main(args) == 0
    assert "RMSE difference to" not in (out / "toy__deo2018__quick.md").read_text()
    (out / "leaderboards.toml").write_text('[reference]\nquick = "bat"\n')
    assert main(args) == 0
    assert "RMSE difference to bat per horizon" in (out / "toy__deo2018__quick.md").read_text()
    (out / "leaderboards.toml").write_text('[reference]\nconverge = "bat"\n')
    assert main(args) == 0
    assert "RMSE difference to" not in (out / "toy__deo2018__quick.md").read_text()
    # a list: one paired table per reference the group holds, in the listed order
    (out / "leaderboards.toml").write_text('[reference]\nquick = ["cv", "absent", "bat"]\n')
    capsys.readouterr()
    assert main(args) == 0
    md = (out / "toy__deo2018__quick.md").read_text()
    assert md.index("RMSE difference to cv per horizon (overall)") < md.index("RMSE difference to bat per horizon")
    assert "RMSE difference to absent" not in md
    # a label that no result of its profile has is rendered without, but not silently
    assert ("bench: warning: leaderboards.toml [reference] quick: no stored quick result is 'absent', so no table "
            "compares with it") in capsys.readouterr().err
    for bad in ("quick = 3", "quick = []", 'quick = ["bat", 3]'):
        (out / "leaderboards.toml").write_text(f"[reference]\n{bad}\n")
        capsys.readouterr()
        assert main(args) == 2
        assert "leaderboards.toml: [reference] must map profile names to a model label or a list of them" \
            in capsys.readouterr().err
    for bad, says in (('[reference]\nquik = "bat"', "[reference] quik: not a profile (expected quick, paper, "
                                                     "converge)"),
                      ('[refrence]\nquick = "bat"', "unknown setting refrence (it holds a [reference] table only)")):
        (out / "leaderboards.toml").write_text(bad + "\n")
        assert main(args) == 2                              # a typo was a silently missing table
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says in err, err


def test_runner_per_vehicle_sums_add_up_to_the_split_sums(ngsim_dir, tmp_path):
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out",
                 str(tmp_path / "r"), "--no-progress", "--bootstrap", "5"]) == 0
    (path,) = (tmp_path / "r").glob("*.json")
    result = json.loads(path.read_text())
    pv, overall = result["per_vehicle"], result["splits"]["overall"]
    vehicles, sq, count = read_vehicle_sums(pv)
    assert pv["steps"] == result["protocol"]["horizon_steps"] and len(vehicles) == overall["n_vehicles"]
    sq, count = sq.sum(0), count.sum(0)
    np.testing.assert_allclose(sq, np.asarray(overall["sums"]["sq_err"])[pv["steps"]], rtol=1e-6)
    assert count.tolist() == overall["n"]
    rmse = np.sqrt(sq / count)
    np.testing.assert_allclose(rmse, overall["rmse_m"], atol=1e-6)
    assert result["code"]["numerics"] and result["code"]["model"] and result["code"]["adapter"]


def with_subsets(result, left_sq):
    """`result` with per-subset vehicle sums: every subset as overall, but 'left' holds vehicles 11
    and 13 only, with squared errors left_sq (2 vehicles x 2 horizons) and one sample each."""
    rows = {name: result["per_vehicle"] for name in SUBSETS}
    rows["left"] = {"steps": HORIZON_STEPS, "rows": [" ".join(map(str, [v] + sq + [1, 1]))
                                                     for v, sq in zip((11, 13), left_sq)]}
    return dict(result, per_vehicle_subsets=rows)


def test_paired_differences_on_the_maneuver_subsets():
    bat = [with_subsets(r, [[4.0, 9.0], [4.0, 9.0]]) for r in BAT]
    cv = with_subsets(CV, [[1.0, 1.0], [1.0, 4.0]])          # cv better than bat on left changes
    text = render_group(bat + [cv], "md", reference="bat", n_boot=200)
    block = text.split("### RMSE difference to bat per horizon on the maneuver subsets")[1]
    assert "the subset's test vehicles" in block and "Subset sizes per horizon — keep: N = " in block
    rows = {line.split("|")[1].strip(): line for line in block.splitlines() if line.startswith("| ")}
    # left: cv's RMSE sqrt((1 + 1) / 2) = 1 and sqrt((1 + 4) / 2) against bat's 2 and 3 on both vehicles
    assert "| -1.00 [" in rows["left"] and f"| {math.sqrt(2.5) - 3:+.2f} [" in rows["left"]
    diff, low, high = paired_bootstrap([cv], bat, n_boot=200, subset="left")
    # the same as a paired bootstrap of results whose only vehicles are those of the subset
    only_left = [dict(r, per_vehicle=r["per_vehicle_subsets"]["left"]) for r in [cv] + bat]
    np.testing.assert_array_equal(np.array([diff, low, high]),
                                  np.array(paired_bootstrap(only_left[:1], only_left[1:], n_boot=200)))
    keep = rows["keep"].split("|")[4:6]                      # keep is overall here: the overall differences
    overall = text.split("### RMSE difference to bat per horizon (overall)")[1].split("###")[0]
    cv_overall = next(line for line in overall.splitlines() if line.startswith("| cv"))
    assert keep == cv_overall.split("|")[3:5]


def test_seed_bootstrap_on_a_subset_reads_the_subset_vehicles_sums():
    bat = [with_subsets(r, [[4.0 + r["seed"], 9.0], [1.0, 9.0 - r["seed"]]]) for r in BAT]
    only_left = [dict(r, per_vehicle=r["per_vehicle_subsets"]["left"]) for r in bat]
    np.testing.assert_array_equal(np.array(seed_bootstrap(bat, n_boot=100, subset="left")),
                                  np.array(seed_bootstrap(only_left, n_boot=100)))
    assert not np.array_equal(seed_bootstrap(bat, n_boot=100, subset="left")[1], seed_bootstrap(bat, n_boot=100)[1])


def test_paired_subsets_are_left_out_with_a_note_for_results_without_their_sums():
    text = render_group([with_subsets(r, [[1.0, 1.0], [1.0, 1.0]]) for r in BAT] + [CV], "md", reference="bat",
                        n_boot=50)
    assert "RMSE difference to bat per horizon (overall)" in text
    assert "on the maneuver subsets: not shown" in text and ": cv seed 0; `bench rescore" in text
    assert "### RMSE difference to bat per horizon on the maneuver subsets" not in text


def test_runner_per_subset_vehicle_sums_add_up_to_each_subset(ngsim_dir, tmp_path):
    assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out",
                 str(tmp_path / "r"), "--no-progress", "--bootstrap", "5"]) == 0
    (path,) = (tmp_path / "r").glob("*.json")
    result = json.loads(path.read_text())
    assert set(result["per_vehicle_subsets"]) == set(SUBSETS)
    for name in SUBSETS:
        split, pv = result["splits"][name], result["per_vehicle_subsets"][name]
        vehicles, sq, count = read_vehicle_sums(pv)
        assert len(vehicles) == split["n_vehicles"]
        np.testing.assert_allclose(sq.sum(0), np.asarray(split["sums"]["sq_err"])[pv["steps"]], rtol=1e-6)
        assert count.sum(0).tolist() == split["n"]
