"""Drive-by-wire kits: the engage state machine per actuator, messages at their own rate, the
minimum gap between frames, re-engagement only on request (API, CLI, CAN), every transition
logged; on the shipped PACMod 3-class example (``pacmod3_example``).

The loop runs on python-can's ``virtual`` interface, clocked by the test (``cycle(now)``,
``service(now)``, or ``run`` with a fake clock), so nothing depends on the machine's speed
except the minimum-gap test, which measures the frames' send times (a lower bound only).
"""

import json
import os
import signal
import threading
import time
import uuid

import can
import pytest

from wbjax.cli import main as cli_main
from wbjax.rt.can import CanAdapter, load_mapping
from wbjax.rt.can import engage as E
from wbjax.rt.loop import DEFAULT_VEHICLE_TOML, VehicleLoop, load_vehicle_config
from wbjax.rt.messages import Command, GnssFix

PERIOD = 1.0 / 30.0
IDS = {"GLOBAL_CMD": 0x80, "ACCEL_CMD": 0x100, "BRAKE_DECEL_CMD": 0x13C, "STEERING_CMD": 0x12C}


# ----------------------------------------------------------------------------- the machine


def test_state_machine_transitions():
    s = E.initial()
    assert s.state == E.DISENGAGED
    s, t = E.request(s, 2, "x", 1.0)
    assert s.state == E.ENGAGING and t == E.Transition(
        1.0, "x", E.DISENGAGED, E.ENGAGING, "request"
    )
    s, t = E.sent(s, "x", 1.1)
    assert s.state == E.ENGAGING and t is None
    s, t = E.sent(s, "x", 1.2)
    assert s.state == E.ENGAGED and t.new == E.ENGAGED
    assert E.request(s, 2, "x", 1.3) == (s, None)  # already engaged: no-op
    s, t = E.report(s, True, None, "x", 2.0, "RPT.OVERRIDE")
    assert s.state == E.DISENGAGED and t.reason == "override: RPT.OVERRIDE"
    s2, t = E.request(s, 2, "x", 2.1)
    assert s2 == s and t.old == t.new == E.DISENGAGED and "refused: override" in t.reason
    s, _ = E.report(s, False, None, "x", 2.2)
    assert s.state == E.DISENGAGED  # never re-engages by itself
    s, _ = E.request(s, 0, "x", 2.3)
    assert s.state == E.ENGAGED  # engage_frames = 0: at once
    s, t = E.report(s, None, True, "x", 3.0)
    assert s.state == E.DISENGAGED and t.reason == "fault"
    s, _ = E.report(s, None, False, "x", 3.1)
    s, _ = E.request(s, 1, "x", 3.2)
    s, t = E.report(s, True, None, "x", 3.3)  # an override while engaging
    assert s.state == E.DISENGAGED


# ----------------------------------------------------------------------------- PACMod


@pytest.fixture
def cfg(tmp_path):
    text = DEFAULT_VEHICLE_TOML.read_text().replace(
        'mapping = "wbjax"', 'mapping = "pacmod3_example"'
    )
    text = text.replace('channel = "wbjax"', f'channel = "pm-{uuid.uuid4().hex}"')
    p = tmp_path / "vehicle.toml"
    p.write_text(text)
    return load_vehicle_config(p)


def _report(db, name, **values):
    msg = db.get_message_by_name(name)
    data = msg.encode({s.name: 0 for s in msg.signals} | values)
    return can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False)


def _frames(bus):
    out = []
    while (f := bus.recv(timeout=0.0)) is not None:
        out.append(f)
    return out


def _enable(db, frames, name):
    return [
        db.decode_message(IDS[name], f.data)["ENABLE"]
        for f in frames
        if f.arbitration_id == IDS[name]
    ]


