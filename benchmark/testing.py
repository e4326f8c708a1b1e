"""Small synthetic batches for model tests (not a dataset: no protocol rules are applied), and the
contract checks a model or dataset package runs in its own tests: `check_predictor`, `check_adapter`."""

from __future__ import annotations

import numpy as np

from benchmark.contracts import ArraySampleSet, Batch, Predictor
from benchmark.protocol import Protocol


def synthetic_batch(n: int, protocol: Protocol = Protocol(), seed: int = 0,
                    noise_m: float = 0.05, neighbour_rate: float = 0.3) -> Batch:
    """`n` samples of near-constant-velocity motion with random neighbours.

    Ego speeds are uniform in 5..30 m/s longitudinally and -0.5..0.5 m/s laterally; positions
    get Gaussian noise of `noise_m`; the last history point is the origin, as in real batches.
    Labels are random integers within the protocol's class counts.
    """
    rng = np.random.default_rng(seed)
    H, T, G, dt = protocol.hist_len, protocol.fut_len, protocol.num_neighbours, protocol.dt
    vel = np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(5, 30, n)], 1)        # (n, 2)
    t_hist = (np.arange(H) - (H - 1)) * dt
    t_fut = (np.arange(T) + 1) * dt
    hist = t_hist[None, :, None] * vel[:, None, :] + rng.normal(0, noise_m, (n, H, 2))
    hist -= hist[:, -1:, :]
    fut = t_fut[None, :, None] * vel[:, None, :] + rng.normal(0, noise_m, (n, T, 2))
    fut_mask = np.ones((n, T), bool)
    nbr_mask = rng.random((n, G)) < neighbour_rate
    nbr_mask[:, (protocol.grid_lanes // 2) * protocol.grid_cells + protocol.grid_cells // 2] = False  # the ego's cell
    lane = np.arange(G) // protocol.grid_cells - 1
    cell = np.arange(G) % protocol.grid_cells - protocol.grid_cells // 2
    offset = np.stack([lane * 3.7, cell * protocol.grid_cell_m], 1)                # (G, 2)
    nvel = vel[:, None, :] + rng.normal(0, 1.0, (n, G, 2))
    nbrs = offset[None, :, None, :] + t_hist[None, None, :, None] * nvel[:, :, None, :]
    nbrs = np.where(nbr_mask[:, :, None, None], nbrs, 0.0)
    return Batch(
        hist=hist.astype(np.float32), fut=fut.astype(np.float32), fut_mask=fut_mask,
        nbrs=nbrs.astype(np.float32), nbr_mask=nbr_mask,
        lat=rng.integers(0, protocol.num_lat, n), lon=rng.integers(0, protocol.num_lon, n),
        subset=rng.integers(0, 4, n).astype(np.int8),
        ids=np.stack([np.ones(n, np.int64), np.arange(n), np.full(n, 100)], 1),
        index=np.arange(n),
    )


def synthetic_split(n: int, protocol: Protocol = Protocol(), seed: int = 0, **kw) -> ArraySampleSet:
    return ArraySampleSet(synthetic_batch(n, protocol, seed, **kw))


# ----------------------------------------------------------------------------------------------
# The plugin author's kit: contract checks a model or adapter package runs in its own tests


def check_predictor(cls, options: dict | None = None, protocol: Protocol | None = None,
                    registered: bool = True, workdir=None) -> None:
    """Check that a `Predictor` subclass keeps the model contract; AssertionError says what broke.

    Like scikit-learn's `check_estimator`, for a model package's own test suite::

        from benchmark.testing import check_predictor
        from mypackage.model import MyPredictor

        def test_contract():
            check_predictor(MyPredictor)

    On small generated batches (`synthetic_split`, the `protocol`, default `Protocol()`), with the
    model options `cls.tiny_options` updated by `options`:

    - `cls.name` is a name and, with `registered`, every `bench.models` entry point pointing at
      `cls` uses that name and at least one does (the package is installed);
    - `predict` before `fit` (or `load`) raises a BenchError (one line, exit code 2 in the CLI);
    - `fit(train, val)` returns the model; `predict` returns a `Prediction` valid for the batch
      (shapes, finite values, sigma > 0, |rho| < 1, probabilities summing to 1);
    - a second model with the same seed predicts bit-identical arrays;
    - `save` then `load` into a fresh model predicts bit-identical arrays;
    - `load` refuses a file saved by another model (ValueError or BenchError);
    - for a `benchmark.training.TorchPredictor`, one backward pass of its training loss (every
      phase) gives every trainable parameter of a fresh network a finite, non-zero gradient in at
      least one phase (a module that never receives a gradient is dead weight, e.g. in an ablation).

    `workdir` (a directory for the model's checkpoints and the saved file) defaults to a
    temporary directory removed afterwards.
    """
    import tempfile
    from pathlib import Path

    from benchmark.contracts import FitContext, Prediction, Predictor
    from benchmark.errors import BenchError

    assert isinstance(cls, type) and issubclass(cls, Predictor), f"{cls!r} is not a Predictor subclass"
    assert isinstance(cls.name, str) and cls.name not in ("", "?"), f"{cls.__name__}: set the class attribute name"
    if registered:
        _check_registered_name(cls)
    protocol = protocol or Protocol()
    opts = {**cls.tiny_options, **(options or {})}
    train, val = synthetic_split(128, protocol, seed=1), synthetic_split(32, protocol, seed=2)
    batch = synthetic_batch(16, protocol, seed=3)
    with tempfile.TemporaryDirectory(prefix=f"check-{cls.name}-") as tmp:
        root = Path(workdir) if workdir is not None else Path(tmp)

        def make(tag: str):
            directory = root / tag
            directory.mkdir(parents=True, exist_ok=True)
            return cls(FitContext(protocol=protocol, profile="quick", seed=0, workdir=directory,
                                  progress=False, options=dict(opts)))

        try:
            make("unfitted").predict(batch)
        except BenchError:
            pass
        except Exception as exc:
            raise AssertionError(f"{cls.name}: predict before fit raised {type(exc).__name__}: {exc} "
                                 "(expected a BenchError saying to fit or load first)") from exc
        else:
            raise AssertionError(f"{cls.name}: predict before fit returned a prediction")

        model = make("first")
        assert model.fit(train, val) is model, f"{cls.name}: fit must return the model itself"
        pred = model.predict(batch)
        assert isinstance(pred, Prediction), f"{cls.name}: predict returned {type(pred).__name__}"
        pred.validate(n=len(batch), steps=protocol.fut_len)

        again = make("second").fit(train, val).predict(batch)
        _assert_same(pred, again, f"{cls.name}: two fits with the same seed")

        path = root / f"{cls.name}.pkl"
        model.save(path)
        loaded = make("loaded").load(path)
        _assert_same(pred, loaded.predict(batch), f"{cls.name}: save / load round trip")

        other = root / "other.pkl"
        _Other(FitContext(protocol=protocol)).save(other)
        try:
            make("refuse").load(other)
        except (ValueError, BenchError):
            pass
        except Exception as exc:
            raise AssertionError(f"{cls.name}: loading another model's file raised {type(exc).__name__}: "
                                 f"{exc} (expected a ValueError or BenchError naming the model)") from exc
        else:
            raise AssertionError(f"{cls.name}: load accepted a file saved by model '{_Other.name}'")

        _check_gradients(model, batch)


def _check_registered_name(cls) -> None:
    from importlib.metadata import entry_points

    target = f"{cls.__module__}:{cls.__qualname__}"
    eps = [ep for ep in entry_points(group="bench.models") if ep.value.replace(" ", "") == target]
    assert eps, (f"{cls.name}: no 'bench.models' entry point points at {target} (install the package, "
                 "or pass registered=False)")
    wrong = [ep.name for ep in eps if ep.name != cls.name]
    assert not wrong, f"{target} is registered as {', '.join(wrong)} but its name is '{cls.name}'"


def _assert_same(a, b, what: str) -> None:
    """Every array of two Predictions is bit-identical."""
    for name in ("mu", "sigma", "rho", "probs", "lat_probs", "lon_probs", "mode_maneuvers"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), f"{what}: {name} is missing in one of the predictions"
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=f"{what}: {name} differs")
    assert set(a.extras) == set(b.extras), f"{what}: extras {sorted(a.extras)} vs {sorted(b.extras)}"
    for name in a.extras:
        np.testing.assert_array_equal(a.extras[name], b.extras[name], err_msg=f"{what}: extras[{name!r}] differs")


def _check_gradients(model, batch: Batch) -> None:
    """Torch models: every trainable parameter of a fresh network gets a non-zero gradient."""
    from benchmark.training import PHASES, TensorBatch, TorchPredictor

    if not isinstance(model, TorchPredictor):
        return
    import torch

    torch.manual_seed(model.context.seed)
    network = model.build_network().to(model.device)
    network.train()
    inputs = TensorBatch.from_batch(batch, model.device)
    params = {name: p for name, p in network.named_parameters() if p.requires_grad}
    assert params, f"{model.name}: the network has no trainable parameter"
    reached = set()
    for phase in PHASES:
        network.zero_grad(set_to_none=True)
        loss = model.loss(network(inputs), inputs, phase)
        assert torch.isfinite(loss), f"{model.name}: the {phase} loss is {loss.item()}"
        loss.backward()
        for name, p in params.items():
            if p.grad is not None:
                assert torch.isfinite(p.grad).all(), f"{model.name}: {phase} gradient of {name} is not finite"
                if bool(p.grad.ne(0).any()):
                    reached.add(name)
    dead = sorted(set(params) - reached)
    assert not dead, f"{model.name}: no gradient reaches {', '.join(dead)} (a dead module?)"


class _Other(Predictor):
    """A stand-in model whose saved file another model must refuse to load."""

    name = "check-predictor-other-model"

    def fit(self, train, val):
        return self

    def predict(self, batch):
        raise NotImplementedError

    def get_state(self) -> dict:
        return {}

    def set_state(self, state: dict) -> None:
        pass
