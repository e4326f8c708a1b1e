"""CommonRoad adapter: the eight real NGSIM US-101 scenes (read in place) and hand-made networks.

What the real scenes contain (checked here, found by inspecting the files): maps US101-2, -3, -4,
each a different lanelet network and map frame. 2_1 = 2_2, 3_1 = 3_4 and 4_1 = 4_3 hold the same
obstacles with identical trajectories (40, 35 and 23 vehicles); 3_3 and 4_2 reuse some obstacle
ids and box sizes of 3_1 / 4_1 but their trajectories match at no time shift, so they stay apart.
"""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from benchmark.data import commonroad as cr
from benchmark.data.commonroad import CommonRoadAdapter
from benchmark.errors import BadInput
from tests.fixture_tools import load_error as _load_error

US101 = Path(__file__).resolve().parents[2] / "shared" / "data" / "commonroad-us101"
if not US101.is_dir():
    US101 = Path("/work/shared/data/commonroad-us101")
needs_us101 = pytest.mark.skipif(not US101.is_dir(), reason="real US-101 CommonRoad scenes not present")


@pytest.fixture(scope="module")
def data():
    return CommonRoadAdapter().load(US101, {}, progress=False)


@needs_us101
def test_one_recording_per_aligned_scene_group(data):
    rec = data.recordings
    assert [r["scenes"] for r in rec.values()] == [
        ["USA_US101-2_1_T-1.xml", "USA_US101-2_2_T-1.xml"],
        ["USA_US101-3_1_T-1.xml", "USA_US101-3_4_T-1.xml"],
        ["USA_US101-3_3_T-1.xml"],
        ["USA_US101-4_1_T-1.xml", "USA_US101-4_3_T-1.xml"],
        ["USA_US101-4_2_T-1.xml"]]
    assert [r["duplicates_merged"] for r in rec.values()] == [40, 35, 0, 23, 0]
    assert all(r["contradicting_links"] == 0 for r in rec.values())
    assert [r["location"] for r in rec.values()] == [
        "usa_us101-2", "usa_us101-3", "usa_us101-3", "usa_us101-4", "usa_us101-4"]
    assert data.tracks.groupby("recording").vehicle_id.nunique().tolist() == [40, 35, 12, 23, 10]


@needs_us101
def test_merged_vehicle_lists_both_scenes(data):
    merged = [v for v, src in data.meta["obstacles"][1].items() if ("USA_US101-2_1_T-1.xml", 468) in src]
    assert len(merged) == 1
    assert data.meta["obstacles"][1][merged[0]] == [("USA_US101-2_1_T-1.xml", 468), ("USA_US101-2_2_T-1.xml", 468)]


@needs_us101
def test_vehicle_ids_count_from_one_in_order_of_entry(data):
    first = data.tracks.groupby(["recording", "vehicle_id"]).frame.min().reset_index()
    for _, group in first.groupby("recording"):
        assert group.vehicle_id.tolist() == list(range(1, len(group) + 1))
        assert group.frame.is_monotonic_increasing


@needs_us101
def test_consecutive_10hz_frames_and_plausible_motion(data):
    t = data.tracks
    assert data.meta["rate_hz"] == pytest.approx(10.0)
    by_vehicle = t.groupby(["recording", "vehicle_id"])
    assert (by_vehicle.frame.diff().dropna() == 1).all()
    np.testing.assert_allclose(t.t, t.frame * 0.1)
    assert t.speed.between(0, 30).all() and t.speed.median() > 10      # congested-to-free US-101
    # the along-road displacement per 0.1 s agrees with the recorded speed
    dy = by_vehicle.y.diff() / 0.1
    assert (dy - t.speed).abs().median() < 0.2
    assert (t.accel.abs() < 15).all()


@needs_us101
def test_lanes_are_ordered_left_to_right(data):
    t = data.tracks
    assert (t.lane > 0).mean() > 0.99
    assert t.groupby("recording").lane.max().tolist() == [5, 6, 5, 6, 5]
    # lanes come from the lanelet topology, x from the projection: the two must agree
    median_x = t[t.lane > 0].groupby(["recording", "lane"]).x.median()
    for _, per_lane in median_x.groupby(level=0):
        widths = np.diff(per_lane.to_numpy())
        assert (widths > 1.5).all() and (widths < 6).all()


