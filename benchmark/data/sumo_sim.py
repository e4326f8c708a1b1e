"""`sim-us101`: a US-101-like weaving section simulated with SUMO, written as NGSIM raw files.

The network (built by `netconvert` from plain XML written here) runs along +x with its left road
edge on y = 0, so road-aligned coordinates are a sign flip away from SUMO's (front-bumper) x, y:

    lateral  Local_X = -y_sumo   (m from the left road edge, grows to the right)
    longitud Local_Y =  x_sumo   (m from the start of the study section)

    x (m):  -600 ........ 0 ===== 80 ============================= 560 ===== 640 ....... 800 .. 1500
            5 main lanes  |  study section (640 m, NGSIM US-101 is 2,100 ft)   |   5 lanes   2 lanes
            on-ramp (lane 7) joins at 80 and becomes the auxiliary lane (6),
            which ends at 560 in the off-ramp (lane 8).

The 5 -> 2 lane drop at x = 800 (the right lanes end) is the downstream bottleneck whose queue
reaches back into the section as demand rises: free flow in period 1, slowing in period 2,
stop-and-go in period 3. Lane numbers follow NGSIM US-101: 1-5 main lanes from the left,
6 auxiliary, 7 on-ramp, 8 off-ramp; they are read from the lateral position, so a lane change
shows up in Lane_ID when the front centre crosses the marking, as in NGSIM.

Lane changes take LANE_CHANGE_S seconds (SUMO's continuous lane-change model): the lateral
position moves continuously, never a whole lane within one 0.1 s step.

Output columns (feet, ft/s, ms): Local_X = -y / FT, Local_Y = x / FT (front centre), Global_X /
Global_Y = SUMO's network x / y in feet (no real map behind them), Global_Time = 07:50 on the
US-101 collection day plus the simulated time since the end of the warm-up, Frame_ID restarts
at 1 in every file, vehicle ids are 1, 2, ... in order of entry into the section, per file.
Ground truth no real dataset has (each vehicle's driver style, origin and route) is in meta.json.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from benchmark.data.base import DatasetAdapter
from benchmark.errors import BadInput, BenchError

FT = 0.3048                      # metres per foot
STEP_S = 0.1                     # simulation step and output period (NGSIM's 10 Hz)
WARMUP_S = 90.0                  # simulated before the first period so that the road is filled
LANE_CHANGE_S = 3.0              # duration of one lane-change manoeuvre
LANE_WIDTH_M = 3.66              # 12 ft, as on US-101
SECTION_M = 640.0                # length of the study section
MAIN_LANES = 5
DEFAULT_MINUTES = 6.0
NGSIM_COLUMNS = ("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
                 "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc",
                 "Lane_ID", "Preceding", "Following", "Space_Headway", "Time_Headway")
INSTALL_HINT = "SUMO is not installed: pip install 'bat-bench[sim]'"

PERIOD_FILES = ("us101-0750-0805.txt", "us101-0805-0820.txt", "us101-0820-0835.txt")
EPOCH_MS_0750 = 1118847000000    # 2005-06-15 07:50 PDT (the US-101 collection day), ms since epoch
LANE_AUX, LANE_ONRAMP, LANE_OFFRAMP = 6, 7, 8

# Network nodes (m). The ramps use the centre of their single lane as geometry.
MERGE_X, DIVERGE_X = 80.0, 560.0
_AUX_CENTRE_Y = -(MAIN_LANES + 0.5) * LANE_WIDTH_M
_NODES = {"A": (-600.0, 0.0), "B": (MERGE_X, 0.0), "C": (DIVERGE_X, 0.0), "D": (800.0, 0.0),
          "E": (1500.0, 0.0), "R0": (-400.0, -80.0), "O1": (860.0, -80.0)}
# edge id: (from, to, lanes, speed m/s, intermediate shape points or None)
_EDGES = {
    "up": ("A", "B", 5, 29.0, None),
    "onramp": ("R0", "B", 1, 20.0, [(-200.0, -45.0), (0.0, _AUX_CENTRE_Y - 2.0)]),
    "weave": ("B", "C", 6, 29.0, None),
    "offramp": ("C", "O1", 1, 20.0, [(640.0, _AUX_CENTRE_Y - 2.0), (760.0, -45.0)]),
    "down": ("C", "D", 5, 29.0, None),
    "neck": ("D", "E", 2, 29.0, None),
}
ROUTES = {
    "main_through": "up weave down neck", "main_exit": "up weave offramp",
    "ramp_through": "onramp weave down neck", "ramp_exit": "onramp weave offramp",
}


@dataclass(frozen=True)
class DriverStyle:
    """Car-following (Krauss) and lane-changing (LC2013) parameters of one driver style.

    speed_factor multiplies the speed limit (desired speed); accel/decel m/s^2; tau is the desired
    time headway (s); min_gap (m) the standstill gap; sigma the driver imperfection (0..1).
    lc_*: SUMO's lcAssertive (> 1 accepts smaller gaps), lcCooperative (0..1, yielding to
    others' lane changes), lcSpeedGain (eagerness to overtake), lcKeepRight (eagerness to return
    right). Trucks take the same style with their own size, top speed and an acceleration cap.
    """

    speed_factor: float
    accel: float
    decel: float
    tau: float
    min_gap: float
    sigma: float
    lc_assertive: float
    lc_cooperative: float
    lc_speed_gain: float
    lc_keep_right: float


STYLES = {
    "aggressive": DriverStyle(1.15, 3.2, 5.0, 0.7, 1.5, 0.6, 2.0, 0.3, 2.5, 0.3),
    "normal": DriverStyle(1.00, 2.6, 4.5, 1.1, 2.5, 0.4, 1.0, 1.0, 1.0, 1.0),
    "cautious": DriverStyle(0.90, 1.8, 3.5, 1.6, 3.5, 0.2, 0.7, 1.0, 0.4, 1.5),
}
STYLE_MIX = {"aggressive": 0.25, "normal": 0.5, "cautious": 0.25}
TRUCK_SHARE = 0.07
# (NGSIM v_Class, length m, width m, max speed m/s, accel cap m/s^2)
VEHICLE_CLASSES = {"car": (2, 4.6, 1.8, 45.0, None), "truck": (3, 12.0, 2.5, 27.0, 1.2)}


@dataclass(frozen=True)
class Period:
    """One output file: study time [start_s, end_s) after the warm-up, and demand in veh/h."""

    file: str
    start_s: float
    end_s: float
    main_veh_h: float
    ramp_veh_h: float


# Demand per period (veh/h): free flow, about the bottleneck's capacity, above it.
DEMAND_MAIN_VEH_H = (3200.0, 5000.0, 5800.0)
DEMAND_RAMP_VEH_H = (400.0, 600.0, 700.0)
EXIT_SHARE = {"main": 0.08, "ramp": 0.15}    # share of each origin leaving by the off-ramp


def periods(minutes: float) -> list[Period]:
    """Three equal periods covering `minutes` of study time; the warm-up uses period 1's demand."""
    if not minutes > 0:
        raise BenchError(f"--minutes must be positive, got {minutes}")
    length = minutes * 60.0 / 3
    demand = zip(PERIOD_FILES, DEMAND_MAIN_VEH_H, DEMAND_RAMP_VEH_H, strict=True)
    return [Period(f, WARMUP_S + i * length, WARMUP_S + (i + 1) * length, m, r)
            for i, (f, m, r) in enumerate(demand)]


