"""The rollout's ``wbjax.scenarios.Scenario`` from a scenario file (``wbjax.scenario_file``).

:func:`to_scenario` builds the rollout's ``Scenario``: from a K = 1 spec whose obstacle is always
visible today's one-obstacle form (the paper's three scenarios as files give their presets bit for
bit), from any other spec (K > 1, or visibility windows) the K-obstacle form (obstacles
(T + 1, K, 2), ``visible``, ``contact``, per-obstacle barrier margins; ``wbjax.rollout.simulate``)
; ``multi=True`` gives the K form for any spec. Apart from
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


def to_scenario(spec: ScenarioSpec, *, mpc_config=None, dtype=None, multi: bool | None = None):
    """The rollout's ``wbjax.scenarios.Scenario`` (and its ``Timing``) from a spec.

    The reference is the road at ``s(t) = s0 + speed t`` for the MPC's grid ``t = (j + 1)
    mpc.dt`` (position on the polyline, heading interpolated), speed ``speed``; each obstacle is
    its waypoint track on the control grid; the barrier margins ``D_k = R_v + R_o,k + d_s``.

    Args:
        multi: the K-obstacle form (obstacle (T + 1, K, 2), ``visible`` (T + 1, K), ``contact``
            (K,) ``= R_v + R_o,k``, ``ids`` ``0 .. K - 1``, clearance (K,)); default: unless the
            spec has one obstacle that is always visible (then the one-obstacle form, today's).

    Returns:
        ``(scenario, timing)``.

    Raises:
        ScenarioFileError: ``multi=False`` for a spec that needs the K form.
    """
    mpc_config = DEFAULT_CONFIG if mpc_config is None else mpc_config
    dtype = jnp.float32 if dtype is None else dtype
    where = spec.path or spec.name
    simple = spec.n_obstacles == 1 and bool(spec.visibility().all())
    if multi is None:
        multi = not simple
    if not multi and not simple:
        raise ScenarioFileError(
            f"{where}: [[obstacle]]: {spec.n_obstacles} obstacle(s) with visibility windows: "
            "the one-obstacle form takes one always-visible obstacle (use multi=True)"
        )
    np_dtype = np.dtype(dtype)
    replan = round(mpc_config.dt / spec.dt)
    timing = Timing(n_steps=spec.steps, dt=spec.dt, replan_every=replan)
    n_ref = -(-spec.steps // replan) + mpc_config.horizon
    x, y, psi, v_ref = road_lib.reference_arrays(
        spec.road, spec.s0, spec.speed, n_ref, mpc_config.dt, np_dtype
    )
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    grid = jnp.arange(spec.steps + 1, dtype=dtype) * spec.dt
    tracks = [obstacle_track(ob, grid) for ob in spec.obstacles]
    clearance = [spec.ego_radius + ob.radius + spec.safety for ob in spec.obstacles]
    scenario = Scenario(
        suite=suite_of(spec, dtype),
        start=VehicleState(*(f(v) for v in spec.ego_start)),
        reference=Reference(x=f(x), y=f(y), psi=f(psi), v=f(v_ref)),
        obstacle=tracks[0][0].astype(dtype),
        obstacle_velocity=tracks[0][1].astype(dtype),
        detect_range=f(spec.detect_range),
        barrier=BarrierParams(f(clearance[0]), f(spec.gains[0]), f(spec.gains[1])),
    )
    if multi:
        scenario = scenario._replace(
            obstacle=jnp.stack([p for p, _ in tracks], axis=1).astype(dtype),
            obstacle_velocity=jnp.stack([v for _, v in tracks], axis=1).astype(dtype),
            barrier=scenario.barrier._replace(clearance=f(clearance)),
            visible=jnp.asarray(spec.visibility()),
            contact=f([spec.ego_radius + ob.radius for ob in spec.obstacles]),
            ids=jnp.arange(spec.n_obstacles, dtype=jnp.int32),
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
