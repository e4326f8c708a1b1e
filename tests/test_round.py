"""rounD adapter on a hand-made recording (tests/fixtures/round/02_*).

Tracks (25 Hz frames f):
  0 car      4.0 long, heading 0 deg,   centre (10 + 0.4 f, -5),            frames 0..29
  1 truck   10.0 long, heading 90 deg,  centre (20, -30 + 0.3 f),           frames 3..27
  2 trailer  behind the truck                                             (dropped)
  3 pedestrian                                                            (dropped)
  4 van      5.0 long, heading 135 deg, centre (-2, 3) + 0.2 f (cos, sin),  frames 5..24
  5 bicycle                                                               (dropped)
10 Hz sample k sits at native frame f = 2.5 k (the recording starts at frame 0).
"""

from pathlib import Path

import numpy as np
import pytest

from benchmark.data.round import RoundAdapter
from tests.fixture_tools import copy_fixture, rewrite
from tests.fixture_tools import load_error as _load_error

FIXTURE = Path(__file__).parent / "fixtures" / "round"


@pytest.fixture(scope="module")
def data():
    return RoundAdapter().load(FIXTURE, {}, progress=False)


def track(data, vid):
    return data.tracks[data.tracks.vehicle_id == vid]


def test_only_motor_vehicles_are_kept(data):
    assert sorted(data.tracks.vehicle_id.unique()) == [0, 1, 4]
    assert data.meta["dropped_tracks"] == {2: {"trailer": 1, "pedestrian": 1, "bicycle": 1}}
    assert (data.tracks.lane == 0).all() and data.meta["lanes"] is False
    assert data.location_of(2) == "round-1"
    assert track(data, 1).vclass.unique().tolist() == [3]


def test_front_centre_and_10hz_frames(data):
    car = track(data, 0)
    assert car.frame.tolist() == list(range(12))                 # 0 .. 1.16 s
    k = car.frame.to_numpy()
    np.testing.assert_allclose(car.x, 10 + 0.4 * 2.5 * k + 2.0)  # centre + half the length along +x
    np.testing.assert_allclose(car.y, -5.0)
    np.testing.assert_allclose(car.t, 0.1 * k)
    truck = track(data, 1)
    assert truck.frame.tolist() == list(range(2, 11))            # 0.12 .. 1.08 s
    np.testing.assert_allclose(truck.x, 20.0, atol=1e-12)
    np.testing.assert_allclose(truck.y, -30 + 0.75 * truck.frame.to_numpy() + 5.0)
    np.testing.assert_allclose(truck.speed, 7.5)
    np.testing.assert_allclose(truck.accel, 0.5)


def test_diagonal_heading(data):
    van = track(data, 4)
    assert van.frame.tolist() == list(range(2, 10))              # 0.2 .. 0.96 s
    along = 0.2 * 2.5 * van.frame.to_numpy() + 2.5               # travelled + half the length
    np.testing.assert_allclose(van.x, -2 - along / np.sqrt(2), atol=1e-4)
    np.testing.assert_allclose(van.y, 3 + along / np.sqrt(2), atol=1e-4)


# ---------------------------------------------------------------- bad input

@pytest.fixture
def copy(tmp_path):
    return copy_fixture(FIXTURE, tmp_path)


def load_error(directory):
    return _load_error(RoundAdapter(), directory)


def test_unknown_class(copy):
    rewrite(copy / "02_tracksMeta.csv", 3, lambda s: s.replace("truck", "tram"))
    err = load_error(copy)
    assert (err.line, err.column) == (3, 8) and "'tram'" in str(err)


def test_missing_column(copy):
    rewrite(copy / "02_tracks.csv", 1, lambda s: s.replace("heading", "yaw"))
    err = load_error(copy)
    assert err.line == 1 and "heading" in str(err)


def test_short_row(copy):
    rewrite(copy / "02_tracks.csv", 10, lambda s: s[: s.rindex(",")])
    err = load_error(copy)
    assert err.line == 10 and "expected 17" in str(err) and "found 16" in str(err)


def test_non_numeric_heading(copy):
    rewrite(copy / "02_tracks.csv", 4, lambda s: ",".join(s.split(",")[:6] + ["north"] + s.split(",")[7:]))
    err = load_error(copy)
    assert (err.line, err.column) == (4, 7) and "'north'" in str(err)


def test_recording_id_mismatch(copy):
    rewrite(copy / "02_tracks.csv", 6, lambda s: "3" + s[1:])
    err = load_error(copy)
    assert (err.line, err.column) == (6, 1) and "file number 2" in str(err)


def test_empty_tracks_file(copy):
    (copy / "02_tracks.csv").write_text("")
    err = load_error(copy)
    assert err.line == 1 and "empty file" in str(err)


def test_header_only(copy):
    rewrite(copy / "02_tracks.csv", 1, lambda s: s)
    path = copy / "02_tracks.csv"
    path.write_text(path.read_text().splitlines()[0] + "\n")
    err = load_error(copy)
    assert err.line == 2 and "no data rows" in str(err)
