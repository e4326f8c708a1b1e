"""Paper-style tables from stored results: Markdown (GitHub) and LaTeX (booktabs).

Measured rows and the paper's reported rows are never ranked together: the best measured value
per column is bold; reported rows come below a rule, marked "reported".
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict
from pathlib import Path

from tabulate import tabulate

from benchmark.errors import BenchError, one_line
from benchmark.files import write_text_atomic
from benchmark.protocol import SUBSETS


def find_reported_dir() -> Path:
    """The folder of the paper's reported numbers (bat2024_*.csv): leaderboards/reported/ of the
    checkout (an editable install runs from it), else the copy a wheel ships as benchmark/_reported/
    (setup.py); that copy's path when neither has them, for read_reported to name."""
    package = Path(__file__).resolve().parent
    for candidate in (package.parent / "leaderboards" / "reported", package / "_reported"):
        if any(candidate.glob("bat2024_*.csv")):
            return candidate
    return package / "_reported"


REPORTED_DIR = find_reported_dir()


def reported_as(dataset: str) -> tuple:
    """(dataset name in the paper's tables, row label) of a registered dataset, from its adapter's
    `reported_as`; (None, None) when it declares none or is not registered here."""
    from benchmark import registry

    if dataset not in registry.names("dataset"):
        return None, None
    return registry.load("dataset", dataset).reported_as or (None, None)


def group_results(results: list[dict]) -> dict:
    """{(dataset, protocol name, profile): [results sorted by model]}."""
    groups = defaultdict(list)
    for r in results:
        groups[(r["dataset"], r["protocol"]["name"], r["profile"])].append(r)
    return {k: sorted(v, key=lambda r: (r["model"], r.get("variant", ""), r.get("train_dataset") or "", r["seed"]))
            for k, v in sorted(groups.items())}


def read_reported(table: str, directory: Path = REPORTED_DIR) -> list[dict]:
    """Rows of leaderboards/reported/bat2024_<table>*.csv as dicts (empty cells -> None)."""
    paths = sorted(directory.glob(f"bat2024_{table}_*.csv"))
    if not paths:
        raise BenchError(f"{directory}: no bat2024_{table}_*.csv, the paper's reported numbers that every table "
                         "shows; reinstall bat-bench (a wheel ships them) or run from a checkout")
    with open(paths[0], newline="") as fh:
        return [{k: (v if v != "" else None) for k, v in row.items()} for row in csv.DictReader(fh)]


def _fmt(value, digits=2):
    return "–" if value is None else f"{value:.{digits}f}"


def _bold_best(rows, first_value_col, fmt, block_col=None):
    """rows of [label..., values...] -> formatted, the column minimum in **bold**.

    With `block_col`, minima are taken within each run of rows sharing that label column.
    """
    if not rows:
        return []
    if block_col is not None:
        blocks = defaultdict(list)
        for r in rows:
            blocks[r[block_col]].append(r)
        return [out for block in blocks.values() for out in _bold_best(block, first_value_col, fmt)]
    n_cols = len(rows[0])
    best = {}
    for c in range(first_value_col, n_cols):
        vals = [r[c] for r in rows if r[c] is not None]
        best[c] = min(vals) if vals else None
    out = []
    for r in rows:
        cells = list(r[:first_value_col])
        for c in range(first_value_col, n_cols):
            text = fmt(r[c])
            cells.append(f"**{text}**" if r[c] is not None and r[c] == best[c] and len(rows) > 1 else text)
        out.append(cells)
    return out


def caption(results: list[dict], what: str, units: str) -> str:
    r = results[0]
    p = r["protocol"]
    models = ", ".join(sorted({label(x) for x in results}))
    n = r["splits"]["overall"]["n"]
    return (f"{what} on {r['dataset']} — protocol {p['name']} (error frame {p['error_frame']}, "
            f"horizon {p['horizon']}, mode {p['mode']}, t_h {p['hist_frames'] / p['rate_hz']:g} s, "
            f"t_f {p['fut_frames'] / p['rate_hz']:g} s), profile {r['profile']}, seed {r['seed']}; "
            f"{units}; test samples per horizon N = {', '.join(map(str, n))}; models: {models}; "
            f"{maneuver_classes(results)}.")


