"""The ``wbjax`` command line: a thin layer of sub-commands over the library.

Each sub-command is two functions registered under a name in :data:`COMMANDS`:

* ``add_arguments(parser)`` declares its flags (every help text ends with its default);
* ``run(args) -> int`` calls library functions with plain keywords and returns the exit status.

Flags are validated while parsing (``type=`` converters raising ``argparse.ArgumentTypeError``),
so a bad flag exits with status 2 and a message naming it, before any work starts. Adding a
sub-command is one call::

    register("sweep", _sweep_arguments, _run_sweep, help="...", description="...")

Heavy imports (JAX) happen inside ``run``, so ``wbjax --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

from wbjax import __version__

AddArguments = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]


class Command(NamedTuple):
    """A registered sub-command: its flags, its action and its help texts."""

    add_arguments: AddArguments
    run: Run
    help: str
    description: str


COMMANDS: dict[str, Command] = {}
"""Sub-commands by name, in registration order (the order ``wbjax --help`` lists them)."""


def register(
    name: str, add_arguments: AddArguments, run: Run, *, help: str, description: str
) -> None:
    """Registers the sub-command ``name`` (``help``: one line; ``description``: its --help)."""
    if name in COMMANDS:
        raise ValueError(f"sub-command {name!r} is already registered")
    COMMANDS[name] = Command(add_arguments, run, help, description)


# ----------------------------------------------------------------------------- flag converters


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def sensor_weights(text: str) -> tuple[float, float, float]:
    """Three comma-separated positive numbers summing to 1 within 1e-6 (lidar,camera,v2x)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(
            f"expected 3 comma-separated numbers L,C,V (lidar, camera, v2x), got {text!r}"
        )
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 3 comma-separated numbers L,C,V, got {text!r}"
        ) from None
    if not all(v > 0 and v < float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"weights must be positive and finite, got {text!r}")
    total = sum(values)
    if abs(total - 1.0) > 1e-6:
        raise argparse.ArgumentTypeError(
            f"weights must sum to 1 (within 1e-6), got {text!r} with sum {total:.9g}"
        )
    lidar, camera, v2x = values
    return lidar, camera, v2x


def out_dir(text: str) -> Path:
    """A directory path (created later if missing); an existing non-directory is refused."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory")
    return path


# ----------------------------------------------------------------------------- demo


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        type=int,
        choices=(1, 2, 3),
        default=3,
        help="the paper's sensor preset (see 'wbjax presets'); default: %(default)s",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="PRNG seed; step t uses split(key(seed), T)[t]; default: %(default)s",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=200,
        metavar="T",
        help="number of independent steps of readings (>= 1); default: %(default)s",
    )
    p.add_argument(
        "--weights",
        type=sensor_weights,
        default=(0.4, 0.4, 0.2),
        metavar="L,C,V",
        help="barycenter and covariance-intersection weights of lidar, camera, "
        "v2x: positive, summing to 1; default: 0.4,0.4,0.2 (the paper's)",
    )
    p.add_argument("--out", type=out_dir, default=Path("out/demo"), metavar="DIR",
                   help="output directory, created if missing; default: %(default)s")  # fmt: skip


def _format_table(table) -> str:
    return table.to_string(index=False, float_format=lambda x: f"{x:.3f}")


def _run_demo(args: argparse.Namespace) -> int:
    from wbjax import demo

    run = demo.simulate(
        scenario=args.scenario, seed=args.seed, steps=args.steps, weights=args.weights
    )
    table = demo.summarize(run)
    paths = demo.write_fusion_demo(run, table, args.out)
    w = ",".join(f"{x:g}" for x in args.weights)
    print(
        f"fusion demo: scenario {args.scenario}, seed {args.seed}, {args.steps} steps, "
        f"weights {w}, truth {tuple(run.obstacle_position.tolist())} m"
    )
    print(_format_table(table))
    for path in paths:
        print(f"wrote {path}")
    return 0


register(
    "demo",
    _demo_arguments,
    _run_demo,
    help="fuse the paper's sensor readings of a fixed obstacle and score each fusion",
    description=(
        "Fusion demo. For one scenario preset, a fixed true obstacle at (10, 2) m and the AV at "
        "the origin, draw T independent steps of lidar/camera/V2X readings, fuse each with the "
        "2-Wasserstein barycenter (the paper's method) and the baselines (mean, product, "
        "covariance intersection), and report per method: the bias and RMS of the fused mean "
        "against the truth, the empirical error std, the std the fused covariance claims, and "
        "the coverage of its 95% ellipse (truth inside it; chi2(2) quantile 5.991). Writes "
        "DIR/fusion_demo.csv, DIR/fusion_demo.json (figures, inputs, versions) and "
        "DIR/fusion_demo.png."
    ),
)


# ----------------------------------------------------------------------------- presets


def _presets_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true",
                   help="print JSON records instead of a table; default: off")  # fmt: skip


def _run_presets(args: argparse.Namespace) -> int:
    from wbjax import demo

    table = demo.preset_table()
    if args.json:
        print(json.dumps(table.to_dict("records"), indent=2))
    else:
        print(table.to_string(index=False, float_format=lambda x: f"{x:g}"))
    return 0


register(
    "presets",
    _presets_arguments,
    _run_presets,
    help="print the paper's three sensor presets (biases and stds)",
    description=(
        "Print the paper's three scenario presets: per sensor (GPS, lidar, camera, V2X) the "
        "bias and the per-axis standard deviation, in metres. Readings are "
        "N(truth + bias, diag(std^2))."
    ),
)


# ----------------------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-parser per registered command."""
    parser = argparse.ArgumentParser(
        prog="wbjax",
        description=(
            "Risk-aware safe control of autonomous vehicles with Wasserstein-barycenter sensor "
            "fusion. Each sub-command writes machine-readable results into --out DIR."
        ),
    )
    parser.add_argument("--version", action="version", version=f"wbjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, cmd in COMMANDS.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.description)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs ``wbjax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    Bad flags raise ``SystemExit(2)`` from argparse with a message on stderr.
    """
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args))
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
