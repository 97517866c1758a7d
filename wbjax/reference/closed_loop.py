"""The closed loop the paper's way: serial, float64, numpy + IPOPT through CasADi.

It replays the logic of :func:`wbjax.rollout.simulate` for one run, stage for stage, with
independent solvers, so the two can be compared run by run (``wbjax crossval``). Per control step
k (``t_k = k dt``), from the true AV state ``s_k`` and obstacle position ``o_k``:

1. **noise**: the run's draws for step k are the JAX path's own, ``rollout.step_noise(key, k)``
   (drawn with JAX once per run and handed over as numpy): the same GPS, sensor and sample
   normals as the batch path;
2. **readings**: ``gps = p_k + mu_gps + sigma_gps z``, ``zo_s = o_k + mu_s + sigma_s z_s`` with the
   nominal covariances ``diag(sigma_s^2)``; a sensor is present when ``u_s >= dropout_s`` and
   ``||p_k - o_k|| <= detect_range``;
3. **fusion** by ``wbjax.rt.fusion`` (numpy): the method's rule for the filter, and the W2
   barycenter (run to its rounding floor) for the tracker, for every method;
4. **tracker**: the constant-velocity Kalman filter of ``rollout._tracker_step`` (its equations,
   in numpy: :func:`tracker_step`);
5. **MPC** every ``replan_every`` steps (10 Hz): ``solve_mpc_ipopt`` from the true state on the
   reference window ``reference[j .. j + H - 1]``, ``j = k // replan_every``, ``u_prev`` the
   previous ``u_safe``, started from the shifted previous plan (zeros at k = 0) and solved to
   IPOPT's tolerance (converged; the JAX path runs a fixed number of iLQR iterations instead);
   ``u_nom`` is the plan's first input;
6. **filter** once the obstacle has been seen and the tracker started: ``cvar``: I AV samples
   ``gps + sigma_gps z_i``, J obstacle samples ``m + chol(S) z_j``, the I*J rows of
   ``wbjax.rt.cbf.barrier_rows`` and ``solve_ipopt`` (the paper's NLP: u, gamma and one slack per
   sample); ``point``: the one row at (gps, fused mean) by the same NLP with N = 1 (the CVaR of
   one sample is that sample, for any eps, so it is the one-row CBF-QP
   ``min 1/2||u - u_nom||^2 s.t. a . u + b >= 0, u in U``); ``tan delta`` linearised at
   ``u_nom``'s steering; infeasible problems return the least-violation point, flagged;
   With ``controller.nominal_fallback`` an infeasible step applies ``u_nom`` instead;
7. **plant**: ``wbjax.rt.dynamics.bicycle_step`` with ``u_safe``.

The metrics are those of :class:`wbjax.rollout.RunMetrics`, computed the same way (the final
state's distance counts). Slow by design: about two IPOPT solves per step.
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wbjax.methods import (
    FILTERS,
    FUSIONS,
    METHODS,
    PAPER_WEIGHTS,
    REFERENCE_FILTERS,
    REFERENCE_METHODS,
)
from wbjax.mpc import Reference
from wbjax.reference.cvar_qp import solve_ipopt
from wbjax.reference.mpc import solve_mpc_ipopt
from wbjax.rollout import (
    DEFAULT_CONTROLLER_PARAMS,
    DEFAULT_ROLLOUT,
    ControllerParams,
    Method,
    RolloutConfig,
    RunMetrics,
    StepNoise,
    Trajectory,
    step_noise,
)
from wbjax.rt import fusion as rt_fusion
from wbjax.rt.cbf import BarrierParams, barrier_row, barrier_rows
from wbjax.rt.dynamics import BicycleParams, VehicleState, bicycle_step, input_box
from wbjax.rt.mpc import MPCWeights
from wbjax.scenarios import CLEARANCE_SUCCESS, Scenario

__all__ = [
    "ReferenceRun",
    "Tracker",
    "run_noise",
    "scenario_numpy",
    "simulate_reference",
    "tracker_init",
    "tracker_step",
]


class Tracker(NamedTuple):
    """Constant-velocity Kalman filter state, as ``rollout._Tracker`` (numpy, float64)."""

    p: np.ndarray  # (2,)
    v: np.ndarray  # (2,)
    Ppp: np.ndarray  # (2, 2)
    Ppv: np.ndarray  # (2, 2)
    Pvv: np.ndarray  # (2, 2)
    ready: bool


class ReferenceRun(NamedTuple):
    """One reference run.

    Attributes:
        metrics: ``wbjax.rollout.RunMetrics`` of numpy scalars.
        trajectory: ``wbjax.rollout.Trajectory`` of numpy arrays (leading axis n_steps): the state
            at the start of each step, obstacle, fused mean, tracker velocity, u_nom, u_safe,
            filtered, feasible, distance.
        mpc_status: IPOPT's status per replan (n_plans,).
        filter_status: IPOPT's status per step ("" where the filter did not run).
        seconds: wall time of the run (IPOPT solves and everything else).
    """

    metrics: RunMetrics
    trajectory: Trajectory
    mpc_status: tuple[str, ...]
    filter_status: tuple[str, ...]
    seconds: float


def tracker_init() -> Tracker:
    z, Z = np.zeros(2), np.zeros((2, 2))
    return Tracker(z, z, Z, Z, Z, False)


def tracker_step(
    tr: Tracker, z, R, seen: bool, dt: float, accel_std: float, init_speed_std: float
) -> Tracker:
    """Predict over dt (white-noise acceleration), then update with ``z ~ N(p, R)`` if seen.

    ``x = (p, v)``, ``F = [[I, dt I], [0, I]]``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) I``
    with ``q = accel_std^2``; gains ``K_p = P_pp S^-1``, ``K_v = P_pv^T S^-1``, ``S = P_pp + R``.
    The first detection initialises ``p = z, v = 0, P = diag(R, init_speed_std^2 I)``; unseen
    steps only predict. The block equations of ``rollout._tracker_step``.
    """
    z, R = np.asarray(z, float), np.asarray(R, float)
    eye = np.eye(2)
    if seen and not tr.ready:
        return Tracker(z, np.zeros(2), R, np.zeros((2, 2)), init_speed_std**2 * eye, True)
    q = accel_std**2
    Ppp = tr.Ppp + dt * (tr.Ppv + tr.Ppv.T) + dt**2 * tr.Pvv + q * dt**3 / 3 * eye
    Ppv = tr.Ppv + dt * tr.Pvv + q * dt**2 / 2 * eye
    Pvv = tr.Pvv + q * dt * eye
    p = tr.p + dt * tr.v
    if not seen:
        return Tracker(p, tr.v, Ppp, Ppv, Pvv, tr.ready)
    S_inv = np.linalg.inv(Ppp + R)
    Kp, Kv = Ppp @ S_inv, Ppv.T @ S_inv
    nu = z - p
    return Tracker(
        p + Kp @ nu, tr.v + Kv @ nu, Ppp - Kp @ Ppp, Ppv - Kp @ Ppv, Pvv - Kv @ Ppv, True
    )


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def scenario_numpy(scenario: Scenario) -> Scenario:
    """The scenario's leaves as float64 numpy arrays (the same pytree structure)."""
    return jax.tree.map(_np, scenario)


