"""Rollout-steps per second of the three closed loops on the same scenario, in one run.

The paper's scenario ``--scenario`` (2 by default) with ``--method`` (WB-CVaR-CBF), 120 control
steps of 0.05 s per run, every run from ``rollout.run_keys(0)``:

* **reference** (the paper's stack): ``wbjax.reference.closed_loop.simulate_reference``, serial,
  numpy + IPOPT through CasADi (converged MPC every other step, the CVaR-CBF NLP every step),
  ``--ref-runs`` runs (3: ~2 s each) fed the JAX path's float32 draws (cast to float64; the
  stack itself is float64). The NLPs are built before timing (one untimed run first);
* **vehicle path** (numpy/OSQP): ``wbjax.rt.controller.Controller.step`` run serially on the
  same scenario, fed each step's true speed and heading (``VehicleFeedback``), the GPS reading
  (``GnssFix``) and the three obstacle readings (``Detection`` with the nominal covariances),
  built from the same draws, the plant ``rt.dynamics.bicycle_step``; ``--rt-runs`` runs. The
  controller differs from the batch path in details that do not change the cost per step (its
  MPC starts from the GPS position, its samples come from its own generator); the timing
  covers the whole loop (messages, step, plant), and the controller step alone is reported too;
* **JAX batch path**: ``jax.jit(vmap(simulate))`` of ``rollout.batch_simulator`` on
  ``--jax-runs`` runs (2,000) at once, in float32 (the rollout's default dtype; this process
  keeps x64 off) with 4 (the rollout's default) and 2 MPC warm iterations (``--jax-warm``, the
  latter on a quarter of the runs: at 4 the closed loop's u_safe agrees with the reference's
  to 1e-3, at 2 u_nom is up to ~1e-2 off during avoidances, see ``wbjax crossval``), and,
  unless ``--no-f64``, in float64 (4 iterations) in a subprocess with x64 on. Compiled ahead
  of time (``lower().compile()``, timed and reported apart), run once untimed, then timed
  ``--repeats`` times; steps/s = runs * 120 / median wall time.

Ratios (JAX and vehicle over the reference, JAX over the vehicle path) are printed and written,
with the machine, the load average and the command, to ``<--out>/paper_stack.json`` (default
``bench/results/paper_stack.json``). Wall-clock timings on a possibly shared machine: read the
load average beside them.

    .venv/bin/python bench/paper_stack.py           # about 4 minutes on 2 cores (load ~4)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _results import command, git_commit, machine, write

from wbjax import rollout
from wbjax.reference.closed_loop import run_noise, scenario_numpy, simulate_reference
from wbjax.rt.controller import Controller as RtController
from wbjax.rt.controller import ControllerConfig, StepInputs
from wbjax.rt.dynamics import VehicleState, bicycle_step
from wbjax.rt.messages import SENSORS, Detection, GnssFix, VehicleFeedback
from wbjax.scenarios import paper_scenario

RESULTS = Path(__file__).resolve().parent / "results"


def machine_info() -> dict:
    import casadi
    import osqp

    return machine(
        git_commit=git_commit(),
        jax=jax.__version__,
        jax_backend=jax.default_backend(),
        numpy=np.__version__,
        casadi=casadi.__version__,
        osqp=osqp.__version__,
    )


# ----------------------------------------------------------------------------- JAX batch


def jax_batch(scenario: int, method: str, runs: int, repeats: int, warm: int = 4) -> dict:
    """Compile time and steps/s of ``batch_simulator`` on ``runs`` runs (this process's dtype),
    ``warm`` iLQR iterations per MPC replan."""
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    sc = paper_scenario(scenario, dtype=dtype)
    m = rollout.method(method, dtype=dtype)
    keys = rollout.run_keys(0, runs)
    config = rollout.RolloutConfig(mpc_warm_iterations=warm)
    args = (sc, m, keys, rollout.DEFAULT_CONTROLLER_PARAMS)
    t0 = time.perf_counter()
    compiled = rollout.batch_simulator(config).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # untimed first call
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    steps = runs * config.timing.n_steps
    return {
        "dtype": jnp.dtype(dtype).name,
        "mpc_warm_iterations": warm,
        "runs": runs,
        "steps": steps,
        "compile_s": compile_s,
        "times_s": times,
        "steps_per_s": steps / float(np.median(times)),
        "success_rate": float(np.mean(np.asarray(out.success))),
    }


def jax_batch_float64(scenario: int, method: str, runs: int, repeats: int, warm: int) -> dict:
    """:func:`jax_batch` in float64: this script with ``--jax-only`` in a subprocess, x64 on."""
    cmd = [sys.executable, __file__, "--jax-only", "--scenario", str(scenario)]
    cmd += ["--method", method, "--jax-runs", str(runs), "--repeats", str(repeats)]
    cmd += ["--jax-warm", str(warm)]
    env = {**os.environ, "JAX_ENABLE_X64": "1"}
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"float64 batch run failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- serial paths


def reference_stack(scenario: int, method: str, runs: int) -> dict:
    """Serial IPOPT closed loops, runs 1..runs (run 0 untimed, builds the NLPs)."""
    sc = paper_scenario(scenario, dtype=jnp.float32)
    m = rollout.method(method)
    config = rollout.RolloutConfig()
    keys = rollout.run_keys(0, runs + 1)
    T = config.timing.n_steps
    noise = [run_noise(keys[r], T, config.samples, dtype="float32") for r in range(runs + 1)]
    simulate_reference(sc, m, keys[0], config, noise=noise[0])
    t0 = time.perf_counter()
    per_run = [
        simulate_reference(sc, m, keys[r], config, noise=noise[r]).seconds
        for r in range(1, runs + 1)
    ]
    total = time.perf_counter() - t0
    return {
        "runs": runs,
        "steps": runs * T,
        "seconds": total,
        "run_seconds": per_run,
        "steps_per_s": runs * T / total,
    }


def _inputs(sc, noise_k, state: VehicleState, t: float, steer: float, k: int) -> StepInputs:
    """Step k's messages: the readings of ``reference.closed_loop`` as typed messages."""
    pos = np.array([state.x, state.y])
    suite = sc.suite
    gps = pos + suite.gps.bias + suite.gps.std * noise_k.sensors.gps
    obs = (
        sc.obstacle[k][None, :]
        + suite.obstacle.bias
        + suite.obstacle.std * noise_k.sensors.obstacle
    )
    dets = tuple(
        Detection(name, t, obs[i], np.diag(suite.obstacle.std[i] ** 2))
        for i, name in enumerate(SENSORS)
    )
    gnss = GnssFix(t, gps, float(suite.gps.std[0]))
    feedback = VehicleFeedback(t, state.v, steer, state.psi)
    return StepInputs(t, dets, gnss, feedback)


def vehicle_path(scenario: int, method: str, runs: int) -> dict:
    """Serial ``rt.controller.Controller`` closed loops on the same scenario and draws."""
    sc32 = paper_scenario(scenario, dtype=jnp.float32)
    sc = scenario_numpy(sc32)
    config = rollout.RolloutConfig()
    T, dt = config.timing.n_steps, config.timing.dt
    keys = rollout.run_keys(0, runs + 1)
    ctl_config = ControllerConfig(
        method=method,
        sigma_gps=float(sc.suite.gps.std[0]),
        accel_std=float(rollout.DEFAULT_CONTROLLER_PARAMS.accel_std),
        v0_std=float(rollout.DEFAULT_CONTROLLER_PARAMS.init_speed_std),
    )

    def one(r: int) -> tuple[float, float, float]:
        noise = run_noise(keys[r], T, config.samples, dtype="float32")
        ctl = RtController(ctl_config._replace(seed=r))
        state, steer, t_step, d_min = VehicleState(*map(float, sc.start)), 0.0, 0.0, np.inf
        t0 = time.perf_counter()
        for k in range(T):
            nk = jax.tree.map(lambda x, k=k: x[k], noise)
            inputs = _inputs(sc, nk, state, k * dt, steer, k)
            t1 = time.perf_counter()
            cmd = ctl.step(inputs)
            t_step += time.perf_counter() - t1
            d_min = min(
                d_min, float(np.hypot(state.x - sc.obstacle[k][0], state.y - sc.obstacle[k][1]))
            )
            state = bicycle_step(state, (cmd.accel, cmd.steer), dt)
            steer = cmd.steer
        return time.perf_counter() - t0, t_step, d_min

    one(0)  # untimed: first-call costs (OSQP setup, caches)
    results = [one(r) for r in range(1, runs + 1)]
    total = sum(x[0] for x in results)
    return {
        "runs": runs,
        "steps": runs * T,
        "seconds": total,
        "controller_step_seconds": sum(x[1] for x in results),
        "steps_per_s": runs * T / total,
        "controller_steps_per_s": runs * T / sum(x[1] for x in results),
        "min_distances": [x[2] for x in results],
    }


# ----------------------------------------------------------------------------- main


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", type=int, choices=(1, 2, 3), default=2)
    p.add_argument("--method", choices=("CBF", "WB-CBF", "WB-CVaR-CBF"), default="WB-CVaR-CBF")
    p.add_argument("--ref-runs", type=int, default=3)
    p.add_argument("--rt-runs", type=int, default=10)
    p.add_argument("--jax-runs", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--jax-warm",
        default="4,2",
        help="the float32 batch's MPC warm iterations, one batch per value (the first on "
        "--jax-runs runs and also in float64, the others on a quarter of them); default: 4 (the "
        "rollout's: u_safe within 1e-3 of the reference in closed loop) and 2 (faster, u_nom "
        "up to ~1e-2 off during avoidances)",
    )
    p.add_argument("--no-f64", action="store_true", help="skip the float64 batch run")
    p.add_argument("--jax-only", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    if args.jax_only:  # the float64 subprocess: one JSON line
        warm = int(args.jax_warm.split(",")[0])
        print(json.dumps(jax_batch(args.scenario, args.method, args.jax_runs, args.repeats, warm)))
        return
    if jax.config.jax_enable_x64:
        raise SystemExit("run with JAX_ENABLE_X64 unset: the float32 batch needs x64 off")

    load_start = os.getloadavg()
    out = {
        "command": command(),
        "machine": machine_info(),
        "load_average_start": load_start,
        "scenario": args.scenario,
        "method": args.method,
        "n_steps": rollout.RolloutConfig().timing.n_steps,
    }
    print(f"scenario {args.scenario}, {args.method}; load average {load_start}")
    out["reference"] = reference_stack(args.scenario, args.method, args.ref_runs)
    print(f"reference (IPOPT, serial)   {out['reference']['steps_per_s']:10.1f} steps/s")
    out["vehicle"] = vehicle_path(args.scenario, args.method, args.rt_runs)
    v = out["vehicle"]
    print(
        f"vehicle path (rt, serial)   {v['steps_per_s']:10.1f} steps/s "
        f"(controller step alone {v['controller_steps_per_s']:.1f}/s)"
    )
    warms = [int(w) for w in args.jax_warm.split(",")]
    jax_rows = [jax_batch(args.scenario, args.method, args.jax_runs, args.repeats, warms[0])]
    extra = max(args.jax_runs // 4, 1)  # the other iteration counts on a quarter of the runs
    jax_rows += [jax_batch(args.scenario, args.method, extra, args.repeats, w) for w in warms[1:]]
    if not args.no_f64:
        jax_rows.append(
            jax_batch_float64(args.scenario, args.method, args.jax_runs, args.repeats, warms[0])
        )
    out["jax"] = jax_rows
    ref_sps, rt_sps = out["reference"]["steps_per_s"], v["steps_per_s"]
    ratios = {"vehicle_over_reference": rt_sps / ref_sps}
    for row in jax_rows:
        name = f"jax_{row['dtype']}_warm{row['mpc_warm_iterations']}"
        print(
            f"JAX batch {row['dtype']}, MPC {row['mpc_warm_iterations']} warm it., "
            f"{row['runs']} runs  {row['steps_per_s']:10.1f} steps/s "
            f"(compile {row['compile_s']:.1f} s)"
        )
        ratios[f"{name}_over_reference"] = row["steps_per_s"] / ref_sps
        ratios[f"{name}_over_vehicle"] = row["steps_per_s"] / rt_sps
    out["ratios"] = ratios
    out["load_average_end"] = os.getloadavg()
    for name, value in ratios.items():
        print(f"{name:32s} {value:10.1f}x")
    write(args.out / "paper_stack.json", out)


if __name__ == "__main__":
    main()
