"""S-LSTM, CS-LSTM and CS-LSTM(M): overfitting, mode layout, the seed, the social grid layout,
maneuver modes from the protocol, and the throughput figures. The model contract (validated
output, determinism, save / load, gradients) is checked for every registered model by
benchmark.testing.check_predictor in test_registry_models.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from baselines.cslstm import (
    CSLSTM,
    PUBLISHED_SIZES,
    ConvSocialPooling,
    CSLSTMManeuver,
    maneuver_modes,
    social_tensor,
)
from baselines.slstm import SLSTM
from benchmark.contracts import ArraySampleSet, FitContext
from benchmark.errors import BenchError
from benchmark.perf_tools import neural_perf_figures
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch, synthetic_split
from benchmark.training import TensorBatch

pytestmark = pytest.mark.usefixtures("one_thread")

PROTOCOL = Protocol()
MODELS = (SLSTM, CSLSTM, CSLSTMManeuver)
SMALL = {"hidden_scale": 0.25, "epochs": 2, "pretrain_epochs": 1, "batch_size": 32}
TRAIN, VAL = synthetic_split(64, PROTOCOL, seed=1), synthetic_split(32, PROTOCOL, seed=2)
TEST_BATCH = synthetic_batch(12, PROTOCOL, seed=3)


def make(cls, protocol=PROTOCOL, seed=0, **options):
    return cls(FitContext(protocol, seed=seed, progress=False, options={**SMALL, **options}))


def traffic(n: int, seed: int) -> ArraySampleSet:
    """Synthetic samples at highway speeds (5..30 m/s): the networks see them in 10 m units."""
    return ArraySampleSet(synthetic_batch(n, PROTOCOL, seed=seed))


@pytest.mark.parametrize("cls", MODELS)
def test_overfits_64_samples(cls):
    data = traffic(64, seed=1)
    model = make(cls, hidden_scale=0.25, lr=1e-2, batch_size=64, epochs=75, pretrain_epochs=60)
    torch.manual_seed(model.context.seed)            # the initial network that fit() builds
    model.network = model.build_network()
    start = {phase: model.evaluate_loss(data, phase, 64) for phase in ("mse", "nll")}
    model.fit(data, data)
    end = {phase: model.evaluate_loss(data, phase, 64) for phase in ("mse", "nll")}
    assert end["mse"] < 0.3 * start["mse"], (start, end)
    assert end["nll"] < start["nll"] - 5.0, (start, end)       # nats per step


@pytest.mark.parametrize("cls", MODELS)
def test_prediction_satisfies_the_contract(cls):
    pred = make(cls).fit(TRAIN, VAL).predict(TEST_BATCH)
    K = PROTOCOL.num_lat * PROTOCOL.num_lon if cls is CSLSTMManeuver else 1
    assert pred.shape == (12, K, PROTOCOL.fut_len)
    if cls is CSLSTMManeuver:
        np.testing.assert_array_equal(pred.mode_maneuvers, [[a, b] for a in range(3) for b in range(2)])
        outer = pred.lat_probs[:, :, None] * pred.lon_probs[:, None, :]
        np.testing.assert_allclose(pred.probs, outer.reshape(12, -1), rtol=1e-5)
    else:
        assert pred.lat_probs is None and pred.mode_maneuvers is None


@pytest.mark.parametrize("cls", MODELS)
def test_a_samples_prediction_does_not_depend_on_its_batch(cls):
    """The runner scores in batches of EVAL_BATCH: predicting 12 samples at once or in batches of
    5 and 7 gives the same bits (so the batch size is a speed choice, not a numerical one)."""
    model = make(cls).fit(TRAIN, VAL)
    whole = model.predict(TEST_BATCH)
    data = ArraySampleSet(TEST_BATCH)
    parts = [model.predict(data.gather(np.arange(a, b))) for a, b in ((0, 5), (5, 12))]
    for field in ("mu", "sigma", "rho", "probs"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, field) for p in parts]), getattr(whole, field))


def test_maneuver_classes_come_from_the_protocol():
    protocol = PROTOCOL.replace(num_lon=3, accel_ratio=1.25)
    train = synthetic_split(32, protocol, seed=1)
    pred = make(CSLSTMManeuver, protocol).fit(train, train).predict(synthetic_batch(4, protocol, seed=2))
    assert pred.shape[1] == 9 and pred.lon_probs.shape == (4, 3)
    np.testing.assert_array_equal(maneuver_modes(3, 3).numpy(), pred.mode_maneuvers)


def test_teacher_forced_training_output_equals_the_true_mode_of_eval_output():
    model = make(CSLSTMManeuver).fit(TRAIN, VAL)
    inputs = TensorBatch.from_batch(TEST_BATCH, "cpu")
    with torch.no_grad():
        model.network.train()
        forced = model.network(inputs)
        model.network.eval()
        every = model.network(inputs)
    true_mode = inputs.lat * PROTOCOL.num_lon + inputs.lon
    torch.testing.assert_close(forced.mu[:, 0], every.mu[torch.arange(12), true_mode], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(forced.sigma[:, 0], every.sigma[torch.arange(12), true_mode])


@pytest.mark.parametrize("cls", MODELS)
def test_the_seed_changes_the_fit(cls):
    """(Same seed, same output: benchmark.testing.check_predictor, run over the registry.)"""
    a = make(cls, seed=4).fit(TRAIN, VAL).predict(TEST_BATCH)
    c = make(cls, seed=5).fit(TRAIN, VAL).predict(TEST_BATCH)
    assert not np.array_equal(a.mu, c.mu)


@pytest.mark.parametrize("cls", MODELS)
def test_neighbours_matter_only_where_the_mask_says_so(cls):
    model = make(cls).fit(TRAIN, VAL)
    batch = synthetic_batch(4, PROTOCOL, seed=6, neighbour_rate=0.5)
    base = model.predict(batch).mu
    g_on, g_off = int(np.nonzero(batch.nbr_mask[0])[0][0]), int(np.nonzero(~batch.nbr_mask[0])[0][0])
    batch.nbrs[0, g_off] += 30.0
    np.testing.assert_array_equal(model.predict(batch).mu, base)
    batch.nbrs[0, g_on] += 30.0
    moved = model.predict(batch).mu
    assert not np.allclose(moved[0], base[0]) and np.array_equal(moved[1:], base[1:])


class FirstPoint(torch.nn.Module):
    """Stand-in encoder: a track's first point as its 2-d 'state'."""

    hidden = 2

    def forward(self, tracks):
        return tracks[:, 0]


