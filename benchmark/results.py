"""Result files: one JSON per (model, dataset, protocol, profile, seed), written atomically."""

from __future__ import annotations

import functools
import hashlib
import json
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from benchmark.errors import BadInput, BenchError
from benchmark.files import atomic_write
from benchmark.storage import write_error

SCHEMA_VERSION = 1
# The numerics of the core (windowing, scoring, metrics, the runner's data flow): bump it by hand
# whenever a change there moves any stored number. It goes into every configuration key together
# with the model's and the dataset adapter's own `version`, so a stored result is reused only when
# the current code would produce it (a hash of the sources would invalidate every result at every
# commit, also for edits that change no number).
NUMERICS_VERSION = "2"


def write_json(path: Path, obj) -> None:
    """Write via a temporary file in the same directory and rename: never half-written; with the
    user's normal permissions (benchmark.files). An OSError (full disk, read-only folder) is one
    BenchError naming the file."""
    try:
        with atomic_write(path, "w") as fh:
            json.dump(obj, fh, indent=1, sort_keys=True)
            fh.write("\n")
    except OSError as exc:
        raise write_error(path, exc) from None


def code_identity(model_cls, adapter) -> dict:
    """The versions of the code that produce a result: the core's NUMERICS_VERSION, the model's
    and the adapter's own `version` attributes (bumped by hand when their numbers change)."""
    return {"numerics": NUMERICS_VERSION, "model": str(getattr(model_cls, "version", "1")),
            "adapter": str(adapter.version)}


