"""The TOML mapping of wbjax's messages onto a vehicle's DBC (no JAX).

A vehicle needs only its DBC and one mapping file (docs/vehicle.md has complete examples)::

    dbc = "wbjax.dbc"                  # relative to the mapping file
    plugins = ["my_checksums"]         # optional: modules imported first (register_checksum)

    [command]
    steering_ratio = 1.0               # steering-wheel angle / road-wheel angle (finite, > 0)
    steering_rate_limit = 1.0          # rad/s, on the steering-wheel angle
    throttle_per_accel = 0.3333        # pedal fraction per m/s^2 ("throttle" field)
    min_frame_gap_s = 0.0005           # optional: at least this long between two sent frames

    [[command.messages]]               # one table per command message
    name = "WBJAX_COMMAND"
    extended = false                   # optional: 29-bit ID? (must match the DBC)
    period_s = 0.0333                  # optional: sent at its own rate (default: every cycle)
    counter = "COUNTER"                # or { signal = "COUNTER", start = 0 }
    complement = "COMPLEMENT"          # optional: ~counter in its width
    checksum = { signal = "CHECKSUM", algorithm = "sum8" }   # optional
    signals = { ACCEL_CMD = "accel", ENABLE = "enable", ... }

    [[feedback]]                       # odometry reports; also [[detection]], [[gnss]], [[status]]
    name = "WBJAX_FEEDBACK"
    valid = "SPEED_VALID"              # optional: frames with this signal 0 are ignored
    counter = { signal = "COUNTER", max_delta = 1 }          # verified on receipt
    signals = { SPEED = { field = "speed", invalid = [65535] }, STEER = "steering_wheel_angle" }

    [[actuator]]                       # optional: the engage state machine (rt.can.engage)
    name = "steering"
    messages = ["STEERING_CMD"]        # command messages whose enable fields it gates
    engage_frames = 3                  # frames with ENABLE = 0 before ENABLE = 1
    override = ["STEERING_RPT.OVERRIDE_ACTIVE"]              # report signals, active when != 0
    fault = [{ signal = "STEERING_RPT.PACMOD_FAULT" }, { signal = "X_RPT.STATUS", active = [3] }]

    [engage]
    at_start = true                    # request engagement when the loop starts (default)
    request = "USER_RPT.ENGAGE"        # optional CAN input: a 0 -> 1 edge requests re-engagement

**Signals.** A signal maps to a field name, ``{ field = ..., scale = s, offset = o }`` (commands:
signal = s * field + o; reports: field = s * signal + o) or ``{ const = value }`` (commands only).
Reports also take ``invalid = [raw, ...]`` (sentinels such as PACMod's NOT_AVAIL 0xFFFF or
ERROR 0xFFFE, Tesla's SNA) and ``valid = "SIGNAL"`` or ``valid = { signal = ..., values =
[raw, ...] }`` (a validity signal of the same message): an invalid value is treated as missing,
not as data (a feedback field keeps its previous value and ages out; a detection or a fix whose
position or std is invalid is dropped).

**Command fields:** ``accel`` (m/s^2), ``throttle`` (pedal fraction ``clip(accel *
throttle_per_accel, 0, 1)``), ``brake_decel`` (``max(-accel, 0)``, m/s^2), ``steer`` (road wheel,
rad, after the rate limit), ``steering_wheel_angle`` (``steer * steering_ratio``, rate-limited),
``steering_rate_limit`` (the configured limit), ``enable``, ``throttle_enable`` (enable and accel
> 0), ``brake_enable`` (enable and accel <= 0), ``brake`` (the stop flag), ``feasible``. The
three enable fields of an actuator's messages are 0 unless the actuator is engaged.
**Report fields:** feedback ``speed``, ``steering`` (road wheel), ``steering_wheel_angle``
(divided by the ratio), ``heading``, ``yaw_rate``; detection ``sensor`` (index into
``messages.SENSORS``), ``x``, ``y``, ``std``, ``object_id`` (optional: which obstacle; an
unsigned integer signal of scale 1 mapped without scale or offset; a frame whose id lies outside
the signal's DBC range is rejected, ``bad_object_id``; without it a detection is object 0);
gnss ``x``, ``y``, ``std``, ``heading``; status none (its signals serve the actuators' roles).

**Integrity** (``rt.can.integrity``): ``counter`` (any width and position; ``start`` the first
value; on reports ``max_delta``, default 1, and ``per = "SIGNAL"`` or ``per = ["SIGNAL", ...]``:
one sequence per value of that signal, or of those signals together, e.g. per sensor and
object), ``complement``, ``checksum`` (``sum8``, ``xor8``, ``crc8`` SAE J1850,
or a registered one) over the frame's other bytes. The loop fills them on commands and verifies
them on reports: a frame that fails is rejected and counted (``bad_counter``,
``bad_complement``, ``bad_checksum``).

**Checked at load** (:func:`load_mapping`, the error names the key): every name against the DBC;
scales, offsets and constants finite (scales non-zero); ``steering_ratio``,
``steering_rate_limit``, ``throttle_per_accel`` finite and positive; IDs unique per (ID, format);
and the **command range**: every command signal's value over the whole command box (``a in
[-6, 3]``, ``delta in [-0.5, 0.5]`` by default), through its field, scale and offset, must lie in
the signal's writable range (``rt.can.signals``), so that no command of the box is clamped. At
run time a clamp is still counted and logged (``CanAdapter.clamps``), never silent.
"""

