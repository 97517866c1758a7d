"""The CAN side of software-in-the-loop (``wbjax sil``), without JAX.

The simulator plays the vehicle and its sensors on the bus: it encodes the sensor and odometry
reports of a mapping (``[[detection]]``, ``[[gnss]]``, ``[[feedback]]``) into frames and decodes
the actuator command frames the vehicle loop sends (:class:`SimPeer`). Time is the simulator's:

* **in-process** (``virtual``, the tests): the simulator sends a step's reports, calls
  ``VehicleLoop.cycle(now)`` itself and reads the command frames back;
* **separate process** (``udp_multicast`` on loopback, or any interface both processes can
  open): the vehicle loop runs in its own process (:func:`serve`, ``python -m
  wbjax.rt.sil_bus CONFIG``), exactly as ``wbjax vehicle`` would build it from the same
  ``vehicle.toml``, but clocked by the simulator's **tick frame** instead of the wall clock.

The vehicle process announces itself with one :data:`HELLO_ID` frame. The tick frame
(standard ID :data:`TICK_ID`, 8 bytes, little-endian ``<IHBx``): the step
number (u32), the run number (u16) and flags (:data:`TICK_NEW_RUN`: start a fresh loop and
controller before this step; :data:`TICK_QUIT`: exit). It follows the step's reports, so when
the vehicle side sees it every report of that step is already queued; :class:`TickBus` hands the
frames before the tick to the loop and keeps the tick for itself. The loop then runs the cycle at
``now = step / rate_hz`` and sends its commands; the simulator waits for them before it moves
the world on. Deterministic: nothing depends on the host's speed (``VehicleLoop(simulated=True)``).
"""

from __future__ import annotations

import collections
import math
import struct
import sys
import time
from pathlib import Path
from typing import Any

import can

from wbjax.rt.can.integrity import CHECKSUMS, complement
from wbjax.rt.can.mapping import Mapping
from wbjax.rt.can.signals import fit
from wbjax.rt.messages import SENSORS, Detection, GnssFix, VehicleFeedback

__all__ = [
    "HELLO_ID",
    "TICK_ID",
    "TICK_NEW_RUN",
    "TICK_QUIT",
    "SimPeer",
    "TickBus",
    "tick_frame",
    "parse_tick",
    "serve",
    "sil_mcap",
]

TICK_ID = 0x7F0
HELLO_ID = 0x7F1
"""Sent once by the vehicle process when its bus is open (the simulator waits for it)."""
TICK_NEW_RUN = 1
TICK_QUIT = 2
_TICK = struct.Struct("<IHBx")


def tick_frame(step: int, run: int, flags: int = 0) -> can.Message:
    """The simulator's clock frame for ``step`` of ``run``."""
    return can.Message(
        arbitration_id=TICK_ID,
        data=_TICK.pack(step, run & 0xFFFF, flags),
        is_extended_id=False,
    )


def parse_tick(frame: can.Message) -> tuple[int, int, int] | None:
    """``(step, run, flags)`` of a tick frame, None for any other frame."""
    if frame.arbitration_id != TICK_ID or frame.is_extended_id or len(frame.data) != 8:
        return None
    return _TICK.unpack(bytes(frame.data))


