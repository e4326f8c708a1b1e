"""BAT's figures for `bench perf` (entry point `bat` of `bench.perf`).

- "bat training" / "bat inference": the paper's BAT (network version 2) on synthetic batches that
  carry its scene-graph measures (here the per-frame measures of each sample's own vehicles,
  attached before the clock starts, as the runner attaches the memory-mapped cache), so its graph
  costs one torch window step per batch; "bat (first implementation)": the same batches without
  them and `FIRST_IMPLEMENTATION` options, which build the grid graph with numpy inside every
  forward pass. Both carry CS-LSTM's samples/s on the same batches as baseline (ratio = BAT /
  CS-LSTM); "bat inference vs cslstm-m" compares the prediction with CS-LSTM(M)'s, which decodes
  the same six maneuver modes (CS-LSTM decodes one). All are `benchmark.perf_tools.interleaved_passes`:
  network compute on tensors built before the clock, and `predict` on numpy batches, each the
  fastest of five passes after a warm-up pass, the models' passes taken in turns; the ratio figures
  also carry the ratio of each round's pair of passes (`rounds`), whose spread shows how far a ratio
  can be read on a machine whose speed moves.
- "bat prediction arithmetic vs cslstm": the floating-point operations of one predicted sample
  (`benchmark.perf_tools.prediction_flops`, counted, not timed) of BAT and of CS-LSTM, and
  "... arithmetic rate": those counts times the inference samples/s, the FLOP/s each achieves.
  BAT's inference ratio to CS-LSTM is the product of the inverse count ratio and the rate ratio.
- "bat decoder recurrence vs nn.LSTM": `bat.model.constant_input_lstm`, the no-gradient decoder
  recurrence, against `nn.LSTM` over the repeated input, at the decoder's shape in prediction (a
  batch of 128 samples x 6 modes); ms per call, the fastest of 20 after a warm-up call.
- "bat scene-graph features build": the one-off build of the per-row scene measures
  (`bat.graph.scene_measures`) of a generated track table, reported apart from training.
- BAT's prefetched training loop on real batches (`benchmark.perf_tools.pipeline_run`), for the
  paper's BAT and the first implementation.

CS-LSTM is loaded through the model registry (`cslstm`, `cslstm-m`), so this package does not import the
baselines; without it registered, BAT's figures come without a comparison. Every figure's note
says when the machine was loaded (1-minute load average above its core count).
"""

from __future__ import annotations

import os
import time
import warnings

import numpy as np
import torch

from bat import graph
from bat.model import ROW_FEATURES, BATConfig, constant_input_lstm
from bat.predictor import BAT, FIRST_IMPLEMENTATION
from benchmark import registry
from benchmark.contracts import ArraySampleSet, Batch
from benchmark.perf import Figure, PerfSettings
from benchmark.perf_tools import (
    best_time,
    fastest_rates,
    generated_split,
    interleaved_passes,
    make_model,
    pipeline_figures,
    pipeline_run,
    prediction_flops,
    round_ratios,
    synchronise,
)
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch

COMPARED_WITH = "cslstm"
SAME_MODES = "cslstm-m"      # CS-LSTM(M): a mixture over the same six maneuver modes as BAT's
FIRST = "bat (first implementation)"
ROUNDS = 5                   # timed rounds of passes in turns: the ratio figures carry each round's ratio


def load_note() -> str | None:
    """'measured under load (...)' when the 1-minute load average exceeds the number of cores."""
    load, cores = os.getloadavg()[0], os.cpu_count() or 1
    return f"measured under load (1-minute load average {load:.1f} on {cores} cores)" if load > cores else None


def batch_measures(batch: Batch, radius_m: float = graph.DEFAULT_RADIUS_M) -> np.ndarray:
    """(B, 1+G, H, 3) float32 per-frame graph measures of each sample's own vehicles (ego first)."""
    pos, present = graph.batch_nodes(batch.hist, batch.nbrs, batch.nbr_mask)
    dist, edges = graph.adjacency(pos, present, radius_m)
    measures = np.stack([edges.sum(-1), graph.closeness_centrality(dist, edges, present),
                         graph.eigenvector_centrality(dist, edges)], -1)
    return measures.transpose(0, 2, 1, 3).astype(np.float32)


