"""sim-us101: a small SUMO run (2 simulated minutes after the warm-up) checked as NGSIM data.

The simulation runs once per module (a few seconds); the other tests read its files with numpy.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from benchmark.data import sumo_sim
from benchmark.data.base import TrackData
from benchmark.data.schema import sort_tracks, validate_tracks
from benchmark.data.stats import dataset_stats, format_stats
from benchmark.errors import BadInput, BenchError

FT = 0.3048
MINUTES = 2.0
COLUMNS = sumo_sim.NGSIM_COLUMNS
COL = {name: i for i, name in enumerate(COLUMNS)}


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    sumo_sim.simulate(out, minutes=MINUTES, seed=7, progress=False)
    return out


@pytest.fixture(scope="module")
def raw(sim_dir):
    """{file name: (rows, 18) float array} parsed with numpy."""
    return {name: np.loadtxt(sim_dir / name, ndmin=2) for name in sumo_sim.PERIOD_FILES}


@pytest.fixture(scope="module")
def meta(sim_dir):
    return json.loads((sim_dir / "meta.json").read_text())


def _frame(array):
    return pd.DataFrame(array, columns=list(COLUMNS))


def _per_vehicle_diffs(df, column):
    """Differences of `column` between consecutive frames of the same vehicle."""
    df = df.sort_values(["Vehicle_ID", "Frame_ID"])
    same = df["Vehicle_ID"].diff().eq(0).to_numpy()
    return df[column].diff().to_numpy()[same], df, same


# --- format -----------------------------------------------------------------------------------

def test_three_period_files_with_18_numeric_columns(sim_dir, raw, meta):
    assert sorted(p.name for p in sim_dir.iterdir()) == sorted([*sumo_sim.PERIOD_FILES, "meta.json"])
    for name, array in raw.items():
        assert array.shape[1] == 18 and len(array) > 1000, name
        assert np.isfinite(array).all()
        assert meta["rows"][name] == len(array)
    assert meta["seed"] == 7 and meta["sumo_version"][0].isdigit()
    assert meta["model_hash"] == sumo_sim.model_hash() and meta["world"] == sumo_sim.DEFAULT_WORLD.to_dict()
    assert [p["file"] for p in meta["periods"]] == list(sumo_sim.PERIOD_FILES)
    assert set(meta["styles"]) >= {"aggressive", "normal", "cautious"}


def test_vehicle_ids_positive_unique_and_in_order_of_entry(raw, meta):
    for name, array in raw.items():
        df = _frame(array)
        assert (df["Vehicle_ID"] >= 1).all() and (df["Vehicle_ID"] % 1 == 0).all()
        assert not df.duplicated(["Vehicle_ID", "Frame_ID"]).any()
        first = df.groupby("Vehicle_ID")["Frame_ID"].min().sort_index()
        assert first.index.tolist() == list(range(1, len(first) + 1))
        assert (np.diff(first.to_numpy()) >= 0).all()
        assert set(meta["vehicles"][name]) == {str(int(v)) for v in first.index}


def test_units_feet_classes_and_front_position(raw):
    df = _frame(np.vstack(list(raw.values())))
    assert set(np.unique(df["v_Class"])) <= {2, 3} and (df["v_Class"] == 3).any()
    car = df[df["v_Class"] == 2]
    assert np.allclose(car["v_Length"], 4.6 / FT, atol=1e-3)
    assert np.allclose(car["v_Width"], 1.8 / FT, atol=1e-3)
    assert df["Local_Y"].between(0, sumo_sim.SECTION_M / FT + 1e-6).all()
    assert df["Local_X"].between(0, 11 * sumo_sim.LANE_WIDTH_M / FT).all()


# --- "Done when" checks ------------------------------------------------------------------------

def test_consecutive_frames_at_10_hz(raw):
    for array in raw.values():
        df = _frame(array)
        steps, _, _ = _per_vehicle_diffs(df, "Frame_ID")
        assert (steps == 1).all()
        times, _, _ = _per_vehicle_diffs(df, "Global_Time")
        assert (times == 100).all()
        # one constant offset per file: Global_Time (ms) = t0 + 100 * Frame_ID
        assert np.unique(df["Global_Time"] - 100 * df["Frame_ID"]).size == 1
        total = df.groupby("Vehicle_ID")["Frame_ID"].transform("size")
        assert (total == df["Total_Frames"]).all()


def test_speeds_plausible_and_match_displacement(raw):
    df = _frame(np.vstack(list(raw.values())))
    speed_m_s = df["v_Vel"] * FT
    assert speed_m_s.min() >= 0 and speed_m_s.max() < 40
    assert 15 < speed_m_s.mean() < 33
    for array in raw.values():
        dy, d, same = _per_vehicle_diffs(_frame(array), "Local_Y")
        # SUMO's ballistic update moves the vehicle by the mean of its old and new speed times the
        # step: dy / 0.1 s == (v[t-1] + v[t]) / 2, up to the 1 mm output rounding (0.03 ft/s) and
        # cos(heading) on the angled ramps and in lane changes
        v = d["v_Vel"].to_numpy()
        mean_speed = 0.5 * (v[np.flatnonzero(same) - 1] + v[same])
        error_ft_s = np.abs(dy / 0.1 - mean_speed)
        assert np.median(error_ft_s) < 0.05 and np.percentile(error_ft_s, 99) < 1.0


def test_lateral_motion_is_continuous(raw):
    lane_width_ft = sumo_sim.LANE_WIDTH_M / FT
    for array in raw.values():
        dx, _, _ = _per_vehicle_diffs(_frame(array), "Local_X")
        # a lane change spreads over LANE_CHANGE_S; no step moves more than a tenth of a lane
        assert np.abs(dx).max() < 0.1 * lane_width_ft


def test_lane_ids_follow_the_lateral_position(raw):
    df = _frame(np.vstack(list(raw.values())))
    main = df[df["Local_X"] < 5 * sumo_sim.LANE_WIDTH_M / FT]
    in_lanes = main["Local_X"] / (sumo_sim.LANE_WIDTH_M / FT)
    wrong = main["Lane_ID"] != np.floor(in_lanes) + 1
    # the file's 0.001 ft rounding may put a front exactly on a marking on either side
    assert (np.abs(in_lanes[wrong] - np.round(in_lanes[wrong])) < 1e-3).all()
    outer = df[df["Local_X"] >= 5 * sumo_sim.LANE_WIDTH_M / FT]
    y_m = outer["Local_Y"] * FT
    assert (outer.loc[y_m < sumo_sim.MERGE_X - 0.01, "Lane_ID"] == 7).all()
    between = (y_m > sumo_sim.MERGE_X + 0.01) & (y_m < sumo_sim.DIVERGE_X - 0.01)
    assert (outer.loc[between, "Lane_ID"] == 6).all()
    assert (outer.loc[y_m > sumo_sim.DIVERGE_X + 0.01, "Lane_ID"] == 8).all()


def _lane_transitions(raw):
    pairs = []
    for array in raw.values():
        df = _frame(array).sort_values(["Vehicle_ID", "Frame_ID"])
        same = df["Vehicle_ID"].diff().eq(0).to_numpy()
        lane = df["Lane_ID"].to_numpy()
        change = same & (lane != np.r_[0, lane[:-1]])
        pairs += list(zip(np.r_[0, lane[:-1]][change].astype(int), lane[change].astype(int), strict=True))
    return pairs


def test_lane_changes_between_main_lanes(raw):
    pairs = _lane_transitions(raw)
    main = [(a, b) for a, b in pairs if a <= 5 and b <= 5]
    assert len(main) >= 10
    assert {b - a for a, b in main} <= {-1, 1}
    assert {(a, b) for a, b in pairs if a > 5 or b > 5} <= {(7, 6), (6, 5), (5, 6), (6, 8)}


def _ramp_vehicles_reaching_main(raw):
    reached, ramp = 0, 0
    for array in raw.values():
        df = _frame(array).sort_values(["Vehicle_ID", "Frame_ID"])
        from_ramp = df.groupby("Vehicle_ID")["Lane_ID"].first() == 7
        in_main = df[df["Lane_ID"] <= 5].groupby("Vehicle_ID").size().index
        ramp += int(from_ramp.sum())
        reached += int(from_ramp[from_ramp].index.isin(in_main).sum())
    return reached, ramp


def test_vehicles_from_the_on_ramp_reach_main_lanes(raw, meta):
    reached, ramp = _ramp_vehicles_reaching_main(raw)
    assert ramp >= 5 and reached >= 3
    origins = [v["origin"] for per_file in meta["vehicles"].values() for v in per_file.values()]
    assert "ramp" in origins and "main" in origins


def _headways_by_style(raw, meta):
    parts = []
    for name, array in raw.items():
        df = _frame(array)
        style = df["Vehicle_ID"].astype(int).astype(str).map(
            {k: v["style"] for k, v in meta["vehicles"][name].items()})
        following = (df["Preceding"] > 0) & (df["v_Vel"] * FT > 5) & (df["Time_Headway"] < 6)
        parts.append(pd.DataFrame({"style": style, "headway": df["Time_Headway"]})[following])
    return pd.concat(parts).groupby("style")["headway"].median()


def test_driver_styles_differ_measurably(raw, meta):
    headway = _headways_by_style(raw, meta)
    assert headway["aggressive"] < headway["normal"] < headway["cautious"]
    assert headway["cautious"] - headway["aggressive"] > 0.5  # seconds


def test_preceding_and_following_consistent(raw):
    df = _frame(raw[sumo_sim.PERIOD_FILES[-1]])
    rows = df[df["Preceding"] > 0]
    key = df.set_index(["Vehicle_ID", "Frame_ID"])
    ahead = key.loc[list(zip(rows["Preceding"], rows["Frame_ID"], strict=True))]
    assert (ahead["Lane_ID"].to_numpy() == rows["Lane_ID"].to_numpy()).all()
    gap = ahead["Local_Y"].to_numpy() - rows["Local_Y"].to_numpy()
    assert np.allclose(gap, rows["Space_Headway"], atol=2e-3) and (gap > 0).all()
    # the one ahead names this vehicle as its follower
    assert (ahead["Following"].to_numpy() == rows["Vehicle_ID"].to_numpy()).all()


def test_same_seed_gives_identical_files_other_seed_differs(sim_dir, tmp_path):
    sumo_sim.simulate(tmp_path / "again", minutes=MINUTES, seed=7, progress=False)
    for name in [*sumo_sim.PERIOD_FILES, "meta.json"]:
        assert (tmp_path / "again" / name).read_bytes() == (sim_dir / name).read_bytes(), name
    sumo_sim.simulate(tmp_path / "other", minutes=MINUTES, seed=8, progress=False)
    first = sumo_sim.PERIOD_FILES[0]
    assert (tmp_path / "other" / first).read_bytes() != (sim_dir / first).read_bytes()


def test_ngsim_adapter_reads_the_output(sim_dir, raw):
    from benchmark.data.ngsim import NgsimAdapter

    data = NgsimAdapter().load(sim_dir, {}, progress=False)
    assert {r: info["location"] for r, info in data.recordings.items()} == dict.fromkeys((1, 2, 3), "us-101")
    assert len(data.tracks) == sum(len(a) for a in raw.values())
    last = _frame(raw[sumo_sim.PERIOD_FILES[-1]]).sort_values(["Vehicle_ID", "Frame_ID"])
    rec3 = data.tracks[data.tracks["recording"] == 3]
    assert np.allclose(rec3["x"], last["Local_X"] * FT) and np.allclose(rec3["y"], last["Local_Y"] * FT)


# --- errors ------------------------------------------------------------------------------------

def test_missing_sumo_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "sumo", None)  # makes `import sumo` raise ImportError
    monkeypatch.setattr(sumo_sim.shutil, "which", lambda name: None)
    with pytest.raises(BenchError, match=r"^SUMO is not installed: pip install 'bat-bench\[sim\]'$"):
        sumo_sim.simulate(Path("unused"), minutes=1, progress=False)


def test_sumo_failure_reports_sumo_message(tmp_path):
    binaries = sumo_sim.sumo_binaries()
    missing = tmp_path / "missing.net.xml"
    cmd = sumo_sim.sumo_command(binaries["sumo"], missing, missing, missing, tmp_path / "f.csv", 10, 0)
    with pytest.raises(BenchError, match=r"^sumo failed: .*missing\.net\.xml") as info:
        sumo_sim.run_sumo(cmd, 10, progress=False)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("minutes", [0, -1, float("nan"), sumo_sim.MAX_MINUTES + 1])
def test_bad_minutes(minutes):
    with pytest.raises(BenchError, match="expected a (number > 0 and <= 1440|finite number)"):
        sumo_sim.periods(minutes)


# --- pure helpers, closed-form cases ------------------------------------------------------------

def test_ngsim_lane_from_position():
    w = sumo_sim.LANE_WIDTH_M
    x = np.array([0.1, 1.01 * w, 4.99 * w, 5.5 * w, 5.5 * w, 5.5 * w])
    y = np.array([300.0, 300.0, 300.0, 10.0, 300.0, 600.0])
    assert sumo_sim.ngsim_lane(x, y).tolist() == [1, 2, 5, 7, 6, 8]


def test_leaders_and_followers_hand_case():
    # frame 1: lane 2 holds ids 5 (y=10), 6 (y=30), 7 (y=25); lane 3 holds id 8. frame 2: id 5 alone
    frame = np.array([1, 1, 1, 1, 2])
    lane = np.array([2, 2, 2, 3, 2])
    pos = np.array([10.0, 30.0, 25.0, 12.0, 11.0])
    ids = np.array([5, 6, 7, 8, 5])
    ahead, behind, gap = sumo_sim.leaders_and_followers(frame, lane, pos, ids)
    assert ahead.tolist() == [7, 0, 6, 0, 0]
    assert behind.tolist() == [0, 7, 5, 0, 0]
    assert np.allclose(gap, [15.0, 0.0, 5.0, 0.0, 0.0])


# --- dataset report ---------------------------------------------------------------------------

def _tracks(rows, recordings, meta=None):
    cols = ["recording", "vehicle_id", "frame", "t", "x", "y", "lane", "speed"]
    df = pd.DataFrame(rows, columns=cols).astype({"recording": "int64", "vehicle_id": "int64",
                                                   "frame": "int64", "lane": "int64"})
    df = df.assign(accel=0.0, length=4.0, width=2.0, vclass=np.int64(2))
    df[["t", "x", "y", "speed"]] = df[["t", "x", "y", "speed"]].astype("float64")
    return TrackData(validate_tracks(sort_tracks(df), contiguous_frames=False), recordings, meta or {})


def test_stats_hand_made_us101():
    rows = [  # vehicle 1: ramp 7 -> 6 -> 5 over 3 s, 30 m; vehicle 2: stays in lane 2, 2 s, 40 m
        (1, 1, 0, 0.0, 20.0, 0.0, 7, 10.0), (1, 1, 10, 1.0, 20.0, 10.0, 6, 10.0),
        (1, 1, 20, 2.0, 18.0, 20.0, 6, 10.0), (1, 1, 30, 3.0, 17.0, 30.0, 5, 10.0),
        (1, 2, 0, 0.0, 5.0, 0.0, 2, 20.0), (1, 2, 20, 2.0, 5.0, 40.0, 2, 20.0),
        (2, 1, 0, 0.0, 5.0, 0.0, 7, 4.0), (2, 1, 10, 1.0, 5.0, 4.0, 7, 4.0),  # never leaves the ramp
    ]
    meta = {"vehicles": {"a.txt": {"1": {"style": "aggressive"}, "2": {"style": "cautious"},
                                   "99": {"style": "normal"}}, "2": {"1": "normal"}}}
    recordings = {1: {"location": "us-101", "source": "a.txt"}, 2: {"location": "us-101", "source": "b.txt"}}
    stats = dataset_stats(_tracks(rows, recordings, meta))
    assert stats["vehicles"] == 3 and stats["rows"] == 8 and stats["recordings"] == 2
    assert stats["vehicle_hours"] == pytest.approx((3 + 2 + 1) / 3600)
    assert stats["vehicle_km"] == pytest.approx((30 + 40 + 4) / 1000)
    assert stats["lane_changes"] == 2
    assert stats["lane_changes_per_vehicle_km"] == pytest.approx(2 / 0.074)
    assert stats["merges_from_ramp"] == 1 and stats["ramp_vehicles"] == 2
    assert stats["speed_by_lane"]["7"] == pytest.approx((10 + 4 + 4) / 3)
    assert stats["speed_by_recording"]["1"] == pytest.approx((4 * 10 + 2 * 20) / 6)
    assert stats["speed_by_lane_and_recording"]["2"] == {"7": pytest.approx(4.0)}
    assert stats["style_mix"] == {"aggressive": 1, "cautious": 1, "normal": 1}
    text = format_stats(stats)
    assert "merges from ramp  1 of 2" in text and "aggressive" in text


def test_stats_without_lanes_or_ramp_say_na():
    rows = [(1, 1, 0, 0.0, 1.0, 0.0, 0, 5.0), (1, 1, 1, 0.04, 1.0, 0.2, 0, 5.0)]
    stats = dataset_stats(_tracks(rows, {1: {"location": "round-1"}}))
    assert stats["lane_changes"] is None and stats["merges_from_ramp"] is None
    assert stats["style_mix"] is None
    assert "n/a" in format_stats(stats)


def test_stats_unknown_meta_recording_is_bad_input():
    rows = [(1, 1, 0, 0.0, 1.0, 0.0, 1, 5.0)]
    data = _tracks(rows, {1: {"location": "us-101", "source": "a.txt"}}, {"vehicles": {"zz.txt": {"1": "x"}}})
    with pytest.raises(BadInput, match="zz.txt"):
        dataset_stats(data)


def test_stats_on_the_simulation_agree_with_the_raw_files(sim_dir, raw, meta):
    from benchmark.data.ngsim import NgsimAdapter

    data = NgsimAdapter().load(sim_dir, {}, progress=False)
    data.meta = meta
    stats = dataset_stats(data)
    assert stats["vehicles"] == sum(len(np.unique(a[:, COL["Vehicle_ID"]])) for a in raw.values())
    assert stats["lane_changes"] == len(_lane_transitions(raw))
    assert sum(stats["style_mix"].values()) == stats["vehicles"]
    assert stats["ramp_vehicles"] == _ramp_vehicles_reaching_main(raw)[1]


# --- the registered dataset -----------------------------------------------------------------------

def test_adapter_simulates_once_into_the_cache_then_reuses(tmp_path, monkeypatch):
    monkeypatch.setenv("BENCH_CACHE", str(tmp_path))
    calls = []
    real = sumo_sim.simulate
    monkeypatch.setattr(sumo_sim, "simulate", lambda *a, **k: calls.append(k) or real(*a, **k))
    adapter = sumo_sim.SimUs101Adapter()
    options = {"minutes": "1", "seed": "3"}
    first = adapter.load(None, options, progress=False)
    fingerprint = adapter.fingerprint(None, options)
    second = adapter.load(None, options, progress=False)
    assert len(calls) == 1 and calls[0]["seed"] == 3 and calls[0]["minutes"] == 1.0
    assert first.tracks.equals(second.tracks) and first.meta["seed"] == 3
    assert adapter.fingerprint(None, options) == fingerprint
    (folder,) = (tmp_path / "sim-us101").iterdir()
    assert folder.name.startswith("seed3-min1-sumo") and folder.name.endswith(f"-model{sumo_sim.model_hash()}")
    assert dataset_stats(first)["style_mix"]


def test_adapter_refuses_a_directory_of_another_simulation_or_other_files(sim_dir, tmp_path):
    adapter = sumo_sim.SimUs101Adapter()
    with pytest.raises(BadInput, match="seed=7"):
        adapter.files(sim_dir, {"minutes": MINUTES, "seed": 1})
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(BadInput, match="no meta.json"):
        adapter.files(tmp_path, {})
    with pytest.raises(BenchError, match="minutes"):
        adapter.files(tmp_path, {"minutes": "soon"})


# --- model version, writer, styles ---------------------------------------------------------------

def test_model_hash_follows_every_world_parameter():
    import dataclasses

    base = sumo_sim.model_hash()
    assert sumo_sim.model_hash(sumo_sim.DEFAULT_WORLD) == base and len(base) == 12
    changed = [dataclasses.replace(sumo_sim.DEFAULT_WORLD, main_veh_h=(1.0, 2.0, 3.0)),
               dataclasses.replace(sumo_sim.DEFAULT_WORLD, neck_lanes=5),
               dataclasses.replace(sumo_sim.DEFAULT_WORLD, styles=sumo_sim.DEFAULT_WORLD.styles[:2])]
    assert len({base, *(sumo_sim.model_hash(w) for w in changed)}) == 4


def test_default_demand_fills_an_ngsim_sized_world():
    # 45 minutes of the default demand (plus the warm-up): well above the 4,000 vehicles the
    # files must hold (a vehicle crossing a period boundary is counted in both files)
    plan = sumo_sim.periods(45)
    departures = sumo_sim.sample_departures(plan, np.random.default_rng(0))
    assert len(departures) > 5500
    assert [p.file for p in plan] == list(sumo_sim.PERIOD_FILES)
    assert [p.end_s - p.start_s for p in plan] == [900.0] * 3


def test_writer_matches_printf_formatting(tmp_path):
    table = pd.DataFrame({c: np.array([0.0, -0.0004, 12.3456, -1234.5, 999.9996, 7.0]) for c in COLUMNS})
    for c in ("Vehicle_ID", "Frame_ID", "Lane_ID", "Global_Time"):
        table[c] = np.array([1, 22, 333, 4444, 55555, 1118847000100], np.int64)
    sumo_sim.write_ngsim(tmp_path / "a.txt", table, chunk_rows=4)
    lines = (tmp_path / "a.txt").read_text().splitlines()
    assert len(lines) == 6 and len({len(line) for line in lines}) == 1       # fixed width
    fields = [line.split() for line in lines]
    assert all(len(f) == 18 for f in fields)
    expected = [[f"{v:.3f}" if not np.issubdtype(table[c].dtype, np.integer) else str(v)
                 for c, v in zip(COLUMNS, row, strict=True)] for row in table[list(COLUMNS)].itertuples(index=False)]
    # numpy rounds the scaled value half to even, printf the binary value: equal here
    assert [[float(x) for x in f] for f in fields] == [[float(x) for x in e] for e in expected]
    assert fields[2][4] == "12.346" and fields[3][4] == "-1234.500" and fields[1][4] == "0.000"


def _lateral_speed_by_style(raw, meta):
    """Median |dLocal_X| / 0.1 s (m/s) of the frames in which a vehicle moves sideways in the main
    and auxiliary lanes (the ramps' own curves move vehicles sideways too), per style."""
    parts = []
    for name, array in raw.items():
        dx, df, same = _per_vehicle_diffs(_frame(array), "Local_X")
        style = df["Vehicle_ID"].astype(int).astype(str).map({k: v["style"] for k, v in meta["vehicles"][name].items()})
        moving = (np.abs(dx) > 1e-3) & (df["Lane_ID"].to_numpy()[same] <= 6)
        parts.append(pd.DataFrame({"style": style.to_numpy()[same][moving], "speed": np.abs(dx[moving]) * FT / 0.1}))
    return pd.concat(parts).groupby("style")["speed"].median()


def test_driver_styles_change_lanes_at_their_own_pace(raw, meta):
    speed = _lateral_speed_by_style(raw, meta)
    for name, style in sumo_sim.DEFAULT_WORLD.styles:
        assert speed[name] == pytest.approx(sumo_sim.LANE_WIDTH_M / style.lane_change_s, rel=0.05), name
    assert speed["aggressive"] > speed["normal"] > speed["cautious"]


# --- measurement noise -----------------------------------------------------------------------------

def test_noise_none_is_the_files_table_and_ngsim_adds_the_stated_noise(sim_dir, raw):
    from benchmark.data.ngsim import NgsimAdapter

    adapter = sumo_sim.SimUs101Adapter()
    options = {"minutes": MINUTES, "seed": 7}
    files = NgsimAdapter().load(sim_dir, {}, progress=False).tracks
    clean = adapter.load(sim_dir, {**options, "noise": "none"}, progress=False).tracks
    assert clean.equals(files)
    noisy = adapter.load(sim_dir, {**options, "noise": "ngsim"}, progress=False)
    assert noisy.meta["noise"] == "ngsim"
    tracks = noisy.tracks
    for axis in ("x", "y"):
        error = tracks[axis].to_numpy() - files[axis].to_numpy()
        stated = np.sqrt(sum(c.sigma_m ** 2 for c in sumo_sim.NGSIM_NOISE[axis]))
        assert error.std() == pytest.approx(stated, rel=0.1) and abs(error.mean()) < 0.2 * stated
    assert (tracks["lane"].to_numpy() == sumo_sim.ngsim_lane(tracks["x"].to_numpy(), tracks["y"].to_numpy())).all()
    assert (tracks["lane"] != files["lane"]).mean() < 0.01           # lanes move only near markings
    assert tracks[["speed", "accel", "frame", "vehicle_id"]].equals(files[["speed", "accel", "frame", "vehicle_id"]])
    again = adapter.load(sim_dir, {**options, "noise": "ngsim"}, progress=False).tracks
    assert again.equals(tracks)


def test_noise_is_part_of_the_fingerprint(sim_dir):
    adapter = sumo_sim.SimUs101Adapter()
    options = {"minutes": MINUTES, "seed": 7}
    none, ngsim = (adapter.fingerprint(sim_dir, {**options, "noise": n}) for n in ("none", "ngsim"))
    assert none != ngsim
    default = adapter.fingerprint(sim_dir, {**options, "noise": sumo_sim.DEFAULT_NOISE})
    assert adapter.fingerprint(sim_dir, options) == default
    with pytest.raises(BenchError, match=r"noise=video: expected one of none, ngsim$"):
        adapter.fingerprint(sim_dir, {**options, "noise": "video"})


def test_adapter_contract(sim_dir):
    from benchmark.testing import check_adapter

    check_adapter(sumo_sim.SimUs101Adapter, sim_dir, options={"minutes": str(MINUTES), "seed": "7"})


def test_another_sumo_release_is_warned_about_once(capsys, monkeypatch):
    monkeypatch.setattr(sumo_sim, "_warned_versions", set())
    sumo_sim.warn_if_not_pinned(sumo_sim.PINNED_SUMO)
    assert capsys.readouterr().err == ""
    sumo_sim.warn_if_not_pinned("1.29.0")
    sumo_sim.warn_if_not_pinned("1.29.0")
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"bench: warning: SUMO 1.29.0 is not {sumo_sim.PINNED_SUMO}, ")
    assert "eclipse-sumo==1.28.0" in line


