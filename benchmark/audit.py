"""Re-scoring stored predictions: the convention audit and paired significance.

`audit` re-scores every stored run under each evaluation switch and under the "as released"
combination of the BAT code (oracle maneuvers, polar error, window-averaged horizons) and
reports how much each moves the RMSE. `compare` gives paired bootstrap intervals of the RMSE
difference between two models on the same test samples.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tabulate import tabulate

from benchmark import metrics
from benchmark.errors import BenchError
from benchmark.predictions import as_prediction, load_predictions
from benchmark.protocol import AS_RELEASED, Protocol
from benchmark.scoring import SampleScores, score_arrays

SWITCHES = (
    ("as run", {}),
    ("mode=oracle", {"mode": "oracle"}),
    ("mode=best-of-k", {"mode": "best-of-k"}),
    ("error_frame=polar", {"error_frame": "polar"}),
    ("horizon=window", {"horizon": "window"}),
    ("as released", AS_RELEASED),
)
CHUNK = 20_000


def protocol_of(result: dict) -> Protocol:
    return Protocol.from_dict(result["protocol"])


def stored(result: dict, runs_dir: Path) -> dict:
    """The stored prediction arrays of a result, or BenchError naming the missing directory."""
    directory = Path(runs_dir) / result.get("predictions", "")
    if not result.get("predictions") or not directory.is_dir():
        raise BenchError(f"{directory}: no stored predictions for {result['model']} (rerun `bench run`)")
    return load_predictions(directory)


def rescore(arrays: dict, protocol: Protocol) -> SampleScores:
    """Per-sample scores of stored predictions under `protocol`, in chunks of CHUNK samples."""
    n = len(arrays["fut"])
    parts = []
    for start in range(0, n, CHUNK):
        rows = slice(start, min(n, start + CHUNK))
        parts.append(score_arrays(as_prediction(arrays, rows), arrays["fut"][rows], arrays["fut_mask"][rows],
                                  arrays["lat"][rows], arrays["lon"][rows], arrays["subset"][rows], protocol,
                                  arrays["ids"][rows]))
    return SampleScores.concatenate(parts)


def horizon_rmse(scores: SampleScores, protocol: Protocol) -> np.ndarray:
    sq_sum, count = metrics.masked_sums(scores.sq, scores.mask)
    return metrics.at_horizons(metrics.rmse_from_sums(sq_sum, count), protocol.horizon_steps, protocol.horizon)


def audit(results: list[dict], runs_dir: Path) -> list[dict]:
    """[{model, switch, rmse (H,), delta (H,) vs 'as run'}]; rmse None where a switch does not apply
    (oracle needs a model whose modes are maneuvers)."""
    rows = []
    labels = [_label(r) for r in results]
    for result in results:
        # several seeds of one configuration: each seed's rows are named by it
        label = _label(result) + (f" seed {result['seed']}" if labels.count(_label(result)) > 1 else "")
        arrays = stored(result, runs_dir)
        base = protocol_of(result)
        reference = None
        for name, changes in SWITCHES:
            try:
                rmse = horizon_rmse(rescore(arrays, base.replace(**changes)), base.replace(**changes))
            except ValueError:                                    # e.g. oracle without maneuver modes
                rmse = None
            if reference is None:
                reference = rmse
            delta = None if rmse is None else rmse - reference
            rows.append({"model": label, "switch": name, "rmse": rmse, "delta": delta})
    return rows


def _label(result):
    return f"{result['model']} [{result['variant']}]" if result.get("variant") else result["model"]


def captioned_table(rows, heads, fmt: str, caption: str) -> str:
    """A captioned GitHub-Markdown or booktabs-LaTeX table."""
    text = tabulate(rows, headers=heads, tablefmt={"md": "github", "tex": "latex_booktabs"}[fmt],
                    disable_numparse=True)
    if fmt == "tex":
        return f"\\begin{{table}}[t]\n\\centering\n\\caption{{{caption}}}\n{text}\n\\end{{table}}\n"
    return f"{caption}\n\n{text}\n"


def _cells(values, signed=False):
    return [f"{v:+.2f}" if signed else f"{v:.2f}" for v in values]


def render_audit(rows: list[dict], horizons: list, fmt: str, caption: str) -> str:
    heads = ["model", "scoring"] + [f"{h:g} s" for h in horizons] + [f"Δ {h:g} s" for h in horizons]
    table = []
    for r in rows:
        if r["rmse"] is None:
            table.append([r["model"], r["switch"]] + ["n/a"] * (2 * len(horizons)))
        else:
            table.append([r["model"], r["switch"]] + _cells(r["rmse"]) + _cells(r["delta"], True))
    return captioned_table(table, heads, fmt, caption)


def compare(result_a: dict, result_b: dict, runs_dir: Path, n_boot: int = 1000, seed: int = 0) -> dict:
    """Paired bootstrap of RMSE(a) - RMSE(b) per horizon on their common test samples."""
    a, b = stored(result_a, runs_dir), stored(result_b, runs_dir)
    if a["ids"].shape != b["ids"].shape or not np.array_equal(a["ids"], b["ids"]):
        raise BenchError(f"{_label(result_a)} and {_label(result_b)} were not scored on the same test samples")
    protocol = protocol_of(result_a)
    sa, sb = rescore(a, protocol), rescore(b, protocol)
    diff, low, high = metrics.paired_bootstrap_diff(sa.sq, sb.sq, sa.mask, protocol.horizon_steps,
                                                    protocol.horizon, n_boot, seed, groups=sa.vehicle)
    return {"a": _label(result_a), "b": _label(result_b), "diff": diff, "low": low, "high": high}


def render_comparisons(comparisons: list[dict], horizons: list, fmt: str, caption: str) -> str:
    """Δ RMSE (a - b) with its 95 % paired interval per horizon; * where the interval excludes 0."""
    heads = ["a", "b"] + [f"{h:g} s" for h in horizons]
    rows = []
    for c in comparisons:
        cells = []
        for d, lo, hi in zip(c["diff"], c["low"], c["high"]):
            star = "*" if lo > 0 or hi < 0 else ""
            cells.append(f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]{star}")
        rows.append([c["a"], c["b"]] + cells)
    return captioned_table(rows, heads, fmt, caption)


def best_vs_rest(results: list[dict], runs_dir: Path, n_boot: int = 1000, seed: int = 0) -> list[dict]:
    """Each model against the one with the lowest RMSE at the last horizon (a = other, b = best)."""
    def last(r):
        v = r["splits"]["overall"]["rmse_m"][-1]
        return np.inf if v is None else v
    best = min(results, key=last)
    return [compare(r, best, runs_dir, n_boot, seed) for r in results if r is not best]


def rescore_file(path: Path, n_boot: int = 200) -> dict:
    """Recompute the `splits` section of a stored result from its stored predictions (same
    protocol, current scoring code) and rewrite the file atomically; training is not redone."""
    from benchmark.results import git_commit, read_result, subset_vehicle_sums, vehicle_sums, write_json
    from benchmark.scoring import summarise

    path = Path(path)
    result = read_result(path)
    protocol = protocol_of(result)
    scores = rescore(stored(result, path.parent), protocol)
    result["splits"] = summarise(scores, protocol, n_boot=n_boot, seed=result["seed"])
    result["per_vehicle"] = vehicle_sums(scores, protocol)
    result["per_vehicle_subsets"] = subset_vehicle_sums(scores, protocol)
    result["rescored"] = {"git_commit": git_commit(), "n_boot": n_boot}
    write_json(path, result)
    return result
