"""Scenario files: a scenario as TOML (ego start, road centerline, K obstacles with timed
waypoints and visibility, a sensing preset), validated at the edge (format: docs/scenarios.md).

::

    name = "two-crossing"
    dt = 0.05                       # optional; the rollout's step, s
    steps = 140                     # run length in steps
    sensing = "scenario2"           # a sensing preset name, or a [sensing] table
    [ego]
    start = [0.0, 0.0, 0.0, 8.0]    # x, y, heading (rad), speed (m/s) of the reference point
    [road]
    centerline = [[0, 0], [40, 0], [80, 10]]   # polyline, metres; the reference the MPC tracks
    speed = 8.0                                # reference speed, m/s
    [[obstacle]]
    radius = 1.0                    # disc radius, m
    waypoints = [[0.0, 32.0, 11.0], [6.0, 32.0, -16.0]]   # [t (s), x, y], linear in time
    visible = [[0.0, 6.0]]          # optional time windows in which sensors can see it

:func:`load` reads a file into a :class:`ScenarioSpec` (plain numpy and Python values, any K);
every error is a :class:`ScenarioFileError` whose message starts with the file and names the key
(``two.toml: [[obstacle]] #2: waypoints: times must increase strictly ...``); loading needs no
JAX (the vehicle path can read the files). On the time grid
``t_k = k dt`` (k = 0..steps) a spec gives the obstacles as the K-obstacle rollout will take them:
``radii`` (K,), ``tracks`` (steps + 1, K, 2), ``velocities`` (steps + 1, K, 2) and ``visibility``
(steps + 1, K). Waypoints are linear in time between their times and held outside them (an
obstacle stands still before its first and after its last waypoint, with zero velocity).

``wbjax.scenario_build.to_scenario`` builds the rollout's ``Scenario`` from a spec (with JAX;
this module imports none).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from wbjax import road as road_lib

__all__ = [
    "ScenarioFileError",
    "ObstacleSpec",
    "ScenarioSpec",
    "SENSING_PRESETS",
    "SENSING_KEYS",
    "EGO_RADIUS",
    "SAFETY_DISTANCE",
    "parse",
    "load",
    "load_files",
    "shipped",
    "shipped_path",
    "describe",
]

EGO_RADIUS = 1.8
"""The AV's disc radius R_v, metres (the paper's)."""

SAFETY_DISTANCE = 3.0
"""The safety distance d_s added to R_v + R_o in the barrier margin D, metres (the paper's)."""

MPC_DT, MPC_HORIZON = 0.1, 10
"""The default MPC's step (s) and horizon (steps), ``wbjax.mpc.DEFAULT_CONFIG`` (tested equal):
the reference a file's road must cover. Here as numbers so that loading needs no JAX."""

SENSING_PRESETS = {"scenario1": 1, "scenario2": 2, "scenario3": 3}
"""Sensing preset names -> ``wbjax.sensors.preset`` number (the paper's three sensor suites)."""

SENSING_KEYS = (
    "preset",
    "sigma_gps",
    "mu_gps",
    "sigma_lidar",
    "mu_lidar",
    "sigma_camera",
    "mu_camera",
    "sigma_v2x",
    "mu_v2x",
    "dropout",
)
"""Keys of a ``[sensing]`` table: a base preset (default ``scenario1``) and overrides, metres
(std and bias of each sensor, both axes) and the dropout probability (one number, or three for
lidar, camera, v2x)."""

_TOP = {"name", "description", "dt", "steps", "sensing", "detect_range", "ego", "road",
        "obstacle", "barrier"}  # fmt: skip
_EGO = {"start", "radius"}
_ROAD = {"centerline", "speed"}
_OBSTACLE = {"name", "type", "radius", "waypoints", "visible"}
_BARRIER = {"safety", "gains"}


class ScenarioFileError(ValueError):
    """A scenario file the user must fix; the message names the file and the key."""


@dataclasses.dataclass(frozen=True, eq=False)
class ObstacleSpec:
    """One obstacle of a scenario file.

    Attributes:
        name: a label, unique in the file (``obstacle{k}`` by default; its object id in part B).
        radius: disc radius R_o, metres.
        waypoints: (W, 3) rows ``[t, x, y]`` (s, m, m), times strictly increasing.
        visible: time windows ``((t_on, t_off), ...)`` in which the sensors can see it (closed
            intervals; an empty tuple: never); ``None``: always.
        type: what it is ("pedestrian", "bicycle", ...; free text, "" if not given).
    """

    name: str
    radius: float
    waypoints: np.ndarray
    visible: tuple[tuple[float, float], ...] | None = None
    type: str = ""

    def position(self, t: np.ndarray, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
        """Position (..., 2) and velocity (..., 2) at times t, computed in ``dtype``.

        Segment i (``t_i <= t <= t_{i+1}``, the last one closed): ``p_i + (t - t_i) v_i`` with
        ``v_i = (p_{i+1} - p_i) / (t_{i+1} - t_i)``; held at the ends (velocity 0) outside
        ``[t_0, t_last]``.
        """
        dtype = np.dtype(dtype)
        t = np.asarray(t, dtype=dtype)
        wp = self.waypoints.astype(dtype)
        if len(wp) == 1:
            p = np.broadcast_to(wp[0, 1:], (*t.shape, 2)).copy()
            return p, np.zeros_like(p)
        tw, pw = wp[:, 0], wp[:, 1:]
        vel = (pw[1:] - pw[:-1]) / (tw[1:] - tw[:-1])[:, None]
        i = np.clip(np.searchsorted(tw, t, side="right") - 1, 0, len(tw) - 2)
        tc = np.clip(t, tw[0], tw[-1])
        p = pw[i] + (tc - tw[i])[..., None] * vel[i]
        moving = (t >= tw[0]) & (t <= tw[-1])
        v = np.where(moving[..., None], vel[i], dtype.type(0))
        return p, v

    def seen(self, t: np.ndarray) -> np.ndarray:
        """Bool array: within a visibility window at times t."""
        t = np.asarray(t, dtype=float)
        if self.visible is None:
            return np.ones(t.shape, bool)
        out = np.zeros(t.shape, bool)
        for on, off in self.visible:
            out |= (t >= on) & (t <= off)
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class ScenarioSpec:
    """A validated scenario file (plain values; see the module docstring).

    Attributes:
        name, description: labels.
        path: the file it came from (``None`` when parsed from a dict).
        dt: control period, s; steps: control steps per run.
        sensing: a preset name (``SENSING_PRESETS``) or a dict of ``SENSING_KEYS``.
        detect_range: sensors see an obstacle only within this distance of the AV, m.
        ego_start: (4,) x, y, heading (rad), speed (m/s); ego_radius: R_v, m.
        centerline: (M, 2) the road polyline; speed: reference speed, m/s.
        safety: d_s, m; gains: (alpha1, alpha2) class-K gains, 1/s.
        obstacles: the K :class:`ObstacleSpec`.
        road: the :class:`wbjax.road.Road` of the centerline.
        s0: the ego start's arc length along the centerline, m.
    """

    name: str
    description: str
    path: str | None
    dt: float
    steps: int
    sensing: str | dict
    detect_range: float
    ego_start: np.ndarray
    ego_radius: float
    centerline: np.ndarray
    speed: float
    safety: float
    gains: tuple[float, float]
    obstacles: tuple[ObstacleSpec, ...]
    road: road_lib.Road
    s0: float

    @property
    def n_obstacles(self) -> int:
        return len(self.obstacles)

    def times(self, dtype=np.float64) -> np.ndarray:
        """(steps + 1,) ``t_k = k dt`` in ``dtype`` (as the rollout's grid)."""
        dtype = np.dtype(dtype)
        return np.arange(self.steps + 1, dtype=dtype) * dtype.type(self.dt)

    def radii(self) -> np.ndarray:
        """(K,) obstacle radii, m."""
        return np.array([ob.radius for ob in self.obstacles])

    def clearances(self) -> np.ndarray:
        """(K,) barrier margins ``D_k = R_v + R_o,k + d_s``, m."""
        return np.array([self.ego_radius + ob.radius + self.safety for ob in self.obstacles])

    def tracks(self, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
        """True positions and velocities on the time grid, each (steps + 1, K, 2)."""
        t = self.times(dtype)
        both = [ob.position(t, dtype) for ob in self.obstacles]
        return np.stack([p for p, _ in both], axis=1), np.stack([v for _, v in both], axis=1)

    def visibility(self) -> np.ndarray:
        """(steps + 1, K) bool: inside a visibility window (``detect_range`` comes on top)."""
        t = self.times()
        return np.stack([ob.seen(t) for ob in self.obstacles], axis=1)


# ----------------------------------------------------------------------------- validation


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


class _Checker:
    """Errors that name the file and the key."""

    def __init__(self, where: str):
        self.where = where

    def fail(self, key: str, problem: str):
        raise ScenarioFileError(f"{self.where}: {key}: {problem}")

    def unknown(self, table: dict, allowed: set, key: str):
        bad = sorted(set(table) - allowed)
        if bad:
            self.fail(key, f"unknown key(s) {bad}; allowed: {sorted(allowed)}")

    def table(self, data: dict, key: str, label: str) -> dict:
        if key not in data:
            self.fail(label, "missing")
        if not isinstance(data[key], dict):
            self.fail(label, f"expected a table, got {type(data[key]).__name__}")
        return data[key]

    def number(self, x, key: str, *, lo=None, lo_open=True, finite=True) -> float:
        if not _is_number(x):
            self.fail(key, f"expected a number, got {x!r}")
        v = float(x)
        if math.isnan(v) or (finite and math.isinf(v)):
            self.fail(key, f"expected a finite number, got {x!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            self.fail(key, f"must be {'>' if lo_open else '>='} {lo}, got {x!r}")
        return v

    def integer(self, x, key: str, lo: int) -> int:
        if not isinstance(x, int) or isinstance(x, bool):
            self.fail(key, f"expected an integer, got {x!r}")
        if x < lo:
            self.fail(key, f"must be >= {lo}, got {x}")
        return x

    def string(self, x, key: str) -> str:
        if not isinstance(x, str):
            self.fail(key, f"expected a string, got {x!r}")
        return x

    def rows(self, x, key: str, width: int, what: str) -> np.ndarray:
        """A non-empty list of rows of ``width`` finite numbers, as an array."""
        if not isinstance(x, list) or not x:
            self.fail(key, f"expected a non-empty list of {what}, got {x!r}")
        for i, row in enumerate(x):
            ok = isinstance(row, list) and len(row) == width
            if not ok or not all(_is_number(v) and math.isfinite(v) for v in row):
                self.fail(key, f"entry {i + 1} must be {what} ({width} finite numbers), got "
                               f"{row!r}")  # fmt: skip
        return np.array(x, dtype=float)


def _sensing(c: _Checker, value) -> str | dict:
    if isinstance(value, str):
        if value not in SENSING_PRESETS:
            c.fail("sensing", f"unknown preset {value!r}; choose one of {sorted(SENSING_PRESETS)}")
        return value
    if not isinstance(value, dict):
        c.fail("sensing", f"expected a preset name or a [sensing] table, got {value!r}")
    c.unknown(value, set(SENSING_KEYS), "[sensing]")
    out: dict[str, Any] = {"preset": value.get("preset", "scenario1")}
    if out["preset"] not in SENSING_PRESETS:
        c.fail("[sensing] preset", f"unknown preset {out['preset']!r}; choose one of "
                                   f"{sorted(SENSING_PRESETS)}")  # fmt: skip
    for key in SENSING_KEYS[1:]:
        if key not in value:
            continue
        if key == "dropout":
            x = value[key]
            xs = x if isinstance(x, list) else [x]
            if len(xs) not in (1, 3):
                c.fail("[sensing] dropout", f"expected a number or 3 numbers, got {x!r}")
            vals = [c.number(v, "[sensing] dropout", lo=0.0, lo_open=False) for v in xs]
            if any(v > 1.0 for v in vals):
                c.fail("[sensing] dropout", f"probabilities must be <= 1, got {x!r}")
            out[key] = vals[0] if len(vals) == 1 else tuple(vals)
        elif key.startswith("sigma"):
            out[key] = c.number(value[key], f"[sensing] {key}", lo=0.0)
        else:
            out[key] = c.number(value[key], f"[sensing] {key}")
    return out


def _windows(c: _Checker, x, key: str) -> tuple[tuple[float, float], ...]:
    if x == []:
        return ()  # never seen
    rows = c.rows(x, key, 2, "[t_on, t_off] windows")
    for i, (on, off) in enumerate(rows):
        if not on < off:
            c.fail(key, f"window {i + 1} [{on}, {off}]: t_on must be < t_off")
    return tuple((float(on), float(off)) for on, off in rows)


def _obstacle(c: _Checker, ob, k: int) -> ObstacleSpec:
    label = f"[[obstacle]] #{k + 1}"
    if not isinstance(ob, dict):
        c.fail(label, f"expected a table, got {ob!r}")
    c.unknown(ob, _OBSTACLE, label)
    for key in ("radius", "waypoints"):
        if key not in ob:
            c.fail(f"{label}: {key}", "missing")
    name = c.string(ob["name"], f"{label}: name") if "name" in ob else f"obstacle{k + 1}"
    kind = c.string(ob.get("type", ""), f"{label}: type")
    radius = c.number(ob["radius"], f"{label}: radius", lo=0.0)
    wp = c.rows(ob["waypoints"], f"{label}: waypoints", 3, "[t, x, y] rows")
    step = np.diff(wp[:, 0])
    if np.any(step <= 0):
        i = int(np.argmax(step <= 0)) + 1
        c.fail(f"{label}: waypoints", f"times must increase strictly: row {i + 1} has t = "
                                      f"{wp[i, 0]} after t = {wp[i - 1, 0]}")  # fmt: skip
    visible = _windows(c, ob["visible"], f"{label}: visible") if "visible" in ob else None
    return ObstacleSpec(name, radius, wp, visible, kind)


def parse(data: dict, where: str = "<scenario>", *, mpc_dt: float | None = None,
          horizon: int | None = None) -> ScenarioSpec:  # fmt: skip
    """Validate a parsed TOML document (module docstring) into a :class:`ScenarioSpec`.

    Args:
        data: the document. where: the file name for messages.
        mpc_dt, horizon: the MPC whose reference the road must cover (default: the default MPC).

    Raises:
        ScenarioFileError: naming the file and the key (unknown key, missing key, wrong type,
            bad value, non-monotone waypoints, empty or too-short centerline, ...).
    """
    mpc_dt = MPC_DT if mpc_dt is None else mpc_dt
    horizon = MPC_HORIZON if horizon is None else horizon
    c = _Checker(where)
    c.unknown(data, _TOP, "top level")
    for key in ("name", "steps", "sensing"):
        if key not in data:
            c.fail(key, "missing")
    name = c.string(data["name"], "name")
    description = c.string(data.get("description", ""), "description")
    dt = c.number(data.get("dt", 0.05), "dt", lo=0.0)
    replan = mpc_dt / dt
    if abs(replan - round(replan)) > 1e-9 or round(replan) < 1:
        c.fail("dt", f"the MPC step {mpc_dt} s must be a whole number of control steps; "
                     f"got dt = {dt}")  # fmt: skip
    steps = c.integer(data["steps"], "steps", 1)
    sensing = _sensing(c, data["sensing"])
    detect_range = c.number(data.get("detect_range", math.inf), "detect_range", lo=0.0,
                            finite=False)  # fmt: skip

    ego = c.table(data, "ego", "[ego]")
    c.unknown(ego, _EGO, "[ego]")
    if "start" not in ego:
        c.fail("[ego] start", "missing")
    start = c.rows([ego["start"]], "[ego] start", 4, "[x, y, heading, speed]")[0]
    if start[3] < 0:
        c.fail("[ego] start", f"speed must be >= 0, got {start[3]}")
    ego_radius = c.number(ego.get("radius", EGO_RADIUS), "[ego] radius", lo=0.0)

    rd = c.table(data, "road", "[road]")
    c.unknown(rd, _ROAD, "[road]")
    for key in ("centerline", "speed"):
        if key not in rd:
            c.fail(f"[road] {key}", "missing")
    speed = c.number(rd["speed"], "[road] speed", lo=0.0, lo_open=False)
    if not isinstance(rd["centerline"], list) or len(rd["centerline"]) < 2:
        c.fail("[road] centerline", f"needs at least 2 points [x, y], got {rd['centerline']!r}")
    centerline = c.rows(rd["centerline"], "[road] centerline", 2, "[x, y] points")
    try:
        road = road_lib.make_road(centerline)
    except ValueError as e:
        c.fail("[road] centerline", str(e))
    s0, offset = road_lib.project(road, start[:2])
    # the MPC's reference: entries j = 0 .. n_plans + H - 1 at t = (j + 1) mpc_dt
    n_ref = -(-steps // round(replan)) + horizon
    need = speed * n_ref * mpc_dt
    if s0 + need > road.length + 1e-9:
        c.fail("[road] centerline", f"too short for the run: the reference needs {need:.1f} m "
               f"of road after the ego's start ({steps} steps of {dt} s and the MPC's "
               f"{horizon}-step horizon at {speed} m/s), the centerline has "
               f"{road.length - s0:.1f} m after it")  # fmt: skip

    barrier = data.get("barrier", {})
    if not isinstance(barrier, dict):
        c.fail("[barrier]", f"expected a table, got {barrier!r}")
    c.unknown(barrier, _BARRIER, "[barrier]")
    safety = c.number(barrier.get("safety", SAFETY_DISTANCE), "[barrier] safety", lo=0.0,
                      lo_open=False)  # fmt: skip
    gains = barrier.get("gains", [1.0, 1.0])
    if not isinstance(gains, list) or len(gains) != 2:
        c.fail("[barrier] gains", f"expected [alpha1, alpha2], got {gains!r}")
    gains = tuple(c.number(g, "[barrier] gains", lo=0.0) for g in gains)

    if "obstacle" not in data:
        c.fail("[[obstacle]]", "missing: a scenario needs at least one obstacle")
    obs = data["obstacle"]
    if not isinstance(obs, list) or not obs:
        c.fail("[[obstacle]]", f"expected one or more [[obstacle]] tables, got {obs!r}")
    obstacles = tuple(_obstacle(c, ob, k) for k, ob in enumerate(obs))
    names = [ob.name for ob in obstacles]
    if len(set(names)) != len(names):
        c.fail("[[obstacle]] name", f"names must be unique, got {names}")
    del offset  # the ego may start off the centerline (the MPC steers onto it)
    return ScenarioSpec(
        name=name, description=description, path=None if where == "<scenario>" else where,
        dt=dt, steps=steps, sensing=sensing, detect_range=detect_range, ego_start=start,
        ego_radius=ego_radius, centerline=centerline, speed=speed, safety=safety, gains=gains,
        obstacles=obstacles, road=road, s0=s0,
    )  # fmt: skip


def load(path: str | Path, **kwargs) -> ScenarioSpec:
    """Read and validate a scenario file (:func:`parse`); every error names the file."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise ScenarioFileError(f"{path}: cannot read the file ({e.strerror})") from None
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScenarioFileError(f"{path}: not valid TOML: {e}") from None
    return parse(data, str(path), **kwargs)


def load_files(paths, taken=(), **kwargs) -> list[ScenarioSpec]:
    """:func:`load` of each path, their names unique (and not in ``taken``): the scenario files
    of one command (``--scenario-file``, repeatable), whose names label its outputs.

    Raises:
        ScenarioFileError: a file does not load, or its ``name`` is already taken.
    """
    specs, names = [], set(taken)
    for path in paths:
        spec = load(path, **kwargs)
        if spec.name in names:
            raise ScenarioFileError(
                f"{path}: name: {spec.name!r} is already a scenario of this run"
            )
        names.add(spec.name)
        specs.append(spec)
    return specs


SHIPPED = ("paper1", "paper2", "paper3", "two-crossing", "ped-cyclist-curve", "ped-stops",
           "group-of-three")  # fmt: skip
"""The scenario files shipped in ``wbjax/data/scenarios`` (docs/scenarios.md says what each
tests)."""


def shipped_path(name: str) -> Path:
    """Path of a shipped scenario file by name (``SHIPPED``)."""
    if name not in SHIPPED:
        raise ValueError(f"unknown shipped scenario {name!r}; choose one of {list(SHIPPED)}")
    return Path(str(resources.files("wbjax") / "data" / "scenarios" / f"{name}.toml"))


def shipped(name: str) -> ScenarioSpec:
    """A shipped scenario file, loaded."""
    return load(shipped_path(name))


# ----------------------------------------------------------------------------- building


def describe(spec: ScenarioSpec) -> str:
    """A few lines about a spec: run, road, obstacles (for ``--check`` output and logs)."""
    from wbjax.rt.dynamics import BicycleParams

    params = BicycleParams()
    k_max = math.tan(params.delta_max) / params.wheelbase
    kappa = float(np.max(np.abs(spec.road.kappa)))
    sensing = spec.sensing if isinstance(spec.sensing, str) else f"table {spec.sensing}"
    lines = [
        f"{spec.name}: {spec.steps} steps of {spec.dt} s ({spec.steps * spec.dt:.2f} s), "
        f"sensing {sensing}, detect_range {spec.detect_range} m",
        f"  road: {len(spec.centerline)} points, {spec.road.length:.1f} m, speed "
        f"{spec.speed} m/s, max |curvature| {kappa:.3f} 1/m"
        + (f" (tighter than the car steers: {k_max:.3f} 1/m)" if kappa > k_max else ""),
    ]
    for ob in spec.obstacles:
        seen = "always seen" if ob.visible is None else f"seen in {list(ob.visible)}"
        kind = f" ({ob.type})" if ob.type else ""
        lines.append(
            f"  {ob.name}{kind}: radius {ob.radius} m, {len(ob.waypoints)} waypoints, {seen}"
        )
    return "\n".join(lines)
