"""BAT's figures for `bench plot` (entry-point group `bench.figures`).

- threshold: BAT's RMSE per horizon for the graph distance thresholds 0 / 25 / 50 ft (the
  paper's Fig. 2), from the results of `bench reproduce threshold` (or any BAT runs that differ
  only in `radius_ft` and seed; a threshold with several seeds is drawn as their mean).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from benchmark.errors import BenchError
from benchmark.leaderboard import group_results, label
from benchmark.plots import _context, _one_group, _rmse_and_band, _rmse_rule, _save, plt
from benchmark.units import FT


def radius_ft(result: dict) -> float | None:
    """The graph distance threshold (ft) of a result: its `radius_ft` option, else the model's default.

    None when the model has no such option. The default comes from the registered class, so a
    plain `bench run --models bat` counts as its default threshold (25 ft).
    """
    options = result.get("model_options") or {}
    if "radius_ft" in options:
        value = options["radius_ft"]
    else:
        from benchmark import registry
        value = (getattr(registry.model(result["model"]), "option_defaults", None) or {}).get("radius_ft")
        if value is None:
            return None
    try:
        return float(value)
    except (TypeError, ValueError):
        raise BenchError(f"result {label(result)}: radius_ft = {value!r} is not a number") from None


def threshold_results(results: list[dict], model: str = "bat") -> dict[float, list[dict]]:
    """{radius_ft: its results, by seed} of `model`'s runs that differ only in radius_ft and seed;
    BenchError otherwise (or for two results of one threshold and seed)."""
    runs = [r for r in results if r["model"] == model]
    if runs:
        _one_group(runs, "threshold plot")
    by_radius: dict[float, list[dict]] = {}
    for r in runs:
        radius = radius_ft(r)
        same = by_radius.setdefault(radius, [])
        twin = next((o for o in same if o["seed"] == r["seed"]), None)
        if twin is not None:
            raise BenchError(f"threshold plot: two {model} results with radius_ft = {radius:g} and seed {r['seed']} "
                             f"({label(twin)}; {label(r)}); pass one per threshold and seed")
        same.append(r)
    if len(by_radius) < 2:
        found = ", ".join(f"{k:g}" for k in sorted(by_radius)) or "none"
        raise BenchError(f"threshold plot needs {model} results for at least two radius_ft values "
                         f"(e.g. --set {model}.radius_ft=0, 25, 50); found: {found}")
    others = {_other_settings(r) for cell in by_radius.values() for r in cell}
    if len(others) > 1:
        raise BenchError(f"threshold plot: the {model} results differ in more than radius_ft and seed: "
                         f"{' | '.join(sorted(others))}")
    return {radius: sorted(cell, key=lambda r: r["seed"]) for radius, cell in sorted(by_radius.items())}


def _other_settings(result: dict) -> str:
    options = {k: v for k, v in (result.get("model_options") or {}).items() if k != "radius_ft"}
    shown = ", ".join(f"{k}={v}" for k, v in sorted(options.items())) or "none"
    return f"other model options: {shown}; training fraction {result['train_fraction']:.0%}"


def threshold_bar(cell: list[dict], split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rmse, low, high) in metres per horizon of one threshold's results: one seed, its RMSE and
    bootstrap interval over test vehicles; several, the mean over the seeds with the two-level
    interval over seeds and test vehicles (`benchmark.leaderboard.seed_bootstrap`)."""
    if len(cell) == 1:
        return _rmse_and_band(cell[0], split)
    from benchmark.leaderboard import seed_bootstrap

    return tuple(np.asarray(v, float) for v in seed_bootstrap(cell, subset=None if split == "overall" else split))


def _seeds_shown(cell: list[dict]) -> str:
    from benchmark.leaderboard import seeds_text

    seeds = [r["seed"] for r in cell]
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"mean of {seeds_text(seeds)} seeds"


def plot_threshold(results: list[dict], out: Path, model: str = "bat", split: str = "overall") -> list[Path]:
    """Grouped bars: `model`'s RMSE (m) per horizon for each graph threshold radius_ft, 95 % interval
    bars; a threshold run with several seeds is drawn as their mean (`threshold_bar`)."""
    runs = threshold_results(results, model)
    every = [r for cell in runs.values() for r in cell]
    dataset, protocol_name, profile = next(iter(group_results(every)))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    width = 0.8 / len(runs)
    for i, (radius, cell) in enumerate(runs.items()):
        horizons = np.asarray(cell[0]["horizons_s"], float)
        rmse, low, high = threshold_bar(cell, split)
        centre = np.arange(len(horizons)) + (i - (len(runs) - 1) / 2) * width
        ax.bar(centre, rmse, width, yerr=np.stack([rmse - low, high - rmse]), capsize=2,
               label=f"r = {radius:g} ft ({radius * FT:.1f} m), {_seeds_shown(cell)}")
    ax.set_xticks(np.arange(len(horizons)), [f"{h:g}" for h in horizons])
    ax.set(xlabel="prediction horizon (s)", ylabel="RMSE (m)",
           title=f"{model}: graph distance threshold ablation ({split} test set)")
    ax.grid(axis="y", alpha=0.3)
    pooled = any(len(cell) > 1 for cell in runs.values())
    ax.legend(title="threshold (error bars: 95 % bootstrap interval)", fontsize=8)
    band = "over test vehicles" + (" and, for a mean over seeds, over seeds" if pooled else "")
    caption = (f"{_context(dataset, protocol_name)}, profile {profile}; split {split}; error bars: 95 % "
               f"interval {band}; {_rmse_rule(every[0])} {_other_settings(every[0])}.")
    return _save(fig, out, caption)
