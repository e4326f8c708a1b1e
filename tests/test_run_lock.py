"""Two runs never train or score one configuration at once: the second is refused with one line
(exit code 1), and a killed holder leaves no lock behind."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmark.cli import main
from benchmark.files import InUse, exclusive, lock_holder
from benchmark.runner import RunConfig, checkpoint_dir, prepare_run, training_key

ROOT = Path(__file__).resolve().parent.parent


def test_a_held_lock_refuses_a_second_holder_and_is_released(tmp_path):
    lock = tmp_path / "locks" / "cell.lock"
    with exclusive(lock, "cv on ngsim, seed 0"):
        with pytest.raises(InUse) as caught, exclusive(lock, "cv on ngsim, seed 0"):
            pass
        assert f"pid {os.getpid()}" in str(caught.value) and "cv on ngsim, seed 0" in str(caught.value)
        assert caught.value.exit_code == 1
    with exclusive(lock, "again"):                 # released at the end of the block
        pass
    assert lock_holder(lock) is None and lock_holder(tmp_path / "no such.lock") is None
    with exclusive(lock, "x"):
        assert lock_holder(lock).startswith(f"pid {os.getpid()}, since ")


def test_a_lock_held_for_an_instant_is_waited_for(tmp_path):
    """`lock_holder` (the dry run's probe) takes a free lock for an instant: a run starting then waits."""
    import threading

    lock, held = tmp_path / "cell.lock", threading.Event()

    def brief_holder():
        with exclusive(lock, "probe"):
            held.set()
            time.sleep(0.15)

    thread = threading.Thread(target=brief_holder)
    thread.start()
    held.wait(5)
    with exclusive(lock, "the run"):
        pass
    thread.join()


def test_a_killed_holder_leaves_no_lock(tmp_path):
    lock = tmp_path / "cell.lock"
    code = ("import sys, time; from benchmark.files import exclusive\n"
            f"with exclusive({str(lock)!r}, 'x'):\n    print('held', flush=True); time.sleep(60)")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(InUse, match=f"pid {holder.pid}"), exclusive(lock, "x"):
            pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    deadline = time.monotonic() + 10
    while True:                                    # the kernel drops the lock with the process
        try:
            with exclusive(lock, "x"):
                break
        except InUse:
            assert time.monotonic() < deadline
            time.sleep(0.05)


def test_bench_run_refuses_a_configuration_in_use(ngsim_dir, tmp_path, capsys):
    cfg = RunConfig(models=["cv"], dataset="ngsim", data_dir=str(ngsim_dir), out=tmp_path / "runs", progress=False)
    prep = prepare_run(cfg)
    workdir = checkpoint_dir("cv", training_key(cfg, "cv", prep))
    args = ["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--out",
            str(tmp_path / "runs"), "--no-progress", "--bootstrap", "20"]
    with exclusive(workdir.parent / f"{workdir.name}.lock", "held by the test"):
        assert main(args) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "cv on ngsim, seed 0 (quick) is being run by another bench process" in err[0]
        assert not list((tmp_path / "runs").glob("*.json"))
    assert main(args) == 0
    assert len(list((tmp_path / "runs").glob("*.json"))) == 1
