"""``wbjax sil``: software-in-the-loop of the vehicle path against the JAX rollout, same noise.

For each run r of scenario K (keys ``rollout.run_keys(seed, runs)``):

1. **JAX reference.** ``rollout.simulate`` (float64, ``record=True``) of the method on run r's
   key gives its verdict and minimum distance (``jax_success``, ``jax_min_distance_m``) and,
   through ``rollout.step_noise(key, k)``, every random number of the run.
2. **The simulator** (:class:`World`, numpy) plays the world and the vehicle: the true motion
   (``rt.dynamics.bicycle_step``, the plant of the JAX loop), the obstacle's track of the
   scenario, and at each control step k the sensor readings built from **the same draws** as the
   JAX run by the sensor processes' numpy twin (``wbjax.rt.sensors.SensorWorld``: the
   Gauss-Markov GPS error, rates, latencies, frame; with the default sensing ``truth + bias +
   std z`` at every step), GNSS fixes and odometry (speed, heading, steering). A detection is
   sent at the step its reading arrives (each step with the default sensing), stamped with its
   generation time; over CAN the loop stamps on receipt, so the vehicle is told each sensor's
   latency (``ControllerConfig.sensor_latency``) and keeps a reading fresh for a period plus its
   latency (``max_age``).
3. **The vehicle loop** (``rt.loop.VehicleLoop`` with its ``rt.controller.Controller``, built
   from a ``vehicle.toml`` written to ``DIR/sil_vehicle.toml``) gets those as CAN frames of the
   shipped ``wbjax`` DBC (positions at 1 cm resolution, speed at 1 cm/s, heading at 1e-4 rad), and
   the simulator reads its actuator frames back off the bus (acceleration at 1e-3 m/s^2, steering
   at 1e-4 rad) and applies them to the plant. ``--transport process`` (the default) runs the
   loop in its own process (``python -m wbjax.rt.sil_bus``: no JAX, as on the car) over a
   python-can interface that crosses processes, ``udp_multicast`` on loopback by default;
   ``inprocess`` runs it in this process over ``virtual`` (the tests). Both are clocked by the
   simulator (simulated time, not the wall clock), so a run is deterministic and as fast as the
   controller computes.

The vehicle path draws its own CVaR samples (``Generator(PCG64([seed, k]))``, as on the car) and
solves its own MPC (``rt.mpc``, ``mpc_warm_iterations`` per replan from the noisy GNSS fix; the
JAX MPC plans from the true state), so the two loops see the same world and sensor noise but are
not the same computation: the verdicts are compared (and the commands, as a closed-loop figure).
``--jax-samples`` gives the vehicle the JAX run's sample normals instead.

Writes ``DIR/sil.csv`` (one row per run, as runs finish), ``DIR/sil_summary.json`` and, with
``--logs``, the vehicle loop's log of each run (``DIR/logs/run_RRRR.jsonl``, ``wbjax replay``-able);
with ``--mcap MDIR``, each run's cycles as ROS 2 messages in ``MDIR/run_RRRR.mcap``.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import random
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import NamedTuple

import can
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from wbjax import outputs, scenario_build, scenario_file, sensors
from wbjax import rollout as R
from wbjax.precision import x64_scope
from wbjax.rt.can import load_mapping
from wbjax.rt.can.adapter import object_ids
from wbjax.rt.cbf import BarrierParams
from wbjax.rt.controller import (
    MAX_TRACKS,
    Controller,
    ControllerConfig,
    StepInputs,
    config_to_dict,
)
from wbjax.rt.dynamics import DEFAULT_PARAMS, VehicleState, bicycle_step
from wbjax.rt.loop import VehicleLoop, load_vehicle_config
from wbjax.rt.messages import SENSORS, Detection, GnssFix, VehicleFeedback
from wbjax.rt.mpc import TimedReference
from wbjax.rt.sensors import DEFAULT_SENSING, SensingSpec, SensorWorld, max_index, periods
from wbjax.rt.sil_bus import HELLO_ID, TICK_NEW_RUN, TICK_QUIT, SimPeer, tick_frame
from wbjax.scenario_file import ScenarioFileError, ScenarioSpec
from wbjax.scenarios import CLEARANCE_SUCCESS, paper_scenario

__all__ = [
    "JaxReference",
    "World",
    "jax_reference",
    "jax_reference_file",
    "check_scenario_file",
    "load_scenario_files",
    "check_out",
    "run_and_report",
    "run_sil",
]


@functools.cache
def _object_ids() -> range:
    """The object ids SIL's CAN mapping (the shipped ``wbjax``) carries: 0 .. 62."""
    return object_ids(load_mapping("wbjax"))


CSV_FIELDS = (
    "run",
    "success",
    "min_distance_m",
    "jax_success",
    "jax_min_distance_m",
    "agree",
    "t_min_distance_s",
    "jax_t_min_distance_s",
    "max_abs_du",
    "infeasible_cycles",
    "stop_cycles",
)

# ----------------------------------------------------------------------------- the JAX side


