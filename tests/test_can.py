"""The CAN adapter: the shipped mappings by encode/decode round trips, counters (any width and
start), complements, checksums (built in and registered), byte order, steering ratio and rate
limit, extended IDs, sentinels and validity bits, the load-time checks, the one clamp (counted),
and the decode faults (ignored and counted, never raised).

Tolerances: a value survives a round trip to half its signal's resolution (0.001 m/s^2 for
accelerations, 1e-4 rad on wbjax's steering, 0.001 rad on the DBW's steering wheel, 0.005 m on
positions).

Frames built "by hand" here use cantools for the layout and the checksums written out below
(bitwise CRC-8 SAE J1850, byte sums): an independent check of ``rt.can.integrity``.
"""

import math
import random

import can
import pytest

from wbjax.rt.can import CanAdapter, MappingError, load_mapping
from wbjax.rt.can.integrity import (
    CHECKSUMS,
    checksum,
    complement,
    counter_ok,
    register_checksum,
)
from wbjax.rt.can.signals import fit, signal_range
from wbjax.rt.messages import Command, Detection, GnssFix, VehicleFeedback
from wbjax.rt.sil_bus import SimPeer


def crc8_bitwise(data: bytes) -> int:
    """CRC-8 SAE J1850 bit by bit (poly 0x1D, init 0xFF, xorout 0xFF)."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


@pytest.fixture
def wbjax_adapter():
    return CanAdapter(load_mapping("wbjax"))


@pytest.fixture
def dbw_adapter():
    return CanAdapter(load_mapping("dbw_example"))


def _decode(adapter, frame):
    return adapter.mapping.db.decode_message(frame.arbitration_id, frame.data)


def _wbjax_frame(db, name, values, counter=0, check="crc8", extended=False, corrupt=0):
    """A wbjax.dbc frame with its counter and byte-7 checksum, built independently."""
    msg = db.get_message_by_name(name)
    full = {s.name: 0 for s in msg.signals} | values
    if "COUNTER" in full:
        full["COUNTER"] = counter
    raw = bytearray(msg.encode(full))
    body = bytes(raw[:7])
    if check == "crc8":  # the sensor frames: over the ID (4 bytes, little-endian) and the bytes
        value = crc8_bitwise(msg.frame_id.to_bytes(4, "little") + body)
    else:
        value = sum(body) % 256
    raw[7] = (value + corrupt) % 256
    return can.Message(arbitration_id=msg.frame_id, data=bytes(raw), is_extended_id=extended)


def test_wbjax_command_round_trip(wbjax_adapter):
    (frame,) = wbjax_adapter.encode(Command(0.0, -2.345, 0.123, brake=True, feasible=False), 0.05)
    assert frame.arbitration_id == 0x100 and len(frame.data) == 8 and not frame.is_extended_id
    d = _decode(wbjax_adapter, frame)
    assert d["ACCEL_CMD"] == pytest.approx(-2.345, abs=5e-4)
    assert d["STEER_CMD"] == pytest.approx(0.123, abs=5e-5)
    assert (d["ENABLE"], d["BRAKE"], d["FEASIBLE"]) == (1, 1, 0)
    assert wbjax_adapter.clamps == {}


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
    assert checksum("crc8", b"\x00123456789", 0) == 0x4B  # the checksum byte may lead
    assert checksum("crc8_id", b"123456789\x00", 9, 0x300) == crc8_bitwise(
        b"\x00\x03\x00\x00123456789"
    )
    rng = random.Random(1)
    for _ in range(200):  # the table-driven CRC against the bitwise definition
        d = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 9)))
        assert CHECKSUMS["crc8"](d, 0) == crc8_bitwise(d)
    assert complement(0b1011, 4) == 0b0100 and complement(0, 4) == 15
    assert counter_ok(None, 9, 4, 1) and counter_ok(15, 0, 4, 1) and counter_ok(3, 5, 4, 2)
    assert not counter_ok(3, 3, 4, 1) and not counter_ok(3, 5, 4, 1) and not counter_ok(0, 15, 4, 2)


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


def _feedback_frame(adapter, speed, steer, heading, counter=0, bad_checksum=False):
    return _wbjax_frame(
        adapter.mapping.db,
        "WBJAX_FEEDBACK",
        {"SPEED": speed, "STEER_ANGLE": steer, "HEADING": heading},
        counter,
        "sum8",
        corrupt=int(bad_checksum),
    )


def test_wbjax_reports_decode(wbjax_adapter):
    assert wbjax_adapter.decode(_feedback_frame(wbjax_adapter, 7.5, -0.1, 0.2), 1.0) == "feedback"
    fb = wbjax_adapter.feedback()
    assert isinstance(fb, VehicleFeedback) and fb.stamp == 1.0
    assert (fb.speed, fb.steering, fb.heading) == pytest.approx((7.5, -0.1, 0.2), abs=1e-4)
    db = wbjax_adapter.mapping.db
    det = wbjax_adapter.decode(
        _wbjax_frame(db, "WBJAX_DETECTION", {"SENSOR": 2, "POS_X": 12.34, "POS_Y": -5.0, "STD": 1}),
        2.0,
    )
    assert isinstance(det, Detection) and det.sensor == "v2x" and det.stamp == 2.0
    assert det.position == pytest.approx((12.34, -5.0), abs=5e-3)
    assert det.covariance[0][0] == pytest.approx(1.0) and det.covariance[0][1] == 0.0
    fix = wbjax_adapter.decode(
        _wbjax_frame(db, "WBJAX_GNSS", {"POS_X": -100.0, "POS_Y": 3.0, "STD": 0.5}), 2.0
    )
    assert isinstance(fix, GnssFix) and fix.std == pytest.approx(0.5)
    assert fix.position == pytest.approx((-100.0, 3.0), abs=5e-3)
    assert wbjax_adapter.counts == {}


def test_shipped_sensor_frames_reject_junk_by_reason(wbjax_adapter):
    """Item 4: the GNSS and detection frames carry a counter and a CRC-8; random payloads are
    rejected, counted by reason; a good sequence is accepted, one sequence per sensor."""
    a, db = wbjax_adapter, wbjax_adapter.mapping.db
    det = lambda s, c, **kw: _wbjax_frame(  # noqa: E731
        db, "WBJAX_DETECTION", {"SENSOR": s, "POS_X": 20.0, "POS_Y": 1.0, "STD": 0.2}, c, **kw
    )
    # interleaved sensors, each with its own sequence: all accepted
    got = [a.decode(det(s, c % 16), 0.0) for c in range(20) for s in (0, 1, 2)]
    assert all(isinstance(m, Detection) for m in got) and a.counts == {}  # wrapped at 16
    assert a.decode(det(0, 6), 0.0) is None  # 3 -> 6: a jump
    assert a.decode(det(1, 3), 0.0) is None  # 3 -> 3: repeated (a frozen sender)
    assert a.decode(det(2, 4, corrupt=1), 0.0) is None  # bad CRC
    assert isinstance(a.decode(det(0, 7), 0.0), Detection)  # resynchronised after the jump
    assert isinstance(a.decode(det(1, 4), 0.0), Detection)  # the repeat cost only itself
    assert a.counts == {"bad_counter": 2, "bad_checksum": 1}
    # a detection moved to the GNSS ID fails: the CRC covers the ID
    moved = det(0, 8)
    moved = can.Message(arbitration_id=0x301, data=moved.data, is_extended_id=False)
    assert a.decode(moved, 0.0) is None and a.counts["bad_checksum"] == 2
    # random junk on the sensor IDs: essentially all rejected, by CRC first
    rng = random.Random(7)
    accepted = 0
    for _ in range(3000):
        fid = rng.choice((0x300, 0x301))
        data = bytes(rng.randrange(256) for _ in range(8))
        frame = can.Message(arbitration_id=fid, data=data, is_extended_id=False)
        accepted += a.decode(frame, 0.0) is not None
    assert a.counts["bad_checksum"] > 2900 and accepted < 5


def test_decode_never_raises_and_counts_every_frame():
    rng = random.Random(3)
    for name in ("wbjax", "dbw_example", "pacmod3_example"):
        a = CanAdapter(load_mapping(name))
        ids = [m.frame_id for m in a.mapping.reports] + [0x7FF, 0x1ABCDEF]
        for i in range(2000):
            fid = rng.choice(ids)
            ext = fid > 0x7FF or rng.random() < 0.2
            n = rng.choice((0, 1, 2, 5, 7, 8))
            frame = can.Message(
                arbitration_id=fid,
                data=bytes(rng.randrange(256) for _ in range(n)),
                is_extended_id=ext,
                is_error_frame=i % 97 == 0,
            )
            a.decode(frame, float(i))  # never raises
        assert sum(a.counts.values()) > 0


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


def test_extended_frame_with_a_mapped_standard_id_is_not_that_message(wbjax_adapter):
    a = wbjax_adapter
    good = _feedback_frame(a, 5.0, 0.0, 0.0)
    as_29_bit = can.Message(arbitration_id=0x200, data=good.data, is_extended_id=True)
    assert a.decode(as_29_bit, 0.0) is None and a.counts == {"unknown_id": 1}
    assert a.feedback() is None
    assert a.decode(good, 0.0) == "feedback"


# ----------------------------------------------------------------------------- custom DBCs

EXT_DBC = """VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 256 CMD: 8 A
 SG_ ACCEL : 0|16@1- (0.001,0) [-10|10] "m/s^2" B
 SG_ STEER : 16|16@1- (0.0001,0) [-1|1] "rad" B
 SG_ ENABLE : 32|1@1+ (1,0) [0|1] "" B
 SG_ CTR3 : 53|3@1+ (1,0) [0|7] "" B
 SG_ CS : 56|8@1+ (1,0) [0|255] "" B

