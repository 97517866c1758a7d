"""Typed messages of the vehicle path, and their checks at the edge (no JAX).

Immutable dataclasses, transport-agnostic: a CAN decoder, a ROS 2 callback or a simulator builds
them; :class:`wbjax.rt.controller.Controller` consumes them. Units: metres (ENU plane), seconds,
m/s, rad, m/s^2. A message is built from whatever arrived (construction only converts types and
checks shapes, so a NaN from the wire is representable); :func:`reject_reason` then says whether
its values are usable, and the controller drops and counts those that are not.

Checks (:data:`LIMITS`): every number finite; ``|position| <= 1e5 m`` per axis; covariance
symmetric and positive definite, per-axis std at most 1 km; speed in [-1, 100] m/s; steering
within ``|delta| <= 1.5 rad``; ``|heading| <= 1e3 rad``; ``|yaw rate| <= 10 rad/s``; a known
sensor name; a detection's ``object_id`` an integer in ``[0, 2^31 - 1]`` (``bad_object_id``).
The stamp's freshness is the controller's business (it knows the time).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

__all__ = [
    "SENSORS",
    "LIMITS",
    "Limits",
    "InvalidMessage",
    "Detection",
    "GnssFix",
    "VehicleFeedback",
    "Command",
    "reject_reason",
    "validate",
    "message_from_dict",
    "message_to_dict",
]

SENSORS = ("lidar", "camera", "v2x")
"""Obstacle sensors, in the order of the fusion weights (paper: 0.4, 0.4, 0.2)."""


class Limits(NamedTuple):
    """What counts as absurd (see the module docstring)."""

    position: float = 1.0e5
    std: float = 1.0e3
    speed_min: float = -1.0
    speed_max: float = 100.0
    steering: float = 1.5
    heading: float = 1.0e3
    yaw_rate: float = 10.0
    stamp: float = 1.0e10
    object_id: int = 2**31 - 1


LIMITS = Limits()


class InvalidMessage(ValueError):
    """A message that cannot be used; ``reason`` is a short code (counted by the controller)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def _float(name: str, x: Any) -> float:
    if type(x) is float:  # (the fast paths here: every message of every cycle comes through)
        return x
    try:
        return float(x)
    except (TypeError, ValueError):
        raise InvalidMessage("bad_type", f"{name} must be a number, got {x!r}") from None


def _is_vec2(x: Any) -> bool:
    """``x`` is already a tuple of two Python floats (then the conversion is the identity)."""
    return type(x) is tuple and len(x) == 2 and type(x[0]) is float and type(x[1]) is float


def _vec2(name: str, x: Any) -> tuple[float, float]:
    if _is_vec2(x):
        return x
    try:
        seq = [float(c) for c in x]
    except (TypeError, ValueError):
        raise InvalidMessage("bad_type", f"{name} must be 2 numbers, got {x!r}") from None
    if len(seq) != 2:
        raise InvalidMessage("bad_shape", f"{name} must have 2 entries, got {len(seq)}")
    return seq[0], seq[1]


def _object_id(x: Any) -> Any:
    """An integer (numpy's too) as an int; an integral finite float as its int; other numbers
    (and bools) kept, to be rejected by :func:`reject_reason`."""
    if type(x) is int:  # (the common case first: the ABC checks below are slow)
        return x
    if isinstance(x, bool):
        return x
    if isinstance(x, numbers.Integral):
        return int(x)
    if isinstance(x, numbers.Real):
        x = float(x)
        return int(x) if math.isfinite(x) and x == int(x) else x
    raise InvalidMessage("bad_type", f"object_id must be an integer, got {x!r}")


def _mat2(name: str, x: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    if type(x) is tuple and len(x) == 2 and _is_vec2(x[0]) and _is_vec2(x[1]):
        return x
    try:
        rows = [list(r) for r in x]
    except TypeError:
        raise InvalidMessage("bad_type", f"{name} must be a 2x2 matrix, got {x!r}") from None
    if len(rows) != 2:
        raise InvalidMessage("bad_shape", f"{name} must be 2x2, got {len(rows)} rows")
    r0, r1 = _vec2(name, rows[0]), _vec2(name, rows[1])
    return r0, r1


@dataclass(frozen=True)
class Detection:
    """An obstacle detection ``N(position, covariance)`` from one sensor.

    Attributes:
      sensor: one of :data:`SENSORS`.
      stamp: measurement time, s (the controller's clock).
      position: (x, y) ENU, m.
      covariance: 2x2, m^2 (symmetric positive definite).
      object_id: which obstacle, a non-negative integer kept by the perception (or V2X) across
        frames; the controller keeps one track per id. 0 (the default) is the id of messages and
        logs without one: the single obstacle of before.
    """

    sensor: str
    stamp: float
    position: tuple[float, float]
    covariance: tuple[tuple[float, float], tuple[float, float]]
    object_id: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "sensor", str(self.sensor))
        object.__setattr__(self, "stamp", _float("stamp", self.stamp))
        object.__setattr__(self, "position", _vec2("position", self.position))
        object.__setattr__(self, "covariance", _mat2("covariance", self.covariance))
        object.__setattr__(self, "object_id", _object_id(self.object_id))

    @classmethod
    def isotropic(
        cls, sensor: str, stamp: float, position, std: float, object_id: int = 0
    ) -> Detection:
        """Detection with covariance ``std^2 I``."""
        v = _float("std", std) ** 2
        return cls(sensor, stamp, position, ((v, 0.0), (0.0, v)), object_id)


