"""Throughput of every CVaR-filter solver on the same instances: JAX batched, vehicle path, IPOPT.

The problem (u in R^2, N rows): ``min 1/2 ||u - u_nom||^2 s.t. CVaR_eps(A u + b) >= 0, u in box``,
here at N = 100, eps = 0.05 (``--n``, ``--eps``). The instances are the closed-loop-like sequence of
bench/qp_rt_latency.py, walked once by the vehicle path's warm-started cutting planes
(``CvarCuts``), whose answers are the reference (see bench/_instances.py). What is measured:

* JAX, ``jax.jit(jax.vmap(wbjax.cvar_qp.solve))`` in float32 on batches of ``--batches``
  (1,000 and 10,000), and in float64 on ``--f64-batch`` (10,000) for reference. Compiled ahead of
  time (``lower().compile()``, timed and reported apart), called once untimed, then timed
  ``--repeats`` times (>= 5; 9 by default) with ``block_until_ready``, the mixes interleaved
  round-robin; solves/s = batch / median wall time, and per CPU-second = batch / median process
  CPU time (all threads: XLA uses one or two cores, depending on the graph and the load). Cold
  (``warm_u=None``) and warm (``warm_u`` = the reference answer of the previous step: each batch
  element is step t of the closed loop, so this is one control step of B loops). Four mixes
  (bench/_instances.py): ``closed_loop`` (steps 1..B, the sequence's own shares), ``feasible``
  (feasible steps only), ``infeasible20`` (20% infeasible, as in tests/qp_corpus.py) and
  ``feasible+1inf`` (the feasible batch with ONE infeasible instance). A vmapped while-loop runs
  until the slowest element is done, and the solver's least-violation loop runs for the whole
  batch as soon as one element needs it: the last two mixes show what that costs. Each row has
  the histogram of ``iters`` and the largest ``|u - u_ref|`` over feasible and infeasible
  instances.
* Vehicle path, one solve at a time over steps 1..``--rt-steps`` of the sequence: ``cuts``
  (``CvarCuts``, warm-started; timed during the reference walk), ``osqp`` (``CvarQP()``: OSQP
  set up once, warm-started, then the exact crossover) and ``osqp_raw`` (``CvarQP(refine=False)``,
  OSQP alone). Wall (``perf_counter``) and CPU (``thread_time``) time per call; solves/s =
  calls / total wall time; median / p90 / p99 latency.
* IPOPT through CasADi (``wbjax.reference.cvar_qp.solve_ipopt``, the paper's way), one at a time,
  cold, on ``--ipopt`` evenly spaced steps of the same range (NLP built before timing).
* Ratios: every path's solves/s over IPOPT's.

Everything, with the machine (platform, cpu count, versions, load average at start and end) and
the command line, goes to ``<--out>/qp.json`` (default bench/results/qp.json). The machine may be
shared: read the load average beside the numbers.

    .venv/bin/python bench/qp.py            # full run (about 2 minutes on 2 cores)
    .venv/bin/python bench/qp.py --quick    # smoke run (about 35 s)
"""

from __future__ import annotations

import argparse
import datetime
import gc
import os
import platform
import time
from pathlib import Path

import casadi
import jax
import jax.numpy as jnp
import numpy as np
import osqp
from _instances import MIXES, Pool, closed_loop_pool, mix_steps, shares
from _results import git_commit, machine, stamp, write

from wbjax import cvar_qp
from wbjax.reference.cvar_qp import solve_ipopt
from wbjax.rt.cvar_qp import CvarQP

RESULTS = Path(__file__).resolve().parent / "results"


# ------------------------------------------------------------------------------------------
# Machine and statistics
# ------------------------------------------------------------------------------------------


def machine_info() -> dict:
    """Platform, CPU count, library versions and the git commit of the tree."""
    return machine(
        processor=platform.processor() or platform.machine(),
        cpu_affinity=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        jax=jax.__version__,
        jaxlib=_version("jaxlib"),
        jax_backend=jax.default_backend(),
        jax_devices=[str(d) for d in jax.devices()],
        numpy=np.__version__,
        osqp=osqp.__version__,
        casadi=casadi.__version__,
        git_commit=git_commit(),
    )


