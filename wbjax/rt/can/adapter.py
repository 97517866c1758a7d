"""Commands to CAN frames and CAN frames to messages, through a :class:`~.mapping.Mapping`.

:class:`CanAdapter` is stateful but does no I/O: ``encode(command, dt)`` gives the frames of one
cycle (rolling counters advanced, checksums filled, steering rate-limited); ``decode(frame, now)``
turns a received frame into a message (stamped ``now``, the loop's clock) or ignores it, counting
why in ``counts``: ``unknown_id``, ``malformed`` (wrong length, undecodable), ``bad_checksum``,
``error_frame`` (error and remote frames), ``not_valid`` (a report's valid bit is 0). Feedback may
be spread over several reports: :meth:`CanAdapter.feedback` assembles a ``VehicleFeedback`` from
the newest value of each field (stamped with the oldest of the parts used).

:func:`send_frames` sends through python-can and raises :class:`SendFailed` on any error or when
the bus reports bus-off; the loop then stops commanding.

Steering: ``swa = steer * ratio``, then ``|swa - swa_prev| <= rate_limit * dt`` (the first frame
is not limited); the limited angle is what the ``steer`` field reports too.
"""

from __future__ import annotations

import math
from typing import Any

import can

from wbjax.rt.can.mapping import Mapping, MessageMap, checksum
from wbjax.rt.messages import SENSORS, Command, Detection, GnssFix, VehicleFeedback

__all__ = ["CanAdapter", "SendFailed", "send_frames", "bus_is_off"]


class SendFailed(RuntimeError):
    """A frame could not be sent (python-can error, or the bus is off)."""


def bus_is_off(bus: can.BusABC) -> bool:
    """True when the interface reports bus-off (``BusState.ERROR``; unsupported: False)."""
    try:
        return bus.state == can.BusState.ERROR
    except (NotImplementedError, AttributeError, can.CanError):
        return False


def send_frames(bus: can.BusABC, frames: list[can.Message], timeout: float = 0.01) -> None:
    """Send ``frames`` in order; raise :class:`SendFailed` naming the first that failed."""
    if bus_is_off(bus):
        raise SendFailed("bus-off reported by the interface")
    for f in frames:
        try:
            bus.send(f, timeout=timeout)
        except (can.CanError, OSError, ValueError) as e:
            raise SendFailed(f"send of 0x{f.arbitration_id:X} failed: {e}") from e


class CanAdapter:
    """Encode commands and decode reports for one vehicle (see the module docstring)."""

    def __init__(self, mapping: Mapping) -> None:
        self.mapping = mapping
        self._msgs = {
            m.frame_id: mapping.db.get_message_by_frame_id(m.frame_id)
            for group in (mapping.commands, mapping.feedback, mapping.detection, mapping.gnss)
            for m in group
        }
        self._reports: dict[int, tuple[str, MessageMap]] = {}
        for kind in ("feedback", "detection", "gnss"):
            for m in getattr(mapping, kind):
                self._reports[m.frame_id] = (kind, m)
        self.counters = {m.frame_id: 0 for m in mapping.commands}
        self.swa_prev: float | None = None
        self.counts: dict[str, int] = {}
        self._feedback: dict[str, tuple[float, float]] = {}

    def reset(self) -> None:
        """Forget the steering history (the next frame is not rate-limited)."""
        self.swa_prev = None

    def _count(self, key: str) -> None:
        self.counts[key] = self.counts.get(key, 0) + 1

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

    def encode(self, command: Command, dt: float) -> list[can.Message]:
        """The frames of one cycle for ``command``; ``dt`` (s) since the previous cycle."""
        fields = self.command_fields(command, dt)
        frames = []
        for mm in self.mapping.commands:
            msg = self._msgs[mm.frame_id]
            data: dict[str, Any] = {s.name: 0 for s in msg.signals}
            for s in mm.signals:
                value = s.const if s.field is None else s.scale * fields[s.field]
                data[s.signal] = _fit(msg.get_signal_by_name(s.signal), value)
            if mm.counter is not None:
                data[mm.counter] = self.counters[mm.frame_id]
                bits = msg.get_signal_by_name(mm.counter).length
                self.counters[mm.frame_id] = (self.counters[mm.frame_id] + 1) % (1 << bits)
            raw = bytearray(msg.encode(data, strict=False))
            if mm.checksum_signal is not None:
                raw[mm.checksum_byte] = checksum(mm.checksum_algorithm, raw, mm.checksum_byte)
            frames.append(
                can.Message(
                    arbitration_id=mm.frame_id,
                    data=bytes(raw),
                    is_extended_id=msg.is_extended_frame,
                )
            )
        return frames

    # ------------------------------------------------------------------ reports

    def decode(self, frame: can.Message, now: float):
        """A :class:`Detection`, :class:`GnssFix`, ``"feedback"`` (fields stored) or None."""
        if frame.is_error_frame or frame.is_remote_frame:
            self._count("error_frame")
            return None
        entry = self._reports.get(frame.arbitration_id)
        if entry is None:
            if frame.arbitration_id not in self.counters:  # (our own commands echo on virtual)
                self._count("unknown_id")
            return None
        kind, mm = entry
        msg = self._msgs[mm.frame_id]
        data = bytes(frame.data)
        if len(data) != msg.length:
            self._count("malformed")
            return None
        if mm.checksum_signal is not None:
            if data[mm.checksum_byte] != checksum(mm.checksum_algorithm, data, mm.checksum_byte):
                self._count("bad_checksum")
                return None
        try:
            values = msg.decode(data, decode_choices=False, scaling=True)
        except Exception:  # cantools raises DecodeError and others on garbage
            self._count("malformed")
            return None
        if mm.valid is not None and not values.get(mm.valid):
            self._count("not_valid")
            return None
        fields = {s.field: s.scale * float(values[s.signal]) for s in mm.signals}
        if kind == "feedback":
            if "steering_wheel_angle" in fields:
                swa = fields.pop("steering_wheel_angle")
                fields["steering"] = swa / self.mapping.steering_ratio
            for k, v in fields.items():
                self._feedback[k] = (v, now)
            return "feedback"
        if kind == "detection":
            i = int(round(fields["sensor"]))
            sensor = SENSORS[i] if 0 <= i < len(SENSORS) else f"sensor{i}"
            return Detection.isotropic(sensor, now, (fields["x"], fields["y"]), fields["std"])
        return GnssFix(now, (fields["x"], fields["y"]), fields.get("std"), fields.get("heading"))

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


def _fit(signal, value: float) -> float:
    """Clamp a physical value into the signal's range (cantools would raise) and round it to the
    signal's resolution; NaN becomes 0 (never on the wire: commands are finite by construction).
    """
    if not math.isfinite(value):
        value = 0.0
    lo, hi = signal.minimum, signal.maximum
    if lo is not None:
        value = max(value, lo)
    if hi is not None:
        value = min(value, hi)
    if signal.length == 1 or (signal.scale == 1 and signal.offset == 0):
        return int(round(value))
    return value
