"""The topic mapping: which ROS 2 topic is which controller input, frames, clock, outputs.

A TOML file (``wbjax/rt/ros2/data/topics.toml`` is the shipped example, the topics of
``wbjax bag export``)::

    [frame]
    local = "map"          # frame_id of the positions (a pose or detection in another frame
                           # is skipped and counted as "frame:<id>"); "" accepts any frame
    origin = { latitude = 48.1, longitude = 11.5, altitude = 520.0 }
                           # ENU origin of NavSatFix fixes; absent: the first valid fix
    heading_offset = 0.0   # rad added to every yaw read (odometry, INS pose): the yaw of the
                           # odometry frame's x axis against east

    [time]
    rate_hz = 20.0         # the controller's ticks; absent: the vehicle config's [loop] rate_hz
    start_ns = 0           # the first tick (ns); absent: the earliest header stamp

    [output]
    frame_id = "base_link" # header.frame_id of the commands
    command = "/wbjax/cmd" # ackermann_msgs/msg/AckermannDriveStamped
    prefix = "/wbjax"      # diagnostics, u_nom, obstacle, ego, ... under this

    [[input]]
    topic = "/gnss/fix"
    role = "gnss"          # sensor_msgs/msg/NavSatFix, or a local pose as
                           # geometry_msgs/msg/PoseWithCovarianceStamped (heading = true also
                           # takes its yaw, for an INS)
    [[input]]
    topic = "/odom"
    role = "odometry"      # nav_msgs/msg/Odometry: speed = twist.linear.x, heading = pose yaw
    [[input]]
    topic = "/perception/lidar/obstacle"
    role = "detection"     # geometry_msgs/msg/PoseWithCovarianceStamped of one sensor
    sensor = "lidar"
    [[input]]
    topic = "/perception/objects"
    role = "detections"    # vision_msgs/msg/Detection3DArray
    ids = { "lidar-7" = "lidar", "cam-2" = "camera" }    # Detection3D.id -> sensor
    # or: sensor = "camera" (every detection of the array), with id = "..." to pick one object

Every ``[[input]]`` may give ``type`` (default by role: NavSatFix, Odometry,
PoseWithCovarianceStamped, Detection3DArray; a bag's own type is checked against it) and
``std`` (m: used when a message's covariance is all zero; without it such a message is skipped).

Conversions (:class:`Inputs`), all stamps from ``header.stamp`` (never a bag's receive time):

* **NavSatFix** -> ``GnssFix``: (east, north) of :class:`wbjax.rt.ros2.geo.LocalFrame` around
  the origin; ``std = sqrt(max(C_ee, C_nn))`` of ``position_covariance`` (the larger axis: the
  controller's fix is isotropic, and this errs on the safe side), None when
  ``position_covariance_type`` is UNKNOWN (the controller's ``sigma_gps``); skipped when
  ``status.status < 0`` (no fix).
* **PoseWithCovarianceStamped** (GNSS) -> ``GnssFix``: (x, y), ``std = sqrt(max(C_xx, C_yy))``;
  (detection) -> ``Detection``: (x, y) and the (x, y) block of the 6 x 6 covariance.
* **Odometry** -> ``VehicleFeedback``: ``speed = twist.twist.linear.x`` (forward, body frame),
  ``heading = yaw(pose.pose.orientation) + heading_offset``, ``yaw_rate = twist.twist.angular.z``,
  ``steering = 0`` (Odometry has none; the controller does not use the measured steering).
* **Detection3DArray** -> one ``Detection`` per mapped detection: the pose and covariance of
  its highest-score hypothesis (``results``), or ``bbox.center`` with ``std`` when it has none.

The controller's clock (:class:`TickClock`): tick k is at ``start_ns + round(k 1e9 / rate_hz)``
and at controller time ``k / rate_hz`` (``k * period``, as ``wbjax sil`` counts); a stamp
between ticks j and j + 1 is ``j * period + (ns - tick_ns(j)) / 1e9``. A message belongs to the
first tick at or after its stamp (compared in integer nanoseconds).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

from wbjax.rt.messages import SENSORS, Detection, GnssFix, VehicleFeedback
from wbjax.rt.ros2.geo import LocalFrame

__all__ = [
    "DEFAULT_TOPICS_TOML",
    "DEFAULT_TYPES",
    "ROLES",
    "TopicConfigError",
    "InputTopic",
    "OutputTopics",
    "TopicMap",
    "TickClock",
    "Inputs",
    "load_topic_map",
    "topic_map_from_dict",
]

DEFAULT_TOPICS_TOML = Path(__file__).parent / "data" / "topics.toml"

ROLES = ("gnss", "odometry", "detection", "detections")
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
DETECTION3D_ARRAY = "vision_msgs/msg/Detection3DArray"
DEFAULT_TYPES = {
    "gnss": NAVSATFIX,
    "odometry": ODOMETRY,
    "detection": POSE_COV,
    "detections": DETECTION3D_ARRAY,
}
ALLOWED_TYPES = {
    "gnss": (NAVSATFIX, POSE_COV),
    "odometry": (ODOMETRY,),
    "detection": (POSE_COV,),
    "detections": (DETECTION3D_ARRAY,),
}


class TopicConfigError(ValueError):
    """A bad topic mapping; the message names the key."""


class InputTopic(NamedTuple):
    """One ``[[input]]``: topic, role, ROS type, sensor / id mapping, fallback std, heading."""

    topic: str
    role: str
    type: str
    sensor: str | None = None
    id: str | None = None
    ids: dict[str, str] = {}
    std: float | None = None
    heading: bool = False


class OutputTopics(NamedTuple):
    """``[output]``: the command topic, the prefix of the other outputs, the command frame."""

    command: str = "/wbjax/cmd"
    prefix: str = "/wbjax"
    frame_id: str = "base_link"


class TopicMap(NamedTuple):
    """A loaded topic mapping (see the module docstring)."""

    inputs: tuple[InputTopic, ...]
    local_frame: str = "map"
    origin: LocalFrame | None = None
    heading_offset: float = 0.0
    rate_hz: float | None = None
    start_ns: int | None = None
    output: OutputTopics = OutputTopics()

    def by_topic(self) -> dict[str, InputTopic]:
        return {i.topic: i for i in self.inputs}


def _keys(where: str, table: Any, known: tuple[str, ...]) -> dict:
    if not isinstance(table, dict):
        raise TopicConfigError(f"{where}: expected a table, got {table!r}")
    for k in table:
        if k not in known:
            raise TopicConfigError(f"{where}.{k}: unknown key (known: {', '.join(known)})")
    return table


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise TopicConfigError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _string(where: str, v: Any) -> str:
    if not isinstance(v, str):
        raise TopicConfigError(f"{where}: expected a string, got {v!r}")
    return v


def _topic_name(where: str, v: Any) -> str:
    name = _string(where, v)
    if not name.startswith("/") or len(name) < 2 or " " in name:
        raise TopicConfigError(f"{where}: a ROS topic name starts with '/', got {name!r}")
    return name


def _sensor(where: str, v: Any) -> str:
    name = _string(where, v)
    if name not in SENSORS:
        raise TopicConfigError(f"{where}: unknown sensor {name!r} (known: {', '.join(SENSORS)})")
    return name


def topic_map_from_dict(raw: dict[str, Any], where: str = "") -> TopicMap:
    """Build and check a :class:`TopicMap` from the TOML's tables (errors name the key).

    Only the sections of a topic mapping are read (``frame``, ``time``, ``output``, ``input``);
    others are left to the caller (a node config holds more)."""
    pre = f"{where}." if where else ""
    fr = _keys(f"{pre}frame", raw.get("frame", {}), ("local", "origin", "heading_offset"))
    origin = None
    if "origin" in fr:
        o = _keys(f"{pre}frame.origin", fr["origin"], ("latitude", "longitude", "altitude"))
        for k in ("latitude", "longitude"):
            if k not in o:
                raise TopicConfigError(f"{pre}frame.origin.{k}: missing")
        lat = _number(f"{pre}frame.origin.latitude", o["latitude"])
        lon = _number(f"{pre}frame.origin.longitude", o["longitude"])
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise TopicConfigError(f"{pre}frame.origin: latitude/longitude out of range")
        origin = LocalFrame(lat, lon, _number(f"{pre}frame.origin.altitude", o.get("altitude", 0)))
    tm = _keys(f"{pre}time", raw.get("time", {}), ("rate_hz", "start_ns"))
    rate = None
    if "rate_hz" in tm:
        rate = _number(f"{pre}time.rate_hz", tm["rate_hz"])
        if not rate > 0:
            raise TopicConfigError(f"{pre}time.rate_hz: must be > 0, got {rate!r}")
    start = tm.get("start_ns")
    if start is not None and (isinstance(start, bool) or not isinstance(start, int)):
        raise TopicConfigError(f"{pre}time.start_ns: expected an integer (ns), got {start!r}")
    out = _keys(f"{pre}output", raw.get("output", {}), OutputTopics._fields)
    output = OutputTopics(
        command=_topic_name(f"{pre}output.command", out.get("command", "/wbjax/cmd")),
        prefix=_topic_name(f"{pre}output.prefix", out.get("prefix", "/wbjax")).rstrip("/"),
        frame_id=_string(f"{pre}output.frame_id", out.get("frame_id", "base_link")),
    )
    items = raw.get("input", [])
    if not isinstance(items, list) or not items:
        raise TopicConfigError(f"{pre}input: expected one or more [[input]] tables")
    inputs, seen = [], set()
    for i, item in enumerate(items):
        w = f"{pre}input[{i}]"
        t = _keys(w, item, InputTopic._fields)
        if "topic" not in t or "role" not in t:
            raise TopicConfigError(f"{w}: needs topic and role")
        topic = _topic_name(f"{w}.topic", t["topic"])
        if topic in seen:
            raise TopicConfigError(f"{w}.topic: {topic} is mapped twice")
        seen.add(topic)
        role = _string(f"{w}.role", t["role"])
        if role not in ROLES:
            raise TopicConfigError(f"{w}.role: unknown role {role!r} (known: {', '.join(ROLES)})")
        typ = _string(f"{w}.type", t.get("type", DEFAULT_TYPES[role]))
        if typ not in ALLOWED_TYPES[role]:
            raise TopicConfigError(
                f"{w}.type: role {role} takes {' or '.join(ALLOWED_TYPES[role])}, got {typ!r}"
            )
        sensor = _sensor(f"{w}.sensor", t["sensor"]) if "sensor" in t else None
        ids = {}
        if "ids" in t:
            if not isinstance(t["ids"], dict) or not t["ids"]:
                raise TopicConfigError(f"{w}.ids: expected a table of detection id = sensor")
            ids = {k: _sensor(f"{w}.ids.{k}", v) for k, v in t["ids"].items()}
        if role == "detection" and sensor is None:
            raise TopicConfigError(f"{w}.sensor: role detection needs the sensor it comes from")
        if role == "detections" and (sensor is None) == (not ids):
            raise TopicConfigError(f"{w}: role detections needs either sensor or ids (not both)")
        if role not in ("detection", "detections") and (sensor is not None or ids):
            raise TopicConfigError(f"{w}: sensor/ids only apply to detection topics")
        std = None
        if "std" in t:
            std = _number(f"{w}.std", t["std"])
            if not std > 0:
                raise TopicConfigError(f"{w}.std: must be > 0, got {std!r}")
        heading = t.get("heading", False)
        if not isinstance(heading, bool):
            raise TopicConfigError(f"{w}.heading: expected true or false, got {heading!r}")
        if heading and not (role == "gnss" and typ == POSE_COV):
            raise TopicConfigError(f"{w}.heading: only for a gnss topic of {POSE_COV}")
        oid = _string(f"{w}.id", t["id"]) if "id" in t else None
        if oid is not None and role != "detections":
            raise TopicConfigError(f"{w}.id: only for role detections")
        inputs.append(InputTopic(topic, role, typ, sensor, oid, ids, std, heading))
    if not any(i.role == "gnss" for i in inputs) or not any(i.role == "odometry" for i in inputs):
        raise TopicConfigError(f"{pre}input: needs a gnss and an odometry topic")
    if not any(i.role in ("detection", "detections") for i in inputs):
        raise TopicConfigError(f"{pre}input: needs at least one detection(s) topic")
    return TopicMap(
        inputs=tuple(inputs),
        local_frame=_string(f"{pre}frame.local", fr.get("local", "map")),
        origin=origin,
        heading_offset=_number(f"{pre}frame.heading_offset", fr.get("heading_offset", 0.0)),
        rate_hz=rate,
        start_ns=start,
        output=output,
    )


def load_topic_map(path: str | Path) -> TopicMap:
    """Read and check a topic-mapping TOML (see the module docstring)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as e:
        raise TopicConfigError(f"{path}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise TopicConfigError(f"{path}: not valid TOML: {e}") from None
    for k in raw:
        if k not in ("frame", "time", "output", "input"):
            raise TopicConfigError(f"{k}: unknown section (known: frame, time, output, input)")
    return topic_map_from_dict(raw)


# ----------------------------------------------------------------------------- the clock


class TickClock:
    """Integer-nanosecond stamps <-> the controller's seconds (see the module docstring)."""

    def __init__(self, start_ns: int, rate_hz: float) -> None:
        self.start_ns, self.rate_hz = int(start_ns), float(rate_hz)
        self.period = 1.0 / self.rate_hz

    def tick_ns(self, k: int) -> int:
        """Stamp of tick k, ns."""
        return self.start_ns + round(k * 1e9 / self.rate_hz)

    def tick_time(self, k: int) -> float:
        """Controller time of tick k, s (``k * period``)."""
        return k * self.period

    def tick_at_or_after(self, ns: int) -> int:
        """The first tick whose stamp is >= ``ns``."""
        k = math.ceil((ns - self.start_ns) * self.rate_hz / 1e9)
        while k > 0 and self.tick_ns(k - 1) >= ns:
            k -= 1
        while self.tick_ns(k) < ns:
            k += 1
        return k

    def seconds(self, ns: int) -> float:
        """Controller time of the stamp ``ns`` (exactly ``j * period`` on tick j)."""
        k = self.tick_at_or_after(ns)
        if self.tick_ns(k) != ns:
            k -= 1
        return k * self.period + (ns - self.tick_ns(k)) / 1e9


# ----------------------------------------------------------------------------- conversions


def _frame_ok(tmap: TopicMap, frame_id: str) -> bool:
    return not tmap.local_frame or frame_id == tmap.local_frame


def _isotropic_std(cxx: float, cyy: float) -> float | None:
    v = max(cxx, cyy)
    return math.sqrt(v) if v > 0 else None


def _yaw(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


class Inputs:
    """ROS messages of the mapped topics -> controller messages; skipped ones counted.

    ``convert(topic, msg)`` returns ``[(stamp_ns, message), ...]`` (the controller message's
    stamp from ``clock.seconds(stamp_ns)``) and counts what it skipped in ``skipped``
    (``"<topic>:<reason>"``). The ENU origin, when the mapping has none, is the first valid
    NavSatFix (then ``origin`` is set and stays).
    """

    def __init__(self, tmap: TopicMap, clock: TickClock) -> None:
        self.tmap, self.clock = tmap, clock
        self.topics = tmap.by_topic()
        self.origin: LocalFrame | None = tmap.origin
        self.skipped: dict[str, int] = {}

    def _skip(self, topic: str, reason: str) -> list:
        key = f"{topic}:{reason}"
        self.skipped[key] = self.skipped.get(key, 0) + 1
        return []

    def convert(self, topic: str, msg: Any) -> list[tuple[int, Any]]:
        """The controller messages in ``msg`` of the mapped ``topic``."""
        spec = self.topics[topic]
        ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        t = self.clock.seconds(ns)
        off = self.tmap.heading_offset
        if spec.role == "gnss" and spec.type == NAVSATFIX:
            if msg.status.status < 0:
                return self._skip(topic, "no_fix")
            lat, lon, alt = float(msg.latitude), float(msg.longitude), float(msg.altitude)
            if not all(math.isfinite(v) for v in (lat, lon, alt)):
                return self._skip(topic, "non_finite")
            if self.origin is None:
                self.origin = LocalFrame(lat, lon, alt)
            e, n, _ = self.origin.enu(lat, lon, alt)
            c = msg.position_covariance
            std = None
            if msg.position_covariance_type != 0:
                std = _isotropic_std(float(c[0]), float(c[4]))
            std = spec.std if std is None and spec.std is not None else std
            return [(ns, GnssFix(t, (e, n), std, None))]
        if spec.role == "odometry":
            tw = msg.twist.twist
            heading = _yaw(msg.pose.pose.orientation) + off
            return [(ns, VehicleFeedback(t, tw.linear.x, 0.0, heading, tw.angular.z))]
        if spec.role in ("gnss", "detection"):  # PoseWithCovarianceStamped
            if not _frame_ok(self.tmap, msg.header.frame_id):
                return self._skip(topic, f"frame:{msg.header.frame_id}")
            p = msg.pose.pose.position
            c = msg.pose.covariance
            if spec.role == "gnss":
                std = _isotropic_std(float(c[0]), float(c[7]))
                std = spec.std if std is None else std
                heading = _yaw(msg.pose.pose.orientation) + off if spec.heading else None
                return [(ns, GnssFix(t, (p.x, p.y), std, heading))]
            cov = self._cov(spec, c)
            if cov is None:
                return self._skip(topic, "no_covariance")
            return [(ns, Detection(spec.sensor, t, (p.x, p.y), cov))]
        # Detection3DArray
        out = []
        for det in msg.detections:
            did = getattr(det, "id", "")  # (vision_msgs before 4.x has no id)
            sensor = spec.ids.get(did) if spec.ids else spec.sensor
            if sensor is None or (spec.id is not None and did != spec.id):
                self._skip(topic, "unmapped_id")
                continue
            if not _frame_ok(self.tmap, det.header.frame_id or msg.header.frame_id):
                self._skip(topic, f"frame:{det.header.frame_id}")
                continue
            d_ns = ns_of_header(det.header) or ns
            if det.results:
                best = max(det.results, key=lambda r: getattr(r.hypothesis, "score", 0.0))
                p, cov = best.pose.pose.position, self._cov(spec, best.pose.covariance)
            else:
                p, cov = det.bbox.center.position, self._cov(spec, [0.0] * 36)
            if cov is None:
                self._skip(topic, "no_covariance")
                continue
            out.append((d_ns, Detection(sensor, self.clock.seconds(d_ns), (p.x, p.y), cov)))
        return out

    @staticmethod
    def _cov(spec: InputTopic, c) -> tuple | None:
        (a, b), (b2, d) = (float(c[0]), float(c[1])), (float(c[6]), float(c[7]))
        if a == b == b2 == d == 0.0:
            if spec.std is None:
                return None
            v = spec.std**2
            return ((v, 0.0), (0.0, v))
        return ((a, b), (b2, d))


def ns_of_header(h: Any) -> int:
    """Integer nanoseconds of a header's stamp (0 for an unset stamp)."""
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)
