"""`bench sweep`: a grid of runs (models x datasets x seeds x settings), locally or on Ray.

A cell is one (model, dataset, protocol settings, profile, seed, options) run. It is run by the
runner's own `run` with a one-model RunConfig, so it writes exactly the result JSON and stored
predictions that `bench run` writes, in the same place; a finished cell (same configuration key,
which holds the code's identity) is skipped, and unfinished neural training resumes from its
checkpoint. A failing cell is reported at the end with its one-line error; the others go on.

Executors: `local`, a pool of worker processes whose torch / BLAS threads are set so that
workers x threads does not exceed the cores; `ray`, one Ray task per cell, its files shipped back
to the driver's --out. Either way the dataset index is built once, by the driver, before any cell
starts, into the cache that the workers memory-map (--cache-dir: a cache on shared storage for a
cluster).
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import io
import itertools
import json
import os
import re
import sys
import tempfile
import time
import traceback
from pathlib import Path
from statistics import median_high as median

from benchmark.errors import BenchError, one_line
from benchmark.files import atomic_dir, atomic_write
from benchmark.interrupt import Interrupted, graceful_stop, ignore_signals, stop_was_requested
from benchmark.storage import check_writable_dir

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
GRID_KEYS = {"models", "datasets", "dataset", "seeds", "set", "set_grid", "data_dir", "protocol", "profile",
             "device", "train_fraction", "train_dataset", "train_data_dir", "train_set"}
FILE_KEYS = GRID_KEYS | {"grid", "out", "bootstrap", "executor", "workers", "address", "cache_dir",
                         "cpus_per_cell", "description"}


class SweepFailed(BenchError):
    """Some cells failed (listed above the message); the others finished."""

    exit_code = 1


@dataclasses.dataclass(frozen=True)
class Cell:
    model: str
    dataset: str
    seed: int = 0
    sets: tuple = ()                  # sorted (key, value) pairs, as `--set`
    data_dir: str | None = None
    protocol: str = "deo2018"
    profile: str = "quick"
    device: str = "cpu"
    train_fraction: float = 1.0
    train_dataset: str | None = None  # trained on this dataset's train / val splits, scored on `dataset`'s test
    train_data_dir: str | None = None
    train_sets: tuple = ()            # sorted (key, value) pairs, as `--train-set`

    def label(self) -> str:
        extra = "".join(f", {k}={v}" for k, v in self.sets)
        trained = "" if self.train_dataset is None else f" trained on {self.train_dataset}"
        return f"{self.model}{trained} on {self.dataset}, seed {self.seed}{extra}"

    def run_config(self, out, n_boot: int, progress: bool = True):
        from benchmark.runner import RunConfig

        return RunConfig(models=[self.model], dataset=self.dataset, data_dir=self.data_dir,
                         protocol=self.protocol, sets=dict(self.sets), seed=self.seed, profile=self.profile,
                         device=self.device, out=Path(out), progress=progress,
                         train_fraction=self.train_fraction, n_boot=n_boot, train_dataset=self.train_dataset,
                         train_data_dir=self.train_data_dir, train_sets=dict(self.train_sets))


@dataclasses.dataclass
class Plan:
    cell: Cell
    key: str | None                   # None: not computable without preparing the data (dry run)
    path: Path
    done: bool | None                 # None: unknown (a result file exists, its data is not checked)
    estimate_s: float | None = None
    estimate_from: str = ""
    resume: dict | None = None        # what the cell's training checkpoint says (saved_progress)
    running: str | None = None        # "pid N, since ..." when another process is running the cell now
    step_cap: int | None = None       # the converge profile's max_steps for this cell
    replaces: str = ""                # why the result file already at `path` does not count, if one is there


@dataclasses.dataclass
class Sweep:
    cells: list
    out: Path = Path("runs")
    n_boot: int = 200
    executor: str = "local"
    workers: int = 1
    address: str | None = None
    cache_dir: str | None = None
    cpus_per_cell: int | None = None
    logs: Path | None = None

    @property
    def log_dir(self) -> Path:
        return Path(self.logs) if self.logs else Path(self.out) / "logs"


# -- building the grid ------------------------------------------------------------------------

def parse_seeds(text) -> list[int]:
    """'0-4' -> [0, 1, 2, 3, 4]; '0,1,2' -> [0, 1, 2]; a list of ints as is."""
    if isinstance(text, int):
        text = [text]
    if isinstance(text, list):
        parts = [str(x) for x in text]
    else:
        parts = [p.strip() for p in str(text).split(",") if p.strip()]
    seeds = []
    for part in parts:
        span = re.fullmatch(r"(\d+)-(\d+)", part)
        try:
            seeds += list(range(int(span[1]), int(span[2]) + 1)) if span else [int(part)]
        except ValueError:
            raise BenchError(f"--seeds {text}: expected e.g. 0-4 or 0,1,2 (non-negative integers)") from None
    if not seeds or min(seeds) < 0:
        raise BenchError(f"--seeds {text}: expected e.g. 0-4 or 0,1,2 (non-negative integers)")
    return list(dict.fromkeys(seeds))


def _names(value, what) -> list[str]:
    items = value if isinstance(value, list) else str(value).split(",")
    names = [str(x).strip() for x in items if str(x).strip()]
    if not names:
        raise BenchError(f"{what}: expected one or more comma-separated names, got '{value}'")
    twice = next((n for n in names if names.count(n) > 1), None)
    if twice is not None:                       # as `bench run --models`: likely a typo for another name
        raise BenchError(f"{what} {','.join(names)}: {twice} is named twice")
    return names


def parse_set_grid(pairs) -> dict:
    """['horizon=point,window'] (or a TOML table {key: [values]}) -> {key: [values]}."""
    if isinstance(pairs, dict):
        for key, values in pairs.items():
            if values == []:                 # no cell at all, not a grid without this setting
                raise BenchError(f"set_grid {key} = []: no value (give one or more)")
        return {str(k): [str(v) for v in (vs if isinstance(vs, list) else [vs])] for k, vs in pairs.items()}
    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise BenchError(f"--set-grid {pair}: expected key=value1,value2")
        key, values = pair.split("=", 1)
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise BenchError(f"--set-grid {pair}: no value")
        out[key.strip()] = vals
    return out


def _applies(key: str, model: str) -> bool:
    """Whether setting `key` reaches `model`: every plain key does; MODEL.option only its model
    (and variants named MODEL-..., as in `bench run`)."""
    if "." not in key:
        return True
    prefix = key.split(".", 1)[0]
    return model == prefix or model.startswith(prefix + "-")


def expand(spec: dict) -> list[Cell]:
    """Cells of one grid spec {models, datasets, seeds, set, set_grid, ...}, in a stable order."""
    unknown = set(spec) - GRID_KEYS
    if unknown:
        raise BenchError(f"sweep grid: unknown key(s) {', '.join(sorted(unknown))}; "
                         f"valid: {', '.join(sorted(GRID_KEYS))}")
    if "models" not in spec:
        raise BenchError("sweep grid: no models (--models a,b or models = [...])")
    models = _names(spec["models"], "models")
    datasets = _names(spec.get("datasets", spec.get("dataset", "sim-us101")), "datasets")
    data_dir = spec.get("data_dir")
    if data_dir is not None and len(datasets) > 1:
        raise BenchError("--data-dir: only with one dataset (give one sweep grid per dataset)")
    seeds = parse_seeds(spec.get("seeds", [0]))
    fixed = {str(k): str(v) for k, v in (spec.get("set") or {}).items()}
    grid = parse_set_grid(spec.get("set_grid") or {})
    overlap = set(fixed) & set(grid)
    if overlap:
        raise BenchError(f"--set and --set-grid both give {', '.join(sorted(overlap))}")
    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())] or [{}]
    try:
        fraction = float(spec.get("train_fraction", 1.0))
    except (TypeError, ValueError):
        raise BenchError(f"train_fraction {spec.get('train_fraction')}: expected a number") from None
    for key in list(fixed) + list(grid):
        prefix = key.split(".", 1)[0] if "." in key else None
        if prefix is not None and not any(_applies(key, m) for m in models):
            raise BenchError(f"--set {key}: no model of this grid is named '{prefix}' ({', '.join(models)})")
    train_dataset, train_data_dir = spec.get("train_dataset"), spec.get("train_data_dir")
    train_sets = tuple(sorted((str(k), str(v)) for k, v in (spec.get("train_set") or {}).items()))
    if train_dataset is None and (train_data_dir is not None or train_sets):
        raise BenchError("train_data_dir / train_set need train_dataset")
    cells = []
    for dataset, combo, model, seed in itertools.product(datasets, combos, models, seeds):
        sets = tuple(sorted((k, v) for k, v in {**fixed, **combo}.items() if _applies(k, model)))
        cells.append(Cell(model=model, dataset=dataset, seed=seed, sets=sets,
                          data_dir=None if data_dir is None else str(data_dir),
                          protocol=str(spec.get("protocol", "deo2018")), profile=str(spec.get("profile", "quick")),
                          device=str(spec.get("device", "cpu")), train_fraction=fraction,
                          train_dataset=None if train_dataset is None else str(train_dataset),
                          train_data_dir=None if train_data_dir is None else str(train_data_dir),
                          train_sets=train_sets))
    return list(dict.fromkeys(cells))


def read_sweep_file(path) -> tuple[list[Cell], dict]:
    """(cells, settings) of a TOML sweep file: top-level grid keys are defaults for each [[grid]]
    table (no [[grid]]: the top level is the one grid); out, workers, executor... are settings."""
    import tomllib

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise BenchError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise BenchError(f"{path}: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise BenchError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(data) - FILE_KEYS
    if unknown:
        raise BenchError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}; valid: {', '.join(sorted(FILE_KEYS))}")
    defaults = {k: v for k, v in data.items() if k in GRID_KEYS}
    grids = data.get("grid", [defaults])
    if not isinstance(grids, list) or not all(isinstance(g, dict) for g in grids):
        raise BenchError(f"{path}: 'grid' must be an array of tables ([[grid]])")
    cells = []
    for number, grid in enumerate(grids, 1):
        try:
            cells += expand({**defaults, **grid})
        except BenchError as exc:
            raise BenchError(f"{path}: grid {number}: {exc}") from None
    settings = {k: v for k, v in data.items() if k not in GRID_KEYS and k != "grid"}
    if "out" in settings:                          # relative to the working directory, as on the command line
        settings["out"] = str(settings["out"])
    return list(dict.fromkeys(cells)), settings


# -- planning ---------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Resolved:
    """A cell's checked settings: the test side (adapter, protocol, dataset options), the model's
    options and trainer settings ({} without a trainer), and for a transfer cell the training side."""

    adapter: object
    protocol: object
    data_options: dict
    options: dict
    settings: dict
    train_adapter: object = None
    train_options: dict | None = None


def _resolved(cell: Cell, out, n_boot: int) -> Resolved:
    """`cell`'s settings, checked by the runner's own `validate` (`validate_transfer` for a transfer
    cell), as `bench run` checks them, so a sweep refuses exactly what a run refuses."""
    from benchmark import registry
    from benchmark.runner import validate, validate_transfer

    model_cls = registry.model(cell.model)
    cfg = cell.run_config(out, n_boot, progress=False)
    train_adapter = train_options = None
    if cell.train_dataset is None:
        protocol, adapter, data_options, model_options = validate(cfg)
    else:
        protocol, adapter, data_options, model_options, train_adapter, train_options = validate_transfer(cfg)
    options = model_options[cell.model]
    return Resolved(adapter, protocol, data_options, options, check_model_settings(model_cls, protocol, cell, options),
                    train_adapter, train_options)


def check_model_settings(model_cls, protocol, cell: Cell, options: dict) -> dict:
    """Construct the model (no data, no training) so that a bad option or profile fails now;
    returns its trainer settings ({} if it has none)."""
    from benchmark.contracts import FitContext

    ctx = FitContext(protocol=protocol, profile=cell.profile, device=cell.device, seed=cell.seed,
                     progress=False, options=options)
    model = model_cls(ctx)
    return model.settings() if callable(getattr(model, "settings", None)) else {}


def plan(sweep: Sweep, dry_run: bool = False) -> list[Plan]:
    """Every cell's key, result path and state; BenchError (before any work) for a bad cell.

    Data fingerprints of datasets read from a --data-dir are computed (they hash the files);
    a generated dataset (sim-us101) is fingerprinted in a dry run only if it is already made
    (`data_ready`), since fingerprinting it may simulate it. How far each unfinished cell's
    training checkpoint got is read too (`Plan.resume`, for the estimates).
    """
    from benchmark.checkpoints import saved_progress
    from benchmark.files import lock_holder
    from benchmark.runner import checkpoint_dir, finished, lock_path, planned

    fingerprints, plans = {}, []

    def fingerprint_of(name, data_dir, adapter, options):
        key = (name, data_dir, tuple(sorted(options.items())))
        if key not in fingerprints:
            ready = adapter.needs_data_dir or not dry_run or adapter.data_ready(data_dir, options)
            fingerprints[key] = adapter.fingerprint(data_dir, options) if ready else None
        return fingerprints[key]

    for cell in sweep.cells:
        try:
            r = _resolved(cell, sweep.out, sweep.n_boot)
        except BenchError as exc:
            raise BenchError(f"cell {cell.label()}: {exc}") from None
        cfg = cell.run_config(sweep.out, sweep.n_boot)
        fingerprint = fingerprint_of(cell.dataset, cell.data_dir, r.adapter, r.data_options)
        train, train_key = None, None
        if cell.train_dataset is not None:
            train_fp = fingerprint_of(cell.train_dataset, cell.train_data_dir, r.train_adapter, r.train_options)
            if fingerprint is not None and train_fp is not None and (cell.train_dataset, train_fp) != (cell.dataset,
                                                                                                  fingerprint):
                train = (train_fp, r.train_adapter)
                plain = dataclasses.replace(cfg, dataset=cell.train_dataset, train_dataset=None)
                train_key, _ = planned(plain, cell.model, r.protocol, r.train_adapter, train_fp, r.options)
            fingerprint = None if train_fp is None else fingerprint
        if fingerprint is None:
            unknown = (None, r.train_adapter) if cell.train_dataset is not None else None
            key, path = planned(cfg, cell.model, r.protocol, r.adapter, "", r.options, unknown)
            plans.append(Plan(cell, None, path, None if path.exists() else False))
            continue
        key, path = planned(cfg, cell.model, r.protocol, r.adapter, fingerprint, r.options, train)
        train_key = train_key or key                # a plain cell's training key is its result key
        p = Plan(cell, key, path, finished(path, key) is not None)
        if not p.done and path.exists():
            p.replaces = why_stale(path, fingerprint)
        if not p.done:
            p.resume = saved_progress(checkpoint_dir(cell.model, train_key))
            p.running = lock_holder(lock_path(cell.model, train_key))
            p.step_cap = r.settings.get("max_steps") if cell.profile == "converge" else None
        plans.append(p)
    paths = [p.path for p in plans]
    if len(set(paths)) != len(paths):
        dup = next(p for p in paths if paths.count(p) > 1)
        raise BenchError(f"two cells of the sweep write the same result file {dup}")
    return plans


def why_stale(path: Path, fingerprint: str) -> str:
    """Why the stored result at `path`, whose configuration key is not the cell's, will be replaced."""
    try:
        old = json.loads(path.read_text())
        old_fingerprint = str(old.get("data_fingerprint", ""))
    except (OSError, ValueError, AttributeError):
        return "replaces an unreadable result file"
    if old_fingerprint != fingerprint:
        return (f"replaces a result made from other data (fingerprint {old_fingerprint[:8] or '?'}, "
                f"this data {fingerprint[:8]})")
    return "replaces a result of the same data made by other code or options"


