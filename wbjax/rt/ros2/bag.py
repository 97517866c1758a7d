"""``wbjax bag run``: the vehicle controller over a recorded rosbag2; ``wbjax bag export``: a
vehicle or SIL log as a rosbag2 of standard messages.

**run** (:func:`run_bag`). The bag (a rosbag2 directory, MCAP or sqlite3, or a bare ``.mcap`` /
``.db3`` file; read by rosbags with the bag's own message definitions, else the standard ones
and :data:`wbjax.rt.ros2.types.EXTRA_TYPES`) is read whole; every message of a mapped topic
(:mod:`wbjax.rt.ros2.topics`) becomes controller messages stamped by its **header stamp** (the
bag's receive times are not used), in stamp order. The controller (the ``[controller]`` of a
``vehicle.toml``) then ticks at ``rate_hz`` from the first tick (``[time] start_ns``, else the
earliest stamp) to the last stamp: tick k gets the messages stamped in
``(tick_ns(k - 1), tick_ns(k)]`` (all detections; of several fixes or odometry messages the
newest valid one, as ``rt.loop.VehicleLoop`` gathers a cycle) and runs ``Controller.step`` at
controller time ``k / rate_hz``. Each tick's command and diagnostics
(:mod:`wbjax.rt.ros2.outputs`) go to the output MCAP at ``tick_ns(k)``; with ``log``, also a
JSON Lines log in the format of ``wbjax vehicle --log`` (``wbjax replay`` re-runs it).
Messages stamped before the first tick are dropped (counted ``before_start``).

**export** (:func:`export_log`). Each cycle's inputs of a ``wbjax vehicle`` / ``wbjax sil --logs``
log become messages stamped ``start_ns + round(stamp * 1e9)``: detections on
``/perception/<sensor>/obstacle`` (PoseWithCovarianceStamped, frame ``map``), the fix on
``/gnss/pose`` (PoseWithCovarianceStamped, covariance ``std^2``) or ``/gnss/fix`` (NavSatFix
around ``origin``), odometry on ``/odom`` (Odometry: heading as the quaternion of
:func:`wbjax.rt.ros2.types.quaternion_of_yaw`, speed as ``twist.linear.x``); the bag's
receive time is the stamp plus ``receive_delay_ns``. The mapping that reads it back is written
beside it (:func:`export_topics_toml`). A log exported with ``gnss="pose"`` and run again gives
the log's commands exactly (tested on a SIL run).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from wbjax.outputs import atomic_write_text
from wbjax.rt import messages as msgs
from wbjax.rt.controller import Controller, ControllerConfig, StepInputs, config_to_dict
from wbjax.rt.messages import Command, Detection, GnssFix, VehicleFeedback
from wbjax.rt.ros2.geo import LocalFrame
from wbjax.rt.ros2.mcap_log import Ros2McapWriter
from wbjax.rt.ros2.outputs import Cycle, cycle_messages, rosbags_factory
from wbjax.rt.ros2.topics import TickClock, TopicMap
from wbjax.rt.ros2.types import quaternion_of_yaw, serialize, typestore

__all__ = [
    "BagError",
    "BagRunResult",
    "ExportResult",
    "run_bag",
    "read_inputs",
    "export_log",
    "export_topics_toml",
]


class BagError(ValueError):
    """A bag that cannot be run with this mapping (missing topic, wrong type, unreadable)."""


class BagRunResult(NamedTuple):
    """What a run did: ticks, message counts, statuses, skipped and rejected messages."""

    ticks: int
    messages: int
    start_ns: int
    origin: tuple[float, float, float] | None
    statuses: dict[str, int]
    skipped: dict[str, int]
    rejected: dict[str, int]
    controller_errors: int
    out: str


def read_inputs(bag: str | Path, tmap: TopicMap) -> tuple[list[tuple[str, int, Any]], int]:
    """``([(topic, header_ns, msg)], count)`` of the mapped topics, in the bag's order.

    Raises:
      BagError: the bag cannot be opened, a mapped topic is missing or has another type.
    """
    path = Path(bag)
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as e:  # rosbags raises several kinds (missing, unreadable, bad metadata)
        raise BagError(f"{path}: cannot open as a rosbag2: {type(e).__name__}: {e}") from None
    try:
        conns = {}
        for c in reader.connections:
            conns.setdefault(c.topic, []).append(c)
        want = []
        for spec in tmap.inputs:
            if spec.topic not in conns:
                have = ", ".join(sorted(conns)) or "none"
                raise BagError(f"{path}: topic {spec.topic} is not in the bag (topics: {have})")
            for c in conns[spec.topic]:
                if c.msgtype != spec.type:
                    raise BagError(
                        f"{path}: topic {spec.topic} is {c.msgtype}; the mapping expects "
                        f"{spec.type} (set type = ... in its [[input]])"
                    )
                want.append(c)
        out = []
        for c, _, raw in reader.messages(connections=want):
            msg = reader.deserialize(raw, c.msgtype)
            st = msg.header.stamp
            out.append((c.topic, int(st.sec) * 1_000_000_000 + int(st.nanosec), msg))
        return out, len(out)
    finally:
        reader.close()


def _newest(xs: list) -> Any:
    ok = [x for x in xs if msgs.reject_reason(x) is None]
    return max(ok or xs, key=lambda x: x.stamp) if xs else None


def _log_line(fh, record: dict) -> None:
    fh.write(json.dumps(record) + "\n")


def run_bag(
    bag: str | Path,
    tmap: TopicMap,
    controller: ControllerConfig,
    out: str | Path,
    *,
    rate_hz: float = 20.0,
    log: str | Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> BagRunResult:
    """Run the controller over ``bag`` and write its outputs to the MCAP ``out``.

    Args:
      bag: the rosbag2 (directory or storage file).
      tmap: the topic mapping (its ``[time] rate_hz`` overrides ``rate_hz``).
      controller: the controller's settings.
      out: the output ``.mcap``.
      rate_hz: tick rate when the mapping gives none.
      log: optional JSON Lines log (``wbjax replay``-able).
      progress: called as ``progress(tick, ticks)``.
    """
    from wbjax.rt.ros2.topics import Inputs

    rate = tmap.rate_hz or float(rate_hz)
    raw, n = read_inputs(bag, tmap)
    if not raw:
        raise BagError(f"{bag}: no messages on the mapped topics")
    start = tmap.start_ns if tmap.start_ns is not None else min(ns for _, ns, _ in raw)
    clock = TickClock(start, rate)
    conv = Inputs(tmap, clock)
    converted: list[tuple[int, int, Any]] = []  # (ns, order, message)
    raw.sort(key=lambda r: r[1])  # stamp order (stable: the bag's order among equal stamps)
    for topic, _, m in raw:
        for ns, x in conv.convert(topic, m):
            if ns < start:
                conv.skipped["before_start"] = conv.skipped.get("before_start", 0) + 1
                continue
            converted.append((ns, len(converted), x))
    converted.sort(key=lambda r: (r[0], r[1]))
    ticks = clock.tick_at_or_after(converted[-1][0]) + 1 if converted else 0
    ctl = Controller(controller)
    f = rosbags_factory()
    statuses: dict[str, int] = {}
    errors = 0
    out = Path(out)
    log_fh = None
    if log is not None:
        Path(log).parent.mkdir(parents=True, exist_ok=True)
        log_fh = Path(log).open("w")
        _log_line(
            log_fh,
            {
                "type": "header",
                "controller": config_to_dict(ctl.config),
                "rate_hz": rate,
                "source": "wbjax bag run",
                "bag": str(bag),
                "start_ns": start,
            },
        )
    i = 0
    try:
        with Ros2McapWriter(out) as w:
            for k in range(ticks):
                t, tick_ns = clock.tick_time(k), clock.tick_ns(k)
                dets, fixes, fbs = [], [], []
                while i < len(converted) and converted[i][0] <= tick_ns:
                    x = converted[i][2]
                    {Detection: dets, GnssFix: fixes, VehicleFeedback: fbs}[type(x)].append(x)
                    i += 1
                inputs = StepInputs(t, tuple(dets), _newest(fixes), _newest(fbs))
                record, error = None, None
                try:
                    cmd = ctl.step(inputs)
                    record = ctl.last
                except Exception as e:  # as the loop: a controller error brakes, counted
                    errors += 1
                    error = f"{type(e).__name__}: {e}"
                    steer = float(ctl.state.u_prev[1])
                    cmd = Command(t, -ctl.config.stop_decel, steer, True, True, True, "watchdog")
                statuses[cmd.status] = statuses.get(cmd.status, 0) + 1
                cyc = Cycle(tick_ns, inputs, record, cmd, ctl.state, ctl.config, rate)
                for topic, typename, msg in cycle_messages(
                    f,
                    cyc,
                    prefix=tmap.output.prefix,
                    command_topic=tmap.output.command,
                    command_frame=tmap.output.frame_id,
                    local_frame=tmap.local_frame,
                ):
                    w.write(topic, typename, msg, tick_ns)
                if log_fh is not None:
                    _log_line(
                        log_fh,
                        {
                            "type": "cycle",
                            "k": k,
                            "inputs": inputs.to_dict(),
                            "record": None if record is None else record.to_dict(),
                            "controller_error": error,
                            "sent": msgs.message_to_dict(cmd),
                            "tick_ns": tick_ns,
                        },
                    )
                if progress is not None:
                    progress(k + 1, ticks)
        res = BagRunResult(
            ticks=ticks,
            messages=n,
            start_ns=start,
            origin=None if conv.origin is None else tuple(conv.origin),
            statuses=statuses,
            skipped=dict(conv.skipped),
            rejected=dict(ctl.state.rejected),
            controller_errors=errors,
            out=str(out),
        )
        if log_fh is not None:
            _log_line(log_fh, {"type": "footer", **res._asdict()})
        return res
    finally:
        if log_fh is not None:
            log_fh.close()


# ----------------------------------------------------------------------------- export


class ExportResult(NamedTuple):
    """What :func:`export_log` wrote: messages per topic, headings not exactly representable."""

    bag: str
    messages: dict[str, int]
    inexact_headings: int
    start_ns: int
    rate_hz: float


GNSS_POSE_TOPIC = "/gnss/pose"
GNSS_FIX_TOPIC = "/gnss/fix"
ODOM_TOPIC = "/odom"


def _detection_topic(sensor: str) -> str:
    return f"/perception/{sensor}/obstacle"


def export_topics_toml(
    gnss: str, rate_hz: float, start_ns: int, origin: LocalFrame | None = None
) -> str:
    """The topic mapping that reads an exported bag back (see :func:`export_log`)."""
    lines = [
        "# written by `wbjax bag export`: the topics of the exported bag",
        "[frame]",
        'local = "map"',
    ]
    if origin is not None:
        lines.append(
            f"origin = {{ latitude = {origin.latitude!r}, longitude = {origin.longitude!r}, "
            f"altitude = {origin.altitude!r} }}"
        )
    lines += ["", "[time]", f"rate_hz = {float(rate_hz)!r}", f"start_ns = {int(start_ns)}", ""]
    topic = GNSS_POSE_TOPIC if gnss == "pose" else GNSS_FIX_TOPIC
    typ = (
        "geometry_msgs/msg/PoseWithCovarianceStamped"
        if gnss == "pose"
        else ("sensor_msgs/msg/NavSatFix")
    )
    lines += ["[[input]]", f'topic = "{topic}"', 'role = "gnss"', f'type = "{typ}"', ""]
    lines += ["[[input]]", f'topic = "{ODOM_TOPIC}"', 'role = "odometry"', ""]
    for s in msgs.SENSORS:
        lines += [
            "[[input]]",
            f'topic = "{_detection_topic(s)}"',
            'role = "detection"',
            f'sensor = "{s}"',
            "",
        ]
    return "\n".join(lines)


def export_log(
    log: str | Path,
    out: str | Path,
    *,
    storage: str = "mcap",
    gnss: str = "pose",
    origin: LocalFrame | None = None,
    start_ns: int = 0,
    receive_delay_ns: int | Callable[[int], int] = 0,
    topics_toml: str | Path | None = None,
) -> ExportResult:
    """Write the inputs of a vehicle / SIL log as a rosbag2 directory ``out`` (see the module
    docstring).

    Args:
      log: a JSON Lines log of ``wbjax vehicle --log`` or ``wbjax sil --logs``.
      out: the bag directory to create (must not exist).
      storage: ``"mcap"`` or ``"sqlite3"``.
      gnss: ``"pose"`` (PoseWithCovarianceStamped on /gnss/pose) or ``"navsatfix"``
        (NavSatFix on /gnss/fix around ``origin``, which is then required).
      start_ns: the stamp (ns) of controller time 0.
      receive_delay_ns: added to a message's stamp for its receive time in the bag (an int, or
        a function of the message's index).
      topics_toml: where to write the mapping that reads it back (default: none).
    """
    from wbjax.rt.loop import read_log

    if storage not in ("mcap", "sqlite3"):
        raise ValueError(f"storage: 'mcap' or 'sqlite3', got {storage!r}")
    if gnss not in ("pose", "navsatfix"):
        raise ValueError(f"gnss: 'pose' or 'navsatfix', got {gnss!r}")
    if gnss == "navsatfix" and origin is None:
        raise ValueError("gnss='navsatfix' needs an origin (latitude, longitude, altitude)")
    header, cycles, _ = read_log(log)
    rate = float(header.get("rate_hz", 20.0))
    ts = typestore()
    T = ts.types
    f = rosbags_factory()
    delay = receive_delay_ns if callable(receive_delay_ns) else (lambda i: receive_delay_ns)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    counts: dict[str, int] = {}
    inexact = 0
    out = Path(out)
    with Writer(out, version=9, storage_plugin=plugin) as w:
        conns: dict[str, Any] = {}

        def put(topic: str, typename: str, msg: Any, ns: int) -> None:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typename, typestore=ts)
            i = sum(counts.values())
            w.write(conns[topic], int(ns + delay(i)), serialize(msg, typename))
            counts[topic] = counts.get(topic, 0) + 1

        def stamp_ns(stamp: float) -> int:
            return int(start_ns) + round(stamp * 1e9)

        def header_of(ns: int, frame: str) -> Any:
            sec, nanosec = divmod(ns, 1_000_000_000)
            return T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                frame_id=frame,
            )

        def pose_cov(ns: int, x: float, y: float, cov2) -> Any:
            from wbjax.rt.ros2.outputs import _pose_cov

            return _pose_cov(f, ns, "map", x, y, cov2)

        for rec in cycles:
            inputs = StepInputs.from_dict(rec["inputs"])
            for d in inputs.detections:
                ns = stamp_ns(d.stamp)
                put(
                    _detection_topic(d.sensor),
                    "geometry_msgs/msg/PoseWithCovarianceStamped",
                    pose_cov(ns, *d.position, d.covariance),
                    ns,
                )
            g = inputs.gnss
            if g is not None:
                ns = stamp_ns(g.stamp)
                if gnss == "pose":
                    v = 0.0 if g.std is None else g.std**2
                    put(
                        GNSS_POSE_TOPIC,
                        "geometry_msgs/msg/PoseWithCovarianceStamped",
                        pose_cov(ns, *g.position, ((v, 0.0), (0.0, v))),
                        ns,
                    )
                else:
                    lat, lon, alt = origin.geodetic(g.position[0], g.position[1], 0.0)
                    cov = [0.0] * 9
                    if g.std is not None:
                        cov[0] = cov[4] = g.std**2
                        cov[8] = (2.0 * g.std) ** 2
                    msg = T["sensor_msgs/msg/NavSatFix"](
                        header=header_of(ns, "gnss"),
                        status=T["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
                        latitude=lat,
                        longitude=lon,
                        altitude=alt,
                        position_covariance=f.numbers(cov, "float64"),
                        position_covariance_type=0 if g.std is None else 2,
                    )
                    put(GNSS_FIX_TOPIC, "sensor_msgs/msg/NavSatFix", msg, ns)
            fb = inputs.feedback
            if fb is not None:
                ns = stamp_ns(fb.stamp)
                heading = 0.0 if fb.heading is None else fb.heading
                (qx, qy, qz, qw), exact = quaternion_of_yaw(heading)
                inexact += int(not exact)
                pos = (0.0, 0.0) if g is None else g.position
                pose = T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=pos[0], y=pos[1], z=0.0),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                )
                vec = lambda x, y, z: T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)  # noqa: E731
                twist = T["geometry_msgs/msg/Twist"](
                    linear=vec(fb.speed, 0.0, 0.0),
                    angular=vec(0.0, 0.0, 0.0 if fb.yaw_rate is None else fb.yaw_rate),
                )
                zeros = f.numbers([0.0] * 36, "float64")
                msg = T["nav_msgs/msg/Odometry"](
                    header=header_of(ns, "odom"),
                    child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=zeros),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=zeros),
                )
                put(ODOM_TOPIC, "nav_msgs/msg/Odometry", msg, ns)
    first = min((c["inputs"]["time"] for c in cycles), default=0.0)
    start_tick = int(start_ns) + round(first * 1e9)
    if topics_toml is not None:
        atomic_write_text(topics_toml, export_topics_toml(gnss, rate, start_tick, origin))
    return ExportResult(str(out), counts, inexact, start_tick, rate)
