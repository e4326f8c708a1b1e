"""How alike are two datasets in what matters for prediction (`bench data compare`).

`profile(data, protocol)` measures one dataset (a canonical track table) into a `Profile`;
`compare(a, b)` sets two profiles side by side in a JSON-ready report; `format_report` prints it
and `plot_profiles` draws one panel per quantity (PNG and PDF). B is the reference (e.g. the real
scenes): A is re-weighted to B's mix of traffic states.

Rules (the same for both datasets; every number is a field of `Rules`):

- Derivatives. Positions are smoothed by a local cubic polynomial (Savitzky-Golay) over a centred
  window of `smooth_window_s` (rounded to an odd number of frames at the dataset's frame rate);
  speed, longitudinal acceleration and jerk are the 1st-3rd derivatives of the fitted y at the
  window's centre, lateral speed the 1st derivative of x. A row is used only when its whole
  window lies inside its track without a frame gap. The position residual (x or y minus its
  fitted value) measures the high-frequency content that smoothing removes (tracking noise).
- Traffic state. Each row's state speed is the mean smoothed speed of every vehicle of the same
  recording and frame within +-`state_radius_m` (longitudinal, any lane; the row itself
  included). States are binned by `state_bin_m_s`. Real US-101 scenes are mostly congested, so
  distances are computed per state bin (only bins where both datasets have at least
  `min_samples` values of the quantity) and averaged with B's share of values per bin as the
  weight; quantiles, class shares and lane-change rates are over the same bins with A's values
  re-weighted to B's mix of bins.
- Headways. The leader is the nearest vehicle ahead in the same lane at the same frame; space
  headway = front-to-front gap (m), time headway = gap / the follower's smoothed speed (s, only
  at speeds >= `headway_min_speed_m_s`). Counted only when the gap is at most `headway_max_m`
  and the follower is at least `headway_max_m` behind the furthest position seen in its
  recording, so that a leader that close would be inside the observed road: the distributions
  are censored at `headway_max_m` in the same way for both datasets, whatever their road length.
- Lane changes: changes between lanes a vehicle stays in for at least `lc_settle_s` (or until
  its track begins or ends), so that a vehicle straddling a marking, whose lane number flickers
  (the real scenes have such vehicles), changes lanes only when it settles; lanes as the protocol
  collapses them (US-101: every lane >= 6 is 6, so entering the auxiliary lane from the on-ramp
  is no lane change); per vehicle-km of longitudinal travel. A lane change's duration is the time
  its smoothed lateral position takes to cross the band of +-`lc_band_m` around the marking
  (where the lane number changes); lane changes cut by the track's (or the smoothing's) ends are
  left out. Real scenes hold few of them, so their distances are over the events of every common
  state bin of speed pooled (unweighted), not per bin.
- Maneuver classes: the protocol's own lateral and longitudinal labels and maneuver subsets
  (benchmark.windowing), over the protocol's sample rows.

Distances: Wasserstein-1 in the quantity's unit (scipy.stats.wasserstein_distance), the two-sample
Kolmogorov-Smirnov statistic (scipy.stats.ks_2samp), and for class shares the total-variation
distance 1/2 sum |p_a - p_b|.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from benchmark.data.base import TrackData
from benchmark.errors import BenchError
from benchmark.files import write_text_atomic
from benchmark.protocol import SUBSETS, Protocol


@dataclass(frozen=True)
class Rules:
    """Every number that shapes a comparison (see the module docstring)."""

    smooth_window_s: float = 1.5
    smooth_order: int = 3
    state_radius_m: float = 100.0
    state_bin_m_s: float = 5.0
    min_samples: int = 100
    headway_max_m: float = 60.0
    headway_min_speed_m_s: float = 2.0
    lc_band_m: float = 0.5
    lc_settle_s: float = 1.0
    quantiles: tuple = (0.05, 0.25, 0.5, 0.75, 0.95)

    def text(self) -> str:
        return (f"comparable states: rows binned by the local state speed (mean smoothed speed of the vehicles "
                f"within +-{self.state_radius_m:g} m at the same instant) in {self.state_bin_m_s:g} m/s bins; "
                f"distances per bin with >= {self.min_samples} values in both datasets, averaged with the "
                f"reference's share per bin; quantiles and shares re-weight the first dataset to the reference's "
                f"bin mix. Derivatives: cubic Savitzky-Golay over {self.smooth_window_s:g} s, the same for both. "
                f"Headways: same-lane leader within {self.headway_max_m:g} m (censored there for both).")


# (name, unit, what) of every per-row quantity, in report order
CONTINUOUS = (
    ("speed", "m/s", "longitudinal speed"),
    ("accel", "m/s^2", "longitudinal acceleration"),
    ("jerk", "m/s^3", "longitudinal jerk"),
    ("lateral_speed", "m/s", "lateral speed"),
    ("time_headway", "s", "time headway to the same-lane leader"),
    ("space_headway", "m", "space headway to the same-lane leader"),
    ("residual_x", "m", "lateral position minus its smoothed value"),
    ("residual_y", "m", "longitudinal position minus its smoothed value"),
    ("lane_change_s", "s", "lane-change duration"),
)
POOLED = ("lane_change_s",)         # rare events: pooled over the common speed bins, not per bin
MIN_POOLED_EVENTS = 5
LATERAL_CLASSES, LONGITUDINAL_CLASSES = ("keep", "left", "right"), ("normal", "brake", "accelerate")


@dataclass
class Profile:
    """One dataset measured for comparison.

    values {quantity: (N_q,) float64} and states {quantity: (N_q,) float64 state speed, m/s} per
    quantity of CONTINUOUS; lane_change_km {"changes", "km", "state"} per row with a state;
    classes {"lateral" | "longitudinal" | "subset": (S,) int codes} of the protocol's sample rows
    class_rows (S,) that have a state speed, class_states (S,).
    """

    name: str
    rows: int
    vehicles: int
    dt_s: float
    values: dict = field(default_factory=dict)
    states: dict = field(default_factory=dict)
    lane_change_km: dict = field(default_factory=dict)
    classes: dict = field(default_factory=dict)
    class_states: np.ndarray = field(default_factory=lambda: np.zeros(0))
    class_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


# ---------------------------------------------------------------------------------------------
# per-row measurements

def frame_period(tracks: pd.DataFrame) -> float:
    """Seconds per frame: the median of dt / dframe over consecutive rows of one vehicle."""
    rec, veh = tracks["recording"].to_numpy(), tracks["vehicle_id"].to_numpy()
    same = (rec[1:] == rec[:-1]) & (veh[1:] == veh[:-1])
    if not same.any():
        raise BenchError("no vehicle has two rows: nothing to compare")
    return float(np.median(np.diff(tracks["t"].to_numpy())[same] / np.diff(tracks["frame"].to_numpy())[same]))


def track_starts_ends(tracks: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """First and last row index of each row's track, (R,) each."""
    from benchmark.windowing import track_bounds

    return track_bounds(tracks["recording"].to_numpy(), tracks["vehicle_id"].to_numpy())


