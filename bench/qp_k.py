"""Cost of the filters against the number of CVaR constraints K (one per obstacle): K = 1, 2, 4, 8.

Instances: ``--scenes`` scenes (6,000 by default), each an AV at the origin (heading within
0.1 rad of east, speed 4-10 m/s, GPS sigma 0.5 m) and 8 obstacles 6-30 m away within 0.8 rad of
its heading, walking at 0-4.5 m/s in any direction, each seen by one 0.2 m sensor. Per obstacle
the I x J = 10 x 10 barrier rows at the sampled AV and obstacle positions
(``wbjax.rt.cbf.barrier_rows``, steering linearised at u_nom's); the K-constraint instance of a
scene is its first K obstacles (nested: K = 8 contains K = 4), u_nom drawn in the box, eps 0.05.
So the K rows compared share their instances, and more obstacles make more constraints active,
as they would on a street.

Every K is timed on four batches of ``--batch`` instances (500): ``mix`` (the first scenes, their
own shares of the categories), ``slack`` (u_nom already safe against all K constraints),
``active`` (feasible, u_nom unsafe) and ``infeasible`` (no box point meets all K), the category
of each scene taken from the numpy reference. More obstacles make more scenes active and
infeasible (the shares are printed), so ``mix`` mixes the solver's cost with the workload's; the
categories separate them. Measured, all in one run, the K interleaved round-robin so that the
machine's load falls on every K alike:

* ``cvar``: ``jit(vmap(wbjax.cvar_qp.solve))`` in float32 (the rollout's configuration, cold);
  K = 1 as the (N, 2) call;
* ``gauss``: ``jit(vmap(wbjax.gauss_cbf.solve_gaussian_cvar))`` in float32 on the first-order row
  moments of the same obstacles (``barrier_moments``);
* ``rt``: the vehicle path's cutting planes, ``wbjax.rt.cvar_qp.solve_cuts``, one solve at a time
  on every scene (the median per category).

Compiled ahead (compile time reported apart), run once untimed, then ``--repeats`` timed runs;
the figure is the median wall time per solve, and its ratio to K = 1; "linear" means that ratio is
at most K. Accuracy: the largest |u - u_rt| of the JAX (float32) answers against the numpy
cutting planes (float64), feasible and infeasible apart (the least-violation point is
ill-conditioned).
Results, with the machine and the load average before and after, go to
``<--out>/qp_k.json`` (default bench/results/qp_k.json).

    .venv/bin/python bench/qp_k.py            # about 10 minutes on 2 cores
    .venv/bin/python bench/qp_k.py --quick    # smoke run
"""

from __future__ import annotations

import argparse
import datetime
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _results import stamp, write
from qp import histogram, machine_info

from wbjax import cvar_qp, gauss_cbf
from wbjax.precision import x64_scope
from wbjax.rt import cbf as rt_cbf
from wbjax.rt.cvar_qp import solve_cuts

RESULTS = Path(__file__).resolve().parent / "results"
KS = (1, 2, 4, 8)
U_MIN, U_MAX = np.array([-6.0, -0.5]), np.array([3.0, 0.5])
PARAMS = rt_cbf.BarrierParams()
EPS = 0.05
SIGMA_GPS, SIGMA_OBS = 0.5, 0.2


def scenes(batch: int, seed: int = 0, i: int = 10, j: int = 10) -> dict:
    """``batch`` scenes of 8 obstacles: rows (B, 8, I J, 2), (B, 8, I J), moments, u_nom."""
    rng = np.random.default_rng(seed)
    A = np.empty((batch, max(KS), i * j, 2))
    b = np.empty((batch, max(KS), i * j))
    mean = np.empty((batch, max(KS), 2))
    vel = np.empty((batch, max(KS), 2))
    ego = np.empty((batch, 2))
    u_nom = np.stack([rng.uniform(-1.0, 2.0, batch), rng.uniform(-0.2, 0.2, batch)], axis=1)
    for s in range(batch):
        psi, v = rng.uniform(-0.1, 0.1), rng.uniform(4.0, 10.0)
        ego[s] = psi, v
        gps = SIGMA_GPS * rng.normal(size=2)
        av = gps + SIGMA_GPS * rng.normal(size=(i, 2))
        for k in range(max(KS)):
            d, bearing = rng.uniform(6.0, 30.0), psi + rng.uniform(-0.8, 0.8)
            o = d * np.array([np.cos(bearing), np.sin(bearing)])
            heading = rng.uniform(-np.pi, np.pi)
            v_o = rng.uniform(0.0, 4.5) * np.array([np.cos(heading), np.sin(heading)])
            o_hat = o + SIGMA_OBS * rng.normal(size=2)
            obs = o_hat + SIGMA_OBS * rng.normal(size=(j, 2))
            A[s, k], b[s, k] = rt_cbf.barrier_rows(av, obs, psi, v, v_o, PARAMS, 2.7, u_nom[s, 1])
            mean[s, k], vel[s, k] = o_hat - gps, v_o
    return dict(A=A, b=b, obstacle=mean, velocity=vel, ego=ego, u_nom=u_nom)


