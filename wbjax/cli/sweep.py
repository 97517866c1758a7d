"""``wbjax sweep``: grids of closed-loop cells from a TOML file (``wbjax.sweep``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wbjax.cli import flags

NAME = "sweep"
COMPILES = True  # JAX: the compilation-cache flags (wbjax.cli.cache)
HELP = "sweep eps, sensor weights, noise, ... over a grid of cells (one process or Dask)"
DESCRIPTION = (
    "Run a sweep described by a TOML file (sweeps/README.md): scenarios x methods x the "
    "Cartesian product of the [grid] axes (eps, weights, sigma_gps, sigma_lidar, sigma_camera, "
    "sigma_v2x, mu_v2x, samples, vru_speed, detect_range, cbf_gains, v2x_dropout), RUNS runs per "
    "cell, every cell on the same noise draws (common random numbers). Writes DIR/results.parquet "
    "(one row per cell: the cell's parameters and wbjax reproduce's summary columns, rewritten as "
    "each cell finishes), DIR/cells/ (one file per finished cell), DIR/sweep.json, "
    "DIR/timings.json and the figures (SR and MDP against each swept axis with interval bands, SR "
    "over the weight simplex). The closed loop compiles once per distinct samples value. "
    "--resume skips the cells already written; --local-cluster N or --scheduler ADDRESS runs the "
    "cells as Dask tasks, with results equal to one process's."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", type=Path, metavar="CONFIG.toml",
                   help="the sweep file (see sweeps/README.md); no default, required")  # fmt: skip
    p.add_argument(
        "--out",
        type=flags.out_dir,
        default=None,
        metavar="DIR",
        help="output directory, created if missing; default: out/sweep/<CONFIG's stem>",
    )
    again = p.add_mutually_exclusive_group()
    again.add_argument(
        "--resume",
        action="store_true",
        help="continue the sweep in DIR (same config), skipping the cells already written; "
        "default: off (a DIR holding a sweep is refused)",
    )
    again.add_argument(
        "--force",
        action="store_true",
        help="replace whatever DIR holds (swapped out in one step when the sweep starts); "
        "default: off",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler",
        type=flags.address,
        default=None,
        metavar="ADDRESS",
        help="run the cells on the Dask scheduler at ADDRESS (e.g. tcp://host:8786; its workers "
        "need wbjax installed); default: none (this process)",
    )
    where.add_argument(
        "--local-cluster",
        type=flags.positive_int,
        default=None,
        metavar="N",
        help="start a local Dask cluster of N single-threaded worker processes and run the "
        "cells on it; default: none (this process)",
    )
    p.add_argument(
        "--runs",
        type=flags.positive_int,
        default=None,
        metavar="N",
        help="runs per cell, overriding the file's [sweep] runs; default: the file's",
    )
    p.add_argument(
        "--fast-mpc",
        action="store_true",
        help=flags.FAST_MPC_HELP + "; on whatever the file says; default: the file's "
        "[sweep] fast_mpc (off when absent)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the figures; default: off")
    p.add_argument("--no-progress", action="store_true", help="no progress bar; default: off")


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import sys

    from wbjax.config_types import ConfigError
    from wbjax.sweep_config import check_out, load_config

    out = args.out if args.out is not None else Path("out/sweep") / args.config.stem
    try:  # (no JAX yet: a bad file or directory costs nothing)
        spec = load_config(args.config)
        if args.runs is not None:
            spec = dataclasses.replace(spec, runs=args.runs)
        if args.fast_mpc:  # on whatever the file says (as --runs overrides its runs)
            spec = dataclasses.replace(spec, fast_mpc=True)
        check_out(spec, out, resume=args.resume, force=args.force)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from wbjax import sweep

    try:
        sweep.run_and_report(
            spec,
            out,
            source=args.config,
            resume=args.resume,
            force=args.force,
            scheduler=args.scheduler,
            local_cluster=args.local_cluster,
            plots=not args.no_plots,
            progress=not args.no_progress,
        )
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
