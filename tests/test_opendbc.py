"""A public third-party DBC (issue 17 item 5): the Tesla Model 3 party bus of commaai/opendbc
(MIT; tests/data/opendbc/SOURCE.md) with a mapping of ours (tests/data/opendbc/tesla_model3.toml).

The loop runs the controller on the crossing of tests/rt_world.py over python-can's
``virtual`` interface, clocked by the test at 100 Hz (control cycles every 50 ms, the 50 Hz
steering and 25 Hz acceleration messages in between). Every frame it sends is decoded by an
**independent decoder** (a cantools database loaded straight from the DBC, not through the
mapping) and its checksum **recomputed by hand** (the frame's other bytes plus the two ID
bytes); the decoded values must be the command of the moment: the acceleration to the signal's
resolution (0.04 m/s^2, half of it), the steering-wheel angle ``-deg(12 delta)`` approached at
the configured wheel rate (4.36 rad/s: 5 deg per 20 ms frame), frame by frame against an
independent model of that limit (0.1 deg). Reports built the same way (counters, hand
checksums, SNA, the quality flag, hands-on level, EAC_FAULT) drive the feedback and the engage
state machine.
"""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import can
import cantools
import pytest
from rt_world import World

from wbjax.rt.loop import DEFAULT_VEHICLE_TOML, VehicleLoop, load_vehicle_config
from wbjax.rt.messages import GnssFix

DATA = Path(__file__).parent / "data" / "opendbc"
STEER_ID, ACCEL_ID, SPEED_ID, EPAS_ID = 0x488, 0x2B9, 0x257, 0x370
RATIO, WHEEL_RATE = 12.0, 4.36


def tesla_sum(data: bytes, frame_id: int, at: int) -> int:
    """By hand: every byte but the checksum's own, plus both bytes of the ID, mod 256."""
    return (
        sum(b for i, b in enumerate(data) if i != at) + (frame_id & 0xFF) + (frame_id >> 8)
    ) % 256


@pytest.fixture
def db():
    return cantools.database.load_file(str(DATA / "tesla_model3_party.dbc"))


@pytest.fixture
def cfg(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(DATA))  # the mapping's plugin (tesla_checksum)
    text = DEFAULT_VEHICLE_TOML.read_text()
    text = text.replace('mapping = "wbjax"', f'mapping = "{DATA / "tesla_model3.toml"}"')
    text = text.replace('channel = "wbjax"', f'channel = "tesla-{uuid.uuid4().hex}"')
    (tmp_path / "vehicle.toml").write_text(text)
    return load_vehicle_config(tmp_path / "vehicle.toml")


def _report(db, name, counter, checksum_byte, **values):
    msg = db.get_message_by_name(name)
    full = {s.name: 0 for s in msg.signals} | values
    full[[s.name for s in msg.signals if s.name.endswith("Counter")][0]] = counter % 16
    raw = bytearray(msg.encode(full))
    raw[checksum_byte] = tesla_sum(raw, msg.frame_id, checksum_byte)
    return can.Message(arbitration_id=msg.frame_id, data=bytes(raw), is_extended_id=False)


def _speed(db, n, kph=28.8, raw=None):
    f = _report(db, "DI_speed", n, 0, DI_vehicleSpeed=kph)
    if raw is not None:  # a raw value (SNA = 4095) at bits 12..23
        data = bytearray(f.data)
        data[1] = (data[1] & 0x0F) | ((raw & 0x0F) << 4)
        data[2] = raw >> 4
        data[0] = tesla_sum(data, SPEED_ID, 0)
        f = can.Message(arbitration_id=SPEED_ID, data=bytes(data), is_extended_id=False)
    return f


def _epas(db, n, sas_deg=0.0, qf=1, hands=0, eac=2, fault=0):
    return _report(
        db,
        "EPAS3S_sysStatus",
        n,
        7,
        EPAS3S_internalSAS=sas_deg,
        EPAS3S_internalSASQF=qf,
        EPAS3S_handsOnLevel=hands,
        EPAS3S_eacStatus=eac,
        EPAS3S_steeringFault=fault,
    )


