"""ROS 2 bags and MCAP logs (``wbjax.rt.ros2``): ``wbjax bag run|export``, ``--mcap``.

The round trip: a SIL run (in-process, scenario 2, run 0 of the same 3-run batch as
``tests/test_sil.py``, so one JAX compilation serves both) logs its vehicle loop; the log's
inputs are written by ``rosbags`` as a rosbag2 (MCAP and sqlite3) of standard messages, with
header stamps at Unix time ~1.7e9 s and receive times jittered by up to 80 ms (more than a tick,
so the bag's order is not the stamps' order); ``wbjax bag run`` over it must give the SIL's own
commands exactly (every field of all 120). The output MCAP files are read back with
``mcap_ros2`` (an independent CDR decoder and ``.msg`` parser). NavSatFix goes through the
WGS-84 ENU conversion, which is checked against the closed-form radii of curvature.
"""

from __future__ import annotations

import functools
import json
import math
import threading
import time
import uuid
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")

from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402

from wbjax import cli  # noqa: E402
from wbjax.rt.loop import DEFAULT_VEHICLE_TOML, load_vehicle_config, read_log, replay  # noqa: E402
from wbjax.rt.ros2 import geo  # noqa: E402
from wbjax.rt.ros2.bag import BagError, export_log, run_bag  # noqa: E402
from wbjax.rt.ros2.topics import (  # noqa: E402
    TickClock,
    TopicConfigError,
    load_topic_map,
    topic_map_from_dict,
)
from wbjax.rt.ros2.types import quaternion_of_yaw, serialize, typestore, yaw_of  # noqa: E402

START_NS = 1_700_000_000_000_000_000
ORIGIN = geo.LocalFrame(48.137, 11.575, 520.0)


def _jitter(i: int) -> int:  # receive delay of message i: 0 to 80 ms, not monotone
    return (i * 7_919_000) % 80_000_000


@functools.cache
def _sil_run(root: str) -> Path:
    from wbjax import sil

    ref = sil.jax_reference(2, 3, seed=0)
    out = Path(root) / "sil"
    sil.run_sil(
        ref._replace(runs=ref.runs[:1]),
        out,
        transport="inprocess",
        logs=True,
        progress=False,
        mcap_dir=out / "mcap",
    )
    return out


@pytest.fixture(scope="module")
def sil_out(tmp_path_factory):
    return _sil_run(str(tmp_path_factory.mktemp("ros2bag")))


class _Msg(NamedTuple):
    schema: Any
    channel: Any
    ros_msg: Any
    log_time_ns: int