def run_noise(
    key: jax.Array, n_steps: int, samples: tuple[int, int], dtype: str = "float64"
) -> StepNoise:
    """``rollout.step_noise(key, k, samples, dtype)`` for k = 0 .. n_steps - 1, as float64 numpy.

    Drawn with JAX, stacked on a leading step axis. ``dtype`` is the draws' dtype on the JAX
    path (float32 normals are a different stream from float64 ones): ``"float64"`` for a float64
    batch run (x64 mode on), ``"float32"`` to replay a float32 one.

    Raises:
        ValueError: on another dtype; RuntimeError: float64 draws with JAX's x64 mode off.
    """
    if dtype not in ("float64", "float32"):
        raise ValueError(f"dtype must be 'float64' or 'float32', got {dtype!r}")
    if dtype == "float64" and not jax.config.jax_enable_x64:
        raise RuntimeError(
            "float64 draws need JAX's x64 mode: jax.config.update('jax_enable_x64', True) first"
        )
    draws = _noise_fn(tuple(samples), dtype)(key, jnp.arange(n_steps))
    return jax.tree.map(lambda x: np.asarray(x, np.float64), draws)


@functools.cache
def _noise_fn(samples: tuple[int, int], dtype: str):
    """jit(vmap over steps) of ``step_noise``, compiled once per sample shape and dtype."""
    dt = jnp.dtype(dtype)
    return jax.jit(jax.vmap(lambda key, k: step_noise(key, k, samples, dt), (None, 0)))


