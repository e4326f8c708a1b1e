"""BAT (model E of the paper) and its four ablations A-D as registered predictors.

Training follows the paper: Adam lr 1e-3, batch 256, 12 epochs, CosineAnnealingWarmRestarts,
loss = NLL + RMSE + maneuver cross-entropy from the first epoch (no MSE pre-training). The
paper gives no restart period; we take T_0 = 4 epochs and T_mult = 2, so the two cycles (4 + 8
epochs) end exactly at epoch 12. Scoring always uses the PREDICTED maneuver probabilities as
mixture weights; training uses the true maneuver's mode for NLL and RMSE (as CS-LSTM does).

P4, the loss (the paper: NLL "as a complement to the RMSE criterion") [option loss = nll+rmse |
nll+mse]: L = 1 * NLL (nats, m^-2, the exact polar density with polar outputs) + 1 * RMSE (m,
the square root of the batch's mean squared Euclidean error of the true-maneuver mode over its
unmasked steps) + 1 * (lateral + longitudinal cross-entropy). Weights 1, 1, 1: in these units the
terms are of the same order (a few nats, metres), so neither vanishes (pinned by a test on
their gradients). "nll+mse" = the first implementation, the MSE in m^2, which outweighs the NLL
by orders of magnitude on futures of 100 m.
P5, maneuver classes: BAT's paper uses 3 lateral x 3 longitudinal classes, i.e. the protocol
`bat2024`; the classes come from the run's protocol (3 x 2 under `deo2018`, for a common
protocol with CS-LSTM), and the leaderboard caption names them. BAT's reproduce suites
(bat.suites) run it under `bat2024`.

Model options (`--set bat.KEY=VALUE`): `radius_ft` (graph distance threshold in feet, the paper's
Fig. 2: 0, 25 or 50), `graph` (scene | grid), `output_frame` (polar | cartesian),
`neighbour_behaviour` (true | false; `neighbor_behavior` accepted), `loss` (nll+rmse | nll+mse)
and the layer sizes of `bat.model.BATConfig` (for small test networks). `FIRST_IMPLEMENTATION`
holds the options that give the first implementation back.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch
from torch import Tensor

from bat import graph
from bat.model import GRAPH_RULES, NETWORK_VERSION, OUTPUT_FRAMES, ROW_FEATURES, BATConfig, BATNetwork
from benchmark.contracts import Batch, FitContext, RowFeatureSpec
from benchmark.errors import BenchError
from benchmark.options import Option
from benchmark.scoring import RHO_FLOOR_M
from benchmark.training import (
    QUICK_SCHEDULE,
    NetOutput,
    TensorBatch,
    TorchPredictor,
    bivariate_log_density,
    maneuver_cross_entropy,
    masked_mean,
    masked_mse,
    masked_nll,
    true_mode_index,
)
from benchmark.units import FT

_SIZE_DEFAULTS = {name: getattr(BATConfig, name) for name in BATConfig.size_fields()}
LOSSES = ("nll+rmse", "nll+mse")
# the options under which BAT behaves as first implemented (the audit's "as first implemented" rows)
FIRST_IMPLEMENTATION = {"graph": "grid", "output_frame": "cartesian", "neighbour_behaviour": "false",
                        "loss": "nll+mse"}
OPTION_ALIASES = {"neighbor_behavior": "neighbour_behaviour", "neighbor_behaviour": "neighbour_behaviour"}

PAPER_HYPERPARAMETERS = {
    "lr": 1e-3, "batch_size": 256, "pretrain_epochs": 0, "epochs": 12, "grad_clip": 10.0,
    "scheduler": "cosine-warm-restarts", "scheduler_t0": 4, "scheduler_t_mult": 2,
}
# 'quick': the budget every neural model shares (benchmark.training.QUICK_SCHEDULE).
QUICK_HYPERPARAMETERS = QUICK_SCHEDULE


def build_scene_measures(tracks, protocol, progress, radius_m: float) -> np.ndarray:
    """RowFeatureSpec builder: `bat.graph.scene_measures` of every row of the index's track table."""
    return graph.scene_measures(tracks.recording, tracks.frame, tracks.pos, radius_m, progress)