# ---------------------------------------------------------------------------------------------
# SUMO binaries

def sumo_binaries() -> dict[str, str]:
    """Paths of `sumo` and `netconvert`: the `eclipse-sumo` package's, else the ones on PATH
    (a system SUMO); BenchError(INSTALL_HINT) when neither exists. meta.json records the version."""
    try:
        import sumo
        bin_dir = Path(sumo.SUMO_HOME) / "bin"
        found = {name: str(bin_dir / name) for name in ("sumo", "netconvert")}
        if all(Path(p).is_file() for p in found.values()):
            return found
    except ImportError:
        pass
    found = {name: shutil.which(name) for name in ("sumo", "netconvert")}
    if not all(found.values()):
        raise BenchError(INSTALL_HINT)
    return found


def _run(cmd: list[str], what: str) -> str:
    """Run a SUMO tool; its stdout, or BenchError with what it reported."""
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, check=False, env=_sumo_env())
    except OSError as exc:
        raise BenchError(f"{what} could not be started ({exc}); {INSTALL_HINT}") from None
    if done.returncode != 0:
        raise BenchError(f"{what} failed: {_last_error(done.stderr + done.stdout)}")
    return done.stdout


def _last_error(text: str) -> str:
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("Error")]
    return (errors or lines or ["no message"])[-1]


