"""Train on one dataset, test on another: which pairs one protocol can bridge, and the table.

`bench run --train-dataset A [--train-data-dir DA] [--train-set K=V] --dataset B [--data-dir DB]`
fits every model on A's train / val splits and scores it on B's test split, both windowed by the
same protocol. A pair is refused, in one line and before any data is read, when the protocol
cannot window both datasets the same way (`check_bridgeable`):

- frame rate: windows step by frames, so both canonical tables must run at the protocol's
  `rate_hz` (the protocol does not resample; adapters declare their rate, CommonRoad reads it from
  the scenes' `timeStepSize`); a rate unknown before loading is not refused here;
- lanes: a protocol that reads lane ids (the lane grid of neighbours, lane-window lateral labels,
  Hasan's last-future-lane subsets) needs both datasets to have lanes (rounD has none);
- pre-windowed files: a `from-file` protocol takes splits and labels from the files, so both
  datasets must be pre-windowed.

What is bridged, and how: each dataset is windowed, labelled and split by its own rules under the
protocol (its own lane ids, lane collapse of its location, vehicle-id split); the models see only
positions relative to the ego and the neighbour slots, in metres, so no lane numbering is
transferred. Test samples are B's test split only (not all of B), so a transfer row and a row
trained on B are scored on the same samples.

The transfer table (`transfer_tables`): per model, the RMSE trained and scored on A, trained on A
and scored on B, and (when those results are present) trained and scored on B, with each setting's
rank per horizon and Kendall's tau between the rankings.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

from benchmark.errors import BenchError
from benchmark.files import write_text_atomic

LANE_RULES = (("neighbour_layout", "lane-grid", "a lane grid of neighbours"),
              ("lat_rule", "lane-window", "lateral labels from lane changes"),
              ("subset_rule", "hasan-last-future-lane", "maneuver subsets from future lanes"))


def lane_needs(protocol) -> list[str]:
    """What of `protocol` reads lane ids (empty if nothing)."""
    return [what for name, value, what in LANE_RULES if getattr(protocol, name) == value]


def check_bridgeable(protocol, train: tuple, test: tuple) -> None:
    """BenchError (one line) if `protocol` cannot window both datasets alike.

    train, test: (dataset name, adapter, data_dir, options). Reads at most file headers.
    """
    sides = (("training", *train), ("test", *test))
    pre_windowed = [adapter.prewindowed for _, _, adapter, _, _ in sides]
    if protocol.split_rule == "from-file" and not all(pre_windowed):
        name = next(s[1] for s, pre in zip(sides, pre_windowed) if not pre)
        raise BenchError(f"protocol {protocol.name} takes splits and labels from pre-windowed files; "
                         f"{name} is not pre-windowed: cannot train on {train[0]} and test on {test[0]}")
    needs = lane_needs(protocol)
    for role, name, adapter, _, _ in sides:
        if needs and not adapter.has_lanes:
            raise BenchError(f"protocol {protocol.name} needs lane ids ({', '.join(needs)}) and the {role} "
                             f"dataset {name} has none: cannot train on {train[0]} and test on {test[0]} "
                             "(use a protocol without lanes, e.g. round2024)")
    for role, name, adapter, data_dir, options in sides:
        rate = adapter.frame_rate_hz(data_dir, options)
        if rate is not None and abs(rate - protocol.rate_hz) > 1e-6:
            raise BenchError(f"the {role} dataset {name} runs at {rate:g} Hz and protocol {protocol.name} at "
                             f"{protocol.rate_hz:g} Hz (it steps by frames and does not resample): cannot "
                             f"train on {train[0]} and test on {test[0]}")


# ---------------------------------------------------------------------------------------------
# The transfer table

def is_transfer(result: dict) -> bool:
    return bool(result.get("train_dataset"))


def trained_on(result: dict) -> str:
    return result.get("train_dataset") or result["dataset"]


def _model_key(result: dict):
    """A table row: the model and its options; its seeds are averaged."""
    return result["model"], result.get("variant", "")


def ranks(values: list) -> list:
    """1-based ranks of `values` (ties share the lower rank; None last)."""
    order = sorted(v for v in values if v is not None)
    return [None if v is None else order.index(v) + 1 for v in values]


def kendall_tau(a: list, b: list) -> float | None:
    """Kendall's tau-b between two paired lists (None entries dropped); None if < 2 pairs."""
    from scipy.stats import kendalltau

    pairs = [(x, y) for x, y in zip(a, b) if x is not None and y is not None]
    if len(pairs) < 2:
        return None
    tau = kendalltau([p[0] for p in pairs], [p[1] for p in pairs]).statistic
    return None if tau != tau else float(tau)


def transfer_groups(results: list[dict]) -> dict:
    """{(train dataset, test dataset, protocol name, profile): {setting: {(model, variant): [results,
    one per seed]}}} for every pair with at least one transfer result; setting 'AA', 'AB' or 'BB'."""
    pairs = {(r["train_dataset"], r["dataset"], r["protocol"]["name"], r["profile"])
             for r in results if is_transfer(r)}
    out = {}
    for a, b, proto, profile in sorted(pairs):
        settings = defaultdict(lambda: defaultdict(list))
        for r in sorted(results, key=lambda r: r["seed"]):
            if (r["protocol"]["name"], r["profile"]) != (proto, profile):
                continue
            setting = {(a, a): "AA", (a, b): "AB", (b, b): "BB"}.get((trained_on(r), r["dataset"]))
            if setting is not None:
                settings[setting][_model_key(r)].append(r)
        out[(a, b, proto, profile)] = {s: dict(rows) for s, rows in settings.items()}
    return out


