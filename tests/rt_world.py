"""A small world for the vehicle-path tests: a crossing VRU, noisy readings, a bicycle."""

from __future__ import annotations

import numpy as np

from wbjax.rt.dynamics import (
    DEFAULT_PARAMS,
    SUBSTEPS,
    BicycleParams,
    VehicleState,
    bicycle_derivative,
    clip_input,
    collision_course,
    obstacle_position,
)
from wbjax.rt.messages import Detection, GnssFix, VehicleFeedback

STDS = {"lidar": 0.1, "camera": 0.2, "v2x": 1.0}


def textbook_step(
    state, u, dt: float, params: BicycleParams = DEFAULT_PARAMS, substeps: int = SUBSTEPS
) -> VehicleState:
    """The world's plant and the tests' independent reference for ``rt.dynamics.rk4_step``:
    textbook RK4 on the vector field ``bicycle_derivative`` (``k1..k4``), the input clipped to the
    box, integration stopped at ``t_s = -v / a`` (no reversing). The library's integrator does the
    same maths in another floating-point order (equal to 1e-12 m, ``test_rt_mpc``); the world
    keeps this one so that the controller's golden commands (made on this plant) stay exact."""
    u = clip_input(u, params)
    t_s = -state[3] / u[0] if u[0] < 0 else np.inf
    tau = max(t_s, 0.0) if t_s < dt else dt
    h, x = tau / substeps, np.asarray(state, dtype=float)
    for _ in range(substeps):
        k1 = bicycle_derivative(x, u, params)
        k2 = bicycle_derivative(x + h / 2 * k1, u, params)
        k3 = bicycle_derivative(x + h / 2 * k2, u, params)
        k4 = bicycle_derivative(x + h * k3, u, params)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if t_s < dt:
        x[3] = 0.0
    return VehicleState(*(float(c) for c in x))


class World:
    """The paper's crossing: AV east at 8 m/s on y = 0, VRU crossing at 4.5 m/s."""

    def __init__(self, seed: int = 0, ttc: float = 3.0, sigma_gps: float = 0.5) -> None:
        self.rng = np.random.default_rng(seed)
        self.av = VehicleState(0.0, 0.0, 0.0, 8.0)
        self.track = collision_course(8.0, 4.5, ttc)
        self.sigma_gps = sigma_gps
        self.t = 0.0

    def obstacle(self) -> np.ndarray:
        return obstacle_position(self.track, self.t)

    def detections(self, sensors=("lidar", "camera", "v2x")) -> tuple[Detection, ...]:
        o = self.obstacle()
        return tuple(
            Detection.isotropic(s, self.t, o + STDS[s] * self.rng.standard_normal(2), STDS[s])
            for s in sensors
        )

    def gnss(self) -> GnssFix:
        p = np.array([self.av.x, self.av.y]) + self.sigma_gps * self.rng.standard_normal(2)
        return GnssFix(self.t, p, self.sigma_gps)

    def feedback(self, steer: float = 0.0) -> VehicleFeedback:
        return VehicleFeedback(self.t, self.av.v, steer, self.av.psi)

    def advance(self, u, dt: float = 0.05) -> None:
        self.av = textbook_step(self.av, u, dt)
        self.t += dt

    def distance(self) -> float:
        o = self.obstacle()
        return float(np.hypot(self.av.x - o[0], self.av.y - o[1]))