def polar_log_density(out: NetOutput, target: Tensor) -> Tensor:
    """log p(x, y) (B, K, T) of the polar Gaussians in out.extras at Cartesian targets (B, T, 2), m^-2:
    log N((r, theta) | polar) - log r, r floored at RHO_FLOOR_M (as `benchmark.scoring` scores it)."""
    x, y = target[..., 0], target[..., 1]
    r = torch.hypot(x, y)
    polar_target = torch.stack([r, torch.atan2(y, x)], -1)[:, None]
    log_n = bivariate_log_density(out.extras["polar_mu"], out.extras["polar_sigma"], out.extras["polar_rho"],
                                  polar_target)
    return log_n - torch.log(r.clamp(min=RHO_FLOOR_M))[:, None]


def bat_nll(out: NetOutput, inputs: TensorBatch) -> Tensor:
    """Mean NLL per unmasked step of the true-maneuver mode: exact polar density when the output is
    polar, else the Cartesian Gaussian (`benchmark.training.masked_nll`)."""
    if "polar_mu" not in out.extras:
        return masked_nll(out, inputs)
    log_n = polar_log_density(out, inputs.fut)
    mode = true_mode_index(out, inputs)
    if mode is None:
        log_p = torch.logsumexp(out.log_probs[:, :, None] + log_n, dim=1)
    else:
        log_p = log_n[torch.arange(len(log_n), device=log_n.device), mode]
    return masked_mean(-log_p, inputs.fut_mask)


def masked_rmse(out: NetOutput, inputs: TensorBatch) -> Tensor:
    """sqrt of `masked_mse` (metres); the 1e-12 m^2 floor keeps the gradient finite at 0."""
    return torch.sqrt(masked_mse(out, inputs).clamp(min=1e-12))


