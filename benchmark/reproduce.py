"""`bench reproduce SUITE`: the BAT paper's experiment suites under one stated protocol.

Suites register as `Suite` objects in the entry-point group `bench.suites`; those of the BAT paper
(table1, table2, table3, threshold, fraction) live in `bat.suites`. Each suite
writes its results, the leaderboard tables (with the paper's reported rows, labelled "reported"),
and paired-bootstrap comparisons against the best model, and states protocol and profile in every
caption.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from benchmark.audit import best_vs_rest, render_comparisons
from benchmark.errors import UnknownName
from benchmark.files import write_text_atomic
from benchmark.leaderboard import group_basename, group_results, write_leaderboards
from benchmark.runner import RunConfig, run, validate
from benchmark.storage import check_writable_dir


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


def suite(name: str) -> Suite:
    """A registered suite; UnknownName lists them all."""
    from benchmark import registry

    if name not in registry.names("suite"):
        raise UnknownName("suite", name, registry.names("suite"))
    return registry.load("suite", name)


def suite_configs(name: str, base: RunConfig) -> list[RunConfig]:
    """The run configurations of one suite."""
    return suite(name).configs(base)


def reproduce(name: str, base: RunConfig, tables_dir: Path, n_boot: int = 1000) -> list[Path]:
    chosen = suite(name)
    configs = chosen.configs(base)
    for cfg in configs:                  # every setting of every run checked before the first trains
        validate(cfg)
    check_writable_dir(tables_dir, "--tables")
    results = []
    for cfg in configs:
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
            write_text_atomic(path, path.read_text() + extra)
    return written