def _cross_track(state: VehicleState, reference: Reference, j: int) -> float:
    xr, yr, pr = reference.x[j], reference.y[j], reference.psi[j]
    return float(-np.sin(pr) * (state.x - xr) + np.cos(pr) * (state.y - yr))


def _method_parts(method: Method | str) -> tuple[str, str, np.ndarray, float]:
    """(fusion name, filter name, weights, eps) of a ``rollout.Method`` or a method name.

    Raises:
        ValueError: on an unknown name or a filter the reference does not implement.
    """
    if isinstance(method, str):
        if method not in REFERENCE_METHODS:
            raise ValueError(
                f"method {method!r} has no reference closed loop; choose one of "
                f"{list(REFERENCE_METHODS)}"
            )
        fusion, filt = METHODS[method]
        w = np.asarray(PAPER_WEIGHTS, float)
        return fusion, filt, w / w.sum(), 0.05
    filt = FILTERS[int(method.filter)]
    if filt not in REFERENCE_FILTERS:
        raise ValueError(f"the reference closed loop has no {filt!r} filter")
    return (
        FUSIONS[int(method.fusion)],
        filt,
        _np(method.weights),
        float(method.eps),
    )


def simulate_reference(
    scenario: Scenario,
    method: Method | str,
    key: jax.Array,
    config: RolloutConfig = DEFAULT_ROLLOUT,
    controller: ControllerParams = DEFAULT_CONTROLLER_PARAMS,
    *,
    noise: StepNoise | None = None,
    mpc_tol: float = 1e-12,
    qp_tol: float = 1e-12,
) -> ReferenceRun:
    """One closed-loop run by the reference stack (see the module docstring).

    Args:
        scenario: a ``wbjax.scenarios.Scenario`` (any float dtype; used in float64).
        method: a ``wbjax.rollout.Method`` (as given to the JAX path) or a ``METHODS`` name.
        key: the run's PRNG key (``rollout.run_keys``).
        config: ``rollout.RolloutConfig`` (timing, MPC horizon, samples, vehicle); its
            ``mpc_warm_iterations``, ``qp`` and ``fusion_iters`` are JAX-solver settings and unused
            here (the reference solves to convergence).
        controller: ``rollout.ControllerParams`` (MPC weights, tracker settings).
        noise: the run's stacked ``StepNoise`` (numpy); default :func:`run_noise` of ``key``.
        mpc_tol, qp_tol: IPOPT tolerances of the MPC and the filter NLPs.

    Returns:
        :class:`ReferenceRun`.
    """
    t_start = time.perf_counter()
    timing, cfg_mpc = config.timing, config.mpc
    params = BicycleParams(*(float(x) for x in config.params))
    u_min, u_max = input_box(params)
    fusion_name, filt, weights, eps = _method_parts(method)
    sc = scenario_numpy(scenario)
    barrier = BarrierParams(*(float(x) for x in sc.barrier))
    mpc_weights = MPCWeights(*(float(x) for x in controller.mpc_weights))
    accel_std, v0_std = float(controller.accel_std), float(controller.init_speed_std)
    T, H, every = timing.n_steps, cfg_mpc.horizon, timing.replan_every
    if sc.obstacle.shape[0] < T + 1 or sc.reference.x.shape[0] < (T - 1) // every + H:
        raise ValueError(
            f"scenario arrays too short for {T} steps: obstacle {sc.obstacle.shape}, "
            f"reference {sc.reference.x.shape}"
        )
    if noise is None:
        noise = run_noise(key, T, config.samples)
    suite = sc.suite
    gps_std = suite.gps.std
    obs_cov = suite.obstacle.std[:, :, None] ** 2 * np.eye(2)

    state = VehicleState(*(float(x) for x in sc.start))
    start = state
    plan = np.zeros((H, 2))
    u_prev = np.zeros(2)
    tracker = tracker_init()
    rec = {f: [] for f in Trajectory._fields}
    mpc_status, filter_status = [], []
    n_filter = n_active = n_infeasible = 0
    max_decel, max_lateral = 0.0, 0.0
    for k in range(T):
        pos = np.array([state.x, state.y])
        obstacle = sc.obstacle[k]
        distance = float(np.linalg.norm(pos - obstacle))
        nz = _step(noise, k)

        gps = pos + suite.gps.bias + gps_std * nz.sensors.gps
        readings = (
            obstacle[None, :] + suite.obstacle.bias + suite.obstacle.std * nz.sensors.obstacle
        )
        present = (nz.sensors.dropout_u >= suite.dropout) & (distance <= float(sc.detect_range))
        fused = rt_fusion.fuse(fusion_name, readings, obs_cov, weights, present)
        wb = rt_fusion.fuse("wb", readings, obs_cov, weights, present)
        tracker = tracker_step(tracker, wb.mean, wb.cov, wb.valid, timing.dt, accel_std, v0_std)

        j = k // every
        if k % every == 0:
            window = Reference(*(r[j : j + H] for r in sc.reference))
            U_init = np.concatenate([plan[1:], plan[-1:]])  # shift_warm_start
            plan, _, status = solve_mpc_ipopt(
                state, window, u_prev, mpc_weights, params, cfg_mpc, U_init, tol=mpc_tol
            )
            mpc_status.append(status)
        u_nom = plan[0].copy()

        on = filt != "none" and fused.valid and tracker.ready
        u_safe, feasible, status = u_nom, True, ""
        if on:
            if filt == "cvar":
                av = gps[None, :] + gps_std[None, :] * nz.av
                obs = fused.mean[None, :] + nz.obstacle @ np.linalg.cholesky(fused.cov).T
                A, b = barrier_rows(
                    av, obs, state.psi, state.v, tracker.v, barrier, params.wheelbase, u_nom[1]
                )
                sol = solve_ipopt(A, b, u_nom, eps, u_min, u_max, tol=qp_tol)
            else:  # point: the one-row CBF-QP (CVaR of one sample = the sample, any eps)
                a, b = barrier_row(
                    gps, state.psi, state.v, fused.mean, tracker.v, barrier, params.wheelbase,
                    u_nom[1],
                )  # fmt: skip
                sol = solve_ipopt(a[None, :], np.array([b]), u_nom, 0.5, u_min, u_max, tol=qp_tol)
            u_safe, feasible, status = sol.u, sol.feasible, sol.status
            if not feasible and bool(getattr(controller, "nominal_fallback", False)):
                u_safe = u_nom  # the naive fallback: u_nom when the QP is infeasible
        filter_status.append(status)
        n_filter += on
        n_active += on and float(np.max(np.abs(u_safe - u_nom))) > 1e-3
        n_infeasible += not feasible
        max_decel = max(max_decel, -float(u_safe[0]))
        max_lateral = max(max_lateral, abs(_cross_track(state, sc.reference, j)))
        for name, value in (
            ("state", np.asarray(state, float)),
            ("obstacle", obstacle),
            ("gps", gps),
            ("readings", readings),
            ("present", present),
            ("fused", fused.mean),
            ("velocity", tracker.v),
            ("u_nom", u_nom),
            ("u_safe", np.asarray(u_safe, float)),
            ("filtered", on),
            ("feasible", feasible),
            ("distance", distance),
        ):
            if name in rec:
                rec[name].append(value)

        state = bicycle_step(state, u_safe, timing.dt, params, cfg_mpc.substeps)
        u_prev = np.asarray(u_safe, float)

    missing = [f for f, v in rec.items() if len(v) != T]
    if missing:
        raise RuntimeError(f"rollout.Trajectory has fields this replay does not record: {missing}")
    traj = Trajectory(**{f: np.asarray(v) for f, v in rec.items()})
    end_distance = float(np.hypot(state.x - sc.obstacle[T][0], state.y - sc.obstacle[T][1]))
    all_d = np.append(traj.distance, end_distance)
    i_min = int(np.argmin(all_d))  # first occurrence, as the strict '<' of the JAX scan
    psi0 = sc.reference.psi[0]
    metrics = RunMetrics(
        min_distance=float(all_d[i_min]),
        t_min_distance=i_min * timing.dt,
        success=bool(all_d[i_min] > CLEARANCE_SUCCESS),
        filter_steps=int(n_filter),
        active_steps=int(n_active),
        infeasible_steps=int(n_infeasible),
        max_decel=max(max_decel, 0.0),
        max_lateral=max_lateral,
        progress=float(np.cos(psi0) * (state.x - start.x) + np.sin(psi0) * (state.y - start.y)),
        final_speed=state.v,
    )
    return ReferenceRun(
        metrics, traj, tuple(mpc_status), tuple(filter_status), time.perf_counter() - t_start
    )


def _step(noise: StepNoise, k: int) -> StepNoise:
    """Step k of a stacked StepNoise."""
    return jax.tree.map(lambda x: x[k], noise)
