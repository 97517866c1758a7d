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
    "CAN send failed or the bus went off (commanding stopped). With a mapping that has "
    "[[actuator]] tables, SIGUSR1 (kill -USR1 PID) or a line 'engage [ACTUATOR]' on stdin "
    "(--engage-stdin) requests re-engagement after an operator override or a fault."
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
    parser.add_argument(
        "--mcap",
        type=flags.out_file,
        default=None,
        metavar="PATH",
        help="also every cycle as ROS 2 messages in an MCAP file (commands on /wbjax/cmd; "
        "needs pip install 'wbjax[ros2]') (default: none)",
    )
    parser.add_argument(
        "--engage-stdin",
        action="store_true",
        help="read re-engage requests from stdin, one line 'engage' (all actuators) or "
        "'engage NAME' each (default: off; SIGUSR1 always requests all)",
    )


def _mcap_log(path: Path, rate_hz: float):
    """The MCAP log of a ``wbjax vehicle`` run: stamps in Unix time (the loop's monotonic
    clock plus the offset between the two clocks at the start)."""
    import time

    from wbjax.rt.ros2.mcap_log import McapLog

    origin = time.time_ns() - round(time.monotonic() * 1e9)
    return McapLog(path, origin_ns=origin, rate_hz=rate_hz)


def _stdin_requests(loop, stream) -> None:
    """Forward 'engage [NAME]' lines of ``stream`` to ``loop.request_engage`` (a thread)."""
    import sys

    for line in stream:
        words = line.split()
        if words and words[0] == "engage":
            loop.request_engage(words[1] if len(words) > 1 else None)
        elif words:
            print(f"wbjax vehicle: ignored stdin line {line.strip()!r}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    import json
    import signal
    import sys
    import threading

    from wbjax.rt.loop import ConfigError, VehicleLoop, load_vehicle_config

    def refuse(e: Exception) -> int:
        where = "" if str(args.config) in str(e) else f"{args.config}: "
        print(f"wbjax vehicle: error: {where}{e}", file=sys.stderr)
        return 2

    try:
        cfg = load_vehicle_config(args.config)
    except ConfigError as e:
        return refuse(e)
    mcap = None
    if args.mcap is not None:
        from wbjax.rt.ros2 import MissingExtra, require

        try:
            require("rosbags", "mcap")
        except MissingExtra as e:
            print(f"wbjax vehicle: --mcap: {e}", file=sys.stderr)
            return 2
        mcap = _mcap_log(args.mcap, cfg.loop.rate_hz)
    try:
        try:
            hook = None if mcap is None else mcap.on_cycle
            loop = VehicleLoop(cfg, log_path=args.log, on_cycle=hook)
        except ConfigError as e:
            if mcap is not None:  # nothing ran: leave no MCAP file behind
                mcap.close()
                mcap = None
                args.mcap.unlink(missing_ok=True)
            return refuse(e)
        with loop:
            previous = None
            if hasattr(signal, "SIGUSR1"):
                previous = signal.signal(signal.SIGUSR1, lambda *_: loop.request_engage())
            if args.engage_stdin:
                threading.Thread(
                    target=_stdin_requests, args=(loop, sys.stdin), daemon=True
                ).start()
            try:
                res = loop.run(duration=args.duration)
            finally:
                if previous is not None:
                    signal.signal(signal.SIGUSR1, previous)
    finally:
        if mcap is not None:
            mcap.close()
    print(json.dumps(res._asdict()))
    if loop.on_cycle_errors:
        print(
            f"wbjax vehicle: --mcap: {loop.on_cycle_errors} cycles not written "
            f"({loop.on_cycle_error})",
            file=sys.stderr,
        )
    if not res.ok:
        print(f"wbjax vehicle: stopped commanding: {res.reason}", file=sys.stderr)
        return 3
    return 0
