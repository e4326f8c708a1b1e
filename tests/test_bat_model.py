"""BAT and its ablations: module structure, polar frame, attention, loss, training behaviour.

Networks are tiny (layer sizes through model options) so the whole file runs in well under a
minute on one core. Expected values are worked out independently: math/numpy for the polar frame,
scipy for the bivariate Gaussian, hand arithmetic for the mixture weights.
"""

from __future__ import annotations

import contextlib
import math
import warnings

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from bat import graph
from bat import model as bat_model
from bat.model import (
    BATConfig,
    BATNetwork,
    PriorityModule,
    constant_input_lstm,
    gather_rows,
    last_hidden,
    mask_rows,
    onednn_products,
    scatter_rows,
    to_polar,
)
from bat.predictor import BAT, VARIANTS, BATCartesian, BATNoBehaviour, BATNoInteraction, BATNoPriority
from benchmark.contracts import ArraySampleSet, FitContext
from benchmark.errors import BenchError
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch
from benchmark.training import NetOutput, TensorBatch
from tests.fixture_tools import loss_targets

TINY = {"position_embedding": 8, "behaviour_embedding": 4, "behaviour_hidden": 6, "interaction_hidden": 10,
        "position_hidden": 12, "priority_hidden": 14, "fusion_size": 16, "decoder_hidden": 16}
EGO_CELL = 19   # the grid cell around the ego itself (same lane, |dy| < 7.5 ft)
DEO2018 = Protocol()
# synthetic batches carry no cached scene measures: BAT falls back to their grid graph, with a warning
pytestmark = [pytest.mark.filterwarnings("ignore:BAT graph=scene"), pytest.mark.usefixtures("one_thread")]


def make_batch(n, protocol=DEO2018, seed=0):
    """synthetic_batch with the ego's own cell emptied.

    synthetic_batch puts a cell-19 neighbour exactly on the ego at t (zero offset): a zero-length
    graph edge, which bat.graph rejects. Real grids only hold other, distinct vehicles there.
    """
    batch = synthetic_batch(n, protocol, seed)
    batch.nbr_mask[:, EGO_CELL] = False
    batch.nbrs[:, EGO_CELL] = 0.0
    return batch


def make_model(cls=BAT, protocol=DEO2018, **options):
    context = FitContext(protocol, progress=False, options={**TINY, **options})
    model = cls(context)
    model.network = model.build_network()
    return model


def lstm_sizes(network):
    """Sorted hidden sizes of every LSTM in the network."""
    return sorted(m.hidden_size for m in network.modules() if isinstance(m, torch.nn.LSTM))


# -- polar frame ----------------------------------------------------------------------------


