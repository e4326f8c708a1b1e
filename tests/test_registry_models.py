"""Every registered model through the registry and `benchmark.testing.check_predictor` (fit,
predict, validated Prediction, determinism, save / load, refusing another model's file, predict
before fit, registered name, gradients of torch models)."""

import numpy as np
import pytest

from benchmark import registry
from benchmark.contracts import FitContext
from benchmark.errors import UnknownName
from benchmark.protocol import Protocol
from benchmark.testing import check_predictor, synthetic_split

pytestmark = pytest.mark.usefixtures("one_thread")

MODELS = registry.names("model")


def make(name, tmp_path, seed=0):
    cls = registry.model(name)
    ctx = FitContext(protocol=Protocol(), profile="quick", seed=seed, workdir=tmp_path / f"{name}-{seed}",
                     progress=False, options=dict(cls.tiny_options))
    ctx.workdir.mkdir(parents=True, exist_ok=True)
    return cls(ctx)


@pytest.mark.parametrize("name", MODELS)
def test_model_contract(name, tmp_path):
    check_predictor(registry.model(name), workdir=tmp_path)


def test_builtin_models_are_registered():
    assert "cv" in MODELS


@pytest.mark.parametrize("name", MODELS)
def test_every_model_declares_its_options(name):
    """Declared options are what lets the runner refuse a bad --set before any data is loaded."""
    cls = registry.model(name)
    assert cls.declared_options() is not None
    cls.check_options(dict(cls.tiny_options))


def test_unknown_model_lists_valid_names():
    with pytest.raises(UnknownName, match="valid models: .*cv"):
        registry.model("no-such-model")


def test_cv_is_exact_on_constant_velocity(tmp_path):
    train = synthetic_split(64, noise_m=0.0)
    model = make("cv", tmp_path).fit(train, train)
    batch = synthetic_split(16, seed=5, noise_m=0.0).gather(np.arange(16))
    np.testing.assert_allclose(model.predict(batch).mu[:, 0], batch.fut, atol=1e-4)


def test_the_default_run_trains_the_mission_models_and_no_ablation():
    assert registry.default_models() == ["bat", "cslstm", "cslstm-m", "cv", "immkf", "slstm"]