def window_rows(dt_s: float, window_s: float) -> int:
    """The smoothing window in frames: odd, at least 5 (a cubic needs more than 4 points)."""
    n = int(round(window_s / dt_s))
    return max(5, n + 1 - n % 2)


def smoothing_valid(frame, start, end, half: int) -> np.ndarray:
    """(R,) True where rows i-half .. i+half are all of row i's track and without a frame gap."""
    rows = np.arange(len(frame))
    inside = (rows - half >= start) & (rows + half <= end)
    lo, hi = np.maximum(rows - half, 0), np.minimum(rows + half, len(frame) - 1)
    return inside & (frame[hi] - frame[lo] == 2 * half)


def savgol_derivatives(values: np.ndarray, window: int, order: int, dt_s: float, derivs=(0, 1, 2, 3)):
    """{d: (R,) the d-th derivative of the local polynomial fit at each row}; rows are not
    separated by track here: use `smoothing_valid` to keep the rows whose window is one track."""
    from scipy.signal import savgol_coeffs

    out = {}
    for d in derivs:
        if d > order:
            raise BenchError(f"derivative {d} of a polynomial of order {order}")
        kernel = savgol_coeffs(window, order, deriv=d, delta=dt_s, use="conv")
        out[d] = np.convolve(values, kernel, mode="same")
    return out


def state_speeds(tracks: pd.DataFrame, speed: np.ndarray, radius_m: float) -> np.ndarray:
    """(R,) mean of the finite `speed` values of the same recording and frame within +-radius_m
    of each row's y (any lane); NaN where there is none."""
    y = tracks["y"].to_numpy(np.float64)
    code = _instant_codes(tracks)
    known = np.isfinite(speed)
    width = float(np.ptp(y)) + 2 * radius_m + 1.0 if len(y) else 1.0
    y0 = y.min() if len(y) else 0.0
    keys_all = code * width + (y - y0)
    order = np.argsort(keys_all[known], kind="stable")
    keys = keys_all[known][order]
    total = np.r_[0.0, np.cumsum(speed[known][order])]
    lo = np.searchsorted(keys, keys_all - radius_m, "left")
    hi = np.searchsorted(keys, keys_all + radius_m, "right")
    count = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (total[hi] - total[lo]) / np.maximum(count, 1), np.nan)


