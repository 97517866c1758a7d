"""ROS 2 without a ROS install: rosbag2 in and out, MCAP logs, a node on the DDS data bus.

Optional (``pip install 'wbjax[ros2]'``: ``rosbags``, ``mcap``, ``mcap-ros2-support``,
``cyclonedds``); nothing else in wbjax imports this package, and this ``__init__`` imports none
of those libraries, so ``wbjax.rt`` runs without them. Modules:

* :mod:`wbjax.rt.ros2.types`: the message types (rosbags' typestore of the standard ROS 2
  messages plus ``ackermann_msgs`` and ``vision_msgs``), CDR, stamps, quaternion <-> yaw;
* :mod:`wbjax.rt.ros2.geo`: WGS-84 geodetic <-> local ENU (``NavSatFix`` to the controller's
  plane);
* :mod:`wbjax.rt.ros2.topics`: the topic-mapping TOML and ROS messages -> controller messages;
* :mod:`wbjax.rt.ros2.outputs`: controller outputs -> ROS messages (command, diagnostics,
  visualisation);
* :mod:`wbjax.rt.ros2.mcap_log`: the cycle log as an MCAP file (``ros2msg`` schemas, ``cdr``);
* :mod:`wbjax.rt.ros2.bag`: ``wbjax bag run`` (the controller over a rosbag2) and
  ``wbjax bag export`` (a vehicle / SIL log as a rosbag2);
* :mod:`wbjax.rt.ros2.dds`, :mod:`wbjax.rt.ros2.node`, :mod:`wbjax.rt.ros2.play`: the message
  types on Cyclone DDS with ROS 2's conventions, ``wbjax ros2-node``, a bag player on DDS.
"""

from __future__ import annotations

import importlib.util

__all__ = ["EXTRA", "MissingExtra", "require"]

EXTRA = "pip install 'wbjax[ros2]'"
"""How to install what this package needs."""


class MissingExtra(ImportError):
    """An optional library of ``wbjax[ros2]`` is not installed."""


def require(*modules: str) -> None:
    """Raise :class:`MissingExtra` naming the first of ``modules`` that cannot be imported."""
    for name in modules:
        if importlib.util.find_spec(name) is None:
            raise MissingExtra(f"{name} is not installed: this needs the ros2 extra ({EXTRA})")
