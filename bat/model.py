"""The BAT network (Liao et al., AAAI 2024) as the paper describes it, with switchable modules.

Inputs are the tensors of one batch (see `BATNetwork.forward`); positions are metres relative to
the ego at the prediction time t (x lateral, grows to the right; y longitudinal, driving direction).

Module map (paper -> attribute of `BATNetwork`; `None` when an ablation removes it):
- behaviour-aware   `behaviour`   graph features of the ego per frame -> embedding -> LSTM 32
- interaction-aware `interaction` one LSTM 64 shared by the ego's and every neighbour's history,
                                  fed through a position-encoding layer and (item 3) the vehicle's
                                  own behaviour features
- priority-aware    `priority`    attention weights of the ego over its neighbours, then an MLP
                                  and max-pooling over the neighbours
- position-aware    `position`    the ego's own history -> position encoding -> LSTM 64
- decoder           `decoder`     fusion -> maneuver softmax heads -> per-mode MLP -> LSTM 128 ->
                                  bivariate Gaussian per future step, in polar coordinates

What is the paper's and what is a reading. The paper's, each pinned by a test in
tests/test_bat_model.py and switchable to the first implementation (the `BATConfig` field and
model option in brackets, first value the paper's):
- P1 outputs in polar coordinates [output_frame = polar | cartesian]: the decoder gives a
  Gaussian over (rho, theta) per step (the equations after eq. 4 write inputs and outputs so). Its
  mean converts directly to the Cartesian point forecast; the NLL is exact, p(x, y) =
  p(rho, theta) / rho (`benchmark.scoring.polar_mixture_nll`, the Prediction carries the polar
  Gaussian). "cartesian" = the first implementation's (x, y) Gaussians.
- P2 the behaviour graph G^t holds every vehicle V^t of the scene at each history frame within
  the distance threshold [graph_rule, option graph = scene | grid]: the per-frame measures of every track-table
  row are built once per dataset and cached with the index (`bat.graph.scene_measures`,
  `benchmark.contracts.RowFeatureSpec`). "grid" = the first implementation's graph of the ego and
  its <= 39 same-split grid neighbours with full history, computed in every batch.
- P3 the surrounding agents' behaviour [neighbour_behaviour = true | false]: every vehicle's 9
  features enter its own interaction encoding (see reading 7). "false" = only the ego's are used.
- P4 (loss, in bat.predictor) and P5 (maneuver classes, the protocol) are stated there.

Readings chosen where the paper is ambiguous (each one is tested in tests/test_bat_model.py):
1. Polar frame: rho = |p|, theta = atan2(y, x) of the position p = (x, y) relative to the ego at t,
   i.e. the mathematical angle in the road frame: 0 = straight to the right, pi/2 = straight
   ahead, -pi/2 = straight behind. The ego's own history (behind it) and its futures (ahead) then
   stay far from the +-pi cut, which falls on the ego's left at dy = 0. theta(0, 0) = 0 (atan2).
   Output means: rho = unit * softplus(.) > 0, theta = pi/2 + 0.1 * (.) (a fresh network predicts
   "ahead"; like the 10 m length unit, the 0.1 rad angle unit keeps the output layer's weights of
   O(1): at 100 m, 0.01 rad is 1 m laterally, and with 1 rad units the 64-sample overfit test ends
   twice as far from its targets), sigma_rho = unit * exp(.), sigma_theta = exp(.) radians,
   correlation tanh(.).
   The Prediction's Cartesian sigma / rho are the linearised spread J S J^T at the mean (plots
   only; the NLL is scored from the polar Gaussian).
2. Behaviour vector: the behaviour LSTM reads the EGO's 9 graph features per frame (the
   centralities of node 0 already depend on every neighbour through the graph); the final
   hidden state is the behaviour vector (`BATNetwork.behaviour_vector`).
3. Priority: the ego's interaction encoding is the query, each present neighbour's encoding the
   key; the softmax over present neighbours gives the attention weights alpha (B, G), returned
   in `NetOutput.extras["attention"]`. Each neighbour's value is scaled by its weight, passed
   through the MLP, and max-pooled over present neighbours. A sample without neighbours gets a
   zero priority vector and all-zero weights.
4. "Softmax behaviour embedding": the fused context goes through the lateral and longitudinal
   softmax heads (the predicted maneuver, i.e. the behaviour the decoder conditions on); each
   mode's decoder input is the fused context concatenated with the one-hot (lat, lon) of that
   mode, then an MLP, repeated over the T future steps into the LSTM 128. The mixture weight of
   mode (l, m) is P(lat = l) * P(lon = m), from the predicted probabilities only.
   In training mode, with the batch's maneuver labels, only the true maneuver's mode is decoded
   (K = 1, as CS-LSTM(M) and the reference implementations train): the loss (P4) reads that mode
   alone, so decoding the other modes changed nothing but the time a step takes. The loss has
   the same value either way (pinned by a test); only the rounding of the weight gradients, summed
   over fewer rows, differs.
5. Ablations: A (`coordinates="cartesian"`) feeds (x, y) instead of (rho, theta) to every
   position-encoding layer and decodes Cartesian Gaussians (the paper's model A is "Cartesian
   coordinates"); B removes `behaviour` (and the behaviour inputs of the interaction encodings);
   C removes `interaction` and with it `priority`, which has nothing to attend over without
   neighbour encodings; D removes `priority` and max-pools the raw neighbour encodings instead.
6. Units: the layers work in lengths of `length_unit_m` (10 m): encoder inputs (rho or x, y)
   are divided by it, and the decoder's lengths multiplied by it. The paper does not say; with
   raw metres (futures reach 150 m) an LSTM-bounded output layer needs weights of O(100) and
   Adam at lr 1e-3 takes tens of thousands of steps to get there. Angles stay in radians.
7. Scene graph: the accumulated degree (eq. 11) and the derivatives (BLE, BIE) are taken over each
   sample's own history window from the cached per-frame measures (`window_features`), exactly as
   the grid rule takes them; a neighbour's features are those of its own track-table rows, so
   neighbours have the same 9 features as the ego. Each vehicle's interaction LSTM reads, per
   frame, its position encoding concatenated with an embedding of log1p(its 9 features).
   A batch that carries no cached features (one not gathered by the runner, e.g. a synthetic
   test batch) falls back to the grid graph of its own vehicles, with a warning.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from bat import graph
from benchmark.errors import BenchError
from benchmark.training import NetOutput, TensorBatch

# Bump whenever the network, its inputs or its training change what a trained BAT predicts, so that
# stored results and checkpoints of an older BAT are not reused (part of every BAT run's key).
# 1: first implementation; 2: the paper's polar outputs, scene graph, neighbours' behaviour, NLL + RMSE;
# 3: training decodes only the true maneuver's mode (same loss, other gradient rounding).
# Changes of float32 rounding alone in predictions do not bump it: the no-gradient decoder recurrence,
# `constant_input_lstm`, moved the point forecasts of 580,253 test samples by at most 4.6e-5 m (converge
# BAT seed 2, first form) and 3.1e-5 m (converge ablations C and D, current form), and the rescored
# tables render identically. Its recurrent products in oneDNN (`gate_product`) and the attention's
# present-only projections left the 580,253 test forecasts of the three converge BATs trained on an
# AMD EPYC unchanged bit for bit there, and so did the doubled cell, the interaction LSTM in slices,
# the present rows by index_select and the input projection in oneDNN (`input_projection`).
NETWORK_VERSION = "3"
NUM_BEHAVIOUR_FEATURES = 9      # degree, closeness, eigenvector, BLE x3, BIE x3 (bat.graph)
NUM_MEASURES = len(graph.MEASURES)
GRAPH_RULES = ("scene", "grid")
OUTPUT_FRAMES = ("polar", "cartesian")
# oneDNN's LSTM projects the input of every step at once: 16 steps x 4 x 64 floats = 16 KiB per
# vehicle, 26 MB for a prediction batch's 1,600 vehicles. Slices of 512 keep that near the caches.
INTERACTION_ROWS_PER_CALL = 512
ROW_FEATURES = "bat.graph"      # name of the cached per-row scene measures in Batch.row_features
AHEAD = math.pi / 2             # theta of "straight ahead" (reading 1): the polar means' origin
ANGLE_SCALE = 0.1               # the decoder's angle output is in units of 0.1 rad (reading 1)
# BAT's own bound on |rho| (rho = RHO_BOUND * tanh): keeps 1 - rho^2 away from 0 in float32. It is
# tighter than benchmark.training.RHO_LIMIT (the shared head of the CS-LSTM family) and kept apart
# from it: BAT's trained outputs depend on it, so making them one value is a modelling change.
RHO_BOUND = 0.99


@dataclass(frozen=True)
class BATConfig:
    """Layer sizes (paper values by default) and which modules exist.

    num_lat x num_lon maneuver classes and fut_len future steps come from the protocol (no default).
    """

    num_lat: int
    num_lon: int
    fut_len: int
    coordinates: str = "polar"          # polar | cartesian (ablation A): the encoders' inputs
    output_frame: str = "polar"         # polar (P1) | cartesian (first implementation)
    graph_rule: str = "scene"           # scene (P2) | grid (first implementation)
    neighbour_behaviour: bool = True    # P3; False = only the ego's behaviour features are used
    use_behaviour: bool = True          # ablation B turns it off
    use_interaction: bool = True        # ablation C turns it off
    use_priority: bool = True           # ablation D turns it off
    radius_m: float = graph.DEFAULT_RADIUS_M    # graph distance threshold (paper: r = 25 ft)
    length_unit_m: float = 10.0         # internal length unit (see reading 6)
    dt: float = 0.2                     # seconds between history points (graph derivatives)
    position_embedding: int = 32        # position-encoding layer width
    behaviour_embedding: int = 16
    behaviour_hidden: int = 32          # paper: LSTM 32
    interaction_hidden: int = 64        # paper: LSTM 64
    position_hidden: int = 64           # paper: LSTM 64
    priority_hidden: int = 64
    fusion_size: int = 128
    decoder_hidden: int = 128           # paper: LSTM 128

    def __post_init__(self):
        for name, valid in (("coordinates", ("polar", "cartesian")), ("output_frame", OUTPUT_FRAMES),
                            ("graph_rule", GRAPH_RULES)):
            if getattr(self, name) not in valid:
                raise ValueError(f"{name} must be one of {', '.join(valid)}, got {getattr(self, name)!r}")
        if self.use_priority and not self.use_interaction:
            raise ValueError("the priority module attends over interaction encodings: it needs them")

    @classmethod
    def size_fields(cls) -> tuple:
        """Names of the integer layer sizes that model options may override."""
        skip = {"num_lat", "num_lon", "fut_len"}   # set by the protocol, not by options
        return tuple(f.name for f in fields(cls) if f.type in ("int", int) and f.name not in skip)

    @property
    def num_modes(self) -> int:
        return self.num_lat * self.num_lon

    @property
    def interaction_reads_behaviour(self) -> bool:
        return self.use_behaviour and self.use_interaction and self.neighbour_behaviour


def to_polar(xy: Tensor) -> Tensor:
    """(..., 2) Cartesian (x lateral, y longitudinal) metres -> (..., 2) (rho metres, theta rad)."""
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([torch.hypot(x, y), torch.atan2(y, x)], -1)


def window_features(measures: Tensor, present: Tensor, dt: float) -> Tensor:
    """The 9 behaviour features over a history window from per-frame measures.

    measures (B, N, H, 3) = (neighbour count, closeness, eigenvector) per vehicle and history point,
    present (B, N) bool -> (B, N, H, 9) float32: the count accumulated over the window (eq. 11),
    closeness, eigenvector, then |d/dt| and |d^2/dt^2| of the three with the stencils of
    `bat.graph.time_derivatives` (H >= 4); 0 for absent vehicles. The torch twin of the window part
    of `bat.graph.behaviour_features`.
    """
    m = measures.to(torch.float64)
    m = torch.cat([m[..., :1].cumsum(2), m[..., 1:]], -1)
    first = torch.empty_like(m)
    first[:, :, 1:-1] = (m[:, :, 2:] - m[:, :, :-2]) / (2 * dt)
    first[:, :, 0] = (-3 * m[:, :, 0] + 4 * m[:, :, 1] - m[:, :, 2]) / (2 * dt)
    first[:, :, -1] = (3 * m[:, :, -1] - 4 * m[:, :, -2] + m[:, :, -3]) / (2 * dt)
    second = torch.empty_like(m)
    second[:, :, 1:-1] = m[:, :, :-2] - 2 * m[:, :, 1:-1] + m[:, :, 2:]
    second[:, :, 0] = 2 * m[:, :, 0] - 5 * m[:, :, 1] + 4 * m[:, :, 2] - m[:, :, 3]
    second[:, :, -1] = 2 * m[:, :, -1] - 5 * m[:, :, -2] + 4 * m[:, :, -3] - m[:, :, -4]
    features = torch.cat([m, first.abs(), second.abs() / dt ** 2], -1)
    return (features * present[:, :, None, None]).to(torch.float32)


class PositionEncoding(nn.Module):
    """The position-encoding layer: polar (or Cartesian) coordinates -> an embedding.

    Input (..., 2) metres relative to the ego at t; output (..., width). `embed` reads
    (rho / unit, theta) or (x / unit, y / unit).
    """

    def __init__(self, coordinates: str, width: int, length_unit_m: float):
        super().__init__()
        self.coordinates = coordinates
        scale = [1.0 / length_unit_m, 1.0] if coordinates == "polar" else [1.0 / length_unit_m] * 2
        self.register_buffer("scale", torch.tensor(scale), persistent=False)
        self.embed = nn.Linear(2, width)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, xy: Tensor) -> Tensor:
        coords = to_polar(xy) if self.coordinates == "polar" else xy
        return self.act(self.embed(coords * self.scale))


def with_ego_mask(nbr_mask: Tensor) -> Tensor:
    """(B, 1+G) bool: the ego (always present) then the neighbour slots' mask (B, G)."""
    return torch.cat([torch.ones_like(nbr_mask[:, :1]), nbr_mask], 1)