class ScenarioArrays(NamedTuple):
    """A scenario as numpy (float64): what the simulator needs."""

    k: int
    sensing: object  # wbjax.rt.sensors.SensingSpec
    start: np.ndarray  # (4,)
    obstacle: np.ndarray  # (T + 1, 2)
    gps_bias: np.ndarray  # (2,)
    gps_std: np.ndarray  # (2,)
    obs_bias: np.ndarray  # (3, 2)
    obs_std: np.ndarray  # (3, 2)
    dropout: np.ndarray  # (3,)
    detect_range: float
    v_ref: float
    barrier: tuple[float, ...]
    dt: float
    n_steps: int
    substeps: int
    y_ref: float = 0.0
    obstacles: np.ndarray | None = None  # K obstacles (a scenario file): (T + 1, K, 2)
    visible: np.ndarray | None = None  # (T + 1, K) bool
    contact: np.ndarray | None = None  # (K,) contact distances R_v + R_o,k
    ids: tuple[int, ...] = (0,)  # the obstacles' object ids (the key of each one's draws)
    name: str | None = None  # the scenario file's name
    reference: tuple[np.ndarray, ...] | None = None  # a file's (x, y, psi, v) on the MPC grid
    clearance: np.ndarray | None = None  # (K,) a file's barrier margins D_k, by object id


class JaxReference(NamedTuple):
    """The JAX rollout of ``runs`` runs, as numpy: metrics, trajectories and the noise.

    ``noise_gps`` (R, T, 2), ``noise_obstacle`` (R, T, 3, 2), ``noise_dropout_u`` (R, T, 3),
    ``noise_av`` (R, T, I, 2), ``noise_obs`` (R, T, J, 2): ``step_noise(key_r, k)``;
    ``draws``: per run the sensor draws by index (``rt.sensors.SensorDraws``, indices beyond
    the last step where a rate exceeds the control rate).
    ``traj``: ``rollout.Trajectory`` fields stacked over runs (R, T, ...).
    """

    scenario: ScenarioArrays
    method: str
    eps: float
    seed: int
    runs: np.ndarray  # (R,) run numbers
    success: np.ndarray
    min_distance: np.ndarray
    t_min_distance: np.ndarray
    traj: dict[str, np.ndarray]
    noise_gps: np.ndarray
    noise_obstacle: np.ndarray
    noise_dropout_u: np.ndarray
    noise_av: np.ndarray
    noise_obs: np.ndarray
    draws: tuple = ()
    steer_rate: float | None = None


def jax_reference(
    scenario: int,
    runs: int,
    seed: int = 0,
    method: str = "WB-CVaR-CBF",
    eps: float = 0.05,
    steer_rate: float | None = None,
    sensing=None,
) -> JaxReference:
    """Run the JAX rollout (float64, recorded) of ``runs`` runs and extract their noise
    (in a JAX x64 scope: the caller's mode is left as it was); ``steer_rate`` (rad/s at the road
    wheels): the steering actuator's rate limit in both loops (``RolloutConfig.steer_rate``,
    ``ControllerConfig.steer_rate`` and the simulator's plant); ``sensing``: a
    ``wbjax.rt.sensors.SensingSpec`` (default: the paper's i.i.d. model)."""

    with x64_scope(True):
        return _jax_reference(scenario, runs, seed, method, eps, steer_rate, sensing)


def _jax_reference(
    scenario: int,
    runs: int,
    seed: int,
    method: str,
    eps: float,
    steer_rate: float | None,
    sensing=None,
) -> JaxReference:
    from wbjax.reference.closed_loop import sensor_draws

    sensing = DEFAULT_SENSING if sensing is None else sensing
    cfg = R.RolloutConfig(record=True, steer_rate=steer_rate)
    sensing.check_run(cfg.timing.n_steps, cfg.timing.dt)
    suite = sensors.with_sensing(sensors.preset(scenario, jnp.float64), sensing)
    sc = paper_scenario(scenario, dtype=jnp.float64, suite=suite)
    m = R.method(method, eps=eps, dtype=jnp.float64)
    keys = R.run_keys(seed, runs)
    metrics, traj = R.batch_simulator(cfg)(sc, m, keys, R.DEFAULT_CONTROLLER_PARAMS)
    steps = jnp.arange(cfg.timing.n_steps)
    noise = jax.vmap(
        lambda key: jax.vmap(lambda k: R.step_noise(key, k, cfg.samples, jnp.float64))(steps)
    )(keys)
    f = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
    n_draws = max_index(sensing.rates, sensing.latencies, cfg.timing.n_steps, cfg.timing.dt) + 1
    draws = tuple(sensor_draws(key, n_draws) for key in keys)
    arrays = ScenarioArrays(
        k=scenario,
        sensing=sensing,
        start=f(jnp.stack(sc.start)),
        obstacle=f(sc.obstacle),
        gps_bias=f(sc.suite.gps.bias),
        gps_std=f(sc.suite.gps.std),
        obs_bias=f(sc.suite.obstacle.bias),
        obs_std=f(sc.suite.obstacle.std),
        dropout=f(sc.suite.dropout),
        detect_range=float(sc.detect_range),
        v_ref=float(sc.reference.v[0]),
        barrier=tuple(float(x) for x in sc.barrier),
        dt=cfg.timing.dt,
        n_steps=cfg.timing.n_steps,
        substeps=cfg.mpc.substeps,
    )
    return JaxReference(
        scenario=arrays,
        method=method,
        eps=eps,
        seed=seed,
        runs=np.arange(runs),
        success=np.asarray(metrics.success, bool),
        min_distance=f(metrics.min_distance),
        t_min_distance=f(metrics.t_min_distance),
        traj={k: np.asarray(v) for k, v in traj._asdict().items()},
        noise_gps=f(noise.sensors.gps),
        noise_obstacle=f(noise.sensors.obstacle),
        noise_dropout_u=f(noise.sensors.dropout_u),
        noise_av=f(noise.av),
        noise_obs=f(noise.obstacle),
        draws=draws,
        steer_rate=steer_rate,
    )