def maneuver_classes(results: list[dict]) -> str:
    """Which maneuver classes (lateral x longitudinal, from each row's protocol) each row used; a row
    uses them when it predicts maneuvers (its results carry a lateral accuracy)."""
    used = defaultdict(set)
    for r in results:
        p = r["protocol"]
        classes = f"{p['num_lat']} x {p['num_lon']}" if "lat_accuracy" in r["splits"]["overall"] else "none"
        used[classes].add(label(r))
    parts = [f"{classes} for {', '.join(sorted(rows))}" for classes, rows in sorted(used.items())]
    return "maneuver classes (lateral x longitudinal): " + "; ".join(parts)


def horizon_headers(results):
    return [f"{h:g} s" for h in results[0]["horizons_s"]]


def label(result) -> str:
    """Row label: the model name, plus its variant (options, training fraction) and, for a model
    trained on another dataset, "trained on A"."""
    parts = [result.get("variant", "")]
    if result.get("train_dataset"):
        parts.append(f"trained on {result['train_dataset']}")
    variant = ", ".join(p for p in parts if p)
    return f"{result['model']} [{variant}]" if variant else result["model"]


def overall_rows(results, key="rmse_m"):
    return [[label(r)] + list(r["splits"]["overall"][key]) for r in results]


def reported_overall(dataset: str, n_horizons: int):
    name, label = reported_as(dataset)
    rows = [row for row in read_reported("table1") if row["dataset"] == name]
    return [[f"{row['model']} ({label})"] + [_num(row.get(f"rmse_{h}s")) for h in range(1, n_horizons + 1)]
            for row in rows]


def reported_maneuver(dataset: str, n_horizons: int):
    name, label = reported_as(dataset)
    if name != "NGSIM":
        return []
    return [[row["split"], f"{row['model']} ({label})"]
            + [_num(row.get(f"rmse_{h}s")) for h in range(1, n_horizons + 1)] for row in read_reported("table2")]


def _num(text):
    return None if text is None else float(text)


def maneuver_rows(results):
    rows = []
    for split in SUBSETS:
        for r in results:
            rows.append([split, label(r)] + list(r["splits"][split]["rmse_m"]))
    return rows


def table_block(title: str, caption_text: str, headers, rows, fmt: str, tablefmt: str) -> str:
    """One titled table with its caption: a Markdown section, or a LaTeX table environment."""
    table = tabulate(rows, headers=headers, tablefmt=tablefmt, disable_numparse=True)
    if fmt == "tex":
        return (f"% {title}\n\\begin{{table}}[t]\n\\centering\n\\caption{{{_tex_escape(caption_text)}}}\n"
                f"{_tex_bold(table)}\n\\end{{table}}\n")
    return f"### {title}\n\n{caption_text}\n\n{table}\n"


def render_group(results: list[dict], fmt: str, reference: str | list[str] | None = None, n_boot: int = 1000) -> str:
    """The overall RMSE, maneuver-subset RMSE and NLL tables of one group, in `fmt`.

    A group that holds several seeds of one configuration is rendered seed-aware (means over
    seeds, two-level bootstrap intervals); with `reference` (a model label, or a list of them), a
    paired-difference table against each follows, in that order.
    """
    if any(len(c) > 1 for c in seed_cells(results).values()):
        text = render_seeded_group(results, fmt, n_boot)
    else:
        text = render_single_seed_group(results, fmt)
    for ref in [reference] if isinstance(reference, str) else (reference or []):
        text += "\n" + render_paired(results, fmt, ref, n_boot)
    return text


