"""Provenance: the commit recorded in a result is that of the code the process loaded, read once;
the processor and torch's kernel set, which decide whether a training repeats bit for bit."""

import platform

import torch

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


def test_cpu_model_is_the_first_model_name_of_cpuinfo(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 9R14\n\n"
                       "processor\t: 1\nmodel name\t: AMD EPYC 9R14\n")
    assert results.cpu_model(str(cpuinfo)) == "AMD EPYC 9R14"


def test_cpu_model_falls_back_to_platform_when_cpuinfo_names_none(tmp_path, monkeypatch):
    monkeypatch.setattr(platform, "processor", lambda: "arm")
    (tmp_path / "blank").write_text("processor\t: 0\nmodel name\t:   \n")
    assert results.cpu_model(str(tmp_path / "blank")) == "arm"
    assert results.cpu_model(str(tmp_path / "missing")) == "arm"
    monkeypatch.setattr(platform, "processor", lambda: "")
    assert results.cpu_model(str(tmp_path / "missing")) is None


def test_provenance_names_the_processor_and_torch_kernel_set():
    out = results.provenance()
    assert out["cpu"] == results.cpu_model()
    assert out["torch_threads"] == torch.get_num_threads()
    assert out["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
