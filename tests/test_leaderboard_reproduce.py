"""Every committed result is what the current code produces (issue: results reused by key only).

The configuration key holds the code's identity (NUMERICS_VERSION, the model's and the adapter's
`version`), so a result is reused only if the current code would produce it. The committed results
that are cheap to recompute (cv, the IMM-KF, idm and newell on datasets read from files) are recomputed here
and compared number by number; the others are listed as not checked, with the reason.
BENCH_REPRODUCE=1 also recomputes those whose committed run took longer than CHEAP_SECONDS (the
CommonRoad IMM-KF fit: 30 s on an idle 2-core machine, minutes on a shared one).

On the processor a result records (its provenance's `cpu` and `torch_cpu_capability`) the numbers must
be equal; on another, or for a result that records none, equal to within PROCESSOR_ROUNDING: numpy
picks its SIMD kernels by processor, and the IDM fit on CommonRoad moves by one unit in the stored
sixth decimal between an AMD EPYC (AVX-512) and the machine that made it.
"""

import json
import math
import operator
import os
import subprocess
from pathlib import Path

import pytest

from benchmark import registry, results
from benchmark.cli import main
from benchmark.runner import RunConfig, run

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "leaderboards" / "runs"
CHEAP_MODELS = ("cv", "immkf", "idm", "newell")
CHEAP_SECONDS = 10          # committed train + eval time up to which a result is recomputed by default
COMPARED = ("n", "rmse_m", "nll", "min_ade_m", "min_fde_m")
PROCESSOR_ROUNDING = dict(rel_tol=1e-6, abs_tol=2e-6)   # a few units of the sixth stored decimal


def committed():
    return sorted(RUNS.glob("*.json")) if RUNS.is_dir() else []