class SimPeer:
    """The simulator's end of a mapping: reports to frames, command frames to (accel, steer).

    Report signals are ``signal = (field - offset) / scale`` (the inverse of the adapter's
    decoding) through the one clamp (``rt.can.signals.fit``; clamps are counted in ``clamps``);
    valid signals are set, rolling counters advanced (one sequence per message, or per value of
    the counter's ``per`` signals) with their complements, checksums filled. A detection of
    object 0 goes onto the detection messages without an ``object_id`` signal (where the mapping
    has any: the frames of before object ids), any other id onto those with one. Commands: ``accel``
    if the mapping sends it, else ``throttle / throttle_per_accel`` or ``-brake_decel``;
    steering from ``steer`` or ``steering_wheel_angle / steering_ratio``.
    """

    def __init__(self, mapping: Mapping) -> None:
        if not mapping.detection or not mapping.gnss or not mapping.feedback:
            raise ValueError(
                f"{mapping.path}: software-in-the-loop needs [[detection]], [[gnss]] and "
                "[[feedback]] reports in the mapping (the shipped 'wbjax' mapping has them)"
            )
        fb_fields = {s.field for m in mapping.feedback for s in m.signals}
        if "heading" not in fb_fields:
            raise ValueError(f"{mapping.path}: the feedback must carry the heading for SIL")
        self.mapping = mapping
        self.db = mapping.db
        self.command_ids = {m.frame_id for m in mapping.commands}
        self._cmd = {m.key: m for m in mapping.commands}
        self._sensor_ids = {name: i for i, name in enumerate(SENSORS)}
        self._counters: dict[tuple, int] = {}
        self.clamps: dict[str, int] = {}

    def _detection_messages(self, object_id: int) -> list:
        """The detection messages that carry ``object_id``: object 0 goes onto those without
        an ``object_id`` signal where the mapping has any (as before object ids), every other
        id onto those with one."""
        with_id = [
            m for m in self.mapping.detection if any(s.field == "object_id" for s in m.signals)
        ]
        plain = [m for m in self.mapping.detection if m not in with_id]
        if object_id == 0 and plain:
            return plain
        if not with_id:
            raise ValueError(
                f"{self.mapping.path}: object id {object_id} needs a [[detection]] message with "
                "an object_id signal (the shipped 'wbjax' mapping has WBJAX_OBJECT)"
            )
        return with_id

    def _frame(self, mm, fields: dict[str, float]) -> can.Message | None:
        msg = mm.dbc
        data: dict[str, Any] = {s.name: 0 for s in msg.signals}
        used = False
        for s in mm.signals:
            if s.field in fields and fields[s.field] is not None:
                sig = msg.get_signal_by_name(s.signal)
                data[s.signal], what = fit(sig, (fields[s.field] - s.offset) / s.scale)
                if what is not None:
                    name = f"{what}:{mm.name}.{s.signal}"
                    self.clamps[name] = self.clamps.get(name, 0) + 1
                if s.valid is not None:
                    data[s.valid] = 1 if s.valid_values is None else s.valid_values[0]
                used = True
        if not used:
            return None
        if mm.valid is not None:
            data[mm.valid] = 1
        c = mm.counter_spec
        if c is not None:
            seq = (mm.key, None if c.per is None else tuple(data[p] for p in c.per))
            value = self._counters.get(seq, 0)
            self._counters[seq] = (value + 1) % (1 << c.width)
            data[c.signal] = value
            if mm.complement is not None:
                data[mm.complement] = complement(
                    value, msg.get_signal_by_name(mm.complement).length
                )
        raw = bytearray(msg.encode(data, strict=False))
        if mm.checksum_signal is not None:
            i = mm.checksum_byte
            raw[i] = (
                int(CHECKSUMS[mm.checksum_algorithm](bytes(raw[:i] + raw[i + 1 :]), mm.frame_id))
                & 0xFF
            )
        return can.Message(arbitration_id=mm.frame_id, data=bytes(raw), is_extended_id=mm.extended)

    def report_frames(
        self,
        detections: tuple[Detection, ...],
        gnss: GnssFix | None,
        feedback: VehicleFeedback | None,
    ) -> list[can.Message]:
        """The frames of one step's reports (stamps are not sent: the loop stamps on receipt)."""
        frames = []
        for d in detections:
            std = math.sqrt(0.5 * (d.covariance[0][0] + d.covariance[1][1]))
            f = {"sensor": self._sensor_ids[d.sensor], "x": d.position[0], "y": d.position[1]}
            f["std"] = std
            f["object_id"] = d.object_id
            frames += [self._frame(m, f) for m in self._detection_messages(d.object_id)]
        if gnss is not None:
            f = {"x": gnss.position[0], "y": gnss.position[1], "std": gnss.std}
            f["heading"] = gnss.heading
            frames += [self._frame(m, f) for m in self.mapping.gnss]
        if feedback is not None:
            f = {
                "speed": feedback.speed,
                "steering": feedback.steering,
                "steering_wheel_angle": feedback.steering * self.mapping.steering_ratio,
                "heading": feedback.heading,
                "yaw_rate": feedback.yaw_rate,
            }
            frames += [self._frame(m, f) for m in self.mapping.feedback]
        return [f for f in frames if f is not None]

    def decode_commands(self, frames: list[can.Message]) -> tuple[float, float, dict]:
        """``(accel, steer, fields)`` from one cycle's command frames (the newest of each)."""
        fields: dict[str, float] = {}
        for fr in frames:
            mm = self._cmd.get((fr.arbitration_id, bool(fr.is_extended_id)))
            if mm is None:
                continue
            values = mm.dbc.decode(bytes(fr.data), decode_choices=False, scaling=True)
            for s in mm.signals:
                if s.field is not None:
                    fields[s.field] = (float(values[s.signal]) - s.offset) / s.scale
        m = self.mapping
        if "accel" in fields:
            accel = fields["accel"]
        elif fields.get("brake_decel", 0.0) > 0.0 or "throttle" not in fields:
            accel = -fields.get("brake_decel", 0.0)
        else:
            accel = fields["throttle"] / m.throttle_per_accel
        if "steer" in fields:
            steer = fields["steer"]
        else:
            steer = fields.get("steering_wheel_angle", 0.0) / m.steering_ratio
        return accel, steer, fields


