"""Physical ranges of the canonical table, the neighbour searches' same-frame guard, the NGSIM CSV
path against the text path, and files that cannot be read."""

import builtins
import dataclasses
import io
import os

import numpy as np
import pandas as pd
import pytest

from benchmark.cli import main
from benchmark.data.base import TrackData
from benchmark.data.ngsim import NgsimAdapter
from benchmark.data.schema import FLOAT_RANGES, INT_LIMIT, MAX_LANES, TRACK_DTYPES, validate_tracks
from benchmark.errors import BadInput, BenchError
from benchmark.protocol import Protocol
from benchmark.windowing import TrackArrays, build_index, neighbour_grid, sample_rows, track_bounds
from tests import bad_input_corpus as corpus


def table(n=4, **columns):
    """One vehicle of n rows, frames 0..n-1, every value inside its range; `columns` override."""
    base = {"recording": 1, "vehicle_id": 1, "frame": np.arange(n), "t": np.arange(n) / 10, "x": 1.0, "y": 2.0,
            "lane": 2, "speed": 10.0, "accel": 0.0, "length": 4.0, "width": 2.0, "vclass": 2}
    base.update(columns)
    return pd.DataFrame({c: np.broadcast_to(base[c], n) for c in TRACK_DTYPES}).astype(TRACK_DTYPES)


def refusal(tracks, **kwargs) -> str:
    with pytest.raises(BadInput) as info:
        validate_tracks(tracks, "t.csv", **kwargs)
    return str(info.value)


@pytest.mark.parametrize("column", list(FLOAT_RANGES))
def test_each_float_column_has_inclusive_bounds(column):
    lo, hi = FLOAT_RANGES[column]
    if column in ("length", "width"):
        validate_tracks(table(**{column: hi}))
        assert f"{column} 0 is outside" in refusal(table(**{column: 0.0}))        # lower bound excluded
    else:
        validate_tracks(table(**{column: lo if column != "t" else [lo, lo + 0.1, lo + 0.2, lo + 0.3]}))
        validate_tracks(table(**{column: hi if column != "t" else [hi - 0.3, hi - 0.2, hi - 0.1, hi]}))
        assert f"{column} " in refusal(table(**{column: lo - 1}))
    assert f"{column} " in refusal(table(**{column: hi * 1.001 + 1}))
    assert f"non-finite {column} (nan)" in refusal(table(**{column: np.nan}))
    assert f"non-finite {column} (inf)" in refusal(table(**{column: np.inf}))


@pytest.mark.parametrize("column, bad", [("recording", -1), ("vehicle_id", -1), ("frame", -1),
                                         ("recording", INT_LIMIT + 1), ("vclass", 4), ("vclass", -1)])
def test_integer_columns(column, bad):
    values = [bad, bad + 1, bad + 2, bad + 3] if column == "frame" else bad
    assert f"{column} {bad} is outside" in refusal(table(**{column: values}))


def test_lanes_follow_the_declared_layout():
    layout = {1: (1, 8)}
    validate_tracks(table(lane=8), lanes=layout)
    for lane in (0, 9, 99, -1, -(2**62)):
        assert f"lane {lane} is outside this recording's lanes 1..8" in refusal(table(lane=lane), lanes=layout)
    # a recording without a declared layout allows 0 (no lane) .. MAX_LANES
    validate_tracks(table(lane=0), lanes={2: (1, 3)})
    assert f"lanes 0..{MAX_LANES}" in refusal(table(lane=MAX_LANES + 1), lanes={2: (1, 3)})


def test_error_names_the_raw_line_of_the_row():
    tracks = table(lane=[2, 2, 99, 2]).assign(_file=0, _line=[10, 11, 12, 13])
    message = refusal(tracks, files=["a.txt"], lanes={1: (1, 8)})
    assert message == "a.txt, line 12: lane 99 is outside this recording's lanes 1..8"
    # without provenance: the source and the row's key, never an internal row number
    message = refusal(table(lane=[2, 2, 99, 2]), lanes={1: (1, 8)})
    assert message == "t.csv: recording 1, vehicle 1, frame 2: lane 99 is outside this recording's lanes 1..8"


def test_validated_table_has_no_provenance_columns():
    out = validate_tracks(table().assign(_file=0, _line=[1, 2, 3, 4]), files=["a.txt"])
    assert list(out.columns) == list(TRACK_DTYPES)


