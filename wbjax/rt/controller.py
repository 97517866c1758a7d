"""The vehicle path's control step: messages in, one :class:`Command` out (numpy/OSQP, no JAX).

Transport-agnostic: ``Controller(config).step(StepInputs(time, detections, gnss, feedback))``.
The CAN loop (``wbjax.rt.loop``), a simulator or a ROS 2 node (a timer callback that collects the
messages its subscriptions received since the last tick, calls ``step`` and publishes the command)
are thin callers. Per step, in order:

0. **Clock.** A step whose time is not finite, earlier than the previous step's (the clock
   went back), or that brings a message stamped more than ``future_tolerance`` ahead of it, is
   a **clock fault**: the stop command (status ``"stop:clock:<non_finite|backwards|
   future_stamp>"``), every stored message, the track and the plan dropped (the future-stamped
   messages, and all of a non-finite step's, rejected and counted). The stop is held until time
   is sane again (the next step later than this one) and fresh messages have arrived: nothing
   from before the fault counts.
1. **Edge checks.** Every message goes through ``messages.reject_reason``; rejected ones are
   dropped and counted by reason. The newest valid detection per object (``object_id``; 0 for
   messages without one) and sensor, GNSS fix and feedback are kept. **Objects**: one
   :class:`ObjectState` per id; one whose newest detection is older than ``track_max_age`` is
   dropped (default ``max_age + track_timeout``: nothing of it could be used again), and a
   detection of a new id when ``max_tracks`` objects are kept is rejected
   (``Detection.track_cap``, ``StepRecord.tracks_refused``). Steps 2-4 run on each object
   with the same code; an object is *seen* when one of its sensors is present.
2. **Freshness.** A message is fresh when ``0 <= t - stamp <= max_age`` (a stamp up to
   ``future_tolerance`` ahead counts as now); a sensor is present when its newest detection is
   fresh; the fusion weights are renormalised over the present ones (``mask`` of
   ``rt.fusion``). No fresh fix, feedback or heading, or no object seen at all: a
   **cautious stop** (``a = -stop_decel``, steering held, ``brake=True``, status
   ``"stop:<why>"``).
3. **Fusion.** ``WB-CVaR-CBF`` and ``WB-CBF``: the W2 barycenter ``N(m, S)``; ``CBF``: the plain
   mean of the present readings (the paper's baseline). ``WB-CVaR-CBF-lc`` (latency
   compensation) first moves each detection of age ``a = t - stamp`` to now with the track's
   velocity, ``z + a v``, and inflates its covariance by ``a^2 P_vv + q a^3/3 I``, the track's
   prior at ``t`` (no track: ``v = 0``, ``P_vv = v0_std^2 I``; ``wbjax.rt.tracker.compensate``,
   the batch path's ``wbjax.tracker.compensate``). Transports that stamp on receipt (the CAN
   loop) learn a detection's generation time from ``sensor_latency``, the known latency of each
   sensor's pipeline, subtracted from the stamp.
4. **Track.** Constant-velocity Kalman filter on the barycenter (all methods, so they share the
   obstacle velocity): state ``(p, v)``, ``F = [[I, dt I], [0, I]]``,
   ``Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]`` with ``q = accel_std^2``, measurement
   ``z = m`` with noise ``S``; started at ``(m, 0)`` with ``P = diag(S, v0_std^2 I)``; restarted
   after ``track_timeout`` without a measurement.
5. **Nominal.** ``rt.mpc.MPC`` from ``(gps, heading, speed)`` on the straight lane
   ``y = y_ref`` at ``v_ref`` or, with ``reference`` (a curved road's, time-parameterised),
   on its window for the plan's time (``rt.mpc.timed_window``: MPC step ``j = round((t - t0)
   / mpc.dt)``, entries ``j .. j + H - 1``, the batch path's slice; the measured heading moved
   by a multiple of 2 pi onto the reference's unwrapped branch, :meth:`Controller.
   on_reference_branch`),
   warm-started, ``u_prev`` the last command. It replans when the
   plan is ``mpc.dt`` old (or there is none); in between ``u_nom`` is the plan's current entry
   ``U[floor((t - t_plan) / mpc.dt)]``, so at 20 Hz with the MPC's 0.1 s grid every other step
   solves and the plan's first input is held for two steps (as the batch path). A warm replan
   runs at most ``mpc_warm_iterations`` iterations (2 of this path's projected Gauss-Newton /
   Newton solver; the batch path's DDP runs 4, a different iteration); a cold one
   (first plan, after a stop) runs to the tolerance or ``mpc.iterations``.
   **Planning ahead** (``mpc_plan_ahead``, on by default): a warm replan is begun in the step
   before it, after that step's filter, so that its two iterations fall into two steps. With
   ``p`` the step period and ``t_r = plan_time + mpc.dt`` the replan time, a step at ``t`` with
   ``t + p >= t_r`` poses the replan from the **predicted state**
   ``x(t_r) = bicycle_step((gps, heading, speed)(t), u_cmd(t), t_r - t)`` (its measured state,
   driven by the command it sends, which the actuators hold until ``t_r``) and
   ``u_prev = u_cmd(t)``, and runs the first iteration; the step at ``t_r`` (within ``p / 2``,
   with that ``u_prev``) runs the rest. The plan is exactly the one-step solve from
   ``x(t_r)`` (tested), i.e. planned from the fix 50 ms older, predicted forward, instead of
   the fix at ``t_r``; a stop, a missed step or another time discards it (then the step solves
   as without planning ahead).
6. **Rows.** ``WB-CVaR-CBF``: I AV samples ``gps + sigma_gps z`` and J obstacle samples
   ``m + chol(S) z`` from ``Generator(PCG64([seed, k]))`` (k the step number: a step's draws do not
   depend on the history, so a log replays step by step; ``Controller(normals=...)`` replaces
   them, e.g. by the batch path's ``step_noise``), every pair one row of ``rt.cbf``;
   the one-row methods use (gps, m). ``tan(delta)`` is linearised at the nominal steering.
   Several seen objects: J samples each (drawn after the AV's, in ascending id order), their
   rows one block each, each with its own barrier margin ``object_clearance[id]`` (default
   ``barrier.clearance`` for all).
7. **Filter.** ``rt.cvar_qp`` (cutting planes, warm-started; OSQP fallback) at risk ``eps``,
   one CVaR constraint per seen object (A (K, N, 2); one object: the (N, 2) call); if
   infeasible, the least-violation command (status ``"infeasible"``, ``feasible=False``).
   **Actuator feedback** (``steer_rate``, rad/s at the road wheels; None: off, the default):
   the filter's box for the steering is the interval the actuator can reach in one
   ``control_period`` from the **measured** angle ``delta_m`` (the feedback's ``steering``),
   ``[max(delta_min, d - r p), min(delta_max, d + r p)]`` with ``d = clip(delta_m, delta_min,
   delta_max)``, so the filter's guarantee is computed for an input the car can get; and the
   MPC's previous input is ``(a_prev, delta_m)``.

Everything a step computed is in ``controller.last`` (:class:`StepRecord`); the state carried
between steps is ``controller.state`` (:class:`ControllerState`), both plain data for the log.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from wbjax.methods import COMPENSATED_METHODS, VEHICLE_METHODS
from wbjax.rt import cbf, fusion
from wbjax.rt import messages as msgs
from wbjax.rt.cvar_qp import CvarCuts, QPSolution, cvar, solve
from wbjax.rt.dynamics import DEFAULT_PARAMS, BicycleParams, input_box
from wbjax.rt.messages import Command, Detection, GnssFix, VehicleFeedback
from wbjax.rt.mpc import (
    MPC,
    MPCConfig,
    MPCProgress,
    MPCWeights,
    Reference,
    TimedReference,
    predict,
    straight_lane,
    timed_window,
)
from wbjax.rt.tracker import Track, compensate, track_prior, track_update

__all__ = [
    "DEFAULT_CONFIG",
    "ControllerConfig",
    "ControllerState",
    "Controller",
    "StepInputs",
    "StepRecord",
    "Track",
    "config_from_dict",
    "config_to_dict",
    "track_update",
]

_CVAR_METHODS = ("WB-CVaR-CBF", *COMPENSATED_METHODS)
_COMPENSATED = COMPENSATED_METHODS
_EYE2 = ((1.0, 0.0), (0.0, 1.0))  # the covariance slot of an absent sensor (masked out)
MAX_TRACKS = 1024
"""The largest ``max_tracks`` a config may ask for."""


class ControllerConfig(NamedTuple):
    """Everything that fixes the controller's behaviour (logged in the header of a run).

    Attributes:
      method: one of ``wbjax.methods.VEHICLE_METHODS`` (the paper's three filters and
        ``WB-CVaR-CBF-lc``).
      eps: CVaR risk level in (0, 1).
      n_av, n_obs: I and J samples (N = I J rows).
      weights: fusion weights of (lidar, camera, v2x), positive.
      max_age: a detection older than this (s) is stale.
      sensor_latency: (lidar, camera, v2x) known latency of each sensor's pipeline, s,
        subtracted from its detections' stamps (for transports that stamp on receipt; 0: the
        stamp is the measurement time).
      gnss_max_age, feedback_max_age: the same for the fix and the odometry, s.
      future_tolerance: stamps up to this far ahead of the step's time are accepted, s.
      sigma_gps: per-axis GNSS std (m) when a fix does not carry one.
      v_ref, y_ref: the lane's speed (m/s) and lateral position (m); heading east (the
        reference without ``reference``).
      stop_decel: deceleration of the cautious stop, m/s^2 (> 0).
      accel_std, v0_std, track_timeout: tracker's white-acceleration std (m/s^2), initial speed
        std (m/s) and restart timeout (s).
      track_max_age: an object (its stored detections and track) not refreshed by a detection
        for this long (s) is dropped; None (the default): ``max_age + track_timeout``, after
        which nothing of it could be used again (its detections are stale and its track would
        be restarted), so dropping it changes no command.
      max_tracks: the most objects (ids) kept at once; a detection of a new id beyond it is
        rejected and counted (``Detection.track_cap``), so that a flood of ids cannot grow the
        state.
      seed: seed of the sample draws.
      mpc_warm_iterations: iteration cap of a warm MPC replan (2; the batch path's DDP runs 4,
        a different iteration); 0: no cap below ``mpc.iterations``.
      mpc_plan_ahead: begin each warm replan one step early, from the predicted state (step 5
        of the module docstring), so that no single step carries the whole solve.
      steer_rate: the steering actuator's rate limit at the road wheels, rad/s (step 7); None
        (the default): not modelled, the measured angle unused.
      control_period: the period the steering box of ``steer_rate`` spans, s (the loop sets it
        to ``1 / rate_hz``).
      barrier, vehicle, mpc, mpc_weights: ``rt.cbf.BarrierParams``, ``rt.dynamics.BicycleParams``,
        ``rt.mpc.MPCConfig``, ``rt.mpc.MPCWeights``.
      reference: a time-parameterised reference (``rt.mpc.TimedReference`` on the MPC's grid
        ``mpc.dt``, entry j the target at ``t0 + (j + 1) mpc.dt`` on the controller's clock;
        e.g. a curved road's, ``wbjax.road.reference_arrays``); a replan at time t tracks its
        window ``rt.mpc.timed_window(reference, t, mpc.dt, mpc.horizon)``, as the batch path
        slices ``Scenario.reference``. None (the default): the straight lane of ``v_ref``,
        ``y_ref`` (``rt.mpc.straight_lane``).
      object_clearance: per-object barrier margins ``{object_id: D_i}`` (m, ``D_i = R_v +
        R_o,i + d_s``, as the batch path's per-obstacle clearance): object i's CVaR constraint
        uses ``barrier`` with ``clearance = D_i``. The controller cannot measure an object's
        size (a ``Detection`` carries a position and a covariance only), so the map is
        configuration: ``wbjax sil`` fills it from the scenario file's radii. Objects not in
        the map, and every object when None (the default), use ``barrier.clearance``. In TOML,
        a table with the ids as keys (``[controller.object_clearance]``, ``0 = 2.8``).
    """

    method: str = "WB-CVaR-CBF"
    eps: float = 0.05
    n_av: int = 10
    n_obs: int = 10
    weights: tuple[float, float, float] = (0.4, 0.4, 0.2)
    max_age: float = 0.25
    sensor_latency: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gnss_max_age: float = 0.5
    feedback_max_age: float = 0.25
    future_tolerance: float = 0.05
    sigma_gps: float = 0.5
    v_ref: float = 8.0
    y_ref: float = 0.0
    stop_decel: float = 3.0
    accel_std: float = 1.0
    v0_std: float = 5.0
    track_timeout: float = 1.0
    track_max_age: float | None = None
    max_tracks: int = 16
    seed: int = 0
    mpc_warm_iterations: int = 2
    mpc_plan_ahead: bool = True
    steer_rate: float | None = None
    control_period: float = 0.05
    barrier: cbf.BarrierParams = cbf.BarrierParams()
    vehicle: BicycleParams = DEFAULT_PARAMS
    mpc: MPCConfig = MPCConfig()
    mpc_weights: MPCWeights = MPCWeights()
    reference: TimedReference | None = None
    object_clearance: dict[int, float] | None = None


DEFAULT_CONFIG = ControllerConfig()

_NESTED = {
    "barrier": cbf.BarrierParams,
    "vehicle": BicycleParams,
    "mpc": MPCConfig,
    "mpc_weights": MPCWeights,
}


def config_to_dict(config: ControllerConfig) -> dict[str, Any]:
    """Plain dict (JSON/TOML-ready) of a config, nested tuples as tables (``reference``: its
    arrays as lists; ``object_clearance``: the ids as string keys)."""
    out = {}
    for k, v in config._asdict().items():
        if k == "reference" and v is not None:
            v = {f: list(map(float, x)) for f, x in zip("x y psi v".split(), v[:4], strict=True)}
            v["t0"] = float(config.reference.t0)
        elif k == "object_clearance" and v is not None:
            v = {str(i): float(d) for i, d in v.items()}
        out[k] = v._asdict() if k in _NESTED else (list(v) if isinstance(v, tuple) else v)
    return out


def _reference_from(table: Any, where: str, horizon: int) -> TimedReference:
    """``[controller.reference]``: x, y, psi, v (equal lengths >= the horizon, finite), t0."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {table!r}")
    unknown = sorted(set(table) - set(TimedReference._fields))
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key (known: x, y, psi, v, t0)")
    arrays = []
    for key in ("x", "y", "psi", "v"):
        x = table.get(key)
        ok = isinstance(x, (list, tuple)) and all(
            isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in x
        )
        if not ok:
            raise ValueError(f"{where}.{key}: expected a list of finite numbers, got {x!r}")
        arrays.append(tuple(float(e) for e in x))
    n = len(arrays[0])
    if any(len(a) != n for a in arrays) or n < horizon:
        raise ValueError(
            f"{where}: x, y, psi, v must have one length >= mpc.horizon ({horizon}); got "
            f"{[len(a) for a in arrays]}"
        )
    t0 = _coerce(where, "t0", table.get("t0", 0.0), 0.0)
    if not math.isfinite(t0):
        raise ValueError(f"{where}.t0: must be finite, got {t0!r}")
    return TimedReference(*arrays, t0=t0)


def _clearance_from(table: Any, where: str) -> dict[int, float]:
    """``[controller.object_clearance]``: ``{object_id: D}``, ids integers >= 0, D > 0."""
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table {{object_id = margin}}, got {table!r}")
    out = {}
    for key, d in table.items():
        try:
            i = int(key)
        except (TypeError, ValueError):
            i = -1
        if i < 0 or str(i) != str(key).strip():
            raise ValueError(f"{where}.{key}: an object id must be an integer >= 0")
        ok = isinstance(d, (int, float)) and not isinstance(d, bool) and math.isfinite(d) and d > 0
        if not ok:
            raise ValueError(f"{where}.{key}: the margin must be a finite number > 0, got {d!r}")
        out[i] = float(d)
    return out


def _coerce(where: str, key: str, value: Any, default: Any) -> Any:
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif default is None:  # an optional number (steer_rate)
        ok = value is None or (isinstance(value, (int, float)) and not isinstance(value, bool))
        value = float(value) if ok and value is not None else value
    elif isinstance(default, tuple):
        ok = isinstance(value, (list, tuple)) and len(value) == len(default)
        if ok:
            value = tuple(
                _coerce(where, f"{key}[{i}]", x, d)
                for i, (x, d) in enumerate(zip(value, default, strict=True))
            )
    else:
        ok = True
    if not ok:
        raise ValueError(
            f"{where}.{key}: expected {'a number' if default is None else type(default).__name__}"
            + (f" of length {len(default)}" if isinstance(default, tuple) else "")
            + f", got {value!r}"
        )
    return value


def _from_table(cls, table: dict[str, Any], where: str):
    if not isinstance(table, dict):
        raise ValueError(f"{where}: expected a table, got {table!r}")
    defaults = cls()
    unknown = sorted(set(table) - set(cls._fields))
    if unknown:
        raise ValueError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(cls._fields)})")
    kw = {}
    for k, v in table.items():
        if k in _NESTED and cls is ControllerConfig:
            kw[k] = _from_table(_NESTED[k], v, f"{where}.{k}")
        elif cls is ControllerConfig and k in ("reference", "object_clearance"):
            kw[k] = v  # checked by config_from_dict (the reference needs mpc.horizon)
        else:
            kw[k] = _coerce(where, k, v, getattr(defaults, k))
    return cls(**kw)


