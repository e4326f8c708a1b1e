"""`sim-us101`: a US-101-like weaving section simulated with SUMO, written as NGSIM raw files.

The network (built by `netconvert` from plain XML written here) runs along +x with its left road
edge on y = 0, so road-aligned coordinates are a sign flip away from SUMO's (front-bumper) x, y:

    lateral  Local_X = -y_sumo   (m from the left road edge, grows to the right)
    longitud Local_Y =  x_sumo   (m from the start of the study section)

    x (m):  -600 ........ 0 ===== 80 ============================= 560 ===== 640 ....... 800 .. 1100
            5 main lanes  |  study section (640 m, NGSIM US-101 is 2,100 ft)   |   5 lanes   4 lanes
            on-ramp (lane 7) joins at 80 and becomes the auxiliary lane (6),
            which ends at 560 in the off-ramp (lane 8).

Traffic (World, DEFAULT_WORLD; every parameter is hashed into the cache key, see model_hash).
The lane drop from 5 to World.neck_lanes lanes at x = 800 is the downstream bottleneck. The
default 45 minutes are three 15-minute files with the US-101 file names: demand below capacity
in period 1 (free flow, slowed by the weaving near the diverge), above it from period 2 on, so
that the queue from the lane drop reaches the section during period 2 (onset of congestion) and
holds it in period 3 (congested but moving, slowest at the section's upstream end). Three driver
styles (aggressive, normal, cautious: desired speed, time headway, acceleration, lane-change
eagerness and duration differ) are drawn per vehicle and kept in meta.json. Drivers who will
take the off-ramp enter in the lane that leads to it.

Lane numbers follow NGSIM US-101: 1-5 main lanes from the left, 6 auxiliary, 7 on-ramp, 8
off-ramp; they are read from the lateral position, so a lane change shows up in Lane_ID when the
front centre crosses the marking, as in NGSIM. Lane changes are continuous (SUMO's simple
continuous model): a style's lane change lasts DriverStyle.lane_change_s, the lateral position
moving at a constant lateral speed, never a whole lane within one 0.1 s step. SUMO's (default)
ballistic update moves a vehicle by the mean of its old and new speed in each step.

Output columns (feet, ft/s, ms): Local_X = -y / FT, Local_Y = x / FT (front centre), Global_X /
Global_Y = SUMO's network x / y in feet (no real map behind them), Global_Time = 07:50 on the
US-101 collection day plus the simulated time since the end of the warm-up, Frame_ID restarts
at 1 in every file, vehicle ids are 1, 2, ... in order of entry into the section, per file.
Ground truth no real dataset has (each vehicle's driver style, origin and route) is in meta.json.

Measurement noise (`--set noise=`, see SimUs101Adapter and benchmark.data.tracking_noise). The
files hold SUMO's clean positions; noise=ngsim (the default) adds video-tracking-like position
errors when the dataset is loaded, noise=none reads the files unchanged. The default is ngsim
because the real US-101 scenes carry that high-frequency content and the clean simulation does
not. Measured on the default world against the eight real scenes (`bench data compare`, deo2018
test split for the RMSE): the Kolmogorov-Smirnov distance of lateral speed, jerk and lateral
position residual is 0.56, 0.29, 0.44 without the noise and 0.19, 0.10, 0.18 with it, and
constant velocity's 1 s / 2 s RMSE is 0.37 / 1.25 m on clean positions, 0.69 / 1.64 m on noisy
ones and 0.61 / 1.48 m on the real scenes: clean positions favour the extrapolating models (CV,
the filters) at short horizons in a way no video-derived dataset does.

Known artefact: a driver who reaches the end of the auxiliary lane before completing a lane
change stops there, and SUMO completes the change in one step (a 1.8 m lateral jump); in the
default 45 minutes this happens to one vehicle of 7,010.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from benchmark.data.base import DatasetAdapter
from benchmark.data.tracking_noise import NoiseComponent
from benchmark.errors import BadInput, BenchError
from benchmark.options import Option
from benchmark.units import FT

STEP_S = 0.1                     # simulation step and output period (NGSIM's 10 Hz)
WARMUP_S = 90.0                  # simulated before the first period so that the road is filled
LANE_CHANGE_S = 3.0              # sumo's --lanechange.duration (each style's maxSpeedLat overrides it)
LANE_WIDTH_M = 3.66              # 12 ft, as on US-101
SECTION_M = 640.0                # length of the study section
MAIN_LANES = 5
DEFAULT_MINUTES = 45.0
NGSIM_COLUMNS = ("Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X", "Local_Y",
                 "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class", "v_Vel", "v_Acc",
                 "Lane_ID", "Preceding", "Following", "Space_Headway", "Time_Headway")
INSTALL_HINT = "SUMO is not installed: pip install 'bat-bench[sim]'"
# The SUMO release pyproject.toml pins: every committed sim-us101 result was measured on the world it
# simulates, and another release simulates other traffic from the same seed.
PINNED_SUMO = "1.28.0"
_warned_versions: set[str] = set()

PERIOD_FILES = ("us101-0750-0805.txt", "us101-0805-0820.txt", "us101-0820-0835.txt")
EPOCH_MS_0750 = 1118847000000    # 2005-06-15 07:50 PDT (the US-101 collection day), ms since epoch
LANE_AUX, LANE_ONRAMP, LANE_OFFRAMP = 6, 7, 8

# Network nodes (m). The ramps use the centre of their single lane as geometry.
MERGE_X, DIVERGE_X = 80.0, 560.0
_AUX_CENTRE_Y = -(MAIN_LANES + 0.5) * LANE_WIDTH_M
_NODES = {"A": (-600.0, 0.0), "B": (MERGE_X, 0.0), "C": (DIVERGE_X, 0.0), "D": (800.0, 0.0),
          "E": (1100.0, 0.0), "R0": (-400.0, -80.0), "O1": (860.0, -80.0)}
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
    right), lcStrategic (eagerness to reach the lanes of one's route early); lane_change_s the
    duration of one lane change (SUMO's maxSpeedLat = lane width / lane_change_s). Trucks take
    the same style with their own size, top speed and an acceleration cap.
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
    lane_change_s: float
    lc_strategic: float = 1.0


# (NGSIM v_Class, length m, width m, max speed m/s, accel cap m/s^2)
VEHICLE_CLASSES = {"car": (2, 4.6, 1.8, 45.0, None), "truck": (3, 12.0, 2.5, 27.0, 1.2)}


@dataclass(frozen=True)
class World:
    """Every parameter of the simulated traffic (the network geometry is in _NODES / _EDGES).

    main_veh_h, ramp_veh_h: demand (veh/h) per period from the main road and the on-ramp;
    exit_main, exit_ramp: share of each origin leaving by the off-ramp; truck_share; style_mix
    ((style, share), ...); styles ((style, DriverStyle), ...). The downstream bottleneck is the
    lane drop from 5 lanes to neck_lanes at x = 800 m.
    """

    main_veh_h: tuple = (6400.0, 8800.0, 9200.0)
    ramp_veh_h: tuple = (1000.0, 1300.0, 1400.0)
    exit_main: float = 0.12
    exit_ramp: float = 0.25
    truck_share: float = 0.04
    neck_lanes: int = 4
    style_mix: tuple = (("aggressive", 0.25), ("normal", 0.5), ("cautious", 0.25))
    # speed_factor accel decel tau min_gap sigma | lcAssertive lcCooperative lcSpeedGain lcKeepRight |
    # lane_change_s lcStrategic
    styles: tuple = (
        ("aggressive", DriverStyle(1.10, 3.0, 5.0, 0.6, 1.5, 0.6, 2.0, 0.3, 24.0, 0.2, 4.0, 3.0)),
        ("normal", DriverStyle(1.00, 2.5, 4.5, 0.9, 2.0, 0.4, 1.3, 1.0, 12.0, 0.6, 5.0, 3.0)),
        ("cautious", DriverStyle(0.92, 1.8, 3.5, 1.3, 3.0, 0.2, 1.0, 1.0, 6.0, 1.0, 6.0, 3.0)),
    )

    @property
    def mix(self) -> dict:
        return dict(self.style_mix)

    def to_dict(self) -> dict:
        """JSON-shaped (lists, not tuples): as meta.json stores it."""
        plain = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()
                 if k not in ("styles", "style_mix")}
        return {**plain, "styles": {name: asdict(style) for name, style in self.styles}, "style_mix": self.mix}


DEFAULT_WORLD = World()
# tracking noise of `--set noise=ngsim` (benchmark.data.tracking_noise.fit_model of the real
# CommonRoad US-101 scenes against the clean default world, seed 0)
NGSIM_NOISE = {"x": (NoiseComponent(0.0189, 0.622), NoiseComponent(0.0667, 1.72)),
               "y": (NoiseComponent(0.0103, 0.704), NoiseComponent(0.148, 2.53))}
# Bump when the simulation's code changes what a World produces; the cache key hashes it with
# the World, the network and the constants above (model_hash), so a changed demand never reuses
# an old simulation.
MODEL_VERSION = "2"


def model_hash(world: World = DEFAULT_WORLD) -> str:
    """12 hex digits over MODEL_VERSION, the World, the network and the simulation constants."""
    shape = {"version": MODEL_VERSION, "world": world.to_dict(), "nodes": _NODES, "edges": _EDGES,
             "routes": ROUTES, "classes": VEHICLE_CLASSES, "step_s": STEP_S, "warmup_s": WARMUP_S,
             "lane_width_m": LANE_WIDTH_M, "section_m": SECTION_M, "merge_x": MERGE_X, "diverge_x": DIVERGE_X}
    return hashlib.sha256(json.dumps(shape, sort_keys=True, default=str).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Period:
    """One output file: study time [start_s, end_s) after the warm-up, and demand in veh/h."""

    file: str
    start_s: float
    end_s: float
    main_veh_h: float
    ramp_veh_h: float


SEED_OPTION = Option(int, low=0, high=2 ** 32 - 1)     # the simulation's seed: --set seed= and --seed
MAX_MINUTES = 24 * 60.0         # a day of study time: 32 default worlds, about 12 GB of NGSIM text files
MINUTES_OPTION = Option(float, low=0, above=True, high=MAX_MINUTES)   # --set minutes= and --minutes


def periods(minutes: float, world: World = DEFAULT_WORLD) -> list[Period]:
    """Three equal periods covering `minutes` of study time; the warm-up uses period 1's demand."""
    try:
        minutes = MINUTES_OPTION.parse(minutes)
    except ValueError as exc:
        raise BenchError(f"--minutes {minutes}: {exc}") from None
    length = minutes * 60.0 / 3
    demand = zip(PERIOD_FILES, world.main_veh_h, world.ramp_veh_h, strict=True)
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


