"""The CAN adapter: both shipped mappings by encode/decode round trips, counters, checksums,
byte order, steering ratio and rate limit, and the decode faults (ignored and counted).

Tolerances: a value survives a round trip to half its signal's resolution (0.001 m/s^2 for
accelerations, 1e-4 rad on wbjax's steering, 0.001 rad on the DBW's steering wheel).
"""

import can
import pytest

from wbjax.rt.can import CanAdapter, MappingError, load_mapping
from wbjax.rt.can.mapping import checksum
from wbjax.rt.messages import Command, Detection, GnssFix, VehicleFeedback


@pytest.fixture
def wbjax_adapter():
    return CanAdapter(load_mapping("wbjax"))


@pytest.fixture
def dbw_adapter():
    return CanAdapter(load_mapping("dbw_example"))


def _decode(adapter, frame):
    return adapter.mapping.db.decode_message(frame.arbitration_id, frame.data)


def test_wbjax_command_round_trip(wbjax_adapter):
    (frame,) = wbjax_adapter.encode(Command(0.0, -2.345, 0.123, brake=True, feasible=False), 0.05)
    assert frame.arbitration_id == 0x100 and len(frame.data) == 8
    d = _decode(wbjax_adapter, frame)
    assert d["ACCEL_CMD"] == pytest.approx(-2.345, abs=5e-4)
    assert d["STEER_CMD"] == pytest.approx(0.123, abs=5e-5)
    assert (d["ENABLE"], d["BRAKE"], d["FEASIBLE"]) == (1, 1, 0)


def test_wbjax_counter_wraps_and_checksum_is_sum8(wbjax_adapter):
    counters = []
    for _ in range(18):
        (frame,) = wbjax_adapter.encode(Command(0.0, 1.0, 0.0), 0.05)
        counters.append(_decode(wbjax_adapter, frame)["COUNTER"])
        assert frame.data[7] == sum(frame.data[:7]) % 256
    assert counters == [*range(16), 0, 1]  # 4-bit rolling counter


def test_checksums():
    data = bytes([1, 2, 3, 250, 0, 0, 0, 0])
    assert checksum("sum8", data, 7) == (1 + 2 + 3 + 250) % 256
    assert checksum("xor8", data, 7) == 1 ^ 2 ^ 3 ^ 250
    assert checksum("crc8", b"123456789\x00", 9) == 0x4B  # SAE J1850 check value


def test_dbw_messages_big_endian_ratio_and_split(dbw_adapter):
    frames = dbw_adapter.encode(Command(0.0, 1.5, 0.1), 0.05)
    ids = [f.arbitration_id for f in frames]
    assert ids == [0x80, 0x100, 0x104, 0x12C]
    glob, accel, brake, steer = (_decode(dbw_adapter, f) for f in frames)
    assert glob["GLOBAL_ENABLE"] == 1 and glob["CLEAR_OVERRIDE"] == 0
    assert accel == {"ACCEL_ENABLE": 1, "ACCEL_PEDAL_CMD": pytest.approx(0.5, abs=1e-3)}
    assert brake["BRAKE_DECEL_CMD"] == 0.0 and brake["BRAKE_ENABLE"] == 1
    assert steer["STEERING_WHEEL_ANGLE_CMD"] == pytest.approx(14.8 * 0.1, abs=5e-4)
    # big-endian: bytes 1-2 of STEERING_CMD hold the raw value, most significant byte first
    raw = round(14.8 * 0.1 / 0.001)
    assert frames[3].data[1:3] == raw.to_bytes(2, "big", signed=True)
    assert frames[3].data[0] == 1  # STEER_ENABLE
    _, accel, brake, _ = (
        _decode(dbw_adapter, f) for f in dbw_adapter.encode(Command(0.0, -2.0, 0.1), 0.05)
    )
    assert accel["ACCEL_PEDAL_CMD"] == 0.0
    assert brake["BRAKE_DECEL_CMD"] == pytest.approx(2.0, abs=1e-3)


