"""The index built at scale: compact pointers, recording by recording, same values as one global search."""

import numpy as np

from benchmark.perf import synthetic_tracks
from benchmark.protocol import Protocol
from benchmark.windowing import (
    _NeighbourSearch,
    build_index,
    build_track_arrays,
    eligible_neighbours,
    neighbour_grid,
    pointer_dtype,
    recording_spans,
    sample_rows,
)


def test_per_recording_grid_equals_one_global_search():
    protocol = Protocol()
    data = synthetic_tracks(16_000, recordings=3, track_len=100)
    tr = build_track_arrays(data, protocol)
    rows = sample_rows(tr, protocol)
    assert len(recording_spans(tr.recording)) == 3
    global_grid = neighbour_grid(rows, tr, protocol, search=_NeighbourSearch(tr, protocol))
    per_recording = neighbour_grid(rows, tr, protocol)
    np.testing.assert_array_equal(per_recording, global_grid)
    assert (global_grid >= 0).any()
    np.testing.assert_array_equal(neighbour_grid(rows, tr, protocol, eligible=True),
                                  eligible_neighbours(global_grid, rows, tr, protocol))


def test_index_pointers_are_int32_and_values_keep_their_dtypes():
    tracks, index = build_index(synthetic_tracks(4_000, recordings=2, track_len=100), Protocol())
    assert index.row.dtype == index.nbr_rows.dtype == tracks.start.dtype == tracks.end.dtype == np.int32
    assert tracks.pos.dtype == np.float64 and tracks.frame.dtype == tracks.vehicle.dtype == np.int64
    assert pointer_dtype(2**31) == np.int64


def test_rows_not_grouped_by_recording_have_no_spans():
    assert recording_spans(np.array([1, 1, 2, 2, 1])) is None
    assert recording_spans(np.array([3, 3, 1])) == [(0, 2), (2, 3)]
    assert recording_spans(np.array([], np.int64)) == []