def check_scenario_file(spec: ScenarioSpec) -> None:
    """Whether the vehicle path can drive ``spec``: any road (the controller tracks the file's
    reference, ``ControllerConfig.reference``) and any radii (one margin per object,
    ``ControllerConfig.object_clearance``); the obstacles must fit the controller's track cap
    (``rt.controller.MAX_TRACKS``) and the object ids of the shipped CAN mapping (``wbjax``:
    0 .. 62 on ``WBJAX_OBJECT``).

    Raises:
        ScenarioFileError: naming the file and the key (``[[obstacle]]``).
    """
    where = spec.path or spec.name
    most = min(MAX_TRACKS, len(_object_ids()))
    if spec.n_obstacles > most:
        raise ScenarioFileError(
            f"{where}: [[obstacle]]: {spec.n_obstacles} obstacles; the vehicle path takes at "
            f"most {most} (object ids 0 .. {most - 1} on the CAN mapping's WBJAX_OBJECT)"
        )


def jax_reference_file(
    spec: ScenarioSpec,
    runs: int,
    seed: int = 0,
    method: str = "WB-CVaR-CBF",
    eps: float = 0.05,
    steer_rate: float | None = None,
    sensing=None,
) -> JaxReference:
    """:func:`jax_reference` of a scenario file (``wbjax.scenario_file``): the K-obstacle
    rollout (``scenario_build.to_scenario(spec, multi=True)``, float64, recorded, the file's run
    length and dt; the sensor processes of ``sensing`` on top of the file's sensing) and, per
    run, each obstacle's draws: obstacle ``i`` (id ``i``) reads with the draws of
    ``rollout.obstacle_key(key, i)`` and the run's GPS (``noise_obs`` (R, T, K, J, 2),
    ``draws[r]`` a tuple of K ``SensorDraws``). The file must pass
    :func:`check_scenario_file`."""

    check_scenario_file(spec)
    with x64_scope(True):
        return _jax_reference_file(spec, runs, seed, method, eps, steer_rate, sensing)


def _jax_reference_file(spec, runs, seed, method, eps, steer_rate, sensing) -> JaxReference:
    from wbjax.reference.closed_loop import sensor_draws

    sensing = DEFAULT_SENSING if sensing is None else sensing
    sc, timing = scenario_build.to_scenario(spec, dtype=jnp.float64, multi=True)
    if not sensing.is_default:
        sc = sc._replace(suite=sensors.with_sensing(sc.suite, sensing))
    cfg = R.RolloutConfig(timing=timing, record=True, steer_rate=steer_rate)
    sensing.check_run(timing.n_steps, timing.dt)
    m = R.method(method, eps=eps, dtype=jnp.float64)
    keys = R.run_keys(seed, runs)
    metrics, traj = R.batch_simulator(cfg)(sc, m, keys, R.DEFAULT_CONTROLLER_PARAMS)
    ids = [int(i) for i in np.asarray(sc.ids)]
    steps = jnp.arange(timing.n_steps)

    def run_noise(key):
        return jax.vmap(lambda k: R.step_noise(key, k, cfg.samples, jnp.float64))(steps)

    noise = jax.vmap(run_noise)(keys)
    obs_keys = [jax.vmap(lambda key, i=i: R.obstacle_key(key, i))(keys) for i in ids]
    own = [jax.vmap(run_noise)(k) for k in obs_keys]  # (K,) of (R, T, ...)
    f = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
    n_draws = max_index(sensing.rates, sensing.latencies, timing.n_steps, timing.dt) + 1
    draws = []
    for r, key in enumerate(keys):
        run_gps = sensor_draws(key, n_draws).gps
        draws.append(tuple(sensor_draws(k[r], n_draws)._replace(gps=run_gps) for k in obs_keys))
    clear = spec.clearances()
    arrays = ScenarioArrays(
        k=0,
        sensing=sensing,
        start=f(jnp.stack(sc.start)),
        obstacle=f(sc.obstacle[:, 0]),
        gps_bias=f(sc.suite.gps.bias),
        gps_std=f(sc.suite.gps.std),
        obs_bias=f(sc.suite.obstacle.bias),
        obs_std=f(sc.suite.obstacle.std),
        dropout=f(sc.suite.dropout),
        detect_range=float(sc.detect_range),
        v_ref=float(spec.speed),
        barrier=(float(clear[0]), *(float(g) for g in spec.gains)),
        dt=timing.dt,
        n_steps=timing.n_steps,
        substeps=cfg.mpc.substeps,
        y_ref=float(spec.centerline[0][1]),
        obstacles=f(sc.obstacle),
        visible=np.asarray(sc.visible, bool),
        contact=f(sc.contact),
        ids=tuple(ids),
        name=spec.name,
        reference=tuple(f(r) for r in sc.reference),
        clearance=f(clear),
    )
    run = metrics.run
    return JaxReference(
        scenario=arrays,
        method=method,
        eps=eps,
        seed=seed,
        runs=np.arange(runs),
        success=np.asarray(run.success, bool),
        min_distance=f(run.min_distance),
        t_min_distance=f(run.t_min_distance),
        traj={k: np.asarray(v) for k, v in traj._asdict().items()},
        noise_gps=f(noise.sensors.gps),
        noise_obstacle=f(noise.sensors.obstacle),
        noise_dropout_u=f(noise.sensors.dropout_u),
        noise_av=f(noise.av),
        noise_obs=np.stack([f(o.obstacle) for o in own], axis=2),
        draws=tuple(draws),
        steer_rate=steer_rate,
    )