BO_ 2147483904 CMD_EXT: 8 A
 SG_ ACCEL : 16|16@1- (0.001,0) [-10|10] "m/s^2" B
 SG_ CTR : 15|4@0+ (1,0) [0|15] "" B
 SG_ NCTR : 11|4@0+ (1,0) [0|15] "" B

BO_ 2147484160 SPEED_EXT: 5 B
 SG_ SPEED : 0|16@1+ (0.01,0) [0|655.35] "m/s" A
 SG_ SPEED_OK : 16|1@1+ (1,0) [0|1] "" A
 SG_ STEER : 17|14@1- (0.001,0) [-8.192|8.191] "rad" A
 SG_ CS : 32|8@1+ (1,0) [0|255] "" A
"""


def _mapping(tmp_path, body: str, dbc: str = EXT_DBC):
    (tmp_path / "t.dbc").write_text(dbc)
    p = tmp_path / "t.toml"
    p.write_text('dbc = "t.dbc"\n' + body)
    return p


def test_counter_any_width_and_start_complement_and_extended_command(tmp_path):
    m = load_mapping(
        _mapping(
            tmp_path,
            """
[command]
[[command.messages]]
name = "CMD"
counter = { signal = "CTR3", start = 5 }
checksum = { signal = "CS", algorithm = "xor8" }
signals = { ACCEL = "accel", STEER = "steer", ENABLE = "enable" }
[[command.messages]]
name = "CMD_EXT"
extended = true
counter = "CTR"
complement = "NCTR"
signals = { ACCEL = "accel" }
""",
        )
    )
    a = CanAdapter(m)
    seen, comp = [], []
    for _ in range(6):
        std, ext = a.encode(Command(0.0, 1.0, 0.0), 0.05)
        assert not std.is_extended_id and ext.is_extended_id and ext.arbitration_id == 0x100
        x = 0
        for byte in std.data[:7]:
            x ^= byte
        assert std.data[7] == x
        seen.append(m.db.decode_message("CMD", std.data)["CTR3"])
        e = m.db.decode_message("CMD_EXT", ext.data)
        comp.append((e["CTR"], e["NCTR"]))
    assert seen == [5, 6, 7, 0, 1, 2]  # 3 bits, starting at 5
    assert all(n == (~c & 0xF) for c, n in comp) and [c for c, _ in comp] == [0, 1, 2, 3, 4, 5]


def _speed_ext(db, speed=5.0, ok=1, steer=0.1, ext=True, raw_speed=None, fid=0x200):
    msg = db.get_message_by_name("SPEED_EXT")
    raw = bytearray(msg.encode({"SPEED": speed, "SPEED_OK": ok, "STEER": steer, "CS": 0}))
    if raw_speed is not None:
        raw[0:2] = raw_speed.to_bytes(2, "little")
    raw[4] = sum(raw[:4]) % 256
    return can.Message(arbitration_id=fid, data=bytes(raw), is_extended_id=ext)


def test_extended_reports_sentinels_and_validity_bits(tmp_path):
    m = load_mapping(
        _mapping(
            tmp_path,
            """
