"""The closed loop the paper's way: serial, float64, numpy + IPOPT through CasADi.

It replays the logic of :func:`wbjax.rollout.simulate` for one run, stage for stage, with
independent solvers, so the two can be compared run by run (``wbjax crossval``). Per control step
k (``t_k = k dt``), from the true AV state ``s_k`` and obstacle position ``o_k``:

1. **noise**: the run's draws for step k are the JAX path's own, ``rollout.step_noise(key, k)``
   (drawn with JAX once per run and handed over as numpy): the same GPS, sensor and sample
   normals as the batch path;
2. **readings** by the sensor processes' numpy twin (``wbjax.rt.sensors.SensorWorld``, the
   equations of ``wbjax.sensors.sense``): the Gauss-Markov GPS error, each obstacle sensor's
   newest arrived reading (rate, latency, frame) with its stamp and the nominal covariances
   ``diag(sigma_s^2)``; a sensor is present when its newest reading was delivered (arrived, not
   lost, made within ``detect_range``); with the default sensing, ``gps = p_k + mu_gps +
   sigma_gps z`` and ``zo_s = o_k + mu_s + sigma_s z_s`` as in the paper;
3. **fusion** by ``wbjax.rt.fusion`` (numpy): the method's rule for the filter, and the W2
   barycenter (run to its rounding floor) for the tracker, for every method; with latency
   compensation each reading is first moved to now (``wbjax.rt.tracker.compensate``);
4. **tracker**: the constant-velocity Kalman filter's numpy twin, ``wbjax.rt.tracker`` (the
   vehicle controller's), updated at each step with a measurement;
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
    ADAPTIVE_METHODS,
    COMPENSATED_METHODS,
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
    ObstacleMetrics,
    RolloutConfig,
    RunMetrics,
    StepNoise,
    Trajectory,
    obstacle_key,
    step_noise,
)
from wbjax.rt import fusion as rt_fusion
from wbjax.rt.cbf import BarrierParams, barrier_row, barrier_rows
from wbjax.rt.dynamics import BicycleParams, VehicleState, bicycle_step, input_box
from wbjax.rt.mpc import MPCWeights
from wbjax.rt.sensors import SensorDraws, SensorWorld, max_index
from wbjax.rt.tracker import compensate, track_prior, track_update
from wbjax.scenarios import CLEARANCE_SUCCESS, Scenario
from wbjax.sensors import reading_noise

__all__ = [
    "ReferenceRun",
    "run_noise",
    "sensor_draws",
    "scenario_numpy",
    "simulate_reference",
    "world_of",
]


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
        obstacles: K obstacles: ``wbjax.rollout.ObstacleMetrics`` (numpy (K,) each; ``metrics``
            is then the run-level figures, as ``KRunMetrics.run``); None for one obstacle.
    """

    metrics: RunMetrics
    trajectory: Trajectory
    mpc_status: tuple[str, ...]
    filter_status: tuple[str, ...]
    seconds: float
    obstacles: ObstacleMetrics | None = None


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


def sensor_draws(key: jax.Array, n: int, dtype: str = "float64") -> SensorDraws:
    """The sensor draws of indices ``0 .. n - 1`` (``wbjax.sensors.reading_noise``: step n's
    sensor part of ``rollout.step_noise``) as float64 numpy, for readings beyond the last step.

    ``dtype`` as for :func:`run_noise`.
    """
    if dtype not in ("float64", "float32"):
        raise ValueError(f"dtype must be 'float64' or 'float32', got {dtype!r}")
    draws = _draws_fn(dtype)(key, jnp.arange(n))
    f = lambda x: np.asarray(x, np.float64)  # noqa: E731
    return SensorDraws(f(draws.gps), f(draws.obstacle), f(draws.dropout_u))


@functools.cache
def _draws_fn(dtype: str):
    dt = jnp.dtype(dtype)
    return jax.jit(jax.vmap(lambda key, n: reading_noise(key, n, dt), (None, 0)))


