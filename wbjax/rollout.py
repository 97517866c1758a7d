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
is the same for the whole batch; ``RolloutConfig.filters`` compiles only the filters a study
uses, the others' branches a stub). Common random numbers: all randomness of run r comes from its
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

from wbjax import config_types, export_cache
from wbjax import fusion as fusion_lib
from wbjax import tracker as tracker_lib
from wbjax.cbf import BarrierParams, barrier_row, barrier_rows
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
    check_mpc_options,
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
    "ObstacleMetrics",
    "KRunMetrics",
    "Trajectory",
    "obstacle_key",
    "complete_obstacles",
    "simulate",
    "run_keys",
    "batch_simulator",
    "stored_batch_simulator",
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
        path: also return the AV's path, its state (x, y, psi, v) at every step and at the end,
            (T + 1, 4) per run, for measures over the whole run (``wbjax.criticality``); not
            with ``record``. Default False: the loop without it, as before.
        mpc_layout: how the MPC's backward pass is written (``solve_mpc(layout=)``):
            ``"array"`` (default, today's loop bit for bit) or ``"scalar"``, the same maths on
            entries (each 2x2..6x6 product written out, the exact zeros of the Jacobians
            skipped), equal to ~1e-9 in float64; with ``mpc_tol=1e-4`` the paper study's run
            CPU time measured x0.42 of main's (issue 20; README, "Benchmarks").
        mpc_tol: early exit of each replan's iterations (``solve_mpc(tol=)``): stop once an
            iteration moves the plan by less than this, ``max |U_new - U| < mpc_tol``, at most
            ``mpc_warm_iterations`` (None, the default: always that many). In a vmapped batch the
            loop runs until its slowest run stops.
        filters: the :data:`FILTERS` compiled into the loop (None, the default: all four, as
            before). The others' ``lax.switch`` branches become a stub, which takes most of the
            program's XLA time off a study that does not run them (the Gaussian-CVaR QP alone is
            ~16% of it); the compiled branches are the same computations, so their results are
            the full loop's bit for bit. A method whose filter is not compiled gets NaN inputs
            and counts every filter step infeasible: pass only such methods as
            :func:`check_compiled` accepts (``study.evaluate`` checks).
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
    path: bool = False
    mpc_layout: str = "array"
    mpc_tol: float | None = None
    filters: tuple[str, ...] | None = None


DEFAULT_ROLLOUT = RolloutConfig()


def filters_of(method_names) -> tuple[str, ...]:
    """The :data:`FILTERS` the methods ``method_names`` use, ``"none"`` included, in the
    :data:`FILTERS` order: a study's ``RolloutConfig.filters``."""
    used = {"none", *(METHODS[name][1] for name in method_names)}
    return tuple(f for f in FILTERS if f in used)


def check_filters(filters) -> None:
    """``RolloutConfig.filters``: None or distinct :data:`FILTERS` names, ``"none"`` among them
    (ValueError naming the field otherwise)."""
    if filters is None:
        return
    if (
        not isinstance(filters, tuple)
        or not set(filters) <= set(FILTERS)
        or len(set(filters)) != len(filters)
        or "none" not in filters
    ):
        raise ValueError(
            f"RolloutConfig.filters must be None or a tuple of distinct names from {FILTERS} "
            f"with 'none' among them, got {filters!r}"
        )


def check_compiled(method: Method, config: RolloutConfig) -> None:
    """ValueError unless ``method``'s filter (a concrete :class:`Method`) is compiled into the
    loop of ``config`` (``RolloutConfig.filters``)."""
    if config.filters is None:
        return
    name = FILTERS[int(np.asarray(method.filter))]
    if name not in config.filters:
        raise ValueError(
            f"the method's filter {name!r} is not compiled in RolloutConfig.filters="
            f"{config.filters}"
        )


FAST_MPC = {"mpc_layout": "scalar", "mpc_tol": 1e-4}
"""The cheaper MPC settings of ``RolloutConfig`` (issue 20; ``wbjax reproduce --fast-mpc``): the
same iLQR on entries with an early exit at 1e-4 (README, "Benchmarks": x0.41 of the run time,
the cross-validation and the closed-loop accuracy bar as the default's; not bit for bit)."""


