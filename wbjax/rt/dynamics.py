"""numpy twin of ``wbjax.dynamics`` for the vehicle path (no JAX).

Same semantics: kinematic bicycle about the rear-axle midpoint, state (x, y, psi, v), input
(a, delta) clipped to the actuator box and held over the step, classical RK4 on ``substeps``
sub-steps, integration stopped at ``t_s = -v / a`` when braking would reverse the car (then
v = 0 exactly). Obstacles move at constant velocity.
"""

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


def bicycle_step(
    state: VehicleState,
    u: ArrayLike,
    dt: float,
    params: BicycleParams = DEFAULT_PARAMS,
    substeps: int = SUBSTEPS,
) -> VehicleState:
    """One control period: clip, zero-order hold, RK4, stop at ``t_s = -v / a`` (no reversing)."""
    u = clip_input(u, params)
    a = u[0]
    t_s = -state.v / a if a < 0 else np.inf
    stops = t_s < dt
    tau = max(t_s, 0.0) if stops else dt
    h = tau / substeps
    s = np.asarray(state, dtype=float)
    for _ in range(substeps):
        k1 = bicycle_derivative(s, u, params)
        k2 = bicycle_derivative(s + h / 2 * k1, u, params)
        k3 = bicycle_derivative(s + h / 2 * k2, u, params)
        k4 = bicycle_derivative(s + h * k3, u, params)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if stops:
        s[3] = 0.0
    return VehicleState(*(float(c) for c in s))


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