def world_of(
    sc: Scenario, n_steps: int, dt: float, draws: SensorDraws, track=None, visible=None
) -> SensorWorld:
    """The numpy sensor processes of a (numpy) scenario's suite, on a run's ``draws``: of its
    obstacle, or of one obstacle of a K-obstacle scenario, ``track`` (T + 1, 2) with its
    visibility (T + 1,) (default: always visible)."""
    suite = sc.suite
    return SensorWorld(
        gps_tau=float(suite.gps_tau),
        rates=np.asarray(suite.rate, float),
        latencies=np.asarray(suite.latency, float),
        relative=np.asarray(suite.relative, bool),
        gps_bias=suite.gps.bias,
        gps_std=suite.gps.std,
        obs_bias=suite.obstacle.bias,
        obs_std=suite.obstacle.std,
        dropout=suite.dropout,
        detect_range=float(sc.detect_range),
        track=sc.obstacle if track is None else track,
        dt=dt,
        draws=draws,
        visible=visible,
    )


@functools.cache
def _noise_fn(samples: tuple[int, int], dtype: str):
    """jit(vmap over steps) of ``step_noise``, compiled once per sample shape and dtype."""
    dt = jnp.dtype(dtype)
    return jax.jit(jax.vmap(lambda key, k: step_noise(key, k, samples, dt), (None, 0)))


def _cross_track(state: VehicleState, reference: Reference, j: int) -> float:
    xr, yr, pr = reference.x[j], reference.y[j], reference.psi[j]
    return float(-np.sin(pr) * (state.x - xr) + np.cos(pr) * (state.y - yr))



