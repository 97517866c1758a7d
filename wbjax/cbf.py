"""Second-order control-barrier rows for the kinematic bicycle and a moving disc obstacle.

Barrier ``h(p, o) = ||p - o|| - D`` with ``D = R_v + R_o + d_s`` (5.8 m by default), AV position
``p`` (the rear-axle point of :mod:`wbjax.dynamics`), obstacle position ``o`` moving at constant
velocity ``v_o``. Position has relative degree 2 in ``u = (a, delta)``, so the condition is the
high-order (exponential) CBF with linear class-K gains ``alpha1, alpha2``::

    psi_1 = h' + alpha1 h,
    CBC   = psi_1' + alpha2 psi_1 = h'' + (alpha1 + alpha2) h' + alpha1 alpha2 h >= 0.

With ``r = p - o``, ``rho = ||r||``, ``n = r / rho``, ``r' = v e_t - v_o``,
``e_t = (cos psi, sin psi)``, ``e_n = (-sin psi, cos psi)``::

    h'  = n . r'
    h'' = (||r'||^2 - (n . r')^2) / rho + a (n . e_t) + (v^2 / L) tan(delta) (n . e_n).

``h''`` is affine in ``(a, tan delta)``; ``tan delta`` is linearised at ``delta_lin`` (exact there),
which makes ``CBC(u) = a_row . u + b`` affine in ``u`` as the QP needs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from wbjax.rt.cbf import BarrierParams  # one definition, shared with the vehicle path

Array = jax.Array


def barrier(p: Array, o: Array, clearance: Array) -> Array:
    """``h = ||p - o|| - D``."""
    return _safe_norm(p - o) - clearance


def _safe_norm(r: Array) -> Array:
    sq = jnp.sum(r**2)
    tiny = jnp.finfo(r.dtype).tiny ** 0.5
    return jnp.sqrt(jnp.where(sq > tiny, sq, tiny))


def barrier_row(
    p: Array,
    psi: Array,
    v: Array,
    o: Array,
    v_o: Array,
    params: BarrierParams,
    wheelbase: Array,
    delta_lin: Array = 0.0,
) -> tuple[Array, Array]:
    """One barrier-condition row ``(a_row, b)`` with ``CBC(u) = a_row . u + b``.

    Args:
      p: (2,) AV position sample; psi, v: AV heading (rad) and speed (m/s), known.
      o: (2,) obstacle position sample; v_o: (2,) obstacle velocity.
      params: :class:`BarrierParams`; wheelbase: L in metres.
      delta_lin: steering angle at which ``tan(delta)`` is linearised.

    Returns:
      ``a_row`` (2,) and ``b`` (scalar).
    """
    dtype = jnp.result_type(float, p, o)
    r = jnp.asarray(p, dtype) - jnp.asarray(o, dtype)
    rho = _safe_norm(r)
    n = r / rho
    e_t = jnp.stack([jnp.cos(psi), jnp.sin(psi)])
    e_n = jnp.stack([-jnp.sin(psi), jnp.cos(psi)])
    r_dot = v * e_t - v_o
    h = rho - params.clearance
    h_dot = n @ r_dot
    drift = (r_dot @ r_dot - h_dot**2) / rho  # h'' at a = 0, delta = 0
    steer = v**2 / wheelbase * (n @ e_n)  # coefficient of tan(delta)
    tan0 = jnp.tan(delta_lin)
    sec2 = 1.0 + tan0**2
    a_row = jnp.stack([n @ e_t, steer * sec2])
    k1 = params.alpha1 + params.alpha2
    k0 = params.alpha1 * params.alpha2
    b = drift + steer * (tan0 - sec2 * delta_lin) + k1 * h_dot + k0 * h
    return a_row, b


def barrier_rows(
    av_samples: Array,
    obstacle_samples: Array,
    psi: Array,
    v: Array,
    v_o: Array,
    params: BarrierParams,
    wheelbase: Array,
    delta_lin: Array = 0.0,
) -> tuple[Array, Array]:
    """Rows for every pair (i, j) of ``av_samples`` (I, 2) and ``obstacle_samples`` (J, 2).

    Returns ``A`` (I*J, 2) and ``b`` (I*J,), row ``i * J + j`` for pair (i, j).
    """
    row = lambda p, o: barrier_row(p, psi, v, o, v_o, params, wheelbase, delta_lin)  # noqa: E731
    A, b = jax.vmap(lambda p: jax.vmap(lambda o: row(p, o))(obstacle_samples))(av_samples)
    return A.reshape(-1, 2), b.reshape(-1)