def _version(package: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return None


def latency_stats(wall: np.ndarray, cpu: np.ndarray) -> dict:
    """Solves/s (calls over total wall time) and wall / CPU latency percentiles in microseconds."""
    out = {"solves_per_s": float(wall.size / wall.sum())}
    for name, x in (("wall", wall), ("cpu", cpu)):
        for q, key in ((50, "median"), (90, "p90"), (99, "p99"), (100, "max")):
            out[f"{name}_{key}_us"] = float(np.percentile(x, q) * 1e6)
    return out


def accuracy(u: np.ndarray, u_ref: np.ndarray, feasible_ref: np.ndarray, feasible: np.ndarray):
    """Largest ``max_i |u - u_ref|`` over feasible and over infeasible instances; flag agreement."""
    du = np.max(np.abs(np.asarray(u, float) - u_ref), axis=1)

    def worst(sel):
        return float(du[sel].max()) if np.any(sel) else None

    return {
        "max_du_feasible": worst(feasible_ref),
        "max_du_infeasible": worst(~feasible_ref),
        "n_du_over_1e-4": int(np.sum(du > 1e-4)),
        "feasible_flag_mismatches": int(np.sum(np.asarray(feasible) != feasible_ref)),
    }


def histogram(iters: np.ndarray) -> dict[str, int]:
    values, counts = np.unique(np.asarray(iters), return_counts=True)
    return {str(int(v)): int(c) for v, c in zip(values, counts, strict=True)}


# ------------------------------------------------------------------------------------------
# JAX, batched
# ------------------------------------------------------------------------------------------


def batched_solver(warm: bool):
    """``jit(vmap(solve))`` over (A, b, u_nom, warm_u); eps and the box shared by the batch."""

    def one(A, b, u_nom, warm_u, eps, u_min, u_max):
        return cvar_qp.solve(A, b, u_nom, eps, u_min, u_max, warm_u=warm_u if warm else None)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, None, None)))


def batch_args(pool: Pool, steps: np.ndarray, dtype) -> tuple:
    """Device arrays for a batch of steps; the warm start of step t is the answer of t - 1."""
    args = (
        pool.A[steps],
        pool.b[steps],
        pool.u_nom[steps],
        pool.u_ref[steps - 1],
        np.asarray(pool.eps),
        pool.u_min,
        pool.u_max,
    )
    return jax.block_until_ready(tuple(jnp.asarray(x, dtype) for x in args))


def time_round_robin(compiled, batches: dict[str, tuple], repeats: int):
    """One untimed call per batch, then ``repeats`` rounds of one timed call per batch.

    Interleaving the batches spreads load changes on a shared machine over all of them.
    Returns ``{name: (wall_s list, cpu_s list, last output)}``; CPU time is the process's (all
    threads), so it excludes time the process waited for a core.
    """
    sols = {name: jax.block_until_ready(compiled(*args)) for name, args in batches.items()}
    wall = {name: [] for name in batches}
    cpu = {name: [] for name in batches}
    gc.collect()
    for _ in range(repeats):
        for name, args in batches.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            sols[name] = jax.block_until_ready(compiled(*args))
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    out = {name: (wall[name], cpu[name], sols[name]) for name in batches}
    return out


def bench_jax(pool: Pool, size: int, dtype, repeats: int, log) -> list[dict]:
    """All mixes, cold and warm, at one batch size and dtype (one compilation per start)."""
    dtype_name = jnp.dtype(dtype).name
    steps = {mix: mix_steps(pool, mix, size) for mix in MIXES}
    rows = []
    for warm in (False, True):
        start = "warm" if warm else "cold"
        batches = {mix: batch_args(pool, s, dtype) for mix, s in steps.items()}
        t0 = time.perf_counter()
        compiled = batched_solver(warm).lower(*batches["closed_loop"]).compile()
        compile_s = time.perf_counter() - t0
        log(f"  jax {dtype_name} B={size} {start}: compiled in {compile_s:.1f} s")
        timed = time_round_robin(compiled, batches, repeats)
        for mix, (wall, cpu, sol) in timed.items():
            median = float(np.median(wall))
            feas_ref = pool.feasible[steps[mix]]
            iters = np.asarray(sol.iters)
            rows.append(
                {
                    "path": "jax",
                    "dtype": dtype_name,
                    "batch": size,
                    "mix": mix,
                    "start": start,
                    "shares": shares(pool, steps[mix]),
                    "compile_s": compile_s,
                    "times_s": wall,
                    "cpu_times_s": cpu,
                    "median_s": median,
                    "solves_per_s": size / median,
                    "solves_per_cpu_s": size / float(np.median(cpu)),
                    "iters_hist": histogram(iters),
                    "iters_max": int(iters.max()),
                    "iters_max_feasible": int(iters[feas_ref].max()) if feas_ref.any() else None,
                    "iters_max_infeasible": int(iters[~feas_ref].max())
                    if (~feas_ref).any()
                    else None,
                    "converged_share": float(np.mean(np.asarray(sol.converged))),
                    **accuracy(sol.u, pool.u_ref[steps[mix]], feas_ref, np.asarray(sol.feasible)),
                }
            )
            log(f"    {mix:14s} {size / median:12,.0f} solves/s")
    return rows


