"""Paper-style figures from stored results and predictions (matplotlib Agg, PNG and PDF).

- `plot_rmse`: RMSE against horizon per model / variant with the 95 % bootstrap band.
- `plot_mixture_heatmap`: one sample's Gaussian-mixture density at 1..5 s (the BAT paper's Fig. 4).
- `plot_attention_scene`: one scene, neighbours shaded by BAT's attention weights (Fig. 5).

Figures that belong to one model live in its package and register in the entry-point group
`bench.figures` (BAT's threshold figure: `bat.figures`).

Road frame as in the paper's figures: longitudinal y (driving direction) along the horizontal axis,
lateral x on the vertical axis with the right of the driver downwards; metres relative to the ego
at t. Lane lines are drawn 3.7 m apart around the ego, an approximation (stated in each caption):
stored predictions carry no lane geometry.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

from benchmark.errors import require

matplotlib = require("matplotlib", "plot", "bench plot")     # one line naming the extra when missing
matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm, Normalize  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from benchmark.errors import BenchError  # noqa: E402
from benchmark.files import atomic_write  # noqa: E402
from benchmark.leaderboard import group_results, label  # noqa: E402
from benchmark.protocol import SUBSETS  # noqa: E402

LANE_WIDTH_M = 3.7
CAR_LENGTH_M, CAR_WIDTH_M = 4.5, 1.8
LANE_NOTE = f"lane lines {LANE_WIDTH_M} m apart around the ego are approximate"
SUBSET_CODES = {name: code for code, name in enumerate(SUBSETS)}
PICK_RULES = {"lane-change": ("merge", "left", "right"), "keep": ("keep",), "any": SUBSETS}
DENSITY_FLOOR = 1e-5      # log colour scale spans [peak * floor, peak]


# ---------------------------------------------------------------------------- shared helpers

def _figure_paths(out: Path) -> tuple[Path, Path]:
    """`out` without a .png/.pdf suffix, plus each suffix (other dots in the name are kept)."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix.lower() in (".png", ".pdf") else out
    return Path(f"{stem}.png"), Path(f"{stem}.pdf")


def lay_out(fig) -> None:
    """Tight layout above the caption band (the bottom 8 % of the figure)."""
    fig.tight_layout(rect=(0, 0.08, 1, 1))


def _save(fig, out: Path, caption: str) -> list[Path]:
    """Put the wrapped caption under the axes, write PNG (150 dpi) and PDF, close the figure."""
    chars_per_line = int(fig.get_figwidth() * 17)      # ~17 characters per inch at 7 pt
    fig.text(0.01, 0.01, textwrap.fill(caption, chars_per_line), fontsize=7, ha="left", va="bottom")
    lay_out(fig)
    paths = _figure_paths(out)
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    for path in paths:
        with atomic_write(path) as fh:
            fig.savefig(fh, format=path.suffix[1:], dpi=150)
    plt.close(fig)
    return list(paths)


def _context(dataset: str | None, protocol_name: str | None) -> str:
    return f"dataset {dataset or 'not given'}, protocol {protocol_name or 'not given'}"


def _one_group(results: list[dict], what: str) -> tuple:
    """The single (dataset, protocol name, profile) that `results` share, else BenchError."""
    if not results:
        raise BenchError(f"{what}: no results to plot")
    groups = list(group_results(results))
    if len(groups) > 1:
        names = "; ".join(" / ".join(map(str, g)) for g in groups)
        raise BenchError(f"{what}: results span {len(groups)} (dataset / protocol / profile) groups "
                         f"({names}); plot one group at a time")
    return groups[0]


def _floats(values) -> np.ndarray:
    """A JSON list with None for missing values -> float array with NaN."""
    return np.array([np.nan if v is None else v for v in values], float)


def _rmse_and_band(result: dict, split: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rmse, ci low, ci high) in metres per horizon of one result's split."""
    if split not in result["splits"]:
        raise BenchError(f"result {label(result)} has no split '{split}'; "
                         f"splits: {', '.join(result['splits'])}")
    s = result["splits"][split]
    low, high = s["rmse_ci95"]
    return _floats(s["rmse_m"]), _floats(low), _floats(high)


def _sample_row(arrays: dict, sample: int) -> int:
    n = len(arrays["mu"])
    if not 0 <= sample < n:
        raise BenchError(f"sample {sample} out of range: the predictions hold {n} samples (0..{n - 1})")
    return int(sample)


