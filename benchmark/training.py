"""The shared torch trainer: every neural model is a `TorchPredictor` subclass.

A subclass supplies a network (`build_network`), its published and quick hyper-parameters
(`hyperparameters`) and, if it needs one, its own `loss`. The trainer provides the rest, the same
for every model so that their numbers are comparable:

- MSE pre-training for `pretrain_epochs`, then NLL (+ cross-entropy on maneuver heads) up to
  `epochs`; Adam; gradient-norm clipping; optional cosine-warm-restarts scheduler;
- validation after every epoch; the returned network is the best validation epoch of the LAST
  phase (MSE and NLL values are not comparable, so the selection restarts when the phase changes);
- a checkpoint (benchmark.checkpoints) after every epoch under `context.workdir`, and part-way
  through an epoch when SIGINT or SIGTERM asks for a stop (benchmark.interrupt), from which an
  interrupted run resumes and ends bit-identical to an uninterrupted one (epoch shuffles are
  derived from (seed, epoch), and the torch RNG state is checkpointed);
- `train_fraction` (a seeded random subset of the training samples), tqdm progress, device.

Positions are metres in the Batch frame; NLL values are nats with densities in m^-2.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from itertools import islice
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F
from tqdm.auto import tqdm

from benchmark import converge
from benchmark.checkpoints import TrainingCheckpoint, cpu_copy
from benchmark.contracts import PROFILES, Batch, FitContext, Prediction, Predictor, SampleSet, random_fraction
from benchmark.errors import BenchError
from benchmark.interrupt import Interrupted, graceful_stop
from benchmark.options import Option, option_for_default
from benchmark.prefetch import prefetch

PHASES = ("mse", "nll")
SCHEDULERS = (None, "cosine-warm-restarts")

# Trainer hyper-parameters, their defaults and types; each can be overridden through
# context.options (e.g. `--set cslstm.epochs=2`).
TRAINER_DEFAULTS: dict = {
    "lr": 1e-3,
    "batch_size": 128,
    "pretrain_epochs": 0,
    "epochs": 1,
    "grad_clip": 10.0,
    "scheduler": None,
    "scheduler_t0": 1,          # cosine warm restarts: epochs of the first cycle
    "scheduler_t_mult": 1,      # cycle length multiplier
    "max_train_batches": None,  # None = every batch of the epoch
    "max_val_batches": None,
}
_INT_OR_NONE = ("max_train_batches", "max_val_batches")
# the converge profile's rule (benchmark.converge); options only under --profile converge
CONVERGE_DEFAULTS: dict = dict(converge.CONVERGE_RULE)
# Their types and ranges (benchmark.options); a key without an entry takes its default's type.
TRAINER_OPTIONS: dict = {
    "lr": Option(float, low=0, above=True, help="learning rate (default by profile and model)"),
    "batch_size": Option(int, low=1, help="training samples per step"),
    "pretrain_epochs": Option(int, low=0, help="epochs of MSE warm-up before the model's own loss"),
    "epochs": Option(int, low=1, help="epochs in all, warm-up included"),
    "grad_clip": Option(float, low=0, above=True, none=True, help="gradient norm clip (none: no clip)"),
    "scheduler": Option(str, choices=tuple(s for s in SCHEDULERS if s), none=True,
                        help="learning-rate schedule (none: constant)"),
    "scheduler_t0": Option(int, low=1, help="cosine warm restarts: epochs of the first cycle"),
    "scheduler_t_mult": Option(int, low=1, help="cosine warm restarts: cycle length multiplier"),
    "max_train_batches": Option(int, low=1, none=True, help="training batches per epoch (none: all)"),
    "max_val_batches": Option(int, low=1, none=True, help="validation batches per check (none: all)"),
    "eval_every": Option(int, low=1, help="converge: steps between two validation checks"),
    "patience": Option(int, low=1, help="converge: steps without improvement before a phase ends"),
    "min_rel_improvement": Option(float, low=0, help="converge: relative improvement that counts"),
    "max_steps": Option(int, low=1, help="converge: cap on optimisation steps, all phases together"),
    "max_pretrain_steps": Option(int, low=0, help="converge: cap on the MSE warm-up phase"),
}
# The 'quick' profile, shared by every neural model so that they get the same training budget:
# 2 epochs of MSE warm-up then 2 of the model's own loss, 80 batches of 128 per epoch (320 steps,
# 41k samples), 20 validation batches. A smoke-test budget that fits the default run into 10
# minutes on 2 CPU cores; the networks are far from converged (use --profile paper for results).
QUICK_SCHEDULE: dict = {"lr": 1e-3, "batch_size": 128, "pretrain_epochs": 2, "epochs": 4, "grad_clip": 10.0,
                        "scheduler": None, "max_train_batches": 80, "max_val_batches": 20}


@dataclass
class NetOutput:
    """What a network's forward returns (all torch tensors, on the network's device).

    mu         (B, K, T, 2) metres
    sigma      (B, K, T, 2) standard deviations > 0, metres
    rho        (B, K, T)    correlation in (-1, 1)
    log_probs  (B, K)       log mode probabilities (log_softmax over K)
    lat_logits (B, L)       optional lateral maneuver logits
    lon_logits (B, M)       optional longitudinal maneuver logits
    mode_maneuvers (K, 2)   optional int64 (lat, lon) class of each mode, 0-based
    extras     dict         optional per-sample tensors with a leading B axis, e.g. attention (B, G)
    """

    mu: Tensor
    sigma: Tensor
    rho: Tensor
    log_probs: Tensor
    lat_logits: Tensor | None = None
    lon_logits: Tensor | None = None
    mode_maneuvers: Tensor | None = None
    extras: dict = field(default_factory=dict)


@dataclass
class TensorBatch:
    """A `Batch` as torch tensors: the fields every neural model reads, by name.

    hist (B, H, 2), fut (B, T, 2), nbrs (B, G, H, 2) float32 metres (same frame as `Batch`);
    fut_mask (B, T), nbr_mask (B, G) bool; lat, lon (B,) int64 0-based maneuver labels;
    row_features {name: (B, 1+G, H, C) float32} as in `Batch.row_features`.
    """

    hist: Tensor
    fut: Tensor
    fut_mask: Tensor
    nbrs: Tensor
    nbr_mask: Tensor
    lat: Tensor
    lon: Tensor
    row_features: dict = field(default_factory=dict)

    @classmethod
    def from_batch(cls, batch: Batch, device=None) -> TensorBatch:
        """Tensors of `batch` (numpy arrays are shared, not copied, on the CPU), on `device`."""
        def put(array, dtype):
            return torch.as_tensor(np.asarray(array), dtype=dtype)

        tensors = cls(hist=put(batch.hist, torch.float32), fut=put(batch.fut, torch.float32),
                      fut_mask=put(batch.fut_mask, torch.bool), nbrs=put(batch.nbrs, torch.float32),
                      nbr_mask=put(batch.nbr_mask, torch.bool), lat=put(batch.lat, torch.int64),
                      lon=put(batch.lon, torch.int64),
                      row_features={k: put(v, torch.float32) for k, v in batch.row_features.items()})
        return tensors if device is None else tensors.to(device)

    def to(self, device, non_blocking: bool = False) -> TensorBatch:
        """The same batch with every tensor on `device`."""
        def move(value):
            return value.to(device, non_blocking=non_blocking)

        changes = {f.name: move(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "row_features"}
        return self.replace(**changes, row_features={k: move(v) for k, v in self.row_features.items()})

    def replace(self, **changes) -> TensorBatch:
        """A copy with the given fields replaced (e.g. rescaled positions)."""
        return dataclasses.replace(self, **changes)

    def __len__(self) -> int:
        return len(self.hist)


# ----------------------------------------------------------------------------------------------
# Losses (usable by subclasses that override `loss`)


def bivariate_log_density(mu: Tensor, sigma: Tensor, rho: Tensor, target: Tensor) -> Tensor:
    """log N(target | mu, sigma, rho) in nats, density in m^-2.

    mu, sigma, target (..., 2); rho (...); returns (...).
    """
    d = (target - mu) / sigma                       # standardised offsets
    one_m_r2 = 1.0 - rho ** 2
    quad = (d[..., 0] ** 2 + d[..., 1] ** 2 - 2.0 * rho * d[..., 0] * d[..., 1]) / one_m_r2
    return (-math.log(2 * math.pi) - torch.log(sigma[..., 0]) - torch.log(sigma[..., 1])
            - 0.5 * torch.log(one_m_r2) - 0.5 * quad)


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of `values` (B, T) over the True entries of `mask` (B, T); 0 when all are masked."""
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def true_mode_index(out: NetOutput, inputs: TensorBatch) -> Tensor | None:
    """(B,) index of the mode whose (lat, lon) equals the true maneuver; None without maneuvers."""
    if out.mode_maneuvers is None:
        return None
    mm = out.mode_maneuvers.to(inputs.lat.device)
    match = (mm[None, :, 0] == inputs.lat[:, None]) & (mm[None, :, 1] == inputs.lon[:, None])
    if not bool(match.any(1).all()):
        bad = inputs.lat[~match.any(1)][0].item(), inputs.lon[~match.any(1)][0].item()
        raise BenchError(f"maneuver label (lat, lon) = {bad} has no mode; modes are "
                         f"{mm.tolist()} (do the protocol's class counts match the model's?)")
    return match.to(torch.int64).argmax(1)


