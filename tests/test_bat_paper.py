"""BAT to the paper's letter (P1-P4 of bat.model / bat.predictor) and the switches to the first
implementation; the scene graph built once per dataset; the behaviour vectors.

Independent expectations: Monte-Carlo samples of hand-picked polar Gaussians, bat.graph's per-sample
functions (themselves checked against networkx in test_bat_graph.py), finite differences by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bat import graph
from bat.model import NETWORK_VERSION, ROW_FEATURES, polar_to_cartesian, window_features
from bat.predictor import (
    BAT,
    FIRST_IMPLEMENTATION,
    BATCartesian,
    BATNoBehaviour,
    bat_nll,
    masked_rmse,
    polar_log_density,
)
from benchmark.contracts import FitContext, Prediction, PredictionError
from benchmark.errors import BenchError
from benchmark.protocol import Protocol
from benchmark.scoring import polar_mixture_nll, score_arrays
from benchmark.testing import synthetic_batch
from benchmark.training import NetOutput, TensorBatch
from tests.fixture_tools import loss_targets
from tests.test_bat_model import TINY

DEO2018 = Protocol()
pytestmark = [pytest.mark.filterwarnings("ignore:BAT graph=scene"), pytest.mark.usefixtures("one_thread")]


def make_model(cls=BAT, protocol=DEO2018, **options):
    model = cls(FitContext(protocol, progress=False, options={**TINY, **options}))
    model.network = model.build_network()
    return model


def grid_measures(batch, radius_m=graph.DEFAULT_RADIUS_M):
    """(B, 1+G, H, 3) per-frame measures of each sample's own nodes (what the grid rule sees)."""
    pos, present = graph.batch_nodes(batch.hist, batch.nbrs, batch.nbr_mask)
    dist, edges = graph.adjacency(pos, present, radius_m)
    measures = np.stack([edges.sum(-1), graph.closeness_centrality(dist, edges, present),
                         graph.eigenvector_centrality(dist, edges)], -1)
    return measures.transpose(0, 2, 1, 3).astype(np.float32)


# -- P1: polar outputs, exact NLL -----------------------------------------------------------

# (rho m, theta rad, sigma_rho m, sigma_theta rad, correlation): ahead, off-axis, far and narrow
POLAR_GAUSSIANS = [(30.0, math.pi / 2 + 0.05, 2.0, 0.03, 0.3), (6.0, 1.2, 1.0, 0.15, -0.5),
                   (80.0, math.pi / 2, 4.0, 0.01, 0.0)]


@pytest.mark.parametrize("gaussian", POLAR_GAUSSIANS)
def test_polar_nll_matches_monte_carlo_densities(gaussian):
    """p(x, y) = p(rho, theta) / rho against histogram densities of sampled (rho, theta) -> (x, y)."""
    r, th, sr, st, k = gaussian
    rng = np.random.default_rng(7)
    cov = [[sr * sr, k * sr * st], [k * sr * st, st * st]]
    samples = rng.multivariate_normal([r, th], cov, size=500_000)
    xy = samples[:, 0:1] * np.stack([np.cos(samples[:, 1]), np.sin(samples[:, 1])], 1)
    half = 0.2 * xy.std(0)                                   # boxes small against the spread
    for offset in ([0, 0], [0.5, 0.5], [-0.7, 0.3]):
        pr, pt = r + offset[0] * sr, th + offset[1] * st
        centre = np.array([pr * math.cos(pt), pr * math.sin(pt)])
        inside = (np.abs(xy - centre) <= half).all(1)
        empirical = inside.mean() / (4 * half[0] * half[1])
        nll = polar_mixture_nll(np.array([r, th]).reshape(1, 1, 1, 2), np.array([sr, st]).reshape(1, 1, 1, 2),
                                np.full((1, 1, 1), k), np.ones((1, 1)), centre.reshape(1, 1, 2))
        assert inside.sum() > 2000
        assert math.exp(-nll[0, 0]) == pytest.approx(empirical, rel=0.05), offset


def test_polar_mixture_nll_is_the_mixture_of_transformed_densities_and_integrates_to_one():
    mu = np.array([[[[20.0, 1.5]]], [[[25.0, 1.7]]]]).reshape(1, 2, 1, 2)
    sigma = np.array([[2.0, 0.05], [3.0, 0.04]]).reshape(1, 2, 1, 2)
    corr = np.array([0.2, -0.1]).reshape(1, 2, 1)
    probs = np.array([[0.3, 0.7]])
    xs, ys = np.meshgrid(np.linspace(-15, 20, 351), np.linspace(0, 40, 401), indexing="ij")
    grid = np.stack([xs.ravel(), ys.ravel()], 1)
    nll = polar_mixture_nll(np.repeat(mu, len(grid), 0), np.repeat(sigma, len(grid), 0),
                            np.repeat(corr, len(grid), 0), np.repeat(probs, len(grid), 0), grid[:, None])
    mass = np.exp(-nll).sum() * 0.1 * 0.1
    assert mass == pytest.approx(1.0, abs=0.01)