def gauss_moments(data: dict) -> tuple[np.ndarray, np.ndarray]:
    """Row moments (B, 8, 3), (B, 8, 3, 3) of every obstacle (float64, in JAX's 64-bit scope)."""
    with x64_scope():
        jparams = rt_cbf.BarrierParams(*(jnp.asarray(x, jnp.float64) for x in PARAMS))
        std = jnp.full(2, SIGMA_GPS, jnp.float64)
        cov = jnp.eye(2, dtype=jnp.float64) * SIGMA_OBS**2

        def one(o, v_o, ego, u_nom):
            return gauss_cbf.barrier_moments(jnp.zeros(2), std, o, cov, ego[0], ego[1], v_o,
                                             jparams, jnp.asarray(2.7), u_nom[1])  # fmt: skip

        per_scene = jax.vmap(one, in_axes=(0, 0, None, None))
        m, c = jax.jit(jax.vmap(per_scene))(
            *(jnp.asarray(data[f], jnp.float64) for f in ("obstacle", "velocity", "ego", "u_nom"))
        )
        assert m.dtype == jnp.float64
        return np.asarray(m), np.asarray(c)


def _timed(fn, args, repeats: int) -> tuple[list[float], list[float]]:
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall, cpu


CATEGORIES = ("mix", "slack", "active", "infeasible")
"""Batches timed per K: ``mix`` (the first B scenes: the scenes' own shares), ``slack`` (u_nom
already safe for every constraint: one evaluation), ``active`` (feasible, u_nom unsafe),
``infeasible`` (no box point meets all K constraints); categories by the numpy reference."""