def masked_mse(out: NetOutput, inputs: TensorBatch) -> Tensor:
    """Mean squared Euclidean error (m^2) over unmasked future steps.

    The scored mode is the true-maneuver mode when modes carry maneuvers, the only mode when
    K = 1, and otherwise the closest mode per sample (winner takes all).
    """
    sq = ((out.mu - inputs.fut[:, None]) ** 2).sum(-1)                 # (B, K, T)
    mode = true_mode_index(out, inputs)
    if mode is not None:
        sq = sq[torch.arange(len(sq), device=sq.device), mode]
    elif sq.shape[1] == 1:
        sq = sq[:, 0]
    else:
        mask = inputs.fut_mask[:, None].to(sq.dtype)
        per_mode = (sq * mask).sum(-1) / mask.sum(-1).clamp(min=1.0)       # (B, K)
        sq = sq[torch.arange(len(sq), device=sq.device), per_mode.argmin(1)]
    return masked_mean(sq, inputs.fut_mask)


def masked_nll(out: NetOutput, inputs: TensorBatch) -> Tensor:
    """Mean negative log-likelihood per unmasked future step (nats, m^-2 densities).

    With maneuver modes, the true-maneuver mode's Gaussian (as the CS-LSTM reference trains);
    otherwise the full mixture -logsumexp_k(log p_k + log N_k).
    """
    log_n = bivariate_log_density(out.mu, out.sigma, out.rho, inputs.fut[:, None])   # (B, K, T)
    mode = true_mode_index(out, inputs)
    if mode is not None:
        log_p = log_n[torch.arange(len(log_n), device=log_n.device), mode]
    else:
        log_p = torch.logsumexp(out.log_probs[:, :, None] + log_n, dim=1)
    return masked_mean(-log_p, inputs.fut_mask)


