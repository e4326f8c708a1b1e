"""Plots on hand-made results and predictions: files written, content driven by the data, errors."""

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from benchmark import plots
from benchmark.errors import BenchError
from benchmark.protocol import Protocol

T, G = 25, 39
DT = 0.2


def make_result(model="cv", options=None, rmse=(0.5, 1.2, 2.0, 3.0, 4.2), seed=0, dataset="ngsim"):
    """A minimal `bench run` result dict with a +-10 % 'bootstrap' band."""
    rmse = list(rmse)
    split = {"n": [100] * 5, "rmse_m": rmse, "rmse_ci95": [[0.9 * v for v in rmse], [1.1 * v for v in rmse]]}
    return {"kind": "bench-result", "model": model, "model_options": options or {},
            "variant": ", ".join(f"{k}={v}" for k, v in sorted((options or {}).items())),
            "dataset": dataset, "protocol": Protocol().to_dict(), "profile": "quick", "seed": seed,
            "train_fraction": 1.0, "horizons_s": [1.0, 2.0, 3.0, 4.0, 5.0],
            "splits": {name: split for name in ("overall", "keep", "merge", "left", "right")}}


def record_axes(monkeypatch) -> list:
    """The axes of every figure made by `plt.subplots` from now on, in order (to read what was drawn)."""
    axes = []
    real_subplots = plt.subplots

    def recording_subplots(*args, **kwargs):
        fig, ax = real_subplots(*args, **kwargs)
        axes.append(ax)
        return fig, ax

    monkeypatch.setattr(plt, "subplots", recording_subplots)
    return axes


def cell(lane_col, offset_cells):
    """Flat grid index of lane column (0 left, 1 same, 2 right) and cell offset from the ego (-6..6)."""
    return lane_col * 13 + 6 + offset_cells


def make_arrays(n=4):
    """n samples at 15 m/s; sample 2 is the only lane change (right) with 3 neighbours.

    Sample 0: keep, 3 neighbours. Sample 1: left, 2 neighbours. Sample 2: right, 3 neighbours,
    full future. Sample 3: right, 3 neighbours, future cut after 3 s. K = 2 modes: mode 0 straight
    (p = 0.7), mode 1 drifting 3.7 m to the right over 5 s (p = 0.3).
    """
    t_hist = (np.arange(16) - 15) * DT
    t_fut = (np.arange(T) + 1) * DT
    hist = np.zeros((n, 16, 2))
    hist[..., 1] = 15 * t_hist
    fut = np.zeros((n, T, 2))
    fut[..., 1] = 15 * t_fut
    fut[..., 0] = 3.7 * t_fut / 5.0
    fut_mask = np.ones((n, T), bool)
    fut_mask[3, 15:] = False
    nbr_mask = np.zeros((n, G), bool)
    present = [[cell(0, 2), cell(1, 3), cell(2, -2)], [cell(0, 1), cell(2, 1)],
               [cell(0, -3), cell(1, 4), cell(2, 2)], [cell(0, 0), cell(1, -4), cell(2, 5)]]
    for row, cells in enumerate(present[:n]):
        nbr_mask[row, cells] = True
    lane = np.arange(G) // 13 - 1
    nbr_pos = np.stack([lane * 3.7, (np.arange(G) % 13 - 6) * 4.572], 1)[None].repeat(n, 0)
    nbr_pos = np.where(nbr_mask[..., None], nbr_pos, 0.0)
    attention = np.where(nbr_mask, 1.0, 0.0)
    attention[2, nbr_mask[2]] = [0.6, 0.3, 0.1]
    attention /= attention.sum(1, keepdims=True)
    mu = np.zeros((n, 2, T, 2))
    mu[..., 1] = 15 * t_fut
    mu[:, 1, :, 0] = 3.7 * t_fut / 5.0
    sigma = np.stack([0.2 + 0.1 * t_fut, 0.3 + 0.5 * t_fut], -1)[None, None].repeat(n, 0).repeat(2, 1)
    rho = np.full((n, 2, T), 0.2)
    probs = np.tile([0.7, 0.3], (n, 1))
    return {"ids": np.stack([np.ones(n, int), np.arange(n) + 10, np.full(n, 500)], 1),
            "subset": np.array([0, 2, 3, 3], np.int8)[:n], "hist": hist, "fut": fut, "fut_mask": fut_mask,
            "nbr_pos": nbr_pos, "nbr_mask": nbr_mask, "attention": attention,
            "mu": mu, "sigma": sigma, "rho": rho, "probs": probs}


def assert_figure_files(paths, stem):
    assert [p.name for p in paths] == [f"{stem}.png", f"{stem}.pdf"]
    png, pdf = (p.read_bytes() for p in paths)
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
    assert pdf.startswith(b"%PDF") and len(pdf) > 5_000