@dataclass(frozen=True)
class GnssFix:
    """The AV's position fix ``N(position, std^2 I)``.

    Attributes:
      stamp: s; position: (x, y) ENU of the rear axle, m.
      std: per-axis standard deviation, m (None: the controller's ``sigma_gps``).
      heading: rad CCW from east, when the receiver (INS) gives it; else None.
    """

    stamp: float
    position: tuple[float, float]
    std: float | None = None
    heading: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp", _float("stamp", self.stamp))
        object.__setattr__(self, "position", _vec2("position", self.position))
        if self.std is not None:
            object.__setattr__(self, "std", _float("std", self.std))
        if self.heading is not None:
            object.__setattr__(self, "heading", _float("heading", self.heading))


@dataclass(frozen=True)
class VehicleFeedback:
    """Odometry: speed (m/s), road-wheel steering angle (rad), heading and yaw rate if known."""

    stamp: float
    speed: float
    steering: float
    heading: float | None = None
    yaw_rate: float | None = None

    def __post_init__(self) -> None:
        for name in ("stamp", "speed", "steering"):
            object.__setattr__(self, name, _float(name, getattr(self, name)))
        for name in ("heading", "yaw_rate"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _float(name, getattr(self, name)))


@dataclass(frozen=True)
class Command:
    """The controller's output for one cycle.

    Attributes:
      stamp: time of the inputs it was computed from, s.
      accel: m/s^2 (negative: braking); steer: road-wheel angle, rad.
      brake: True for a stop the controller decided on (no obstacle sensor, no localisation,
        watchdog); the actuators then brake at ``-accel``.
      enable: False asks the actuators to release control (the loop's fault path).
      feasible: the safety filter met its constraint (False: least-violation command).
      status: ``"ok"``, ``"infeasible"``, ``"stop:<why>"``, ``"watchdog"``...
    """

    stamp: float
    accel: float
    steer: float
    brake: bool = False
    enable: bool = True
    feasible: bool = True
    status: str = "ok"


# ----------------------------------------------------------------------------- checks


def _finite(*xs: float | None) -> bool:
    for x in xs:  # (a loop, not all(...): this runs for every message of every cycle)
        if x is not None and not math.isfinite(x):
            return False
    return True


def _check_position(p: tuple[float, float], lim: Limits) -> str | None:
    if not _finite(*p):
        return "non_finite"
    if max(abs(p[0]), abs(p[1])) > lim.position:
        return "absurd_position"
    return None


def _check_cov(c, lim: Limits) -> str | None:
    (a, b), (b2, d) = c
    if not _finite(a, b, b2, d):
        return "non_finite"
    scale = max(abs(a), abs(d), abs(b), abs(b2), 1e-300)
    if abs(b - b2) > 1e-9 * scale or not (a > 0 and a * d - b * b2 > 0):
        return "covariance_not_spd"
    if max(a, d) > lim.std**2:
        return "absurd_covariance"
    return None


def reject_reason(
    msg: Detection | GnssFix | VehicleFeedback, limits: Limits = LIMITS
) -> str | None:
    """None if ``msg`` is usable, else a short reason code (see the module docstring)."""
    lim = limits
    if not _finite(msg.stamp):
        return "non_finite"
    if abs(msg.stamp) > lim.stamp:
        return "absurd_stamp"
    if isinstance(msg, Detection):
        if msg.sensor not in SENSORS:
            return "unknown_sensor"
        oid = msg.object_id
        if isinstance(oid, bool) or not isinstance(oid, int) or not 0 <= oid <= lim.object_id:
            return "bad_object_id"
        return _check_position(msg.position, lim) or _check_cov(msg.covariance, lim)
    if isinstance(msg, GnssFix):
        if not _finite(msg.std, msg.heading):
            return "non_finite"
        if msg.std is not None and not 0.0 < msg.std <= lim.std:
            return "absurd_std"
        if msg.heading is not None and abs(msg.heading) > lim.heading:
            return "absurd_heading"
        return _check_position(msg.position, lim)
    if isinstance(msg, VehicleFeedback):
        if not _finite(msg.speed, msg.steering, msg.heading, msg.yaw_rate):
            return "non_finite"
        if not lim.speed_min <= msg.speed <= lim.speed_max:
            return "absurd_speed"
        if abs(msg.steering) > lim.steering:
            return "absurd_steering"
        if msg.heading is not None and abs(msg.heading) > lim.heading:
            return "absurd_heading"
        if msg.yaw_rate is not None and abs(msg.yaw_rate) > lim.yaw_rate:
            return "absurd_yaw_rate"
        return None
    return "unknown_type"


def validate(msg, limits: Limits = LIMITS):
    """Return ``msg`` if usable, else raise :class:`InvalidMessage` with the reason."""
    reason = reject_reason(msg, limits)
    if reason is not None:
        raise InvalidMessage(reason, f"{type(msg).__name__} rejected: {msg}")
    return msg


# ----------------------------------------------------------------------------- (de)serialising

_TYPES = {c.__name__: c for c in (Detection, GnssFix, VehicleFeedback, Command)}


def message_to_dict(msg) -> dict[str, Any]:
    """``{"type": <class name>, **fields}`` (JSON-ready; floats round-trip exactly via repr)."""
    d = {f.name: getattr(msg, f.name) for f in fields(msg)}  # (flat fields: no deep copy)
    for k, v in d.items():
        if isinstance(v, tuple):
            d[k] = [list(r) if isinstance(r, tuple) else r for r in v]
    return {"type": type(msg).__name__, **d}


def message_from_dict(d: dict[str, Any]):
    """Inverse of :func:`message_to_dict`."""
    d = dict(d)
    cls = _TYPES.get(d.pop("type", None))
    if cls is None:
        raise InvalidMessage("unknown_type", f"no message type in {d!r}")
    return cls(**d)
