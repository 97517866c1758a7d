"""``wbjax demo``: the fusion demo (``wbjax.demo``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wbjax.cli import flags

NAME = "demo"
COMPILES = True  # JAX: the compilation-cache flags (wbjax.cli.cache)
HELP = "fuse the paper's sensor readings of a fixed obstacle and score each fusion"
DESCRIPTION = (
    "Fusion demo. For one scenario preset, a fixed true obstacle at (10, 2) m and the AV at "
    "the origin, draw T independent steps of lidar/camera/V2X readings, fuse each with the "
    "2-Wasserstein barycenter (the paper's method) and the baselines (mean, product, "
    "covariance intersection), and report per method: the bias and RMS of the fused mean "
    "against the truth, the empirical error std, the std the fused covariance claims, and "
    "the coverage of its 95% ellipse (truth inside it; chi2(2) quantile 5.991). Writes "
    "DIR/fusion_demo.csv, DIR/fusion_demo.json (figures, inputs, versions) and "
    "DIR/fusion_demo.png (a DIR holding files is refused unless --force)."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        type=int,
        choices=(1, 2, 3),
        default=3,
        help="the paper's sensor preset (see 'wbjax presets'); default: %(default)s",
    )
    p.add_argument(
        "--seed",
        type=flags.seed,
        default=0,
        help=f"PRNG seed, {flags.SEED_HELP}; step t uses split(key(seed), T)[t]; "
        "default: %(default)s",
    )
    p.add_argument(
        "--steps",
        type=flags.positive_int,
        default=200,
        metavar="T",
        help="number of independent steps of readings (>= 1); default: %(default)s",
    )
    p.add_argument(
        "--weights",
        type=flags.sensor_weights,
        default=(0.4, 0.4, 0.2),
        metavar="L,C,V",
        help="barycenter and covariance-intersection weights of lidar, camera, "
        "v2x: positive, summing to 1; default: 0.4,0.4,0.2 (the paper's)",
    )
    p.add_argument("--out", type=flags.out_dir, default=Path("out/demo"), metavar="DIR",
                   help="output directory, created if missing; default: %(default)s")  # fmt: skip
    p.add_argument(
        "--force",
        action="store_true",
        help="replace whatever DIR holds; default: off (a DIR holding files is refused)",
    )


def run(args: argparse.Namespace) -> int:
    import sys

    from wbjax import demo
    from wbjax.config_types import ConfigError
    from wbjax.figures.fusion_demo import plot_fusion_demo

    try:
        demo.check_out(args.out, force=args.force)
    except ConfigError as e:
        print(f"wbjax demo: error: --out: {e}", file=sys.stderr)
        return 2
    run = demo.draw_and_fuse(
        scenario=args.scenario, seed=args.seed, steps=args.steps, weights=args.weights
    )
    table = demo.summarize(run)
    paths = demo.write_fusion_demo(run, table, args.out, draw=plot_fusion_demo, force=args.force)
    w = ",".join(f"{x:g}" for x in args.weights)
    print(
        f"fusion demo: scenario {args.scenario}, seed {args.seed}, {args.steps} steps, "
        f"weights {w}, truth {tuple(run.obstacle_position.tolist())} m"
    )
    print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    for path in paths:
        print(f"wrote {path}")
    return 0
