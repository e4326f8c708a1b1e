"""Provenance: the commit recorded in a result is that of the code the process loaded, read once."""

from benchmark import results


def fake_git(answers: dict):
    return lambda *args: answers.get(args[0])


def test_git_state_is_read_once_per_process(monkeypatch):
    results.git_state.cache_clear()
    monkeypatch.setattr(results, "_git", fake_git({"rev-parse": "abc123", "status": " M benchmark/runner.py"}))
    try:
        assert results.git_state() == ("abc123", True)
        monkeypatch.setattr(results, "_git", fake_git({"rev-parse": "def456", "status": ""}))
        assert results.git_state() == ("abc123", True)      # a commit made since does not change it
        assert results.provenance()["git_commit"] == "abc123" and results.provenance()["git_dirty"] is True
        results.git_state.cache_clear()
        assert results.git_state() == ("def456", False)
        results.git_state.cache_clear()
        monkeypatch.setattr(results, "_git", fake_git({}))   # not a git checkout
        assert results.git_state() == (None, None)
    finally:
        results.git_state.cache_clear()