def read_ros2_messages(path, topics=None) -> list[_Msg]:
    """Every message of an MCAP file, decoded by mcap_ros2 (its own .msg parser and CDR)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [
            _Msg(schema, channel, decoded, message.log_time)
            for schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics)
        ]


def _commands(log):
    _, cycles, _ = read_log(log)
    return [c["record"]["command"] for c in cycles], cycles


# ----------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sil_log_through_a_rosbag2_gives_the_sil_commands_exactly(sil_out, tmp_path, storage):
    log = sil_out / "logs" / "run_0000.jsonl"
    bag, topics = tmp_path / "bag", tmp_path / "topics.toml"
    ex = export_log(
        log, bag, storage=storage, start_ns=START_NS, receive_delay_ns=_jitter, topics_toml=topics
    )
    assert ex.inexact_headings == 0 and sum(ex.messages.values()) == 600
    meta = (bag / "metadata.yaml").read_text()
    assert ("storage_identifier: mcap" if storage == "mcap" else "sqlite3") in meta
    out, out_log = tmp_path / "out.mcap", tmp_path / "out.jsonl"
    rc = cli.main(
        [
            "bag",
            "run",
            str(bag),
            "--topics",
            str(topics),
            "--out",
            str(out),
            "--config",
            str(sil_out / "sil_vehicle.toml"),
            "--log",
            str(out_log),
        ]
    )
    assert rc == 0
    want, sil_cycles = _commands(log)
    got, bag_cycles = _commands(out_log)
    assert len(want) == len(got) == 120
    assert got == want  # every field of every command, float64 bits included
    assert [c["sent"] for c in bag_cycles] == [c["sent"] for c in sil_cycles]
    assert replay(out_log).identical

    # the MCAP output, read by an independent decoder
    cmds = [m for m in read_ros2_messages(str(out), topics=["/wbjax/cmd"])]
    assert len(cmds) == 120
    assert {m.schema.name for m in cmds} == {"ackermann_msgs/msg/AckermannDriveStamped"}
    assert {m.channel.message_encoding for m in cmds} == {"cdr"}
    assert {m.schema.encoding for m in cmds} == {"ros2msg"}
    for k, (m, w) in enumerate(zip(cmds, want, strict=True)):
        st = m.ros_msg.header.stamp
        assert st.sec * 10**9 + st.nanosec == START_NS + k * 50_000_000 == m.log_time_ns
        assert m.ros_msg.drive.acceleration == np.float32(w["accel"])  # float32 fields
        assert m.ros_msg.drive.steering_angle == np.float32(w["steer"])
    diags = [m.ros_msg for m in read_ros2_messages(str(out), topics=["/wbjax/diagnostics"])]
    for d, w in zip(diags, want, strict=True):
        values = {kv.key: kv.value for kv in d.status[0].values}
        assert float(values["accel"]) == w["accel"] and float(values["steer"]) == w["steer"]
        assert values["status"] == w["status"] and d.status[0].level == 0


def test_navsatfix_bag_goes_through_enu_around_the_origin(sil_out, tmp_path):
    log = sil_out / "logs" / "run_0000.jsonl"
    bag, topics = tmp_path / "bag", tmp_path / "topics.toml"
    export_log(log, bag, gnss="navsatfix", origin=ORIGIN, start_ns=START_NS, topics_toml=topics)
    tmap = load_topic_map(topics)
    assert tmap.origin == ORIGIN and tmap.inputs[0].type == "sensor_msgs/msg/NavSatFix"
    cfg = load_vehicle_config(sil_out / "sil_vehicle.toml")
    res = run_bag(bag, tmap, cfg.controller, tmp_path / "o.mcap", log=tmp_path / "o.jsonl")
    assert res.origin == tuple(ORIGIN) and res.ticks == 120
    want, sil_cycles = _commands(log)
    got, bag_cycles = _commands(tmp_path / "o.jsonl")
    # ENU -> geodetic -> ENU costs ~1e-9 m (ECEF coordinates are ~6e6 m): close, not bitwise
    for a, b in zip(sil_cycles, bag_cycles, strict=True):
        pa, pb = a["inputs"]["gnss"]["position"], b["inputs"]["gnss"]["position"]
        assert max(abs(pa[0] - pb[0]), abs(pa[1] - pb[1])) < 1e-8
        assert b["inputs"]["gnss"]["std"] == a["inputs"]["gnss"]["std"]
    du = max(
        max(abs(w["accel"] - g["accel"]), abs(w["steer"] - g["steer"]))
        for w, g in zip(want, got, strict=True)
    )
    assert du < 1e-6
    assert [g["status"] for g in got] == [w["status"] for w in want]


def test_sil_mcap_log_has_the_schemas_and_the_logged_values(sil_out):
    path = sil_out / "mcap" / "run_0000.mcap"
    _, cycles, _ = read_log(sil_out / "logs" / "run_0000.jsonl")
    by_topic: dict[str, list] = {}
    schemas = {}
    for m in read_ros2_messages(str(path)):
        by_topic.setdefault(m.channel.topic, []).append(m)
        schemas[m.channel.topic] = m.schema.name
    assert schemas == {
        "/wbjax/cmd": "ackermann_msgs/msg/AckermannDriveStamped",
        "/wbjax/u_nom": "ackermann_msgs/msg/AckermannDriveStamped",
        "/wbjax/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
        "/wbjax/ego": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/wbjax/obstacle": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/wbjax/obstacle_velocity": "geometry_msgs/msg/TwistStamped",
        "/wbjax/detections/lidar": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/wbjax/detections/camera": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/wbjax/detections/v2x": "geometry_msgs/msg/PoseWithCovarianceStamped",
        "/wbjax/samples/av": "geometry_msgs/msg/PoseArray",
        "/wbjax/samples/obstacle": "geometry_msgs/msg/PoseArray",
        "/wbjax/plan": "nav_msgs/msg/Path",
    }
    assert len(by_topic["/wbjax/cmd"]) == len(cycles) == 120
    for c, cmd, obs, av in zip(
        cycles,
        by_topic["/wbjax/cmd"],
        by_topic["/wbjax/obstacle"],
        by_topic["/wbjax/samples/av"],
        strict=True,
    ):
        rec = c["record"]
        assert cmd.log_time_ns == round(c["inputs"]["time"] * 1e9)  # simulated time
        assert cmd.ros_msg.drive.acceleration == np.float32(c["sent"]["accel"])
        p, cov = obs.ros_msg.pose.pose.position, obs.ros_msg.pose.covariance
        assert [p.x, p.y] == rec["fused_mean"]  # float64 fields: exact
        assert [[cov[0], cov[1]], [cov[6], cov[7]]] == rec["fused_cov"]
        assert [[q.position.x, q.position.y] for q in av.ros_msg.poses] == rec["av_samples"]
        assert obs.ros_msg.header.frame_id == "map"
    plan = by_topic["/wbjax/plan"][0].ros_msg
    assert 2 <= len(plan.poses) <= 11 and plan.poses[0].pose.position.x == pytest.approx(
        cycles[0]["inputs"]["gnss"]["position"][0]
    )


def test_sil_process_transport_writes_the_same_mcap(sil_out, tmp_path):
    """``--transport process``: the vehicle process writes the MCAP (``sil_bus --mcap-dir``),
    the same commands as the in-process run's."""
    pytest.importorskip("msgpack")
    from wbjax import sil

    ref = sil.jax_reference(2, 3, seed=0)
    sil.run_sil(
        ref._replace(runs=ref.runs[:1]),
        tmp_path,
        transport="process",
        progress=False,
        mcap_dir=tmp_path / "mcap",
    )
    a = read_ros2_messages(tmp_path / "mcap" / "run_0000.mcap", topics=["/wbjax/cmd"])
    b = read_ros2_messages(sil_out / "mcap" / "run_0000.mcap", topics=["/wbjax/cmd"])
    assert len(a) == len(b) == 120
    assert [m.ros_msg.drive.acceleration for m in a] == [m.ros_msg.drive.acceleration for m in b]
    assert [m.log_time_ns for m in a] == [m.log_time_ns for m in b]


