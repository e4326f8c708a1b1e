"""The bad-input corpus (tests/bad_input_corpus.py) through `bench run`: every malformed file is
refused with exit code 2 and one line naming the file (and line), every accepted change loads to
the valid fixture's table, for the reason the case states."""

import numpy as np
import pandas as pd
import pytest

from benchmark.cli import main
from tests import bad_input_corpus as corpus


def run_cli(kind, directory, tmp_path, capsys):
    dataset = corpus.ADAPTER_OF[kind]
    args = ["run", "--models", "cv", "--dataset", dataset, "--data-dir", str(directory),
            "--out", str(tmp_path / "runs"), "--no-progress", "--bootstrap", "10"]
    if dataset in corpus.PROTOCOL_OF:
        args += ["--protocol", corpus.PROTOCOL_OF[dataset]]
    capsys.readouterr()
    code = main(args)
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """{kind: (directory of the valid fixture, what loading it gives)}: made once per module."""
    out = {}
    for kind in corpus.ADAPTER_OF:
        directory = corpus.make_fixture(kind, tmp_path_factory.mktemp(kind))
        out[kind] = (directory, loaded(kind, directory))
    return out


def loaded(kind, directory):
    """The canonical table (or, for .mat files, the index arrays) the adapter reads from `directory`."""
    from benchmark import registry
    from benchmark.protocol import get_protocol

    adapter = registry.dataset(corpus.ADAPTER_OF[kind])
    if adapter.prewindowed:
        tracks, index, _ = adapter.index(directory, {}, get_protocol("from-file"))
        return {f"{name}.{key}": np.asarray(value) for name, obj in (("tracks", tracks), ("index", index))
                for key, value in vars(obj).items()}
    return adapter.load(directory, {}, progress=False).tracks


def fresh_copy(kind, baseline, tmp_path):
    import shutil

    target = tmp_path / "data"
    shutil.copytree(baseline[kind][0], target)
    return target


@pytest.mark.parametrize("case", corpus.BAD, ids=lambda c: f"{c.kind}: {c.name}")
def test_bad_file_is_refused_in_one_line(case, baseline, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache"))
    directory = fresh_copy(case.kind, baseline, tmp_path)
    case.edit(directory)
    code, err = run_cli(case.kind, directory, tmp_path, capsys)
    assert code == 2, err
    assert err.startswith("bench: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert case.names in err, err
    if case.line is not None:
        assert f", line {case.line}" in err, err
    assert case.says in err, err
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("case", corpus.ACCEPTED, ids=lambda c: f"{c.kind}: {c.name}")
def test_accepted_change_loads_the_same_data(case, baseline, tmp_path):
    assert case.why
    directory = fresh_copy(case.kind, baseline, tmp_path)
    case.edit(directory)
    got, expected = loaded(case.kind, directory), baseline[case.kind][1]
    if isinstance(expected, dict):
        assert got.keys() == expected.keys()
        for key in expected:
            np.testing.assert_array_equal(got[key], expected[key], err_msg=key)
    else:
        pd.testing.assert_frame_equal(got, expected)


def test_the_valid_fixtures_load(baseline):
    """The corpus edits data that loads: each refusal is due to its edit."""
    for kind, (_, data) in baseline.items():
        assert len(data) > 0, kind


def test_corpus_size():
    counts = corpus.counts()
    assert sum(bad for bad, _ in counts.values()) >= 60
    assert all(bad >= 9 for bad, _ in counts.values()), counts
    names = [(c.kind, c.name) for c in corpus.BAD + corpus.ACCEPTED]
    assert len(names) == len(set(names))