# ------------------------------------------------------------------------------------------
# One at a time: vehicle path and IPOPT
# ------------------------------------------------------------------------------------------


def bench_rt(pool: Pool, rt_steps: int) -> dict[str, dict]:
    """Vehicle path over steps 1..rt_steps: cuts (from the walk) and OSQP, refined and raw."""
    steps = np.arange(1, rt_steps + 1)
    ones = np.ones(steps.size, bool)  # the walk keeps no converged flag: cuts certify or cap
    cuts = (pool.wall_s[steps], pool.cpu_s[steps], pool.u_ref[steps], pool.feasible[steps])
    out = {"cuts": _rt_row(pool, steps, *cuts, ones, pool.iters[steps])}
    for name, refine in (("osqp", True), ("osqp_raw", False)):
        qp = CvarQP(pool.A.shape[1], pool.u_min, pool.u_max, refine=refine)
        qp.solve(pool.A[0], pool.b[0], pool.u_nom[0], pool.eps)  # step 0: OSQP setup
        out[name] = _rt_row(pool, steps, *_time_calls(qp.solve, pool, steps, with_box=False))
    return out


def bench_ipopt(pool: Pool, rt_steps: int, count: int) -> dict:
    """IPOPT, cold, one at a time, on ``count`` evenly spaced steps of 1..rt_steps."""
    steps = np.unique(np.linspace(1, rt_steps, count).round().astype(int))
    solve_ipopt(pool.A[0], pool.b[0], pool.u_nom[0], pool.eps, pool.u_min, pool.u_max)  # build
    return _rt_row(pool, steps, *_time_calls(solve_ipopt, pool, steps, with_box=True))


def _time_calls(fn, pool: Pool, steps: np.ndarray, *, with_box: bool):
    """Call ``fn`` on each step in order; wall and thread-CPU seconds, u, flags, iters."""
    n = steps.size
    wall, cpu, iters = np.empty(n), np.empty(n), np.empty(n)
    us, feasible, converged = np.empty((n, 2)), np.empty(n, bool), np.empty(n, bool)
    box = (pool.u_min, pool.u_max) if with_box else ()
    gc.collect()
    for i, t in enumerate(steps):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        sol = fn(pool.A[t], pool.b[t], pool.u_nom[t], pool.eps, *box)
        wall[i] = time.perf_counter() - t0
        cpu[i] = time.thread_time() - c0
        us[i], feasible[i], converged[i], iters[i] = sol.u, sol.feasible, sol.converged, sol.iters
    return wall, cpu, us, feasible, converged, iters