def main_checkout() -> Path:
    """The repository's main working tree (this one, or the one a `git worktree` belongs to)."""
    try:
        done = subprocess.run(["git", "rev-parse", "--path-format=absolute", "--git-common-dir"], cwd=ROOT,
                              capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return ROOT
    return Path(done.stdout.strip()).parent if done.returncode == 0 and done.stdout.strip() else ROOT


def data_dir_of(result) -> Path | None:
    """The committed run's data directory: BENCH_DATA_<DATASET> if set, else as recorded (relative to
    this checkout's root, then to the main working tree's)."""
    env = os.environ.get(f"BENCH_DATA_{result['dataset'].upper().replace('-', '_')}")
    if env:
        return Path(env)
    recorded = result.get("data_dir")
    if not recorded:
        return None
    for base in (ROOT, main_checkout()):
        if (base / recorded).is_dir():
            return (base / recorded).resolve()
    return None


def why_not_checked(result) -> str | None:
    if result["model"] not in CHEAP_MODELS:
        return f"{result['model']}: not one of the models cheap to recompute ({', '.join(CHEAP_MODELS)})"
    if "sim-us101" in (result["dataset"], result.get("train_dataset")):
        return "sim-us101 must be simulated first (45 minutes of traffic, minutes of work): not rebuilt by this test"
    if result.get("train_dataset"):
        return f"trained on {result['train_dataset']} and scored on {result['dataset']}: not rebuilt by this test"
    if "+" in result["protocol"]["name"] or result.get("train_fraction", 1) != 1:
        return "protocol overrides or a training fraction: not rebuilt by this test"
    seconds = result.get("train_seconds", 0) + result.get("eval_seconds", 0)
    if seconds > CHEAP_SECONDS and not os.environ.get("BENCH_REPRODUCE"):
        return f"its committed run took {seconds:.0f} s; set BENCH_REPRODUCE=1 to recompute it"
    if data_dir_of(result) is None:
        env = f"BENCH_DATA_{result['dataset'].upper().replace('-', '_')}"
        return f"data directory {result.get('data_dir')} not found (set {env})"
    return None


_RERUNS: dict = {}


def rerun(result, tmp_root: Path) -> dict:
    """The current code's result for the committed one's configuration (one run per dataset setup)."""
    def setup(r):
        return r["dataset"], r["protocol"]["name"], r["profile"], r["seed"]

    key = setup(result)
    if key not in _RERUNS:
        others = [json.loads(p.read_text()) for p in committed()]
        models = sorted({r["model"] for r in others if setup(r) == key and why_not_checked(r) is None})
        out = tmp_root / f"rerun-{len(_RERUNS)}"
        cfg = RunConfig(models=models, dataset=result["dataset"], data_dir=str(data_dir_of(result)),
                        protocol=result["protocol"]["name"], seed=result["seed"], profile=result["profile"],
                        out=out, progress=False, n_boot=200)
        _RERUNS[key] = {r["model"]: r for r in run(cfg)}
    return _RERUNS[key][result["model"]]


def same_processor(committed_result: dict, fresh: dict) -> bool:
    """Whether both results record the same processor and torch kernel set (False if either records none)."""
    keys = ("cpu", "torch_cpu_capability")
    ours, theirs = committed_result.get("provenance", {}), fresh.get("provenance", {})
    return all(ours.get(k) is not None and ours.get(k) == theirs.get(k) for k in keys)


def equal_to_processor_rounding(a, b) -> bool:
    """a == b, numbers within PROCESSOR_ROUNDING; lists elementwise, None only equal to None."""
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(map(equal_to_processor_rounding, a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, **PROCESSOR_ROUNDING)
    return a == b


def test_processor_rounding_is_a_few_units_of_the_sixth_decimal():
    assert equal_to_processor_rounding([6.27976, 0.865453, None], [6.279759, 0.865453, None])
    assert not equal_to_processor_rounding([6.27976], [6.27970])
    assert not equal_to_processor_rounding([0.5, None], [0.5, 0.1])
    assert not equal_to_processor_rounding([1.0, 2.0], [1.0])
    amd = {"provenance": {"cpu": "AMD EPYC", "torch_cpu_capability": "AVX512"}}
    assert same_processor(amd, amd)
    assert not same_processor({"provenance": {}}, amd) and not same_processor({}, amd)
    assert not same_processor({"provenance": {"cpu": "AMD EPYC", "torch_cpu_capability": "AVX2"}}, amd)


@pytest.mark.skipif(not committed(), reason="no committed results")
@pytest.mark.parametrize("path", committed(), ids=lambda p: p.stem)
def test_committed_result_is_what_the_current_code_produces(path, tmp_path_factory):
    result = json.loads(path.read_text())
    reason = why_not_checked(result)
    if reason:
        pytest.skip(f"not checked: {reason}")
    fresh = rerun(result, tmp_path_factory.getbasetemp())
    same = operator.eq if same_processor(result, fresh) else equal_to_processor_rounding
    differences = [f"{split}.{field}: committed {result['splits'][split].get(field)}, "
                   f"now {fresh['splits'][split].get(field)}"
                   for split in fresh["splits"] for field in COMPARED
                   if not same(result["splits"][split].get(field), fresh["splits"][split].get(field))]
    if not differences:
        return
    if result.get("config_key") == fresh["config_key"]:
        pytest.fail(f"{path.name}: same configuration key as the current code, other numbers: "
                    + "; ".join(differences[:4]))
    pytest.xfail(f"{path.name} is stale (written by older code: its configuration key is not the current one, "
                 f"so a rerun into leaderboards/runs recomputes it); differences: " + "; ".join(differences[:3]))


def test_a_result_of_other_code_is_not_reused(ngsim_dir, tmp_path, capsys, monkeypatch):
    args = ["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out",
            str(tmp_path / "r"), "--no-progress", "--bootstrap", "5"]
    assert main(args) == 0
    (path,) = (tmp_path / "r").glob("*.json")
    first = json.loads(path.read_text())
    assert first["code"] == {"numerics": results.NUMERICS_VERSION, "model": "1", "adapter": "1"}
    capsys.readouterr()
    assert main(args) == 0
    assert "reusing" in capsys.readouterr().out
    monkeypatch.setattr(results, "NUMERICS_VERSION", results.NUMERICS_VERSION + "-next")
    assert main(args) == 0
    assert "reusing" not in capsys.readouterr().out
    second = json.loads(path.read_text())
    assert second["config_key"] != first["config_key"] and second["code"]["numerics"].endswith("-next")
    monkeypatch.setattr(registry.model("cv"), "version", "2")          # the model's own version
    assert main(args) == 0
    assert "reusing" not in capsys.readouterr().out
    assert json.loads(path.read_text())["code"]["model"] == "2"
