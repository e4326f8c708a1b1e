"""Result files: one JSON per (model, dataset, protocol, profile, seed), written atomically."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
from importlib import metadata
from pathlib import Path

from benchmark.errors import BadInput
from benchmark.storage import remove_stale, temp_prefix, write_error

SCHEMA_VERSION = 1


def write_json(path: Path, obj) -> None:
    """Write via a temporary file in the same directory and rename: never half-written.

    The file gets the user's normal permissions (0666 less the umask, as `open` would give), not
    the temporary file's 0600. An OSError (full disk, read-only folder) is one BenchError.
    """
    path = Path(path)
    prefix = f".{path.name}."
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(path.parent, prefix)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temp_prefix(prefix), suffix=".tmp")
    except OSError as exc:
        raise write_error(path, exc) from None
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=1, sort_keys=True)
            fh.write("\n")
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as exc:
        raise write_error(path, exc) from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def config_key(model, dataset, protocol: dict, profile, seed, data_fingerprint, options, train_fraction) -> str:
    text = json.dumps([model, dataset, protocol, profile, seed, data_fingerprint, options, train_fraction],
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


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


def load_results(runs_dir: Path) -> list[dict]:
    """Every result JSON below `runs_dir`, sorted by path; BadInput naming the first file that is
    unreadable, truncated, of another kind or missing a field."""
    return [read_result(path) for path in result_files(runs_dir)]


def git_commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() or None


def provenance() -> dict:
    versions = {}
    for pkg in ("bat-bench", "numpy", "pandas", "scipy", "torch", "filterpy"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    return {"versions": versions, "python": sys.version.split()[0], "platform": platform.platform(),
            "git_commit": git_commit()}
