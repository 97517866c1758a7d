"""``wbjax scenario import``: a CommonRoad XML file into a wbjax scenario file (TOML);
``wbjax scenario check``: validate scenario files (``wbjax.scenario_file``, issue 15).

Thin edge over :mod:`wbjax.scenario_import`: flags are validated while parsing; a file that
cannot be imported, or a missing ``commonroad-io``, is a message on stderr and exit status 2; so is
a scenario file that does not validate (the message names the file and the key).
Imports nothing heavy at module level (``wbjax --help`` stays fast; no JAX here at all).
"""

# (moved from wbjax/scenario_cli.py into the cli package by issue 19; the numbers take
# wbjax.cli.flags' types, the rest is issue 16's as written)

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from wbjax.cli import flags

NAME = "scenario"
HELP = (
    "scenario files: import a CommonRoad XML scenario (wbjax scenario import FILE.xml ...), "
    "validate files (wbjax scenario check FILE.toml ...)"
)
DESCRIPTION = (
    "Scenario files. `wbjax scenario import FILE.xml --out SCENARIO.toml` converts a CommonRoad "
    "scenario (needs the extra: pip install \"wbjax[commonroad]\"): the ego's start (CommonRoad's "
    "vehicle centre moved to wbjax's rear-axle reference point), its reference path along the "
    "lanelet route to the goal region, every dynamic obstacle as discs following its recorded "
    "states, and visibility windows from line of sight (occlusion by the other road users and "
    "static obstacles). See docs/commonroad.md."
)


def _retime(text: str) -> str:
    if text == "auto" or text.lstrip("-").isdigit():
        return text
    raise argparse.ArgumentTypeError(f"expected a CommonRoad obstacle id or 'auto', got {text!r}")


def _route(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated lanelet ids, got {text!r}"
        ) from None
    if not ids:
        raise argparse.ArgumentTypeError("expected at least one lanelet id")
    return ids


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``wbjax scenario ACTION``: ``import`` and ``check``."""
    sub = p.add_subparsers(
        dest="scenario_action", metavar="ACTION", required=True,
        help="import: convert a CommonRoad XML file (`wbjax scenario import --help`); check: "
        "validate scenario files; plot: draw a study's runs over a CommonRoad file's lanelets "
        "(no default: the action is required)",
    )  # fmt: skip
    c = sub.add_parser(
        "check",
        help="validate scenario files (TOML) and say what they hold",
        description="Validate scenario files (the format of docs/scenarios.md) and print what "
        "each holds: run length, sensing, road (length, curvature), obstacles. Exit status 2 "
        "if any file does not validate; the message names the file and the key.",
    )
    c.add_argument("files", type=Path, nargs="+", metavar="FILE.toml", help="scenario files")
    c.add_argument(
        "--plot-dir", type=flags.out_dir, default=None, metavar="DIR",
        help="also draw each file that validates into DIR/NAME.png: the road, the nominal ego "
        "and each obstacle's track, solid where visible (default: no figures)",
    )  # fmt: skip
    g = sub.add_parser(
        "plot",
        help="draw a study's recorded runs over a CommonRoad file's lanelets",
        description="Draw the runs that `wbjax reproduce --scenario-file NAME.toml --trajectories "
        "R` recorded (its DIR/trajectories_NAME.npz: the AV's paths per method, the obstacles' "
        "true tracks, the reference) over the lanelets of the CommonRoad file the scenario was "
        "imported from, one panel per method. Exit status 2 on an unreadable file.",
    )
    g.add_argument("file", type=Path, metavar="FILE.xml", help="the CommonRoad scenario")
    g.add_argument("runs", type=Path, metavar="RUNS.npz",
                   help="a study's trajectories_NAME.npz")  # fmt: skip
    g.add_argument(
        "--out", type=flags.out_file, required=True, metavar="FIG.png",
        help="the figure to write (replaced if it exists)",
    )  # fmt: skip
    q = sub.add_parser(
        "import",
        help="convert a CommonRoad XML scenario into a scenario file (TOML)",
        description=DESCRIPTION,
    )
    q.add_argument("file", type=Path, metavar="FILE.xml", help="the CommonRoad scenario")
    q.add_argument(
        "--out", type=flags.out_file, required=True, metavar="SCENARIO.toml",
        help="the scenario file to write (replaced if it exists)",
    )  # fmt: skip
    q.add_argument(
        "--ego-speed", type=flags.positive_float, default=None, metavar="V",
        help="the ego's start and reference speed, m/s (default: the planning problem's)",
    )  # fmt: skip
    q.add_argument(
        "--retime", type=_retime, default=None, metavar="OBSTACLE_ID|auto",
        help="shift this obstacle's track in time so that it reaches the ego's reference path "
        "when the ego does; auto: the pedestrian or cyclist the ego meets first (default: none)",
    )  # fmt: skip
    q.add_argument(
        "--time-to-collision", type=flags.positive_float, default=None, metavar="S",
        help="with --retime: both reach the crossing S seconds from the start; the ego's start "
        "moves along the route (the paper's setup; default: the ego keeps its start)",
    )  # fmt: skip
    q.add_argument(
        "--horizon", type=flags.positive_float, default=None, metavar="S",
        help="run length, s (default: to the goal's last time step, capped by the road ahead)",
    )  # fmt: skip
    q.add_argument(
        "--discs", choices=("auto", "one"), default="auto",
        help="auto: long shapes (cars, trucks) become several discs along their axis, each "
        "covering a section (lateral over-coverage <= 0.5 m); one: one disc per obstacle "
        "(half its diagonal) (default: auto)",
    )  # fmt: skip
    q.add_argument(
        "--sensing", default="scenario2", metavar="PRESET",
        help="the sensing preset written into the file (default: scenario2)",
    )  # fmt: skip
    q.add_argument(
        "--plot", type=flags.out_file, default=None, metavar="FIG.png",
        help="also draw the scenario over its lanelets: the route, the nominal ego, each "
        "obstacle's track, solid where visible and dotted where hidden (default: no figure)",
    )  # fmt: skip
    q.add_argument(
        "--route", type=_route, default=None, metavar="ID,ID,...",
        help="use these lanelets (in order, each a successor of the one before) as the route "
        "instead of the search (default: the search)",
    )  # fmt: skip
    q.add_argument(
        "--near-route", type=flags.positive_float, default=None, metavar="R",
        help="keep only the obstacles whose disc comes within R m of the stretch of route the "
        "ego drives during the run (fewer obstacles, a cheaper closed loop; the others still "
        "occlude, a note lists them; default: keep all)",
    )  # fmt: skip


def _error(msg: str) -> int:
    print(f"wbjax scenario import: error: {msg}", file=sys.stderr)
    return 2


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this import (for the file's header)."""
    words = ["wbjax", "scenario", "import", str(args.file)]
    flags = [
        ("--ego-speed", args.ego_speed),
        ("--retime", args.retime),
        ("--time-to-collision", args.time_to_collision),
        ("--horizon", args.horizon),
        ("--discs", None if args.discs == "auto" else args.discs),
        ("--sensing", None if args.sensing == "scenario2" else args.sensing),
        ("--route", None if args.route is None else ",".join(map(str, args.route))),
        ("--near-route", args.near_route),
        ("--plot", args.plot),
    ]
    for flag, value in flags:
        if value is not None:
            words += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    return shlex.join([*words, "--out", str(args.out)])