def warn_if_not_pinned(version: str) -> None:
    """One warning per process when SUMO is not the pinned release (e.g. a system SUMO on PATH)."""
    if version != PINNED_SUMO and version not in _warned_versions:
        _warned_versions.add(version)
        print(f"bench: warning: SUMO {version} is not {PINNED_SUMO}, the release the committed sim-us101 results "
              f"were simulated with: its world differs from theirs, so they are not comparable here "
              f"(pip install eclipse-sumo=={PINNED_SUMO})", file=sys.stderr)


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


def write_network(workdir: Path, netconvert: str, world: World = DEFAULT_WORLD) -> Path:
    """Nodes, edges and lane connections as plain XML, then `netconvert` -> net.net.xml.

    The neck (the bottleneck downstream of the section) has world.neck_lanes lanes."""
    nodes = ET.Element("nodes")
    for node_id, (x, y) in _NODES.items():
        ET.SubElement(nodes, "node", id=node_id, x=str(x), y=str(y), type="priority")
    edges = ET.Element("edges")
    for edge_id, (src, dst, lanes, speed, via) in _EDGES.items():
        lanes = world.neck_lanes if edge_id == "neck" else lanes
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
    """SUMO vType attributes of one vehicle class driven in one style."""
    _, length, width, max_speed, accel_cap = VEHICLE_CLASSES[vclass]
    accel = style.accel if accel_cap is None else min(style.accel, accel_cap)
    values = {
        "vClass": "passenger" if vclass == "car" else "truck", "length": length, "width": width,
        "maxSpeed": max_speed, "speedFactor": style.speed_factor, "speedDev": 0.05, "accel": accel,
        "decel": style.decel, "emergencyDecel": 9.0, "tau": style.tau, "minGap": style.min_gap,
        "sigma": style.sigma, "carFollowModel": "Krauss", "laneChangeModel": "LC2013",
        "lcAssertive": style.lc_assertive, "lcCooperative": style.lc_cooperative,
        "lcSpeedGain": style.lc_speed_gain, "lcKeepRight": style.lc_keep_right, "lcStrategic": style.lc_strategic,
        "maxSpeedLat": round(LANE_WIDTH_M / style.lane_change_s, 4),
    }
    return {k: str(v) for k, v in values.items()}


