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


def check_adapter(cls, data_dir, options: dict | None = None, protocol: Protocol | None = None) -> None:
    """Check that a `DatasetAdapter` subclass keeps the adapter contract on the files in `data_dir`
    (a small valid fixture of the format); AssertionError says what broke::

        from benchmark.testing import check_adapter

        def test_contract(tmp_path):
            check_adapter(MyAdapter, write_my_fixture(tmp_path))

    - declared hooks: `name` set, `option_names` a tuple of strings, the flags booleans; an
      unavailable adapter has an `unavailable_reason` and refuses `files` and `load` with a
      BenchError (nothing more is checked);
    - `files` lists existing files, in the same order every time;
    - schema: `load` gives a TrackData whose table passes `benchmark.data.schema.validate_tracks`,
      has exactly the canonical columns in order, is sorted by (recording, vehicle_id, frame), is
      not empty, and names every recording of the table in `recordings`;
    - units: per recording one time step per frame; |speed| agrees with the displacement between
      consecutive rows (median ratio in 0.8..1.25: a foot or km/h left unconverted is 3.3 or 3.6);
      median vehicle length in 2..20 m and width in 1..5 m;
    - determinism: two loads give identical tables and recordings, two fingerprints agree, and two
      `index` calls under `protocol` (default `Protocol()`) give identical sample indexes;
    - bad input: a missing directory, an empty directory (both only if `needs_data_dir`) and the
      fixture with its first file replaced by garbage are each refused with a one-line BenchError
      (through `files`, `load` or `index`), never another exception.

    A `prewindowed` adapter is checked through `index` only (it has no track table).
    """
    import dataclasses
    import shutil
    import tempfile
    from pathlib import Path

    import pandas as pd

    from benchmark.data.base import DatasetAdapter
    from benchmark.data.schema import KEY, TRACK_COLUMNS, validate_tracks
    from benchmark.errors import BenchError
    from benchmark.tracks import TrackData

    assert isinstance(cls, type) and issubclass(cls, DatasetAdapter), f"{cls!r} is not a DatasetAdapter subclass"
    name = cls.name
    assert isinstance(name, str) and name not in ("", "?"), f"{cls.__name__}: set the class attribute name"
    assert isinstance(cls.option_names, tuple) and all(isinstance(k, str) for k in cls.option_names), \
        f"{name}: option_names must be a tuple of strings, got {cls.option_names!r}"
    for flag in ("available", "needs_data_dir", "allow_unusable_recordings", "prewindowed"):
        assert isinstance(getattr(cls, flag), bool), f"{name}: {flag} must be True or False"
    reported = cls.reported_as
    assert reported is None or (isinstance(reported, tuple) and len(reported) == 2
                                and all(isinstance(v, str) for v in reported)), \
        f"{name}: reported_as must be None or (paper dataset name, row label), got {reported!r}"
    adapter = cls()
    options = dict(options or {})
    if not adapter.available:
        assert adapter.unavailable_reason, f"{name}: an unavailable adapter must say why (unavailable_reason)"
        for call in (lambda: adapter.files(data_dir, options), lambda: adapter.load(data_dir, options, False)):
            _expect_bench_error(call, f"{name} (unavailable)")
        return
    protocol = protocol or Protocol()
    data_dir = Path(data_dir)

    files = adapter.files(data_dir, options)
    assert files and all(Path(p).is_file() for p in files), f"{name}: files() must list existing files: {files}"
    assert list(files) == list(adapter.files(data_dir, options)), f"{name}: files() lists the files in varying order"
    assert adapter.fingerprint(data_dir, options) == adapter.fingerprint(data_dir, options), \
        f"{name}: two fingerprints of the same files differ"

    if not adapter.prewindowed:
        data = adapter.load(data_dir, options, progress=False)
        assert isinstance(data, TrackData), f"{name}: load returned {type(data).__name__}, not TrackData"
        tracks = data.tracks
        assert len(tracks), f"{name}: load gave an empty table"
        assert tuple(tracks.columns) == TRACK_COLUMNS, \
            f"{name}: columns {list(tracks.columns)}, expected {TRACK_COLUMNS}"
        try:
            validate_tracks(tracks.copy(), source=f"{name} table")
        except BenchError as exc:
            raise AssertionError(f"{name}: the table breaks the schema: {exc}") from None
        keys = tracks[KEY].to_numpy()
        order = np.lexsort(keys.T[::-1])
        assert np.array_equal(order, np.arange(len(tracks))), f"{name}: rows not sorted by {KEY}"
        unnamed = set(tracks["recording"].unique().tolist()) - {int(r) for r in data.recordings}
        assert not unnamed, f"{name}: recordings {sorted(unnamed)} are not described in TrackData.recordings"
        _check_units(name, tracks)
        again = adapter.load(data_dir, options, progress=False)
        pd.testing.assert_frame_equal(tracks, again.tracks, obj=f"{name}: two loads")
        assert data.recordings == again.recordings, f"{name}: two loads describe the recordings differently"

    first = adapter.index(data_dir, options, protocol, progress=False)
    second = adapter.index(data_dir, options, protocol, progress=False)
    for part, a, b in (("tracks", first[0], second[0]), ("index", first[1], second[1])):
        for f in dataclasses.fields(a):
            np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name),
                                          err_msg=f"{name}: two index calls differ in {part}.{f.name}")

    with tempfile.TemporaryDirectory(prefix=f"check-{name}-") as tmp:
        tmp = Path(tmp)
        if adapter.needs_data_dir:       # else a missing or empty directory is one to make the data in
            _expect_bad_input(adapter, tmp / "missing", options, protocol, "a missing directory")
            (tmp / "empty").mkdir()
            _expect_bad_input(adapter, tmp / "empty", options, protocol, "an empty directory")
        broken = tmp / "broken"
        shutil.copytree(data_dir, broken)
        victim = broken / Path(files[0]).relative_to(data_dir)
        victim.write_bytes(b"\x00\xffthis is not a data file\n1,2\n")
        _expect_bad_input(adapter, broken, options, protocol, f"{victim.name} replaced by garbage")


