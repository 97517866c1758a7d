"""Closed-loop scenarios as data: the lane reference and the obstacle's motion as arrays over time.

A :class:`Scenario` is a pytree of arrays (every leaf may be traced, so a sweep over noise levels,
speeds or detection ranges never recompiles); only the run length and the control period are
static (:class:`Timing`). Nothing downstream assumes a straight lane or a straight-line obstacle:
``reference`` is the MPC's target at each MPC step and ``obstacle`` the true obstacle position at
each control step, so a recorded track or a curved lane runs through the same rollout.

The paper's study (:func:`paper_scenario`): the AV starts on the lane ``y = 0`` heading east at
``v_ref = 8 m/s``; a VRU (radius 1 m) crosses the lane perpendicularly at 4.5 m/s on a collision
course with the unperturbed AV, which would reach the crossing point ``time_to_collision``
(4 s, 32 m) after the start. On that course the VRU enters the AV's path band (half-width
R_v + R_o = 2.8 m) when the AV is ``v_ref * 2.8 / 4.5 = 5.0 m`` from the crossing, within the
paper's 10 m (``wbjax.dynamics.entry_distance``). The run lasts until the VRU is well clear of
the lane (``duration`` 6 s by default).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike

from wbjax.dynamics import VehicleState, collision_course, obstacle_position
from wbjax.mpc import Reference
from wbjax.rt.cbf import BarrierParams
from wbjax.rt.mpc import DEFAULT_CONFIG, MPCConfig
from wbjax.sensors import SensorSuite, preset

Array = jax.Array

__all__ = [
    "Timing",
    "Scenario",
    "paper_scenario",
    "PAPER_SCENARIOS",
    "CLEARANCE_SUCCESS",
    "reference_window",
]

CLEARANCE_SUCCESS = 2.8
"""A run succeeds when the true centre distance stays above R_v + R_o = 1.8 + 1.0 m."""


class Timing(NamedTuple):
    """Static run timing (sets array shapes and loop lengths; hashable).

    Attributes:
        n_steps: control steps per run.
        dt: control period in seconds (the filter's rate, 20 Hz).
        replan_every: control steps per MPC step (``mpc.dt / dt``; 2: the MPC replans at 10 Hz).
    """

    n_steps: int = 120
    dt: float = 0.05
    replan_every: int = 2


class Scenario(NamedTuple):
    """One closed-loop scenario (all leaves arrays).

    Attributes:
        suite: the sensors (``wbjax.sensors.SensorSuite``).
        start: the AV's initial VehicleState.
        reference: MPC Reference with arrays of shape (n_plans + H,): entry j is the target for
            the state at the end of MPC step j (time ``(j + 1) * mpc.dt``).
        obstacle: (n_steps + 1, 2) true obstacle position at each control step.
        obstacle_velocity: (n_steps + 1, 2) its true velocity (for plots and checks; the
            controller estimates the velocity with its own tracker).
        detect_range: the sensors see the obstacle only within this distance of the AV, metres
            (``inf``: always, the paper's setting).
        barrier: BarrierParams (clearance D and the class-K gains).
        visible: K obstacles only: (n_steps + 1, K) bool, the sensors can see obstacle k at
            step j (visibility windows; ``detect_range`` comes on top); None: always.
        contact: K obstacles only: (K,) centre distances at which the AV touches obstacle k,
            ``R_v + R_o,k`` (a run's success: no contact); None: ``CLEARANCE_SUCCESS``.
        ids: K obstacles only: (K,) int32 obstacle identities, the key of each one's sensor
            draws (``wbjax.rollout.obstacle_key``); None: ``0 .. K - 1``.

    **K obstacles** (``wbjax.rollout.simulate``): ``obstacle`` and ``obstacle_velocity`` are
    (n_steps + 1, K, 2) and ``barrier.clearance`` is () or (K,) (``D_k = R_v + R_o,k + d_s``);
    ``visible``, ``contact`` and ``ids`` belong to that form only.
    """

    suite: SensorSuite
    start: VehicleState
    reference: Reference
    obstacle: Array
    obstacle_velocity: Array
    detect_range: Array
    barrier: BarrierParams
    visible: Array | None = None
    contact: Array | None = None
    ids: Array | None = None


PAPER_SCENARIOS = (1, 2, 3)

DEFAULT_TIMING = Timing()
DEFAULT_BARRIER = BarrierParams()


def _n_plans(timing: Timing) -> int:
    return -(-timing.n_steps // timing.replan_every)


def paper_scenario(
    k: int,
    *,
    timing: Timing = DEFAULT_TIMING,
    mpc_config: MPCConfig = DEFAULT_CONFIG,
    v_ref: ArrayLike = 8.0,
    vru_speed: ArrayLike = 4.5,
    time_to_collision: ArrayLike = 4.0,
    side: ArrayLike = 1.0,
    detect_range: ArrayLike = math.inf,
    barrier: BarrierParams = DEFAULT_BARRIER,
    suite: SensorSuite | None = None,
    dtype: DTypeLike = jnp.float32,
) -> Scenario:
    """The paper's scenario ``k`` (sensor preset k) on the straight lane; see the module docstring.

    Args:
        k: sensor preset, 1, 2 or 3 (``wbjax.sensors.preset``).
        timing: static run timing.
        mpc_config: the MPC whose reference grid is built (its ``dt`` must equal
            ``timing.dt * timing.replan_every``).
        v_ref: lane speed and the AV's start speed, m/s.
        vru_speed: the VRU's speed, m/s.
        time_to_collision: when the unperturbed AV would reach the crossing point, s.
        side: +1, the VRU comes from the north (left of the AV); -1 from the south.
        detect_range: late detection: the obstacle is seen only within this range, m.
        barrier: clearance and class-K gains.
        suite: overrides the preset's sensors (e.g. for a noise sweep).
        dtype: float dtype of every leaf.

    Raises:
        ValueError: on an unknown preset or inconsistent timing.
    """
    if not math.isclose(timing.dt * timing.replan_every, mpc_config.dt, rel_tol=1e-9):
        raise ValueError(
            f"the MPC step ({mpc_config.dt} s) must equal timing.dt * timing.replan_every "
            f"({timing.dt} * {timing.replan_every} s)"
        )
    suite = preset(k, dtype) if suite is None else suite
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    track = collision_course(f(v_ref), f(vru_speed), f(time_to_collision), f(side))
    t = jnp.arange(timing.n_steps + 1, dtype=dtype) * timing.dt
    n_ref = _n_plans(timing) + mpc_config.horizon
    t_ref = (jnp.arange(n_ref, dtype=dtype) + 1) * mpc_config.dt
    ones = jnp.ones((n_ref,), dtype)
    return Scenario(
        suite=suite,
        start=VehicleState(f(0.0), f(0.0), f(0.0), f(v_ref)),
        reference=Reference(x=f(v_ref) * t_ref, y=0.0 * ones, psi=0.0 * ones, v=f(v_ref) * ones),
        obstacle=obstacle_position(track, t).astype(dtype),
        obstacle_velocity=jnp.broadcast_to(track.vel, (timing.n_steps + 1, 2)).astype(dtype),
        detect_range=f(detect_range),
        barrier=BarrierParams(*(f(x) for x in barrier)),
    )


def reference_window(reference: Reference, plan: Array, horizon: int) -> Reference:
    """The MPC's reference for MPC step ``plan`` (traced): entries ``plan .. plan + H - 1``."""
    return Reference(*(jax.lax.dynamic_slice_in_dim(r, plan, horizon) for r in reference))