def config_from_dict(table: dict[str, Any], where: str = "controller") -> ControllerConfig:
    """Build and check a :class:`ControllerConfig`; errors name the offending key."""
    c = _from_table(ControllerConfig, table, where)
    if c.reference is not None:
        c = c._replace(reference=_reference_from(c.reference, f"{where}.reference", c.mpc.horizon))
    if c.object_clearance is not None:
        c = c._replace(
            object_clearance=_clearance_from(c.object_clearance, f"{where}.object_clearance")
        )
    checks = [
        ("method", c.method in VEHICLE_METHODS, f"one of {VEHICLE_METHODS}"),
        ("eps", 0.0 < c.eps < 1.0, "in (0, 1)"),
        ("n_av", c.n_av >= 1, ">= 1"),
        ("n_obs", c.n_obs >= 1, ">= 1"),
        ("weights", all(w > 0 for w in c.weights), "positive"),
        (
            "sensor_latency",
            all(0 <= x < float("inf") for x in c.sensor_latency),
            "finite and >= 0",
        ),
        ("stop_decel", 0.0 < c.stop_decel <= -c.vehicle.a_min, "in (0, -vehicle.a_min]"),
        ("sigma_gps", c.sigma_gps > 0, "> 0"),
    ]
    for key in (
        "max_age",
        "gnss_max_age",
        "feedback_max_age",
        "track_timeout",
        "accel_std",
        "v0_std",
    ):
        checks.append((key, getattr(c, key) > 0, "> 0"))
    checks.append(("future_tolerance", c.future_tolerance >= 0, ">= 0"))
    checks.append(("control_period", c.control_period > 0, "> 0"))
    rate_ok = c.steer_rate is None or (math.isfinite(c.steer_rate) and c.steer_rate > 0)
    checks.append(("steer_rate", rate_ok, "finite and > 0 (or absent)"))
    checks.append(("mpc_warm_iterations", c.mpc_warm_iterations >= 0, ">= 0"))
    checks.append(("max_tracks", 1 <= c.max_tracks <= MAX_TRACKS, f"in [1, {MAX_TRACKS}]"))
    age_ok = c.track_max_age is None or (math.isfinite(c.track_max_age) and c.track_max_age > 0)
    checks.append(("track_max_age", age_ok, "finite and > 0 (or absent)"))
    for key in ("eps", "max_age", "gnss_max_age", "feedback_max_age", "future_tolerance"):
        if not math.isfinite(getattr(c, key)):
            raise ValueError(f"{where}.{key}: must be finite, got {getattr(c, key)!r}")
    for key, ok, what in checks:
        if not ok:
            raise ValueError(f"{where}.{key}: must be {what}, got {getattr(c, key)!r}")
    return c