def test_mixture_density_matches_scipy():
    rng = np.random.default_rng(0)
    mu, sigma = rng.normal(0, 3, (2, 3, 2)), rng.uniform(0.3, 2.0, (2, 3, 2))
    rho, probs = rng.uniform(-0.8, 0.8, (2, 3)), np.array([0.25, 0.75])
    points = rng.normal(0, 3, (50, 2))
    got = plots.mixture_density(mu, sigma, rho, probs, points)
    for s in range(3):
        expected = sum(p * multivariate_normal(mu[k, s], covariance(sigma[k, s], rho[k, s])).pdf(points)
                       for k, p in enumerate(probs))
        np.testing.assert_allclose(got[s], expected, rtol=1e-10)


def covariance(sd, r):
    return np.array([[sd[0] ** 2, r * sd[0] * sd[1]], [r * sd[0] * sd[1], sd[1] ** 2]])


def test_default_steps_are_whole_seconds():
    assert plots.default_steps(25, 0.2) == [4, 9, 14, 19, 24]
    assert plots.default_steps(20, 0.2) == [4, 9, 14, 19]


def test_plot_rmse_writes_png_and_pdf(tmp_path):
    results = [make_result("cv", rmse=(0.7, 1.8, 3.2, 4.8, 6.6)), make_result("bat"),
               make_result("bat", {"radius_ft": "0"}, rmse=(0.6, 1.4, 2.4, 3.5, 4.9))]
    assert_figure_files(plots.plot_rmse(results, tmp_path / "rmse"), "rmse")


def test_plot_rmse_differs_with_the_numbers(tmp_path):
    a = plots.plot_rmse([make_result()], tmp_path / "a.png")
    b = plots.plot_rmse([make_result(rmse=(0.5, 1.2, 2.0, 3.0, 8.0))], tmp_path / "b")
    assert a[0].read_bytes() != b[0].read_bytes()


@pytest.mark.parametrize("n", [1, 10, 11, 20])
def test_line_colours_stay_distinct_beyond_ten_models(n):
    colours = plots.distinct_colours(n)
    assert len(set(colours)) == n
    if n <= 10:       # figures of up to ten lines keep matplotlib's default colours
        default = [matplotlib.colors.to_rgba(c) for c in plt.rcParams["axes.prop_cycle"].by_key()["color"]]
        assert colours == default[:n]


def test_plot_rmse_gives_each_of_twelve_models_its_own_colour(tmp_path, monkeypatch):
    drawn = []

    def record_and_close(fig, out, caption):
        drawn.extend(matplotlib.colors.to_rgba(line.get_color()) for line in fig.axes[0].get_lines())
        plt.close(fig)

    monkeypatch.setattr(plots, "_save", record_and_close)
    plots.plot_rmse([make_result(f"m{i:02d}") for i in range(12)], tmp_path / "r")
    assert len(drawn) == 12 and len(set(drawn)) == 12


def test_plot_rmse_refuses_mixed_datasets(tmp_path):
    with pytest.raises(BenchError, match="span 2"):
        plots.plot_rmse([make_result(), make_result(dataset="highd")], tmp_path / "x")
    with pytest.raises(BenchError, match="no split 'merged'"):
        plots.plot_rmse([make_result()], tmp_path / "x", split="merged")


def test_pick_sample_takes_first_lane_change_with_neighbours_and_full_future():
    arrays = make_arrays()
    assert plots.pick_sample(arrays) == 2            # 1 has 2 neighbours, 3 a cut future
    assert plots.pick_sample(arrays, "keep") == 0
    assert plots.pick_sample(arrays, "any", min_neighbours=2) == 0
    with pytest.raises(BenchError, match="no sample fits"):
        plots.pick_sample(arrays, min_neighbours=4)
    with pytest.raises(BenchError, match="unknown sample rule"):
        plots.pick_sample(arrays, "merge-only")


def test_mixture_heatmap_writes_png_and_pdf(tmp_path):
    paths = plots.plot_mixture_heatmap(make_arrays(), 2, tmp_path / "heat", "deo2018", dataset="ngsim")
    assert_figure_files(paths, "heat")


def test_mixture_heatmap_checks_sample_and_steps(tmp_path):
    with pytest.raises(BenchError, match="out of range"):
        plots.plot_mixture_heatmap(make_arrays(), 4, tmp_path / "h", "deo2018")
    with pytest.raises(BenchError, match="must lie in 0..24"):
        plots.plot_mixture_heatmap(make_arrays(), 0, tmp_path / "h", "deo2018", steps=[25])


def test_attention_scene_changes_with_the_attention(tmp_path):
    arrays = make_arrays()
    first = plots.plot_attention_scene(arrays, 2, tmp_path / "scene", "deo2018", dataset="ngsim")
    assert_figure_files(first, "scene")
    arrays["attention"][2, arrays["nbr_mask"][2]] = [0.1, 0.3, 0.6]
    second = plots.plot_attention_scene(arrays, 2, tmp_path / "swapped", "deo2018", dataset="ngsim")
    assert first[0].read_bytes() != second[0].read_bytes()


