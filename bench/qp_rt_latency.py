"""Latency of the vehicle path's CVaR filter on a closed-loop-like sequence of instances.

A sequence of ``--steps`` filter problems at N samples (default 100, eps 0.05) that change slowly,
as at 20 Hz: one barrier row ``a0(t)`` (acceleration coefficient O(1), steering O(20)) drifting
smoothly, fresh sample noise every step (new I x J draws, as the vehicle does; ``--fixed-noise``
keeps the draws and moves them slowly instead), a margin that cycles through slack, active,
near-infeasible and infeasible, and a slowly varying u_nom. Each solve is timed with
``time.perf_counter`` around the call, including the data update (wall clock: what the loop
sees, preemption by other processes included) and with ``time.thread_time`` (CPU time of the
solving thread: the solver's own cost, free of preemption on a shared machine):

* ``cuts``: ``CvarCuts.solve`` (exact cutting planes, warm-started from the previous solution);
* ``cuts_validated``: module-level ``solve`` (input checks + cutting planes, no warm start);
* ``osqp_raw``: ``CvarQP(refine=False)`` (OSQP alone, set up once, updated, warm-started);
* ``osqp_refined``: ``CvarQP()`` (OSQP, then the exact crossover).

Prints median / p90 / p99 / max per solver in microseconds (wall and CPU), the largest distance
in u of each solver's answer from the cutting-plane answer (exact: it is checked against
solver-independent references in tests/), and writes it all to
``bench/results/qp_rt_latency.json``.

    .venv/bin/python bench/qp_rt_latency.py [--n 100] [--eps 0.05] [--steps 2000] [--seed 0]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from wbjax.rt.cvar_qp import CvarCuts, CvarQP, solve

U_MIN = np.array([-6.0, -0.5])
U_MAX = np.array([3.0, 0.5])


def sequence(n: int, steps: int, seed: int, fixed_noise: bool):
    """Yield ``(A, b, u_nom)`` for a slowly changing closed-loop-like run."""
    rng = np.random.default_rng(seed)
    h = (U_MAX - U_MIN) / 2.0
    za = rng.normal(size=(n, 2))
    zb = rng.normal(size=n)
    for t in range(steps):
        a0 = np.array([-1.5 + 0.5 * np.sin(t / 150.0), 18.0 + 6.0 * np.sin(t / 230.0)])
        scale = float(np.abs(a0) @ h)
        if not fixed_noise:
            za = rng.normal(size=(n, 2))
            zb = rng.normal(size=n)
        else:
            za = 0.995 * za + 0.1 * rng.normal(size=(n, 2))
            zb = 0.995 * zb + 0.1 * rng.normal(size=n)
        A = a0 + 0.1 * np.abs(a0) * za
        # margin cycles: slack -> active -> near-infeasible / infeasible -> back
        level = scale * (0.7 * np.cos(2.0 * np.pi * t / 500.0) + 0.25)
        b = level - A @ np.array([-1.0, 0.3]) + 0.1 * scale * zb
        u_nom = np.array([0.8 * np.sin(t / 40.0), 0.15 * np.cos(t / 55.0)])
        yield A, b, u_nom


def stats(x: np.ndarray) -> dict:
    return {
        "median_us": float(np.median(x) * 1e6),
        "p90_us": float(np.percentile(x, 90) * 1e6),
        "p99_us": float(np.percentile(x, 99) * 1e6),
        "max_us": float(np.max(x) * 1e6),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--eps", type=float, default=0.05)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fixed-noise", action="store_true")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()

    data = list(sequence(args.n, args.steps, args.seed, args.fixed_noise))
    cuts = CvarCuts(U_MIN, U_MAX)
    raw = CvarQP(args.n, U_MIN, U_MAX, refine=False)
    refined = CvarQP(args.n, U_MIN, U_MAX)
    solvers = {
        "cuts": lambda A, b, u: cuts.solve(A, b, u, args.eps),
        "cuts_validated": lambda A, b, u: solve(A, b, u, args.eps, U_MIN, U_MAX),
        "osqp_raw": lambda A, b, u: raw.solve(A, b, u, args.eps),
        "osqp_refined": lambda A, b, u: refined.solve(A, b, u, args.eps),
    }
    times = {k: np.empty(len(data)) for k in solvers}
    cpu = {k: np.empty(len(data)) for k in solvers}
    sols = {k: [] for k in solvers}
    for name, fn in solvers.items():
        fn(*data[0])  # first call: OSQP setup, caches
        gc.collect()
        for i, (A, b, u_nom) in enumerate(data):
            c0 = time.thread_time()
            t0 = time.perf_counter()
            sol = fn(A, b, u_nom)
            times[name][i] = time.perf_counter() - t0
            cpu[name][i] = time.thread_time() - c0
            sols[name].append(sol)

    ref = np.array([s.u for s in sols["cuts"]])
    feasible = np.array([s.feasible for s in sols["cuts"]])
    slack = np.array([s.iters == 1 for s in sols["cuts"]])
    result = {
        "n": args.n,
        "eps": args.eps,
        "steps": args.steps,
        "seed": args.seed,
        "fixed_noise": args.fixed_noise,
        "machine": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()),
        "cpu_count": os.cpu_count(),
        "share_slack": float(slack.mean()),
        "share_active": float((feasible & ~slack).mean()),
        "share_infeasible": float((~feasible).mean()),
        "solvers": {},
    }
    print(
        f"N={args.n} eps={args.eps} steps={args.steps}: slack {slack.mean():.0%}, "
        f"active {(feasible & ~slack).mean():.0%}, infeasible {(~feasible).mean():.0%}"
    )
    print(
        f"{'solver':16s} {'median':>8s} {'p90':>8s} {'p99':>8s} {'max':>8s}  wall (us)"
        f" | {'median':>8s} {'p90':>8s} {'p99':>8s}  cpu (us) | max|u-u_cuts|"
    )
    for name in solvers:
        s = stats(times[name])
        s["cpu"] = stats(cpu[name])
        u = np.array([x.u for x in sols[name]])
        s["max_abs_du_vs_cuts"] = float(np.max(np.abs(u - ref)))
        s["share_du_over_1e-4"] = float(np.mean(np.max(np.abs(u - ref), axis=1) > 1e-4))
        s["iters_median"] = float(np.median([x.iters for x in sols[name]]))
        s["iters_max"] = int(np.max([x.iters for x in sols[name]]))
        s["share_converged"] = float(np.mean([x.converged for x in sols[name]]))
        result["solvers"][name] = s
        c = s["cpu"]
        print(
            f"{name:16s} {s['median_us']:8.1f} {s['p90_us']:8.1f} {s['p99_us']:8.1f} "
            f"{s['max_us']:8.1f}            | {c['median_us']:8.1f} {c['p90_us']:8.1f} "
            f"{c['p99_us']:8.1f}           | {s['max_abs_du_vs_cuts']:.1e} "
            f"(>1e-4 in {s['share_du_over_1e-4']:.1%}; iters median {s['iters_median']:.0f})"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "qp_rt_latency.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
