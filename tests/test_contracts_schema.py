"""Track-table validator, Prediction validation, protocol overrides and the index cache."""

import numpy as np
import pandas as pd
import pytest

from benchmark.cache import cache_root, load_or_build
from benchmark.contracts import Prediction, PredictionError
from benchmark.data.ngsim import NgsimAdapter
from benchmark.data.schema import TRACK_DTYPES, validate_tracks
from benchmark.errors import BadInput, BenchError
from benchmark.protocol import Protocol, with_overrides


def table(n=3):
    return pd.DataFrame({c: pd.Series(np.arange(n), dtype=d) for c, d in TRACK_DTYPES.items()}).assign(
        recording=np.ones(n, np.int64), vehicle_id=np.ones(n, np.int64), length=4.0, width=2.0)


def test_validator_accepts_a_good_table():
    validate_tracks(table())


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.drop(columns="lane"), "missing columns ['lane']"),
    (lambda t: t.astype({"frame": "float64"}), "column frame: expected dtype int64"),
    (lambda t: t.assign(frame=[0, 1, 1]), "recording 1, vehicle 1, frame 1: duplicate (recording, vehicle_id, frame)"),
    (lambda t: t.assign(frame=[0, 2, 1]), "frame 1: frames not increasing within a vehicle (frame 1 follows 2)"),
    (lambda t: t.assign(x=[0.0, np.nan, 1.0]), "recording 1, vehicle 1, frame 1: non-finite x (nan)"),
    (lambda t: t.assign(frame=[0, 1, 3]), "frame 3: frame 3 follows frame 1 of the same vehicle: a gap"),
])
def test_validator_names_the_problem(edit, message):
    with pytest.raises(BadInput, match=None) as info:
        validate_tracks(edit(table()))
    assert message in str(info.value)


def good_prediction(n=2, k=3, t=4):
    return dict(mu=np.zeros((n, k, t, 2)), sigma=np.ones((n, k, t, 2)), rho=np.zeros((n, k, t)),
                probs=np.full((n, k), 1 / k))


@pytest.mark.parametrize("field, value, message", [
    ("sigma", -np.ones((2, 3, 4, 2)), "sigma must be > 0"),
    ("rho", np.ones((2, 3, 4)), "rho must lie in"),
    ("probs", np.ones((2, 3)), "sum to 1"),
    ("mu", np.full((2, 3, 4, 2), np.nan), "mu has non-finite"),
    ("rho", np.zeros((2, 3)), "rho must have shape (2, 3, 4)"),
])
def test_prediction_rejects_bad_arrays(field, value, message):
    arrays = good_prediction()
    arrays[field] = value
    with pytest.raises(PredictionError) as info:
        Prediction(**arrays)
    assert message in str(info.value)


def test_prediction_checks_sample_and_step_counts():
    pred = Prediction(**good_prediction())
    with pytest.raises(PredictionError, match="expected 5 samples"):
        pred.validate(n=5)
    with pytest.raises(PredictionError, match="expected 25 future steps"):
        pred.validate(steps=25)


def test_overrides_parse_types_and_rename():
    p = with_overrides(Protocol(), {"accel_ratio": "1.25", "num_lon": "3", "horizon_steps": "4,9"})
    assert (p.accel_ratio, p.num_lon, p.horizon_steps) == (1.25, 3, (4, 9))
    assert p.name.startswith("deo2018+")
    with pytest.raises(BenchError, match="--set num_lon=three"):
        with_overrides(Protocol(), {"num_lon": "three"})


def test_override_order_does_not_change_the_protocol_name():
    one = with_overrides(Protocol(), {"context_vehicles": "all", "split_folds": "5", "split_fold": "2"})
    other = with_overrides(Protocol(), {"split_fold": "2", "context_vehicles": "all", "split_folds": "5"})
    assert one.name == other.name == "deo2018+split_folds=5,split_fold=2,context_vehicles=all"
    assert one.to_dict() == other.to_dict()


def test_cache_hit_rebuild_and_key(ngsim_dir):
    adapter = NgsimAdapter()
    tracks, index, meta = load_or_build(adapter, ngsim_dir, {}, Protocol(), progress=False)
    assert isinstance(index.row, np.memmap)                       # memory-mapped from .npy
    dirs = list((cache_root() / "index").iterdir())
    assert len(dirs) == 1
    _, again, meta2 = load_or_build(adapter, ngsim_dir, {}, Protocol(), progress=False)
    assert meta2["key"] == meta["key"] and np.array_equal(again.nbr_rows, index.nbr_rows)
    # scoring-only fields share the index; shaping fields do not
    assert load_or_build(adapter, ngsim_dir, {}, Protocol(horizon="window"), progress=False)[2]["key"] == meta["key"]
    other = load_or_build(adapter, ngsim_dir, {}, Protocol(lat_window=20), progress=False)[2]["key"]
    assert other != meta["key"]
    stamp = (dirs[0] / "index.row.npy").stat().st_mtime_ns
    load_or_build(adapter, ngsim_dir, {}, Protocol(), rebuild=True, progress=False)
    assert (dirs[0] / "index.row.npy").stat().st_mtime_ns != stamp
    # a changed raw file changes the fingerprint, so the cache is not reused
    path = next(ngsim_dir.iterdir())
    path.write_text(path.read_text().replace("500.000", "501.000", 1))
    assert load_or_build(adapter, ngsim_dir, {}, Protocol(), progress=False)[2]["key"] != meta["key"]