def test_polar_output_carries_the_polar_gaussian_and_its_cartesian_point():
    model = make_model(BAT)
    batch = synthetic_batch(5, DEO2018, 1)
    out = model.network(TensorBatch.from_batch(batch))
    polar = out.extras["polar_mu"]
    expected = torch.stack([polar[..., 0] * torch.cos(polar[..., 1]), polar[..., 0] * torch.sin(polar[..., 1])], -1)
    torch.testing.assert_close(out.mu, expected)
    assert (polar[..., 0] > 0).all()
    # the angle origin: a fresh network predicts around "straight ahead", far from the +-pi cut
    assert (polar[..., 1] - math.pi / 2).abs().max() < 1.0
    pred = model.predict(batch)
    assert pred.is_polar and pred.validate()


@pytest.mark.parametrize("cls, options", [(BAT, {"output_frame": "cartesian"}), (BATCartesian, {})])
def test_cartesian_output_is_the_first_implementations_switch(cls, options):
    pred = make_model(cls, **options).predict(synthetic_batch(3, DEO2018, 2))
    assert not pred.is_polar and "polar_mu" not in pred.extras


def test_scoring_and_training_use_the_same_exact_polar_nll():
    model = make_model(BAT)
    batch = synthetic_batch(6, DEO2018, 3)
    inputs = TensorBatch.from_batch(batch)
    model.network.eval()                     # every mode, as predict decodes them
    out = model.network(inputs)
    pred = model.predict(batch)
    scores = score_arrays(pred, batch.fut, batch.fut_mask, batch.lat, batch.lon, batch.subset, DEO2018, batch.ids)
    log_n = polar_log_density(out, inputs.fut).double()
    mixture = -torch.logsumexp(torch.log_softmax(out.log_probs.double(), -1)[:, :, None] + log_n, 1)
    np.testing.assert_allclose(scores.nll, mixture.detach().numpy(), rtol=1e-4, atol=1e-4)
    # the Cartesian fields would score differently: the exact NLL is not the linearised one
    cartesian = Prediction(pred.mu, pred.sigma, pred.rho, pred.probs)
    other = score_arrays(cartesian, batch.fut, batch.fut_mask, batch.lat, batch.lon, batch.subset, DEO2018,
                         batch.ids)
    assert not np.allclose(other.nll, scores.nll)


def test_linearised_cartesian_spread_matches_sampled_covariance_for_narrow_gaussians():
    mean = torch.tensor([[40.0, 1.4]], dtype=torch.float64)
    sigma = torch.tensor([[0.5, 0.004]], dtype=torch.float64)
    corr = torch.tensor([0.4], dtype=torch.float64)
    _, s, rho = polar_to_cartesian(mean, sigma, corr)
    rng = np.random.default_rng(0)
    cov = [[0.25, 0.4 * 0.5 * 0.004], [0.4 * 0.5 * 0.004, 0.004 ** 2]]
    sample = rng.multivariate_normal([40.0, 1.4], cov, size=400_000)
    xy = sample[:, :1] * np.stack([np.cos(sample[:, 1]), np.sin(sample[:, 1])], 1)
    np.testing.assert_allclose(s[0].numpy(), xy.std(0), rtol=0.02)
    assert float(rho[0]) == pytest.approx(np.corrcoef(xy.T)[0, 1], abs=0.02)


def test_prediction_refuses_an_incomplete_polar_gaussian():
    pred = make_model(BAT).predict(synthetic_batch(2, DEO2018, 4))
    extras = dict(pred.extras)
    del extras["polar_rho"]
    with pytest.raises(PredictionError, match="polar Gaussian needs"):
        Prediction(pred.mu, pred.sigma, pred.rho, pred.probs, extras=extras)


# -- P2: the scene graph, once per dataset --------------------------------------------------


def test_scene_measures_equal_the_per_frame_graph_of_every_vehicle():
    rng = np.random.default_rng(3)
    R = 300
    recording, frame = rng.integers(1, 3, R), rng.integers(0, 6, R)
    pos = np.stack([rng.uniform(0, 15, R), rng.uniform(0, 80, R)], 1)
    pos[5] = pos[4]                                       # two vehicles at one point: a 1 cm edge
    recording[5], frame[5] = recording[4], frame[4]
    radius = 25 * 0.3048
    got = graph.scene_measures(recording, frame, pos, radius)
    for key in set(zip(recording, frame, strict=True)):
        rows = np.flatnonzero((recording == key[0]) & (frame == key[1]))
        p = pos[rows][None, None]
        present = np.ones(p.shape[:3], bool)
        dist, edges = graph.adjacency(p, present, radius)
        expected = np.stack([edges.sum(-1)[0, 0], graph.closeness_centrality(dist, edges, present)[0, 0],
                             graph.eigenvector_centrality(dist, edges)[0, 0]], 1)
        np.testing.assert_allclose(got[rows], expected, rtol=1e-5, atol=1e-6)
    assert not graph.scene_measures(recording, frame, pos, 0.0).any()