def mask_rows(mask: Tensor) -> Tensor:
    """(P,) int64: the flat positions of the True entries of a (B, N) bool mask, row-major."""
    return mask.flatten().nonzero().squeeze(1)


def gather_rows(x: Tensor, rows: Tensor) -> Tensor:
    """x (B, N, ...) at the flat positions `rows` (P,) -> (P, ...): x[mask] for rows = mask_rows(mask),
    as one row copy (`index_select`) instead of boolean indexing's per-element gather."""
    return x.flatten(0, 1).index_select(0, rows)


def scatter_rows(values: Tensor, rows: Tensor, shape: tuple[int, int]) -> Tensor:
    """(B, N, ...) zeros with values (P, ...) at the flat positions `rows`: the inverse of `gather_rows`."""
    out = values.new_zeros(shape[0] * shape[1], *values.shape[1:])
    return out.index_copy(0, rows, values).view(*shape, *values.shape[1:])


def last_hidden(lstm: nn.LSTM, seq: Tensor, rows_per_call: int | None = None) -> Tensor:
    """Final hidden state (S, hidden) of `lstm` over a batch-first sequence (S, H, in).

    Without a gradient, sequences of more than `rows_per_call` rows go through in the fewest equal
    slices of at most that many (rows are independent: the same states, bit for bit with oneDNN's
    LSTM on the processor measured, to rounding where another batch size takes another kernel).
    """
    if rows_per_call is None or len(seq) <= rows_per_call or torch.is_grad_enabled():
        _, (h_n, _) = lstm(seq)
        return h_n[-1]
    return torch.cat([last_hidden(lstm, rows) for rows in seq.tensor_split(-(-len(seq) // rows_per_call))])


class GraphFeatures(nn.Module):
    """The dynamic geometric graph's behaviour features of the ego and its neighbour slots.

    Not trainable. inputs (TensorBatch) -> (B, 1+G, H, 9) float32 on the batch's device, vehicle 0 =
    the ego. Graph rule "scene" (P2): `window_features` of the cached per-row scene measures
    `inputs.row_features["bat.graph"]` (B, 1+G, H, 3). Graph rule "grid" (first implementation):
    `bat.graph.behaviour_features` on numpy over the batch's own nodes, the ego and its G grid
    neighbours (`bat.graph.batch_nodes`), in every batch.
    """

    def __init__(self, rule: str, radius_m: float, dt: float):
        super().__init__()
        self.rule, self.radius_m, self.dt = rule, float(radius_m), float(dt)
        self.warned = False

    def forward(self, inputs: TensorBatch) -> Tensor:
        measures = self._scene_measures(inputs)
        if measures is not None:
            return window_features(measures, with_ego_mask(inputs.nbr_mask), self.dt)
        return self._grid_features(inputs)

    def of_vehicles(self, inputs: TensorBatch, vehicles: Tensor) -> Tensor:
        """The features (V, H, 9) of the vehicles selected by the mask `vehicles` (B, 1+G) bool, in
        row-major order of the mask: `forward(inputs)[vehicles]`, the same values. The scene rule
        takes the window features of the selected vehicles alone (most grid slots are empty)."""
        measures = self._scene_measures(inputs)
        if measures is None:
            return self._grid_features(inputs)[vehicles]
        selected = gather_rows(measures, mask_rows(vehicles)).unsqueeze(1)               # (V, 1, H, 3)
        return window_features(selected, torch.ones_like(selected[:, :, 0, 0], dtype=torch.bool), self.dt)[:, 0]

    def _scene_measures(self, inputs: TensorBatch) -> Tensor | None:
        return inputs.row_features.get(ROW_FEATURES) if self.rule == "scene" else None

    def _grid_features(self, inputs: TensorBatch) -> Tensor:
        if self.rule == "scene" and not self.warned:
            warnings.warn(f"BAT graph=scene: this batch carries no '{ROW_FEATURES}' row features (it was not "
                          "gathered by the runner); its graph is the ego and its grid neighbours", stacklevel=2)
            self.warned = True
        arrays = (t.detach().cpu().numpy() for t in (inputs.hist, inputs.nbrs, inputs.nbr_mask))
        pos, present = graph.batch_nodes(*arrays)
        features = graph.behaviour_features(pos, present, self.radius_m, self.dt)   # (B, H, 1+G, 9)
        return torch.from_numpy(np.ascontiguousarray(features.transpose(0, 2, 1, 3))).to(inputs.hist.device)

    def extra_repr(self) -> str:
        return f"rule={self.rule}, radius_m={self.radius_m:.4f}, dt={self.dt}"


class BehaviourEmbedding(nn.Module):
    """9 graph features per frame -> an embedding. The features are non-negative and span several
    decades (the accumulated degree reaches hundreds, second derivatives at dt = 0.2 s thousands),
    so the layer reads log1p of them."""

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.embed = nn.Linear(NUM_BEHAVIOUR_FEATURES, cfg.behaviour_embedding)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, features: Tensor) -> Tensor:
        return self.act(self.embed(torch.log1p(features)))


class BehaviourModule(nn.Module):
    """Ego graph features per frame (B, H, 9) -> embedding -> LSTM -> behaviour vector (B, hidden)."""

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.embed = BehaviourEmbedding(cfg)
        self.lstm = nn.LSTM(cfg.behaviour_embedding, cfg.behaviour_hidden, batch_first=True)

    def forward(self, features: Tensor) -> Tensor:
        return last_hidden(self.lstm, self.embed(features))


class InteractionModule(nn.Module):
    """One LSTM shared by every vehicle.

    histories (B, N, H, 2), present (B, N) bool, behaviour (P, H, 9) or None: the features of the
    P present vehicles in row-major order of `present` -> encodings (B, N, hidden), 0 where absent.
    With behaviour features (P3) each frame's LSTM input is the position encoding concatenated with
    the vehicle's behaviour embedding. Only present vehicles go through the LSTM (most grid cells
    are empty).
    """

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.encode_position = PositionEncoding(cfg.coordinates, cfg.position_embedding, cfg.length_unit_m)
        self.encode_behaviour = BehaviourEmbedding(cfg) if cfg.interaction_reads_behaviour else None
        width = cfg.position_embedding + (cfg.behaviour_embedding if self.encode_behaviour is not None else 0)
        self.lstm = nn.LSTM(width, cfg.interaction_hidden, batch_first=True)

    def forward(self, histories: Tensor, present: Tensor, behaviour: Tensor | None = None) -> Tensor:
        rows = mask_rows(present)
        steps = self.encode_position(gather_rows(histories, rows))                       # (P, H, E)
        if self.encode_behaviour is not None:
            steps = torch.cat([steps, self.encode_behaviour(behaviour)], -1)
        encoded = last_hidden(self.lstm, steps, INTERACTION_ROWS_PER_CALL)               # (P, hidden)
        return scatter_rows(encoded, rows, present.shape)


class PriorityModule(nn.Module):
    """Attention of the ego over its neighbours, then an MLP and max-pooling.

    ego (B, D), neighbours (B, G, D), present (B, G) bool -> (pooled (B, priority_hidden),
    weights (B, G): softmax over present neighbours, 0 elsewhere).
    """

    def __init__(self, cfg: BATConfig):
        super().__init__()
        d = cfg.interaction_hidden
        self.query, self.key, self.value = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(d, cfg.priority_hidden), nn.LeakyReLU(0.1),
                                 nn.Linear(cfg.priority_hidden, cfg.priority_hidden))

    def forward(self, ego: Tensor, neighbours: Tensor, present: Tensor) -> tuple[Tensor, Tensor]:
        slots = None if torch.is_grad_enabled() else (mask_rows(present), present.shape)
        keys = self._on_slots(self.key, neighbours, slots)
        scores = (keys @ self.query(ego).unsqueeze(-1)).squeeze(-1)                   # (B, G)
        scores = scores / neighbours.shape[-1] ** 0.5
        # a row without any neighbour would be softmax(all -inf) = NaN: give it 0 scores, then
        # the multiplication by `present` leaves all-zero weights there
        scores = scores.masked_fill(~present, float("-inf")).where(present.any(1, keepdim=True), 0.0)
        weights = torch.softmax(scores, -1) * present
        values = self._on_slots(self.value, neighbours, slots)
        features = self._on_slots(self.mlp, weights.unsqueeze(-1) * values, slots)
        return masked_max(features, present), weights

    @staticmethod
    def _on_slots(layer: nn.Module, x: Tensor, slots: tuple[Tensor, tuple[int, int]] | None) -> Tensor:
        """`layer` over the neighbour slots x (B, G, D) -> (B, G, D'). Most slots are empty and their
        outputs are never read, so without a gradient only the present slots are computed, `slots` =
        (their `mask_rows`, (B, G)): the same rows of the same products, zeros elsewhere. With one
        (`slots` None) every slot is, as the weight gradients sum over all of them."""
        if slots is None:
            return layer(x)
        rows, shape = slots
        return scatter_rows(layer(gather_rows(x, rows)), rows, shape)


def masked_max(features: Tensor, present: Tensor) -> Tensor:
    """Max over axis 1 of (B, G, D) among present entries (B, G); 0 where none is present."""
    pooled = features.masked_fill(~present.unsqueeze(-1), float("-inf")).amax(1)
    return torch.where(present.any(1, keepdim=True), pooled, torch.zeros_like(pooled))


class PositionModule(nn.Module):
    """The ego's own history (B, H, 2) -> position encoding -> LSTM -> (B, position_hidden)."""

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.encode_position = PositionEncoding(cfg.coordinates, cfg.position_embedding, cfg.length_unit_m)
        self.lstm = nn.LSTM(cfg.position_embedding, cfg.position_hidden, batch_first=True)

    def forward(self, hist: Tensor) -> Tensor:
        return last_hidden(self.lstm, self.encode_position(hist))


class ManeuverDecoder(nn.Module):
    """Fused context (B, F) -> maneuver logits and one bivariate Gaussian track per mode.

    Returns lat_logits (B, L), lon_logits (B, M) and raw (B, K, T, 5), mode k = lat * M + lon; the
    five raw outputs per step are read by `cartesian_gaussian` or `polar_gaussian`. With `modes`
    (B,) int, only mode modes[b] of sample b is decoded: raw is (B, 1, T, 5) (teacher forcing).
    Without autograd (prediction, validation losses) the LSTM runs as `constant_input_lstm`: the
    same forecast to float32 rounding, in about half the time.
    """

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.cfg = cfg
        self.lat_head = nn.Linear(cfg.fusion_size, cfg.num_lat)
        self.lon_head = nn.Linear(cfg.fusion_size, cfg.num_lon)
        self.mlp = nn.Sequential(nn.Linear(cfg.fusion_size + cfg.num_lat + cfg.num_lon, cfg.decoder_hidden),
                                 nn.LeakyReLU(0.1))
        self.lstm = nn.LSTM(cfg.decoder_hidden, cfg.decoder_hidden, batch_first=True)
        self.out = nn.Linear(cfg.decoder_hidden, 5)
        self.register_buffer("mode_onehots", self._mode_onehots(cfg.num_lat, cfg.num_lon), persistent=False)

    @staticmethod
    def _mode_onehots(num_lat: int, num_lon: int) -> Tensor:
        """(K, L + M): one-hot lateral class then one-hot longitudinal class of each mode."""
        eye_lat, eye_lon = torch.eye(num_lat), torch.eye(num_lon)
        return torch.cat([eye_lat.repeat_interleave(num_lon, 0), eye_lon.repeat(num_lat, 1)], 1)

    def forward(self, fused: Tensor, modes: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        B, T = fused.shape[0], self.cfg.fut_len
        if modes is None:
            K = self.cfg.num_modes
            onehots = self.mode_onehots.unsqueeze(0).expand(B, K, -1)
        else:
            K = 1
            onehots = self.mode_onehots[modes].unsqueeze(1)                            # (B, 1, L+M)
        per_mode = torch.cat([fused.unsqueeze(1).expand(B, K, -1), onehots], -1)     # (B, K, F+L+M)
        step_input = self.mlp(per_mode).reshape(B * K, -1)
        if torch.is_grad_enabled():
            hidden, _ = self.lstm(step_input.unsqueeze(1).expand(B * K, T, -1))
            raw = self.out(hidden)                                                   # (B K, T, 5)
        else:
            raw = self.out(constant_input_lstm(self.lstm, step_input, T)).transpose(0, 1)
        return self.lat_head(fused), self.lon_head(fused), raw.reshape(B, K, T, 5).contiguous()


def constant_input_lstm(lstm: nn.LSTM, step_input: Tensor, steps: int) -> Tensor:
    """Hidden states (steps, S, hidden), step-major, of a one-layer batch-first `lstm` fed the same
    input (S, in) at every step, from zero states: `lstm` over the repeated input, transposed, to
    float32 rounding.

    The decoder's input is one vector repeated over the future, so its projection W_ih x + b_ih +
    b_hh is taken once instead of once per step (half the LSTM's arithmetic at decoder_hidden = in =
    128), and the first step, from a zero state, needs no recurrent product. With tanh(x) =
    2 sigmoid(2x) - 1, one sigmoid over all four gates (the cell gate's weight rows doubled once)
    stands for torch's three sigmoids and a tanh, and a sigmoid for the cell's tanh: torch's CPU tanh
    costs about three sigmoids. Used where no gradient is taken.

    The steps share their cell, the cell's tanh and the output buffers, so the hidden states are not
    copied into the output at the end. The output is step-major so that each step writes, and the
    next step's product reads, one contiguous block (a strided sample-major view cost the product a
    copy and the write a strided pass, about 3 % of the recurrence). The cell is carried doubled,
    2c, so that its sigmoid is the cell's tanh; the tanh 2 s - 1 of a sigmoid s and the update
    2c f + 2 i tanh(g) are one `add` each (alpha = 2). Doubling is exact in binary floating point,
    so these are the bits of the separate operations (c f + i tanh(g), then 2c), in fewer passes
    over the rows. The sigmoids run on whole contiguous buffers only: on a strided view torch's CPU
    sigmoid can take its scalar path, whose last bit differs from the vectorised one. The input
    projection and the recurrent products go to oneDNN where it runs (`input_projection`,
    `gate_product`).
    """
    if (lstm.num_layers != 1 or lstm.bidirectional or lstm.proj_size or not lstm.batch_first
            or not lstm.bias):
        raise ValueError("constant_input_lstm takes a one-layer, unidirectional, batch-first LSTM with biases")
    size = lstm.hidden_size
    doubled = torch.ones(4 * size, dtype=step_input.dtype, device=step_input.device)
    doubled[2 * size:3 * size] = 2.0                     # torch's gate order: input, forget, cell, output
    onednn = onednn_products(step_input)
    bias = lstm.bias_ih_l0 + lstm.bias_hh_l0
    projected = input_projection(step_input, lstm.weight_ih_l0, bias, onednn).mul_(doubled)
    recurrent = lstm.weight_hh_l0 * doubled[:, None]                                   # (4 hidden, hidden)
    hidden = step_input.new_empty(steps, len(step_input), size)
    gates = projected.sigmoid()
    minus_one = step_input.new_full((), -1.0)
    twice_cell, tanh_cell = None, step_input.new_empty(len(step_input), size)
    for step in range(steps):
        if step:
            gates = gate_product(hidden[step - 1], projected, recurrent, gates, onednn).sigmoid_()
        in_gate, forget_gate, cell_gate, out_gate = gates.unsafe_chunk(4, 1)
        cell_input = in_gate.mul_(torch.add(minus_one, cell_gate, alpha=2.0, out=cell_gate))  # i tanh(g)
        if twice_cell is None:
            twice_cell = cell_input.mul(2.0)
        else:
            twice_cell.mul_(forget_gate).add_(cell_input, alpha=2.0)
        torch.add(minus_one, torch.sigmoid(twice_cell, out=tanh_cell), alpha=2.0, out=tanh_cell)
        torch.mul(out_gate, tanh_cell, out=hidden[step])                              # o tanh(c)
    return hidden


def onednn_products(x: Tensor) -> bool:
    """Whether `input_projection` and `gate_product` take oneDNN's matrix products for tensors like
    `x`: float32 on a CPU whose torch has oneDNN enabled (`torch.backends.mkldnn.flags(enabled=False)`
    turns it off)."""
    return (x.device.type == "cpu" and x.dtype == torch.float32 and torch.backends.mkldnn.is_available()
            and torch.backends.mkldnn.enabled and hasattr(torch.ops.mkldnn, "_linear_pointwise"))


def input_projection(x: Tensor, weight: Tensor, bias: Tensor, onednn: bool) -> Tensor:
    """bias + x weight^T (S, 4H), from x (S, in), weight (4H, in), bias (4H,): oneDNN's product where
    `onednn` (see `gate_product`), else torch.addmm's."""
    if onednn:
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")
    return torch.addmm(bias, x, weight.t())


def gate_product(previous: Tensor, projected: Tensor, weight: Tensor, gates: Tensor, onednn: bool) -> Tensor:
    """projected + previous weight^T (S, 4H), from previous (S, H), projected (S, 4H), weight (4H, H).

    torch's dense CPU product is MKL's, whose kernels on processors other than Intel's run at about
    half oneDNN's rate on the decoder's shape (an idle 2-core AMD EPYC, 768 x 128 by 128 x 512: 87
    against 183 GFLOP/s with one thread, 159 against 286 with two); the same sum, to float32
    rounding (bit for bit on that processor's BAT forecasts). With `onednn` the product is oneDNN's,
    in a new tensor (torch's operator for it has no output argument), else torch.addmm's in `gates`.
    """
    if onednn:
        return torch.ops.mkldnn._linear_pointwise.binary(previous, projected, weight, None, "add")
    return torch.addmm(projected, previous, weight.t(), out=gates)


def cartesian_gaussian(raw: Tensor, unit: float) -> tuple[Tensor, Tensor, Tensor]:
    """raw (..., 5) -> mu (..., 2) m, sigma (..., 2) m, rho (...): the first implementation's head."""
    return (unit * raw[..., :2], unit * torch.exp(raw[..., 2:4].clamp(-9.0, 5.0)),
            RHO_BOUND * torch.tanh(raw[..., 4]))


def polar_gaussian(raw: Tensor, unit: float) -> tuple[Tensor, Tensor, Tensor]:
    """raw (..., 5) -> a Gaussian over (rho, theta) (reading 1): mean (..., 2) (m, rad), sigma (..., 2)
    (m, rad), correlation (...)."""
    mean = torch.stack([unit * F.softplus(raw[..., 0]), AHEAD + ANGLE_SCALE * raw[..., 1]], -1)
    sigma = torch.stack([unit * torch.exp(raw[..., 2].clamp(-9.0, 5.0)), torch.exp(raw[..., 3].clamp(-12.0, 1.0))], -1)
    return mean, sigma, RHO_BOUND * torch.tanh(raw[..., 4])


def polar_to_cartesian(mean: Tensor, sigma: Tensor, corr: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A polar Gaussian's Cartesian point (rho cos theta, rho sin theta) and its linearised spread.

    Covariance J S J^T with J = d(x, y)/d(rho, theta) at the mean; returns mu (..., 2), sigma (..., 2)
    and the correlation (...), bounded by RHO_BOUND. Only the point is exact.
    """
    r, th = mean[..., 0], mean[..., 1]
    c, s = torch.cos(th), torch.sin(th)
    sr, st = sigma[..., 0], sigma[..., 1] * r.clamp(min=1e-3)           # angular spread in metres
    # J S J^T with J = [[c, -r s], [s, r c]] and S = [[sr^2, k sr st/r], [., st^2/r^2]] written out
    vxx = (c * sr) ** 2 + (s * st) ** 2 - 2 * corr * c * s * sr * st
    vyy = (s * sr) ** 2 + (c * st) ** 2 + 2 * corr * c * s * sr * st
    vxy = c * s * (sr ** 2 - st ** 2) + corr * sr * st * (c ** 2 - s ** 2)
    sx, sy = vxx.clamp(min=1e-12).sqrt(), vyy.clamp(min=1e-12).sqrt()
    rho = (vxy / (sx * sy)).clamp(-RHO_BOUND, RHO_BOUND)
    return torch.stack([r * c, r * s], -1), torch.stack([sx, sy], -1), rho


class BATNetwork(nn.Module):
    """The whole BAT network; which modules exist follows `BATConfig` (see the module docstring).

    forward(inputs) takes a `benchmark.training.TensorBatch`:
      hist (B, H, 2) ego history, metres relative to the ego at t
      nbrs (B, G, H, 2) neighbour histories, same frame; nbr_mask (B, G) bool
      row_features["bat.graph"] (B, 1+G, H, 3) the cached scene measures (graph rule "scene")
    and returns a `benchmark.training.NetOutput`; with polar outputs its extras hold the polar
    Gaussian (polar_mu, polar_sigma, polar_rho, see `benchmark.contracts.Prediction`). The graph
    features are taken inside (`graph_features`, not trainable), so every trainer path gets them.
    """

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.cfg = cfg
        self.graph_features = GraphFeatures(cfg.graph_rule, cfg.radius_m, cfg.dt) if cfg.use_behaviour else None
        self.behaviour = BehaviourModule(cfg) if cfg.use_behaviour else None
        self.interaction = InteractionModule(cfg) if cfg.use_interaction else None
        self.priority = PriorityModule(cfg) if cfg.use_priority else None
        self.position = PositionModule(cfg)
        self.fusion = nn.Sequential(nn.Linear(self._fusion_input_size(), cfg.fusion_size), nn.LeakyReLU(0.1))
        self.decoder = ManeuverDecoder(cfg)
        lat, lon = torch.meshgrid(torch.arange(cfg.num_lat), torch.arange(cfg.num_lon), indexing="ij")
        self.register_buffer("mode_maneuvers", torch.stack([lat.flatten(), lon.flatten()], 1),
                             persistent=False)

    def _fusion_input_size(self) -> int:
        cfg = self.cfg
        size = cfg.position_hidden
        size += cfg.behaviour_hidden if cfg.use_behaviour else 0
        if cfg.use_interaction:
            size += cfg.priority_hidden if cfg.use_priority else cfg.interaction_hidden
        return size

    def behaviour_vector(self, inputs: TensorBatch) -> Tensor:
        """(B, behaviour_hidden): the behaviour LSTM's final hidden state (reading 2)."""
        if self.behaviour is None:
            raise ValueError("this BAT has no behaviour-aware module (ablation B)")
        egos = torch.zeros_like(with_ego_mask(inputs.nbr_mask))
        egos[:, 0] = True
        return self.behaviour(self.graph_features.of_vehicles(inputs, egos))

    def encode(self, inputs: TensorBatch) -> tuple[Tensor, Tensor | None]:
        """Fused context (B, fusion_size) and the attention weights (B, G) or None."""
        parts, attention = [self.position(inputs.hist)], None
        with_ego = with_ego_mask(inputs.nbr_mask)                                        # (B, 1+G)
        if not self.cfg.interaction_reads_behaviour:
            if self.behaviour is not None:
                parts.append(self.behaviour_vector(inputs))
            behaviour = None
        else:
            # one feature pass serves both modules: the ego is the first present vehicle of each row
            behaviour = self.graph_features.of_vehicles(inputs, with_ego)                # (P, H, 9)
            per_row = with_ego.sum(1)
            parts.append(self.behaviour(behaviour[per_row.cumsum(0) - per_row]))
        if self.interaction is not None:
            present = inputs.nbr_mask
            vehicles = torch.cat([inputs.hist.unsqueeze(1), inputs.nbrs], 1)      # (B, 1+G, H, 2)
            encodings = self.interaction(vehicles, with_ego, behaviour)
            ego, neighbours = encodings[:, 0], encodings[:, 1:]
            if self.priority is not None:
                pooled, attention = self.priority(ego, neighbours, present)
            else:
                pooled = masked_max(neighbours, present)
            parts.append(pooled)
        return self.fusion(torch.cat(parts, -1)), attention

    def true_modes(self, inputs: TensorBatch) -> Tensor | None:
        """(B,) the true maneuver's mode lat * M + lon in training mode with labels, else None."""
        if not self.training or inputs.lat is None or inputs.lon is None:
            return None
        lat, lon = inputs.lat.to(torch.int64), inputs.lon.to(torch.int64)
        if bool(((lat < 0) | (lat >= self.cfg.num_lat) | (lon < 0) | (lon >= self.cfg.num_lon)).any()):
            raise BenchError(f"maneuver labels exceed BAT's {self.cfg.num_lat} lateral x {self.cfg.num_lon} "
                             "longitudinal classes (do the protocol's class counts match the model's?)")
        return lat * self.cfg.num_lon + lon

    def forward_parts(self, inputs: TensorBatch) -> dict:
        """All outputs as a dict of tensors (the NetOutput fields; sigma are std devs, metres).

        In training mode with labels, the true maneuver's mode only (K = 1, log_probs 0, no
        mode_maneuvers: the shared losses then score that single mode); else every mode."""
        fused, attention = self.encode(inputs)
        modes = self.true_modes(inputs)
        lat_logits, lon_logits, raw = self.decoder(fused, modes)
        if modes is None:
            log_probs = (torch.log_softmax(lat_logits, -1).unsqueeze(-1)
                         + torch.log_softmax(lon_logits, -1).unsqueeze(-2)).flatten(1)  # (B, L*M)
        else:
            log_probs = fused.new_zeros(len(fused), 1)
        unit = self.cfg.length_unit_m
        extras = {} if attention is None else {"attention": attention}
        if self.cfg.output_frame == "polar":
            polar = polar_gaussian(raw, unit)
            mu, sigma, rho = polar_to_cartesian(*polar)
            extras.update(zip(("polar_mu", "polar_sigma", "polar_rho"), polar, strict=True))
        else:
            mu, sigma, rho = cartesian_gaussian(raw, unit)
        return {
            "mu": mu, "sigma": sigma, "rho": rho,
            "log_probs": log_probs,
            "lat_logits": lat_logits,
            "lon_logits": lon_logits,
            "mode_maneuvers": self.mode_maneuvers if modes is None else None,
            "extras": extras,
        }

    def forward(self, inputs: TensorBatch) -> NetOutput:
        return NetOutput(**self.forward_parts(inputs))
