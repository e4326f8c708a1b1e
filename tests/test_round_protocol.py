"""The roundabout protocol (round2024): ego-heading frame, nearest-k slots, turn labels.

Tiny track tables are built by hand at 10 Hz (frame = row); every expected value is worked out in
the comments. Axes of the tables: x east, y north, as in the rounD adapter's output.
"""

import math

import numpy as np
import pandas as pd
import pytest

from benchmark.data.base import TrackData
from benchmark.data.schema import TRACK_DTYPES, sort_tracks, validate_tracks
from benchmark.errors import BenchError
from benchmark.protocol import get_protocol
from benchmark.windowing import build_index, split_sets, to_heading_frame

# every vehicle in the training split, so that neighbours are always of the ego's split
ROUND = get_protocol("round2024").replace(split_fractions=(1.0, 1.0))


def track_data(vehicles: dict) -> TrackData:
    """{(recording, vehicle_id): (frames, x, y)} -> a validated TrackData, lane 0, 10 Hz."""
    parts = []
    for (rec, vid), (frames, x, y) in vehicles.items():
        frames = np.asarray(frames)
        n = len(frames)
        parts.append(pd.DataFrame({
            "recording": rec, "vehicle_id": vid, "frame": frames, "t": frames / 10.0,
            "x": np.broadcast_to(x, n).astype(float), "y": np.broadcast_to(y, n).astype(float),
            "lane": 0, "speed": 0.0, "accel": 0.0, "length": 4.0, "width": 1.8, "vclass": 2}))
    tracks = sort_tracks(pd.concat(parts, ignore_index=True).astype(TRACK_DTYPES))
    recordings = {rec: {"location": "round-1", "source": f"{rec:02d}_tracks.csv"}
                  for rec in {k[0] for k in vehicles}}
    return TrackData(validate_tracks(tracks), recordings, {})


def sample(tracks, index, vid, frame, rec=1):
    """Position of the sample of vehicle `vid` at `frame` in the index."""
    hit = (tracks.recording[index.row] == rec) & (tracks.vehicle[index.row] == vid)
    (pos,) = np.flatnonzero(hit & (tracks.frame[index.row] == frame))
    return pos


def gather_one(tracks, index, protocol, vid, frame):
    """The batch of one sample (all vehicles are in the training split)."""
    train = split_sets(tracks, index, protocol)["train"]
    where = np.flatnonzero(train.positions == sample(tracks, index, vid, frame))
    return train.gather(where)


def circle(frames, radius, omega, phase=0.0):
    """x, y of a vehicle on a circle round (0, 0): angle phase + omega * t (rad/s, >0 = ccw)."""
    angle = phase + omega * np.asarray(frames) / 10.0
    return radius * np.cos(angle), radius * np.sin(angle)


FRAMES = np.arange(100)


def test_vehicle_driving_west_gets_its_future_along_plus_y():
    # 10 m/s toward -x: heading pi, the ego's right is +y (north)
    data = track_data({(1, 1): (FRAMES, 100.0 - FRAMES, 5.0)})
    tracks, index = build_index(data, ROUND)
    pos = sample(tracks, index, 1, 50)
    assert index.heading[pos] == pytest.approx(math.pi)
    batch = gather_one(tracks, index, ROUND, 1, 50)
    steps = np.arange(1, 21) * 2.0                       # 2 frames = 2 m per future step
    np.testing.assert_allclose(batch.fut[0], np.stack([np.zeros(20), steps], 1), atol=1e-5)
    np.testing.assert_allclose(batch.hist[0, :, 1], np.arange(-10, 1) * 2.0, atol=1e-5)
    np.testing.assert_allclose(batch.hist[0, :, 0], 0.0, atol=1e-5)


def test_rotation_is_a_rotation_not_a_mirror():
    # heading 45 deg: ahead (1, 1)/sqrt2 -> +y, the right (1, -1)/sqrt2 -> +x, left (-1, 1) -> -x
    offsets = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0]]) / math.sqrt(2)
    out = to_heading_frame(offsets, np.full(3, math.pi / 4))
    np.testing.assert_allclose(out, [[0, 1], [1, 0], [-1, 0]], atol=1e-12)
    # an undefined heading leaves the offsets exactly as they are
    assert (to_heading_frame(offsets, np.full(3, np.nan)) == offsets).all()


