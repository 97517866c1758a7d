"""Benchmark: fused problems per second for the 2-D, 3-sensor Wasserstein-barycenter fusion.

* JAX: ``jit(vmap(barycenter))`` at batch sizes 1,000 / 10,000 / 100,000, float32 and float64,
  for both methods; compile time is reported apart; run time is the median of several repeats,
  each ended by ``block_until_ready``. The work per problem is fixed (a static step count), so
  the figures do not depend on the input values.
* numpy twin (``wbjax.rt.fusion``): one problem per call, as on the vehicle; it stops at the
  rounding floor, so random anisotropic inputs and the paper's isotropic ones are timed apart.

Writes ``bench/results/fusion.json`` (with machine info). Usage::

    .venv/bin/python bench/fusion.py [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import statistics
import time

import jax
from _results import write

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from wbjax import fusion  # noqa: E402
from wbjax.rt import fusion as rt_fusion  # noqa: E402

N_SENSORS, DIM = 3, 2
PAPER_WEIGHTS = np.array([0.4, 0.4, 0.2])


def random_problems(n: int, seed: int = 0):
    """n random anisotropic problems: means (n, 3, 2), covs (n, 3, 2, 2), weights (n, 3)."""
    rng = np.random.default_rng(seed)
    factor = rng.normal(size=(n, N_SENSORS, DIM, DIM))
    covs = factor @ np.swapaxes(factor, -1, -2) + 0.01 * np.eye(DIM)
    means = rng.normal(size=(n, N_SENSORS, DIM))
    return means, covs, rng.dirichlet(np.ones(N_SENSORS), size=n)


def paper_problem():
    """The paper's sensors: isotropic lidar / camera / v2x with std 0.1, 0.2, 1.0 m."""
    covs = np.stack([s**2 * np.eye(DIM) for s in (0.1, 0.2, 1.0)])
    return np.zeros((N_SENSORS, DIM)), covs, PAPER_WEIGHTS


def bench_jax(batch: int, dtype, method: str, repeats: int) -> dict:
    args = [jnp.asarray(x, dtype) for x in random_problems(batch)]
    fn = jax.jit(jax.vmap(lambda m, c, w: fusion.barycenter(m, c, w, method=method)))
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    run_s = statistics.median(times)
    return {
        "path": "jax",
        "method": method,
        "dtype": jnp.dtype(dtype).name,
        "batch": batch,
        "compile_s": compile_s,
        "run_s_median": run_s,
        "repeats": repeats,
        "problems_per_s": batch / run_s,
    }


def bench_rt(inputs, label: str, repeats: int) -> dict:
    """numpy twin, one problem per call; median over ``repeats`` sweeps of the inputs."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for m, c, w in inputs:
            rt_fusion.barycenter(m, c, w)
        times.append((time.perf_counter() - t0) / len(inputs))
    per_call = statistics.median(times)
    return {
        "path": "numpy",
        "method": "newton",
        "dtype": "float64",
        "inputs": label,
        "calls_per_repeat": len(inputs),
        "repeats": repeats,
        "us_per_problem": per_call * 1e6,
        "problems_per_s": 1.0 / per_call,
    }


def machine_info() -> dict:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "jax_devices": [str(d) for d in jax.devices()],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    parser.add_argument(
        "--out", type=pathlib.Path, default=pathlib.Path(__file__).parent / "results/fusion.json"
    )
    args = parser.parse_args()
    batches = (1_000, 10_000) if args.quick else (1_000, 10_000, 100_000)
    repeats = 3 if args.quick else 7
    rows = []
    print(f"{'path':6} {'method':12} {'dtype':8} {'batch':>8} {'compile s':>10} {'problems/s':>12}")
    for method in ("newton", "fixed_point"):
        for dtype in (jnp.float32, jnp.float64):
            for batch in batches:
                r = bench_jax(batch, dtype, method, repeats)
                rows.append(r)
                print(
                    f"{'jax':6} {method:12} {r['dtype']:8} {batch:8d} {r['compile_s']:10.2f} "
                    f"{r['problems_per_s']:12.4g}"
                )
    n_calls = 100 if args.quick else 500
    m, c, w = random_problems(n_calls, seed=1)
    for label, inputs in (
        ("random anisotropic", list(zip(m, c, w, strict=True))),
        ("paper isotropic", [paper_problem()] * n_calls),
    ):
        r = bench_rt(inputs, label, repeats)
        rows.append(r)
        print(
            f"{'numpy':6} {'newton':12} {'float64':8} {1:8d} {'-':>10} {r['problems_per_s']:12.4g}"
            f"   ({r['us_per_problem']:.0f} us/problem, {label})"
        )
    result = {"benchmark": "fusion", "quick": args.quick, "machine": machine_info(), "rows": rows}
    write(args.out, result)


if __name__ == "__main__":
    main()
