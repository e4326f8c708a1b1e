"""What `bench sweep --dry-run` says of a grid that spans several sittings: how far each unfinished
cell's training checkpoint got, cost estimates from resumed trainings, and data that is not made."""

from pathlib import Path

import pytest
import torch

from benchmark import registry
from benchmark.checkpoints import CHECKPOINT_SUFFIX, saved_progress
from benchmark.sweep import Cell, Plan, add_estimates, describe, result_seconds, wall_seconds


def converge_checkpoint(workdir: Path, step: int, seconds: float, phase: str = "nll") -> Path:
    """A checkpoint file as a converge fit writes it (only the fields the dry run reads matter)."""
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / f"bat{CHECKPOINT_SUFFIX}"
    torch.save({"fingerprint": "x", "epochs_done": 0, "converge_state": {"phase": phase, "step": step,
                                                                         "seconds": seconds}}, path)
    return path


def test_saved_progress_reads_converge_and_epoch_checkpoints(tmp_path):
    assert saved_progress(tmp_path / "missing") is None
    assert saved_progress(tmp_path) is None
    converge_checkpoint(tmp_path / "a", 4500, 6140.6)
    assert saved_progress(tmp_path / "a") == {"step": 4500, "phase": "nll", "seconds": 6140.6}
    (tmp_path / "b").mkdir()
    torch.save({"epochs_done": 3, "converge_state": None}, tmp_path / "b" / f"cslstm{CHECKPOINT_SUFFIX}")
    assert saved_progress(tmp_path / "b") == {"epochs_done": 3}
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / f"bat{CHECKPOINT_SUFFIX}").write_bytes(b"not a torch file")
    assert "unreadable" in saved_progress(tmp_path / "c")


def test_result_seconds_counts_every_resumption():
    # stopped once and resumed: train_seconds is the last sitting only, wall_seconds all of them
    resumed = {"train_seconds": 1757.1, "eval_seconds": 225.2, "training": {"wall_seconds": 3480.6}}
    assert result_seconds(resumed) == (3480.6, 225.2)
    assert result_seconds({"train_seconds": 13.0, "eval_seconds": 9.0}) == (13.0, 9.0)


def test_result_seconds_scales_a_converge_training_to_another_step_cap():
    capped = {"train_seconds": 3700.0, "eval_seconds": 230.0, "training": {"rule": {"max_steps": 20000}}}
    assert result_seconds(capped) == (3700.0, 230.0)
    assert result_seconds(capped, 20000) == (3700.0, 230.0)
    assert result_seconds(capped, 40000) == (7400.0, 230.0)          # scoring does not grow with the cap
    assert result_seconds({"train_seconds": 13.0, "eval_seconds": 9.0}, 40000) == (13.0, 9.0)  # no cap known


def test_wall_time_never_splits_a_cell_across_workers():
    assert wall_seconds([7200.0], 2) == 7200.0                        # not 3600: one cell, one worker
    assert wall_seconds([3.0, 3.0, 2.0, 2.0, 2.0], 2) == 7.0          # 3+2+2 and 3+2, in this order
    assert wall_seconds([1.0, 1.0, 4.0], 2) == 5.0                    # the long cell starts last
    assert wall_seconds([4.0, 2.0], 1) == 6.0


def plan(model: str, seed: int, resume=None, cap=None) -> Plan:
    cell = Cell(model, "sim-us101", seed=seed, profile="converge")
    return Plan(cell, "key", Path(f"{model}{seed}.json"), False, resume=resume, step_cap=cap)


def previous(model: str, train: float, scoring: float) -> dict:
    return {"model": model, "dataset": "sim-us101", "profile": "converge", "train_seconds": train,
            "eval_seconds": scoring}


def test_estimates_from_checkpoints_and_previous_runs():
    runs = [previous("cslstm", 3700.0, 230.0), previous("cslstm", 3480.0, 225.0), previous("cslstm", 3760.0, 234.0)]
    fresh = plan("cslstm", 3)
    halfway = plan("cslstm", 4, resume={"step": 5000, "phase": "nll", "seconds": 1000.0}, cap=20000)
    first_bat = plan("bat", 0, resume={"step": 4500, "phase": "nll", "seconds": 6120.0}, cap=20000)
    no_checkpoint_bat = plan("bat", 1)
    add_estimates([fresh, halfway, first_bat, no_checkpoint_bat], runs)
    assert fresh.estimate_s == 3700.0 + 230.0                      # the median run
    assert halfway.estimate_s == pytest.approx(15000 * 0.2 + 230.0)  # steps left at 0.2 s/step + median scoring
    assert first_bat.estimate_s == pytest.approx(15500 * 1.36)     # no scoring time known for bat
    assert "scoring not counted" in first_bat.estimate_from
    assert no_checkpoint_bat.estimate_s is None

    longer = plan("cslstm", 5, cap=40000)
    add_estimates([longer], [dict(r, training={"rule": {"max_steps": 20000}}) for r in runs])
    assert longer.estimate_s == 2 * 3700.0 + 230.0
    assert "training scaled to the cap of 40,000 steps" in longer.estimate_from
    capped_runs = [dict(r, training={"rule": {"max_steps": 20000}}) for r in runs]
    no_cap_known = plan("cslstm", 6)                                  # a cell with no step cap of its own
    add_estimates([no_cap_known], capped_runs)
    assert no_cap_known.estimate_s == 3700.0 + 230.0 and "scaled" not in no_cap_known.estimate_from

    listing = describe([fresh, halfway, first_bat, no_checkpoint_bat], workers=2)
    assert "resumes at step 4,500 of at most 20,000 (nll phase, 1h42m trained)" in listing
    assert "4 cells: 0 done, 4 to run (2 from a checkpoint); estimated" in listing
    assert "for the 3 with an estimate" in listing