def test_frames_sent_decode_independently_to_the_commanded_values(cfg, db):
    world = World(seed=3, sigma_gps=0.02)  # a precise fix: smooth commands (the MPC plans from it)
    sim = can.Bus(interface="virtual", channel=cfg.can.channel)
    listener = can.Bus(interface="virtual", channel=cfg.can.channel)
    steer_frames, accel_frames = [], []  # (decoded, the command it must carry)
    with VehicleLoop(cfg, simulated=True) as loop:
        n_rpt = 0
        steer_meas = 0.0
        for tick in range(240):  # 2.4 s at 100 Hz
            t = tick * 0.01
            if tick % 5 == 0:  # the car's reports and the other sensors, then a control cycle
                world.t = t
                sim.send(_speed(db, n_rpt, kph=world.av.v * 3.6))
                sim.send(_epas(db, n_rpt, sas_deg=-math.degrees(steer_meas * RATIO)))
                n_rpt += 1
                fix = world.gnss()  # (heading from the INS: not on this bus)
                for m in (*world.detections(), GnssFix(t, fix.position, fix.std, world.av.psi)):
                    loop.post(m)
                cmd = loop.cycle(now=t)
                world.advance((cmd.accel, cmd.steer))
                steer_meas = cmd.steer
            else:
                loop.service(now=t)
                cmd = loop.last_command
            for f in iter(lambda: listener.recv(timeout=0.0), None):
                if f.arbitration_id == STEER_ID:
                    assert f.data[3] == tesla_sum(f.data, STEER_ID, 3)  # checksum by hand
                    steer_frames.append((db.decode_message(STEER_ID, f.data), cmd))
                elif f.arbitration_id == ACCEL_ID:
                    assert f.data[7] == tesla_sum(f.data, ACCEL_ID, 7)
                    accel_frames.append((db.decode_message(ACCEL_ID, f.data), cmd))
        assert loop.adapter.counts == {} and loop.adapter.clamps == {}
        assert loop.controller.state.rejected == {}
    sim.shutdown()
    listener.shutdown()
    assert len(steer_frames) == 120 and len(accel_frames) == 60  # 50 Hz and 25 Hz over 2.4 s
    assert [d["DAS_steeringControlCounter"] for d, _ in steer_frames] == [
        i % 16 for i in range(120)
    ]
    assert [d["DAS_controlCounter"] for d, _ in accel_frames] == [i % 8 for i in range(60)]
    # the steering actuator engages after 2 frames of NONE
    types = [str(d["DAS_steeringControlType"]) for d, _ in steer_frames]
    assert types[:2] == ["NONE", "NONE"] and set(types[2:]) == {"ANGLE_CONTROL"}
    statuses = {c.status for _, c in steer_frames}
    assert "ok" in statuses  # the controller drove (not only cautious stops)
    for d, c in accel_frames:
        assert d["DAS_accelMin"] == pytest.approx(c.accel, abs=0.02)
        assert d["DAS_accelMax"] == pytest.approx(c.accel, abs=0.02)
        assert str(d["DAS_accState"]) == "ACC_ON"
    # each angle is the commanded -deg(12 delta), approached at the wheel rate: an independent
    # model of the limiter, frame by frame (0.1 deg: the previous frame's quantisation + half
    # of this one's)
    step = math.degrees(WHEEL_RATE * 0.02)
    prev, exact = None, 0
    for d, c in steer_frames:
        want = -math.degrees(RATIO * c.steer)
        got = d["DAS_steeringAngleRequest"]
        if prev is not None:
            assert got == pytest.approx(min(max(want, prev - step), prev + step), abs=0.1)
            exact += abs(got - want) <= 0.05
        prev = got
    assert exact > 20  # (and where the rate does not bind, the angle is the command's)


def test_reports_feedback_sna_quality_flag_override_and_fault(cfg, db):
    with VehicleLoop(cfg, simulated=True) as loop:
        a = loop.adapter
        a.request_engage(0.0, "start")
        assert a.decode(_speed(db, 0, kph=36.0), 1.0) == "feedback"
        assert a.decode(_epas(db, 0, sas_deg=-60.0), 1.0) == "feedback"
        fb = a.feedback()
        assert fb.speed == pytest.approx(10.0, abs=0.08 / 3.6)
        assert fb.steering == pytest.approx(math.radians(60.0) / RATIO, abs=1e-3)
        # SNA speed and an out-of-spec angle are missing data, not 285 kph or a wrong angle
        a.decode(_speed(db, 1, raw=4095), 2.0)
        a.decode(_epas(db, 1, sas_deg=200.0, qf=0), 2.0)
        fb = a.feedback()
        assert fb.speed == pytest.approx(10.0, abs=0.08 / 3.6) and fb.stamp == 1.0
        assert a.counts == {"invalid_value": 2}
        # a repeated counter and a wrong checksum are rejected
        assert a.decode(_speed(db, 1, kph=50.0), 3.0) is None
        bad = bytearray(_epas(db, 2).data)
        bad[7] ^= 0x01
        assert (
            a.decode(
                can.Message(arbitration_id=EPAS_ID, data=bytes(bad), is_extended_id=False), 3.0
            )
            is None
        )
        assert a.counts == {"invalid_value": 2, "bad_counter": 1, "bad_checksum": 1}
        for _ in range(2):
            a.encode(loop._brake(0.0), 0.02, [(STEER_ID, False)])
        assert a.engage_states() == {"steering": "engaged"}
        # hands on the wheel (level 3): disengaged, and it stays so
        a.decode(_epas(db, 2, hands=3), 4.0)
        assert a.engage_states() == {"steering": "disengaged"}
        a.decode(_epas(db, 3, hands=0), 4.1)
        assert a.engage_states() == {"steering": "disengaged"}
        a.request_engage(4.2)
        a.encode(loop._brake(0.0), 0.02, [(STEER_ID, False)])
        a.encode(loop._brake(0.0), 0.02, [(STEER_ID, False)])
        assert a.engage_states() == {"steering": "engaged"}
        a.decode(_epas(db, 4, eac=3), 5.0)  # EAC_FAULT
        assert a.engage_states() == {"steering": "disengaged"}
        assert [e.reason for e in a.events][-1] == "fault: EPAS3S_sysStatus.EPAS3S_eacStatus"