def bat_perf_figures(n_samples: int = 1024, seed: int = 0, device: str = "cpu",
                     protocol: Protocol | None = None) -> list[Figure]:
    """"bat training" / "bat inference" and the first implementation's, beside CS-LSTM's (same batches)."""
    protocol = protocol or Protocol()
    data = synthetic_batch(n_samples, protocol, seed)
    data.row_features = {ROW_FEATURES: batch_measures(data)}
    plain = Batch(**{**data.__dict__, "row_features": {}})
    runs = [("bat", BAT, {}, data), (FIRST, BAT, FIRST_IMPLEMENTATION, plain)]
    for other in (COMPARED_WITH, SAME_MODES):
        if other in registry.names("model"):
            runs.append((other, registry.model(other), {}, plain))
    built = []
    for _, cls, options, batch in runs:
        model = make_model(cls, protocol, device, seed, options)
        built.append((model, list(ArraySampleSet(batch).batches(model.settings()["batch_size"]))))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        measured = interleaved_passes(built, ROUNDS)
        flops = {run[0]: prediction_flops(model, batches[0]) for run, (model, batches) in zip(runs, built, strict=True)}
    rates = {run[0]: rate for run, rate in zip(runs, fastest_rates(measured), strict=True)}
    passes = {run[0]: [(n, seconds) for seconds in both] for run, (n, both) in zip(runs, measured, strict=True)}
    note = load_note()
    figures = []
    for label, _, _, _ in runs:
        if label == SAME_MODES:
            continue
        for i, what in enumerate(("training", "inference")):
            value = rates[label][i]
            if label != COMPARED_WITH and COMPARED_WITH in rates:
                base = rates[COMPARED_WITH][i]
                detail = f"baseline: {COMPARED_WITH} {what}, same {n_samples} synthetic samples"
                figures.append(Figure(f"{label} {what}", value, "samples/s", baseline=base, ratio=value / base,
                                      note="; ".join(filter(None, [detail, note])),
                                      rounds=round_ratios(passes[label][i], passes[COMPARED_WITH][i])))
            else:
                figures.append(Figure(f"{label} {what}", value, "samples/s", note=note))
    if SAME_MODES in rates:
        value, base = rates["bat"][1], rates[SAME_MODES][1]
        figures.append(Figure(f"bat inference vs {SAME_MODES} (both decode all six maneuver modes)", value,
                              "samples/s", baseline=base, ratio=value / base,
                              rounds=round_ratios(passes["bat"][1], passes[SAME_MODES][1]),
                              note="; ".join(filter(None, [f"baseline: {SAME_MODES} inference, same {n_samples} "
                                                           "synthetic samples", note]))))
    if COMPARED_WITH in rates:
        figures += arithmetic_figures(flops, rates, note)
    return figures


def arithmetic_figures(flops: dict, rates: dict, note: str | None) -> list[Figure]:
    """BAT's counted prediction arithmetic per sample against CS-LSTM's, and the FLOP/s each achieves
    (counted operations x inference samples/s): at equal FLOP/s, BAT's inference ratio would be the
    inverse of the first ratio."""
    ours, base = flops["bat"], flops[COMPARED_WITH]
    achieved = {label: flops[label] * rates[label][1] / 1e9 for label in ("bat", COMPARED_WITH)}
    counted = "matrix products and convolutions as torch's FlopCounterMode counts them, LSTMs 2 T N 4H (I + H)"
    return [
        Figure(f"bat prediction arithmetic vs {COMPARED_WITH} (floating-point operations per predicted sample, "
               "counted)", ours / 1e6, "MFLOP/sample", baseline=base / 1e6, ratio=ours / base,
               note=f"{counted}; at equal FLOP/s bat would predict at {base / ours:.3f}x {COMPARED_WITH}'s samples/s"),
        Figure(f"bat prediction arithmetic rate vs {COMPARED_WITH} (counted operations x inference samples/s)",
               achieved["bat"], "GFLOP/s", baseline=achieved[COMPARED_WITH],
               ratio=achieved["bat"] / achieved[COMPARED_WITH], note=note),
    ]