def sample_departures(plan: list[Period], rng: np.random.Generator, world: World = DEFAULT_WORLD) -> pd.DataFrame:
    """Poisson arrivals per origin and period: depart (s), origin, route, vclass, style.

    Rows are in departure order; the row number is the SUMO vehicle id.
    """
    parts = []
    for i, period in enumerate(plan):
        start = 0.0 if i == 0 else period.start_s
        for origin, rate in (("main", period.main_veh_h), ("ramp", period.ramp_veh_h)):
            count = rng.poisson(rate / 3600.0 * (period.end_s - start))
            exits = rng.random(count) < (world.exit_main if origin == "main" else world.exit_ramp)
            parts.append(pd.DataFrame({
                "depart": np.sort(rng.uniform(start, period.end_s, count)),
                "origin": origin,
                "route": np.where(exits, f"{origin}_exit", f"{origin}_through"),
                "vclass": np.where(rng.random(count) < world.truck_share, "truck", "car"),
                "style": rng.choice(list(world.mix), size=count, p=list(world.mix.values())),
            }))
    table = pd.concat(parts, ignore_index=True)
    return table.sort_values(["depart", "origin"], kind="stable").reset_index(drop=True)


def write_routes(workdir: Path, departures: pd.DataFrame, world: World = DEFAULT_WORLD) -> Path:
    """Vehicle types, the four routes and one <vehicle> per departure."""
    root = ET.Element("routes")
    for vclass in VEHICLE_CLASSES:
        for name, style in world.styles:
            ET.SubElement(root, "vType", id=vtype_id(vclass, name), **_vtype_attrs(vclass, style))
    for route_id, edges in ROUTES.items():
        ET.SubElement(root, "route", id=route_id, edges=edges)
    for sumo_id, row in enumerate(departures.itertuples(index=False)):
        # exiting drivers start in the lane that leads to the off-ramp ("best"), as drivers who
        # plan their exit do; others take the freest lane
        lane = "0" if row.origin == "ramp" else ("best" if row.route.endswith("exit") else "free")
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
        "--fcd-output.attributes", "id,x,y,speed,acceleration",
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
                "vehicle_speed": "speed", "vehicle_acceleration": "accel"}


