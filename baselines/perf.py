"""The baselines' figures for `bench perf` (entry points `immkf` and `neural` of `bench.perf`).

immkf: the batched IMM filter against a per-sample filterpy `IMMEstimator` loop (the filterpy
oracle is here too; tests/test_immkf.py builds its own, independent one), and the prediction
rates of immkf, immkf-road, idm and newell on one synthetic batch.
neural: S-LSTM, CS-LSTM and CS-LSTM(M) training and inference samples/s on the same synthetic
batches; for each, the prefetched training loop on real batches of a generated dataset (share of
the step spent waiting for data, gather rate alone); CS-LSTM's end-to-end training rate against the
reference implementation's (a stated constant, see REFERENCE_CSLSTM_TRAIN_RATE) and, measured on
the same machine, against the same step fed by a per-sample loader in the reference's style.
"""

from __future__ import annotations

import time

import numpy as np

from baselines.immkf import STATE_DIM, IMMParams, IMMSystem, build_system, imm_filter
from baselines.per_sample_loader import (
    REFERENCE_WORKERS,
    PerSampleDataset,
    per_sample_loading_rate,
    per_sample_training_rate,
)
from benchmark.perf import Figure, PerfSettings

# The reference CS-LSTM code (Deo & Trivedi 2018) with its own per-sample `Dataset` loader and
# train loop, measured by hand on an idle 2-core machine: about 1,400 samples/s (issue 10).
# A stated figure, not measured by `bench perf`.
REFERENCE_CSLSTM_TRAIN_RATE = 1400.0
REFERENCE_SOURCE = ("reference CS-LSTM implementation (own per-sample Dataset loader and train loop), "
                    "1,400 samples/s measured by hand on an idle 2-core machine (issue 10), not by this run")


# ----------------------------------------------------------------------------- filterpy reference

def filterpy_imm(system: IMMSystem, z0: np.ndarray):
    """A filterpy IMMEstimator with the matrices of `system`, its prior set at z0 (2,)."""
    from filterpy.kalman import IMMEstimator, KalmanFilter

    filters = []
    for F, Q in zip(system.F, system.Q, strict=True):
        kf = KalmanFilter(dim_x=STATE_DIM, dim_z=2)
        kf.F, kf.Q, kf.H, kf.R = F.copy(), Q.copy(), system.H.copy(), system.R.copy()
        kf.x = (z0 @ system.H + system.prior_offset).reshape(-1, 1)
        kf.P = system.P0.copy()
        filters.append(kf)
    return IMMEstimator(filters, system.init_probs.copy(), system.M.copy())


def filterpy_imm_filter(z: np.ndarray, system: IMMSystem) -> dict:
    """Per-sample reference: filterpy IMM over one track z (H, 2); arrays after each update.

    Returns x_imm (H, 6), P_imm (H, 6, 6), mu (H, K), x_models (H, K, 6), P_models (H, K, 6, 6).
    """
    imm = filterpy_imm(system, z[0])
    out = {name: [] for name in ("x_imm", "P_imm", "mu", "x_models", "P_models")}
    for h, z_h in enumerate(z):
        if h > 0:
            imm.predict()
        imm.update(z_h.reshape(2, 1))
        out["x_imm"].append(imm.x_post.ravel().copy())
        out["P_imm"].append(imm.P_post.copy())
        out["mu"].append(imm.mu.copy())
        out["x_models"].append(np.stack([f.x.ravel() for f in imm.filters]))
        out["P_models"].append(np.stack([f.P for f in imm.filters]))
    return {name: np.stack(values) for name, values in out.items()}