def test_standing_vehicle_keeps_the_heading_it_had_when_it_last_moved():
    # vehicle 1 drives east 1 m per frame for frames 0..29, then stands at x = 29 until frame 99.
    # At frame 60 the latest row with >= 0.5 m travelled to it is frame 28 (travelled 28 <= 28.5):
    # displacement (1, 0) -> heading 0. Vehicle 2 never moves: no heading, axes left as they are.
    x1 = np.minimum(FRAMES, 29).astype(float)
    data = track_data({(1, 1): (FRAMES, x1, 0.0), (1, 2): (FRAMES, 50.0, 50.0)})
    tracks, index = build_index(data, ROUND)
    assert index.heading[sample(tracks, index, 1, 60)] == pytest.approx(0.0)
    assert index.heading[sample(tracks, index, 1, 25)] == pytest.approx(0.0)
    assert np.isnan(index.heading[sample(tracks, index, 2, 60)])
    # at frame 22 (moving), the future 23..29 lies ahead: +y in the heading frame; then it stands
    batch = gather_one(tracks, index, ROUND, 1, 22)
    expected_ahead = np.minimum(np.arange(1, 21) * 2.0, 7.0)
    np.testing.assert_allclose(batch.fut[0, :, 1], expected_ahead, atol=1e-5)
    np.testing.assert_allclose(batch.fut[0, :, 0], 0.0, atol=1e-5)


def slot_fixture():
    """Ego 1 drives west (heading pi) through (0, 0) at frame 50; the others stand still.

    In the ego frame (right = +y world, ahead = -x world): dx = y, dy = -x. Band 3.5 m, radius 30 m,
    cell = 60 / 12 = 5 m, cell index round((dy + 30) / 5), slot = column * 13 + cell.
      2 A (-10, 0.5):  dist 10.012, dx 0.5 same, dy 10 -> cell 8, slot 21 (wins: nearest eligible)
      3 B (-11, -0.5): dist 11.011, dx -0.5 same, dy 11 -> cell round(8.2) = 8, slot 21 (loses)
      4 C (18, 24):    dist exactly 30 -> outside (the radius is exclusive)
      5 D (17.99, 24): dist 29.99, dx 24 right, dy -17.99 -> cell round(2.402) = 2, slot 28
      6 E (0, -35):    dist 35 -> outside
      7 F (-9.5, 0):   nearest in slot 21 but appears at frame 40: 10 rows of history < 20 -> unusable
      8 G (0, 4):      dist 4, dx 4 right, dy 0 -> cell 6, slot 32
      9 H (5, -3.6):   dist 6.16, dx -3.6 left, dy -5 -> cell 5, slot 5
     recording 2 holds a vehicle at A's place: another recording, never a neighbour.
    """
    standing = {2: (-10, 0.5), 3: (-11, -0.5), 4: (18, 24), 5: (17.99, 24), 6: (0, -35), 8: (0, 4),
                9: (5, -3.6)}
    vehicles = {(1, vid): (FRAMES, x, y) for vid, (x, y) in standing.items()}
    vehicles[(1, 1)] = (FRAMES, 50.0 - FRAMES, 0.0)
    vehicles[(1, 7)] = (np.arange(40, 100), -9.5, 0.0)
    vehicles[(2, 1)] = (FRAMES, -10.0, 0.5)
    return track_data(vehicles)


def occupied(tracks, index, vid, frame):
    grid = index.nbr_rows[sample(tracks, index, vid, frame)]
    return {int(c): int(tracks.vehicle[grid[c]]) for c in np.flatnonzero(grid >= 0)}


