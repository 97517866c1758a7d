"""Cost of each method of ``methods.METHODS`` in the closed loop: seconds per 1,000 runs.

One process, one compilation (every method is traced data of the same compiled loop), then for
each repeat every method in turn on the same runs of one scenario (interleaved, so that a change
of machine load hits every method alike). Per method it prints and writes
(``bench/results/methods.json``): the fastest of the repeats (the least disturbed by other work
on the machine; the median is written too) as seconds per 1,000 runs, rollout-steps per second,
and the filter's own cost, the time above the MPC alone (``none``).

    python bench/methods.py                         # scenario 2, 1,000 runs, 7 repeats
    python bench/methods.py --scenario 3 --runs 2000 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

from _results import machine, stamp, write

HERE = Path(__file__).resolve().parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=int, default=2, choices=(1, 2, 3),
                        help="paper scenario; default: %(default)s")  # fmt: skip
    parser.add_argument(
        "--runs", type=int, default=1000, help="runs per timing; default: %(default)s"
    )
    parser.add_argument(
        "--repeats", type=int, default=7, help="timings per method; default: %(default)s"
    )
    parser.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    args = parser.parse_args()
    if args.runs < 1 or args.repeats < 1:
        parser.error("--runs and --repeats must be >= 1")

    import jax

    from wbjax import methods, rollout, scenarios, study

    scen = scenarios.paper_scenario(args.scenario)
    names = list(methods.METHODS)
    n_steps = rollout.DEFAULT_ROLLOUT.timing.n_steps
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    study.evaluate(scen, rollout.method(names[0]), n_runs=args.runs, chunk_size=args.runs)
    compile_s = time.perf_counter() - t0
    print(f"compiled and ran once in {compile_s:.1f} s (scenario {args.scenario}, "
          f"{args.runs} runs, load {load0[0]:.2f})", flush=True)  # fmt: skip
    times: dict[str, list[float]] = {name: [] for name in names}
    for rep in range(args.repeats):
        for name in names:
            t = time.perf_counter()
            study.evaluate(scen, rollout.method(name), n_runs=args.runs, chunk_size=args.runs)
            times[name].append(time.perf_counter() - t)
        print(f"repeat {rep + 1}/{args.repeats} done", flush=True)
    base = min(times["none"])
    rows = []
    for name in names:
        best, med = min(times[name]), statistics.median(times[name])
        rows.append({
            "method": name,
            "fusion_filter": list(methods.METHODS[name]),
            "seconds": times[name],
            "min_s": best,
            "median_s": med,
            "s_per_1000_runs": 1000.0 * best / args.runs,
            "median_s_per_1000_runs": 1000.0 * med / args.runs,
            "rollout_steps_per_s": args.runs * n_steps / best,
            "filter_s_per_1000_runs_above_mpc_alone": 1000.0 * (best - base) / args.runs,
        })  # fmt: skip
    head = f"{'method':<22} {'s / 1000 runs':>14} {'(median)':>9} {'rollout-steps/s':>16}"
    print(f"\n{head} {'above MPC alone':>16}")
    for r in rows:
        print(f"{r['method']:<22} {r['s_per_1000_runs']:>14.2f} "
              f"{r['median_s_per_1000_runs']:>9.2f} {r['rollout_steps_per_s']:>16,.0f} "
              f"{r['filter_s_per_1000_runs_above_mpc_alone']:>16.2f}")  # fmt: skip
    out = {
        "scenario": args.scenario,
        "runs": args.runs,
        "repeats": args.repeats,
        "compile_and_first_run_s": compile_s,
        "machine": machine(jax=jax.__version__, devices=[str(d) for d in jax.local_devices()]),
        "methods": rows,
    }
    write(args.out / "methods.json", stamp(load0, **out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