def sumo_version(sumo_bin: str) -> str:
    """E.g. '1.28.0', from the first line of `sumo --version`."""
    out = _run([sumo_bin, "--version"], "sumo --version")
    m = re.search(r"sumo\s+v?(\d[\w.+-]*)", out.splitlines()[0] if out else "", re.IGNORECASE)
    if not m:
        raise BenchError(f"cannot read the SUMO version from '{out[:80]}'")
    return m.group(1)


# ---------------------------------------------------------------------------------------------
# Scenario files

def _xml(root: ET.Element, path: Path) -> Path:
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


def _point(x: float, y: float) -> str:
    return f"{x:.2f},{y:.2f}"


def _ramp_shape(src: str, dst: str, via: list) -> str:
    """A ramp's centre line; its end at the section lies on the auxiliary lane's centre."""
    start = (DIVERGE_X, _AUX_CENTRE_Y) if src == "C" else _NODES[src]
    end = (MERGE_X, _AUX_CENTRE_Y) if dst == "B" else _NODES[dst]
    return " ".join(_point(*p) for p in [start, *via, end])


def write_network(workdir: Path, netconvert: str) -> Path:
    """Nodes, edges and lane connections as plain XML, then `netconvert` -> net.net.xml."""
    nodes = ET.Element("nodes")
    for node_id, (x, y) in _NODES.items():
        ET.SubElement(nodes, "node", id=node_id, x=str(x), y=str(y), type="priority")
    edges = ET.Element("edges")
    for edge_id, (src, dst, lanes, speed, via) in _EDGES.items():
        attrs = {"id": edge_id, "from": src, "to": dst, "numLanes": str(lanes), "speed": str(speed),
                 "width": str(LANE_WIDTH_M)}
        if via is not None:
            attrs.update(shape=_ramp_shape(src, dst, via), spreadType="center")
        ET.SubElement(edges, "edge", attrs)
    conns = ET.Element("connections")
    lane_pairs = [("onramp", "weave", 0, 0), ("weave", "offramp", 0, 0)]
    lane_pairs += [("up", "weave", k, k + 1) for k in range(MAIN_LANES)]
    lane_pairs += [("weave", "down", k + 1, k) for k in range(MAIN_LANES)]
    for src, dst, from_lane, to_lane in lane_pairs:
        ET.SubElement(conns, "connection", {"from": src, "to": dst, "fromLane": str(from_lane),
                                            "toLane": str(to_lane)})
    files = [_xml(el, workdir / f"net.{kind}.xml") for el, kind in ((nodes, "nod"), (edges, "edg"),
                                                                    (conns, "con"))]
    net = workdir / "net.net.xml"
    _run([netconvert, "--node-files", str(files[0]), "--edge-files", str(files[1]),
          "--connection-files", str(files[2]), "--offset.disable-normalization", "true",
          "--no-turnarounds", "true", "--output-file", str(net)], "netconvert")
    return net


def vtype_id(vclass: str, style: str) -> str:
    return f"{vclass}_{style}"


