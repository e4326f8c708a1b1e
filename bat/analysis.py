"""`bench analyze behaviour`: do BAT's behaviour features see driver behaviour?

BAT's premise is that graph centralities and their derivatives (BLE, BIE) capture driving
behaviour without labels. `sim-us101` knows every vehicle's driver style (aggressive / normal /
cautious, meta.json), so the claim can be measured: per test vehicle, a simple probe tries to
predict the style from

- **graph features**: BAT's nine behaviour inputs (degree, closeness, eigenvector centrality and
  their BLE / BIE, `bat.graph`) of the ego over each of its test windows: per window the mean over
  the history frames of log1p(feature) (the model reads log1p too), then the mean over the
  vehicle's windows (9 numbers). They are computed by the predictor's `behaviour_inputs(batch)`
  (B, H, 9) when it has one, else by BAT's own graph module (`bat.model.GraphFeatures` with the
  model's graph rule, distance threshold and frame step, on the batch and its row features; no
  training needed), else by `bat.graph` on the batch's ego and grid neighbours (the graph as first
  implemented, `bat.radius_ft`, default 25 ft);
- **learned behaviour vector**: a trained BAT's `behaviour_vectors(batch)` (B, D), the behaviour
  LSTM's final state, averaged over the vehicle's windows (D numbers); the BAT is the one
  `bench run` trains under the same dataset, protocol, profile and seed (its checkpoint is reused);
- **kinematics**: mean speed, speed variance, acceleration spread (standard deviation), mean time
  headway, lane-change count, over the rows the vehicle's test windows cover (from the first
  window's history to the last window's present): speed and acceleration from a cubic
  Savitzky-Golay fit over 1.5 s of the longitudinal position, time headway = front-to-front gap to
  the same-lane leader / speed where the gap is at most 60 m, the speed at least 2 m/s and the
  leader could be seen (the `bench data compare` rules), lane changes counted when the vehicle
  stays 1 s in the new lane (dataset lanes, not collapsed);
- **kinematics + graph features** together (does the graph add anything?), and **chance**.

Probe: multinomial logistic regression (softmax, L2 penalty 1/2 |W|^2 on the weights, not the
intercepts, on the summed cross-entropy: scikit-learn's C = 1), features standardised with the
training fold's mean and standard deviation, missing values (a vehicle that never had a leader in
view) replaced by the median over all vehicles (no labels used). Cross-validated by vehicle:
every vehicle is one example, stratified into `folds` folds (seeded), so the probe never sees the
vehicle it predicts. Scores of the out-of-fold predictions: accuracy and macro-F1 (the mean of the
three classes' F1), 95 % intervals from a bootstrap over vehicles (they cover the choice of test
vehicles, not the probe's fit). Chance: guessing with the class shares (expected accuracy
sum p_k^2, macro-F1 1/K); its interval is the 2.5-97.5 % range of prior-matched random guesses on
the same vehicles. Paired differences of each feature set against kinematics use the same
bootstrap resamples.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmark.analyses import Analysis
from benchmark.errors import BenchError
from benchmark.files import atomic_write, write_text_atomic

STYLE_ORDER = ("aggressive", "normal", "cautious")
KINEMATIC_FEATURES = ("mean speed", "speed variance", "acceleration spread", "mean time headway",
                      "lane-change count")
GRAPH = "graph features"
LEARNED = "learned behaviour vector"
KINEMATICS = "kinematics"
COMBINED = "kinematics + graph features"
CHANCE = "chance"


# ---------------------------------------------------------------------------------------------
# Ground truth and per-vehicle features

def driver_styles(data) -> dict:
    """{(recording, vehicle id): style} from a TrackData whose meta has "vehicles" as sim-us101
    writes it: {recording's source file: {vehicle id: {"style": ...}}}."""
    vehicles = (data.meta or {}).get("vehicles")
    if not vehicles:
        raise BenchError("this dataset has no driver styles (meta.json 'vehicles'); only a simulated dataset "
                         "such as sim-us101 knows them")
    out = {}
    for number, info in data.recordings.items():
        for vid, facts in vehicles.get(info.get("source", ""), {}).items():
            if "style" in facts:
                out[(int(number), int(vid))] = str(facts["style"])
    if not out:
        raise BenchError("no vehicle of this dataset's recordings has a driver style in its meta")
    return out


def _as_numpy(values) -> np.ndarray:
    if hasattr(values, "detach"):
        values = values.detach().cpu().numpy()
    return np.asarray(values, np.float64)


def window_graph_features(split, predictor=None, radius_m: float | None = None, batch_size: int = 1024):
    """(S, 9): per test window, the mean over history frames of log1p of BAT's nine graph features."""
    from bat import graph

    hook = getattr(predictor, "behaviour_inputs", None)
    module = graph_module(predictor)
    parts = []
    for batch in split.batches(batch_size):
        if hook is not None:
            features = _as_numpy(hook(batch))
        elif module is not None:             # BAT's own graph rule, from the batch's row features
            from benchmark.training import TensorBatch

            features = _as_numpy(module(TensorBatch.from_batch(batch))[:, 0])
        else:
            pos, present = graph.batch_nodes(batch.hist, batch.nbrs, batch.nbr_mask)
            features = graph.behaviour_features(pos, present, radius_m, split.protocol.dt)[:, :, 0]
        parts.append(np.log1p(np.maximum(features, 0.0)).mean(1))
    return np.concatenate(parts).astype(np.float64)


def graph_module(predictor):
    """BAT's graph-feature module (bat.model.GraphFeatures) for `predictor`'s configuration (its
    graph rule, distance threshold and frame step; no training needed), or None for another model."""
    if predictor is None or not hasattr(predictor, "config"):
        return None
    from bat.model import GraphFeatures

    cfg = predictor.config()
    rule = getattr(cfg, "graph_rule", None)
    return None if rule is None else GraphFeatures(rule, cfg.radius_m, cfg.dt)


def window_learned_vectors(split, predictor, batch_size: int = 1024) -> np.ndarray:
    """(S, D): the predictor's behaviour vector of each test window."""
    return np.concatenate([_as_numpy(predictor.behaviour_vectors(batch)) for batch in split.batches(batch_size)])


def vehicle_means(values: np.ndarray, codes: np.ndarray, n: int) -> np.ndarray:
    """(n, d) mean of the rows of `values` (S, d) per vehicle code (S,) in 0..n-1."""
    total = np.zeros((n, values.shape[1]))
    np.add.at(total, codes, values)
    count = np.bincount(codes, minlength=n)[:, None]
    return total / np.maximum(count, 1)


def row_kinematics(tracks, dt: float):
    """Per row of a canonical track table: (speed, accel, time headway, settled lane change) (R,) each;
    NaN where undefined. The rules of `bench data compare` (benchmark.data.compare.Rules)."""
    from benchmark.data import compare

    rules = compare.Rules()
    start, end = compare.track_starts_ends(tracks)
    window = compare.window_rows(dt, rules.smooth_window_s)
    valid = compare.smoothing_valid(tracks["frame"].to_numpy(np.int64), start, end, window // 2)
    y = tracks["y"].to_numpy(np.float64)
    fit = compare.savgol_derivatives(y - y[start], window, rules.smooth_order, dt, (1, 2))
    speed, accel = np.where(valid, fit[1], np.nan), np.where(valid, fit[2], np.nan)
    gap = compare.leader_gaps(tracks)
    furthest = tracks.groupby("recording")["y"].transform("max").to_numpy()
    seen = np.isfinite(gap) & (gap > 0) & (gap <= rules.headway_max_m) & (y <= furthest - rules.headway_max_m)
    timed = seen & np.isfinite(speed) & (speed >= rules.headway_min_speed_m_s)
    with np.errstate(invalid="ignore", divide="ignore"):
        headway = np.where(timed, gap / speed, np.nan)
    lane = tracks["lane"].to_numpy(np.int64)
    change = compare.settled_lane_changes(lane, start, end, max(1, int(round(rules.lc_settle_s / dt))))
    return speed, accel, headway, change.astype(np.float64)


def span_kinematics(per_row, first: np.ndarray, last: np.ndarray) -> np.ndarray:
    """(V, 5) KINEMATIC_FEATURES over the row spans first..last (inclusive) of each vehicle."""
    speed, accel, headway, change = per_row

    def span_stats(values):
        ok = np.isfinite(values)
        v = np.where(ok, values, 0.0)
        c = np.r_[0, np.cumsum(ok)]
        s1, s2 = np.r_[0.0, np.cumsum(v)], np.r_[0.0, np.cumsum(v * v)]
        n = c[last + 1] - c[first]
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = (s1[last + 1] - s1[first]) / n
            var = (s2[last + 1] - s2[first]) / n - mean ** 2
        return np.where(n > 0, mean, np.nan), np.where(n > 1, np.maximum(var, 0.0), np.nan)

    mean_speed, var_speed = span_stats(speed)
    _, var_accel = span_stats(accel)
    mean_headway, _ = span_stats(headway)
    changes = np.r_[0.0, np.cumsum(change)]
    return np.stack([mean_speed, var_speed, np.sqrt(var_accel), mean_headway,
                     changes[last + 1] - changes[first]], 1)


@dataclass
class VehicleTable:
    """One row per test vehicle with a known style."""

    ids: np.ndarray                 # (V, 2) recording, vehicle id
    style: np.ndarray               # (V,) int, index into classes
    classes: tuple
    windows: np.ndarray             # (V,) test windows per vehicle
    sets: dict = field(default_factory=dict)     # feature-set name -> (V, d)


def collect(data, test, predictor=None, radius_m: float | None = None, learned: bool = False,
            batch_size: int = 1024) -> VehicleTable:
    """Per-vehicle features of the test split `test` (a WindowedSplit) of `data` (its TrackData,
    rows in the same order as the split's track arrays)."""
    tr, ix = test.tracks, test.index
    table = data.tracks
    if len(table) != len(tr.frame) or not (np.array_equal(table["vehicle_id"].to_numpy(), tr.vehicle)
                                           and np.array_equal(table["frame"].to_numpy(), tr.frame)):
        raise BenchError("the track table and the cached sample index disagree (rows differ); rerun with a "
                         "rebuilt cache")
    styles = driver_styles(data)
    rows = np.asarray(ix.row)[test.positions]
    keys = np.stack([tr.recording[rows], tr.vehicle[rows]], 1)
    ids, codes = np.unique(keys, axis=0, return_inverse=True)
    codes = codes.reshape(-1)
    known = np.array([(int(r), int(v)) in styles for r, v in ids])
    if not known.any():
        raise BenchError("no test vehicle has a driver style in the dataset's meta")
    present = sorted({styles[(int(r), int(v))] for r, v in ids[known]})
    classes = tuple(s for s in STYLE_ORDER if s in present) + tuple(s for s in present if s not in STYLE_ORDER)
    n = len(ids)
    first = np.full(n, np.iinfo(np.int64).max)
    np.minimum.at(first, codes, rows)
    last = np.zeros(n, np.int64)
    np.maximum.at(last, codes, rows)
    first = np.maximum(first - test.protocol.hist_frames, tr.start[first])
    dt = 1.0 / test.protocol.rate_hz
    sets = {KINEMATICS: span_kinematics(row_kinematics(table, dt), first, last)}
    sets[GRAPH] = vehicle_means(window_graph_features(test, predictor, radius_m, batch_size), codes, n)
    if learned:
        sets[LEARNED] = vehicle_means(window_learned_vectors(test, predictor, batch_size), codes, n)
    sets[COMBINED] = np.concatenate([sets[KINEMATICS], sets[GRAPH]], 1)
    style = np.array([classes.index(styles[(int(r), int(v))]) if k else -1 for (r, v), k in zip(ids, known)])
    windows = np.bincount(codes, minlength=n)
    return VehicleTable(ids[known], style[known], classes, windows[known], {k: v[known] for k, v in sets.items()})


# ---------------------------------------------------------------------------------------------
# The probe

def fill_missing(X: np.ndarray) -> np.ndarray:
    """NaN -> the column's median over all rows (0 for a column without any value)."""
    X = np.array(X, np.float64)
    for j in range(X.shape[1]):
        bad = ~np.isfinite(X[:, j])
        if bad.any():
            good = X[~bad, j]
            X[bad, j] = np.median(good) if good.size else 0.0
    return X


def fit_softmax(X: np.ndarray, y: np.ndarray, n_classes: int, C: float = 1.0) -> np.ndarray:
    """(d + 1, K) weights (last row the intercepts) of an L2-penalised multinomial logistic regression:
    minimises sum_i CE_i + |W|^2 / (2 C), intercepts not penalised (L-BFGS)."""
    from scipy.optimize import minimize
    from scipy.special import logsumexp

    n, d = X.shape
    Xb = np.c_[X, np.ones(n)]
    onehot = np.eye(n_classes)[y]
    penalised = np.r_[np.ones(d), 0.0][:, None]

    def objective(w):
        W = w.reshape(d + 1, n_classes)
        Z = Xb @ W
        logp = Z - logsumexp(Z, axis=1, keepdims=True)
        loss = -(onehot * logp).sum() + (penalised * W ** 2).sum() / (2 * C)
        grad = Xb.T @ (np.exp(logp) - onehot) + penalised * W / C
        return loss, grad.ravel()

    done = minimize(objective, np.zeros((d + 1) * n_classes), jac=True, method="L-BFGS-B",
                    options={"maxiter": 2000})
    return done.x.reshape(d + 1, n_classes)


def predict_softmax(W: np.ndarray, X: np.ndarray) -> np.ndarray:
    return np.argmax(np.c_[X, np.ones(len(X))] @ W, axis=1)


def stratified_folds(y: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """(V,) fold number of each example: each class's examples shuffled (seeded) and dealt round-robin."""
    rng = np.random.default_rng(seed)
    fold = np.empty(len(y), np.int64)
    offset = 0
    for k in np.unique(y):
        members = rng.permutation(np.flatnonzero(y == k))
        fold[members] = (np.arange(len(members)) + offset) % folds
        offset += len(members)
    return fold


def cross_validated(X: np.ndarray, y: np.ndarray, n_classes: int, folds: int, seed: int) -> np.ndarray:
    """(V,) out-of-fold predicted class of every example."""
    X = fill_missing(X)
    fold = stratified_folds(y, folds, seed)
    pred = np.empty(len(y), np.int64)
    for f in range(folds):
        test = fold == f
        if not test.any():
            continue
        train = ~test
        mu, sd = X[train].mean(0), X[train].std(0)
        sd = np.where(sd > 0, sd, 1.0)
        W = fit_softmax((X[train] - mu) / sd, y[train], n_classes)
        pred[test] = predict_softmax(W, (X[test] - mu) / sd)
    return pred


def confusion(y: np.ndarray, pred: np.ndarray, n_classes: int) -> np.ndarray:
    """(K, K) counts, rows = true class, columns = predicted."""
    out = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(out, (y, pred), 1)
    return out


def accuracy_f1(y: np.ndarray, pred: np.ndarray, n_classes: int) -> tuple[float, float]:
    """(accuracy, macro-F1); a class's F1 is 0 when it is neither true nor predicted."""
    m = confusion(y, pred, n_classes)
    tp = np.diag(m).astype(np.float64)
    denom = m.sum(0) + m.sum(1)
    f1 = np.where(denom > 0, 2 * tp / np.maximum(denom, 1), 0.0)
    return float(tp.sum() / max(len(y), 1)), float(f1.mean())


def bootstrap_scores(y, preds: dict, n_classes: int, n_boot: int, seed: int) -> dict:
    """{name: (accuracy samples, macro-F1 samples)} over the same n_boot resamples of the vehicles."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(y), size=(n_boot, len(y)))
    out = {}
    for name, pred in preds.items():
        s = np.array([accuracy_f1(y[i], pred[i], n_classes) for i in idx])
        out[name] = (s[:, 0], s[:, 1])
    return out


def chance_distribution(y: np.ndarray, n_classes: int, n_draws: int, seed: int) -> np.ndarray:
    """(n_draws, 2) accuracy, macro-F1 of guessing with the class shares on these vehicles."""
    rng = np.random.default_rng(seed)
    p = np.bincount(y, minlength=n_classes) / len(y)
    return np.array([accuracy_f1(y, rng.choice(n_classes, size=len(y), p=p), n_classes) for _ in range(n_draws)])


def interval(samples) -> list:
    return [float(np.percentile(samples, 2.5)), float(np.percentile(samples, 97.5))]


def probe_report(table: VehicleTable, folds: int = 5, n_boot: int = 1000, seed: int = 0) -> dict:
    """Scores of the probe on every feature set, chance, paired differences against kinematics."""
    y, K = table.style, len(table.classes)
    counts = np.bincount(y, minlength=K)
    if len(y) < folds or counts.min() < 2:
        raise BenchError(f"{len(y)} test vehicles with classes {dict(zip(table.classes, counts.tolist()))}: too few "
                         f"for a {folds}-fold probe")
    preds = {name: cross_validated(X, y, K, folds, seed) for name, X in table.sets.items()}
    boot = bootstrap_scores(y, preds, K, n_boot, seed)
    rows = {}
    for name, pred in preds.items():
        acc, f1 = accuracy_f1(y, pred, K)
        rows[name] = {"features": int(table.sets[name].shape[1]),
                      "accuracy": acc, "accuracy_ci95": interval(boot[name][0]),
                      "macro_f1": f1, "macro_f1_ci95": interval(boot[name][1]),
                      "confusion": confusion(y, pred, K).tolist()}
    p = counts / counts.sum()
    null = chance_distribution(y, K, n_boot, seed)
    rows[CHANCE] = {"features": 0, "accuracy": float((p ** 2).sum()), "accuracy_ci95": interval(null[:, 0]),
                    "macro_f1": 1.0 / K, "macro_f1_ci95": interval(null[:, 1]), "confusion": None}
    differences = {}
    for name in preds:
        if name == KINEMATICS:
            continue
        d_acc = boot[name][0] - boot[KINEMATICS][0]
        d_f1 = boot[name][1] - boot[KINEMATICS][1]
        differences[name] = {"accuracy": rows[name]["accuracy"] - rows[KINEMATICS]["accuracy"],
                             "accuracy_ci95": interval(d_acc),
                             "macro_f1": rows[name]["macro_f1"] - rows[KINEMATICS]["macro_f1"],
                             "macro_f1_ci95": interval(d_f1)}
    return {"classes": list(table.classes), "class_counts": counts.tolist(), "vehicles": int(len(y)),
            "windows": int(table.windows.sum()), "folds": folds, "bootstrap": n_boot, "seed": seed,
            "majority_accuracy": float(p.max()), "probes": rows, "vs_kinematics": differences}


# ---------------------------------------------------------------------------------------------
# Output

def render_markdown(report: dict, title: str, caption: str) -> str:
    from tabulate import tabulate

    def ci(v, lo_hi, signed=False):
        f = "{:+.3f}" if signed else "{:.3f}"
        return f"{f.format(v)} [{f.format(lo_hi[0])}, {f.format(lo_hi[1])}]"

    probes = report["probes"]
    rows = [[name, r["features"] or "–", ci(r["accuracy"], r["accuracy_ci95"]), ci(r["macro_f1"], r["macro_f1_ci95"])]
            for name, r in probes.items()]
    main = tabulate(rows, headers=["features", "dimensions", "accuracy [95 % CI]", "macro-F1 [95 % CI]"],
                    tablefmt="github", disable_numparse=True)
    diff_rows = [[name, ci(d["accuracy"], d["accuracy_ci95"], True), ci(d["macro_f1"], d["macro_f1_ci95"], True)]
                 for name, d in report["vs_kinematics"].items()]
    diffs = tabulate(diff_rows, headers=["features", "accuracy minus kinematics", "macro-F1 minus kinematics"],
                     tablefmt="github", disable_numparse=True)
    classes = report["classes"]
    blocks = []
    for name, r in probes.items():
        if r["confusion"] is None:
            continue
        m = [[c] + [str(v) for v in row] for c, row in zip(classes, r["confusion"])]
        blocks.append(f"**{name}** (rows: true style, columns: predicted)\n\n"
                      + tabulate(m, headers=["true \\ predicted"] + classes, tablefmt="github", disable_numparse=True))
    return (f"# {title}\n\n{caption}\n\n{main}\n\n### Paired differences against kinematics\n\n"
            f"Same bootstrap resamples of the vehicles; an interval that excludes 0 is a difference.\n\n{diffs}\n\n"
            "### Confusion matrices (out-of-fold)\n\n" + "\n\n".join(blocks) + "\n")


def plot_report(report: dict, stem: Path, title: str) -> list[Path]:
    from benchmark.errors import require

    require("matplotlib", "plot", "the behaviour analysis figure")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probes = report["probes"]
    names = list(probes)
    with_matrix = [n for n in names if probes[n]["confusion"] is not None]
    fig, axes = plt.subplots(1, 1 + len(with_matrix), figsize=(4.2 + 2.6 * len(with_matrix), 3.6),
                             gridspec_kw={"width_ratios": [1.8] + [1] * len(with_matrix)})
    ax = axes[0]
    x = np.arange(len(names))
    for offset, key, label in ((-0.18, "accuracy", "accuracy"), (0.18, "macro_f1", "macro-F1")):
        values = np.array([probes[n][key] for n in names])
        lo = values - np.array([probes[n][f"{key}_ci95"][0] for n in names])
        hi = np.array([probes[n][f"{key}_ci95"][1] for n in names]) - values
        ax.bar(x + offset, values, 0.36, yerr=[lo, hi], capsize=3, label=label)
    ax.set_xticks(x, [n.replace(" + ", " +\n").replace(" vector", "\nvector") for n in names], fontsize=7)
    ax.set_ylim(0, 1)
    ax.set_ylabel("out-of-fold score (95 % CI)")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=8)
    classes = report["classes"]
    for ax, name in zip(axes[1:], with_matrix):
        m = np.array(probes[name]["confusion"], float)
        share = m / np.maximum(m.sum(1, keepdims=True), 1)
        ax.imshow(share, vmin=0, vmax=1, cmap="Blues")
        for i in range(len(classes)):
            for j in range(len(classes)):
                ax.text(j, i, f"{share[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="white" if share[i, j] > 0.6 else "black")
        ax.set_xticks(range(len(classes)), [c[:4] for c in classes], fontsize=7)
        ax.set_yticks(range(len(classes)), [c[:4] for c in classes], fontsize=7)
        ax.set_title(name, fontsize=7)
        ax.set_xlabel("predicted", fontsize=7)
    axes[1].set_ylabel("true style (row shares)", fontsize=7)
    fig.tight_layout()
    written = []
    for ext in ("png", "pdf"):
        path = Path(f"{stem}.{ext}")
        with atomic_write(path) as fh:
            fig.savefig(fh, format=ext, dpi=110, metadata={"CreationDate": None} if ext == "pdf" else None)
        written.append(path)
    plt.close(fig)
    return written


# ---------------------------------------------------------------------------------------------
# The command

class BehaviourAnalysis(Analysis):
    """`bench analyze behaviour`: probe BAT's behaviour features for the ground-truth driver style."""

    name = "behaviour"
    description = ("do BAT's behaviour features see driver behaviour? A probe predicts each test vehicle's "
                   "driver style from BAT's graph features, its learned behaviour vector and plain kinematics")

    @classmethod
    def add_arguments(cls, parser):
        parser.add_argument("--dataset", default="sim-us101")
        parser.add_argument("--data-dir")
        parser.add_argument("--protocol", default="deo2018")
        parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                            help="protocol field, dataset option or MODEL.option, as for bench run")
        parser.add_argument("--model", default="bat", help="the trained BAT whose behaviour vector is probed")
        parser.add_argument("--profile", choices=("quick", "paper"), default="quick")
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--device", default="cpu")
        parser.add_argument("--no-learned", action="store_true",
                            help="skip the learned behaviour vector (no BAT is trained or loaded)")
        parser.add_argument("--folds", type=int, default=5)
        parser.add_argument("--bootstrap", type=int, default=1000)
        parser.add_argument("--out", default="leaderboards/analysis")
        parser.add_argument("--no-progress", action="store_true")

    def run(self, args) -> list[Path]:
        from benchmark import registry
        from benchmark.cli import check_device, parse_sets
        from benchmark.results import safe_name
        from benchmark.runner import RunConfig, fitted_model, prepare_run, training_lock
        from benchmark.storage import check_writable_dir
        from benchmark.units import FT

        check_device(args.device)
        check_writable_dir(args.out)
        if args.folds < 2 or args.bootstrap < 1:
            raise BenchError(f"--folds {args.folds} --bootstrap {args.bootstrap}: need >= 2 folds and >= 1 resample")
        cls = registry.model(args.model)
        learned = not args.no_learned
        if learned and not (hasattr(cls, "behaviour_vectors") and getattr(cls, "use_behaviour", True)):
            raise BenchError(f"--model {args.model}: has no learned behaviour vector (no behaviour-aware module); "
                             "give a BAT that has one (bat, bat-cartesian, bat-nopriority, ...) or --no-learned")
        cfg = RunConfig(models=[args.model], dataset=args.dataset, data_dir=args.data_dir, protocol=args.protocol,
                        sets=parse_sets(args.set), seed=args.seed, profile=args.profile, device=args.device,
                        progress=not args.no_progress)
        prep = prepare_run(cfg)
        data = registry.dataset(args.dataset).load(args.data_dir, prep.options, progress=cfg.progress)
        driver_styles(data)                                       # fail early on a dataset without styles
        if learned:
            with training_lock(cfg, args.model, prep):
                predictor, _, splits, _, _ = fitted_model(cfg, args.model, prep)
        else:                                   # an untrained instance: its graph rule and row features
            from benchmark.contracts import FitContext
            from benchmark.runner import with_row_features

            ctx = FitContext(protocol=prep.protocol, profile=cfg.profile, device=cfg.device, seed=cfg.seed,
                             progress=cfg.progress, options=prep.model_options[args.model])
            predictor = cls(ctx)
            splits = with_row_features(predictor, prep.splits, prep.protocol, prep.meta, cfg)
        test = splits["test"]
        options = prep.model_options[args.model]
        radius_ft = float(options.get("radius_ft", getattr(cls, "option_defaults", {}).get("radius_ft", 25.0)))
        radius_m = predictor.radius_m() if hasattr(predictor, "radius_m") else radius_ft * FT
        table = collect(data, test, predictor, radius_m, learned)
        report = probe_report(table, args.folds, args.bootstrap, args.seed)
        protocol = prep.protocol
        module = graph_module(predictor)
        if hasattr(predictor, "behaviour_inputs"):
            graph_source = "the model's behaviour_inputs"
        elif module is not None:
            graph_source = f"BAT's GraphFeatures (graph rule {module.rule}, r = {module.radius_m / FT:g} ft)"
        else:
            graph_source = (f"bat.graph on the ego and its grid neighbours (BAT's graph as first implemented), "
                            f"r = {radius_m / FT:g} ft")
        report |= {"dataset": args.dataset, "data_fingerprint": prep.meta["fingerprint"], "protocol": protocol.name,
                   "profile": args.profile, "model": args.model, "graph_features_from": graph_source, "notes": []}
        counts = ", ".join(f"{c} {n}" for c, n in zip(report["classes"], report["class_counts"]))
        caption = (f"Driver-style probe on {args.dataset} (data fingerprint {prep.meta['fingerprint']}), the test "
                   f"split of protocol {protocol.name}: {report['vehicles']} test vehicles ({counts}), "
                   f"{report['windows']} test windows. Multinomial logistic regression (L2, C = 1, standardised "
                   "features), "
                   f"{args.folds}-fold cross-validation by vehicle (stratified, seed {args.seed}); accuracy and "
                   f"macro-F1 of the out-of-fold predictions with 95 % bootstrap intervals over vehicles "
                   f"({args.bootstrap} resamples; they cover the choice of vehicles, not the probe's fit). Chance = "
                   f"guessing with the class shares (its interval: 95 % of such guesses); always answering the "
                   f"majority class scores accuracy {report['majority_accuracy']:.3f}. Graph features: BAT's nine "
                   f"behaviour inputs from {graph_source}, per window the mean of log1p over the history, "
                   f"averaged per vehicle. Kinematics: {', '.join(KINEMATIC_FEATURES)} over the rows the "
                   "vehicle's windows cover (bat/analysis.py states every rule).")
        if learned:
            caption += (f" Learned behaviour vector: the behaviour LSTM's final state of '{args.model}' trained with "
                        f"profile {args.profile}, seed {args.seed}, averaged per vehicle.")
            if args.profile == "quick":
                caption += (" Profile quick: 320 training steps, far from converged; the learned vector of a "
                            "converged BAT may carry more.")
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        stem = out / f"behaviour__{safe_name(args.dataset)}__{safe_name(protocol.name)}__{args.profile}"
        title = f"Do BAT's behaviour features see driver style? — {args.dataset} — {protocol.name} — {args.profile}"
        md = Path(f"{stem}.md")
        write_text_atomic(md, render_markdown(report, title, caption))
        js = Path(f"{stem}.json")
        write_text_atomic(js, json.dumps(report, indent=1, sort_keys=True) + "\n")
        print(md.read_text())
        return [md, js] + plot_report(report, stem, f"{args.dataset}, {report['vehicles']} test vehicles")