def render_single_seed_group(results: list[dict], fmt: str) -> str:
    """One row per result (every configuration run with one seed): today's tables."""
    tablefmt = {"md": "github", "tex": "latex_booktabs"}[fmt]
    heads = horizon_headers(results)
    n_h = len(heads)
    dataset = results[0]["dataset"]
    parts = []

    def n_row(split, lead):
        return lead + [str(n) for n in results[0]["splits"][split]["n"]]

    def emit(title, cap, headers, measured, reported, first_value_col, digits=2):
        block = 0 if first_value_col == 2 else None
        rows = _bold_best(measured, first_value_col, lambda v: _fmt(v, digits), block)
        if block is None:
            rows.append(n_row("overall", ["N (test samples)"]))
        else:                                   # an N row closes each subset's block
            ends = [i for i, r in enumerate(rows) if i + 1 == len(rows) or rows[i + 1][0] != r[0]]
            for i in reversed(ends):
                rows.insert(i + 1, n_row(rows[i][0], [rows[i][0], "N (test samples)"]))
        rows += [list(r[:first_value_col]) + [_fmt(v, digits) for v in r[first_value_col:]] for r in reported]
        parts.append(table_block(title, cap, headers, rows, fmt, tablefmt))

    emit("RMSE per horizon (overall)", caption(results, "RMSE", "metres; reported rows are the paper's "
         "numbers under its own conventions, not ranked"), ["model"] + heads,
         overall_rows(results), reported_overall(dataset, n_h), 1)
    counts = "; ".join(f"{s}: N = {', '.join(map(str, results[0]['splits'][s]['n']))}" for s in SUBSETS)
    emit("RMSE per horizon on the maneuver subsets", caption(results, "RMSE by maneuver subset", "metres")
         + f" Subset sizes per horizon — {counts}.", ["subset", "model"] + heads,
         maneuver_rows(results), reported_maneuver(dataset, n_h), 2)
    emit("NLL per horizon (overall)", caption(results, "Negative log-likelihood", "nats, densities in m^-2 "
         "(NLL in feet = NLL in metres + 2.376)"), ["model"] + heads, overall_rows(results, "nll"), [], 1)
    return "\n".join(parts)


def _tex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("%", r"\%"), ("&", r"\&"), ("#", r"\#"),
                 ("^", r"\^{}"), ("–", "--"), ("—", "---")):
        text = text.replace(a, b)
    return text


def _tex_bold(table: str) -> str:
    import re
    return re.sub(r"\*\*([^*]+)\*\*", r"\\textbf{\1}", table)


def group_basename(key) -> str:
    from benchmark.results import safe_name

    dataset, protocol, profile = key
    return f"{dataset}__{safe_name(protocol)}__{profile}"


SETTINGS_FILE = "leaderboards.toml"


def folder_references(out_dir: Path) -> dict:
    """{profile: [reference models]} from the tables folder's SETTINGS_FILE (its [reference] table:
    a model label or a list of them per profile), so that re-rendering a folder in place reproduces
    its paired comparisons; {} without the file."""
    import tomllib

    path = Path(out_dir) / SETTINGS_FILE
    if not path.exists():
        return {}
    from benchmark.contracts import PROFILES

    try:
        settings = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise BenchError(f"{path}: not valid TOML ({one_line(exc)})") from None
    unknown = sorted(set(settings) - {"reference"})
    if unknown:
        raise BenchError(f"{path}: unknown setting {', '.join(unknown)} (it holds a [reference] table only)")
    table = settings.get("reference", {})

    def labels(value):
        value = [value] if isinstance(value, str) else value
        return value if isinstance(value, list) and value and all(isinstance(v, str) for v in value) else None

    if not isinstance(table, dict) or not all(labels(v) for v in table.values()):
        raise BenchError(f"{path}: [reference] must map profile names to a model label or a list of them, e.g. "
                         "converge = [\"bat\", \"cslstm\"]")
    for profile in table:
        if profile not in PROFILES:
            raise BenchError(f"{path}: [reference] {profile}: not a profile (expected {', '.join(PROFILES)})")
    return {profile: labels(value) for profile, value in table.items()}