def immkf_perf_figures(n_samples: int = 4000, seed: int = 0, loop_samples: int = 100,
                       repeats: int = 3) -> list[Figure]:
    """Filtering speed of the batched IMM vs a per-sample filterpy IMMEstimator loop.

    Both filter the same synthetic histories (benchmark.testing.synthetic_batch, 16 points) with
    the same default matrices. The batched filter runs on all `n_samples` (best of `repeats`);
    the filterpy loop (one new IMMEstimator per sample, 1 update + 15 predict/update) runs on the
    first `loop_samples` of them and its rate is scaled per sample. Forecasting is not timed.
    """
    from benchmark.protocol import Protocol
    from benchmark.testing import synthetic_batch

    protocol = Protocol()
    hist = synthetic_batch(n_samples, protocol, seed).hist.astype(np.float64)
    system = build_system(IMMParams(), protocol.dt)
    batched_s = min(_timed(lambda: imm_filter(hist, system)) for _ in range(repeats))
    subset = hist[:min(loop_samples, n_samples)]
    loop_s = _timed(lambda: [filterpy_imm_filter(track, system) for track in subset])
    batched_rate, loop_rate = n_samples / batched_s, len(subset) / loop_s
    return [Figure(f"immkf batched IMM filter ({n_samples} samples x 16 points)", batched_rate, "samples/s",
                   baseline=loop_rate, ratio=batched_rate / loop_rate,
                   note=f"baseline: per-sample filterpy IMMEstimator loop on {len(subset)} of the "
                        f"samples, scaled per sample; goal ratio >= 50")]


def _timed(run) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def physics_prediction_figures(n_samples: int = 4000, seed: int = 0, repeats: int = 3) -> list[Figure]:
    """Prediction samples/s (filter or rollout plus the 25-step forecast) of immkf, immkf-road, idm and newell.

    All four predict the same synthetic batch (benchmark.testing.synthetic_batch, 30 % of grid
    cells occupied) with default parameters, best of `repeats`; no fitting is timed.
    """
    from baselines.idm import IDMParams, leader_track, predict_mean, same_lane_leader
    from baselines.immkf import imm_forecast
    from baselines.immkf_road import RoadParams, forecast, lane_targets
    from baselines.newell import NewellParams
    from baselines.newell import predict_mean as newell_mean
    from benchmark.protocol import Protocol
    from benchmark.testing import synthetic_batch

    protocol = Protocol()
    batch = synthetic_batch(n_samples, protocol, seed)
    hist, steps = batch.hist.astype(np.float64), protocol.fut_len
    centres = np.tile(np.array([-3.7, 0.0, 3.7]), (n_samples, 1))
    system = build_system(IMMParams(), protocol.dt)

    def idm():
        has, gap, speed = same_lane_leader(batch, protocol)
        predict_mean(hist, has, gap, speed, centres, IDMParams(), protocol.dt, steps)

    def newell():
        has, track = leader_track(batch, protocol)
        newell_mean(hist, has, track[..., 1], centres, NewellParams(), protocol.dt, steps)

    runs = {"immkf": lambda: imm_forecast(imm_filter(hist, system), system, steps),
            "immkf-road": lambda: forecast(RoadParams(), protocol.dt, hist, lane_targets(centres, n_samples), steps),
            "idm": idm, "newell": newell}
    return [Figure(f"{name} prediction ({n_samples} samples, 16 history points, {steps}-step forecast)",
                   n_samples / min(_timed(run) for _ in range(repeats)), "samples/s")
            for name, run in runs.items()]


def immkf_perf(settings: PerfSettings) -> list[Figure]:
    """The `immkf` group: the batched filter against filterpy, then the physics baselines' prediction rates."""
    return immkf_perf_figures(seed=settings.seed) + physics_prediction_figures(seed=settings.seed)


# ----------------------------------------------------------------------------- neural baselines

def baseline_perf_figures(n_samples: int = 1024, seed: int = 0, **kwargs) -> list[Figure]:
    """Training and inference samples/s of S-LSTM, CS-LSTM and CS-LSTM(M) on the same batches."""
    from baselines.cslstm import CSLSTM, CSLSTMManeuver
    from baselines.slstm import SLSTM
    from benchmark.perf_tools import neural_perf_figures

    return neural_perf_figures([SLSTM, CSLSTM, CSLSTMManeuver], n_samples=n_samples, seed=seed, **kwargs)