def result_cap(result: dict) -> int | None:
    """The step cap a stored converge result trained under (None for other profiles)."""
    return ((result.get("training") or {}).get("rule") or {}).get("max_steps")


def result_seconds(result: dict, step_cap: int | None = None) -> tuple[float, float]:
    """(training, scoring) wall seconds of a stored result; a training resumed from a checkpoint
    counts over every resumption (its `training.wall_seconds`), not only the last one. With
    `step_cap`, a converge training run under another cap is scaled to that cap at its own rate
    (`--set M.max_steps=40000` after runs at 20,000 steps costs about twice as much)."""
    train = float(result.get("train_seconds", 0))
    train = max(train, float((result.get("training") or {}).get("wall_seconds", 0)))
    cap = result_cap(result)
    if step_cap and cap and cap != step_cap:
        train *= step_cap / cap
    return train, float(result.get("eval_seconds", 0))


def add_estimates(plans: list[Plan], previous: list[dict]):
    """Each plan's cost: the median training + scoring time of previous results of the same model,
    dataset and profile; for a training to resume from a converge checkpoint, its steps left to
    the cap at its own rate so far (an upper bound: it may converge sooner) plus that median
    scoring time. Without either, `estimate_from` names what another profile took (not counted as
    an estimate: profiles differ by orders of magnitude)."""
    for p in plans:
        trained = p.cell.train_dataset or p.cell.dataset
        same = [r for r in previous if r.get("model") == p.cell.model and r.get("dataset") == p.cell.dataset
                and (r.get("train_dataset") or r.get("dataset")) == trained]
        matching = [r for r in same if r.get("profile") == p.cell.profile]
        exact = [result_seconds(r, p.step_cap) for r in matching]
        on_training_data = [result_seconds(r, p.step_cap)[0] for r in previous
                            if p.cell.train_dataset and r.get("model") == p.cell.model
                            and r.get("dataset") == trained and not r.get("train_dataset")
                            and r.get("profile") == p.cell.profile]
        if exact:
            p.estimate_s = median([t + e for t, e in exact])
            p.estimate_from = f"{len(exact)} previous run{'s' if len(exact) > 1 else ''}"
            if p.step_cap and any(result_cap(r) not in (None, p.step_cap) for r in matching):
                p.estimate_from += f", training scaled to the cap of {p.step_cap:,} steps"
        elif on_training_data:
            p.estimate_s = median(on_training_data)
            p.estimate_from = (f"the training of {len(on_training_data)} previous run"
                               f"{'s' if len(on_training_data) > 1 else ''} on {trained}, scoring not counted")
        elif same:
            others = sorted({r.get("profile") for r in same})
            took = [f"{o} took {fmt_seconds(median([sum(result_seconds(r)) for r in same if r.get('profile') == o]))}"
                    for o in others]
            p.estimate_from = ", ".join(took)
        resume = p.resume or {}
        if p.step_cap and resume.get("step") and resume.get("seconds"):
            per_step = resume["seconds"] / resume["step"]
            left = max(0, p.step_cap - resume["step"]) * per_step
            scoring = median([e for _, e in exact]) if exact else None
            p.estimate_s = left + (scoring or 0.0)
            p.estimate_from = (f"{fmt_seconds(left)} of training at most, at its {per_step:.2f} s/step so far, "
                               + ("+ scoring as before" if scoring is not None else "scoring not counted"))
    _estimate_from_siblings(plans)


