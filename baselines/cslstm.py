"""CS-LSTM and CS-LSTM(M): convolutional social pooling (Deo & Trivedi 2018).

An LSTM encodes the ego's and every neighbour's 16-point history (shared weights). Neighbour
states are placed on the social tensor (B, C, 13, 3) (cell along height, lane left/same/right
along width), reduced by a 3x3 convolution, a 3x1 convolution and a (2, 1) max-pool, and joined
to the ego's dynamics embedding. An LSTM decoder emits a bivariate Gaussian per future step.
CS-LSTM(M) adds lateral and longitudinal maneuver heads and decodes one mode per maneuver pair
(K = num_lat x num_lon, from the protocol), conditioned on the pair's one-hot codes; mode
probabilities are p(lat) p(lon). Training follows the reference: the NLL phase scores the mode
of the true maneuver (teacher forcing) and adds cross-entropy on both heads.

Published sizes: input embedding 32, encoder LSTM 64, dynamics embedding 32, decoder LSTM 128,
social convolutions 64 then 16; schedule: Adam, batch 128, 5 epochs MSE then 3 epochs NLL, clip 10.
Deviation: the reference applies binary cross-entropy to softmax outputs; here it is the
categorical cross-entropy of the logits.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from benchmark.errors import BenchError
from benchmark.options import Option
from benchmark.protocol import Protocol
from benchmark.training import QUICK_SCHEDULE, NetOutput, TensorBatch, TorchPredictor, gaussian_head

PUBLISHED_SIZES = {"input_embedding": 32, "encoder": 64, "dynamics_embedding": 32, "decoder": 128,
                   "soc_conv": 64, "conv_3x1": 16}
LEAK = 0.1  # LeakyReLU slope of the reference

PAPER_SCHEDULE = {"lr": 1e-3, "batch_size": 128, "pretrain_epochs": 5, "epochs": 8, "grad_clip": 10.0,
                  "scheduler": None, "max_train_batches": None, "max_val_batches": None}


def scaled_sizes(scale: float) -> dict:
    """PUBLISHED_SIZES times `scale` (at least 1 unit each)."""
    if scale <= 0:
        raise BenchError(f"hidden_scale must be > 0, got {scale}")
    return {k: max(1, round(v * scale)) for k, v in PUBLISHED_SIZES.items()}


class TrackEncoder(nn.Module):
    """Linear embedding + LeakyReLU + LSTM: tracks (N, H, 2) metres -> final hidden state (N, E)."""

    def __init__(self, embedding: int, hidden: int):
        super().__init__()
        self.embed = nn.Linear(2, embedding)
        self.lstm = nn.LSTM(embedding, hidden, batch_first=True)
        self.hidden = hidden

    def forward(self, tracks: Tensor) -> Tensor:
        _, (h, _) = self.lstm(F.leaky_relu(self.embed(tracks), LEAK))
        return h[-1]


def social_tensor(encoder: TrackEncoder, nbrs: Tensor, nbr_mask: Tensor, lanes: int, cells: int) -> Tensor:
    """Neighbour encodings on the grid: (B, E, cells, lanes), zeros in empty cells.

    nbrs (B, G, H, 2) with flat index g = lane * cells + cell; only cells in nbr_mask are encoded.
    """
    B, G = nbr_mask.shape
    states = nbrs.new_zeros(B, G, encoder.hidden)
    if bool(nbr_mask.any()):
        states[nbr_mask] = encoder(nbrs[nbr_mask])
    return states.view(B, lanes, cells, encoder.hidden).permute(0, 3, 2, 1)


class ConvSocialPooling(nn.Module):
    """3x3 conv, 3x1 conv (LeakyReLU after each), (2, 1) max-pool with padding (1, 0), flatten.

    (B, E, cells, lanes) -> (B, out_size); on the 13 x 3 grid out_size = conv_3x1 * 5.
    """

    def __init__(self, channels: int, sizes: dict, cells: int, lanes: int):
        super().__init__()
        if cells < 5 or lanes < 3:
            raise BenchError(f"convolutional social pooling needs a grid of at least 5 cells x 3 lanes, "
                             f"the protocol has {cells} x {lanes}")
        self.conv3x3 = nn.Conv2d(channels, sizes["soc_conv"], 3)
        self.conv3x1 = nn.Conv2d(sizes["soc_conv"], sizes["conv_3x1"], (3, 1))
        self.pool = nn.MaxPool2d((2, 1), padding=(1, 0))
        self.out_size = conv_pooling_size(sizes, cells, lanes)

    def forward(self, grid: Tensor) -> Tensor:
        x = F.leaky_relu(self.conv3x3(grid), LEAK)
        x = F.leaky_relu(self.conv3x1(x), LEAK)
        return self.pool(x).flatten(1)


def conv_pooling_size(sizes: dict, cells: int, lanes: int) -> int:
    """Width of ConvSocialPooling's output: conv_3x1 x ((cells - 4) // 2 + 1) x (lanes - 2)."""
    return sizes["conv_3x1"] * ((cells - 4) // 2 + 1) * (lanes - 2)


class FCSocialPooling(nn.Module):
    """Fully connected social pooling (the S-LSTM row): flatten the grid, Linear, LeakyReLU.

    (B, E, cells, lanes) -> (B, out_size); the network sets out_size to the conv pooling's
    width (80 on 13 x 3) so that both baselines hand the decoder a context of the same width.
    """

    def __init__(self, channels: int, cells: int, lanes: int, out_size: int):
        super().__init__()
        self.fc = nn.Linear(channels * cells * lanes, out_size)
        self.out_size = out_size

    def forward(self, grid: Tensor) -> Tensor:
        return F.leaky_relu(self.fc(grid.flatten(1)), LEAK)


class GaussianDecoder(nn.Module):
    """LSTM fed the same context at every step, then Linear to 5 raw outputs per step.

    context (N, D) -> raw (N, T, 5) (see benchmark.training.gaussian_head).
    """

    def __init__(self, in_size: int, hidden: int, steps: int):
        super().__init__()
        self.lstm = nn.LSTM(in_size, hidden, batch_first=True)
        self.out = nn.Linear(hidden, 5)
        self.steps = steps

    def forward(self, context: Tensor) -> Tensor:
        h, _ = self.lstm(context[:, None, :].expand(-1, self.steps, -1))
        return self.out(h)


def maneuver_modes(num_lat: int, num_lon: int) -> Tensor:
    """(K, 2) int64 (lat, lon) of each mode, K = num_lat * num_lon, mode k = lat * num_lon + lon."""
    lat, lon = torch.meshgrid(torch.arange(num_lat), torch.arange(num_lon), indexing="ij")
    return torch.stack([lat.reshape(-1), lon.reshape(-1)], 1)


class SocialEncoderDecoder(nn.Module):
    """The CS-LSTM / S-LSTM network: forward(inputs) -> NetOutput with K = 1 or num_lat*num_lon."""

    def __init__(self, protocol: Protocol, sizes: dict, pooling: str, maneuvers: bool, length_unit_m: float = 1.0):
        super().__init__()
        self.unit = float(length_unit_m)
        self.lanes, self.cells = protocol.grid_lanes, protocol.grid_cells
        if protocol.num_neighbours != self.lanes * self.cells:
            raise BenchError(f"social pooling needs a lane grid; the protocol has {protocol.num_neighbours}"
                             f" neighbours for {self.lanes} x {self.cells} cells")
        self.encoder = TrackEncoder(sizes["input_embedding"], sizes["encoder"])
        self.dynamics = nn.Linear(sizes["encoder"], sizes["dynamics_embedding"])
        if pooling == "conv":
            self.pooling = ConvSocialPooling(sizes["encoder"], sizes, self.cells, self.lanes)
        elif pooling == "fc":
            width = max(1, conv_pooling_size(sizes, self.cells, self.lanes))
            self.pooling = FCSocialPooling(sizes["encoder"], self.cells, self.lanes, width)
        else:
            raise ValueError(f"pooling must be 'conv' or 'fc', got {pooling!r}")
        context = self.pooling.out_size + sizes["dynamics_embedding"]
        self.maneuvers = maneuvers
        self.num_lat, self.num_lon = protocol.num_lat, protocol.num_lon
        if maneuvers:
            self.lat_head = nn.Linear(context, self.num_lat)
            self.lon_head = nn.Linear(context, self.num_lon)
            self.register_buffer("modes", maneuver_modes(self.num_lat, self.num_lon), persistent=False)
            context += self.num_lat + self.num_lon
        self.decoder = GaussianDecoder(context, sizes["decoder"], protocol.fut_len)

    def encode(self, inputs: TensorBatch) -> Tensor:
        """(B, D) context: pooled social features then the ego's dynamics embedding."""
        ego = F.leaky_relu(self.dynamics(self.encoder(inputs.hist)), LEAK)
        grid = social_tensor(self.encoder, inputs.nbrs, inputs.nbr_mask, self.lanes, self.cells)
        return torch.cat([self.pooling(grid), ego], 1)

    def forward(self, inputs: TensorBatch) -> NetOutput:
        """K = 1 without maneuvers. With maneuvers: in eval mode every maneuver mode (K = L * M);
        in training mode only the true maneuver's mode (K = 1, teacher forcing as in the
        reference), which the trainer's default loss scores exactly like that mode of eval mode.
        """
        scaled = inputs.replace(hist=inputs.hist / self.unit, nbrs=inputs.nbrs / self.unit)
        return self._in_metres(self._forward_scaled(scaled))

    def _in_metres(self, out: NetOutput) -> NetOutput:
        out.mu, out.sigma = out.mu * self.unit, out.sigma * self.unit
        return out

    def _forward_scaled(self, inputs: TensorBatch) -> NetOutput:
        context = self.encode(inputs)
        if not self.maneuvers:
            mu, sigma, rho = gaussian_head(self.decoder(context)[:, None])
            return NetOutput(mu, sigma, rho, log_probs=context.new_zeros(len(context), 1))
        lat_logits, lon_logits = self.lat_head(context), self.lon_head(context)
        if self.training:
            return self._decode_true_maneuver(context, lat_logits, lon_logits, inputs)
        return self._decode_all_maneuvers(context, lat_logits, lon_logits)

    def _maneuver_codes(self, lat: Tensor, lon: Tensor, dtype) -> Tensor:
        """One-hot (N, L + M) decoder codes of maneuver pairs lat, lon (N,)."""
        return torch.cat([F.one_hot(lat, self.num_lat), F.one_hot(lon, self.num_lon)], 1).to(dtype)

    def _decode_true_maneuver(self, context, lat_logits, lon_logits, inputs) -> NetOutput:
        if int(inputs.lat.max()) >= self.num_lat or int(inputs.lon.max()) >= self.num_lon:
            raise BenchError(f"maneuver labels exceed the protocol's {self.num_lat} lateral x "
                             f"{self.num_lon} longitudinal classes")
        codes = self._maneuver_codes(inputs.lat, inputs.lon, context.dtype)          # (B, L+M)
        mu, sigma, rho = gaussian_head(self.decoder(torch.cat([context, codes], 1))[:, None])
        return NetOutput(mu, sigma, rho, context.new_zeros(len(context), 1), lat_logits, lon_logits)

    def _decode_all_maneuvers(self, context, lat_logits, lon_logits) -> NetOutput:
        B, K = len(context), len(self.modes)
        codes = self._maneuver_codes(self.modes[:, 0], self.modes[:, 1], context.dtype)    # (K, L+M)
        per_mode = torch.cat([context[:, None].expand(-1, K, -1), codes[None].expand(B, -1, -1)], 2)
        raw = self.decoder(per_mode.reshape(B * K, -1))
        mu, sigma, rho = gaussian_head(raw.view(B, K, *raw.shape[1:]))
        log_probs = (F.log_softmax(lat_logits, 1)[:, self.modes[:, 0]]
                     + F.log_softmax(lon_logits, 1)[:, self.modes[:, 1]])
        return NetOutput(mu, sigma, rho, log_probs, lat_logits, lon_logits, mode_maneuvers=self.modes)


class SocialLSTMPredictor(TorchPredictor):
    """Shared predictor of the social-pooling LSTM baselines; subclasses pick pooling/maneuvers.

    Options: hidden_scale (float, default 1) multiplies every published layer size;
    length_unit_m (float, default 10) is the unit in which positions enter and leave the network.
    The reference feeds raw feet; a 10 m unit only rescales the first and last linear layers (the
    function class is the same) but conditions the decoder so that short CPU trainings converge:
    with raw metres the quick profile's decoder saturated at ~48 m for every later step.
    """

    option_defaults: ClassVar[dict] = {"hidden_scale": 1.0, "length_unit_m": 10.0}
    option_specs: ClassVar[dict] = {
        "hidden_scale": Option(float, low=0, above=True, help="factor on every published layer size"),
        "length_unit_m": Option(float, low=0, above=True, help="unit in which positions enter and leave the "
                                "network, metres")}
    tiny_options: ClassVar[dict] = dict(TorchPredictor.tiny_options, hidden_scale="0.25")
    pooling: str = "conv"
    maneuvers: bool = False

    def build_network(self) -> nn.Module:
        sizes = scaled_sizes(float(self.option("hidden_scale")))
        return SocialEncoderDecoder(self.context.protocol, sizes, self.pooling, self.maneuvers,
                                    float(self.option("length_unit_m")))

    def hyperparameters(self) -> dict:
        return dict(PAPER_SCHEDULE if self.context.profile in ("paper", "converge") else QUICK_SCHEDULE)


class CSLSTM(SocialLSTMPredictor):
    name = "cslstm"
    in_default_run = True
    description = "CS-LSTM: convolutional social pooling LSTM encoder-decoder, unimodal (Deo & Trivedi 2018)"
    pooling, maneuvers = "conv", False


class CSLSTMManeuver(SocialLSTMPredictor):
    name = "cslstm-m"
    in_default_run = True
    description = ("CS-LSTM(M): convolutional social pooling with maneuver-conditioned decoder, "
                   "one mode per lateral x longitudinal maneuver (Deo & Trivedi 2018)")
    pooling, maneuvers = "conv", True

