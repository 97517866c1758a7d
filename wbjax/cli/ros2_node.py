"""``wbjax ros2-node``: the vehicle controller as a ROS 2 node over Cyclone DDS
(``wbjax.rt.ros2.node``; no JAX import). Needs the ``ros2`` extra (``pip install
'wbjax[ros2]'``); without it the command exits 2 saying so.
"""

# (issue 18's wbjax/ros2_cli.py, split into this module and wbjax/cli/bag.py by issue 19)

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from wbjax.cli import flags

NAME = "ros2-node"
HELP = "the vehicle controller as a ROS 2 node over Cyclone DDS (no rclpy)"
DESCRIPTION = (
    "Join a ROS 2 domain through Cyclone DDS with ROS 2's conventions (topics rt/..., types "
    "<pkg>::msg::dds_::<Type>_, the messages' CDR), subscribe to the sensor topics of the "
    "config's [[input]] tables, run the controller at [node] rate_hz and publish the command "
    "(ackermann_msgs/msg/AckermannDriveStamped) and diagnostics. See "
    "wbjax/rt/ros2/data/node.toml. Needs the ros2 extra (pip install 'wbjax[ros2]'). Exit "
    "status 0 on a normal stop (duration, SIGINT, SIGTERM), 2 on a bad config."
)


def _fail(cmd: str, msg: str) -> int:
    print(f"wbjax {cmd}: {msg}", file=sys.stderr)
    return 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        required=True,
        metavar="node.toml",
        help="the node's config (required: no default)",
    )
    parser.add_argument(
        "--duration",
        type=flags.positive_float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: [node] duration_s, else SIGINT / SIGTERM)",
    )
    parser.add_argument(
        "--log",
        type=flags.out_file,
        default=None,
        metavar="PATH",
        help="JSON Lines log of every tick, `wbjax replay`-able (default: [node] log)",
    )
    parser.add_argument(
        "--mcap",
        type=flags.out_file,
        default=None,
        metavar="PATH",
        help="every tick as ROS 2 MCAP (default: [node] mcap)",
    )


def run(args: argparse.Namespace) -> int:
    """``wbjax ros2-node``; returns the exit status."""
    from wbjax.rt.ros2 import MissingExtra, require

    try:
        require("rosbags", "cyclonedds")
    except MissingExtra as e:
        return _fail("ros2-node", str(e))
    from wbjax.rt.ros2.node import Node, load_node_config
    from wbjax.rt.ros2.topics import TopicConfigError

    try:
        cfg = load_node_config(args.config)
    except TopicConfigError as e:
        return _fail("ros2-node", f"--config {args.config}: {e}")
    if args.duration is not None and not args.duration > 0:
        return _fail("ros2-node", "--duration must be > 0")
    if args.mcap is not None or cfg.node.mcap is not None:
        try:
            require("mcap")
        except MissingExtra as e:
            return _fail("ros2-node", str(e))
    with Node(cfg, log_path=args.log, mcap_path=args.mcap) as node:
        res = node.run(duration=args.duration)
    print(json.dumps(res._asdict()))
    return 0