def _estimate_from_siblings(plans: list[Plan]) -> None:
    """A converge cell with nothing to go on (no previous result, no checkpoint of its own) is
    estimated at the rate of the checkpoints of its model's other cells on the same dataset (other
    seeds, usually): the cap's steps at their median seconds per step, an upper bound."""
    rates: dict = {}
    for p in plans:
        r = p.resume or {}
        if p.step_cap and r.get("step") and r.get("seconds"):
            rates.setdefault((p.cell.model, p.cell.dataset, p.cell.profile), []).append(r["seconds"] / r["step"])
    for p in plans:
        sibling = rates.get((p.cell.model, p.cell.dataset, p.cell.profile))
        if p.done is False and p.estimate_s is None and p.step_cap and not p.resume and sibling:
            per_step = median(sibling)
            p.estimate_s = p.step_cap * per_step
            p.estimate_from = (f"{fmt_seconds(p.estimate_s)} of training at most, at the {per_step:.2f} s/step of "
                               f"{len(sibling)} other cell{'s' if len(sibling) > 1 else ''} of {p.cell.model} so far, "
                               "scoring not counted")


def previous_results(*dirs) -> list[dict]:
    out = []
    for d in dirs:
        if d and Path(d).is_dir():
            for path in Path(d).rglob("*.json"):
                try:
                    r = json.loads(path.read_text())
                except (OSError, json.JSONDecodeError, UnicodeDecodeError):
                    continue
                if isinstance(r, dict) and r.get("kind") == "bench-result":
                    out.append(r)
    return out


