"""BAT's figures for `bench plot` (entry-point group `bench.figures`).

- threshold: BAT's RMSE per horizon for the graph distance thresholds 0 / 25 / 50 ft (the
  paper's Fig. 2), from the results of `bench reproduce threshold` (or any BAT runs that differ
  only in `radius_ft`).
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


def threshold_results(results: list[dict], model: str = "bat") -> dict[float, dict]:
    """{radius_ft: result} of `model`'s runs that differ only in radius_ft; BenchError otherwise."""
    runs = [r for r in results if r["model"] == model]
    if runs:
        _one_group(runs, "threshold plot")
    by_radius: dict[float, dict] = {}
    for r in runs:
        radius = radius_ft(r)
        if radius in by_radius:
            raise BenchError(f"threshold plot: two {model} results with radius_ft = {radius:g} "
                             f"({label(by_radius[radius])}, seed {by_radius[radius]['seed']}; "
                             f"{label(r)}, seed {r['seed']}); pass one per threshold")
        by_radius[radius] = r
    if len(by_radius) < 2:
        found = ", ".join(f"{k:g}" for k in sorted(by_radius)) or "none"
        raise BenchError(f"threshold plot needs {model} results for at least two radius_ft values "
                         f"(e.g. --set {model}.radius_ft=0, 25, 50); found: {found}")
    others = {_other_settings(r) for r in by_radius.values()}
    if len(others) > 1:
        raise BenchError(f"threshold plot: the {model} results differ in more than radius_ft: "
                         f"{' | '.join(sorted(others))}")
    return dict(sorted(by_radius.items()))


def _other_settings(result: dict) -> str:
    options = {k: v for k, v in (result.get("model_options") or {}).items() if k != "radius_ft"}
    shown = ", ".join(f"{k}={v}" for k, v in sorted(options.items())) or "none"
    return (f"other model options: {shown}; training fraction {result['train_fraction']:.0%}; "
            f"seed {result['seed']}")


def plot_threshold(results: list[dict], out: Path, model: str = "bat", split: str = "overall") -> list[Path]:
    """Grouped bars: `model`'s RMSE (m) per horizon for each graph threshold radius_ft, 95 % CI bars."""
    runs = threshold_results(results, model)
    dataset, protocol_name, profile = next(iter(group_results(list(runs.values()))))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    width = 0.8 / len(runs)
    for i, (radius, result) in enumerate(runs.items()):
        horizons = np.asarray(result["horizons_s"], float)
        rmse, low, high = _rmse_and_band(result, split)
        centre = np.arange(len(horizons)) + (i - (len(runs) - 1) / 2) * width
        ax.bar(centre, rmse, width, yerr=np.stack([rmse - low, high - rmse]), capsize=2,
               label=f"r = {radius:g} ft ({radius * FT:.1f} m)")
    ax.set_xticks(np.arange(len(horizons)), [f"{h:g}" for h in horizons])
    ax.set(xlabel="prediction horizon (s)", ylabel="RMSE (m)",
           title=f"{model}: graph distance threshold ablation ({split} test set)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(title="threshold (error bars: 95 % bootstrap CI)", fontsize=8)
    caption = (f"{_context(dataset, protocol_name)}, profile {profile}; split {split}; "
               f"{_rmse_rule(result)} {_other_settings(result)}.")
    return _save(fig, out, caption)