def test_vehicle_cli_writes_an_mcap_log(tmp_path, capsys):
    """``wbjax vehicle --mcap`` on the virtual bus, the sensors as frames of the ``wbjax``
    mapping (encoded by the SIL's peer, counters and checksums included)."""
    import can

    from wbjax.rt.can import load_mapping
    from wbjax.rt.messages import Detection, GnssFix, VehicleFeedback
    from wbjax.rt.sil_bus import SimPeer

    channel = f"mcap-{uuid.uuid4().hex}"
    conf = tmp_path / "vehicle.toml"
    conf.write_text(
        DEFAULT_VEHICLE_TOML.read_text().replace('channel = "wbjax"', f'channel = "{channel}"')
    )
    peer = SimPeer(load_mapping("wbjax"))
    stop = threading.Event()

    def feeder():
        bus = can.Bus(interface="virtual", channel=channel)
        t0, x = time.monotonic(), 0.0
        while not stop.is_set():
            t = time.monotonic() - t0
            dets = tuple(
                Detection.isotropic(s, t, (24.0, 13.5 - 4.5 * t), std)
                for s, std in (("lidar", 0.1), ("camera", 0.2), ("v2x", 1.0))
            )
            for f in peer.report_frames(
                dets, GnssFix(t, (x, 0.0), 0.5), VehicleFeedback(t, 8.0, 0.0, 0.0)
            ):
                bus.send(f)
            x += 0.4
            time.sleep(0.05)
        bus.shutdown()

    th = threading.Thread(target=feeder)
    th.start()
    log, mcap = tmp_path / "v.jsonl", tmp_path / "v.mcap"
    try:
        rc = cli.main(
            [
                "vehicle",
                "--config",
                str(conf),
                "--duration",
                "1.5",
                "--log",
                str(log),
                "--mcap",
                str(mcap),
            ]
        )
    finally:
        stop.set()
        th.join()
    assert rc == 0
    _, cycles, _ = read_log(log)
    cmds = list(read_ros2_messages(str(mcap), topics=["/wbjax/cmd"]))
    assert len(cmds) == len(cycles) >= 10
    assert sum(c["record"] is not None and c["record"]["status"] == "ok" for c in cycles) >= 5
    t0 = cmds[0].log_time_ns
    assert abs(t0 / 1e9 - time.time()) < 60  # Unix time
    for c, m in zip(cycles, cmds, strict=True):
        assert m.ros_msg.drive.acceleration == np.float32(c["sent"]["accel"])
        assert m.ros_msg.drive.steering_angle == np.float32(c["sent"]["steer"])
    diags = list(read_ros2_messages(str(mcap), topics=["/wbjax/diagnostics"]))
    assert [
        float({kv.key: kv.value for kv in d.ros_msg.status[0].values}["accel"]) for d in diags
    ] == [c["sent"]["accel"] for c in cycles]