def _label(key) -> str:
    model, variant = key
    return f"{model} [{variant}]" if variant else model


def render_transfer(key, settings: dict, fmt: str) -> str:
    """The RMSE table of one (A, B, protocol, profile) pair in `fmt` (md | tex): one row per model
    and setting, the mean over the row's seeds."""
    from tabulate import tabulate

    from benchmark.leaderboard import _fmt, _mean_over, _tex_bold, _tex_escape, seeds_text

    a, b, proto, profile = key
    cross = settings.get("AB", {})
    models = sorted(set().union(*(settings[s] for s in settings)))
    first = next(iter(cross.values()))[0]
    heads = [f"{h:g} s" for h in first["horizons_s"]]
    n_h = len(heads)
    names = {"AA": f"{a} → {a}", "AB": f"{a} → {b}", "BB": f"{b} → {b}"}
    present = [s for s in ("AA", "AB", "BB") if settings.get(s)]
    rmse = {s: [_mean_over(settings[s][m], "overall", "rmse_m") if m in settings[s] else [None] * n_h for m in models]
            for s in present}
    rank = {s: [ranks([row[h] for row in rmse[s]]) for h in range(n_h)] for s in present}
    rows = []
    for s in present:
        for i, m in enumerate(models):
            seeds = seeds_text([r["seed"] for r in settings[s][m]]) if m in settings[s] else "–"
            cells = [names[s], _label(m), seeds]
            for h in range(n_h):
                v, r = rmse[s][i][h], rank[s][h][i]
                text = _fmt(v) if r is None else f"{_fmt(v)} ({r})"
                cells.append(f"**{text}**" if r == 1 else text)
            rows.append(cells)
        n = next(iter(settings[s].values()))[0]["splits"]["overall"]["n"]
        rows.append([names[s], "N (test samples)", ""] + [str(x) for x in n])
    taus = []
    for other in [s for s in ("AA", "BB") if s in present]:
        cells = [f"Kendall tau, ranks {names['AB']} vs {names[other]}", "", ""]
        for h in range(n_h):
            tau = kendall_tau(rank["AB"][h], rank[other][h])
            cells.append("–" if tau is None else f"{tau:+.2f}")
        taus.append(cells)
    tablefmt = {"md": "github", "tex": "latex_booktabs"}[fmt]
    table = tabulate(rows + taus, headers=["setting", "model", "seeds"] + heads, tablefmt=tablefmt,
                     disable_numparse=True)
    p = first["protocol"]
    every = [r for s in present for runs in settings[s].values() for r in runs]
    fingerprints = "; ".join(
        f"{names[s]}: trained on {fp_train}, scored on {fp_test}" for s in present
        for fp_train, fp_test in sorted({(r.get("train_data_fingerprint", r["data_fingerprint"]),
                                          r["data_fingerprint"]) for runs in settings[s].values() for r in runs}))
    seeds = sorted({r["seed"] for r in every})
    seed_text = (f"seed {seeds[0]}" if len(seeds) == 1 else
                 "a row with several seeds is the mean of their RMSEs (seeds column; a model's seeds may differ "
                 "between settings)")
    cap = (f"Train on {a}, test on {b}: RMSE (m) per horizon, protocol {proto} (error frame {p['error_frame']}, "
           f"horizon {p['horizon']}, mode {p['mode']}), profile {profile}, {seed_text}. Setting X → Y: "
           f"fitted on the train / val splits of X, scored on the test split of Y (the same test samples for "
           f"{a} → {b} and {b} → {b}); (k) = rank within the setting at that horizon (bold: best); – = not run. "
           f"Kendall tau (tau-b) compares the ranks of the models present in both settings. "
           f"Data fingerprints: {fingerprints}.")
    if profile == "quick":
        cap += (" Profile quick: every neural model gets the same 320-step smoke-test budget and is far from "
                "converged; a table of the same pair under the headline profile (converge), where there is one, "
                "is the comparison to read.")
    if fmt == "tex":
        return (f"\\begin{{table}}[t]\n\\centering\n\\caption{{{_tex_escape(cap)}}}\n{_tex_bold(table)}\n"
                "\\end{table}\n")
    return f"# Train on {a}, test on {b} — {proto} — profile {profile}\n\n{cap}\n\n{table}\n"


def transfer_basename(key) -> str:
    from benchmark.results import safe_name

    a, b, proto, profile = key
    return f"{safe_name(a)}_to_{safe_name(b)}__{safe_name(proto)}__{profile}"


def write_transfer_tables(results: list[dict], out_dir: Path) -> list[Path]:
    """<A>_to_<B>__<protocol>__<profile>.md and .tex for every pair with a transfer result."""
    written = []
    for key, settings in transfer_groups(results).items():
        for fmt in ("md", "tex"):
            path = Path(out_dir) / f"{transfer_basename(key)}.{fmt}"
            path.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(path, render_transfer(key, settings, fmt))
            written.append(path)
    return written
