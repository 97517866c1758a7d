"""Where the closed loop's MPC spends its time, and whether an early exit can pay under vmap.

The problems are the replans of a closed-loop recording of the paper's scenario 2 (WB-CVaR-CBF,
``--runs`` runs, float32): the chain of plans is replayed along the recorded trajectory (as in
``test_rollout.test_closed_loop_mpc_accuracy``), which gives every replan's state, previous input,
reference window and warm start (the shifted previous plan with its feedback gains).

1. **Cost of one solve** at ``mpc_warm_iterations`` (4) in a vmapped float32 batch of ``--batch``
   of those problems (this process's CPU time per call, the median of ``--repeats``, the
   variants alternated), and its split: ``solve_mpc`` at 0..4 iterations (0: the warm start's
   two rollouts and costs; the slope: one iteration), the Jacobians alone (``jacfwd`` of the RK4
   map over the H stages), the line search's two forward rollouts alone; the backward scan is the
   iteration's rest. Beside it, the same solve with ``layout="scalar"`` (issue 20).
2. **Iterations to converge**: for every replan, ``solve_mpc`` at n = 0..8 iterations (float32,
   from the same warm start) against a float64 solve run to convergence (30 iterations); per
   tolerance ``tol`` on the step ``max |U_n - U_{n-1}|``, the iterations an early exit would run
   (capped at 4) per problem, and their max over the batch at each replan step (what a vmapped
   ``lax.while_loop`` runs), with the u0 error at the exit.

    python bench/mpc_profile.py          # -> bench/results/mpc_profile.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _results import stamp, write
from jax import lax

from wbjax import mpc, rollout, scenarios
from wbjax.dynamics import DEFAULT_PARAMS, VehicleState, bicycle_step, input_box, integrate
from wbjax.precision import x64_scope

HERE = Path(__file__).resolve().parent
CFG = rollout.RolloutConfig(record=True)
WARM = CFG.mpc_warm_iterations
H = CFG.mpc.horizon


def recording(runs: int):
    """(trajectory, scenario) of ``runs`` float32 closed-loop runs of scenario 2, WB-CVaR-CBF."""
    scen = scenarios.paper_scenario(2)
    keys = rollout.run_keys(0, runs)
    _, tr = rollout.batch_simulator(CFG)(
        scen, rollout.method("WB-CVaR-CBF"), keys, rollout.DEFAULT_CONTROLLER_PARAMS
    )
    return jax.device_get(tr), scen


def problems(tr, scen, dtype=jnp.float32):
    """Every replan of the recording: a pytree with leading axes (runs, replans)."""
    every = CFG.timing.replan_every
    ks = np.arange(0, CFG.timing.n_steps, every)
    states = jnp.asarray(tr.state[:, ks], dtype)
    u_prev = jnp.concatenate([jnp.zeros_like(tr.u_safe[:, :1]), tr.u_safe[:, ks[1:] - 1]], 1)
    u_prev = jnp.asarray(u_prev, dtype)
    reference = jax.tree.map(lambda x: jnp.asarray(x, dtype), scen.reference)

    @jax.jit
    @jax.vmap
    def chain(states, u_prev):
        def body(previous, xs):
            state, u_p, j = xs
            ref = scenarios.reference_window(reference, j, H)
            policy = mpc.shift_policy(previous)
            sol = _solve(state, ref, policy, u_p, WARM)
            return sol, (state, ref, policy, u_p)

        plan0 = mpc.zero_solution(H, dtype)
        return lax.scan(body, plan0, (states, u_prev, jnp.arange(len(ks))))[1]

    return chain(states, u_prev)


def _solve(state, ref, policy, u_p, iterations, **kw):
    return mpc.solve_mpc(
        VehicleState(*state), ref, policy.U, u_p, mpc.MPCWeights(), DEFAULT_PARAMS, CFG.mpc,
        iterations, policy=policy, residual=False, **kw,
    )  # fmt: skip


def flat(tree, n=None):
    out = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), tree)
    return out if n is None else jax.tree.map(lambda x: x[:n], out)


def cpu_time(fn, args, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t = time.process_time()
        jax.block_until_ready(fn(*args))
        out.append(time.process_time() - t)
    return out


def timed_variants(variants: dict, args, repeats: int) -> dict:
    """Median CPU seconds per call of each variant, alternated over the repeats."""
    for fn in variants.values():  # compile
        jax.block_until_ready(fn(*args))
    times = {k: [] for k in variants}
    for _ in range(repeats):
        for k, fn in variants.items():
            times[k] += cpu_time(fn, args, 1)
    return {k: statistics.median(v) for k, v in times.items()}


def stage_functions():
    """The solve's pieces alone, the same maths as ``solve_mpc``'s closures."""
    cfg, params = CFG.mpc, DEFAULT_PARAMS

    def smooth(s, u):
        return jnp.stack(integrate(VehicleState(*s), u, cfg.dt, params, cfg.substeps))

    def vehicle(s, u):
        return jnp.stack(bicycle_step(VehicleState(*s), u, cfg.dt, params, cfg.substeps))

    jac = jax.vmap(jax.jacfwd(smooth, argnums=(0, 1)))

    def forward(s0, u_prev, U_bar, X_bar, d, K, alpha):
        u_min, u_max = input_box(params, U_bar.dtype)
        P_bar = jnp.concatenate([u_prev[None], U_bar[:-1]])

        def body(carry, xs):
            s, p = carry
            u_bar, s_bar, p_bar, d_k, K_k = xs
            dz = jnp.concatenate([s - s_bar, p - p_bar])
            u = jnp.clip(u_bar + alpha * d_k + K_k @ dz, u_min, u_max)
            s_next = vehicle(s, u)
            return (s_next, u), (s_next, u)

        return lax.scan(body, (s0, u_prev), (U_bar, X_bar[:-1], P_bar, d, K))[1]

    def jac_one(state, ref, policy, u_p):
        return jac(policy.X[:-1], policy.U)

    def fwd_two(state, ref, policy, u_p):
        s0 = jnp.stack(state)
        alphas = jnp.asarray((1.0, 0.25), policy.U.dtype)
        d = 0.01 * jnp.ones_like(policy.U)
        return jax.vmap(lambda a: forward(s0, u_p, policy.U, policy.X, d, policy.K, a))(alphas)

    return jac_one, fwd_two


def profile(batch, repeats: int) -> dict:
    n_batch = batch[0].shape[0]

    def vm(fn):
        return jax.jit(jax.vmap(fn))

    variants = {
        f"solve_{n}": vm(lambda s, r, p, u, n=n: _solve(s, r, p, u, n)) for n in range(WARM + 1)
    }
    for n in (0, WARM):  # issue 20's layout="scalar": its fixed part and its per-iteration cost
        variants[f"scalar_solve_{n}"] = vm(
            lambda s, r, p, u, n=n: _solve(s, r, p, u, n, layout="scalar")
        )
    jac_one, fwd_two = stage_functions()
    variants["jacobians"] = vm(jac_one)
    variants["forward_two_alphas"] = vm(fwd_two)
    med = timed_variants(variants, batch, repeats)
    per_iter = (med[f"solve_{WARM}"] - med["solve_0"]) / WARM
    backward = per_iter - med["jacobians"] - med["forward_two_alphas"]
    return {
        "batch": n_batch,
        "cpu_s_per_call_median": med,
        "solve_at_warm_iterations_s": med[f"solve_{WARM}"],
        "per_problem_us": 1e6 * med[f"solve_{WARM}"] / n_batch,
        "split_s": {
            "warm_start_policy_rollout_and_initial_rollout": med["solve_0"],
            "per_iteration": per_iter,
            "jacobians_per_iteration": med["jacobians"],
            "forward_line_search_per_iteration": med["forward_two_alphas"],
            "backward_scan_and_rest_per_iteration": backward,
        },
        "scalar_layout": {
            "solve_at_warm_iterations_s": med[f"scalar_solve_{WARM}"],
            "ratio_to_default": med[f"scalar_solve_{WARM}"] / med[f"solve_{WARM}"],
            "warm_start_s": med["scalar_solve_0"],
            "per_iteration_s": (med[f"scalar_solve_{WARM}"] - med["scalar_solve_0"]) / WARM,
        },
        "split_fraction_of_solve": {
            "warm_start": med["solve_0"] / med[f"solve_{WARM}"],
            "jacobians": WARM * med["jacobians"] / med[f"solve_{WARM}"],
            "forward": WARM * med["forward_two_alphas"] / med[f"solve_{WARM}"],
            "backward_and_rest": WARM * backward / med[f"solve_{WARM}"],
        },
    }


def convergence(probs, runs: int, n_replans: int, n_max: int = 8) -> dict:
    """Early-exit counts (module docstring, 2.)."""
    batch = flat(probs)
    Us = []
    for n in range(n_max + 1):
        fn = jax.jit(jax.vmap(lambda s, r, p, u, n=n: _solve(s, r, p, u, n).U))
        Us.append(np.asarray(fn(*batch), np.float64))
    Us = np.stack(Us, 1)  # (P, n_max + 1, H, 2)
    with x64_scope(True):
        b64 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float64), batch)
        fn = jax.jit(jax.vmap(lambda s, r, p, u: _solve(s, r, p, u, 30).u0))
        u_conv = np.asarray(fn(*b64))
    step = np.abs(np.diff(Us, axis=1)).max(axis=(2, 3))  # (P, n_max): step of iteration n
    step_u0 = np.abs(np.diff(Us[:, :, 0], axis=1)).max(axis=2)
    err = np.abs(Us[:, :, 0] - u_conv[:, None]).max(axis=2)  # (P, n_max + 1)
    out = {
        "u0_error_vs_converged_float64_by_iterations": {
            str(n): {"max": float(err[:, n].max()), "p99": float(np.quantile(err[:, n], 0.99))}
            for n in range(n_max + 1)
        },
        "early_exit": {},
    }
    for name, s in (("max_abs_dU", step), ("max_abs_du0", step_u0)):
        for tol in (1e-2, 3e-3, 1e-3, 3e-4, 1e-4):
            # iterations run: stop after the first iteration whose step is below tol, cap WARM
            below = s < tol
            first = np.where(below.any(1), below.argmax(1) + 1, n_max + 1)
            run = np.minimum(first, WARM)
            e = err[np.arange(len(run)), run]
            per_step = run.reshape(runs, n_replans).max(axis=0)  # max over the batch
            out["early_exit"][f"{name}<{tol:g}"] = {
                "mean_iterations_per_problem": float(run.mean()),
                "mean_iterations_batch_max_per_replan": float(per_step.mean()),
                "batch_max_per_replan": per_step.tolist(),
                "histogram_per_problem": np.bincount(run, minlength=WARM + 1).tolist(),
                "u0_error_max": float(e.max()),
            }
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200, help="recorded runs; default: 200")
    parser.add_argument("--batch", type=int, default=2048, help="timed batch; default: 2048")
    parser.add_argument("--repeats", type=int, default=7, help="default: %(default)s")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "mpc_profile.json")
    args = parser.parse_args()
    load0 = os.getloadavg()
    tr, scen = recording(args.runs)
    probs = problems(tr, scen)
    n_replans = probs[0].shape[1]
    batch = flat(probs, args.batch)
    prof = profile(batch, args.repeats)
    print(json.dumps(prof, indent=2))
    conv = convergence(probs, args.runs, n_replans)
    for k, v in conv["early_exit"].items():
        print(
            f"{k}: {v['mean_iterations_per_problem']:.2f} it/problem, batch max "
            f"{v['mean_iterations_batch_max_per_replan']:.2f} it/replan, u0 err "
            f"{v['u0_error_max']:.1e}"
        )
    print(json.dumps(conv["u0_error_vs_converged_float64_by_iterations"], indent=1))
    write(args.out, stamp(load0, runs=args.runs, replans_per_run=n_replans, profile=prof,
                          convergence=conv))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
