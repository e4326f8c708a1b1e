"""BAT's figures for `bench perf`: training and inference samples/s beside CS-LSTM's.

Both models are timed by `baselines.neural_perf.neural_perf_figures` on the same synthetic
batches with their quick-profile batch sizes and published layer sizes. BAT's figures include
the dynamic-geometric-graph features, which are computed on numpy inside every forward pass.
"""

from __future__ import annotations

from baselines.cslstm import CSLSTM
from baselines.neural_perf import neural_perf_figures
from bat.predictor import BAT


def bat_perf_figures(n_samples: int = 1024, seed: int = 0, **kwargs) -> list[dict]:
    """[{"name", "value", "unit"}] for "bat training", "bat inference", "cslstm training", ...

    kwargs go to `neural_perf_figures` (protocol, device, options).
    """
    return neural_perf_figures([BAT, CSLSTM], n_samples=n_samples, seed=seed, **kwargs)