def test_a_seed_without_a_checkpoint_is_estimated_from_its_siblings_checkpoints():
    first = plan("bat", 0, resume={"step": 4500, "phase": "nll", "seconds": 6120.0}, cap=20000)
    second = plan("bat", 1, resume={"step": 1000, "phase": "nll", "seconds": 1500.0}, cap=20000)
    waiting, other_model = plan("bat", 2, cap=20000), plan("cslstm-m", 0, cap=20000)
    add_estimates([first, second, waiting, other_model], [])
    assert waiting.estimate_s == pytest.approx(20000 * 1.5)          # median_high of 1.36 and 1.5 s/step
    assert "at the 1.50 s/step of 2 other cells of bat so far, scoring not counted" in waiting.estimate_from
    assert other_model.estimate_s is None                             # no cell of its own model to go on


def test_unchecked_results_are_counted_apart():
    unchecked = Plan(Cell("cv", "sim-us101", profile="converge"), None, Path("cv.json"), None)
    listing = describe([unchecked, plan("cslstm", 0)], workers=1)
    assert "result exists (data not made yet, so not checked)" in listing
    assert "2 cells: 0 done, 1 with a result not checked, 1 to run" in listing


def test_simulated_data_is_ready_only_once_made(tmp_path):
    sim = registry.dataset("sim-us101")
    assert not sim.data_ready(tmp_path, {})
    (tmp_path / "meta.json").write_text("{}")
    assert sim.data_ready(tmp_path, {})
    assert registry.dataset("ngsim").data_ready(tmp_path, {})      # files on disk are what they are


def test_a_cell_running_elsewhere_is_named_with_its_last_checkpoint():
    busy = plan("bat", 0, resume={"step": 7500, "phase": "nll", "seconds": 10734.9}, cap=20000)
    busy.running = "pid 22618, since 2026-12-17 21:36:29 UTC"
    listing = describe([busy], workers=2)
    assert ("running in another process (pid 22618, since 2026-12-17 21:36:29 UTC), last checkpoint at step "
            "7,500 of at most 20,000 (nll phase, 2h58m trained)") in listing


def test_progress_left_counts_each_cells_estimate_and_what_the_running_ones_have_run(monkeypatch):
    """Worked by hand: two workers, cells A (estimate 100 s), B (3,000 s), C (unknown), D (50 s).
    At t = 0 A and B start; at t = 40, A finishes after 40 s, so the pace is 40 / 100 = 0.4, and C
    starts (C's estimate: the mean finished time, 40 s, a measured time, not paced): left B
    0.4 x 3,000 - 40 = 1,160, C 40, D 0.4 x 50 = 20 -> workers free at 1,160 and 40 + 20 = 60:
    1,160 s. Before anything has finished, an unknown estimate makes the time left unknown."""
    from benchmark import sweep as sweep_module
    from benchmark.sweep import Progress

    clock = [0.0]
    monkeypatch.setattr(sweep_module.time, "perf_counter", lambda: clock[0])
    track = Progress(4, 2, {"A": 100.0, "B": 3000.0, "C": None, "D": 50.0})
    track.begin("A")
    track.begin("B")
    assert track.remaining_s() is None
    clock[0] = 40.0
    track.end("A", 40.0)
    track.done, track.durations = 1, [40.0]
    track.begin("C")
    assert track.pace() == 0.4
    assert track.remaining_s() == 1160.0
    assert "1 done, 2 running, 0 failed, 1 waiting] 40s elapsed, ~19m20s left" in track.line("x")
    clock[0] = 4000.0                           # B overran its estimate: it counts as about to finish
    assert track.remaining_s() == 20.0


def test_progress_paces_the_rest_by_the_finished_cells(monkeypatch):
    """Two cells estimated at 1 h 04 min (3,840 s, from runs on a loaded machine) start together and
    run in 28 min 37 s (1,717 s) on an idle one: when the first finishes, the other's time left is
    1,717 / 3,840 x 3,840 - 1,717 = 0, not the 35 min an unpaced estimate would still count. A cell
    that was stopped or failed sets no pace."""
    from benchmark import sweep as sweep_module
    from benchmark.sweep import Progress

    clock = [0.0]
    monkeypatch.setattr(sweep_module.time, "perf_counter", lambda: clock[0])
    track = Progress(2, 2, {"seed1": 3840.0, "seed2": 3840.0})
    track.begin("seed1")
    track.begin("seed2")
    clock[0] = 1717.0
    track.end("seed1", 1717.0)
    track.done, track.durations = 1, [1717.0]
    assert track.pace() == 1717.0 / 3840.0
    assert track.remaining_s() == 0.0
    assert "1 done, 1 running, 0 failed, 0 waiting] 28m37s elapsed, ~0s left" in track.line("x")

    clock[0] = 0.0
    stopped = Progress(2, 2, {"seed1": 3840.0, "seed2": 3840.0})
    stopped.begin("seed1")
    stopped.begin("seed2")
    clock[0] = 1717.0
    stopped.end("seed1", None)
    stopped.stopped = 1
    assert stopped.pace() == 1.0
    assert stopped.remaining_s() == 3840.0 - 1717.0



def test_progress_of_cells_without_estimates_uses_the_finished_cells_mean(monkeypatch):
    from benchmark import sweep as sweep_module
    from benchmark.sweep import Progress

    monkeypatch.setattr(sweep_module.time, "perf_counter", lambda: 0.0)
    track = Progress(5, 2, {})                  # Ray: no per-cell estimates, no begin() calls
    assert track.remaining_s() is None
    track.done, track.durations = 1, [60.0]
    assert track.remaining_s() == wall_seconds([60.0] * 4, 2) == 120.0
