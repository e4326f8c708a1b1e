"""Stopping on SIGTERM / Ctrl-C without losing work: a sweep asked to stop mid-training saves its
running cell's checkpoint at the step under way, starts nothing new, exits with 128 + the signal,
and rerunning it ends with the result of a run that was never stopped."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from benchmark.cli import main
from benchmark.sweep import cores
from tests.test_sweep import assert_same_results

ROOT = Path(__file__).resolve().parent.parent
RULE = {"cslstm.hidden_scale": "0.25", "cslstm.max_steps": "300", "cslstm.eval_every": "10",
        "cslstm.patience": "1000", "cslstm.max_pretrain_steps": "10", "cslstm.max_val_batches": "1"}


def sets():
    return [a for k, v in RULE.items() for a in ("--set", f"{k}={v}")]


def sweep_args(data_dir, out):
    """A converge CS-LSTM cell, then a cv cell (the one a stopped sweep does not start)."""
    return (["--models", "cslstm,cv", "--datasets", "ngsim", "--data-dir", str(data_dir), "--seeds", "0",
             "--profile", "converge", "--out", str(out), "--bootstrap", "20", "--no-progress"] + sets())


def test_a_stopped_sweep_resumes_to_the_uninterrupted_result(ngsim_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "sweep"
    args = [sys.executable, "-m", "benchmark.cli", "sweep"] + sweep_args(ngsim_dir, out)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    driver = subprocess.Popen(args + ["--workers", "1"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 240
        checkpoints = tmp_path / "cache" / "checkpoints"
        while not list(checkpoints.glob("cslstm-*/*-train-checkpoint.pt")) and time.monotonic() < deadline:
            assert driver.poll() is None, driver.communicate()
            time.sleep(0.05)
        driver.send_signal(signal.SIGTERM)                  # the driver only: it asks its worker
        stdout, stderr = driver.communicate(timeout=240)
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
    assert driver.returncode == 128 + signal.SIGTERM, stderr
    assert "sweep stopped by SIGTERM: 1 running cell(s) saved a checkpoint and 1 did not start" in stderr
    assert "[0 done, 0 running, 0 failed, 1 stopped, 1 waiting]" in stdout
    (log_file,) = (out / "logs").glob("ngsim__cslstm__*.log")
    log = log_file.read_text()
    assert "converge training stopped by the sweep's stop request at step" in log
    step = int(log.split("stopped by the sweep's stop request at step ")[1].split()[0])
    assert 0 < step < 300, "the stop was to land mid-training"
    assert not list(out.glob("*.json"))

    assert main(["sweep"] + sweep_args(ngsim_dir, out) + ["--workers", "1"]) == 0
    log = log_file.read_text()
    assert f"converge training resumes from its checkpoint at step {step}" in log
    capsys.readouterr()
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache-serial"))
    # the sweep's one worker trained with a thread per core; so does the serial run, whatever
    # OMP_NUM_THREADS this process was started with (other threads, other float sums)
    threads = torch.get_num_threads()
    torch.set_num_threads(cores())
    try:
        assert main(["run", "--models", "cslstm,cv", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--profile",
                     "converge", "--out", str(tmp_path / "serial"), "--bootstrap", "20", "--no-progress"] + sets()) == 0
    finally:
        torch.set_num_threads(threads)
    assert_same_results(out, tmp_path / "serial")


def test_a_signal_as_the_last_epoch_ends_stops_before_scoring_and_a_rerun_scores(ngsim_dir, tmp_path, monkeypatch,
                                                                                 capsys):
    """The request arrives during the last validation pass: nothing is left to train, so the run
    stops before scoring (exit 130, no result), and the rerun scores the saved training as is."""
    from benchmark.training import TorchPredictor

    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache"))
    evaluate, calls = TorchPredictor.evaluate_loss, []

    def evaluate_then_signal(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == 4:                          # the quick profile's 4th and last epoch
            os.kill(os.getpid(), signal.SIGINT)
        return evaluate(self, *args, **kwargs)

    quick = [a for k, v in {"hidden_scale": "0.25", "max_train_batches": "2", "max_val_batches": "1",
                            "batch_size": "32"}.items() for a in ("--set", f"cslstm.{k}={v}")]
    args = ["run", "--models", "cslstm", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--bootstrap", "20",
            "--no-progress"] + quick
    monkeypatch.setattr(TorchPredictor, "evaluate_loss", evaluate_then_signal)
    assert main(args + ["--out", str(tmp_path / "runs")]) == 130
    assert "cslstm: stopped by SIGINT as its training finished; the training is saved" in capsys.readouterr().err
    assert not list((tmp_path / "runs").glob("*.json"))
    assert main(args + ["--out", str(tmp_path / "runs")]) == 0
    assert len(calls) == 4                           # the rerun trained no epoch: it scored the saved one
    monkeypatch.setattr(TorchPredictor, "evaluate_loss", evaluate)
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache-fresh"))
    assert main(args + ["--out", str(tmp_path / "fresh")]) == 0
    assert_same_results(tmp_path / "runs", tmp_path / "fresh")


KILLED_SWEEP = '''
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing
from benchmark.interrupt import StopRequest, ignore_signals, stop_was_requested


def train_until_stopped(marks):
    """Stands for a cell's training loop: one step per 20 ms until a stop is requested."""
    with open(os.path.join(marks, "started"), "w") as f:
        f.write(str(os.getpid()))
    deadline = time.time() + 60
    while not stop_was_requested() and time.time() < deadline:
        time.sleep(0.02)
    with open(os.path.join(marks, "stopped"), "w") as f:
        f.write(str(StopRequest().requested))


if __name__ == "__main__":
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(1, mp_context=context, initializer=ignore_signals, initargs=(context.Event(),))
    pool.submit(train_until_stopped, sys.argv[1])
    time.sleep(60)
'''


def wait_for(path: Path, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    return path.exists()


def test_a_worker_of_a_killed_sweep_stops_instead_of_training_on(tmp_path):
    """SIGKILL of the sweep process (no handler runs, no stop event is set): its worker sees that
    the sweep is gone and stops as on a stop request, naming why."""
    script = tmp_path / "killed_sweep.py"
    script.write_text(KILLED_SWEEP)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    sweep = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env)
    worker = None
    try:
        assert wait_for(tmp_path / "started", 60), "the worker never started"
        worker = int((tmp_path / "started").read_text())
        time.sleep(0.3)
        assert not (tmp_path / "stopped").exists()          # alive sweep, no request: trains on
        sweep.kill()
        sweep.wait()
        assert wait_for(tmp_path / "stopped", 10), "the worker trains on after its sweep was killed"
        assert (tmp_path / "stopped").read_text() == "the end of the sweep process"
    finally:
        sweep.kill()
        if worker is not None:
            try:
                os.kill(worker, signal.SIGKILL)
            except ProcessLookupError:
                pass