# ----------------------------------------------------------------------------- the simulator


class World:
    """Run ``r`` of a :class:`JaxReference`'s scenario: readings from that run's draws.

    :meth:`inputs` must be called for the steps in order (the sensor processes carry state).
    """

    def __init__(self, ref: JaxReference, r: int) -> None:
        self.ref, self.r = ref, r
        self.sc = sc = ref.scenario

        def world(track, draws, visible=None):
            return SensorWorld(
                gps_tau=sc.sensing.gps_tau,
                rates=sc.sensing.rates,
                latencies=sc.sensing.latencies,
                relative=sc.sensing.relative(),
                gps_bias=sc.gps_bias,
                gps_std=sc.gps_std,
                obs_bias=sc.obs_bias,
                obs_std=sc.obs_std,
                dropout=sc.dropout,
                detect_range=sc.detect_range,
                track=track,
                dt=sc.dt,
                draws=draws,
                visible=visible,
            )

        if sc.obstacles is None:  # the paper's one obstacle (object 0)
            self.worlds = (world(sc.obstacle, ref.draws[r]),)
        else:  # one sensor world per obstacle, on its own draws (the run's GPS)
            self.worlds = tuple(
                world(sc.obstacles[:, i], ref.draws[r][i], sc.visible[:, i])
                for i in range(sc.obstacles.shape[1])
            )
        self.sensors = self.worlds[0]
        self.last = None  # the latest rt.sensors.WorldReadings (of obstacle 0)

    def inputs(self, k: int, state, steering: float):
        """The ``StepInputs`` of step k (time ``k dt``) at the true AV ``state``: the GNSS fix,
        odometry and a detection of each reading that arrived (stamped with its generation
        time)."""

        sc = self.sc
        t = k * sc.dt
        pos = np.array([state[0], state[1]])
        readings = [ws.step(k, pos) for ws in self.worlds]
        w = self.last = readings[0]  # every world has the run's GPS: the same reading
        dets = tuple(
            Detection(
                name,
                float(wo.stamp[i]),
                tuple(wo.obstacle[i]),
                ((sc.obs_std[i, 0] ** 2, 0.0), (0.0, sc.obs_std[i, 1] ** 2)),
                object_id,
            )
            for wo, object_id in zip(readings, sc.ids, strict=True)
            for i, name in enumerate(SENSORS)
            if wo.new[i]
        )
        fix = GnssFix(t, tuple(w.gps), float(sc.gps_std[0]))
        fb = VehicleFeedback(t, float(state[3]), float(steering), wrapped(float(state[2])))
        return StepInputs(t, dets, fix, fb)

    def normals(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The JAX run's standard normals of step k's CVaR samples (``Controller(normals=)``;
        with K obstacles ``z_obs`` (K, J, 2), object i's at index i)."""
        return self.ref.noise_av[self.r, k], self.ref.noise_obs[self.r, k]


def wrapped(heading: float) -> float:
    """A heading as a heading sensor reports it, in ``[-pi, pi]``: ``remainder(heading, 2 pi)``
    (exact: ``heading`` itself when already there). The plant's heading is continuous; the
    CAN frame's ``HEADING`` covers +-3.2768 rad, and the controller moves the reading back onto
    its reference's branch (``rt.controller.Controller.on_reference_branch``)."""
    return heading if -math.pi <= heading <= math.pi else math.remainder(heading, 2.0 * math.pi)


def controller_config(ref: JaxReference, seed: int = 0, *, receipt_stamps: bool = True):
    """The vehicle controller's settings for the reference's scenario and method.

    With sensor processes beyond the default, a reading stays fresh (``max_age``) for its
    sensor's latency plus a period plus a step, and with ``receipt_stamps`` (the CAN transports
    stamp a frame when it arrives) the controller subtracts each sensor's latency from the stamp
    (``sensor_latency``); ``receipt_stamps=False`` for messages that carry their generation time
    (:meth:`World.inputs` fed to a ``Controller`` directly).
    """

    sc = ref.scenario
    extra = {}
    if not sc.sensing.is_default:
        lat = sc.sensing.latencies
        fresh = float(np.max(np.asarray(lat) + periods(sc.sensing.rates, sc.dt))) + sc.dt
        extra["max_age"] = max(ControllerConfig().max_age, fresh)
        if receipt_stamps:
            extra["sensor_latency"] = tuple(float(x) for x in lat)
    if len(sc.ids) > ControllerConfig().max_tracks:
        extra["max_tracks"] = len(sc.ids)
    if sc.reference is not None:  # a scenario file: its road and its obstacles' margins
        extra["reference"] = TimedReference(*(tuple(float(x) for x in r) for r in sc.reference))
        extra["object_clearance"] = {
            int(i): float(d) for i, d in zip(sc.ids, sc.clearance, strict=True)
        }
    return ControllerConfig(
        method=ref.method,
        eps=ref.eps,
        sigma_gps=float(sc.gps_std[0]),
        v_ref=sc.v_ref,
        y_ref=sc.y_ref,
        barrier=BarrierParams(*sc.barrier),
        seed=seed,
        steer_rate=ref.steer_rate,
        control_period=sc.dt,
        **extra,
    )


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} to TOML")


def write_vehicle_toml(path: Path, can_table: dict, loop_table: dict, controller) -> None:
    """A ``vehicle.toml`` that ``wbjax vehicle --config`` (and the SIL's vehicle side) reads."""

    lines = ["# written by `wbjax sil`: the vehicle loop's configuration of this run", ""]
    for name, table in (("can", can_table), ("loop", loop_table)):
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    ctl = {k: v for k, v in config_to_dict(controller).items() if v is not None}  # (None: unset)
    nested = {k: v for k, v in ctl.items() if isinstance(v, dict)}
    lines.append("[controller]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in ctl.items() if k not in nested]
    for name, table in nested.items():
        lines += ["", f"[controller.{name}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    outputs.atomic_write_text(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- the links


class _InProcess:
    """The loop in this process on ``virtual``; the simulator calls its cycles."""

    def __init__(self, cfg, log_dir: Path | None, mcap_dir: Path | None = None) -> None:
        self.cfg, self.log_dir, self.mcap_dir, self.mcap = cfg, log_dir, mcap_dir, None
        self.sim_bus = can.Bus(interface="virtual", channel=cfg.can.channel)
        self.car_bus = can.Bus(interface="virtual", channel=cfg.can.channel)
        self.loop = None
        self.period = 1.0 / cfg.loop.rate_hz

    def start_run(self, r: int, normals=None) -> None:
        if self.loop is not None:
            self.loop.close()
        if self.mcap is not None:
            self.mcap.close()
        log = None if self.log_dir is None else self.log_dir / f"run_{r:04d}.jsonl"
        if self.mcap_dir is not None:
            from wbjax.rt.sil_bus import sil_mcap

            self.mcap = sil_mcap(self.mcap_dir, r, self.cfg.loop.rate_hz)
        ctl = Controller(self.cfg.controller, normals=normals)
        self.loop = VehicleLoop(
            self.cfg,
            bus=self.car_bus,
            controller=ctl,
            log_path=log,
            simulated=True,
            on_cycle=None if self.mcap is None else self.mcap.on_cycle,
        )

    def exchange(self, k: int, frames, command_ids) -> list:
        for f in frames:
            self.sim_bus.send(f)
        self.loop.cycle(now=k * self.period)
        out = []
        while (f := self.sim_bus.recv(timeout=0.0)) is not None:
            if f.arbitration_id in command_ids:
                out.append(f)
        return out

    def close(self) -> None:
        if self.loop is not None:
            self.loop.close()
        if self.mcap is not None:
            self.mcap.close()
        self.sim_bus.shutdown()
        self.car_bus.shutdown()


class _Process:
    """The loop in its own process (``python -m wbjax.rt.sil_bus``), clocked by tick frames."""

    def __init__(
        self,
        cfg,
        cfg_path: Path,
        log_dir: Path | None,
        timeout: float = 30.0,
        mcap_dir: Path | None = None,
    ) -> None:
        kw = dict(cfg.can.options)
        self.sim_bus = can.Bus(interface=cfg.can.interface, channel=cfg.can.channel, **kw)
        self.timeout = timeout
        cmd = [sys.executable, "-m", "wbjax.rt.sil_bus", str(cfg_path)]
        if log_dir is not None:
            cmd += ["--log-dir", str(log_dir)]
        if mcap_dir is not None:
            cmd += ["--mcap-dir", str(mcap_dir)]
        self.proc = subprocess.Popen(cmd)
        self.run, self.new_run = 0, True
        deadline = time.monotonic() + 120.0
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the vehicle process exited with {self.proc.returncode}")
            f = self.sim_bus.recv(timeout=0.5)
            if f is not None and f.arbitration_id == HELLO_ID:
                break
            if time.monotonic() > deadline:
                self.close()
                raise RuntimeError("the vehicle process did not join the bus within 120 s")

    def start_run(self, r: int, normals=None) -> None:
        if normals is not None:
            raise ValueError("--jax-samples needs --transport inprocess")
        self.run, self.new_run = r, True

    def exchange(self, k: int, frames, command_ids) -> list:
        for f in frames:
            self.sim_bus.send(f)
        self.sim_bus.send(tick_frame(k, self.run, TICK_NEW_RUN if self.new_run else 0))
        self.new_run = False
        out, seen = [], set()
        deadline = time.monotonic() + self.timeout
        while seen != command_ids:
            left = deadline - time.monotonic()
            f = self.sim_bus.recv(timeout=max(left, 0.0)) if left > 0 else None
            if f is None:
                alive = self.proc.poll() is None
                raise RuntimeError(
                    f"no command frames for step {k} of run {self.run} within {self.timeout} s"
                    + ("" if alive else f" (vehicle process exited {self.proc.returncode})")
                )
            if f.arbitration_id in command_ids:
                out.append(f)
                seen.add(f.arbitration_id)
        return out

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.sim_bus.send(tick_frame(0, self.run, TICK_QUIT))
                self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        finally:
            self.sim_bus.shutdown()


# ----------------------------------------------------------------------------- the runs


class SilRow(NamedTuple):
    run: int
    success: bool
    min_distance_m: float
    jax_success: bool
    jax_min_distance_m: float
    agree: bool
    t_min_distance_s: float
    jax_t_min_distance_s: float
    max_abs_du: float
    infeasible_cycles: int
    stop_cycles: int


def _one_run(ref: JaxReference, r: int, link, peer, jax_samples: bool) -> SilRow:
    sc = ref.scenario
    world = World(ref, r)
    link.start_run(r, world.normals if jax_samples else None)
    state = VehicleState(*sc.start)
    tracks = sc.obstacle[:, None] if sc.obstacles is None else sc.obstacles  # (T + 1, K, 2)
    n_obs = tracks.shape[1]
    md_k, t_k = [math.inf] * n_obs, [0.0] * n_obs  # per obstacle: the first smallest distance
    steer_fb = 0.0
    du, infeasible, stops = 0.0, 0, 0

    def closest(k: int) -> None:
        for i in range(n_obs):
            d = math.hypot(state.x - tracks[k, i, 0], state.y - tracks[k, i, 1])
            if d < md_k[i]:
                md_k[i], t_k[i] = d, k * sc.dt

    for k in range(sc.n_steps):
        closest(k)
        inputs = world.inputs(k, state, steer_fb)
        frames = peer.report_frames(inputs.detections, inputs.gnss, inputs.feedback)
        accel, steer, fields = peer.decode_commands(link.exchange(k, frames, peer.command_ids))
        infeasible += int(fields.get("feasible", 1.0) < 0.5)
        stops += int(fields.get("brake", 0.0) > 0.5)
        du = max(du, float(np.max(np.abs(np.array([accel, steer]) - ref.traj["u_safe"][r, k]))))
        if ref.steer_rate is not None:  # the steering actuator reaches +- rate dt per step
            reach = ref.steer_rate * sc.dt
            steer = min(max(steer, steer_fb - reach), steer_fb + reach)
        state = bicycle_step(state, (accel, steer), sc.dt, DEFAULT_PARAMS, sc.substeps)
        steer_fb = min(max(steer, DEFAULT_PARAMS.delta_min), DEFAULT_PARAMS.delta_max)
    closest(sc.n_steps)  # the final state counts too
    nearest = int(np.argmin(md_k))  # the first of ties, as the rollout's argmin
    md, t_min = md_k[nearest], t_k[nearest]
    if sc.contact is None:
        success = md > CLEARANCE_SUCCESS
    else:  # K obstacles: no contact with any (distance > R_v + R_o,k)
        success = all(d > c for d, c in zip(md_k, sc.contact, strict=True))
    jax_success = bool(ref.success[r])
    return SilRow(
        run=int(ref.runs[r]),
        success=bool(success),
        min_distance_m=md,
        jax_success=jax_success,
        jax_min_distance_m=float(ref.min_distance[r]),
        agree=bool(success) == jax_success,
        t_min_distance_s=t_min,
        jax_t_min_distance_s=float(ref.t_min_distance[r]),
        max_abs_du=du,
        infeasible_cycles=infeasible,
        stop_cycles=stops,
    )


def run_sil(
    ref: JaxReference,
    out_dir: Path,
    *,
    transport: str = "process",
    interface: str | None = None,
    channel: str | None = None,
    port: int | None = None,
    logs: bool = False,
    jax_samples: bool = False,
    progress: bool = True,
    mcap_dir: Path | None = None,
) -> list[SilRow]:
    """Play every run of ``ref`` against the vehicle loop; rows are written as runs finish.

    With ``mcap_dir`` (needs ``wbjax[ros2]``), each run's cycles also go to
    ``mcap_dir/run_RRRR.mcap`` (``wbjax.rt.ros2.mcap_log``; stamps = simulated time)."""

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log_dir = out_dir / "logs" if logs else None
    if log_dir is not None:
        log_dir.mkdir(exist_ok=True)
    if mcap_dir is not None:
        from wbjax.rt.ros2 import require

        require("rosbags", "mcap")
        mcap_dir = Path(mcap_dir)
        mcap_dir.mkdir(parents=True, exist_ok=True)
    if transport == "inprocess":
        interface, channel, options = "virtual", channel or f"sil-{uuid.uuid4().hex}", {}
    elif transport == "process":
        interface = interface or "udp_multicast"
        if interface == "udp_multicast":
            channel = channel or "239.74.163.2"
            # a port of our own, so that concurrent SIL runs on this host do not hear each other
            options = {
                "port": port or random.Random(os.getpid() ^ time.time_ns()).randint(20000, 60000)
            }
        else:
            options = {}
            if channel is None:
                raise ValueError(f"--channel is required with --interface {interface}")
    else:
        raise ValueError(f"unknown transport {transport!r} (process, inprocess)")
    cfg_path = out_dir / "sil_vehicle.toml"
    write_vehicle_toml(
        cfg_path,
        {"interface": interface, "channel": channel, "mapping": "wbjax", "options": options},
        {"rate_hz": 1.0 / ref.scenario.dt, "command_timeout_s": 0.15},
        controller_config(ref, ref.seed),
    )
    cfg = load_vehicle_config(cfg_path)
    peer = SimPeer(load_mapping("wbjax"))
    link = (
        _InProcess(cfg, log_dir, mcap_dir)
        if transport == "inprocess"
        else _Process(cfg, cfg_path, log_dir, mcap_dir=mcap_dir)
    )
    rows = []
    table = io.StringIO()  # sil.csv, rewritten atomically after every run
    w = csv.writer(table)
    w.writerow(CSV_FIELDS)
    try:
        bar = tqdm(range(len(ref.runs)), desc="sil", unit="run", disable=not progress)
        for r in bar:
            row = _one_run(ref, r, link, peer, jax_samples)
            rows.append(row)
            w.writerow(
                [
                    row.run,
                    int(row.success),
                    f"{row.min_distance_m:.6f}",
                    int(row.jax_success),
                    f"{row.jax_min_distance_m:.6f}",
                    int(row.agree),
                    f"{row.t_min_distance_s:.2f}",
                    f"{row.jax_t_min_distance_s:.2f}",
                    f"{row.max_abs_du:.6f}",
                    row.infeasible_cycles,
                    row.stop_cycles,
                ]
            )
            outputs.atomic_write_text(out_dir / "sil.csv", table.getvalue())
            bar.set_postfix(agree=f"{np.mean([x.agree for x in rows]):.3f}")
    finally:
        link.close()
    if peer.clamps:  # a value outside its CAN signal's range reached the vehicle clamped
        print(f"wbjax sil: warning: values clamped onto CAN signal ranges: {peer.clamps}",
              file=sys.stderr)  # fmt: skip
    return rows


def summary(rows: list[SilRow], **extra) -> dict:
    """Agreement and the distance figures of a SIL run."""
    n = len(rows)
    dmd = np.array([abs(x.min_distance_m - x.jax_min_distance_m) for x in rows])
    return {
        **extra,
        "runs": n,
        "agreement": float(np.mean([x.agree for x in rows])) if n else math.nan,
        "agree": int(sum(x.agree for x in rows)),
        "success_rate": float(np.mean([x.success for x in rows])) if n else math.nan,
        "jax_success_rate": float(np.mean([x.jax_success for x in rows])) if n else math.nan,
        "min_distance_abs_diff_mean_m": float(dmd.mean()) if n else math.nan,
        "min_distance_abs_diff_max_m": float(dmd.max()) if n else math.nan,
        "max_abs_du": float(max(x.max_abs_du for x in rows)) if n else math.nan,
        "infeasible_cycles": int(sum(x.infeasible_cycles for x in rows)),
        "stop_cycles": int(sum(x.stop_cycles for x in rows)),
    }


# ----------------------------------------------------------------------------- the command


def check_out(out: str | Path, config: dict, *, force: bool = False) -> None:
    """Whether :func:`run_and_report` may write into ``out`` (empty, missing, or ``force``).

    Raises:
        ConfigError: ``out`` holds files and not ``force``.
    """
    outputs.claim(out, "sil_summary.json", config, force=force, what="SIL run",
                  resumable=False)  # fmt: skip


def load_scenario_files(paths, sensing: SensingSpec = DEFAULT_SENSING) -> list[ScenarioSpec]:
    """The scenario files of ``wbjax sil --scenario-file`` loaded and checked at the edge:
    valid files (``wbjax.scenario_file.load``), drivable by the vehicle path
    (:func:`check_scenario_file`), unique names (each names its output folder), and a run
    length the sensor processes of ``sensing`` allow.

    Raises:
        ScenarioFileError: naming the file and the key.
    """
    specs = scenario_file.load_files(paths)
    for spec in specs:
        check_scenario_file(spec)
        try:
            sensing.check_run(spec.steps, spec.dt)
        except ValueError as e:
            raise ScenarioFileError(f"{spec.path}: steps: {e}") from None
    return specs


def run_and_report(
    *,
    scenario: int | None,
    runs: int,
    seed: int = 0,
    method: str = "WB-CVaR-CBF",
    eps: float = 0.05,
    out: str | Path = Path("out/sil"),
    transport: str = "process",
    interface: str | None = None,
    channel: str | None = None,
    port: int | None = None,
    logs: bool = False,
    jax_samples: bool = False,
    steer_rate: float | None = None,
    mcap: str | Path | None = None,
    progress: bool = True,
    force: bool = False,
    sensing: SensingSpec = DEFAULT_SENSING,
    scenario_files: tuple[str, ...] = (),
) -> int:
    """``wbjax sil``: ``out/sil_summary.json`` first (the configuration, ``complete: false``),
    the JAX reference, :func:`run_sil`, then ``out/sil_summary.json`` with the figures
    (``complete: true``) and a line of agreement printed; returns the exit status (0, or 1
    when a run could not complete). ``out`` must be empty or missing unless ``force``. With
    ``mcap`` (a directory; needs ``wbjax[ros2]``) each run's cycles also go there as MCAP.

    With ``scenario_files`` (``scenario`` None) each file's scenario runs in turn
    (:func:`jax_reference_file`) into ``out/NAME/`` (``sil.csv``, ``sil_vehicle.toml``, the
    logs; MCAP into ``mcap/NAME/``), one agreement line each, prefixed by the name, and
    ``out/sil_summary.json`` holds one summary per file under ``scenarios``.

    Raises:
        ConfigError: ``out`` holds files and not ``force``.
        ScenarioFileError: a file does not load or cannot be driven (:func:`load_scenario_files`).
    """
    if (scenario is None) == (not scenario_files):
        raise ValueError("give one of scenario and scenario_files")
    specs = load_scenario_files(scenario_files, sensing) if scenario_files else []
    config = dict(scenario=scenario, runs=runs, seed=seed, method=method, eps=eps,
                  transport=transport, interface=interface, channel=channel, port=port,
                  logs=logs, jax_samples=jax_samples, steer_rate=steer_rate,
                  mcap=None if mcap is None else str(mcap),
                  sensing=sensing.to_json())  # fmt: skip
    if scenario_files:
        config["scenario_files"] = [str(p) for p in scenario_files]
    check_out(out, config, force=force)
    outputs.start(out, "sil_summary.json", {"config": config, "complete": False}, force=force)
    kw = dict(transport=transport, interface=interface, channel=channel, port=port, logs=logs,
              jax_samples=jax_samples, progress=progress)  # fmt: skip
    common = dict(
        method=method,
        seed=seed,
        transport=transport,
        interface="virtual" if transport == "inprocess" else interface or "udp_multicast",
        jax_samples=bool(jax_samples),
        steer_rate=steer_rate,
        sensing=sensing.to_json(),
    )
    if specs:
        return _run_files(specs, runs, seed, method, eps, steer_rate, sensing, Path(out),
                          None if mcap is None else Path(mcap), config, common, kw)  # fmt: skip
    t0 = time.perf_counter()
    print(f"JAX reference: scenario {scenario}, {runs} runs, {method}, {sensing.describe()} ...")
    ref = jax_reference(scenario, runs, seed, method, eps, steer_rate, sensing)
    t_jax = time.perf_counter() - t0
    try:
        rows = run_sil(ref, out, mcap_dir=mcap, **kw)
    except (RuntimeError, ValueError, OSError) as e:
        print(f"wbjax sil: {e}", file=sys.stderr)
        return 1
    s = summary(
        rows,
        scenario=scenario,
        **common,
        jax_seconds=t_jax,
        sil_seconds=time.perf_counter() - t0 - t_jax,
    )
    outputs.atomic_write_json(Path(out, "sil_summary.json"), {**s, "config": config,
                                                              "complete": True})  # fmt: skip
    print(_agreement_line(s, Path(out, "sil.csv")))
    return 0


def _agreement_line(s: dict, csv_path: Path) -> str:
    return (
        f"verdict agreement SIL vs JAX: {s['agree']}/{s['runs']} ({100 * s['agreement']:.1f}%); "
        f"success SIL {100 * s['success_rate']:.1f}%, JAX {100 * s['jax_success_rate']:.1f}%; "
        f"|min distance SIL - JAX| mean {s['min_distance_abs_diff_mean_m']:.3f} m, max "
        f"{s['min_distance_abs_diff_max_m']:.3f} m; wrote {csv_path}"
    )


def _run_files(specs, runs, seed, method, eps, steer_rate, sensing, out: Path, mcap, config,
               common, kw) -> int:  # fmt: skip
    """The scenario files of :func:`run_and_report`, one after the other."""
    done = []
    for spec in specs:
        t0 = time.perf_counter()
        print(
            f"JAX reference: {spec.name} ({spec.path}, K = {spec.n_obstacles}), {runs} runs, "
            f"{method}, {sensing.describe()} ..."
        )
        ref = jax_reference_file(spec, runs, seed, method, eps, steer_rate, sensing)
        t_jax = time.perf_counter() - t0
        try:
            mcap_dir = None if mcap is None else mcap / spec.name
            rows = run_sil(ref, out / spec.name, mcap_dir=mcap_dir, **kw)
        except (RuntimeError, ValueError, OSError) as e:
            print(f"wbjax sil: {spec.name}: {e}", file=sys.stderr)
            return 1
        s = summary(
            rows,
            scenario=spec.name,
            scenario_file=str(spec.path),
            obstacles=spec.n_obstacles,
            **common,
            jax_seconds=t_jax,
            sil_seconds=time.perf_counter() - t0 - t_jax,
        )
        done.append(s)
        complete = len(done) == len(specs)
        outputs.atomic_write_json(out / "sil_summary.json", {"scenarios": done, "config": config,
                                                             "complete": complete})  # fmt: skip
        print(f"{spec.name}: " + _agreement_line(s, out / spec.name / "sil.csv"))
    return 0