def test_mcap_flags_without_the_extra_exit_2(tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "rosbags" else real(name, *a)
    )
    conf = tmp_path / "vehicle.toml"
    conf.write_text(DEFAULT_VEHICLE_TOML.read_text())
    rc = cli.main(["vehicle", "--config", str(conf), "--mcap", str(tmp_path / "x.mcap")])
    assert rc == 2 and "wbjax[ros2]" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()
    rc = cli.main(["bag", "export", "x.jsonl", "--out", str(tmp_path / "b")])
    assert rc == 2 and "wbjax[ros2]" in capsys.readouterr().err


# ----------------------------------------------------------------------------- detections


def _write_bag(path: Path, messages, storage=StoragePlugin.MCAP) -> None:
    ts = typestore()
    with Writer(path, version=9, storage_plugin=storage) as w:
        conns = {}
        for topic, typename, msg, ns in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typename, typestore=ts)
            w.write(conns[topic], ns, serialize(msg, typename))


def _T():
    return typestore().types


def _header(ns, frame):
    T = _T()
    sec, nsec = divmod(ns, 10**9)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
    )


def _pose(x, y, yaw=0.0):
    T = _T()
    (qx, qy, qz, qw), _ = quaternion_of_yaw(yaw)
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
        orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
    )


def _pwc(x, y, cov2, yaw=0.0):
    c = np.zeros(36)
    c[[0, 1, 6, 7]] = np.ravel(cov2)
    return _T()["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(x, y, yaw), covariance=c)


def _small_bag_messages(n=20, frame="map"):
    """A GNSS pose, odometry and a Detection3DArray (ids lidar-7, cam-2, an unmapped one, and
    a v2x detection without hypotheses) at 20 Hz."""
    T = _T()
    out = []
    z = np.zeros(36)
    for k in range(n):
        ns = START_NS + k * 50_000_000
        t = 0.05 * k
        gp = T["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=_header(ns, "map"), pose=_pwc(8.0 * t, 0.0, [[0.25, 0], [0, 0.16]])
        )
        vec = T["geometry_msgs/msg/Vector3"]
        odom = T["nav_msgs/msg/Odometry"](
            header=_header(ns, "odom"),
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(0, 0, 0.01), covariance=z),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=vec(x=8.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.02)
                ),
                covariance=z,
            ),
        )

        def det(i, x, y, var, with_result=True, ns=ns, vec=vec):
            hyp = T["vision_msgs/msg/ObjectHypothesisWithPose"](
                hypothesis=T["vision_msgs/msg/ObjectHypothesis"](class_id="person", score=0.9),
                pose=_pwc(x, y, [[var, 0.01], [0.01, var]]),
            )
            bbox = T["vision_msgs/msg/BoundingBox3D"](
                center=_pose(x, y), size=vec(x=0.5, y=0.5, z=1.8)
            )
            return T["vision_msgs/msg/Detection3D"](
                header=_header(ns, frame), results=[hyp] if with_result else [], bbox=bbox, id=i
            )

        arr = T["vision_msgs/msg/Detection3DArray"](
            header=_header(ns, frame),
            detections=[
                det("lidar-7", 24.0, 13.5 - 4.5 * t, 0.01),
                det("cam-2", 24.1, 13.4 - 4.5 * t, 0.04),
                det("other", 0.0, 0.0, 1.0),
                det("v2x-1", 24.3, 13.0 - 4.5 * t, 1.0, False),
            ],
        )
        out += [
            ("/gnss/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", gp, ns + 3),
            ("/odom", "nav_msgs/msg/Odometry", odom, ns + 2),
            ("/objects", "vision_msgs/msg/Detection3DArray", arr, ns + 1),
        ]
    return out


