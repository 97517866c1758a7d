"""``wbjax sil``: software-in-the-loop, the vehicle path against the JAX rollout (``wbjax.sil``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wbjax.cli import flags
from wbjax.cli import sensing as sensing_flags
from wbjax.methods import VEHICLE_METHODS

NAME = "sil"
COMPILES = True  # JAX: the compilation-cache flags (wbjax.cli.cache)
HELP = "software-in-the-loop: the vehicle loop on a CAN bus vs the JAX rollout, same noise"
DESCRIPTION = (
    "Play the paper's scenario K (or a scenario file's, K obstacles) as a simulator "
    "(true motion, sensor readings from the JAX "
    "rollout's own noise draws) against the real-time vehicle loop, which gets the readings as "
    "CAN frames and sends actuator frames back, in a separate process over udp_multicast on "
    "loopback (default) or in-process over the virtual interface; simulated time, so runs are "
    "deterministic. Compares each run's verdict and minimum distance with the JAX rollout of "
    "the same noise. Writes DIR/sil.csv (one row per run), DIR/sil_summary.json and, with "
    "--logs, one vehicle log per run. Exit status 0 when every run completed, 1 otherwise; a "
    "DIR holding files is refused unless --force."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario",
        type=int,
        default=None,
        choices=(1, 2, 3),
        metavar="K",
        help="the paper scenario, 1, 2 or 3 (this or --scenario-file is required: no default)",
    )
    parser.add_argument(
        "--scenario-file",
        action="append",
        default=[],
        metavar="FILE",
        help="instead of --scenario, the scenario of this TOML file (docs/scenarios.md): K "
        "obstacles, one track per object id on the vehicle, against the JAX K-obstacle "
        "rollout; a straight east-bound road and one barrier margin for every obstacle (the "
        "vehicle controller's); written to DIR/NAME/; repeatable; default: none",
    )
    parser.add_argument(
        "--runs", type=flags.positive_int, default=100, metavar="N", help="runs; default: 100"
    )
    parser.add_argument(
        "--seed",
        type=flags.seed,
        default=0,
        metavar="S",
        help=f"run r uses fold_in(PRNGKey(S), r), S {flags.SEED_HELP}; default: 0",
    )
    parser.add_argument(
        "--out",
        type=flags.out_dir,
        default=Path("out/sil"),
        metavar="DIR",
        help="output directory; default: out/sil",
    )
    parser.add_argument(
        "--method",
        default="WB-CVaR-CBF",
        choices=VEHICLE_METHODS,
        help="the filter; default: WB-CVaR-CBF",
    )
    parser.add_argument(
        "--eps",
        type=flags.open_unit,
        default=0.05,
        help="CVaR risk level in (0, 1); default: 0.05",
    )
    parser.add_argument(
        "--transport",
        choices=("process", "inprocess"),
        default="process",
        help="the vehicle loop in its own process over --interface (default), or in this "
        "process over python-can's virtual interface",
    )
    parser.add_argument(
        "--interface",
        default=None,
        help="python-can interface of --transport process (default udp_multicast)",
    )
    parser.add_argument(
        "--channel",
        default=None,
        help="its channel; default: for udp_multicast the group 239.74.163.2",
    )
    parser.add_argument(
        "--port",
        type=flags.port,
        default=None,
        help="udp_multicast port (default: a random one)",
    )
    parser.add_argument(
        "--logs",
        action="store_true",
        help="keep the vehicle loop's log of each run in DIR/logs; default: off",
    )
    parser.add_argument(
        "--mcap",
        type=flags.out_dir,
        default=None,
        metavar="DIR",
        help="also each run's cycles as ROS 2 messages in DIR/run_RRRR.mcap (commands on "
        "/wbjax/cmd; needs pip install 'wbjax[ros2]'); default: off",
    )
    parser.add_argument(
        "--jax-samples",
        action="store_true",
        help="give the vehicle the JAX run's CVaR sample normals (needs --transport "
        "inprocess); default: off",
    )
    parser.add_argument(
        "--steer-rate",
        type=flags.positive_float,
        default=None,
        metavar="R",
        help="the steering actuator's rate limit at the road wheels, rad/s, in both loops "
        "(the JAX rollout, the vehicle controller and the simulated plant); default: none",
    )
    parser.add_argument(
        "--force",
        action="store_true",
        help="replace whatever DIR holds (swapped out in one step when the run starts); "
        "default: off (a DIR holding files is refused)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar; default: off")
    sensing_flags.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import sys

    if (args.scenario is None) == (not args.scenario_file):
        print(
            "wbjax sil: error: give --scenario K or --scenario-file FILE (not both)",
            file=sys.stderr,
        )
        return 2
    if args.jax_samples and args.transport != "inprocess":
        print("wbjax sil: --jax-samples needs --transport inprocess", file=sys.stderr)
        return 2
    if args.mcap is not None:
        from wbjax.rt.ros2 import MissingExtra, require

        try:
            require("rosbags", "mcap")
        except MissingExtra as e:
            print(f"wbjax sil: --mcap: {e}", file=sys.stderr)
            return 2
    try:
        sensing = sensing_flags.spec(args)
    except sensing_flags.SensingFlagError as e:
        print(f"wbjax sil: error: {e}", file=sys.stderr)
        return 2
    from wbjax import sil
    from wbjax.config_types import ConfigError
    from wbjax.scenario_file import ScenarioFileError

    try:
        sil.load_scenario_files(args.scenario_file, sensing)
    except ScenarioFileError as e:
        print(f"wbjax sil: error: --scenario-file: {e}", file=sys.stderr)
        return 2
    try:
        return sil.run_and_report(
            scenario=args.scenario,
            runs=args.runs,
            seed=args.seed,
            method=args.method,
            eps=args.eps,
            out=args.out,
            transport=args.transport,
            interface=args.interface,
            channel=args.channel,
            port=args.port,
            logs=args.logs,
            jax_samples=args.jax_samples,
            steer_rate=args.steer_rate,
            mcap=args.mcap,
            progress=not args.no_progress,
            force=args.force,
            sensing=sensing,
            scenario_files=tuple(args.scenario_file),
        )
    except ConfigError as e:
        print(f"wbjax sil: error: --out: {e}", file=sys.stderr)
        return 2
