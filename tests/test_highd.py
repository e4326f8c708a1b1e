"""highD adapter on a hand-made recording (tests/fixtures/highd/01_*).

The fixture's four vehicles move in closed form (25 Hz native frames f = 1, 2, ...):
  1  direction 2 (+x), car 4.0 x 2.0, top-left x = 10 + (f - 1), y = 20, laneId 5
  2  direction 2 (+x), truck 12.0 x 2.5, top-left x = 50 + 0.01 f^2, centre y = 20.25 + 0.1 (f - 5),
     laneId 5 while the centre is above the marking at 21.75, then 6
  3  direction 1 (-x), car 5.0 x 2.0, top-left x = 300 - 0.8 (f - 1), y = 12.5, laneId 3
  4  direction 1 (-x), car 4.5 x 2.0, top-left x = 280 - (f - 10), y = 8.5, laneId 2
Markings: upper 8.0;11.75;15.5 (laneIds 2, 3), lower 18.0;21.75;25.5 (laneIds 5, 6).
10 Hz sample k sits at native frame f = 1 + 2.5 k.
"""

from pathlib import Path

import numpy as np
import pytest

from benchmark.data.highd import HighDAdapter
from benchmark.errors import BadInput
from tests.fixture_tools import copy_fixture, rewrite
from tests.fixture_tools import load_error as _load_error

FIXTURE = Path(__file__).parent / "fixtures" / "highd"


@pytest.fixture(scope="module")
def data():
    return HighDAdapter().load(FIXTURE, {}, progress=False)


def vehicle(data, recording, vid):
    t = data.tracks
    return t[(t.recording == recording) & (t.vehicle_id == vid)]


def test_each_direction_is_its_own_recording(data):
    assert sorted(data.recordings) == [1, 2]
    assert data.recordings[1]["driving_direction"] == 1 and data.recordings[2]["driving_direction"] == 2
    assert data.location_of(1) == "highd-2"
    by_rec = data.tracks.groupby("recording").vehicle_id.unique()
    assert sorted(by_rec[1]) == [3, 4] and sorted(by_rec[2]) == [1, 2]


def test_resampled_to_10hz_frames_inside_each_track(data):
    # vehicle 1: native frames 1..30 = 0 .. 1.16 s -> k = 0..11; vehicle 4: 10..35 = 0.36..1.36 s -> 4..13
    assert vehicle(data, 2, 1).frame.tolist() == list(range(12))
    assert vehicle(data, 1, 4).frame.tolist() == list(range(4, 14))
    v2 = vehicle(data, 2, 2)                       # frames 5..40 = 0.16..1.56 s -> k = 2..15
    assert v2.frame.tolist() == list(range(2, 16))
    np.testing.assert_allclose(v2.t, v2.frame * 0.1)


def test_lower_carriageway_front_centre_and_lateral(data):
    v1 = vehicle(data, 2, 1)
    k = v1.frame.to_numpy()
    # front = top-left x + length = 10 + 2.5 k + 4; lateral = centre y 21 - marking 18
    np.testing.assert_allclose(v1.y, 14 + 2.5 * k)
    np.testing.assert_allclose(v1.x, 3.0)
    assert (v1.lane == 1).all()
    np.testing.assert_allclose(v1.speed, 25.0)
    assert (v1.length == 4.0).all() and (v1.width == 2.0).all() and (v1.vclass == 2).all()


def test_upper_carriageway_is_mirrored(data):
    v3 = vehicle(data, 1, 3)
    k = v3.frame.to_numpy()
    # driving -x: front is the top-left x itself, longitudinal = -x = 2 k - 300, grows with time
    np.testing.assert_allclose(v3.y, 2.0 * k - 300)
    # lateral from the driver's left edge (the largest upper marking 15.5): 15.5 - 13.5
    np.testing.assert_allclose(v3.x, 2.0)
    np.testing.assert_allclose(v3.speed, 20.0)
    np.testing.assert_allclose(v3.accel, 0.5)     # xAcceleration -0.5 toward -x = speeding up
    assert (v3.lane == 1).all()                    # laneId 3 borders the median
    v4 = vehicle(data, 1, 4)
    np.testing.assert_allclose(v4.x, 6.0)          # 15.5 - 9.5
    assert (v4.lane == 2).all()                    # laneId 2 is the outer (right) lane
    np.testing.assert_allclose(v4.y, 2.5 * v4.frame.to_numpy() - 289)