def _instant_codes(tracks: pd.DataFrame) -> np.ndarray:
    """(R,) one integer per (recording, frame)."""
    rec, frame = tracks["recording"].to_numpy(np.int64), tracks["frame"].to_numpy(np.int64)
    return np.unique(rec * (frame.max() + 1 if len(frame) else 1) + frame, return_inverse=True)[1]


def leader_gaps(tracks: pd.DataFrame) -> np.ndarray:
    """(R,) front-to-front gap (m) to the nearest vehicle ahead in the same lane and frame; NaN
    where there is none or the lane is unknown (0)."""
    y, lane = tracks["y"].to_numpy(np.float64), tracks["lane"].to_numpy(np.int64)
    code = _instant_codes(tracks)
    order = np.lexsort((y, lane, code))
    same_next = np.r_[(code[order][1:] == code[order][:-1]) & (lane[order][1:] == lane[order][:-1]), False]
    gap_sorted = np.where(same_next, np.r_[y[order][1:], 0.0] - y[order], np.nan)
    gap = np.empty(len(y))
    gap[order] = gap_sorted
    return np.where(lane != 0, gap, np.nan)


def lane_change_durations(lane, x_smooth, valid, start, end, band_m: float, dt_s: float):
    """(durations s, rows of the crossing) of the lane changes seen whole.

    A lane change at row i: lane[i] != lane[i-1] in one track, both known; towards the right
    (higher lane, +x) if lane[i] > lane[i-1]. Its marking is at x_c = (x[i-1] + x[i]) / 2 (the
    smoothed lateral position x_smooth). The duration runs from the last valid row before i that is
    at least band_m on the old lane's side of x_c to the first valid row after i at least band_m on
    the new side; a lane change whose track (or the smoothing's valid rows) ends before either is
    left out, and so is one whose next lane change starts before it is complete.
    """
    rows = np.arange(len(lane))
    prev = np.r_[0, lane[:-1]]
    events = rows[(rows > start) & (lane != prev) & (lane != 0) & (prev != 0)]
    durations, kept = [], []
    for i in events:
        sign = 1.0 if lane[i] > lane[i - 1] else -1.0
        x_c = 0.5 * (x_smooth[i - 1] + x_smooth[i])
        before = np.arange(start[i], i)[::-1]
        after = np.arange(i, end[i] + 1)
        first = _first(before, valid[before], sign * (x_c - x_smooth[before]) >= band_m)
        last = _first(after, valid[after], sign * (x_smooth[after] - x_c) >= band_m)
        if first is None or last is None:
            continue
        if (lane[first:i] != lane[i - 1]).any() or (lane[i:last + 1] != lane[i]).any():
            continue                                      # another lane change inside the band
        durations.append((last - first) * dt_s)
        kept.append(i)
    return np.asarray(durations, np.float64), np.asarray(kept, np.int64)


def _first(rows, valid, reached):
    """The first of `rows` (in the order given) where `reached`, if every row up to it is valid."""
    hit = np.flatnonzero(reached & valid)
    if hit.size == 0 or not valid[:hit[0] + 1].all():
        return None
    return int(rows[hit[0]])