SMALL_MAP = {
    "input": [
        {
            "topic": "/gnss/pose",
            "role": "gnss",
            "type": "geometry_msgs/msg/PoseWithCovarianceStamped",
        },
        {"topic": "/odom", "role": "odometry"},
        {
            "topic": "/objects",
            "role": "detections",
            "std": 1.5,
            "ids": {"lidar-7": "lidar", "cam-2": "camera", "v2x-1": "v2x"},
        },
    ]
}


def test_detection3darray_ids_pick_the_sensors(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag, _small_bag_messages(), StoragePlugin.SQLITE3)
    cfg = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    res = run_bag(
        bag,
        topic_map_from_dict(SMALL_MAP),
        cfg.controller,
        tmp_path / "o.mcap",
        log=tmp_path / "o.jsonl",
    )
    assert res.ticks == 20 and res.skipped == {"/objects:unmapped_id": 20}
    _, cycles, _ = read_log(tmp_path / "o.jsonl")
    last = cycles[-1]["inputs"]
    t = 0.05 * 19
    dets = {d["sensor"]: d for d in last["detections"]}
    assert dets["lidar"]["position"] == [24.0, 13.5 - 4.5 * t]
    assert dets["lidar"]["covariance"] == [[0.01, 0.01], [0.01, 0.01]]
    assert dets["camera"]["covariance"] == [[0.04, 0.01], [0.01, 0.04]]
    assert dets["v2x"]["covariance"] == [[1.5**2, 0.0], [0.0, 1.5**2]]  # bbox centre + std
    assert last["gnss"]["std"] == 0.5 and last["gnss"]["position"] == [8.0 * t, 0.0]
    fb = last["feedback"]
    assert fb["speed"] == 8.0 and fb["yaw_rate"] == 0.02 and fb["heading"] == 0.01
    assert last["time"] == 19 * 0.05 and last["detections"][0]["stamp"] == 19 * 0.05
    assert all(c["record"]["command"]["status"] in ("ok", "infeasible") for c in cycles[1:])


def test_positions_in_another_frame_are_skipped_and_counted(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag, _small_bag_messages(n=5, frame="base_link"))
    cfg = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    res = run_bag(bag, topic_map_from_dict(SMALL_MAP), cfg.controller, tmp_path / "o.mcap")
    assert res.skipped["/objects:frame:base_link"] == 5 * 3  # (the unmapped id: before)
    assert res.skipped["/objects:unmapped_id"] == 5
    assert res.statuses == {"stop:no_obstacle_sensor": 5}