def write_leaderboards(results: list[dict], out_dir: Path, reference: str | list[str] | None = None,
                       n_boot: int = 1000, references: dict | None = None) -> list[Path]:
    """Write <dataset>__<protocol>__<profile>.md and .tex per group; return the paths.

    With `reference` (a model label or a list), groups that hold such a model get a paired
    comparison against it; without it, `references` ({profile: [models]}, see
    `folder_references`) names them per profile. A group lacking a reference skips its table."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    groups = group_results(results)
    asked = [reference] if isinstance(reference, str) else reference
    for wanted in asked or []:
        if not any(_is_reference(r, wanted) for g in groups.values() for r in g):
            found = sorted({label(r) for r in results})
            raise BenchError(f"--reference {wanted}: no stored result of that model; models: {', '.join(found)}")
    for profile, wanted in (references or {}).items() if asked is None else ():
        for name in wanted:
            if not any(_is_reference(r, name) for key, g in groups.items() if key[2] == profile for r in g):
                print(f"bench: warning: {SETTINGS_FILE} [reference] {profile}: no stored {profile} result is "
                      f"'{name}', so no table compares with it", file=sys.stderr)
    written = []
    for key, group in groups.items():
        wanted = asked if asked is not None else (references or {}).get(key[2], [])
        ref = [w for w in wanted if any(_is_reference(r, w) for r in group)]
        for fmt in ("md", "tex"):
            path = out_dir / f"{group_basename(key)}.{fmt}"
            text = render_group(group, fmt, reference=ref, n_boot=n_boot)
            if fmt == "md":
                text = f"# {key[0]} — {key[1]} — profile {key[2]}\n\n" + text
            write_text_atomic(path, text)
            written.append(path)
    from benchmark.transfer import write_transfer_tables

    return written + write_transfer_tables(results, out_dir)


# -- several seeds of one configuration ---------------------------------------------------------

BOOT_SEED = 0           # the leaderboard's bootstrap draws are seeded: the same results, the same table
LEVEL = 0.95


def seed_cells(results: list[dict]) -> dict:
    """{row label: [results of that configuration, one per seed, by seed]} in row order."""
    cells: dict = {}
    for r in results:
        cells.setdefault(label(r), []).append(r)
    for lab, cell in cells.items():
        seeds = [r["seed"] for r in cell]
        if len(set(seeds)) != len(seeds):
            raise BenchError(f"{lab}: two stored results with seed {max(set(seeds), key=seeds.count)} in one table "
                             "(the same configuration stored twice under different names?)")
    return {lab: sorted(cell, key=lambda r: r["seed"]) for lab, cell in cells.items()}


def _is_reference(result, reference: str) -> bool:
    return label(result) == reference


def seeds_text(seeds: list) -> str:
    """'1 seed' / '3 (0–2)' / '2 (0, 5)'."""
    seeds = sorted(seeds)
    if len(seeds) == 1:
        return "1 seed"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{len(seeds)} ({seeds[0]}–{seeds[-1]})"
    return f"{len(seeds)} ({', '.join(map(str, seeds))})"


def has_vehicle_sums(result: dict, subset: str | None = None) -> bool:
    """True when `result` stores per-vehicle sums overall (subset None) or of maneuver `subset`."""
    return "per_vehicle" in result if subset is None else subset in (result.get("per_vehicle_subsets") or {})


def _vehicle_sums_of(result: dict, subset: str | None) -> dict:
    return result["per_vehicle"] if subset is None else result["per_vehicle_subsets"][subset]


def vehicle_table(results: list[dict], subset: str | None = None):
    """(vehicles (V,), sq (S, V, C), count (S, V, C), horizon column indices, rule) of the results
    of one or more cells on one test set, every result's per-vehicle sums on the union of vehicles;
    of the whole test set, or of maneuver `subset` (its vehicles only)."""
    import numpy as np

    for r in results:
        if not has_vehicle_sums(r, subset):
            what = "per-vehicle error sums" + ("" if subset is None else f" of the {subset} subset")
            raise BenchError(f"{label(r)} seed {r['seed']} ({r['dataset']}): the result stores no {what}, which "
                             "intervals over seeds and paired comparisons need; rerun it with the current "
                             "`bench run` (or `bench rescore` where its predictions are stored)")
    from benchmark.results import read_vehicle_sums

    steps = _vehicle_sums_of(results[0], subset)["steps"]
    if any(_vehicle_sums_of(r, subset)["steps"] != steps for r in results):
        raise BenchError("results of one table store per-vehicle sums over different steps")
    parsed = []
    for r in results:
        try:
            parsed.append(read_vehicle_sums(_vehicle_sums_of(r, subset)))
        except (KeyError, TypeError, ValueError) as exc:
            raise BenchError(f"{label(r)} seed {r['seed']}: unreadable per-vehicle sums ({exc})") from None
    vehicles = np.unique(np.concatenate([p[0] for p in parsed]))
    sq = np.zeros((len(results), len(vehicles), len(steps)))
    count = np.zeros((len(results), len(vehicles), len(steps)))
    for i, (ids, sq_i, count_i) in enumerate(parsed):
        pos = np.searchsorted(vehicles, ids)
        sq[i, pos] = sq_i
        count[i, pos] = count_i
    columns = [steps.index(h) for h in results[0]["protocol"]["horizon_steps"]]
    return vehicles, sq, count, columns, results[0]["protocol"]["horizon"]


def _rmse(sq_sum, count, columns, rule):
    """Horizon RMSE from summed squared errors and counts over the stored steps (last axis)."""
    import numpy as np

    from benchmark import metrics

    per_step = metrics.rmse_from_sums(sq_sum, count)
    if rule == "point":
        return per_step[..., columns]
    return np.apply_along_axis(lambda row: metrics.at_horizons(row, columns, rule), -1, per_step)


def seed_bootstrap(results: list[dict], n_boot: int = 1000, seed: int = BOOT_SEED, level: float = LEVEL,
                   subset: str | None = None):
    """Mean horizon RMSE over the seeds of one configuration, with a two-level percentile bootstrap
    interval: per draw, the S seeds are resampled with replacement, then the V test vehicles (one
    weight vector shared by the drawn seeds), and the draw is the mean over the drawn seeds of each
    one's RMSE under those vehicle weights. Over the whole test set, or maneuver `subset` (its
    vehicles' sums). Returns (mean, low, high), each (H,)."""
    import numpy as np

    from benchmark import metrics

    _, sq, count, columns, rule = vehicle_table(results, subset)
    mean = np.mean([r["splits"][subset or "overall"]["rmse_m"] for r in results], axis=0, dtype=float)
    rng = np.random.default_rng(seed)
    n_seeds, n_veh = sq.shape[0], sq.shape[1]
    draws = np.empty((n_boot, len(columns)))
    for b in range(n_boot):
        pick = rng.integers(0, n_seeds, n_seeds)
        weights = np.bincount(rng.integers(0, n_veh, n_veh), minlength=n_veh).astype(float)
        draws[b] = _rmse(weights @ sq[pick], weights @ count[pick], columns, rule).mean(0)
    low, high = metrics._interval(draws, level)
    return mean, low, high


