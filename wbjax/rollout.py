"""The closed loop: one run is a ``lax.scan`` over control steps; a batch is vmapped over keys.

Per control step k (time ``t_k = k dt``), from the true AV state and obstacle position:

1. **sensors** (``wbjax.sensors.sense``, state in the carry): the GPS reading (its error a
   Gauss-Markov process, i.i.d. with ``gps_tau = 0``) and each obstacle sensor's newest arrived
   reading with its generation stamp (rates and latencies; LiDAR and camera optionally in the
   car's frame), from the run's noise; a reading is delivered unless it was lost (dropout) or
   the obstacle was beyond ``detect_range`` when it was made;
2. **fusion** of the present readings (the method's rule: W2 barycenter, plain mean, ...); with
   latency compensation (``Method.compensate``, ``WB-CVaR-CBF-lc``) each reading is first moved
   to now by its age with the tracked velocity and its covariance inflated
   (``wbjax.tracker.compensate``); without it (the paper's methods) a reading is fused as if
   made now, whatever its age;
3. **tracker** (``wbjax.tracker``): a constant-velocity Kalman filter on the fused barycenter
   gives the obstacle velocity for ``Lf h`` (the same filter, with the same settings, for every
   method);
4. **MPC**: every ``replan_every`` steps (10 Hz), ``solve_mpc`` from the true state (heading and
   speed are odometry; the MPC does not see the obstacle) warm-started from its shifted plan
   with feedback (``mpc.shift_policy``); ``u_nom`` is the plan's current input;
5. **filter**: ``none`` passes ``u_nom``; ``point`` solves the one-row CBF-QP at the point
   estimates (GPS reading, fused mean); ``cvar`` samples I AV positions from
   ``N(gps, sigma_gps^2 I)`` and J obstacle positions from the fused Gaussian and solves the
   CVaR-CBF QP over the I*J rows (``wbjax.cvar_qp.solve``), ``tan delta`` linearised at
   ``u_nom``'s steering, warm-started at the previous command; ``gauss`` propagates the same two
   Gaussians to the barrier row to first order and solves the closed-form Gaussian-CVaR
   constraint (``wbjax.gauss_cbf``: no samples). Until the obstacle has been seen the
   filter has nothing to act on and passes ``u_nom``. An infeasible QP returns its
   least-violation action, flagged;
6. **plant**: ``bicycle_step`` with ``u_safe``;
7. **metrics**: the true distance, and at active steps the barrier condition at the true
   positions and obstacle velocity (``RunMetrics.true_cbc_violations``).

**Dropout: fixed weights or adaptive.** An obstacle sensor in range may drop out at a step
(``SensorSuite.dropout``). Every method but ``WB-CVaR-CBF-adaptive`` is a *fixed-weight* fuser
(``Method.hold``): it fuses all three sensors at their fixed weights, a sensor that dropped out
contributing its last delivered reading (zero-order hold; a sensor never yet delivered is left out
and the weights renormalised over the others). The adaptive method renormalises the weights over
the fresh readings of the step. The fused view (held or fresh) feeds both the filter and the
tracker. Beyond ``detect_range`` nothing is fused (no hold). Without dropout the two coincide, bit
for bit.

Methods are data (:class:`Method`: integer codes for the fusion rule and the filter, the sensor
weights, eps and the hold flag), not static arguments: every method runs through the same
compiled function (``lax.switch`` on the codes, which stays a real branch as long as the method
is the same for the whole batch). Common random numbers: all randomness of run r comes from its
key through :func:`step_noise`, the same for every method, so run r of every method sees the same
sensor draws and samples.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.typing import ArrayLike, DTypeLike

from wbjax import config_types
from wbjax import fusion as fusion_lib
from wbjax import tracker as tracker_lib
from wbjax.cbf import barrier_row, barrier_rows
from wbjax.cvar_qp import DEFAULT_OPTIONS, SolverOptions, solve, solve_halfspace
from wbjax.dynamics import DEFAULT_PARAMS, BicycleParams, VehicleState, bicycle_step, input_box
from wbjax.gauss_cbf import barrier_moments, solve_gaussian_cvar
from wbjax.methods import (
    ADAPTIVE_METHODS,
    COMPENSATED_METHODS,
    FILTERS,
    FUSIONS,
    METHODS,
    PAPER_WEIGHTS,
)
from wbjax.mpc import (
    MPCSolution,
    cross_track_error,
    shift_policy,
    solve_mpc,
    zero_solution,
)
from wbjax.rt.mpc import DEFAULT_CONFIG, MPCConfig, MPCWeights
from wbjax.scenarios import CLEARANCE_SUCCESS, Scenario, Timing, reference_window
from wbjax.sensors import Noise, SensorState, noise_from_normals, sense, sensing_init

Array = jax.Array

__all__ = [
    "Method",
    "method",
    "RolloutConfig",
    "DEFAULT_ROLLOUT",
    "ControllerParams",
    "DEFAULT_CONTROLLER_PARAMS",
    "StepNoise",
    "step_noise",
    "RunMetrics",
    "Trajectory",
    "simulate",
    "run_keys",
    "batch_simulator",
]

class Method(NamedTuple):
    """A method as traced data (see the module docstring).

    Attributes:
        fusion: int32 index into :data:`FUSIONS`.
        filter: int32 index into :data:`FILTERS`.
        weights: (3,) sensor weights (lidar, camera, v2x), renormalised over the fused sensors.
        eps: CVaR risk level in (0, 1) (used by the ``cvar`` and ``gauss`` filters).
        hold: bool; True: fixed weights, a dropped-out sensor's last reading is held (module doc).
        compensate: bool; True: each reading is predicted to now by its age with the tracked
            velocity, its covariance inflated, before fusion (latency compensation, module doc).
    """

    fusion: Array
    filter: Array
    weights: Array
    eps: Array
    hold: Array
    compensate: Array


def method(
    name: str,
    weights: ArrayLike = PAPER_WEIGHTS,
    eps: ArrayLike = 0.05,
    dtype: DTypeLike = jnp.float32,
    latency_compensation: bool | None = None,
) -> Method:
    """The :class:`Method` of a :data:`METHODS` name.

    Args:
        name: a :data:`METHODS` name.
        weights: sensor weights (lidar, camera, v2x), positive (renormalised).
        eps: CVaR risk level in (0, 1).
        dtype: float dtype of the weights and eps.
        latency_compensation: predict readings to now before fusion; default: on for
            :data:`COMPENSATED_METHODS`, off for the others (the paper's methods).

    Raises:
        ValueError: on an unknown name, bad weights or eps outside (0, 1).
    """
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; choose one of {list(METHODS)}")
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (3,):
        raise ValueError(f"weights must be 3 positive numbers (lidar, camera, v2x), got {weights}")
    w = np.asarray(config_types.sensor_weights(w.tolist(), normalize=True))
    e = float(eps)
    if not 0.0 < e < 1.0:
        raise ValueError(f"eps must lie in (0, 1), got {eps}")
    fusion, filt = METHODS[name]
    return Method(
        fusion=jnp.asarray(FUSIONS.index(fusion), jnp.int32),
        filter=jnp.asarray(FILTERS.index(filt), jnp.int32),
        weights=jnp.asarray(w, dtype),
        eps=jnp.asarray(e, dtype),
        hold=jnp.asarray(name not in ADAPTIVE_METHODS),
        compensate=jnp.asarray(
            name in COMPENSATED_METHODS if latency_compensation is None else latency_compensation,
            bool,
        ),
    )


class RolloutConfig(NamedTuple):
    """Static settings of the closed loop (hashable; changing one recompiles).

    Attributes:
        timing: run length, control period, MPC replanning period.
        mpc: the MPC's static config (its horizon and step).
        mpc_warm_iterations: iLQR iterations per replan from the shifted plan with feedback
            (4). Along closed-loop avoidances (steering overridden, the car ~8 m off the lane)
            u0 is then within ~3e-4 of the converged MPC's (2 iterations: ~1e-2; 3: ~3e-3);
            ``wbjax crossval`` checks the closed loop against IPOPT's. The README's "MPC"
            section has the measurements.
        samples: (I, J), AV-position and obstacle samples of the ``cvar`` filter.
        qp: the CVaR-CBF solver's static options.
        params: vehicle parameters.
        fusion_iters: Newton steps of the W2 barycenter. 0 by default: ``wbjax.sensors`` readings
            have diagonal covariances ``diag(std^2)``, which commute, so the barycenter's
            starting point ``S^1/2 = sum_s w_s C_s^1/2`` is already exact (tested); raise it for
            sensor models with rotated covariances. (10 steps cost ~10 us per control step.)
        record: also return the full trajectories (:class:`Trajectory`).
        steer_rate: the steering actuator's rate limit at the road wheels, rad/s (None, the
            default: none, today's loop bit for bit). With a limit r, at step k the steering
            the actuator can reach is ``[delta_prev - r dt, delta_prev + r dt]`` around the
            applied (measured) angle ``delta_prev``: the filters' box is that interval
            intersected with the input box, the plant gets the command clipped to it (the
            actuator, for the steps where no filter acts), and the MPC's previous input is the
            applied one (``u_prev``; the vehicle path's ``ControllerConfig.steer_rate``).
            ``Trajectory.u_safe`` is then the applied input.
    """

    timing: Timing = Timing()
    mpc: MPCConfig = DEFAULT_CONFIG
    mpc_warm_iterations: int = 4
    samples: tuple[int, int] = (10, 10)
    qp: SolverOptions = DEFAULT_OPTIONS
    params: BicycleParams = DEFAULT_PARAMS
    fusion_iters: int = 0
    record: bool = False
    steer_rate: float | None = None


DEFAULT_ROLLOUT = RolloutConfig()


class ControllerParams(NamedTuple):
    """Traced controller settings shared by every method.

    Attributes:
        mpc_weights: the MPC's cost weights.
        accel_std: the tracker's white-noise acceleration std, m/s^2 (process noise
            ``q = accel_std^2``); 1 m/s^2 lets the estimate follow a walking or running VRU.
        init_speed_std: the tracker's prior velocity std at first detection, m/s.
        nominal_fallback: when the filter QP is infeasible, apply ``u_nom`` (the naive
            fallback) instead of the least-violation action (default False).
    """

    mpc_weights: MPCWeights = MPCWeights()
    accel_std: ArrayLike = 1.0
    init_speed_std: ArrayLike = 5.0
    nominal_fallback: ArrayLike = False


DEFAULT_CONTROLLER_PARAMS = ControllerParams()


class StepNoise(NamedTuple):
    """All randomness of one control step: the sensor draws and the filter's standard samples."""

    sensors: Noise
    av: Array  # (I, 2) standard normals for the AV-position samples
    obstacle: Array  # (J, 2) standard normals for the obstacle samples


def step_noise(
    key: Array, step: ArrayLike, samples: tuple[int, int], dtype: DTypeLike
) -> StepNoise:
    """The noise of control step ``step`` of the run with key ``key`` (the same for every method).

    One ``jax.random.normal`` call per step on ``fold_in(key, step)`` (several small draws cost
    ~5x more on CPU); the dropout uniforms are ``Phi(z)`` of three of the normals.
    """
    n_av, n_obs = samples
    z = jax.random.normal(jax.random.fold_in(key, step), (11 + 2 * (n_av + n_obs),), dtype)
    return StepNoise(
        sensors=noise_from_normals(z[0:11]),
        av=z[11 : 11 + 2 * n_av].reshape(n_av, 2),
        obstacle=z[11 + 2 * n_av :].reshape(n_obs, 2),
    )


def run_keys(seed: int, n_runs: int, start: int = 0) -> Array:
    """Keys of runs ``start .. start + n_runs - 1``: ``fold_in(PRNGKey(seed), r)``."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda r: jax.random.fold_in(base, r))(jnp.arange(start, start + n_runs))


class RunMetrics(NamedTuple):
    """Per-run figures (scalars per run; stacked over a batch).

    Attributes:
        min_distance: the smallest true centre distance AV-obstacle over the run, m.
        t_min_distance: when it occurred, s.
        success: ``min_distance > 2.8`` m (R_v + R_o).
        filter_steps: control steps at which the filter ran (obstacle detected, filter on).
        active_steps: steps at which the filter changed ``u_nom`` (by more than 1e-3).
        infeasible_steps: steps at which the filter QP was infeasible (least-violation action).
        max_decel: the largest commanded deceleration ``max(-a)``, m/s^2 (0 if never braking).
        max_lateral: the largest |cross-track error| from the lane, m.
        progress: distance made good along the lane by the end of the run, m.
        final_speed: speed at the end of the run, m/s.
        margin_violation: ``min_distance < D``, the barrier margin (5.8 m).
        true_cbc_violations: active steps at which the filter's barrier condition (its row,
            ``tan delta`` linearised at ``u_nom``'s steering) evaluated at the true AV and
            obstacle positions and the true obstacle velocity, ``CBC(u_safe)``, is negative.
    """

    min_distance: Array
    t_min_distance: Array
    success: Array
    filter_steps: Array
    active_steps: Array
    infeasible_steps: Array
    max_decel: Array
    max_lateral: Array
    progress: Array
    final_speed: Array
    margin_violation: Array
    true_cbc_violations: Array


class Trajectory(NamedTuple):
    """Per-step records of one run (leading axis n_steps), with ``config.record``."""

    state: Array  # (T, 4) the AV state (x, y, psi, v) at the start of each step
    obstacle: Array  # (T, 2) the true obstacle position
    gps: Array  # (T, 2) the GPS reading
    readings: Array  # (T, 3, 2) the obstacle readings (lidar, camera, v2x)
    present: Array  # (T, 3) bool: the sensor was fused (delivered, or held: see Method.hold)
    fused: Array  # (T, 2) the fused obstacle mean
    velocity: Array  # (T, 2) the tracker's obstacle velocity
    u_nom: Array  # (T, 2)
    u_safe: Array  # (T, 2)
    filtered: Array  # (T,) bool: the filter ran
    feasible: Array  # (T,) bool
    distance: Array  # (T,) true centre distance
    age: Array  # (T, 3) age of each sensor's reading fused at the step (t_k - its stamp), s
    true_cbc: Array  # (T,) the barrier condition at the true positions, CBC(u_safe) (RunMetrics)


def _fusion_rule(name: str, iters: int) -> Callable:
    if name == "wb":
        return functools.partial(fusion_lib.barycenter, iters=iters)
    return fusion_lib.FUSIONS[name]


def _fuse(code: Array, wb: fusion_lib.FusionResult, means, covs, weights, mask):
    """The method's fusion rule (``lax.switch`` on an unbatched code: only that rule runs);
    ``wb`` is the barycenter, already computed for the tracker."""
    branches = [
        (lambda *_: wb) if n == "wb" else functools.partial(fusion_lib.fuse, n) for n in FUSIONS
    ]
    return lax.switch(code, branches, means, covs, weights, mask)


class _Carry(NamedTuple):
    state: VehicleState
    plan: MPCSolution  # the MPC's current plan (inputs, predicted states, feedback gains)
    u_prev: Array  # (2,) the input applied at the previous step
    tracker: tracker_lib.Tracker
    sensing: SensorState  # the sensor processes' state (GPS error, history)
    held: Array  # (3, 2) each obstacle sensor's last delivered reading
    held_time: Array  # (3,) its generation time, s
    has_reading: Array  # (3,) bool: delivered at least once
    min_distance: Array
    t_min: Array
    filter_steps: Array
    active_steps: Array
    infeasible_steps: Array
    max_decel: Array
    max_lateral: Array
    true_cbc_violations: Array


def _cross_track(state: VehicleState, reference, plan_index: Array) -> Array:
    xr, yr, pr = (
        jax.lax.dynamic_index_in_dim(r, plan_index, keepdims=False) for r in reference[:3]
    )
    return cross_track_error(state.x, state.y, xr, yr, pr)


def _initial_carry(scenario: Scenario, config: RolloutConfig) -> _Carry:
    """The loop's carry at k = 0 (the same for every run of a batch)."""
    dtype = jnp.asarray(scenario.obstacle).dtype
    zero_i = jnp.zeros((), jnp.int32)
    # The first plan is made at k = 0 from U = 0 with the warm budget (one MPC in the compiled
    # loop, not two): exact in the paper's scenarios, which start on the reference at v_ref.
    return _Carry(
        state=VehicleState(*(jnp.asarray(x, dtype) for x in scenario.start)),
        plan=zero_solution(config.mpc.horizon, dtype),
        u_prev=jnp.zeros((2,), dtype),
        tracker=tracker_lib.init(dtype),
        sensing=sensing_init(config.timing.n_steps, dtype),
        held=jnp.zeros((3, 2), dtype),
        held_time=jnp.zeros((3,), dtype),
        has_reading=jnp.zeros((3,), bool),
        min_distance=jnp.asarray(jnp.inf, dtype),
        t_min=jnp.zeros((), dtype),
        filter_steps=zero_i,
        active_steps=zero_i,
        infeasible_steps=zero_i,
        max_decel=jnp.zeros((), dtype),
        max_lateral=jnp.zeros((), dtype),
        true_cbc_violations=zero_i,
    )


def _carry_batch_axes(carry: _Carry):
    """The batch axes of the carry in a batch of runs: 0 (per run) for every leaf but the plan's
    ``grad_norm``, which the loop never makes run-dependent (None). These are the leaves that
    vmapping the scan makes batched anyway (``lax.scan``'s batching rule iterates its body to
    that fixed point, re-batching the whole step at each pass); handing the carry in batched
    from the start leaves one pass. Tested: the same batched program, bit for bit."""
    axes = jax.tree.map(lambda _: 0, carry)
    return axes._replace(plan=axes.plan._replace(grad_norm=None))


def simulate(
    scenario: Scenario,
    method: Method,
    key: Array,
    config: RolloutConfig = DEFAULT_ROLLOUT,
    controller: ControllerParams = DEFAULT_CONTROLLER_PARAMS,
) -> RunMetrics | tuple[RunMetrics, Trajectory]:
    """One closed-loop run (see the module docstring); vmap over ``key`` for a batch.

    Returns:
        RunMetrics, and the Trajectory too when ``config.record``.
    """
    return _simulate(scenario, method, key, config, controller, _initial_carry(scenario, config))


def _simulate(
    scenario: Scenario,
    method: Method,
    key: Array,
    config: RolloutConfig,
    controller: ControllerParams,
    carry0: _Carry,
) -> RunMetrics | tuple[RunMetrics, Trajectory]:
    """:func:`simulate` from the carry ``carry0`` (:func:`_initial_carry`)."""
    timing, cfg_mpc, params = config.timing, config.mpc, config.params
    dtype = jnp.asarray(scenario.obstacle).dtype
    u_min, u_max = input_box(params, dtype)
    suite = scenario.suite
    gps_std = suite.gps.std
    weights = controller.mpc_weights
    H = cfg_mpc.horizon

    def plan_mpc(state, previous: MPCSolution, u_prev, plan_index):
        ref = reference_window(scenario.reference, plan_index, H)
        policy = shift_policy(previous)
        return solve_mpc(
            state, ref, policy.U, u_prev, weights, params, cfg_mpc,
            config.mpc_warm_iterations, policy=policy, residual=False,
        )  # fmt: skip

    def make_filters(u_min, u_max):
        """The four filters on the box ``[u_min, u_max]`` (the input box, or with
        ``config.steer_rate`` the step's reachable one)."""

        def filt_none(u_nom, gps, fused, v_o, state, u_prev, noise):
            return u_nom, jnp.asarray(True)

        def filt_point(u_nom, gps, fused, v_o, state, u_prev, noise):
            a, b = barrier_row(
                gps, state.psi, state.v, fused.mean, v_o, scenario.barrier, params.wheelbase,
                u_nom[1],
            )  # fmt: skip
            sol = solve_halfspace(a, b, u_nom, u_min, u_max)
            return sol.u, sol.feasible

        def filt_cvar(u_nom, gps, fused, v_o, state, u_prev, noise):
            av = gps[None, :] + gps_std[None, :] * noise.av
            chol = jnp.linalg.cholesky(fused.cov)
            obs = fused.mean[None, :] + noise.obstacle @ chol.T
            A, b = barrier_rows(
                av, obs, state.psi, state.v, v_o, scenario.barrier, params.wheelbase, u_nom[1]
            )
            sol = solve(A, b, u_nom, method.eps, u_min, u_max, warm_u=u_prev, options=config.qp)
            return sol.u, sol.feasible

        def filt_gauss(u_nom, gps, fused, v_o, state, u_prev, noise):
            mean, cov = barrier_moments(
                gps, gps_std, fused.mean, fused.cov, state.psi, state.v, v_o,
                scenario.barrier, params.wheelbase, u_nom[1],
            )  # fmt: skip
            sol = solve_gaussian_cvar(mean, cov, u_nom, method.eps, u_min, u_max)
            return sol.u, sol.feasible

        return [filt_none, filt_point, filt_cvar, filt_gauss]

    filters = make_filters(u_min, u_max)

    def step(carry: _Carry, k: Array):
        s = carry.state
        pos = jnp.stack([s.x, s.y])
        obstacle = scenario.obstacle[k]
        distance = jnp.linalg.norm(pos - obstacle)
        noise = step_noise(key, k, config.samples, dtype)
        t = k.astype(dtype) * timing.dt

        readings, sensing = sense(
            carry.sensing, suite, key, k, noise.sensors, pos, distance, scenario.obstacle,
            scenario.detect_range, timing.dt,
        )  # fmt: skip
        in_range = distance <= scenario.detect_range
        delivered = readings.delivered
        held = jnp.where(delivered[:, None], readings.obstacle, carry.held)
        held_time = jnp.where(delivered, readings.stamp, carry.held_time)
        has_reading = carry.has_reading | delivered
        # fixed weights hold a dropped-out sensor's last reading; adaptive fuses the fresh ones
        present = jnp.where(method.hold, in_range & has_reading, delivered)
        observed = jnp.where(method.hold, held, readings.obstacle)
        age = t - jnp.where(method.hold, held_time, readings.stamp)
        pred = tracker_lib.predict(carry.tracker, timing.dt, controller.accel_std)
        # latency compensation: each reading moved to now by its age with the tracked velocity
        v_prior, Pvv_prior = tracker_lib.prior(pred, controller.init_speed_std)
        moved, inflated = tracker_lib.compensate(
            observed, readings.cov, age, v_prior, Pvv_prior, controller.accel_std
        )
        observed = jnp.where(method.compensate, moved, observed)
        covs = jnp.where(method.compensate, inflated, readings.cov)
        args = (observed, covs, method.weights, present)
        # the velocity for Lf h: one tracker on the W2 barycenter, the same for every method
        wb = fusion_lib.fuse(_fusion_rule("wb", config.fusion_iters), *args)
        fused = _fuse(method.fusion, wb, *args)
        tracker = tracker_lib.update(pred, wb.mean, wb.cov, wb.valid, controller.init_speed_std)

        plan_index = k // timing.replan_every
        replan = k % timing.replan_every == 0
        plan = lax.cond(
            replan, lambda: plan_mpc(s, carry.plan, carry.u_prev, plan_index), lambda: carry.plan
        )
        u_nom = plan.u0

        step_filters = filters
        if config.steer_rate is not None:  # the box the steering actuator can reach this step
            reach = jnp.asarray(config.steer_rate * timing.dt, dtype)
            d_prev = carry.u_prev[1]
            lo = u_min.at[1].set(jnp.maximum(u_min[1], d_prev - reach))
            hi = u_max.at[1].set(jnp.minimum(u_max[1], d_prev + reach))
            step_filters = make_filters(lo, hi)
        u_filt, feasible = lax.switch(
            method.filter, step_filters, u_nom, readings.gps, fused, tracker.v, s, carry.u_prev,
            noise,
        )  # fmt: skip
        on = (method.filter > 0) & fused.valid & tracker.ready
        feasible = jnp.where(on, feasible, True)
        naive = ~feasible & jnp.asarray(controller.nominal_fallback, bool)
        u_safe = jnp.where(on & ~naive, u_filt, u_nom)
        if config.steer_rate is not None:  # the actuator: what it reaches is what is applied
            u_safe = jnp.clip(u_safe, lo, hi)
        active = on & (jnp.max(jnp.abs(u_safe - u_nom)) > 1e-3)
        # the filter's barrier condition (tan delta linearised at u_nom's steering, as the filter
        # has it) at the true positions and obstacle velocity, at u_safe
        a_true, b_true = barrier_row(
            pos, s.psi, s.v, obstacle, scenario.obstacle_velocity[k], scenario.barrier,
            params.wheelbase, u_nom[1],
        )  # fmt: skip
        true_cbc = a_true @ u_safe + b_true

        s_next = bicycle_step(s, u_safe, timing.dt, params, cfg_mpc.substeps)
        t = k.astype(dtype) * timing.dt
        closer = distance < carry.min_distance
        new = _Carry(
            state=s_next,
            plan=plan,
            u_prev=u_safe,
            tracker=tracker,
            sensing=sensing,
            held=held,
            held_time=held_time,
            has_reading=has_reading,
            min_distance=jnp.where(closer, distance, carry.min_distance),
            t_min=jnp.where(closer, t, carry.t_min),
            filter_steps=carry.filter_steps + on,
            active_steps=carry.active_steps + active,
            infeasible_steps=carry.infeasible_steps + ~feasible,
            max_decel=jnp.maximum(carry.max_decel, -u_safe[0]),
            max_lateral=jnp.maximum(
                carry.max_lateral, jnp.abs(_cross_track(s, scenario.reference, plan_index))
            ),
            true_cbc_violations=carry.true_cbc_violations + (active & (true_cbc < 0)),
        )
        record = None
        if config.record:
            record = Trajectory(
                state=jnp.stack(s),
                obstacle=obstacle,
                gps=readings.gps,
                readings=readings.obstacle,
                present=present,
                fused=fused.mean,
                velocity=tracker.v,
                u_nom=u_nom,
                u_safe=u_safe,
                filtered=on,
                feasible=feasible,
                distance=distance,
                age=jnp.where(present, age, 0.0),
                true_cbc=true_cbc,
            )
        return new, record

    start = VehicleState(*(jnp.asarray(x, dtype) for x in scenario.start))
    steps = jnp.arange(timing.n_steps)
    last, records = lax.scan(step, carry0, steps)

    # the distance at the final state counts too
    end = last.state
    end_distance = jnp.linalg.norm(jnp.stack([end.x, end.y]) - scenario.obstacle[timing.n_steps])
    closer = end_distance < last.min_distance
    min_distance = jnp.where(closer, end_distance, last.min_distance)
    t_min = jnp.where(closer, jnp.asarray(timing.n_steps * timing.dt, dtype), last.t_min)
    psi0 = scenario.reference.psi[0]
    progress = jnp.cos(psi0) * (end.x - start.x) + jnp.sin(psi0) * (end.y - start.y)
    metrics = RunMetrics(
        min_distance=min_distance,
        t_min_distance=t_min,
        success=min_distance > CLEARANCE_SUCCESS,
        filter_steps=last.filter_steps,
        active_steps=last.active_steps,
        infeasible_steps=last.infeasible_steps,
        max_decel=jnp.maximum(last.max_decel, 0.0),
        max_lateral=last.max_lateral,
        progress=progress,
        final_speed=end.v,
        margin_violation=min_distance < scenario.barrier.clearance,
        true_cbc_violations=last.true_cbc_violations,
    )
    return (metrics, records) if config.record else metrics


@functools.cache
def batch_simulator(config: RolloutConfig = DEFAULT_ROLLOUT) -> Callable:
    """The jitted batch ``(scenario, method, keys (B,), controller) -> RunMetrics (B,)``.

    Cached per config, so every method and scenario of one shape shares one compilation. When
    several local devices exist, pass keys sharded over them (``wbjax.study`` does): the batch
    then runs data-parallel, one shard per device.
    """

    def batch(scenario, method, keys, controller):
        carry0 = _initial_carry(scenario, config)
        axes = _carry_batch_axes(carry0)
        n = keys.shape[0]
        carry0 = jax.tree.map(
            lambda a, x: x if a is None else jnp.broadcast_to(x, (n, *jnp.shape(x))),
            axes, carry0, is_leaf=lambda a: a is None,
        )  # fmt: skip
        run = functools.partial(_simulate, scenario, method, config=config, controller=controller)
        return jax.vmap(lambda k, c: run(k, carry0=c), in_axes=(0, axes))(keys, carry0)

    return jax.jit(batch)


def n_compiled(config: RolloutConfig = DEFAULT_ROLLOUT) -> int:
    """How many compilations the config's batch simulator holds (for tests and logs)."""
    return batch_simulator(config)._cache_size()
