"""``wbjax ros2-node`` over Cyclone DDS, and the CDR of every message type against rosbags.

Everything runs on the loopback interface only: Cyclone DDS is configured with
``interfaces = ["lo"]``, ``multicast = false`` and the unicast peer 127.0.0.1 (the loopback
interface here has no multicast), on a random domain id so that concurrent runs do not meet.

* **Wire format**: for each message type the node reads or writes, the sample built from the
  same values through Cyclone DDS's Python types serialises to the bytes rosbags serialises
  (two independent CDR implementations), and a sample written on the DDS bus arrives with those
  bytes (padded to 4, as DDS does).
* **Two processes**: the node (``wbjax ros2-node``, a subprocess) and a player
  (``python -m wbjax.cli.ros2_play``, another subprocess) that publishes a bag's sensor messages
  (NavSatFix, Odometry, one PoseWithCovarianceStamped per sensor) restamped to the wall clock,
  and records the commands it gets back with their raw CDR. Checked: the node's log replays
  exactly (its commands are the controller's for the inputs it received); what it received is
  what the player sent (values and stamps); every command that came back equals the logged one
  and its bytes equal rosbags' serialisation of it. The player has a timeout (60 s); the node
  is stopped by SIGTERM when the player is done (and by its ``duration_s`` of 30 s at most).
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cyclonedds")
pytest.importorskip("rosbags")

from rt_world import World  # noqa: E402

import wbjax  # noqa: E402
from wbjax.rt.controller import DEFAULT_CONFIG, StepInputs, config_to_dict  # noqa: E402
from wbjax.rt.loop import read_log, replay  # noqa: E402
from wbjax.rt.ros2 import dds  # noqa: E402
from wbjax.rt.ros2.bag import export_log  # noqa: E402
from wbjax.rt.ros2.geo import LocalFrame  # noqa: E402
from wbjax.rt.ros2.node import load_node_config  # noqa: E402
from wbjax.rt.ros2.outputs import (  # noqa: E402
    Factory,
    command_message,
    cycle_messages,
    rosbags_factory,
)
from wbjax.rt.ros2.topics import Inputs, TickClock, TopicConfigError  # noqa: E402
from wbjax.rt.ros2.types import deserialize, serialize  # noqa: E402

REPO = Path(wbjax.__file__).resolve().parent.parent
ORIGIN = LocalFrame(48.137, 11.575, 520.0)


def _domain() -> int:
    return random.Random(os.getpid() ^ time.time_ns()).randint(120, 220)


def _loopback(domain: int) -> dds.DdsConfig:
    return dds.DdsConfig(
        domain_id=domain, interfaces=("lo",), peers=("127.0.0.1",), multicast=False
    )


def _pad4(b: bytes) -> bytes:
    return b + b"\0" * (-len(b) % 4)


def _input_messages(f: Factory) -> list[tuple[str, object]]:
    """A NavSatFix, an Odometry, a PoseWithCovarianceStamped and a Detection3DArray built
    through the factory ``f`` from the same values (odd-length strings, sequences, arrays)."""

    def header(ns, frame):
        sec, nsec = divmod(ns, 10**9)
        return f.new(
            "std_msgs/msg/Header",
            frame_id=frame,
            stamp=f.new("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec),
        )

    def vec(x, y, z):
        return f.new("geometry_msgs/msg/Vector3", x=x, y=y, z=z)

    def pose(x, y):
        return f.new(
            "geometry_msgs/msg/Pose",
            position=f.new("geometry_msgs/msg/Point", x=x, y=y, z=0.25),
            orientation=f.new("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.1, w=0.995),
        )

    def pwc(x, y):
        return f.new(
            "geometry_msgs/msg/PoseWithCovariance",
            pose=pose(x, y),
            covariance=f.numbers([0.01 * i for i in range(36)], "float64"),
        )

    ns = 1_700_000_123_456_789_000
    fix = f.new(
        "sensor_msgs/msg/NavSatFix",
        header=header(ns, "gnss_antenna"),
        status=f.new("sensor_msgs/msg/NavSatStatus", status=0, service=5),
        latitude=48.1371234,
        longitude=11.5754321,
        altitude=521.25,
        position_covariance=f.numbers([0.25, 0, 0, 0, 0.36, 0, 0, 0, 1.0], "float64"),
        position_covariance_type=2,
    )
    odom = f.new(
        "nav_msgs/msg/Odometry",
        header=header(ns, "odom"),
        child_frame_id="base",
        pose=pwc(1.5, -2.5),
        twist=f.new(
            "geometry_msgs/msg/TwistWithCovariance",
            twist=f.new(
                "geometry_msgs/msg/Twist", linear=vec(8.0, 0.1, 0.0), angular=vec(0.0, 0.0, 0.02)
            ),
            covariance=f.numbers([0.0] * 36, "float64"),
        ),
    )
    det = f.new(
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        header=header(ns, "map"),
        pose=pwc(24.0, 13.5),
    )

    def d3(i, x):
        hyp = f.new(
            "vision_msgs/msg/ObjectHypothesisWithPose",
            pose=pwc(x, 3.0),
            hypothesis=f.new("vision_msgs/msg/ObjectHypothesis", class_id="ped", score=0.75),
        )
        return f.new(
            "vision_msgs/msg/Detection3D",
            header=header(ns, "map"),
            results=[hyp],
            bbox=f.new(
                "vision_msgs/msg/BoundingBox3D", center=pose(x, 3.0), size=vec(0.5, 0.6, 1.7)
            ),
            id=i,
        )

    arr = f.new(
        "vision_msgs/msg/Detection3DArray",
        header=header(ns, "map"),
        detections=[d3("lidar-7", 20.0), d3("c", 21.0)],
    )
    return [
        ("sensor_msgs/msg/NavSatFix", fix),
        ("nav_msgs/msg/Odometry", odom),
        ("geometry_msgs/msg/PoseWithCovarianceStamped", det),
        ("vision_msgs/msg/Detection3DArray", arr),
    ]


def _a_cycle():
    """A real controller cycle (its command, diagnostics, poses, samples, path)."""
    from wbjax.rt.controller import Controller
    from wbjax.rt.ros2.outputs import Cycle

    world = World(seed=3)
    ctl = Controller()
    for _ in range(3):
        inputs = StepInputs(world.t, world.detections(), world.gnss(), world.feedback())
        cmd = ctl.step(inputs)
        world.advance((cmd.accel, cmd.steer))
    return Cycle(1_700_000_000_050_000_000, inputs, ctl.last, cmd, ctl.state, ctl.config, 20.0)


@pytest.fixture(scope="module")
def wire_pairs():
    rb, cy = rosbags_factory(), dds.dds_factory()
    cyc = _a_cycle()
    a = _input_messages(rb) + [(t, m) for _, t, m in cycle_messages(rb, cyc)]
    b = _input_messages(cy) + [(t, m) for _, t, m in cycle_messages(cy, cyc)]
    return [(t, m1, m2) for (t, m1), (t2, m2) in zip(a, b, strict=True) if t == t2]


def test_cdr_of_cyclone_types_equals_rosbags(wire_pairs):
    types = {t for t, _, _ in wire_pairs}
    assert {
        "sensor_msgs/msg/NavSatFix",
        "nav_msgs/msg/Odometry",
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        "vision_msgs/msg/Detection3DArray",
        "ackermann_msgs/msg/AckermannDriveStamped",
        "diagnostic_msgs/msg/DiagnosticArray",
        "geometry_msgs/msg/PoseArray",
        "nav_msgs/msg/Path",
        "geometry_msgs/msg/TwistStamped",
    } <= types
    for t, rosbags_msg, dds_sample in wire_pairs:
        ours = dds_sample.serialize()
        assert ours[:4] == b"\x00\x01\x00\x00", t  # CDR little-endian, XCDR1
        assert ours == serialize(rosbags_msg, t), t
        assert dds.idl_type(t).__idl_typename__ == dds.dds_typename(t)
    # and a difference is seen: one ulp in one float changes the bytes
    t, m, s = wire_pairs[0]
    s = dds.idl_type(t).deserialize(s.serialize())  # (a copy: the fixture is shared)
    s.latitude = float(np.nextafter(s.latitude, 90.0))
    assert s.serialize() != serialize(m, t)


def test_samples_cross_the_dds_bus_with_the_rosbags_bytes(wire_pairs):
    from wbjax.rt.ros2.play import _RawCapture

    bus = dds.Bus(_loopback(_domain()))
    try:
        for i, (t, m, s) in enumerate(wire_pairs):
            topic = f"/wire/{i}"
            bus.subscribe(topic, t)
            w = bus.publisher(topic, t)
            deadline = time.monotonic() + 10
            while not bus.matched(topic) and time.monotonic() < deadline:
                time.sleep(0.01)
            cap = _RawCapture(dds.idl_type(t))
            try:
                w.write(s)
                got = []
                while not got and time.monotonic() < deadline:
                    got = bus.take(topic)
                    time.sleep(0.005)
                assert len(got) == 1 and len(cap.raw) == 1, t
                assert cap.raw[0] == _pad4(serialize(m, t)), t
            finally:
                cap.restore()
        assert dds.dds_topic("/wbjax/cmd") == "rt/wbjax/cmd"
        assert dds.dds_typename("ackermann_msgs/msg/AckermannDriveStamped") == (
            "ackermann_msgs::msg::dds_::AckermannDriveStamped_"
        )
    finally:
        bus.close()


# ----------------------------------------------------------------------------- two processes


def _world_log(path: Path, steps: int) -> None:
    """A vehicle-style log of the crossing (inputs only) for the bag exporter."""
    world = World(seed=11)
    with path.open("w") as fh:
        fh.write(
            json.dumps(
                {"type": "header", "controller": config_to_dict(DEFAULT_CONFIG), "rate_hz": 20.0}
            )
            + "\n"
        )
        for k in range(steps):
            inputs = StepInputs(world.t, world.detections(), world.gnss(), world.feedback())
            fh.write(
                json.dumps({"type": "cycle", "k": k, "inputs": inputs.to_dict(), "record": None})
                + "\n"
            )
            world.advance((0.0, 0.0))


def _node_toml(domain: int, duration: float, log: Path) -> str:
    lines = [
        "[dds]",
        f"domain_id = {domain}",
        'interfaces = ["lo"]',
        'peers = ["127.0.0.1"]',
        "multicast = false",
        "depth = 50",  # (keep last 50: a loaded machine's stall does not drop samples)
        "",
        "[node]",
        "rate_hz = 20.0",
        f"duration_s = {duration}",
        f'log = "{log}"',
        "",
        "[controller]",
        'method = "WB-CVaR-CBF"',
        "",
        "[frame]",
        'local = "map"',
        f"origin = {{ latitude = {ORIGIN.latitude}, longitude = {ORIGIN.longitude}, "
        f"altitude = {ORIGIN.altitude} }}",
        "",
        "[[input]]",
        'topic = "/gnss/fix"',
        'role = "gnss"',
        "",
        "[[input]]",
        'topic = "/odom"',
        'role = "odometry"',
        "",
    ]
    for s in ("lidar", "camera", "v2x"):
        lines += [
            "[[input]]",
            f'topic = "/perception/{s}/obstacle"',
            'role = "detection"',
            f'sensor = "{s}"',
            "",
        ]
    return "\n".join(lines)


def test_node_and_player_in_two_processes(tmp_path):
    domain = _domain()
    _world_log(tmp_path / "world.jsonl", steps=50)  # 2.5 s at 20 Hz
    export_log(tmp_path / "world.jsonl", tmp_path / "bag", gnss="navsatfix", origin=ORIGIN)
    node_log = tmp_path / "node.jsonl"
    conf = tmp_path / "node.toml"
    conf.write_text(_node_toml(domain, 30.0, node_log))  # SIGTERM ends it, 30 s at most
    load_node_config(conf)  # (valid)
    env = {k: v for k, v in os.environ.items() if k != "CYCLONEDDS_URI"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    node_cmd = [sys.executable, "-m", "wbjax", "ros2-node", "--config", str(conf)]  # (no JAX)
    node = subprocess.Popen(
        node_cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        player = subprocess.run(
            [
                sys.executable,
                "-m",
                "wbjax.cli.ros2_play",
                str(tmp_path / "bag"),
                "--config",
                str(conf),
                "--record",
                str(tmp_path / "played.jsonl"),
                "--wait",
                "20",
                "--linger",
                "0.5",
            ],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        node.send_signal(signal.SIGTERM)  # a clean stop: the footer is written, exit 0
        out, err = node.communicate(timeout=40)
    finally:
        if node.poll() is None:
            node.kill()
            node.communicate()
    assert player.returncode == 0, player.stderr
    assert node.returncode == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    header, cycles, footer = read_log(node_log)
    assert res["reason"] == footer["reason"] == "interrupted"
    played = [json.loads(x) for x in (tmp_path / "played.jsonl").read_text().splitlines()]
    sent = [p for p in played if p["type"] == "sent"]
    back = [p for p in played if p["type"] == "command"]
    assert len(sent) == 250

    # 1. the node's commands are the controller's for what it received (exact replay)
    assert replay(node_log).identical
    # (the player's world is open loop: the crossing becomes infeasible once too close)
    ran = [c for c in cycles if c["record"] is not None and c["record"]["u_nom"] is not None]
    assert len(ran) >= 40 and res["statuses"].get("ok", 0) >= 10, res

    # 2. what it received is what was sent: values and stamps, converted as the node does
    clock = TickClock(header["start_ns"], 20.0)
    tmap = load_node_config(conf).topics
    conv = Inputs(tmap, clock)
    expect = set()
    types = {i.topic: i.type for i in tmap.inputs}
    for p in sent:
        msg = deserialize(bytes.fromhex(p["cdr"]), types[p["topic"]])
        for _, m in conv.convert(p["topic"], msg):
            expect.add(json.dumps(type(m).__name__) + json.dumps(m.__dict__, sort_keys=True))
    got = set()
    for c in cycles:
        i = StepInputs.from_dict(c["inputs"])
        for m in (*i.detections, i.gnss, i.feedback):
            if m is not None:
                got.add(json.dumps(type(m).__name__) + json.dumps(m.__dict__, sort_keys=True))
    assert got <= expect
    assert res["messages"] >= 0.95 * len(sent)  # best-effort subscriptions on loopback
    assert len({g for g in got if g.startswith('"Detection"')}) >= 0.95 * 150

    # 3. every command that came back is the logged one, in rosbags' bytes
    by_tick = {c["tick_ns"]: c for c in cycles}
    speed, speeds = None, {}
    for c in cycles:
        fb = c["inputs"]["feedback"]
        speed = fb["speed"] if fb is not None else speed
        speeds[c["tick_ns"]] = speed
    assert len(back) >= 30
    f = rosbags_factory()
    from wbjax.rt.messages import message_from_dict

    for b in back:
        c = by_tick[b["stamp_ns"]]
        cmd = message_from_dict(c["sent"])
        assert b["accel"] == np.float32(cmd.accel) and b["steer"] == np.float32(cmd.steer)
        want = serialize(
            command_message(f, b["stamp_ns"], "base_link", cmd, speeds[b["stamp_ns"]], 20.0),
            "ackermann_msgs/msg/AckermannDriveStamped",
        )
        assert bytes.fromhex(b["cdr"]) == _pad4(want)


@pytest.mark.parametrize(
    "text, match",
    [
        ("[dds]\ndomain_id = 300\n", r"dds\.domain_id"),
        ("[dds]\nsubscriptions = 'sometimes'\n", r"dds\.subscriptions"),
        ("[dds]\npeers = '127.0.0.1'\n", r"dds\.peers: expected a list"),
        ("[node]\nrate_hz = 0\n", r"node\.rate_hz"),
        ("[node]\nrate = 20\n", r"node\.rate: unknown key"),
        ("[time]\nrate_hz = 20\n", r"time: unknown section.*\[node\] rate_hz"),
        ("[controller]\neps = 3\n", r"controller\.eps"),
    ],
)
def test_node_config_errors_name_the_key(tmp_path, text, match):
    from wbjax.rt.ros2.node import DEFAULT_NODE_TOML

    base = DEFAULT_NODE_TOML.read_text()
    section = text.split("]")[0] + "]"
    # replace the shipped section of that name (or add it)
    if section in base:
        head, tail = base.split(section, 1)
        rest = tail.split("\n[", 1)
        base = head + text + ("\n[" + rest[1] if len(rest) > 1 else "")
    else:
        base = base + "\n" + text
    p = tmp_path / "node.toml"
    p.write_text(base)
    with pytest.raises(TopicConfigError, match=match):
        load_node_config(p)


def test_shipped_node_config_loads_and_builds_the_cyclone_xml():
    from wbjax.rt.ros2.node import DEFAULT_NODE_TOML

    cfg = load_node_config(DEFAULT_NODE_TOML)
    assert cfg.dds.domain_id == 0 and cfg.node.rate_hz == 20.0
    assert dds.cyclone_xml(cfg.dds) is None  # Cyclone's defaults (or CYCLONEDDS_URI)
    xml = dds.cyclone_xml(_loopback(7))
    assert '<NetworkInterface name="lo"/>' in xml and "<AllowMulticast>false" in xml
    assert '<Peer address="127.0.0.1"/>' in xml