def paired_bootstrap(results_a: list[dict], results_b: list[dict], n_boot: int = 1000, seed: int = BOOT_SEED,
                     level: float = LEVEL, subset: str | None = None):
    """Mean-over-seeds RMSE of configuration A minus that of B per horizon on the same test
    vehicles (of maneuver `subset` if given), with a paired percentile interval: per draw, A's
    seeds and B's seeds are resampled (independently: they are separate trainings), then the test
    vehicles once for both. Returns (diff, low, high), each (H,)."""
    import numpy as np

    from benchmark import metrics

    _, sq, count, columns, rule = vehicle_table(results_a + results_b, subset)
    n_a, n_b, n_veh = len(results_a), len(results_b), sq.shape[1]
    ones = np.ones(n_veh)
    full = _rmse(ones @ sq, ones @ count, columns, rule)            # (S_a + S_b, H)
    diff = full[:n_a].mean(0) - full[n_a:].mean(0)
    rng = np.random.default_rng(seed)
    draws = np.empty((n_boot, len(columns)))
    for b in range(n_boot):
        pick_a = rng.integers(0, n_a, n_a)
        pick_b = n_a + rng.integers(0, n_b, n_b)
        weights = np.bincount(rng.integers(0, n_veh, n_veh), minlength=n_veh).astype(float)
        draws[b] = (_rmse(weights @ sq[pick_a], weights @ count[pick_a], columns, rule).mean(0)
                    - _rmse(weights @ sq[pick_b], weights @ count[pick_b], columns, rule).mean(0))
    low, high = metrics._interval(draws, level)
    return diff, low, high


def _all_seeds(results) -> str:
    seeds = sorted({r["seed"] for r in results})
    return ", ".join(map(str, seeds))


def seeded_caption(results: list[dict], what: str, units: str, n_boot: int) -> str:
    """The caption of a seed-aware table: conventions, method and seeds."""
    r = results[0]
    p = r["protocol"]
    n = r["splits"]["overall"]["n"]
    per_model = "; ".join(f"{lab}: {seeds_text([x['seed'] for x in cell])}"
                          for lab, cell in seed_cells(results).items())
    return (f"{what} on {r['dataset']} — protocol {p['name']} (error frame {p['error_frame']}, "
            f"horizon {p['horizon']}, mode {p['mode']}, t_h {p['hist_frames'] / p['rate_hz']:g} s, "
            f"t_f {p['fut_frames'] / p['rate_hz']:g} s), profile {r['profile']}, seeds {_all_seeds(results)}; "
            f"{units}; test samples per horizon N = {', '.join(map(str, n))}; seeds per model — {per_model}.")