@needs_us101
def test_shifted_copy_is_aligned_and_merged():
    """A copy of 4_1 cut 20 steps later with renumbered obstacles merges back at offset 20."""
    scene = cr.read_scene(US101 / "USA_US101-4_1_T-1.xml")
    late = scene.states[scene.states.step >= 20].assign(
        step=lambda s: s.step - 20, obstacle_id=lambda s: s.obstacle_id + 1000)
    copy = cr.Scene(scene.path.with_name("late.xml"), scene.map_name, scene.dt, scene.network,
                    scene.signature, late.reset_index(drop=True))
    scenes = [scene, copy]
    links = cr.scene_links(scenes)
    assert links.edges[0, 1]["offset"] == 20
    assert len(links.edges[0, 1]["pairs"]) == late.obstacle_id.nunique()
    offsets = cr.absolute_offsets(links, {0, 1})
    assert offsets == {0: 0, 1: 20}
    states, nodes, contradicting = cr.merged_states(scenes, links, offsets)
    assert contradicting == 0
    assert states.track.nunique() == scene.states.obstacle_id.nunique()
    original = scene.states.sort_values(["obstacle_id", "step"])
    np.testing.assert_array_equal(states.sort_values(["obstacle_id", "abs_step"]).abs_step,
                                  original.step)
    ids = cr.vehicle_ids(nodes)
    assert sorted(ids) == sorted(scene.states.obstacle_id.unique())


@needs_us101
def test_three_overlapping_scenes_compose_offsets():
    """Cuts of 4_1 from step 30 and 20, listed before and after the full scene."""
    scene = cr.read_scene(US101 / "USA_US101-4_1_T-1.xml")

    def cut(first, id_shift):
        late = scene.states[scene.states.step >= first].assign(
            step=lambda s: s.step - first, obstacle_id=lambda s: s.obstacle_id + id_shift)
        return cr.Scene(scene.path, scene.map_name, scene.dt, scene.network, scene.signature,
                        late.reset_index(drop=True))

    scenes = [cut(30, 1000), scene, cut(20, 2000)]
    links = cr.scene_links(scenes)
    assert [links.edges[e]["offset"] for e in [(0, 1), (0, 2), (1, 2)]] == [-30, -10, 20]
    offsets = cr.absolute_offsets(links, {0, 1, 2})
    assert offsets == {0: 30, 1: 0, 2: 20}
    states, nodes, contradicting = cr.merged_states(scenes, links, offsets)
    assert contradicting == 0
    assert states.track.nunique() == scene.states.obstacle_id.nunique()
    assert len(states) == len(scene.states)
    # each track keeps the obstacle id of the first scene holding it: the full scene only for
    # vehicles gone before step 30
    ids = cr.vehicle_ids(nodes)
    gone_early = scene.states.groupby("obstacle_id").step.max() < 30
    assert (ids >= 1000).sum() == (~gone_early).sum()


# ---------------------------------------------------------------- hand-made lanelet network

def straight_lanelet(lid, start, u, r, length, **adj):
    centre = np.stack([start, start + length * u])
    return _lanelet(lid, centre, r, **adj)


def _lanelet(lid, centre, r, **adj):
    from commonroad.scenario.lanelet import Lanelet

    return Lanelet(centre - 1.75 * r, centre, centre + 1.75 * r, lid, **adj)