def _rt_row(pool: Pool, steps, wall, cpu, us, feasible, converged, iters) -> dict:
    return {
        "count": int(steps.size),
        "shares": shares(pool, steps),
        **latency_stats(wall, cpu),
        **accuracy(us, pool.u_ref[steps], pool.feasible[steps], feasible),
        "n_not_converged": int(np.sum(~converged)),
        "iters_median": float(np.median(iters)),
        "iters_max": int(np.max(iters)),
    }


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def print_report(result: dict) -> None:
    """The tables: JAX rows, one-at-a-time rows, iteration histograms, batch-mix costs."""
    ipopt = result["one_at_a_time"].get("ipopt", {}).get("solves_per_s")
    cfg = result["config"]
    print(
        f"\nCVaR filter QP, N={cfg['n']}, eps={cfg['eps']}; load average "
        f"{' '.join(f'{x:.2f}' for x in result['load_average_start'])} (start), "
        f"{' '.join(f'{x:.2f}' for x in result['load_average_end'])} (end); "
        f"{result['machine']['cpu_count']} CPUs, jax {result['machine']['jax']} "
        f"({result['machine']['jax_backend']})"
    )
    for mix in MIXES:
        rows = [r for r in result["jax"] if r["mix"] == mix]
        if rows:
            s = rows[-1]["shares"]
            print(
                f"  mix {mix:14s} (B={rows[-1]['batch']}): slack {s['slack']:.1%}, "
                f"active {s['active']:.1%}, infeasible {s['infeasible']:.1%}"
            )
    print(
        "\nJAX jit(vmap(solve)): solves/s = batch / median wall time of "
        f"{cfg['repeats']} timed calls; per cpu-s = batch / median process CPU time (all "
        "threads);\nmax|du| = max |u - u_ref| against the cutting-plane reference, n>1e-4 = "
        "instances off by more than 1e-4, flag!= = feasible flags that disagree"
    )
    head = (
        f"{'dtype':7s} {'batch':>6s} {'mix':14s} {'start':5s} {'solves/s':>9s} {'x IPOPT':>7s} "
        f"{'median ms':>9s} {'per cpu-s':>9s} {'compile s':>9s} {'it max':>6s} "
        f"{'max|du| feas':>12s} {'max|du| inf':>11s} {'n>1e-4':>6s} {'flag!=':>6s}"
    )
    print(head)
    print("-" * len(head))
    for r in result["jax"]:
        ratio = r["solves_per_s"] / ipopt if ipopt else None
        print(
            f"{r['dtype']:7s} {r['batch']:6d} {r['mix']:14s} {r['start']:5s} "
            f"{r['solves_per_s']:9,.0f} {_fmt(ratio, '7,.0f')} {r['median_s'] * 1e3:9.2f} "
            f"{r['solves_per_cpu_s']:9,.0f} {r['compile_s']:9.1f} {r['iters_max']:6d} "
            f"{_fmt(r['max_du_feasible'], '12.1e')} {_fmt(r['max_du_infeasible'], '11.1e')} "
            f"{r['n_du_over_1e-4']:6d} {r['feasible_flag_mismatches']:6d}"
        )
    n_ipopt = result["one_at_a_time"].get("ipopt", {}).get("count", 0)
    print(
        f"\nOne at a time over the sequence, steps 1..{cfg['rt_steps']} (IPOPT: {n_ipopt} of "
        "them, evenly spaced); latency in microseconds (wall; cpu = thread time)"
    )
    head = (
        f"{'solver':8s} {'count':>6s} {'solves/s':>9s} {'x IPOPT':>7s} {'median':>8s} "
        f"{'p90':>8s} {'p99':>8s} {'max':>8s} {'cpu med':>8s} {'max|du| feas':>12s} "
        f"{'max|du| inf':>11s} {'n>1e-4':>6s} {'flag!=':>6s} {'unconv':>6s}"
    )
    print(head)
    print("-" * len(head))
    for name, r in result["one_at_a_time"].items():
        ratio = r["solves_per_s"] / ipopt if ipopt else None
        print(
            f"{name:8s} {r['count']:6d} {r['solves_per_s']:9,.1f} {_fmt(ratio, '7,.1f')} "
            f"{r['wall_median_us']:8.1f} {r['wall_p90_us']:8.1f} {r['wall_p99_us']:8.1f} "
            f"{r['wall_max_us']:8.1f} {r['cpu_median_us']:8.1f} "
            f"{_fmt(r['max_du_feasible'], '12.1e')} {_fmt(r['max_du_infeasible'], '11.1e')} "
            f"{r['n_du_over_1e-4']:6d} {r['feasible_flag_mismatches']:6d} "
            f"{r['n_not_converged']:6d}"
        )
    print("\nIteration histograms (iters: count), JAX")
    for r in result["jax"]:
        hist = " ".join(f"{k}:{v}" for k, v in r["iters_hist"].items())
        print(f"  {r['dtype']:7s} {r['batch']:6d} {r['mix']:14s} {r['start']:5s} {hist}")
    print("\nBatch-mix cost: solves/s relative to the feasible-only batch (same dtype, B, start)")
    for key, feas in _by_setting(result["jax"]).items():
        rel = "  ".join(
            f"{r['mix']} {r['solves_per_s'] / feas['solves_per_s']:.2f}"
            for r in result["jax"]
            if (r["dtype"], r["batch"], r["start"]) == key and r["mix"] != "feasible"
        )
        print(f"  {key[0]:7s} {key[1]:6d} {key[2]:5s} {rel}")