def read_fcd(path: Path, departures: pd.DataFrame) -> pd.DataFrame:
    """SUMO's CSV FCD output as time (s), sumo_id, x, y (m, front bumper), speed, accel, plus the
    vehicle's class ('car' | 'truck', categorical) from the departures (row number = SUMO id)."""
    try:
        fcd = pd.read_csv(path, sep=";", usecols=list(_FCD_COLUMNS), dtype={"vehicle_id": np.int64})
    except (ValueError, pd.errors.EmptyDataError) as exc:
        raise BenchError(f"{path}: unexpected SUMO FCD output ({exc})") from None
    fcd = fcd.rename(columns=_FCD_COLUMNS)
    vclass = pd.Categorical(departures["vclass"].to_numpy(), categories=list(VEHICLE_CLASSES))
    return fcd.assign(vclass=vclass[fcd["sumo_id"].to_numpy()])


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


def _class_columns(vclass: pd.Series) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v_Class, length m, width m) per row from the categorical class names of VEHICLE_CLASSES."""
    specs = [VEHICLE_CLASSES[name] for name in vclass.cat.categories]
    codes = vclass.cat.codes.to_numpy()
    return tuple(np.array([spec[k] for spec in specs], dtype)[codes]
                 for k, dtype in ((0, np.int64), (1, np.float64), (2, np.float64)))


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
    codes, lengths, widths = _class_columns(rows["vclass"])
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


def write_ngsim(path: Path, table: pd.DataFrame, chunk_rows: int = 500_000) -> None:
    """The 18 NGSIM columns, whitespace-separated, no header: integer columns as integers, the
    others with three decimals, each column right-aligned to its widest value (as in the original
    fixed-width NGSIM files). Formatted with numpy, chunk by chunk."""
    columns = [table[c].to_numpy() for c in NGSIM_COLUMNS]
    decimals = [0 if np.issubdtype(c.dtype, np.integer) else 3 for c in columns]
    scaled = [_scaled(c, d) for c, d in zip(columns, decimals, strict=True)]
    widths = [_int_width(v, d) for v, d in zip(scaled, decimals, strict=True)]
    spans = [w + (d + 1 if d else 0) for w, d in zip(widths, decimals, strict=True)]
    line = sum(spans) + len(spans)                   # a space after each field, the last one '\n'
    with open(path, "wb") as fh:
        for lo in range(0, len(table), chunk_rows):
            n = min(chunk_rows, len(table) - lo)
            chars = np.full((line, n), ord(" "), np.uint8)   # one character position per row
            at = 0
            for v, d, w, span in zip(scaled, decimals, widths, spans, strict=True):
                _fixed_width(v[lo:lo + n], d, w, chars[at:at + span])
                at += span + 1
            chars[-1] = ord("\n")
            fh.write(np.ascontiguousarray(chars.T).tobytes())


def _scaled(values: np.ndarray, decimals: int) -> np.ndarray:
    """values * 10**decimals rounded to integers (half to even, as numpy rounds); int32 when they
    fit (faster digit extraction), else int64."""
    out = values.astype(np.int64) if decimals == 0 else np.rint(values.astype(np.float64) * 10 ** decimals)
    fits = out.size == 0 or np.abs(out).max() < 2**31 - 1
    return out.astype(np.int32 if fits else np.int64)


def _int_width(scaled: np.ndarray, decimals: int) -> int:
    """Characters for the sign and integer digits of the widest value of a column."""
    whole = np.abs(scaled) // 10 ** decimals
    top = int(whole.max()) if whole.size else 0
    return len(str(top)) + int(bool(scaled.size) and bool((scaled < 0).any()))


def _fixed_width(scaled: np.ndarray, decimals: int, width: int, out: np.ndarray) -> None:
    """Write ASCII into out (width [+ 1 + decimals], N), pre-filled with spaces: the sign and
    integer digits right-aligned in `width` characters, then '.' and the decimals
    (scaled = value * 10**decimals)."""
    rest = np.abs(scaled)
    for k in range(decimals, 0, -1):
        rest, digit = np.divmod(rest, 10)
        out[width + k] = ord("0") + digit
    if decimals:
        out[width] = ord(".")
    sign_at = np.full(len(scaled), width - 1, np.int64)
    for k in range(width - 1, -1, -1):
        rest, digit = np.divmod(rest, 10)
        if k == width - 1:
            out[k] = ord("0") + digit
            continue
        shown = (rest > 0) | (digit > 0)
        out[k] = np.where(shown, ord("0") + digit, ord(" "))
        sign_at = np.where(shown, k, sign_at)
    negative = np.flatnonzero(scaled < 0)
    out[sign_at[negative] - 1, negative] = ord("-")


def vehicle_facts(table: pd.DataFrame, departures: pd.DataFrame) -> dict:
    """{NGSIM vehicle id (str): {style, vclass, origin, route, sumo_id}} for one period's file."""
    pairs = table[["Vehicle_ID", "sumo_id"]].drop_duplicates("Vehicle_ID")
    facts = departures.iloc[pairs["sumo_id"].to_numpy()]
    return {str(v): {"style": s, "vclass": c, "origin": o, "route": r, "sumo_id": int(i)}
            for v, s, c, o, r, i in zip(pairs["Vehicle_ID"], facts["style"], facts["vclass"],
                                        facts["origin"], facts["route"], pairs["sumo_id"], strict=True)}