def test_linear_interpolation_between_native_frames(data):
    v2 = vehicle(data, 2, 2).set_index("frame")
    # k = 3 -> f = 8.5: mean of the top-left x at f = 8 and 9, plus the 12 m length
    assert v2.y[3] == pytest.approx((50 + 0.64 + 50 + 0.81) / 2 + 12)
    assert v2.y[4] == pytest.approx(50 + 1.21 + 12)  # f = 11 exactly
    f = 1 + 2.5 * v2.index.to_numpy()
    np.testing.assert_allclose(v2.x, 20.25 + 0.1 * (f - 5) - 18.0)   # linear in f: exact
    np.testing.assert_allclose(v2.speed, 0.5 * f)


def test_lane_change_is_held_from_the_previous_native_frame(data):
    lanes = vehicle(data, 2, 2).set_index("frame").lane
    # laneId 6 from native frame 20 on (centre 21.75); k = 7 is f = 18.5, k = 8 is f = 21
    assert lanes[7] == 1 and lanes[8] == 2
    assert lanes.is_monotonic_increasing


def test_recordings_option_and_files():
    adapter = HighDAdapter()
    assert [p.name for p in adapter.files(FIXTURE, {})] == [
        "01_tracks.csv", "01_tracksMeta.csv", "01_recordingMeta.csv"]
    with pytest.raises(BadInput, match=r"recordings \[3\] not found"):
        adapter.files(FIXTURE, {"recordings": "1,3"})


# ---------------------------------------------------------------- bad input

@pytest.fixture
def copy(tmp_path):
    return copy_fixture(FIXTURE, tmp_path)


def load_error(directory):
    return _load_error(HighDAdapter(), directory)


def test_missing_column_names_the_header(copy):
    rewrite(copy / "01_tracks.csv", 1, lambda s: s.replace(",laneId", ",lane"))
    err = load_error(copy)
    assert err.line == 1 and "laneId" in str(err) and "01_tracks.csv" in str(err)


def test_wrong_field_count_names_the_line(copy):
    rewrite(copy / "01_tracks.csv", 7, lambda s: s + ",9")
    err = load_error(copy)
    assert err.line == 7 and "expected 25" in str(err) and "found 26" in str(err)


def test_non_numeric_field_names_line_and_column(copy):
    rewrite(copy / "01_tracks.csv", 5, lambda s: ",".join(["5", s.split(",")[1], "abc"] + s.split(",")[3:]))
    err = load_error(copy)
    assert (err.line, err.column) == (5, 3) and "'abc'" in str(err)


def test_empty_file(copy):
    (copy / "01_tracksMeta.csv").write_text("")
    err = load_error(copy)
    assert err.line == 1 and "empty file" in str(err) and "01_tracksMeta.csv" in str(err)


def test_lane_id_outside_the_carriageway(copy):
    rewrite(copy / "01_tracks.csv", 2, lambda s: s[: s.rindex(",")] + ",4")   # 4 = the median strip
    err = load_error(copy)
    assert err.line == 2 and err.column == 25 and "laneId 4" in str(err)


def test_frame_gap_within_a_track(copy):
    path = copy / "01_tracks.csv"
    lines = path.read_text().splitlines()
    gap = next(i for i, s in enumerate(lines) if s.startswith("12,1,"))
    path.write_text("\n".join(lines[:gap] + lines[gap + 1:]) + "\n")
    err = load_error(copy)
    assert "frame 13 of track 1" in str(err)


def test_vehicle_missing_from_tracks_meta(copy):
    rewrite(copy / "01_tracksMeta.csv", 5, lambda s: "9" + s[1:])
    err = load_error(copy)
    assert "vehicle id 4 is not in 01_tracksMeta.csv" in str(err)


def test_bad_lane_markings(copy):
    rewrite(copy / "01_recordingMeta.csv", 2, lambda s: s.replace("8.00;11.75", "8.00;x"))
    err = load_error(copy)
    assert err.line == 2 and err.column == 14


def test_fractional_frame(copy):
    rewrite(copy / "01_tracks.csv", 3, lambda s: "1.5" + s[s.index(","):])
    err = load_error(copy)
    assert (err.line, err.column) == (3, 1) and "whole number in frame" in str(err)