def _vtype_attrs(vclass: str, style: DriverStyle) -> dict[str, str]:
    _, length, width, max_speed, accel_cap = VEHICLE_CLASSES[vclass]
    accel = style.accel if accel_cap is None else min(style.accel, accel_cap)
    values = {
        "vClass": "passenger" if vclass == "car" else "truck", "length": length, "width": width,
        "maxSpeed": max_speed, "speedFactor": style.speed_factor, "speedDev": 0.05, "accel": accel,
        "decel": style.decel, "emergencyDecel": 9.0, "tau": style.tau, "minGap": style.min_gap,
        "sigma": style.sigma, "carFollowModel": "Krauss", "laneChangeModel": "LC2013",
        "lcAssertive": style.lc_assertive, "lcCooperative": style.lc_cooperative,
        "lcSpeedGain": style.lc_speed_gain, "lcKeepRight": style.lc_keep_right,
    }
    return {k: str(v) for k, v in values.items()}


def sample_departures(plan: list[Period], rng: np.random.Generator) -> pd.DataFrame:
    """Poisson arrivals per origin and period: depart (s), origin, route, vclass, style.

    Rows are in departure order; the row number is the SUMO vehicle id.
    """
    parts = []
    for i, period in enumerate(plan):
        start = 0.0 if i == 0 else period.start_s
        for origin, rate in (("main", period.main_veh_h), ("ramp", period.ramp_veh_h)):
            count = rng.poisson(rate / 3600.0 * (period.end_s - start))
            exits = rng.random(count) < EXIT_SHARE[origin]
            parts.append(pd.DataFrame({
                "depart": np.sort(rng.uniform(start, period.end_s, count)),
                "origin": origin,
                "route": np.where(exits, f"{origin}_exit", f"{origin}_through"),
                "vclass": np.where(rng.random(count) < TRUCK_SHARE, "truck", "car"),
                "style": rng.choice(list(STYLE_MIX), size=count, p=list(STYLE_MIX.values())),
            }))
    table = pd.concat(parts, ignore_index=True)
    return table.sort_values(["depart", "origin"], kind="stable").reset_index(drop=True)


def write_routes(workdir: Path, departures: pd.DataFrame) -> Path:
    """Vehicle types, the four routes and one <vehicle> per departure."""
    root = ET.Element("routes")
    for vclass in VEHICLE_CLASSES:
        for name, style in STYLES.items():
            ET.SubElement(root, "vType", id=vtype_id(vclass, name), **_vtype_attrs(vclass, style))
    for route_id, edges in ROUTES.items():
        ET.SubElement(root, "route", id=route_id, edges=edges)
    for sumo_id, row in enumerate(departures.itertuples(index=False)):
        lane = "0" if row.origin == "ramp" else "free"
        ET.SubElement(root, "vehicle", id=str(sumo_id), type=vtype_id(row.vclass, row.style),
                      route=row.route, depart=f"{row.depart:.1f}", departLane=lane, departSpeed="max")
    return _xml(root, workdir / "routes.rou.xml")


def write_study_area(workdir: Path) -> Path:
    """A polygon around the study section (both ramps included) that filters the FCD output."""
    root = ET.Element("additional")
    corners = [(0.0, 1.0), (SECTION_M, 1.0), (SECTION_M, -40.0), (0.0, -40.0), (0.0, 1.0)]
    ET.SubElement(root, "poly", id="study", shape=" ".join(_point(*c) for c in corners),
                  color="0,0,255", fill="0", layer="0")
    return _xml(root, workdir / "study.add.xml")


