"""The prefetch thread and the generic torch timers of `bench perf`."""

import threading

import numpy as np
import pytest
import torch

from benchmark import perf_tools
from benchmark.contracts import FitContext
from benchmark.perf import Figure
from benchmark.perf_tools import (
    generated_split,
    interleaved_passes,
    interleaved_rates,
    pipeline_figures,
    pipeline_run,
    prediction_flops,
    round_ratios,
)
from benchmark.prefetch import Prefetcher, pin
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch
from benchmark.training import NetOutput, TensorBatch, TorchPredictor


def test_prefetch_keeps_the_order_and_converts_in_the_thread():
    threads = []

    def convert(item):
        threads.append(threading.current_thread().name)
        return item * 10

    feed = Prefetcher(iter(range(7)), convert, depth=2)
    assert list(feed) == [0, 10, 20, 30, 40, 50, 60]
    assert set(threads) == {"batch-prefetch"} and feed.items == 7 and feed.waited >= 0


def test_prefetch_raises_the_thread_error_at_its_item():
    def batches():
        yield 1
        raise ValueError("broken gather")

    seen = []
    with pytest.raises(ValueError, match="broken gather"):
        for item in Prefetcher(batches()):
            seen.append(item)
    assert seen == [1]


def test_leaving_early_stops_the_thread():
    produced = []

    def batches():
        for i in range(1000):
            produced.append(i)
            yield i

    for item in Prefetcher(batches(), depth=1):
        if item == 2:
            break
    assert len(produced) <= 6
    assert not [t for t in threading.enumerate() if t.name == "batch-prefetch"]


def test_pin_walks_a_tensor_batch_and_keeps_its_values(monkeypatch):
    pinned = []

    def fake_pin(self):                   # pinning needs a CUDA driver: count the calls instead
        pinned.append(tuple(self.shape))
        return self.clone()

    monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    batch = synthetic_batch(4)
    batch.row_features = {"f": np.ones((4, 40, 16, 3), np.float32)}
    inputs = TensorBatch.from_batch(batch)
    out = pin(inputs)
    assert isinstance(out, TensorBatch) and torch.equal(out.hist, inputs.hist)
    assert len(pinned) == 8 and (4, 40, 16, 3) in pinned


def test_pipeline_run_reports_wait_share_and_rates():
    from baselines.cslstm import CSLSTM

    data, label = generated_split(rows=12_000)
    run = pipeline_run(CSLSTM, data, n_batches=1, options={"hidden_scale": 0.25, "batch_size": "8"})
    assert 0 <= run["wait_share"] < 1 and run["end_to_end"] > 0 and run["gather"] > 0
    figures = pipeline_figures(CSLSTM, run, label)
    assert all(isinstance(f, Figure) for f in figures)
    assert [f.unit for f in figures] == ["%", "samples/s", "samples/s", "samples/s"]
    assert figures[-1].ratio == pytest.approx(run["gather"] / run["end_to_end"])
    assert run["inference"] > 0
    assert np.isfinite([f.value for f in figures]).all()


class UnrolledLSTM(torch.nn.LSTM):
    """nn.LSTM written out with one addmm per product, so that torch's FlopCounterMode sees it."""

    def forward(self, x):
        h = c = x.new_zeros(len(x), self.hidden_size)
        for t in range(x.shape[1]):
            gates = torch.addmm(self.bias_ih_l0, x[:, t], self.weight_ih_l0.t())
            gates = torch.addmm(gates + self.bias_hh_l0, h, self.weight_hh_l0.t())
            i, f, g, o = gates.chunk(4, 1)
            c = f.sigmoid() * c + i.sigmoid() * g.tanh()
            h = o.sigmoid() * c.tanh()
        return h.unsqueeze(1), (h.unsqueeze(0), c.unsqueeze(0))


class HistoryLSTMNet(torch.nn.Module):
    """An LSTM (input 2, hidden 4) over the ego history, then a linear head to T x 5 outputs."""

    def __init__(self, fut_len, lstm_cls):
        super().__init__()
        self.fut_len = fut_len
        self.lstm = lstm_cls(2, 4, batch_first=True)
        self.head = torch.nn.Linear(4, fut_len * 5)

    def forward(self, inputs):
        _, (h, _) = self.lstm(inputs.hist)
        raw = self.head(h[-1]).view(-1, 1, self.fut_len, 5)
        return NetOutput(raw[..., :2], raw[..., 2:4].exp(), 0.5 * raw[..., 4].tanh(), torch.zeros(len(raw), 1))


class HistoryLSTM(TorchPredictor):
    name = "history-lstm"

    def __init__(self, context, lstm_cls=torch.nn.LSTM):
        super().__init__(context)
        self.lstm_cls = lstm_cls

    def build_network(self):
        return HistoryLSTMNet(self.context.protocol.fut_len, self.lstm_cls)

    def hyperparameters(self):
        return {"lr": 1e-3, "batch_size": 8}


