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

SCHEMA_VERSION = 1


def write_json(path: Path, obj) -> None:
    """Write via a temporary file in the same directory and rename: never half-written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=1, sort_keys=True)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def config_key(model, dataset, protocol: dict, profile, seed, data_fingerprint, options, train_fraction,
               model_version: str = "") -> str:
    key = [model, dataset, protocol, profile, seed, data_fingerprint, options, train_fraction]
    text = json.dumps(key + [model_version] if model_version else key, sort_keys=True)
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


def load_results(runs_dir: Path) -> list[dict]:
    """Every result JSON below `runs_dir`, sorted by path; BadInput for an unreadable one."""
    out = []
    for path in sorted(Path(runs_dir).rglob("*.json")):
        try:
            result = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise BadInput(path, f"not valid JSON ({exc.msg})", line=exc.lineno, column=exc.colno) from None
        if isinstance(result, dict) and result.get("kind") == "bench-result":
            out.append(result)
    return out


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