def _draw_lanes(ax, lateral_extent_m: float):
    """Dashed lane lines at +-W/2, +-3W/2, ... up to `lateral_extent_m` (ego centred in its lane)."""
    k = np.arange(np.ceil(lateral_extent_m / LANE_WIDTH_M) + 1)
    edges = np.concatenate([-(k + 0.5), k + 0.5]) * LANE_WIDTH_M
    for x in edges[np.abs(edges) <= lateral_extent_m]:
        ax.axhline(x, color="0.55", lw=0.8, ls="--", zorder=1)


def _road_axes(ax, lateral_extent_m: float):
    """Lateral x on the vertical axis, right of the driver downwards."""
    ax.set_ylim(lateral_extent_m, -lateral_extent_m)
    ax.set_xlabel("longitudinal y (m, driving direction →)")
    ax.set_ylabel("lateral x (m, right of driver ↓)")
    _draw_lanes(ax, lateral_extent_m)


def _legend_below(ax):
    """One-row legend under the x label, so no part of the road is hidden."""
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=5, fontsize=8, frameon=False)


def distinct_colours(n: int) -> list[tuple]:
    """n RGBA colours, no two alike up to 20: tab10 for up to 10 lines, else tab20's dark shades
    first and then its light ones (its neighbours are shades of one hue); repeats beyond 20."""
    if n <= 10:
        return [plt.get_cmap("tab10")(i % 10) for i in range(n)]
    order = list(range(0, 20, 2)) + list(range(1, 20, 2))
    return [plt.get_cmap("tab20")(order[i % 20]) for i in range(n)]


def _step_label(step: int, dt_s: float) -> str:
    return f"{(step + 1) * dt_s:g} s"


# ---------------------------------------------------------------------------- RMSE vs horizon

def plot_rmse(results: list[dict], out: Path, split: str = "overall") -> list[Path]:
    """RMSE (m) against horizon (s), one line per model / variant, with its 95 % band.

    `results` are `bench run` result dicts of one (dataset, protocol, profile) group; `out` is
    the path stem, `.png` and `.pdf` are written. A configuration stored with one seed is drawn
    with its bootstrap band over test vehicles; one with several seeds, on the overall split, as
    the mean over its seeds with the two-level band over seeds and test vehicles (the seed-aware
    leaderboard's `seed_bootstrap`); on a maneuver split, one line per seed. Returns the two paths.
    """
    from benchmark.leaderboard import seed_bootstrap, seed_cells, seeds_text

    dataset, protocol_name, profile = _one_group(results, "RMSE plot")
    fig, ax = plt.subplots(figsize=(10, 4.5))
    pooled = False
    lines = []
    for name, cell in sorted(seed_cells(results).items()):
        horizons = np.asarray(cell[0]["horizons_s"], float)
        if len(cell) > 1 and split == "overall":
            rmse, low, high = (np.asarray(v, float) for v in seed_bootstrap(cell))
            lines.append((horizons, f"{name}, mean of {seeds_text([r['seed'] for r in cell])} seeds", rmse, low, high))
            pooled = True
        else:
            lines += [(horizons, f"{name}, seed {r['seed']}" if len(cell) > 1 else name, *_rmse_and_band(r, split))
                      for r in cell]
    for colour, (horizons, text, rmse, low, high) in zip(distinct_colours(len(lines)), lines):
        ax.plot(horizons, rmse, marker="o", label=text, color=colour)
        ax.fill_between(horizons, low, high, color=colour, alpha=0.2, lw=0)
    ax.set(xlabel="prediction horizon (s)", ylabel="RMSE (m)",
           title=f"RMSE against horizon ({split} test set)")
    ax.set_ylim(0, None)
    ax.grid(alpha=0.3)
    band = "95 % interval over test vehicles" + (" and seeds where several" if pooled else "")
    # Beside the axes, not on them: with a dozen models no corner of the plot is free.
    ax.legend(title="model", fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    caption = (f"{_context(dataset, protocol_name)}, profile {profile}; split {split}; band: {band}; "
               f"{_rmse_rule(results[0])}")
    return _save(fig, out, caption)


def plot_curves(results: list[dict], out: Path) -> list[Path]:
    """Training and validation loss against optimisation step, one panel per training phase.

    Lines: one per trained result (model, variant, seed), solid = validation (the fixed subsample
    the stopping rule reads), dashed = mean training loss since the previous evaluation; a cross
    marks the kept (best) evaluation. Results without a recorded curve (filters) are skipped.
    """
    dataset, protocol_name, profile = _one_group(results, "training-curve plot")
    trained = [r for r in results if (r.get("training") or {}).get("curve")]
    if not trained:
        raise BenchError("training-curve plot: no result holds a training curve (filters have none; "
                         "results written before the curves were recorded need a rerun)")
    phases = sorted({c["phase"] for r in trained for c in r["training"]["curve"]}, key=["mse", "nll"].index)
    fig, axes = plt.subplots(1, len(phases), figsize=(5.5 * len(phases), 4.5), squeeze=False)
    trained.sort(key=lambda r: (label(r), r["seed"]))
    colours = distinct_colours(len(trained))          # one colour per result in every panel
    for ax, phase in zip(axes[0], phases):
        for colour, result in zip(colours, trained):
            curve = [c for c in result["training"]["curve"] if c["phase"] == phase]
            if not curve:
                continue
            x = [c.get("step", c.get("epoch")) for c in curve]
            name = f"{label(result)}, seed {result['seed']}"
            ax.plot(x, [c["val_loss"] for c in curve], label=name, color=colour)
            ax.plot(x, [c["train_loss"] for c in curve], ls="--", color=colour, alpha=0.6)
            best = result["training"].get("best_step")
            if best in x and phase == curve[-1]["phase"] == result["training"]["curve"][-1]["phase"]:
                ax.plot([best], [curve[x.index(best)]["val_loss"]], "x", color=colour, ms=8)
        unit = "step" if "step" in trained[0]["training"]["curve"][0] else "epoch"
        ax.set(xlabel=f"optimisation {unit}", ylabel=f"{phase} loss", title=f"{phase} phase")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, title="solid: validation, dashed: training")
    stops = ", ".join(f"{label(r)} s{r['seed']}: {r['training'].get('stop_reason')}" for r in trained)
    caption = f"{_context(dataset, protocol_name)}, profile {profile}; stopping: {stops}"
    return _save(fig, out, caption)