def _check_units(name: str, tracks) -> None:
    """Plausibility of the SI units: time per frame, speed against displacement, vehicle sizes."""
    rec, veh, frame = (tracks[c].to_numpy() for c in ("recording", "vehicle_id", "frame"))
    t, x, y, speed = (tracks[c].to_numpy(float) for c in ("t", "x", "y", "speed"))
    same = (rec[1:] == rec[:-1]) & (veh[1:] == veh[:-1]) & (frame[1:] == frame[:-1] + 1)
    assert same.any(), f"{name}: no vehicle has two consecutive frames"
    dt = (t[1:] - t[:-1])[same]
    for r in np.unique(rec[1:][same]):
        steps = dt[rec[1:][same] == r]
        assert steps.min() > 0 and np.allclose(steps, steps[0], rtol=1e-3, atol=1e-6), \
            f"{name}: recording {r}: t does not advance by one fixed step per frame ({steps.min()}..{steps.max()} s)"
    moved = np.hypot((x[1:] - x[:-1])[same], (y[1:] - y[:-1])[same]) / dt
    fast = np.abs(speed[1:][same]) > 2.0
    if fast.sum() >= 10:
        ratio = float(np.median(moved[fast] / np.abs(speed[1:][same][fast])))
        assert 0.8 <= ratio <= 1.25, (f"{name}: displacement per second / speed has median {ratio:.3g}; "
                                      "expected about 1 (positions in m, speed in m/s, t in s)")
    first = np.r_[True, (rec[1:] != rec[:-1]) | (veh[1:] != veh[:-1])]
    for column, (low, high) in (("length", (2.0, 20.0)), ("width", (1.0, 5.0))):
        median = float(np.median(tracks[column].to_numpy(float)[first]))
        assert low <= median <= high, f"{name}: median vehicle {column} {median:.3g} m, expected {low}..{high} m"


def _expect_bench_error(call, what: str) -> None:
    from benchmark.errors import BenchError

    try:
        call()
    except BenchError as exc:
        assert "\n" not in str(exc), f"{what}: the error spans lines: {exc!s}"
        return
    except Exception as exc:
        raise AssertionError(f"{what}: raised {type(exc).__name__}: {exc} (expected a one-line BenchError)") from exc
    raise AssertionError(f"{what}: no error")


def _expect_bad_input(adapter, data_dir, options, protocol, what: str) -> None:
    def read():
        adapter.files(data_dir, options)
        if adapter.prewindowed:
            adapter.index(data_dir, options, protocol, progress=False)
        else:
            adapter.load(data_dir, options, progress=False)

    _expect_bench_error(read, f"{adapter.name}: {what}")
