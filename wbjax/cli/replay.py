"""``wbjax replay``: re-run the controller on a vehicle log (``wbjax.rt.loop.replay``; no JAX)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wbjax.cli import flags

NAME = "replay"
HELP = "re-run the controller on a vehicle log and check the commands"
DESCRIPTION = (
    "Re-run a fresh controller on the inputs logged by `wbjax vehicle --log` and compare its "
    "commands with the logged ones exactly; prints how many cycles it replayed and compared. "
    "Writes DIR/replay.jsonl and DIR/replay_summary.json with --out. Exit status 0 when every "
    "command is reproduced, 1 when one is not, 2 when the log is not a complete vehicle log "
    "(cut off before its footer, or with no command to compare)."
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
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace whatever DIR holds; default: off (a DIR holding files is refused)",
    )
    parser.add_argument(
        "--allow-incomplete",
        action="store_true",
        help="replay a log cut off before its footer line (a crashed run); default: refused",
    )


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from wbjax.rt.loop import replay

    try:
        res = replay(args.log, args.out, allow_incomplete=args.allow_incomplete, force=args.force)
    except (OSError, ValueError, KeyError) as e:
        print(f"wbjax replay: error: {e}", file=sys.stderr)  # (each message names the file)
        return 2
    print(json.dumps({**res._asdict(), "identical": res.identical}))
    return 0 if res.identical else 1