def _method_parts(method: Method | str) -> tuple[str, str, np.ndarray, float, bool]:
    """(fusion, filter, weights, eps, compensate) of a ``rollout.Method`` or a method name.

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
        return fusion, filt, w / w.sum(), 0.05, method in COMPENSATED_METHODS
    filt = FILTERS[int(method.filter)]
    if filt not in REFERENCE_FILTERS:
        raise ValueError(f"the reference closed loop has no {filt!r} filter")
    return (
        FUSIONS[int(method.fusion)],
        filt,
        _np(method.weights),
        float(method.eps),
        bool(method.compensate),
    )


def simulate_reference(
    scenario: Scenario,
    method: Method | str,
    key: jax.Array,
    config: RolloutConfig = DEFAULT_ROLLOUT,
    controller: ControllerParams = DEFAULT_CONTROLLER_PARAMS,
    *,
    noise: StepNoise | None = None,
    draws: SensorDraws | None = None,
    mpc_tol: float = 1e-12,
    qp_tol: float = 1e-12,
    dtype: str = "float64",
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
        draws: the sensor draws by index when readings use indices beyond the last step (rates
            above the control rate); default: ``noise``'s, else :func:`sensor_draws` of ``key``
            in float64.
        mpc_tol, qp_tol: IPOPT tolerances of the MPC and the filter NLPs.
        dtype: K obstacles only: the dtype of the JAX run whose draws each obstacle's are
            (:func:`run_noise`); ``noise`` is then the run's (GPS and AV samples) and each
            obstacle's sensor draws and sample normals are drawn here from its key.

    **K obstacles** (``scenario.obstacle`` (T + 1, K, 2), as ``wbjax.rollout.simulate``):
    see :func:`_simulate_reference_k`; ``draws`` is not used.

    Returns:
        :class:`ReferenceRun`.
    """
    if np.ndim(scenario.obstacle) == 3:  # K obstacles
        return _simulate_reference_k(
            scenario, method, key, config, controller, noise=noise, mpc_tol=mpc_tol,
            qp_tol=qp_tol, dtype=dtype,
        )  # fmt: skip
    t_start = time.perf_counter()
    timing, cfg_mpc = config.timing, config.mpc
    params = BicycleParams(*(float(x) for x in config.params))
    u_min, u_max = input_box(params)
    fusion_name, filt, weights, eps, compensating = _method_parts(method)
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
    n_draws = max_index(np.asarray(sc.suite.rate), np.asarray(sc.suite.latency), T, timing.dt) + 1
    if draws is None:
        draws = (
            SensorDraws(*(np.asarray(x) for x in noise.sensors))
            if n_draws <= T
            else sensor_draws(key, n_draws)
        )
    world = world_of(sc, T, timing.dt, draws)
    suite = sc.suite
    gps_std = suite.gps.std

    state = VehicleState(*(float(x) for x in sc.start))
    start = state
    plan = np.zeros((H, 2))
    u_prev = np.zeros(2)
    track = None
    rec = {f: [] for f in Trajectory._fields}
    mpc_status, filter_status = [], []
    n_filter = n_active = n_infeasible = n_true_cbc = 0
    max_decel, max_lateral = 0.0, 0.0
    for k in range(T):
        pos = np.array([state.x, state.y])
        obstacle = sc.obstacle[k]
        distance = float(np.linalg.norm(pos - obstacle))
        nz = _step(noise, k)
        t = k * timing.dt

        sensed = world.step(k, pos)
        gps, readings, present = sensed.gps, sensed.obstacle, sensed.delivered
        age = np.where(present, t - sensed.stamp, 0.0)
        observed, covs = readings, sensed.cov
        if compensating:
            v_prior, Pvv_prior = track_prior(track, t, accel_std, v0_std)
            observed, covs = compensate(readings, covs, age, v_prior, Pvv_prior, accel_std)
        fused = rt_fusion.fuse(fusion_name, observed, covs, weights, present)
        wb = rt_fusion.fuse("wb", observed, covs, weights, present)
        if wb.valid:
            track = track_update(track, wb.mean, wb.cov, t, accel_std, v0_std)
        velocity = np.zeros(2) if track is None else track.x[2:].copy()

        j = k // every
        if k % every == 0:
            window = Reference(*(r[j : j + H] for r in sc.reference))
            U_init = np.concatenate([plan[1:], plan[-1:]])  # shift_warm_start
            plan, _, status = solve_mpc_ipopt(
                state, window, u_prev, mpc_weights, params, cfg_mpc, U_init, tol=mpc_tol
            )
            mpc_status.append(status)
        u_nom = plan[0].copy()

        on = filt != "none" and fused.valid and track is not None
        u_safe, feasible, status = u_nom, True, ""
        if on:
            if filt == "cvar":
                av = gps[None, :] + gps_std[None, :] * nz.av
                obs = fused.mean[None, :] + nz.obstacle @ np.linalg.cholesky(fused.cov).T
                A, b = barrier_rows(
                    av, obs, state.psi, state.v, velocity, barrier, params.wheelbase, u_nom[1]
                )
                sol = solve_ipopt(A, b, u_nom, eps, u_min, u_max, tol=qp_tol)
            else:  # point: the one-row CBF-QP (CVaR of one sample = the sample, any eps)
                a, b = barrier_row(
                    gps, state.psi, state.v, fused.mean, velocity, barrier, params.wheelbase,
                    u_nom[1],
                )  # fmt: skip
                sol = solve_ipopt(a[None, :], np.array([b]), u_nom, 0.5, u_min, u_max, tol=qp_tol)
            u_safe, feasible, status = sol.u, sol.feasible, sol.status
            if not feasible and bool(getattr(controller, "nominal_fallback", False)):
                u_safe = u_nom  # the naive fallback: u_nom when the QP is infeasible
        filter_status.append(status)
        active = on and float(np.max(np.abs(u_safe - u_nom))) > 1e-3
        a_true, b_true = barrier_row(
            pos, state.psi, state.v, obstacle, sc.obstacle_velocity[k], barrier,
            params.wheelbase, float(u_nom[1]),
        )  # fmt: skip
        true_cbc = float(a_true @ np.asarray(u_safe, float) + b_true)
        n_filter += on
        n_active += active
        n_true_cbc += active and true_cbc < 0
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
            ("velocity", velocity),
            ("u_nom", u_nom),
            ("u_safe", np.asarray(u_safe, float)),
            ("filtered", on),
            ("feasible", feasible),
            ("distance", distance),
            ("age", age),
            ("true_cbc", true_cbc),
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
        margin_violation=bool(all_d[i_min] < barrier.clearance),
        true_cbc_violations=int(n_true_cbc),
    )
    return ReferenceRun(
        metrics, traj, tuple(mpc_status), tuple(filter_status), time.perf_counter() - t_start
    )


