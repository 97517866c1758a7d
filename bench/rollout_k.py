"""Per-run cost of the K-obstacle closed loop against K (issue 15: no more than linear in K).

One scene family, K = 1, 2, 4, 8 pedestrians crossing a straight road from alternating sides,
3.2 m apart along it, each on the lane 0.4 s after the previous, when the nominal ego (8 m/s)
reaches it, all within the run (obstacle k the k-th of the family: the K-instance holds the
first K), every obstacle always visible: every constraint of every filter
is live at every step, the loop's most expensive case. Each K is one compiled batch simulator
(``wbjax.rollout.batch_simulator``; the K form for every K, K = 1 included); per K and method,
``--batch`` runs per call, the calls for all K interleaved over ``--repeats`` rounds so that a
change of load hits every K alike. Per (K, method) it prints and writes the median over the
rounds of the wall time and of this process's CPU time (user + system, all threads: far less
sensitive to other jobs on the machine than wall time) per run, and their ratio to K = 1::

    python bench/rollout_k.py                      # -> bench/results/rollout_k.json
    python bench/rollout_k.py --batch 64 --repeats 3 --methods WB-CVaR-CBF
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import jax
import numpy as np
from _results import machine, stamp, write

from wbjax import rollout, scenario_build, scenario_file

HERE = Path(__file__).resolve().parent
KS = (1, 2, 4, 8)


def family_document(k: int, steps: int = 140) -> dict:
    """The scenario-file document of the family's first ``k`` pedestrians (module docstring)."""
    obstacles = []
    for j in range(k):
        side = 1.0 if j % 2 == 0 else -1.0  # from the north, then the south, ...
        x = 28.0 + 3.2 * j
        t_cross = 3.5 + 0.4 * j  # at the lane centre at t_cross, walking 1.4 m/s
        y0 = side * 1.4 * t_cross
        obstacles.append(
            {
                "name": f"ped-{j}",
                "radius": 0.5,
                "waypoints": [[0.0, x, y0], [12.0, x, y0 - side * 1.4 * 12.0]],
            }
        )
    return {
        "name": f"bench-k{k}",
        "dt": 0.05,
        "steps": steps,
        "sensing": "scenario2",
        "ego": {"start": [0.0, 0.0, 0.0, 8.0]},
        "road": {"centerline": [[0.0, 0.0], [200.0, 0.0]], "speed": 8.0},
        "obstacle": obstacles,
    }


def scenario_of(k: int, steps: int):
    spec = scenario_file.parse(family_document(k, steps), f"<bench K={k}>")
    scenario, _ = scenario_build.to_scenario(spec, multi=True)
    return scenario


def _block(out) -> None:
    jax.tree.map(lambda a: a.block_until_ready(), out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=128, help="runs per call (default 128)")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rounds (default 5)")
    ap.add_argument("--steps", type=int, default=140, help="steps per run (default 140)")
    ap.add_argument("--methods", default="CBF,WB-CVaR-CBF,WB-Gauss-CBF")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "rollout_k.json")
    args = ap.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in rollout.METHODS:
            ap.error(f"--methods: unknown method {m!r}; choose from {list(rollout.METHODS)}")
    if args.batch < 1 or args.repeats < 1 or args.steps < 1:
        ap.error("--batch, --repeats and --steps must be >= 1")

    load_start = os.getloadavg()
    batch = rollout.batch_simulator(rollout.DEFAULT_ROLLOUT)
    params = rollout.DEFAULT_CONTROLLER_PARAMS
    keys = rollout.run_keys(0, args.batch)
    scenes = {k: scenario_of(k, args.steps) for k in KS}
    cells = [(k, m) for k in KS for m in methods]
    compile_s = {}
    for k in KS:  # one compilation per K (the methods are traced data)
        t0 = time.perf_counter()
        _block(batch(scenes[k], rollout.method(methods[0]), keys, params))
        compile_s[k] = time.perf_counter() - t0
        print(f"K = {k}: first call (compiles) {compile_s[k]:.1f} s", flush=True)
    wall = {c: [] for c in cells}
    cpu = {c: [] for c in cells}
    for r in range(args.repeats):
        for k, m in cells:
            meth = rollout.method(m)
            w0, c0 = time.perf_counter(), time.process_time()
            _block(batch(scenes[k], meth, keys, params))
            wall[(k, m)].append((time.perf_counter() - w0) / args.batch)
            cpu[(k, m)].append((time.process_time() - c0) / args.batch)
        print(f"round {r + 1}/{args.repeats} done, load {os.getloadavg()[0]:.1f}", flush=True)
    load_end = os.getloadavg()

    rows = []
    for m in methods:
        base_w = statistics.median(wall[(1, m)])
        base_c = statistics.median(cpu[(1, m)])
        for k in KS:
            w, c = statistics.median(wall[(k, m)]), statistics.median(cpu[(k, m)])
            rows.append(
                {
                    "method": m,
                    "K": k,
                    "wall_ms_per_run": 1e3 * w,
                    "cpu_ms_per_run": 1e3 * c,
                    "wall_ratio_to_k1": w / base_w,
                    "cpu_ratio_to_k1": c / base_c,
                    "linear_in_k": bool(c / base_c <= k),
                }
            )
    print(
        f"\n{args.batch} runs x {args.steps} steps per call, median of {args.repeats} rounds; "
        f"load average {load_start[0]:.1f} at the start, {load_end[0]:.1f} at the end"
    )
    print("| method | K | wall ms / run | CPU ms / run | CPU ratio to K = 1 | wall ratio |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['method']} | {row['K']} | {row['wall_ms_per_run']:.2f} | "
            f"{row['cpu_ms_per_run']:.2f} | {row['cpu_ratio_to_k1']:.2f} | "
            f"{row['wall_ratio_to_k1']:.2f} |"
        )
    print("compilation (s): " + ", ".join(f"K = {k}: {compile_s[k]:.1f}" for k in KS))
    result = {
        "rows": rows,
        "compile_s": {str(k): v for k, v in compile_s.items()},
        "batch": args.batch,
        "repeats": args.repeats,
        "steps": args.steps,
        "load_average_end": list(load_end),
        "machine": machine(jax=jax.__version__, devices=[str(d) for d in jax.devices()]),
        "raw_wall_s_per_run": {f"{k}/{m}": wall[(k, m)] for k, m in cells},
        "raw_cpu_s_per_run": {f"{k}/{m}": cpu[(k, m)] for k, m in cells},
    }
    write(args.out, stamp(load_start, **result))
    return 0 if all(np.isfinite([r["cpu_ms_per_run"] for r in rows])) else 1


if __name__ == "__main__":
    raise SystemExit(main())