def _rmse_rule(result: dict) -> str:
    p = result["protocol"]
    return f"horizon rule {p['horizon']}, mode selection {p['mode']}, error frame {p['error_frame']}."


# ---------------------------------------------------------------------------- mixture heat map

def mixture_density(mu, sigma, rho, probs, points) -> np.ndarray:
    """Gaussian-mixture density (m^-2) of the K modes at P points, for S steps at once.

    mu, sigma (K, S, 2) means and standard deviations in metres; rho (K, S); probs (K,);
    points (P, 2) in the same (x, y) frame. Returns (S, P).
    """
    d = (points[None, None, :, :] - mu[:, :, None, :]) / sigma[:, :, None, :]      # (K, S, P, 2)
    r = rho[:, :, None]
    one_minus = 1.0 - r ** 2
    quad = (d[..., 0] ** 2 + d[..., 1] ** 2 - 2 * r * d[..., 0] * d[..., 1]) / one_minus
    norm = 2 * np.pi * sigma[..., 0] * sigma[..., 1] * np.sqrt(1.0 - rho ** 2)      # (K, S)
    dens = np.exp(-0.5 * quad) / norm[:, :, None]
    return np.einsum("k,ksp->sp", probs, dens)


def default_steps(fut_len: int, dt_s: float) -> list[int]:
    """0-based future steps at whole seconds (1 s, 2 s, ...) within `fut_len` steps of `dt_s`."""
    per_second = round(1.0 / dt_s)
    return list(range(per_second - 1, fut_len, per_second))


