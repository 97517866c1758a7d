"""The rollout's ``wbjax.scenarios.Scenario`` from a scenario file (``wbjax.scenario_file``).

:func:`to_scenario` builds today's one-obstacle ``Scenario`` from a K = 1 spec (the paper's
three scenarios as files give their presets bit for bit); a spec with K > 1, or with visibility
windows that hide the obstacle, needs the K-obstacle rollout (issue 15, part B). Apart from
:mod:`wbjax.scenario_file` because this needs JAX and the loader does not (the vehicle path reads
the files).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from wbjax import road as road_lib
from wbjax import sensors
from wbjax.dynamics import VehicleState
from wbjax.mpc import DEFAULT_CONFIG, Reference
from wbjax.rt.cbf import BarrierParams
from wbjax.scenario_file import SENSING_PRESETS, ObstacleSpec, ScenarioFileError, ScenarioSpec
from wbjax.scenarios import Scenario, Timing

__all__ = ["suite_of", "to_scenario", "obstacle_track"]


def suite_of(spec: ScenarioSpec, dtype=None):
    """The ``wbjax.sensors.SensorSuite`` of the spec's sensing (a preset and overrides)."""
    dtype = jnp.float32 if dtype is None else dtype
    if isinstance(spec.sensing, str):
        return sensors.preset(SENSING_PRESETS[spec.sensing], dtype)
    base = dict(sensors._PRESET_VALUES[SENSING_PRESETS[spec.sensing["preset"]]])
    base["dropout"] = 0.0
    s = spec.sensing
    base["sigma_gps"] = s.get("sigma_gps", base["sigma_gps"])
    base["mu_gps"] = s.get("mu_gps", base["mu_gps"])
    for sensor in ("lidar", "camera", "v2x"):
        mu, sigma = base[sensor]
        base[sensor] = (s.get(f"mu_{sensor}", mu), s.get(f"sigma_{sensor}", sigma))
    base["dropout"] = s.get("dropout", 0.0)
    return sensors.make_suite(**base, dtype=dtype)


def to_scenario(spec: ScenarioSpec, *, mpc_config=None, dtype=None):
    """Today's one-obstacle ``wbjax.scenarios.Scenario`` (and its ``Timing``) from a K = 1 spec.

    The reference is the road at ``s(t) = s0 + speed t`` for the MPC's grid ``t = (j + 1)
    mpc.dt`` (position on the polyline, heading interpolated), speed ``speed``; the obstacle is
    its waypoint track on the control grid; the barrier margin ``R_v + R_o + d_s``.

    Returns:
        ``(scenario, timing)``.

    Raises:
        ScenarioFileError: K != 1, or visibility windows that hide the obstacle during the run
            (both need the K-obstacle rollout of issue 15 part B).
    """
    mpc_config = DEFAULT_CONFIG if mpc_config is None else mpc_config
    dtype = jnp.float32 if dtype is None else dtype
    where = spec.path or spec.name
    if spec.n_obstacles != 1:
        raise ScenarioFileError(
            f"{where}: [[obstacle]]: {spec.n_obstacles} obstacles; the rollout takes one "
            "obstacle until the multi-obstacle runs of issue 15 part B"
        )
    if not spec.visibility().all():
        raise ScenarioFileError(
            f"{where}: [[obstacle]] #1: visible: windows that hide the obstacle during the run "
            "need the multi-obstacle rollout of issue 15 part B (use detect_range for now)"
        )
    np_dtype = np.dtype(dtype)
    replan = round(mpc_config.dt / spec.dt)
    timing = Timing(n_steps=spec.steps, dt=spec.dt, replan_every=replan)
    n_ref = -(-spec.steps // replan) + mpc_config.horizon
    t_ref = (np.arange(n_ref, dtype=np_dtype) + 1) * np_dtype.type(mpc_config.dt)
    s = np_dtype.type(spec.s0) + np_dtype.type(spec.speed) * t_ref
    x, y = road_lib.point_at(spec.road, s, np_dtype)
    psi = road_lib.heading_at(spec.road, s, np_dtype)
    ones = np.ones((n_ref,), np_dtype)
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    ob = spec.obstacles[0]
    track, velocity = obstacle_track(ob, jnp.arange(spec.steps + 1, dtype=dtype) * spec.dt)
    clearance = spec.ego_radius + ob.radius + spec.safety
    scenario = Scenario(
        suite=suite_of(spec, dtype),
        start=VehicleState(*(f(v) for v in spec.ego_start)),
        reference=Reference(x=f(x), y=f(y), psi=f(psi), v=f(np_dtype.type(spec.speed) * ones)),
        obstacle=track.astype(dtype),
        obstacle_velocity=velocity.astype(dtype),
        detect_range=f(spec.detect_range),
        barrier=BarrierParams(f(clearance), f(spec.gains[0]), f(spec.gains[1])),
    )
    return scenario, timing


def obstacle_track(ob: ObstacleSpec, t):
    """:meth:`ObstacleSpec.position` in JAX on a time grid ``t`` (T,): positions and velocities
    (T, 2), computed as ``wbjax.dynamics.obstacle_position`` computes the paper's track (the
    waypoints in JAX's default float, the grid's dtype promoted to it), so that the paper's
    scenarios as files give their presets' bits with and without ``jax_enable_x64``."""
    wp = jnp.asarray(ob.waypoints)
    if wp.shape[0] == 1:
        p = jnp.broadcast_to(wp[0, 1:], (t.shape[0], 2))
        return p, jnp.zeros_like(p)
    tw, pw = wp[:, 0], wp[:, 1:]
    vel = (pw[1:] - pw[:-1]) / (tw[1:] - tw[:-1])[:, None]
    i = jnp.clip(jnp.searchsorted(tw, t, side="right") - 1, 0, tw.shape[0] - 2)
    tc = jnp.clip(t, tw[0], tw[-1])
    p = pw[i] + vel[i] * (tc - tw[i])[:, None]
    moving = (t >= tw[0]) & (t <= tw[-1])
    return p, jnp.where(moving[:, None], vel[i], 0.0)