def sumo_command(sumo_bin: str, net: Path, routes: Path, area: Path, fcd: Path, end_s: float,
                 seed: int) -> list[str]:
    """The sumo call: 0.1 s steps up to end_s, CSV FCD (the file name's .csv picks the format) of
    the vehicles inside the study polygon from the end of the warm-up on. Vehicles never teleport:
    a jam stays a jam."""
    return [
        sumo_bin, "--net-file", str(net), "--route-files", str(routes), "--additional-files", str(area),
        "--begin", "0", "--end", f"{end_s:.1f}", "--step-length", str(STEP_S), "--seed", str(seed),
        "--lanechange.duration", str(LANE_CHANGE_S), "--default.action-step-length", str(STEP_S),
        "--fcd-output", str(fcd), "--fcd-output.filter-shapes", "study", "--fcd-output.acceleration",
        "--fcd-output.attributes", "id,x,y,speed,acceleration,type",
        "--device.fcd.begin", f"{WARMUP_S:.1f}", "--precision", "3",
        "--time-to-teleport", "-1", "--collision.action", "warn", "--no-warnings", "true",
        "--step-log.period", "2", "--duration-log.disable", "true",
    ]


def run_sumo(cmd: list[str], end_s: float, progress: bool) -> None:
    """Run `sumo`, advancing a tqdm bar from its step log; BenchError with its message on failure."""
    from tqdm import tqdm

    step = re.compile(rb"Step #(\d+(?:\.\d+)?)")
    # stderr goes to a file: a full pipe nobody reads would block sumo
    with tempfile.TemporaryFile() as errors, \
            tqdm(total=round(end_s), unit="sim s", desc="simulating", disable=not progress) as bar:
        try:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=errors, env=_sumo_env())
        except OSError as exc:
            raise BenchError(f"sumo could not be started ({exc}); {INSTALL_HINT}") from None
        try:
            # the step log arrives in blocks (a pipe is buffered) as "Step #12.30 (...)\r"
            buffer = b""
            for chunk in iter(lambda: proc.stdout.read(256), b""):
                buffer = (buffer + chunk)[-512:]
                found = step.findall(buffer)
                if found:
                    bar.update(max(0, int(float(found[-1])) - bar.n))
        except BaseException:  # e.g. Ctrl-C: do not leave sumo running
            proc.kill()
            proc.wait()
            raise
        if proc.wait() != 0:
            errors.seek(0)
            raise BenchError(f"sumo failed: {_last_error(errors.read().decode(errors='replace'))}")
        bar.update(bar.total - bar.n)


def _sumo_env() -> dict:
    """The environment, with SUMO_HOME set to the `eclipse-sumo` package when it is unset.

    Without SUMO_HOME, sumo warns on stderr that it cannot validate XML against its schemas.
    """
    env = dict(os.environ)
    try:
        import sumo
        env.setdefault("SUMO_HOME", str(sumo.SUMO_HOME))
    except ImportError:
        pass
    return env


# ---------------------------------------------------------------------------------------------
# FCD -> NGSIM rows

_FCD_COLUMNS = {"timestep_time": "time", "vehicle_id": "sumo_id", "vehicle_x": "x", "vehicle_y": "y",
                "vehicle_type": "vtype", "vehicle_speed": "speed", "vehicle_acceleration": "accel"}


def read_fcd(path: Path) -> pd.DataFrame:
    """SUMO's CSV FCD output as time (s), sumo_id, x, y (m, front bumper), vtype, speed, accel."""
    try:
        fcd = pd.read_csv(path, sep=";", usecols=list(_FCD_COLUMNS))
    except (ValueError, pd.errors.EmptyDataError) as exc:
        raise BenchError(f"{path}: unexpected SUMO FCD output ({exc})") from None
    return fcd.rename(columns=_FCD_COLUMNS)


def ngsim_lane(local_x: np.ndarray, local_y: np.ndarray) -> np.ndarray:
    """US-101 Lane_ID from the road-aligned front position (m): 1-5 main, 6 aux, 7/8 ramps.

    Right of the five main lanes, the strip is the on-ramp before the merge node, the auxiliary
    lane between merge and diverge, and the off-ramp after it.
    """
    strip = np.clip(np.floor(local_x / LANE_WIDTH_M).astype(np.int64) + 1, 1, MAIN_LANES + 1)
    outer = np.where(local_y < MERGE_X, LANE_ONRAMP, np.where(local_y > DIVERGE_X, LANE_OFFRAMP, LANE_AUX))
    return np.where(strip > MAIN_LANES, outer, strip)


