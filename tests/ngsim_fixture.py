"""Hand-made NGSIM-format fixtures: vehicles described by lane and position per frame.

Every vehicle drives at 4 ft per frame (40 ft/s); `base` is its Local_Y at frame 0, so the
longitudinal gap between two vehicles is constant and the grid answers are easy to work out.
"""

from pathlib import Path

import numpy as np

SPEED_FT_PER_FRAME = 4.0
LANE_WIDTH_FT = 12.0


def vehicle(vid, frames, lanes, base, lane_width=LANE_WIDTH_FT, x_of_lane=True):
    """Rows (18 NGSIM columns, feet) of one vehicle. `lanes`: one lane or one per frame."""
    frames = np.asarray(list(frames), float)
    lanes = np.broadcast_to(np.asarray(lanes, float), frames.shape)
    n = len(frames)
    y = base + SPEED_FT_PER_FRAME * frames
    x = (lanes - 0.5) * lane_width
    zeros = np.zeros(n)
    return np.column_stack([
        np.full(n, vid), frames, np.full(n, n), 1118846979700 + 100 * frames, x, y, x, y,
        np.full(n, 15.0), np.full(n, 6.0), np.full(n, 2), np.full(n, 40.0), zeros, lanes,
        zeros, zeros, zeros, zeros])


def write(path: Path, vehicles) -> Path:
    rows = np.vstack(vehicles)
    order = np.lexsort((rows[:, 1], rows[:, 0]))
    np.savetxt(path, rows[order], fmt="%.3f")
    return path


def lanes_with_change(n, first_lane, changes):
    """Per-frame lanes for n frames: start in `first_lane`, then {row: new lane}."""
    out = np.full(n, first_lane, float)
    for row, lane in sorted(changes.items()):
        out[row:] = lane
    return out


def standard_fixture(directory: Path) -> Path:
    """The fixture the core tests work out by hand (see tests/test_windowing.py).

    US-101, ids 1..12: split ul1 = round(0.7*12) = 8, ul2 = round(0.8*12) = 10 (MATLAB round).
    Ego 1 (train) in lane 2 at base 500, frames 1..100. Its neighbours (constant gaps):
      2 lane 1, dy +37     -> cell round(127/15)=8,  index 0*13+8 = 8
      3 lane 2, dy -82.5   -> cell round(7.5/15)=1 (half away from zero), index 13+1 = 14;
                              enters at frame 50, so only from frame 80 on (30 rows of past)
      4 lane 3, dy +89.9   -> cell round(179.9/15)=12, index 26+12 = 38
      5 lane 3, dy +90     -> outside (|dy| < 90 only)
      6 lane 2, dy 0       -> skipped (the reference skips dy == 0 in the own lane)
      7 lane 3, dy -30 and 9 (val) lane 3, dy -28 -> both cell 4, index 30: 9 wins the cell
                              (higher id) and, being in another split, leaves it empty
    8 (train), 10 (val): fillers far away. 11 (test): on-ramp lane 7 (collapsed to 6) for rows
    0..79, then lane 5. 12 (test): lane 3, lane 4 from row 60, lane 3 again from row 120.
    """
    path = directory / "us101-0750-0805.txt"
    f100 = range(1, 101)
    return write(path, [
        vehicle(1, f100, 2, 500.0),
        vehicle(2, f100, 1, 537.0),
        vehicle(3, range(50, 101), 2, 417.5),
        vehicle(4, f100, 3, 589.9),
        vehicle(5, f100, 3, 590.0),
        vehicle(6, f100, 2, 500.0),
        vehicle(7, f100, 3, 470.0),
        vehicle(8, f100, 5, 3000.0),
        vehicle(9, f100, 3, 472.0),
        vehicle(10, f100, 5, 3500.0),
        vehicle(11, range(1, 151), lanes_with_change(150, 7, {80: 5}), 5000.0),
        vehicle(12, range(1, 201), lanes_with_change(200, 3, {60: 4, 120: 3}), 8000.0),
    ])