def maneuver_cross_entropy(out: NetOutput, inputs: TensorBatch) -> Tensor:
    """Sum of the lateral and longitudinal cross-entropies (nats) for the heads that exist."""
    total = out.mu.new_zeros(())
    if out.lat_logits is not None:
        total = total + F.cross_entropy(out.lat_logits, inputs.lat)
    if out.lon_logits is not None:
        total = total + F.cross_entropy(out.lon_logits, inputs.lon)
    return total


# ----------------------------------------------------------------------------------------------
# Sample subsets


# one implementation for the runner and the trainer
training_subset = random_fraction


# ----------------------------------------------------------------------------------------------
# The trainer


class TorchPredictor(Predictor):
    """A Predictor backed by a torch network trained by the shared trainer.

    Subclasses implement `build_network` and `hyperparameters`; they may override `loss`.
    `option_defaults` (class attribute) lists the model's own options with their defaults; when
    it is a dict, unknown keys in context.options are rejected. Read them with `self.option(key)`.
    """

    tiny_options: ClassVar[dict] = {"max_train_batches": "2", "max_val_batches": "1", "batch_size": "32"}

    option_defaults: ClassVar[dict | None] = None

    def __init__(self, context: FitContext):
        super().__init__(context)
        self.network: nn.Module | None = None
        self.best_epoch: int | None = None
        self.history: list[dict] = []          # one dict per finished epoch
        self.resumed_from_epoch: int = 0       # epochs already done when fit found a checkpoint
        self._check_options()

    # -- subclass hooks ----------------------------------------------------------------------

    def build_network(self) -> nn.Module:
        """A fresh network; forward(inputs: TensorBatch) -> NetOutput."""
        raise NotImplementedError

    def hyperparameters(self) -> dict:
        """Trainer settings for self.context.profile (keys of TRAINER_DEFAULTS)."""
        raise NotImplementedError

    def loss(self, out: NetOutput, inputs: TensorBatch, phase: str) -> Tensor:
        """Scalar training loss. 'mse': masked MSE; 'nll': masked NLL + maneuver cross-entropy."""
        if phase == "mse":
            return masked_mse(out, inputs)
        if phase == "nll":
            return masked_nll(out, inputs) + maneuver_cross_entropy(out, inputs)
        raise ValueError(f"unknown training phase {phase!r}; expected one of {PHASES}")

    # -- options and settings -----------------------------------------------------------------

    @classmethod
    def declared_options(cls) -> dict | None:
        """The trainer's options (TRAINER_OPTIONS) and the model's own: `option_specs` where
        declared, else typed by their `option_defaults`. None when the model declares neither."""
        if cls.option_defaults is None and cls.option_specs is None:
            return None
        own = {key: option_for_default(value) for key, value in (cls.option_defaults or {}).items()}
        own.update(cls.option_specs or {})
        trainer = {key: TRAINER_OPTIONS.get(key) or option_for_default(value)
                   for key, value in {**CONVERGE_DEFAULTS, **TRAINER_DEFAULTS}.items()}
        return {**trainer, **own}

    def _check_options(self) -> None:
        self.check_options(self.context.options)

    def option(self, key: str):
        """The model option `key` from context.options, parsed as declared."""
        default = (self.option_defaults or {})[key]
        spec = (self.declared_options() or {}).get(key)
        return _parse_option(key, self.context.options.get(key, default), default, spec)

    def settings(self) -> dict:
        """TRAINER_DEFAULTS, then the profile's hyperparameters(), then context.options.

        Under `converge`, the published optimiser settings of hyperparameters() (which returns the
        paper profile's) plus the converge rule (benchmark.converge), each overridable by an option.
        """
        profile = self.context.profile
        if profile not in PROFILES:
            raise BenchError(f"unknown profile '{profile}'; valid profiles: {', '.join(sorted(PROFILES))}")
        merged = {**TRAINER_DEFAULTS, **self.hyperparameters()}
        defaults = dict(TRAINER_DEFAULTS)
        if profile == "converge":
            merged.update({k: v for k, v in CONVERGE_DEFAULTS.items() if k != "max_val_batches"})
            merged["max_val_batches"] = CONVERGE_DEFAULTS["max_val_batches"]
            merged["max_train_batches"] = None
            defaults.update(CONVERGE_DEFAULTS)
        else:
            misplaced = sorted(set(self.context.options) & (set(CONVERGE_DEFAULTS) - set(TRAINER_DEFAULTS)))
            if misplaced:
                raise BenchError(f"model '{self.name}': option(s) {', '.join(misplaced)} apply only under "
                                 f"--profile converge (this run uses '{profile}')")
        for key, default in defaults.items():
            if key in self.context.options:
                merged[key] = _parse_option(key, self.context.options[key], default)
        _check_settings(merged)
        if profile == "converge":
            converge.check_rule(merged)
        return merged

    @property
    def device(self) -> torch.device:
        return torch.device(self.context.device)

    # -- fit ----------------------------------------------------------------------------------

    def fit(self, train: SampleSet, val: SampleSet) -> TorchPredictor:
        """Train (or resume training) and keep the best validation epoch of the last phase."""
        hp = self.settings()
        if len(val) == 0:
            raise BenchError(f"model '{self.name}': the validation set is empty (needed to pick "
                             f"the best epoch)")
        train = training_subset(train, self.context.train_fraction, self.context.seed)
        if len(train) == 0:
            raise BenchError(f"model '{self.name}': the training set is empty")
        torch.manual_seed(self.context.seed)
        self.network = self.build_network().to(self.device)
        optimizer = torch.optim.Adam(self.network.parameters(), lr=hp["lr"])
        scheduler = _make_scheduler(optimizer, hp)
        run = _RunState(best_loss=math.inf, best_phase=None, best_network=None)
        checkpoint = TrainingCheckpoint.for_fit(self, hp, len(train), len(val))
        if self.context.profile == "converge":
            return self._fit_converge(hp, train, val, optimizer, scheduler, run, checkpoint)
        start = self._resume(checkpoint, optimizer, scheduler, run)
        partial = self._resumed_epoch_progress
        with graceful_stop() as stop:
            for epoch in range(start, hp["epochs"]):
                progress = EpochProgress(**partial) if partial and partial["epoch"] == epoch else EpochProgress(epoch)
                partial = None
                self._run_epoch(progress, hp, train, val, optimizer, scheduler, run, checkpoint, stop)
                checkpoint.write(self.network, optimizer, scheduler, run, self.history, epoch + 1)
                if stop.requested and epoch + 1 < hp["epochs"]:
                    raise self._interrupted(stop, f"after epoch {epoch + 1} of {hp['epochs']}")
        self.network.load_state_dict(run.best_network)
        self.best_epoch = run.best_epoch
        self._report = {"profile": self.context.profile, "stop_reason": "fixed schedule",
                        "epochs": len(self.history), "steps": sum(h.get("steps", 0) for h in self.history),
                        "wall_seconds": round(sum(h["seconds"] for h in self.history), 3),
                        "best_epoch": self.best_epoch, "train_samples": len(train), "curve": self.history}
        return self

    def _fit_converge(self, hp, train, val, optimizer, scheduler, run, checkpoint) -> TorchPredictor:
        run.state = self._resume_converge(checkpoint, optimizer, scheduler, run)

        def save(state):
            checkpoint.write(self.network, optimizer, scheduler, run, self.history, state.epoch,
                             converge_state=state.to_dict())

        state = converge.fit_converge(self, train, val, hp, optimizer, scheduler, run, save)
        save(state)
        self.network.load_state_dict(run.best_network)
        self.best_epoch = state.best_step
        self.history = state.curve
        self._report = converge.report(state, hp, len(train))
        return self

    def training_report(self) -> dict | None:
        """How the last fit went: steps, epochs, wall seconds, curve, why it stopped (or None)."""
        return getattr(self, "_report", None)

    def progress_bar(self, **kwargs):
        return tqdm(disable=not self.context.progress, leave=False, **kwargs)

    def _run_epoch(self, progress: EpochProgress, hp, train, val, optimizer, scheduler, run, checkpoint,
                   stop) -> None:
        epoch = progress.epoch
        phase = "mse" if epoch < hp["pretrain_epochs"] else "nll"
        started = time.perf_counter() - progress.seconds
        train_loss = self._train_epoch(progress, phase, hp, train, optimizer, scheduler, run, checkpoint, stop)
        val_loss = self.evaluate_loss(val, phase, hp["batch_size"], hp["max_val_batches"])
        if phase != run.best_phase or val_loss < run.best_loss:
            run.best_loss, run.best_phase, run.best_epoch = val_loss, phase, epoch + 1
            run.best_network = cpu_copy(self.network.state_dict())
        self.history.append({
            "epoch": epoch + 1, "phase": phase, "train_loss": train_loss, "val_loss": val_loss,
            "steps": _batch_count(len(train), hp["batch_size"], hp["max_train_batches"]),
            "lr": optimizer.param_groups[0]["lr"], "seconds": time.perf_counter() - started})

    def _train_epoch(self, progress: EpochProgress, phase, hp, train, optimizer, scheduler, run, checkpoint,
                     stop) -> float:
        """One pass over (at most max_train_batches of) the shuffled training set, from batch
        `progress.batches_done` on; mean loss. When `stop` is requested before the last batch, the
        checkpoint is written part-way (`progress`) and Interrupted raised."""
        self.network.train()
        epoch, first = progress.epoch, progress.batches_done
        n_batches = _batch_count(len(train), hp["batch_size"], hp["max_train_batches"])
        batches = epoch_batches(train, self.context.seed, epoch, hp["batch_size"], first, n_batches, self.device)
        bar = tqdm(total=n_batches, initial=first, desc=f"{self.name} epoch {epoch + 1}/{hp['epochs']} {phase}",
                   disable=not self.context.progress, leave=False, unit="batch")
        started = time.perf_counter()
        try:
            for i, batch in enumerate(batches, start=first):
                loss = self.train_step(batch, optimizer, phase, hp["grad_clip"])
                if scheduler is not None:
                    scheduler.step(epoch + (i + 1) / n_batches)
                progress.loss_sum, progress.count = progress.loss_sum + loss * len(batch), progress.count + len(batch)
                progress.batches_done = i + 1
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4g}")
                if stop.requested and i + 1 < n_batches:
                    progress.seconds += time.perf_counter() - started
                    checkpoint.write(self.network, optimizer, scheduler, run, self.history, epoch,
                                     epoch_progress=asdict(progress))
                    bar.close()
                    raise self._interrupted(stop, f"at batch {i + 1:,} of {n_batches:,} of epoch {epoch + 1}")
        finally:
            batches.close()
        bar.close()
        progress.seconds += time.perf_counter() - started
        return progress.loss_sum / progress.count

    def _interrupted(self, stop, where: str) -> Interrupted:
        return stop.stopped(f"{self.name}: training stopped by {{by}} {where}; its checkpoint is saved: "
                            "run the same command again to resume from there")

    def train_step(self, inputs: TensorBatch, optimizer, phase: str, grad_clip: float | None) -> float:
        """One optimisation step on one batch of tensors, the network in training mode (a validation
        pass in between leaves it in eval mode); returns the batch loss."""
        self.network.train()
        optimizer.zero_grad(set_to_none=True)
        loss = self.loss(self.network(inputs), inputs, phase)
        if not torch.isfinite(loss):
            raise BenchError(f"model '{self.name}': the {phase} loss became {loss.item()} "
                             f"(diverged; try a lower lr)")
        loss.backward()
        if grad_clip:
            nn.utils.clip_grad_norm_(self.network.parameters(), grad_clip)
        optimizer.step()
        return float(loss.detach())

    @torch.no_grad()
    def evaluate_loss(self, data: SampleSet, phase: str, batch_size: int,
                      max_batches: int | None = None) -> float:
        """Sample-weighted mean of `loss` over `data`.

        With `max_batches`, over a fixed seeded random subset of that many batches (the same in
        every epoch; a random subset because sample sets are ordered by recording and vehicle).
        """
        self.network.eval()
        n_batches = _batch_count(len(data), batch_size, max_batches)
        capped = n_batches * batch_size < len(data)
        rng = np.random.default_rng([self.context.seed, 1_000_003])
        total, count = 0.0, 0
        for batch in islice(data.batches(batch_size, shuffle=capped, rng=rng), n_batches):
            inputs = TensorBatch.from_batch(batch, self.device)
            total += float(self.loss(self.network(inputs), inputs, phase)) * len(batch)
            count += len(batch)
        return total / count

    # -- checkpoints (benchmark.checkpoints) ---------------------------------------------------

    def _resume(self, checkpoint: TrainingCheckpoint, optimizer, scheduler, run) -> int:
        """Restore a checkpoint if one exists; returns the number of epochs already done."""
        self.history, self.resumed_from_epoch, self._resumed_converge_state = [], 0, None
        self._resumed_epoch_progress = None
        blob = checkpoint.restore(self.network, optimizer, scheduler, run)
        if blob is None:
            return 0
        self.history = list(blob["history"])
        self.resumed_from_epoch = blob["epochs_done"]
        self._resumed_converge_state = blob.get("converge_state")
        self._resumed_epoch_progress = blob.get("epoch_progress")
        return blob["epochs_done"]

    def _resume_converge(self, checkpoint: TrainingCheckpoint, optimizer, scheduler, run):
        """The ConvergeState of a matching checkpoint (network, optimiser, RNG restored), or None."""
        self._resume(checkpoint, optimizer, scheduler, run)
        blob = self._resumed_converge_state
        if blob is None:
            if self.resumed_from_epoch:
                raise BenchError(f"{checkpoint.path}: this checkpoint was not written by a converge run; delete it "
                                 "or rerun with --force")
            return None
        state = converge.restore(blob)
        self.resumed_from_epoch = state.step
        return state

    # -- predict and state --------------------------------------------------------------------

    @torch.no_grad()
    def predict(self, batch: Batch) -> Prediction:
        """The network's mixture for `batch`, as a validated numpy Prediction (float64)."""
        if self.network is None:
            raise BenchError(f"model '{self.name}' has no trained network: fit or load it first")
        self.network.eval()
        out = self.network(TensorBatch.from_batch(batch, self.device))
        return net_output_to_prediction(out).validate(n=len(batch), steps=batch.fut.shape[1])

    def get_state(self) -> dict:
        if self.network is None:
            raise BenchError(f"model '{self.name}' has no trained network to save")
        return {"network": cpu_copy(self.network.state_dict()), "best_epoch": self.best_epoch,
                "history": self.history}

    def set_state(self, state: dict) -> None:
        self.network = self.build_network().to(self.device)
        self.network.load_state_dict(state["network"])
        self.best_epoch, self.history = state["best_epoch"], list(state["history"])