def leaders_and_followers(frame, lane, pos, ids):
    """Per row: id of the vehicle ahead / behind in the same lane and frame (0 if none), and the
    front-to-front gap to the one ahead (same unit as `pos`, 0 if none). Inputs are 1-D arrays."""
    order = np.lexsort((pos, lane, frame))
    f, ln, p, v = frame[order], lane[order], pos[order], ids[order]
    same_next = np.r_[(f[1:] == f[:-1]) & (ln[1:] == ln[:-1]), False]
    same_prev = np.r_[False, same_next[:-1]]
    ahead = np.where(same_next, np.r_[v[1:], 0], 0)
    behind = np.where(same_prev, np.r_[0, v[:-1]], 0)
    gap = np.where(same_next, np.r_[p[1:], 0.0] - p, 0.0)
    out = [np.empty_like(a) for a in (ahead, behind, gap)]
    for dst, src in zip(out, (ahead, behind, gap), strict=True):
        dst[order] = src
    return out


def _entry_order_ids(rows: pd.DataFrame) -> np.ndarray:
    """NGSIM-like vehicle ids 1, 2, ... in order of first appearance (ties by SUMO id)."""
    first = rows.groupby("sumo_id")["frame"].min().reset_index().sort_values(["frame", "sumo_id"])
    number = pd.Series(np.arange(1, len(first) + 1), index=first["sumo_id"].to_numpy())
    return number.reindex(rows["sumo_id"].to_numpy()).to_numpy()


def ngsim_table(rows: pd.DataFrame, period: Period) -> pd.DataFrame:
    """FCD rows of one period (metres, inside the section) -> the 18 NGSIM columns (feet, ms).

    A 19th column, sumo_id, links each row back to the demand (it is not written to the file).
    """
    rows = rows.assign(vehicle=_entry_order_ids(rows)).sort_values(["vehicle", "frame"], kind="stable")
    local_x, local_y = -rows["y"].to_numpy(), rows["x"].to_numpy()
    lane = ngsim_lane(local_x, local_y)
    vehicle, frame = rows["vehicle"].to_numpy(), rows["frame"].to_numpy()
    ahead, behind, gap_m = leaders_and_followers(frame, lane, local_y, vehicle)
    speed = rows["speed"].to_numpy()
    # NGSIM writes 9999.99 s as the time headway of a stopped vehicle with a leader
    moving = speed > 0.01
    headway_s = np.where(ahead > 0, np.where(moving, gap_m / np.maximum(speed, 0.01), 9999.99), 0.0)
    vclass = rows["vtype"].str.split("_").str[0].to_numpy()
    codes, lengths, widths = (pd.Series({c: spec[k] for c, spec in VEHICLE_CLASSES.items()})
                              .reindex(vclass).to_numpy() for k in (0, 1, 2))
    first_frame = round(period.start_s / STEP_S)
    return pd.DataFrame({
        "Vehicle_ID": vehicle,
        "Frame_ID": frame - first_frame + 1,
        "Total_Frames": rows.groupby("vehicle")["frame"].transform("size").to_numpy(),
        "Global_Time": EPOCH_MS_0750 + (frame - round(WARMUP_S / STEP_S)) * round(STEP_S * 1000),
        "Local_X": local_x / FT, "Local_Y": local_y / FT,
        "Global_X": rows["x"].to_numpy() / FT, "Global_Y": rows["y"].to_numpy() / FT,
        "v_Length": lengths.astype(float) / FT, "v_Width": widths.astype(float) / FT,
        "v_Class": codes.astype(np.int64),
        "v_Vel": speed / FT, "v_Acc": rows["accel"].to_numpy() / FT,
        "Lane_ID": lane, "Preceding": ahead, "Following": behind,
        "Space_Headway": gap_m / FT, "Time_Headway": headway_s,
        "sumo_id": rows["sumo_id"].to_numpy(),
    })


