"""Nominal MPC: tracks the reference lane and speed (it does not see the obstacle).

Single shooting on the input sequence ``U = (u_0, ..., u_{H-1})``, ``u_k = (a_k, delta_k)``,
through the nonlinear kinematic bicycle ``x_{k+1} = f(x_k, u_k)`` of ``wbjax.dynamics.bicycle_step``
(zero-order hold, RK4 on ``substeps`` sub-steps). With ``u_{-1} = u_prev`` (the input applied at
the previous control step) and the reference ``r_k = (x_ref, y_ref, psi_ref, v_ref)_k`` for the
state ``x_{k+1}``::

    J(U) = sum_{k=0}^{H-1} c_k l(x_{k+1}, r_k)
         + sum_{k=0}^{H-1} [ r_a a_k^2 + r_delta delta_k^2
                             + s_a (a_k - a_{k-1})^2 + s_delta (delta_k - delta_{k-1})^2 ],

    l(x, r) = q_y e_y^2 + q_psi (psi - psi_ref)^2 + q_v (v - v_ref)^2,
    e_y = -sin(psi_ref) (x - x_ref) + cos(psi_ref) (y - y_ref)     (cross-track error),

with ``c_k = 1`` for k < H - 1 and ``c_{H-1} = terminal`` (the terminal weight multiplies the
last state's tracking cost). On the straight lane (psi_ref = 0) ``e_y = y - y_ref`` and x_ref does
not enter. The NLP is ``min_U J(U)`` s.t. ``u_min <= u_k <= u_max`` (the actuator box).

Solver: projected Newton (Bertsekas 1982) with a fixed iteration count, a Levenberg-regularised
exact Hessian (``jax.hessian`` of J through the ``lax.scan`` rollout) and a projection-arc search
over a fixed set of step lengths evaluated together (so the cost never increases). The brief's
first choice, projected gradient / projected Nesterov with a diagonal per-channel step, was tried
and measured: the steering block's curvature spans ~1e3 (the delta -> psi -> y chain, growing
like v^4) and max |du0| vs IPOPT stayed 0.2-0.3 after 200 iterations, so it could not meet 1e-3
on a modest budget. See ``solve_mpc``.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.typing import ArrayLike

from wbjax.dynamics import (
    DEFAULT_PARAMS,
    SUBSTEPS,
    BicycleParams,
    VehicleState,
    input_box,
    rollout_open_loop,
)

Array = jax.Array

__all__ = [
    "MPCConfig",
    "DEFAULT_CONFIG",
    "MPCWeights",
    "Reference",
    "MPCSolution",
    "straight_lane",
    "shift_warm_start",
    "rollout",
    "mpc_cost",
    "solve_mpc",
]


class MPCConfig(NamedTuple):
    """Static MPC settings (hashable; pass as a static argument).

    Attributes:
        horizon: H control steps. 20 at dt = 0.05 s looks 1 s (8 m at 8 m/s) ahead: DESIGN.md asks
            for 1-2 s; 1 s is enough to settle a 3 m offset in closed loop with the default
            weights, and a shorter horizon keeps the single-shooting problem better conditioned
            (the lateral chain delta -> psi -> y grows like H^2 in the Hessian).
        dt: control period, s.
        iterations: fixed number of projected-Newton iterations (20: cold starts reach IPOPT's
            solution to ~1e-7 in 15 on the test set; warm starts need fewer).
        substeps: RK4 sub-steps of the rollout (as ``bicycle_step``).
    """

    horizon: int = 20
    dt: float = 0.05
    iterations: int = 20
    substeps: int = SUBSTEPS


DEFAULT_CONFIG = MPCConfig()
"""H = 20 (1 s at dt = 0.05 s), 20 iterations, 2 RK4 sub-steps."""


class MPCWeights(NamedTuple):
    """Cost weights (traced; sweep or tune them without recompiling). See the module docstring.

    Units: q_y per m^2, q_psi per rad^2, q_v per (m/s)^2, r_a and s_a per (m/s^2)^2, r_delta and
    s_delta per rad^2; terminal is dimensionless.
    """

    q_y: ArrayLike = 1.0
    q_psi: ArrayLike = 1.0
    q_v: ArrayLike = 1.0
    r_a: ArrayLike = 0.05
    r_delta: ArrayLike = 0.5
    s_a: ArrayLike = 0.05
    s_delta: ArrayLike = 2.0
    terminal: ArrayLike = 10.0


class Reference(NamedTuple):
    """Reference over the horizon: arrays of shape (H,); entry k is the target for x_{k+1}.

    Attributes:
        x: x_ref (m); enters only through the cross-track error when psi_ref != 0.
        y: y_ref (m).
        psi: psi_ref (rad).
        v: v_ref (m/s).
    """

    x: Array
    y: Array
    psi: Array
    v: Array


class MPCSolution(NamedTuple):
    """MPC result.

    Attributes:
        u0: (2,) first input (a, delta), to apply now.
        U: (H, 2) optimised input sequence (warm start for the next step: ``shift_warm_start``).
        cost: J(U).
        grad_norm: projected-gradient residual ``||U - clip(U - grad J(U))||`` (0 exactly at a
            KKT point of the box-constrained NLP).
    """

    u0: Array
    U: Array
    cost: Array
    grad_norm: Array


def straight_lane(v_ref: ArrayLike, y_ref: ArrayLike, horizon: int) -> Reference:
    """Straight east-bound lane ``y = y_ref``, ``psi_ref = 0``, speed ``v_ref`` over the horizon."""
    v = jnp.asarray(v_ref)
    y = jnp.asarray(y_ref, dtype=v.dtype)
    ones = jnp.ones((horizon,), dtype=jnp.result_type(v, y, float))
    return Reference(x=0.0 * ones, y=y * ones, psi=0.0 * ones, v=v * ones)


def shift_warm_start(U: ArrayLike) -> Array:
    """Shifts the input sequence by one step, repeating the last input: ``(u_1, ..., u_{H-1},
    u_{H-1})``."""
    U = jnp.asarray(U)
    return jnp.concatenate([U[1:], U[-1:]], axis=0)


def rollout(
    state: VehicleState, U: Array, dt: ArrayLike, params: BicycleParams, substeps: int
) -> VehicleState:
    """States ``x_1 .. x_H`` (leaves of shape (H,)) of the bicycle driven by U (H, 2).

    U must lie in the box (the solver projects onto it); ``bicycle_step``'s saturation then is
    the identity with derivative 1, also for inputs sitting on a bound.
    """
    states = rollout_open_loop(state, U, dt, params, substeps)
    return jax.tree.map(lambda x: x[1:], states)


def mpc_cost(
    U: Array,
    state: VehicleState,
    reference: Reference,
    u_prev: Array,
    weights: MPCWeights,
    params: BicycleParams,
    config: MPCConfig,
) -> Array:
    """J(U) of the module docstring (scalar)."""
    w = weights
    xs = rollout(state, U, config.dt, params, config.substeps)
    sin_r, cos_r = jnp.sin(reference.psi), jnp.cos(reference.psi)
    e_y = -sin_r * (xs.x - reference.x) + cos_r * (xs.y - reference.y)
    track = (
        w.q_y * e_y**2 + w.q_psi * (xs.psi - reference.psi) ** 2 + w.q_v * (xs.v - reference.v) ** 2
    )
    c = jnp.ones_like(track).at[-1].set(w.terminal)
    dU = jnp.diff(jnp.concatenate([u_prev[None], U], axis=0), axis=0)
    inputs = w.r_a * U[:, 0] ** 2 + w.r_delta * U[:, 1] ** 2
    rates = w.s_a * dU[:, 0] ** 2 + w.s_delta * dU[:, 1] ** 2
    return jnp.sum(c * track) + jnp.sum(inputs) + jnp.sum(rates)


def _newton_direction(g: Array, Hm: Array, free: Array, damping: Array) -> Array:
    """Projected-Newton direction (Bertsekas 1982) on the flattened inputs.

    Free variables get ``(H_FF + damping I)^-1 g_F`` with H_FF the Hessian block on them, made
    positive definite by clipping its eigenvalues from below at ``damping``; active ones (at a
    bound with the gradient pushing outward) get the scaled gradient ``g_i / max(H_ii, damping)``.
    """
    Fm = free[:, None] & free[None, :]
    H_ff = jnp.where(Fm, Hm, 0.0)
    lam, V = jnp.linalg.eigh(H_ff)
    lam = jnp.maximum(jnp.abs(lam), damping) + _LM * jnp.linalg.norm(jnp.where(free, g, 0.0))
    d_free = V @ ((V.T @ jnp.where(free, g, 0.0)) / lam)
    d_act = g / jnp.maximum(jnp.diag(Hm), damping)
    return jnp.where(free, d_free, d_act)


def solve_mpc(
    state: VehicleState,
    reference: Reference,
    U_warm: ArrayLike,
    u_prev: ArrayLike,
    weights: MPCWeights,
    params: BicycleParams = DEFAULT_PARAMS,
    config: MPCConfig = DEFAULT_CONFIG,
    iterations: int | None = None,
) -> MPCSolution:
    """Solves ``min_U J(U)`` s.t. ``u_min <= u_k <= u_max`` by projected Newton.

    On the flattened inputs u (2H,), with ``P = clip`` to the box, g = grad J(u), Hm = the exact
    Hessian, per iteration (a fixed number, ``lax.fori_loop``, so a vmapped batch runs evenly)::

        A = {i : u_i at a bound (within 1e-6 of the range) and g_i pushes outward}
        d_F = V diag(1 / (max(|l|, 1e-6) + 0.1 ||g_F||)) V^T g_F,  V diag(l) V^T = Hm_FF
        d_A = g_A / max(Hm_ii, 1e-6)
        u <- argmin_{alpha in {0, 1, .5, .25, .1, .03, .01, .001}} J(P(u - alpha d)).

    ``|l|`` (saddle-free) and the Levenberg term proportional to ||g_F|| keep d a descent
    direction far from the solution and vanish near it (local superlinear rate); alpha = 0 in the
    search makes the cost non-increasing. Near the solution alpha = 1 is taken and the active set
    settles, so 10-15 iterations reach IPOPT's answer to ~1e-7 from the neutral start U = 0.

    Args:
        state: current VehicleState (scalar leaves).
        reference: Reference (H,) arrays (``straight_lane`` for the lane).
        U_warm: (H, 2) initial inputs (``shift_warm_start`` of the previous solution, or zeros).
        u_prev: (2,) input applied at the previous step (enters the rate cost).
        weights: MPCWeights (traced).
        params: vehicle parameters.
        config: static MPCConfig.
        iterations: static override of ``config.iterations`` (e.g. fewer when warm).

    Returns:
        MPCSolution; dtype follows ``U_warm``.
    """
    n_iter = config.iterations if iterations is None else iterations
    U0 = jnp.asarray(U_warm)
    dtype = U0.dtype
    u_prev = jnp.asarray(u_prev, dtype)
    u_min, u_max = input_box(params, dtype)

    def cost(U: Array) -> Array:
        return mpc_cost(U, state, reference, u_prev, weights, params, config)

    grad = jax.grad(cost)
    project = lambda U: jnp.clip(U, u_min, u_max)  # noqa: E731
    U0 = project(U0)
    hess = jax.hessian(lambda u: cost(u.reshape(U0.shape)))
    lo = jnp.broadcast_to(u_min, U0.shape).ravel()
    hi = jnp.broadcast_to(u_max, U0.shape).ravel()

    def body(_, u):
        g = grad(u.reshape(U0.shape)).ravel()
        Hm = hess(u)
        near = _ACTIVE_TOL * (hi - lo)
        active = ((u <= lo + near) & (g > 0)) | ((u >= hi - near) & (g < 0))
        d = _newton_direction(g, Hm, ~active, _DAMPING * jnp.ones((), dtype))
        # projection-arc search over fixed trial steps, evaluated together; alpha = 0 keeps u,
        # so the cost never increases
        alphas = jnp.asarray(_ALPHAS, dtype)
        trials = jnp.clip(u[None] - alphas[:, None] * d[None], lo, hi)
        costs = jax.vmap(lambda v: cost(v.reshape(U0.shape)))(trials)
        return trials[jnp.argmin(costs)]

    U = lax.fori_loop(0, n_iter, body, U0.ravel()).reshape(U0.shape)
    g = grad(U)
    residual = U - project(U - g)
    return MPCSolution(u0=U[0], U=U, cost=cost(U), grad_norm=jnp.linalg.norm(residual))


_ACTIVE_TOL = 1e-6
_DAMPING = 1e-6
_ALPHAS = (0.0, 1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 0.001)
_LM = 0.1
