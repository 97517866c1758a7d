"""``wbjax tune``: gradient tuning of sensor weights, eps and barrier gains (``wbjax.tune``)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from wbjax import config_types as ct
from wbjax.cli import flags
from wbjax.cli import sensing as sensing_flags

NAME = "tune"
COMPILES = True  # JAX: the compilation-cache flags (wbjax.cli.cache)
HELP = "tune the sensor weights (and eps, the barrier gains) by gradient descent through the loop"
DESCRIPTION = (
    "Gradient-based tuning through the differentiable closed loop. Minimises a smooth surrogate "
    "objective (soft penalties on true distances below the 2.8 m clearance and below the 5.8 m "
    "barrier margin, plus lateral and speed tracking and input terms, so that braking to a stop "
    "is not optimal) over the sensor weights (softmax on the simplex) and optionally eps "
    "(sigmoid into (0.01, 0.5)) and the class-K gains (softplus), with optax (Adam by default). "
    "Each step draws R fresh training runs shared by the value and the forward-mode gradient "
    "(common random numbers); held-out runs 0..H-1 of the seed, disjoint from every training "
    "run, are evaluated before, after, and with the paper's hand-set weights. Writes "
    "DIR/tune.json (keys initial, final, objective (one value per step), history, held_out "
    "with before, after and paper, each with success_rate, sr_ci_low, sr_ci_high, mdp_m; "
    "rewritten after every step) and DIR/tune.png, and prints progress as it runs. A DIR "
    "holding a tuning is refused unless --resume (the same flags: it continues from the last "
    "finished step) or --force."
)

# The library's constants and TuneSpec defaults, repeated so that parsing imports no JAX
# (tests/test_cli_edges.py keeps them equal to wbjax.tune's).
EPS_RANGE = (0.01, 0.5)
GROUPS = ("weights", "eps", "gains")
OPTIMIZERS = ("adam", "sgd")
TUNE_METHODS = ("WB-CVaR-CBF", "WB-CBF", "WB-CVaR-CBF-lc")
TRAIN_OFFSET = 1_000_000
DEFAULTS = dict(
    scenario=3,
    method="WB-CVaR-CBF",
    init=(0.4, 0.4, 0.2),
    eps=0.05,
    gains=(1.0, 1.0),
    tune=("weights",),
    steps=30,
    runs_per_step=32,
    held_out=1000,
    learning_rate=0.1,
    optimizer="adam",
    seed=0,
    n_steps=120,
    detect_range=math.inf,
    dtype="float32",
    chunk_size=500,
    scenario_file=None,
    fast_mpc=False,
)


def _gain_pair(text: str) -> tuple[float, float]:
    """Two comma-separated positive finite numbers (alpha1,alpha2)."""
    try:
        values = ct.numbers(text, 2, "alpha1,alpha2")
    except ct.ConfigError:
        values = ()
    if len(values) != 2 or not all(v > 0 for v in values):
        raise ct.ConfigError(
            f"expected 2 comma-separated positive numbers (alpha1,alpha2), got {text!r}"
        )
    a1, a2 = values
    return a1, a2


def _group_list(text: str) -> tuple[str, ...]:
    """Comma-separated groups out of weights,eps,gains, each at most once."""
    values = tuple(p.strip() for p in text.split(","))
    bad = [v for v in values if v not in GROUPS]
    if bad or len(set(values)) != len(values):
        raise ct.ConfigError(
            f"--tune takes some of {','.join(GROUPS)} once each, got {text!r}"
            + (f" (unknown: {', '.join(bad)})" if bad else "")
        )
    return values


def _risk_level(text: str) -> float:
    """A number inside EPS_RANGE."""
    lo, hi = EPS_RANGE
    try:
        value = ct.number(text)
    except ct.ConfigError:
        raise ct.ConfigError(f"expected a number in ({lo}, {hi}), got {text!r}") from None
    if not lo < value < hi:
        raise ct.ConfigError(f"must lie in ({lo}, {hi}), got {text!r}")
    return value


def _held_out(text: str) -> int:
    """Held-out runs: 1 .. TRAIN_OFFSET (disjoint from the training runs' keys)."""
    value = ct.positive_int(text)
    if value > TRAIN_OFFSET:
        raise ct.ConfigError(
            f"must be <= {TRAIN_OFFSET:,} (held-out runs 0..H-1 may not reach the training "
            f"runs, which start at {TRAIN_OFFSET:,}), got {value}"
        )
    return value


gain_pair = flags.flag(_gain_pair, "gain_pair")
group_list = flags.flag(_group_list, "group_list")
risk_level = flags.flag(_risk_level, "risk_level")
held_out = flags.flag(_held_out, "held_out")


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = DEFAULTS
    p.add_argument(
        "--scenario",
        type=int,
        choices=(1, 2, 3),
        default=d["scenario"],
        metavar="K",
        help="the paper's scenario 1, 2 or 3; default: %(default)s",
    )
    p.add_argument(
        "--scenario-file",
        default=d["scenario_file"],
        metavar="FILE",
        help="tune on the scenario of this TOML file instead (docs/scenarios.md): its road, K "
        "obstacles (the distance terms summed over them), sensing and dt; its run cut to "
        "--horizon steps; --detect-range replaces the file's when given; default: none",
    )
    p.add_argument(
        "--method",
        choices=TUNE_METHODS,
        default=d["method"],
        help="the filter whose knobs are tuned; default: %(default)s",
    )
    p.add_argument(
        "--init",
        type=flags.normalized_weights,
        default=d["init"],
        metavar="L,C,V",
        help="starting sensor weights (lidar, camera, v2x), positive, normalised to "
        "sum 1; default: 0.4,0.4,0.2 (the paper's)",
    )
    p.add_argument(
        "--eps",
        type=risk_level,
        default=d["eps"],
        metavar="E",
        help=f"starting CVaR risk level in {EPS_RANGE}; default: %(default)s",
    )
    p.add_argument(
        "--gains",
        type=gain_pair,
        default=d["gains"],
        metavar="A1,A2",
        help="starting class-K gains alpha1,alpha2 (1/s); default: 1,1",
    )
    p.add_argument(
        "--tune",
        type=group_list,
        default=d["tune"],
        metavar="G,..",
        help="what moves: some of weights,eps,gains; default: weights",
    )
    p.add_argument(
        "--steps",
        type=flags.positive_int,
        default=d["steps"],
        metavar="S",
        help="optimiser steps (>= 1); default: %(default)s",
    )
    p.add_argument(
        "--runs-per-step",
        type=flags.positive_int,
        default=d["runs_per_step"],
        metavar="R",
        help="fresh training runs per step (>= 1); default: %(default)s",
    )
    p.add_argument(
        "--held-out",
        type=held_out,
        default=d["held_out"],
        metavar="H",
        help=f"held-out runs 0..H-1 for before/after/paper (1 <= H <= {TRAIN_OFFSET:,}); "
        "default: %(default)s",
    )
    p.add_argument(
        "--lr",
        type=flags.positive_float,
        default=d["learning_rate"],
        metavar="LR",
        help="learning rate in the raw coordinates (> 0, finite); default: %(default)s",
    )
    p.add_argument(
        "--optimizer",
        choices=OPTIMIZERS,
        default=d["optimizer"],
        help="optax optimiser; default: %(default)s",
    )
    p.add_argument(
        "--seed",
        type=flags.seed,
        default=d["seed"],
        help=f"key seed of training and held-out runs, {flags.SEED_HELP}; default: %(default)s",
    )
    p.add_argument(
        "--horizon",
        type=flags.positive_int,
        default=d["n_steps"],
        metavar="T",
        help="control steps per run (0.05 s each; a scenario file's run: its steps, at most "
        "T); default: %(default)s",
    )
    p.add_argument(
        "--detect-range",
        type=flags.positive_or_inf,
        default=d["detect_range"],
        metavar="M",
        help="late detection: the obstacle is seen only within M metres; "
        "default: inf (the paper's setting)",
    )
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default=d["dtype"],
        help="floating-point type (float64 runs in a JAX x64 scope); default: %(default)s",
    )
    p.add_argument(
        "--chunk-size",
        type=flags.positive_int,
        default=d["chunk_size"],
        metavar="B",
        help="held-out runs per compiled call; default: %(default)s",
    )
    p.add_argument(
        "--fast-mpc",
        action="store_true",
        default=d["fast_mpc"],
        help=flags.FAST_MPC_HELP + "; default: off",
    )
    p.add_argument("--out", type=flags.out_dir, default=Path("out/tune"), metavar="DIR",
                   help="output directory, created if missing; default: %(default)s")  # fmt: skip
    sensing_flags.add_arguments(p)
    again = p.add_mutually_exclusive_group()
    again.add_argument(
        "--resume",
        action="store_true",
        help="continue the tuning in DIR (the same flags) from its last finished step; "
        "default: off (a DIR holding a tuning is refused)",
    )
    again.add_argument(
        "--force",
        action="store_true",
        help="replace whatever DIR holds (swapped out in one step when tuning starts); "
        "default: off",
    )


