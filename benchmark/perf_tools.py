"""Generic timing of torch models for `bench perf` groups (any `TorchPredictor` subclass).

`neural_perf_figures`: training and inference throughput on the same synthetic batches
(benchmark.testing.synthetic_batch, 30 % of grid cells occupied), with the model's quick-profile
batch size and published layer sizes unless `options` say otherwise, the models' timed passes
taken in turns (`interleaved_rates`); and the counted arithmetic of one predicted sample
(`prediction_flops`), which does not depend on the machine. Batches are converted to
tensors before the training clock starts, so the training figure is network compute (forward,
loss, backward, clipping, Adam step); the inference figure times `predict` on numpy batches,
conversions included.

`pipeline_figures`: the training loop as `TorchPredictor` runs it on real batches of a windowed
split (gather -> tensors in the background prefetch thread, step in the caller): end-to-end
samples/s, the share of the step spent waiting for data and the gather rate alone.
"""

from __future__ import annotations

import math
import time
from itertools import islice

import numpy as np
import torch

from benchmark.contracts import FitContext, SampleSet
from benchmark.errors import BenchError
from benchmark.perf import Figure
from benchmark.prefetch import Prefetcher
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_split
from benchmark.training import TensorBatch, TorchPredictor


def make_model(cls, protocol: Protocol, device: str = "cpu", seed: int = 0,
               options: dict | None = None) -> TorchPredictor:
    """A quick-profile instance of the TorchPredictor subclass `cls`, its network built and seeded."""
    if not (isinstance(cls, type) and issubclass(cls, TorchPredictor)):
        raise BenchError(f"{getattr(cls, '__name__', cls)} is not a TorchPredictor; these timers time torch "
                         "models only")
    context = FitContext(protocol, profile="quick", device=device, seed=seed, progress=False,
                         options=dict(options or {}))
    model = cls(context)
    torch.manual_seed(seed)
    model.network = model.build_network().to(model.device)
    return model


def neural_perf_figures(model_classes, n_samples: int = 1024, seed: int = 0, protocol: Protocol | None = None,
                        device: str = "cpu", options: dict | None = None) -> list[Figure]:
    """Figures "<name> training" and "<name> inference" (samples/s) for each TorchPredictor class."""
    if n_samples < 1:
        raise BenchError(f"n_samples must be >= 1, got {n_samples}")
    protocol = protocol or Protocol()
    data = synthetic_split(n_samples, protocol, seed)
    models = [make_model(cls, protocol, device, seed, options) for cls in model_classes]
    runs = [(m, list(data.batches(m.settings()["batch_size"]))) for m in models]
    figures = []
    for cls, (model, batches), (train_rate, infer_rate) in zip(model_classes, runs, interleaved_rates(runs),
                                                               strict=True):
        flops = prediction_flops(model, batches[0])
        figures += [
            Figure(f"{cls.name} training", train_rate, "samples/s"),
            Figure(f"{cls.name} inference", infer_rate, "samples/s"),
            Figure(f"{cls.name} prediction arithmetic (floating-point operations per predicted sample, counted)",
                   flops / 1e6, "MFLOP/sample",
                   note=f"not timed; x the inference rate: {flops * infer_rate / 1e9:.1f} GFLOP/s on this machine"),
        ]
    return figures


def interleaved_rates(runs: list, repeats: int = 3) -> list[tuple[float, float]]:
    """(training, inference) samples/s of each built (model, batches) pair, batches being numpy Batches:
    the fastest of the `interleaved_passes` of each."""
    return fastest_rates(interleaved_passes(runs, repeats))


def fastest_rates(passes: list) -> list[tuple[float, float]]:
    """(training, inference) samples/s of the fastest pass of each run of `interleaved_passes`."""
    return [(n / min(train), n / min(predict)) for n, (train, predict) in passes]


def interleaved_passes(runs: list, repeats: int = 3) -> list[tuple[int, tuple[list[float], list[float]]]]:
    """(samples, (training pass seconds, inference pass seconds)) of each built (model, batches) pair,
    batches being numpy Batches, one time per round.

    Training times network compute (forward, loss, backward, clipping, optimiser step) on tensors
    built before the clock; inference times `predict`. Each is one untimed pass over every batch
    (allocator, thread pool and caches warm), then `repeats` timed passes: a single short pass after
    one warm-up step moved by a quarter between idle runs. The models take their timed passes in
    turns (every model's training pass, then every model's inference pass, `repeats` rounds): a slow
    spell of a shared machine then falls on all of them, so the ratios between models move less than
    the rates, and a round's passes can be compared with each other (`round_ratios`)."""
    passes = [_timed_passes(model, batches) for model, batches in runs]
    times = [([], []) for _ in runs]
    for kind in (0, 1):
        for run_passes in passes:
            run_passes[kind]()                      # warm-up
        for _ in range(repeats):
            for i, run_passes in enumerate(passes):
                times[i][kind].append(best_time(run_passes[kind], 1))
    sizes = [sum(len(b) for b in batches) for _, batches in runs]
    return list(zip(sizes, times, strict=True))


