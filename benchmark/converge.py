"""The `converge` profile: every neural model trained until its validation loss stops improving.

One rule for every model, so that no model is compared at a different point of its training:

- the model's published optimiser settings (lr, batch size, gradient clipping, learning-rate
  schedule) come from its `paper` hyper-parameters;
- if its published recipe pre-trains with MSE (`pretrain_epochs > 0` in the paper profile), an
  MSE phase runs until it plateaus (or `max_pretrain_steps`), then the model's main loss;
  otherwise the main loss from the start;
- every `eval_every` optimisation steps the loss is evaluated on a fixed validation subsample
  (`max_val_batches` seeded random batches, the same at every evaluation, so the check is cheap);
  an evaluation improves on the best one of its phase when it is lower by more than
  `min_rel_improvement` x |best| (a relative margin; |best| because NLL values can be negative);
- a phase has plateaued when `patience` steps have passed since its best evaluation; training
  stops when the last phase has plateaued ("converged") or after `max_steps` steps in all
  ("capped"); the kept network is the best evaluation of the last phase;
- a checkpoint is written at every evaluation, at the end of every epoch and, when SIGINT or
  SIGTERM asks for a stop (`benchmark.interrupt`), at the step under way; a stopped or killed run
  resumes from it and ends bit-identical to an uninterrupted one (batch order derived from (seed,
  epoch)).

Each rule value is a trainer option (`--set cslstm.patience=8000`); results record the rule used,
the steps, epochs, wall seconds, the validation curve and the stopping reason (`training_report`).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, field

import torch

from benchmark.interrupt import graceful_stop

CONVERGE_RULE: dict = {
    "eval_every": 500,             # steps between two validation checks
    "patience": 4000,              # steps without a relative improvement before a phase ends
    "min_rel_improvement": 0.002,  # an improvement must beat the best by 0.2 % of |best|
    "max_steps": 20000,            # the cap on optimisation steps, all phases together
    "max_pretrain_steps": 6000,    # the cap on the MSE pre-training phase
    "max_val_batches": 40,         # fixed validation subsample (40 batches)
}
# the published-recipe keys a converge run takes from the model's paper hyper-parameters
PUBLISHED_KEYS = ("lr", "batch_size", "grad_clip", "scheduler", "scheduler_t0", "scheduler_t_mult")


@dataclass
class ConvergeState:
    """Where a converge run stands (checkpointed at every evaluation)."""

    phase: str
    step: int = 0
    epoch: int = 0
    batches_done: int = 0          # batches of `epoch` already trained on
    phase_start: int = 0           # step at which the current phase began
    best_loss: float = math.inf
    best_step: int | None = None
    stop_reason: str | None = None
    seconds: float = 0.0           # wall seconds spent training, over every resumption
    train_loss_sum: float = 0.0    # since the last evaluation
    train_count: int = 0
    curve: list = field(default_factory=list)
    phases: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def phases_of(hp: dict) -> list[str]:
    """['mse', 'nll'] when the published recipe pre-trains with MSE, else ['nll']."""
    return ["mse", "nll"] if hp.get("pretrain_epochs", 0) > 0 else ["nll"]


def improves(loss: float, best: float, min_rel: float) -> bool:
    """True when `loss` beats `best` by more than min_rel x |best| (any finite loss beats inf)."""
    return math.isinf(best) or loss < best - min_rel * abs(best)


def check_rule(hp: dict) -> None:
    from benchmark.errors import BenchError

    for key in ("eval_every", "patience", "max_steps", "max_pretrain_steps", "max_val_batches"):
        if not (isinstance(hp[key], int) and hp[key] >= 1):
            raise BenchError(f"converge: {key} must be an integer >= 1, got {hp[key]!r}")
    if not (isinstance(hp["min_rel_improvement"], float) and 0 <= hp["min_rel_improvement"] < 1):
        raise BenchError(f"converge: min_rel_improvement must lie in [0, 1), got {hp['min_rel_improvement']!r}")
    if hp["max_pretrain_steps"] >= hp["max_steps"] and len(phases_of(hp)) > 1:
        raise BenchError(f"converge: max_pretrain_steps ({hp['max_pretrain_steps']}) must be below "
                         f"max_steps ({hp['max_steps']})")


def evaluation(predictor, state: ConvergeState, val, hp: dict, run, lr: float) -> None:
    """Score the validation subsample, update the phase's best, the curve and the stop reason."""
    from benchmark.checkpoints import cpu_copy as _cpu_copy

    val_loss = predictor.evaluate_loss(val, state.phase, hp["batch_size"], hp["max_val_batches"])
    if not math.isfinite(val_loss):
        from benchmark.errors import BenchError

        raise BenchError(f"model '{predictor.name}': validation {state.phase} loss {val_loss} at step "
                         f"{state.step} (diverged; try a lower lr)")
    improved = improves(val_loss, state.best_loss, hp["min_rel_improvement"])
    if improved:
        state.best_loss, state.best_step = val_loss, state.step
        run.best_network = _cpu_copy(predictor.network.state_dict())
    state.curve.append({
        "step": state.step, "epoch": round(state.epoch + state.batches_done / max(1, run.n_batches), 4),
        "phase": state.phase, "train_loss": state.train_loss_sum / max(1, state.train_count),
        "val_loss": val_loss, "improved": improved, "lr": lr, "seconds": round(state.seconds, 3)})
    state.train_loss_sum, state.train_count = 0.0, 0
    plateau = state.step - state.best_step >= hp["patience"]
    phases = phases_of(hp)
    last_phase = state.phase == phases[-1]
    if not last_phase and (plateau or state.step - state.phase_start >= hp["max_pretrain_steps"]):
        state.phases.append({"phase": state.phase, "steps": state.step - state.phase_start,
                             "ended": "converged" if plateau else "capped", "best_step": state.best_step,
                             "best_val_loss": _finite(state.best_loss)})
        state.phase, state.phase_start = phases[phases.index(state.phase) + 1], state.step
        state.best_loss, state.best_step, run.best_network = math.inf, None, None
    elif last_phase and plateau:
        state.stop_reason = "converged"
    if state.stop_reason is None and state.step >= hp["max_steps"]:
        state.stop_reason = "capped"