class StepInputs(NamedTuple):
    """What arrived since the last step, and the time now (s, the controller's clock)."""

    time: float
    detections: tuple[Detection, ...] = ()
    gnss: GnssFix | None = None
    feedback: VehicleFeedback | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "time": self.time,
            "detections": [msgs.message_to_dict(d) for d in self.detections],
            "gnss": None if self.gnss is None else msgs.message_to_dict(self.gnss),
            "feedback": None if self.feedback is None else msgs.message_to_dict(self.feedback),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StepInputs:
        return cls(
            time=float(d["time"]),
            detections=tuple(msgs.message_from_dict(x) for x in d["detections"]),
            gnss=None if d["gnss"] is None else msgs.message_from_dict(d["gnss"]),
            feedback=None if d["feedback"] is None else msgs.message_from_dict(d["feedback"]),
        )


class PlanAhead(NamedTuple):
    """A warm replan begun one step early (step 5): for the step at ``time`` (within
    ``tolerance``), from the predicted state, with the input ``u_prev``; its first iteration
    done."""

    time: float
    tolerance: float
    u_prev: tuple[float, float]
    progress: MPCProgress


class ObjectState(NamedTuple):
    """One obstacle (one ``object_id``): its newest valid detection per sensor and its track."""

    detections: dict[str, Detection]
    track: Track | None = None

    @property
    def last_seen(self) -> float:
        """The stamp of its newest detection (what "refreshed" means for ``track_max_age``)."""
        return max(d.stamp for d in self.detections.values())


