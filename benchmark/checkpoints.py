"""Training checkpoints of a `TorchPredictor`: written after every epoch (every evaluation under
the converge profile), and at the step under way when a stop is asked for (`benchmark.interrupt`),
under `context.workdir`; read back to resume an interrupted fit so that it ends bit-identical to
an uninterrupted one.

A checkpoint holds the network, optimiser and scheduler states, the best-epoch bookkeeping, the
curve so far and the torch RNG states, keyed by a fingerprint of everything that must match for
resuming to be valid (model, hyper-parameters, options, seed, data sizes, protocol).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import torch

from benchmark.errors import BenchError
from benchmark.files import atomic_write

CHECKPOINT_SUFFIX = "-train-checkpoint.pt"      # <model name><suffix> in the fit's workdir


def cpu_copy(state_dict: dict) -> dict:
    """A state dict's tensors copied to the CPU (detached)."""
    return {k: v.detach().to("cpu", copy=True) for k, v in state_dict.items()}


@dataclass(frozen=True)
class TrainingCheckpoint:
    """Where one fit's checkpoint lives (None: no workdir, nothing is written) and its fingerprint;
    `earlier` are the fingerprints the same configuration had under earlier code, still accepted."""

    path: Path | None
    fingerprint: str
    earlier: tuple = ()

    @classmethod
    def for_fit(cls, model, hp: dict, n_train: int, n_val: int) -> TrainingCheckpoint:
        """The protocol enters as `Protocol.to_dict()`, the form result keys use: a protocol field
        added later with a default (`LATER_FIELDS`) leaves it unchanged. Earlier code wrote the
        protocol's repr, which every added field changed; those fingerprints are accepted too."""
        context = model.context
        path = None if context.workdir is None else Path(context.workdir) / f"{model.name}{CHECKPOINT_SUFFIX}"
        config = {"model": model.name, "hp": hp, "options": context.options,
                  "seed": context.seed, "fraction": context.train_fraction,
                  "n_train": n_train, "n_val": n_val}
        earlier = tuple(_digest({**config, "protocol": text}) for text in earlier_protocol_texts(context.protocol))
        return cls(path, _digest({**config, "protocol": context.protocol.to_dict()}), earlier)

    def accepts(self, fingerprint) -> bool:
        return fingerprint == self.fingerprint or fingerprint in self.earlier

    def write(self, network, optimizer, scheduler, run, history: list, epochs_done: int,
              converge_state: dict | None = None, epoch_progress: dict | None = None) -> None:
        """Store the training state atomically (a kill leaves the previous checkpoint or this one)."""
        if self.path is None:
            return
        blob = {
            "fingerprint": self.fingerprint, "epochs_done": epochs_done,
            "network": cpu_copy(network.state_dict()), "optimizer": optimizer.state_dict(),
            "scheduler": None if scheduler is None else scheduler.state_dict(),
            "best_loss": run.best_loss, "best_phase": run.best_phase, "best_epoch": run.best_epoch,
            "best_network": run.best_network, "history": history,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
            "converge_state": converge_state,
            "epoch_progress": epoch_progress,     # an epoch stopped part-way (epoch trainer)
        }
        with atomic_write(self.path) as fh:
            torch.save(blob, fh)

    def restore(self, network, optimizer, scheduler, run) -> dict | None:
        """Load a matching checkpoint into the network, optimiser, scheduler, `run` and the torch
        RNG; returns it (for "epochs_done", "history", "converge_state"), or None if there is none.
        BenchError if it belongs to another run configuration."""
        if self.path is None or not self.path.exists():
            return None
        blob = torch.load(self.path, map_location="cpu", weights_only=True)
        if not self.accepts(blob.get("fingerprint")):
            raise BenchError(f"{self.path}: this checkpoint belongs to a different run configuration "
                             f"(model, hyper-parameters, data, seed); delete it, use another workdir, "
                             "or rerun with --force")
        network.load_state_dict(blob["network"])
        optimizer.load_state_dict(blob["optimizer"])
        if scheduler is not None:
            scheduler.load_state_dict(blob["scheduler"])
        run.best_loss, run.best_phase = blob["best_loss"], blob["best_phase"]
        run.best_epoch, run.best_network = blob["best_epoch"], blob["best_network"]
        torch.set_rng_state(blob["torch_rng"])
        if blob["cuda_rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(blob["cuda_rng"])
        return blob



def _digest(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def earlier_protocol_texts(protocol) -> list[str]:
    """How checkpoint fingerprints of earlier code spelled `protocol`: its repr, and its repr
    without the later fields that are at their defaults (as it read before they were added)."""
    from benchmark.protocol import LATER_FIELDS

    fields = dataclasses.fields(protocol)
    before = [f for f in fields if not (f.name in LATER_FIELDS and getattr(protocol, f.name) == LATER_FIELDS[f.name])]
    text = f"{type(protocol).__qualname__}({', '.join(f'{f.name}={getattr(protocol, f.name)!r}' for f in before)})"
    return list(dict.fromkeys([repr(protocol), text]))


def saved_progress(workdir: Path) -> dict | None:
    """What a fit's checkpoint in `workdir` says of how far it got, without a network to load it
    into: {"step", "phase", "seconds"} (converge profile: optimisation steps, wall seconds of
    training over every resumption) or {"epochs_done"} (and "batches_done" of the next epoch when
    it was stopped part-way); None without a checkpoint, {"unreadable":
    reason} for a file that cannot be read (the run itself then reports it)."""
    found = sorted(Path(workdir).glob(f"*{CHECKPOINT_SUFFIX}")) if Path(workdir).is_dir() else []
    if not found:
        return None
    try:
        blob = torch.load(found[0], map_location="cpu", weights_only=True)
    except Exception as exc:         # a truncated or foreign file: torch raises many kinds
        return {"unreadable": f"{found[0]}: {type(exc).__name__}"}
    state = blob.get("converge_state") if isinstance(blob, dict) else None
    if state:
        return {"step": int(state["step"]), "phase": state["phase"], "seconds": float(state["seconds"])}
    if not isinstance(blob, dict):
        return None
    progress = {"epochs_done": int(blob.get("epochs_done", 0))}
    if blob.get("epoch_progress"):
        progress["batches_done"] = int(blob["epoch_progress"]["batches_done"])
    return progress