def reference(data: dict, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The vehicle path's answers on every scene for K: u (S, 2), category (S,), wall s (S,)."""
    u, cat, wall = [], [], []
    for s in range(len(data["u_nom"])):
        A, b = data["A"][s, :k], data["b"][s, :k]
        t0 = time.perf_counter()
        sol = solve_cuts(A, b, data["u_nom"][s], EPS, U_MIN, U_MAX)
        wall.append(time.perf_counter() - t0)
        u.append(sol.u)
        cat.append("infeasible" if not sol.feasible else "slack" if sol.iters == 1 else "active")
    return np.array(u), np.array(cat), np.array(wall)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=500, help="instances per timed batch")
    p.add_argument("--scenes", type=int, default=6000, help="scenes drawn (categories pick)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--rounds", type=int, default=2, help="round-robin rounds over K")
    p.add_argument("--quick", action="store_true", help="batch 100 of 2,500 scenes, 5 repeats")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args(argv)
    if a.quick:
        a.batch, a.scenes, a.repeats, a.rounds = 100, 2500, 5, 1
    if a.repeats < 5:
        p.error("--repeats must be >= 5")
    load_start = os.getloadavg()
    data = scenes(a.scenes)
    M, C = gauss_moments(data)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    lo, hi = f32(U_MIN), f32(U_MAX)

    def cvar_one(A, b, u):
        return cvar_qp.solve(A, b, u, jnp.float32(EPS), lo, hi)

    def gauss_one(m, c, u):
        return gauss_cbf.solve_gaussian_cvar(m, c, u, jnp.float32(EPS), lo, hi)

    refs, picks, batches, compile_s = {}, {}, {}, {}
    for k in KS:
        u_rt, cat, wall = refs[k] = reference(data, k)
        sl = (slice(None), 0) if k == 1 else (slice(None), slice(0, k))  # K = 1: the (N, 2) call
        for c in CATEGORIES:
            idx = np.arange(a.batch) if c == "mix" else np.flatnonzero(cat == c)[: a.batch]
            if len(idx) < a.batch:
                print(f"K = {k}: only {len(idx)} {c} scenes of {a.scenes}; skipping that batch")
                continue
            picks[(k, c)] = idx
            A, b = data["A"][sl][idx], data["b"][sl][idx]
            batches[("cvar", k, c)] = (f32(A), f32(b), f32(data["u_nom"][idx]))
            batches[("gauss", k, c)] = (f32(M[sl][idx]), f32(C[sl][idx]), f32(data["u_nom"][idx]))
    exes = {}
    for (name, k, _c), args in batches.items():
        if (name, k) not in exes:
            t0 = time.perf_counter()
            fn = cvar_one if name == "cvar" else gauss_one
            exes[(name, k)] = jax.jit(jax.vmap(fn)).lower(*args).compile()
            compile_s[(name, k)] = time.perf_counter() - t0
        jax.block_until_ready(exes[(name, k)](*args))  # untimed first call
    times: dict = {key: ([], []) for key in batches}
    for _ in range(a.rounds):
        for k in KS:
            for key in [key for key in batches if key[1] == k]:
                wall, cpu = _timed(exes[key[:2]], batches[key], a.repeats)
                times[key][0].extend(wall)
                times[key][1].extend(cpu)

    rows = []
    for (name, k, c), args in batches.items():
        sol = jax.device_get(exes[(name, k)](*args))
        wall, cpu = times[(name, k, c)]
        u_rt, cat, rt_wall = refs[k]
        idx = picks[(k, c)]
        du = np.max(np.abs(np.asarray(sol.u, float) - u_rt[idx]), axis=1)
        feas = cat[idx] != "infeasible"
        rows.append({
            "solver": name, "K": k, "category": c,
            "us_per_solve": float(np.median(wall)) / a.batch * 1e6,
            "cpu_us_per_solve": float(np.median(cpu)) / a.batch * 1e6,
            "times_s": wall, "compile_s": compile_s[(name, k)],
            "iters_hist": histogram(sol.iters), "converged_share": float(np.mean(sol.converged)),
            "feasible_share": float(np.mean(sol.feasible)),
            "max_du_vs_rt_feasible": float(du[feas].max()) if feas.any() else None,
            "max_du_vs_rt_infeasible": float(du[~feas].max()) if (~feas).any() else None,
            "flag_mismatches_vs_rt": int(np.sum(np.asarray(sol.feasible) != feas)),
        })  # fmt: skip
    for k in KS:
        u_rt, cat, rt_wall = refs[k]
        for c in CATEGORIES:
            sel = np.ones(len(cat), bool) if c == "mix" else cat == c
            sel &= np.arange(len(cat)) < (a.batch if c == "mix" else len(cat))
            if sel.any():
                rows.append({"solver": "rt", "K": k, "category": c, "n": int(sel.sum()),
                             "us_per_solve": float(np.median(rt_wall[sel])) * 1e6,
                             "mean_us": float(np.mean(rt_wall[sel])) * 1e6})  # fmt: skip
    base = {(r["solver"], r["category"]): r["us_per_solve"] for r in rows if r["K"] == 1}
    for r in rows:
        ref = base.get((r["solver"], r["category"]))
        r["ratio_to_K1"] = r["us_per_solve"] / ref if ref else None
    shares = {k: {c: float(np.mean(refs[k][1] == c)) for c in CATEGORIES[1:]} for k in KS}
    linear = {
        f"{name}/{c}": all(r["ratio_to_K1"] <= r["K"] for r in rows
                           if r["solver"] == name and r["category"] == c and r["ratio_to_K1"])
        for name in ("cvar", "gauss", "rt") for c in CATEGORIES
    }  # fmt: skip
    result = stamp(load_start, **{
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": machine_info(),
        "config": {"batch": a.batch, "scenes": a.scenes, "repeats": a.repeats,
                   "rounds": a.rounds, "eps": EPS, "samples": [10, 10], "dtype": "float32"},
        "category_shares": shares,
        "rows": rows,
        "linear": linear,
    })  # fmt: skip
    print(f"filters against K: us per solve, median over {a.repeats * a.rounds} timed batches "
          f"of {a.batch} (float32; rt: one numpy solve at a time), ratio to K = 1 in brackets; "
          f"load {load_start[0]:.1f} -> {result['load_average_end'][0]:.1f}")  # fmt: skip
    for name in ("cvar", "gauss", "rt"):
        print(f"  {name}")
        for c in CATEGORIES:
            cells = []
            for k in KS:
                r = next((r for r in rows if r["solver"] == name and r["K"] == k
                          and r["category"] == c), None)  # fmt: skip
                cells.append("-" if r is None else f"{r['us_per_solve']:8.1f} "
                             f"({r['ratio_to_K1']:.2f})")  # fmt: skip
            print(
                f"    {c:10s} " + " | ".join(f"K={k}: {x}" for k, x in zip(KS, cells, strict=True))
            )
    print("  category shares of the scenes:", shares)
    print("  no more than linear in K (ratio <= K):", linear)
    write(a.out / "qp_k.json", result, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
