"""Old against new, side by side in one run: ``bench/vehicle_loop.py`` and ``wbjax sil``.

The old code is a commit (``--base``, default the merge base with ``main``) and the new one
another (``--new``, default ``HEAD``), each checked out in a temporary ``git worktree`` (so the
working tree can change while it runs); each measurement runs in a fresh
subprocess with ``PYTHONPATH`` on the old or on this tree (the same virtual environment), the
two alternating (old, new, old, new, ...) so that the load of the machine, which others share,
falls on both alike. Figures: the cycle latency of ``bench/vehicle_loop.py`` (wall and thread
CPU, p50 / p99, per repeat and the median over repeats, the ratio new / old) and, with
``--sil-runs``, the SIL verdicts of ``wbjax sil --scenario K`` (agreement with the JAX rollout,
success rates, |min distance SIL - JAX|) for each scenario. The load average is recorded before
and after every run. Writes ``bench/results/vehicle_loop_ab.json``:

    .venv/bin/python bench/vehicle_loop_ab.py --base 4a784e6 --cycles 10000 --repeats 3 \\
        --sil-runs 100
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _results import write

ROOT = Path(__file__).resolve().parent.parent


def _git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(
        ["git", *args], cwd=cwd, check=True, capture_output=True, text=True
    ).stdout.strip()


def _run(tree: Path, args: list[str], env_extra: dict | None = None) -> float:
    env = {**os.environ, "PYTHONPATH": str(tree), "JAX_PLATFORMS": "cpu", **(env_extra or {})}
    done = subprocess.run(
        [sys.executable, *args], cwd=tree, env=env, capture_output=True, text=True, timeout=7200
    )
    if done.returncode != 0:
        raise RuntimeError(
            f"{args} in {tree} failed:\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"
        )
    return done.stdout


def _loop(tree: Path, cycles: int, out: Path) -> dict:
    load = os.getloadavg()
    _run(
        tree, ["bench/vehicle_loop.py", "--cycles", str(cycles), "--ipopt", "0", "--out", str(out)]
    )
    r = json.loads(out.read_text())
    pick = lambda s: {"p50_ms": s["p50_ms"], "p99_ms": s["p99_ms"], "max_ms": s["max_ms"]}  # noqa: E731
    return {
        "wall": pick(r["cycle_wall"]),
        "cpu": pick(r["cycle_cpu"]),
        "statuses": r["statuses"],
        "load_avg_start": load,
        "load_avg_end": os.getloadavg(),
    }


def _sil(tree: Path, scenario: int, runs: int, out: Path) -> dict:
    load = os.getloadavg()
    code = "import sys; from wbjax.cli import main; sys.exit(main())"
    args = ["-c", code, "sil", "--scenario", str(scenario), "--runs", str(runs), "--seed", "0"]
    _run(tree, [*args, "--out", str(out), "--no-progress"])
    s = json.loads((out / "sil_summary.json").read_text())
    keep = (
        "agree",
        "runs",
        "agreement",
        "success_rate",
        "jax_success_rate",
        "min_distance_abs_diff_mean_m",
        "min_distance_abs_diff_max_m",
        "infeasible_cycles",
        "stop_cycles",
        "jax_seconds",
        "sil_seconds",
    )
    return {**{k: s[k] for k in keep}, "load_avg_start": load, "load_avg_end": os.getloadavg()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", default=None, help="the old commit (default: merge-base with main)")
    p.add_argument("--new", default="HEAD", help="the new commit (default: HEAD)")
    p.add_argument("--cycles", type=int, default=10_000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--sil-runs", type=int, default=0, help="runs per SIL scenario (0: no SIL)")
    p.add_argument("--scenarios", default="2,3")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "vehicle_loop_ab.json")
    args = p.parse_args()
    base = args.base or _git("merge-base", "HEAD", "main")
    base = _git("rev-parse", "--short", base)
    new = _git("rev-parse", "--short", args.new)
    tmp = Path(tempfile.mkdtemp(prefix="wbjax-ab-"))
    trees = {"old": tmp / f"old-{base}", "new": tmp / f"new-{new}"}
    _git("worktree", "add", "--detach", str(trees["old"]), base)
    _git("worktree", "add", "--detach", str(trees["new"]), new)
    res = {
        "command": " ".join(["bench/vehicle_loop_ab.py", *sys.argv[1:]]),
        "old": base,
        "new": new,
        "cpus": os.cpu_count(),
        "loop": {"old": [], "new": []},
        "sil": {},
    }
    try:
        for i in range(args.repeats):
            for name in ("old", "new"):
                r = _loop(trees[name], args.cycles, tmp / f"{name}{i}.json")
                res["loop"][name].append(r)
                print(
                    f"[{i}] {name} ({base if name == 'old' else new}): cycle wall p50 "
                    f"{r['wall']['p50_ms']:.3f} p99 {r['wall']['p99_ms']:.3f} ms, CPU p50 "
                    f"{r['cpu']['p50_ms']:.3f} p99 {r['cpu']['p99_ms']:.3f} ms (load "
                    f"{r['load_avg_start'][0]:.1f} -> {r['load_avg_end'][0]:.1f})",
                    flush=True,
                )
        summary = {}
        for name in ("old", "new"):
            rs = res["loop"][name]
            summary[name] = {
                f"{clock}_{q}": statistics.median(r[clock][q] for r in rs)
                for clock in ("wall", "cpu")
                for q in ("p50_ms", "p99_ms")
            }
        summary["ratio_new_over_old"] = {
            k: summary["new"][k] / summary["old"][k] for k in summary["old"]
        }
        res["loop_median"] = summary
        print("median over repeats:", json.dumps(summary, indent=1))
        if args.sil_runs:
            for k in (int(x) for x in args.scenarios.split(",")):
                res["sil"][str(k)] = {}
                for name in ("old", "new"):
                    s = _sil(trees[name], k, args.sil_runs, tmp / f"sil-{name}-{k}")
                    res["sil"][str(k)][name] = s
                    print(
                        f"SIL scenario {k} {name}: {s['agree']}/{s['runs']} agree, success "
                        f"{100 * s['success_rate']:.0f} % / JAX {100 * s['jax_success_rate']:.0f}"
                        f" %, |dmin| mean {s['min_distance_abs_diff_mean_m']:.3f} max "
                        f"{s['min_distance_abs_diff_max_m']:.3f} m (load "
                        f"{s['load_avg_start'][0]:.1f} -> {s['load_avg_end'][0]:.1f})",
                        flush=True,
                    )
    finally:
        for tree in trees.values():
            _git("worktree", "remove", "--force", str(tree))
    write(args.out, res)


if __name__ == "__main__":
    main()