[command]
[[command.messages]]
name = "CMD"
signals = { ACCEL = "accel" }
[[feedback]]
name = "SPEED_EXT"
extended = true
checksum = { signal = "CS", algorithm = "sum8" }
signals.SPEED = { field = "speed", invalid = [65535, 65534] }
signals.STEER = { field = "steering", valid = "SPEED_OK" }
""",
        )
    )
    a = CanAdapter(m)
    assert a.decode(_speed_ext(m.db), 1.0) == "feedback"
    assert a.feedback().speed == pytest.approx(5.0) and a.feedback().steering == pytest.approx(0.1)
    # the same ID as an 11-bit frame is not this message
    assert a.decode(_speed_ext(m.db, speed=9.0, ext=False), 2.0) is None
    assert a.counts == {"unknown_id": 1}
    # a sentinel: the speed is missing (not 655.35 m/s), the steering still arrives
    assert a.decode(_speed_ext(m.db, raw_speed=0xFFFF, steer=0.2), 3.0) == "feedback"
    fb = a.feedback()
    assert fb.speed == pytest.approx(5.0) and fb.steering == pytest.approx(0.2)
    assert fb.stamp == 1.0  # the speed is the one of t = 1: it ages out (controller freshness)
    # the validity bit off: the steering is missing
    a.decode(_speed_ext(m.db, speed=6.0, ok=0, steer=0.3), 4.0)
    fb = a.feedback()
    assert fb.speed == pytest.approx(6.0) and fb.steering == pytest.approx(0.2)
    assert a.counts["invalid_value"] == 2


def test_registered_checksum_and_plugins(tmp_path, monkeypatch):
    """The documented hook: an algorithm registered by name (here from a plugin module named in
    the mapping) is used to fill and to verify."""
    (tmp_path / "my_checksums.py").write_text(
        "from wbjax.rt.can.integrity import register_checksum\n"
        "def addr_sum(data, frame_id):\n"
        "    return (sum(data) + (frame_id & 0xFF) + (frame_id >> 8)) & 0xFF\n"
        "register_checksum('addr_sum_test', addr_sum, replace=True)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    body = """