@pytest.fixture(scope="module")
def network():
    """Road at 30 degrees: lane A; lane B in two pieces B1, B2; a ramp C -> D right of B, where only
    D declares the adjacency (D's left is B2). Lanes from the left: A 1, B 2, C/D 3."""
    from commonroad.scenario.lanelet import LaneletNetwork

    u = np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])
    r = np.array([u[1], -u[0]])
    lanelets = [
        straight_lanelet(1, np.zeros(2), u, r, 100, adjacent_right=2, adjacent_right_same_direction=True),
        straight_lanelet(2, 3.5 * r, u, r, 50, successor=[3], adjacent_left=1,
                         adjacent_left_same_direction=True),
        straight_lanelet(3, 3.5 * r + 50 * u, u, r, 50, predecessor=[2]),
        straight_lanelet(4, 7 * r, u, r, 50, successor=[5]),
        straight_lanelet(5, 7 * r + 50 * u, u, r, 50, predecessor=[4], adjacent_left=3,
                         adjacent_left_same_direction=True),
    ]
    return LaneletNetwork.create_from_lanelet_list(lanelets), u, r


def test_road_axes_of_a_30_degree_road(network):
    net, u, r = network
    got_u, got_r = cr.road_axes(net, Path("hand-made"))
    np.testing.assert_allclose(got_u, u, atol=1e-12)
    np.testing.assert_allclose(got_r, r, atol=1e-12)
    p = 3.5 * r + 10 * u                                   # 3.5 m right of lane A's centre, 10 m on
    assert p @ got_r == pytest.approx(3.5) and p @ got_u == pytest.approx(10)


def test_lane_numbers_follow_chains_and_adjacency(network):
    net, u, r = network
    assert cr.lane_numbers(net, Path("hand-made")) == {1: 1, 2: 2, 3: 2, 4: 3, 5: 3}
    points = np.stack([5 * u, 3.5 * r + 75 * u, 7 * r + 25 * u, 20 * r + 25 * u])
    lanes = cr.lanes_at(points, net, cr.lane_numbers(net, Path("hand-made")))
    assert lanes.tolist() == [1, 2, 3, 0]


def test_oncoming_lanelet_is_refused(network):
    net, u, r = network
    from commonroad.scenario.lanelet import LaneletNetwork

    reverse = _lanelet(9, np.stack([-3.5 * r + 100 * u, -3.5 * r]), -r)
    lanelets = list(net.lanelets) + [reverse]
    with pytest.raises(BadInput, match="lanelet 9 runs against the road direction"):
        cr.road_axes(LaneletNetwork.create_from_lanelet_list(lanelets), Path("x.xml"))


def test_central_difference_per_track():
    speed = np.array([10.0, 11.0, 13.0, 5.0, 5.5])
    track = np.array([0, 0, 0, 1, 1])
    np.testing.assert_allclose(cr.central_difference(speed, track, 0.1), [10, 15, 20, 5, 5])


def test_vehicle_id_collision_gets_next_free_id():
    nodes = pd.DataFrame({"scene": [0, 0, 1], "obstacle_id": [7, 9, 7], "track": [0, 1, 2]})
    assert cr.vehicle_ids(nodes).to_dict() == {0: 7, 1: 9, 2: 10}


# ---------------------------------------------------------------- bad input

def load_error(directory):
    return _load_error(CommonRoadAdapter(), directory)


def test_empty_xml(tmp_path):
    (tmp_path / "a.xml").write_text("")
    err = load_error(tmp_path)
    assert err.line == 1 and "empty file" in str(err)


@needs_us101
def test_truncated_xml_names_the_line(tmp_path):
    text = (US101 / "USA_US101-4_2_T-1.xml").read_text()
    (tmp_path / "cut.xml").write_text(text[:5000])
    err = load_error(tmp_path)
    assert err.line == text[:5000].count("\n") + 1 and "cut.xml" in str(err)


def test_not_a_scenario(tmp_path):
    (tmp_path / "b.xml").write_text("<a><b/></a>\n")
    err = load_error(tmp_path)
    assert "cannot be read as a CommonRoad scenario" in str(err)


def test_no_xml_files(tmp_path):
    with pytest.raises(BadInput, match="no CommonRoad scenarios"):
        CommonRoadAdapter().files(tmp_path, {})


def test_mocad_is_listed_as_unavailable():
    from benchmark.data.mocad import MocadAdapter
    from benchmark.errors import BenchError

    adapter = MocadAdapter()
    assert adapter.available is False and "not publicly released" in adapter.unavailable_reason
    with pytest.raises(BenchError, match="unavailable"):
        adapter.load(None, {})