def test_window_features_equal_the_grid_rules_features():
    batch = synthetic_batch(8, DEO2018, 5)
    pos, present = graph.batch_nodes(batch.hist, batch.nbrs, batch.nbr_mask)
    expected = graph.behaviour_features(pos, present, graph.DEFAULT_RADIUS_M, 0.2).transpose(0, 2, 1, 3)
    mask = torch.as_tensor(np.concatenate([np.ones((8, 1), bool), batch.nbr_mask], 1))
    got = window_features(torch.as_tensor(grid_measures(batch)), mask, 0.2)
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("rule", ["scene", "grid"])
def test_features_of_selected_vehicles_are_those_of_the_whole_batch(rule):
    batch = synthetic_batch(8, DEO2018, 7)
    batch.row_features = {ROW_FEATURES: grid_measures(batch)}
    inputs = TensorBatch.from_batch(batch)
    features = make_model(BAT, graph=rule).network.graph_features
    present = torch.cat([torch.ones(8, 1, dtype=torch.bool), inputs.nbr_mask], 1)
    egos = torch.zeros_like(present)
    egos[:, 0] = True
    whole = features(inputs)
    assert 8 < int(present.sum()) < present.numel()
    for mask in (present, egos):
        assert torch.equal(features.of_vehicles(inputs, mask), whole[mask])


def test_network_reads_the_cached_measures_and_never_builds_a_graph(monkeypatch):
    batch = synthetic_batch(4, DEO2018, 6)
    batch.row_features = {ROW_FEATURES: grid_measures(batch)}
    reference = make_model(BAT, graph="grid").network
    model = make_model(BAT)
    model.network.load_state_dict(reference.state_dict())

    def forbidden(*args, **kwargs):
        raise AssertionError("a graph was built in the batch")

    with torch.no_grad():
        expected = reference(TensorBatch.from_batch(batch)).mu
        monkeypatch.setattr(graph, "behaviour_features", forbidden)
        got = model.network(TensorBatch.from_batch(batch)).mu
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-3)


def test_row_feature_spec_only_for_the_scene_rule_and_keyed_by_radius():
    spec = make_model(BAT).row_feature_specs()[0]
    assert spec.name == ROW_FEATURES and spec.columns == 3
    assert spec.params != make_model(BAT, radius_ft=50).row_feature_specs()[0].params
    assert make_model(BAT, graph="grid").row_feature_specs() == []
    assert make_model(BATNoBehaviour).row_feature_specs() == []
    with pytest.raises(BenchError, match="graph.*ring"):
        make_model(BAT, graph="ring")


def test_runner_builds_scene_features_from_every_vehicle_of_the_frame(ngsim_dir, tmp_path, monkeypatch):
    from benchmark.runner import RunConfig, prepare, with_row_features

    monkeypatch.setenv("BENCH_CACHE", str(tmp_path / "cache"))
    cfg = RunConfig(models=["bat"], dataset="ngsim", data_dir=str(ngsim_dir), out=tmp_path / "runs", progress=False)
    protocol, _, _, _, splits, meta = prepare(cfg)
    model = make_model(BAT, protocol)
    test = with_row_features(model, splits, protocol, meta, cfg)["test"]
    tracks = test.tracks
    expected = graph.scene_measures(tracks.recording, tracks.frame, tracks.pos, graph.DEFAULT_RADIUS_M)
    batch = test.gather(np.arange(len(test)))
    rows = test.index.row[test.positions] + test.hist_offsets[-1]
    np.testing.assert_array_equal(batch.row_features[ROW_FEATURES][:, 0, -1], expected[rows])
    # the scene counts vehicles the ego's same-split grid leaves out (other splits, short histories)
    grid = grid_measures(batch)
    assert (batch.row_features[ROW_FEATURES][:, 0, :, 0] >= grid[:, 0, :, 0]).all()
    assert len(list((tmp_path / "cache").rglob("features/bat.graph-*.npy"))) == 1


# -- P3: neighbours' behaviour ---------------------------------------------------------------


