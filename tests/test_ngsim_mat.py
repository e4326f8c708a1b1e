"""The CS-LSTM / STDAN `.mat` files: export of the hand-made fixture, v5 / v7.3 / STDAN import,
and the round trip raw -> export -> ngsim-mat through the runner."""

import h5py
import numpy as np
import pytest
import scipy.io

from benchmark.data.ngsim import NgsimAdapter
from benchmark.data.ngsim_mat import NgsimMatAdapter, export_cslstm_mat, is_hdf5
from benchmark.errors import BadInput, BenchError
from benchmark.protocol import Protocol
from benchmark.runner import RunConfig, run
from benchmark.windowing import build_index

FROM_FILE_SETS = {"split_rule": "from-file", "lat_rule": "from-file", "lon_rule": "from-file"}
FROM_FILE = Protocol().replace(name="from-file", **FROM_FILE_SETS)
FILES = ("TrainSet.mat", "ValSet.mat", "TestSet.mat")


@pytest.fixture
def exported(ngsim_dir, tmp_path):
    data = NgsimAdapter().load(ngsim_dir, {}, progress=False)
    out = tmp_path / "mat"
    export_cslstm_mat(data, Protocol(), out)
    return data, out


def load(directory, name):
    content = scipy.io.loadmat(directory / name)
    return content["traj"], content["tracks"]


def expected_rows(vid, frames, x_ft, base_ft, lane, lat, grid):
    """CS-LSTM traj rows written out by hand: 4 ft per frame, longitudinal label 1 (normal)."""
    frames = np.asarray(frames, float)
    columns = [1, vid, frames, x_ft, base_ft + 4 * frames, lane, lat, 1]
    rows = np.zeros((len(frames), 47))
    rows[:, :8] = np.column_stack([np.broadcast_to(np.asarray(c, float), frames.shape) for c in columns])
    for cell, ids in grid.items():
        rows[:, 8 + cell] = ids
    return rows


def test_export_file_sizes_and_single_precision(exported):
    _, out = exported
    counts = {}
    for name in FILES:
        traj, tracks = load(out, name)
        assert traj.dtype == np.float32 and traj.shape[1] == 47
        counts[name] = (len(traj), tracks.shape)
    # train: 7 vehicles of frames 1..100 (samples 31..98, 68 each) + vehicle 3 (80..98, 19);
    # val: vehicles 9, 10; test: 11 (31..148) and 12 (31..198). Cells {dsId, vehId} up to the max id.
    assert counts == {"TrainSet.mat": (7 * 68 + 19, (1, 8)), "ValSet.mat": (2 * 68, (1, 10)),
                      "TestSet.mat": (118 + 168, (1, 12))}


def test_export_traj_rows_of_ego_1(exported):
    _, out = exported
    traj, _ = load(out, "TrainSet.mat")
    frames = np.arange(31, 99)
    # grid before eligibility: 2 in cell 8, 4 in cell 38, 9 (val) beats 7 in cell 30, and 3 in
    # cell 14 from its first frame (50) on, although it has 30 rows of past only from frame 80
    grid = {8: 2, 30: 9, 38: 4, 14: np.where(frames >= 50, 3, 0)}
    expected = expected_rows(1, frames, 18.0, 500.0, 2, 1, grid)    # lane 2 -> x (2 - 0.5) * 12 ft
    np.testing.assert_allclose(traj[traj[:, 1] == 1], expected, rtol=0, atol=1e-3)


def test_export_traj_rows_of_the_merging_vehicle(exported):
    _, out = exported
    traj, _ = load(out, "TestSet.mat")
    frames = np.arange(31, 149)
    r = frames - 1
    # lane 7 (collapsed to 6, x from raw lane 7 = 78 ft) for rows 0..79, lane 5 (54 ft) after;
    # left when lane(r + 40) < lane(r) (r 40..79) or lane(r) < lane(r - 40) (r 80..119)
    lane = np.where(r <= 79, 6, 5)
    lat = np.where((r >= 40) & (r <= 119), 2, 1)
    expected = expected_rows(11, frames, np.where(r <= 79, 78.0, 54.0), 5000.0, lane, lat, {})
    np.testing.assert_allclose(traj[traj[:, 1] == 11], expected, rtol=0, atol=1e-3)


def test_export_tracks_cells(exported):
    _, out = exported
    _, train = load(out, "TrainSet.mat")
    cell = train[0, 2]                                             # vehicle 3: frames 50..100
    assert cell.dtype == np.float32 and cell.shape == (3, 51)
    np.testing.assert_allclose(cell, [np.arange(50, 101), np.full(51, 18.0), 417.5 + 4 * np.arange(50, 101)],
                               atol=1e-3)
    _, val = load(out, "ValSet.mat")
    assert all(val[0, k].size == 0 for k in range(8))              # train vehicles: empty cells
    assert val[0, 8].shape == (3, 100) and val[0, 9].shape == (3, 100)