def fit_converge(predictor, train, val, hp: dict, optimizer, scheduler, run, checkpoint) -> ConvergeState:
    """Train `predictor.network` under the converge rule; `checkpoint(state)` persists progress.

    `run` carries `best_network` (a CPU state dict) and `state` (a resumed ConvergeState or None).
    Returns the final state; the caller loads `run.best_network`.
    """
    if run.state is not None:
        print(f"{predictor.name}: converge training resumes from its checkpoint at step {run.state.step:,}",
              file=sys.stderr, flush=True)
    state = run.state or ConvergeState(phase=phases_of(hp)[0])
    run.n_batches = math.ceil(len(train) / hp["batch_size"])
    bar = predictor.progress_bar(total=hp["max_steps"], initial=state.step,
                                 desc=f"{predictor.name} converge", unit="step")
    with graceful_stop() as stop:
        _train_until_stopped(predictor, train, val, hp, optimizer, scheduler, run, checkpoint, state, bar, stop)
    bar.close()
    if run.best_network is None:            # stopped right after a phase switch: keep the last weights
        from benchmark.checkpoints import cpu_copy as _cpu_copy

        run.best_network = _cpu_copy(predictor.network.state_dict())
        state.best_step = state.step
    return state


def _train_until_stopped(predictor, train, val, hp, optimizer, scheduler, run, checkpoint, state, bar, stop):
    """The steps of `fit_converge`, from `state` until the rule stops them. When `stop` (a
    `graceful_stop` request) is set, the step under way finishes, the checkpoint is written at it
    and Interrupted is raised: a resumed run goes on from that step as if never stopped."""
    # imported here: benchmark.training imports this module
    from benchmark.training import epoch_batches

    while state.stop_reason is None:
        started = time.perf_counter()
        first = state.batches_done
        batches = epoch_batches(train, predictor.context.seed, state.epoch, hp["batch_size"], first, run.n_batches,
                                predictor.device)
        try:
            for b, inputs in enumerate(batches, start=first):
                loss = predictor.train_step(inputs, optimizer, state.phase, hp["grad_clip"])
                if scheduler is not None:
                    scheduler.step(state.epoch + (b + 1) / run.n_batches)
                state.step, state.batches_done = state.step + 1, b + 1
                state.train_loss_sum += loss * len(inputs)
                state.train_count += len(inputs)
                bar.update(1)
                if state.step % hp["eval_every"] == 0:
                    state.seconds += time.perf_counter() - started
                    started = time.perf_counter()
                    evaluation(predictor, state, val, hp, run, optimizer.param_groups[0]["lr"])
                    bar.set_postfix(phase=state.phase, val=f"{state.curve[-1]['val_loss']:.4g}")
                    checkpoint(state)
                    if state.stop_reason is not None:
                        return
                if stop.requested:
                    # a checkpoint after an epoch's last batch (batches_done == n_batches) resumes
                    # into the epoch rollover below, as the uninterrupted loop does
                    state.seconds += time.perf_counter() - started
                    checkpoint(state)
                    bar.close()
                    raise stop.stopped(f"{predictor.name}: converge training stopped by {{by}} at step "
                                       f"{state.step:,} of at most {hp['max_steps']:,}; its checkpoint is saved: "
                                       "run the same command again to resume from that step")
        finally:
            batches.close()
        state.seconds += time.perf_counter() - started
        state.epoch, state.batches_done = state.epoch + 1, 0
        checkpoint(state)


def _finite(value):
    return value if value is None or math.isfinite(value) else None


def report(state: ConvergeState, hp: dict, n_train: int) -> dict:
    """The training record stored in the result JSON (a loss never evaluated is None)."""
    rule = {k: hp[k] for k in CONVERGE_RULE}
    published = {k: hp[k] for k in PUBLISHED_KEYS if k in hp}
    return {"profile": "converge", "rule": rule, "published": published, "phases": [
        *state.phases, {"phase": state.phase, "steps": state.step - state.phase_start,
                        "ended": state.stop_reason, "best_step": state.best_step,
                        "best_val_loss": _finite(state.best_loss)}],
            "stop_reason": state.stop_reason, "steps": state.step,
            "epochs": round(state.step * hp["batch_size"] / max(1, n_train), 4),
            "samples_seen": state.step * hp["batch_size"], "train_samples": n_train,
            "wall_seconds": round(state.seconds, 3), "best_step": state.best_step,
            "curve": state.curve}


def restore(blob: dict) -> ConvergeState:
    return ConvergeState(**blob)


def torch_rng_blob() -> dict:
    return {"torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}
