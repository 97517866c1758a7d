"""``wbjax reproduce``: the paper's Monte Carlo study (``wbjax.study.reproduce``)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from wbjax.cli import flags
from wbjax.cli import sensing as sensing_flags

NAME = "reproduce"
COMPILES = True  # JAX: the compilation-cache flags (wbjax.cli.cache)
HELP = (
    "the paper's Monte Carlo study: 3 scenarios x (none, CBF, WB-CBF, WB-CVaR-CBF), "
    "i.i.d. or realistic sensing"
)
DESCRIPTION = (
    "Run the paper's closed-loop Monte Carlo study with N runs per cell: MPC nominal "
    "control, the three safety filters and the MPC alone, on the three sensing scenarios, "
    "all methods on the same noise draws. Writes DIR/summary.csv (one row per cell: "
    "scenario, method, runs, success_rate, sr_ci_low, sr_ci_high (95% Wilson), mdp_m, "
    "mdp_std_m, infeasible_steps, ...), DIR/runs.parquet (per-run figures), DIR/cells/ "
    "(each cell as it finishes), DIR/study.json (written first: the flags, the cells done, "
    "complete or not) and DIR/trajectories_scenario{K}.png, every file atomically, and "
    "prints our table beside the paper's. A DIR holding a study is refused unless --resume "
    "(the same study: its finished cells are kept) or --force. The sensing flags (--sensing "
    "realistic, --gps-tau, --rates, --latencies, --relative-frame) replace the paper's i.i.d. "
    "sensor model; summary.csv then also tells the filters apart by margin_violation_rate, "
    "min_distance_p01_m / p05_m and true_cbc_violation_rate (README, 'Realistic sensing')."
)


PAPER_DEFAULT = (1, 2, 3)
"""``--scenarios``'s default (the object itself: a given flag is another tuple)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--runs",
        type=flags.positive_int,
        default=1000,
        metavar="N",
        help="runs per (scenario, method) cell; default: %(default)s",
    )
    p.add_argument(
        "--seed",
        type=flags.seed,
        default=0,
        help=f"study seed, {flags.SEED_HELP}; run r's key is fold_in(PRNGKey(seed), r), the "
        "same for every method (common random numbers); default: %(default)s",
    )
    p.add_argument(
        "--scenarios",
        type=flags.scenario_list,
        default=PAPER_DEFAULT,
        metavar="K,..",
        help="paper scenarios to run; default: 1,2,3 (none with --scenario-file)",
    )
    p.add_argument(
        "--scenario-file",
        action="append",
        default=[],
        metavar="FILE",
        help="also run the scenario of this TOML file (docs/scenarios.md; its name labels the "
        "cells, K obstacles, its own run length and sensing; the sensing flags apply on top, "
        "--detect-range replaces the file's when given); its runs also get the criticality "
        "columns ttc_min_s and pet_s (per obstacle too) and DIR/trajectories_NAME.npz (the "
        "recorded runs, for `wbjax scenario plot`); repeatable; default: none",
    )
    p.add_argument(
        "--methods",
        type=flags.method_list,
        default=("none", "CBF", "WB-CBF", "WB-CVaR-CBF"),
        metavar="M,..",
        help="methods; default: none,CBF,WB-CBF,WB-CVaR-CBF",
    )
    p.add_argument(
        "--detect-range",
        type=flags.positive_or_inf,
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
        "--fast-mpc",
        action="store_true",
        help=flags.FAST_MPC_HELP + "; default: off",
    )
    p.add_argument(
        "--chunk-size",
        type=flags.positive_int,
        default=2048,
        metavar="B",
        help="runs per compiled batch (bounds memory); default: %(default)s",
    )
    p.add_argument(
        "--trajectories",
        type=flags.nonnegative_int,
        default=8,
        metavar="R",
        help="runs drawn per scenario in the trajectory figures (0: no figures); "
        "default: %(default)s",
    )
    p.add_argument(
        "--out",
        type=flags.out_dir,
        default=Path("out/reproduce"),
        metavar="DIR",
        help="output directory, created if missing; default: %(default)s",
    )
    sensing_flags.add_arguments(p)
    again = p.add_mutually_exclusive_group()
    again.add_argument(
        "--resume",
        action="store_true",
        help="continue the study in DIR (the same flags), keeping the cells already written; "
        "default: off (a DIR holding a study is refused)",
    )
    again.add_argument(
        "--force",
        action="store_true",
        help="replace whatever DIR holds (swapped out in one step when the study starts); "
        "default: off",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar; default: off")


def run(args: argparse.Namespace) -> int:
    from wbjax import study
    from wbjax.config_types import ConfigError
    from wbjax.scenario_file import ScenarioFileError

    try:
        sensing = sensing_flags.spec(args)
    except sensing_flags.SensingFlagError as e:
        print(f"wbjax reproduce: error: {e}", file=sys.stderr)
        return 2
    # the paper's scenarios run by default, unless scenario files are given without --scenarios
    paper = args.scenarios
    if paper is PAPER_DEFAULT and args.scenario_file:
        paper = ()
    try:
        spec = _spec(args, paper, sensing)
    except ScenarioFileError as e:
        print(f"wbjax reproduce: error: --scenario-file: {e}", file=sys.stderr)
        return 2
    try:
        study.check_out(spec, args.out, resume=args.resume, force=args.force)
    except ConfigError as e:
        print(f"wbjax reproduce: error: --out: {e}", file=sys.stderr)
        return 2
    return _run(spec, args, sensing)


def _spec(args: argparse.Namespace, paper: tuple[int, ...], sensing):
    from wbjax import study

    return study.StudySpec(
        runs=args.runs,
        seed=args.seed,
        scenarios=paper,
        methods=args.methods,
        detect_range=args.detect_range,
        nominal_fallback=args.nominal_fallback,
        chunk_size=args.chunk_size,
        trajectories=args.trajectories,
        sensing=sensing,
        scenario_files=tuple(args.scenario_file),
        fast_mpc=args.fast_mpc,
    )


def _run(spec, args: argparse.Namespace, sensing) -> int:
    from tqdm import tqdm

    from wbjax import metrics, study

    cells = study.study_scenarios(spec)
    total = len(cells) * len(spec.methods) * spec.runs
    shown = list(spec.scenarios) + [c.label for c in cells[len(spec.scenarios) :]]
    print(
        f"reproduce: scenarios {shown} x methods {list(spec.methods)}, "
        f"{spec.runs} runs per cell, seed {spec.seed}, detect_range {spec.detect_range} m; "
        f"{sensing.describe()}{'; the cheaper MPC (--fast-mpc)' if spec.fast_mpc else ''}; "
        "the first batch includes compiling the closed loop once (~20 s)",
        flush=True,
    )
    t0 = time.perf_counter()
    with tqdm(total=total, unit="run", disable=args.no_progress, smoothing=0.1) as bar:
        summary = study.reproduce(
            spec, args.out, resume=args.resume, force=args.force, progress=bar.update,
            log=tqdm.write,
        )  # fmt: skip
    wall = time.perf_counter() - t0
    table = metrics.paper_frame(summary)
    print(
        f"\nours ({spec.runs} runs per cell, 95% Wilson interval) beside the paper's "
        f"(100 runs per scenario); {wall:.1f} s wall"
    )
    print(table.to_string(index=False, float_format=lambda x: f"{x:.3f}"))
    for name in ("summary.csv", "runs.parquet", "study.json"):
        print(f"wrote {args.out / name}")
    for cell in cells if spec.trajectories else ():
        print(f"wrote {args.out / f'trajectories_{cell.key}.png'}")
        if cell.radii is not None:
            print(f"wrote {args.out / f'trajectories_{cell.key}.npz'}")
    crit = [c for c in metrics.CRITICALITY_COLUMNS if c in summary.columns]
    if crit:
        rows = summary[summary["ttc_min_median_s"].notna()]
        print("\ncriticality (scenario files: TTC minimum and PET over the runs, s)")
        print(rows[["scenario", "method", *crit]].to_string(index=False, float_format=_fmt))
    return 0


def _fmt(x: float) -> str:
    return f"{x:.3f}"