def test_bag_errors_name_the_topic(tmp_path, capsys):
    bag = tmp_path / "bag"
    _write_bag(bag, _small_bag_messages(n=2))
    cfg = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    missing = {
        "input": [
            *SMALL_MAP["input"][:2],
            {"topic": "/lidar", "role": "detection", "sensor": "lidar"},
        ]
    }
    with pytest.raises(BagError, match=r"topic /lidar is not in the bag"):
        run_bag(bag, topic_map_from_dict(missing), cfg.controller, tmp_path / "o.mcap")
    wrong = {"input": [{"topic": "/gnss/pose", "role": "gnss"}, *SMALL_MAP["input"][1:]]}
    with pytest.raises(BagError, match=r"/gnss/pose is geometry_msgs/msg/PoseWithCovariance"):
        run_bag(bag, topic_map_from_dict(wrong), cfg.controller, tmp_path / "o.mcap")
    topics = tmp_path / "t.toml"
    topics.write_text(
        '[[input]]\ntopic = "/odom"\nrole = "odometry"\n'
        '[[input]]\ntopic = "/gnss/pose"\nrole = "gnss"\n'
        '[[input]]\ntopic = "/objects"\nrole = "detections"\nsensor = "lidar"\n'
    )
    rc = cli.main(
        ["bag", "run", str(bag), "--topics", str(topics), "--out", str(tmp_path / "o.mcap")]
    )
    assert rc == 2 and "/gnss/pose is geometry_msgs" in capsys.readouterr().err
    rc = cli.main(
        [
            "bag",
            "run",
            str(tmp_path / "nope"),
            "--topics",
            str(topics),
            "--out",
            str(tmp_path / "o.mcap"),
        ]
    )
    assert rc == 2 and "cannot open" in capsys.readouterr().err


@pytest.mark.parametrize(
    "text, match",
    [
        ('[[input]]\ntopic = "gnss"\nrole = "gnss"\n', r"input\[0\]\.topic: a ROS topic name"),
        ('[[input]]\ntopic = "/g"\nrole = "radar"\n', r"input\[0\]\.role: unknown role"),
        ('[[input]]\ntopic = "/d"\nrole = "detection"\n', r"input\[0\]\.sensor: role detection"),
        ('[[input]]\ntopic = "/d"\nrole = "detection"\nsensor = "sonar"\n', r"unknown sensor"),
        ('[[input]]\ntopic = "/g"\nrole = "gnss"\ntype = "std_msgs/msg/String"\n', r"\.type:"),
        ('[[input]]\ntopic = "/g"\nrole = "gnss"\n', r"input: needs a gnss and an odometry"),
        ("[frame]\norigin = { latitude = 48.0 }\n", r"frame\.origin\.longitude: missing"),
        ("[time]\nrate_hz = 0\n", r"time\.rate_hz: must be > 0"),
        ("[output]\ncmd = '/x'\n", r"output\.cmd: unknown key"),
        ("[frames]\n", r"frames: unknown section"),
    ],
)
def test_topic_map_errors_name_the_key(tmp_path, text, match):
    p = tmp_path / "t.toml"
    p.write_text(text)
    with pytest.raises(TopicConfigError, match=match):
        load_topic_map(p)


def test_shipped_topic_map_loads():
    from wbjax.rt.ros2.topics import DEFAULT_TOPICS_TOML

    tmap = load_topic_map(DEFAULT_TOPICS_TOML)
    assert [i.role for i in tmap.inputs] == [
        "gnss",
        "odometry",
        "detection",
        "detection",
        "detection",
    ]
    assert tmap.output.command == "/wbjax/cmd" and tmap.local_frame == "map"


# ----------------------------------------------------------------------------- pieces