def with_fast_mpc(config: RolloutConfig, on: bool = True) -> RolloutConfig:
    """``config`` with the cheaper MPC settings (:data:`FAST_MPC`) when ``on``, else itself (the
    ``--fast-mpc`` of every command)."""
    return config._replace(**FAST_MPC) if on else config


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


class ObstacleMetrics(NamedTuple):
    """Per-obstacle figures of a K-obstacle run (each (K,) per run; stacked over a batch).

    Attributes:
        min_distance: the smallest true centre distance AV-obstacle k over the run, m.
        t_min_distance: when it occurred, s.
        contact: ``min_distance <= contact distance`` (``Scenario.contact``: ``R_v + R_o,k``).
        margin_violation: ``min_distance < D_k``, obstacle k's barrier margin.
    """

    min_distance: Array
    t_min_distance: Array
    contact: Array
    margin_violation: Array


class KRunMetrics(NamedTuple):
    """What a K-obstacle run returns (a scenario with ``obstacle`` (T + 1, K, 2)).

    Attributes:
        run: the run-level :class:`RunMetrics`: ``min_distance`` the smallest over the obstacles
            (``t_min_distance`` its time), ``success`` no contact with any obstacle,
            ``margin_violation`` any obstacle's; the filter counts over the run (a step counts
            once whatever the number of obstacles); ``true_cbc_violations``: active steps at
            which some obstacle whose constraint was active has a negative true barrier
            condition.
        obstacles: :class:`ObstacleMetrics`, one entry per obstacle.
    """

    run: RunMetrics
    obstacles: ObstacleMetrics


class Trajectory(NamedTuple):
    """Per-step records of one run (leading axis n_steps), with ``config.record``.

    With a K-obstacle scenario the per-obstacle fields have a K axis after the step axis:
    obstacle, readings, present, fused, velocity, distance, age and true_cbc ((T, K, ...)).
    """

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


class _Seen(NamedTuple):
    """What the loop carries per obstacle (stacked on a leading K axis)."""

    tracker: tracker_lib.Tracker
    sensing: SensorState  # the sensor processes' state (GPS error, history)
    held: Array  # (3, 2) each obstacle sensor's last delivered reading
    held_time: Array  # (3,) its generation time, s
    has_reading: Array  # (3,) bool: delivered at least once
    min_distance: Array
    t_min: Array