def test_attention_scene_needs_attention(tmp_path):
    arrays = make_arrays()
    del arrays["attention"]
    with pytest.raises(BenchError, match="^these predictions store no 'attention'"):
        plots.plot_attention_scene(arrays, 2, tmp_path / "scene")
    with pytest.raises(BenchError, match="^the predictions of cv store no 'attention'.*not its ablations C and D"):
        plots.plot_attention_scene(arrays, 2, tmp_path / "scene", model="cv")


def with_curve(result, val_losses, phases=None, stop="converged"):
    phases = phases or ["nll"] * len(val_losses)
    curve = [{"step": 100 * (i + 1), "phase": p, "train_loss": v + 0.1, "val_loss": v, "improved": True}
             for i, (v, p) in enumerate(zip(val_losses, phases))]
    best = min((c for c in curve if c["phase"] == phases[-1]), key=lambda c: c["val_loss"])["step"]
    return {**result, "training": {"curve": curve, "stop_reason": stop, "best_step": best}}


def test_plot_curves_draws_every_trained_result_and_skips_filters(tmp_path):
    results = [with_curve(make_result("cslstm"), [3.0, 2.0, 1.5, 1.6], ["mse", "mse", "nll", "nll"]),
               with_curve(make_result("bat"), [2.5, 1.0, 0.9], stop="capped"), make_result("cv")]
    assert_figure_files(plots.plot_curves(results, tmp_path / "curves"), "curves")
    other = [with_curve(make_result("cslstm"), [3.0, 2.0, 1.5, 0.2], ["mse", "mse", "nll", "nll"])]
    assert plots.plot_curves(other, tmp_path / "o")[0].read_bytes() != (tmp_path / "curves.png").read_bytes()


def test_plot_curves_needs_a_recorded_curve(tmp_path):
    with pytest.raises(BenchError, match="no result holds a training curve"):
        plots.plot_curves([make_result("cv")], tmp_path / "x")


def test_plot_rmse_pools_seeds_with_the_two_level_band(tmp_path, monkeypatch):
    """Three seeds of one model: one line, the mean over seeds, band = leaderboard.seed_bootstrap;
    the single-seed model keeps its own vehicle band."""
    from benchmark.leaderboard import seed_bootstrap
    from tests.test_leaderboard_seeds import BAT, CV

    axes = record_axes(monkeypatch)
    assert_figure_files(plots.plot_rmse(BAT + [CV], tmp_path / "seeds"), "seeds")
    lines = {line.get_label(): line.get_ydata() for line in axes[0].get_lines()}
    assert sorted(lines) == ["bat, mean of 3 (0–2) seeds", "cv"]
    mean, low, high = seed_bootstrap(BAT)
    np.testing.assert_allclose(lines["bat, mean of 3 (0–2) seeds"], mean)
    np.testing.assert_allclose(lines["cv"], CV["splits"]["overall"]["rmse_m"])
    bands = [c.get_paths()[0].vertices[:, 1] for c in axes[0].collections]
    assert np.isclose(bands[0].min(), min(low)) and np.isclose(bands[0].max(), max(high))


def test_plot_rmse_legend_sits_beside_the_axes_not_on_the_lines(tmp_path, monkeypatch):
    saved = {}

    def measure_and_close(fig, out, caption):
        plots.lay_out(fig)                            # as _save places the axes
        renderer = fig.canvas.get_renderer()
        ax = fig.axes[0]
        saved["axes"] = ax.get_window_extent(renderer)
        saved["legend"] = ax.get_legend().get_window_extent(renderer)
        saved["figure"] = fig.bbox
        plt.close(fig)

    monkeypatch.setattr(plots, "_save", measure_and_close)
    plots.plot_rmse([make_result(f"model-with-a-long-name-{i:02d}") for i in range(16)], tmp_path / "r")
    axes, legend, figure = saved["axes"], saved["legend"], saved["figure"]
    assert legend.x0 >= axes.x1                       # right of the plotting area
    assert legend.x1 <= figure.x1 and legend.y0 >= figure.y0   # and still on the figure


def test_a_figure_stopped_mid_write_keeps_the_old_file(tmp_path, monkeypatch):
    from tests.test_atomic_outputs import replace_failing_at

    first = plots.plot_rmse([make_result()], tmp_path / "rmse")
    old = {p: p.read_bytes() for p in first}
    replace_failing_at(monkeypatch, 2, KeyboardInterrupt)       # the PNG goes through, the PDF does not
    with pytest.raises(KeyboardInterrupt):
        plots.plot_rmse([make_result(rmse=(0.5, 1.2, 2.0, 3.0, 8.0))], tmp_path / "rmse")
    png, pdf = first
    assert png.read_bytes() != old[png] and pdf.read_bytes() == old[pdf]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in first)