def canonical(tracks, index):
    """Per-sample arrays in (split, recording, vehicle, frame) order, neighbours as vehicle ids."""
    order = np.lexsort((tracks.frame[index.row], tracks.vehicle[index.row], tracks.recording[index.row],
                        index.split))
    nbr = np.asarray(index.nbr_rows)
    nbr_ids = np.where(nbr >= 0, np.asarray(tracks.vehicle)[np.maximum(nbr, 0)], 0)
    return {"split": index.split[order], "lat": index.lat[order], "lon": index.lon[order],
            "subset": index.subset[order], "nbr": nbr_ids[order],
            "pos": np.asarray(tracks.pos)[index.row[order]],
            "past_rows": (index.row - tracks.start[index.row])[order]}


def assert_same_index(a, b):
    for key in a:
        if key == "pos":
            np.testing.assert_allclose(a[key], b[key], atol=1e-3 * 0.3048)    # single-precision feet
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_v5_import_gives_the_raw_index(exported):
    data, out = exported
    tracks, index, recordings = NgsimMatAdapter().index(out, {}, FROM_FILE)
    raw_tracks, raw_index = build_index(data, Protocol())
    assert recordings[1]["location"] == "us-101"
    assert np.bincount(index.split).tolist() == [495, 136, 286]
    # labels from the files, grid eligibility recomputed: 9 (val) leaves ego 1's cell 30 empty and
    # 3 enters cell 14 only from frame 80; subsets from traj lanes match those from the raw lanes
    assert_same_index(canonical(tracks, index), canonical(raw_tracks, raw_index))


def write_v73(path, traj, cells):
    """A MATLAB v7.3 file as MATLAB writes it: 512-byte header, HDF5 with transposed arrays, the
    cell array a dataset of references into '#refs#', empty cells as dims with MATLAB_empty."""
    with h5py.File(path, "w", userblock_size=512) as f:
        f.create_dataset("traj", data=traj.T).attrs["MATLAB_class"] = np.bytes_("single")
        group = f.create_group("#refs#")
        refs = np.empty(cells.shape[::-1], dtype=h5py.ref_dtype)
        for (i, j), value in np.ndenumerate(cells):
            if value.size:
                item = group.create_dataset(f"c{i}_{j}", data=value.T)
                item.attrs["MATLAB_class"] = np.bytes_("single")
            else:
                item = group.create_dataset(f"c{i}_{j}", data=np.array(value.shape, np.uint64))
                item.attrs["MATLAB_class"] = np.bytes_("double")
                item.attrs["MATLAB_empty"] = np.uint8(1)
            refs[j, i] = item.ref
        f.create_dataset("tracks", data=refs).attrs["MATLAB_class"] = np.bytes_("cell")
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Dec 14 2026 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write(header.ljust(116, b" ") + bytes(8) + b"\x00\x02IM")


def test_v73_import_matches_v5(exported, tmp_path):
    _, out = exported
    v73 = tmp_path / "v73"
    v73.mkdir()
    for name in FILES:
        traj, tracks = load(out, name)
        write_v73(v73 / name, traj, tracks)
    assert is_hdf5(v73 / "TrainSet.mat") and not is_hdf5(out / "TrainSet.mat")
    v5 = NgsimMatAdapter().index(out, {}, FROM_FILE)
    h5 = NgsimMatAdapter().index(v73, {}, FROM_FILE)
    assert_same_index(canonical(*h5[:2]), canonical(*v5[:2]))


def stdan_file(directory):
    """Hand-written STDAN-layout split files: one train ego with one neighbour, empty val / test.

    Ego 1: frames 1..40, lane 2 for rows 0..34 and lane 3 from row 35 in its tracks (the traj lane
    column says 2 throughout, so the subsets show which source is read). Samples 31..39, labels
    lateral 3 (right), longitudinal 3 (accelerate). Grid: vehicle 2 (lane 1, 40 rows) in cell 8,
    vehicle 5 (not in tracks) in cell 0.
    """
    frames = np.arange(1, 41, dtype=float)
    lanes = np.where(frames - 1 >= 35, 3.0, 2.0)
    ego = np.vstack([frames, np.full(40, 18.0), 100 + 4 * frames, np.full(40, 40.0), np.zeros(40), lanes,
                     np.full(40, 2.0)])
    other = np.vstack([frames, np.full(40, 6.0), 130 + 4 * frames, np.full(40, 40.0), np.zeros(40),
                       np.ones(40), np.full(40, 2.0)])
    tracks = np.empty((1, 2), object)
    tracks[0, 0], tracks[0, 1] = ego.astype(np.float32), other.astype(np.float32)
    rows = ego[:, 30:39].T                                        # frames 31..39
    traj = np.zeros((9, 50))
    ones = np.ones(9)
    # dsId, vehId, frame, X, Y, velocity, acceleration, lane (2), class, lateral 3, longitudinal 3
    traj[:, :11] = np.column_stack([ones, ones, *rows[:, :5].T, 2 * ones, rows[:, 6], 3 * ones, 3 * ones])
    traj[:, 11 + 8], traj[:, 11 + 0] = 2, 5
    scipy.io.savemat(directory / "TrainSet.mat", {"traj": traj.astype(np.float32), "tracks": tracks})
    for name in FILES[1:]:
        scipy.io.savemat(directory / name, {"traj": np.zeros((0, 50), np.float32),
                                            "tracks": np.empty((0, 0), object)})
    return directory