from __future__ import annotations

import importlib
import math
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

import cantools

from wbjax.rt.can.integrity import CHECKSUMS, checksum
from wbjax.rt.can.signals import signal_range

__all__ = [
    "CHECKSUMS",
    "COMMAND_FIELDS",
    "ENABLE_FIELDS",
    "REPORT_FIELDS",
    "DEFAULT_BOX",
    "MappingError",
    "SignalMap",
    "Counter",
    "MessageMap",
    "RoleSignal",
    "ActuatorMap",
    "Mapping",
    "BUILTIN_MAPPINGS",
    "command_field_ranges",
    "load_mapping",
    "checksum",
]

DATA_DIR = Path(__file__).parent / "data"
BUILTIN_MAPPINGS = {
    "wbjax": DATA_DIR / "wbjax.toml",
    "dbw_example": DATA_DIR / "dbw_example.toml",
    "pacmod3_example": DATA_DIR / "pacmod3_example.toml",
}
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
ENABLE_FIELDS = ("enable", "throttle_enable", "brake_enable")
"""Command fields gated by an actuator's engage state."""
REPORT_FIELDS = {
    "feedback": ("speed", "steering", "steering_wheel_angle", "heading", "yaw_rate"),
    "detection": ("sensor", "x", "y", "std", "object_id"),
    "gnss": ("x", "y", "std", "heading"),
    "status": (),
}
REPORT_KINDS = tuple(REPORT_FIELDS)
DEFAULT_BOX = ((-6.0, -0.5), (3.0, 0.5))
"""The command box ``((a_min, delta_min), (a_max, delta_max))`` of the default vehicle."""


class MappingError(ValueError):
    """A mapping file that does not fit its DBC or the field vocabulary (names the key)."""


class SignalMap(NamedTuple):
    """One DBC signal: its field, scale, offset, or constant value; for reports its sentinels
    (raw values meaning "invalid") and validity signal (raw values meaning "valid"; None:
    non-zero)."""

    signal: str
    field: str | None
    scale: float = 1.0
    const: float | None = None
    offset: float = 0.0
    invalid: tuple[int, ...] = ()
    valid: str | None = None
    valid_values: tuple[int, ...] | None = None


class Counter(NamedTuple):
    """A rolling counter: signal, width (bits), first value, accepted advance on receipt, and the
    signals whose values together key separate sequences (None: one per message)."""

    signal: str
    width: int
    start: int = 0
    max_delta: int = 1
    per: tuple[str, ...] | None = None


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
    extended: bool = False
    counter_spec: Counter | None = None
    complement: str | None = None
    period: float | None = None
    kind: str = "command"
    dbc: Any = None  # the cantools message

    @property
    def key(self) -> tuple[int, bool]:
        """``(frame_id, extended)``: frames are matched on both."""
        return (self.frame_id, self.extended)


class RoleSignal(NamedTuple):
    """A report signal with a role (override, fault, engage request): active when its raw value
    is in ``active`` (None: non-zero)."""

    message: str
    key: tuple[int, bool]
    signal: str
    active: tuple[int, ...] | None = None

    def is_active(self, raw: int) -> bool:
        return raw != 0 if self.active is None else int(raw) in self.active


