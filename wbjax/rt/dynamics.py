"""numpy twin of ``wbjax.dynamics`` for the vehicle path (no JAX).

Same semantics: kinematic bicycle about the rear-axle midpoint, state (x, y, psi, v), input
(a, delta) clipped to the actuator box and held over the step, classical RK4 on ``substeps``
sub-steps, integration stopped at ``t_s = -v / a`` when braking would reverse the car (then
v = 0 exactly). Obstacles move at constant velocity.
"""

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

SUBSTEPS = 2
"""Default RK4 sub-steps per control step; the same as ``wbjax.dynamics.SUBSTEPS``."""


class VehicleState(NamedTuple):
    """Rear-axle x, y (m), heading psi (rad, CCW from east), speed v (m/s, >= 0)."""

    x: float
    y: float
    psi: float
    v: float


class BicycleParams(NamedTuple):
    """Wheelbase L (m) and the actuator box: a in [a_min, a_max] m/s^2, delta in [delta_min,
    delta_max] rad. Shared by ``wbjax.dynamics``, where it is a pytree (any field may be traced).
    """

    wheelbase: float = 2.7
    a_min: float = -6.0
    a_max: float = 3.0
    delta_min: float = -0.5
    delta_max: float = 0.5


DEFAULT_PARAMS = BicycleParams()
"""The DESIGN.md defaults: L = 2.7 m, a in [-6, 3] m/s^2, delta in [-0.5, 0.5] rad."""


class ObstacleTrack(NamedTuple):
    """Constant-velocity obstacle ``p(t) = p0 + vel * t``; p0, vel (2,) in m and m/s."""

    p0: np.ndarray
    vel: np.ndarray


def input_box(params: BicycleParams) -> tuple[np.ndarray, np.ndarray]:
    """The actuator box as (u_min, u_max), each (2,) ordered (a, delta)."""
    return (
        np.array([params.a_min, params.delta_min]),
        np.array([params.a_max, params.delta_max]),
    )


def clip_input(u: ArrayLike, params: BicycleParams) -> np.ndarray:
    """Projects ``u = (a, delta)`` onto the actuator box."""
    u_min, u_max = input_box(params)
    return np.clip(np.asarray(u, dtype=float), u_min, u_max)


def bicycle_derivative(state: ArrayLike, u: ArrayLike, params: BicycleParams) -> np.ndarray:
    """``(v cos psi, v sin psi, v tan(delta) / L, a)`` for the (4,) state and (2,) input."""
    _, _, psi, v = state
    a, delta = u
    return np.array([v * np.cos(psi), v * np.sin(psi), v * np.tan(delta) / params.wheelbase, a])


def rk4_step(s: tuple, a: float, d: float, dt: float, inv_l: float, substeps: int) -> tuple:
    """The one numpy integrator: ``(x, y, psi, v)`` after ``dt`` s under the held input
    ``(a, d)`` (already in the box), ``inv_l = 1 / L``, in scalar floats.

    Classical RK4 on ``substeps`` sub-steps of the bicycle ``(v cos psi, v sin psi, v w, a)``,
    ``w = tan(d) / L``, with the stage speeds and headings written out (the speed is affine in
    time within a step); integration stops at ``t_s = -v / a`` when braking would reverse the car
    (then ``v = 0`` exactly). Used by the plant (``bicycle_step``) and by the vehicle's MPC
    (``rt.mpc.predict`` and its rollout); equal to the JAX ``wbjax.dynamics.bicycle_step`` to
    rounding (``tests/test_dynamics.py``)."""
    x, y, psi, v = s
    stops = False
    tau = dt
    if a < 0.0:
        t_s = -v / a
        if t_s < dt:
            stops, tau = True, max(t_s, 0.0)
    h = tau / substeps
    w = math.tan(d) * inv_l
    for _ in range(substeps):
        c1, s1 = math.cos(psi), math.sin(psi)
        v2 = v + 0.5 * h * a
        p2 = psi + 0.5 * h * v * w
        c2, s2 = math.cos(p2), math.sin(p2)
        p3 = psi + 0.5 * h * v2 * w
        c3, s3 = math.cos(p3), math.sin(p3)
        v4 = v + h * a
        p4 = psi + h * v2 * w
        c4, s4 = math.cos(p4), math.sin(p4)
        x += h / 6.0 * (v * c1 + 2.0 * v2 * c2 + 2.0 * v2 * c3 + v4 * c4)
        y += h / 6.0 * (v * s1 + 2.0 * v2 * s2 + 2.0 * v2 * s3 + v4 * s4)
        psi += h / 6.0 * w * (v + 4.0 * v2 + v4)
        v = v4
    return (x, y, psi, 0.0 if stops else v)


def bicycle_step(
    state: VehicleState,
    u: ArrayLike,
    dt: float,
    params: BicycleParams = DEFAULT_PARAMS,
    substeps: int = SUBSTEPS,
) -> VehicleState:
    """One control period: clip ``u`` to the box, then ``rk4_step`` (zero-order hold, RK4,
    stop at ``t_s = -v / a``, no reversing)."""
    a, d = (float(c) for c in clip_input(u, params))
    s = tuple(float(c) for c in state)
    return VehicleState(*rk4_step(s, a, d, float(dt), 1.0 / params.wheelbase, substeps))


def obstacle_position(track: ObstacleTrack, t: ArrayLike) -> np.ndarray:
    """Obstacle position ``p0 + vel * t``, shape ``t.shape + (2,)``."""
    return np.asarray(track.p0) + np.asarray(track.vel) * np.asarray(t, dtype=float)[..., None]


def collision_course(
    v_ref: float,
    vru_speed: float,
    time_to_collision: float,
    side: float = 1.0,
    av_start: ArrayLike = (0.0, 0.0),
) -> ObstacleTrack:
    """VRU crossing perpendicularly, at the crossing point when the unperturbed AV is.

    ``c = av_start + (v_ref T, 0)``, ``p0 = c + (0, side * vru_speed * T)``,
    ``vel = (0, -side * vru_speed)``.
    """
    t = time_to_collision
    crossing = np.asarray(av_start, dtype=float) + np.array([v_ref * t, 0.0])
    p0 = crossing + np.array([0.0, side * vru_speed * t])
    vel = np.array([0.0, -side * vru_speed])
    return ObstacleTrack(p0=p0, vel=vel)
