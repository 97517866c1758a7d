"""``wbjax bag run|export``: the vehicle controller over a rosbag2, or a log exported as one
(``wbjax.rt.ros2``; no JAX import). Needs the ``ros2`` extra (``pip install 'wbjax[ros2]'``);
without it the command exits 2 saying so.
"""

# (issue 18's wbjax/ros2_cli.py, split into this module and wbjax/cli/ros2_node.py by issue 19)

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from wbjax.cli import flags

NAME = "bag"
HELP = "run the vehicle controller over a rosbag2 (MCAP or sqlite3), or export a log as one"
DESCRIPTION = (
    "`wbjax bag run BAG --topics TOPICS.toml --out OUT.mcap`: run the vehicle controller over a "
    "recorded rosbag2 (NavSatFix or PoseWithCovarianceStamped GNSS, Odometry, "
    "PoseWithCovarianceStamped or Detection3DArray detections, mapped by a topic TOML; header "
    "stamps) and write its commands (ackermann_msgs/msg/AckermannDriveStamped) and diagnostics "
    "as an MCAP file. `wbjax bag export LOG --out DIR`: the inputs of a `wbjax vehicle --log` / "
    "`wbjax sil --logs` log as a rosbag2 of standard messages, with the topic TOML that reads "
    "it back. Needs the ros2 extra (pip install 'wbjax[ros2]'). Exit status 0 on success, 2 on "
    "bad input (the message names the file, key or topic)."
)


def _fail(cmd: str, msg: str) -> int:
    print(f"wbjax {cmd}: {msg}", file=sys.stderr)
    return 2


def _origin(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3):
        raise argparse.ArgumentTypeError(f"expected LAT,LON[,ALT] in degrees and m, got {text!r}")
    if not (-90 <= vals[0] <= 90 and -180 <= vals[1] <= 180):
        raise argparse.ArgumentTypeError(f"latitude/longitude out of range: {text!r}")
    return (vals[0], vals[1], vals[2] if len(vals) == 3 else 0.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(
        dest="bag_command",
        metavar="run|export",
        required=True,
        help="run: the controller over a bag; export: a log as a bag (required: no default)",
    )
    r = sub.add_parser(
        "run",
        help="the controller over a rosbag2; commands and diagnostics to an MCAP file",
        description=DESCRIPTION,
    )
    r.add_argument(
        "bag",
        type=Path,
        metavar="BAG",
        help="rosbag2 directory, .mcap or .db3 (required: no default)",
    )
    r.add_argument(
        "--topics",
        type=Path,
        required=True,
        metavar="TOML",
        help="the topic mapping (see wbjax/rt/ros2/data/topics.toml; required: no default)",
    )
    r.add_argument(
        "--out",
        type=flags.out_file,
        required=True,
        metavar="OUT.mcap",
        help="the output MCAP file (required: no default)",
    )
    r.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="vehicle.toml",
        help="the controller's settings ([controller], [loop] rate_hz) "
        "(default: the shipped wbjax/rt/data/vehicle.toml)",
    )
    r.add_argument(
        "--log",
        type=flags.out_file,
        default=None,
        metavar="PATH",
        help="also a JSON Lines log of every tick, `wbjax replay`-able (default: none)",
    )
    r.add_argument(
        "--no-progress", action="store_true", help="no progress bar on stderr (default: shown)"
    )
    e = sub.add_parser(
        "export",
        help="a vehicle / SIL log's inputs as a rosbag2 of standard messages",
        description=DESCRIPTION,
    )
    e.add_argument(
        "log",
        type=Path,
        metavar="LOG",
        help="a wbjax vehicle / sil log, .jsonl (required: no default)",
    )
    e.add_argument(
        "--out",
        type=flags.out_dir,
        required=True,
        metavar="DIR",
        help="the rosbag2 directory to create (required: no default; must not exist)",
    )
    e.add_argument(
        "--storage",
        choices=("mcap", "sqlite3"),
        default="mcap",
        help="rosbag2 storage (default: mcap)",
    )
    e.add_argument(
        "--gnss",
        choices=("pose", "navsatfix"),
        default="pose",
        help="the fix as PoseWithCovarianceStamped on /gnss/pose (default), or NavSatFix on "
        "/gnss/fix around --origin",
    )
    e.add_argument(
        "--origin",
        type=_origin,
        default=None,
        metavar="LAT,LON[,ALT]",
        help="ENU origin of --gnss navsatfix, degrees and m (default: none; needed there)",
    )
    e.add_argument(
        "--start-ns",
        type=flags.nonnegative_int,
        default=0,
        metavar="NS",
        help="stamp of the log's time 0, ns (default: 0)",
    )
    e.add_argument(
        "--topics-out",
        type=flags.out_file,
        default=None,
        metavar="TOML",
        help="write the topic mapping of the bag here (default: DIR.topics.toml)",
    )


