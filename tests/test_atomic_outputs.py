"""Tables and reports are written atomically: a write stopped half-way (Ctrl-C, a full disk)
leaves every file either as it was or complete, never a truncated table."""

import os
import shutil
from pathlib import Path

import pytest

from benchmark import files
from benchmark.files import write_text_atomic
from benchmark.leaderboard import write_leaderboards
from benchmark.results import load_results

RUNS = Path(__file__).resolve().parent.parent / "leaderboards" / "runs"


def replace_failing_at(monkeypatch, call: int, error: type[BaseException]):
    """Make the `call`-th os.replace of benchmark.files raise `error` (the earlier ones succeed)."""
    real, calls = os.replace, []

    def replace(src, dst):
        calls.append(dst)
        if len(calls) == call:
            raise error("stopped mid-write")
        real(src, dst)

    monkeypatch.setattr(files.os, "replace", replace)
    return calls


def test_a_failed_write_keeps_the_old_text_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "table.md"
    target.write_text("old\n")
    replace_failing_at(monkeypatch, 1, OSError)
    with pytest.raises(OSError):
        write_text_atomic(target, "new\n")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["table.md"]
    monkeypatch.undo()
    write_text_atomic(target, "new\n")
    assert target.read_text() == "new\n"


@pytest.mark.skipif(not (RUNS / "commonroad__cv__deo2018__quick__seed0.json").exists(), reason="no committed results")
def test_leaderboard_stopped_mid_write_leaves_each_table_old_or_complete(tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    runs.mkdir()
    for model in ("cv", "immkf", "cslstm"):
        shutil.copy(RUNS / f"commonroad__{model}__deo2018__quick__seed0.json", runs)
    results = load_results(runs)
    first = {p.name: p.read_bytes() for p in write_leaderboards(results, tmp_path / "out", reference="cv")}
    assert len(first) >= 2
    stale = {name: b"stale\n" for name in first}
    for name, text in stale.items():
        (tmp_path / "out" / name).write_bytes(text)
    calls = replace_failing_at(monkeypatch, 2, KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        write_leaderboards(results, tmp_path / "out", reference="cv")
    written, interrupted = Path(calls[0]).name, Path(calls[1]).name
    now = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    assert set(now) == set(first), "a temporary file was left behind"
    assert now[written] == first[written]
    assert all(now[name] == stale[name] for name in first if name != written), interrupted