def test_social_tensor_layout_cell_along_height_lane_along_width():
    batch = synthetic_batch(3, PROTOCOL, seed=7, neighbour_rate=0.5)
    t = TensorBatch.from_batch(batch, "cpu")
    grid = social_tensor(FirstPoint(), t.nbrs, t.nbr_mask, lanes=3, cells=13).numpy()
    assert grid.shape == (3, 2, 13, 3)
    for b, g in zip(*np.nonzero(batch.nbr_mask), strict=True):
        np.testing.assert_array_equal(grid[b, :, g % 13, g // 13], batch.nbrs[b, g, 0])
    empty = ~batch.nbr_mask.reshape(3, 3, 13).transpose(0, 2, 1)         # (B, cell, lane)
    assert np.all(grid.transpose(0, 2, 3, 1)[empty] == 0)


def test_conv_pooling_output_size_is_the_papers_80():
    pooling = ConvSocialPooling(64, PUBLISHED_SIZES, cells=13, lanes=3)
    assert pooling.out_size == 80
    assert pooling(torch.zeros(2, 64, 13, 3)).shape == (2, 80)


def test_published_sizes_and_schedule():
    assert PUBLISHED_SIZES == {"input_embedding": 32, "encoder": 64, "dynamics_embedding": 32,
                               "decoder": 128, "soc_conv": 64, "conv_3x1": 16}
    hp = CSLSTM(FitContext(PROTOCOL, profile="paper")).settings()
    assert (hp["batch_size"], hp["pretrain_epochs"], hp["epochs"], hp["grad_clip"]) == (128, 5, 8, 10.0)
    assert hp["max_train_batches"] is None
    net = CSLSTM(FitContext(PROTOCOL)).build_network()
    assert net.encoder.lstm.hidden_size == 64 and net.decoder.lstm.hidden_size == 128
    assert net.decoder.lstm.input_size == 80 + 32


def test_unknown_option_and_bad_scale_are_bench_errors():
    with pytest.raises(BenchError, match="unknown option"):
        CSLSTM(FitContext(PROTOCOL, options={"hiden_scale": 2}))
    with pytest.raises(BenchError, match="hidden_scale"):
        CSLSTM(FitContext(PROTOCOL, options={"hidden_scale": "-1"})).build_network()


def test_neural_perf_figures_report_both_rates_per_model():
    figures = neural_perf_figures(MODELS, n_samples=64, options={"hidden_scale": 0.25})
    arithmetic = "prediction arithmetic (floating-point operations per predicted sample, counted)"
    assert [f["name"] for f in figures] == [f"{c.name} {kind}" for c in MODELS
                                            for kind in ("training", "inference", arithmetic)]
    assert all(f["unit"] == ("MFLOP/sample" if arithmetic in f["name"] else "samples/s") and f["value"] > 0
               for f in figures)
    counted = {f["name"].split()[0]: f["value"] for f in figures if arithmetic in f["name"]}
    assert counted["cslstm-m"] > counted["cslstm"]      # six decoded modes against one