def profile(data: TrackData, protocol: Protocol, rules: Rules = Rules(), name: str = "") -> Profile:
    """Measure one dataset (see the module docstring for every rule)."""
    from benchmark.windowing import build_track_arrays

    tracks = data.tracks
    if len(tracks) == 0:
        raise BenchError(f"{name or 'dataset'}: no rows to compare")
    dt = frame_period(tracks)
    window = window_rows(dt, rules.smooth_window_s)
    start, end = track_starts_ends(tracks)
    frame = tracks["frame"].to_numpy(np.int64)
    valid = smoothing_valid(frame, start, end, window // 2)
    fit = {}
    for axis in ("x", "y"):
        values = tracks[axis].to_numpy(np.float64)
        values = values - values[start]                  # small numbers: no cancellation in the fit
        fit[axis] = savgol_derivatives(values, window, rules.smooth_order, dt,
                                       (0, 1, 2, 3) if axis == "y" else (0, 1))
        fit[axis]["raw"] = values
    speed = np.where(valid, fit["y"][1], np.nan)
    state = state_speeds(tracks, speed, rules.state_radius_m)
    tr = build_track_arrays(data, protocol)
    per_row = {
        "speed": speed, "accel": fit["y"][2], "jerk": fit["y"][3], "lateral_speed": fit["x"][1],
        "residual_x": fit["x"]["raw"] - fit["x"][0], "residual_y": fit["y"]["raw"] - fit["y"][0],
    }
    out = Profile(name, len(tracks), int((start == np.arange(len(start))).sum()), dt)
    for q, v in per_row.items():
        keep = valid & np.isfinite(state)
        out.values[q], out.states[q] = v[keep], state[keep]
    _add_headways(out, tracks, speed, state, rules)
    x_smooth = np.where(valid, fit["x"][0], np.nan)
    durations, at = lane_change_durations(tr.lane, x_smooth, valid, start, end, rules.lc_band_m, dt)
    keep = np.isfinite(state[at])
    out.values["lane_change_s"], out.states["lane_change_s"] = durations[keep], state[at][keep]
    _add_lane_change_rate(out, tr.lane, tracks["y"].to_numpy(), start, end, state,
                          max(1, int(round(rules.lc_settle_s / dt))))
    _add_classes(out, data, tr, protocol, state)
    return out


def _add_headways(out: Profile, tracks, speed, state, rules: Rules) -> None:
    gap = leader_gaps(tracks)
    y = tracks["y"].to_numpy()
    furthest = tracks.groupby("recording")["y"].transform("max").to_numpy()
    seen = np.isfinite(gap) & (gap > 0) & (gap <= rules.headway_max_m) & (y <= furthest - rules.headway_max_m)
    seen &= np.isfinite(state)
    out.values["space_headway"], out.states["space_headway"] = gap[seen], state[seen]
    timed = seen & np.isfinite(speed) & (speed >= rules.headway_min_speed_m_s)
    out.values["time_headway"], out.states["time_headway"] = gap[timed] / speed[timed], state[timed]


def settled_lane_changes(lane, start, end, min_rows: int) -> np.ndarray:
    """(R,) True at the first row of every lane a vehicle settles in after another one.

    A run of rows in one lane counts when it lasts at least min_rows rows or begins or ends its
    track (whose length is unknown there); shorter runs, e.g. a vehicle straddling a marking whose
    lane flickers, are ignored, and so are rows of unknown lane (0). A change is a counted run whose
    previous counted run in the same track has another lane.
    """
    n = len(lane)
    rows = np.arange(n)
    first = np.flatnonzero((rows == start) | (lane != np.r_[-1, lane[:-1]]))
    last = np.r_[first[1:] - 1, n - 1]
    held = (last - first + 1 >= min_rows) | (first == start[first]) | (last == end[first])
    runs = first[held & (lane[first] != 0)]
    change = np.r_[False, (start[runs][1:] == start[runs][:-1]) & (lane[runs][1:] != lane[runs][:-1])]
    out = np.zeros(n, bool)
    out[runs[change]] = True
    return out


def _add_lane_change_rate(out: Profile, lane, y, start, end, state, min_rows: int) -> None:
    has_prev = np.arange(len(lane)) > start
    change = settled_lane_changes(lane, start, end, min_rows)
    km = np.where(has_prev, np.abs(np.diff(y, prepend=y[:1])), 0.0) / 1000.0
    known = np.isfinite(state) & (lane != 0)
    out.lane_change_km = {"changes": change[known].astype(np.float64), "km": km[known], "state": state[known]}


def _add_classes(out: Profile, data: TrackData, tr, protocol: Protocol, state) -> None:
    from benchmark.windowing import maneuver_labels, path_length, row_headings, sample_rows

    rows = sample_rows(tr, protocol)
    travelled = path_length(tr)
    needs_heading = protocol.frame == "ego-heading" or protocol.lat_rule == "heading-change"
    heading = row_headings(tr, travelled, protocol) if needs_heading else None
    lat, lon, subset = maneuver_labels(data, rows, tr, travelled, heading, protocol)
    keep = np.isfinite(state[rows])
    out.classes = {"lateral": lat[keep], "longitudinal": lon[keep], "subset": subset[keep]}
    out.class_states, out.class_rows = state[rows][keep], rows[keep]


# ---------------------------------------------------------------------------------------------
# comparison

def state_bins(states: np.ndarray, width: float) -> np.ndarray:
    """(N,) int64 bin number floor(state / width)."""
    return np.floor(np.asarray(states) / width).astype(np.int64)


def common_bins(bins_a: np.ndarray, bins_b: np.ndarray, min_count: float, weights_a=None, weights_b=None):
    """Sorted bins where both have at least min_count (of the weights, if given; else of values)."""
    def counts(bins, weights):
        return pd.Series(np.ones(len(bins)) if weights is None else weights).groupby(bins).sum()
    ca, cb = counts(bins_a, weights_a), counts(bins_b, weights_b)
    both = ca.index.intersection(cb.index)
    return np.array(sorted(b for b in both if ca[b] >= min_count and cb[b] >= min_count), np.int64)


def reweight_to(bins_a: np.ndarray, bins_b: np.ndarray, used: np.ndarray) -> np.ndarray:
    """(N_a,) weights summing to 1 that give A's rows B's share of rows per `used` bin (0 in others)."""
    def share(bins):
        s = pd.Series(np.ones(len(bins))).groupby(bins).sum().reindex(used, fill_value=0.0)
        return s / s.sum()
    sa, sb = share(bins_a), share(bins_b)
    ratio = (sb / sa).reindex(bins_a).to_numpy()
    return np.nan_to_num(ratio, nan=0.0, posinf=0.0) / max(len(bins_a), 1)


def weighted_quantiles(values: np.ndarray, weights: np.ndarray, qs) -> list:
    """Quantiles of the distribution that puts weights[i] on values[i] (inverse of its CDF);
    None for each when there is no value."""
    keep = weights > 0
    v, w = values[keep], weights[keep]
    if v.size == 0:
        return [None] * len(qs)
    order = np.argsort(v, kind="stable")
    cdf = np.cumsum(w[order]) / w.sum()
    return [float(v[order][min(np.searchsorted(cdf, q, "left"), v.size - 1)]) for q in qs]


def distance_by_bin(values_a, bins_a, values_b, bins_b, used) -> dict:
    """Per used bin: counts, W1 and KS; and their means weighted by B's share of values."""
    from scipy.stats import ks_2samp, wasserstein_distance

    per_bin, weights = [], []
    for b in used:
        va, vb = values_a[bins_a == b], values_b[bins_b == b]
        per_bin.append({"bin": int(b), "n_a": int(va.size), "n_b": int(vb.size),
                        "w1": float(wasserstein_distance(va, vb)), "ks": float(ks_2samp(va, vb).statistic)})
        weights.append(vb.size)
    if not per_bin:
        return {"w1": None, "ks": None, "per_bin": []}
    w = np.asarray(weights, float) / sum(weights)
    return {"w1": float(sum(p["w1"] * wi for p, wi in zip(per_bin, w, strict=True))),
            "ks": float(sum(p["ks"] * wi for p, wi in zip(per_bin, w, strict=True))), "per_bin": per_bin}


def compare_quantity(a: Profile, b: Profile, name: str, rules: Rules) -> dict:
    va, vb = a.values[name], b.values[name]
    ba, bb = state_bins(a.states[name], rules.state_bin_m_s), state_bins(b.states[name], rules.state_bin_m_s)
    used = common_bins(ba, bb, rules.min_samples)
    in_a, in_b = np.isin(ba, used), np.isin(bb, used)
    weights = reweight_to(ba[in_a], bb[in_b], used)
    out = distance_by_bin(va[in_a], ba[in_a], vb[in_b], bb[in_b], used)
    out.update({"bins": [_bin_label(u, rules) for u in used], "bin_ids": used.tolist(),
                "n_a": int(in_a.sum()), "n_b": int(in_b.sum()),
                "quantiles_a": weighted_quantiles(va[in_a], weights, rules.quantiles),
                "quantiles_b": weighted_quantiles(vb[in_b], np.ones(int(in_b.sum())), rules.quantiles)})
    return out


def compare_pooled(a: Profile, b: Profile, name: str, rules: Rules, bins: list) -> dict:
    """Distances over every value whose state lies in `bins`, pooled (for rare events)."""
    from scipy.stats import ks_2samp, wasserstein_distance

    va, vb = (p.values[name][np.isin(state_bins(p.states[name], rules.state_bin_m_s), bins)] for p in (a, b))
    enough = min(va.size, vb.size) >= MIN_POOLED_EVENTS
    return {"w1": float(wasserstein_distance(va, vb)) if enough else None,
            "ks": float(ks_2samp(va, vb).statistic) if enough else None, "per_bin": [],
            "bins": [_bin_label(u, rules) for u in bins] if enough else [], "bin_ids": list(bins) if enough else [],
            "n_a": int(va.size), "n_b": int(vb.size), "pooled": True,
            "quantiles_a": weighted_quantiles(va, np.ones(va.size), rules.quantiles),
            "quantiles_b": weighted_quantiles(vb, np.ones(vb.size), rules.quantiles)}


def compare_lane_change_rate(a: Profile, b: Profile, rules: Rules) -> dict:
    """Lane changes per vehicle-km per common bin (>= 0.5 vehicle-km in both) and over them,
    A weighted to B's vehicle-km per bin."""
    ka, kb = a.lane_change_km, b.lane_change_km
    ba, bb = state_bins(ka["state"], rules.state_bin_m_s), state_bins(kb["state"], rules.state_bin_m_s)
    used = common_bins(ba, bb, 0.5, ka["km"], kb["km"])
    rows = []
    for bin_ in used:
        ra = ka["changes"][ba == bin_].sum() / ka["km"][ba == bin_].sum()
        rb = kb["changes"][bb == bin_].sum() / kb["km"][bb == bin_].sum()
        rows.append({"bin": _bin_label(bin_, rules), "per_km_a": float(ra), "per_km_b": float(rb),
                     "km_a": float(ka["km"][ba == bin_].sum()), "km_b": float(kb["km"][bb == bin_].sum())})
    if not rows:
        return {"per_km_a": None, "per_km_b": None, "per_bin": []}
    share = np.array([r["km_b"] for r in rows]) / sum(r["km_b"] for r in rows)
    return {"per_km_a": float(sum(r["per_km_a"] * s for r, s in zip(rows, share, strict=True))),
            "per_km_b": float(sum(r["per_km_b"] * s for r, s in zip(rows, share, strict=True))),
            "per_bin": rows, "bins": [r["bin"] for r in rows]}


def compare_classes(a: Profile, b: Profile, kind: str, names, rules: Rules) -> dict:
    """Shares of each class over the common bins (A re-weighted to B's bin mix) and their TV distance."""
    ba, bb = state_bins(a.class_states, rules.state_bin_m_s), state_bins(b.class_states, rules.state_bin_m_s)
    used = common_bins(ba, bb, rules.min_samples)
    in_a, in_b = np.isin(ba, used), np.isin(bb, used)
    if not used.size:
        return {"classes": list(names), "share_a": None, "share_b": None, "tv": None, "bins": []}
    weights = reweight_to(ba[in_a], bb[in_b], used)
    ca, cb = a.classes[kind][in_a], b.classes[kind][in_b]
    share_a = [float(weights[ca == k].sum() / weights.sum()) for k in range(len(names))]
    share_b = [float((cb == k).mean()) for k in range(len(names))]
    tv = 0.5 * float(np.abs(np.subtract(share_a, share_b)).sum())
    return {"classes": list(names), "share_a": share_a, "share_b": share_b, "tv": tv,
            "bins": [_bin_label(u, rules) for u in used], "n_a": int(in_a.sum()), "n_b": int(in_b.sum())}


def _bin_label(bin_: int, rules: Rules) -> str:
    w = rules.state_bin_m_s
    return f"{bin_ * w:g}-{(bin_ + 1) * w:g}"


def _compare_continuous(a: Profile, b: Profile, rules: Rules) -> dict:
    out = {}
    for name, unit, what in CONTINUOUS:
        if name in POOLED:
            found = compare_pooled(a, b, name, rules, out["speed"]["bin_ids"])
        else:
            found = compare_quantity(a, b, name, rules)
        out[name] = {"unit": unit, "what": what, **found}
    return out


def compare(a: Profile, b: Profile, rules: Rules = Rules(), protocol: Protocol | None = None) -> dict:
    """The JSON-ready report: A against the reference B."""
    lon_names = LONGITUDINAL_CLASSES[:protocol.num_lon] if protocol else LONGITUDINAL_CLASSES[:2]
    return {
        "a": {"name": a.name, "rows": a.rows, "vehicles": a.vehicles, "dt_s": a.dt_s},
        "b": {"name": b.name, "rows": b.rows, "vehicles": b.vehicles, "dt_s": b.dt_s},
        "rules": {**asdict(rules), "text": rules.text()},
        "protocol": protocol.name if protocol else None,
        "quantities": _compare_continuous(a, b, rules),
        "lane_changes_per_km": compare_lane_change_rate(a, b, rules),
        "classes": {"lateral": compare_classes(a, b, "lateral", LATERAL_CLASSES, rules),
                    "longitudinal": compare_classes(a, b, "longitudinal", lon_names, rules),
                    "subset": compare_classes(a, b, "subset", SUBSETS, rules)},
    }


# ---------------------------------------------------------------------------------------------
# output

def _num(value, fmt=".3g") -> str:
    return "n/a" if value is None or (isinstance(value, float) and not np.isfinite(value)) else format(value, fmt)


def format_report(report: dict) -> str:
    """The report as text: one row per quantity, then lane-change rates and class shares."""
    from tabulate import tabulate

    a, b = report["a"]["name"], report["b"]["name"]
    qs = report["rules"]["quantiles"]
    pick = [qs.index(q) for q in (0.05, 0.5, 0.95)]
    rows = []
    for name, q in report["quantities"].items():
        qa = " / ".join(_num(q["quantiles_a"][i]) for i in pick)
        qb = " / ".join(_num(q["quantiles_b"][i]) for i in pick)
        rows.append([name, q["unit"], qa, qb, _num(q["w1"]), _num(q["ks"], ".3f"), f"{q['n_a']} / {q['n_b']}",
                     ", ".join(q["bins"]) or "none"])
    lines = [f"{a} (A) against {b} (B, reference); protocol {report['protocol']}",
             _wrap(report["rules"]["text"]), "",
             tabulate(rows, headers=["quantity", "unit", "A p5 / p50 / p95", "B p5 / p50 / p95", "W1", "KS",
                                     "n A / B", "state bins (m/s)"], tablefmt="simple"), ""]
    lc = report["lane_changes_per_km"]
    lines.append(f"lane changes per vehicle-km: A {_num(lc['per_km_a'])}, B {_num(lc['per_km_b'])} "
                 f"(bins {', '.join(lc.get('bins', [])) or 'none'})")
    for kind, c in report["classes"].items():
        if c["share_a"] is None:
            lines.append(f"{kind} classes: no common state bin")
            continue
        shares = ", ".join(f"{n} {sa:.3f}/{sb:.3f}" for n, sa, sb in zip(c["classes"], c["share_a"], c["share_b"],
                                                                         strict=True))
        lines.append(f"{kind} shares A/B: {shares}; TV {c['tv']:.3f}")
    return "\n".join(lines)


def _wrap(text: str) -> str:
    import textwrap

    return textwrap.fill(text, 110)


def plot_profiles(a: Profile, b: Profile, report: dict, out) -> list:
    """One panel per quantity: A (re-weighted to B's state mix) and B densities; lane-change
    rates per state bin; class shares. PNG and PDF at `out` (suffix added)."""
    import matplotlib.pyplot as plt

    from benchmark.plots import _save

    rules = Rules(**{k: v for k, v in report["rules"].items() if k != "text"})
    panels = [*CONTINUOUS, ("lane_changes_per_km", "", ""), *(("classes", k, "") for k in report["classes"])]
    cols = 4
    fig, axes = plt.subplots(-(-len(panels) // cols), cols, figsize=(13, 2.6 * -(-len(panels) // cols)))
    axes = axes.ravel()
    for ax, (name, unit, what) in zip(axes, panels, strict=False):
        if name == "lane_changes_per_km":
            _rate_panel(ax, report[name], a.name, b.name)
        elif name == "classes":
            _class_panel(ax, report["classes"][unit], unit, a.name, b.name)
        else:
            _density_panel(ax, a, b, name, unit, what, report["quantities"][name], rules)
    for ax in axes[len(panels):]:
        ax.axis("off")
    caption = (f"{a.name} (A, re-weighted to B's traffic-state mix) against {b.name} (B). "
               + report["rules"]["text"])
    return _save(fig, out, caption)


def _density_panel(ax, a: Profile, b: Profile, name, unit, what, q: dict, rules: Rules):
    bins_used = q["bin_ids"]
    ba, bb = state_bins(a.states[name], rules.state_bin_m_s), state_bins(b.states[name], rules.state_bin_m_s)
    in_a, in_b = np.isin(ba, bins_used), np.isin(bb, bins_used)
    va, vb = a.values[name][in_a], b.values[name][in_b]
    ax.set_title(f"{what} ({unit})", fontsize=8)
    if va.size == 0 or vb.size == 0:
        ax.text(0.5, 0.5, "no common state bin", ha="center", va="center", transform=ax.transAxes, fontsize=8)
        return
    if q.get("pooled"):
        weights = np.full(va.size, 1.0 / va.size)
    else:
        weights = reweight_to(ba[in_a], bb[in_b], np.asarray(bins_used, np.int64))
    lo, hi = np.percentile(np.r_[va, vb], [0.5, 99.5])
    edges = np.linspace(lo, hi, 41) if hi > lo else np.linspace(lo - 0.5, hi + 0.5, 41)
    ax.hist(va, edges, weights=weights, density=True, histtype="step", label=f"A {a.name}")
    ax.hist(vb, edges, density=True, histtype="step", label=f"B {b.name}")
    ax.text(0.98, 0.95, f"W1 {_num(q['w1'])}\nKS {_num(q['ks'], '.2f')}", ha="right", va="top",
            transform=ax.transAxes, fontsize=7)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6, loc="upper left")


def _rate_panel(ax, lc: dict, name_a, name_b):
    ax.set_title("lane changes per vehicle-km by state bin (m/s)", fontsize=8)
    if not lc["per_bin"]:
        ax.text(0.5, 0.5, "no common state bin", ha="center", va="center", transform=ax.transAxes, fontsize=8)
        return
    x = np.arange(len(lc["per_bin"]))
    ax.bar(x - 0.2, [r["per_km_a"] for r in lc["per_bin"]], 0.4, label=f"A {name_a}")
    ax.bar(x + 0.2, [r["per_km_b"] for r in lc["per_bin"]], 0.4, label=f"B {name_b}")
    ax.set_xticks(x, [r["bin"] for r in lc["per_bin"]], fontsize=7)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6)


def _class_panel(ax, c: dict, kind, name_a, name_b):
    ax.set_title(f"{kind} classes (share of samples)", fontsize=8)
    if c["share_a"] is None:
        ax.text(0.5, 0.5, "no common state bin", ha="center", va="center", transform=ax.transAxes, fontsize=8)
        return
    x = np.arange(len(c["classes"]))
    ax.bar(x - 0.2, c["share_a"], 0.4, label=f"A {name_a}")
    ax.bar(x + 0.2, c["share_b"], 0.4, label=f"B {name_b}")
    ax.set_xticks(x, c["classes"], fontsize=7)
    ax.set_yscale("log")
    ax.text(0.98, 0.95, f"TV {c['tv']:.3f}", ha="right", va="top", transform=ax.transAxes, fontsize=7)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6, loc="lower left")


