"""Cross-validation folds pooled into one test set: `bench analyze folds`.

A protocol with ``split_folds`` K > 1 tests fold ``split_fold`` on a different fifth (K = 5) of each
recording's vehicles (`benchmark.windowing.fold_split`); over the K folds every vehicle is tested
once, by a model fitted on the others. `pool_folds` joins the K results of one configuration into
one result over all the vehicles: the per-vehicle error sums are concatenated (the folds' test
vehicles are disjoint), the horizon RMSE and NLL are recomputed from the summed per-step sums, and
the leaderboard's vehicle bootstrap and paired comparisons then apply unchanged.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmark.analyses import Analysis
from benchmark.errors import BenchError, check_draws
from benchmark.files import write_text_atomic
from benchmark.scoring import horizon_sums_summary
from benchmark.storage import check_writable_dir

FOLD_FIELDS = ("split_folds", "split_fold")


def _base_protocol(protocol: dict) -> str:
    """The protocol without its fold and name, as a key shared by the folds of one configuration."""
    return json.dumps({k: v for k, v in protocol.items() if k not in ("name", "split_fold")}, sort_keys=True)


def pooled_name(protocol: dict) -> str:
    """'deo2018+split_folds=5' for 'deo2018+split_folds=5,split_fold=2' (any order of the overrides)."""
    base, _, overrides = protocol["name"].partition("+")
    kept = [part for part in overrides.split(",") if part and not part.startswith("split_fold=")]
    return base + ("+" + ",".join(kept) if kept else "")


def _config(result: dict) -> tuple:
    return (result["dataset"], result.get("train_dataset") or "", _base_protocol(result["protocol"]),
            result["profile"], result["model"], result.get("variant", ""), result["seed"])


def _joined_sums(parts: list[dict], what: str) -> dict:
    steps = parts[0]["steps"]
    if any(p["steps"] != steps for p in parts):
        raise BenchError(f"{what}: the folds store per-vehicle sums over different steps")
    return {"steps": steps, "rows": [row for p in parts for row in p["rows"]]}


def _summary(sums: dict, protocol: dict, n_vehicles: int, n_samples: int) -> dict:
    """RMSE, NLL and counts per horizon from summed per-step sums (as `benchmark.scoring`)."""
    sq, nll, count = (np.asarray(sums[k], float) for k in ("sq_err", "nll", "count"))
    n, rmse, nll_h = horizon_sums_summary(sq, nll, count, protocol["horizon_steps"], protocol["horizon"])
    return {"rmse_m": rmse.tolist(), "nll": nll_h.tolist(), "n": n,
            "n_samples": n_samples, "n_vehicles": n_vehicles,
            "sums": {"sq_err": sq.tolist(), "nll": nll.tolist(), "count": count.astype(int).tolist()}}


def pool_group(folds: list[dict]) -> dict:
    """One result over the test vehicles of all K folds of one configuration (fold order)."""
    first = folds[0]
    what = f"{first['model']} seed {first['seed']} ({first['dataset']}, {pooled_name(first['protocol'])})"
    vehicles = [set(row.split(maxsplit=1)[0] for row in r["per_vehicle"]["rows"]) for r in folds]
    if sum(map(len, vehicles)) != len(set().union(*vehicles)):
        raise BenchError(f"{what}: a vehicle is in the test part of two folds")
    splits = {}
    for name in first["splits"]:
        if all(name in r["splits"] for r in folds):
            parts = [r["splits"][name] for r in folds]
            sums = {k: np.sum([p["sums"][k] for p in parts], 0) for k in ("sq_err", "nll", "count")}
            splits[name] = _summary(sums, first["protocol"], sum(p["n_vehicles"] for p in parts),
                                    sum(p["n_samples"] for p in parts))
    subsets = set.intersection(*(set(r.get("per_vehicle_subsets") or {}) for r in folds))
    protocol = {k: v for k, v in first["protocol"].items() if k != "split_fold"}
    protocol["name"] = pooled_name(first["protocol"]) + f" (pooled over {len(folds)} folds)"
    return {**{k: first[k] for k in ("dataset", "model", "seed", "profile", "horizons_s") if k in first},
            "variant": first.get("variant", ""), "train_dataset": first.get("train_dataset"),
            "protocol": protocol, "splits": splits, "folds": len(folds),
            "per_vehicle": _joined_sums([r["per_vehicle"] for r in folds], what),
            "per_vehicle_subsets": {s: _joined_sums([r["per_vehicle_subsets"][s] for r in folds], what)
                                    for s in sorted(subsets)}}


def pool_folds(results: list[dict]) -> list[dict]:
    """The pooled result of every configuration stored with split_folds > 1 (other results are
    left out); BenchError naming a configuration whose folds are not all there, once each."""
    groups = defaultdict(list)
    for r in results:
        if r["protocol"].get("split_folds", 1) > 1:
            groups[_config(r)].append(r)
    pooled = []
    for _, members in sorted(groups.items(), key=lambda item: str(item[0])):
        first, k = members[0], members[0]["protocol"]["split_folds"]
        have = sorted(r["protocol"].get("split_fold", 0) for r in members)
        if have != list(range(k)):
            missing = sorted(set(range(k)) - set(have))
            raise BenchError(f"{first['model']} seed {first['seed']} ({pooled_name(first['protocol'])}): "
                             f"folds {have} stored, expected each of 0..{k - 1} once"
                             + (f" (missing: {', '.join(map(str, missing))})" if missing else ""))
        pooled.append(pool_group(sorted(members, key=lambda r: r["protocol"].get("split_fold", 0))))
    return pooled


def render_pooled(pooled: list[dict], reference: str, n_boot: int) -> str:
    """Markdown: per configuration the pooled RMSE per horizon with its vehicle-bootstrap interval,
    the NLL at the last horizon, and the paired difference to `reference` per horizon."""
    from benchmark.leaderboard import label, paired_bootstrap, seed_bootstrap

    blocks = defaultdict(list)
    for r in pooled:
        blocks[(r["dataset"], r["protocol"]["name"], r["profile"])].append(r)
    out = []
    for (dataset, protocol, profile), rows in sorted(blocks.items()):
        rows = sorted(rows, key=lambda r: (label(r), r["seed"]))
        ref = [r for r in rows if label(r) == reference]
        heads = [f"{h:g} s" for h in rows[0]["horizons_s"]]
        n = rows[0]["splits"]["overall"]["n"]
        out.append(f"### {dataset}, protocol {protocol}, profile {profile}\n\n"
                   f"RMSE in metres over the test vehicles of all folds, each scored by the model fitted "
                   f"without them [95 % interval: bootstrap over test vehicles, {n_boot} draws]; NLL in nats; "
                   f"difference to `{reference}` paired over the same vehicles (* : interval excludes 0); "
                   f"test samples per horizon N = {', '.join(map(str, n))}.\n")
        out.append("| model | seed | vehicles | " + " | ".join(heads) + f" | NLL {heads[-1]} | "
                   + " | ".join(f"vs {reference} {h}" for h in heads) + f" | / {reference} {heads[-1]} |")
        out.append("|" + "---|" * (4 + 2 * len(heads) + 1))
        for r in rows:
            mean, low, high = seed_bootstrap([r], n_boot)
            cells = [f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in zip(mean, low, high, strict=True)]
            diffs, ratio = ["–"] * len(heads), "–"
            if ref and label(r) != reference:
                diff, dlo, dhi = paired_bootstrap([r], ref[:1], n_boot)
                diffs = [f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]" + (" *" if lo > 0 or hi < 0 else "")
                         for d, lo, hi in zip(diff, dlo, dhi, strict=True)]
                ratio = f"{mean[-1] / ref[0]['splits']['overall']['rmse_m'][-1]:.3f}"
            out.append(f"| {label(r)} | {r['seed']} | {r['splits']['overall']['n_vehicles']} | " + " | ".join(cells)
                       + f" | {r['splits']['overall']['nll'][-1]:.2f} | " + " | ".join(diffs) + f" | {ratio} |")
        out.append("")
    return "\n".join(out)


class FoldsAnalysis(Analysis):
    """`bench analyze folds --runs DIR`: the stored results of every fold, pooled per configuration."""

    name = "folds"
    description = ("pool the results of a split_folds cross-validation (every vehicle tested once) into one "
                   "table per configuration, with vehicle-bootstrap intervals and paired differences")

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--runs", required=True, help="stored results of `bench run --set split_folds=K "
                            "--set split_fold=k`, every fold k")
        parser.add_argument("--reference", default="cv", help="model the others are compared with (default cv)")
        parser.add_argument("--bootstrap", type=int, default=1000)
        parser.add_argument("--out", help="also write the table to OUT/folds.md")

    def run(self, args) -> list[Path]:
        from benchmark.results import load_results, require_runs_dir

        check_draws(args.bootstrap, minimum=1)
        if args.out:
            check_writable_dir(args.out)
        pooled = pool_folds(load_results(require_runs_dir(args.runs)))
        if not pooled:
            raise BenchError(f"{args.runs}: no stored result has split_folds > 1 (run `bench run --set split_folds=5 "
                             "--set split_fold=k` for k = 0..4)")
        text = render_pooled(pooled, args.reference, args.bootstrap)
        print(text)
        if not args.out:
            return []
        path = Path(args.out) / "folds.md"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, text)
        return [path]
