"""``wbjax crossval``: the JAX batch path against the paper's IPOPT stack (``wbjax.crossval``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from wbjax.cli import flags
from wbjax.cli import sensing as sensing_flags
from wbjax.methods import REFERENCE_METHODS

NAME = "crossval"
COMPILES = True  # JAX: the compilation-cache flags (wbjax.cli.cache)
HELP = "cross-validate the JAX batch path against the paper's IPOPT stack, run by run"
DESCRIPTION = (
    "Run the JAX batch closed loop (rollout.batch_simulator, float64 with x64 on) and the "
    "reference closed loop (numpy + IPOPT through CasADi: converged MPC and the paper's CVaR-CBF "
    "NLP, float64) on the same scenario, method and run keys, hence the same sensor draws and "
    "samples. Per run: the step at which the AV positions first differ by more than "
    "--diverge-m metres (divergence), the largest per-step difference in the filtered control "
    "before it (m/s^2 and rad), the same for the MPC's nominal control, the largest position "
    "divergence, each path's minimum distance and success. Writes DIR/crossval.csv (one row per "
    "run and JAX variant) and DIR/crossval.json (the summary and the command), and prints the "
    "summary. The reference takes about 2 s per run (two IPOPT solves per step). A DIR "
    "holding files is refused unless --force."
)

DIVERGE_M = 1e-2
"""The default of ``--diverge-m`` (``wbjax.crossval.DIVERGE_M``; a test keeps them equal)."""


def _dtype_list(text: str) -> tuple[str, ...]:
    values = tuple(x.strip() for x in text.split(","))
    if not values or any(v not in ("float64", "float32") for v in values):
        raise argparse.ArgumentTypeError(f"expected float64 and/or float32, got {text!r}")
    return values


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--runs",
        type=flags.positive_int,
        default=10,
        metavar="N",
        help="runs 0..N-1 of the seed's keys (>= 1); default: %(default)s",
    )
    p.add_argument(
        "--scenario",
        type=int,
        choices=(1, 2, 3),
        default=None,
        metavar="K",
        help="the paper's scenario 1, 2 or 3; default: 2 (none with --scenario-file)",
    )
    p.add_argument(
        "--scenario-file",
        action="append",
        default=[],
        metavar="FILE",
        help="also cross-validate the scenario of this TOML file (docs/scenarios.md): K "
        "obstacles on both paths, one CVaR constraint per obstacle in the IPOPT filter NLP; "
        "the rows' scenario is its name, its run length unless --steps (at most the file's); "
        "repeatable; default: none",
    )
    p.add_argument(
        "--method",
        choices=list(REFERENCE_METHODS),
        default="WB-CVaR-CBF",
        metavar="M",
        help=f"one of {', '.join(REFERENCE_METHODS)}; default: %(default)s",
    )
    p.add_argument(
        "--seed",
        type=flags.seed,
        default=0,
        metavar="S",
        help=f"base seed, {flags.SEED_HELP}; run r has key fold_in(PRNGKey(S), r); "
        "default: %(default)s",
    )
    p.add_argument(
        "--mpc-warm-iterations",
        type=flags.int_list,
        default=(4,),
        metavar="W[,W...]",
        help="the JAX path's iLQR iterations per replan, one batch run per value "
        "(the reference MPC is IPOPT-converged); default: 4 (the rollout's)",
    )
    p.add_argument(
        "--dtypes",
        type=_dtype_list,
        default=("float64",),
        metavar="D[,D]",
        help="the JAX path's dtypes, float64 and/or float32 (float32 runs in a "
        "subprocess with its own float32 draws, and the reference is re-run on "
        "them); default: float64",
    )
    p.add_argument(
        "--steps",
        type=flags.positive_int,
        default=None,
        metavar="T",
        help="control steps per run (0.05 s each; the paper scenario lasts 6 s); "
        "default: 120 (a scenario file's: its steps)",
    )
    p.add_argument(
        "--diverge-m",
        type=flags.positive_float,
        default=DIVERGE_M,
        metavar="M",
        help="position difference (m) that counts as diverged; default: %(default)s",
    )
    p.add_argument(
        "--fast-mpc",
        action="store_true",
        help=flags.FAST_MPC_HELP + "; on the JAX path (the reference MPC is IPOPT-converged); "
        "default: off",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar; default: off")
    sensing_flags.add_arguments(p)
    p.add_argument(
        "--out",
        type=flags.out_dir,
        default=Path("out/crossval"),
        metavar="DIR",
        help="output directory, created if missing; default: %(default)s",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="replace whatever DIR holds (swapped out in one step when the run starts); "
        "default: off (a DIR holding files is refused)",
    )


def run(args: argparse.Namespace) -> int:
    import sys

    files = tuple(args.scenario_file)
    scenario = 2 if args.scenario is None and not files else args.scenario
    steps = 120 if args.steps is None and not files else args.steps
    try:
        sensing = sensing_flags.spec(args, n_steps=120 if steps is None else steps)
    except sensing_flags.SensingFlagError as e:
        print(f"wbjax crossval: error: {e}", file=sys.stderr)
        return 2
    from wbjax import crossval
    from wbjax.config_types import ConfigError
    from wbjax.scenario_file import ScenarioFileError

    try:
        crossval.load_scenario_files(files, steps, sensing)
    except ScenarioFileError as e:
        print(f"wbjax crossval: error: --scenario-file: {e}", file=sys.stderr)
        return 2

    fast = "; the cheaper MPC (--fast-mpc) on the JAX path" if args.fast_mpc else ""
    print(f"crossval: {sensing.describe()}{fast}", flush=True)

    try:
        crossval.cross_validate(
            args.out,
            scenario=scenario,
            method=args.method,
            runs=args.runs,
            seed=args.seed,
            warm_iterations=tuple(args.mpc_warm_iterations),
            dtypes=tuple(args.dtypes),
            diverge_m=args.diverge_m,
            n_steps=steps,
            progress=not args.no_progress,
            argv=sys.argv,
            force=args.force,
            sensing=sensing,
            scenario_files=files,
            fast_mpc=args.fast_mpc,
        )
    except ConfigError as e:
        print(f"wbjax crossval: error: --out: {e}", file=sys.stderr)
        return 2
    return 0