# ---------------------------------------------------------------------------------------------
# Entry point

def simulate(out_dir: Path, minutes: float = DEFAULT_MINUTES, seed: int = 0, progress: bool = True,
             world: World = DEFAULT_WORLD) -> dict:
    """Simulate `minutes` of study time (after a WARMUP_S warm-up) and write three NGSIM files.

    out_dir receives PERIOD_FILES (one per third of `minutes`) and meta.json; the meta is returned.
    The same seed, World and SUMO version give byte-identical files.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    plan = periods(minutes, world)
    binaries = sumo_binaries()
    version = sumo_version(binaries["sumo"])
    warn_if_not_pinned(version)
    departures = sample_departures(plan, np.random.default_rng(seed), world)
    with tempfile.TemporaryDirectory(prefix="sumo-us101-") as tmp:
        work = Path(tmp)
        net = write_network(work, binaries["netconvert"], world)
        routes, area, fcd_path = write_routes(work, departures, world), write_study_area(work), work / "fcd.csv"
        cmd = sumo_command(binaries["sumo"], net, routes, area, fcd_path, plan[-1].end_s, seed)
        run_sumo(cmd, plan[-1].end_s, progress)
        fcd = read_fcd(fcd_path, departures)
    out_dir.mkdir(parents=True, exist_ok=True)
    vehicles, rows = {}, {}
    parts = zip(plan, split_periods(fcd, plan), strict=True)
    for period, part in tqdm(parts, total=len(plan), desc="writing NGSIM files", disable=not progress):
        table = ngsim_table(part, period)
        write_ngsim(out_dir / period.file, table)
        vehicles[period.file], rows[period.file] = vehicle_facts(table, departures), len(table)
    meta = build_meta(plan, minutes, seed, version, departures, rows, vehicles, world)
    (out_dir / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    return meta


def build_meta(plan, minutes, seed, version, departures, rows, vehicles, world: World = DEFAULT_WORLD) -> dict:
    """Everything needed to reproduce and interpret the files (no wall-clock values)."""
    return {
        "dataset": "sim-us101", "generator": "SUMO", "sumo_version": version, "seed": int(seed),
        "minutes": float(minutes), "warmup_s": WARMUP_S, "step_s": STEP_S,
        "location": "us-101", "section_m": SECTION_M, "lane_width_m": LANE_WIDTH_M,
        "lanes": {"1-5": "main lanes from the left", "6": "auxiliary", "7": "on-ramp", "8": "off-ramp"},
        "periods": [dict(asdict(p), recording=i + 1) for i, p in enumerate(plan)],
        "model_version": MODEL_VERSION, "model_hash": model_hash(world), "world": world.to_dict(),
        "demand": {"departures": len(departures),
                   "departures_by_origin": departures["origin"].value_counts().sort_index().to_dict()},
        "styles": {name: asdict(style) for name, style in world.styles},
        "rows": rows,
        "vehicles": vehicles,
    }


# ---------------------------------------------------------------------------------------------
# The registered dataset

NOISE_OPTIONS = ("none", "ngsim")
DEFAULT_NOISE = "ngsim"


class SimUs101Adapter(DatasetAdapter):
    """`sim-us101`: simulates on first use into the cache, then reads the files as NGSIM.

    Options (`--set`): minutes (default DEFAULT_MINUTES), seed (default 0), noise (none | ngsim,
    default DEFAULT_NOISE). Without --data-dir the files live in
    <cache root>/sim-us101/seed<S>-min<M>-sumo<version>-model<model_hash()>/; with it, in that
    directory (simulated into when it has no meta.json yet). data.meta is the simulation's
    meta.json. The files hold clean positions; noise=ngsim adds NGSIM_NOISE (tracking_noise) to
    x and y when loading, seeded by the seed, and reads the lanes again from the noisy positions
    (ngsim_lane, the rule that wrote Lane_ID); speed and accel stay SUMO's. noise=none gives the
    files' table unchanged.
    """

    name = "sim-us101"
    description = "US-101-like weaving section simulated with SUMO (NGSIM files, driver styles known)"
    version = "2"
    needs_data_dir = False
    option_names = ("minutes", "seed", "noise")
    reported_as = ("NGSIM", "reported on NGSIM")      # a US-101-like stand-in for NGSIM
    rate_hz = 10.0

    def files(self, data_dir, options):
        directory = self._ensure_simulated(data_dir, options, progress=True)
        return [directory / name for name in (*PERIOD_FILES, "meta.json")]

    def fingerprint(self, data_dir, options):
        """The base fingerprint over the resolved options, so that a default and the same value
        given explicitly share one cache entry; with noise=ngsim, the noise model too."""
        minutes, seed, noise = self.parse_options(options)
        resolved = {"minutes": minutes, "seed": seed, "noise": noise}
        if noise == "ngsim":
            resolved["noise_model"] = repr(NGSIM_NOISE)
        return super().fingerprint(data_dir, resolved)

    def load(self, data_dir, options, progress=True):
        from benchmark.data.ngsim import NgsimAdapter

        _, seed, noise = self.parse_options(options)
        directory = self._ensure_simulated(data_dir, options, progress)
        data = NgsimAdapter().load(directory, {}, progress=progress)
        data.meta = _read_meta(directory / "meta.json")
        if noise == "ngsim":
            data.tracks = with_tracking_noise(data.tracks, seed)
        data.meta["noise"] = noise
        return data

    def check_options(self, options: dict) -> None:
        self.parse_options(options)

    @staticmethod
    def parse_options(options: dict) -> tuple[float, int, str]:
        """(minutes, seed, noise) from `--set` values (strings or numbers), by the core's parser."""
        declared = {"minutes": MINUTES_OPTION, "seed": SEED_OPTION,
                    "noise": Option(str, choices=NOISE_OPTIONS)}
        defaults = {"minutes": DEFAULT_MINUTES, "seed": 0, "noise": DEFAULT_NOISE}
        values = {}
        for key, option in declared.items():
            value = options.get(key, defaults[key])
            try:
                values[key] = option.parse(value)
            except ValueError as exc:
                raise BenchError(f"sim-us101: --set {key}={value}: {exc}") from None
        minutes, seed, noise = values["minutes"], values["seed"], values["noise"]
        periods(minutes)  # validates
        return minutes, seed, noise

    def _directory(self, data_dir, options) -> Path:
        """Where the simulation of these options lives (made or not)."""
        if data_dir is not None:
            return Path(data_dir)
        from benchmark.cache import cache_root

        minutes, seed, _ = self.parse_options(options)
        version = sumo_version(sumo_binaries()["sumo"])
        return cache_root() / self.name / f"seed{seed}-min{minutes:g}-sumo{version}-model{model_hash()}"

    def data_ready(self, data_dir, options) -> bool:
        try:
            return (self._directory(data_dir, options) / "meta.json").is_file()
        except BenchError:          # no SUMO here: nothing cached under its version can be found
            return False

    def _ensure_simulated(self, data_dir, options, progress: bool) -> Path:
        minutes, seed, _ = self.parse_options(options)
        version = sumo_version(sumo_binaries()["sumo"])
        warn_if_not_pinned(version)
        directory = self._directory(data_dir, options)
        meta_path = directory / "meta.json"
        if meta_path.is_file() and data_dir is None and _read_meta(meta_path, strict=False) is None:
            # a simulation cached by the suite itself: simulate it again
            print(f"bench: warning: {meta_path}: unreadable; simulating the data again", file=sys.stderr)
            shutil.rmtree(directory)
        if meta_path.is_file():
            _check_matches(meta_path, minutes, seed, version)
            return directory
        if directory.is_dir() and any(directory.iterdir()):
            raise BadInput(directory, "not empty and has no meta.json: not a sim-us101 directory")
        _simulate_atomically(directory, minutes, seed, progress)
        return directory


