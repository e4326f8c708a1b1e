"""The BAT paper's experiment suites for `bench reproduce` (entry-point group `bench.suites`).

- table1 / table2: every baseline and BAT, plus BAT trained on 25 % of the training split, under
  the protocol given on the command line (default bat2024), so that all rows share one protocol.
- table3: the ablations A-E of the paper's Table 3, plus BAT "as first implemented": each of
  the four switches of P1-P4 alone (so the audit can say what each one does) and all four together
  (`bat.predictor.FIRST_IMPLEMENTATION`); the paper's reported ablations appended to the table.
- threshold: BAT with the graph distance threshold r = 0 / 25 / 50 ft (the paper's Fig. 2).
- fraction: BAT on 25 / 50 / 100 % of the training split.

Every run of table3, threshold and fraction uses the protocol `bat2024` (3 lateral x 3 longitudinal maneuver
classes, the paper's; P5 of bat.predictor), whatever `--protocol` says; dataset, seed, profile and
other `--set` options come from the command line.
"""

from __future__ import annotations

import dataclasses

from bat.predictor import FIRST_IMPLEMENTATION
from benchmark.audit import captioned_table
from benchmark.leaderboard import read_reported, reported_as
from benchmark.reproduce import Suite
from benchmark.runner import RunConfig

PROTOCOL = "bat2024"
BASELINES = ["cv", "immkf", "slstm", "cslstm", "cslstm-m", "bat"]
ABLATIONS = ["bat-cartesian", "bat-nobehavior", "bat-nointeraction", "bat-nopriority", "bat"]
THRESHOLDS_FT = (0, 25, 50)
FRACTIONS = (0.25, 0.5, 1.0)


def _bat(base: RunConfig, **changes) -> RunConfig:
    return dataclasses.replace(base, protocol=PROTOCOL, **changes)


def _with(base: RunConfig, options: dict) -> dict:
    return dict(base.sets, **{f"bat.{k}": str(v) for k, v in options.items()})


def comparison_configs(base: RunConfig) -> list[RunConfig]:
    return [dataclasses.replace(base, models=BASELINES), dataclasses.replace(base, models=["bat"], train_fraction=0.25)]


def table3_configs(base: RunConfig) -> list[RunConfig]:
    first = [{k: v} for k, v in FIRST_IMPLEMENTATION.items()] + [dict(FIRST_IMPLEMENTATION)]
    return [_bat(base, models=ABLATIONS)] + [_bat(base, models=["bat"], sets=_with(base, o)) for o in first]


def threshold_configs(base: RunConfig) -> list[RunConfig]:
    return [_bat(base, models=["bat"], sets=_with(base, {"radius_ft": r})) for r in THRESHOLDS_FT]


def fraction_configs(base: RunConfig) -> list[RunConfig]:
    return [_bat(base, models=["bat"], train_fraction=f) for f in FRACTIONS]


def reported_ablations(key: tuple, fmt: str) -> str:
    """The paper's Table 3 rows for the group's dataset (its adapter's reported_as), not ranked."""
    dataset_label = reported_as(key[0])[0] or ""
    rows = [r for r in read_reported("table3") if r["dataset"] == dataset_label]
    if not rows:
        return ""
    heads = ["horizon (s)", "A cartesian", "B no behavior", "C no interaction", "D no priority", "E full"]
    table = [[r["horizon_s"], r["A_cartesian"], r["B_no_behavior"], r["C_no_interaction"], r["D_no_priority"],
              r["E_full"]] for r in rows]
    cap = f"Reported by the BAT paper (Table 3, {dataset_label}, RMSE in m, its own conventions; not ranked)."
    text = captioned_table(table, heads, fmt, cap)
    return text if fmt == "tex" else f"### Reported ablations\n\n{text}"


COMPARISON = Suite("every baseline and BAT, plus BAT on 25 % of the training split", comparison_configs)
TABLE3 = Suite("BAT's ablations A-E and BAT as first implemented (protocol bat2024)", table3_configs,
               reported_ablations)
THRESHOLD = Suite("BAT with graph distance thresholds 0 / 25 / 50 ft (protocol bat2024)", threshold_configs)
FRACTION = Suite("BAT on 25 / 50 / 100 % of the training split (protocol bat2024)", fraction_configs)