class ControllerState(NamedTuple):
    """What a step carries to the next (besides the MPC's and the filter's warm starts).

    ``objects`` maps each live ``object_id`` to its :class:`ObjectState`; ``detections`` and
    ``track`` are object 0's (the single obstacle of messages without an id)."""

    k: int
    objects: dict[int, ObjectState]
    gnss: GnssFix | None
    feedback: VehicleFeedback | None
    u_prev: tuple[float, float]
    rejected: dict[str, int]
    plan: np.ndarray | None = None
    plan_time: float = -np.inf

    @property
    def detections(self) -> dict[str, Detection]:
        o = self.objects.get(0)
        return {} if o is None else o.detections

    @property
    def track(self) -> Track | None:
        o = self.objects.get(0)
        return None if o is None else o.track


class ObjectRecord(NamedTuple):
    """One seen object of a step (for the log): its id, sensors present, the method's fused
    Gaussian, the tracker's velocity and its CVaR at ``u_safe`` (None for a stop)."""

    object_id: int
    present: tuple[bool, bool, bool]
    fused_mean: np.ndarray
    fused_cov: np.ndarray
    obstacle_velocity: np.ndarray
    cvar: float | None = None


class StepRecord(NamedTuple):
    """Everything one step computed (for the log). Arrays are numpy; None where skipped.

    ``present`` is the sensors present for any object; ``fused_mean``, ``fused_cov``,
    ``obstacle_velocity`` and ``obstacle_samples`` are the lowest seen id's (the one obstacle
    of before); ``objects`` has every seen object; ``tracks_refused`` the detections of new ids
    rejected at the ``max_tracks`` cap in this step."""

    k: int
    time: float
    present: tuple[bool, bool, bool]
    fused_mean: np.ndarray | None
    fused_cov: np.ndarray | None
    obstacle_velocity: np.ndarray | None
    av_samples: np.ndarray | None
    obstacle_samples: np.ndarray | None
    u_nom: np.ndarray | None
    u_safe: np.ndarray
    feasible: bool
    status: str
    qp: QPSolution | None
    mpc_iters: int
    mpc_planned_ahead: bool
    timings_ms: dict[str, float]
    command: Command
    steer_box: tuple[float, float] | None = None
    objects: tuple[ObjectRecord, ...] = ()
    tracks_refused: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as lists)."""

        def conv(v):
            if isinstance(v, np.ndarray):
                return v.tolist()
            return v

        skip = ("qp", "command", "objects")
        d = {k: conv(v) for k, v in self._asdict().items() if k not in skip}
        d["present"] = list(self.present)
        d["objects"] = [
            {k: conv(v) for k, v in o._asdict().items()} | {"present": list(o.present)}
            for o in self.objects
        ]
        d["qp"] = (
            None
            if self.qp is None
            else {
                "cvar": self.qp.cvar,
                "gamma": self.qp.gamma,
                "iters": self.qp.iters,
                "status": self.qp.status,
                "converged": self.qp.converged,
            }
        )
        d["command"] = msgs.message_to_dict(self.command)
        return d


class Controller:
    """One control step per :meth:`step`; see the module docstring.

    Args:
      config: the settings.
      limits: the edge checks' bounds.
      normals: optional ``normals(k) -> (z_av (n_av, 2), z_obs (n_obs, 2))``, the standard
        normals of step k's samples in place of the step's own generator (a simulator that
        replays the batch path's noise; the parity tests). ``None`` on the vehicle.
    """

    def __init__(
        self,
        config: ControllerConfig = DEFAULT_CONFIG,
        limits=msgs.LIMITS,
        *,
        normals: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
    ) -> None:
        self.config = config_from_dict(config_to_dict(config))  # the same checks as a file
        self.limits = limits
        self.u_min, self.u_max = input_box(config.vehicle)
        self.mpc = MPC(config.mpc_weights, config.vehicle, config.mpc)
        self.filter = CvarCuts(self.u_min, self.u_max)
        self.reference = straight_lane(config.v_ref, config.y_ref, config.mpc.horizon)
        ref = self.config.reference
        self.timed = None
        if ref is not None:  # as arrays, sliced per replan
            self.timed = TimedReference(*(np.asarray(r, float) for r in ref[:4]), ref.t0)
        clear = self.config.object_clearance or {}
        self.barriers = {i: self.config.barrier._replace(clearance=d) for i, d in clear.items()}
        w = np.asarray(config.weights, float)
        self.weights = w / w.sum()
        self.normals = normals
        self._lag = dict(zip(msgs.SENSORS, self.config.sensor_latency, strict=True))  # (s)
        self.state = ControllerState(0, {}, None, None, (0.0, 0.0), {})
        self.track_max_age = (
            config.max_age + config.track_timeout
            if config.track_max_age is None
            else config.track_max_age
        )
        self.ahead: PlanAhead | None = None  # the replan begun a step early (with the MPC's state)
        self._last_time: float | None = None
        self.used_ahead = False  # this step's plan was begun a step early
        self.last: StepRecord | None = None
        self._t_prev: float | None = None  # the last sane step time (step 0)
        self._not_before = -math.inf  # after a clock fault: messages stamped earlier are stale
        self.clock_faults = 0

    # ------------------------------------------------------------------ stages

    def _absorb(self, inputs: StepInputs) -> tuple[ControllerState, int]:
        """Step 1: keep the newest valid message of each kind (detections: per object and
        sensor); count the rejected. Objects not refreshed for ``track_max_age`` are dropped
        first; a detection of a new id when ``max_tracks`` objects are kept is rejected
        (``Detection.track_cap``). Returns the state and the number of those refused."""
        s, t = self.state, float(inputs.time)
        gnss, fb = s.gnss, s.feedback
        objects = {i: o for i, o in s.objects.items() if not t - o.last_seen > self.track_max_age}
        rejected = dict(s.rejected)
        refused = 0

        def ok(m) -> bool:
            reason = msgs.reject_reason(m, self.limits)
            if reason is None and m.stamp > t + self.config.future_tolerance:
                reason = "future_stamp"
            if reason is None and m.stamp < self._not_before:
                reason = "before_clock_fault"
            if reason is not None:
                key = f"{type(m).__name__}.{reason}"
                rejected[key] = rejected.get(key, 0) + 1
            return reason is None

        lag = self._lag
        touched: dict[int, dict[str, Detection]] = {}  # this step's copies of the objects' dicts
        for d in inputs.detections:
            if not ok(d):
                continue
            if lag.get(d.sensor, 0.0) != 0.0:  # stamped on receipt: back to the measurement time
                d = Detection(
                    d.sensor, d.stamp - lag[d.sensor], d.position, d.covariance, d.object_id
                )
            dets = touched.get(d.object_id)
            if dets is None:
                o = objects.get(d.object_id)
                if o is None:
                    if len(objects) >= self.config.max_tracks:
                        key = "Detection.track_cap"
                        rejected[key] = rejected.get(key, 0) + 1
                        refused += 1
                        continue
                    o = ObjectState({})
                objects[d.object_id] = o
                dets = touched[d.object_id] = dict(o.detections)
            if d.sensor not in dets or d.stamp >= dets[d.sensor].stamp:
                dets[d.sensor] = d
        for i, dets in touched.items():
            objects[i] = objects[i]._replace(detections=dets)
        if inputs.gnss is not None and ok(inputs.gnss):
            if gnss is None or inputs.gnss.stamp >= gnss.stamp:
                gnss = inputs.gnss
        if inputs.feedback is not None and ok(inputs.feedback):
            if fb is None or inputs.feedback.stamp >= fb.stamp:
                fb = inputs.feedback
        s = s._replace(objects=objects, gnss=gnss, feedback=fb, rejected=rejected)
        return s, refused

    def _fresh(self, stamp: float, t: float, max_age: float) -> bool:
        """Step 2: ``0 <= t - stamp <= max_age``, a stamp up to ``future_tolerance`` ahead
        counting as now."""
        return -self.config.future_tolerance <= t - stamp <= max_age

    def _present(self, obj: ObjectState, t: float) -> tuple[bool, bool, bool]:
        """Step 2: which sensors have a fresh detection of ``obj`` (at most ``max_age`` old)."""
        dets, max_age = obj.detections, self.config.max_age
        return tuple(
            [name in dets and self._fresh(dets[name].stamp, t, max_age) for name in msgs.SENSORS]
        )

    def _clock_fault(self, inputs: StepInputs, t: float) -> str | None:
        """Step 0: ``"non_finite"``, ``"backwards"``, ``"future_stamp"`` or None."""
        if not math.isfinite(t):
            return "non_finite"
        if self._t_prev is not None and t < self._t_prev:
            return "backwards"
        limit = t + self.config.future_tolerance
        for m in (*inputs.detections, inputs.gnss, inputs.feedback):
            if m is not None and math.isfinite(m.stamp) and m.stamp > limit:
                if msgs.reject_reason(m, self.limits) is None:
                    return "future_stamp"
        return None

    def _fault_step(self, inputs: StepInputs, t: float, fault: str, t0: float) -> Command:
        """Step 0: the stop, everything stored dropped, this step's messages rejected."""
        s = self.state
        rejected = dict(s.rejected)
        limit = t + self.config.future_tolerance
        for m in (*inputs.detections, inputs.gnss, inputs.feedback):
            if m is None:
                continue
            ahead = math.isfinite(t) and math.isfinite(m.stamp) and m.stamp > limit
            key = f"{type(m).__name__}.{'future_stamp' if ahead else 'clock_fault'}"
            rejected[key] = rejected.get(key, 0) + 1
        self.clock_faults += 1
        if math.isfinite(t):
            self._t_prev = t  # the time base from now on
        if self._t_prev is not None:
            self._not_before = self._t_prev
        self.mpc.reset()
        self.ahead = None
        self._last_time = None
        cmd = self._stop(f"clock:{fault}")
        cmd = Command(t, cmd.accel, cmd.steer, cmd.brake, cmd.enable, cmd.feasible, cmd.status)
        self.state = ControllerState(s.k + 1, {}, None, None, s.u_prev, rejected)
        self.last = StepRecord(
            k=s.k,
            time=t,
            present=(False, False, False),
            fused_mean=None,
            fused_cov=None,
            obstacle_velocity=None,
            av_samples=None,
            obstacle_samples=None,
            u_nom=None,
            u_safe=np.array([cmd.accel, cmd.steer]),
            feasible=True,
            status=cmd.status,
            qp=None,
            mpc_iters=0,
            mpc_planned_ahead=False,
            timings_ms={"step_ms": 1e3 * (time.perf_counter() - t0)},
            command=cmd,
        )
        return cmd

    def steer_box(self, measured: float) -> tuple[np.ndarray, np.ndarray]:
        """Step 7: the box with the steering interval reachable in one ``control_period`` at
        ``steer_rate`` from the ``measured`` road-wheel angle."""
        c = self.config
        lo, hi = self.u_min.copy(), self.u_max.copy()
        d = min(max(float(measured), lo[1]), hi[1])
        step = c.steer_rate * c.control_period
        lo[1], hi[1] = max(lo[1], d - step), min(hi[1], d + step)
        return lo, hi

    def _fuse(
        self, obj: ObjectState, present, t: float, track: Track | None
    ) -> tuple[fusion.Gaussian, fusion.Gaussian]:
        """Step 3 for one object: (barycenter, the method's obstacle Gaussian)."""
        c = self.config
        dets = [
            obj.detections[n] if on else None for n, on in zip(msgs.SENSORS, present, strict=True)
        ]
        means = np.array([(0.0, 0.0) if d is None else d.position for d in dets])
        covs = np.array([_EYE2 if d is None else d.covariance for d in dets])
        mask = np.asarray(present)
        if c.method in _COMPENSATED:
            age = np.array([0.0 if d is None else t - d.stamp for d in dets])
            v, Pvv = track_prior(track, t, c.accel_std, c.v0_std)
            means, covs = compensate(means, covs, age, v, Pvv, c.accel_std)
        wb = fusion.barycenter(means, covs, self.weights, mask)
        if self.config.method == "CBF":
            return wb, fusion.mean_fusion(means, covs, self.weights, mask)
        return wb, wb

    def _stop(self, why: str) -> Command:
        c = self.config
        return Command(
            stamp=0.0,
            accel=-c.stop_decel,
            steer=float(self.state.u_prev[1]),
            brake=True,
            enable=True,
            feasible=True,
            status=f"stop:{why}",
        )

    def _normals(self, k: int, ids: tuple[int, ...]) -> tuple[np.ndarray, list[np.ndarray]]:
        """Step 6's standard normals: (I, 2) for the AV and (J, 2) per object of ``ids``.

        The step's generator draws the AV's first, then one (J, 2) block per object in the order
        of ``ids`` (ascending): one object draws exactly what the single-obstacle controller
        drew. ``normals(k)`` gives ``(z_av, z_obs)`` with ``z_obs`` (J, 2) (one object) or
        (M, J, 2), object ``i`` taking ``z_obs[i]``."""
        c = self.config
        if self.normals is None:
            rng = np.random.Generator(np.random.PCG64([c.seed, k]))
            z_av = rng.standard_normal((c.n_av, 2))
            return z_av, [rng.standard_normal((c.n_obs, 2)) for _ in ids]
        z_av, z_ob = (np.asarray(z, float) for z in self.normals(k))
        if z_av.shape != (c.n_av, 2) or z_ob.shape[-2:] != (c.n_obs, 2) or z_ob.ndim not in (2, 3):
            raise ValueError(
                f"normals({k}) gave shapes {z_av.shape}, {z_ob.shape}; expected "
                f"({c.n_av}, 2), ({c.n_obs}, 2) or (M, {c.n_obs}, 2)"
            )
        if z_ob.ndim == 2:
            if len(ids) > 1:
                raise ValueError(f"normals({k}) gave one obstacle's draws for objects {ids}")
            return z_av, [z_ob for _ in ids]
        if max(ids, default=0) >= z_ob.shape[0]:
            raise ValueError(f"normals({k}) gave {z_ob.shape[0]} obstacles' draws; ids {ids}")
        return z_av, [z_ob[i] for i in ids]

    def _samples(
        self, k: int, gps: np.ndarray, sigma: float, obstacles: dict[int, fusion.Gaussian]
    ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Step 6's samples: the AV's (I, 2) and each object's (J, 2), ``m + chol(S) z``."""
        ids = tuple(obstacles)
        z_av, z_obs = self._normals(k, ids)
        out = {}
        for i, z_ob in zip(ids, z_obs, strict=True):
            L = np.linalg.cholesky(obstacles[i].cov)
            out[i] = obstacles[i].mean + z_ob @ L.T
        return gps + sigma * z_av, out

    def reference_at(self, t: float) -> Reference:
        """Step 5's reference for a plan made at time t: ``config.reference``'s window
        (``rt.mpc.timed_window``), or the straight lane without one."""
        if self.timed is None:
            return self.reference
        c = self.config
        return timed_window(self.timed, t, c.mpc.dt, c.mpc.horizon)

    def on_reference_branch(self, heading: float, t: float) -> float:
        """With ``reference``: the measured heading (a sensor's, e.g. in ``[-pi, pi)``) moved by
        a multiple of 2 pi onto the branch of the reference's unwrapped heading at t,
        ``psi_r + remainder(heading - psi_r, 2 pi)`` (``psi_r`` the first entry of the window at
        t), so that a road that turns through more than pi is tracked without a 2 pi error in
        the MPC's heading residual (the barrier rows use cos and sin only)."""
        psi_r = float(self.reference_at(t).psi[0])
        return psi_r + math.remainder(heading - psi_r, 2.0 * math.pi)

    def barrier_of(self, object_id: int) -> cbf.BarrierParams:
        """Object ``object_id``'s barrier: ``barrier`` with its ``object_clearance`` margin."""
        return self.barriers.get(object_id, self.config.barrier)

    def nominal(self, s: ControllerState, t: float, gps: np.ndarray, heading: float):
        """Step 5: ``(u_nom, plan, plan_time, mpc_iters)`` from the state ``s`` at time ``t``.

        A replan finishes the solve begun a step early (:meth:`plan_ahead`) when there is one for
        this step (its time within the tolerance, the same ``u_prev``), else solves here. The
        override point for a caller with its own planner (the parity tests feed the batch path's
        ``u_nom`` through it).
        """
        c = self.config
        plan, plan_time, mpc_iters = s.plan, s.plan_time, 0
        age = t - plan_time
        if plan is None or age >= c.mpc.dt * (1.0 - 1e-9) or age < 0:
            ahead, self.ahead = self.ahead, None
            if (
                ahead is not None
                and plan is not None
                and abs(t - ahead.time) <= ahead.tolerance
                and ahead.u_prev == tuple(s.u_prev)
            ):
                sol = self.mpc.result(self.mpc.advance(ahead.progress))
                self.used_ahead = True
            else:
                state = (gps[0], gps[1], heading, s.feedback.speed)
                warm = plan is not None and self.mpc.U_prev is not None
                cap = c.mpc_warm_iterations if warm and c.mpc_warm_iterations > 0 else None
                ref = self.reference_at(t)
                sol = self.mpc.solve(state, ref, np.asarray(s.u_prev), max_iter=cap)
            plan, plan_time, mpc_iters, age = sol.U, t, sol.iters, 0.0
        u_nom = plan[min(int(age / c.mpc.dt + 1e-9), len(plan) - 1)].copy()
        return u_nom, plan, plan_time, mpc_iters

    def plan_ahead(
        self, t: float, plan, plan_time: float, state: tuple, u_applied: tuple[float, float]
    ) -> PlanAhead | None:
        """Begin the next warm replan now if the next step will need it (step 5).

        With the step period ``p = t - t_prev``: when the next step (``t + p``) reaches the
        replan time ``t_r = plan_time + mpc.dt``, the replan's problem is posed from the
        predicted state ``x(t_r) = bicycle_step(state, u_applied, t_r - t)`` (the measured
        ``(gps, heading, speed)`` now, driven by the command just computed, which the actuators
        hold until then; ``rt.mpc.predict``) and ``u_prev = u_applied``, and its first iteration
        runs; the step at ``t_r`` (within ``p / 2``) runs the rest. Returns the begun replan.
        """
        c = self.config
        t_prev, self._last_time = self._last_time, t
        if not c.mpc_plan_ahead or plan is None or self.mpc.U_prev is None or t_prev is None:
            return None
        period, t_replan = t - t_prev, plan_time + c.mpc.dt
        if not period > 0 or t + period < t_replan - 1e-9 * c.mpc.dt or t_replan <= t:
            return None
        x_pred = predict(state, u_applied, t_replan - t, c.vehicle, c.mpc.substeps)
        cap = c.mpc_warm_iterations if c.mpc_warm_iterations > 0 else None
        ref = self.reference_at(t_replan)
        progress = self.mpc.begin(x_pred, ref, np.asarray(u_applied), max_iter=cap)
        self.mpc.advance(progress, 1)
        return PlanAhead(t_replan, 0.5 * period, tuple(u_applied), progress)

    # ------------------------------------------------------------------ per object

    def _objects(
        self, s: ControllerState, t: float
    ) -> tuple[dict[int, ObjectState], dict[int, tuple[bool, bool, bool]]]:
        """Steps 2 and 4 per object: the tracks restarted after ``track_timeout`` without a
        measurement, and each object's present sensors (the seen objects: any present)."""
        c = self.config
        objects, seen = {}, {}
        for i in sorted(s.objects):
            o = s.objects[i]
            if o.track is not None and t - o.track.t > c.track_timeout:
                o = o._replace(track=None)
            objects[i] = o
            present = self._present(o, t)
            if any(present):
                seen[i] = present
        return objects, seen

    def _track(self, obj: ObjectState, present, t: float):
        """Steps 3-4 for one object: ``(obstacle Gaussian, updated object)``."""
        c = self.config
        wb, obstacle = self._fuse(obj, present, t, obj.track)
        track = track_update(obj.track, wb.mean, wb.cov, t, c.accel_std, c.v0_std)
        return obstacle, obj._replace(track=track)

    # ------------------------------------------------------------------ the step

    def step(self, inputs: StepInputs) -> Command:
        """One control step; returns the :class:`Command` (see the module docstring)."""
        c, t = self.config, float(inputs.time)
        t0 = time.perf_counter()
        fault = self._clock_fault(inputs, t)
        if fault is not None:
            return self._fault_step(inputs, t, fault, t0)
        self._t_prev = t
        s, refused = self._absorb(inputs)
        k = s.k
        objects, seen = self._objects(s, t)
        if len(seen) == 1:  # (the common case: one object)
            present = next(iter(seen.values()))
        else:
            present = tuple(any(p[j] for p in seen.values()) for j in range(len(msgs.SENSORS)))
        timings: dict[str, float] = {}
        rec = dict(
            k=k,
            time=t,
            present=present,
            fused_mean=None,
            fused_cov=None,
            obstacle_velocity=None,
            av_samples=None,
            obstacle_samples=None,
            u_nom=None,
            qp=None,
            mpc_iters=0,
            mpc_planned_ahead=False,
            tracks_refused=refused,
        )
        gnss_ok = s.gnss is not None and self._fresh(s.gnss.stamp, t, c.gnss_max_age)
        fb_ok = s.feedback is not None and self._fresh(s.feedback.stamp, t, c.feedback_max_age)
        heading = None
        if fb_ok and s.feedback.heading is not None:
            heading = s.feedback.heading
        elif gnss_ok and s.gnss.heading is not None:
            heading = s.gnss.heading
        if heading is not None and self.timed is not None:
            heading = self.on_reference_branch(heading, t)

        why = None
        if not fb_ok:
            why = "no_feedback"
        elif not gnss_ok:
            why = "no_gnss"
        elif heading is None:
            why = "no_heading"
        elif not seen:
            why = "no_obstacle_sensor"
        if why is not None:
            cmd = self._stop(why)
            u_safe = np.array([cmd.accel, cmd.steer])
            feasible, status = True, cmd.status
            self.mpc.reset()
            self.ahead = None
            plan, plan_time = None, -np.inf
        else:
            t1 = time.perf_counter()
            gaussians = {}
            for i in seen:
                gaussians[i], objects[i] = self._track(objects[i], seen[i], t)
            v_o = {i: objects[i].track.x[2:].copy() for i in seen}
            timings["fusion_ms"] = 1e3 * (time.perf_counter() - t1)

            t1 = time.perf_counter()
            gps = np.asarray(s.gnss.position, float)
            self.used_ahead = False
            lo, hi, s_mpc = self.u_min, self.u_max, s
            if c.steer_rate is not None:  # actuator feedback (step 7)
                lo, hi = self.steer_box(s.feedback.steering)
                s_mpc = s._replace(u_prev=(s.u_prev[0], float(s.feedback.steering)))
                rec["steer_box"] = (float(lo[1]), float(hi[1]))
            u_nom, plan, plan_time, mpc_iters = self.nominal(s_mpc, t, gps, heading)
            timings["mpc_ms"] = 1e3 * (time.perf_counter() - t1)

            t1 = time.perf_counter()
            sigma = c.sigma_gps if s.gnss.std is None else s.gnss.std
            if c.method in _CVAR_METHODS:
                av, obs = self._samples(k, gps, sigma, gaussians)
            else:
                av, obs = gps[None], {i: g.mean[None] for i, g in gaussians.items()}
            rows = [
                cbf.barrier_rows(
                    av,
                    obs[i],
                    heading,
                    s.feedback.speed,
                    v_o[i],
                    self.barrier_of(i),
                    c.vehicle.wheelbase,
                    delta_lin=float(u_nom[1]),
                )
                for i in seen
            ]
            if len(rows) == 1:  # one obstacle: the (N, 2) call, exactly as before
                A, b = rows[0]
            else:  # one CVaR constraint per seen object
                A, b = np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])
            if c.method in _CVAR_METHODS:
                qp = self.filter.solve(A, b, u_nom, c.eps, lo, hi)
                if not qp.converged:  # the cut cap: the validated entry point falls back to OSQP
                    qp = solve(A, b, u_nom, c.eps, lo, hi)
            else:
                qp = solve(A, b, u_nom, c.eps, lo, hi)
            timings["filter_ms"] = 1e3 * (time.perf_counter() - t1)
            u_safe, feasible = qp.u, qp.feasible
            status = "ok" if feasible else "infeasible"
            cmd = Command(0.0, float(u_safe[0]), float(u_safe[1]), False, True, feasible, status)
            first = next(iter(seen))
            rec.update(
                fused_mean=gaussians[first].mean,
                fused_cov=gaussians[first].cov,
                obstacle_velocity=v_o[first],
                av_samples=av if c.method in _CVAR_METHODS else None,
                obstacle_samples=obs[first] if c.method in _CVAR_METHODS else None,
                u_nom=u_nom,
                qp=qp,
                mpc_iters=mpc_iters,
                mpc_planned_ahead=self.used_ahead,
                objects=tuple(
                    ObjectRecord(
                        i,
                        seen[i],
                        gaussians[i].mean,
                        gaussians[i].cov,
                        v_o[i],
                        cvar(A_i @ qp.u + b_i, c.eps) if len(rows) > 1 else qp.cvar,
                    )
                    for i, (A_i, b_i) in zip(seen, rows, strict=True)
                ),
            )
        cmd = Command(t, cmd.accel, cmd.steer, cmd.brake, cmd.enable, cmd.feasible, cmd.status)
        if why is None:
            t1 = time.perf_counter()
            self.ahead = self.plan_ahead(
                t,
                plan,
                plan_time,
                (gps[0], gps[1], heading, s.feedback.speed),
                (cmd.accel, cmd.steer),
            )
            timings["mpc_ahead_ms"] = 1e3 * (time.perf_counter() - t1)
        else:
            self._last_time = t
        self.state = s._replace(
            k=k + 1, objects=objects, u_prev=(cmd.accel, cmd.steer), plan=plan, plan_time=plan_time
        )
        timings["step_ms"] = 1e3 * (time.perf_counter() - t0)
        self.last = StepRecord(
            u_safe=np.asarray(u_safe, float),
            feasible=bool(feasible),
            status=status,
            timings_ms=timings,
            command=cmd,
            **rec,
        )
        return cmd