# --- bench data simulate --------------------------------------------------------------------------

@pytest.mark.parametrize("flags, says", [
    (["--seed", "-3"], f"--seed -3: expected an integer >= 0 and <= {2 ** 32 - 1}"),
    (["--seed", str(2 ** 32)], f"--seed {2 ** 32}: expected an integer >= 0 and <= {2 ** 32 - 1}"),
    (["--minutes", "0"], "--minutes 0.0: expected a number > 0 and <= 1440"),
    (["--minutes", "nan"], "--minutes nan: expected a finite number"),
    (["--minutes", "1e9"], "--minutes 1000000000.0: expected a number > 0 and <= 1440"),   # was a MemoryError
    (["--out", "FILE"], "--out FILE: exists and is not a directory"),
    (["--out", "FULL"], "FULL: not empty: bench data simulate writes a new directory (remove it or name another)"),
])
def test_simulate_cli_refuses_bad_flags_in_one_line_before_sumo_runs(flags, says, tmp_path, capsys, monkeypatch):
    from benchmark.cli import main

    monkeypatch.setattr(sumo_sim, "simulate", lambda *a, **k: pytest.fail("SUMO ran before the flags were checked"))
    places = {"FILE": tmp_path / "notes.txt", "FULL": tmp_path / "full"}
    places["FILE"].write_text("x")
    places["FULL"].mkdir()
    (places["FULL"] / "trajectories-0750am-0805am.txt").write_text("1 2 3\n")
    flags = [str(places.get(v, v)) for v in flags]
    assert main(["data", "simulate", "--out", str(tmp_path / "new"), "--no-progress", *flags]) == 2
    err = capsys.readouterr().err.strip()
    for name, path in places.items():
        says = says.replace(name, str(path))
    assert err.count("\n") == 0 and err == f"bench: error: {says}", err
    assert not (tmp_path / "new").exists()
    assert [p.name for p in places["FULL"].iterdir()] == ["trajectories-0750am-0805am.txt"]


def test_simulate_cli_writes_a_new_directory_atomically(tmp_path, capsys, monkeypatch):
    """The files appear together, with meta.json, under the name given; nothing else is left."""
    from benchmark.cli import main

    seen = []
    real = sumo_sim.simulate

    def simulate(out_dir, **kwargs):
        seen.append(Path(out_dir))
        return real(out_dir, **kwargs)

    monkeypatch.setattr(sumo_sim, "simulate", simulate)
    out = tmp_path / "sim"
    assert main(["data", "simulate", "--out", str(out), "--minutes", "0.5", "--seed", "2", "--no-progress"]) == 0
    assert seen and seen[0] != out and seen[0].parent == out.parent      # simulated under a temporary name
    assert sorted(p.name for p in out.iterdir()) == sorted([*sumo_sim.PERIOD_FILES, "meta.json"])
    assert json.loads((out / "meta.json").read_text())["seed"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim"]
    assert "simulated 0.5 min (seed 2, SUMO" in capsys.readouterr().out
