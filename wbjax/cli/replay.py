"""``wbjax replay``: re-run the controller on a vehicle log (``wbjax.rt.loop.replay``; no JAX)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wbjax.cli import flags

NAME = "replay"
HELP = "re-run the controller on a vehicle log and check the commands"
DESCRIPTION = (
    "Re-run a fresh controller on the inputs logged by `wbjax vehicle --log` and compare its "
    "commands with the logged ones exactly. Writes DIR/replay.jsonl and DIR/replay_summary.json "
    "with --out. Exit status 0 when every command is reproduced, 1 otherwise."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "log",
        type=Path,
        metavar="LOG",
        help="a log of `wbjax vehicle --log` (required: no default)",
    )
    parser.add_argument(
        "--out",
        type=flags.out_dir,
        default=None,
        metavar="DIR",
        help="write replay.jsonl and replay_summary.json here (default: nothing written)",
    )


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from wbjax.rt.loop import replay

    try:
        res = replay(args.log, args.out)
    except (OSError, ValueError, KeyError) as e:
        print(f"wbjax replay: {args.log}: {e}", file=sys.stderr)
        return 2
    print(json.dumps({**res._asdict(), "identical": res.identical}))
    return 0 if res.identical else 1
