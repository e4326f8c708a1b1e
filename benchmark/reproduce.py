"""`bench reproduce SUITE`: the BAT paper's experiment suites under one stated protocol.

table1 / table2: every baseline and BAT, plus BAT trained on 25 % of the training split;
table3: the ablations A-E; threshold: BAT with r = 0 / 25 / 50 ft; fraction: BAT on 25 / 50 /
100 % of the training split. Each suite writes its results, the leaderboard tables (with the
paper's reported rows, labelled "reported"), and paired-bootstrap comparisons against the best
model, and states protocol and profile in every caption.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from benchmark.audit import best_vs_rest, captioned_table, render_comparisons
from benchmark.errors import UnknownName
from benchmark.leaderboard import group_basename, group_results, read_reported, write_leaderboards
from benchmark.runner import RunConfig, run, validate

BASELINES = ["cv", "immkf", "slstm", "cslstm", "cslstm-m", "bat"]
ABLATIONS = ["bat-cartesian", "bat-nobehavior", "bat-nointeraction", "bat-nopriority", "bat"]


def suite_configs(suite: str, base: RunConfig) -> list[RunConfig]:
    """The run configurations of one suite, all sharing `base`'s dataset, protocol, seed, profile."""
    def cfg(**changes):
        return dataclasses.replace(base, **changes)

    if suite in ("table1", "table2"):
        return [cfg(models=BASELINES), cfg(models=["bat"], train_fraction=0.25)]
    if suite == "table3":
        return [cfg(models=ABLATIONS)]
    if suite == "threshold":
        return [cfg(models=["bat"], sets=dict(base.sets, **{"bat.radius_ft": str(r)})) for r in (0, 25, 50)]
    if suite == "fraction":
        return [cfg(models=["bat"], train_fraction=f) for f in (0.25, 0.5, 1.0)]
    raise UnknownName("suite", suite, ["table1", "table2", "table3", "threshold", "fraction"])


def reported_ablations(dataset_label: str, fmt: str) -> str:
    rows = [r for r in read_reported("table3") if r["dataset"] == dataset_label]
    if not rows:
        return ""
    heads = ["horizon (s)", "A cartesian", "B no behavior", "C no interaction", "D no priority", "E full"]
    table = [[r["horizon_s"], r["A_cartesian"], r["B_no_behavior"], r["C_no_interaction"], r["D_no_priority"],
              r["E_full"]] for r in rows]
    cap = f"Reported by the BAT paper (Table 3, {dataset_label}, RMSE in m, its own conventions; not ranked)."
    text = captioned_table(table, heads, fmt, cap)
    return text if fmt == "tex" else f"### Reported ablations\n\n{text}"


def reproduce(suite: str, base: RunConfig, tables_dir: Path, n_boot: int = 1000) -> list[Path]:
    configs = suite_configs(suite, base)
    for cfg in configs:                  # every setting of every run checked before the first trains
        validate(cfg)
    results = []
    for cfg in configs:
        results += run(cfg)
    tables_dir = Path(tables_dir)
    written = write_leaderboards(results, tables_dir)
    from benchmark.leaderboard import reported_as

    for key, group in group_results(results).items():
        horizons = group[0]["horizons_s"]
        comparisons = best_vs_rest(group, base.out, n_boot=n_boot, seed=base.seed) if len(group) > 1 else []
        for fmt in ("md", "tex"):
            path = tables_dir / f"{group_basename(key)}.{fmt}"
            extra = ""
            if comparisons:
                cap = (f"Paired bootstrap over test vehicles ({n_boot} resamples, seed {base.seed}) of RMSE(a) - "
                       "RMSE(b) in m on the same test samples, b = the model with the lowest last-horizon RMSE; "
                       "95 % interval; * = interval excludes 0.")
                extra += ("\n### Paired differences\n\n" if fmt == "md" else "\n") + render_comparisons(
                    comparisons, horizons, fmt, cap)
            if suite == "table3":
                extra += "\n" + reported_ablations((reported_as(key[0])[0] or ""), fmt)
            path.write_text(path.read_text() + extra)
    return written