def history_lstm_flops(protocol) -> int:
    """`HistoryLSTMNet`'s operations per sample, by hand: the LSTM 2 x H steps x 4 gates x 4 hidden x
    (2 inputs + 4 hidden), the head 2 x 4 x 5T."""
    return 2 * protocol.hist_len * 16 * 6 + 2 * 4 * 5 * protocol.fut_len


@pytest.mark.parametrize("lstm_cls", [torch.nn.LSTM, UnrolledLSTM])
def test_prediction_flops_count_every_matrix_product_once(lstm_cls):
    protocol = Protocol()
    model = HistoryLSTM(FitContext(protocol, progress=False), lstm_cls)
    model.network = model.build_network()
    model.network.train()
    expected = history_lstm_flops(protocol)
    assert prediction_flops(model, synthetic_batch(6, protocol, 0)) == expected
    assert model.network.training


class OneDNNLinear(torch.nn.Linear):
    """A linear layer whose product is oneDNN's operator (as BAT's decoder recurrence takes it)."""

    def forward(self, x):
        return torch.ops.mkldnn._linear_pointwise(x, self.weight, self.bias, "none", [], "")


@pytest.mark.skipif(not hasattr(torch.ops.mkldnn, "_linear_pointwise"), reason="this torch has no oneDNN linear")
def test_prediction_flops_count_onednn_linear_products():
    protocol = Protocol()
    model = HistoryLSTM(FitContext(protocol, progress=False))
    model.network = model.build_network()
    model.network.head = OneDNNLinear(4, 5 * protocol.fut_len)
    expected = history_lstm_flops(protocol)
    assert prediction_flops(model, synthetic_batch(6, protocol, 0)) == expected


def test_interleaved_rates_take_the_models_passes_in_turns():
    protocol, calls = Protocol(), []
    runs = []
    for name in ("a", "b"):
        model = HistoryLSTM(FitContext(protocol, progress=False))
        model.network = model.build_network()
        train_step, predict = model.train_step, model.predict
        model.train_step = lambda *args, _f=train_step, _n=name: (calls.append(("train", _n)), _f(*args))[1]
        model.predict = lambda batch, _f=predict, _n=name: (calls.append(("predict", _n)), _f(batch))[1]
        runs.append((model, [synthetic_batch(4, protocol, 0), synthetic_batch(3, protocol, 1)]))
    rates = interleaved_rates(runs, repeats=2)
    assert len(rates) == 2 and all(r > 0 for pair in rates for r in pair)
    # per kind: one warm-up pass each, then two rounds; each pass covers both batches of its model
    one_round = ["a", "a", "b", "b"]
    for kind, part in (("train", calls[:12]), ("predict", calls[12:])):
        assert part == [(kind, n) for n in one_round] * 3
    assert len(calls) == 24


def test_round_ratios_divide_the_samples_per_second_of_each_round():
    # 10 samples in 1 s and 2 s against 20 samples in 1 s and 4 s: 10/20 and 5/5
    assert round_ratios((10, [1.0, 2.0]), (20, [1.0, 4.0])) == [0.5, 1.0]
    with pytest.raises(ValueError):
        round_ratios((10, [1.0, 2.0]), (20, [1.0]))


def test_interleaved_passes_time_each_round_and_rates_take_the_fastest(monkeypatch):
    protocol = Protocol()
    runs = []
    for seed in (0, 1):
        model = HistoryLSTM(FitContext(protocol, progress=False))
        model.network = model.build_network()
        runs.append((model, [synthetic_batch(3 + seed, protocol, seed)]))
    clock = iter(range(1000))
    monkeypatch.setattr(perf_tools, "best_time", lambda run, repeats: (run(), float(next(clock)))[1])
    passes = interleaved_passes(runs, repeats=3)
    # after the warm-ups, rounds alternate the two models: training 0..5, then inference 6..11
    assert passes == [(3, ([0.0, 2.0, 4.0], [6.0, 8.0, 10.0])), (4, ([1.0, 3.0, 5.0], [7.0, 9.0, 11.0]))]
    clock = iter([4.0, 2.0, 1.0, 8.0, 2.0, 4.0, 3.0, 1.0])
    rates = interleaved_rates(runs, repeats=2)
    assert rates == [(3 / 1.0, 3 / 2.0), (4 / 2.0, 4 / 1.0)]


def test_prediction_flops_refuse_lstms_they_cannot_count():
    protocol = Protocol()
    model = HistoryLSTM(FitContext(protocol, progress=False))
    model.network = model.build_network()
    model.network.lstm = torch.nn.LSTM(2, 4, num_layers=2, batch_first=True)
    with pytest.raises(ValueError, match="one-layer, unidirectional"):
        prediction_flops(model, synthetic_batch(2, protocol, 0))