def decoder_figure(batch: int = 128, seed: int = 0, device: str = "cpu", repeats: int = 20,
                   protocol: Protocol | None = None) -> Figure:
    """ms per call of the decoder's no-gradient recurrence (`constant_input_lstm`) against `nn.LSTM`
    fed the same input at every step: BAT's decoder size, `batch` samples x all maneuver modes."""
    protocol = protocol or Protocol()
    cfg = BATConfig(num_lat=protocol.num_lat, num_lon=protocol.num_lon, fut_len=protocol.fut_len)
    torch.manual_seed(seed)
    lstm = torch.nn.LSTM(cfg.decoder_hidden, cfg.decoder_hidden, batch_first=True).to(device)
    step_input = torch.randn(batch * cfg.num_modes, cfg.decoder_hidden, device=device)
    repeated = step_input.unsqueeze(1).expand(-1, cfg.fut_len, -1)

    def timed(run):
        def once():
            run()
            synchronise(step_input.device)
        once()
        return best_time(once, repeats) * 1e3

    with torch.no_grad():
        ours = timed(lambda: constant_input_lstm(lstm, step_input, cfg.fut_len))
        torch_lstm = timed(lambda: lstm(repeated))
    rows = f"{batch} samples x {cfg.num_modes} modes, {cfg.fut_len} steps, hidden {cfg.decoder_hidden}"
    return Figure(f"bat decoder recurrence vs nn.LSTM ({rows})", ours, "ms", baseline=torch_lstm,
                  ratio=ours / torch_lstm, note="; ".join(filter(None, ["baseline: nn.LSTM over the repeated "
                                                                          "input, no gradient", load_note()])))


def feature_build_figures(rows: int = 300_000, seed: int = 0) -> list[Figure]:
    """Seconds and rows/s of the one-off scene-graph build for a generated track table (r = 25 ft)."""
    from benchmark.perf import synthetic_tracks
    from benchmark.windowing import build_index

    tracks, _ = build_index(synthetic_tracks(rows, seed), Protocol())
    started = time.perf_counter()
    graph.scene_measures(tracks.recording, tracks.frame, tracks.pos, graph.DEFAULT_RADIUS_M)
    seconds = time.perf_counter() - started
    n = len(tracks.frame)
    note = load_note()
    return [Figure(f"bat scene-graph features build, once per dataset ({n:,} generated raw rows, r = 25 ft)",
                   seconds, "s", note=note),
            Figure("bat scene-graph features build rate", n / seconds, "raw rows/s", note=note)]


def bat_perf(settings: PerfSettings, n_batches: int = 20) -> list[Figure]:
    """The `bat` group."""
    figures = bat_perf_figures(seed=settings.seed, device=settings.device)
    figures.append(decoder_figure(seed=settings.seed, device=settings.device))
    figures += feature_build_figures(seed=settings.seed)
    data, label = generated_split(seed=settings.seed)
    figures += pipeline_figures(BAT, pipeline_run(BAT, data, n_batches, settings.seed, settings.device), label)
    first = pipeline_run(BAT, data, n_batches, settings.seed, settings.device, options=FIRST_IMPLEMENTATION)
    figures += [Figure(f.name.replace(BAT.name, FIRST, 1), f.value, f.unit, f.baseline, f.ratio,
                       f.note and f.note.replace(f"baseline: {BAT.name} ", f"baseline: {FIRST} "))
                for f in pipeline_figures(BAT, first, label)]
    return figures