def _run_bag_run(args: argparse.Namespace) -> int:
    from wbjax.rt.loop import DEFAULT_VEHICLE_TOML, ConfigError, load_vehicle_config
    from wbjax.rt.ros2.bag import BagError
    from wbjax.rt.ros2.bag import run_bag as run
    from wbjax.rt.ros2.topics import TopicConfigError, load_topic_map

    cfg_path = args.config or DEFAULT_VEHICLE_TOML
    try:
        cfg = load_vehicle_config(cfg_path)
    except ConfigError as e:
        return _fail("bag run", f"--config {cfg_path}: {e}")
    try:
        tmap = load_topic_map(args.topics)
    except TopicConfigError as e:
        return _fail("bag run", f"--topics {args.topics}: {e}")
    if args.out.suffix != ".mcap":
        return _fail("bag run", f"--out {args.out}: expected a .mcap file name")
    bar = None
    if not args.no_progress:
        try:
            from tqdm import tqdm

            bar = tqdm(desc="bag run", unit="tick", file=sys.stderr)
        except ImportError:  # (tqdm comes with wbjax; a bare vehicle install may lack it)
            bar = None

    def progress(k: int, n: int) -> None:
        if bar is not None:
            bar.total = n
            bar.update(k - bar.n)

    try:
        res = run(
            args.bag,
            tmap,
            cfg.controller,
            args.out,
            rate_hz=cfg.loop.rate_hz,
            log=args.log,
            progress=progress,
        )
    except BagError as e:
        return _fail("bag run", str(e))
    finally:
        if bar is not None:
            bar.close()
    print(json.dumps(res._asdict()))
    return 0


def _run_bag_export(args: argparse.Namespace) -> int:
    from wbjax.rt.ros2.bag import export_log
    from wbjax.rt.ros2.geo import LocalFrame

    if args.out.exists():
        return _fail("bag export", f"--out {args.out}: already exists")
    if args.gnss == "navsatfix" and args.origin is None:
        return _fail("bag export", "--gnss navsatfix needs --origin LAT,LON[,ALT]")
    origin = None if args.origin is None else LocalFrame(*args.origin)
    topics_out = args.topics_out or args.out.with_name(args.out.name + ".topics.toml")
    try:
        res = export_log(
            args.log,
            args.out,
            storage=args.storage,
            gnss=args.gnss,
            origin=origin,
            start_ns=args.start_ns,
            topics_toml=topics_out,
        )
    except (OSError, ValueError, KeyError) as e:
        return _fail("bag export", f"{args.log}: {e}")
    print(json.dumps({**res._asdict(), "topics": str(topics_out)}))
    return 0


def run(args: argparse.Namespace) -> int:
    """``wbjax bag run|export``; returns the exit status."""
    from wbjax.rt.ros2 import MissingExtra, require

    try:
        require("rosbags", "mcap")
    except MissingExtra as e:
        return _fail("bag", str(e))
    return _run_bag_run(args) if args.bag_command == "run" else _run_bag_export(args)