@dataclass
class EpochProgress:
    """How far an epoch of the epoch trainer got (checkpointed when it is stopped part-way)."""

    epoch: int
    batches_done: int = 0
    loss_sum: float = 0.0         # sample-weighted training loss so far
    count: int = 0                # samples trained on so far
    seconds: float = 0.0          # wall seconds of this epoch so far, over every resumption


@dataclass
class _RunState:
    """Best-epoch bookkeeping of one fit (checkpointed)."""

    best_loss: float
    best_phase: str | None
    best_network: dict | None
    best_epoch: int | None = None
    state: object = None        # converge profile: the resumed ConvergeState
    n_batches: int = 0


def net_output_to_prediction(out: NetOutput) -> Prediction:
    """Numpy float64 Prediction from a NetOutput (probabilities from the log-probabilities/logits)."""
    def np64(t):
        return t.detach().cpu().to(torch.float64).numpy()

    def softmax(logits):
        return None if logits is None else np64(torch.softmax(logits.to(torch.float64), -1))

    probs = torch.softmax(out.log_probs.to(torch.float64), -1)    # exact renormalisation
    return Prediction(
        mu=np64(out.mu), sigma=np64(out.sigma), rho=np64(out.rho), probs=np64(probs),
        lat_probs=softmax(out.lat_logits), lon_probs=softmax(out.lon_logits),
        mode_maneuvers=None if out.mode_maneuvers is None else out.mode_maneuvers.cpu().numpy(),
        extras={k: v.detach().cpu().numpy() for k, v in out.extras.items()})