[command]
[[command.messages]]
name = "CMD"
checksum = { signal = "CS", algorithm = "addr_sum_test" }
signals = { ACCEL = "accel" }
"""
    with pytest.raises(MappingError, match=r"checksum\.algorithm: unknown 'addr_sum_test'"):
        CHECKSUMS.pop("addr_sum_test", None)
        load_mapping(_mapping(tmp_path, body))
    m = load_mapping(_mapping(tmp_path, 'plugins = ["my_checksums"]\n' + body))
    (f,) = CanAdapter(m).encode(Command(0.0, 1.0, 0.0), 0.05)
    assert f.data[7] == (sum(f.data[:7]) + 0x00 + 0x01) % 256
    with pytest.raises(ValueError, match="already registered"):
        register_checksum("addr_sum_test", lambda d, i: 0)
    with pytest.raises(MappingError, match=r"plugins\[0\]: cannot import 'nope_missing'"):
        load_mapping(_mapping(tmp_path, 'plugins = ["nope_missing"]\n' + body))


def _write_mapping(tmp_path, body: str):
    src = load_mapping("wbjax").path.parent / "wbjax.dbc"
    (tmp_path / "wbjax.dbc").write_text(src.read_text())
    p = tmp_path / "m.toml"
    p.write_text('dbc = "wbjax.dbc"\n' + body)
    return p


CMD = '[command]\n[[command.messages]]\nname = "WBJAX_COMMAND"\n'
MSG = '[[command.messages]]\nname = "WBJAX_COMMAND"\n'


@pytest.mark.parametrize(
    "body, match",
    [
        (CMD + 'signals = { ACCEL = "accel" }\n', r"signals\.ACCEL: no signal 'ACCEL'"),
        (CMD + 'signals = { ACCEL_CMD = "acceleration" }\n', r"unknown field 'acceleration'"),
        (CMD + 'signals = { ACCEL_CMD = "accel" }\ncounter = "CTR"\n', r"counter: no signal"),
        (CMD + 'signals = { ACCEL_CMD = "accel" }\ncheksum = 1\n', r"cheksum: unknown key"),
        (CMD.replace("WBJAX_COMMAND", "NOPE") + 'signals = { A = "accel" }\n', r"name: no message"),
        (
            "[command]\nsteering_ratio = -1\n" + MSG + 'signals = { ACCEL_CMD = "accel" }\n',
            r"steering_ratio: must be > 0",
        ),
        # load-time validation (issue 17): non-finite numbers, the command range
        (
            "[command]\nsteering_ratio = inf\n" + MSG + 'signals = { ACCEL_CMD = "accel" }\n',
            r"command\.steering_ratio: must be finite, got inf",
        ),
        (
            "[command]\nsteering_ratio = nan\n" + MSG + 'signals = { ACCEL_CMD = "accel" }\n',
            r"command\.steering_ratio: must be finite, got nan",
        ),
        (
            "[command]\nthrottle_per_accel = inf\n" + MSG + 'signals = { ACCEL_CMD = "accel" }\n',
            r"throttle_per_accel: must be finite",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = { field = "accel", scale = nan } }\n',
            r"signals\.ACCEL_CMD\.scale: must be finite, got nan",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = { field = "accel", scale = inf } }\n',
            r"signals\.ACCEL_CMD\.scale: must be finite, got inf",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = { field = "accel", offset = -inf } }\n',
            r"signals\.ACCEL_CMD\.offset: must be finite",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = { field = "accel", scale = 2.0 } }\n',
            r"signals\.ACCEL_CMD: the command range of accel, \[-6, 3\], through it, gives "
            r"\[-12, 6\], outside the writable range \[-10, 10\]",
        ),
        (
            "[command]\nsteering_ratio = 3.0\n"
            + MSG
            + 'signals = { STEER_CMD = "steering_wheel_angle" }\n',
            r"signals\.STEER_CMD: the command range of steering_wheel_angle, \[-1.5, 1.5\]",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = { field = "accel", offset = 8.0 } }\n',
            r"signals\.ACCEL_CMD: the command range",
        ),
        (CMD + "signals = { ENABLE = { const = 2 } }\n", r"signals\.ENABLE\.const: the constant 2"),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\ncomplement = "COUNTER"\n',
            r"complement: needs a counter",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\ncounter = "ACCEL_CMD"\n',
            r"counter: ACCEL_CMD must be an unsigned integer signal",
        ),
        (
            CMD
            + 'signals = { ACCEL_CMD = "accel" }\ncounter = { signal = "COUNTER", start = 16 }\n',
            r"counter\.start: must be in \[0, 15\]",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\nextended = true\n',
            r"extended: the DBC defines WBJAX_COMMAND as a 11-bit \(standard\) frame",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\nchecksum = { signal = "STEER_CMD", '
            'algorithm = "sum8" }\n',
            r"checksum\.signal: STEER_CMD must be one whole byte",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\n[[feedback]]\nname = "WBJAX_FEEDBACK"\n'
            'signals = { SPEED = { field = "speed", invalid = [70000] } }\n',
            r"signals\.SPEED\.invalid\[0\]: must be in \[-32768, 32767\]",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\n[[actuator]]\nname = "a"\n'
            'messages = ["WBJAX_COMMAND"]\noverride = ["WBJAX_FEEDBACK.SPEED"]\n',
            r"actuator\[0\]\.override\[0\]\.signal: 'WBJAX_FEEDBACK' is not a mapped report",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\n[[actuator]]\nname = "a"\n'
            'messages = ["OTHER"]\n',
            r"actuator\[0\]\.messages\[0\]: 'OTHER' is not a command message",
        ),
        (
            CMD + 'signals = { ACCEL_CMD = "accel" }\nperiod_s = 0\n',
            r"period_s: must be > 0",
        ),
    ],
)
def test_mapping_errors_name_the_key(tmp_path, body, match):
    with pytest.raises(MappingError, match=match):
        load_mapping(_write_mapping(tmp_path, body))


def test_mapping_error_box_is_the_controllers():
    """The range is checked over the box the loop gives (its vehicle's), e.g. a wider one."""
    load_mapping("wbjax", box=((-10.0, -1.0), (10.0, 1.0)))
    with pytest.raises(MappingError, match=r"ACCEL_CMD: the command range of accel, \[-11, 3\]"):
        load_mapping("wbjax", box=((-11.0, -0.5), (3.0, 0.5)))


# ----------------------------------------------------------------------------- the one clamp


def test_fit_is_the_one_clamp_and_says_what_it_did():
    db = load_mapping("wbjax").db
    accel = db.get_message_by_name("WBJAX_COMMAND").get_signal_by_name("ACCEL_CMD")
    assert fit(accel, 2.5) == (2.5, None)
    assert fit(accel, -12.0) == (-10.0, "clamped")
    assert fit(accel, math.nan) == (0.0, "non_finite")
    enable = db.get_message_by_name("WBJAX_COMMAND").get_signal_by_name("ENABLE")
    assert fit(enable, 0.7) == (1, None) and fit(enable, 3.0) == (1, "clamped")
    # the writable range is the DBC range within what the bits hold
    std = db.get_message_by_name("WBJAX_GNSS").get_signal_by_name("STD")
    assert signal_range(std) == (0.0, 10.23, False)


def test_runtime_clamps_are_counted_on_both_sides(wbjax_adapter):
    (f,) = wbjax_adapter.encode(Command(0.0, -12.0, float("nan")), 0.05)  # outside the box
    d = _decode(wbjax_adapter, f)
    assert d["ACCEL_CMD"] == -10.0 and d["STEER_CMD"] == 0.0
    assert wbjax_adapter.clamps == {
        "clamped:WBJAX_COMMAND.ACCEL_CMD": 1,
        "non_finite:WBJAX_COMMAND.STEER_CMD": 1,
    }
    assert wbjax_adapter.last_clamps == [
        "clamped:WBJAX_COMMAND.ACCEL_CMD",
        "non_finite:WBJAX_COMMAND.STEER_CMD",
    ]
    peer = SimPeer(load_mapping("wbjax"))  # the simulator writes through the same clamp
    peer.report_frames((Detection.isotropic("lidar", 0.0, (6000.0, 0.0), 0.1),), None, None)
    assert peer.clamps == {"clamped:WBJAX_DETECTION.POS_X": 1}