def test_polar_transform_matches_closed_form():
    points = [(1.0, 0.0), (0.0, 2.0), (0.0, -3.0), (-1.0, 0.0), (3.0, 4.0), (-2.0, -2.0), (0.0, 0.0)]
    expected = [(1.0, 0.0), (2.0, math.pi / 2), (3.0, -math.pi / 2), (1.0, math.pi),
                (5.0, math.atan(4 / 3)), (2 * math.sqrt(2), -3 * math.pi / 4), (0.0, 0.0)]
    got = to_polar(torch.tensor(points, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(got, np.array(expected), atol=1e-12)


@pytest.mark.parametrize("cls, polar", [(BAT, True), (BATCartesian, False)])
def test_position_encodings_read_polar_or_cartesian(cls, polar):
    """Every position-encoding layer sees (rho / unit, theta) for BAT and (x, y) / unit for ablation A."""
    model = make_model(cls)
    batch = make_batch(8)
    seen = {}

    def record(name):
        return lambda module, args: seen.__setitem__(name, args[0].detach().numpy())

    net = model.network
    net.position.encode_position.embed.register_forward_pre_hook(record("position"))
    net.interaction.encode_position.embed.register_forward_pre_hook(record("interaction"))
    net(TensorBatch.from_batch(batch, "cpu"))
    unit = net.cfg.length_unit_m

    def expected(xy):
        if polar:
            return np.stack([np.hypot(xy[..., 0], xy[..., 1]) / unit, np.arctan2(xy[..., 1], xy[..., 0])], -1)
        return xy / unit

    np.testing.assert_allclose(seen["position"], expected(batch.hist), rtol=1e-5, atol=1e-6)
    vehicles = np.concatenate([batch.hist[:, None], batch.nbrs], 1)
    present = np.concatenate([np.ones((8, 1), bool), batch.nbr_mask], 1)
    np.testing.assert_allclose(seen["interaction"], expected(vehicles[present]), rtol=1e-5, atol=1e-6)


# -- module structure of the ablations -----------------------------------------------------


def test_full_model_has_every_module_with_the_paper_sizes():
    net = BAT(FitContext(Protocol(), options={})).build_network()
    assert all(getattr(net, m) is not None for m in ("graph_features", "behaviour", "interaction",
                                                     "priority", "position", "decoder"))
    # behaviour 32, interaction 64, position 64, decoder 128
    assert lstm_sizes(net) == [32, 64, 64, 128]
    assert net.cfg.coordinates == "polar"


@pytest.mark.parametrize("cls, removed, kept", [
    (BATNoBehaviour, {"graph_features", "behaviour"}, {"interaction", "priority", "position"}),
    (BATNoInteraction, {"interaction", "priority"}, {"graph_features", "behaviour", "position"}),
    (BATNoPriority, {"priority"}, {"graph_features", "behaviour", "interaction", "position"}),
    (BATCartesian, set(), {"graph_features", "behaviour", "interaction", "priority", "position"}),
])
def test_each_ablation_removes_exactly_its_module(cls, removed, kept):
    net = make_model(cls).network
    full = make_model(BAT).network
    assert all(getattr(net, m) is None for m in removed)
    assert all(getattr(net, m) is not None for m in kept)
    # no parameter of a removed module survives under any name, and nothing new appears
    full_names = {n.split(".")[0] for n, _ in full.named_parameters()}
    names = {n.split(".")[0] for n, _ in net.named_parameters()}
    assert names == full_names - removed
    hidden = {"behaviour": TINY["behaviour_hidden"], "interaction": TINY["interaction_hidden"]}
    expected_lstms = sorted(lstm_sizes(full))
    for module in removed & set(hidden):
        expected_lstms.remove(hidden[module])
    assert lstm_sizes(net) == expected_lstms
    # the fusion layer reads exactly the vectors of the modules that remain
    pooled = TINY["priority_hidden"] if net.priority is not None else TINY["interaction_hidden"]
    width = (TINY["position_hidden"] + (TINY["behaviour_hidden"] if net.behaviour is not None else 0)
             + (pooled if net.interaction is not None else 0))
    assert net.fusion[0].in_features == width


def test_cartesian_ablation_differs_only_in_the_coordinate_frame():
    polar, cartesian = make_model(BAT).network, make_model(BATCartesian).network
    assert [(n, p.shape) for n, p in polar.named_parameters()] == \
           [(n, p.shape) for n, p in cartesian.named_parameters()]
    frames = {m.coordinates for m in cartesian.modules() if hasattr(m, "coordinates")}
    assert frames == {"cartesian"}


def test_no_behaviour_ablation_never_builds_the_graph(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("the graph was built")

    monkeypatch.setattr(graph, "behaviour_features", forbidden)
    make_model(BATNoBehaviour).network(TensorBatch.from_batch(make_batch(4), "cpu"))
    with pytest.raises(AssertionError, match="graph was built"):
        make_model(BAT).network(TensorBatch.from_batch(make_batch(4), "cpu"))


def test_no_interaction_ablation_ignores_neighbour_histories_beyond_the_graph():
    """With r = 0 the graph has no edges, so C's output cannot depend on where neighbours are."""
    batch = make_batch(6)
    moved = make_batch(6)
    moved.nbrs = batch.nbrs + np.float32(1.5) * batch.nbr_mask[:, :, None, None]
    for cls, should_change in [(BATNoInteraction, False), (BAT, True)]:
        net = make_model(cls, radius_ft=0).network.eval()
        with torch.no_grad():
            a = net(TensorBatch.from_batch(batch, "cpu")).mu
            b = net(TensorBatch.from_batch(moved, "cpu")).mu
        assert (not torch.equal(a, b)) == should_change, cls.name


def test_variant_names_are_the_registered_ones():
    assert [c.name for c in VARIANTS] == ["bat", "bat-cartesian", "bat-nobehavior", "bat-nointeraction",
                                          "bat-nopriority"]


# -- attention, maneuvers and the mixture -------------------------------------------------


def test_attention_sums_to_one_over_present_neighbours():
    batch = make_batch(12, seed=2)
    batch.nbr_mask[0] = False           # a sample without any neighbour
    batch.nbrs[0] = 0.0
    model = make_model(BAT)
    attention = model.predict(batch).extras["attention"]
    assert attention.shape == (12, 39)
    np.testing.assert_array_equal(attention[~batch.nbr_mask], 0.0)
    assert np.all(attention[batch.nbr_mask] > 0)
    np.testing.assert_allclose(attention[1:].sum(1), 1.0, atol=1e-6)
    np.testing.assert_array_equal(attention[0], 0.0)


@pytest.mark.parametrize("threads", [1, 2])
def test_priority_without_gradient_projects_the_present_neighbours_alone_to_the_same_values(threads):
    """Without a gradient the attention projects only the present neighbours; its weights and pooled
    features are those of the full products over every slot (the gradient path), also for a sample
    without neighbours and one with all 39."""
    torch.manual_seed(threads)
    cfg = BATConfig(num_lat=3, num_lon=2, fut_len=25)
    module = PriorityModule(cfg)
    ego, neighbours = torch.randn(20, 64), torch.randn(20, 39, 64)
    present = torch.rand(20, 39) < 0.3
    present[0], present[1] = False, True
    neighbours[~present] = 0.0           # as the interaction module leaves absent slots
    with torch_threads(threads):
        full_pooled, full_weights = module(ego, neighbours, present)
        with torch.no_grad():
            pooled, weights = module(ego, neighbours, present)
    torch.testing.assert_close(weights, full_weights.detach(), rtol=0, atol=1e-6)
    torch.testing.assert_close(pooled, full_pooled.detach(), rtol=0, atol=1e-6)
    assert torch.equal(pooled[0], torch.zeros(cfg.priority_hidden)) and not weights[0].any()


def test_samples_without_neighbours_keep_gradients_finite():
    batch = make_batch(8, seed=4)
    batch.nbr_mask[:3] = False
    batch.nbrs[:3] = 0.0
    model = make_model(BAT)
    inputs = TensorBatch.from_batch(batch, "cpu")
    model.loss(model.network(inputs), inputs, "nll").backward()
    grads = [p.grad for p in model.network.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("cls", [BATNoPriority, BATNoInteraction])
def test_models_without_priority_return_no_attention(cls):
    assert "attention" not in make_model(cls).predict(make_batch(3)).extras


@pytest.mark.parametrize("num_lon", [2, 3])
def test_modes_follow_the_protocol_and_weights_are_predicted_maneuver_products(num_lon):
    protocol = Protocol().replace(num_lon=num_lon, accel_ratio=1.25 if num_lon == 3 else 0.0)
    pred = make_model(BAT, protocol).predict(make_batch(5, protocol))
    K = 3 * num_lon
    assert pred.mu.shape == (5, K, 25, 2) and pred.lat_probs.shape == (5, 3)
    assert pred.lon_probs.shape == (5, num_lon)
    expected_modes = [(lat, lon) for lat in range(3) for lon in range(num_lon)]
    assert [tuple(m) for m in pred.mode_maneuvers] == expected_modes
    for k, (lat, lon) in enumerate(expected_modes):
        np.testing.assert_allclose(pred.probs[:, k], pred.lat_probs[:, lat] * pred.lon_probs[:, lon],
                                   rtol=1e-5)


@pytest.mark.parametrize("loss", ["nll+rmse", "nll+mse"])
def test_loss_is_nll_plus_rmse_plus_cross_entropy_of_the_true_maneuver_mode(loss):
    """Hand-made 2-sample output scored against scipy's bivariate normal and hand arithmetic.

    The paper's loss (P4) adds the RMSE in metres; the first implementation (loss=nll+mse) the MSE."""
    model = make_model(BAT, loss=loss)
    rng = np.random.default_rng(4)
    B, K, T = 2, 6, 3
    mu, target = rng.normal(size=(B, K, T, 2)), rng.normal(size=(B, T, 2))
    sigma, rho = rng.uniform(0.5, 2.0, (B, K, T, 2)), rng.uniform(-0.8, 0.8, (B, K, T))
    lat_logits, lon_logits = rng.normal(size=(B, 3)), rng.normal(size=(B, 2))
    lat, lon, mask = np.array([2, 0]), np.array([1, 0]), np.array([[1, 1, 0], [1, 1, 1]], bool)
    modes = np.array([(a, b) for a in range(3) for b in range(2)])
    t = torch.as_tensor
    out = NetOutput(t(mu), t(sigma), t(rho), t(np.zeros((B, K))), t(lat_logits), t(lon_logits), t(modes))
    inputs = loss_targets(t(target), t(mask), t(lat), t(lon))

    nll, sq = [], []
    for b in range(B):
        k = lat[b] * 2 + lon[b]
        for s in np.flatnonzero(mask[b]):
            sx, sy = sigma[b, k, s]
            cov = [[sx * sx, rho[b, k, s] * sx * sy], [rho[b, k, s] * sx * sy, sy * sy]]
            nll.append(-multivariate_normal(mu[b, k, s], cov).logpdf(target[b, s]))
            sq.append(((mu[b, k, s] - target[b, s]) ** 2).sum())

    def ce(logits, labels):
        return np.mean([np.log(np.exp(row).sum()) - row[c] for row, c in zip(logits, labels, strict=True)])

    error = np.sqrt(np.mean(sq)) if loss == "nll+rmse" else np.mean(sq)
    expected = np.mean(nll) + error + ce(lat_logits, lat) + ce(lon_logits, lon)
    assert float(model.loss(out, inputs, "nll")) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("cls", [BAT, BATCartesian, BATNoPriority])
@pytest.mark.parametrize("phase", ["nll", "mse"])
def test_training_decodes_only_the_true_mode_and_the_loss_is_the_same_bits(cls, phase):
    """Reading 4: in training the decoder runs the true maneuver's mode alone; the loss, which reads
    that mode only, is bit for bit the one of the all-mode eval-mode forward on the same weights."""
    batch = make_batch(16, seed=5)
    model = make_model(cls)
    inputs = TensorBatch.from_batch(batch, "cpu")
    model.network.eval()
    with torch.no_grad():
        every_mode = model.network(inputs)
        eval_loss = model.loss(every_mode, inputs, phase)
    model.network.train()
    with torch.no_grad():
        true_mode = model.network(inputs)
        train_loss = model.loss(true_mode, inputs, phase)
    assert every_mode.mu.shape[1] == 6 and true_mode.mu.shape[1] == 1
    assert true_mode.mode_maneuvers is None
    k = torch.as_tensor(batch.lat * 2 + batch.lon)
    assert torch.equal(true_mode.mu[:, 0], every_mode.mu[torch.arange(16), k])
    assert torch.equal(train_loss, eval_loss)


def test_constant_input_lstm_is_the_lstm_fed_its_input_at_every_step():
    """The decoder's no-gradient recurrence (projection taken once, tanh as a sigmoid) gives torch's
    LSTM over the input repeated T times, under both of torch's CPU kernels (oneDNN and native)."""
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(24, 16, batch_first=True)
    step_input = torch.randn(40, 24)
    with torch.no_grad():
        step_major = constant_input_lstm(lstm, step_input, 25)
        default, _ = lstm(step_input.unsqueeze(1).expand(40, 25, 24))
        with onednn_off():
            native, _ = lstm(step_input.unsqueeze(1).expand(40, 25, 24))
    assert step_major.shape == (25, 40, 16) and step_major.is_contiguous()
    got = step_major.transpose(0, 1)
    torch.testing.assert_close(got, default, rtol=0, atol=1e-6)
    torch.testing.assert_close(got, native, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="one-layer"):
        constant_input_lstm(torch.nn.LSTM(24, 16, num_layers=2, batch_first=True), step_input, 3)
    with pytest.raises(ValueError, match="with biases"):
        constant_input_lstm(torch.nn.LSTM(24, 16, bias=False, batch_first=True), step_input, 3)


def allocating_recurrence(lstm, step_input, steps):
    """The decoder recurrence as the committed results were scored with it (commit 45e79d3): the
    same operations, each step allocating its gates, cell and hidden state, stacked at the end."""
    size = lstm.hidden_size
    doubled = torch.ones(4 * size)
    doubled[2 * size:3 * size] = 2.0
    projected = torch.addmm(lstm.bias_ih_l0 + lstm.bias_hh_l0, step_input, lstm.weight_ih_l0.t()).mul_(doubled)
    recurrent = (lstm.weight_hh_l0 * doubled[:, None]).t()
    gates = projected.sigmoid()
    hidden, cell = [], None
    for step in range(steps):
        if step:
            gates = torch.addmm(projected, hidden[-1], recurrent).sigmoid_()
        in_gate, forget_gate, cell_gate, out_gate = gates.unsafe_chunk(4, 1)
        cell_input = in_gate * cell_gate.mul(2.0).sub_(1.0)
        cell = cell_input if cell is None else (forget_gate * cell).add_(cell_input)
        hidden.append(out_gate * cell.mul(2.0).sigmoid_().mul_(2.0).sub_(1.0))
    return torch.stack(hidden, 1)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(("rows", "width", "size"), [(768, 128, 128), (40, 24, 16), (12, 5, 8), (50, 7, 20),
                                                      (7, 2, 3), (129, 17, 33)])
def test_constant_input_lstm_in_place_is_the_allocating_form_bit_for_bit(rows, width, size, threads):
    """Working in reused buffers changes no bit of the forecast the committed results were scored
    with, at the paper's decoder size (768 rows = 128 samples x 6 modes) and at sizes whose rows are
    not a whole number of vector lanes (where a sigmoid on a strided view would round differently).
    Both take torch.addmm's products here (oneDNN off)."""
    torch.manual_seed(rows + size)
    lstm = torch.nn.LSTM(width, size, batch_first=True)
    step_input = torch.randn(rows, width)
    with torch.no_grad(), torch_threads(threads), onednn_off():
        assert not onednn_products(step_input)
        got, expected = constant_input_lstm(lstm, step_input, 25), allocating_recurrence(lstm, step_input, 25)
    assert got.shape == (25, rows, size) and got.is_contiguous()
    assert torch.equal(got.transpose(0, 1), expected)


@pytest.mark.skipif(not onednn_products(torch.zeros(1)), reason="this torch has no oneDNN CPU products")
@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(("rows", "width", "size"), [(768, 128, 128), (6, 128, 128), (12, 5, 8), (129, 17, 33)])
def test_constant_input_lstm_in_onednn_is_the_addmm_form_to_rounding(rows, width, size, threads):
    """The recurrent products in oneDNN give the recurrence with torch.addmm's products to float32
    rounding (same sums, another kernel's order of summation)."""
    torch.manual_seed(rows + size)
    lstm = torch.nn.LSTM(width, size, batch_first=True)
    step_input = torch.randn(rows, width)
    with torch.no_grad(), torch_threads(threads):
        got = constant_input_lstm(lstm, step_input, 25)
        with onednn_off():
            expected = constant_input_lstm(lstm, step_input, 25)
    assert got.shape == (25, rows, size) and got.is_contiguous()
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("threads", [1, 2])
def test_decoder_without_gradient_gives_the_lstm_path_forecast_in_sample_major_order(threads):
    """The no-gradient decoder (step-major recurrence, out head over its rows, then transposed) gives
    the raw outputs of the gradient path (nn.LSTM, sample-major), to float32 rounding, in the same
    contiguous (B, K, T, 5) layout; and the head over step-major rows is the head over the same rows
    sample-major (a matrix product's rows are independent)."""
    torch.manual_seed(threads)
    cfg = BATConfig(num_lat=3, num_lon=2, fut_len=25)
    decoder = bat_model.ManeuverDecoder(cfg)
    fused = torch.randn(128, cfg.fusion_size)
    with torch_threads(threads):
        _, _, with_grad = decoder(fused)
        with torch.no_grad():
            _, _, raw = decoder(fused)
            step_input = decoder.mlp(torch.cat([fused.unsqueeze(1).expand(128, 6, -1),
                                                decoder.mode_onehots.expand(128, 6, -1)], -1)).reshape(768, -1)
            hidden = constant_input_lstm(decoder.lstm, step_input, 25)
            sample_major = decoder.out(hidden.transpose(0, 1).contiguous()).reshape(128, 6, 25, 5)
    assert raw.shape == (128, 6, 25, 5) and raw.is_contiguous()
    torch.testing.assert_close(raw, with_grad.detach(), rtol=0, atol=1e-5)
    torch.testing.assert_close(raw, sample_major, rtol=0, atol=1e-6)


def test_onednn_products_only_for_float32_on_the_cpu_with_onednn_on():
    with onednn_off():
        assert not onednn_products(torch.zeros(2, 3))
    assert not onednn_products(torch.zeros(2, 3, dtype=torch.float64))
    assert onednn_products(torch.zeros(2, 3)) == torch.backends.mkldnn.is_available()


@contextlib.contextmanager
def onednn_off():
    """torch's CPU kernels without oneDNN; `torch.backends.mkldnn.flags` sets oneDNN's TF32 switch
    too, which warns on a torch without Intel GPU support."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "TF32 acceleration on top of oneDNN")
        with torch.backends.mkldnn.flags(enabled=False):
            yield


@contextlib.contextmanager
def torch_threads(count: int):
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def test_rows_are_gathered_and_scattered_as_boolean_indexing_does():
    """mask_rows / gather_rows / scatter_rows are x[mask] and out[mask] = values, row-major."""
    mask = torch.tensor([[True, False, True], [False, False, False], [False, True, True]])
    x = torch.arange(9 * 4, dtype=torch.float32).reshape(3, 3, 2, 2)
    rows = mask_rows(mask)
    assert rows.tolist() == [0, 2, 7, 8]
    assert torch.equal(gather_rows(x, rows), x[mask])
    values = -torch.arange(4 * 5, dtype=torch.float32).reshape(4, 5) - 1
    expected = torch.zeros(3, 3, 5)
    expected[mask] = values
    assert torch.equal(scatter_rows(values, rows, (3, 3)), expected)
    assert gather_rows(x, mask_rows(torch.zeros(2, 3, dtype=torch.bool)[:, :2])).shape == (0, 2, 2)


def lstm_calls(lstm):
    """A list that records the batch size of every call of `lstm`, and the hook's handle."""
    calls = []
    return calls, lstm.register_forward_hook(lambda module, args, out: calls.append(len(args[0])))


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize(("rows", "per_call", "slices"), [(1000, 512, 2), (1025, 512, 3), (600, 100, 6), (5, 512, 1)])
def test_last_hidden_in_slices_is_the_single_call(rows, per_call, slices, threads):
    """Without a gradient a long batch goes through the LSTM in the fewest equal slices of at most
    `per_call` rows, and its states are the single call's (to float32 rounding: another batch size
    may take another kernel; on the processors measured, bit for bit); with one it is a single call."""
    torch.manual_seed(rows)
    lstm = torch.nn.LSTM(48, 64, batch_first=True)
    seq = torch.randn(rows, 16, 48) * 3
    calls, hook = lstm_calls(lstm)
    with torch_threads(threads):
        with torch.no_grad():
            whole = last_hidden(lstm, seq)
            sliced = last_hidden(lstm, seq, per_call)
        graded = last_hidden(lstm, seq, per_call)
    hook.remove()
    assert calls[1:-1] == [len(part) for part in torch.arange(rows).tensor_split(slices)] and calls[-1] == rows
    assert max(calls[1:-1]) <= per_call
    torch.testing.assert_close(sliced, whole, rtol=0, atol=1e-6)
    torch.testing.assert_close(graded.detach(), whole, rtol=0, atol=1e-6)
    assert graded.requires_grad


def test_prediction_with_the_interaction_lstm_in_slices_is_the_single_calls(monkeypatch):
    """The network's interaction LSTM in slices of 7 vehicles predicts what it does in one call."""
    model = make_model()
    inputs = TensorBatch.from_batch(make_batch(16, seed=5), "cpu")
    model.network.eval()
    calls, hook = lstm_calls(model.network.interaction.lstm)
    with torch.no_grad():
        whole = model.network(inputs)
        monkeypatch.setattr(bat_model, "INTERACTION_ROWS_PER_CALL", 7)
        sliced = model.network(inputs)
    hook.remove()
    assert len(calls) > 2 and max(calls[1:]) <= 7 and sum(calls[1:]) == calls[0]
    for name in ("mu", "sigma", "rho", "log_probs"):
        torch.testing.assert_close(getattr(sliced, name), getattr(whole, name), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(sliced.extras["attention"], whole.extras["attention"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("cls", [BAT, BATCartesian])
def test_prediction_without_gradients_is_the_gradient_paths_forecast(cls):
    """Eval mode with and without autograd decodes the same six modes; only the no-gradient path takes
    the constant-input recurrence, so the two agree to float32 rounding."""
    model = make_model(cls)
    inputs = TensorBatch.from_batch(make_batch(16, seed=3), "cpu")
    model.network.eval()
    with torch.no_grad():
        fast = model.network(inputs)
    with torch.enable_grad():
        graded = model.network(inputs)
    assert graded.mu.requires_grad and not fast.mu.requires_grad
    for name in ("mu", "sigma", "rho", "log_probs"):
        torch.testing.assert_close(getattr(fast, name), getattr(graded, name).detach(), rtol=1e-5, atol=1e-5)


def test_labels_outside_the_classes_are_refused_in_training():
    batch = make_batch(4, seed=5)
    batch.lat[1] = 3
    model = make_model(BAT)
    model.network.train()
    with pytest.raises(BenchError, match="maneuver labels exceed BAT's 3 lateral x 2 longitudinal classes"):
        model.network(TensorBatch.from_batch(batch, "cpu"))


# -- options and hyper-parameters -----------------------------------------------------------


@pytest.mark.parametrize("text, metres", [("0", 0.0), ("25", 25 * 0.3048), ("50", 50 * 0.3048)])
def test_radius_option_reaches_the_graph(monkeypatch, text, metres):
    radii = []
    real = graph.behaviour_features

    def spy(pos, present, radius_m, dt):
        radii.append((radius_m, dt))
        return real(pos, present, radius_m, dt)

    monkeypatch.setattr(graph, "behaviour_features", spy)
    make_model(BAT, radius_ft=text).predict(make_batch(3))
    assert radii == [(pytest.approx(metres, abs=1e-12), pytest.approx(0.2))]


def test_zero_radius_gives_the_behaviour_module_only_zero_features():
    net = make_model(BAT, radius_ft=0).network
    batch = TensorBatch.from_batch(make_batch(4), "cpu")
    features = net.graph_features(batch)
    assert features.shape == (4, 40, 16, 9) and torch.count_nonzero(features) == 0


def test_bad_options_are_rejected():
    with pytest.raises(BenchError, match="radius_ft=-1: expected a number >= 0"):
        make_model(BAT, radius_ft="-1")
    with pytest.raises(BenchError, match="unknown option"):
        BAT(FitContext(Protocol(), options={"radius": 25}))
    with pytest.raises(BenchError, match="fusion_size=0: expected an integer >= 1"):
        make_model(BAT, fusion_size=0)


def test_paper_and_quick_hyperparameters():
    paper = BAT(FitContext(Protocol(), profile="paper")).settings()
    assert (paper["lr"], paper["batch_size"], paper["epochs"], paper["pretrain_epochs"]) == (1e-3, 256, 12, 0)
    assert paper["scheduler"] == "cosine-warm-restarts" and paper["max_train_batches"] is None
    quick = BAT(FitContext(Protocol(), profile="quick")).settings()
    assert quick["max_train_batches"] is not None and quick["max_val_batches"] is not None


# -- training behaviour ---------------------------------------------------------------------


def true_mode_rmse(model, batch, num_lon=2):
    """RMSE (m) of the true-maneuver mode's mean over every future step."""
    mu = model.predict(batch).mu[np.arange(len(batch)), batch.lat * num_lon + batch.lon]
    return float(np.sqrt(((mu - batch.fut) ** 2).sum(-1).mean()))


def fit_options(epochs, lr):
    return {"epochs": epochs, "lr": lr, "batch_size": 64, "scheduler": "none",
            "max_train_batches": "none", "max_val_batches": "none"}


def test_overfits_64_samples():
    batch = make_batch(64, seed=3)
    train = ArraySampleSet(batch)
    val = ArraySampleSet(train.gather(np.arange(8)))      # the first 8 training samples
    sizes = {"position_embedding": 16, "behaviour_embedding": 8, "behaviour_hidden": 16,
             "interaction_hidden": 32, "position_hidden": 32, "priority_hidden": 32, "fusion_size": 64,
             "decoder_hidden": 64}
    untrained = BAT(FitContext(Protocol(), progress=False, options=sizes))
    untrained.network = untrained.build_network()
    model = BAT(FitContext(Protocol(), progress=False, options={**sizes, **fit_options(120, "3e-3")}))
    model.fit(train, val)
    before, after = true_mode_rmse(untrained, batch), true_mode_rmse(model, batch)
    # the RMSE term's gradient is 1 / (2 RMSE) times the MSE's, so the paper's loss (P4) descends
    # more slowly than the first implementation's, which reached < 0.1 x and < 6 m in these steps
    assert after < 0.15 * before and after < 8.0, (before, after)


def test_network_is_a_bat_network():
    assert isinstance(make_model(BAT).network, BATNetwork)
