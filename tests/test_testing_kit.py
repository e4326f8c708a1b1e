"""The plugin author's kit itself: `check_predictor` passes a sound model and names what breaks in
models that each violate one rule of the contract."""

from __future__ import annotations

import importlib.metadata

import numpy as np
import pytest
import torch

from baselines.cv import ConstantVelocity
from baselines.slstm import SLSTM
from benchmark.testing import check_predictor


class Sound(ConstantVelocity):
    name = "kit-sound"


class Noisy(Sound):
    name = "kit-noisy"

    def predict(self, batch):
        pred = super().predict(batch)
        pred.mu = pred.mu + np.random.default_rng().normal(0, 0.1, pred.mu.shape)
        return pred


class Careless(Sound):
    name = "kit-careless"

    def load(self, path):
        import pickle

        with open(path, "rb") as fh:
            state = pickle.load(fh)["state"]
        if state:                                 # no check of whose state it is
            self.set_state(state)
        return self


class Obscure(Sound):
    name = "kit-obscure"

    def predict(self, batch):
        _ = self.sigma.shape                      # AttributeError on None before fit
        return super().predict(batch)


class Dead(SLSTM):
    name = "kit-dead"
    tiny_options = SLSTM.tiny_options

    def build_network(self):
        network = super().build_network()
        network.unused = torch.nn.Linear(2, 2)   # never called in forward
        return network


def test_a_sound_model_passes():
    check_predictor(Sound, registered=False)


@pytest.mark.parametrize("cls, message", [
    (Noisy, "same seed"),
    (Careless, "accepted a file saved by model"),
    (Obscure, "predict before fit raised AttributeError"),
    (Dead, "no gradient reaches unused.bias, unused.weight"),
])
def test_each_broken_rule_is_named(cls, message):
    with pytest.raises(AssertionError, match=message):
        check_predictor(cls, registered=False)


def test_registered_name_must_be_the_class_name(monkeypatch):
    target = f"{Sound.__module__}:{Sound.__qualname__}"

    def fake(group):
        return [importlib.metadata.EntryPoint(name="other-name", value=target, group=group)]

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)
    with pytest.raises(AssertionError, match="registered as other-name but its name is 'kit-sound'"):
        check_predictor(Sound)
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group: [])
    with pytest.raises(AssertionError, match="no 'bench.models' entry point"):
        check_predictor(Sound)
