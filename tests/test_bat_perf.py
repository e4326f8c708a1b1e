"""BAT's `bench perf` figures: the paper's BAT and the first implementation beside CS-LSTM, and the
one-off scene-graph build, on tiny inputs (a smoke test: the figures exist and are well formed)."""

import pytest

from bat.perf_model import FIRST, bat_perf_figures, decoder_figure, feature_build_figures
from benchmark.perf import groups


def test_bat_perf_figures_compare_both_bats_with_cslstm_on_the_same_batches():
    figures = {f.name: f for f in bat_perf_figures(n_samples=40)}
    for name in ("bat training", "bat inference", f"{FIRST} training", f"{FIRST} inference"):
        fig = figures[name]
        assert fig.unit == "samples/s" and fig.value > 0 and fig.baseline > 0
        assert fig.ratio == fig.value / fig.baseline and "baseline: cslstm" in fig.note
        # the ratio of the fastest passes lies between the rounds' ratios (each round pairs two passes)
        assert len(fig.rounds) == 5 and min(fig.rounds) * (1 - 1e-12) <= fig.ratio <= max(fig.rounds) * (1 + 1e-12)
    assert "cslstm training" in figures
    same = figures["bat inference vs cslstm-m (both decode all six maneuver modes)"]
    assert same.value == figures["bat inference"].value and same.ratio == same.value / same.baseline
    assert "baseline: cslstm-m inference" in same.note and len(same.rounds) == 5
    counts = figures["bat prediction arithmetic vs cslstm (floating-point operations per predicted sample, counted)"]
    rate = figures["bat prediction arithmetic rate vs cslstm (counted operations x inference samples/s)"]
    assert counts.unit == "MFLOP/sample" and counts.value > counts.baseline > 0
    assert rate.unit == "GFLOP/s" and rate.value > 0 and rate.baseline > 0
    # samples/s = (FLOP/s) / (FLOP/sample), so the three ratios are tied
    assert figures["bat inference"].ratio == pytest.approx(rate.ratio / counts.ratio, rel=1e-12)
    assert "bat" in groups()


def test_feature_build_is_reported_apart():
    seconds, rate = feature_build_figures(rows=20_000)
    assert seconds.unit == "s" and seconds.value > 0 and "once per dataset" in seconds.name
    assert rate.unit == "raw rows/s" and rate.value > 0


def test_decoder_figure_times_the_recurrence_against_the_lstm():
    fig = decoder_figure(batch=2, repeats=2)
    assert fig.name.startswith("bat decoder recurrence vs nn.LSTM (2 samples x 6 modes, 25 steps")
    assert fig.unit == "ms" and fig.value > 0 and fig.baseline > 0 and fig.ratio == fig.value / fig.baseline