def test_pacmod_engages_on_a_transition_disengages_on_override_and_reengages_on_request(
    cfg, tmp_path
):
    log = tmp_path / "run.jsonl"
    listener = can.Bus(interface="virtual", channel=cfg.can.channel)
    sim = can.Bus(interface="virtual", channel=cfg.can.channel)
    db = load_mapping("pacmod3_example").db
    t = 0.0
    with VehicleLoop(cfg, log_path=log, simulated=True) as loop:

        def tick(n=1):  # n frames of every message at 30 Hz; a control cycle every 50 ms
            nonlocal t
            for _ in range(n):
                if loop.k == 0 or t + 1e-9 >= loop.k * 0.05:
                    loop.cycle(now=t)
                else:
                    loop.service(now=t)
                t += PERIOD

        tick(6)
        sent = _frames(listener)
        steer = _enable(db, sent, "STEERING_CMD")
        assert steer == [0, 0, 0, 1, 1, 1]  # DISABLE -> ENABLE after 3 frames at 30 Hz
        assert _enable(db, sent, "ACCEL_CMD") == [0, 0, 0, 1, 1, 1]
        glob = [db.decode_message(0x80, f.data) for f in sent if f.arbitration_id == 0x80]
        assert [g["COUNTER"] for g in glob] == [0, 1, 2, 3, 4, 5]
        assert all(g["COMPLEMENT"] == (~g["COUNTER"] & 0xF) for g in glob)
        assert loop.adapter.engage_states() == dict.fromkeys(
            ("accel", "brake", "steering"), "engaged"
        )

        # the operator takes the wheel: steering drops out, the others stay
        sim.send(_report(db, "STEERING_RPT", OVERRIDE_ACTIVE=1, OUTPUT_VALUE=0.3))
        tick(3)
        sent = _frames(listener)
        assert _enable(db, sent, "STEERING_CMD") == [0, 0, 0]
        assert _enable(db, sent, "ACCEL_CMD") == [1, 1, 1]
        # a request while the override is still reported is refused
        loop.request_engage()
        tick(2)
        assert _enable(db, _frames(listener), "STEERING_CMD") == [0, 0]
        # the override ends: still disengaged (never automatically)
        sim.send(_report(db, "STEERING_RPT", OVERRIDE_ACTIVE=0, OUTPUT_VALUE=0.1))
        tick(30)
        assert set(_enable(db, _frames(listener), "STEERING_CMD")) == {0}
        assert loop.adapter.engage_states()["steering"] == "disengaged"
        # an explicit request: DISABLE frames again, then ENABLE
        loop.request_engage("steering")
        tick(6)
        assert _enable(db, _frames(listener), "STEERING_CMD") == [0, 0, 0, 1, 1, 1]
        # a fault on the global report drops all three
        sim.send(_report(db, "GLOBAL_RPT", PACMOD_SYSTEM_FAULT_ACTIVE=1))
        tick(2)
        sent = _frames(listener)
        for name in ("ACCEL_CMD", "BRAKE_DECEL_CMD", "STEERING_CMD"):
            assert _enable(db, sent, name) == [0, 0]
        res = loop._finish("cycles")
    assert res.engage == dict.fromkeys(("accel", "brake", "steering"), "disengaged")
    assert res.service_sends > 0
    events = [json.loads(x) for x in log.read_text().splitlines() if '"type": "engage"' in x]
    steering = [(e["old"], e["new"], e["reason"]) for e in events if e["actuator"] == "steering"]
    assert steering == [
        ("disengaged", "engaging", "start"),
        ("engaging", "engaged", "engage frames sent"),
        ("engaged", "disengaged", "override: STEERING_RPT.OVERRIDE_ACTIVE"),
        ("disengaged", "disengaged", "request refused: override active"),
        ("disengaged", "engaging", "request"),
        ("engaging", "engaged", "engage frames sent"),
        ("engaged", "disengaged", "fault: GLOBAL_RPT.PACMOD_SYSTEM_FAULT_ACTIVE"),
    ]
    # the measured steering angle came through the report (feedback)
    listener.shutdown()
    sim.shutdown()


def test_engage_request_from_a_can_input(tmp_path):
    data = load_mapping("pacmod3_example").path.parent
    dbc = (data / "pacmod3_example.dbc").read_text() + (
        '\nBO_ 1280 USER_BUTTON_RPT: 1 USER_PC\n SG_ ENGAGE : 0|1@0+ (1,0) [0|1] "" PACMOD\n'
    )
    (tmp_path / "p.dbc").write_text(dbc)
    toml = (data / "pacmod3_example.toml").read_text().replace("pacmod3_example.dbc", "p.dbc")
    toml = toml.replace(
        "[engage]\nat_start = true",
        '[[status]]\nname = "USER_BUTTON_RPT"\n\n[engage]\nat_start = false\n'
        'request = "USER_BUTTON_RPT.ENGAGE"',
    )
    (tmp_path / "p.toml").write_text(toml)
    m = load_mapping(tmp_path / "p.toml")
    a = CanAdapter(m)
    cmd = Command(0.0, 0.5, 0.0)
    assert a.engage_states()["accel"] == "disengaged"
    btn = lambda v: _report(m.db, "USER_BUTTON_RPT", ENGAGE=v)  # noqa: E731
    a.decode(btn(1), 1.0)  # rising edge: a request
    assert a.engage_states()["accel"] == "engaging"
    for _ in range(3):
        a.encode(cmd, PERIOD)
    assert a.engage_states()["accel"] == "engaged"
    a.decode(_report(m.db, "ACCEL_RPT", OVERRIDE_ACTIVE=1), 2.0)
    a.decode(_report(m.db, "ACCEL_RPT", OVERRIDE_ACTIVE=0), 2.1)
    a.decode(btn(1), 2.2)  # held: no new edge, no request
    assert a.engage_states()["accel"] == "disengaged"
    a.decode(btn(0), 2.3)
    a.decode(btn(1), 2.4)
    assert a.engage_states()["accel"] == "engaging"
    assert [e.reason for e in a.events if e.actuator == "accel"][-1] == (
        "CAN request USER_BUTTON_RPT.ENGAGE"
    )