def check(args: argparse.Namespace) -> int:
    """Validates every file of ``args.files``; 2 if any fails (each failure on stderr)."""
    from wbjax import scenario_file

    rc = 0
    for path in args.files:
        try:
            spec = scenario_file.load(path)
        except scenario_file.ScenarioFileError as exc:
            print(f"wbjax scenario check: error: {exc}", file=sys.stderr)
            rc = 2
            continue
        print(f"{path}: ok, {spec.n_obstacles} obstacle(s)")
        print(scenario_file.describe(spec))
        if args.plot_dir is not None:
            from wbjax.figures.scenario_file import scenario_figure

            fig = Path(args.plot_dir) / f"{spec.name}.png"
            try:
                args.plot_dir.mkdir(parents=True, exist_ok=True)
                print(f"  figure: {scenario_figure(spec, fig)}")
            except OSError as exc:
                print(f"wbjax scenario check: error: cannot write --plot-dir {fig}: {exc}",
                      file=sys.stderr)  # fmt: skip
                return 2
    return rc


def plot(args: argparse.Namespace) -> int:
    """Draws ``args.runs`` over the lanelets of ``args.file``."""
    import zipfile

    from wbjax import scenario_import as si

    def fail(msg: str) -> int:
        print(f"wbjax scenario plot: error: {msg}", file=sys.stderr)
        return 2

    try:
        src = si.read(args.file)
    except (si.MissingExtraError, si.ScenarioImportError) as exc:
        return fail(str(exc))
    from wbjax.scenario_import.plot import runs_figure

    try:
        print(f"figure: {runs_figure(src, args.runs, args.out)}")
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        return fail(f"{args.runs}: not a study's trajectories file ({type(exc).__name__}: {exc})")
    return 0


def run(args: argparse.Namespace) -> int:
    """Imports ``args.file`` and writes ``args.out``; prints what the import decided."""
    if args.scenario_action == "check":
        return check(args)
    if args.scenario_action == "plot":
        return plot(args)
    from wbjax import scenario_import as si

    opts = si.ImportOptions(
        ego_speed=args.ego_speed,
        retime=args.retime,
        time_to_collision=args.time_to_collision,
        horizon=args.horizon,
        discs=args.discs,
        sensing=args.sensing,
        route=args.route,
        near_route=args.near_route,
    )
    try:
        src = si.read(args.file)
        sc = si.build(src, opts)
    except si.MissingExtraError as exc:
        return _error(str(exc))
    except si.ScenarioImportError as exc:
        return _error(str(exc))
    try:
        path = si.write_toml(sc, args.out, command=_command(args))
    except OSError as exc:
        return _error(f"cannot write --out {args.out}: {exc}")
    n_src = len({ob.source_id for ob in sc.obstacles})
    seen = sc.visibility.mean(axis=0) if sc.visibility.size else []
    print(f"{args.file} -> {path}")
    print(f"  route: lanelets {' -> '.join(map(str, sc.route))}; {sc.steps} steps of {sc.dt} s")
    x, y, psi, v = sc.start
    print(f"  ego start (rear axle): x {x:.3f}, y {y:.3f}, psi {psi:.4f} rad, v {v:g} m/s")
    print(f"  obstacles: {n_src} ({len(sc.obstacles)} discs)")
    for oid, frac in zip(sc.visibility_ids, seen, strict=False):
        kind = next((ob.type for ob in sc.obstacles if ob.source_id == oid), "absent")
        print(f"    {kind} {oid}: visible {100 * frac:.0f}% of the steps")
    for note in sc.notes:
        print(f"  note: {note}")
    if args.plot is not None:
        from wbjax.scenario_import.plot import import_figure

        try:
            print(f"  figure: {import_figure(src, sc, args.plot)}")
        except OSError as exc:
            return _error(f"cannot write --plot {args.plot}: {exc}")
    return 0