def run(args: argparse.Namespace) -> int:
    import sys

    try:
        sensing = sensing_flags.spec(args, n_steps=args.horizon)
    except sensing_flags.SensingFlagError as e:
        print(f"wbjax tune: error: {e}", file=sys.stderr)
        return 2
    from wbjax import tune
    from wbjax.config_types import ConfigError
    from wbjax.scenario_file import ScenarioFileError

    try:
        spec = _spec(tune, args, sensing)
    except ScenarioFileError as e:
        print(f"wbjax tune: error: --scenario-file: {e}", file=sys.stderr)
        return 2
    try:
        tune.check_out(spec, args.out, resume=args.resume, force=args.force)
    except ConfigError as e:
        print(f"wbjax tune: error: --out: {e}", file=sys.stderr)
        return 2
    print(f"tune: {sensing.describe()}{'; the cheaper MPC (--fast-mpc)' if spec.fast_mpc else ''}")
    tune.run_and_report(spec, args.out, argv=sys.argv, resume=args.resume, force=args.force)
    return 0


def _spec(tune, args: argparse.Namespace, sensing):
    return tune.TuneSpec(
        scenario=args.scenario,
        method=args.method,
        init=args.init,
        eps=args.eps,
        gains=args.gains,
        tune=args.tune,
        steps=args.steps,
        runs_per_step=args.runs_per_step,
        held_out=args.held_out,
        learning_rate=args.lr,
        optimizer=args.optimizer,
        seed=args.seed,
        n_steps=args.horizon,
        detect_range=args.detect_range,
        dtype=args.dtype,
        chunk_size=args.chunk_size,
        sensing=sensing,
        scenario_file=args.scenario_file,
        fast_mpc=args.fast_mpc,
    )
