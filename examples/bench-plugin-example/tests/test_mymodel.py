"""The plugin's own test: the whole model contract in one call."""

from bench_plugin_example.model import DampedVelocity

from benchmark.testing import check_predictor


def test_mymodel_keeps_the_model_contract():
    check_predictor(DampedVelocity)
