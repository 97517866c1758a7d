"""``wbjax vehicle``: the real-time vehicle loop on a CAN bus (``wbjax.rt.loop``; no JAX)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wbjax.cli import flags

NAME = "vehicle"
HELP = "run the real-time vehicle loop (numpy/OSQP) on a CAN bus"
DESCRIPTION = (
    "Run the controller at a fixed rate on the python-can interface named in a vehicle.toml "
    "(see wbjax/rt/data/vehicle.toml), with a deadline monitor and a command watchdog, and log "
    "every cycle as JSON Lines. Exit status 0 on a normal stop, 2 on a bad config, 3 when a "
    "CAN send failed or the bus went off (commanding stopped)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, type=Path, help="the vehicle.toml to run (required: no default)"
    )
    parser.add_argument(
        "--duration",
        type=flags.positive_or_inf,
        default=None,
        metavar="S",
        help="stop after S seconds (> 0; default: [loop] duration_s, else Ctrl-C)",
    )
    parser.add_argument(
        "--log",
        type=flags.out_file,
        default=None,
        metavar="PATH",
        help="JSON Lines log of every cycle (default: [loop] log)",
    )


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from wbjax.rt.loop import ConfigError, VehicleLoop, load_vehicle_config

    def refuse(e: Exception) -> int:
        where = "" if str(args.config) in str(e) else f"{args.config}: "
        print(f"wbjax vehicle: error: {where}{e}", file=sys.stderr)
        return 2

    try:
        cfg = load_vehicle_config(args.config)
    except ConfigError as e:
        return refuse(e)
    try:
        loop = VehicleLoop(cfg, log_path=args.log)
    except ConfigError as e:
        return refuse(e)
    with loop:
        res = loop.run(duration=args.duration)
    print(json.dumps(res._asdict()))
    if not res.ok:
        print(f"wbjax vehicle: stopped commanding: {res.reason}", file=sys.stderr)
        return 3
    return 0
