"""The BAT network (Liao et al., AAAI 2024) as the paper describes it, with switchable modules.

Inputs are the tensors of one batch (see `BATNetwork.forward`); positions are metres relative to
the ego at the prediction time t (x lateral, grows to the right; y longitudinal, driving direction).

Module map (paper -> attribute of `BATNetwork`; `None` when an ablation removes it):
- behaviour-aware   `behaviour`   graph features of the ego per frame -> embedding -> LSTM 32
- interaction-aware `interaction` one LSTM 64 shared by the ego's and every neighbour's history,
                                  fed through a position-encoding layer
- priority-aware    `priority`    attention weights of the ego over its neighbours, then an MLP
                                  and max-pooling over the neighbours
- position-aware    `position`    the ego's own history -> position encoding -> LSTM 64
- decoder           `decoder`     fusion -> maneuver softmax heads -> per-mode MLP -> LSTM 128 ->
                                  bivariate Gaussian per future step

Readings chosen where the paper is ambiguous (each one is tested in tests/test_bat_model.py):
1. Polar frame: rho = |p|, theta = atan2(y, x) of the position p = (x, y) relative to the ego at t,
   i.e. the mathematical angle in the road frame: 0 = straight to the right, pi/2 = straight
   ahead, -pi/2 = straight behind. The ego's own history (behind it) then stays far from the
   +-pi wrap-around, which falls on the ego's left at dy = 0. theta(0, 0) = 0 (atan2 convention).
2. Behaviour vector: the behaviour LSTM reads the EGO's 9 graph features per frame (the
   centralities of node 0 already depend on every neighbour through the graph); the final
   hidden state is the behaviour vector.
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
5. Ablations: A (`coordinates="cartesian"`) feeds (x, y) instead of (rho, theta) to every
   position-encoding layer; B removes `behaviour`; C removes `interaction` and with it
   `priority`, which has nothing to attend over without neighbour encodings; D removes
   `priority` and max-pools the raw neighbour encodings instead (no attention, no MLP).
6. Units: the layers work in lengths of `length_unit_m` (10 m): encoder inputs (rho or x, y)
   are divided by it, and the decoder's means and standard deviations multiplied by it. The
   paper does not say; with raw metres (futures reach 150 m) an LSTM-bounded output layer
   needs weights of O(100) and Adam at lr 1e-3 takes tens of thousands of steps to get there.
   Angles stay in radians and the graph works in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor, nn

from bat import graph
from benchmark.training import NetOutput, TensorBatch

NUM_BEHAVIOUR_FEATURES = 9      # degree, closeness, eigenvector, BLE x3, BIE x3 (bat.graph)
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
    coordinates: str = "polar"          # polar | cartesian (ablation A)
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
        if self.coordinates not in ("polar", "cartesian"):
            raise ValueError(f"coordinates must be 'polar' or 'cartesian', got {self.coordinates!r}")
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


def to_polar(xy: Tensor) -> Tensor:
    """(..., 2) Cartesian (x lateral, y longitudinal) metres -> (..., 2) (rho metres, theta rad)."""
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([torch.hypot(x, y), torch.atan2(y, x)], -1)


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


def last_hidden(lstm: nn.LSTM, seq: Tensor) -> Tensor:
    """Final hidden state (S, hidden) of `lstm` over a batch-first sequence (S, H, in)."""
    _, (h_n, _) = lstm(seq)
    return h_n[-1]


class GraphFeatures(nn.Module):
    """The dynamic geometric graph's behaviour features of the ego, per history frame.

    Not trainable: `bat.graph.behaviour_features` on numpy, nodes = the ego (node 0) and its G
    grid neighbours (`bat.graph.batch_nodes`). Of the (B, H, 1+G, 9) features only the ego's row
    is kept (reading 2 of the module docstring).
    hist (B, H, 2), nbrs (B, G, H, 2), nbr_mask (B, G) -> (B, H, 9) float32 on hist's device.
    """

    def __init__(self, radius_m: float, dt: float):
        super().__init__()
        self.radius_m, self.dt = float(radius_m), float(dt)

    def forward(self, hist: Tensor, nbrs: Tensor, nbr_mask: Tensor) -> Tensor:
        pos, present = graph.batch_nodes(*(t.detach().cpu().numpy() for t in (hist, nbrs, nbr_mask)))
        features = graph.behaviour_features(pos, present, self.radius_m, self.dt)
        return torch.from_numpy(np.ascontiguousarray(features[:, :, 0])).to(hist.device)

    def extra_repr(self) -> str:
        return f"radius_m={self.radius_m:.4f}, dt={self.dt}"


class BehaviourModule(nn.Module):
    """Ego graph features per frame (B, H, 9) -> embedding -> LSTM -> behaviour vector (B, hidden).

    The features are non-negative and span several decades (the accumulated degree reaches
    hundreds, second derivatives at dt = 0.2 s thousands), so the embedding reads log1p of them.
    """

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.embed = nn.Linear(NUM_BEHAVIOUR_FEATURES, cfg.behaviour_embedding)
        self.act = nn.LeakyReLU(0.1)
        self.lstm = nn.LSTM(cfg.behaviour_embedding, cfg.behaviour_hidden, batch_first=True)

    def forward(self, features: Tensor) -> Tensor:
        return last_hidden(self.lstm, self.act(self.embed(torch.log1p(features))))


class InteractionModule(nn.Module):
    """One LSTM shared by every vehicle.

    histories (B, N, H, 2), present (B, N) bool -> encodings (B, N, hidden), 0 where absent.
    Only present vehicles go through the LSTM (most grid cells are empty).
    """

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.encode_position = PositionEncoding(cfg.coordinates, cfg.position_embedding, cfg.length_unit_m)
        self.lstm = nn.LSTM(cfg.position_embedding, cfg.interaction_hidden, batch_first=True)

    def forward(self, histories: Tensor, present: Tensor) -> Tensor:
        B, N = present.shape
        encoded = last_hidden(self.lstm, self.encode_position(histories[present]))      # (P, hidden)
        out = encoded.new_zeros(B, N, encoded.shape[-1])
        out[present] = encoded
        return out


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
        scores = (self.key(neighbours) @ self.query(ego).unsqueeze(-1)).squeeze(-1)   # (B, G)
        scores = scores / neighbours.shape[-1] ** 0.5
        # a row without any neighbour would be softmax(all -inf) = NaN: give it 0 scores, then
        # the multiplication by `present` leaves all-zero weights there
        scores = scores.masked_fill(~present, float("-inf")).where(present.any(1, keepdim=True), 0.0)
        weights = torch.softmax(scores, -1) * present
        features = self.mlp(weights.unsqueeze(-1) * self.value(neighbours))
        return masked_max(features, present), weights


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

    Returns lat_logits (B, L), lon_logits (B, M) and raw (B, K, T, 5) = (mu_x, mu_y, log sigma_x,
    log sigma_y, pre-tanh rho), mode k = lat * M + lon.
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

    def forward(self, fused: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        B, K, T = fused.shape[0], self.cfg.num_modes, self.cfg.fut_len
        onehots = self.mode_onehots.unsqueeze(0).expand(B, K, -1)
        per_mode = torch.cat([fused.unsqueeze(1).expand(B, K, -1), onehots], -1)     # (B, K, F+L+M)
        step_input = self.mlp(per_mode).reshape(B * K, 1, -1).expand(B * K, T, -1)
        hidden, _ = self.lstm(step_input)
        raw = self.out(hidden).reshape(B, K, T, 5)
        return self.lat_head(fused), self.lon_head(fused), raw


class BATNetwork(nn.Module):
    """The whole BAT network; which modules exist follows `BATConfig` (see the module docstring).

    forward(inputs) takes a `benchmark.training.TensorBatch`:
      hist (B, H, 2) ego history, metres relative to the ego at t
      nbrs (B, G, H, 2) neighbour histories, same frame; nbr_mask (B, G) bool
    and returns a `benchmark.training.NetOutput`. The graph features are computed inside
    (`graph_features`, not trainable), so every trainer path (fit, validation, predict) gets them.
    """

    def __init__(self, cfg: BATConfig):
        super().__init__()
        self.cfg = cfg
        self.graph_features = GraphFeatures(cfg.radius_m, cfg.dt) if cfg.use_behaviour else None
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

    def encode(self, inputs: TensorBatch) -> tuple[Tensor, Tensor | None]:
        """Fused context (B, fusion_size) and the attention weights (B, G) or None."""
        parts, attention = [self.position(inputs.hist)], None
        if self.behaviour is not None:
            features = self.graph_features(inputs.hist, inputs.nbrs, inputs.nbr_mask)
            parts.append(self.behaviour(features))
        if self.interaction is not None:
            present = inputs.nbr_mask
            vehicles = torch.cat([inputs.hist.unsqueeze(1), inputs.nbrs], 1)      # (B, 1+G, H, 2)
            with_ego = torch.cat([torch.ones_like(present[:, :1]), present], 1)
            encodings = self.interaction(vehicles, with_ego)
            ego, neighbours = encodings[:, 0], encodings[:, 1:]
            if self.priority is not None:
                pooled, attention = self.priority(ego, neighbours, present)
            else:
                pooled = masked_max(neighbours, present)
            parts.append(pooled)
        return self.fusion(torch.cat(parts, -1)), attention

    def forward_parts(self, inputs: TensorBatch) -> dict:
        """All outputs as a dict of tensors (the NetOutput fields; sigma are std devs, metres)."""
        fused, attention = self.encode(inputs)
        lat_logits, lon_logits, raw = self.decoder(fused)
        log_probs = (torch.log_softmax(lat_logits, -1).unsqueeze(-1)
                     + torch.log_softmax(lon_logits, -1).unsqueeze(-2)).flatten(1)      # (B, L*M)
        unit = self.cfg.length_unit_m
        return {
            "mu": unit * raw[..., :2],
            "sigma": unit * torch.exp(raw[..., 2:4].clamp(-9.0, 5.0)),
            "rho": RHO_BOUND * torch.tanh(raw[..., 4]),
            "log_probs": log_probs,
            "lat_logits": lat_logits,
            "lon_logits": lon_logits,
            "mode_maneuvers": self.mode_maneuvers,
            "extras": {} if attention is None else {"attention": attention},
        }

    def forward(self, inputs: TensorBatch) -> NetOutput:
        return NetOutput(**self.forward_parts(inputs))