def config_key(model, dataset, protocol: dict, profile, seed, data_fingerprint, options, train_fraction,
               code: dict) -> str:
    """Hash of everything that decides a result's numbers, the code's identity (`code_identity`) included."""
    text = json.dumps([model, dataset, protocol, profile, seed, data_fingerprint, options, train_fraction, code],
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def vehicle_sums(scores, protocol) -> dict:
    """Compact per-vehicle error sums of the overall test set, for bootstraps across results.

    {"steps": [the future steps the horizon rule reads], "rows": one string per test vehicle,
    "<vehicle id> <summed squared error per step...> <valid samples per step...>"}. The 'point'
    rule reads the horizon steps only; 'window' every step up to the last horizon. A horizon RMSE
    is sqrt(sum sq_err / sum count) over the (weighted) vehicles per step, then reduced to horizons
    with the protocol's rule. One line per vehicle keeps the result file small.
    """
    import numpy as np

    steps = list(protocol.horizon_steps)
    if protocol.horizon != "point":
        steps = list(range(steps[-1] + 1))
    vehicles, cluster = np.unique(scores.vehicle, return_inverse=True)
    sq = np.where(scores.mask, scores.sq, 0.0)[:, steps]
    count = scores.mask[:, steps].astype(np.int64)
    sq_sum = np.zeros((len(vehicles), len(steps)))
    count_sum = np.zeros((len(vehicles), len(steps)), np.int64)
    np.add.at(sq_sum, cluster, sq)
    np.add.at(count_sum, cluster, count)
    rows = [" ".join([str(int(v))] + [f"{x:.9g}" for x in sq_row] + [str(int(c)) for c in c_row])
            for v, sq_row, c_row in zip(vehicles, sq_sum, count_sum)]
    return {"steps": steps, "rows": rows}


def subset_vehicle_sums(scores, protocol) -> dict:
    """`vehicle_sums` of each maneuver subset ({"keep": {...}, "merge": ..., "left": ..., "right": ...}),
    for paired comparisons per subset; a vehicle appears in the subsets it has samples in."""
    return {name: vehicle_sums(part, protocol) for name, part in scores.by_subset()}


def read_vehicle_sums(per_vehicle: dict):
    """(vehicle ids (V,) int64, sq_err (V, C), count (V, C)) of a result's `per_vehicle`."""
    import numpy as np

    n = len(per_vehicle["steps"])
    parts = [row.split() for row in per_vehicle["rows"]]
    if any(len(p) != 1 + 2 * n for p in parts):
        raise ValueError(f"per-vehicle rows must hold a vehicle id and 2 x {n} numbers")
    vehicles = np.array([int(p[0]) for p in parts], np.int64)
    values = np.array([[float(x) for x in p[1:]] for p in parts], float).reshape(len(parts), 2 * n)
    return vehicles, values[:, :n], values[:, n:]


def variant_label(options: dict, train_fraction: float) -> str:
    """'' for a model run as registered; else e.g. 'radius_ft=0' or 'train 25%'."""
    parts = [f"{k}={v}" for k, v in sorted(options.items())]
    if train_fraction != 1:
        parts.append(f"train {train_fraction:.0%}")
    return ", ".join(parts)


def safe_name(text: str, limit: int = 40) -> str:
    """`text` usable in a file name; a short hash replaces anything unsafe or too long."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in text)
    if safe != text or len(safe) > limit:
        safe = safe[:30] + "-" + hashlib.sha256(text.encode()).hexdigest()[:8]
    return safe


def result_path(out_dir: Path, result: dict) -> Path:
    variant = result.get("variant", "")
    tag = f"__{safe_name(variant)}" if variant else ""
    train = result.get("train_dataset")
    if train:                    # trained on another dataset (or the same one with other data)
        same = train == result["dataset"]
        tag += f"__trained-on-{safe_name(train)}" + (f"-{result['train_data_fingerprint'][:8]}" if same else "")
    name = (f"{result['dataset']}__{result['model']}{tag}__{safe_name(result['protocol']['name'])}"
            f"__{result['profile']}__seed{result['seed']}.json")
    return Path(out_dir) / name


# What a stored result must hold to be rendered, audited, re-scored or plotted: field -> type.
REQUIRED = {"kind": str, "model": str, "dataset": str, "protocol": dict, "profile": str, "seed": int,
            "horizons_s": list, "splits": dict}


def check_result(path: Path, result) -> dict:
    """`result` if it is a complete bench result; else BadInput naming the file and the field."""
    if not isinstance(result, dict):
        raise BadInput(path, f"not a bench result (a JSON {type(result).__name__}, expected an object)")
    if result.get("kind") != "bench-result":
        raise BadInput(path, f"not a bench result (kind {result.get('kind')!r}, expected 'bench-result')")
    for name, kind in REQUIRED.items():
        if name not in result:
            raise BadInput(path, f"bench result without the field '{name}'")
        value = result[name]
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise BadInput(path, f"field '{name}' is a {type(value).__name__}, expected {kind.__name__}")
    overall = result["splits"].get("overall")
    if not isinstance(overall, dict) or not isinstance(overall.get("rmse_m"), list):
        raise BadInput(path, "bench result without splits.overall.rmse_m")
    if len(overall["rmse_m"]) != len(result["horizons_s"]):
        raise BadInput(path, f"splits.overall.rmse_m has {len(overall['rmse_m'])} values for "
                       f"{len(result['horizons_s'])} horizons")
    from benchmark.protocol import Protocol
    try:
        Protocol.from_dict(result["protocol"])
    except (TypeError, ValueError) as exc:
        raise BadInput(path, f"field 'protocol' is not a protocol ({exc})") from None
    predictions = result.get("predictions")
    if predictions is not None and not isinstance(predictions, str):
        raise BadInput(path, f"field 'predictions' is a {type(predictions).__name__}, expected str")
    return result


def read_result(path: Path) -> dict:
    """One stored result, checked (`check_result`); BadInput for an unreadable or truncated file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise BadInput(path, f"cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise BadInput(path, "not a text file (not UTF-8)") from None
    try:
        result = json.loads(text)
    except json.JSONDecodeError as exc:
        what = "truncated" if exc.pos >= len(text.rstrip()) else "not valid JSON"
        raise BadInput(path, f"{what} ({exc.msg})", line=exc.lineno, column=exc.colno) from None
    return check_result(path, result)


def result_files(runs_dir: Path) -> list[Path]:
    """Every *.json below `runs_dir` except those inside stored predictions folders, sorted."""
    return sorted(p for p in Path(runs_dir).rglob("*.json")
                  if not any(part.endswith(".preds") for part in p.relative_to(runs_dir).parts[:-1]))


def require_runs_dir(runs_dir: Path) -> Path:
    """`runs_dir` as a Path; BenchError in one line when it is not a directory."""
    runs_dir = Path(runs_dir)
    if not runs_dir.is_dir():
        problem = "not a directory" if runs_dir.exists() else "no such directory"
        raise BenchError(f"{runs_dir}: {problem} (expected stored results from `bench run`)")
    return runs_dir


def load_results(runs_dir: Path) -> list[dict]:
    """Every result JSON below `runs_dir`, sorted by path; BadInput naming the first file that is
    unreadable, truncated, of another kind or missing a field."""
    return [read_result(path) for path in result_files(runs_dir)]


def _git(*args) -> str | None:
    here = Path(__file__).resolve().parent
    try:
        done = subprocess.run(["git", *args], cwd=here, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


@functools.cache
def git_state() -> tuple[str | None, bool | None]:
    """(commit, whether tracked files differed from it) of the checkout this code was loaded from,
    read once per process (the runner reads it as its first model starts), so that a long run
    records the code it runs, not a commit made while it ran. (None, None) outside a git checkout."""
    commit = _git("rev-parse", "HEAD") or None
    if commit is None:
        return None, None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return commit, None if status is None else bool(status)


def git_commit() -> str | None:
    return git_state()[0]


def provenance() -> dict:
    versions = {}
    for pkg in ("bat-bench", "numpy", "pandas", "scipy", "torch", "filterpy"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    out = {"versions": versions, "python": sys.version.split()[0], "platform": platform.platform(),
           "cpu": cpu_model(), "git_commit": git_commit(), "git_dirty": git_state()[1]}
    if "torch" in sys.modules:
        # a torch training is reproducible bit for bit at the same intra-op thread count only
        # (another count changes the order of the reductions, hence the trained network), and on
        # processors that get the same kernels: torch picks its CPU kernels by instruction set, its
        # BLAS and oneDNN by the processor as well (a converge CS-LSTM retrained on an AMD EPYC read
        # 99.68 at its first check where the machine that trained it, and another, read 100.57)
        torch = sys.modules["torch"]
        out["torch_threads"] = torch.get_num_threads()
        out["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    return out


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str | None:
    """The processor's model name: the first 'model name' of `cpuinfo` (Linux), else
    `platform.processor()`; None when neither names it."""
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as lines:
            for line in lines:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    return platform.processor() or None