def split_periods(fcd: pd.DataFrame, plan: list[Period]) -> list[pd.DataFrame]:
    """FCD rows inside the section, with an integer `frame`, one table per period."""
    frame = np.round(fcd["time"].to_numpy() / STEP_S).astype(np.int64)
    inside = (fcd["x"].to_numpy() >= 0.0) & (fcd["x"].to_numpy() <= SECTION_M)
    fcd = fcd.assign(frame=frame)[inside]
    bounds = [(round(p.start_s / STEP_S), round(p.end_s / STEP_S)) for p in plan]
    return [fcd[(fcd["frame"] >= lo) & (fcd["frame"] < hi)] for lo, hi in bounds]


def write_ngsim(path: Path, table: pd.DataFrame) -> None:
    """The 18 NGSIM columns, whitespace-separated, no header, three decimals for real values."""
    table.loc[:, list(NGSIM_COLUMNS)].to_csv(path, sep=" ", header=False, index=False,
                                            float_format="%.3f", lineterminator="\n")


def vehicle_facts(table: pd.DataFrame, departures: pd.DataFrame) -> dict:
    """{NGSIM vehicle id (str): {style, vclass, origin, route, sumo_id}} for one period's file."""
    pairs = table[["Vehicle_ID", "sumo_id"]].drop_duplicates("Vehicle_ID")
    facts = departures.iloc[pairs["sumo_id"].to_numpy()]
    return {str(v): {"style": s, "vclass": c, "origin": o, "route": r, "sumo_id": int(i)}
            for v, s, c, o, r, i in zip(pairs["Vehicle_ID"], facts["style"], facts["vclass"],
                                        facts["origin"], facts["route"], pairs["sumo_id"], strict=True)}


# ---------------------------------------------------------------------------------------------
# Entry point

def simulate(out_dir: Path, minutes: float = DEFAULT_MINUTES, seed: int = 0, progress: bool = True) -> dict:
    """Simulate `minutes` of study time (after a WARMUP_S warm-up) and write three NGSIM files.

    out_dir receives PERIOD_FILES (one per third of `minutes`) and meta.json; the meta is returned.
    The same seed and SUMO version give byte-identical files.
    """
    out_dir = Path(out_dir)
    plan = periods(minutes)
    binaries = sumo_binaries()
    version = sumo_version(binaries["sumo"])
    departures = sample_departures(plan, np.random.default_rng(seed))
    with tempfile.TemporaryDirectory(prefix="sumo-us101-") as tmp:
        work = Path(tmp)
        net = write_network(work, binaries["netconvert"])
        routes, area, fcd_path = write_routes(work, departures), write_study_area(work), work / "fcd.csv"
        cmd = sumo_command(binaries["sumo"], net, routes, area, fcd_path, plan[-1].end_s, seed)
        run_sumo(cmd, plan[-1].end_s, progress)
        fcd = read_fcd(fcd_path)
    out_dir.mkdir(parents=True, exist_ok=True)
    vehicles, rows = {}, {}
    for period, part in zip(plan, split_periods(fcd, plan), strict=True):
        table = ngsim_table(part, period)
        write_ngsim(out_dir / period.file, table)
        vehicles[period.file], rows[period.file] = vehicle_facts(table, departures), len(table)
    meta = build_meta(plan, minutes, seed, version, departures, rows, vehicles)
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return meta


