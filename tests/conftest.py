import os

import pytest


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test gets its own cache directory (no state shared between tests or with the user)."""
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache"))
    yield


@pytest.fixture
def ngsim_dir(tmp_path):
    from tests.ngsim_fixture import standard_fixture

    d = tmp_path / "ngsim"
    d.mkdir()
    standard_fixture(d)
    return d


os.environ.setdefault("TQDM_DISABLE", "1")
