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
   dropped and counted by reason. The newest valid detection per sensor, GNSS fix and feedback
   are kept.
2. **Freshness.** A message is fresh when ``0 <= t - stamp <= max_age`` (a stamp up to
   ``future_tolerance`` ahead counts as now); a sensor is present when its newest detection is
   fresh; the fusion weights are renormalised over the present ones (``mask`` of
   ``rt.fusion``). No fresh fix, feedback or heading, or no obstacle sensor at all: a
   **cautious stop** (``a = -stop_decel``, steering held, ``brake=True``, status
   ``"stop:<why>"``).
3. **Fusion.** ``WB-CVaR-CBF`` and ``WB-CBF``: the W2 barycenter ``N(m, S)``; ``CBF``: the plain
   mean of the present readings (the paper's baseline).
4. **Track.** Constant-velocity Kalman filter on the barycenter (all methods, so they share the
   obstacle velocity): state ``(p, v)``, ``F = [[I, dt I], [0, I]]``,
   ``Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]`` with ``q = accel_std^2``, measurement
   ``z = m`` with noise ``S``; started at ``(m, 0)`` with ``P = diag(S, v0_std^2 I)``; restarted
   after ``track_timeout`` without a measurement.
5. **Nominal.** ``rt.mpc.MPC`` from ``(gps, heading, speed)`` on the straight lane
   ``y = y_ref`` at ``v_ref``, warm-started, ``u_prev`` the last command. It replans when the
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
7. **Filter.** ``rt.cvar_qp`` (cutting planes, warm-started; OSQP fallback) at risk ``eps``; if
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

from wbjax.methods import VEHICLE_METHODS
from wbjax.rt import cbf, fusion
from wbjax.rt import messages as msgs
from wbjax.rt.cvar_qp import CvarCuts, QPSolution, solve
from wbjax.rt.dynamics import DEFAULT_PARAMS, BicycleParams, input_box
from wbjax.rt.messages import Command, Detection, GnssFix, VehicleFeedback
from wbjax.rt.mpc import MPC, MPCConfig, MPCProgress, MPCWeights, predict, straight_lane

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

_EYE2 = ((1.0, 0.0), (0.0, 1.0))  # the covariance slot of an absent sensor (masked out)


class ControllerConfig(NamedTuple):
    """Everything that fixes the controller's behaviour (logged in the header of a run).

    Attributes:
      method: one of ``wbjax.methods.VEHICLE_METHODS`` (the paper's three filters).
      eps: CVaR risk level in (0, 1).
      n_av, n_obs: I and J samples (N = I J rows).
      weights: fusion weights of (lidar, camera, v2x), positive.
      max_age: a detection older than this (s) is stale.
      gnss_max_age, feedback_max_age: the same for the fix and the odometry, s.
      future_tolerance: stamps up to this far ahead of the step's time are accepted, s.
      sigma_gps: per-axis GNSS std (m) when a fix does not carry one.
      v_ref, y_ref: the lane's speed (m/s) and lateral position (m); heading east.
      stop_decel: deceleration of the cautious stop, m/s^2 (> 0).
      accel_std, v0_std, track_timeout: tracker's white-acceleration std (m/s^2), initial speed
        std (m/s) and restart timeout (s).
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
    """

    method: str = "WB-CVaR-CBF"
    eps: float = 0.05
    n_av: int = 10
    n_obs: int = 10
    weights: tuple[float, float, float] = (0.4, 0.4, 0.2)
    max_age: float = 0.25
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
    seed: int = 0
    mpc_warm_iterations: int = 2
    mpc_plan_ahead: bool = True
    steer_rate: float | None = None
    control_period: float = 0.05
    barrier: cbf.BarrierParams = cbf.BarrierParams()
    vehicle: BicycleParams = DEFAULT_PARAMS
    mpc: MPCConfig = MPCConfig()
    mpc_weights: MPCWeights = MPCWeights()


DEFAULT_CONFIG = ControllerConfig()

_NESTED = {
    "barrier": cbf.BarrierParams,
    "vehicle": BicycleParams,
    "mpc": MPCConfig,
    "mpc_weights": MPCWeights,
}