def with_tracking_noise(tracks: pd.DataFrame, seed: int) -> pd.DataFrame:
    """A copy of a canonical table with NGSIM_NOISE added to x, y and lanes read from them again."""
    from benchmark.data.tracking_noise import perturb
    from benchmark.windowing import track_bounds

    start, _ = track_bounds(tracks["recording"].to_numpy(), tracks["vehicle_id"].to_numpy())
    x, y = perturb(tracks["x"].to_numpy(), tracks["y"].to_numpy(), start, NGSIM_NOISE, seed)
    return tracks.assign(x=x, y=y, lane=ngsim_lane(x, y).astype(np.int64))


def _read_meta(meta_path: Path, strict: bool = True) -> dict | None:
    """The simulation's meta.json; if unreadable, BadInput naming it (strict) or None."""
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        if not strict:
            return None
        if isinstance(exc, json.JSONDecodeError):
            raise BadInput(meta_path, f"not valid JSON ({exc.msg}); not a sim-us101 meta.json",
                           line=exc.lineno, column=exc.colno) from None
        raise BadInput(meta_path, f"unreadable sim-us101 meta.json ({getattr(exc, 'strerror', None) or exc})") from None
    return meta


def _check_matches(meta_path: Path, minutes: float, seed: int, version: str) -> None:
    meta = _read_meta(meta_path)
    found = (meta.get("minutes"), meta.get("seed"), meta.get("sumo_version"), meta.get("model_hash"))
    if found != (minutes, seed, version, model_hash()):
        raise BadInput(meta_path, f"holds minutes={found[0]} seed={found[1]} SUMO {found[2]} model {found[3]}; "
                       f"asked for minutes={minutes:g} seed={seed} SUMO {version} model {model_hash()} "
                       "(use another --data-dir)")


def _simulate_atomically(directory: Path, minutes: float, seed: int, progress: bool) -> dict:
    """Simulate into a sibling temporary directory renamed into place: no half-written dataset.
    Returns the meta."""
    from benchmark.files import atomic_dir

    with atomic_dir(directory) as tmp:     # an existing `directory` is empty (checked by the caller)
        return simulate(tmp, minutes=minutes, seed=seed, progress=progress)


def simulate_new(out_dir, minutes: float = DEFAULT_MINUTES, seed: int = 0, progress: bool = True) -> dict:
    """`bench data simulate`: check --minutes, --seed and --out before SUMO runs, then simulate
    into `out_dir`, which must be new or empty, atomically. Returns the meta."""
    from benchmark.storage import check_writable_dir

    try:
        seed = SEED_OPTION.parse(seed)
    except ValueError as exc:
        raise BenchError(f"--seed {seed}: {exc}") from None
    periods(minutes)                                   # validates minutes
    out_dir = Path(out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()):
        raise BadInput(out_dir, "not empty: bench data simulate writes a new directory (remove it or name another)")
    check_writable_dir(out_dir)
    return _simulate_atomically(out_dir, minutes, seed, progress)