def epoch_batches(train: SampleSet, seed: int, epoch: int, batch_size: int, first: int, end: int, device):
    """An iterator over TensorBatches `first` to `end` - 1 of epoch `epoch`'s shuffle of `train`
    (the order derived from (seed, epoch), so a resumed epoch sees the batches it would have),
    gathered ahead in a background thread. Close it when leaving early."""
    order = np.random.default_rng([seed, epoch]).permutation(len(train))
    return iter(prefetch((train.gather(order[b * batch_size:(b + 1) * batch_size]) for b in range(first, end)),
                         TensorBatch.from_batch, device))


def _batch_count(n_samples: int, batch_size: int, cap: int | None) -> int:
    full = math.ceil(n_samples / batch_size)
    return full if cap is None else min(full, cap)


def _make_scheduler(optimizer, hp: dict):
    if hp["scheduler"] is None:
        return None
    return torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
        optimizer, T_0=hp["scheduler_t0"], T_mult=hp["scheduler_t_mult"])


def _parse_option(key: str, value, default, spec: Option | None = None):
    """`value` (maybe CLI text) as `spec` declares (else TRAINER_OPTIONS[key], else as the type of
    `default`); 'none' gives None for optional keys. One parser for all: benchmark.options."""
    spec = spec or TRAINER_OPTIONS.get(key) or option_for_default(default)
    try:
        return spec.parse(value)
    except ValueError as exc:
        raise BenchError(f"option {key}={value!r}: {exc}") from None


