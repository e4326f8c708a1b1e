"""`bench reproduce SUITE`: the BAT paper's experiment suites under one stated protocol.

Built in: table1 / table2, every baseline and BAT, plus BAT trained on 25 % of the training split.
Suites that belong to one model live in its package and register as `Suite` objects in the
entry-point group `bench.suites` (BAT's table3, threshold and fraction: `bat.suites`). Each suite
writes its results, the leaderboard tables (with the paper's reported rows, labelled "reported"),
and paired-bootstrap comparisons against the best model, and states protocol and profile in every
caption.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from benchmark.audit import best_vs_rest, render_comparisons
from benchmark.errors import UnknownName
from benchmark.leaderboard import group_basename, group_results, write_leaderboards
from benchmark.runner import RunConfig, run

BASELINES = ["cv", "immkf", "slstm", "cslstm", "cslstm-m", "bat"]


@dataclass(frozen=True)
class Suite:
    """An experiment suite, built in or registered in the entry-point group `bench.suites`.

    configs(base) -> the run configurations (sharing `base`'s dataset, seed, profile unless the
    suite says otherwise); extra(group_key, fmt) -> text appended to each group's table in format
    "md" or "tex" ("" for nothing), where group_key = (dataset, protocol name, profile).
    """

    description: str
    configs: Callable[[RunConfig], list[RunConfig]]
    extra: Callable[[tuple, str], str] | None = None


def _comparison(base: RunConfig) -> list[RunConfig]:
    return [dataclasses.replace(base, models=BASELINES), dataclasses.replace(base, models=["bat"], train_fraction=0.25)]


BUILTIN = {name: Suite("every baseline and BAT, plus BAT on 25 % of the training split", _comparison)
           for name in ("table1", "table2")}


def suite(name: str) -> Suite:
    """A built-in or registered suite; UnknownName lists them all."""
    from benchmark import registry

    if name in BUILTIN:
        return BUILTIN[name]
    if name not in registry.names("suite"):
        raise UnknownName("suite", name, sorted(set(BUILTIN) | set(registry.names("suite"))))
    return registry.load("suite", name)


def suite_configs(name: str, base: RunConfig) -> list[RunConfig]:
    """The run configurations of one suite."""
    return suite(name).configs(base)


def reproduce(name: str, base: RunConfig, tables_dir: Path, n_boot: int = 1000) -> list[Path]:
    chosen = suite(name)
    results = []
    for cfg in chosen.configs(base):
        results += run(cfg)
    tables_dir = Path(tables_dir)
    written = write_leaderboards(results, tables_dir)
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
            if chosen.extra is not None:
                extra += "\n" + chosen.extra(key, fmt)
            path.write_text(path.read_text() + extra)
    return written