@pytest.mark.parametrize("enabled", [True, False])
def test_neighbour_behaviour_reaches_the_interaction_encoding_only_when_enabled(enabled):
    batch = synthetic_batch(6, DEO2018, 8)
    measures = grid_measures(batch)
    batch.row_features = {ROW_FEATURES: measures}
    changed = synthetic_batch(6, DEO2018, 8)
    changed.row_features = {ROW_FEATURES: measures.copy()}
    changed.row_features[ROW_FEATURES][:, 1:] += 3.0 * changed.nbr_mask[:, :, None, None]
    net = make_model(BAT, neighbour_behaviour=str(enabled).lower()).network.eval()
    assert (net.interaction.encode_behaviour is not None) == enabled
    with torch.no_grad():
        a, b = (net(TensorBatch.from_batch(x)).mu for x in (batch, changed))
    assert (not torch.equal(a, b)) == enabled
    alias = BAT(FitContext(DEO2018, options={**TINY, "neighbor_behavior": "false"}))
    assert alias.config().neighbour_behaviour is False


# -- P4: loss --------------------------------------------------------------------------------


def loss_gradients(model, batch):
    inputs = TensorBatch.from_batch(batch)
    out = model.network(inputs)
    terms = model.loss_terms(out, inputs)
    norms = {}
    params = [p for p in model.network.decoder.parameters()]
    for name, value in terms.items():
        grads = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
        norms[name] = math.sqrt(sum(float((g ** 2).sum()) for g in grads if g is not None))
    return terms, norms


def test_both_nll_and_rmse_move_the_gradients_and_the_mse_drowned_the_nll():
    batch = synthetic_batch(32, DEO2018, 9)
    terms, norms = loss_gradients(make_model(BAT), batch)
    assert set(terms) == {"nll", "rmse", "cross_entropy"}
    assert norms["nll"] > 0 and norms["rmse"] > 0
    assert 0.01 < norms["rmse"] / norms["nll"] < 100, norms
    old_terms, old = loss_gradients(make_model(BAT, **FIRST_IMPLEMENTATION), batch)
    # the first implementation's MSE in m^2: 100 x the NLL's value, and it drowns the NLL's gradient
    assert old_terms["mse"].item() > 100 * old_terms["nll"].item() and terms["rmse"].item() < 10 * terms["nll"].item()
    assert old["mse"] / old["nll"] > 100 * norms["rmse"] / norms["nll"], (old, norms)


def test_rmse_term_is_the_square_root_of_the_mean_squared_error():
    fut = torch.tensor([[[3.0, 4.0], [0.0, 0.0]]])
    out = NetOutput(torch.zeros(1, 1, 2, 2), torch.ones(1, 1, 2, 2), torch.zeros(1, 1, 2), torch.zeros(1, 1))
    inputs = loss_targets(fut, torch.tensor([[True, False]]))
    assert float(masked_rmse(out, inputs)) == pytest.approx(5.0)
    assert float(bat_nll(out, inputs)) == pytest.approx(math.log(2 * math.pi) + 12.5)


# -- switches, versions, behaviour vectors -----------------------------------------------------


def test_first_implementation_options_give_the_first_network_back():
    cfg = make_model(BAT, **FIRST_IMPLEMENTATION).config()
    assert (cfg.graph_rule, cfg.output_frame, cfg.neighbour_behaviour) == ("grid", "cartesian", False)
    paper = make_model(BAT).config()
    assert (paper.graph_rule, paper.output_frame, paper.neighbour_behaviour) == ("scene", "polar", True)


def test_network_version_keys_the_results():
    from benchmark import registry
    from benchmark.results import code_identity, config_key

    assert BAT.version == NETWORK_VERSION != "1"
    args = ("bat", "ngsim", {}, "quick", 0, "fp", {}, 1.0)
    code = code_identity(BAT, registry.dataset("ngsim"))
    assert code["model"] == NETWORK_VERSION
    assert config_key(*args, code) != config_key(*args, {**code, "model": "1"})


def test_behaviour_vectors_are_the_behaviour_lstms_final_state():
    model = make_model(BAT)
    batch = synthetic_batch(5, DEO2018, 10)
    vectors = model.behaviour_vectors(batch)
    assert vectors.shape == (5, TINY["behaviour_hidden"]) and vectors.dtype == np.float32
    inputs = TensorBatch.from_batch(batch)
    with torch.no_grad():
        features = model.network.graph_features(inputs)[:, 0]
        _, (h, _) = model.network.behaviour.lstm(model.network.behaviour.embed(features))
    np.testing.assert_allclose(vectors, h[-1].numpy(), rtol=1e-6)
    with pytest.raises(BenchError, match="no behaviour-aware module"):
        make_model(BATNoBehaviour).behaviour_vectors(batch)
    with pytest.raises(BenchError, match="fit or load"):
        BAT(FitContext(DEO2018, options=TINY)).behaviour_vectors(batch)
