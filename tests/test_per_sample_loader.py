"""The per-sample loader in the reference code's style (`bench perf`'s same-machine baseline)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from baselines.cslstm import CSLSTM
from baselines.per_sample_loader import (
    PerSampleDataset,
    per_sample_loading_rate,
    per_sample_training_rate,
    per_track_tables,
)
from benchmark.errors import BenchError
from benchmark.perf_tools import generated_split, make_model
from benchmark.training import TensorBatch

TINY = {"hidden_scale": 0.25, "batch_size": "8"}


@pytest.fixture(scope="module")
def split():
    return generated_split(rows=12_000)[0]


def test_tables_hold_each_track_and_the_vehicle_in_each_grid_cell(split):
    tracks, samples = per_track_tables(split)
    tr, ix = split.tracks, split.index
    assert len(tracks) == len(np.unique(np.stack([tr.recording, tr.vehicle], 1), axis=0))
    for n in (0, len(samples) // 2, len(samples) - 1):
        s = split.positions[n]
        ego, t = samples[n, :2]
        track = tracks[ego - 1]
        assert track[track[:, 0] == t, 1:].tolist() == [tr.pos[ix.row[s]].tolist()]
        cells = samples[n, 4:]
        assert ((cells > 0) == (ix.nbr_rows[s] >= 0)).all()
        for cell in np.flatnonzero(cells):
            other = tracks[cells[cell] - 1]
            assert other[other[:, 0] == t, 1:].tolist() == [tr.pos[ix.nbr_rows[s, cell]].tolist()]


def test_batches_equal_the_gathered_ones(split):
    data = PerSampleDataset.of_split(split)
    gathered = split.gather(np.arange(len(split)))
    partial = np.flatnonzero(~gathered.fut_mask.all(1))
    assert len(partial) > 0                               # samples near a track's end are covered
    idx = np.r_[partial[:5], np.random.default_rng(0).choice(len(split), 60, replace=False)]
    ours = TensorBatch.from_batch(split.gather(idx))
    theirs = data.collate([data[i] for i in idx])
    for name in ("hist", "fut", "fut_mask", "nbrs", "nbr_mask", "lat", "lon"):
        assert torch.equal(getattr(ours, name), getattr(theirs, name)), name


def test_a_neighbour_without_a_full_history_is_an_empty_cell():
    track = np.column_stack([np.arange(10, 20), np.zeros(10), np.arange(10.0)])
    short = np.column_stack([np.arange(15, 20), np.ones(5), np.arange(5.0)])
    samples = np.array([[1, 17, 0, 0, 2]])
    data = PerSampleDataset([track, short], samples, hist_frames=4, fut_frames=4, downsample=2)
    hist, fut, nbrs, _, _ = data[0]
    assert hist.tolist() == [[0.0, -4.0], [0.0, -2.0], [0.0, 0.0]]
    assert fut.tolist() == [[0.0, 2.0]]                   # frame 19 is the track's last; 21 is not in it
    assert nbrs[0].shape == (0, 2)                         # frames 13-17 are not all in the short track
    batch = data.collate([data[0]])
    assert batch.fut_mask.tolist() == [[True, False]] and batch.fut[0].tolist() == [[0.0, 2.0], [0.0, 0.0]]
    assert not batch.nbr_mask.any() and batch.nbrs.abs().sum() == 0


def test_the_ego_heading_frame_is_refused(split):
    turned = replace(split.protocol, frame="ego-heading")
    split.protocol, original = turned, split.protocol
    try:
        with pytest.raises(BenchError, match="road"):
            per_track_tables(split)
    finally:
        split.protocol = original


def test_rates_are_measured_and_too_few_samples_are_refused(split):
    model = make_model(CSLSTM, split.protocol, options=TINY)
    assert per_sample_training_rate(model, split, n_batches=2, workers=0) > 0
    assert per_sample_loading_rate(split, batch_size=8, n_batches=2) > 0
    with pytest.raises(BenchError, match="too few"):
        per_sample_training_rate(model, split, n_batches=len(split))


def test_perf_figures_compare_both_data_paths_on_the_same_step(split):
    from baselines.perf import per_sample_figures

    versus, alone = per_sample_figures(CSLSTM, split, "tiny", n_batches=1, repeats=1, worker_counts=(0, 1))
    assert versus.unit == alone.unit == "samples/s" and versus.value > 0 and alone.value > 0
    assert versus.ratio == pytest.approx(versus.value / versus.baseline)
    assert "0 workers" in versus.note and "1 workers" in versus.note and "fastest" in versus.name
    own, fastest, _ = per_sample_figures(CSLSTM, split, "tiny", n_batches=1, repeats=1, worker_counts=(0, 8))
    assert "8 DataLoader workers" in own.name and own.value == fastest.value
    assert fastest.baseline >= own.baseline