def neural_perf(settings: PerfSettings, n_batches: int = 30) -> list[Figure]:
    """The `neural` group: synthetic-batch rates, then the prefetched pipeline on generated data."""
    from baselines.cslstm import CSLSTM, CSLSTMManeuver
    from baselines.slstm import SLSTM
    from benchmark.perf_tools import generated_split, pipeline_figures, pipeline_run

    figures = baseline_perf_figures(seed=settings.seed, device=settings.device)
    data, label = generated_split(seed=settings.seed)
    for cls in (SLSTM, CSLSTM, CSLSTMManeuver):
        run = pipeline_run(cls, data, n_batches, settings.seed, settings.device)
        figures += pipeline_figures(cls, run, label)
        if cls is CSLSTM:
            rate = run["end_to_end"]
            figures.append(Figure(f"cslstm end-to-end training vs the reference implementation (gather + step, "
                                  f"quick-profile batches of {label})", rate, "samples/s",
                                  baseline=REFERENCE_CSLSTM_TRAIN_RATE, ratio=rate / REFERENCE_CSLSTM_TRAIN_RATE,
                                  note=f"baseline: {REFERENCE_SOURCE}; goal ratio >= 1.5"))
            figures += per_sample_figures(CSLSTM, data, label, 2 * n_batches, settings.seed, settings.device)
    return figures


def per_sample_figures(cls, data, label: str, n_batches: int = 30, seed: int = 0, device: str = "cpu",
                       repeats: int = 3, worker_counts: tuple = (0, 2, REFERENCE_WORKERS)) -> list[Figure]:
    """`cls`'s end-to-end training fed by our gather (prefetch thread) against the same network step
    fed by a per-sample loader in the reference code's style (`baselines.per_sample_loader`), both
    measured here, the fastest of `repeats` interleaved passes each: against the per-sample loader
    with the reference's worker count (when among `worker_counts`), and at its fastest worker count
    on this machine (the comparison most in the reference's favour). Also the per-sample loading
    rate alone."""
    from benchmark.perf_tools import make_model, training_pipeline

    model = make_model(cls, data.protocol, device, seed)
    batch_size = model.settings()["batch_size"]
    tables = PerSampleDataset.of_split(data)        # built once, outside every timed pass
    ours, per_worker = 0.0, dict.fromkeys(worker_counts, 0.0)
    for _ in range(repeats):                   # interleaved, so a slow spell of the machine hits both
        ours = max(ours, _rate(training_pipeline(model, data, n_batches, seed)))
        for w in worker_counts:
            per_worker[w] = max(per_worker[w], per_sample_training_rate(model, tables, n_batches, seed, w))
    best = max(per_worker, key=per_worker.get)
    loading = max(per_sample_loading_rate(tables, batch_size, n_batches, seed) for _ in range(repeats))
    tried = ", ".join(f"{w} workers {r:.0f}" for w, r in per_worker.items())
    what = f"same network step, same machine, {label}"
    figures = []
    if REFERENCE_WORKERS in per_worker:
        own = per_worker[REFERENCE_WORKERS]
        figures.append(Figure(f"{cls.name} end-to-end training vs a per-sample loader as the reference runs it "
                              f"({REFERENCE_WORKERS} DataLoader workers; {what})", ours, "samples/s",
                              baseline=own, ratio=ours / own, note="goal ratio >= 1.5"))
    figures += [
        Figure(f"{cls.name} end-to-end training vs a per-sample loader in the reference's style at its fastest "
               f"worker count ({what})", ours, "samples/s", baseline=per_worker[best], ratio=ours / per_worker[best],
               note=f"baseline: {best} DataLoader workers, the fastest of: {tried} samples/s"),
        Figure(f"per-sample loader alone, in the reference's style (one process, {label})", loading, "samples/s",
               note="each sample scans its tracks for frame t and builds its tensors one by one"),
    ]
    return figures


def _rate(run: dict) -> float:
    return run["samples"] / run["seconds"]
