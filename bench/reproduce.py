"""Wall time, rollout-steps per second and peak memory of the paper's Monte Carlo study.

Two sizes, each in a fresh subprocess so that each pays its own compilation (as a user's first
``wbjax reproduce`` does): the paper's whole study (3 scenarios x 3 methods x 100 runs = 900
runs) and 10,000 runs per cell (90,000 runs). The ``none`` reference row is not part of either.
Per size it prints and writes: wall time including compilation, the compilation estimate (the
first chunk's time minus a later chunk's), the run time, rollout-steps per second over all
runs, and the peak resident memory of the process (``ru_maxrss``, host memory: the CPU backend
keeps every buffer there).

    python bench/reproduce.py                    # both sizes -> bench/results/reproduce.json
    python bench/reproduce.py --runs 100         # one size

**Side by side with another commit** (``--compare REV``): the same study on REV's code, in the
same invocation, so that a speed claim is a ratio measured under the same load. REV is checked
out into a temporary ``git worktree`` (removed afterwards) and imported from there
(``PYTHONPATH``), this tree's code from this tree; the children alternate (REV, this tree's
sensing settings, REV, ...) ``--repeats`` times and the fastest run time of each is compared
(the run time excludes the first chunk's compilation). ``--sensing iid,realistic`` times this
tree under each sensing preset (``wbjax.rt.sensors.SENSING_PRESETS``); REV runs its own default
(the code of an older commit may not know the presets). Prints both and the ratios and writes
``bench/results/reproduce_compare.json``. Beside the wall times each child reports its CPU time
(``time.process_time``: user + sys of all its threads), the run's the same way as the wall time
(the chunks' CPU time less the first chunk's excess); on a shared machine the CPU time is far
less sensitive to the load than the wall time, and the ratios are printed for both::

    python bench/reproduce.py --compare main --runs 1000 --sensing iid,realistic --repeats 2

``--mpc-layout scalar --mpc-tol 1e-4`` runs this tree's children with those ``RolloutConfig``
options (issue 20's cheaper MPC, ``rollout.FAST_MPC``; with ``--compare`` REV runs its defaults)
and writes ``bench/results/reproduce_mpc.json`` (``reproduce_compare_mpc.json`` with
``--compare``)::

    python bench/reproduce.py --runs 100 10000 --mpc-layout scalar --mpc-tol 1e-4

    python bench/reproduce.py --compare 89c94ea --runs 1000 --repeats 2 --mpc-layout scalar \
        --mpc-tol 1e-4
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import command, machine, write

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def _scenario(k: int, sensing: str):
    """Paper scenario k; under a non-default preset, with its sensor processes."""
    from wbjax import scenarios

    if sensing == "iid":
        return scenarios.paper_scenario(k)  # the API of every commit
    from wbjax import sensors
    from wbjax.rt.sensors import SENSING_PRESETS

    suite = sensors.with_sensing(sensors.preset(k), SENSING_PRESETS[sensing])
    return scenarios.paper_scenario(k, suite=suite)


def child(runs: int, chunk_size: int, sensing: str = "iid", mpc: dict | None = None) -> dict:
    import jax

    import wbjax
    from wbjax import rollout, scenarios, study

    # --mpc-layout / --mpc-tol: this tree's RolloutConfig options (issue 20); {} for REV
    config = rollout.RolloutConfig(**mpc) if mpc else rollout.DEFAULT_ROLLOUT

    try:  # wbjax.methods since issue 19; an older REV names them in rollout
        from wbjax.methods import PAPER_METHODS
    except ImportError:
        PAPER_METHODS = rollout.PAPER_METHODS
    cells = [(k, m) for k in scenarios.PAPER_SCENARIOS for m in PAPER_METHODS]
    chunk = min(chunk_size, runs)
    chunk_times: list[float] = []
    chunk_cpu: list[float] = []  # the process's CPU time (all threads, user + sys) per chunk
    last = [time.perf_counter(), time.process_time()]

    def tick(_count: int) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        chunk_times.append(now - last[0])
        chunk_cpu.append(cpu - last[1])
        last[0], last[1] = now, cpu

    t0 = time.perf_counter()
    cpu0 = time.process_time()
    last[0], last[1] = t0, cpu0
    per_cell = {}
    for k, name in cells:
        tc = time.perf_counter()
        study.evaluate(
            _scenario(k, sensing), rollout.method(name), n_runs=runs, chunk_size=chunk,
            on_chunk=tick, config=config,
        )  # fmt: skip
        per_cell[f"scenario{k}/{name}"] = time.perf_counter() - tc
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    steady = sorted(chunk_times[1:])[len(chunk_times[1:]) // 2] if len(chunk_times) > 1 else 0.0
    compile_s = max(chunk_times[0] - steady, 0.0)
    # the same estimate in CPU time: the first chunk's CPU time minus a later chunk's
    steady_cpu = sorted(chunk_cpu[1:])[len(chunk_cpu[1:]) // 2] if len(chunk_cpu) > 1 else 0.0
    compile_cpu = max(chunk_cpu[0] - steady_cpu, 0.0)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    n_steps = rollout.DEFAULT_ROLLOUT.timing.n_steps
    total_runs = runs * len(cells)
    return {
        "sensing": sensing,
        "mpc_options": mpc or {},
        "wbjax_imported_from": str(Path(wbjax.__file__).resolve().parent),
        "runs_per_cell": runs,
        "cells": len(cells),
        "total_runs": total_runs,
        "chunk_size": chunk,
        "wall_s_including_compile": wall,
        "compile_s_estimate": compile_s,
        "run_s": wall - compile_s,
        "cpu_s_including_compile": cpu,
        "compile_cpu_s_estimate": compile_cpu,
        "run_cpu_s": cpu - compile_cpu,
        "process_cpu_s": usage.ru_utime + usage.ru_stime,
        "rollout_steps_per_s": total_runs * n_steps / (wall - compile_s),
        "rollout_steps_per_s_including_compile": total_runs * n_steps / wall,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "seconds_per_cell": per_cell,
        "devices": [str(d) for d in jax.local_devices()],
    }


def _env_importing(tree: Path) -> dict:
    """The environment whose ``import wbjax`` is ``tree``'s (first on ``PYTHONPATH``), whichever
    checkout the virtual environment's install points at."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(tree), env.get("PYTHONPATH")]))
    return env