def config_to_dict(config: ControllerConfig) -> dict[str, Any]:
    """Plain dict (JSON/TOML-ready) of a config, nested tuples as tables."""
    out = {}
    for k, v in config._asdict().items():
        out[k] = v._asdict() if k in _NESTED else (list(v) if isinstance(v, tuple) else v)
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
        else:
            kw[k] = _coerce(where, k, v, getattr(defaults, k))
    return cls(**kw)


def config_from_dict(table: dict[str, Any], where: str = "controller") -> ControllerConfig:
    """Build and check a :class:`ControllerConfig`; errors name the offending key."""
    c = _from_table(ControllerConfig, table, where)
    checks = [
        ("method", c.method in VEHICLE_METHODS, f"one of {VEHICLE_METHODS}"),
        ("eps", 0.0 < c.eps < 1.0, "in (0, 1)"),
        ("n_av", c.n_av >= 1, ">= 1"),
        ("n_obs", c.n_obs >= 1, ">= 1"),
        ("weights", all(w > 0 for w in c.weights), "positive"),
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


class Track(NamedTuple):
    """Constant-velocity track: ``x = (px, py, vx, vy)``, covariance ``P`` (4, 4), time ``t``."""

    x: np.ndarray
    P: np.ndarray
    t: float


def track_update(track: Track | None, z, R, t: float, accel_std: float, v0_std: float) -> Track:
    """Predict ``track`` to ``t`` and update with the position ``z`` (2,), noise ``R`` (2, 2).

    See step 4 of the module docstring; ``track=None`` starts a new one.
    """
    z, R = np.asarray(z, float), np.asarray(R, float)
    if track is None:
        P = np.zeros((4, 4))
        P[:2, :2] = R
        P[2:, 2:] = v0_std**2 * np.eye(2)
        return Track(np.concatenate([z, [0.0, 0.0]]), P, float(t))
    dt = max(float(t) - track.t, 0.0)
    q = accel_std**2
    P = _predict_cov(track.P.tolist(), dt, q)
    x = track.x.tolist()
    x = [x[0] + dt * x[2], x[1] + dt * x[3], x[2], x[3]]
    # update with H = [I 0]: K = P H^T S^-1, S = P_pp + R (2 x 2, closed-form inverse);
    # x += K (z - x_p), P -= K P_p. (Python floats: numpy's per-call cost dominates at 4 x 4.)
    (r00, r01), (r10, r11) = R.tolist()
    s00, s01, s10, s11 = P[0][0] + r00, P[0][1] + r01, P[1][0] + r10, P[1][1] + r11
    det = s00 * s11 - s01 * s10
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    K = [(p[0] * i00 + p[1] * i10, p[0] * i01 + p[1] * i11) for p in P]
    e0, e1 = float(z[0]) - x[0], float(z[1]) - x[1]
    x = [xi + k0 * e0 + k1 * e1 for xi, (k0, k1) in zip(x, K, strict=True)]
    P = [[P[i][j] - K[i][0] * P[0][j] - K[i][1] * P[1][j] for j in range(4)] for i in range(4)]
    P = np.array(P)
    return Track(np.array(x), 0.5 * (P + P.T), float(t))


def _predict_cov(P0: list, dt: float, q: float) -> list:
    """``F P F^T + Q`` (4 x 4 lists) for ``F = [[I, dt I], [0, I]]`` and the white-acceleration
    ``Q`` of step 4, block by block: ``P_pp + dt (P_pv + P_vp) + dt^2 P_vv``, ``P_pv + dt P_vv``,
    ``P_vv``, plus ``q (dt^3/3, dt^2/2, dt)`` on the blocks' diagonals."""
    out = [[0.0] * 4 for _ in range(4)]
    for i in range(2):
        for j in range(2):
            pv, vp, vv = P0[i][j + 2], P0[i + 2][j], P0[i + 2][j + 2]
            out[i][j] = P0[i][j] + dt * (pv + P0[j][i + 2]) + dt * dt * vv
            out[i][j + 2] = pv + dt * vv
            out[i + 2][j] = vp + dt * vv
            out[i + 2][j + 2] = vv
    for i in range(2):
        out[i][i] += q * dt**3 / 3
        out[i][i + 2] += q * dt**2 / 2
        out[i + 2][i] += q * dt**2 / 2
        out[i + 2][i + 2] += q * dt
    return out


class PlanAhead(NamedTuple):
    """A warm replan begun one step early (step 5): for the step at ``time`` (within
    ``tolerance``), from the predicted state, with the input ``u_prev``; its first iteration
    done."""

    time: float
    tolerance: float
    u_prev: tuple[float, float]
    progress: MPCProgress


class ControllerState(NamedTuple):
    """What a step carries to the next (besides the MPC's and the filter's warm starts)."""

    k: int
    detections: dict[str, Detection]
    gnss: GnssFix | None
    feedback: VehicleFeedback | None
    track: Track | None
    u_prev: tuple[float, float]
    rejected: dict[str, int]
    plan: np.ndarray | None = None
    plan_time: float = -np.inf


class StepRecord(NamedTuple):
    """Everything one step computed (for the log). Arrays are numpy; None where skipped."""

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

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as lists)."""

        def conv(v):
            if isinstance(v, np.ndarray):
                return v.tolist()
            return v

        d = {k: conv(v) for k, v in self._asdict().items() if k not in ("qp", "command")}
        d["present"] = list(self.present)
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
        w = np.asarray(config.weights, float)
        self.weights = w / w.sum()
        self.normals = normals
        self.state = ControllerState(0, {}, None, None, None, (0.0, 0.0), {})
        self.ahead: PlanAhead | None = None  # the replan begun a step early (with the MPC's state)
        self._last_time: float | None = None
        self.used_ahead = False  # this step's plan was begun a step early
        self.last: StepRecord | None = None
        self._t_prev: float | None = None  # the last sane step time (step 0)
        self._not_before = -math.inf  # after a clock fault: messages stamped earlier are stale
        self.clock_faults = 0

    # ------------------------------------------------------------------ stages

    def _absorb(self, inputs: StepInputs) -> ControllerState:
        """Step 1: keep the newest valid message of each kind; count the rejected."""
        s, t = self.state, float(inputs.time)
        dets, gnss, fb = dict(s.detections), s.gnss, s.feedback
        rejected = dict(s.rejected)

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

        for d in inputs.detections:
            if ok(d) and (d.sensor not in dets or d.stamp >= dets[d.sensor].stamp):
                dets[d.sensor] = d
        if inputs.gnss is not None and ok(inputs.gnss):
            if gnss is None or inputs.gnss.stamp >= gnss.stamp:
                gnss = inputs.gnss
        if inputs.feedback is not None and ok(inputs.feedback):
            if fb is None or inputs.feedback.stamp >= fb.stamp:
                fb = inputs.feedback
        return s._replace(detections=dets, gnss=gnss, feedback=fb, rejected=rejected)

    def _fresh(self, stamp: float, t: float, max_age: float) -> bool:
        """Step 2: ``0 <= t - stamp <= max_age``, a stamp up to ``future_tolerance`` ahead
        counting as now."""
        return -self.config.future_tolerance <= t - stamp <= max_age

    def _present(self, s: ControllerState, t: float) -> tuple[bool, bool, bool]:
        """Step 2: which sensors have a fresh detection (at most ``max_age`` old)."""
        return tuple(
            name in s.detections and self._fresh(s.detections[name].stamp, t, self.config.max_age)
            for name in msgs.SENSORS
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
        self.state = ControllerState(s.k + 1, {}, None, None, None, s.u_prev, rejected)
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

    def _fuse(self, s: ControllerState, present) -> tuple[fusion.Gaussian, fusion.Gaussian]:
        """Step 3: (barycenter, the method's obstacle Gaussian)."""
        dets = [
            s.detections[n] if on else None for n, on in zip(msgs.SENSORS, present, strict=True)
        ]
        means = np.array([(0.0, 0.0) if d is None else d.position for d in dets])
        covs = np.array([_EYE2 if d is None else d.covariance for d in dets])
        mask = np.asarray(present)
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

    def _samples(self, k: int, gps: np.ndarray, sigma: float, obstacle: fusion.Gaussian):
        """Step 6's draws (I, 2) and (J, 2), from the step's own generator."""
        c = self.config
        if self.normals is not None:
            z_av, z_ob = (np.asarray(z, float) for z in self.normals(k))
            if z_av.shape != (c.n_av, 2) or z_ob.shape != (c.n_obs, 2):
                raise ValueError(
                    f"normals({k}) gave shapes {z_av.shape}, {z_ob.shape}; expected "
                    f"({c.n_av}, 2), ({c.n_obs}, 2)"
                )
        else:
            rng = np.random.Generator(np.random.PCG64([c.seed, k]))
            z_av = rng.standard_normal((c.n_av, 2))
            z_ob = rng.standard_normal((c.n_obs, 2))
        L = np.linalg.cholesky(obstacle.cov)
        return gps + sigma * z_av, obstacle.mean + z_ob @ L.T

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
                sol = self.mpc.solve(state, self.reference, np.asarray(s.u_prev), max_iter=cap)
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
        progress = self.mpc.begin(x_pred, self.reference, np.asarray(u_applied), max_iter=cap)
        self.mpc.advance(progress, 1)
        return PlanAhead(t_replan, 0.5 * period, tuple(u_applied), progress)

    # ------------------------------------------------------------------ the step

    def step(self, inputs: StepInputs) -> Command:
        """One control step; returns the :class:`Command` (see the module docstring)."""
        c, t = self.config, float(inputs.time)
        t0 = time.perf_counter()
        fault = self._clock_fault(inputs, t)
        if fault is not None:
            return self._fault_step(inputs, t, fault, t0)
        self._t_prev = t
        s = self._absorb(inputs)
        k = s.k
        present = self._present(s, t)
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
        )
        gnss_ok = s.gnss is not None and self._fresh(s.gnss.stamp, t, c.gnss_max_age)
        fb_ok = s.feedback is not None and self._fresh(s.feedback.stamp, t, c.feedback_max_age)
        heading = None
        if fb_ok and s.feedback.heading is not None:
            heading = s.feedback.heading
        elif gnss_ok and s.gnss.heading is not None:
            heading = s.gnss.heading
        track = s.track
        if track is not None and t - track.t > c.track_timeout:
            track = None

        why = None
        if not fb_ok:
            why = "no_feedback"
        elif not gnss_ok:
            why = "no_gnss"
        elif heading is None:
            why = "no_heading"
        elif not any(present):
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
            wb, obstacle = self._fuse(s, present)
            track = track_update(track, wb.mean, wb.cov, t, c.accel_std, c.v0_std)
            v_o = track.x[2:].copy()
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
            if c.method == "WB-CVaR-CBF":
                av, ob = self._samples(k, gps, sigma, obstacle)
            else:
                av, ob = gps[None], obstacle.mean[None]
            A, b = cbf.barrier_rows(
                av,
                ob,
                heading,
                s.feedback.speed,
                v_o,
                c.barrier,
                c.vehicle.wheelbase,
                delta_lin=float(u_nom[1]),
            )
            if c.method == "WB-CVaR-CBF":
                qp = self.filter.solve(A, b, u_nom, c.eps, lo, hi)
                if not qp.converged:  # the cut cap: the validated entry point falls back to OSQP
                    qp = solve(A, b, u_nom, c.eps, lo, hi)
            else:
                qp = solve(A, b, u_nom, c.eps, lo, hi)
            timings["filter_ms"] = 1e3 * (time.perf_counter() - t1)
            u_safe, feasible = qp.u, qp.feasible
            status = "ok" if feasible else "infeasible"
            cmd = Command(0.0, float(u_safe[0]), float(u_safe[1]), False, True, feasible, status)
            rec.update(
                fused_mean=obstacle.mean,
                fused_cov=obstacle.cov,
                obstacle_velocity=v_o,
                av_samples=av if c.method == "WB-CVaR-CBF" else None,
                obstacle_samples=ob if c.method == "WB-CVaR-CBF" else None,
                u_nom=u_nom,
                qp=qp,
                mpc_iters=mpc_iters,
                mpc_planned_ahead=self.used_ahead,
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
            k=k + 1, track=track, u_prev=(cmd.accel, cmd.steer), plan=plan, plan_time=plan_time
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
