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
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def child(runs: int, chunk_size: int) -> dict:
    import jax

    from wbjax import methods, rollout, scenarios, study

    cells = [(k, m) for k in scenarios.PAPER_SCENARIOS for m in methods.PAPER_METHODS]
    chunk = min(chunk_size, runs)
    chunk_times: list[float] = []
    last = [time.perf_counter()]

    def tick(_count: int) -> None:
        now = time.perf_counter()
        chunk_times.append(now - last[0])
        last[0] = now

    t0 = time.perf_counter()
    last[0] = t0
    per_cell = {}
    for k, name in cells:
        tc = time.perf_counter()
        study.evaluate(
            scenarios.paper_scenario(k), rollout.method(name), n_runs=runs, chunk_size=chunk,
            on_chunk=tick,
        )  # fmt: skip
        per_cell[f"scenario{k}/{name}"] = time.perf_counter() - tc
    wall = time.perf_counter() - t0
    steady = sorted(chunk_times[1:])[len(chunk_times[1:]) // 2] if len(chunk_times) > 1 else 0.0
    compile_s = max(chunk_times[0] - steady, 0.0)
    n_steps = rollout.DEFAULT_ROLLOUT.timing.n_steps
    total_runs = runs * len(cells)
    return {
        "runs_per_cell": runs,
        "cells": len(cells),
        "total_runs": total_runs,
        "chunk_size": chunk,
        "wall_s_including_compile": wall,
        "compile_s_estimate": compile_s,
        "run_s": wall - compile_s,
        "rollout_steps_per_s": total_runs * n_steps / (wall - compile_s),
        "rollout_steps_per_s_including_compile": total_runs * n_steps / wall,
        "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        "seconds_per_cell": per_cell,
        "devices": [str(d) for d in jax.local_devices()],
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
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()  # fmt: skip
    if args.child:
        print(json.dumps(child(args.runs[0], args.chunk_size)))
        return 0
    results = []
    for runs in args.runs:
        load0 = os.getloadavg()
        proc = subprocess.run(
            [sys.executable, __file__, "--child", "--runs", str(runs),
             "--chunk-size", str(args.chunk_size)],
            capture_output=True, text=True, check=False,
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
            f"(compile ~{r['compile_s_estimate']:.1f} s, run {r['run_s']:.1f} s), "
            f"{r['rollout_steps_per_s']:,.0f} rollout-steps/s, peak RSS "
            f"{r['peak_rss_gib']:.2f} GiB, load {load0[0]:.2f}",
            flush=True,
        )
    import jax

    out = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax.__version__,
        },
        "targets": {
            "paper_study_900_runs_wall_s": 30,
            "90000_runs_wall_s": 300,
            "peak_memory_gib": 4,
        },
        "results": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "reproduce.json"
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