def _simulate_reference_k(
    scenario: Scenario,
    method: Method | str,
    key: jax.Array,
    config: RolloutConfig,
    controller: ControllerParams,
    *,
    noise: StepNoise | None,
    mpc_tol: float,
    qp_tol: float,
    dtype: str = "float64",
) -> ReferenceRun:
    """:func:`simulate_reference` of a K-obstacle scenario (``obstacle`` (T + 1, K, 2)), as
    ``wbjax.rollout.simulate`` has it: obstacle ``ids[i]`` reads with the draws of
    ``rollout.obstacle_key(key, id)`` (the run's GPS; its own sample normals), through its own
    sensor processes (visibility windows: ``SensorWorld(visible=)``), held readings (fixed
    weights hold a dropped-out sensor's last reading while the obstacle is in range and
    visible), fusion and tracker; one CVaR constraint per obstacle seen (fused now and
    tracked), each over its own I x J pairs (the AV samples shared), by one IPOPT NLP
    (``solve_ipopt`` with A (K', N, 2)); the point filter one row per seen obstacle. Run-level
    figures as ``KRunMetrics.run`` (success: no contact, ``contact`` ``R_v + R_o,k``), per
    obstacle ``ObstacleMetrics``; the trajectory's per-obstacle fields have a K axis."""
    t_start = time.perf_counter()
    timing, cfg_mpc = config.timing, config.mpc
    params = BicycleParams(*(float(x) for x in config.params))
    u_min, u_max = input_box(params)
    fusion_name, filt, weights, eps, compensating = _method_parts(method)
    name = method if isinstance(method, str) else None
    hold = (name not in ADAPTIVE_METHODS) if name is not None else bool(method.hold)
    sc = scenario_numpy(scenario)
    T, H, every = timing.n_steps, cfg_mpc.horizon, timing.replan_every
    tracks, velocities = sc.obstacle, sc.obstacle_velocity  # (T + 1, K, 2)
    K = tracks.shape[1]
    clearance = np.broadcast_to(np.asarray(sc.barrier.clearance, float), (K,))
    barriers = [BarrierParams(float(c), *(float(x) for x in sc.barrier[1:])) for c in clearance]
    ids = np.arange(K) if scenario.ids is None else np.asarray(scenario.ids).astype(int)
    visible = np.ones((T + 1, K), bool) if sc.visible is None else np.asarray(sc.visible, bool)
    contact = (
        np.full(K, CLEARANCE_SUCCESS) if sc.contact is None else np.asarray(sc.contact, float)
    )
    if tracks.shape[0] < T + 1 or sc.reference.x.shape[0] < (T - 1) // every + H:
        raise ValueError(
            f"scenario arrays too short for {T} steps: obstacle {tracks.shape}, "
            f"reference {sc.reference.x.shape}"
        )
    mpc_weights = MPCWeights(*(float(x) for x in controller.mpc_weights))
    accel_std, v0_std = float(controller.accel_std), float(controller.init_speed_std)
    detect_range = float(sc.detect_range)
    if noise is None:
        noise = run_noise(key, T, config.samples, dtype)
    n_draws = max(
        T, max_index(np.asarray(sc.suite.rate), np.asarray(sc.suite.latency), T, timing.dt) + 1
    )
    run_gps = sensor_draws(key, n_draws, dtype).gps
    worlds, z_obs = [], []
    for i in range(K):
        key_i = obstacle_key(key, int(ids[i]))
        draws = sensor_draws(key_i, n_draws, dtype)._replace(gps=run_gps)
        worlds.append(world_of(sc, T, timing.dt, draws, tracks[:, i], visible[:, i]))
        z_obs.append(run_noise(key_i, T, config.samples, dtype).obstacle)  # (T, J, 2)
    gps_std = sc.suite.gps.std

    state = VehicleState(*(float(x) for x in sc.start))
    start = state
    plan = np.zeros((H, 2))
    u_prev = np.zeros(2)
    track = [None] * K
    held = np.zeros((K, 3, 2))
    held_time = np.zeros((K, 3))
    has_reading = np.zeros((K, 3), bool)
    rec = {f: [] for f in Trajectory._fields}
    mpc_status, filter_status = [], []
    n_filter = n_active = n_infeasible = n_true_cbc = 0
    max_decel, max_lateral = 0.0, 0.0
    min_k, t_min_k = np.full(K, np.inf), np.zeros(K)
    for k in range(T):
        pos = np.array([state.x, state.y])
        obstacle = tracks[k]
        distance = np.linalg.norm(pos[None, :] - obstacle, axis=1)
        t = k * timing.dt
        nz_av = noise.av[k]

        sensed = [w.step(k, pos) for w in worlds]
        gps = sensed[0].gps
        fused, velocity, watched = [], np.zeros((K, 2)), np.zeros(K, bool)
        readings, present, age = np.zeros((K, 3, 2)), np.zeros((K, 3), bool), np.zeros((K, 3))
        for i, w in enumerate(sensed):
            delivered = w.delivered
            held[i] = np.where(delivered[:, None], w.obstacle, held[i])
            held_time[i] = np.where(delivered, w.stamp, held_time[i])
            has_reading[i] |= delivered
            in_range = bool(visible[k, i]) and distance[i] <= detect_range
            p_i = (in_range & has_reading[i]) if hold else delivered
            observed = held[i] if hold else w.obstacle
            age_i = np.where(p_i, t - (held_time[i] if hold else w.stamp), 0.0)
            covs = w.cov
            if compensating:
                v_prior, Pvv_prior = track_prior(track[i], t, accel_std, v0_std)
                observed, covs = compensate(observed, covs, age_i, v_prior, Pvv_prior, accel_std)
            f_i = rt_fusion.fuse(fusion_name, observed, covs, weights, p_i)
            wb = rt_fusion.fuse("wb", observed, covs, weights, p_i)
            if wb.valid:
                track[i] = track_update(track[i], wb.mean, wb.cov, t, accel_std, v0_std)
            velocity[i] = 0.0 if track[i] is None else track[i].x[2:]
            watched[i] = f_i.valid and track[i] is not None
            fused.append(f_i)
            readings[i], present[i], age[i] = w.obstacle, p_i, age_i

        j = k // every
        if k % every == 0:
            window = Reference(*(r[j : j + H] for r in sc.reference))
            U_init = np.concatenate([plan[1:], plan[-1:]])  # shift_warm_start
            plan, _, status = solve_mpc_ipopt(
                state, window, u_prev, mpc_weights, params, cfg_mpc, U_init, tol=mpc_tol
            )
            mpc_status.append(status)
        u_nom = plan[0].copy()

        seen = np.flatnonzero(watched)
        on = filt != "none" and seen.size > 0
        u_safe, feasible, status = u_nom, True, ""
        if on:
            A, b = [], []
            for i in seen:
                if filt == "cvar":
                    av = gps[None, :] + gps_std[None, :] * nz_av
                    obs = fused[i].mean[None, :] + z_obs[i][k] @ np.linalg.cholesky(fused[i].cov).T
                    A_i, b_i = barrier_rows(
                        av, obs, state.psi, state.v, velocity[i], barriers[i], params.wheelbase,
                        u_nom[1],
                    )  # fmt: skip
                else:  # point: one row per obstacle (CVaR of one sample = the sample, any eps)
                    a_i, b_1 = barrier_row(
                        gps, state.psi, state.v, fused[i].mean, velocity[i], barriers[i],
                        params.wheelbase, u_nom[1],
                    )  # fmt: skip
                    A_i, b_i = a_i[None, :], np.array([b_1])
                A.append(A_i)
                b.append(b_i)
            e = eps if filt == "cvar" else 0.5
            sol = solve_ipopt(np.stack(A), np.stack(b), u_nom, e, u_min, u_max, tol=qp_tol)
            u_safe, feasible, status = sol.u, sol.feasible, sol.status
            if not feasible and bool(getattr(controller, "nominal_fallback", False)):
                u_safe = u_nom  # the naive fallback: u_nom when the QP is infeasible
        filter_status.append(status)
        active = on and float(np.max(np.abs(u_safe - u_nom))) > 1e-3
        true_cbc = np.zeros(K)
        for i in range(K):
            a_true, b_true = barrier_row(
                pos, state.psi, state.v, obstacle[i], velocities[k, i], barriers[i],
                params.wheelbase, float(u_nom[1]),
            )  # fmt: skip
            true_cbc[i] = float(a_true @ np.asarray(u_safe, float) + b_true)
        n_filter += on
        n_active += active
        n_true_cbc += active and bool(np.any(watched & (true_cbc < 0)))
        n_infeasible += not feasible
        max_decel = max(max_decel, -float(u_safe[0]))
        max_lateral = max(max_lateral, abs(_cross_track(state, sc.reference, j)))
        closer = distance < min_k
        min_k = np.where(closer, distance, min_k)
        t_min_k = np.where(closer, t, t_min_k)
        for name_, value in (
            ("state", np.asarray(state, float)),
            ("obstacle", obstacle),
            ("gps", gps),
            ("readings", readings),
            ("present", present),
            ("fused", np.stack([f.mean for f in fused])),
            ("velocity", velocity),
            ("u_nom", u_nom),
            ("u_safe", np.asarray(u_safe, float)),
            ("filtered", on),
            ("feasible", feasible),
            ("distance", distance),
            ("age", age),
            ("true_cbc", true_cbc),
        ):
            rec[name_].append(value)

        state = bicycle_step(state, u_safe, timing.dt, params, cfg_mpc.substeps)
        u_prev = np.asarray(u_safe, float)

    traj = Trajectory(**{f: np.asarray(v) for f, v in rec.items()})
    end = np.linalg.norm(np.array([state.x, state.y])[None, :] - tracks[T], axis=1)
    closer = end < min_k
    min_k = np.where(closer, end, min_k)
    t_min_k = np.where(closer, T * timing.dt, t_min_k)
    nearest = int(np.argmin(min_k))
    touched = min_k <= contact
    margin_k = min_k < clearance
    psi0 = sc.reference.psi[0]
    metrics = RunMetrics(
        min_distance=float(min_k[nearest]),
        t_min_distance=float(t_min_k[nearest]),
        success=not bool(np.any(touched)),
        filter_steps=int(n_filter),
        active_steps=int(n_active),
        infeasible_steps=int(n_infeasible),
        max_decel=max(max_decel, 0.0),
        max_lateral=max_lateral,
        progress=float(np.cos(psi0) * (state.x - start.x) + np.sin(psi0) * (state.y - start.y)),
        final_speed=state.v,
        margin_violation=bool(np.any(margin_k)),
        true_cbc_violations=int(n_true_cbc),
    )
    return ReferenceRun(
        metrics, traj, tuple(mpc_status), tuple(filter_status), time.perf_counter() - t_start,
        ObstacleMetrics(min_k, t_min_k, touched, margin_k),
    )  # fmt: skip


def _step(noise: StepNoise, k: int) -> StepNoise:
    """Step k of a stacked StepNoise."""
    return jax.tree.map(lambda x: x[k], noise)
