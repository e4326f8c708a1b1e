"""BAT (model E of the paper) and its four ablations A-D as registered predictors.

Training follows the paper: Adam lr 1e-3, batch 256, 12 epochs, CosineAnnealingWarmRestarts,
loss = NLL + MSE + maneuver cross-entropy from the first epoch (no MSE pre-training). The
paper gives no restart period; we take T_0 = 4 epochs and T_mult = 2, so the two cycles (4 + 8
epochs) end exactly at epoch 12. Scoring always uses the PREDICTED maneuver probabilities as
mixture weights; training uses the true maneuver's mode for NLL and MSE (as CS-LSTM does).

Model options (`--set bat.KEY=VALUE`): `radius_ft` (graph distance threshold in feet, the paper's
Fig. 2: 0, 25 or 50) and the layer sizes of `bat.model.BATConfig` (for small test networks).
"""

from __future__ import annotations

from torch import Tensor

from bat.model import BATConfig, BATNetwork
from benchmark.errors import BenchError
from benchmark.options import Option
from benchmark.training import (
    QUICK_SCHEDULE,
    NetOutput,
    TensorBatch,
    TorchPredictor,
    maneuver_cross_entropy,
    masked_mse,
    masked_nll,
)
from benchmark.units import FT

_SIZE_DEFAULTS = {name: getattr(BATConfig, name) for name in BATConfig.size_fields()}

PAPER_HYPERPARAMETERS = {
    "lr": 1e-3, "batch_size": 256, "pretrain_epochs": 0, "epochs": 12, "grad_clip": 10.0,
    "scheduler": "cosine-warm-restarts", "scheduler_t0": 4, "scheduler_t_mult": 2,
}
# 'quick': the budget every neural model shares (benchmark.training.QUICK_SCHEDULE).
QUICK_HYPERPARAMETERS = QUICK_SCHEDULE


class BAT(TorchPredictor):
    """BAT, model E: behaviour-, interaction-, priority- and position-aware modules, polar frame."""

    name = "bat"
    in_default_run = True
    description = "BAT (Liao et al. 2024), implemented from the paper: model E, all modules, polar frame"
    option_defaults = {"radius_ft": 25.0, **_SIZE_DEFAULTS}
    option_specs = {"radius_ft": Option(float, low=0), **{name: Option(int, low=1) for name in _SIZE_DEFAULTS}}
    # small layers for the registry-driven contract check (benchmark.testing.check_predictor)
    tiny_options = {**TorchPredictor.tiny_options, "position_embedding": "8", "behaviour_embedding": "4",
                    "behaviour_hidden": "6", "interaction_hidden": "10", "position_hidden": "12",
                    "priority_hidden": "14", "fusion_size": "16", "decoder_hidden": "16"}
    # which modules exist; the ablation subclasses change these
    coordinates = "polar"
    use_behaviour = True
    use_interaction = True
    use_priority = True

    def radius_m(self) -> float:
        """The graph's distance threshold in metres (option radius_ft, in feet)."""
        radius_ft = float(self.option("radius_ft"))
        if radius_ft < 0:
            raise BenchError(f"model '{self.name}': radius_ft must be >= 0, got {radius_ft}")
        return radius_ft * FT

    def config(self) -> BATConfig:
        """The network configuration from the protocol (class counts, steps) and the options."""
        protocol = self.context.protocol
        sizes = {name: int(self.option(name)) for name in _SIZE_DEFAULTS}
        bad = [f"{k}={v}" for k, v in sizes.items() if v < 1]
        if bad:
            raise BenchError(f"model '{self.name}': layer sizes must be >= 1, got {', '.join(bad)}")
        return BATConfig(
            num_lat=protocol.num_lat, num_lon=protocol.num_lon, fut_len=protocol.fut_len,
            coordinates=self.coordinates, use_behaviour=self.use_behaviour,
            use_interaction=self.use_interaction, use_priority=self.use_priority,
            radius_m=self.radius_m(), dt=protocol.dt, **sizes)

    def build_network(self) -> BATNetwork:
        return BATNetwork(self.config())

    def hyperparameters(self) -> dict:
        published = self.context.profile in ("paper", "converge")
        return dict(PAPER_HYPERPARAMETERS if published else QUICK_HYPERPARAMETERS)

    def loss(self, out: NetOutput, inputs: TensorBatch, phase: str) -> Tensor:
        """The paper's loss: NLL + MSE of the true-maneuver mode + lateral/longitudinal CE."""
        if phase == "mse":
            return masked_mse(out, inputs)
        return masked_nll(out, inputs) + masked_mse(out, inputs) + maneuver_cross_entropy(out, inputs)


class BATCartesian(BAT):
    """Ablation A: every position-encoding layer reads Cartesian (x, y) instead of (rho, theta)."""

    name = "bat-cartesian"
    in_default_run = False
    description = "BAT ablation A: Cartesian instead of polar coordinates"
    coordinates = "cartesian"


class BATNoBehavior(BAT):
    """Ablation B: no behaviour-aware module (no graph features, no behaviour LSTM)."""

    name = "bat-nobehavior"
    in_default_run = False
    description = "BAT ablation B: without the behaviour-aware module"
    use_behaviour = False


class BATNoInteraction(BAT):
    """Ablation C: no interaction-aware module (neighbour histories are not encoded), hence no
    priority module either; neighbours still shape the behaviour features through the graph."""

    name = "bat-nointeraction"
    in_default_run = False
    description = "BAT ablation C: without the interaction-aware (and so the priority-aware) module"
    use_interaction = False
    use_priority = False


class BATNoPriority(BAT):
    """Ablation D: no priority-aware module; the neighbour encodings are max-pooled directly."""

    name = "bat-nopriority"
    in_default_run = False
    description = "BAT ablation D: without the priority-aware module (plain max-pooling)"
    use_priority = False


VARIANTS = (BAT, BATCartesian, BATNoBehavior, BATNoInteraction, BATNoPriority)