def test_frame_gap_refused_unless_the_table_is_never_windowed():
    gappy = table(frame=[0, 1, 3, 4])
    assert "frame 3 follows frame 1 of the same vehicle: a gap" in refusal(gappy)
    data = TrackData(validate_tracks(gappy, contiguous_frames=False), {1: {"location": "us-101"}})
    with pytest.raises(BenchError, match="vehicle 1: frame 3 follows 1; windows step through a track by rows"):
        build_index(data, Protocol())


# ---------------------------------------------------------------- the neighbour searches' guard

def arrays(recording, vehicle, frame, lane, y):
    recording, vehicle, frame, lane = (np.asarray(v, np.int64) for v in (recording, vehicle, frame, lane))
    start, end = track_bounds(recording, vehicle)
    pos = np.stack([np.zeros(len(frame)), np.asarray(y, float)], 1)
    return TrackArrays(pos, recording, vehicle, frame, lane, start, end, np.zeros(len(frame), np.int8))


def test_a_negative_lane_would_put_neighbours_in_another_frame():
    """Two vehicles, 40 frames each, 10 m apart in lane 1 and lane 2 (max lane 2: 5 lane codes per
    frame). Vehicle 2 in lane -4 has the search code of lane 1 one frame earlier, so its candidates
    come from the previous frame: the guard must stop that (the schema refuses lane -4 first)."""
    frames = np.arange(40)
    tr = arrays(np.ones(80), np.repeat([1, 2], 40), np.r_[frames, frames], np.r_[np.full(40, 1), np.full(40, 2)],
                np.r_[frames * 1.0, frames * 1.0 + 10])
    rows = sample_rows(tr, Protocol())
    grid = neighbour_grid(rows, tr, Protocol())                            # valid lanes: passes the guard
    assert (grid >= 0).sum() > 0
    broken = dataclasses.replace(tr, lane=np.r_[np.full(40, 1), np.full(40, -4)])
    with pytest.raises(AssertionError, match="at another recording or frame than their sample"):
        neighbour_grid(rows, broken, Protocol())
    assert "lane -4 is outside" in refusal(table(lane=-4))


def test_grid_pointers_are_at_the_samples_frame(ngsim_dir):
    tracks, index = build_index(NgsimAdapter().load(ngsim_dir, {}, progress=False), Protocol())
    nbr = np.asarray(index.nbr_rows)
    b, g = np.nonzero(nbr >= 0)
    assert b.size > 0
    np.testing.assert_array_equal(tracks.frame[nbr[b, g]], tracks.frame[index.row[b]])


# ---------------------------------------------------------------- NGSIM CSV = NGSIM text

def test_csv_export_reads_like_the_text_file(tmp_path):
    txt = corpus.make_fixture("ngsim-txt", tmp_path / "txt")
    csv = corpus.make_fixture("ngsim-csv", tmp_path / "csv")
    pd.testing.assert_frame_equal(NgsimAdapter().load(csv, {}, progress=False).tracks,
                                  NgsimAdapter().load(txt, {}, progress=False).tracks)


def ngsim_file(kind, directory, edit_lines):
    """The NGSIM fixture as `kind` (ngsim-txt or ngsim-csv) in `directory`, its lines edited."""
    d = corpus.make_fixture(kind, directory)
    name = corpus.NGSIM_TXT if kind == "ngsim-txt" else corpus.NGSIM_CSV
    corpus.write_lines(d / name, edit_lines(corpus.lines_of(d / name)))
    return d


def field(kind, column, value):
    """Edit of one line: `column` becomes `value`, in either format."""
    if kind == "ngsim-txt":
        return lambda s: corpus.with_field(s, corpus.TXT_COLUMN[column], value)
    return lambda s: corpus.with_field(s, corpus.CSV_COLUMN[column], value, ",")


