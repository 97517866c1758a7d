"""Second-order barrier rows for the vehicle path: numpy twin of :mod:`wbjax.cbf` (no JAX).

Same maths, same semantics, agreeing to rounding (tested to 1e-10 in float64). Barrier
``h(p, o) = ||p - o|| - D``; with ``r = p - o``, ``rho = ||r||``, ``n = r / rho``,
``r' = v e_t - v_o``, ``e_t = (cos psi, sin psi)``, ``e_n = (-sin psi, cos psi)``::

    h'  = n . r'
    h'' = (||r'||^2 - (n . r')^2) / rho + a (n . e_t) + (v^2 / L) tan(delta) (n . e_n)
    CBC = h'' + (alpha1 + alpha2) h' + alpha1 alpha2 h

with ``tan(delta)`` linearised at ``delta_lin`` (exact there), so ``CBC(u) = a_row . u + b`` is
affine in ``u = (a, delta)``. The norm is floored at ``sqrt(sqrt(tiny))`` as in the JAX path, so
coincident positions give finite rows (``n = 0``). Computed in float64.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["BarrierParams", "barrier", "barrier_row", "barrier_rows"]

_TINY = np.finfo(np.float64).tiny ** 0.5
"""Floor on ``||r||^2`` (the JAX path's ``_safe_norm`` in float64)."""


class BarrierParams(NamedTuple):
    """Barrier geometry and class-K gains (shared by ``wbjax.cbf``; all traced there).

    Attributes:
      clearance: D = R_v + R_o + d_s in metres (paper: 1.8 + 1.0 + 3.0).
      alpha1, alpha2: linear class-K gains of the second-order CBF, in 1/s.
    """

    clearance: float = 5.8
    alpha1: float = 1.0
    alpha2: float = 1.0


def _safe_norm(r: np.ndarray) -> np.ndarray:
    """``||r||`` over the last axis, with ``||r||^2`` floored at ``sqrt(tiny)``."""
    sq = np.sum(r**2, axis=-1)
    return np.sqrt(np.where(sq > _TINY, sq, _TINY))


def barrier(p: ArrayLike, o: ArrayLike, clearance: float) -> np.ndarray:
    """``h = ||p - o|| - D`` over the last axis (metres)."""
    r = np.asarray(p, dtype=float) - np.asarray(o, dtype=float)
    return _safe_norm(r) - clearance


def _rows(
    r: np.ndarray,
    psi: float,
    v: float,
    v_o: np.ndarray,
    params: BarrierParams,
    wheelbase: float,
    delta_lin: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows for relative positions ``r`` (N, 2): ``A`` (N, 2) and ``b`` (N,)."""
    rho = _safe_norm(r)
    n = r / rho[:, None]
    e_t = np.array([np.cos(psi), np.sin(psi)])
    e_n = np.array([-np.sin(psi), np.cos(psi)])
    r_dot = v * e_t - v_o  # the same for every pair
    h = rho - params.clearance
    h_dot = n @ r_dot
    drift = (r_dot @ r_dot - h_dot**2) / rho  # h'' at a = 0, delta = 0
    steer = v**2 / wheelbase * (n @ e_n)  # coefficient of tan(delta)
    tan0 = np.tan(delta_lin)
    sec2 = 1.0 + tan0**2
    A = np.stack([n @ e_t, steer * sec2], axis=-1)
    k1 = params.alpha1 + params.alpha2
    k0 = params.alpha1 * params.alpha2
    b = drift + steer * (tan0 - sec2 * delta_lin) + k1 * h_dot + k0 * h
    return A, b


def barrier_row(
    p: ArrayLike,
    psi: float,
    v: float,
    o: ArrayLike,
    v_o: ArrayLike,
    params: BarrierParams,
    wheelbase: float,
    delta_lin: float = 0.0,
) -> tuple[np.ndarray, float]:
    """One barrier-condition row ``(a_row, b)`` with ``CBC(u) = a_row . u + b``.

    Args:
      p: (2,) AV position (rear axle), m; psi, v: AV heading (rad) and speed (m/s).
      o: (2,) obstacle position, m; v_o: (2,) obstacle velocity, m/s.
      params: :class:`BarrierParams`; wheelbase: L in metres.
      delta_lin: steering angle (rad) at which ``tan(delta)`` is linearised.

    Returns:
      ``a_row`` (2,) and ``b`` (float).
    """
    r = np.asarray(p, dtype=float) - np.asarray(o, dtype=float)
    A, b = _rows(r[None], psi, v, np.asarray(v_o, dtype=float), params, wheelbase, delta_lin)
    return A[0], float(b[0])


def barrier_rows(
    av_samples: ArrayLike,
    obstacle_samples: ArrayLike,
    psi: float,
    v: float,
    v_o: ArrayLike,
    params: BarrierParams,
    wheelbase: float,
    delta_lin: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows for every pair (i, j) of ``av_samples`` (I, 2) and ``obstacle_samples`` (J, 2).

    Vectorised over the I*J pairs (``r_ij = p_i - o_j`` by broadcasting).

    Returns:
      ``A`` (I*J, 2) and ``b`` (I*J,), row ``i * J + j`` for pair (i, j).
    """
    p = np.asarray(av_samples, dtype=float)
    o = np.asarray(obstacle_samples, dtype=float)
    r = (p[:, None, :] - o[None, :, :]).reshape(-1, 2)
    return _rows(r, psi, v, np.asarray(v_o, dtype=float), params, wheelbase, delta_lin)