class TickBus(can.BusABC):
    """A bus seen through the simulator's clock: :meth:`wait_tick` reads frames until a tick,
    queuing the others; :meth:`recv` hands out the queued frames (the loop drains those)."""

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        self._queue: collections.deque = collections.deque()
        self.channel_info = f"tick({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=None)

    def wait_tick(self, timeout: float) -> tuple[int, int, int] | None:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            frame = self._bus.recv(timeout=left)
            if frame is None:
                return None
            tick = parse_tick(frame)
            if tick is not None:
                return tick
            self._queue.append(frame)

    def _recv_internal(self, timeout):
        if self._queue:
            return self._queue.popleft(), False
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout=timeout)

    @property
    def state(self):
        return self._bus.state

    def shutdown(self) -> None:
        super().shutdown()
        self._bus.shutdown()


def serve(
    config_path: str | Path,
    log_dir: str | Path | None = None,
    idle_s: float = 60.0,
    mcap_dir: str | Path | None = None,
) -> int:
    """The vehicle side of a separate-process SIL: run ``VehicleLoop`` cycles on ticks.

    Opens the bus of ``[can]`` in the config, then for each tick: a fresh loop and controller on
    :data:`TICK_NEW_RUN` (logged to ``log_dir/run_RRRR.jsonl`` when given, and as MCAP to
    ``mcap_dir/run_RRRR.mcap``, which needs ``wbjax[ros2]``), one cycle at ``step / rate_hz``.
    Exits 0 on :data:`TICK_QUIT`, 1 after ``idle_s`` without a tick.
    """
    from wbjax.rt.loop import VehicleLoop, load_vehicle_config

    cfg = load_vehicle_config(config_path)
    kw = dict(cfg.can.options)
    if cfg.can.bitrate is not None:
        kw["bitrate"] = cfg.can.bitrate
    raw = can.Bus(interface=cfg.can.interface, channel=cfg.can.channel, **kw)
    bus = TickBus(raw)
    loop = mcap = None
    period = 1.0 / cfg.loop.rate_hz
    # a hello frame: the simulator starts sending once it has seen one (the bus is joined)
    bus.send(can.Message(arbitration_id=HELLO_ID, data=b"wbjax", is_extended_id=False))
    try:
        while True:
            tick = bus.wait_tick(idle_s)
            if tick is None:
                return 1
            step, run, flags = tick
            if flags & TICK_QUIT:
                return 0
            if flags & TICK_NEW_RUN or loop is None:
                if loop is not None:
                    loop.close()
                if mcap is not None:
                    mcap.close()
                log = None if log_dir is None else Path(log_dir) / f"run_{run:04d}.jsonl"
                mcap = None if mcap_dir is None else sil_mcap(mcap_dir, run, cfg.loop.rate_hz)
                loop = VehicleLoop(
                    cfg,
                    bus=bus,
                    log_path=log,
                    simulated=True,
                    on_cycle=None if mcap is None else mcap.on_cycle,
                )
            loop.cycle(now=step * period)
    finally:
        if loop is not None:
            loop.close()
        if mcap is not None:
            mcap.close()
        bus.shutdown()


def sil_mcap(mcap_dir: str | Path, run: int, rate_hz: float):
    """The MCAP log of SIL run ``run``: ``mcap_dir/run_RRRR.mcap``, stamps = simulated time."""
    from wbjax.rt.ros2.mcap_log import McapLog

    return McapLog(Path(mcap_dir) / f"run_{run:04d}.mcap", origin_ns=0, rate_hz=rate_hz)


def main(argv: list[str] | None = None) -> int:
    """``python -m wbjax.rt.sil_bus CONFIG [--log-dir DIR] [--idle S] [--mcap-dir DIR]``:
    :func:`serve`.

    The vehicle process that ``wbjax sil --transport process`` spawns (an internal entry with a
    fixed command line, so its few words are read by hand: argparse belongs to ``wbjax.cli``).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    options: dict[str, str] = {}
    for name in ("--log-dir", "--idle", "--mcap-dir"):
        if name in args:
            i = args.index(name)
            if i + 1 >= len(args):
                args = []
                break
            options[name] = args[i + 1]
            del args[i : i + 2]
    if len(args) != 1:
        usage = "CONFIG [--log-dir DIR] [--idle S] [--mcap-dir DIR]"
        print(f"usage: python -m wbjax.rt.sil_bus {usage}", file=sys.stderr)
        return 2
    log_dir, mcap_dir = options.get("--log-dir"), options.get("--mcap-dir")
    return serve(
        args[0],
        None if log_dir is None else Path(log_dir),
        float(options.get("--idle", 60.0)),
        None if mcap_dir is None else Path(mcap_dir),
    )


if __name__ == "__main__":
    sys.exit(main())