def _grid(arrays: dict, row: int, steps: list[int], cells: int = 300):
    """Grid (x lateral, y longitudinal) in metres covering history, future and +-3 sigma of modes."""
    mu, sigma = arrays["mu"][row][:, steps], arrays["sigma"][row][:, steps]
    pts = np.concatenate([(mu - 3 * sigma).reshape(-1, 2), (mu + 3 * sigma).reshape(-1, 2),
                          arrays["hist"][row], arrays["fut"][row][arrays["fut_mask"][row]]])
    lat = max(np.abs(pts[:, 0]).max() + 1.0, 2 * LANE_WIDTH_M)
    lon = np.linspace(pts[:, 1].min() - 2.0, pts[:, 1].max() + 2.0, cells)
    return np.linspace(-lat, lat, cells // 3), lon


def plot_mixture_heatmap(arrays: dict, sample: int, out: Path, protocol_name: str, *,
                         dataset: str | None = None, model: str | None = None,
                         dt_s: float = 0.2, steps: list[int] | None = None) -> list[Path]:
    """Heat map of one sample's predicted mixture, summed over modes and over `steps`.

    `arrays` as from `benchmark.predictions.load_predictions`; `steps` are 0-based future steps
    (default: every whole second, 1..5 s at dt_s = 0.2 s). Log colour scale. Overlaid: the history,
    the observed future and the most probable mode's mean path with its means at `steps`.
    """
    row = _sample_row(arrays, sample)
    mu, sigma, rho, probs = (np.asarray(arrays[k][row], float) for k in ("mu", "sigma", "rho", "probs"))
    steps = default_steps(mu.shape[1], dt_s) if steps is None else list(steps)
    if not steps or min(steps) < 0 or max(steps) >= mu.shape[1]:
        raise BenchError(f"heat map steps {steps} must lie in 0..{mu.shape[1] - 1}")
    lat, lon = _grid(arrays, row, steps)
    xx, yy = np.meshgrid(lat, lon, indexing="ij")                                   # (Lat, Lon)
    points = np.stack([xx.ravel(), yy.ravel()], 1)
    density = mixture_density(mu[:, steps], sigma[:, steps], rho[:, steps], probs, points).sum(0)
    density = density.reshape(xx.shape)

    fig, ax = plt.subplots(figsize=(11, 4))
    peak = density.max()
    mesh = ax.pcolormesh(lon, lat, np.ma.masked_less(density, peak * DENSITY_FLOOR), shading="auto",
                         cmap="magma", norm=LogNorm(peak * DENSITY_FLOOR, peak), zorder=0)
    fig.colorbar(mesh, ax=ax, label="mixture density summed over steps (m$^{-2}$)", pad=0.01)
    _road_axes(ax, lat[-1])
    _draw_paths(ax, arrays, row, mu, probs, steps, dt_s)
    ax.set_title(f"Predicted Gaussian mixture of sample {row} at "
                 f"{', '.join(_step_label(s, dt_s) for s in steps)}")
    _legend_below(ax)
    caption = (f"{_context(dataset, protocol_name)}; model {model or 'not given'}; sample {row} "
               f"(ids {_ids(arrays, row)}); K = {len(probs)}, mode probabilities "
               f"{', '.join(f'{p:.2f}' for p in probs)}; {LANE_NOTE}.")
    return _save(fig, out, caption)


def _draw_paths(ax, arrays, row, mu, probs, steps, dt_s):
    hist, fut, mask = arrays["hist"][row], arrays["fut"][row], arrays["fut_mask"][row]
    best = int(np.argmax(probs))
    ax.plot(hist[:, 1], hist[:, 0], color="tab:blue", lw=2, label=f"history ({(len(hist) - 1) * dt_s:g} s)")
    ax.plot(fut[mask, 1], fut[mask, 0], color="tab:green", lw=2, ls="--", label="observed future")
    ax.plot(mu[best, :, 1], mu[best, :, 0], color="tab:cyan", lw=1.5,
            label=f"most probable mode {best} (p = {probs[best]:.2f}) mean")
    ax.scatter(mu[best, steps, 1], mu[best, steps, 0], color="tab:cyan", s=18, zorder=3)
    ax.scatter([0], [0], marker="s", color="tab:blue", s=30, zorder=3, label="ego at t")


def _ids(arrays: dict, row: int) -> str:
    return "/".join(str(int(v)) for v in arrays["ids"][row]) if "ids" in arrays else "not stored"


# ---------------------------------------------------------------------------- attention scene

def plot_attention_scene(arrays: dict, sample: int, out: Path, protocol_name: str | None = None, *,
                         dataset: str | None = None, model: str | None = None) -> list[Path]:
    """One scene: ego at the origin, present neighbours as 4.5 x 1.8 m boxes shaded by attention.

    Draws the ego history, observed future and most probable mode's mean path. Stored predictions
    hold neighbour positions at t only (`nbr_pos`), so neighbour histories are not drawn.
    BenchError if `arrays` has no `attention` (only BAT with its priority module stores it).
    """
    if "attention" not in arrays:
        raise BenchError(f"{'the predictions of ' + model if model else 'these predictions'} store no 'attention' "
                         "weights: only a model with an attention over its neighbours writes them (BAT with its "
                         "priority-aware module; not its ablations C and D)")
    row = _sample_row(arrays, sample)
    present = np.asarray(arrays["nbr_mask"][row], bool)
    positions = np.asarray(arrays["nbr_pos"][row])[present]             # (M, 2) x lateral, y longitudinal
    weights = np.asarray(arrays["attention"][row])[present]             # (M,)
    mu, probs = np.asarray(arrays["mu"][row], float), np.asarray(arrays["probs"][row], float)

    fig, ax = plt.subplots(figsize=(11, 4))
    norm = Normalize(0.0, max(float(weights.max(initial=0.0)), 1e-12))
    _draw_cars(ax, positions, weights, norm)
    _draw_scene_paths(ax, arrays, row, mu, probs)
    lateral = max(np.abs(positions[:, 0]).max(initial=0.0) + CAR_WIDTH_M, 2 * LANE_WIDTH_M)
    _road_axes(ax, lateral)
    mappable = plt.cm.ScalarMappable(norm=norm, cmap="Reds")
    fig.colorbar(mappable, ax=ax, label="attention weight", pad=0.01, fraction=0.03)
    ax.set_title(f"Scene of sample {row}: {len(weights)} neighbours shaded by attention weight")
    _legend_below(ax)
    caption = (f"{_context(dataset, protocol_name)}; model {model or 'not given'}; sample {row} "
               f"(ids {_ids(arrays, row)}); boxes {CAR_LENGTH_M} x {CAR_WIDTH_M} m centred on each "
               f"neighbour's stored position at t (vehicle sizes not stored); axes not to the same scale; "
               f"{LANE_NOTE}.")
    return _save(fig, out, caption)


def _draw_cars(ax, positions, weights, norm):
    """Neighbours shaded by weight; the ego as a blue box at the origin. positions (M, 2) (x, y)."""
    cmap = plt.cm.Reds
    for (x, y), w in zip(positions, weights):
        ax.add_patch(Rectangle((y - CAR_LENGTH_M / 2, x - CAR_WIDTH_M / 2), CAR_LENGTH_M, CAR_WIDTH_M,
                               facecolor=cmap(norm(w)), edgecolor="black", lw=0.8, zorder=2))
        ax.annotate(f"{w:.2f}", (y, x + CAR_WIDTH_M / 2 + 0.2), ha="center", va="top", fontsize=7, zorder=4)
    ax.add_patch(Rectangle((-CAR_LENGTH_M / 2, -CAR_WIDTH_M / 2), CAR_LENGTH_M, CAR_WIDTH_M,
                           facecolor="tab:blue", edgecolor="black", lw=0.8, zorder=2, label="ego at t"))


def _draw_scene_paths(ax, arrays, row, mu, probs):
    hist, fut, mask = arrays["hist"][row], arrays["fut"][row], arrays["fut_mask"][row]
    best = int(np.argmax(probs))
    ax.plot(hist[:, 1], hist[:, 0], color="tab:blue", lw=1.5, label="ego history")
    ax.plot(fut[mask, 1], fut[mask, 0], color="black", lw=1.5, ls="--", label="observed future")
    ax.plot(mu[best, :, 1], mu[best, :, 0], color="tab:green", lw=1.5,
            label=f"predicted (mode {best}, p = {probs[best]:.2f})")
    ends = np.concatenate([hist[:, 1], fut[mask, 1], mu[best, :, 1]])
    ax.set_xlim(min(ends.min(), -CAR_LENGTH_M) - 3, max(ends.max(), CAR_LENGTH_M) + 3)


# ---------------------------------------------------------------------------- sample choice

def pick_sample(arrays: dict, rule: str = "lane-change", min_neighbours: int = 3) -> int:
    """First sample (lowest row) of the rule's subsets with >= `min_neighbours` neighbours and a full future.

    rule: 'lane-change' (merge, left or right subset), 'keep' or 'any'. BenchError if none fits.
    """
    if rule not in PICK_RULES:
        raise BenchError(f"unknown sample rule '{rule}'; valid rules: {', '.join(PICK_RULES)}")
    codes = [SUBSET_CODES[name] for name in PICK_RULES[rule]]
    in_subsets = np.isin(arrays["subset"], codes)
    fits = (in_subsets & (np.asarray(arrays["nbr_mask"]).sum(1) >= min_neighbours)
            & np.asarray(arrays["fut_mask"]).all(1))
    if not fits.any():
        raise BenchError(f"no sample fits rule '{rule}' with >= {min_neighbours} neighbours and a full future "
                         f"({in_subsets.sum()} of {len(in_subsets)} samples are in "
                         f"{'/'.join(PICK_RULES[rule])})")
    return int(np.argmax(fits))
