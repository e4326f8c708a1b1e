import os

import pytest


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test gets its own cache directory (no state shared between tests or with the user)."""
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache"))
    yield


@pytest.fixture
def one_thread():
    """One torch thread for a test (modules that train use it for every test through
    `pytestmark = pytest.mark.usefixtures("one_thread")`): on a 2-core machine thread contention only
    slows the suite down."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def ngsim_dir(tmp_path):
    from tests.ngsim_fixture import standard_fixture

    d = tmp_path / "ngsim"
    d.mkdir()
    standard_fixture(d)
    return d


os.environ.setdefault("TQDM_DISABLE", "1")
