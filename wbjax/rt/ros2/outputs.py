"""One control cycle as standard ROS 2 messages: the command, diagnostics, visualisation.

:func:`cycle_messages` turns a :class:`Cycle` (the inputs, the controller's record and state
after the step, the command sent) into ``[(topic, typename, message), ...]``; topics under the
mapping's ``[output] prefix`` (default ``/wbjax``), all spatial ones in the local frame
(``[frame] local``, default ``map``):

=============================  ==========================================  ==================
topic                          type                                        what
=============================  ==========================================  ==================
``/wbjax/cmd`` (``command``)   ``ackermann_msgs/msg/AckermannDriveStamped``  the command sent
``<prefix>/u_nom``             ``ackermann_msgs/msg/AckermannDriveStamped``  the MPC's u_nom
``<prefix>/diagnostics``       ``diagnostic_msgs/msg/DiagnosticArray``     status, exact values
``<prefix>/ego``               ``geometry_msgs/msg/PoseWithCovarianceStamped``  the fix used
``<prefix>/obstacle``          ``geometry_msgs/msg/PoseWithCovarianceStamped``  fused obstacle
``<prefix>/obstacle_velocity`` ``geometry_msgs/msg/TwistStamped``          tracker velocity
``<prefix>/detections/<s>``    ``geometry_msgs/msg/PoseWithCovarianceStamped``  sensor s's input
``<prefix>/samples/av``        ``geometry_msgs/msg/PoseArray``             CVaR AV samples
``<prefix>/samples/obstacle``  ``geometry_msgs/msg/PoseArray``             CVaR obstacle samples
``<prefix>/plan``              ``nav_msgs/msg/Path``                       the MPC plan ahead
=============================  ==========================================  ==================

The command: ``drive.acceleration = accel`` (m/s^2), ``drive.steering_angle = steer`` (rad,
road wheels), ``drive.speed`` = the speed it reaches by the next tick
(``max(v + accel / rate_hz, 0)``, v the newest measured speed; for drivers that take a speed),
the rest 0. AckermannDrive's fields are ``float32``; the exact ``float64`` values are in the
diagnostics (``repr``, which round-trips): keys ``accel``, ``steer``, ``u_nom_accel``,
``u_nom_steer``, ``u_safe_accel``, ``u_safe_steer``, ``feasible``, ``brake``, ``enable``,
``status``, ``present``, ``qp_status``, ``qp_iters``, ``cvar``, ``mpc_iters``, ``step_ms``,
``rejected``. Level: OK for ``ok``, WARN for ``infeasible``, ERROR for a stop or the watchdog.
The plan: the plan's inputs from now on, rolled out from the current fix, heading and speed
with the MPC's own bicycle rollout (``rt.mpc.rollout``) at its ``dt``.

Messages are built through a :class:`Factory`, so the same code gives rosbags messages (bags,
MCAP) or Cyclone DDS samples (the node).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from wbjax.rt.controller import ControllerConfig, ControllerState, StepInputs, StepRecord
from wbjax.rt.messages import Command
from wbjax.rt.mpc import rollout

__all__ = ["Cycle", "Factory", "rosbags_factory", "cycle_messages", "command_message"]

ACKERMANN = "ackermann_msgs/msg/AckermannDriveStamped"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
TWIST = "geometry_msgs/msg/TwistStamped"
PATH = "nav_msgs/msg/Path"


class Cycle(NamedTuple):
    """What one control cycle did, for its messages.

    ``ns``: its stamp (integer ns: header stamps, log time); ``state``: the controller's state
    after the step (newest fix and feedback, the plan); ``record`` None when the step raised.
    """

    ns: int
    inputs: StepInputs
    record: StepRecord | None
    sent: Command
    state: ControllerState
    config: ControllerConfig
    rate_hz: float


class Factory(NamedTuple):
    """How messages are made: ``new(typename, **fields)``; ``numbers(values, ros_type)`` for a
    fixed-size or sequence numeric field (rosbags wants numpy arrays, DDS samples lists)."""

    new: Callable[..., Any]
    numbers: Callable[[list, str], Any]


def rosbags_factory() -> Factory:
    """Messages of :func:`wbjax.rt.ros2.types.typestore` (for bags and MCAP)."""
    from wbjax.rt.ros2.types import typestore

    types = typestore().types

    def new(typename: str, **kw):
        return types[typename](**kw)

    return Factory(new, lambda values, t: np.asarray(values, dtype=t))


def _header(f: Factory, ns: int, frame: str):
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    stamp = f.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
    return f.new("std_msgs/msg/Header", stamp=stamp, frame_id=frame)


def _pose(f: Factory, x: float, y: float, yaw: float | None = None):
    z, w = (0.0, 1.0) if yaw is None else (math.sin(0.5 * yaw), math.cos(0.5 * yaw))
    return f.new(
        "geometry_msgs/msg/Pose",
        position=f.new("geometry_msgs/msg/Point", x=float(x), y=float(y), z=0.0),
        orientation=f.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=z, w=w),
    )


def _pose_cov(f: Factory, ns, frame, x, y, cov2, yaw=None):
    c = [0.0] * 36
    (a, b), (b2, d) = cov2
    c[0], c[1], c[6], c[7] = float(a), float(b), float(b2), float(d)
    return f.new(
        POSE_COV,
        header=_header(f, ns, frame),
        pose=f.new(
            "geometry_msgs/msg/PoseWithCovariance",
            pose=_pose(f, x, y, yaw),
            covariance=f.numbers(c, "float64"),
        ),
    )


def _drive(f: Factory, ns: int, frame: str, accel: float, steer: float, speed: float):
    return f.new(
        ACKERMANN,
        header=_header(f, ns, frame),
        drive=f.new(
            "ackermann_msgs/msg/AckermannDrive",
            steering_angle=float(steer),
            steering_angle_velocity=0.0,
            speed=float(speed),
            acceleration=float(accel),
            jerk=0.0,
        ),
    )


def command_message(f: Factory, ns: int, frame: str, cmd: Command, speed: float | None, rate):
    """The ``AckermannDriveStamped`` of a command (see the module docstring)."""
    v = 0.0 if speed is None else max(float(speed) + cmd.accel / rate, 0.0)
    return _drive(f, ns, frame, cmd.accel, cmd.steer, v)


def _level(status: str) -> int:
    if status == "ok":
        return 0
    return 1 if status == "infeasible" else 2


def _diagnostics(f: Factory, c: Cycle):
    rec, cmd = c.record, c.sent
    values = {
        "accel": repr(cmd.accel),
        "steer": repr(cmd.steer),
        "brake": str(cmd.brake).lower(),
        "enable": str(cmd.enable).lower(),
        "feasible": str(cmd.feasible).lower(),
        "status": cmd.status,
    }
    if rec is not None:
        from wbjax.rt.messages import SENSORS

        present = [s for s, on in zip(SENSORS, rec.present, strict=True) if on]
        values["present"] = ",".join(present)
        values["u_safe_accel"], values["u_safe_steer"] = (repr(float(v)) for v in rec.u_safe)
        if rec.u_nom is not None:
            values["u_nom_accel"], values["u_nom_steer"] = (repr(float(v)) for v in rec.u_nom)
        if rec.qp is not None:
            values["qp_status"] = str(rec.qp.status)
            values["qp_iters"] = str(rec.qp.iters)
            values["cvar"] = repr(float(rec.qp.cvar))
        values["mpc_iters"] = str(rec.mpc_iters)
        values["step_ms"] = repr(float(rec.timings_ms.get("step_ms", math.nan)))
    else:
        values["controller_error"] = "true"
    values["rejected"] = json.dumps(c.state.rejected, sort_keys=True)
    kv = [f.new("diagnostic_msgs/msg/KeyValue", key=k, value=v) for k, v in values.items()]
    status = f.new(
        "diagnostic_msgs/msg/DiagnosticStatus",
        level=_level(cmd.status),
        name="wbjax/controller",
        message=cmd.status,
        hardware_id="wbjax",
        values=kv,
    )
    return f.new(DIAGNOSTICS, header=_header(f, c.ns, ""), status=[status])


def _plan_path(f: Factory, c: Cycle, frame: str, gps, heading: float, speed: float):
    s, cfg = c.state, c.config
    if s.plan is None:
        return None
    t = c.record.time
    i0 = min(int((t - s.plan_time) / cfg.mpc.dt + 1e-9), len(s.plan) - 1)
    x0 = (float(gps[0]), float(gps[1]), float(heading), float(speed))
    X = rollout(x0, s.plan[i0:], cfg.mpc.dt, cfg.vehicle, cfg.mpc.substeps)
    dt_ns = round(cfg.mpc.dt * 1e9)
    poses = [
        f.new(
            "geometry_msgs/msg/PoseStamped",
            header=_header(f, c.ns + j * dt_ns, frame),
            pose=_pose(f, x[0], x[1], x[2]),
        )
        for j, x in enumerate(X.tolist())
    ]
    return f.new(PATH, header=_header(f, c.ns, frame), poses=poses)


def _pose_array(f: Factory, ns: int, frame: str, pts) -> Any:
    return f.new(
        POSE_ARRAY,
        header=_header(f, ns, frame),
        poses=[_pose(f, p[0], p[1]) for p in np.asarray(pts, float)],
    )


def cycle_messages(
    f: Factory,
    c: Cycle,
    *,
    prefix: str = "/wbjax",
    command_topic: str = "/wbjax/cmd",
    command_frame: str = "base_link",
    local_frame: str = "map",
    visualisation: bool = True,
) -> list[tuple[str, str, Any]]:
    """``[(topic, typename, message)]`` of one cycle (see the module docstring); without
    ``visualisation`` only the command and the diagnostics."""
    frame = local_frame or "map"
    s, rec, ns = c.state, c.record, c.ns
    speed = None if s.feedback is None else s.feedback.speed
    out = [
        (command_topic, ACKERMANN, command_message(f, ns, command_frame, c.sent, speed, c.rate_hz))
    ]
    out.append((f"{prefix}/diagnostics", DIAGNOSTICS, _diagnostics(f, c)))
    if not visualisation:
        return out
    for d in c.inputs.detections:
        out.append(
            (
                f"{prefix}/detections/{d.sensor}",
                POSE_COV,
                _pose_cov(f, ns, frame, *d.position, d.covariance),
            )
        )
    if rec is None or rec.u_nom is None:
        return out
    out.append(
        (
            f"{prefix}/u_nom",
            ACKERMANN,
            _drive(f, ns, command_frame, rec.u_nom[0], rec.u_nom[1], 0.0),
        )
    )
    heading = s.feedback.heading if s.feedback.heading is not None else s.gnss.heading
    std = c.config.sigma_gps if s.gnss.std is None else s.gnss.std
    gps = s.gnss.position
    out.append(
        (
            f"{prefix}/ego",
            POSE_COV,
            _pose_cov(f, ns, frame, *gps, ((std**2, 0.0), (0.0, std**2)), heading),
        )
    )
    if rec.fused_mean is not None:
        out.append(
            (
                f"{prefix}/obstacle",
                POSE_COV,
                _pose_cov(f, ns, frame, *rec.fused_mean, rec.fused_cov.tolist()),
            )
        )
    if rec.obstacle_velocity is not None:
        vx, vy = (float(v) for v in rec.obstacle_velocity)
        vec = lambda x, y: f.new("geometry_msgs/msg/Vector3", x=x, y=y, z=0.0)  # noqa: E731
        out.append(
            (
                f"{prefix}/obstacle_velocity",
                TWIST,
                f.new(
                    TWIST,
                    header=_header(f, ns, frame),
                    twist=f.new(
                        "geometry_msgs/msg/Twist", linear=vec(vx, vy), angular=vec(0.0, 0.0)
                    ),
                ),
            )
        )
    if rec.av_samples is not None:
        out.append((f"{prefix}/samples/av", POSE_ARRAY, _pose_array(f, ns, frame, rec.av_samples)))
        out.append(
            (
                f"{prefix}/samples/obstacle",
                POSE_ARRAY,
                _pose_array(f, ns, frame, rec.obstacle_samples),
            )
        )
    path = _plan_path(f, c, frame, gps, heading, s.feedback.speed)
    if path is not None:
        out.append((f"{prefix}/plan", PATH, path))
    return out