def test_dbw_global_counter_is_8_bit(dbw_adapter):
    seen = [
        _decode(dbw_adapter, dbw_adapter.encode(Command(0.0, 0.0, 0.0), 0.05)[0])["COUNTER"]
        for _ in range(258)
    ]
    assert seen[:3] == [0, 1, 2] and seen[255:] == [255, 0, 1]


def test_steering_rate_limit(dbw_adapter):
    rate, ratio, dt = 5.0, 14.8, 0.05
    angles = []
    for _ in range(30):  # 0.4 rad x 14.8 = 5.92 rad at 0.25 rad per frame: 24 frames
        frames = dbw_adapter.encode(Command(0.0, 0.0, 0.0 if not angles else 0.4), dt)
        angles.append(_decode(dbw_adapter, frames[3])["STEERING_WHEEL_ANGLE_CMD"])
    steps = [b - a for a, b in zip(angles, angles[1:], strict=False)]
    assert all(s == pytest.approx(rate * dt, abs=1e-3) for s in steps[:23])  # limited
    assert angles[-1] == pytest.approx(0.4 * ratio, abs=1e-3)  # and then reached
    fields = dbw_adapter.command_fields(Command(0.0, 0.0, -0.4), dt)
    assert fields["steering_wheel_angle"] == pytest.approx(0.4 * ratio - rate * dt)
    assert fields["steer"] == pytest.approx((0.4 * ratio - rate * dt) / ratio)


def _feedback_frame(adapter, speed, steer, heading, bad_checksum=False):
    db = adapter.mapping.db
    raw = bytearray(
        db.encode_message(
            "WBJAX_FEEDBACK",
            {"SPEED": speed, "STEER_ANGLE": steer, "HEADING": heading, "COUNTER": 0, "CHECKSUM": 0},
        )
    )
    raw[7] = (sum(raw[:7]) + bad_checksum) % 256
    return can.Message(arbitration_id=0x200, data=bytes(raw), is_extended_id=False)


def test_wbjax_reports_decode(wbjax_adapter):
    assert wbjax_adapter.decode(_feedback_frame(wbjax_adapter, 7.5, -0.1, 0.2), 1.0) == "feedback"
    fb = wbjax_adapter.feedback()
    assert isinstance(fb, VehicleFeedback) and fb.stamp == 1.0
    assert (fb.speed, fb.steering, fb.heading) == pytest.approx((7.5, -0.1, 0.2), abs=1e-4)
    db = wbjax_adapter.mapping.db
    det = wbjax_adapter.decode(
        can.Message(
            arbitration_id=0x300,
            is_extended_id=False,
            data=db.encode_message(
                "WBJAX_DETECTION", {"SENSOR": 2, "POS_X": 12.34, "POS_Y": -5.0, "STD": 1.0}
            ),
        ),
        2.0,
    )
    assert isinstance(det, Detection) and det.sensor == "v2x" and det.stamp == 2.0
    assert det.position == pytest.approx((12.34, -5.0), abs=5e-3)
    assert det.covariance[0][0] == pytest.approx(1.0) and det.covariance[0][1] == 0.0
    fix = wbjax_adapter.decode(
        can.Message(
            arbitration_id=0x301,
            is_extended_id=False,
            data=db.encode_message("WBJAX_GNSS", {"POS_X": -100.0, "POS_Y": 3.0, "STD": 0.5}),
        ),
        2.0,
    )
    assert isinstance(fix, GnssFix) and fix.std == pytest.approx(0.5)
    assert fix.position == pytest.approx((-100.0, 3.0), abs=5e-3)