def test_stdan_layout_import(tmp_path):
    tracks, index, _ = NgsimMatAdapter().index(stdan_file(tmp_path), {}, FROM_FILE.replace(num_lon=3))
    assert tracks.frame[index.row].tolist() == list(range(31, 40))
    assert set(index.lat.tolist()) == {2} and set(index.lon.tolist()) == {2}
    # vehicle 2's rows follow ego 1's 40 rows: row 40 + (t - 1), with t - 1 >= 30 rows of past
    assert index.nbr_rows[:, 8].tolist() == [40 + t - 1 for t in range(31, 40)]
    assert (index.nbr_rows[:, 0] == -1).all()
    # Hasan subsets from the tracks' lanes: last future row min(39, r + 51) = 39 in lane 3; at least
    # two future rows only for r <= 36: right for r 30..34 (lane 2), keep for r 35..38
    assert index.subset.tolist() == [3] * 5 + [0] * 4
    np.testing.assert_allclose(tracks.pos[index.row[0]], [18 * 0.3048, 224 * 0.3048], rtol=1e-6)


def test_stdan_accelerate_label_needs_three_longitudinal_classes(tmp_path):
    with pytest.raises(BenchError, match="num_lon"):
        NgsimMatAdapter().index(stdan_file(tmp_path), {}, FROM_FILE)


def test_a_protocol_that_derives_labels_is_refused(exported):
    with pytest.raises(BenchError, match="from-file"):
        NgsimMatAdapter().index(exported[1], {}, Protocol())


def test_bad_files(exported, tmp_path):
    _, out = exported
    (out / "ValSet.mat").unlink()
    with pytest.raises(BadInput, match="missing ValSet.mat"):
        NgsimMatAdapter().files(out, {})
    scipy.io.savemat(out / "ValSet.mat", {"traj": np.zeros((3, 46)), "tracks": np.empty((0, 0), object)})
    with pytest.raises(BadInput, match="46 columns"):
        NgsimMatAdapter().index(out, {}, FROM_FILE)
    traj, tracks = load(out, "TestSet.mat")
    traj[5, 2] = 5000                                              # a frame its vehicle never saw
    scipy.io.savemat(out / "ValSet.mat", {"traj": traj, "tracks": tracks})
    with pytest.raises(BadInput, match="traj row 6: vehicle 11 of dsId 1 has no point at frame 5000"):
        NgsimMatAdapter().index(out, {}, FROM_FILE)
    with pytest.raises(BenchError, match="pre-windowed"):
        NgsimMatAdapter().load(out, {})


def test_round_trip_through_the_runner(exported, ngsim_dir, tmp_path):
    _, out = exported
    raw = run(RunConfig(models=["cv"], dataset="ngsim", data_dir=str(ngsim_dir), out=tmp_path / "raw",
                        progress=False, n_boot=10))[0]
    mat = run(RunConfig(models=["cv"], dataset="ngsim-mat", data_dir=str(out), out=tmp_path / "mat",
                        protocol="from-file", progress=False, n_boot=10))[0]
    assert mat["samples"] == raw["samples"] == {"train": 495, "val": 136, "test": 286, "train_used": 495}
    assert mat["protocol"]["name"] == "from-file"
    for group in ("overall", "keep", "merge", "left", "right"):
        assert mat["splits"][group]["n"] == raw["splits"][group]["n"], group
        np.testing.assert_allclose(mat["splits"][group]["rmse_m"], raw["splits"][group]["rmse_m"],
                                   atol=1e-4, err_msg=group)
    assert max(raw["splits"]["overall"]["rmse_m"]) > 0.01        # the lane changes make real errors


def test_export_cli_writes_the_three_files(ngsim_dir, tmp_path, capsys):
    from benchmark.cli import main

    out = tmp_path / "cli-export"
    assert main(["data", "export", "--dataset", "ngsim", "--data-dir", str(ngsim_dir), "--format", "cslstm-mat",
                 "--out", str(out), "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["TestSet.mat", "TrainSet.mat", "ValSet.mat"]