class _Carry(NamedTuple):
    state: VehicleState
    plan: MPCSolution  # the MPC's current plan (inputs, predicted states, feedback gains)
    u_prev: Array  # (2,) the input applied at the previous step
    seen: _Seen  # per obstacle, (K, ...)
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
    """The loop's carry at k = 0 (the same for every run of a batch); per obstacle (``seen``)
    stacked on a leading K axis."""
    dtype = jnp.asarray(scenario.obstacle).dtype
    n_obs = _obstacles(scenario)[0].track.shape[1]
    zero_i = jnp.zeros((), jnp.int32)
    seen0 = _Seen(
        tracker=tracker_lib.init(dtype),
        sensing=sensing_init(config.timing.n_steps, dtype),
        held=jnp.zeros((3, 2), dtype),
        held_time=jnp.zeros((3,), dtype),
        has_reading=jnp.zeros((3,), bool),
        min_distance=jnp.asarray(jnp.inf, dtype),
        t_min=jnp.zeros((), dtype),
    )
    # The first plan is made at k = 0 from U = 0 with the warm budget (one MPC in the compiled
    # loop, not two): exact in the paper's scenarios, which start on the reference at v_ref.
    return _Carry(
        state=VehicleState(*(jnp.asarray(x, dtype) for x in scenario.start)),
        plan=zero_solution(config.mpc.horizon, dtype),
        u_prev=jnp.zeros((2,), dtype),
        seen=jax.tree.map(lambda x: jnp.broadcast_to(x, (n_obs, *x.shape)), seen0),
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


def _per_obstacle(f, *args):
    """``f`` (written for one obstacle) over the leading K axis of ``args``.

    K = 1 calls ``f`` on the single obstacle and restores the axis, so the one-obstacle loop runs
    exactly the operations it ran before K obstacles existed (the same bits); K > 1 vmaps.
    """
    if jax.tree.leaves(args)[0].shape[0] == 1:
        return jax.tree.map(lambda x: x[None], f(*jax.tree.map(lambda x: x[0], args)))
    return jax.vmap(f)(*args)


def obstacle_key(key: Array, obstacle_id: Array) -> Array:
    """The key of obstacle ``obstacle_id``'s draws in the run with key ``key``: the run's key for
    id 0 (so a one-obstacle run draws what it drew before K obstacles existed), else
    ``fold_in(key, id)``. Draws follow the obstacle's identity, not its position in the list."""
    return jnp.where(obstacle_id == 0, key, jax.random.fold_in(key, obstacle_id))


_HALFSPACE_K = SolverOptions(max_iters=10, cuts=6, var_steps=1)
"""The point filter with K rows (one sample per constraint: its CVaR is the row itself)."""


class _Obstacles(NamedTuple):
    """A scenario's obstacles in the K form the loop runs on (see :func:`simulate`)."""

    track: Array  # (T + 1, K, 2)
    velocity: Array  # (T + 1, K, 2)
    clearance: Array  # (K,) barrier margins D_k
    ids: Array  # (K,) int32 identities (the key of each obstacle's draws)
    visible: Array | None  # (T + 1, K) bool, or None: always
    contact: Array | None  # (K,) contact distances R_v + R_o,k, or None: CLEARANCE_SUCCESS


def _obstacles(scenario: Scenario) -> tuple[_Obstacles, bool]:
    """The K form of the scenario's obstacles, and whether it is the one-obstacle form."""
    track = jnp.asarray(scenario.obstacle)
    single = track.ndim == 2
    if single:
        for name in ("visible", "contact", "ids"):
            if getattr(scenario, name) is not None:
                raise ValueError(f"Scenario.{name} needs obstacle (T + 1, K, 2), got {track.shape}")
        return _Obstacles(
            track[:, None, :], jnp.asarray(scenario.obstacle_velocity)[:, None, :],
            jnp.reshape(scenario.barrier.clearance, (1,)), jnp.zeros((1,), jnp.int32), None, None,
        ), True  # fmt: skip
    if track.ndim != 3 or track.shape[-1] != 2:
        raise ValueError(
            f"Scenario.obstacle must be (T + 1, 2) or (T + 1, K, 2), got {track.shape}"
        )
    n = track.shape[1]
    clearance = jnp.broadcast_to(scenario.barrier.clearance, (n,))
    ids = jnp.arange(n, dtype=jnp.int32) if scenario.ids is None else jnp.asarray(scenario.ids)
    return _Obstacles(
        track, jnp.asarray(scenario.obstacle_velocity), clearance, ids, scenario.visible,
        scenario.contact,
    ), False  # fmt: skip


def complete_obstacles(scenario: Scenario) -> Scenario:
    """A K-obstacle scenario with every optional field set to its default where None
    (``visible`` all True, ``contact`` ``CLEARANCE_SUCCESS``, ``ids`` ``0 .. K - 1``): the same
    runs, and one pytree structure, so every K-obstacle scenario of one K shares one compilation
    (``wbjax.scenario_build.to_scenario`` sets them all). The one-obstacle form is returned as is.
    """
    track = jnp.asarray(scenario.obstacle)
    if track.ndim == 2:
        return scenario
    n_steps, n = track.shape[0], track.shape[1]
    return scenario._replace(
        visible=jnp.ones((n_steps, n), bool) if scenario.visible is None else scenario.visible,
        contact=(
            jnp.full((n,), CLEARANCE_SUCCESS, track.dtype)
            if scenario.contact is None
            else scenario.contact
        ),
        ids=jnp.arange(n, dtype=jnp.int32) if scenario.ids is None else scenario.ids,
    )


def simulate(
    scenario: Scenario,
    method: Method,
    key: Array,
    config: RolloutConfig = DEFAULT_ROLLOUT,
    controller: ControllerParams = DEFAULT_CONTROLLER_PARAMS,
) -> RunMetrics | KRunMetrics | tuple:
    """One closed-loop run (see the module docstring); vmap over ``key`` for a batch.

    **K obstacles.** ``scenario.obstacle`` is (T + 1, 2) (one obstacle: today's loop, results and
    return types) or (T + 1, K, 2) with ``obstacle_velocity`` alike, ``barrier.clearance`` () or
    (K,), and optionally ``visible`` (T + 1, K), ``contact`` (K,) and ``ids`` (K,)
    (``wbjax.scenarios.Scenario``). Each obstacle sensor reads each obstacle separately, with its
    own noise (the draws of obstacle ``id`` come from :func:`obstacle_key`; the GPS and the
    AV-position samples are the run's): the obstacles' identities are known to the sensors, as
    V2X messages and tracked detections provide, so there is no data association. Each obstacle
    has its own held readings, fusion and tracker (vmapped over K). An obstacle outside its
    visibility windows is never within ``detect_range``: no reading is made of it, none held.
    The filter has one constraint per obstacle that has been seen (fused now and tracked): the
    CVaR filter one CVaR constraint over that obstacle's I x J pairs (the AV samples shared, the
    obstacle samples its own), the Gaussian filter one Gaussian-CVaR constraint, the point filter
    one row; the others are masked out (``active``: traced, no recompilation), and with none the
    filter passes ``u_nom``. The compiled loop is shaped by K only: one compilation per K for
    scenarios of one structure (:func:`complete_obstacles` sets the optional fields; the
    scenario files' scenarios have them all). K = 1 gives the one-obstacle form's results bit
    for bit.

    Returns:
        RunMetrics (one-obstacle form) or :class:`KRunMetrics` (K form), and the Trajectory too
        when ``config.record``, or the path (T + 1, 4) when ``config.path``.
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
    if config.record and config.path:
        raise ValueError("RolloutConfig: record and path exclude each other")
    check_mpc_options(config.mpc_layout, config.mpc_tol, "RolloutConfig.mpc_")
    check_filters(config.filters)
    timing, cfg_mpc, params = config.timing, config.mpc, config.params
    dtype = jnp.asarray(scenario.obstacle).dtype
    u_min, u_max = input_box(params, dtype)
    suite = scenario.suite
    gps_std = suite.gps.std
    weights = controller.mpc_weights
    H = cfg_mpc.horizon
    obs, single = _obstacles(scenario)
    n_obs = obs.track.shape[1]
    one = n_obs == 1
    barrier = scenario.barrier

    def barrier_of(clearance):
        return BarrierParams(clearance, barrier.alpha1, barrier.alpha2)

    def plan_mpc(state, previous: MPCSolution, u_prev, plan_index):
        ref = reference_window(scenario.reference, plan_index, H)
        policy = shift_policy(previous)
        return solve_mpc(
            state, ref, policy.U, u_prev, weights, params, cfg_mpc,
            config.mpc_warm_iterations, policy=policy, residual=False, tol=config.mpc_tol,
            layout=config.mpc_layout,
        )  # fmt: skip

    def make_filters(u_min, u_max):
        """The four filters on the box ``[u_min, u_max]`` (the input box, or with
        ``config.steer_rate`` the step's reachable one); per-obstacle arguments have a K axis,
        ``active`` (K,) masks the obstacles not seen."""

        def filt_none(u_nom, gps, fused, v_o, active, state, u_prev, z_av, z_obs):
            return u_nom, jnp.asarray(True)

        def filt_point(u_nom, gps, fused, v_o, active, state, u_prev, z_av, z_obs):
            def row(mean, v, clearance):
                return barrier_row(
                    gps, state.psi, state.v, mean, v, barrier_of(clearance), params.wheelbase,
                    u_nom[1],
                )  # fmt: skip

            a, b = _per_obstacle(row, fused.mean, v_o, obs.clearance)
            if one:
                sol = solve_halfspace(a[0], b[0], u_nom, u_min, u_max)
            else:
                a = jnp.where(active[:, None], a, 0.0)
                b = jnp.where(active, b, 1.0)
                sol = solve(a[:, None, :], b[:, None], u_nom, 0.5, u_min, u_max, active=active,
                            options=_HALFSPACE_K)  # fmt: skip
            return sol.u, sol.feasible

        def filt_cvar(u_nom, gps, fused, v_o, active, state, u_prev, z_av, z_obs):
            av = gps[None, :] + gps_std[None, :] * z_av

            def rows(mean, cov, z, v, clearance):
                chol = jnp.linalg.cholesky(cov)
                samples = mean[None, :] + z @ chol.T
                return barrier_rows(
                    av, samples, state.psi, state.v, v, barrier_of(clearance), params.wheelbase,
                    u_nom[1],
                )  # fmt: skip

            A, b = _per_obstacle(rows, fused.mean, fused.cov, z_obs, v_o, obs.clearance)
            if one:
                sol = solve(
                    A[0], b[0], u_nom, method.eps, u_min, u_max, warm_u=u_prev, options=config.qp
                )
            else:  # an unseen obstacle's rows are made finite (they are masked out anyway)
                A = jnp.where(active[:, None, None], A, 0.0)
                b = jnp.where(active[:, None], b, 1.0)
                sol = solve(A, b, u_nom, method.eps, u_min, u_max, warm_u=u_prev, active=active,
                            options=config.qp)  # fmt: skip
            return sol.u, sol.feasible

        def filt_gauss(u_nom, gps, fused, v_o, active, state, u_prev, z_av, z_obs):
            def moments(mean, cov, v, clearance):
                return barrier_moments(
                    gps, gps_std, mean, cov, state.psi, state.v, v, barrier_of(clearance),
                    params.wheelbase, u_nom[1],
                )  # fmt: skip

            mean, cov = _per_obstacle(moments, fused.mean, fused.cov, v_o, obs.clearance)
            if one:
                sol = solve_gaussian_cvar(mean[0], cov[0], u_nom, method.eps, u_min, u_max)
            else:
                mean = jnp.where(active[:, None], mean, 1.0)
                cov = jnp.where(active[:, None, None], cov, 0.0)
                sol = solve_gaussian_cvar(mean, cov, u_nom, method.eps, u_min, u_max,
                                          active=active)  # fmt: skip
            return sol.u, sol.feasible

        def not_compiled(u_nom, *_):  # a filter outside RolloutConfig.filters
            return jnp.full_like(u_nom, jnp.nan), jnp.asarray(False)

        compiled = FILTERS if config.filters is None else config.filters
        branches = dict(none=filt_none, point=filt_point, cvar=filt_cvar, gauss=filt_gauss)
        return [branches[f] if f in compiled else not_compiled for f in FILTERS]

    filters = make_filters(u_min, u_max)

    def step(carry: _Carry, k: Array):
        s = carry.state
        pos = jnp.stack([s.x, s.y])
        obstacle = obs.track[k]  # (K, 2)
        distance = _per_obstacle(lambda o: jnp.linalg.norm(pos - o), obstacle)
        noise = step_noise(key, k, config.samples, dtype)
        t = k.astype(dtype) * timing.dt
        # an obstacle outside its visibility windows is never sensed: its distance, as the
        # sensors take it, is NaN, never within detect_range (not even an infinite one)
        sensed_distance = (
            distance if obs.visible is None else jnp.where(obs.visible[k], distance, jnp.nan)
        )

        def perceive(seen: _Seen, track, obstacle_id, distance_k):
            """Sensors, hold, fusion and tracker of one obstacle (module docstring, 1-3)."""
            # the one-obstacle form's obstacle is id 0, whose key is the run's: its draws are the
            # step's (drawn once; the same numbers)
            key_k = key if single else obstacle_key(key, obstacle_id)
            own = noise if single else step_noise(key_k, k, config.samples, dtype)
            readings, sensing = sense(
                seen.sensing, suite, key_k, k, own.sensors._replace(gps=noise.sensors.gps), pos,
                distance_k, track, scenario.detect_range, timing.dt,
            )  # fmt: skip
            in_range = distance_k <= scenario.detect_range
            delivered = readings.delivered
            held = jnp.where(delivered[:, None], readings.obstacle, seen.held)
            held_time = jnp.where(delivered, readings.stamp, seen.held_time)
            has_reading = seen.has_reading | delivered
            # fixed weights hold a dropped-out sensor's last reading; adaptive fuses the fresh
            present = jnp.where(method.hold, in_range & has_reading, delivered)
            observed = jnp.where(method.hold, held, readings.obstacle)
            age = t - jnp.where(method.hold, held_time, readings.stamp)
            pred = tracker_lib.predict(seen.tracker, timing.dt, controller.accel_std)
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
            kept = seen._replace(
                tracker=tracker, sensing=sensing, held=held, held_time=held_time,
                has_reading=has_reading,
            )  # fmt: skip
            return kept, readings, present, age, fused, own.obstacle

        seen, readings, present, age, fused, z_obs = _per_obstacle(
            perceive, carry.seen, jnp.swapaxes(obs.track, 0, 1), obs.ids, sensed_distance
        )
        tracker = seen.tracker
        gps = readings.gps[0]  # the same GPS reading for every obstacle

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
        watched = fused.valid & tracker.ready  # (K,): seen, with a velocity: a constraint
        u_filt, feasible = lax.switch(
            method.filter, step_filters, u_nom, gps, fused, tracker.v, watched, s, carry.u_prev,
            noise.av, z_obs,
        )  # fmt: skip
        on = (method.filter > 0) & jnp.any(watched)
        feasible = jnp.where(on, feasible, True)
        naive = ~feasible & jnp.asarray(controller.nominal_fallback, bool)
        u_safe = jnp.where(on & ~naive, u_filt, u_nom)
        if config.steer_rate is not None:  # the actuator: what it reaches is what is applied
            u_safe = jnp.clip(u_safe, lo, hi)
        active = on & (jnp.max(jnp.abs(u_safe - u_nom)) > 1e-3)

        # the filter's barrier condition (tan delta linearised at u_nom's steering, as the filter
        # has it) at the true positions and obstacle velocity, at u_safe
        def true_condition(o, v_o, clearance):
            a_true, b_true = barrier_row(
                pos, s.psi, s.v, o, v_o, barrier_of(clearance), params.wheelbase, u_nom[1]
            )
            return a_true @ u_safe + b_true

        true_cbc = _per_obstacle(true_condition, obstacle, obs.velocity[k], obs.clearance)
        violated = jnp.any(watched & (true_cbc < 0))

        s_next = bicycle_step(s, u_safe, timing.dt, params, cfg_mpc.substeps)
        t = k.astype(dtype) * timing.dt
        closer = distance < seen.min_distance
        seen = seen._replace(
            min_distance=jnp.where(closer, distance, seen.min_distance),
            t_min=jnp.where(closer, t, seen.t_min),
        )
        new = _Carry(
            state=s_next,
            plan=plan,
            u_prev=u_safe,
            seen=seen,
            filter_steps=carry.filter_steps + on,
            active_steps=carry.active_steps + active,
            infeasible_steps=carry.infeasible_steps + ~feasible,
            max_decel=jnp.maximum(carry.max_decel, -u_safe[0]),
            max_lateral=jnp.maximum(
                carry.max_lateral, jnp.abs(_cross_track(s, scenario.reference, plan_index))
            ),
            true_cbc_violations=carry.true_cbc_violations + (active & violated),
        )
        record = None
        if config.record:
            record = Trajectory(
                state=jnp.stack(s),
                obstacle=obstacle,
                gps=gps,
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
        elif config.path:
            record = jnp.stack(s)
        return new, record

    start = VehicleState(*(jnp.asarray(x, dtype) for x in scenario.start))
    steps = jnp.arange(timing.n_steps)
    last, records = lax.scan(step, carry0, steps)

    # the distance at the final state counts too
    end = last.state
    end_pos = jnp.stack([end.x, end.y])
    end_distance = _per_obstacle(lambda o: jnp.linalg.norm(end_pos - o), obs.track[timing.n_steps])
    closer = end_distance < last.seen.min_distance
    min_k = jnp.where(closer, end_distance, last.seen.min_distance)
    t_end = jnp.asarray(timing.n_steps * timing.dt, dtype)
    t_min_k = jnp.where(closer, t_end, last.seen.t_min)
    nearest = jnp.argmin(min_k)
    min_distance, t_min = min_k[nearest], t_min_k[nearest]
    contact_at = jnp.asarray(CLEARANCE_SUCCESS, dtype) if obs.contact is None else obs.contact
    contact = jnp.broadcast_to(min_k <= contact_at, min_k.shape)
    margin_k = min_k < obs.clearance
    psi0 = scenario.reference.psi[0]
    progress = jnp.cos(psi0) * (end.x - start.x) + jnp.sin(psi0) * (end.y - start.y)
    metrics = RunMetrics(
        min_distance=min_distance,
        t_min_distance=t_min,
        success=min_distance > CLEARANCE_SUCCESS if single else ~jnp.any(contact),
        filter_steps=last.filter_steps,
        active_steps=last.active_steps,
        infeasible_steps=last.infeasible_steps,
        max_decel=jnp.maximum(last.max_decel, 0.0),
        max_lateral=last.max_lateral,
        progress=progress,
        final_speed=end.v,
        margin_violation=(
            min_distance < scenario.barrier.clearance if single else jnp.any(margin_k)
        ),
        true_cbc_violations=last.true_cbc_violations,
    )
    if single:  # the one-obstacle form: today's outputs, without the K axis
        records = records if records is None or config.path else records._replace(**{
            f: getattr(records, f)[:, 0] for f in _PER_OBSTACLE_FIELDS
        })  # fmt: skip
    else:
        metrics = KRunMetrics(metrics, ObstacleMetrics(min_k, t_min_k, contact, margin_k))
    if config.path:  # the states at every step and at the end
        return metrics, jnp.concatenate([records, jnp.stack(end)[None]])
    return (metrics, records) if config.record else metrics


_PER_OBSTACLE_FIELDS = (
    "obstacle", "readings", "present", "fused", "velocity", "distance", "age", "true_cbc"
)  # fmt: skip


def alias_padding(n_runs: int, itemsize: int) -> int:
    """Extra runs (copies of the last, dropped from the results) that keep a batch's per-run
    arrays off multiples of 4 KiB: none for a batch under 4 KiB per array, else the smallest
    ``p >= 0`` with ``(n_runs + p) * itemsize mod 4096`` in ``[64, 4032]``.

    With ``RolloutConfig.mpc_layout="scalar"`` the MPC works on hundreds of (batch,) arrays at
    once; at 1,024, 2,048, 3,072 or 4,096 float32 runs (the study's default chunk is 2,048) they
    alias in the L1 cache (4K aliasing) and the solve costs x0.76-0.89 of the array layout
    instead of x0.47 (measured on ``bench/mpc_profile.py``'s problems: 1,000, 1,800, 2,056 and
    2,400 runs x0.47-0.49, 2,040 x0.59). 2,048 float32 runs get 16 more (+0.8%).
    """
    if n_runs * itemsize < 4096 - 64:
        return 0
    p = 0
    while not 64 <= ((n_runs + p) * itemsize) % 4096 <= 4096 - 64:
        p += 1
    return p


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
        n_runs = keys.shape[0]
        pad = 0
        if config.mpc_layout == "scalar":  # see alias_padding
            pad = alias_padding(n_runs, jnp.dtype(jnp.asarray(scenario.obstacle).dtype).itemsize)
        if pad:
            keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
        n = n_runs + pad
        carry0 = jax.tree.map(
            lambda a, x: x if a is None else jnp.broadcast_to(x, (n, *jnp.shape(x))),
            axes, carry0, is_leaf=lambda a: a is None,
        )  # fmt: skip
        run = functools.partial(_simulate, scenario, method, config=config, controller=controller)
        out = jax.vmap(lambda k, c: run(k, carry0=c), in_axes=(0, axes))(keys, carry0)
        return jax.tree.map(lambda x: x[:n_runs], out) if pad else out

    return jax.jit(batch)


@functools.cache
def stored_batch_simulator(config: RolloutConfig = DEFAULT_ROLLOUT) -> Callable:
    """:func:`batch_simulator` through the export cache (``wbjax.export_cache.forward``): inside
    its scope a warm process calls the stored lowered program, tracing nothing; the same
    results bit for bit. Forward evaluation only (``jax.grad`` gets the plain function)."""
    return export_cache.forward("batch", batch_simulator(config), config)


def n_compiled(config: RolloutConfig = DEFAULT_ROLLOUT) -> int:
    """How many compilations the config's batch simulator holds (for tests and logs)."""
    return batch_simulator(config)._cache_size()
