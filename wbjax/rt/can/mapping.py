"""The TOML mapping of wbjax's messages onto a vehicle's DBC (no JAX).

A vehicle needs only its DBC and one mapping file::

    dbc = "wbjax.dbc"                  # relative to the mapping file
    [command]
    steering_ratio = 1.0               # steering-wheel angle / road-wheel angle
    steering_rate_limit = 1.0          # rad/s, on the steering-wheel angle
    throttle_per_accel = 0.3333        # pedal fraction per m/s^2 ("throttle" field)

    [[command.messages]]               # one table per command message, sent every cycle
    name = "WBJAX_COMMAND"
    counter = "COUNTER"                # optional rolling counter, mod 2^length
    checksum = { signal = "CHECKSUM", algorithm = "sum8" }   # optional
    signals = { ACCEL_CMD = "accel", ENABLE = "enable", ... }

    [[feedback]]                       # odometry reports; also [[detection]] and [[gnss]]
    name = "WBJAX_FEEDBACK"
    valid = "SPEED_VALID"              # optional: frames with this signal 0 are ignored
    signals = { SPEED = "speed", STEER_ANGLE = { field = "steering_wheel_angle", scale = 1.0 } }

A signal maps to a field name, ``{ field = ..., scale = s }`` (signal = s * field for commands,
field = s * signal for reports), or ``{ const = value }`` (commands only).

Command fields: ``accel`` (m/s^2), ``throttle`` (pedal fraction ``clip(accel * throttle_per_accel,
0, 1)``), ``brake_decel`` (``max(-accel, 0)``, m/s^2), ``steer`` (road wheel, rad, after the rate
limit), ``steering_wheel_angle`` (``steer * steering_ratio``, rate-limited), ``steering_rate_limit``
(the configured limit), ``enable``, ``throttle_enable`` (enable and accel > 0), ``brake_enable``
(enable and accel <= 0), ``brake`` (the stop flag), ``feasible``. Report fields: feedback ``speed``,
``steering`` (road wheel), ``steering_wheel_angle`` (divided by the ratio), ``heading``,
``yaw_rate``; detection ``sensor`` (index into ``messages.SENSORS``), ``x``, ``y``, ``std``; gnss
``x``, ``y``, ``std``, ``heading``. Checksums: ``sum8`` (sum of the other bytes mod 256),
``xor8``, ``crc8`` (SAE J1850: poly 0x1D, init 0xFF, final xor 0xFF), over the frame's other bytes.

:func:`load_mapping` checks everything against the DBC and names the bad key in its error.
"""

from __future__ import annotations

import functools
import operator
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

import cantools

__all__ = [
    "CHECKSUMS",
    "COMMAND_FIELDS",
    "REPORT_FIELDS",
    "MappingError",
    "SignalMap",
    "MessageMap",
    "Mapping",
    "BUILTIN_MAPPINGS",
    "load_mapping",
    "checksum",
]

DATA_DIR = Path(__file__).parent / "data"
BUILTIN_MAPPINGS = {"wbjax": DATA_DIR / "wbjax.toml", "dbw_example": DATA_DIR / "dbw_example.toml"}
"""Mappings shipped with wbjax, by name (usable wherever a mapping path is asked for)."""

COMMAND_FIELDS = (
    "accel",
    "throttle",
    "brake_decel",
    "steer",
    "steering_wheel_angle",
    "steering_rate_limit",
    "enable",
    "throttle_enable",
    "brake_enable",
    "brake",
    "feasible",
)
REPORT_FIELDS = {
    "feedback": ("speed", "steering", "steering_wheel_angle", "heading", "yaw_rate"),
    "detection": ("sensor", "x", "y", "std"),
    "gnss": ("x", "y", "std", "heading"),
}


class MappingError(ValueError):
    """A mapping file that does not fit its DBC or the field vocabulary (names the key)."""


def _crc8(data: bytes) -> int:
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


CHECKSUMS = {
    "sum8": lambda data: sum(data) & 0xFF,
    "xor8": lambda data: functools.reduce(operator.xor, data, 0),
    "crc8": _crc8,
}


def checksum(algorithm: str, frame: bytes, byte_index: int) -> int:
    """The checksum of ``frame`` over every byte but ``byte_index`` (where it is stored)."""
    data = bytes(b for i, b in enumerate(frame) if i != byte_index)
    return CHECKSUMS[algorithm](data)


class SignalMap(NamedTuple):
    """One DBC signal: its field, scale, or constant value."""

    signal: str
    field: str | None
    scale: float = 1.0
    const: float | None = None


class MessageMap(NamedTuple):
    """One DBC message and the signals mapped onto it."""

    name: str
    frame_id: int
    signals: tuple[SignalMap, ...]
    counter: str | None = None
    checksum_signal: str | None = None
    checksum_algorithm: str | None = None
    checksum_byte: int | None = None
    valid: str | None = None


class Mapping(NamedTuple):
    """A loaded, checked mapping: the DBC and what goes where."""

    path: Path
    db: Any  # cantools.database.can.Database
    steering_ratio: float
    steering_rate_limit: float
    throttle_per_accel: float
    commands: tuple[MessageMap, ...]
    feedback: tuple[MessageMap, ...]
    detection: tuple[MessageMap, ...]
    gnss: tuple[MessageMap, ...]