def fmt_seconds(s) -> str:
    if s is None:
        return "?"
    s = int(round(s))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def resume_state(p: Plan) -> str:
    """What a dry run says of an unfinished cell's checkpoint ("" without one)."""
    r = p.resume
    if not r:
        return ""
    if "unreadable" in r:
        return f", checkpoint unreadable ({r['unreadable']})"
    where = "last checkpoint at" if p.running else "resumes at"
    if "step" in r:
        cap = f" of at most {p.step_cap:,}" if p.step_cap else ""
        return f", {where} step {r['step']:,}{cap} ({r['phase']} phase, {fmt_seconds(r['seconds'])} trained)"
    if r.get("batches_done"):
        return f", {where} batch {r['batches_done']:,} of epoch {r['epochs_done'] + 1}"
    return f", {where} the end of epoch {r['epochs_done']}"


def wall_seconds(durations: list[float], workers: int) -> float:
    """Wall time of cells of these durations run in this order by `workers` workers, each cell
    starting on the first worker to come free (as the local executor starts them): a cell is never
    split, so one long cell is at least its own length however many workers there are."""
    free = [0.0] * max(1, workers)
    for d in durations:
        heapq.heapreplace(free, free[0] + d)
    return max(free)


def describe(plans: list[Plan], workers: int) -> str:
    """The dry-run listing: one line per cell, then the totals."""
    lines = []
    for i, p in enumerate(plans, 1):
        state = {True: "done", False: "to run", None: "result exists (data not made yet, so not checked)"}[p.done]
        if p.running:
            state = f"running in another process ({p.running})"
        state += resume_state(p) + (f"; {p.replaces}" if p.replaces else "")
        if p.done is not False:
            est = ""
        elif p.estimate_s is not None:
            est = f"  est. {fmt_seconds(p.estimate_s)} ({p.estimate_from})"
        else:
            est = (f"  est. unknown (no {p.cell.profile} run of this model on this dataset yet"
                   + (f"; {p.estimate_from})" if p.estimate_from else ")"))
        lines.append(f"{i:>3}. {p.cell.label()} [{p.cell.protocol}, {p.cell.profile}] -> {p.path.name}: {state}{est}")
    todo = [p for p in plans if p.done is False]
    unchecked = sum(1 for p in plans if p.done is None)
    resuming = sum(1 for p in todo if p.resume and "unreadable" not in p.resume)
    known = [p.estimate_s for p in todo if p.estimate_s is not None]
    total = sum(known)
    head = (f"{len(plans)} cells: {sum(1 for p in plans if p.done)} done, "
            + (f"{unchecked} with a result not checked, " if unchecked else "")
            + f"{len(todo)} to run" + (f" ({resuming} from a checkpoint)" if resuming else ""))
    if todo and not known:
        lines.append(f"{head}; no estimate (no previous run of their model, dataset and profile in the --out)")
    elif todo:
        lines.append(f"{head}; estimated {fmt_seconds(total)} of work"
                     + (f" for the {len(known)} with an estimate" if len(known) != len(todo) else "")
                     + f", about {fmt_seconds(wall_seconds(known, workers))} wall time on {workers} worker"
                     + ("s" if workers > 1 else ""))
    else:
        lines.append(f"{head}.")
    return "\n".join(lines)


