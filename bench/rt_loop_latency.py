"""Latency of the vehicle path's MPC and of one whole controller step, on a closed loop.

The paper's crossing (``tests/rt_world.py``: AV at 8 m/s, VRU crossing at 4.5 m/s, GPS std 0.5 m,
lidar/camera/v2x stds 0.1/0.2/1.0 m), run for ``--steps`` control steps of 0.05 s, restarted
every 100 steps with a new seed. Timed with ``time.perf_counter`` (wall clock, so preemption on
a shared machine is included):

* ``mpc_warm``: ``rt.mpc.MPC.solve`` every other step (the MPC's 0.1 s grid) on that step's
  state (noisy GPS position), warm-started from the shifted previous solution;
* ``mpc_cold``: the same states from U = 0;
* ``ipopt``: ``wbjax.reference.mpc.solve_mpc_ipopt`` on the first ``--ipopt`` of those states
  (the paper's solver, for scale), with the largest |u0 - u0_ipopt| of the warm solves;
* ``step``: ``Controller.step`` (checks, fusion, tracker, MPC every 0.1 s, samples, rows,
  filter) for WB-CVaR-CBF.

Prints median / p99 / max in ms and writes ``bench/results/rt_loop_latency.json``.

    .venv/bin/python bench/rt_loop_latency.py [--steps 400] [--ipopt 100]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from _results import write

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from rt_world import World  # noqa: E402

from wbjax.rt.controller import Controller, StepInputs  # noqa: E402
from wbjax.rt.mpc import MPC, straight_lane  # noqa: E402


def _stats(ts) -> dict:
    ms = 1e3 * np.asarray(ts)
    return {
        "n": int(ms.size),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--ipopt", type=int, default=100)
    p.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "rt_loop_latency.json"
    )
    args = p.parse_args()

    ctl = Controller()
    ref = straight_lane(8.0, 0.0, ctl.config.mpc.horizon)
    warm_mpc = MPC()
    states, u_prevs, t_step, t_warm, t_cold, u0_warm, iters = [], [], [], [], [], [], []
    world = None
    for k in range(args.steps):
        if k % 100 == 0:
            world, ctl, steer = World(seed=k), Controller(), 0.0
            warm_mpc.reset()
        inputs = StepInputs(world.t, world.detections(), world.gnss(), world.feedback(steer))
        t0 = time.perf_counter()
        cmd = ctl.step(inputs)
        t_step.append(time.perf_counter() - t0)
        state = (*inputs.gnss.position, world.av.psi, world.av.v)
        u_prev = np.asarray(ctl.state.u_prev)
        world.advance([cmd.accel, cmd.steer])
        steer = cmd.steer
        if k % 2:  # the MPC replans every 0.1 s (its dt): warm start shifted by one MPC step
            continue
        t0 = time.perf_counter()
        sol = warm_mpc.solve(state, ref, u_prev)
        t_warm.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        MPC().solve(state, ref, u_prev)
        t_cold.append(time.perf_counter() - t0)
        states.append(state)
        u_prevs.append(u_prev)
        u0_warm.append(sol.u0)
        iters.append(sol.iters)

    out = {
        "command": " ".join(["bench/rt_loop_latency.py", *sys.argv[1:]]),
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load_avg": os.getloadavg(),
        },
        "mpc_warm": {**_stats(t_warm), "mean_iters": float(np.mean(iters))},
        "mpc_cold": _stats(t_cold),
        "step_wb_cvar_cbf": _stats(t_step),
    }
    if args.ipopt > 0:
        from wbjax import mpc as jmpc
        from wbjax.reference.mpc import solve_mpc_ipopt

        cfg, jref = jmpc.MPCConfig(*ctl.config.mpc), jmpc.Reference(*ref)
        t_ip, du = [], []
        for s, up, u0 in list(zip(states, u_prevs, u0_warm, strict=True))[: args.ipopt]:
            t0 = time.perf_counter()
            U, _, _ = solve_mpc_ipopt(s, jref, up, jmpc.MPCWeights(), ctl.config.vehicle, cfg)
            t_ip.append(time.perf_counter() - t0)
            du.append(float(np.abs(U[0] - u0).max()))
        out["ipopt"] = {**_stats(t_ip), "max_abs_du0_warm_vs_ipopt": max(du)}
    for name, v in out.items():
        if isinstance(v, dict) and "median_ms" in v:
            extra = {k: x for k, x in v.items() if k not in ("n", "median_ms", "p99_ms", "max_ms")}
            print(
                f"{name:18s} median {v['median_ms']:7.3f} ms  p99 {v['p99_ms']:7.3f} ms  "
                f"max {v['max_ms']:7.3f} ms  (n={v['n']}) {extra or ''}"
            )
    write(args.out, out)


if __name__ == "__main__":
    main()