def _interval_text(mean, low, high, digits=2):
    return f"{_fmt(mean, digits)} [{_fmt(low, digits)}, {_fmt(high, digits)}]"


def _none(values):
    import numpy as np

    return [None if v is None or not np.isfinite(v) else float(v) for v in values]


def _mean_over(cell, split, key):
    import numpy as np

    rows = [[np.nan if v is None else v for v in r["splits"][split][key]] for r in cell]
    return _none(np.mean(np.asarray(rows, float), axis=0))


def render_seeded_group(results: list[dict], fmt: str, n_boot: int = 1000) -> str:
    """Tables of a group holding several seeds of a configuration: one row per configuration,
    the mean over its seeds; the overall RMSE with a 95% interval over seeds and test vehicles
    (two-level bootstrap), a single-seed row with its vehicle bootstrap."""
    tablefmt = {"md": "github", "tex": "latex_booktabs"}[fmt]
    cells = seed_cells(results)
    heads = horizon_headers(results)
    dataset = results[0]["dataset"]
    n_h = len(heads)
    parts = []

    def emit(title, cap, headers, rows):
        parts.append(table_block(title, cap, headers, rows, fmt, tablefmt))

    def bold_means(means):
        best = [min((m[c] for m in means if m[c] is not None), default=None) for c in range(n_h)]
        return [[m[c] is not None and m[c] == best[c] and len(means) > 1 for c in range(n_h)] for m in means]

    def n_row(split, lead):
        return lead + [str(n) for n in results[0]["splits"][split]["n"]]

    runs = f"{len(results)} runs"
    means, intervals = [], []
    for cell in cells.values():
        if len(cell) > 1:
            mean, low, high = seed_bootstrap(cell, n_boot)
            means.append(_none(mean))
            intervals.append((_none(low), _none(high)))
        else:
            ci = cell[0]["splits"]["overall"].get("rmse_ci95", [[None] * n_h, [None] * n_h])
            means.append(list(cell[0]["splits"]["overall"]["rmse_m"]))
            intervals.append((ci[0], ci[1]))
    bold = bold_means(means)
    rows = []
    for (lab, cell), mean, (low, high), marks in zip(cells.items(), means, intervals, bold):
        texts = [_interval_text(m, lo, hi) for m, lo, hi in zip(mean, low, high)]
        rows.append([lab, seeds_text([r["seed"] for r in cell])]
                    + [f"**{t}**" if b else t for t, b in zip(texts, marks)])
    rows.append(n_row("overall", ["N (test samples)", runs]))
    rows += [[r[0], "–"] + [_fmt(v) for v in r[1:]] for r in reported_overall(dataset, n_h)]
    method = (f"mean over seeds [95% interval: two-level percentile bootstrap, {n_boot} draws resampling the "
              "seeds, then the test vehicles, so it covers training randomness and the test sample; a "
              "1-seed row keeps its run's vehicle cluster bootstrap, which covers the test sample only]")
    emit("RMSE per horizon (overall)",
         seeded_caption(results, "RMSE", f"metres, {method}; reported rows are the paper's numbers under its "
                        "own conventions, not ranked", n_boot),
         ["model", "seeds"] + heads, rows)

    rows = []
    for split in SUBSETS:
        block = [(lab, cell, _mean_over(cell, split, "rmse_m")) for lab, cell in cells.items()]
        for (lab, cell, mean), marks in zip(block, bold_means([b[2] for b in block])):
            rows.append([split, lab, seeds_text([r["seed"] for r in cell])]
                        + [f"**{_fmt(v)}**" if m else _fmt(v) for v, m in zip(mean, marks)])
        rows.append(n_row(split, [split, "N (test samples)", runs]))
    rows += [[r[0], r[1], "–"] + [_fmt(v) for v in r[2:]] for r in reported_maneuver(dataset, n_h)]
    counts = "; ".join(f"{s}: N = {', '.join(map(str, results[0]['splits'][s]['n']))}" for s in SUBSETS)
    emit("RMSE per horizon on the maneuver subsets",
         seeded_caption(results, "RMSE by maneuver subset", "metres, mean over seeds", n_boot)
         + f" Subset sizes per horizon — {counts}.", ["subset", "model", "seeds"] + heads, rows)

    block = [(lab, cell, _mean_over(cell, "overall", "nll")) for lab, cell in cells.items()]
    rows = [[lab, seeds_text([r["seed"] for r in cell])] + [f"**{_fmt(v)}**" if m else _fmt(v)
                                                            for v, m in zip(mean, marks)]
            for (lab, cell, mean), marks in zip(block, bold_means([b[2] for b in block]))]
    rows.append(n_row("overall", ["N (test samples)", runs]))
    emit("NLL per horizon (overall)",
         seeded_caption(results, "Negative log-likelihood", "nats, densities in m^-2 (NLL in feet = NLL in metres "
                        "+ 2.376), mean over seeds", n_boot), ["model", "seeds"] + heads, rows)
    return "\n".join(parts)