def test_sentinels_of_the_pacmod_reports_are_missing_data(cfg):
    a = CanAdapter(load_mapping("pacmod3_example"))
    db = a.mapping.db
    a.decode(_report(db, "VEHICLE_SPEED_RPT", VEHICLE_SPEED=5.0), 1.0)
    a.decode(_report(db, "STEERING_RPT", OUTPUT_VALUE=1.48), 1.0)
    fb = a.feedback()
    assert fb.speed == pytest.approx(5.0) and fb.steering == pytest.approx(0.1)
    for raw in (32766, 32767):  # ERROR, NOT_AVAIL
        msg = db.get_message_by_name("STEERING_RPT")
        data = bytearray(msg.encode({s.name: 0 for s in msg.signals}))
        data[5:7] = raw.to_bytes(2, "big")  # OUTPUT_VALUE: big-endian, bytes 5-6
        assert str(db.decode_message(0x22C, bytes(data))["OUTPUT_VALUE"]) in ("ERROR", "NOT_AVAIL")
        a.decode(can.Message(arbitration_id=0x22C, data=bytes(data), is_extended_id=False), 2.0)
        assert a.feedback().steering == pytest.approx(0.1)  # not 32.767 / 14.8 rad
        assert a.feedback().stamp == 1.0  # the old value, ageing out
    assert a.counts == {"invalid_value": 2}


def test_messages_at_their_own_rate_in_run(cfg):
    """30 Hz messages with a 20 Hz controller: 1 s of ``run`` on a fake clock sends each
    command message 30 times while the controller runs 20 cycles."""
    now = [0.0]
    listener = can.Bus(interface="virtual", channel=cfg.can.channel)
    with VehicleLoop(
        cfg, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + max(s, 0.0))
    ) as loop:
        loop.post(GnssFix(0.0, (0.0, 0.0), 0.5, 0.0))
        res = loop.run(cycles=19)
    counts = {}
    for f in _frames(listener):
        counts[f.arbitration_id] = counts.get(f.arbitration_id, 0) + 1
    listener.shutdown()
    assert res.cycles == 19
    # 19 cycles (t = 0 .. 0.9 s) and the frames due before the 20th tick (0.95 s): 29 each
    assert counts == {fid: 29 for fid in IDS.values()}, counts
    # between the cycles: all but the first cycle's four (the 30 Hz times fall between ticks)
    assert res.service_sends == 4 * 28


def test_minimum_gap_between_frames(cfg):
    listener = can.Bus(interface="virtual", channel=cfg.can.channel)
    with VehicleLoop(cfg) as loop:
        for k in range(5):
            loop.cycle(now=0.05 * k)
    stamps = [f.timestamp for f in _frames(listener)]
    listener.shutdown()
    gaps = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert len(gaps) >= 3 and min(gaps) >= 0.0005 - 2e-5, gaps


def test_cli_sigusr1_requests_engagement(cfg, tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(VehicleLoop, "request_engage", lambda self, a=None: calls.append(a))
    conf = tmp_path / "vehicle.toml"  # (the fixture's file, pacmod3_example on a fresh channel)
    # Send the signal once the command has installed its handler (a fixed delay raced the
    # command's start-up on a loaded machine, and the default action of SIGUSR1 kills).
    # A no-op handler of the test's own meanwhile: a late signal is harmless.
    original = signal.signal(signal.SIGUSR1, lambda *_: None)
    default = signal.getsignal(signal.SIGUSR1)
    stop = threading.Event()

    def _signal_when_handled() -> None:
        while not stop.is_set():
            if signal.getsignal(signal.SIGUSR1) is not default:
                os.kill(os.getpid(), signal.SIGUSR1)
                return
            time.sleep(0.002)

    sender = threading.Thread(target=_signal_when_handled, daemon=True)
    sender.start()
    try:
        assert cli_main(["vehicle", "--config", str(conf), "--duration", "0.4"]) == 0
    finally:
        stop.set()
        sender.join()
        signal.signal(signal.SIGUSR1, original)
    assert calls == [None]
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["engage"] == dict.fromkeys(("accel", "brake", "steering"), "engaged")