def _check_settings(hp: dict) -> None:
    if hp["scheduler"] not in SCHEDULERS:
        raise BenchError(f"unknown scheduler '{hp['scheduler']}'; valid: none, cosine-warm-restarts")
    if not (isinstance(hp["epochs"], int) and hp["epochs"] >= 1):
        raise BenchError(f"epochs must be an integer >= 1, got {hp['epochs']}")
    if not 0 <= hp["pretrain_epochs"] <= hp["epochs"]:
        raise BenchError(f"pretrain_epochs must lie in 0..epochs, got {hp['pretrain_epochs']}")
    if hp["batch_size"] < 1 or hp["lr"] <= 0:
        raise BenchError(f"batch_size must be >= 1 and lr > 0, got {hp['batch_size']}, {hp['lr']}")
    for key in _INT_OR_NONE:
        if hp[key] is not None and hp[key] < 1:
            raise BenchError(f"{key} must be None or >= 1, got {hp[key]}")


# ----------------------------------------------------------------------------------------------
# Output head shared by the Gaussian decoders

RHO_LIMIT = 1.0 - 1e-4   # keeps |rho| < 1 after float32 rounding of tanh near saturation


def gaussian_head(raw: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(mu, sigma, rho) from raw decoder outputs (..., 5) = (muX, muY, sX, sY, r).

    As in CS-LSTM, exp(sX), exp(sY) are INVERSE standard deviations, so sigma = exp(-s);
    rho = RHO_LIMIT * tanh(r). Returns mu (..., 2) metres, sigma (..., 2) metres, rho (...).
    """
    return raw[..., :2], torch.exp(-raw[..., 2:4]), RHO_LIMIT * torch.tanh(raw[..., 4])