# -- running one cell (in a worker) -----------------------------------------------------------

def set_threads(threads: int):
    """Cap BLAS and torch threads of this process (env for libraries not yet loaded)."""
    for var in THREAD_VARIABLES:
        os.environ[var] = str(threads)
    if "torch" in sys.modules:
        import torch
        torch.set_num_threads(threads)


def run_cell(cell: Cell, out: str, n_boot: int, log_path: str, threads: int) -> dict:
    """Run one cell with the runner, stdout and stderr (with its progress) into `log_path`.

    Returns {"status": "done" | "reused" | "failed" | "interrupted", "error": one line, "seconds": wall time}.
    """
    from benchmark.runner import run

    set_threads(threads)
    start = time.perf_counter()
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"== {time.strftime('%Y-%m-%d %H:%M:%S')} {cell.label()} [{cell.protocol}, {cell.profile}], "
              f"{threads} thread(s)", flush=True)
        try:
            if stop_was_requested():
                raise Interrupted("not started: the sweep was asked to stop")
            run(cell.run_config(out, n_boot, progress=True))
            status, error = "done", ""
        except Interrupted as exc:
            status, error = "interrupted", str(exc)
            print(f"bench: {exc}")
        except BenchError as exc:
            status, error = "failed", str(exc)
            print(f"bench: error: {exc}")
        except Exception as exc:                       # a crash of one cell must not stop the others
            status, error = "failed", f"{type(exc).__name__}: {one_line(exc)}"
            traceback.print_exc()
        print(f"== {status} in {time.perf_counter() - start:.1f} s", flush=True)
    return {"status": status, "error": error, "seconds": time.perf_counter() - start}


def run_cell_shipped(cell: Cell, n_boot: int, threads: int, cache_dir: str | None) -> dict:
    """A Ray task: run the cell into a temporary --out and return its files (bytes) and log."""
    if cache_dir:
        os.environ["BENCH_CACHE"] = cache_dir
    with tempfile.TemporaryDirectory(prefix="bench-cell-") as tmp:
        log = Path(tmp) / "cell.log"
        outcome = run_cell(cell, str(Path(tmp) / "out"), n_boot, str(log), threads)
        files = {}
        for path in sorted((Path(tmp) / "out").rglob("*")):
            if path.is_file():
                files[str(path.relative_to(Path(tmp) / "out"))] = path.read_bytes()
        outcome["files"] = files
        outcome["log"] = log.read_text() if log.exists() else ""
    return outcome


