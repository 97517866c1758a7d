"""Play a rosbag2's sensor topics onto a ROS 2 domain through Cyclone DDS (a small
``ros2 bag play`` without ROS), and record the commands that come back.

``play(bag, config)`` reads the ``[[input]]`` topics of a node config (:mod:`wbjax.rt.ros2.node`)
from the bag, waits until every publication has a matched subscription, the command
subscription a matched publication (DDS discovery) and the first command has arrived (the node
is ticking; at most ``wait_s`` for all of it), then publishes the
messages in header-stamp order at their pace (message i at ``t_play + (stamp_i - stamp_0) /
speed``), each **restamped** to the wall clock at that moment (``header.stamp``, and a
Detection3D's own stamp when set), as live sensors would be. Meanwhile it records every sample
on the command topic with the **raw bytes received** (its CDR, as the wire carried it) to a JSON
Lines file: ``{"type": "command", "stamp_ns", "accel", "steer", "speed", "cdr": hex}``, and one
``{"type": "sent", "topic", "stamp_ns", "cdr": hex}`` line per message it published (the CDR
that rosbags serialises for it). Used by the two-process test of ``wbjax ros2-node``.

``python -m wbjax.cli.ros2_play BAG --config node.toml --record OUT.jsonl [--linger S]`` (its
command line lives with the others, in ``wbjax.cli``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from wbjax.rt.ros2.bag import read_inputs
from wbjax.rt.ros2.dds import Bus, idl_type
from wbjax.rt.ros2.node import load_node_config
from wbjax.rt.ros2.outputs import ACKERMANN
from wbjax.rt.ros2.types import serialize, time_of

__all__ = ["play"]


def _restamp(msg, ns: int) -> None:
    stamp = time_of(ns)
    msg.header.stamp = stamp
    for det in getattr(msg, "detections", ()):
        if det.header.stamp.sec or det.header.stamp.nanosec:
            det.header.stamp = stamp


class _RawCapture:
    """Keeps the raw bytes a reader deserialises (the sample's CDR off the wire)."""

    def __init__(self, cls) -> None:
        self.cls, self.raw = cls, []
        self._orig = cls.deserialize

        def capture(data, has_header=True, use_version_2=None):
            self.raw.append(bytes(data))
            return self._orig(data, has_header=has_header, use_version_2=use_version_2)

        cls.deserialize = capture

    def restore(self) -> None:
        self.cls.deserialize = self._orig


def play(
    bag: str | Path,
    config: str | Path,
    record: str | Path,
    *,
    speed: float = 1.0,
    wait_s: float = 20.0,
    linger_s: float = 1.0,
) -> dict:
    """Play ``bag`` (see the module docstring); returns counts."""
    cfg = load_node_config(config)
    tm = cfg.topics
    raw, _ = read_inputs(bag, tm)
    raw.sort(key=lambda r: r[1])
    types = {i.topic: i.type for i in tm.inputs}
    bus = Bus(cfg.dds)
    capture = _RawCapture(idl_type(ACKERMANN))
    out = Path(record)
    out.parent.mkdir(parents=True, exist_ok=True)
    received = 0
    try:
        bus.subscribe(tm.output.command, ACKERMANN)
        for topic, typ in types.items():
            bus.publisher(topic, typ)
        with out.open("w") as fh:

            def drain() -> int:
                n = 0
                samples = bus.take(tm.output.command)
                raws, capture.raw[:] = list(capture.raw), []
                for s, cdr in zip(samples, raws, strict=True):
                    st = s.header.stamp
                    fh.write(
                        json.dumps(
                            {
                                "type": "command",
                                "stamp_ns": st.sec * 1_000_000_000 + st.nanosec,
                                "accel": s.drive.acceleration,
                                "steer": s.drive.steering_angle,
                                "speed": s.drive.speed,
                                "cdr": cdr.hex(),
                            }
                        )
                        + "\n"
                    )
                    n += 1
                return n

            # discovery, then the node's first command (it is ticking) before the first message
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline:
                matched = bus.matched(tm.output.command) and all(bus.matched(t) for t in types)
                if matched and received:
                    break
                received += drain() if matched else 0
                time.sleep(0.02)
            else:
                raise TimeoutError(
                    f"no ticking node matched within {wait_s} s (domain {cfg.dds.domain_id})"
                )
            t_play, s0 = time.monotonic(), raw[0][1] if raw else 0
            for topic, ns, msg in raw:
                due = t_play + (ns - s0) / 1e9 / speed
                while (left := due - time.monotonic()) > 0:
                    received += drain()
                    time.sleep(min(left, 0.01))
                now = time.time_ns()
                _restamp(msg, now)
                cdr = serialize(msg, types[topic])
                bus.publisher(topic, types[topic]).write(idl_type(types[topic]).deserialize(cdr))
                fh.write(
                    json.dumps({"type": "sent", "topic": topic, "stamp_ns": now, "cdr": cdr.hex()})
                    + "\n"
                )
            end = time.monotonic() + linger_s
            while time.monotonic() < end:
                received += drain()
                time.sleep(0.01)
            received += drain()
    finally:
        capture.restore()
        bus.close()
    return {"sent": len(raw), "commands": received}
