"""The predictions writer stores every extra a model returns, not a fixed list."""

import numpy as np
import pytest

from benchmark.contracts import Prediction
from benchmark.errors import BenchError
from benchmark.predictions import PredictionWriter, as_prediction, load_predictions
from benchmark.protocol import Protocol
from benchmark.testing import synthetic_batch


def prediction(n, T, extras, seed=0):
    rng = np.random.default_rng(seed)
    return Prediction(mu=rng.normal(size=(n, 2, T, 2)), sigma=np.ones((n, 2, T, 2)), rho=np.zeros((n, 2, T)),
                      probs=np.full((n, 2), 0.5), extras=extras)


def test_every_extra_is_stored_and_read_back(tmp_path):
    protocol = Protocol()
    batches = [synthetic_batch(3, protocol, seed=1), synthetic_batch(2, protocol, seed=2)]
    rng = np.random.default_rng(3)
    extras = [{"filtered_probs": rng.dirichlet([1, 1], len(b)), "my_score": rng.normal(size=(len(b), 4))}
              for b in batches]
    writer = PredictionWriter(tmp_path / "r.preds", 5)
    for b, e in zip(batches, extras):
        writer.add(prediction(len(b), protocol.fut_len, e), b)
    writer.close()
    back = as_prediction(load_predictions(tmp_path / "r.preds"))
    assert set(back.extras) == {"filtered_probs", "my_score"}
    for name in back.extras:
        expected = np.concatenate([e[name] for e in extras]).astype(np.float32)
        np.testing.assert_array_equal(back.extras[name], expected)


def test_an_extra_named_like_a_stored_array_is_refused(tmp_path):
    protocol = Protocol()
    batch = synthetic_batch(2, protocol)
    writer = PredictionWriter(tmp_path / "r.preds", 2)
    with pytest.raises(BenchError, match="extra named 'hist'"):
        writer.add(prediction(2, protocol.fut_len, {"hist": np.zeros((2, 3))}), batch)
    writer.abort()
