"""ROS 2 messages on Cyclone DDS with ROS 2's conventions (no rclpy, no ROS install).

A ROS 2 topic ``/a/b`` of type ``pkg/msg/Type`` is the DDS topic ``rt/a/b`` of the DDS type
``pkg::msg::dds_::Type_`` (:func:`dds_topic`, :func:`dds_typename`; rmw_cyclonedds's naming),
whose samples are the message's CDR (XCDR1, little-endian, encapsulation header
``00 01 00 00``): the layout rosbag2 stores and rosbags serialises. :func:`idl_type` builds the
Cyclone DDS Python type of any message in :func:`wbjax.rt.ros2.types.typestore` from its field
definitions (``float64`` -> ``float64``, ``string`` -> ``str``, ``T[n]`` -> ``array[T, n]``,
``T[]`` -> ``sequence[T]``, nested messages recursively), so the field list has one source; the
tests check that its serialisation equals rosbags' byte for byte for every type wbjax uses.

:class:`DdsConfig` is the node's ``[dds]`` table: domain id, network interfaces, unicast peers,
multicast on or off (or a Cyclone DDS XML of one's own), and the QoS of subscriptions and
publications. ROS 2's defaults: publishers ``reliable``, ``volatile``, keep last 10; the node
subscribes ``best_effort`` by default, which matches both reliable and best-effort publishers
(sensor drivers often publish best effort, the "sensor data" profile).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.idl import make_idl_struct
from cyclonedds.idl import types as idl
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from wbjax.rt.ros2.outputs import Factory
from wbjax.rt.ros2.types import serialize, typestore

__all__ = [
    "DdsConfig",
    "DdsConfigError",
    "dds_topic",
    "dds_typename",
    "idl_type",
    "dds_factory",
    "to_sample",
    "cyclone_xml",
    "Bus",
]

_BASE = {
    "bool": bool,
    "byte": idl.byte,
    "char": idl.uint8,  # ROS 2 maps char to uint8
    "int8": idl.int8,
    "uint8": idl.uint8,
    "int16": idl.int16,
    "uint16": idl.uint16,
    "int32": idl.int32,
    "uint32": idl.uint32,
    "int64": idl.int64,
    "uint64": idl.uint64,
    "float32": idl.float32,
    "float64": idl.float64,
    "string": str,
}


class DdsConfigError(ValueError):
    """A bad ``[dds]`` table; the message names the key."""


def dds_topic(ros_topic: str) -> str:
    """``/a/b`` -> ``rt/a/b`` (ROS 2 topics; services and actions use other prefixes)."""
    return "rt/" + ros_topic.lstrip("/")


def dds_typename(ros_type: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_``."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def _field_type(node: tuple) -> Any:
    from rosbags.typesys.base import Nodetype

    kind, detail = node
    if kind == Nodetype.BASE:
        name, bound = detail
        if name not in _BASE:
            raise TypeError(f"ROS type {name!r} is not supported on DDS here")
        if name == "string" and bound:
            return idl.bounded_str[bound]
        return _BASE[name]
    if kind == Nodetype.NAME:
        return idl_type(detail)
    if kind == Nodetype.ARRAY:
        sub, n = detail
        return idl.array[_field_type(sub), n]
    if kind == Nodetype.SEQUENCE:
        sub, bound = detail
        return idl.sequence[_field_type(sub), bound] if bound else idl.sequence[_field_type(sub)]
    raise TypeError(f"unknown field node {node!r}")


@functools.cache
def idl_type(ros_type: str) -> type:
    """The Cyclone DDS type (an ``IdlStruct`` dataclass) of the ROS 2 message ``ros_type``."""
    _, fields = typestore().fielddefs[ros_type]
    if not fields:  # an empty ROS message carries one uint8 on the wire (rosidl's convention)
        fields = [("structure_needs_at_least_one_member", (1, ("uint8", 0)))]
    return make_idl_struct(
        ros_type.split("/")[-1] + "_",
        dds_typename(ros_type),
        {name: _field_type(node) for name, node in fields},
    )


def dds_factory() -> Factory:
    """Messages as Cyclone DDS samples (:func:`wbjax.rt.ros2.outputs.cycle_messages`)."""
    return Factory(lambda t, **kw: idl_type(t)(**kw), lambda values, t: [float(v) for v in values])


def to_sample(msg: Any, ros_type: str) -> Any:
    """A rosbags message as a Cyclone DDS sample (through its CDR)."""
    return idl_type(ros_type).deserialize(serialize(msg, ros_type))


# ----------------------------------------------------------------------------- configuration

_RELIABILITY = ("reliable", "best_effort")


class DdsConfig(NamedTuple):
    """``[dds]``: the ROS domain, how Cyclone DDS finds peers, QoS.

    Attributes:
      domain_id: ROS_DOMAIN_ID (0-232).
      interfaces: network interfaces Cyclone uses (names such as ``"lo"``, ``"eth0"``, or
        addresses); empty: Cyclone's own choice.
      peers: unicast discovery peers (addresses); with ``multicast = false`` the only way to
        find the other participants.
      multicast: Cyclone's ``AllowMulticast`` (false: unicast discovery and data only).
      xml: a Cyclone DDS configuration of one's own (XML text or ``file://`` URI), used instead
        of ``interfaces``/``peers``/``multicast``; empty: built from them, or ``CYCLONEDDS_URI``
        from the environment when none of them is set.
      subscriptions, publications: reliability, ``"reliable"`` or ``"best_effort"``.
      depth: history depth (keep last) of both.
    """

    domain_id: int = 0
    interfaces: tuple[str, ...] = ()
    peers: tuple[str, ...] = ()
    multicast: bool = True
    xml: str = ""
    subscriptions: str = "best_effort"
    publications: str = "reliable"
    depth: int = 10

    @classmethod
    def from_dict(cls, table: dict, where: str = "dds") -> DdsConfig:
        if not isinstance(table, dict):
            raise DdsConfigError(f"{where}: expected a table, got {table!r}")
        for k in table:
            if k not in cls._fields:
                raise DdsConfigError(f"{where}.{k}: unknown key (known: {', '.join(cls._fields)})")
        d = dict(table)
        dom = d.get("domain_id", 0)
        if isinstance(dom, bool) or not isinstance(dom, int) or not 0 <= dom <= 232:
            raise DdsConfigError(f"{where}.domain_id: an integer in 0..232, got {dom!r}")
        for k in ("interfaces", "peers"):
            v = d.get(k, [])
            if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v):
                raise DdsConfigError(f"{where}.{k}: expected a list of strings, got {v!r}")
            d[k] = tuple(v)
        if not isinstance(d.get("multicast", True), bool):
            raise DdsConfigError(f"{where}.multicast: expected true or false")
        if not isinstance(d.get("xml", ""), str):
            raise DdsConfigError(f"{where}.xml: expected a string")
        for k in ("subscriptions", "publications"):
            if d.get(k, cls._field_defaults[k]) not in _RELIABILITY:
                raise DdsConfigError(f"{where}.{k}: one of {_RELIABILITY}, got {d.get(k)!r}")
        depth = d.get("depth", 10)
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise DdsConfigError(f"{where}.depth: an integer >= 1, got {depth!r}")
        return cls(**d)


def cyclone_xml(cfg: DdsConfig) -> str | None:
    """The Cyclone DDS configuration of ``cfg`` (None: Cyclone's defaults / CYCLONEDDS_URI)."""
    if cfg.xml:
        return cfg.xml
    if not cfg.interfaces and not cfg.peers and cfg.multicast:
        return None
    general = ""
    if cfg.interfaces:
        items = "".join(
            f'<NetworkInterface address="{x}"/>'
            if x[0].isdigit()
            else f'<NetworkInterface name="{x}"/>'
            for x in cfg.interfaces
        )
        general += f"<Interfaces>{items}</Interfaces>"
    if not cfg.multicast:
        general += "<AllowMulticast>false</AllowMulticast>"
    disc = ""
    if cfg.peers:
        peers = "".join(f'<Peer address="{p}"/>' for p in cfg.peers)
        disc = (
            "<ParticipantIndex>auto</ParticipantIndex>"
            "<MaxAutoParticipantIndex>50</MaxAutoParticipantIndex>"
            f"<Peers>{peers}</Peers>"
        )
    return (
        '<CycloneDDS><Domain id="any">'
        f"<General>{general}</General><Discovery>{disc}</Discovery>"
        "</Domain></CycloneDDS>"
    )


def _qos(reliability: str, depth: int) -> Qos:
    rel = (
        Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100))
        if reliability == "reliable"
        else Policy.Reliability.BestEffort
    )
    return Qos(rel, Policy.Durability.Volatile, Policy.History.KeepLast(depth))


