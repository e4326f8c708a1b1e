"""Layering and one-of-each rules, checked on the source: the core (benchmark/) imports no model
package, and the helpers that exist once are not defined again elsewhere."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("benchmark", "baselines", "bat")
CORE = sorted((ROOT / "benchmark").rglob("*.py"))
MODEL_MODULE = re.compile(r"^(baselines|bat)(\.[A-Za-z_]\w*)*$")
# Nothing left to move out of the core: perf figures come from the bench.perf group, BAT's suites
# and figures from bench.suites and bench.figures.
BEING_FIXED: set = set()


def package_sources():
    return [p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))]


def docstrings(tree) -> set[int]:
    """ids of the string constants that are docstrings (module, class, function)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def model_imports(path: Path) -> list[str]:
    """Modules of baselines/ or bat/ that `path` imports, by statement or by name (import_module)."""
    tree = ast.parse(path.read_text())
    skip = docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if MODEL_MODULE.match(a.name)]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found += [node.module] if MODEL_MODULE.match(node.module) else []
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            found += [node.value] if MODEL_MODULE.match(node.value) else []
    return found


def core_params():
    for path in CORE:
        name = path.relative_to(ROOT).as_posix()
        marks = [pytest.mark.xfail(strict=False, reason="model-specific code being moved out of the core")] \
            if name in BEING_FIXED else []
        yield pytest.param(path, id=name, marks=marks)


@pytest.mark.parametrize("path", core_params())
def test_core_imports_no_model_package(path):
    assert model_imports(path) == []


def test_the_import_check_sees_statements_and_names(tmp_path):
    source = tmp_path / "m.py"
    source.write_text('"""Docstring naming bat.graph."""\nimport bat.model\nfrom baselines.cv import X\n'
                      'importlib.import_module("baselines.immkf")\nfrom benchmark.units import FT\n')
    assert model_imports(source) == ["bat.model", "baselines.cv", "baselines.immkf"]


DEFINED_ONCE = {
    # name: (pattern of a definition, the one module allowed to hold it)
    "FT": (r"^\s*FT\s*(:[^=]+)?=", "benchmark/units.py"),
    "RHO_LIMIT": (r"^\s*RHO_LIMIT\s*(:[^=]+)?=", "benchmark/training.py"),
    # an atomic write is a temporary in the target's directory renamed over it: only benchmark.files
    "atomic write": (r"os\.replace\(|tempfile\.mkstemp\(|tempfile\.mkdtemp\(|\.rename\(\w*(path|target|directory)"
                     r"|with_suffix\([^)]*\.tmp|\btmp\w*\.(replace|rename)\(", "benchmark/files.py"),
}


@pytest.mark.parametrize("what", sorted(DEFINED_ONCE))
def test_defined_once(what):
    pattern, home = DEFINED_ONCE[what]
    where = sorted({p.relative_to(ROOT).as_posix() for p in package_sources()
                    for line in p.read_text().splitlines() if re.search(pattern, line)})
    assert where == [home], f"{what} defined in {where}; use the one in {home}"


def test_windowing_and_the_core_data_types_import_nothing_from_the_data_package():
    """Adapters import the core, never the reverse (benchmark.data -> windowing, tracks, contracts)."""
    for name in ("windowing", "tracks", "contracts", "protocol", "errors", "units", "files"):
        tree = ast.parse((ROOT / "benchmark" / f"{name}.py").read_text())
        modules = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module] + \
                  [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in modules if m.startswith("benchmark.data")], name