class BAT(TorchPredictor):
    """BAT, model E: behaviour-, interaction-, priority- and position-aware modules, polar frame."""

    name = "bat"
    in_default_run = True
    description = "BAT (Liao et al. 2024), implemented from the paper: model E, all modules, polar frame"
    version = NETWORK_VERSION
    option_defaults = {"radius_ft": 25.0, "graph": "scene", "output_frame": "polar", "neighbour_behaviour": True,
                       "loss": "nll+rmse", **_SIZE_DEFAULTS}
    option_specs = {
        "radius_ft": Option(float, low=0, help="behaviour-graph distance threshold in feet (paper 25; Fig. 2: 0, "
                            "25, 50)"),
        **{name: Option(int, low=1, help="layer size (bat.model.BATConfig)") for name in _SIZE_DEFAULTS},
        "graph": Option(str, choices=GRAPH_RULES, help="scene: every vehicle of the frame (the paper); grid: the "
                        "ego's grid neighbours (first implementation)"),
        "output_frame": Option(str, choices=OUTPUT_FRAMES, help="Gaussians over (rho, theta) (the paper) or (x, y)"),
        "neighbour_behaviour": Option(bool, help="the neighbours' behaviour features enter their encodings"),
        "loss": Option(str, choices=LOSSES, help="training loss: NLL plus RMSE (the paper) or plus MSE"),
        **{alias: Option(bool, help="alias of neighbour_behaviour") for alias in OPTION_ALIASES}}
    # small layers for the registry-driven contract check (benchmark.testing.check_predictor)
    tiny_options = {**TorchPredictor.tiny_options, "position_embedding": "8", "behaviour_embedding": "4",
                    "behaviour_hidden": "6", "interaction_hidden": "10", "position_hidden": "12",
                    "priority_hidden": "14", "fusion_size": "16", "decoder_hidden": "16"}
    # which modules exist; the ablation subclasses change these
    coordinates = "polar"
    output_frame = "polar"
    use_behaviour = True
    use_interaction = True
    use_priority = True

    def __init__(self, context: FitContext):
        options = dict(context.options)
        for old, new in OPTION_ALIASES.items():
            if old in options:
                options.setdefault(new, options.pop(old))
        if options != context.options:
            context = dataclasses.replace(context, options=options)
        super().__init__(context)
        self._check_choices()

    def _check_choices(self):
        for key, valid in (("graph", GRAPH_RULES), ("output_frame", OUTPUT_FRAMES), ("loss", LOSSES)):
            if self.option(key) not in valid:
                raise BenchError(f"model '{self.name}': {key}={self.option(key)!r}; valid: {', '.join(valid)}")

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
        output_frame = "cartesian" if self.coordinates == "cartesian" else self.option("output_frame")
        return BATConfig(
            num_lat=protocol.num_lat, num_lon=protocol.num_lon, fut_len=protocol.fut_len,
            coordinates=self.coordinates, output_frame=output_frame, graph_rule=self.option("graph"),
            neighbour_behaviour=self.option("neighbour_behaviour"), use_behaviour=self.use_behaviour,
            use_interaction=self.use_interaction, use_priority=self.use_priority,
            radius_m=self.radius_m(), dt=protocol.dt, **sizes)

    def build_network(self) -> BATNetwork:
        return BATNetwork(self.config())

    def row_feature_specs(self) -> list[RowFeatureSpec]:
        """The scene graph's per-frame measures of every row (graph rule "scene" with behaviour)."""
        if not self.use_behaviour or self.option("graph") != "scene":
            return []
        radius = self.radius_m()
        return [RowFeatureSpec(ROW_FEATURES, graph.SCENE_MEASURES_VERSION, {"radius_m": round(radius, 9)},
                               len(graph.MEASURES), functools.partial(build_scene_measures, radius_m=radius))]

    def hyperparameters(self) -> dict:
        published = self.context.profile in ("paper", "converge")
        return dict(PAPER_HYPERPARAMETERS if published else QUICK_HYPERPARAMETERS)

    def loss_terms(self, out: NetOutput, inputs: TensorBatch) -> dict:
        """The weighted terms of the training loss ('nll' phase), by name; the loss is their sum."""
        error = masked_rmse(out, inputs) if self.option("loss") == "nll+rmse" else masked_mse(out, inputs)
        return {"nll": bat_nll(out, inputs), self.option("loss").split("+")[1]: error,
                "cross_entropy": maneuver_cross_entropy(out, inputs)}

    def loss(self, out: NetOutput, inputs: TensorBatch, phase: str) -> Tensor:
        """The paper's loss: NLL + RMSE of the true-maneuver mode + lateral/longitudinal CE (P4)."""
        if phase == "mse":
            return masked_mse(out, inputs)
        return sum(self.loss_terms(out, inputs).values())

    @torch.no_grad()
    def behaviour_vectors(self, batch: Batch) -> np.ndarray:
        """(B, behaviour_hidden) float32: the behaviour LSTM's final state for each sample of `batch`.

        The learned behaviour vector (model docstring, reading 2), from the trained network's
        behaviour-aware module; the batch needs its row features as `predict` does. BenchError
        before fit / load, or for a variant without the behaviour module (bat-nobehavior).
        """
        if self.network is None:
            raise BenchError(f"model '{self.name}' has no trained network: fit or load it first")
        if self.network.behaviour is None:
            raise BenchError(f"model '{self.name}' has no behaviour-aware module, so no behaviour vectors")
        self.network.eval()
        vectors = self.network.behaviour_vector(TensorBatch.from_batch(batch, self.device))
        return vectors.cpu().numpy().astype(np.float32)


class BATCartesian(BAT):
    """Ablation A: Cartesian (x, y) instead of (rho, theta) in every position-encoding layer and in
    the decoder's Gaussians."""

    name = "bat-cartesian"
    in_default_run = False
    description = "BAT ablation A: Cartesian instead of polar coordinates"
    coordinates = "cartesian"


class BATNoBehaviour(BAT):
    """Ablation B: no behaviour-aware module (no graph features, no behaviour LSTM)."""

    name = "bat-nobehavior"
    in_default_run = False
    description = "BAT ablation B: without the behaviour-aware module"
    use_behaviour = False


BATNoBehavior = BATNoBehaviour   # the first spelling, kept as an alias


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


VARIANTS = (BAT, BATCartesian, BATNoBehaviour, BATNoInteraction, BATNoPriority)