class Bus:
    """One DDS participant: ROS 2 publishers and subscriptions by ROS topic and type."""

    def __init__(self, cfg: DdsConfig) -> None:
        self.cfg = cfg
        xml = cyclone_xml(cfg)
        self.domain = Domain(cfg.domain_id, xml) if xml is not None else None
        self.participant = DomainParticipant(cfg.domain_id)
        self._topics: dict[str, Topic] = {}
        self.readers: dict[str, DataReader] = {}
        self.writers: dict[str, DataWriter] = {}

    def _topic(self, ros_topic: str, ros_type: str) -> Topic:
        if ros_topic not in self._topics:
            self._topics[ros_topic] = Topic(
                self.participant, dds_topic(ros_topic), idl_type(ros_type)
            )
        return self._topics[ros_topic]

    def subscribe(self, ros_topic: str, ros_type: str) -> DataReader:
        r = DataReader(
            self.participant,
            self._topic(ros_topic, ros_type),
            qos=_qos(self.cfg.subscriptions, self.cfg.depth),
        )
        self.readers[ros_topic] = r
        return r

    def publisher(self, ros_topic: str, ros_type: str) -> DataWriter:
        if ros_topic not in self.writers:
            self.writers[ros_topic] = DataWriter(
                self.participant,
                self._topic(ros_topic, ros_type),
                qos=_qos(self.cfg.publications, self.cfg.depth),
            )
        return self.writers[ros_topic]

    def take(self, ros_topic: str, n: int = 256) -> list:
        """Every sample waiting on the subscription of ``ros_topic`` (valid data only)."""
        return [s for s in self.readers[ros_topic].take(N=n) if not _invalid(s)]

    def matched(self, ros_topic: str) -> int:
        """Publications matched by the subscription (or subscriptions by the publication)."""
        ent = self.readers.get(ros_topic) or self.writers[ros_topic]
        getter = getattr(ent, "get_matched_publications", None) or ent.get_matched_subscriptions
        return len(getter())

    def close(self) -> None:
        """Drop the entities (Cyclone deletes them with the last reference)."""
        self.readers.clear()
        self.writers.clear()
        self._topics.clear()
        self.participant = None
        self.domain = None


def _invalid(sample: Any) -> bool:
    from cyclonedds.sub import InvalidSample

    return isinstance(sample, InvalidSample)
