"""Paper-style tables from stored results: Markdown (GitHub) and LaTeX (booktabs).

Measured rows and the paper's reported rows are never ranked together: the best measured value
per column is bold; reported rows come below a rule, marked "reported".
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

from tabulate import tabulate

from benchmark.errors import BenchError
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

# registered dataset -> dataset name in the paper's tables, and how to label those rows
REPORTED_AS = {
    "ngsim": ("NGSIM", "reported"),
    "ngsim-mat": ("NGSIM", "reported"),
    "highd": ("HighD", "reported"),
    "round": ("RounD", "reported"),
    "sim-us101": ("NGSIM", "reported on NGSIM"),
    "commonroad": ("NGSIM", "reported on NGSIM"),
}


def group_results(results: list[dict]) -> dict:
    """{(dataset, protocol name, profile): [results sorted by model]}."""
    groups = defaultdict(list)
    for r in results:
        groups[(r["dataset"], r["protocol"]["name"], r["profile"])].append(r)
    return {k: sorted(v, key=lambda r: (r["model"], r.get("variant", ""), r["seed"]))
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
    """Row label: the model name, plus its variant (options, training fraction) if any."""
    variant = result.get("variant", "")
    return f"{result['model']} [{variant}]" if variant else result["model"]


def overall_rows(results, key="rmse_m"):
    return [[label(r)] + list(r["splits"]["overall"][key]) for r in results]


def reported_overall(dataset: str, n_horizons: int):
    name, label = REPORTED_AS.get(dataset, (None, None))
    rows = [row for row in read_reported("table1") if row["dataset"] == name]
    return [[f"{row['model']} ({label})"] + [_num(row.get(f"rmse_{h}s")) for h in range(1, n_horizons + 1)]
            for row in rows]


def reported_maneuver(dataset: str, n_horizons: int):
    name, label = REPORTED_AS.get(dataset, (None, None))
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


def render_group(results: list[dict], fmt: str) -> str:
    """The overall RMSE, maneuver-subset RMSE and NLL tables of one group, in `fmt`."""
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
        table = tabulate(rows, headers=headers, tablefmt=tablefmt, disable_numparse=True)
        if fmt == "tex":
            table = _tex_bold(table)
            parts.append(f"% {title}\n\\begin{{table}}[t]\n\\centering\n\\caption{{{_tex_escape(cap)}}}\n"
                         f"{table}\n\\end{{table}}\n")
        else:
            parts.append(f"### {title}\n\n{cap}\n\n{table}\n")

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


def write_leaderboards(results: list[dict], out_dir: Path) -> list[Path]:
    """Write <dataset>__<protocol>__<profile>.md and .tex per group; return the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for key, group in group_results(results).items():
        for fmt in ("md", "tex"):
            path = out_dir / f"{group_basename(key)}.{fmt}"
            text = render_group(group, fmt)
            if fmt == "md":
                text = f"# {key[0]} — {key[1]} — profile {key[2]}\n\n" + text
            path.write_text(text)
            written.append(path)
    return written