def _paired_texts(cell: list[dict], ref: list[dict], n_boot: int, subset: str | None = None) -> list[str]:
    """'+0.36 [+0.17, +0.52] *' per horizon: the paired difference of `cell` to `ref`, '*' if separable."""
    diff, low, high = (_none(v) for v in paired_bootstrap(cell, ref, n_boot, subset=subset))
    texts = []
    for d, lo, hi in zip(diff, low, high):
        if d is None or lo is None or hi is None:
            texts.append("–")
            continue
        mark = " *" if lo > 0 or hi < 0 else ""
        texts.append(f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]{mark}")
    return texts


def _paired_block(title: str, cap: str, headers: list, rows: list, fmt: str) -> str:
    table = tabulate(rows, headers=headers, tablefmt={"md": "github", "tex": "latex_booktabs"}[fmt],
                     disable_numparse=True)
    if fmt == "tex":
        return (f"% {title}\n\\begin{{table}}[t]\n\\centering\n\\caption{{{_tex_escape(cap)}}}\n{table}\n"
                "\\end{table}\n")
    return f"### {title}\n\n{cap}\n\n{table}\n"


def render_paired(results: list[dict], fmt: str, reference: str, n_boot: int = 1000) -> str:
    """RMSE of every configuration minus the reference's, per horizon, with a paired interval over
    the same seeds and test vehicles; '*' marks a horizon where the interval excludes 0. Overall,
    then on each maneuver subset when every result stores per-subset vehicle sums (else a note
    names the results that lack them)."""
    cells = seed_cells(results)
    ref = cells[reference]
    others = [(lab, cell) for lab, cell in cells.items() if lab != reference]
    heads = horizon_headers(results)
    def method(vehicles: str) -> str:
        return (f"metres, negative = better than {reference}; mean over each model's seeds [95% interval: paired "
                f"percentile bootstrap, {n_boot} draws resampling each model's seeds and then {vehicles}, the "
                "same vehicles for both models]; * = separable (the interval excludes 0)")

    rows = [[lab, seeds_text([r["seed"] for r in cell])] + _paired_texts(cell, ref, n_boot) for lab, cell in others]
    rows.append([f"{reference} (reference)", seeds_text([r["seed"] for r in ref])] + ["–"] * len(heads))
    cap = seeded_caption(results, f"RMSE of each model minus that of {reference}", method("the test vehicles"), n_boot)
    parts = [_paired_block(f"RMSE difference to {reference} per horizon (overall)", cap, ["model", "seeds"] + heads,
                           rows, fmt)]
    lacking = [f"{label(r)} seed {r['seed']}" for r in results
               if not all(has_vehicle_sums(r, subset) for subset in SUBSETS)]
    if lacking:
        note = (f"Differences to {reference} on the maneuver subsets: not shown, since these results store no "
                f"per-subset vehicle sums (written before they were stored): {', '.join(lacking)}; "
                "`bench rescore --runs RESULT.json ...` adds them from the stored predictions.")
        parts.append(f"% {note}\n" if fmt == "tex" else f"{note}\n")
        return "\n".join(parts)
    rows = [[subset, lab, seeds_text([r["seed"] for r in cell])] + _paired_texts(cell, ref, n_boot, subset)
            for subset in SUBSETS for lab, cell in others]
    counts = "; ".join(f"{s}: N = {', '.join(map(str, results[0]['splits'][s]['n']))}" for s in SUBSETS)
    cap = seeded_caption(results, f"RMSE by maneuver subset of each model minus that of {reference}",
                         method("the subset's test vehicles"), n_boot) + f" Subset sizes per horizon — {counts}."
    parts.append(_paired_block(f"RMSE difference to {reference} per horizon on the maneuver subsets", cap,
                               ["subset", "model", "seeds"] + heads, rows, fmt))
    return "\n".join(parts)