DEFECTS = {   # defect: {format: (edit of the line holding vehicle 1's frame 12, reason)}
    "truncated row": {"ngsim-txt": (lambda s: " ".join(s.split()[:17]), "expected 18 whitespace-separated "
                                    "columns, found 17"),
                      "ngsim-csv": (lambda s: s.rsplit(",", 1)[0], "expected 25 comma-separated fields, found 24")},
    "empty Lane_ID": {"ngsim-txt": (lambda s: " ".join(s.split()[:13] + s.split()[14:]), "found 17"),
                      "ngsim-csv": (field("ngsim-csv", "Lane_ID", ""), "empty field in Lane_ID")},
    "Lane_ID 99": {kind: (field(kind, "Lane_ID", "99"), "lane 99 is outside this recording's lanes 1..8")
                   for kind in ("ngsim-txt", "ngsim-csv")},
    "NaN Local_Y": {kind: (field(kind, "Local_Y", "nan"), "expected a number in Local_Y, found 'nan'")
                    for kind in ("ngsim-txt", "ngsim-csv")},
    "conflicting duplicate": {kind: (lambda s, kind=kind: s + "\n" + field(kind, "v_Vel", "41")(s),
                                     "vehicle 1 at frame 12 is also on line {line}")
                              for kind in ("ngsim-txt", "ngsim-csv")},
}


@pytest.mark.parametrize("defect", list(DEFECTS))
@pytest.mark.parametrize("kind", ["ngsim-txt", "ngsim-csv"])
def test_csv_and_text_refuse_the_same_defects(kind, defect, tmp_path):
    """The same defect on vehicle 1's frame 12: line 12 of the text file, line 13 of the CSV (its
    header is line 1). A duplicate comes on the next line and names this one."""
    edit, reason = DEFECTS[defect][kind]
    line = 12 if kind == "ngsim-txt" else 13
    d = ngsim_file(kind, tmp_path, lambda ls: ls[:line - 1] + edit(ls[line - 1]).split("\n") + ls[line:])
    with pytest.raises(BadInput) as info:
        NgsimAdapter().load(d, {}, progress=False)
    named = line + 1 if defect == "conflicting duplicate" else line
    assert info.value.line == named and reason.format(line=line) in str(info.value), str(info.value)


# ---------------------------------------------------------------- files that cannot be read

def deny(monkeypatch, target):
    """Opening `target` fails with PermissionError, as for a file without read permission."""
    real = builtins.open

    def guarded(file, *args, **kwargs):
        if os.fspath(file) == os.fspath(target):
            raise PermissionError(13, "Permission denied", os.fspath(file))
        return real(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", guarded)
    monkeypatch.setattr(io, "open", guarded)


@pytest.mark.parametrize("kind, name", [("ngsim-txt", corpus.NGSIM_TXT), ("ngsim-csv", corpus.NGSIM_CSV),
                                        ("highd", corpus.HD_META), ("round", corpus.RD_TRACKS),
                                        ("ngsim-mat-v5", "ValSet.mat"), ("commonroad", corpus.CR_SCENE)])
def test_unreadable_file_is_one_line(kind, name, tmp_path, monkeypatch, capsys):
    from benchmark import registry

    d = corpus.make_fixture(kind, tmp_path / "data")
    deny(monkeypatch, d / name)
    adapter = registry.dataset(corpus.ADAPTER_OF[kind])
    with pytest.raises(BadInput, match="cannot be read \\(Permission denied\\)") as info:
        if adapter.prewindowed:
            adapter.index(d, {}, Protocol().replace(split_rule="from-file", lat_rule="from-file",
                                                    lon_rule="from-file"))
        else:
            adapter.load(d, {}, progress=False)
    assert name in str(info.value)
    # through `bench run`: the data fingerprint, read first, says the same
    args = ["run", "--models", "cv", "--dataset", corpus.ADAPTER_OF[kind], "--data-dir", str(d), "--out",
            str(tmp_path / "runs"), "--no-progress"]
    assert main(args + ["--protocol", corpus.PROTOCOL_OF.get(corpus.ADAPTER_OF[kind], "deo2018")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and name in err and "cannot be read (Permission denied)" in err, err


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads files without read permission")
def test_file_without_read_permission(tmp_path, capsys):
    d = corpus.make_fixture("ngsim-txt", tmp_path / "data")
    (d / corpus.NGSIM_TXT).chmod(0)
    try:
        assert main(["run", "--models", "cv", "--dataset", "ngsim", "--data-dir", str(d), "--no-progress",
                     "--out", str(tmp_path / "runs")]) == 2
    finally:
        (d / corpus.NGSIM_TXT).chmod(0o644)
    assert "cannot be read" in capsys.readouterr().err