def test_dbw_feedback_from_two_reports_and_valid_bit(dbw_adapter):
    db = dbw_adapter.mapping.db

    def spd(v, ok):
        data = db.encode_message(
            "VEHICLE_SPEED_RPT", {"VEHICLE_SPEED": v, "VEHICLE_SPEED_VALID": ok}
        )
        return can.Message(arbitration_id=0x400, is_extended_id=False, data=data)

    assert dbw_adapter.decode(spd(6.0, 1), 1.0) == "feedback"
    assert dbw_adapter.feedback() is None  # no steering report yet
    dbw_adapter.decode(
        can.Message(
            arbitration_id=0x22C,
            is_extended_id=False,
            data=db.encode_message(
                "STEERING_RPT", {"STEERING_WHEEL_ANGLE": 2.96, "STEERING_ENABLED": 1}
            ),
        ),
        1.5,
    )
    fb = dbw_adapter.feedback()
    assert fb.speed == pytest.approx(6.0) and fb.steering == pytest.approx(2.96 / 14.8)
    assert fb.stamp == 1.0 and fb.heading is None  # the oldest part; no heading on this bus
    assert dbw_adapter.decode(spd(9.0, 0), 2.0) is None
    assert dbw_adapter.counts == {"not_valid": 1}
    assert dbw_adapter.feedback().speed == pytest.approx(6.0)


def test_malformed_and_unknown_frames_are_ignored_and_counted(wbjax_adapter):
    a = wbjax_adapter
    good = _feedback_frame(a, 5.0, 0.0, 0.0)
    assert (
        a.decode(can.Message(arbitration_id=0x7FF, data=b"\x00" * 8, is_extended_id=False), 0.0)
        is None
    )
    assert (
        a.decode(can.Message(arbitration_id=0x200, data=good.data[:5], is_extended_id=False), 0.0)
        is None
    )
    assert a.decode(_feedback_frame(a, 5.0, 0.0, 0.0, bad_checksum=True), 0.0) is None
    assert a.decode(can.Message(arbitration_id=0x200, is_error_frame=True), 0.0) is None
    assert (
        a.decode(can.Message(arbitration_id=0x100, data=b"\x00" * 8, is_extended_id=False), 0.0)
        is None
    )  # our own command echoed: not counted
    assert a.counts == {"unknown_id": 1, "malformed": 1, "bad_checksum": 1, "error_frame": 1}
    assert a.feedback() is None  # nothing usable arrived
    assert a.decode(good, 0.0) == "feedback"


def _write_mapping(tmp_path, body: str):
    src = load_mapping("wbjax").path.parent / "wbjax.dbc"
    (tmp_path / "wbjax.dbc").write_text(src.read_text())
    p = tmp_path / "m.toml"
    p.write_text('dbc = "wbjax.dbc"\n' + body)
    return p


CMD = '[command]\n[[command.messages]]\nname = "WBJAX_COMMAND"\n'


@pytest.mark.parametrize(
    "body, match",
    [
        (CMD + 'signals = { ACCEL = "accel" }\n', r"signals\.ACCEL: no signal 'ACCEL'"),
        (CMD + 'signals = { ACCEL_CMD = "acceleration" }\n', r"unknown field 'acceleration'"),
        (CMD + 'signals = { ACCEL_CMD = "accel" }\ncounter = "CTR"\n', r"counter: no signal"),
        (CMD + 'signals = { ACCEL_CMD = "accel" }\ncheksum = 1\n', r"cheksum: unknown key"),
        (CMD.replace("WBJAX_COMMAND", "NOPE") + 'signals = { A = "accel" }\n', r"name: no message"),
        (
            '[command]\nsteering_ratio = -1\n[[command.messages]]\nname = "WBJAX_COMMAND"\n'
            'signals = { ACCEL_CMD = "accel" }\n',
            r"steering_ratio: must be > 0",
        ),
    ],
)
def test_mapping_errors_name_the_key(tmp_path, body, match):
    with pytest.raises(MappingError, match=match):
        load_mapping(_write_mapping(tmp_path, body))
