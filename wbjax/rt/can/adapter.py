"""Commands to CAN frames and CAN frames to messages, through a :class:`~.mapping.Mapping`.

:class:`CanAdapter` is stateful but does no I/O.

``encode(command, dt, keys=None, now=0.0)`` gives the frames of the command messages ``keys``
(``(frame_id, extended)``; default all): the field values (steering rate-limited), each signal
through :func:`~.signals.fit` (a clamp is counted in ``clamps`` and listed in ``last_clamps``,
never silent), the rolling counter and its complement advanced, the checksum filled, and the
enable fields of an actuator's messages gated by its engage state (``rt.can.engage``; every
transition is appended to ``events``).

``decode(frame, now)`` turns a received frame into a message (stamped ``now``, the loop's clock)
or ignores it, counting why in ``counts``: ``error_frame`` (error and remote frames),
``unknown_id`` (no mapped report with this ID *and* format: a 29-bit frame never matches an
11-bit mapping), ``malformed`` (wrong length, undecodable), ``bad_checksum``, ``bad_counter``,
``bad_complement``, ``not_valid`` (the message's valid signal is 0), ``invalid_value`` (a
sentinel or a validity signal marks a value as invalid: that value is treated as missing),
``bad_object_id`` (a detection's object id outside its signal's DBC range ``[minimum, maximum]``
or above ``messages.LIMITS.object_id``; a detection of a message without ``object_id`` is
object 0; the counter sequences of ``per`` signals are kept for at most :data:`MAX_SEQUENCES`
keys, so a flood of ids cannot grow the adapter's memory),
``decode_error`` (anything else: nothing escapes). Feedback may be spread over several reports:
:meth:`CanAdapter.feedback` assembles a ``VehicleFeedback`` from the newest value of each field
(stamped with the oldest of the parts used). Report signals with a role (an actuator's override
or fault, the engage request) drive the engage state machines.

:func:`send_frames` sends through python-can (at least ``gap`` seconds between two frames) and
raises :class:`SendFailed` on any error or when the bus reports bus-off; the loop then stops
commanding.

Steering: ``swa = steer * ratio``, then ``|swa - swa_prev| <= rate_limit * dt`` (the first frame
is not limited; an actuator starting to engage restarts the limit from the measured angle); the
limited angle is what the ``steer`` field reports too.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import can

from wbjax.rt.can import engage
from wbjax.rt.can.integrity import CHECKSUMS, complement, counter_ok
from wbjax.rt.can.mapping import ENABLE_FIELDS, Mapping, MessageMap
from wbjax.rt.can.signals import fit, signal_range
from wbjax.rt.messages import LIMITS, SENSORS, Command, Detection, GnssFix, VehicleFeedback

__all__ = [
    "CanAdapter",
    "MAX_SEQUENCES",
    "SendFailed",
    "send_frames",
    "bus_is_off",
    "object_ids",
]

MAX_SEQUENCES = 4096
"""The most rolling-counter sequences remembered (``per`` signals such as an object id can make
many); beyond it the one heard from least recently is forgotten, and its next frame starts it
again (accepted as a first frame)."""


class SendFailed(RuntimeError):
    """A frame could not be sent (python-can error, or the bus is off)."""


def bus_is_off(bus: can.BusABC) -> bool:
    """True when the interface reports bus-off (``BusState.ERROR``; unsupported: False)."""
    try:
        return bus.state == can.BusState.ERROR
    except (NotImplementedError, AttributeError, can.CanError):
        return False


def send_frames(
    bus: can.BusABC,
    frames: list[can.Message],
    timeout: float = 0.01,
    gap: float = 0.0,
    last_send: float | None = None,
    clock: Callable[[], float] = time.perf_counter,
    sleep: Callable[[float], None] = time.sleep,
) -> float | None:
    """Send ``frames`` in order, at least ``gap`` s apart (and after ``last_send``, a ``clock``
    time); raise :class:`SendFailed` naming the first that failed. Returns the time of the last
    send (``clock``), or ``last_send`` when there was nothing to send."""
    if bus_is_off(bus):
        raise SendFailed("bus-off reported by the interface")
    for f in frames:
        if gap > 0.0 and last_send is not None:
            wait = last_send + gap - clock()
            if wait > 0.0:
                sleep(wait)
                while clock() < last_send + gap:  # (sleep may return early)
                    pass
        try:
            bus.send(f, timeout=timeout)
        except (can.CanError, OSError, ValueError) as e:
            raise SendFailed(f"send of 0x{f.arbitration_id:X} failed: {e}") from e
        last_send = clock()
    return last_send


class _Tx:
    """A command message prepared for encoding."""

    def __init__(self, mm: MessageMap) -> None:
        self.mm = mm
        self.msg = mm.dbc
        self.zero = {s.name: 0 for s in self.msg.signals}
        self.signals = [(s, self.msg.get_signal_by_name(s.signal)) for s in mm.signals]
        spec = mm.counter_spec
        self.counter = spec
        self.complement_width = (
            None if mm.complement is None else self.msg.get_signal_by_name(mm.complement).length
        )
        self.steering = any(s.field in ("steer", "steering_wheel_angle") for s in mm.signals)


def _object_id_range(mm: MessageMap) -> tuple[int, int] | None:
    """The object ids a detection message ``mm`` accepts: the DBC range of its ``object_id``
    signal within ``messages.LIMITS.object_id``; None when it has none (it carries object 0)."""
    for s in mm.signals:
        if s.field == "object_id":
            r = signal_range(mm.dbc.get_signal_by_name(s.signal))
            return max(math.ceil(r.lo), 0), min(math.floor(r.hi), LIMITS.object_id)
    return None


def object_ids(mapping: Mapping) -> range:
    """The object ids ``0 .. n - 1`` that some detection message of ``mapping`` accepts, each
    of them (a message without an ``object_id`` signal carries object 0); empty when object 0
    has no message."""
    end = 0  # ids below end are covered
    for lo, hi in sorted(_object_id_range(mm) or (0, 0) for mm in mapping.detection):
        if lo > end:
            break
        end = max(end, hi + 1)
    return range(end)


class _Rx:
    """A report message prepared for decoding."""

    def __init__(self, kind: str, mm: MessageMap) -> None:
        self.kind, self.mm, self.msg = kind, mm, mm.dbc
        self.signals = [(s, self.msg.get_signal_by_name(s.signal)) for s in mm.signals]
        self.object_id = _object_id_range(mm)  # the accepted object ids (None: object 0)
        self.roles: list[tuple[str, str, int, Any]] = []  # (actuator, role, index, RoleSignal)
        self.requests: list[tuple[int, Any]] = []


class CanAdapter:
    """Encode commands and decode reports for one vehicle (see the module docstring)."""

    def __init__(self, mapping: Mapping) -> None:
        self.mapping = mapping
        self._tx = {m.key: _Tx(m) for m in mapping.commands}
        self._rx: dict[tuple[int, bool], _Rx] = {}
        for kind in ("feedback", "detection", "gnss", "status"):
            for m in getattr(mapping, kind):
                self._rx[m.key] = _Rx(kind, m)
        self.counters = {k: (tx.counter.start if tx.counter else 0) for k, tx in self._tx.items()}
        self.swa_prev: float | None = None
        self.counts: dict[str, int] = {}
        self.clamps: dict[str, int] = {}
        self.last_clamps: list[str] = []
        self._feedback: dict[str, tuple[float, float]] = {}
        self._sequences: dict[tuple, int] = {}
        # the engage state machines
        self.actuators = {a.name: a for a in mapping.actuators}
        self.engage = {a.name: engage.initial() for a in mapping.actuators}
        self.events: list[engage.Transition] = []
        self._owner = {}  # command key -> actuator name
        self._first = {}  # actuator name -> the key whose frames count as its engage frames
        names = {m.name: m.key for m in mapping.commands}
        self._role_state: dict[tuple[str, str], list[bool]] = {}
        for a in mapping.actuators:
            for m in a.messages:
                self._owner[names[m]] = a.name
            self._first[a.name] = names[a.messages[0]]
            for role in ("override", "fault"):
                sigs = getattr(a, role)
                self._role_state[(a.name, role)] = [False] * len(sigs)
                for i, rs in enumerate(sigs):
                    self._rx[rs.key].roles.append((a.name, role, i, rs))
        self._request_state = [False] * len(mapping.engage_request)
        for i, rs in enumerate(mapping.engage_request):
            self._rx[rs.key].requests.append((i, rs))

    def reset(self) -> None:
        """Forget the steering history (the next frame is not rate-limited)."""
        self.swa_prev = None

    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

    # ------------------------------------------------------------------ engage

    def _apply(self, name: str, result) -> None:
        state, transition = result
        if transition is not None:
            self.events.append(transition)
            if state.state == engage.ENGAGING and transition.new == engage.ENGAGING:
                self._engaging(name)
        self.engage[name] = state

    def _engaging(self, name: str) -> None:
        steering = any(self._tx[k].steering for k, a in self._owner.items() if a == name)
        if steering and "steering" in self._feedback:  # restart the limit at the measured angle
            self.swa_prev = self._feedback["steering"][0] * self.mapping.steering_ratio

    def request_engage(self, now: float, why: str = "request", actuator: str | None = None):
        """An explicit engage request for one actuator (default: all); see ``rt.can.engage``."""
        for name, a in self.actuators.items():
            if actuator is None or name == actuator:
                self._apply(
                    name, engage.request(self.engage[name], a.engage_frames, name, now, why)
                )

    def engaged(self, name: str) -> bool:
        return self.engage[name].state == engage.ENGAGED

    def engage_states(self) -> dict[str, str]:
        """``{actuator: state}``."""
        return {k: v.state for k, v in self.engage.items()}

    # ------------------------------------------------------------------ commands

    def command_fields(self, command: Command, dt: float) -> dict[str, float]:
        """The command's field values (module docstring of ``mapping``), steering limited."""
        m = self.mapping
        swa = command.steer * m.steering_ratio
        if self.swa_prev is not None:
            step = m.steering_rate_limit * max(dt, 0.0)
            swa = min(max(swa, self.swa_prev - step), self.swa_prev + step)
        self.swa_prev = swa
        a = command.accel
        en = 1.0 if command.enable else 0.0
        return {
            "accel": a,
            "throttle": min(max(a * m.throttle_per_accel, 0.0), 1.0) * en,
            "brake_decel": max(-a, 0.0),
            "steer": swa / m.steering_ratio,
            "steering_wheel_angle": swa,
            "steering_rate_limit": m.steering_rate_limit,
            "enable": en,
            "throttle_enable": en * (a > 0),
            "brake_enable": en * (a <= 0),
            "brake": 1.0 if command.brake else 0.0,
            "feasible": 1.0 if command.feasible else 0.0,
        }

    def encode(self, command: Command, dt: float, keys=None, now: float = 0.0) -> list[can.Message]:
        """The frames of the command messages ``keys`` (default: all) for ``command``; ``dt``
        (s) since the previous encode, ``now`` the loop's time (for the engage log)."""
        fields = self.command_fields(command, dt)
        frames = []
        self.last_clamps = []
        for key in self._tx if keys is None else keys:
            tx = self._tx[key]
            mm = tx.mm
            owner = self._owner.get(key)
            gate = owner is None or self.engage[owner].state == engage.ENGAGED
            data: dict[str, Any] = dict(tx.zero)
            for s, sig in tx.signals:
                if s.field is None:
                    value = s.const
                elif not gate and s.field in ENABLE_FIELDS:
                    value = 0.0
                else:
                    value = s.scale * fields[s.field]
                    if s.offset:
                        value += s.offset
                data[s.signal], what = fit(sig, value)
                if what is not None:
                    name = f"{what}:{mm.name}.{s.signal}"
                    self.clamps[name] = self.clamps.get(name, 0) + 1
                    self.last_clamps.append(name)
            if tx.counter is not None:
                c = self.counters[key]
                data[mm.counter] = c
                if tx.complement_width is not None:
                    data[mm.complement] = complement(c, tx.complement_width)
                self.counters[key] = (c + 1) % (1 << tx.counter.width)
            raw = bytearray(tx.msg.encode(data, strict=False))
            if mm.checksum_signal is not None:
                i = mm.checksum_byte
                data_wo = bytes(raw[:i]) + bytes(raw[i + 1 :])
                raw[i] = int(CHECKSUMS[mm.checksum_algorithm](data_wo, mm.frame_id)) & 0xFF
            frames.append(
                can.Message(arbitration_id=mm.frame_id, data=bytes(raw), is_extended_id=mm.extended)
            )
            if owner is not None and key == self._first[owner]:
                self._apply(owner, engage.sent(self.engage[owner], owner, now))
        return frames

    # ------------------------------------------------------------------ reports

    def decode(self, frame: can.Message, now: float):
        """A :class:`Detection`, :class:`GnssFix`, ``"feedback"`` / ``"status"`` (fields and
        roles applied) or None (ignored, counted). Never raises."""
        try:
            return self._decode(frame, now)
        except Exception:  # a frame must never stop the loop
            self._count("decode_error")
            return None

    def _decode(self, frame: can.Message, now: float):
        if frame.is_error_frame or frame.is_remote_frame:
            self._count("error_frame")
            return None
        key = (frame.arbitration_id, bool(frame.is_extended_id))
        rx = self._rx.get(key)
        if rx is None:
            if key not in self._tx:  # (our own commands echo on virtual)
                self._count("unknown_id")
            return None
        mm, msg = rx.mm, rx.msg
        data = bytes(frame.data)
        if len(data) != msg.length:
            self._count("malformed")
            return None
        if mm.checksum_signal is not None:
            i = mm.checksum_byte
            want = int(CHECKSUMS[mm.checksum_algorithm](data[:i] + data[i + 1 :], mm.frame_id))
            if data[i] != want & 0xFF:
                self._count("bad_checksum")
                return None
        try:
            raw = msg.decode(data, decode_choices=False, scaling=False)
        except Exception:  # cantools raises DecodeError and others on garbage
            self._count("malformed")
            return None
        c = mm.counter_spec
        if c is not None:
            value = int(raw[c.signal])
            seq = (key, None if c.per is None else tuple(int(raw[p]) for p in c.per))
            last, candidate = self._sequences.pop(seq, (None, None))  # (re-inserted: newest)
            if len(self._sequences) >= MAX_SEQUENCES:  # a flood of ids: forget the stalest
                del self._sequences[next(iter(self._sequences))]
            if counter_ok(last, value, c.width, c.max_delta) or (
                candidate is not None and counter_ok(candidate, value, c.width, c.max_delta)
            ):
                self._sequences[seq] = (value, None)
            else:  # rejected; a frame that follows this one resynchronises (a restarted sender)
                self._sequences[seq] = (last, value)
                self._count("bad_counter")
                return None
            if mm.complement is not None:
                width = msg.get_signal_by_name(mm.complement).length
                if int(raw[mm.complement]) != complement(value, width):
                    self._count("bad_complement")
                    return None
        if mm.valid is not None and not raw.get(mm.valid):
            self._count("not_valid")
            return None
        if rx.roles or rx.requests:
            self._roles(rx, raw, now)
        fields, invalid = {}, False
        for s, sig in rx.signals:
            r = raw[s.signal]
            if s.invalid and int(r) in s.invalid:
                invalid = True
                continue
            if s.valid is not None:
                v = int(raw[s.valid])
                if (v == 0) if s.valid_values is None else (v not in s.valid_values):
                    invalid = True
                    continue
            v = s.scale * float(sig.conversion.raw_to_scaled(r, False))
            fields[s.field] = v + s.offset if s.offset else v
        if invalid:
            self._count("invalid_value")
        kind = rx.kind
        if kind == "status":
            return "status"
        if kind == "feedback":
            if "steering_wheel_angle" in fields:
                swa = fields.pop("steering_wheel_angle")
                fields["steering"] = swa / self.mapping.steering_ratio
            for k, v in fields.items():
                self._feedback[k] = (v, now)
            return "feedback"
        if kind == "detection":
            if not {"sensor", "x", "y", "std"} <= fields.keys():
                return None  # (counted as invalid_value above, or a mapping without them)
            object_id = 0
            if rx.object_id is not None:
                if "object_id" not in fields:
                    return None  # (an invalid id: counted as invalid_value above)
                object_id = int(fields["object_id"])
                if not rx.object_id[0] <= object_id <= rx.object_id[1]:
                    self._count("bad_object_id")
                    return None
            i = int(round(fields["sensor"]))
            sensor = SENSORS[i] if 0 <= i < len(SENSORS) else f"sensor{i}"
            pos = (fields["x"], fields["y"])
            return Detection.isotropic(sensor, now, pos, fields["std"], object_id)
        if not {"x", "y"} <= fields.keys():
            return None
        return GnssFix(now, (fields["x"], fields["y"]), fields.get("std"), fields.get("heading"))

    def _roles(self, rx: _Rx, raw: dict, now: float) -> None:
        touched: dict[str, dict[str, bool]] = {}
        for name, role, i, rs in rx.roles:
            state = self._role_state[(name, role)]
            state[i] = rs.is_active(int(raw[rs.signal]))
            touched.setdefault(name, {})[role] = any(state)
        for name, roles in touched.items():
            what = ", ".join(
                f"{rs.message}.{rs.signal}"
                for n, role, i, rs in rx.roles
                if n == name and self._role_state[(n, role)][i]
            )
            self._apply(
                name,
                engage.report(
                    self.engage[name], roles.get("override"), roles.get("fault"), name, now, what
                ),
            )
        for i, rs in rx.requests:
            active = rs.is_active(int(raw[rs.signal]))
            if active and not self._request_state[i]:
                self.request_engage(now, f"CAN request {rs.message}.{rs.signal}")
            self._request_state[i] = active

    def feedback(self) -> VehicleFeedback | None:
        """The odometry assembled from the reports so far; None until speed and steering."""
        fb = self._feedback
        if "speed" not in fb or "steering" not in fb:
            return None
        stamp = min(t for _, t in fb.values())
        get = lambda k: fb[k][0] if k in fb else None  # noqa: E731
        return VehicleFeedback(
            stamp, fb["speed"][0], fb["steering"][0], get("heading"), get("yaw_rate")
        )