def receive_files(files: dict, out: Path):
    """Write a shipped cell's files under `out`: predictions directories renamed into place
    complete, the result JSON last (so a result never points at missing predictions)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups: dict = {}
    for rel, data in files.items():
        top = Path(rel).parts[0]
        groups.setdefault(top, {})[rel] = data
    for top in sorted(groups, key=lambda t: t.endswith(".json")):
        target = out / top
        if top.endswith(".json") and len(groups[top]) == 1:
            with atomic_write(target) as fh:
                fh.write(groups[top][top])
            continue
        with atomic_dir(target) as tmp:
            for rel, data in groups[top].items():
                dest = tmp / Path(rel).relative_to(top)
                dest.parent.mkdir(parents=True, exist_ok=True)
                dest.write_bytes(data)


# -- the driver -------------------------------------------------------------------------------

def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def prepare_indexes(plans: list[Plan], out, n_boot: int, progress: bool = True):
    """Build (or load) each dataset index that a pending cell needs, once, before any cell runs."""
    from benchmark.cache import SCORING_ONLY
    from benchmark.runner import prepare_run

    seen = set()
    for p in plans:
        if p.done:
            continue
        r = _resolved(p.cell, out, n_boot)
        shaping = {k: v for k, v in r.protocol.to_dict().items() if k not in SCORING_ONLY}
        ident = (p.cell.dataset, p.cell.data_dir, p.cell.train_dataset, p.cell.train_data_dir,
                 json.dumps([sorted(r.data_options.items()), sorted((r.train_options or {}).items()), shaping],
                            sort_keys=True))
        if ident in seen:
            continue
        seen.add(ident)
        names = p.cell.dataset if p.cell.train_dataset is None else f"{p.cell.train_dataset} and {p.cell.dataset}"
        print(f"sweep: preparing the index of {names} under {r.protocol.name}", flush=True)
        with contextlib.redirect_stdout(io.StringIO()):
            prepare_run(p.cell.run_config(out, n_boot, progress=progress))


class Progress:
    """The sweep's one-line progress. `estimates`: cell key -> its dry-run estimate in seconds (None:
    unknown); the executor calls `begin(key)` when a worker takes a cell and `end(key, seconds)` when
    it returns (`seconds` only when it finished)."""

    def __init__(self, total: int, workers: int, estimates: dict):
        self.total, self.workers = total, workers
        self.pending = dict(estimates)        # the unfinished cells' estimates
        self.began: dict = {}                 # key -> perf_counter() when its worker took it
        self.done, self.failed, self.stopped, self.start, self.durations = 0, 0, 0, time.perf_counter(), []
        self.started: int | None = None       # cells handed to a worker, where the executor counts them
        self.paced_seconds = self.paced_estimates = 0.0   # finished cells that had an estimate

    def begin(self, key) -> None:
        self.began[key] = time.perf_counter()
        self.started = (self.started or 0) + 1

    def end(self, key, seconds: float | None = None) -> None:
        estimate = self.pending.pop(key, None)
        self.began.pop(key, None)
        if seconds is not None and estimate:
            self.paced_seconds += seconds
            self.paced_estimates += estimate

    def pace(self) -> float:
        """How long the finished cells took over what their estimates said (1 before any has finished):
        the estimates come from earlier runs, often on a machine loaded or idle in another way."""
        return self.paced_seconds / self.paced_estimates if self.paced_estimates else 1.0

    def remaining_s(self) -> float | None:
        """Wall seconds left: every unfinished cell's estimate times the pace so far (where it has no
        estimate, the mean time of the cells finished so far), less what a running cell has already
        run, laid out on the workers as `wall_seconds` does; None while some cell has no estimate and
        none has finished."""
        left = self.total - (self.done + self.failed + self.stopped)
        fallback = sum(self.durations) / len(self.durations) if self.durations else None
        pace, now = self.pace(), time.perf_counter()
        running, waiting = [], []
        for key, estimate in self.pending.items():
            estimate = fallback if estimate is None else estimate * pace
            if estimate is None:
                return None
            if key in self.began:
                running.append(max(0.0, estimate - (now - self.began[key])))
            else:
                waiting.append(estimate)
        unknown = left - len(self.pending)    # cells the executor gave no estimate for (Ray)
        if unknown > 0:
            if fallback is None:
                return None
            waiting += [fallback] * unknown
        return wall_seconds(running + waiting, self.workers) if running or waiting else 0.0

    def line(self, what: str) -> str:
        finished = self.done + self.failed + self.stopped
        left = self.total - finished
        running = min(self.workers, left) if self.started is None else self.started - finished
        elapsed = time.perf_counter() - self.start
        stopped = f", {self.stopped} stopped" if self.stopped else ""
        return (f"sweep: [{self.done} done, {running} running, {self.failed} failed{stopped}, {left - running} "
                f"waiting] {fmt_seconds(elapsed)} elapsed, ~{fmt_seconds(self.remaining_s())} left; {what}")


def run_sweep(sweep: Sweep, dry_run: bool = False, progress: bool = True, announce: str | None = None) -> list[dict]:
    """Plan, then run every cell that is not done; returns [{cell, status, error, seconds}].
    `announce` is printed once the plan has passed its checks (bad input fails before it)."""
    if sweep.workers < 1:
        raise BenchError(f"--workers {sweep.workers}: expected 1 or more")
    if sweep.executor not in ("local", "ray"):
        raise BenchError(f"--executor {sweep.executor}: expected local or ray")
    if sweep.cpus_per_cell is not None and sweep.cpus_per_cell < 1:
        raise BenchError(f"--cpus-per-cell {sweep.cpus_per_cell}: expected 1 or more")
    if sweep.cache_dir:
        sweep.cache_dir = str(Path(sweep.cache_dir).resolve())
        check_writable_dir(sweep.cache_dir, "--cache-dir")
        os.environ["BENCH_CACHE"] = sweep.cache_dir
    if sweep.logs:
        check_writable_dir(sweep.logs, "--logs")
    if sweep.executor == "ray":
        from benchmark.errors import require
        require("ray", "ray", "bench sweep --executor ray")
    out = Path(sweep.out)
    if out.exists() and not out.is_dir():
        raise BenchError(f"--out {out}: is a file, not a directory")
    plans = plan(sweep, dry_run=dry_run)
    add_estimates(plans, previous_results(out))
    if dry_run:
        print(describe(plans, sweep.workers))
        return []
    todo = [p for p in plans if not p.done]
    if announce:
        print(announce, flush=True)
    print(f"sweep: {len(plans)} cells, {len(plans) - len(todo)} already done, {len(todo)} to run "
          f"({sweep.executor} executor, {sweep.workers} worker{'s' if sweep.workers > 1 else ''}); "
          f"logs in {sweep.log_dir}/", flush=True)
    for p in todo:
        if p.replaces:
            print(f"sweep: {p.path}: {p.replaces}", flush=True)
    if not todo:
        return []
    prepare_indexes(todo, out, sweep.n_boot, progress=progress)
    runner = run_local if sweep.executor == "local" else run_ray
    outcomes = runner(sweep, todo)
    failed = [o for o in outcomes if o["status"] == "failed"]
    for o in failed:
        print(f"sweep: FAILED {o['cell'].label()}: {o['error']} (log: {o['log']})", file=sys.stderr)
    if failed:
        raise SweepFailed(f"{len(failed)} of {len(todo)} cells failed (listed above); the other results are "
                          f"written; rerun the sweep to retry the failed ones")
    print(f"sweep: all {len(todo)} cells finished; results under {out}/")
    return outcomes


def run_in_workers(cfg, jobs: int, progress: bool = True) -> list[dict]:
    """`bench run --jobs N`: the models of RunConfig `cfg` as the cells of a local sweep with `jobs`
    worker processes, each with cores / N torch threads (the result files of the serial `run` at
    that thread count; each model's output goes to its log under cfg.out/logs). Returns the
    result dicts in the order of cfg.models."""
    from benchmark.results import read_result
    from benchmark.runner import validate

    validate(cfg)       # a bad setting in the words of the serial run, not those of one of its cells
    spec = {"models": list(cfg.models), "datasets": [cfg.dataset], "seeds": [cfg.seed], "set": dict(cfg.sets),
            "protocol": cfg.protocol, "profile": cfg.profile, "device": cfg.device,
            "train_fraction": cfg.train_fraction}
    if cfg.data_dir is not None:
        spec["data_dir"] = cfg.data_dir
    sweep = Sweep(cells=expand(spec), out=Path(cfg.out), n_boot=cfg.n_boot, workers=jobs)
    run_sweep(sweep, progress=progress, announce=f"running {len(cfg.models)} models in {jobs} worker processes; "
                                                 f"each model's output in {cfg.out}/logs/")
    return [read_result(p.path) for p in plan(sweep)]


def log_path(sweep: Sweep, p: Plan) -> Path:
    return sweep.log_dir / f"{p.path.stem}.log"


def run_local(sweep: Sweep, todo: list[Plan]) -> list[dict]:
    """Run the cells in `sweep.workers` worker processes, a fresh one per cell, at most one cell
    per worker handed out at a time.

    The first SIGINT or SIGTERM of the sweep starts no further cell and asks the running ones to
    stop at their next training step (a shared event the workers watch; they ignore the signals
    themselves): each saves its checkpoint, and Interrupted is raised once they have all returned.
    A second Ctrl-C kills the workers at once.
    """
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    threads = max(1, cores() // sweep.workers)
    saved = {var: os.environ.get(var) for var in THREAD_VARIABLES}
    for var in THREAD_VARIABLES:                        # inherited by the spawned workers
        os.environ[var] = str(threads)
    track = Progress(len(todo), sweep.workers, {id(p): p.estimate_s for p in todo})
    context = multiprocessing.get_context("spawn")
    stop_event = context.Event()
    try:
        # a fresh process per cell: each cell runs (and records) the code as it is when the cell starts
        pool = ProcessPoolExecutor(max_workers=sweep.workers, mp_context=context, max_tasks_per_child=1,
                                   initializer=ignore_signals, initargs=(stop_event,))
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
    waiting, running, outcomes = list(todo), {}, []
    message = "no new cell starts; the running ones stop at their next training step and save a checkpoint"
    try:
        with graceful_stop(message) as stop:
            while waiting or running:
                if stop.requested:
                    stop_event.set()
                while waiting and len(running) < sweep.workers and not stop.requested:
                    p = waiting.pop(0)
                    running[pool.submit(run_cell, p.cell, str(sweep.out), sweep.n_boot, str(log_path(sweep, p)),
                                        threads)] = p
                    track.begin(id(p))
                if not running:
                    break
                finished, _ = wait(running, timeout=1.0, return_when=FIRST_COMPLETED)
                for future in finished:
                    p = running.pop(future)
                    outcomes.append(_record(track, p, _outcome(future), log_path(sweep, p)))
    except BaseException as exc:
        if isinstance(exc, KeyboardInterrupt):          # a second Ctrl-C: stop at once
            for worker in multiprocessing.active_children():
                worker.kill()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    if stop.requested:
        stopped = sum(o["status"] == "interrupted" for o in outcomes)
        raise stop.stopped(f"sweep stopped by {{by}}: {stopped} running cell(s) saved a checkpoint and "
                           f"{len(waiting)} did not start; results finished so far are written; rerun the sweep to "
                           "resume")
    return outcomes


def _outcome(future) -> dict:
    try:
        return future.result()
    except Exception as exc:                     # the worker process itself died
        return {"status": "failed", "error": f"worker died: {type(exc).__name__}: {one_line(exc)}", "seconds": None}


def _record(track: Progress, p: Plan, outcome: dict, log: Path) -> dict:
    finished = outcome["status"] not in ("failed", "interrupted")
    track.end(id(p), outcome.get("seconds") if finished else None)
    if outcome["status"] == "failed":
        track.failed += 1
        what = f"FAILED {p.cell.label()}: {outcome['error']}"
    elif outcome["status"] == "interrupted":
        track.stopped += 1
        what = f"stopped {p.cell.label()}: {outcome['error']}"
    else:
        track.done += 1
        if outcome.get("seconds") is not None:
            track.durations.append(outcome["seconds"])
        what = f"finished {p.cell.label()} ({fmt_seconds(outcome.get('seconds'))})"
    print(track.line(what), flush=True)
    return {"cell": p.cell, "status": outcome["status"], "error": outcome["error"],
            "seconds": outcome.get("seconds"), "log": str(log)}


def cell_resources(cell: Cell, cpus_per_cell: int | None) -> dict:
    """Ray resources of a cell: GPUs from its device, CPUs from --cpus-per-cell or its profile
    (1 for the quick profile, 2 for longer training)."""
    cpus = cpus_per_cell or (1 if cell.profile == "quick" else 2)
    return {"num_cpus": cpus, "num_gpus": 1 if cell.device.startswith("cuda") else 0}


def run_ray(sweep: Sweep, todo: list[Plan]) -> list[dict]:
    import ray

    cache = os.environ.get("BENCH_CACHE")
    started = not ray.is_initialized()
    if started:
        # this machine's cache for a Ray started here; on a cluster only a --cache-dir (shared storage)
        shared = cache if cache and (sweep.cache_dir or not sweep.address) else None
        env = {"env_vars": {"BENCH_CACHE": shared}} if shared else None
        kwargs = {"address": sweep.address} if sweep.address else {"num_cpus": cores()}
        try:
            ray.init(runtime_env=env, log_to_driver=False, **kwargs)
        except Exception as exc:
            raise BenchError(f"--executor ray: cannot start or reach Ray"
                             f"{' at ' + sweep.address if sweep.address else ''}: {one_line(exc)}") from None
    try:
        return _run_ray_tasks(ray, sweep, todo)
    finally:
        if started:
            ray.shutdown()


def _run_ray_tasks(ray, sweep: Sweep, todo: list[Plan]) -> list[dict]:
    remote = ray.remote(run_cell_shipped)
    track = Progress(len(todo), max(1, int(ray.cluster_resources().get("CPU", 1))), {})
    pending = {}
    for p in todo:
        res = cell_resources(p.cell, sweep.cpus_per_cell)
        ref = remote.options(**res).remote(p.cell, sweep.n_boot, res["num_cpus"], sweep.cache_dir)
        pending[ref] = p
    outcomes = []
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        p = pending.pop(ready[0])
        log = log_path(sweep, p)
        try:
            outcome = ray.get(ready[0])
            receive_files(outcome.pop("files"), Path(sweep.out))
            log.parent.mkdir(parents=True, exist_ok=True)
            with open(log, "a") as fh:
                fh.write(outcome.pop("log"))
        except Exception as exc:
            outcome = {"status": "failed", "error": f"Ray task failed: {type(exc).__name__}: {one_line(exc)}"}
        outcomes.append(_record(track, p, outcome, log))
    return outcomes


def _whole_setting(settings: dict, name: str, default: int | None, source) -> int | None:
    """settings[name] (default when absent) if it is a whole number; a float or a string is refused,
    not truncated."""
    value = settings.get(name, default)
    if value is None and default is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise BenchError(f"{source}: {name} = {value!r}: expected an integer")
    return value


def sweep_from_args(args) -> tuple[Sweep, bool]:
    """The Sweep of `bench sweep` arguments (a FILE, or the grid on the command line)."""
    grid_given = any(getattr(args, k) is not None for k in ("models", "datasets", "seeds", "set_grid", "train_dataset",
                                                          "train_data_dir", "train_set"))
    settings = {}
    if args.file:
        if grid_given or args.set:
            raise BenchError("bench sweep FILE: give the grid either in the file or on the command line, not both")
        cells, settings = read_sweep_file(args.file)
    else:
        if args.models is None:
            raise BenchError("bench sweep: give a sweep FILE or --models a,b (with --datasets, --seeds, ...)")
        from benchmark.cli import parse_sets

        spec = {"models": args.models, "datasets": args.datasets or "sim-us101", "seeds": args.seeds or "0",
                "set": parse_sets(args.set), "set_grid": parse_set_grid(args.set_grid),
                "protocol": args.protocol or "deo2018", "profile": args.profile or "quick",
                "device": args.device or "cpu", "train_fraction": args.train_fraction or 1.0}
        if args.data_dir:
            spec["data_dir"] = args.data_dir
        for key, value in (("train_dataset", args.train_dataset), ("train_data_dir", args.train_data_dir),
                           ("train_set", parse_sets(args.train_set) if args.train_set else None)):
            if value:
                spec[key] = value
        cells = expand(spec)
    for name, value in (("out", args.out), ("bootstrap", args.bootstrap), ("executor", args.executor),
                        ("workers", args.workers), ("address", args.address), ("cache_dir", args.cache_dir),
                        ("cpus_per_cell", args.cpus_per_cell)):
        if value is not None:
            settings[name] = value
    source = args.file or "bench sweep"
    n_boot, workers, cpus = (_whole_setting(settings, name, default, source) for name, default in
                             (("bootstrap", 200), ("workers", 1), ("cpus_per_cell", None)))
    try:
        sweep = Sweep(cells=cells, out=Path(settings.get("out", "runs")), n_boot=n_boot,
                      executor=str(settings.get("executor", "local")), workers=workers,
                      address=settings.get("address"), cache_dir=settings.get("cache_dir"),
                      cpus_per_cell=cpus, logs=args.logs)
    except (TypeError, ValueError) as exc:
        raise BenchError(f"bench sweep: bad setting ({exc})") from None
    # a sweep file may hold Ray settings for the runs that use Ray; a flag given for this run must be read
    for flag, value in (("--address", args.address), ("--cpus-per-cell", args.cpus_per_cell)):
        if value is not None and sweep.executor == "local":
            raise BenchError(f"{flag} {value}: a setting of the Ray executor (--executor ray); the local executor "
                             "runs --workers processes on this machine")
    return sweep, args.dry_run
