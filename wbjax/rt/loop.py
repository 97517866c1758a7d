"""The fixed-rate vehicle loop on a python-can bus, its JSON Lines log, and the replay (no JAX).

``VehicleLoop(config).run(duration)`` ticks at ``rate_hz`` (20 Hz by default) on the interface
named in ``vehicle.toml``. Each cycle (:meth:`VehicleLoop.cycle`, which an in-process simulator
may call directly with its own clock):

1. drain the bus: reports become messages through the mapping (unknown IDs, malformed frames,
   bad checksums ignored and counted by the adapter); add the messages posted in-process
   (:meth:`VehicleLoop.post`, thread-safe: a ROS 2 bridge or a simulator);
2. ``Controller.step`` on them at the cycle's start time;
3. watchdog: the command sent is the newest one computed, unless it is older than
   ``command_timeout_s`` when the cycle sends (an overrun, or a controller that raised): then a
   brake (``status="watchdog"``); a command is never repeated past the timeout;
4. encode and send; a failed send or bus-off stops the loop (nothing more is commanded) and is
   reported in the result and the log;
5. log the cycle: inputs, the controller's record (fused estimate, u_nom, u_safe, feasibility,
   stage timings), the command sent, encode/send and cycle time, the deadline flag.

The log (``*.jsonl``): a ``header`` line (the controller config, rate, mapping), one ``cycle``
line per cycle, a ``footer`` line (counts, stop reason). :func:`read_log` reads it back;
:func:`replay` re-runs a fresh controller on the logged inputs and checks that it returns the
logged commands exactly (the controller is deterministic: its draws come from ``(seed, step)``).
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import queue
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import can

from wbjax.config_types import ConfigError, read_text
from wbjax.outputs import atomic_write, atomic_write_json, claim, replace_dir
from wbjax.rt import messages as msgs
from wbjax.rt.can import CanAdapter, SendFailed, load_mapping, send_frames
from wbjax.rt.can.mapping import BUILTIN_MAPPINGS, MappingError
from wbjax.rt.controller import (
    Controller,
    ControllerConfig,
    StepInputs,
    config_from_dict,
    config_to_dict,
)
from wbjax.rt.messages import Command, Detection, GnssFix, VehicleFeedback

__all__ = [
    "DEFAULT_VEHICLE_TOML",
    "ConfigError",
    "CanConfig",
    "CycleInfo",
    "CycleGC",
    "LoopConfig",
    "VehicleConfig",
    "LoopResult",
    "ReplayResult",
    "VehicleLoop",
    "load_vehicle_config",
    "open_bus",
    "read_log",
    "replay",
]

DEFAULT_VEHICLE_TOML = Path(__file__).parent / "data" / "vehicle.toml"


class CanConfig(NamedTuple):
    """``[can]``: python-can ``interface`` and ``channel``, optional ``bitrate``, the mapping
    (a path relative to the config file, or a shipped name), extra ``can.Bus`` ``options``."""

    interface: str = "virtual"
    channel: str = "wbjax"
    mapping: str = "wbjax"
    bitrate: int | None = None
    options: dict[str, Any] = {}


class LoopConfig(NamedTuple):
    """``[loop]``: rate (Hz), watchdog timeout (s), optional duration (s) and log path, and
    ``gc_between_cycles`` (:class:`CycleGC` in :meth:`VehicleLoop.run`; false: Python's own)."""

    rate_hz: float = 20.0
    command_timeout_s: float = 0.15
    duration_s: float | None = None
    log: str | None = None
    gc_between_cycles: bool = True


class VehicleConfig(NamedTuple):
    """A loaded ``vehicle.toml``."""

    can: CanConfig
    loop: LoopConfig
    controller: ControllerConfig
    base_dir: Path


def _table(where: str, table: Any, cls) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
    for k in table:
        if k not in cls._fields:
            raise ConfigError(f"{where}.{k}: unknown key (known: {', '.join(cls._fields)})")
    return table


def _typed(where: str, value: Any, kinds: tuple, what: str) -> Any:
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise ConfigError(f"{where}: expected {what}, got {value!r}")
    return value


def load_vehicle_config(path: str | Path) -> VehicleConfig:
    """Read and check a ``vehicle.toml`` (see ``wbjax/rt/data/vehicle.toml``).

    Raises:
      ConfigError: naming the bad key (``can.interface``, ``loop.rate_hz``, ``controller.eps``,
        ...) and what was expected.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    for k in raw:
        if k not in ("can", "loop", "controller"):
            raise ConfigError(f"{k}: unknown section (known: can, loop, controller)")
    c = _table("can", raw.get("can", {}), CanConfig)
    for k in ("interface", "channel", "mapping"):
        if k in c:
            _typed(f"can.{k}", c[k], (str,), "a string")
    if "bitrate" in c:
        _typed("can.bitrate", c["bitrate"], (int,), "an integer (bit/s)")
    if "options" in c and not isinstance(c["options"], dict):
        raise ConfigError(f"can.options: expected a table, got {c['options']!r}")
    can_cfg = CanConfig(**c)
    if can_cfg.interface not in can.VALID_INTERFACES:
        raise ConfigError(
            f"can.interface: unknown python-can interface {can_cfg.interface!r} "
            f"(known: {', '.join(sorted(can.VALID_INTERFACES))})"
        )
    lp = _table("loop", raw.get("loop", {}), LoopConfig)
    for k in ("rate_hz", "command_timeout_s", "duration_s"):
        if k in lp:
            v = _typed(f"loop.{k}", lp[k], (int, float), "a number")
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"loop.{k}: must be > 0, got {v!r}")
            lp[k] = float(v)
    if "log" in lp:
        _typed("loop.log", lp["log"], (str,), "a path string")
    if "gc_between_cycles" in lp and not isinstance(lp["gc_between_cycles"], bool):
        raise ConfigError(
            f"loop.gc_between_cycles: expected true or false, got {lp['gc_between_cycles']!r}"
        )
    loop_cfg = LoopConfig(**lp)
    if loop_cfg.command_timeout_s < 1.0 / loop_cfg.rate_hz:
        raise ConfigError(
            f"loop.command_timeout_s: must be >= one period (1 / rate_hz = "
            f"{1.0 / loop_cfg.rate_hz:g} s), got {loop_cfg.command_timeout_s:g}"
        )
    ctl_table = raw.get("controller", {})
    if isinstance(ctl_table, dict) and "control_period" not in ctl_table:
        # the steering box of steer_rate spans one loop period
        ctl_table = {**ctl_table, "control_period": 1.0 / loop_cfg.rate_hz}
    try:
        ctl = config_from_dict(ctl_table, "controller")
    except ValueError as e:
        raise ConfigError(str(e)) from None
    cfg = VehicleConfig(can_cfg, loop_cfg, ctl, path.parent)
    try:
        load_mapping(_mapping_path(cfg), box=_box(ctl))
    except MappingError as e:
        raise ConfigError(f"can.mapping: {e}") from None
    return cfg


def open_bus(can_cfg: CanConfig) -> can.BusABC:
    """The python-can bus of ``[can]``.

    Raises:
        ConfigError: the interface cannot be opened (no such device, no driver, no permission),
            naming ``can.interface`` and ``can.channel``.
    """
    kw = dict(can_cfg.options)
    if can_cfg.bitrate is not None:
        kw["bitrate"] = can_cfg.bitrate
    try:
        return can.Bus(interface=can_cfg.interface, channel=can_cfg.channel, **kw)
    except (can.CanError, OSError, ImportError, ValueError) as e:
        raise ConfigError(
            f"can.interface {can_cfg.interface!r}, can.channel {can_cfg.channel!r}: cannot "
            f"open the bus: {e}"
        ) from None


def _mapping_path(cfg: VehicleConfig) -> str | Path:
    m = cfg.can.mapping
    return m if m in BUILTIN_MAPPINGS else cfg.base_dir / m


def _box(ctl: ControllerConfig):
    """The controller's command box ``((a_min, delta_min), (a_max, delta_max))``."""
    v = ctl.vehicle
    return ((v.a_min, v.delta_min), (v.a_max, v.delta_max))


class CycleGC:
    """Python's cyclic garbage collector kept out of the cycles (a standard real-time measure).

    Entering: one full collection, ``gc.freeze()`` (everything alive then, the imported modules
    and the set-up objects, moves to the permanent generation, which no collection scans) and
    ``gc.disable()``, so that no automatic collection can start inside a cycle (a full one
    scans ~50,000 objects here, 10-20 ms). :meth:`collect` is then a full collection of what
    is not frozen, i.e. of the objects made since (the garbage cycles of the last cycle, if
    any): the loop runs it after each cycle's send, in the slack before the next tick, so
    nothing accumulates. Reference counting still frees everything else at once. Leaving:
    ``gc.unfreeze()`` and the collector's previous state.
    """

    def __enter__(self) -> CycleGC:
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def collect(self) -> int:
        """Collect the unfrozen objects now; returns the number of unreachable ones found."""
        return gc.collect()

    def __exit__(self, *exc) -> None:
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()


class CycleInfo(NamedTuple):
    """What a cycle did, for an ``on_cycle`` hook of :class:`VehicleLoop` (e.g. an MCAP log):
    cycle number, time (the loop's clock), the inputs, the controller's record (None when it
    raised), the command sent and the controller (its ``state`` after the step)."""

    k: int
    time: float
    inputs: StepInputs
    record: Any
    sent: Command
    controller: Controller


class LoopResult(NamedTuple):
    """What a run did: cycles run, deadline overruns, watchdog brakes, missed ticks, the
    adapter's and the controller's rejection counts, why it stopped (``"duration"``,
    ``"cycles"``, ``"send_failed: ..."``, ``"interrupted"``), the clamps of encoded values by
    signal (``"clamped:MSG.SIG"``, ``"non_finite:MSG.SIG"``), frames sent between cycles by the
    messages with their own period, and the actuators' final engage states."""

    cycles: int
    overruns: int
    watchdog_brakes: int
    missed_ticks: int
    controller_errors: int
    can_counts: dict[str, int]
    rejected: dict[str, int]
    reason: str
    ok: bool
    clamps: dict[str, int] = {}
    service_sends: int = 0
    engage: dict[str, str] = {}


class VehicleLoop:
    """The loop; see the module docstring.

    Args:
      config: a :class:`VehicleConfig`.
      bus: an open python-can bus (default: opened from ``config.can``, closed by :meth:`close`).
      controller: default ``Controller(config.controller)``.
      log_path: JSON Lines log (default ``config.loop.log``; None: no log).
      clock, sleep: time source (s) and sleep; the messages posted must use the same clock.
      simulated: the clock is a simulator's (``wbjax sil``): a cycle's computation takes no
        simulated time, so the watchdog ages the command on the given clock alone and a run
        does not depend on the host's speed (the log still records wall-clock timings and the
        overrun flag).
      on_cycle: called with a :class:`CycleInfo` after each cycle's send and log line (an MCAP
        log, ``wbjax.rt.ros2.mcap_log.McapLog.on_cycle``); an exception in it is counted in
        :attr:`on_cycle_errors` (the first kept in :attr:`on_cycle_error`), never raised.
    """

    def __init__(
        self,
        config: VehicleConfig,
        *,
        bus: can.BusABC | None = None,
        controller: Controller | None = None,
        log_path: str | Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        simulated: bool = False,
        on_cycle: Callable[[CycleInfo], None] | None = None,
    ) -> None:
        self.config = config
        self.on_cycle = on_cycle
        self.on_cycle_errors, self.on_cycle_error = 0, None
        self.simulated = bool(simulated)
        self.period = 1.0 / config.loop.rate_hz
        self.timeout = config.loop.command_timeout_s
        self.controller = controller if controller is not None else Controller(config.controller)
        self.mapping = load_mapping(_mapping_path(config), box=_box(self.controller.config))
        self.adapter = CanAdapter(self.mapping)
        cmds = self.mapping.commands
        self._every_cycle = [m.key for m in cmds if m.period is None]
        self._periods = {m.key: m.period for m in cmds if m.period is not None}
        self._next_due: dict[tuple[int, bool], float | None] = dict.fromkeys(self._periods)
        self._gap = self.mapping.min_frame_gap
        self._last_send: float | None = None
        self._last_encode: float | None = None
        self._engage_requests: queue.SimpleQueue = queue.SimpleQueue()
        self._started = False
        self._pending: tuple[list, list] = ([], [])  # decoded between cycles (service)
        self._own_bus = bus is None
        if bus is None:
            bus = open_bus(config.can)
        self.bus = bus
        self.clock, self.sleep = clock, sleep
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.last_command: Command | None = None
        self.last_command_time = -math.inf
        self.k = 0
        self.stats = dict(overruns=0, watchdog_brakes=0, missed_ticks=0, controller_errors=0)
        self.service_sends = 0
        self.stopped: str | None = None
        self.last_timings: dict[str, float] = {}
        log_path = log_path if log_path is not None else config.loop.log
        self._log = None
        self._footer_written = False
        if log_path is not None:
            log_path = Path(log_path)
            try:
                log_path.parent.mkdir(parents=True, exist_ok=True)
                self._log = log_path.open("w", buffering=1)
            except OSError as e:
                if self._own_bus:
                    self.bus.shutdown()
                raise ConfigError(
                    f"log {str(log_path)!r}: cannot write it: {e.strerror or e}"
                ) from None
            self._write(
                {
                    "type": "header",
                    "controller": config_to_dict(self.controller.config),
                    "rate_hz": config.loop.rate_hz,
                    "command_timeout_s": self.timeout,
                    "mapping": str(self.mapping.path),
                    "interface": config.can.interface,
                    "channel": config.can.channel,
                }
            )

    def _write(self, record: dict[str, Any]) -> None:
        if self._log is not None:
            self._log.write(json.dumps(record) + "\n")

    def post(self, msg: Detection | GnssFix | VehicleFeedback) -> None:
        """Hand a message to the next cycle (thread-safe), stamped on the loop's clock."""
        self.inbox.put(msg)

    def request_engage(self, actuator: str | None = None) -> None:
        """Ask the actuators (or one) to engage again (thread-safe; taken at the next cycle or
        frame). The only way back after an override or a fault besides the mapped CAN input;
        refused, and logged, while the override or the fault is still reported."""
        self._engage_requests.put(actuator)

    def _engage_inputs(self, now: float) -> None:
        if not self.mapping.actuators:
            return
        if not self._started:
            self._started = True
            if self.mapping.engage_at_start:
                self.adapter.request_engage(now, "start")
        while True:
            try:
                who = self._engage_requests.get_nowait()
            except queue.Empty:
                break
            self.adapter.request_engage(now, "request", who)

    def _drain_events(self) -> None:
        events, self.adapter.events = self.adapter.events, []
        for e in events:
            self._write(e.to_dict())

    def _due(self, now: float) -> list[tuple[int, bool]]:
        """The messages with their own period that are due at ``now`` (their schedule moved on)."""
        due = []
        for key, period in self._periods.items():
            nxt = self._next_due[key]
            if nxt is None or now >= nxt - 1e-9 * period:
                due.append(key)
                nxt = now + period if nxt is None else nxt + period
                self._next_due[key] = now + period if nxt <= now else nxt
        return due

    def next_due(self) -> float | None:
        """When the next message with its own period is due (None: none has one or not started)."""
        times = [t for t in self._next_due.values() if t is not None]
        return min(times) if times else None

    def _to_send(self, now: float, age: float) -> Command:
        if self.last_command is None or not 0.0 <= age <= self.timeout:
            self.stats["watchdog_brakes"] += 1
            return self._brake(now)
        return self.last_command

    def _send(self, cmd: Command, keys, dt: float, now: float) -> str | None:
        """Encode and send; the fault (a failed send) or None."""
        fault = None
        try:
            frames = self.adapter.encode(cmd, dt, keys, now)
            self._last_encode = now
            self._last_send = send_frames(
                self.bus, frames, gap=self._gap, last_send=self._last_send
            )
        except SendFailed as e:
            fault = str(e)
            self.stopped = f"send_failed: {fault}"
        return fault

    def service(self, now: float | None = None) -> int:
        """Between cycles: send the messages with their own period that are due at ``now``
        (default: the clock), with the newest command (the watchdog's rule applies). Returns
        the number of frames sent."""
        if self.stopped is not None or not self._periods or self.k == 0:
            return 0
        t = self.clock() if now is None else now
        due = self._due(t)
        if not due:
            return 0
        self._drain(t)  # (reports such as an override act at once; messages wait for the cycle)
        self._engage_inputs(t)
        sent = self._to_send(t, t - self.last_command_time)
        last = self._last_encode
        dt = self.period if last is None or not math.isfinite(t - last) else max(t - last, 0.0)
        fault = self._send(sent, due, dt, t)
        self._drain_events()
        if fault is None:
            self.service_sends += len(due)
        return 0 if fault else len(due)

    def _drain(self, now: float) -> None:
        """Decode what is on the bus (stamped ``now``); messages wait for the next cycle."""
        while True:
            frame = self.bus.recv(timeout=0.0)
            if frame is None:
                break
            out = self.adapter.decode(frame, now)
            if isinstance(out, Detection):
                self._pending[0].append(out)
            elif isinstance(out, GnssFix):
                self._pending[1].append(out)

    def _gather(self, now: float) -> StepInputs:
        self._drain(now)
        dets, gnss = self._pending
        self._pending = ([], [])
        fb = []
        can_fb = self.adapter.feedback()
        if can_fb is not None:
            fb.append(can_fb)
        while True:
            try:
                m = self.inbox.get_nowait()
            except queue.Empty:
                break
            {Detection: dets, GnssFix: gnss, VehicleFeedback: fb}.get(type(m), dets).append(m)

        def newest(xs):
            ok = [x for x in xs if msgs.reject_reason(x) is None]
            return max(ok or xs, key=lambda x: x.stamp) if xs else None

        # several fixes or feedbacks in one cycle: the newest valid one goes in (a rejected
        # one only when there is nothing else, so the controller still counts it)
        return StepInputs(now, tuple(dets), newest(gnss), newest(fb))

    def _brake(self, now: float) -> Command:
        c = self.controller.config
        steer = 0.0 if self.last_command is None else self.last_command.steer
        return Command(now, -c.stop_decel, steer, True, True, True, "watchdog")

    def cycle(self, now: float | None = None) -> Command | None:
        """One cycle at time ``now`` (default: the clock); returns the command sent, or None
        when sending failed (then :attr:`stopped` says why and nothing more is sent)."""
        if self.stopped is not None:
            return None
        t0 = self.clock() if now is None else now
        w0 = time.perf_counter()
        inputs = self._gather(t0)
        record = error = None
        try:
            cmd = self.controller.step(inputs)
            record = self.controller.last
            self.last_command, self.last_command_time = cmd, t0
        except Exception as e:  # a controller bug must not stop the watchdog
            self.stats["controller_errors"] += 1
            error = f"{type(e).__name__}: {e}"
        compute = time.perf_counter() - w0
        age = t0 + (0.0 if self.simulated else compute) - self.last_command_time
        sent = self._to_send(t0, age)
        overrun = compute > self.period
        self.stats["overruns"] += int(overrun)
        w1 = time.perf_counter()
        self._engage_inputs(t0)
        keys, dt = None, self.period
        if self._periods:  # (messages at their own rate: the steering limit spans the real gap)
            keys = self._every_cycle + self._due(t0)
            last = self._last_encode
            if last is not None and math.isfinite(t0 - last):
                dt = max(t0 - last, 0.0)
        fault = self._send(sent, keys, dt, t0)
        encode_send = time.perf_counter() - w1
        self.last_timings = {
            "step_ms": 1e3 * compute,
            "encode_send_ms": 1e3 * encode_send,
            "cycle_ms": 1e3 * (time.perf_counter() - w0),
        }
        if self._log is not None:  # (the record is built only when it is written)
            self._drain_events()
            extra = {"clamped": self.adapter.last_clamps} if self.adapter.last_clamps else {}
            self._write(
                {
                    "type": "cycle",
                    "k": self.k,
                    "inputs": inputs.to_dict(),
                    "record": None if record is None else record.to_dict(),
                    "controller_error": error,
                    "sent": msgs.message_to_dict(sent),
                    "fault": fault,
                    "overrun": overrun,
                    "timings_ms": self.last_timings,
                    **extra,
                }
            )
        else:
            self.adapter.events.clear()
        if self.on_cycle is not None:
            try:
                self.on_cycle(CycleInfo(self.k, t0, inputs, record, sent, self.controller))
            except Exception as e:  # a log sink must not stop the loop
                self.on_cycle_errors += 1
                self.on_cycle_error = self.on_cycle_error or f"{type(e).__name__}: {e}"
        self.k += 1
        return None if fault else sent

    def run(self, duration: float | None = None, cycles: int | None = None) -> LoopResult:
        """Tick at the configured rate until ``duration`` (s), ``cycles``, a send failure or
        Ctrl-C; missed ticks (after an overrun) are skipped, not caught up. With
        ``loop.gc_between_cycles`` (default) the garbage collector runs only between cycles
        (:class:`CycleGC`)."""
        duration = self.config.loop.duration_s if duration is None else duration
        reason = "interrupted"
        gc_policy = CycleGC() if self.config.loop.gc_between_cycles else contextlib.nullcontext()
        with gc_policy as collector:
            start = self.clock()  # (after CycleGC's first full collection)
            next_tick = start
            try:
                while True:
                    if duration is not None and self.clock() - start >= duration:
                        reason = "duration"
                        break
                    if cycles is not None and self.k >= cycles:
                        reason = "cycles"
                        break
                    self.cycle()
                    if self.stopped is not None:
                        reason = self.stopped
                        break
                    if collector is not None:  # after the send, in the slack before the tick
                        collector.collect()
                    next_tick += self.period
                    late = self.clock() - next_tick
                    if late > 0:
                        skipped = int(late // self.period) + 1
                        self.stats["missed_ticks"] += skipped
                        next_tick += skipped * self.period
                    # messages with their own period go out between the ticks
                    while (due := self.next_due()) is not None and due < next_tick:
                        self.sleep(max(due - self.clock(), 0.0))
                        self.service()
                        if self.stopped is not None:
                            break
                    if self.stopped is not None:
                        reason = self.stopped
                        break
                    self.sleep(max(next_tick - self.clock(), 0.0))
            except KeyboardInterrupt:
                reason = "interrupted"
            except Exception as e:  # a bug outside the controller: brake once, log, re-raise
                reason = f"error: {type(e).__name__}: {e}"
                self.stopped = reason
                with contextlib.suppress(Exception):
                    send_frames(
                        self.bus, self.adapter.encode(self._brake(self.clock()), self.period)
                    )
                self._finish(reason)
                raise
        return self._finish(reason)

    def _finish(self, reason: str) -> LoopResult:
        res = LoopResult(
            cycles=self.k,
            can_counts=dict(self.adapter.counts),
            rejected=dict(self.controller.state.rejected),
            reason=reason,
            ok=not reason.startswith(("send_failed", "error")),
            clamps=dict(self.adapter.clamps),
            service_sends=self.service_sends,
            engage=self.adapter.engage_states(),
            **self.stats,
        )
        self._drain_events()
        self._write({"type": "footer", **res._asdict()})
        self._footer_written = True
        return res

    def close(self) -> None:
        """Close the log (ending it with a footer, reason ``"closed"``, when :meth:`run` did not
        write one: a loop driven by :meth:`cycle`, as in ``wbjax sil``) and the bus if this loop
        opened it. A log without a footer is one cut off by a crash."""
        if self._log is not None:
            if not self._footer_written:
                self._finish("closed")
            self._log.close()
            self._log = None
        if self._own_bus:
            self.bus.shutdown()

    def __enter__(self) -> VehicleLoop:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- log and replay


def read_log(path: str | Path) -> tuple[dict, list[dict], dict | None]:
    """``(header, cycles, footer)`` of a loop log (footer None if the run was cut off)."""
    header, cycles, footer = None, [], None
    with Path(path).open() as f:
        for i, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}:{i}: not a JSON line: {e}") from None
            if not isinstance(rec, dict):
                raise ValueError(
                    f"{path}:{i}: not a log record (a JSON object), got {type(rec).__name__}"
                )
            kind = rec.get("type")
            if kind == "header":
                header = rec
            elif kind == "cycle":
                cycles.append(rec)
            elif kind == "footer":
                footer = rec
    if header is None:
        raise ValueError(f"{path}: no header line (not a wbjax vehicle log)")
    return header, cycles, footer


class ReplayResult(NamedTuple):
    """Cycles replayed, how many commands differ from the log, the first such cycle, how many
    cycles had a logged command to compare (``compared``), and whether the log ends with its
    footer (``complete``)."""

    cycles: int
    mismatches: int
    first_mismatch: int | None
    compared: int = 0
    complete: bool = True

    @property
    def identical(self) -> bool:
        return self.mismatches == 0 and self.compared > 0


def replay(
    log_path: str | Path,
    out_dir: str | Path | None = None,
    *,
    allow_incomplete: bool = False,
    force: bool = False,
) -> ReplayResult:
    """Re-run a fresh controller (the header's config) on the logged inputs, cycle by cycle.

    Compares each command with the logged one field by field, exactly (JSON keeps floats
    exact). Cycles where the logged controller raised are fed again but not compared. With
    ``out_dir``: ``replay.jsonl`` (per cycle: k, logged and replayed command, equal) and
    ``replay_summary.json``, each written atomically once the replay is done (``out_dir`` must
    be empty or missing, unless ``force``: then its old contents are swapped out first).

    Raises:
        ConfigError: ``out_dir`` holds files and not ``force``.
        ValueError: the log is not a vehicle log, a record is malformed, it has no cycle with a
            command to compare, or it is cut off (no footer line) and not ``allow_incomplete``;
            nothing is written then.
    """
    log_path = Path(log_path)
    if out_dir is not None:
        claim(out_dir, "replay_summary.json", {}, force=force, what="replay", config_key="log",
              resumable=False)  # fmt: skip
    header, cycles, footer = read_log(log_path)
    if footer is None and not allow_incomplete:
        raise ValueError(
            f"{log_path}: no footer line: the run was cut off after {len(cycles)} cycles "
            "(replay it anyway with --allow-incomplete)"
        )
    try:
        ctl = Controller(config_from_dict(header["controller"], "header.controller"))
    except (KeyError, TypeError) as e:
        raise ValueError(f"{log_path}: header: no controller config ({e!r})") from None
    rows, mismatches, first, compared = [], 0, None, 0
    for rec in cycles:
        try:
            cmd = msgs.message_to_dict(ctl.step(StepInputs.from_dict(rec["inputs"])))
            logged = None if rec["record"] is None else rec["record"]["command"]
            k = rec["k"]
        except (KeyError, TypeError, AttributeError) as e:
            where = rec.get("k", "?")
            raise ValueError(
                f"{log_path}: cycle {where}: malformed record ({type(e).__name__}: {e})"
            ) from None
        equal = logged is None or cmd == logged
        compared += logged is not None
        if not equal:
            mismatches += 1
            first = k if first is None else first
        rows.append({"k": k, "logged": logged, "replayed": cmd, "equal": equal})
    if compared == 0:
        raise ValueError(
            f"{log_path}: {len(cycles)} cycles and none with a logged command: nothing to compare"
        )
    res = ReplayResult(len(cycles), mismatches, first, compared, footer is not None)
    if out_dir is not None:
        out_dir = Path(out_dir)
        if force and out_dir.is_dir() and any(out_dir.iterdir()):
            replace_dir(out_dir, {})
        out_dir.mkdir(parents=True, exist_ok=True)
        text = "".join(json.dumps(row) + "\n" for row in rows)
        atomic_write(out_dir / "replay.jsonl", lambda tmp: tmp.write_text(text))
        summary = {**res._asdict(), "identical": res.identical, "log": str(log_path)}
        atomic_write_json(out_dir / "replay_summary.json", summary)
    return res