def build_meta(plan, minutes, seed, version, departures, rows, vehicles) -> dict:
    """Everything needed to reproduce and interpret the files (no wall-clock values)."""
    return {
        "dataset": "sim-us101", "generator": "SUMO", "sumo_version": version, "seed": int(seed),
        "minutes": float(minutes), "warmup_s": WARMUP_S, "step_s": STEP_S, "lane_change_s": LANE_CHANGE_S,
        "location": "us-101", "section_m": SECTION_M, "lane_width_m": LANE_WIDTH_M,
        "lanes": {"1-5": "main lanes from the left", "6": "auxiliary", "7": "on-ramp", "8": "off-ramp"},
        "periods": [dict(asdict(p), recording=i + 1) for i, p in enumerate(plan)],
        "demand": {"exit_share": EXIT_SHARE, "truck_share": TRUCK_SHARE, "style_mix": STYLE_MIX,
                   "departures": len(departures),
                   "departures_by_origin": departures["origin"].value_counts().sort_index().to_dict()},
        "styles": {name: asdict(style) for name, style in STYLES.items()},
        "rows": rows,
        "vehicles": vehicles,
    }


# ---------------------------------------------------------------------------------------------
# The registered dataset

class SimUs101Adapter(DatasetAdapter):
    """`sim-us101`: simulates on first use into the cache, then reads the files as NGSIM.

    Options (`--set`): minutes (default DEFAULT_MINUTES), seed (default 0). Without --data-dir the
    files live in <cache root>/sim-us101/seed<S>-min<M>-sumo<version>/; with it, in that directory
    (simulated into when it has no meta.json yet). data.meta is the simulation's meta.json.
    """

    name = "sim-us101"
    description = "US-101-like weaving section simulated with SUMO (NGSIM files, driver styles known)"
    version = "1"
    needs_data_dir = False
    option_names = ("minutes", "seed")

    def files(self, data_dir, options):
        directory = self._ensure_simulated(data_dir, options, progress=True)
        return [directory / name for name in (*PERIOD_FILES, "meta.json")]

    def load(self, data_dir, options, progress=True):
        from benchmark.data.ngsim import NgsimAdapter

        directory = self._ensure_simulated(data_dir, options, progress)
        data = NgsimAdapter().load(directory, {}, progress=progress)
        data.meta = json.loads((directory / "meta.json").read_text())
        return data

    @staticmethod
    def parse_options(options: dict) -> tuple[float, int]:
        """(minutes, seed) from `--set` values (strings or numbers)."""
        try:
            minutes = float(options.get("minutes", DEFAULT_MINUTES))
            seed = int(options.get("seed", 0))
        except (TypeError, ValueError):
            raise BenchError(f"sim-us101: --set minutes=<number> seed=<integer>, got {options}") from None
        periods(minutes)  # validates
        return minutes, seed

    def _ensure_simulated(self, data_dir, options, progress: bool) -> Path:
        minutes, seed = self.parse_options(options)
        version = sumo_version(sumo_binaries()["sumo"])
        if data_dir is None:
            from benchmark.cache import cache_root

            directory = cache_root() / self.name / f"seed{seed}-min{minutes:g}-sumo{version}"
        else:
            directory = Path(data_dir)
        meta_path = directory / "meta.json"
        if meta_path.is_file():
            _check_matches(meta_path, minutes, seed, version)
            return directory
        if directory.is_dir() and any(directory.iterdir()):
            raise BadInput(directory, "not empty and has no meta.json: not a sim-us101 directory")
        _simulate_atomically(directory, minutes, seed, progress)
        return directory


def _check_matches(meta_path: Path, minutes: float, seed: int, version: str) -> None:
    meta = json.loads(meta_path.read_text())
    found = (meta.get("minutes"), meta.get("seed"), meta.get("sumo_version"))
    if found != (minutes, seed, version):
        raise BadInput(meta_path, f"holds minutes={found[0]} seed={found[1]} SUMO {found[2]}; asked for "
                       f"minutes={minutes:g} seed={seed} SUMO {version} (use another --data-dir)")


def _simulate_atomically(directory: Path, minutes: float, seed: int, progress: bool) -> None:
    """Simulate into a sibling temporary directory renamed into place: no half-written dataset."""
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=directory.parent, prefix=".simulating-"))
    try:
        simulate(tmp, minutes=minutes, seed=seed, progress=progress)
        if directory.is_dir():
            directory.rmdir()  # empty (checked by the caller)
        tmp.rename(directory)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