def _number(where: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MappingError(f"{where}: expected a number, got {value!r}")
    if positive and not value > 0:
        raise MappingError(f"{where}: must be > 0, got {value!r}")
    return float(value)


def _keys(where: str, table: Any, allowed: tuple[str, ...], required: tuple[str, ...] = ()):
    if not isinstance(table, dict):
        raise MappingError(f"{where}: expected a table, got {table!r}")
    for k in table:
        if k not in allowed:
            raise MappingError(f"{where}.{k}: unknown key (known: {', '.join(allowed)})")
    for k in required:
        if k not in table:
            raise MappingError(f"{where}.{k}: missing")


def _message(where: str, table: dict, db, kind: str) -> MessageMap:
    _keys(where, table, ("name", "signals", "counter", "checksum", "valid"), ("name", "signals"))
    name = table["name"]
    try:
        msg = db.get_message_by_name(name)
    except KeyError:
        raise MappingError(f"{where}.name: no message {name!r} in the DBC") from None
    known = {s.name: s for s in msg.signals}

    def signal(key: str, sig: Any) -> Any:
        if not isinstance(sig, str) or sig not in known:
            raise MappingError(
                f"{where}.{key}: no signal {sig!r} in message {name} "
                f"(signals: {', '.join(sorted(known))})"
            )
        return known[sig]

    fields = COMMAND_FIELDS if kind == "command" else REPORT_FIELDS[kind]
    sigs = []
    signals = table["signals"]
    if not isinstance(signals, dict) or not signals:
        raise MappingError(f"{where}.signals: expected a non-empty table, got {signals!r}")
    for sig_name, spec in signals.items():
        key = f"{where}.signals.{sig_name}"
        signal(f"signals.{sig_name}", sig_name)
        if isinstance(spec, str):
            spec = {"field": spec}
        _keys(key, spec, ("field", "scale", "const"))
        if "const" in spec:
            if kind != "command" or "field" in spec:
                raise MappingError(f"{key}: 'const' is for command signals, without 'field'")
            sigs.append(SignalMap(sig_name, None, 1.0, _number(f"{key}.const", spec["const"])))
            continue
        fld = spec.get("field")
        if fld not in fields:
            raise MappingError(
                f"{key}: unknown field {fld!r} for {kind} (known: {', '.join(fields)})"
            )
        scale = _number(f"{key}.scale", spec.get("scale", 1.0))
        if scale == 0:
            raise MappingError(f"{key}.scale: must not be 0")
        sigs.append(SignalMap(sig_name, fld, scale))
    counter = table.get("counter")
    if counter is not None:
        signal("counter", counter)
    ck_sig = ck_alg = ck_byte = None
    if "checksum" in table:
        ck = table["checksum"]
        _keys(f"{where}.checksum", ck, ("signal", "algorithm"), ("signal", "algorithm"))
        s = signal("checksum.signal", ck["signal"])
        if ck["algorithm"] not in CHECKSUMS:
            raise MappingError(
                f"{where}.checksum.algorithm: unknown {ck['algorithm']!r} "
                f"(known: {', '.join(CHECKSUMS)})"
            )
        if s.length != 8 or s.byte_order != "little_endian" or s.start % 8:
            raise MappingError(f"{where}.checksum.signal: {s.name} must be one whole byte")
        ck_sig, ck_alg, ck_byte = s.name, ck["algorithm"], s.start // 8
    valid = table.get("valid")
    if valid is not None:
        if kind == "command":
            raise MappingError(f"{where}.valid: only for reports")
        signal("valid", valid)
    return MessageMap(name, msg.frame_id, tuple(sigs), counter, ck_sig, ck_alg, ck_byte, valid)


def load_mapping(path: str | Path) -> Mapping:
    """Load and check a mapping file (or a :data:`BUILTIN_MAPPINGS` name).

    Raises:
      MappingError: naming the key, the message or the signal that is wrong.
    """
    path = BUILTIN_MAPPINGS.get(str(path), Path(path))
    try:
        table = tomllib.loads(Path(path).read_text())
    except OSError as e:
        raise MappingError(f"{path}: cannot read the mapping: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise MappingError(f"{path}: not valid TOML: {e}") from None
    where = Path(path).name
    _keys(where, table, ("dbc", "command", "feedback", "detection", "gnss"), ("dbc", "command"))
    dbc = Path(path).parent / table["dbc"]
    try:
        db = cantools.database.load_file(str(dbc))
    except Exception as e:  # cantools raises several types for a bad file
        raise MappingError(f"{where}.dbc: cannot load {dbc}: {e}") from None
    cmd = table["command"]
    _keys(
        f"{where}.command",
        cmd,
        ("steering_ratio", "steering_rate_limit", "throttle_per_accel", "messages"),
        ("messages",),
    )
    ratio = _number(f"{where}.command.steering_ratio", cmd.get("steering_ratio", 1.0), True)
    rate = _number(
        f"{where}.command.steering_rate_limit", cmd.get("steering_rate_limit", 1e9), True
    )
    tpa = _number(f"{where}.command.throttle_per_accel", cmd.get("throttle_per_accel", 1.0), True)
    if not isinstance(cmd["messages"], list) or not cmd["messages"]:
        raise MappingError(f"{where}.command.messages: expected a non-empty array of tables")
    commands = tuple(
        _message(f"{where}.command.messages[{i}]", m, db, "command")
        for i, m in enumerate(cmd["messages"])
    )
    reports = {}
    for kind in ("feedback", "detection", "gnss"):
        items = table.get(kind, [])
        if not isinstance(items, list):
            raise MappingError(f"{where}.{kind}: expected an array of tables ([[{kind}]])")
        reports[kind] = tuple(
            _message(f"{where}.{kind}[{i}]", m, db, kind) for i, m in enumerate(items)
        )
    ids = [m.frame_id for group in (commands, *reports.values()) for m in group]
    if len(ids) != len(set(ids)):
        raise MappingError(f"{where}: a message is mapped twice")
    return Mapping(Path(path), db, ratio, rate, tpa, commands, **reports)
