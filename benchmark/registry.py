"""Registries of models, datasets and protocols, all through entry points.

Built-ins register in this package's pyproject.toml exactly as a third-party package would:

    [project.entry-points."bench.models"]
    mymodel = "mypackage.module:MyPredictor"      # a benchmark.contracts.Predictor subclass

Groups: `bench.models` (Predictor subclasses), `bench.datasets` (DatasetAdapter subclasses),
`bench.protocols` (Protocol instances), `bench.analyses` (benchmark.analyses.Analysis subclasses, run
by `bench analyze NAME`), `bench.suites` (`benchmark.reproduce.Suite` objects for `bench reproduce`),
`bench.figures` (callables figure(results, out, split) -> [paths] for `bench plot`, drawn from one
group of stored results).
"""

from __future__ import annotations

from functools import cache
from importlib.metadata import entry_points

from benchmark.errors import BenchError, UnknownName

GROUPS = {"model": "bench.models", "dataset": "bench.datasets", "protocol": "bench.protocols",
          "analysis": "bench.analyses", "suite": "bench.suites", "figure": "bench.figures"}


@cache
def _entry_points(kind: str) -> dict:
    return {ep.name: ep for ep in entry_points(group=GROUPS[kind])}


def names(kind: str) -> list[str]:
    """Registered names of one kind, sorted."""
    found = set(_entry_points(kind))
    if kind == "protocol":
        from benchmark.protocol import PRESETS
        found |= set(PRESETS)
    return sorted(found)


def load(kind: str, name: str):
    """The registered object, or UnknownName listing the valid names (exit 2 in the CLI)."""
    if kind == "protocol":
        from benchmark.protocol import PRESETS
        if name in PRESETS:
            return PRESETS[name]
    eps = _entry_points(kind)
    if name not in eps:
        raise UnknownName(kind, name, names(kind))
    try:
        obj = eps[name].load()
    except Exception as exc:  # a broken plugin must say which one
        raise BenchError(f"{kind} '{name}' ({eps[name].value}) failed to load: {exc}") from exc
    _check(kind, name, obj)
    return obj


def _check(kind, name, obj):
    from benchmark.analyses import Analysis
    from benchmark.contracts import Predictor
    from benchmark.data.base import DatasetAdapter
    from benchmark.protocol import Protocol

    if kind == "figure":
        if not callable(obj):
            raise BenchError(f"figure '{name}' is registered as {obj!r}, not a callable")
        return
    if kind == "suite":
        from benchmark.reproduce import Suite
        expected = Suite
    else:
        expected = {"model": Predictor, "dataset": DatasetAdapter, "protocol": Protocol, "analysis": Analysis}[kind]
    instance = kind in ("protocol", "suite")
    ok = isinstance(obj, expected) if instance else isinstance(obj, type) and issubclass(obj, expected)
    if not ok:
        raise BenchError(f"{kind} '{name}' is registered as {obj!r}, not a {expected.__name__}")


def model(name: str):
    return load("model", name)


def default_models() -> list[str]:
    """The models `bench run` trains when none are named: those whose class sets
    `in_default_run = True` (the mission's models; ablations run through `bench reproduce`)."""
    return [name for name in names("model") if getattr(model(name), "in_default_run", False)]


def dataset(name: str):
    return load("dataset", name)()


def protocol(name: str):
    return load("protocol", name)
