"""``wbjax ros2-node``: the vehicle controller as a node on a ROS 2 domain, through Cyclone DDS.

No rclpy: the node is a DDS participant that follows ROS 2's conventions
(:mod:`wbjax.rt.ros2.dds`: topics ``rt/<name>``, types ``<pkg>::msg::dds_::<Type>_``, the ROS
messages' CDR), so ROS 2 nodes on ``rmw_cyclonedds_cpp`` (and other RMWs that interoperate over
DDS) see its topics as ordinary ROS topics. The config (``node.toml``; the shipped example is
``wbjax/rt/ros2/data/node.toml``) has four parts::

    [dds]                  # wbjax.rt.ros2.dds.DdsConfig: domain_id, interfaces, peers,
    domain_id = 0          # multicast, xml, subscriptions, publications, depth
    [node]
    rate_hz = 20.0         # the controller's ticks on the wall clock
    duration_s = 10.0      # optional: stop after this long (else SIGINT / SIGTERM)
    log = "node.jsonl"     # optional: JSON Lines, the format of `wbjax vehicle --log`
    mcap = "node.mcap"     # optional: every cycle as ROS 2 MCAP (wbjax.rt.ros2.mcap_log)
    visualisation = false  # also publish ego, obstacle, detections, samples, plan, u_nom
    gc_between_cycles = true
    [controller]           # as in vehicle.toml
    [frame] / [output] / [[input]]   # the topic mapping (wbjax.rt.ros2.topics)

Each tick (``Node.cycle``) takes every sample that arrived on the ``[[input]]`` subscriptions
since the last tick, converts them (``topics.Inputs``: header stamps, NavSatFix -> ENU, ...),
runs ``Controller.step`` at the tick's time and publishes the command
(``ackermann_msgs/msg/AckermannDriveStamped`` on ``[output] command``) and the diagnostics
(``diagnostic_msgs/msg/DiagnosticArray`` on ``<prefix>/diagnostics``), stamped with the tick's
wall-clock time. The controller's clock is ROS time (the system clock) in seconds since the
node started (``TickClock(start_ns, rate_hz)``), so message stamps must be on the same clock
(one host, or hosts synchronised by PTP / chrony; a stamp more than ``future_tolerance`` ahead
is rejected and counted). A step that raises brakes (status ``watchdog``) and is counted; each
tick's command is computed in that tick, so no command is ever repeated (the actuator side
must still stop on missing commands).
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import time
import tomllib
from pathlib import Path
from typing import Any, NamedTuple

from wbjax.rt import messages as msgs
from wbjax.rt.controller import (
    Controller,
    ControllerConfig,
    StepInputs,
    config_from_dict,
    config_to_dict,
)
from wbjax.rt.messages import Command, Detection, GnssFix, VehicleFeedback
from wbjax.rt.ros2.dds import Bus, DdsConfig, DdsConfigError, dds_factory
from wbjax.rt.ros2.outputs import ACKERMANN, DIAGNOSTICS, Cycle, cycle_messages
from wbjax.rt.ros2.topics import Inputs, TickClock, TopicConfigError, TopicMap, topic_map_from_dict

__all__ = [
    "DEFAULT_NODE_TOML",
    "NodeConfig",
    "NodeSettings",
    "NodeResult",
    "Node",
    "load_node_config",
]

DEFAULT_NODE_TOML = Path(__file__).parent / "data" / "node.toml"


class NodeSettings(NamedTuple):
    """``[node]``: rate, optional duration, log and MCAP paths, visualisation, GC policy."""

    rate_hz: float = 20.0
    duration_s: float | None = None
    log: str | None = None
    mcap: str | None = None
    visualisation: bool = False
    gc_between_cycles: bool = True


class NodeConfig(NamedTuple):
    """A loaded ``node.toml``."""

    dds: DdsConfig
    node: NodeSettings
    controller: ControllerConfig
    topics: TopicMap
    base_dir: Path


def load_node_config(path: str | Path) -> NodeConfig:
    """Read and check a ``node.toml``.

    Raises:
      TopicConfigError: naming the bad key (``dds.domain_id``, ``node.rate_hz``,
        ``controller.eps``, ``input[0].role``, ...).
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except OSError as e:
        raise TopicConfigError(f"{path}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise TopicConfigError(f"{path}: not valid TOML: {e}") from None
    known = ("dds", "node", "controller", "frame", "output", "input")
    for k in raw:
        if k not in known:
            hint = " (the node ticks on the wall clock: [node] rate_hz)" if k == "time" else ""
            raise TopicConfigError(f"{k}: unknown section (known: {', '.join(known)}){hint}")
    try:
        dds = DdsConfig.from_dict(raw.get("dds", {}))
    except DdsConfigError as e:
        raise TopicConfigError(str(e)) from None
    nd = raw.get("node", {})
    if not isinstance(nd, dict):
        raise TopicConfigError("node: expected a table")
    for k in nd:
        if k not in NodeSettings._fields:
            raise TopicConfigError(
                f"node.{k}: unknown key (known: {', '.join(NodeSettings._fields)})"
            )
    for k in ("rate_hz", "duration_s"):
        if k in nd:
            v = nd[k]
            if (
                isinstance(v, bool)
                or not isinstance(v, (int, float))
                or not (math.isfinite(v) and v > 0)
            ):
                raise TopicConfigError(f"node.{k}: must be a number > 0, got {v!r}")
            nd[k] = float(v)
    for k in ("log", "mcap"):
        if k in nd and not isinstance(nd[k], str):
            raise TopicConfigError(f"node.{k}: expected a path string, got {nd[k]!r}")
    for k in ("visualisation", "gc_between_cycles"):
        if k in nd and not isinstance(nd[k], bool):
            raise TopicConfigError(f"node.{k}: expected true or false, got {nd[k]!r}")
    try:
        ctl = config_from_dict(raw.get("controller", {}), "controller")
    except ValueError as e:
        raise TopicConfigError(str(e)) from None
    tmap = topic_map_from_dict({k: raw[k] for k in ("frame", "output", "input") if k in raw})
    return NodeConfig(dds, NodeSettings(**nd), ctl, tmap, path.parent)


class NodeResult(NamedTuple):
    """What a run did: ticks, overruns, controller errors, messages taken and skipped, the
    statuses of the commands, the controller's rejections, why it stopped."""

    cycles: int
    overruns: int
    controller_errors: int
    messages: int
    skipped: dict[str, int]
    statuses: dict[str, int]
    rejected: dict[str, int]
    reason: str
    start_ns: int


def _newest(xs: list) -> Any:
    ok = [x for x in xs if msgs.reject_reason(x) is None]
    return max(ok or xs, key=lambda x: x.stamp) if xs else None


class Node:
    """The node; see the module docstring.

    Args:
      config: a :class:`NodeConfig`.
      log_path, mcap_path: override ``[node] log`` / ``mcap``.
      clock_ns: the clock (default ``time.time_ns``: ROS time is the system time).
    """

    def __init__(
        self,
        config: NodeConfig,
        *,
        log_path: str | Path | None = None,
        mcap_path: str | Path | None = None,
        clock_ns=time.time_ns,
    ) -> None:
        self.config = config
        self.clock_ns = clock_ns
        self.rate = config.node.rate_hz
        self.start_ns = int(clock_ns())
        self.clock = TickClock(self.start_ns, self.rate)
        self.controller = Controller(config.controller)
        self.inputs = Inputs(config.topics, self.clock)
        self.bus = Bus(config.dds)
        self.factory = dds_factory()
        tm = config.topics
        for spec in tm.inputs:
            self.bus.subscribe(spec.topic, spec.type)
        self.command_topic = tm.output.command
        self.bus.publisher(self.command_topic, ACKERMANN)
        self.bus.publisher(f"{tm.output.prefix}/diagnostics", DIAGNOSTICS)
        self.k = 0
        self.messages = 0
        self.stats = dict(overruns=0, controller_errors=0)
        self.statuses: dict[str, int] = {}
        self.stop_requested = False
        log_path = log_path if log_path is not None else config.node.log
        mcap_path = mcap_path if mcap_path is not None else config.node.mcap
        self._log = None
        if log_path is not None:
            p = Path(log_path)
            p.parent.mkdir(parents=True, exist_ok=True)
            self._log = p.open("w", buffering=1)
            self._write(
                {
                    "type": "header",
                    "controller": config_to_dict(self.controller.config),
                    "rate_hz": self.rate,
                    "source": "wbjax ros2-node",
                    "start_ns": self.start_ns,
                    "domain_id": config.dds.domain_id,
                }
            )
        self.mcap = None
        if mcap_path is not None:
            from wbjax.rt.ros2.mcap_log import McapLog

            self.mcap = McapLog(
                mcap_path,
                origin_ns=self.start_ns,
                rate_hz=self.rate,
                prefix=tm.output.prefix,
                command_topic=tm.output.command,
                command_frame=tm.output.frame_id,
                local_frame=tm.local_frame,
            )

    def _write(self, record: dict) -> None:
        if self._log is not None:
            self._log.write(json.dumps(record) + "\n")

    def _gather(self, t: float) -> StepInputs:
        dets, fixes, fbs = [], [], []
        for spec in self.config.topics.inputs:
            for sample in self.bus.take(spec.topic):
                self.messages += 1
                for _, m in self.inputs.convert(spec.topic, sample):
                    {Detection: dets, GnssFix: fixes, VehicleFeedback: fbs}[type(m)].append(m)
        dets.sort(key=lambda d: d.stamp)
        return StepInputs(t, tuple(dets), _newest(fixes), _newest(fbs))

    def cycle(self) -> Command:
        """One tick now: gather, step, publish, log; returns the command published."""
        now_ns = int(self.clock_ns())
        t = self.clock.seconds(now_ns)
        w0 = time.perf_counter()
        inputs = self._gather(t)
        record = error = None
        try:
            cmd = self.controller.step(inputs)
            record = self.controller.last
        except Exception as e:  # a controller bug brakes; the loop goes on
            self.stats["controller_errors"] += 1
            error = f"{type(e).__name__}: {e}"
            steer = float(self.controller.state.u_prev[1])
            cmd = Command(
                t, -self.controller.config.stop_decel, steer, True, True, True, "watchdog"
            )
        self.statuses[cmd.status] = self.statuses.get(cmd.status, 0) + 1
        tm = self.config.topics
        cyc = Cycle(
            now_ns, inputs, record, cmd, self.controller.state, self.controller.config, self.rate
        )
        for topic, typename, msg in cycle_messages(
            self.factory,
            cyc,
            prefix=tm.output.prefix,
            command_topic=tm.output.command,
            command_frame=tm.output.frame_id,
            local_frame=tm.local_frame,
            visualisation=self.config.node.visualisation,
        ):
            self.bus.publisher(topic, typename).write(msg)
        compute = time.perf_counter() - w0
        overrun = compute > 1.0 / self.rate
        self.stats["overruns"] += int(overrun)
        self._write(
            {
                "type": "cycle",
                "k": self.k,
                "inputs": inputs.to_dict(),
                "record": None if record is None else record.to_dict(),
                "controller_error": error,
                "sent": msgs.message_to_dict(cmd),
                "tick_ns": now_ns,
                "overrun": overrun,
                "timings_ms": {"cycle_ms": 1e3 * compute},
            }
        )
        if self.mcap is not None:
            self.mcap.write_cycle(cyc)
        self.k += 1
        return cmd

    def run(self, duration: float | None = None) -> NodeResult:
        """Tick at ``rate_hz`` until ``duration`` (s; default ``[node] duration_s``), SIGINT
        or SIGTERM; missed ticks are skipped, not caught up."""
        from wbjax.rt.loop import CycleGC

        duration = self.config.node.duration_s if duration is None else duration
        period = 1.0 / self.rate
        reason = "interrupted"

        def stop(signum, frame):
            self.stop_requested = True

        old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
        gc_policy = CycleGC() if self.config.node.gc_between_cycles else contextlib.nullcontext()
        try:
            with gc_policy as collector:
                start = time.monotonic()
                next_tick = start
                while True:
                    if self.stop_requested:
                        break
                    if duration is not None and time.monotonic() - start >= duration:
                        reason = "duration"
                        break
                    self.cycle()
                    if collector is not None:
                        collector.collect()
                    next_tick += period
                    late = time.monotonic() - next_tick
                    if late > 0:
                        next_tick += (int(late // period) + 1) * period
                    time.sleep(max(next_tick - time.monotonic(), 0.0))
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        res = NodeResult(
            cycles=self.k,
            messages=self.messages,
            skipped=dict(self.inputs.skipped),
            statuses=dict(self.statuses),
            rejected=dict(self.controller.state.rejected),
            reason=reason,
            start_ns=self.start_ns,
            **self.stats,
        )
        self._write({"type": "footer", **res._asdict()})
        return res

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None
        if self.mcap is not None:
            self.mcap.close()
            self.mcap = None
        self.bus.close()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