class ActuatorMap(NamedTuple):
    """An actuator's engage state machine: its command messages, the number of ENABLE = 0 frames
    before ENABLE = 1, and the report signals that disengage it."""

    name: str
    messages: tuple[str, ...]
    engage_frames: int
    override: tuple[RoleSignal, ...]
    fault: tuple[RoleSignal, ...]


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
    status: tuple[MessageMap, ...] = ()
    actuators: tuple[ActuatorMap, ...] = ()
    engage_at_start: bool = True
    engage_request: tuple[RoleSignal, ...] = ()
    min_frame_gap: float = 0.0

    @property
    def reports(self) -> tuple[MessageMap, ...]:
        return (*self.feedback, *self.detection, *self.gnss, *self.status)


def _number(where: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MappingError(f"{where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise MappingError(f"{where}: must be finite, got {value!r}")
    if positive and not value > 0:
        raise MappingError(f"{where}: must be > 0, got {value!r}")
    return float(value)


def _integer(where: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MappingError(f"{where}: expected an integer, got {value!r}")
    if not lo <= value <= hi:
        raise MappingError(f"{where}: must be in [{lo}, {hi}], got {value!r}")
    return value


def _keys(where: str, table: Any, allowed: tuple[str, ...], required: tuple[str, ...] = ()):
    if not isinstance(table, dict):
        raise MappingError(f"{where}: expected a table, got {table!r}")
    for k in table:
        if k not in allowed:
            raise MappingError(f"{where}.{k}: unknown key (known: {', '.join(allowed)})")
    for k in required:
        if k not in table:
            raise MappingError(f"{where}.{k}: missing")


def _raw_limits(sig) -> tuple[int, int]:
    n = sig.length
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)


def _raw_list(where: str, value: Any, sig) -> tuple[int, ...]:
    if not isinstance(value, list) or not value:
        raise MappingError(f"{where}: expected a non-empty list of raw integer values")
    lo, hi = _raw_limits(sig)
    return tuple(_integer(f"{where}[{i}]", v, lo, hi) for i, v in enumerate(value))


def _integer_signal(where: str, sig) -> None:
    if sig.is_float or sig.scale != 1 or sig.offset != 0 or sig.is_signed or sig.length > 32:
        raise MappingError(f"{where}: {sig.name} must be an unsigned integer signal (scale 1)")


def command_field_ranges(
    box=DEFAULT_BOX, steering_ratio: float = 1.0, rate_limit: float = 1.0, tpa: float = 1.0
) -> dict[str, tuple[float, float]]:
    """Each command field's range over the command box ``((a_min, d_min), (a_max, d_max))``."""
    (a0, d0), (a1, d1) = box
    return {
        "accel": (a0, a1),
        "throttle": (0.0, min(max(a1 * tpa, 0.0), 1.0)),
        "brake_decel": (max(-a1, 0.0), max(-a0, 0.0)),
        "steer": (d0, d1),
        "steering_wheel_angle": (d0 * steering_ratio, d1 * steering_ratio),
        "steering_rate_limit": (rate_limit, rate_limit),
        **{f: (0.0, 1.0) for f in (*ENABLE_FIELDS, "brake", "feasible")},
    }


def _check_range(key: str, sig, lo: float, hi: float, what: str) -> None:
    r = signal_range(sig)
    tol = 1e-9 * max(1.0, abs(r.lo), abs(r.hi))
    if lo < r.lo - tol or hi > r.hi + tol:
        raise MappingError(
            f"{key}: {what} gives [{lo:g}, {hi:g}], outside the writable range "
            f"[{r.lo:g}, {r.hi:g}] of {sig.name} (DBC range and bits): such a command would "
            "be clamped"
        )


def _message(where: str, table: dict, db, kind: str, ranges) -> MessageMap:
    allowed = ["name", "signals", "counter", "complement", "checksum", "extended"]
    allowed += ["period_s"] if kind == "command" else ["valid"]
    required = ("name",) if kind == "status" else ("name", "signals")
    _keys(where, table, tuple(allowed), required)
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

    extended = bool(msg.is_extended_frame)
    if "extended" in table:
        if not isinstance(table["extended"], bool):
            raise MappingError(f"{where}.extended: expected true or false")
        if table["extended"] != extended:
            fmt = "29-bit (extended)" if extended else "11-bit (standard)"
            raise MappingError(f"{where}.extended: the DBC defines {name} as a {fmt} frame")
    fields = COMMAND_FIELDS if kind == "command" else REPORT_FIELDS[kind]
    sigs = []
    signals = table.get("signals", {})
    if not isinstance(signals, dict) or (not signals and kind != "status"):
        raise MappingError(f"{where}.signals: expected a non-empty table, got {signals!r}")
    report_keys = ("field", "scale", "offset", "invalid", "valid")
    for sig_name, spec in signals.items():
        key = f"{where}.signals.{sig_name}"
        dbc_sig = signal(f"signals.{sig_name}", sig_name)
        if isinstance(spec, str):
            spec = {"field": spec}
        _keys(
            key, spec, ("field", "scale", "offset", "const") if kind == "command" else report_keys
        )
        if "const" in spec:
            if "field" in spec:
                raise MappingError(f"{key}: 'const' is for command signals, without 'field'")
            c = _number(f"{key}.const", spec["const"])
            _check_range(f"{key}.const", dbc_sig, c, c, f"the constant {c:g}")
            sigs.append(SignalMap(sig_name, None, 1.0, c))
            continue
        fld = spec.get("field")
        if fld not in fields:
            raise MappingError(
                f"{key}: unknown field {fld!r} for {kind} (known: {', '.join(fields) or 'none'})"
            )
        scale = _number(f"{key}.scale", spec.get("scale", 1.0))
        if scale == 0:
            raise MappingError(f"{key}.scale: must not be 0")
        offset = _number(f"{key}.offset", spec.get("offset", 0.0))
        if fld == "object_id":
            _integer_signal(key, dbc_sig)
            if scale != 1.0 or offset != 0.0:
                raise MappingError(f"{key}: object_id is mapped as it is (no scale or offset)")
        invalid, valid, valid_values = (), None, None
        if kind == "command":
            lo, hi = ranges[fld]
            a, b = sorted((scale * lo + offset, scale * hi + offset))
            _check_range(
                key, dbc_sig, a, b, f"the command range of {fld}, [{lo:g}, {hi:g}], through it,"
            )
        else:
            if "invalid" in spec:
                invalid = _raw_list(f"{key}.invalid", spec["invalid"], dbc_sig)
            if "valid" in spec:
                v = spec["valid"]
                if isinstance(v, str):
                    v = {"signal": v}
                _keys(f"{key}.valid", v, ("signal", "values"), ("signal",))
                vs = signal(f"signals.{sig_name}.valid.signal", v["signal"])
                valid = vs.name
                if "values" in v:
                    valid_values = _raw_list(f"{key}.valid.values", v["values"], vs)
        sigs.append(SignalMap(sig_name, fld, scale, None, offset, invalid, valid, valid_values))
    counter = None
    if "counter" in table:
        c = table["counter"]
        ckey = "counter" if isinstance(c, str) else "counter.signal"
        if isinstance(c, str):
            c = {"signal": c}
        ckeys = ("signal", "start") if kind == "command" else ("signal", "max_delta", "per")
        _keys(f"{where}.counter", c, ckeys, ("signal",))
        cs = signal(ckey, c["signal"])
        _integer_signal(f"{where}.{ckey}", cs)
        top = (1 << cs.length) - 1
        start = _integer(f"{where}.counter.start", c.get("start", 0), 0, top)
        max_delta = _integer(f"{where}.counter.max_delta", c.get("max_delta", 1), 1, max(top, 1))
        per = None
        if "per" in c:
            names = c["per"] if isinstance(c["per"], list) else [c["per"]]
            if not names:
                raise MappingError(f"{where}.counter.per: expected a signal or a non-empty list")
            per = tuple(
                signal(f"counter.per[{i}]" if isinstance(c["per"], list) else "counter.per", n).name
                for i, n in enumerate(names)
            )
        counter = Counter(cs.name, cs.length, start, max_delta, per)
    complement = None
    if "complement" in table:
        if counter is None:
            raise MappingError(f"{where}.complement: needs a counter")
        cs = signal("complement", table["complement"])
        _integer_signal(f"{where}.complement", cs)
        complement = cs.name
    ck_sig = ck_alg = ck_byte = None
    if "checksum" in table:
        ck = table["checksum"]
        _keys(f"{where}.checksum", ck, ("signal", "algorithm"), ("signal", "algorithm"))
        s = signal("checksum.signal", ck["signal"])
        if ck["algorithm"] not in CHECKSUMS:
            raise MappingError(
                f"{where}.checksum.algorithm: unknown {ck['algorithm']!r} "
                f"(known: {', '.join(CHECKSUMS)}; register others with "
                "rt.can.integrity.register_checksum, e.g. from a module in plugins)"
            )
        aligned = s.start % 8 == (0 if s.byte_order == "little_endian" else 7)
        if s.length != 8 or not aligned or s.is_signed:
            raise MappingError(f"{where}.checksum.signal: {s.name} must be one whole byte")
        if s.start // 8 >= msg.length:
            raise MappingError(f"{where}.checksum.signal: {s.name} lies beyond the frame")
        ck_sig, ck_alg, ck_byte = s.name, ck["algorithm"], s.start // 8
    valid = table.get("valid")
    if valid is not None:
        signal("valid", valid)
    period = None
    if "period_s" in table:
        period = _number(f"{where}.period_s", table["period_s"], positive=True)
    return MessageMap(
        name=name,
        frame_id=msg.frame_id,
        signals=tuple(sigs),
        counter=None if counter is None else counter.signal,
        checksum_signal=ck_sig,
        checksum_algorithm=ck_alg,
        checksum_byte=ck_byte,
        valid=valid,
        extended=extended,
        counter_spec=counter,
        complement=complement,
        period=period,
        kind=kind,
        dbc=msg,
    )


def _role(where: str, spec: Any, reports: dict[str, MessageMap]) -> RoleSignal:
    if isinstance(spec, str):
        spec = {"signal": spec}
    _keys(where, spec, ("signal", "active"), ("signal",))
    ref = spec["signal"]
    if not isinstance(ref, str) or "." not in ref:
        raise MappingError(f"{where}.signal: expected 'MESSAGE.SIGNAL', got {ref!r}")
    msg_name, sig_name = ref.split(".", 1)
    mm = reports.get(msg_name)
    if mm is None:
        raise MappingError(
            f"{where}.signal: {msg_name!r} is not a mapped report (map it in [[feedback]], "
            f"[[detection]], [[gnss]] or [[status]]; mapped: {', '.join(sorted(reports))})"
        )
    sigs = {s.name: s for s in mm.dbc.signals}
    if sig_name not in sigs:
        raise MappingError(f"{where}.signal: no signal {sig_name!r} in message {msg_name}")
    active = None
    if "active" in spec:
        active = _raw_list(f"{where}.active", spec["active"], sigs[sig_name])
    return RoleSignal(msg_name, mm.key, sig_name, active)


def _roles(where: str, value: Any, reports) -> tuple[RoleSignal, ...]:
    items = value if isinstance(value, list) else [value]
    return tuple(_role(f"{where}[{i}]", s, reports) for i, s in enumerate(items))


def _actuators(where: str, items: Any, commands, reports) -> tuple[ActuatorMap, ...]:
    if not isinstance(items, list):
        raise MappingError(f"{where}: expected an array of tables ([[actuator]])")
    names = {m.name for m in commands}
    out, owner = [], {}
    for i, a in enumerate(items):
        w = f"{where}[{i}]"
        _keys(
            w, a, ("name", "messages", "engage_frames", "override", "fault"), ("name", "messages")
        )
        if not isinstance(a["name"], str) or not a["name"]:
            raise MappingError(f"{w}.name: expected a non-empty string")
        if a["name"] in {x.name for x in out}:
            raise MappingError(f"{w}.name: actuator {a['name']!r} is defined twice")
        msgs = a["messages"]
        if not isinstance(msgs, list) or not msgs:
            raise MappingError(f"{w}.messages: expected a non-empty list of command messages")
        for j, m in enumerate(msgs):
            if m not in names:
                raise MappingError(
                    f"{w}.messages[{j}]: {m!r} is not a command message of this mapping"
                )
            if m in owner:
                raise MappingError(f"{w}.messages[{j}]: {m} already belongs to {owner[m]}")
            owner[m] = a["name"]
        frames = _integer(f"{w}.engage_frames", a.get("engage_frames", 1), 0, 1000)
        out.append(
            ActuatorMap(
                a["name"],
                tuple(msgs),
                frames,
                _roles(f"{w}.override", a.get("override", []), reports),
                _roles(f"{w}.fault", a.get("fault", []), reports),
            )
        )
    return tuple(out)


def load_mapping(path: str | Path, box=DEFAULT_BOX) -> Mapping:
    """Load and check a mapping file (or a :data:`BUILTIN_MAPPINGS` name).

    Args:
      path: the TOML file, or a shipped mapping's name.
      box: the command box ``((a_min, delta_min), (a_max, delta_max))`` whose every command
        must fit the DBC signals (default :data:`DEFAULT_BOX`).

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
    top = ("dbc", "plugins", "command", *REPORT_KINDS, "actuator", "engage")
    _keys(where, table, top, ("dbc", "command"))
    plugins = table.get("plugins", [])
    if not isinstance(plugins, list) or not all(isinstance(p, str) for p in plugins):
        raise MappingError(f"{where}.plugins: expected a list of module names")
    for i, mod in enumerate(plugins):
        try:
            importlib.import_module(mod)
        except Exception as e:  # an import error of any kind names the plugin
            raise MappingError(f"{where}.plugins[{i}]: cannot import {mod!r}: {e}") from None
    dbc = Path(path).parent / table["dbc"]
    try:
        db = cantools.database.load_file(str(dbc))
    except Exception as e:  # cantools raises several types for a bad file
        raise MappingError(f"{where}.dbc: cannot load {dbc}: {e}") from None
    cmd = table["command"]
    _keys(
        f"{where}.command",
        cmd,
        (
            "steering_ratio",
            "steering_rate_limit",
            "throttle_per_accel",
            "min_frame_gap_s",
            "messages",
        ),
        ("messages",),
    )
    ratio = _number(f"{where}.command.steering_ratio", cmd.get("steering_ratio", 1.0), True)
    rate = _number(
        f"{where}.command.steering_rate_limit", cmd.get("steering_rate_limit", 1e9), True
    )
    tpa = _number(f"{where}.command.throttle_per_accel", cmd.get("throttle_per_accel", 1.0), True)
    gap = _number(f"{where}.command.min_frame_gap_s", cmd.get("min_frame_gap_s", 0.0))
    if not 0.0 <= gap <= 0.01:
        raise MappingError(f"{where}.command.min_frame_gap_s: must be in [0, 0.01] s, got {gap!r}")
    if not isinstance(cmd["messages"], list) or not cmd["messages"]:
        raise MappingError(f"{where}.command.messages: expected a non-empty array of tables")
    ranges = command_field_ranges(box, ratio, rate, tpa)
    commands = tuple(
        _message(f"{where}.command.messages[{i}]", m, db, "command", ranges)
        for i, m in enumerate(cmd["messages"])
    )
    reports = {}
    for kind in REPORT_KINDS:
        items = table.get(kind, [])
        if not isinstance(items, list):
            raise MappingError(f"{where}.{kind}: expected an array of tables ([[{kind}]])")
        reports[kind] = tuple(
            _message(f"{where}.{kind}[{i}]", m, db, kind, ranges) for i, m in enumerate(items)
        )
    keys = [m.key for group in (commands, *reports.values()) for m in group]
    if len(keys) != len(set(keys)):
        raise MappingError(f"{where}: a message is mapped twice")
    by_name = {m.name: m for group in reports.values() for m in group}
    actuators = _actuators(f"{where}.actuator", table.get("actuator", []), commands, by_name)
    eng = table.get("engage", {})
    _keys(f"{where}.engage", eng, ("at_start", "request"))
    at_start = eng.get("at_start", True)
    if not isinstance(at_start, bool):
        raise MappingError(f"{where}.engage.at_start: expected true or false, got {at_start!r}")
    request = _roles(f"{where}.engage.request", eng["request"], by_name) if "request" in eng else ()
    return Mapping(
        Path(path),
        db,
        ratio,
        rate,
        tpa,
        commands,
        **reports,
        actuators=actuators,
        engage_at_start=at_start,
        engage_request=request,
        min_frame_gap=gap,
    )
