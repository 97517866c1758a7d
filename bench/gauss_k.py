"""The Gaussian-CVaR filter batched at K = 3, 9, 27: batching rule against plain vmap (issue 20).

``gauss_cbf.solve_gaussian_cvar`` under ``vmap`` runs a batching rule (``gauss_cbf._searcher``,
``GaussOptions.compact``, the default): each member's Kelley steps, least-violation maximiser and
Newton polish run only while it needs them. ``GaussOptions(compact=False)`` is the plain vmap
(every member runs every part of every step until the slowest member stops: main's computation
before the rule). Both are compiled in this process and timed side by side, interleaved over
``--repeats`` rounds, on the same batches; every output field of both is checked to be equal bit
for bit.

Instances: ``--batch`` scenes (2,048: the study's chunk), each an AV at the origin (heading
within 0.1 rad of east, speed 4-10 m/s, GPS sigma 0.5 m) and 27 obstacles 6-30 m away within
0.8 rad of its heading, walking at 0-4.5 m/s in any direction, seen with sigma 0.2 m (as
``bench/qp_k.py``, 27 obstacles); the first-order row moments (``barrier_moments``, float64, then
float32 as the rollout runs them); the K instance of a scene is its first K obstacles, u_nom in
the box, eps 0.05. Printed per K: the share of the batch that is slack (u_nom safe: no step),
active and infeasible, and CPU time (user + system of this process, all threads) per call of
each variant, median over the rounds, and their ratio (plain / rule): on a shared machine CPU
time is far less sensitive to other jobs than wall time, which is reported too.

``--flensburg RUNS`` also times the closed loop of the CommonRoad Flensburg scenario (issue 16,
``--discs one``: 27 road users as 27 discs; the study's ``WB-Gauss-CBF`` cell, i.i.d. sensing,
float32) for RUNS runs with the rule and with the plain vmap (``rollout.solve_gaussian_cvar``
swapped for the ``compact=False`` filter while the plain program is traced), and checks that every
output of the two loops is equal bit for bit. ``--horizon`` shortens its runs.

    .venv/bin/python bench/gauss_k.py                        # -> bench/results/gauss_k.json
    .venv/bin/python bench/gauss_k.py --batch 256 --repeats 3 --flensburg 64
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _results import command, write
from qp import machine_info
from qp_k import SIGMA_GPS, SIGMA_OBS, gauss_moments  # the same scenes' noise

from wbjax import gauss_cbf, rollout, scenario_build, scenario_file

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
KS = (3, 9, 27)
U_MIN, U_MAX = np.array([-6.0, -0.5]), np.array([3.0, 0.5])
EPS = 0.05
FLENSBURG = HERE.parent / "tests" / "data" / "commonroad" / "DEU_Flensburg-10_1_T-1.xml"
PLAIN = gauss_cbf.GaussOptions(compact=False)


def scenes(batch: int, seed: int = 0) -> dict:
    """``batch`` scenes of max(KS) obstacles: positions, velocities (B, K, 2), ego, u_nom."""
    rng = np.random.default_rng(seed)
    k = max(KS)
    obstacle, velocity = np.empty((batch, k, 2)), np.empty((batch, k, 2))
    ego = np.stack([rng.uniform(-0.1, 0.1, batch), rng.uniform(4.0, 10.0, batch)], axis=1)
    u_nom = np.stack([rng.uniform(-1.0, 2.0, batch), rng.uniform(-0.2, 0.2, batch)], axis=1)
    for s in range(batch):
        gps = SIGMA_GPS * rng.normal(size=2)
        d, bearing = rng.uniform(6.0, 30.0, k), ego[s, 0] + rng.uniform(-0.8, 0.8, k)
        o = d[:, None] * np.stack([np.cos(bearing), np.sin(bearing)], axis=1)
        heading = rng.uniform(-np.pi, np.pi, k)
        v_o = rng.uniform(0.0, 4.5, k)[:, None] * np.stack([np.cos(heading), np.sin(heading)], 1)
        obstacle[s] = o + SIGMA_OBS * rng.normal(size=(k, 2)) - gps
        velocity[s] = v_o
    return dict(obstacle=obstacle, velocity=velocity, ego=ego, u_nom=u_nom)


def _timed(fn, args) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, time.process_time() - c0


def _same(a, b) -> bool:
    """Every leaf equal bit for bit (NaN where NaN)."""
    la, lb = jax.tree.leaves(jax.device_get(a)), jax.tree.leaves(jax.device_get(b))
    return len(la) == len(lb) and all(
        np.asarray(x).shape == np.asarray(y).shape
        and np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(la, lb, strict=True)
    )


def solver_rows(a) -> list[dict]:
    data = scenes(a.batch)
    M, C = gauss_moments(data)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    lo, hi, u = f32(U_MIN), f32(U_MAX), f32(data["u_nom"])

    def solver(options):
        def one(m, c, u):
            return gauss_cbf.solve_gaussian_cvar(m, c, u, jnp.float32(EPS), lo, hi, options=options)

        return jax.jit(jax.vmap(one))

    exes, args, compile_s, sols = {}, {}, {}, {}
    for k in KS:
        args[k] = (f32(M[:, :k]), f32(C[:, :k]), u)
        for name, opts in (("rule", gauss_cbf.DEFAULT_GAUSS), ("plain", PLAIN)):
            t0 = time.perf_counter()
            exes[k, name] = solver(opts).lower(*args[k]).compile()
            compile_s[k, name] = time.perf_counter() - t0
            sols[k, name] = jax.device_get(exes[k, name](*args[k]))  # untimed first call
    times = {key: ([], []) for key in exes}
    for _ in range(a.repeats):
        for k in KS:
            for name in ("rule", "plain"):
                wall, cpu = _timed(exes[k, name], args[k])
                times[k, name][0].append(wall)
                times[k, name][1].append(cpu)
    rows = []
    for k in KS:
        sol = sols[k, "rule"]
        slack = np.asarray(sol.iters) == 0
        infeasible = ~np.asarray(sol.feasible)
        row = {
            "K": k, "batch": a.batch,
            "shares": {"slack": float(np.mean(slack)), "infeasible": float(np.mean(infeasible)),
                       "active": float(np.mean(~slack & ~infeasible))},
            "max_iters": int(np.max(sol.iters)), "mean_iters": float(np.mean(sol.iters)),
            "bit_for_bit": _same(sols[k, "rule"], sols[k, "plain"]),
        }  # fmt: skip
        for name in ("rule", "plain"):
            wall, cpu = times[k, name]
            row[name] = {"cpu_s": cpu, "wall_s": wall, "compile_s": compile_s[k, name],
                         "cpu_s_median": float(np.median(cpu)),
                         "wall_s_median": float(np.median(wall))}  # fmt: skip
        row["cpu_ratio_plain_over_rule"] = (
            row["plain"]["cpu_s_median"] / row["rule"]["cpu_s_median"]
        )
        row["wall_ratio_plain_over_rule"] = (
            row["plain"]["wall_s_median"] / row["rule"]["wall_s_median"]
        )
        rows.append(row)
    return rows


def flensburg_row(a) -> dict:
    """The Flensburg WB-Gauss-CBF cell (module doc), rule against plain, ``a.flensburg`` runs."""
    import wbjax.scenario_import as si  # the optional extra (commonroad): only for this part

    with tempfile.TemporaryDirectory() as tmp:
        imported = si.build(si.read(FLENSBURG), si.ImportOptions(discs="one", horizon=a.horizon))
        spec = scenario_file.load(si.write_toml(imported, Path(tmp) / "flensburg_one.toml"))
    scen, timing = scenario_build.to_scenario(spec)
    config = rollout.DEFAULT_ROLLOUT._replace(timing=timing)
    method = rollout.method("WB-Gauss-CBF")
    keys = rollout.run_keys(0, a.flensburg)
    call = (scen, method, keys, rollout.DEFAULT_CONTROLLER_PARAMS)
    exes, compile_s = {}, {}
    plain = functools.partial(gauss_cbf.solve_gaussian_cvar, options=PLAIN)
    for name in ("rule", "plain"):
        fresh = rollout.batch_simulator.__wrapped__(config)  # a jit of its own (no cache)
        t0 = time.perf_counter()
        if name == "plain":  # the loop's filter is looked up when the program is traced
            rollout.solve_gaussian_cvar = plain
        try:
            exes[name] = fresh.lower(*call).compile()
        finally:
            rollout.solve_gaussian_cvar = gauss_cbf.solve_gaussian_cvar
        compile_s[name] = time.perf_counter() - t0
    out, times = {}, {name: ([], []) for name in exes}
    for rnd in range(a.flensburg_repeats):
        for name in ("rule", "plain"):
            t0, c0 = time.perf_counter(), time.process_time()
            res = jax.block_until_ready(exes[name](*call))
            times[name][0].append(time.perf_counter() - t0)
            times[name][1].append(time.process_time() - c0)
            if rnd == 0:
                out[name] = jax.device_get(res)
    metrics = out["rule"][0]
    row = {
        "runs": a.flensburg, "steps": int(timing.n_steps), "K": int(scen.obstacle.shape[1]),
        "bit_for_bit": _same(out["rule"], out["plain"]),
        "success_rate": float(np.mean(getattr(metrics, "run", metrics).success)),
    }  # fmt: skip
    for name in ("rule", "plain"):
        wall, cpu = times[name]
        row[name] = {"cpu_s": cpu, "wall_s": wall, "compile_s": compile_s[name],
                     "cpu_s_median": float(np.median(cpu)),
                     "wall_s_median": float(np.median(wall))}  # fmt: skip
    row["cpu_ratio_plain_over_rule"] = row["plain"]["cpu_s_median"] / row["rule"]["cpu_s_median"]
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=2048, help="instances per batch (2048)")
    p.add_argument("--repeats", type=int, default=5, help="interleaved timed rounds (5)")
    p.add_argument("--flensburg", type=int, default=0, metavar="RUNS",
                   help="also time the Flensburg Gauss cell for RUNS runs (0: not)")  # fmt: skip
    p.add_argument("--flensburg-repeats", type=int, default=1)
    p.add_argument("--horizon", type=float, default=None, help="Flensburg run length, s")
    p.add_argument("--out", type=Path, default=RESULTS / "gauss_k.json")
    a = p.parse_args(argv)
    if a.batch < 1 or a.repeats < 1 or a.flensburg < 0 or a.flensburg_repeats < 1:
        p.error("--batch, --repeats and --flensburg-repeats must be >= 1, --flensburg >= 0")
    load_start = os.getloadavg()
    rows = solver_rows(a)
    print(f"gauss_cbf.solve_gaussian_cvar, jit(vmap) over {a.batch} instances, float32: CPU s "
          f"per call, median of {a.repeats} interleaved rounds (wall in brackets)")  # fmt: skip
    for r in rows:
        sh = r["shares"]
        print(f"  K={r['K']:2d}  slack {sh['slack']:.0%} active {sh['active']:.0%} infeasible "
              f"{sh['infeasible']:.0%}  iters mean {r['mean_iters']:.2f} max {r['max_iters']}  "
              f"rule {r['rule']['cpu_s_median']:.3f} ({r['rule']['wall_s_median']:.3f})  "
              f"plain {r['plain']['cpu_s_median']:.3f} ({r['plain']['wall_s_median']:.3f})  "
              f"plain/rule CPU x{r['cpu_ratio_plain_over_rule']:.2f}  "
              f"bit for bit: {r['bit_for_bit']}")  # fmt: skip
    loop = None
    if a.flensburg:
        loop = flensburg_row(a)
        print(f"Flensburg WB-Gauss-CBF closed loop, {loop['runs']} runs of {loop['steps']} steps, "
              f"K={loop['K']}: rule {loop['rule']['cpu_s_median']:.1f} CPU s "
              f"({loop['rule']['wall_s_median']:.1f} wall), plain "
              f"{loop['plain']['cpu_s_median']:.1f} ({loop['plain']['wall_s_median']:.1f}); "
              f"plain/rule CPU x{loop['cpu_ratio_plain_over_rule']:.2f}; compile rule "
              f"{loop['rule']['compile_s']:.0f} s, plain {loop['plain']['compile_s']:.0f} s; "
              f"bit for bit: {loop['bit_for_bit']}")  # fmt: skip
    load_end = os.getloadavg()
    print(f"load average {load_start[0]:.2f} at the start, {load_end[0]:.2f} at the end")
    result = {
        "command": command(),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "load_average_start": load_start,
        "load_average_end": load_end,
        "machine": machine_info(),
        "config": {"batch": a.batch, "repeats": a.repeats, "eps": EPS, "dtype": "float32",
                   "flensburg_runs": a.flensburg, "horizon": a.horizon},
        "solver": rows,
        "flensburg": loop,
    }  # fmt: skip
    write(a.out, result, indent=1)
    ok = all(r["bit_for_bit"] for r in rows) and (loop is None or loop["bit_for_bit"])
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
