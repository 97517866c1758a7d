"""The cycle log as an MCAP file of ROS 2 messages (``ros2msg`` schemas, ``cdr`` messages).

:class:`McapLog` writes what :func:`wbjax.rt.ros2.outputs.cycle_messages` makes of each cycle
(the command on ``/wbjax/cmd`` as ``ackermann_msgs/msg/AckermannDriveStamped``, diagnostics,
ego, fused obstacle with its covariance, per-sensor detections, CVaR samples, the MPC plan)
into one MCAP file with the ``ros2`` profile: one schema per message type (encoding
``ros2msg``, the type's ``.msg`` text with its dependencies, as rosbag2 writes them), one
channel per topic (message encoding ``cdr``), log and publish time = the cycle's stamp. Foxglove
and ``ros2 bag play`` (with ``--storage mcap`` on Humble) open it. Messages are serialised by
rosbags; chunks of 256 KiB (zstd) are written as they fill, so a run cut short loses at most
the open chunk (``mcap recover`` restores a file without its summary).

Time: a cycle at controller time ``t`` (s) has the stamp ``origin_ns + round(t * 1e9)``
(``wbjax vehicle``: the wall clock at the start minus the loop's clock, i.e. Unix time; ``wbjax
sil``: 0, so stamps are the simulated time).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from wbjax.rt.ros2.outputs import Cycle, cycle_messages, rosbags_factory
from wbjax.rt.ros2.types import msgdef, serialize

__all__ = ["McapLog", "Ros2McapWriter"]


class Ros2McapWriter:
    """A ROS 2 MCAP file: ``write(topic, typename, msg, ns)`` (rosbags messages)."""

    def __init__(self, path: str | Path, chunk_size: int = 256 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="ros2", library="wbjax")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self.count = 0

    def channel(self, topic: str, typename: str) -> int:
        """The channel of ``topic`` (registered with its schema on first use)."""
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != typename:
                raise ValueError(f"{topic}: already written as {known[1]}, not {typename}")
            return known[0]
        if typename not in self._schemas:
            self._schemas[typename] = self._w.register_schema(
                name=typename, encoding="ros2msg", data=msgdef(typename).encode()
            )
        cid = self._w.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[typename]
        )
        self._channels[topic] = (cid, typename)
        return cid

    def write(self, topic: str, typename: str, msg: Any, ns: int) -> None:
        """Serialise ``msg`` (CDR) and add it at log/publish time ``ns``."""
        self.write_raw(topic, typename, serialize(msg, typename), ns)

    def write_raw(self, topic: str, typename: str, data: bytes, ns: int) -> None:
        """Add already serialised CDR ``data``."""
        cid = self.channel(topic, typename)
        self._w.add_message(
            cid, log_time=int(ns), data=data, publish_time=int(ns), sequence=self.count
        )
        self.count += 1

    def close(self) -> None:
        if self._fh is not None:
            self._w.finish()
            self._fh.close()
            self._fh = None

    def __enter__(self) -> Ros2McapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class McapLog:
    """Every cycle of a controller run as ROS 2 messages in an MCAP file.

    Args:
      path: the ``.mcap`` file (its directory is created).
      origin_ns: added to ``round(t * 1e9)`` for a cycle at controller time ``t``.
      rate_hz: the control rate (for the command's ``speed``).
      prefix, command_topic, command_frame, local_frame: as the topic mapping's ``[output]``
        and ``[frame] local``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        origin_ns: int = 0,
        rate_hz: float = 20.0,
        prefix: str = "/wbjax",
        command_topic: str = "/wbjax/cmd",
        command_frame: str = "base_link",
        local_frame: str = "map",
    ) -> None:
        self.writer = Ros2McapWriter(path)
        self.origin_ns, self.rate_hz = int(origin_ns), float(rate_hz)
        self.topics = dict(
            prefix=prefix,
            command_topic=command_topic,
            command_frame=command_frame,
            local_frame=local_frame,
        )
        self.factory = rosbags_factory()
        self.cycles = 0

    @property
    def path(self) -> Path:
        return self.writer.path

    def write_cycle(self, cycle: Cycle) -> None:
        """All messages of ``cycle`` at its stamp."""
        for topic, typename, msg in cycle_messages(self.factory, cycle, **self.topics):
            self.writer.write(topic, typename, msg, cycle.ns)
        self.cycles += 1

    def on_cycle(self, info) -> None:
        """The hook of ``rt.loop.VehicleLoop(on_cycle=...)`` (a ``rt.loop.CycleInfo``)."""
        ctl = info.controller
        self.write_cycle(
            Cycle(
                ns=self.origin_ns + round(info.time * 1e9),
                inputs=info.inputs,
                record=info.record,
                sent=info.sent,
                state=ctl.state,
                config=ctl.config,
                rate_hz=self.rate_hz,
            )
        )

    def close(self) -> None:
        self.writer.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
