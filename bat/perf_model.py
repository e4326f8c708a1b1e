"""BAT's figures for `bench perf` (entry point `bat` of `bench.perf`): training and inference
samples/s beside CS-LSTM's, and BAT's prefetched training loop on real batches.

Both models are timed by `benchmark.perf_tools.neural_perf_figures` on the same synthetic batches
with their quick-profile batch sizes and published layer sizes. CS-LSTM is loaded through the model
registry (`cslstm`), so this package does not import the baselines; without it registered, BAT's
figures come without a comparison.
"""

from __future__ import annotations

from bat.predictor import BAT
from benchmark import registry
from benchmark.perf import Figure, PerfSettings
from benchmark.perf_tools import generated_split, neural_perf_figures, pipeline_figures, pipeline_run

COMPARED_WITH = "cslstm"


def bat_perf_figures(n_samples: int = 1024, seed: int = 0, **kwargs) -> list[Figure]:
    """Figures "bat training", "bat inference" (with CS-LSTM's rate as baseline, ratio = BAT / CS-LSTM),
    then "cslstm training", "cslstm inference". kwargs go to `neural_perf_figures` (protocol, device, options).
    """
    classes = [BAT] + ([registry.model(COMPARED_WITH)] if COMPARED_WITH in registry.names("model") else [])
    figures = neural_perf_figures(classes, n_samples=n_samples, seed=seed, **kwargs)
    if len(classes) == 1:
        return figures
    ours, theirs = figures[:2], figures[2:]
    compared = [Figure(f.name, f.value, f.unit, baseline=o.value, ratio=f.value / o.value,
                       note=f"baseline: {o.name}, same batches")
                for f, o in zip(ours, theirs, strict=True)]
    return compared + theirs


def bat_perf(settings: PerfSettings, n_batches: int = 30) -> list[Figure]:
    """The `bat` group."""
    figures = bat_perf_figures(seed=settings.seed, device=settings.device)
    data, label = generated_split(seed=settings.seed)
    figures += pipeline_figures(BAT, pipeline_run(BAT, data, n_batches, settings.seed, settings.device), label)
    return figures
