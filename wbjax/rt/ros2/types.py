"""ROS 2 message types, CDR, stamps and orientation, through ``rosbags`` (no ROS install).

:func:`typestore` is rosbags' store of the standard ROS 2 interfaces (``std_msgs``,
``geometry_msgs``, ``sensor_msgs``, ``nav_msgs``, ``diagnostic_msgs``, ...; ``Stores.LATEST``)
plus the two packages wbjax uses that are not among them, declared here from their published
interface definitions (field names and types only, which fix the CDR layout):

* ``ackermann_msgs`` (ROS 2 release 2.x, BSD licence): ``AckermannDrive`` (five ``float32``:
  ``steering_angle`` rad, ``steering_angle_velocity`` rad/s, ``speed`` m/s, ``acceleration``
  m/s^2, ``jerk`` m/s^3) and ``AckermannDriveStamped`` (``header``, ``drive``);
* ``vision_msgs`` (ROS 2 release 4.x, Apache-2.0, the layout of Humble and later):
  ``ObjectHypothesis``, ``ObjectHypothesisWithPose``, ``BoundingBox3D``, ``Detection3D``,
  ``Detection3DArray``.

Stamps: ``builtin_interfaces/Time`` is ``(sec: int32, nanosec: uint32)``; :func:`ns_of` and
:func:`time_of` convert to and from integer nanoseconds exactly.

Orientation: the controller's heading is the yaw ``psi`` of a quaternion ``(x, y, z, w)``,
``psi = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))`` (:func:`yaw_of`, the ZYX yaw as in
``tf_transformations.euler_from_quaternion``). :func:`quaternion_of_yaw` returns the pure-yaw
quaternion ``(0, 0, sin(psi/2), cos(psi/2))``, nudged by a few units in the last place where
that makes :func:`yaw_of` give back exactly ``psi`` (so a log written to a bag and read back
reproduces the controller's input bit for bit); it reports whether it succeeded.
"""

from __future__ import annotations

import functools
import math
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

__all__ = [
    "EXTRA_TYPES",
    "Typestore",
    "typestore",
    "msgdef",
    "serialize",
    "deserialize",
    "ns_of",
    "time_of",
    "header",
    "yaw_of",
    "quaternion_of_yaw",
    "cov2_of_cov6",
    "cov6_of_cov2",
]

EXTRA_TYPES: dict[str, str] = {
    "ackermann_msgs/msg/AckermannDrive": (
        "float32 steering_angle\n"
        "float32 steering_angle_velocity\n"
        "float32 speed\n"
        "float32 acceleration\n"
        "float32 jerk\n"
    ),
    "ackermann_msgs/msg/AckermannDriveStamped": (
        "std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n"
    ),
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": (
        "std_msgs/Header header\n"
        "vision_msgs/ObjectHypothesisWithPose[] results\n"
        "vision_msgs/BoundingBox3D bbox\n"
        "string id\n"
    ),
    "vision_msgs/msg/Detection3DArray": (
        "std_msgs/Header header\nvision_msgs/Detection3D[] detections\n"
    ),
}
"""Interface definitions (``.msg`` text) of the types not in rosbags' standard store."""

Typestore = Any  # rosbags.typesys.store.Typestore


@functools.cache
def typestore() -> Typestore:
    """rosbags' ``Stores.LATEST`` plus :data:`EXTRA_TYPES` (built once)."""
    ts = get_typestore(Stores.LATEST)
    types: dict = {}
    for name, text in EXTRA_TYPES.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def msgdef(typename: str) -> str:
    """The ``ros2msg`` schema text of ``typename`` (its fields, then each nested type's)."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def serialize(msg: Any, typename: str) -> bytes:
    """CDR (little-endian, with the 4-byte encapsulation header) of a rosbags message."""
    return bytes(typestore().serialize_cdr(msg, typename))


def deserialize(data: bytes, typename: str) -> Any:
    """The rosbags message of CDR ``data``."""
    return typestore().deserialize_cdr(data, typename)


# ----------------------------------------------------------------------------- stamps


def ns_of(stamp: Any) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time`` (anything with sec, nanosec)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def time_of(ns: int) -> Any:
    """``builtin_interfaces/msg/Time`` of integer nanoseconds (floor seconds, nanosec >= 0)."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def header(ns: int, frame_id: str) -> Any:
    """``std_msgs/msg/Header`` at integer nanoseconds ``ns``."""
    return typestore().types["std_msgs/msg/Header"](stamp=time_of(ns), frame_id=frame_id)


# ----------------------------------------------------------------------------- orientation


def yaw_of(x: float, y: float, z: float, w: float) -> float:
    """ZYX yaw of the quaternion ``(x, y, z, w)``, rad in (-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _ladder(v: float, n: int) -> list[float]:
    """``v`` and its ``n`` floating-point neighbours on each side, nearest first."""
    out, up, down = [v], v, v
    for _ in range(n):
        up, down = math.nextafter(up, math.inf), math.nextafter(down, -math.inf)
        out += [up, down]
    return out


def quaternion_of_yaw(psi: float, ulps: int = 24) -> tuple[tuple[float, float, float, float], bool]:
    """``((0, 0, z, w), exact)``: the yaw-only quaternion of ``psi`` (rad).

    ``z = sin(psi/2)``, ``w = cos(psi/2)``, each moved by at most ``ulps`` units in the last
    place (so ``z^2 + w^2 = 1`` to ~1e-14) to the first pair, nearest first, for which
    :func:`yaw_of` returns ``psi`` exactly; ``exact`` False when there is none (then the plain
    pair, whose yaw is within ~1e-15 rad of ``psi``). Near ``|psi| = pi/2`` the yaw formula
    is coarse in ``z`` and some headings have no exact pair within 24 ulps.
    """
    psi = float(psi)
    z0, w0 = math.sin(0.5 * psi), math.cos(0.5 * psi)
    if yaw_of(0.0, 0.0, z0, w0) == psi:
        return (0.0, 0.0, z0, w0), True
    zs, ws = _ladder(z0, ulps), _ladder(w0, ulps)
    for ring in range(1, ulps + 1):  # pairs with max(|dz|, |dw|) = ring ulps, in rings
        lo, hi = 2 * ring - 1, 2 * ring + 1
        for i in range(hi):
            for j in range(hi):
                if i < lo and j < lo:
                    continue
                if yaw_of(0.0, 0.0, zs[i], ws[j]) == psi:
                    return (0.0, 0.0, zs[i], ws[j]), True
    return (0.0, 0.0, z0, w0), False


# ----------------------------------------------------------------------------- covariance


def cov2_of_cov6(cov: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """The (x, y) block of a row-major 6 x 6 pose covariance (elements 0, 1, 6, 7)."""
    c = [float(v) for v in cov]
    return (c[0], c[1]), (c[6], c[7])


def cov6_of_cov2(cov2, yaw_var: float = 0.0) -> list[float]:
    """A row-major 6 x 6 pose covariance with ``cov2`` as its (x, y) block and ``yaw_var`` at
    the yaw element (35); the rest zero."""
    out = [0.0] * 36
    (a, b), (c, d) = cov2
    out[0], out[1], out[6], out[7] = float(a), float(b), float(c), float(d)
    out[35] = float(yaw_var)
    return out
