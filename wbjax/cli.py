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


# ----------------------------------------------------------------------------- reproduce


def scenario_list(text: str) -> tuple[int, ...]:
    """Comma-separated paper scenarios, a non-empty subset of 1,2,3 (e.g. ``1,3``)."""
    try:
        values = tuple(int(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected e.g. 1,2,3, got {text!r}") from None
    bad = [v for v in values if v not in (1, 2, 3)]
    if bad or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(f"scenarios are 1, 2, 3 without repeats, got {text!r}")
    return values


def method_list(text: str) -> tuple[str, ...]:
    """Comma-separated method names (``none,CBF,WB-CBF,WB-CVaR-CBF``)."""
    from wbjax.rollout import METHODS  # light: no compilation

    values = tuple(p.strip() for p in text.split(","))
    bad = [v for v in values if v not in METHODS]
    if bad or not values:
        raise argparse.ArgumentTypeError(f"unknown methods {bad}; choose from {list(METHODS)}")
    return values


def positive_float(text: str) -> float:
    """A number > 0 (``inf`` allowed)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _reproduce_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--runs",
        type=positive_int,
        default=1000,
        metavar="N",
        help="runs per (scenario, method) cell; default: %(default)s",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="study seed; run r's key is fold_in(PRNGKey(seed), r), the same for "
        "every method (common random numbers); default: %(default)s",
    )
    p.add_argument(
        "--scenarios",
        type=scenario_list,
        default=(1, 2, 3),
        metavar="K,..",
        help="paper scenarios to run; default: 1,2,3",
    )
    p.add_argument(
        "--methods",
        type=method_list,
        default=("none", "CBF", "WB-CBF", "WB-CVaR-CBF"),
        metavar="M,..",
        help="methods; default: none,CBF,WB-CBF,WB-CVaR-CBF",
    )
    p.add_argument(
        "--detect-range",
        type=positive_float,
        default=float("inf"),
        metavar="M",
        help="late detection: the sensors see the obstacle only within M metres of "
        "the AV; default: inf (always, the paper's setting)",
    )
    p.add_argument(
        "--nominal-fallback",
        action="store_true",
        help="when the filter is infeasible apply u_nom instead of the "
        "least-violation action (the naive fallback); default: off",
    )
    p.add_argument(
        "--chunk-size",
        type=positive_int,
        default=2048,
        metavar="B",
        help="runs per compiled batch (bounds memory); default: %(default)s",
    )
    p.add_argument(
        "--trajectories",
        type=int,
        default=8,
        metavar="R",
        help="runs drawn per scenario in the trajectory figures (0: no figures); "
        "default: %(default)s",
    )
    p.add_argument(
        "--out",
        type=out_dir,
        default=Path("out/reproduce"),
        metavar="DIR",
        help="output directory, created if missing; default: %(default)s",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar; default: off")
    # fmt: skip


def _run_reproduce(args: argparse.Namespace) -> int:
    import time

    from tqdm import tqdm

    from wbjax import metrics, study

    if args.trajectories < 0:
        print("error: --trajectories must be >= 0", file=sys.stderr)
        return 2
    spec = study.StudySpec(
        runs=args.runs,
        seed=args.seed,
        scenarios=args.scenarios,
        methods=args.methods,
        detect_range=args.detect_range,
        nominal_fallback=args.nominal_fallback,
        chunk_size=args.chunk_size,
        trajectories=args.trajectories,
    )
    total = len(spec.scenarios) * len(spec.methods) * spec.runs
    print(
        f"reproduce: scenarios {list(spec.scenarios)} x methods {list(spec.methods)}, "
        f"{spec.runs} runs per cell, seed {spec.seed}, detect_range {spec.detect_range} m; "
        "the first batch includes compiling the closed loop once (~20 s)",
        flush=True,
    )
    t0 = time.perf_counter()
    with tqdm(total=total, unit="run", disable=args.no_progress, smoothing=0.1) as bar:
        summary = study.reproduce(spec, args.out, progress=bar.update)
    wall = time.perf_counter() - t0
    table = metrics.paper_frame(summary)
    print(
        f"\nours ({spec.runs} runs per cell, 95% Wilson interval) beside the paper's "
        f"(100 runs per scenario); {wall:.1f} s wall"
    )
    print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    for name in ("summary.csv", "runs.parquet", "study.json"):
        print(f"wrote {args.out / name}")
    for k in spec.scenarios if spec.trajectories else ():
        print(f"wrote {args.out / f'trajectories_scenario{k}.png'}")
    return 0


register(
    "reproduce",
    _reproduce_arguments,
    _run_reproduce,
    help="the paper's Monte Carlo study: 3 scenarios x (none, CBF, WB-CBF, WB-CVaR-CBF)",
    description=(
        "Run the paper's closed-loop Monte Carlo study with N runs per cell: MPC nominal "
        "control, the three safety filters and the MPC alone, on the three sensing scenarios, "
        "all methods on the same noise draws. Writes DIR/summary.csv (one row per cell: "
        "scenario, method, runs, success_rate, sr_ci_low, sr_ci_high (95% Wilson), mdp_m, "
        "mdp_std_m, infeasible_steps, ...), DIR/runs.parquet (per-run figures), DIR/cells/ "
        "(each cell as it finishes), DIR/study.json and DIR/trajectories_scenario{K}.png, and "
        "prints our table beside the paper's."
    ),
)


# ------------------------------------------------------------------ crossval, sil, sweep, tune


def _lazy(module: str, function: str) -> Callable:
    """``wbjax.<module>.<function>``, imported when called (keeps ``wbjax --help`` fast)."""

    def call(args):
        import importlib

        return getattr(importlib.import_module(f"wbjax.{module}"), function)(args)

    return call


def _texts(module: str) -> tuple[str, str]:
    import importlib

    m = importlib.import_module(f"wbjax.{module}")  # these modules import JAX only inside run()
    return m.HELP, m.DESCRIPTION


for _name in ("crossval", "sil", "sweep", "tune"):
    _help, _description = _texts(_name)
    register(
        _name, _lazy(_name, "add_arguments"), _lazy(_name, "run"),
        help=_help, description=_description,
    )  # fmt: skip


# ----------------------------------------------------------------------------- scenario files

_SH, _SD = _texts("scenario_cli")
register(
    "scenario", _lazy("scenario_cli", "add_arguments"), _lazy("scenario_cli", "run"),
    help=_SH, description=_SD,
)  # fmt: skip


# ----------------------------------------------------------------------------- vehicle path


def _vehicle_arguments(p: argparse.ArgumentParser) -> None:
    from wbjax import vehicle_cli

    vehicle_cli.add_vehicle_arguments(p)


def _run_vehicle(args: argparse.Namespace) -> int:
    from wbjax import vehicle_cli

    return vehicle_cli.run_vehicle(args)


def _replay_arguments(p: argparse.ArgumentParser) -> None:
    from wbjax import vehicle_cli

    vehicle_cli.add_replay_arguments(p)


def _run_replay(args: argparse.Namespace) -> int:
    from wbjax import vehicle_cli

    return vehicle_cli.run_replay(args)


def _vehicle_texts() -> tuple[str, str, str, str]:
    from wbjax import vehicle_cli as v

    return v.VEHICLE_HELP, v.VEHICLE_DESCRIPTION, v.REPLAY_HELP, v.REPLAY_DESCRIPTION


_VH, _VD, _RH, _RD = _vehicle_texts()
register("vehicle", _vehicle_arguments, _run_vehicle, help=_VH, description=_VD)
register("replay", _replay_arguments, _run_replay, help=_RH, description=_RD)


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
