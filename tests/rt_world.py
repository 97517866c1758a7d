"""A small world for the vehicle-path tests: a crossing VRU, noisy readings, a bicycle."""

from __future__ import annotations

import numpy as np

from wbjax.rt.dynamics import VehicleState, bicycle_step, collision_course, obstacle_position
from wbjax.rt.messages import Detection, GnssFix, VehicleFeedback

STDS = {"lidar": 0.1, "camera": 0.2, "v2x": 1.0}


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
        self.av = bicycle_step(self.av, u, dt)
        self.t += dt

    def distance(self) -> float:
        o = self.obstacle()
        return float(np.hypot(self.av.x - o[0], self.av.y - o[1]))