def _run_child(
    runs: int, chunk_size: int, sensing: str, tree: Path | None, mpc: dict | None = None
) -> dict:
    """One study in a fresh process; ``tree``: import wbjax from that checkout instead;
    ``mpc``: RolloutConfig options of this tree (``--mpc-layout``, ``--mpc-tol``)."""
    env = _env_importing(tree or REPO)
    cmd = [sys.executable, __file__, "--child", "--runs", str(runs),
           "--chunk-size", str(chunk_size), "--sensing", sensing,
           "--mpc-options", json.dumps(mpc or {})]  # fmt: skip
    load0 = os.getloadavg()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env, cwd=tree)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    r["load_average_start"], r["load_average_end"] = load0, os.getloadavg()
    return r


def _git(*args: str) -> str:
    done = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"git {' '.join(args)}: {done.stderr.strip()}")
    return done.stdout.strip()


def compare(
    rev: str, runs: int, chunk_size: int, sensings: list[str], repeats: int, mpc: dict | None = None
) -> dict:
    """REV's code against this tree's (module docstring); returns the JSON record."""
    sha = _git("rev-parse", "--verify", f"{rev}^{{commit}}")
    head = _git("rev-parse", "HEAD")
    dirty = bool(_git("status", "--porcelain", "--untracked-files=no"))
    tmp = Path(tempfile.mkdtemp(prefix="wbjax-compare-"))
    tree = tmp / "rev"
    _git("worktree", "add", "--detach", str(tree), sha)
    runs_by: dict[str, list[dict]] = {"rev": [], **{s: [] for s in sensings}}
    try:
        for i in range(repeats):
            for label in ["rev", *sensings]:
                r = _run_child(
                    runs, chunk_size, "iid" if label == "rev" else label,
                    tree if label == "rev" else None, None if label == "rev" else mpc,
                )  # fmt: skip
                if label == "rev" and not r["wbjax_imported_from"].startswith(str(tree)):
                    raise RuntimeError(f"REV's child imported {r['wbjax_imported_from']}")
                runs_by[label].append(r)
                who = f"{rev} ({sha[:10]})" if label == "rev" else f"this tree, {label}"
                print(
                    f"[{i + 1}/{repeats}] {who}: {r['total_runs']} runs, run "
                    f"{r['run_s']:.2f} s + compile ~{r['compile_s_estimate']:.1f} s, "
                    f"{r['rollout_steps_per_s']:,.0f} rollout-steps/s, load "
                    f"{r['load_average_start'][0]:.2f}, CPU run {r['run_cpu_s']:.2f} s + "
                    f"compile ~{r['compile_cpu_s_estimate']:.1f} s",
                    flush=True,
                )
    finally:
        _git("worktree", "remove", "--force", str(tree))
        shutil.rmtree(tmp, ignore_errors=True)
    print(
        "\n| round | code | sensing | run time (s) | run CPU time (s) | compile (s) | "
        "load average at start |\n|---|---|---|---|---|---|---|"
    )
    for i in range(repeats):
        for label in ["rev", *sensings]:
            r = runs_by[label][i]
            print(
                f"| {i + 1} | {rev if label == 'rev' else 'this tree'} | {r['sensing']} | "
                f"{r['run_s']:.2f} | {r['run_cpu_s']:.2f} | {r['compile_s_estimate']:.0f} | "
                f"{r['load_average_start'][0]:.1f} |"
            )
    print()
    best = {label: min(rs, key=lambda r: r["run_s"]) for label, rs in runs_by.items()}
    best_cpu = {label: min(r["run_cpu_s"] for r in rs) for label, rs in runs_by.items()}
    ratios = {}
    for s in sensings:
        ratio = best[s]["run_s"] / best["rev"]["run_s"]
        cpu_ratio = best_cpu[s] / best_cpu["rev"]
        ratios[s] = {
            "run_s_ratio_to_rev": ratio,
            "cost_change_percent": 100 * (ratio - 1),
            "wall_incl_compile_ratio_to_rev": best[s]["wall_s_including_compile"]
            / best["rev"]["wall_s_including_compile"],
            "run_cpu_s_ratio_to_rev": cpu_ratio,
            "cpu_cost_change_percent": 100 * (cpu_ratio - 1),
        }
        print(
            f"this tree ({s}) / {rev}: run time x{ratio:.3f} ({100 * (ratio - 1):+.1f}% per run), "
            f"fastest of {repeats}: {best[s]['run_s']:.2f} s against {best['rev']['run_s']:.2f} s; "
            f"run CPU time x{cpu_ratio:.3f} ({100 * (cpu_ratio - 1):+.1f}%), least of {repeats}: "
            f"{best_cpu[s]:.2f} s against {best_cpu['rev']:.2f} s"
        )
    return {
        "rev": rev,
        "rev_commit": sha,
        "this_commit": head,
        "this_tree_dirty": dirty,
        "runs_per_cell": runs,
        "repeats": repeats,
        "this_tree_mpc_options": mpc or {},
        "best": best,
        "least_run_cpu_s": best_cpu,
        "ratios": ratios,
        "all": runs_by,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--runs",
        type=int,
        nargs="+",
        default=[100, 10_000],
        help="runs per cell, one subprocess each; default: 100 10000",
    )
    parser.add_argument("--chunk-size", type=int, default=2048, help="default: %(default)s")
    parser.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    parser.add_argument(
        "--compare", metavar="REV", default=None,
        help="also run the study on commit REV's code (a temporary git worktree) and print "
        "the ratios; one --runs size",
    )  # fmt: skip
    parser.add_argument(
        "--sensing", default="iid", metavar="NAME[,NAME]",
        help="sensing presets this tree runs under (iid, realistic); default: iid",
    )  # fmt: skip
    parser.add_argument(
        "--repeats", type=int, default=1,
        help="--compare: alternating repeats, the fastest of each kept; default: 1",
    )  # fmt: skip
    parser.add_argument(
        "--mpc-layout", default=None, metavar="NAME",
        help="this tree's RolloutConfig.mpc_layout (array, scalar); default: array",
    )  # fmt: skip
    parser.add_argument(
        "--mpc-tol", type=float, default=None, metavar="TOL",
        help="this tree's RolloutConfig.mpc_tol (early exit); default: none",
    )  # fmt: skip
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--mpc-options", default="{}", help=argparse.SUPPRESS)
    args = parser.parse_args()  # fmt: skip
    if args.child:
        mpc = json.loads(args.mpc_options)
        print(json.dumps(child(args.runs[0], args.chunk_size, args.sensing, mpc)))
        return 0
    mpc = {}
    if args.mpc_layout is not None:
        mpc["mpc_layout"] = args.mpc_layout
    if args.mpc_tol is not None:
        mpc["mpc_tol"] = args.mpc_tol
    if mpc:
        from wbjax.mpc import check_mpc_options

        try:
            check_mpc_options(mpc.get("mpc_layout", "array"), mpc.get("mpc_tol"), "--mpc-")
        except ValueError as e:
            print(f"bench/reproduce.py: {e}", file=sys.stderr)
            return 2
    sensings = [s.strip() for s in args.sensing.split(",") if s.strip()]
    if args.compare is not None:
        from wbjax.rt.sensors import SENSING_PRESETS

        bad = [s for s in sensings if s not in SENSING_PRESETS]
        if bad or not sensings or len(args.runs) != 1 or args.repeats < 1:
            print(
                f"--compare takes one --runs size, --repeats >= 1 and --sensing from "
                f"{list(SENSING_PRESETS)} (got {args.runs}, {args.repeats}, {sensings})",
                file=sys.stderr,
            )
            return 2
        try:
            record = compare(
                args.compare, args.runs[0], args.chunk_size, sensings, args.repeats, mpc
            )
        except RuntimeError as e:
            print(f"bench/reproduce.py: {e}", file=sys.stderr)
            return 1
        record.update(command=command(), machine=machine())
        name = "reproduce_compare_mpc.json" if mpc else "reproduce_compare.json"
        write(args.out / name, record)
        return 0
    if sensings != ["iid"]:
        print("--sensing other than iid needs --compare (reproduce.json is iid)", file=sys.stderr)
        return 2
    results = []
    for runs in args.runs:
        load0 = os.getloadavg()
        proc = subprocess.run(
            [sys.executable, __file__, "--child", "--runs", str(runs),
             "--chunk-size", str(args.chunk_size), "--mpc-options", json.dumps(mpc)],
            capture_output=True, text=True, check=False, env=_env_importing(REPO),
        )  # fmt: skip
        if proc.returncode != 0:
            print(proc.stderr[-3000:], file=sys.stderr)
            return proc.returncode
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r["load_average_start"], r["load_average_end"] = load0, os.getloadavg()
        results.append(r)
        print(
            f"{r['total_runs']:>6} runs ({runs} per cell x {r['cells']} cells): "
            f"{r['wall_s_including_compile']:.1f} s wall incl. compile "
            f"(compile ~{r['compile_s_estimate']:.1f} s, run {r['run_s']:.1f} s; CPU run "
            f"{r['run_cpu_s']:.1f} s), "
            f"{r['rollout_steps_per_s']:,.0f} rollout-steps/s, peak RSS "
            f"{r['peak_rss_gib']:.2f} GiB, load {load0[0]:.2f}",
            flush=True,
        )
    import jax

    out = {
        "command": command(),
        "machine": machine(jax=jax.__version__),
        "targets": {
            "paper_study_900_runs_wall_s": 30,
            "90000_runs_wall_s": 300,
            "peak_memory_gib": 4,
        },
        "mpc_options": mpc,
        "results": results,
    }
    write(args.out / ("reproduce_mpc.json" if mpc else "reproduce.json"), out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