def round_ratios(measured: tuple[int, list[float]], baseline: tuple[int, list[float]]) -> list[float]:
    """Samples/s ratio of `measured` to `baseline` in each round, each given as (samples, seconds per
    round) of one kind of `interleaved_passes`."""
    (n, seconds), (base_n, base_seconds) = measured, baseline
    return [(n / t) / (base_n / b) for t, b in zip(seconds, base_seconds, strict=True)]


def _timed_passes(model: TorchPredictor, batches: list) -> tuple:
    """(training pass, inference pass) of `model` over `batches`, each a no-argument callable."""
    hp = model.settings()
    optimizer = torch.optim.Adam(model.network.parameters(), lr=hp["lr"])
    tensors = [TensorBatch.from_batch(b, model.device) for b in batches]

    def train_pass():
        model.network.train()
        for inputs in tensors:
            model.train_step(inputs, optimizer, "nll", hp["grad_clip"])
        synchronise(model.device)

    def predict_pass():
        for batch in batches:
            model.predict(batch)

    return train_pass, predict_pass


def prediction_flops(model: TorchPredictor, batch) -> float:
    """Floating-point operations per sample of `model`'s network forward in prediction (eval mode,
    no gradient) on the numpy `batch`: 2 m n k per matrix product (torch's FlopCounterMode, which
    counts matrix products and convolutions, not elementwise work, taught oneDNN's linear operator
    too), plus 2 T N 4H (I + H) per recurrent `nn.LSTM` call that the counter did not see (torch's
    fused CPU LSTM is one opaque op). A count of the arithmetic, independent of the machine:
    samples/s x this = FLOP/s achieved."""
    from torch.utils.flop_counter import FlopCounterMode

    network, lstm_flops, counted_before = model.network, [], {}
    counter = FlopCounterMode(display=False, custom_mapping=onednn_linear_flops())

    def before(module, args):
        counted_before[module] = counter.get_total_flops()

    def after(module, args, output):
        if counter.get_total_flops() == counted_before[module]:
            x = args[0]
            steps, rows = (x.shape[1], x.shape[0]) if module.batch_first else (x.shape[0], x.shape[1])
            lstm_flops.append(2 * steps * rows * 4 * module.hidden_size * (module.input_size + module.hidden_size))

    lstms = [m for m in network.modules() if isinstance(m, torch.nn.LSTM)]
    if any(m.num_layers != 1 or m.bidirectional or m.proj_size for m in lstms):
        raise ValueError("prediction_flops counts one-layer, unidirectional LSTMs only")
    hooks = [h for m in lstms for h in (m.register_forward_pre_hook(before), m.register_forward_hook(after))]
    was_training = network.training
    network.eval()
    try:
        with torch.no_grad(), counter:
            network(TensorBatch.from_batch(batch, model.device))
    finally:
        for h in hooks:
            h.remove()
        network.train(was_training)
    return (counter.get_total_flops() + sum(lstm_flops)) / len(batch)


def onednn_linear_flops() -> dict:
    """FlopCounterMode's mapping for `torch.ops.mkldnn._linear_pointwise` (x (..., K) times a weight
    (N, K), plus a bias, an activation or an added tensor): 2 K per output element; {} without it."""
    if not hasattr(torch.ops.mkldnn, "_linear_pointwise"):
        return {}

    def flops(x_shape, *args, out_shape=None, **kwargs) -> int:
        return 2 * math.prod(out_shape) * x_shape[-1]

    return {torch.ops.mkldnn._linear_pointwise: flops}


def synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_time(run, repeats: int = 3) -> float:
    """Smallest wall time of `repeats` calls, seconds (on a shared machine the minimum is the least noisy)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def gather_rate(data: SampleSet, batch_size: int, n_batches: int, seed: int = 0) -> float:
    """Samples/s of gathering shuffled batches and turning them into CPU tensors (no model)."""
    rng = np.random.default_rng(seed)
    batches = data.batches(batch_size, shuffle=True, rng=rng)
    started = time.perf_counter()
    count = 0
    for batch in islice(batches, n_batches):
        count += len(TensorBatch.from_batch(batch))
    return count / (time.perf_counter() - started)


def training_pipeline(model: TorchPredictor, data: SampleSet, n_batches: int, seed: int = 0) -> dict:
    """Time `n_batches` shuffled training steps fed by the prefetch thread, as `fit` runs them.

    Returns {"samples", "seconds", "waited"}: samples trained, wall seconds of the loop, seconds
    the loop spent blocked on the queue. One warm-up step runs first, untimed.
    """
    hp = model.settings()
    optimizer = torch.optim.Adam(model.network.parameters(), lr=hp["lr"])
    model.network.train()
    rng = np.random.default_rng(seed)
    batches = data.batches(hp["batch_size"], shuffle=True, rng=rng)
    feed = Prefetcher(islice(batches, n_batches + 1), TensorBatch.from_batch, model.device)
    iterator = iter(feed)
    model.train_step(next(iterator), optimizer, "nll", hp["grad_clip"])     # warm-up, not timed
    waited_before = feed.waited
    samples = 0
    started = time.perf_counter()
    for inputs in iterator:
        model.train_step(inputs, optimizer, "nll", hp["grad_clip"])
        samples += len(inputs)
    synchronise(model.device)
    seconds = time.perf_counter() - started
    return {"samples": samples, "seconds": seconds, "waited": feed.waited - waited_before}


def generated_split(rows: int = 150_000, seed: int = 0, protocol: Protocol | None = None):
    """(train split, label): the training samples of `rows` generated raw rows
    (`benchmark.perf.synthetic_tracks`, windowed by `build_index`): real batches, as `fit` sees them."""
    from benchmark.perf import synthetic_tracks
    from benchmark.windowing import build_index, split_sets

    protocol = protocol or Protocol()
    tracks, index = build_index(synthetic_tracks(rows, seed), protocol)
    train = split_sets(tracks, index, protocol)["train"]
    return train, f"{len(train):,} training samples of {len(tracks.frame):,} generated rows"


def with_model_features(model: TorchPredictor, data):
    """`data` with the row features `model` declares attached (built here, not cached)."""
    specs = model.row_feature_specs()
    if not specs:
        return data
    return data.with_row_features({spec.name: spec.build(data.tracks, data.protocol, False) for spec in specs})


def pipeline_run(cls, data, n_batches: int = 60, seed: int = 0, device: str = "cpu",
                 options: dict | None = None) -> dict:
    """One model's prefetched training loop on `data` (a windowed split), its inference on gathered
    batches and the gather rate alone: {"end_to_end", "wait_share", "inference", "gather"}
    (samples/s, fraction, samples/s, samples/s)."""
    model = make_model(cls, data.protocol, device, seed, options)
    data = with_model_features(model, data)
    batch_size = model.settings()["batch_size"]
    if len(data) < batch_size * (n_batches + 1):
        raise BenchError(f"{len(data)} samples are too few for {n_batches + 1} batches of {batch_size}")
    run = training_pipeline(model, data, n_batches, seed)
    return {"end_to_end": run["samples"] / run["seconds"], "wait_share": run["waited"] / run["seconds"],
            "inference": inference_rate(model, data, batch_size, n_batches, seed),
            "gather": gather_rate(data, batch_size, n_batches, seed)}


def inference_rate(model: TorchPredictor, data: SampleSet, batch_size: int, n_batches: int, seed: int = 0) -> float:
    """Samples/s of gathering shuffled batches and `predict`ing them (one warm-up batch untimed)."""
    rng = np.random.default_rng([seed, 1])
    batches = data.batches(batch_size, shuffle=True, rng=rng)
    model.predict(next(batches))
    started = time.perf_counter()
    count = 0
    for batch in islice(batches, n_batches):
        model.predict(batch)
        count += len(batch)
    return count / (time.perf_counter() - started)


def pipeline_figures(cls, run: dict, data_label: str) -> list[Figure]:
    """"<name> data wait share of a training step" (%), "<name> end-to-end training" and "... inference"
    and "<name> batch gathering alone" (samples/s) from a `pipeline_run` result."""
    return [
        Figure(f"{cls.name} data wait share of a training step (prefetch thread, {data_label})",
               100 * run["wait_share"], "%", note="goal on a CPU: < 10 %"),
        Figure(f"{cls.name} end-to-end training (gather + step, {data_label})", run["end_to_end"], "samples/s"),
        Figure(f"{cls.name} end-to-end inference (gather + predict, {data_label})", run["inference"],
               "samples/s"),
        Figure(f"{cls.name} batch gathering alone (gather + tensors, one thread, {data_label})", run["gather"],
               "samples/s", baseline=run["end_to_end"], ratio=run["gather"] / run["end_to_end"],
               note=f"baseline: {cls.name} end-to-end training; one gather thread feeds at most "
                    f"{run['gather']:.0f} samples/s, so a device (GPU) training faster than that would "
                    "wait for data"),
    ]