def test_nearest_k_slots_contested_slot_and_radius_edge():
    tracks, index = build_index(slot_fixture(), ROUND)
    assert occupied(tracks, index, 1, 50) == {21: 2, 28: 5, 32: 8, 5: 9}
    batch = gather_one(tracks, index, ROUND, 1, 50)
    # the neighbour in slot 32 (G at world (0, 4)) is 4 m to the ego's right at t, in the ego frame
    np.testing.assert_allclose(batch.nbrs[0, 32, -1], [4.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(batch.nbrs[0, 21, -1], [0.5, 10.0], atol=1e-5)
    assert batch.nbr_mask[0].sum() == 4


def test_nearest_k_keeps_only_the_k_nearest():
    tracks, index = build_index(slot_fixture(), ROUND.replace(neighbour_k=2))
    assert occupied(tracks, index, 1, 50) == {32: 8, 5: 9}          # G (4 m) and H (6.16 m)


def test_nearest_k_in_the_road_frame_uses_the_table_axes():
    # no rotation: dx = x, dy = y. A (-10, 0.5): dx -10 left, dy 0.5 -> cell round(6.1) = 6, slot 6;
    # B (-11, -0.5) -> left, cell round(5.9) = 6, slot 6 (A nearer wins); D (17.99, 24) right,
    # cell round(10.8) = 11, slot 37; G (0, 4) same, cell round(6.8) = 7, slot 20;
    # H (5, -3.6) right, cell round(5.28) = 5, slot 31
    tracks, index = build_index(slot_fixture(), ROUND.replace(frame="road"))
    assert occupied(tracks, index, 1, 50) == {6: 2, 37: 5, 20: 8, 31: 9}
    assert len(index.heading) == 0


def test_turn_labels_left_right_keep_and_beyond_half_a_turn():
    # circles round (0, 0), radius 20 m. The chord heading over 2 frames lags the tangent by a
    # constant, so the turn over the 40-row window is exactly omega * 4 s:
    #   1: +35 deg / 4 s -> left;  2: -35 deg / 4 s -> right;  3: +25 deg / 4 s -> keep;
    #   4: 1 rad/s -> +229 deg: still left (a wrapped difference of headings would say right).
    # Labels of samples t <= 59 use the full window (last frame 99 >= t + 40).
    rates = {1: math.radians(35) / 4, 2: -math.radians(35) / 4, 3: math.radians(25) / 4, 4: 1.0}
    data = track_data({(1, vid): (FRAMES, *circle(FRAMES, 20.0, w, phase=vid)) for vid, w in rates.items()})
    tracks, index = build_index(data, ROUND)
    for vid, label, subset in ((1, 1, 2), (2, 2, 3), (3, 0, 0), (4, 1, 2)):
        at = [sample(tracks, index, vid, f) for f in range(20, 60)]
        assert (index.lat[at] == label).all(), vid
        assert (index.subset[at] == subset).all(), vid
    # near the end the window is cut at the last row: vehicle 1 at t = 90 turns 35 deg * 9/40 -> keep
    assert index.lat[sample(tracks, index, 1, 90)] == 0


def test_longitudinal_labels_follow_the_path_not_y():
    # constant 10 m/s on a circle: the path speed ratio is 1 (normal) everywhere, although the
    # speed along y changes sign (the y-based rule would call many samples braking)
    data = track_data({(1, 1): (FRAMES, *circle(FRAMES, 20.0, 0.5))})
    tracks, index = build_index(data, ROUND)
    assert (index.lon == 0).all()
    _, by_y = build_index(data, ROUND.replace(lon_rule="speed-ratio"))
    assert (by_y.lon != 0).any()


def test_unknown_rule_is_a_clear_error():
    data = track_data({(1, 1): (FRAMES, 0.0, FRAMES * 1.0)})
    with pytest.raises(BenchError, match="frame 'polar' is not one of road, ego-heading"):
        build_index(data, ROUND.replace(frame="polar"))
    with pytest.raises(BenchError, match="neighbour_k 40 must be in 1..39"):
        build_index(data, ROUND.replace(neighbour_k=40))


ROUND_TRACK_HEADER = ("recordingId,trackId,frame,trackLifetime,xCenter,yCenter,heading,width,length,"
                      "xVelocity,yVelocity,xAcceleration,yAcceleration,lonVelocity,latVelocity,"
                      "lonAcceleration,latAcceleration")


def write_round_recording(directory, number=1, vehicles=12, seconds=12.0, rate=25):
    """A rounD recording in the raw CSV format: cars circling counter-clockwise on four rings of
    radius 14, 16, 18, 20 m at 6, 7, 8, 9 m/s, entering 0.5 s apart (never touching), plus one
    bicycle (dropped by the adapter)."""
    rows, meta = [], []
    for vid in range(vehicles + 1):
        frames = np.arange(int(vid * rate * 0.5), int(vid * rate * 0.5 + seconds * rate))
        ring = vid % 4
        speed, radius = 6.0 + ring, 14.0 + 2 * ring
        angle = vid * 0.7 + speed / radius * (frames - frames[0]) / rate
        x, y = radius * np.cos(angle), radius * np.sin(angle)
        heading = np.degrees(angle + np.pi / 2) % 360
        vx, vy = -speed * np.sin(angle), speed * np.cos(angle)
        cls = "bicycle" if vid == vehicles else "car"
        for k, f in enumerate(frames):
            rows.append(f"{number},{vid},{f},{k},{x[k]:.5f},{y[k]:.5f},{heading[k]:.5f},1.8,4.0,"
                        f"{vx[k]:.5f},{vy[k]:.5f},0,0,{speed:.5f},0,0,0")
        meta.append(f"{number},{vid},{frames[0]},{frames[-1]},{len(frames)},1.8,4.0,{cls}")
    stem = directory / f"{number:02d}"
    (directory / f"{stem.name}_tracks.csv").write_text("\n".join([ROUND_TRACK_HEADER] + rows) + "\n")
    (directory / f"{stem.name}_tracksMeta.csv").write_text(
        "\n".join(["recordingId,trackId,initialFrame,finalFrame,numFrames,width,length,class"] + meta) + "\n")
    (directory / f"{stem.name}_recordingMeta.csv").write_text(
        "recordingId,locationId,frameRate,speedLimit\n" f"{number},1,{rate},13.89\n")


def test_end_to_end_run_on_a_generated_round_recording(tmp_path):
    from benchmark.runner import RunConfig, run

    data_dir = tmp_path / "round"
    data_dir.mkdir()
    write_round_recording(data_dir)
    results = run(RunConfig(models=["cv", "immkf"], dataset="round", data_dir=str(data_dir),
                            protocol="round2024", progress=False, n_boot=5, out=tmp_path / "runs",
                            sets={"immkf.max_evals": "60"}))     # a short fit: this checks running, not skill
    assert [r["model"] for r in results] == ["cv", "immkf"]
    for r in results:
        assert r["horizons_s"] == [1.0, 2.0, 3.0, 4.0]
        overall = r["splits"]["overall"]
        assert all(np.isfinite(overall["rmse_m"]))
        counts = {name: r["splits"][name]["n_samples"] for name in ("keep", "merge", "left", "right")}
        # circling counter-clockwise never turns right; a full 4 s window turns speed / radius * 4 s
        # >= 1.7 rad (left); only windows cut short by the track's end can stay under 30 deg (keep)
        assert counts["merge"] == counts["right"] == 0
        assert counts["left"] > counts["keep"] and counts["left"] + counts["keep"] == overall["n_samples"]
    cv = results[0]["splits"]["overall"]["rmse_m"]
    assert cv[0] < cv[-1]           # a straight-line forecast drifts off the circle with the horizon


def test_older_neighbour_field_spellings_are_accepted():
    from benchmark.protocol import Protocol, with_overrides

    renamed = with_overrides(ROUND, {"neighbor_k": "5", "neighbour_radius_m": "20"})
    assert renamed.neighbour_k == 5 and renamed.neighbour_radius_m == 20.0
    assert renamed.name == "round2024+neighbour_radius_m=20,neighbour_k=5"       # declared order
    stored = {**ROUND.to_dict(), "neighbor_k": 7}
    del stored["neighbour_k"]
    assert Protocol.from_dict(stored) == ROUND.replace(neighbour_k=7)