def _by_setting(rows: list[dict]) -> dict[tuple, dict]:
    return {(r["dtype"], r["batch"], r["start"]): r for r in rows if r["mix"] == "feasible"}


# ------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="samples per instance")
    ap.add_argument("--eps", type=float, default=0.05, help="CVaR risk level")
    ap.add_argument("--batches", type=int, nargs="+", default=None, help="float32 batch sizes")
    ap.add_argument("--f64-batch", type=int, default=None, help="float64 batch size")
    ap.add_argument("--no-f64", action="store_true", help="skip the float64 rows")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per row (>= 5)")
    ap.add_argument("--rt-steps", type=int, default=None, help="vehicle-path sequence length")
    ap.add_argument("--ipopt", type=int, default=None, help="IPOPT subsample size")
    ap.add_argument("--no-ipopt", action="store_true", help="skip IPOPT")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="small sizes: a smoke run")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder for qp.json")
    args = ap.parse_args(argv)
    quick = {"batches": [1000], "f64_batch": 1000, "repeats": 5, "rt_steps": 500, "ipopt": 20}
    full = {"batches": [1000, 10000], "f64_batch": 10000, "repeats": 9, "rt_steps": 10000}
    defaults = quick if args.quick else {**full, "ipopt": 200}
    for key, value in defaults.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.repeats < 5:
        ap.error("--repeats must be >= 5 (the median of at least five timed calls)")
    if min(args.batches + [args.f64_batch, args.rt_steps]) < 1:
        ap.error("batch sizes and --rt-steps must be positive")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    load_start = list(os.getloadavg())
    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    t_all = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_all:6.1f} s] {msg}", flush=True)

    sizes = list(args.batches) + ([] if args.no_f64 else [args.f64_batch])
    biggest = max(sizes)
    log(f"walking the closed-loop sequence (N={args.n}, eps={args.eps}) with CvarCuts")
    pool = closed_loop_pool(
        args.n,
        args.eps,
        min_steps=max(biggest, args.rt_steps) + 1,
        n_feasible=biggest,
        n_infeasible=int(round(0.2 * biggest)),
        seed=args.seed,
    )
    log(f"  {pool.feasible.shape[0]} steps, {np.mean(~pool.feasible):.1%} infeasible")

    log("vehicle path, one at a time")
    one = bench_rt(pool, args.rt_steps)
    if not args.no_ipopt:
        log("IPOPT, one at a time")
        one["ipopt"] = bench_ipopt(pool, args.rt_steps, args.ipopt)

    rows = []
    for size in args.batches:
        rows += bench_jax(pool, size, jnp.float32, args.repeats, log)
    if not args.no_f64:
        jax.config.update("jax_enable_x64", True)
        rows += bench_jax(pool, args.f64_batch, jnp.float64, args.repeats, log)

    result = stamp(load_start, **{
        "started_utc": started,
        "elapsed_s": time.perf_counter() - t_all,
        "machine": machine_info(),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "pool": {
            "steps": int(pool.feasible.shape[0]),
            "shares": shares(pool, np.arange(1, pool.feasible.shape[0])),
            "reference": "CvarCuts (warm-started exact cutting planes, float64)",
        },
        "jax": rows,
        "one_at_a_time": one,
    })  # fmt: skip
    if "ipopt" in one:
        ip = one["ipopt"]["solves_per_s"]
        result["ratios_vs_ipopt"] = {
            **{k: v["solves_per_s"] / ip for k, v in one.items()},
            **{
                f"jax_{r['dtype']}_B{r['batch']}_{r['mix']}_{r['start']}": r["solves_per_s"] / ip
                for r in rows
            },
        }
    path = write(args.out / "qp.json", result, say=False)
    print_report(result)
    print(f"\nwrote {path} ({result['elapsed_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
