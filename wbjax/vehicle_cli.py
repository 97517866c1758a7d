"""``wbjax vehicle`` and ``wbjax replay``: the vehicle loop's command line (no JAX import).

Registered by ``wbjax.cli``; the functions only parse and call ``wbjax.rt.loop``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

__all__ = ["add_vehicle_arguments", "run_vehicle", "add_replay_arguments", "run_replay"]

VEHICLE_HELP = "run the real-time vehicle loop (numpy/OSQP) on a CAN bus"
VEHICLE_DESCRIPTION = (
    "Run the controller at a fixed rate on the python-can interface named in a vehicle.toml "
    "(see wbjax/rt/data/vehicle.toml), with a deadline monitor and a command watchdog, and log "
    "every cycle as JSON Lines. Exit status 0 on a normal stop, 2 on a bad config, 3 when a "
    "CAN send failed or the bus went off (commanding stopped). With a mapping that has "
    "[[actuator]] tables, SIGUSR1 (kill -USR1 PID) or a line 'engage [ACTUATOR]' on stdin "
    "(--engage-stdin) requests re-engagement after an operator override or a fault."
)
REPLAY_HELP = "re-run the controller on a vehicle log and check the commands"
REPLAY_DESCRIPTION = (
    "Re-run a fresh controller on the inputs logged by `wbjax vehicle --log` and compare its "
    "commands with the logged ones exactly. Writes DIR/replay.jsonl and DIR/replay_summary.json "
    "with --out. Exit status 0 when every command is reproduced, 1 otherwise."
)


def add_vehicle_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", required=True, type=Path, help="the vehicle.toml to run (required: no default)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: [loop] duration_s, else Ctrl-C)",
    )
    parser.add_argument(
        "--log",
        type=Path,
        default=None,
        metavar="PATH",
        help="JSON Lines log of every cycle (default: [loop] log)",
    )
    parser.add_argument(
        "--engage-stdin",
        action="store_true",
        help="read re-engage requests from stdin, one line 'engage' (all actuators) or "
        "'engage NAME' each (default: off; SIGUSR1 always requests all)",
    )


def _stdin_requests(loop, stream) -> None:
    """Forward 'engage [NAME]' lines of ``stream`` to ``loop.request_engage`` (a thread)."""
    for line in stream:
        words = line.split()
        if words and words[0] == "engage":
            loop.request_engage(words[1] if len(words) > 1 else None)
        elif words:
            print(f"wbjax vehicle: ignored stdin line {line.strip()!r}", file=sys.stderr)


def run_vehicle(args: argparse.Namespace) -> int:
    from wbjax.rt.loop import ConfigError, VehicleLoop, load_vehicle_config

    try:
        cfg = load_vehicle_config(args.config)
    except ConfigError as e:
        print(f"wbjax vehicle: {args.config}: {e}", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("wbjax vehicle: --duration must be > 0", file=sys.stderr)
        return 2
    with VehicleLoop(cfg, log_path=args.log) as loop:
        previous = None
        if hasattr(signal, "SIGUSR1"):
            previous = signal.signal(signal.SIGUSR1, lambda *_: loop.request_engage())
        if getattr(args, "engage_stdin", False):
            threading.Thread(target=_stdin_requests, args=(loop, sys.stdin), daemon=True).start()
        try:
            res = loop.run(duration=args.duration)
        finally:
            if previous is not None:
                signal.signal(signal.SIGUSR1, previous)
    print(json.dumps(res._asdict()))
    if not res.ok:
        print(f"wbjax vehicle: stopped commanding: {res.reason}", file=sys.stderr)
        return 3
    return 0


def add_replay_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "log",
        type=Path,
        metavar="LOG",
        help="a log of `wbjax vehicle --log` (required: no default)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="write replay.jsonl and replay_summary.json here (default: nothing written)",
    )


def run_replay(args: argparse.Namespace) -> int:
    from wbjax.rt.loop import replay

    try:
        res = replay(args.log, args.out)
    except (OSError, ValueError, KeyError) as e:
        print(f"wbjax replay: {args.log}: {e}", file=sys.stderr)
        return 2
    print(json.dumps({**res._asdict(), "identical": res.identical}))
    return 0 if res.identical else 1


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m wbjax.vehicle_cli vehicle|replay ...``), no JAX needed."""
    p = argparse.ArgumentParser(prog="wbjax")
    sub = p.add_subparsers(dest="cmd", required=True)
    add_vehicle_arguments(
        sub.add_parser("vehicle", help=VEHICLE_HELP, description=VEHICLE_DESCRIPTION)
    )
    add_replay_arguments(sub.add_parser("replay", help=REPLAY_HELP, description=REPLAY_DESCRIPTION))
    args = p.parse_args(argv)
    return run_vehicle(args) if args.cmd == "vehicle" else run_replay(args)


if __name__ == "__main__":
    sys.exit(main())