def test_enu_matches_the_radii_of_curvature():
    """North and east of small offsets at height h: ``(M(phi) + h) dphi`` and
    ``(N(phi) + h) cos(phi) dlam`` (closed forms; the second-order term is ~d^2 / R ~ 1e-7 m at
    d = 1 m, the bar 1e-6 m)."""
    for lat0, lon0 in [(48.137, 11.575), (-33.9, 151.2), (0.0, 0.0), (70.0, -150.0)]:
        f = geo.LocalFrame(lat0, lon0, 100.0)
        phi = math.radians(lat0)
        s2 = math.sin(phi) ** 2
        m = geo.A * (1 - geo.E2) / (1 - geo.E2 * s2) ** 1.5
        n = geo.A / math.sqrt(1 - geo.E2 * s2)
        d = 1e-5  # degrees
        e, no, u = f.enu(lat0 + d, lon0, 100.0)
        assert abs(no - (m + 100.0) * math.radians(d)) < 1e-6 and abs(e) < 1e-6
        e, no, u = f.enu(lat0, lon0 + d, 100.0)
        assert abs(e - (n + 100.0) * math.cos(phi) * math.radians(d)) < 1e-6 and abs(no) < 1e-6
        assert f.enu(lat0, lon0, 150.0) == pytest.approx((0.0, 0.0, 50.0), abs=1e-8)
        for pt in [(30.0, -12.0, 0.0), (-250.0, 400.0, 3.0), (1500.0, 800.0, -2.0)]:
            assert f.enu(*f.geodetic(*pt)) == pytest.approx(pt, abs=1e-8)


def test_quaternion_of_yaw_is_read_back_exactly_where_it_can_be():
    rng = np.random.default_rng(0)
    headings = np.concatenate(
        [
            rng.uniform(-0.6, 0.6, 3000),
            np.round(rng.uniform(-1, 1, 500), 4),
            rng.uniform(-math.pi, math.pi, 500),
            [0.0, math.pi, -math.pi],
        ]
    )
    inexact = 0
    for h in headings:
        (x, y, z, w), exact = quaternion_of_yaw(float(h))
        assert abs(z * z + w * w - 1.0) < 1e-14 and x == y == 0.0
        got = yaw_of(x, y, z, w)
        if exact:
            assert got == h
        else:
            inexact += 1
            assert abs(got - h) < 1e-15 and 1.2 < abs(h) < 1.9  # only near +-pi/2
    assert inexact < 0.01 * len(headings)
    assert all(quaternion_of_yaw(float(h))[1] for h in headings[:3500])  # the lane's headings


@pytest.mark.parametrize("rate", [20.0, 30.0, 7.0])
def test_tick_clock_puts_ticks_at_k_periods(rate):
    c = TickClock(START_NS, rate)
    for k in range(0, 400, 7):
        ns = c.tick_ns(k)
        assert c.seconds(ns) == k * c.period == c.tick_time(k)
        assert c.tick_at_or_after(ns) == k and c.tick_at_or_after(ns + 1) == k + 1
        assert c.tick_at_or_after(ns - 1) == k
        assert c.seconds(ns + 1000) == pytest.approx(k / rate + 1e-6, abs=1e-12)
    assert c.tick_at_or_after(START_NS - 10**9) <= -int(rate) + 1


def test_exported_bag_is_readable_by_rosbags_with_standard_definitions(sil_out, tmp_path):
    """The bag's embedded definitions are the standard ones (an independent reader, rosbags'
    AnyReader with only the bag's own definitions, deserialises every message)."""
    from rosbags.highlevel import AnyReader

    export_log(sil_out / "logs" / "run_0000.jsonl", tmp_path / "b", start_ns=START_NS)
    with AnyReader([tmp_path / "b"]) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        n = sum(1 for c, _, raw in r.messages() if r.deserialize(raw, c.msgtype) is not None)
    assert n == 600 and types["/odom"] == "nav_msgs/msg/Odometry"
    assert json.dumps(types, sort_keys=True).count("PoseWithCovarianceStamped") == 4
