"""AV kinematics (kinematic bicycle) and the obstacle's constant-velocity track.

State ``(x, y, psi, v)``: position of the **rear-axle midpoint** in ENU metres, heading psi in
radians (0 = east, counter-clockwise), speed v >= 0 in m/s. Input ``u = (a, delta)``:
longitudinal acceleration in m/s^2 and front steering angle in rad. The rest of the stack takes
``(x, y)`` as the AV position ``Zv`` (the centre of its R_v disc).

Time is continuous inside a step: the input is clipped to the actuator box and held constant over
the step (zero-order hold) and the ODE is integrated with classical RK4 on ``substeps`` equal
sub-steps. The car does not reverse: when braking would drive v below 0 within the step, the ODE
is integrated only up to the stopping time ``t_s = -v / a`` and the state is held there with
``v = 0`` exactly.

All functions are pure and jit/vmap/grad-safe; dtype follows the inputs. A ``VehicleState`` is a
tuple, so ``jnp.stack(state)`` gives the (4,) array and ``VehicleState(*x)`` reads one back.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.typing import ArrayLike, DTypeLike

# Parameters are plain NamedTuples (pytrees here, so any field may be traced), defined once and
# shared with the vehicle path.
from wbjax.rt.dynamics import DEFAULT_PARAMS, BicycleParams

Array = jax.Array

SUBSTEPS = 2
"""Default RK4 sub-steps per control step. At dt = 0.05 s, over the whole input box and speeds
up to 20 m/s, the worst per-step position error against a solve_ivp reference (rtol = atol =
1e-12) is 2.2e-8 m with 2 sub-steps (3.6e-7 m with 1, 1.4e-9 m with 4), 1.9e-9 m for v <= 10
m/s; a 100-step rollout at 8 m/s stays within 3e-10 m (``tests/test_dynamics.py``). Two keep the
integration error far below the 0.1 m best sensor std, at half the cost of four."""


class VehicleState(NamedTuple):
    """Kinematic-bicycle state; scalar leaves for one car (batch with vmap).

    Attributes:
        x: rear-axle x (east), metres.
        y: rear-axle y (north), metres.
        psi: heading, rad, counter-clockwise from east.
        v: speed, m/s, v >= 0.
    """

    x: Array
    y: Array
    psi: Array
    v: Array


class ObstacleTrack(NamedTuple):
    """Constant-velocity obstacle: ``p(t) = p0 + vel * t``.

    Attributes:
        p0: (2,) position at t = 0, metres.
        vel: (2,) velocity, m/s.
    """

    p0: Array
    vel: Array


# ----------------------------------------------------------------------------- inputs


def input_box(params: BicycleParams, dtype: DTypeLike | None = None) -> tuple[Array, Array]:
    """The actuator box U = [u_min, u_max] as two (2,) arrays ordered (a, delta)."""
    u_min = jnp.stack([jnp.asarray(params.a_min, dtype), jnp.asarray(params.delta_min, dtype)])
    u_max = jnp.stack([jnp.asarray(params.a_max, dtype), jnp.asarray(params.delta_max, dtype)])
    return u_min, u_max


def clip_input(u: ArrayLike, params: BicycleParams) -> Array:
    """Projects ``u = (a, delta)`` onto the actuator box (saturation), dtype of ``u``.

    Derivative 1 inside the box and on its boundary, 0 outside (``jnp.clip`` gives 1/2 at a
    tie, which would halve gradients of inputs sitting exactly on a bound, as filtered
    commands often do).
    """
    u = jnp.asarray(u)
    u_min, u_max = input_box(params, u.dtype)
    return jnp.where(u < u_min, u_min, jnp.where(u > u_max, u_max, u))


# ----------------------------------------------------------------------------- vehicle


def bicycle_derivative(state: VehicleState, u: ArrayLike, params: BicycleParams) -> VehicleState:
    """Kinematic bicycle about the rear axle, ``dynamics(x, u)``.

    ``x' = v cos psi``, ``y' = v sin psi``, ``psi' = v tan(delta) / L``, ``v' = a``, with
    ``u = (a, delta)``; (x, y) is the rear-axle midpoint. No clipping here.
    """
    a, delta = u[0], u[1]
    return VehicleState(
        x=state.v * jnp.cos(state.psi),
        y=state.v * jnp.sin(state.psi),
        psi=state.v * jnp.tan(delta) / params.wheelbase,
        v=jnp.zeros_like(state.v) + a,
    )


def _rk4(state: VehicleState, u: Array, h: Array, params: BicycleParams) -> VehicleState:
    """One classical RK4 step of size h with u held constant."""

    def f(s: VehicleState) -> VehicleState:
        return bicycle_derivative(s, u, params)

    def axpy(s: VehicleState, k: VehicleState, c: Array) -> VehicleState:
        return jax.tree.map(lambda si, ki: si + c * ki, s, k)

    k1 = f(state)
    k2 = f(axpy(state, k1, h / 2))
    k3 = f(axpy(state, k2, h / 2))
    k4 = f(axpy(state, k3, h))
    return jax.tree.map(
        lambda s, a, b, c, d: s + h / 6 * (a + 2 * b + 2 * c + d), state, k1, k2, k3, k4
    )


def integrate(
    state: VehicleState, u: Array, dt: ArrayLike, params: BicycleParams, substeps: int = SUBSTEPS
) -> VehicleState:
    """RK4 over ``dt`` on ``substeps`` sub-steps with u held, **without** the input clip or the
    no-reverse stop of :func:`bicycle_step` (equal to it while u is in the box and v stays > 0).
    The MPC linearises this smooth map."""
    h = jnp.asarray(dt) / substeps
    out = state
    for _ in range(substeps):
        out = _rk4(out, u, h, params)
    return out


def stopping_time(v: ArrayLike, a: ArrayLike, dt: ArrayLike) -> tuple[Array, Array]:
    """Integration horizon of one step with no reversing.

    Returns ``(tau, stops)``: ``stops`` is True when ``a < 0`` and ``t_s = -v / a < dt``, then
    ``tau = max(t_s, 0)``, else ``tau = dt``. The division uses a double ``where``, so the
    value and its gradients are finite at ``a = 0`` and ``v = 0``.
    """
    v, a = jnp.asarray(v), jnp.asarray(a)
    braking = a < 0
    a_safe = jnp.where(braking, a, -jnp.ones_like(a))
    t_s = -v / a_safe
    stops = braking & (t_s < dt)
    tau = jnp.where(stops, jnp.maximum(t_s, jnp.zeros_like(t_s)), jnp.zeros_like(t_s) + dt)
    return tau, stops


def bicycle_step(
    state: VehicleState,
    u: ArrayLike,
    dt: ArrayLike,
    params: BicycleParams = DEFAULT_PARAMS,
    substeps: int = SUBSTEPS,
) -> VehicleState:
    """Advances the kinematic bicycle by one control period.

    The input is clipped to the actuator box (saturation) and held constant over ``dt``
    (zero-order hold). The ODE is integrated with classical RK4 on ``substeps`` equal steps over
    ``tau = dt``, or over ``tau = t_s = -v / a`` when braking stops the car within the step;
    the car is then held at rest there (v = 0 exactly, no reversing).

    Args:
        state: VehicleState at the start of the step (v >= 0).
        u: (2,) input (a [m/s^2], delta [rad]).
        dt: step length, seconds.
        params: vehicle parameters.
        substeps: static number of RK4 sub-steps.

    Returns:
        The VehicleState at the end of the step.
    """
    u = clip_input(u, params)
    tau, stops = stopping_time(state.v, u[0], dt)
    h = tau / substeps
    out = state
    for _ in range(substeps):
        out = _rk4(out, u, h, params)
    return out._replace(v=jnp.where(stops, jnp.zeros_like(out.v), out.v))


def rollout_open_loop(
    state0: VehicleState,
    us: ArrayLike,
    dt: ArrayLike,
    params: BicycleParams = DEFAULT_PARAMS,
    substeps: int = SUBSTEPS,
) -> VehicleState:
    """Applies the inputs ``us`` (T, 2) in turn (``lax.scan`` of ``bicycle_step``).

    Returns:
        VehicleState with a leading (T + 1,) axis: ``state0`` first, then the state after each
        step (as in trajax's ``rollout``).
    """

    def step(s: VehicleState, u: Array) -> tuple[VehicleState, VehicleState]:
        s_next = bicycle_step(s, u, dt, params, substeps)
        return s_next, s_next

    _, states = lax.scan(step, state0, jnp.asarray(us))
    return jax.tree.map(lambda s0, s: jnp.concatenate([jnp.asarray(s0)[None], s]), state0, states)


# ----------------------------------------------------------------------------- obstacle


def obstacle_position(track: ObstacleTrack, t: ArrayLike) -> Array:
    """Obstacle position ``p0 + vel * t`` in metres, shape ``t.shape + (2,)``."""
    return track.p0 + track.vel * jnp.asarray(t)[..., None]


def collision_course(
    v_ref: ArrayLike,
    vru_speed: ArrayLike,
    time_to_collision: ArrayLike,
    side: ArrayLike = 1.0,
    av_start: ArrayLike = (0.0, 0.0),
) -> ObstacleTrack:
    """A VRU crossing perpendicularly into the unperturbed AV's path.

    The unperturbed AV starts at ``av_start`` heading east at ``v_ref``, so it is at the crossing
    point ``c = av_start + (v_ref T, 0)`` at ``t = T = time_to_collision``. The VRU walks at
    ``vru_speed`` toward the lane from the north (``side = +1``, moving south) or the south
    (``side = -1``) and is at ``c`` at the same time::

        p0 = c + (0, side * vru_speed * T),   vel = (0, -side * vru_speed).

    Args:
        v_ref: AV reference speed, m/s.
        vru_speed: VRU speed, m/s.
        time_to_collision: T, seconds.
        side: +1 or -1, the side the VRU comes from.
        av_start: (2,) AV start position, metres.

    Returns:
        The ObstacleTrack.
    """
    av_start = jnp.asarray(av_start)
    zero = jnp.zeros_like(av_start[0])
    crossing = av_start + jnp.stack([zero + v_ref * time_to_collision, zero])
    p0 = crossing + jnp.stack([zero, zero + side * vru_speed * time_to_collision])
    vel = jnp.stack([zero, zero - side * vru_speed])
    return ObstacleTrack(p0=p0, vel=vel)


def entry_distance(v_ref: ArrayLike, vru_speed: ArrayLike, path_half_width: ArrayLike) -> Array:
    """The AV's distance to the crossing point when a collision-course VRU enters its path.

    The VRU's lateral offset is ``vru_speed (T - t)``; it enters the band ``|offset| <= w`` at
    ``t_e = T - w / vru_speed``, when the AV is ``v_ref (T - t_e) = v_ref w / vru_speed`` from
    the crossing point -- the same for every time-to-collision T.
    """
    return jnp.asarray(v_ref * path_half_width / vru_speed)


def time_to_collision_for_entry(
    v_ref: ArrayLike, vru_speed: ArrayLike, enter_distance: ArrayLike, path_half_width: ArrayLike
) -> Array:
    """Time-to-collision T of a run whose crossing lies ``enter_distance`` ahead of the AV.

    On a collision course the VRU enters the path band ``|offset| <= w`` when the AV is
    ``entry_distance(v_ref, vru_speed, w) = v_ref w / vru_speed`` from the crossing point,
    whatever T (T only sets how early the run starts). So the reading used here of "the VRU
    enters the AV's path when the AV is within ``enter_distance`` of it" is: at t = 0 the AV is
    ``enter_distance`` from the crossing point, ``T = enter_distance / v_ref``; the VRU then
    enters the path at ``t_e = T - w / vru_speed`` with the AV ``v_ref w / vru_speed <=
    enter_distance`` away. If ``enter_distance < v_ref w / vru_speed`` the VRU would start inside
    the band; T is raised to ``w / vru_speed`` so it starts on the band's edge (t_e = 0)::

        T = max(enter_distance / v_ref, path_half_width / vru_speed).

    Example: v_ref 8, vru 4.5, enter 10, w 2.8 -> T = 1.25 s, the VRU starts 5.625 m from the
    centreline and enters the 2.8 m band at t = 0.628 s, the AV then 4.98 m from the crossing.
    """
    return jnp.maximum(
        jnp.asarray(enter_distance / v_ref), jnp.asarray(path_half_width / vru_speed)
    )
