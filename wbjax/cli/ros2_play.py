"""``python -m wbjax.cli.ros2_play BAG --config node.toml --record OUT.jsonl``: play a bag's
sensor topics onto a ROS 2 domain and record the commands (``wbjax.rt.ros2.play``; the helper of
the two-process test of ``wbjax ros2-node``, not a registered sub-command).

(issue 18's ``main`` of ``wbjax/rt/ros2/play.py``, moved here by issue 19: argparse belongs to
``wbjax.cli``.)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    from wbjax.rt.ros2.play import __doc__ as doc
    from wbjax.rt.ros2.play import play

    p = argparse.ArgumentParser(prog="python -m wbjax.cli.ros2_play", description=doc)
    p.add_argument("bag", type=Path)
    p.add_argument("--config", type=Path, required=True, help="the node.toml of the node")
    p.add_argument("--record", type=Path, required=True, help="JSON Lines of what came back")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed (default 1)")
    p.add_argument("--wait", type=float, default=20.0, help="discovery timeout, s (default 20)")
    p.add_argument("--linger", type=float, default=1.0, help="listen after the end, s (default 1)")
    a = p.parse_args(argv)
    try:
        res = play(a.bag, a.config, a.record, speed=a.speed, wait_s=a.wait, linger_s=a.linger)
    except TimeoutError as e:
        print(f"play: {e}", file=sys.stderr)
        return 1
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
