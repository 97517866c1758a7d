"""Variants of the closed loop's MPC solve, side by side on the same replans (issue 20, part 3).

The problems are ``bench/mpc_profile.py``'s (the replans of a float32 closed-loop recording of
scenario 2, WB-CVaR-CBF). Per variant of ``solve_mpc``'s options at 4 warm iterations: this
process's CPU time per vmapped call of ``--batch`` problems (median over ``--repeats`` rounds,
the variants alternated in each round), its ratio to the default, its compile time, and the
largest u0 error against a float64 solve run to convergence (30 iterations) from the same warm
start (the bar of ``test_closed_loop_mpc_accuracy``: 1e-3; the float32 rounding alone is
~1e-4 here). The early exit's gain depends on the batch (a vmapped while loop runs until its
slowest member stops): time it in the closed loop (``bench/reproduce.py --compare``), not here.
The ``scalar`` rows want a batch off multiples of 1,024 (``--batch 2000``: see
``rollout.alias_padding``); ``bench/results/mpc_variants.json`` predates them.

    python bench/mpc_variants.py          # -> bench/results/mpc_variants.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from mpc_profile import WARM, _solve, flat, problems, recording

from wbjax.precision import x64_scope

HERE = Path(__file__).resolve().parent

VARIANTS = {
    "default": {},
    "line_search_1": {"line_search": (1.0,)},
    "unroll_scans": {"unroll": True},
    "unroll_iterations": {"unroll_iterations": True},
    "unroll_all": {"unroll": True, "unroll_iterations": True},
    "unroll_scans_line_search_1": {"unroll": True, "line_search": (1.0,)},
    "unroll_all_line_search_1": {"unroll": True, "unroll_iterations": True, "line_search": (1.0,)},
    "scalar": {"layout": "scalar"},
    "scalar_line_search_1": {"layout": "scalar", "line_search": (1.0,)},
    "scalar_tol1e-4": {"layout": "scalar", "tol": 1e-4},
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="recorded runs; default: 200")
    parser.add_argument("--batch", type=int, default=2048, help="timed batch; default: 2048")
    parser.add_argument("--repeats", type=int, default=7, help="default: %(default)s")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "mpc_variants.json")
    args = parser.parse_args()
    names = args.variants.split(",")
    load0 = os.getloadavg()
    tr, scen = recording(args.runs)
    probs = flat(problems(tr, scen))
    batch = jax.tree.map(lambda x: x[: args.batch], probs)
    with x64_scope(True):
        b64 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float64), probs)
        conv = jax.jit(jax.vmap(lambda s, r, p, u: _solve(s, r, p, u, 30).u0))
        u_conv = np.asarray(conv(*b64))
    fns, compile_s, err = {}, {}, {}
    for name in names:
        kw = VARIANTS[name]
        fn = jax.jit(jax.vmap(lambda s, r, p, u, kw=kw: _solve(s, r, p, u, WARM, **kw).u0))
        t = time.perf_counter()
        fn = fn.lower(*batch).compile()
        compile_s[name] = time.perf_counter() - t
        fns[name] = fn
        whole = jax.jit(jax.vmap(lambda s, r, p, u, kw=kw: _solve(s, r, p, u, WARM, **kw).u0))
        u0 = np.asarray(whole(*probs), np.float64)
        err[name] = float(np.abs(u0 - u_conv).max())
    times = {n: [] for n in names}
    for _ in range(args.repeats):
        for n in names:
            t = time.process_time()
            jax.block_until_ready(fns[n](*batch))
            times[n].append(time.process_time() - t)
    med = {n: statistics.median(v) for n, v in times.items()}
    rows = {}
    for n in names:
        rows[n] = {
            "options": {k: list(v) if isinstance(v, tuple) else v for k, v in VARIANTS[n].items()},
            "cpu_s_per_call": med[n],
            "ratio_to_default": med[n] / med[names[0]],
            "compile_s": compile_s[n],
            "u0_error_vs_converged_max": err[n],
        }
        print(
            f"{n:28s} {1e3 * med[n]:8.2f} ms  x{med[n] / med[names[0]]:.3f}  compile "
            f"{compile_s[n]:5.1f} s  u0 err {err[n]:.2e}"
        )
    out = {
        "command": "python bench/mpc_variants.py " + " ".join(sys.argv[1:]),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count()},
        "load_average_start": load0,
        "load_average_end": os.getloadavg(),
        "batch": args.batch,
        "problems_for_error": int(probs[0].shape[0]),
        "warm_iterations": WARM,
        "variants": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