# ---------------------------------------------------------------------------------------------
# the command

@dataclass(frozen=True)
class Side:
    """One dataset of a comparison as named on the command line."""

    dataset: str
    data_dir: str | None = None
    options: dict = field(default_factory=dict)


def compare_datasets(a: Side, b: Side, protocol: Protocol, out_dir, progress: bool = True,
                     rules: Rules = Rules()) -> tuple[dict, str, list]:
    """Load both datasets through their adapters, compare A against the reference B and write
    compare__A__B.{json,txt,png,pdf} under out_dir. Returns (report, text, written paths)."""
    import json
    from pathlib import Path

    from benchmark.data.base import checked_adapter
    from benchmark.results import safe_name
    from benchmark.storage import check_writable_dir

    adapters = tuple(checked_adapter(side.dataset, side.data_dir, side.options, flag, dir_flag)
                     for side, flag, dir_flag in ((a, "--set", "--data-dir"), (b, "--against-set", "--against-dir")))
    check_writable_dir(out_dir)
    profiles = []
    for side, adapter in zip((a, b), adapters, strict=True):
        data = adapter.load(side.data_dir, dict(side.options), progress=progress)
        label = side.dataset + "".join(f" {k}={v}" for k, v in sorted(side.options.items()))
        profiles.append(profile(data, protocol, rules, name=label))
    report = compare(*profiles, rules=rules, protocol=protocol)
    report["a"].update(dataset=a.dataset, data_dir=a.data_dir, options=dict(a.options))
    report["b"].update(dataset=b.dataset, data_dir=b.data_dir, options=dict(b.options))
    text = format_report(report)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = out_dir / f"compare__{safe_name(profiles[0].name)}__{safe_name(profiles[1].name)}"
    written = [stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".txt")]
    write_text_atomic(written[0], json.dumps(report, indent=1, sort_keys=True) + "\n")
    write_text_atomic(written[1], text + "\n")
    written += plot_profiles(*profiles, report, stem)
    return report, text, written
