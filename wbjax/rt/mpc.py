"""Nominal MPC for the vehicle path: the NLP of :mod:`wbjax.mpc`, one solve per call (no JAX).

The same problem as the batch path (and as ``wbjax.reference.mpc``, IPOPT): single shooting on
``U = (u_0, ..., u_{H-1})``, ``u_k = (a_k, delta_k)``, through the kinematic bicycle of
``wbjax.rt.dynamics.bicycle_step`` (zero-order hold, RK4 on ``substeps`` sub-steps, no reversing),
with ``u_{-1} = u_prev`` and the reference ``r_k`` for the state ``x_{k+1}``::

    J(U) = sum_k c_k [ q_y e_y^2 + q_psi (psi - psi_ref)^2 + q_v (v - v_ref)^2 ](x_{k+1}, r_k)
         + sum_k [ r_a a_k^2 + r_delta delta_k^2 + s_a (a_k - a_{k-1})^2
                   + s_delta (delta_k - delta_{k-1})^2 ],
    e_y = -sin(psi_ref) (x - x_ref) + cos(psi_ref) (y - y_ref),

``c_k = 1`` for k < H - 1 and ``c_{H-1} = terminal``; ``min_U J(U)`` s.t. ``u_min <= u_k <= u_max``.

Solver: projected Gauss-Newton (Bertsekas' projected Newton with the Gauss-Newton Hessian). J is a
sum of squares ``||r(U)||^2`` (every term above is a weighted square), so with ``Jr = dr/dU``
(state sensitivities ``G_{k+1} = A_k G_k + B_k E_k`` from the RK4 step's exact Jacobians) the
gradient ``g = 2 Jr^T r`` is exact and ``2 Jr^T Jr`` is a positive-definite Hessian model (the
input terms alone make it PD). Per iteration, on the flattened inputs::

    A   = {i : u_i at a bound (within 1e-9 of the range) and g_i pushes outward}
    d_F = (2 Jr^T Jr)_FF^-1 g_F,   d_A = g_A / (2 Jr^T Jr)_ii
    u  <- P(u - alpha d), alpha = 1, 1/2, 1/4, ... the first with Armijo decrease (1e-4),

stopping when ``max |u - P(u - g)| <= 1e-5``. Gauss-Newton converges only linearly, and slowly
where the residuals are large (the car far off the lane after an avoidance: measured 60
iterations without reaching the tolerance), so once the projected gradient shrinks by less
than 10x in an iteration the solver switches to Newton: the exact Hessian is the Gauss-Newton
term plus ``sum_k Z_k^T (p_{k+1} . d2f/dz2) Z_k`` (costates ``p`` from one backward sweep,
``d2f`` by central differences of the exact step Jacobians), used on the free block when it is
positive definite (Cholesky), else the Gauss-Newton step.

A fixed point is a KKT point of the box-constrained NLP (the gradient is exact), so the answer is
IPOPT's up to the stopping tolerance (tested: first input to 1e-3 and better). Why not the
control-limited DDP the brief suggests: the same Gauss-Newton model, but the dense 2H x 2H
system (40 x 40) is cheaper in numpy than H Python-level Riccati steps, and the active set is
handled exactly as in the JAX solver. The solver's rollout (:func:`_trajectory`) runs the scalar
heading/speed recursion (RK4 integrates both exactly) and then every RK4 stage of the horizon in
one vectorised pass, which also gives the step Jacobians (:func:`_partials`); the state
sensitivities ``d x_k / d u_j`` are prefix sums over the steps (:func:`_sensitivities`), not an
H-step matrix recursion. :func:`rollout` (scalar Python) stays the reference. The no-reverse
stop is in the rollout (the JAX path's cost); its Jacobian holds the stopping time fixed (a
Gauss-Newton approximation, exact elsewhere).

A solve can be split over calls (:meth:`MPC.begin`, :meth:`MPC.advance`, :meth:`MPC.result`)
with the same iterates: the controller begins a replan one step early (``rt.controller``).

:class:`MPCConfig` and :class:`MPCWeights` repeat ``wbjax.mpc``'s fields and defaults (a test
checks they are equal), so that this module imports no JAX.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from wbjax.rt.dynamics import DEFAULT_PARAMS, SUBSTEPS, BicycleParams, rk4_step

__all__ = [
    "DEFAULT_CONFIG",
    "DEFAULT_WEIGHTS",
    "MPC",
    "MPCConfig",
    "MPCProgress",
    "MPCSolution",
    "MPCWeights",
    "Reference",
    "TimedReference",
    "mpc_cost",
    "predict",
    "rollout",
    "shift_warm_start",
    "solve_mpc",
    "straight_lane",
    "timed_window",
]


class MPCConfig(NamedTuple):
    """Static MPC settings of both paths (hashable; the batch path passes it as a static
    argument; ``wbjax.mpc`` imports this one definition).

    Attributes:
      horizon: H steps of the MPC's own grid. 10 steps of 0.1 s look 1 s (8 m at 8 m/s) ahead:
        DESIGN.md asks for 1-2 s; 1 s is enough to settle a 3 m offset in closed loop with the
        default weights, and a short horizon keeps the solve cheap.
      dt: the MPC's step, s (zero-order hold of each input over dt). The closed loop replans
        every ``dt`` (10 Hz) and applies the plan's current entry in between (the safety filter
        runs at the control rate, 20 Hz).
      iterations: the batch path's fixed iLQR iteration count for a cold start (15: from U = 0
        the test states reach IPOPT's solution to ~1e-7 in 10-15; warm starts pass fewer); the
        vehicle path's iteration cap (its solver stops on its tolerance, usually far earlier).
      substeps: RK4 sub-steps per MPC step (2: h = 0.05 s, the plant's integration step).
    """

    horizon: int = 10
    dt: float = 0.1
    iterations: int = 15
    substeps: int = SUBSTEPS


DEFAULT_CONFIG = MPCConfig()
"""H = 10 steps of 0.1 s (1 s), 15 iterations, 2 RK4 sub-steps."""


class MPCWeights(NamedTuple):
    """Cost weights of both paths (non-negative; see the module docstring). The batch path
    traces them (sweep or tune them without recompiling): its leaves may be arrays.

    Units: q_y per m^2, q_psi per rad^2, q_v per (m/s)^2, r_a and s_a per (m/s^2)^2, r_delta and
    s_delta per rad^2; terminal is dimensionless.
    """

    q_y: float = 1.0
    q_psi: float = 1.0
    q_v: float = 1.0
    r_a: float = 0.05
    r_delta: float = 0.5
    s_a: float = 0.05
    s_delta: float = 2.0
    terminal: float = 10.0


DEFAULT_WEIGHTS = MPCWeights()


class Reference(NamedTuple):
    """Reference over the horizon, (H,) arrays; entry k is the target for ``x_{k+1}``."""

    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray


class MPCSolution(NamedTuple):
    """MPC result.

    Attributes:
      u0: (2,) first input (a, delta).
      U: (H, 2) the input sequence (``shift_warm_start`` it for the next step).
      cost: J(U).
      grad_norm: projected-gradient residual ``||U - clip(U - grad J)||`` (0 at a KKT point).
      iters: iterations taken.
      converged: stopped on the tolerance, not on the iteration cap.
    """

    u0: np.ndarray
    U: np.ndarray
    cost: float
    grad_norm: float
    iters: int
    converged: bool


def straight_lane(v_ref: float, y_ref: float, horizon: int) -> Reference:
    """Straight east-bound lane ``y = y_ref``, ``psi_ref = 0``, speed ``v_ref``."""
    ones = np.ones(horizon)
    return Reference(x=0.0 * ones, y=float(y_ref) * ones, psi=0.0 * ones, v=float(v_ref) * ones)


class TimedReference(NamedTuple):
    """A reference over time on the MPC's grid (a curved road's, built by
    ``wbjax.road.reference_arrays``): entry j is the target for the state at time
    ``t0 + (j + 1) dt``, ``dt`` the MPC's step; (n,) each, n >= the horizon.

    The batch path's ``Scenario.reference`` has this layout (with ``t0 = 0``, the run's start);
    :func:`timed_window` slices it as the batch path does."""

    x: tuple[float, ...]
    y: tuple[float, ...]
    psi: tuple[float, ...]
    v: tuple[float, ...]
    t0: float = 0.0


def timed_window(reference: TimedReference, t: float, dt: float, horizon: int) -> Reference:
    """The H entries the MPC tracks when it plans at time t: ``j .. j + H - 1`` with
    ``j = round((t - t0) / dt)`` the MPC step (the batch path's ``plan_index = k //
    replan_every`` at its replan steps, ``t = k dt_control``), the start clamped to
    ``[0, n - H]`` as ``jax.lax.dynamic_slice_in_dim`` clamps the batch path's
    ``scenarios.reference_window`` (past the end the last H entries)."""
    n = len(reference.x)
    j = min(max(round((t - reference.t0) / dt), 0), n - horizon)
    return Reference(*(np.asarray(r[j : j + horizon], dtype=float) for r in reference[:4]))


def shift_warm_start(U: ArrayLike) -> np.ndarray:
    """``(u_1, ..., u_{H-1}, u_{H-1})``."""
    U = np.asarray(U, dtype=float)
    return np.concatenate([U[1:], U[-1:]], axis=0)


# ----------------------------------------------------------------------------- rollout


def predict(
    state: ArrayLike,
    u: ArrayLike,
    dt: float,
    params: BicycleParams = DEFAULT_PARAMS,
    substeps: int = SUBSTEPS,
) -> tuple[float, float, float, float]:
    """The state ``(x, y, psi, v)`` after ``dt`` s under the held input ``u`` (clipped to the
    box): ``rt.dynamics.rk4_step``, the plant's own integrator (``rt.dynamics.bicycle_step``)."""
    a = min(max(float(u[0]), params.a_min), params.a_max)
    d = min(max(float(u[1]), params.delta_min), params.delta_max)
    s = tuple(float(x) for x in state)
    return rk4_step(s, a, d, float(dt), 1.0 / params.wheelbase, substeps)


def rollout(
    state: ArrayLike, U: ArrayLike, dt: float, params: BicycleParams, substeps: int
) -> np.ndarray:
    """States ``x_0 .. x_H`` (H + 1, 4) of the bicycle driven by U (H, 2), U in the box."""
    s = tuple(float(c) for c in state)
    inv_l = 1.0 / params.wheelbase
    out = [s]
    for a, d in np.asarray(U, dtype=float).tolist():
        s = rk4_step(s, a, d, dt, inv_l, substeps)
        out.append(s)
    return np.array(out)


_RK4_C = np.array([1.0, 2.0, 2.0, 1.0]) / 6.0  # stage weights
_RK4_E = np.array([0.0, 0.5, 0.5, 1.0])  # stage time offsets (in h)
_RK4_N = np.array([0.0, 0.0, 0.25, 0.5])  # the h^2 coefficient of the stages' heading

# rows 0-1 of a step's partials T (x and y by z = (psi_k, v_k, a_k, delta_k)) from the stage
# sums S[a, b] (a: V sin P, V cos P, sin P, cos P; b: 1, w qv, w qa, Q, qv), flattened a * 5 + b;
# the delta columns are then scaled by d w / d delta
_T_FROM_S = np.zeros((20, 8))
for _col, _terms in enumerate(
    [
        [(0, 0, -1.0)],
        [(3, 0, 1.0), (0, 1, -1.0)],
        [(3, 4, 1.0), (0, 2, -1.0)],
        [(0, 3, -1.0)],
        [(1, 0, 1.0)],
        [(2, 0, 1.0), (1, 1, 1.0)],
        [(2, 4, 1.0), (1, 2, 1.0)],
        [(1, 3, 1.0)],
    ]
):
    for _a, _b, _s in _terms:
        _T_FROM_S[_a * 5 + _b, _col] = _s


@functools.lru_cache(maxsize=8)
def _rk4_grid(substeps: int):
    """Per (substep, stage) column: weight c and the constants g1, g2 of the stage's time
    ``qv = h g1`` and heading coefficient ``qa = h^2 g2`` (h the sub-step)."""
    ks = np.repeat(np.arange(substeps, dtype=float), 4)
    e = np.tile(_RK4_E, substeps)
    return np.tile(_RK4_C, substeps), ks + e, ks * (0.5 * ks + e) + np.tile(_RK4_N, substeps)


class _Stages(NamedTuple):
    """A rollout's per-step values (H,) and RK4 stage values (H, 4 substeps); see
    :func:`_trajectory`. ``w`` is (H, 1); V the stage speed, Q = v qv + a qa."""

    a: np.ndarray
    v: np.ndarray
    tau: np.ndarray
    stops: np.ndarray
    tn: np.ndarray
    w: np.ndarray
    hs: np.ndarray
    qv: np.ndarray
    qa: np.ndarray
    Q: np.ndarray
    V: np.ndarray
    cP: np.ndarray
    sP: np.ndarray


def _stage_values(psi, v, U, tau, stops, tn, wheelbase: float, substeps: int) -> _Stages:
    """Every RK4 stage of every step from the steps' start heading and speed (H,), vectorised:
    ``V = v + a qv``, ``P = psi + w (v qv + a qa)``, ``qv = h g1``, ``qa = h^2 g2``."""
    c, g1, g2 = _rk4_grid(substeps)
    a = U[:, 0]
    hs = tau / substeps
    h = hs[:, None]
    qv = h * g1
    qa = (h * h) * g2
    w = (tn / wheelbase)[:, None]
    av, vv = a[:, None], v[:, None]
    V = vv + av * qv
    Q = vv * qv + av * qa
    P = psi[:, None] + w * Q
    return _Stages(a, v, tau, stops, tn, w, hs, qv, qa, Q, V, np.cos(P), np.sin(P))


def _trajectory(state, U: np.ndarray, dt: float, wheelbase: float, substeps: int):
    """:func:`rollout`'s states ``x_0 .. x_H`` (H + 1, 4) and its :class:`_Stages`, vectorised.

    RK4 integrates speed and heading exactly (both polynomial in time within a step), so they
    follow the scalar recursion ``psi_{k+1} = psi_k + w_k (v_k tau_k + a_k tau_k^2 / 2)``,
    ``v_{k+1} = v_k + a_k tau_k`` (0 after a stop, ``tau_k`` the time to it, else dt); the
    positions are then prefix sums over the steps of ``h sum_stages c V (cos P, sin P)``. Equal
    to :func:`rollout` to rounding (tested).
    """
    x0, y0, psi, v = state
    tn = np.tan(U[:, 1])
    inv_l = 1.0 / wheelbase
    n = U.shape[0]
    psis, vs, taus, stops = [psi], [v], [dt] * n, [False] * n
    for k, (a, t) in enumerate(zip(U[:, 0].tolist(), tn.tolist(), strict=True)):
        tau = dt
        if a < 0.0:
            t_s = -v / a
            if t_s < dt:
                stops[k], tau = True, max(t_s, 0.0)
                taus[k] = tau
        psi += t * inv_l * (v * tau + 0.5 * a * tau * tau)
        v = 0.0 if stops[k] else v + a * tau
        psis.append(psi)
        vs.append(v)
    X = np.empty((n + 1, 4))
    X[:, 2] = psis
    X[:, 3] = vs
    st = _stage_values(
        X[:-1, 2], X[:-1, 3], U, np.array(taus), np.array(stops), tn, wheelbase, substeps
    )
    c = _rk4_grid(substeps)[0]
    X[0, :2] = x0, y0
    X[1:, 0] = (st.V * st.cP) @ c * st.hs
    X[1:, 1] = (st.V * st.sP) @ c * st.hs
    X[:, :2] = np.cumsum(X[:, :2], axis=0)
    return X, st


def _stages_at(X: np.ndarray, U: np.ndarray, dt: float, wheelbase: float, substeps: int):
    """:class:`_Stages` of the steps from states X (H, 4) (each step's own start), U (H, 2)."""
    a, v = U[:, 0], X[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_s = np.where(a < 0, -v / np.where(a < 0, a, -1.0), np.inf)
    stops = t_s < dt
    tau = np.where(stops, np.maximum(t_s, 0.0), dt)
    return _stage_values(X[:, 2], v, U, tau, stops, np.tan(U[:, 1]), wheelbase, substeps)


class _Partials(NamedTuple):
    """A step's partial derivatives (each (H,)): ``T[i][j] = d x_{k+1, i} / d z_j`` for the
    position rows i = x, y (``xy`` (H, 8), row-major) and the heading row
    ``psi_{k+1} = psi_k + T21 v_k + T22 a_k + T23 delta_k``; the speed row is
    ``v_{k+1} = (1 - stop) (v_k + tau a_k)``. z = (psi_k, v_k, a_k, delta_k)."""

    xy: np.ndarray
    T21: np.ndarray
    T22: np.ndarray
    T23: np.ndarray
    keep: np.ndarray  # 1 - stop
    tau: np.ndarray


def _partials(st: _Stages, wheelbase: float, substeps: int) -> _Partials:
    """The step partials of :class:`_Partials` in closed form.

    ``x_{k+1} = x_k + sum c h V cos P`` (y with sin), V and P as in :func:`_stage_values`,
    differentiated term by term in z: one einsum over the stages gives the sums S[a, b] of
    ``c h base_a mult_b`` (base: V sin P, V cos P, sin P, cos P; mult: 1, w qv, w qa, Q, qv),
    from which ``_T_FROM_S`` picks the entries; d w / d delta = (1 + tan^2 delta) / L. A
    stopping step integrates over the fixed ``tau`` and zeroes the speed row.
    """
    c = _rk4_grid(substeps)[0]
    w, tau, tn = st.w[:, 0], st.tau, st.tn
    dw = (1.0 + tn * tn) / wheelbase
    base = np.stack([st.V * st.sP, st.V * st.cP, st.sP, st.cP])
    mult = np.stack([np.ones_like(st.Q), st.w * st.qv, st.w * st.qa, st.Q, st.qv])
    S = np.einsum("ank,bnk,k->nab", base, mult, c) * st.hs[:, None, None]
    xy = S.reshape(-1, 20) @ _T_FROM_S
    xy[:, 3] *= dw
    xy[:, 7] *= dw
    keep = 1.0 - st.stops
    return _Partials(
        xy, w * tau, 0.5 * w * tau * tau, dw * (st.v * tau + 0.5 * st.a * tau * tau), keep, tau
    )


def _ab(p: _Partials) -> tuple[np.ndarray, np.ndarray]:
    """``A_k`` (H, 4, 4) and ``B_k`` (H, 4, 2) from the step partials."""
    n = p.tau.shape[0]
    T = np.zeros((n, 4, 4))
    T[:, :2, :] = p.xy.reshape(n, 2, 4)
    T[:, 2, 0] = 1.0
    T[:, 2, 1] = p.T21
    T[:, 2, 2] = p.T22
    T[:, 2, 3] = p.T23
    T[:, 3, 1] = p.keep
    T[:, 3, 2] = p.keep * p.tau
    A = np.zeros((n, 4, 4))
    A[:, 0, 0] = 1.0
    A[:, 1, 1] = 1.0
    A[:, :, 2:] = T[:, :, :2]
    return A, T[:, :, 2:]


def _jacobians(X: np.ndarray, U: np.ndarray, dt: float, wheelbase: float, substeps: int):
    """``A_k = dx_{k+1}/dx_k`` (H, 4, 4) and ``B_k = dx_{k+1}/du_k`` (H, 4, 2), closed form.

    Within a step the speed is affine in time and the yaw rate ``v w`` (``w = tan(delta) / L``)
    too, so RK4 integrates speed and heading exactly, and every RK4 stage of every sub-step has
    ``V = v + a qv``, ``P = psi + w (v qv + a qa)`` with constants ``qv, qa`` of the stage and
    ``h = tau / substeps`` (:func:`_stage_values`); :func:`_partials` differentiates
    ``x_{k+1} = x_k + sum c h V cos P`` (y with sin) term by term. Equal to the forward-mode
    :func:`_jacobians_rk4` to rounding (tested), about 3x cheaper.
    """
    return _ab(_partials(_stages_at(X, U, dt, wheelbase, substeps), wheelbase, substeps))


@functools.lru_cache(maxsize=8)
def _lower(horizon: int) -> np.ndarray:
    """``L[k, j] = 1`` for k > j, (H + 1, H): state k depends on input j."""
    return np.tril(np.ones((horizon + 1, horizon)), -1)


def _prefix(W: np.ndarray) -> np.ndarray:
    """``out[k] = sum_{i < k} W[i]``, (H + 1, H) from W (H, H)."""
    out = np.empty((W.shape[0] + 1, W.shape[1]))
    out[0] = 0.0
    np.cumsum(W, axis=0, out=out[1:])
    return out


def _sensitivities(p: _Partials, horizon: int) -> np.ndarray:
    """``G[k, i, j, m] = d x_{k,i} / d u_{j,m}``, (H + 1, 4, H, 2), by prefix sums.

    The step's structure (position rows, the heading and speed rows of :class:`_Partials`)
    turns ``G_{k+1} = A_k G_k + B_k E_k`` into closed forms over ``L[k, j] = [k > j]``:
    ``dv_k/da_j = tau_j prod_{j <= i < k} keep_i``; ``dpsi_k/du_j = L (T22, T23)_j + sum_{i<k}
    T21_i dv_i/du_j``; ``dx_k/du_j = L (T02, T03)_j + sum_{i<k} (T00_i dpsi_i/du_j + T01_i
    dv_i/du_j)`` and y alike. Equal to the recursion to rounding (tested).
    """
    H = horizon
    L = _lower(H)
    if p.keep.all():
        reach = L
    else:  # prod_{j <= i < k} keep_i: no stop among the steps j .. k - 1
        stops_before = np.concatenate([[0.0], np.cumsum(1.0 - p.keep)])
        reach = L * (stops_before[:, None] == stops_before[None, :H])
    G = np.zeros((H + 1, 4, H, 2))
    gv = G[:, 3, :, 0]
    np.multiply(reach, p.tau, out=gv)
    gpsi = G[:, 2]  # (H + 1, H, 2)
    np.multiply(L[:, :, None], np.column_stack([p.T22, p.T23]), out=gpsi)
    gpsi[1:, :, 0] += np.cumsum(p.T21[:, None] * gv[:H], axis=0)  # (delta: no speed term)
    xy = p.xy.reshape(H, 2, 4)  # (step, row x|y, z)
    coupled = xy[:, :, 0, None, None] * gpsi[:H, None] + xy[:, :, 1, None, None] * G[:H, None, 3]
    G[1:, :2] = np.cumsum(coupled, axis=0)
    G[:, :2] += L[:, None, :, None] * xy[None, :, :, 2:].transpose(0, 2, 1, 3)
    return G


def _jacobians_rk4(X: np.ndarray, U: np.ndarray, dt: float, wheelbase: float, substeps: int):
    """:func:`_jacobians` by forward-mode through the RK4 stages (the reference it is tested on).

    Forward-mode through the RK4 stages. Only heading and speed feed back into the derivative,
    so the tangents carried are those of (x, y, psi, v) with respect to z = (psi_k, v_k, a_k,
    delta_k), rows (4, H, 4); the x_k, y_k columns of A are the identity. The speed is affine in
    time, so its tangent is closed form. A stopping step integrates over the fixed ``tau`` and
    zeroes the speed row.
    """
    n = U.shape[0]
    a, d = U[:, 0], U[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_s = np.where(a < 0, -X[:, 3] / np.where(a < 0, a, -1.0), np.inf)
    stops = t_s < dt
    h = np.where(stops, np.maximum(t_s, 0.0), dt) / substeps
    w = np.tan(d) / wheelbase
    dw = (1.0 + np.tan(d) ** 2) / wheelbase  # d w / d delta
    x, y, psi, v = X[:, 0].copy(), X[:, 1].copy(), X[:, 2].copy(), X[:, 3].copy()
    zero, one = np.zeros(n), np.ones(n)
    tx = np.zeros((4, n))  # d x / d z, columns (psi_k, v_k, a_k, delta_k) as rows here
    ty = np.zeros((4, n))
    tp = np.stack([one, zero, zero, zero])
    tv = np.stack([zero, one, zero, zero])
    e_d = np.stack([zero, zero, zero, dw])  # d w / d z

    def f(p, vv, tpp, tvv):
        c, sn = np.cos(p), np.sin(p)
        return (
            vv * c,
            vv * sn,
            vv * w,
            c * tvv - (vv * sn) * tpp,
            sn * tvv + (vv * c) * tpp,
            w * tvv + vv * e_d,
        )

    ta = np.stack([zero, zero, one, zero])  # d a / d z
    for _ in range(substeps):
        k1 = f(psi, v, tp, tv)
        v2, tv2 = v + 0.5 * h * a, tv + 0.5 * h * ta
        k2 = f(psi + 0.5 * h * k1[2], v2, tp + 0.5 * h * k1[5], tv2)
        k3 = f(psi + 0.5 * h * k2[2], v2, tp + 0.5 * h * k2[5], tv2)
        v4, tv4 = v + h * a, tv + h * ta
        k4 = f(psi + h * k3[2], v4, tp + h * k3[5], tv4)
        h6 = h / 6.0
        x = x + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        y = y + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        psi = psi + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        tx = tx + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
        ty = ty + h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
        tp = tp + h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
        v, tv = v4, tv4
    T = np.stack([tx, ty, tp, tv]).transpose(2, 0, 1)  # (H, 4 rows, 4 z-columns)
    T[stops, 3, :] = 0.0
    A = np.zeros((n, 4, 4))
    A[:, 0, 0] = 1.0
    A[:, 1, 1] = 1.0
    A[:, :, 2:] = T[:, :, :2]
    return A, T[:, :, 2:]


def _second_order(X, U, p, dt: float, wheelbase: float, substeps: int) -> np.ndarray:
    """``M_k = d2 (p_{k+1} . f(x_k, u_k)) / dz2`` (H, 4, 4), z = (psi_k, v_k, a_k, delta_k).

    Central differences of the exact Jacobians (step 1e-6 relative), all 8 H perturbed points in
    one vectorised :func:`_jacobians` call. Only the Hessian model uses it (the gradient is
    exact), so its ~1e-8 error affects the convergence rate, not the answer.
    """
    H = U.shape[0]
    Xs = np.tile(X, (8, 1))
    Us = np.tile(U, (8, 1))
    scale = np.maximum(np.abs(np.column_stack([X[:, 2:], U])), 1.0)
    h = 1e-6 * scale  # (H, 4)
    for j in range(4):
        for sgn, blk in ((1.0, 2 * j), (-1.0, 2 * j + 1)):
            rows = slice(blk * H, (blk + 1) * H)
            if j < 2:
                Xs[rows, 2 + j] += sgn * h[:, j]
            else:
                Us[rows, j - 2] += sgn * h[:, j]
    A, B = _jacobians(Xs, Us, dt, wheelbase, substeps)
    Jz = np.concatenate([A[:, :, 2:], B], axis=2).reshape(8, H, 4, 4)  # d f / d z
    pJ = np.einsum("ki,bkij->bkj", p, Jz)  # (8, H, 4)
    M = np.empty((H, 4, 4))
    for j in range(4):
        M[:, j, :] = (pJ[2 * j] - pJ[2 * j + 1]) / (2.0 * h[:, j : j + 1])
    return 0.5 * (M + M.transpose(0, 2, 1))


def _newton_or_gn(full, gn, free, g):
    """The free block's step: Newton (``full``) where its block is positive definite, else the
    Gauss-Newton model (always positive definite)."""
    if full is None and free.all():
        return np.linalg.solve(gn, g)
    ix = np.ix_(free, free)
    if full is not None:
        try:
            L = np.linalg.cholesky(full[ix])
            return np.linalg.solve(L.T, np.linalg.solve(L, g[free]))
        except np.linalg.LinAlgError:
            pass
    return np.linalg.solve(gn[ix], g[free])


# ----------------------------------------------------------------------------- cost


def _check_weights(weights: MPCWeights) -> np.ndarray:
    w = np.asarray([float(x) for x in weights])
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"MPC weights must be finite and >= 0, got {weights}")
    if weights.r_a <= 0 or weights.r_delta <= 0:
        raise ValueError("MPC weights r_a and r_delta must be > 0 (they make the Hessian PD)")
    return w


def _input_residual_matrix(weights: MPCWeights, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``r_u = D u - E u_prev`` over the flat inputs (2H,): input and rate terms."""
    H = horizon
    eye = np.eye(2 * H)
    diff = eye - np.eye(2 * H, k=-2)
    sr = np.sqrt(np.tile([weights.r_a, weights.r_delta], H))
    ss = np.sqrt(np.tile([weights.s_a, weights.s_delta], H))
    D = np.concatenate([sr[:, None] * eye, ss[:, None] * diff])
    E = np.zeros((4 * H, 2))
    E[2 * H, 0] = ss[0]
    E[2 * H + 1, 1] = ss[1]
    return D, E


def _tracking_rows(psi_ref: np.ndarray, weights: MPCWeights) -> np.ndarray:
    """The tracking residuals' rows C (H, 3, 4), weights included: ``res_k = C_k (x_{k+1} -
    r_k)`` with ``e_y = -sin(psi_ref) (x - x_ref) + cos(psi_ref) (y - y_ref)``."""
    H = psi_ref.shape[0]
    c = np.ones(H)
    c[-1] = weights.terminal
    sq = np.sqrt(c)[:, None] * np.sqrt([weights.q_y, weights.q_psi, weights.q_v])
    C = np.zeros((H, 3, 4))
    C[:, 0, 0], C[:, 0, 1] = -np.sin(psi_ref), np.cos(psi_ref)
    C[:, 1, 2] = 1.0
    C[:, 2, 3] = 1.0
    return sq[:, :, None] * C


def _tracking(X: np.ndarray, reference: Reference, weights: MPCWeights):
    """Tracking residuals (H, 3) and their state rows C (H, 3, 4), weights included."""
    H = X.shape[0] - 1
    c = np.ones(H)
    c[-1] = weights.terminal
    sq = np.sqrt(c)[:, None] * np.sqrt([weights.q_y, weights.q_psi, weights.q_v])
    xs = X[1:]
    sr, cr = np.sin(reference.psi), np.cos(reference.psi)
    e_y = -sr * (xs[:, 0] - reference.x) + cr * (xs[:, 1] - reference.y)
    res = sq * np.stack([e_y, xs[:, 2] - reference.psi, xs[:, 3] - reference.v], axis=1)
    C = np.zeros((H, 3, 4))
    C[:, 0, 0], C[:, 0, 1] = -sr, cr
    C[:, 1, 2] = 1.0
    C[:, 2, 3] = 1.0
    return res, sq[:, :, None] * C


def mpc_cost(
    U: ArrayLike,
    state: ArrayLike,
    reference: Reference,
    u_prev: ArrayLike,
    weights: MPCWeights = DEFAULT_WEIGHTS,
    params: BicycleParams = DEFAULT_PARAMS,
    config: MPCConfig = DEFAULT_CONFIG,
) -> float:
    """J(U) of the module docstring."""
    U = np.asarray(U, dtype=float)
    ref = Reference(*(np.broadcast_to(np.asarray(r, float), (config.horizon,)) for r in reference))
    X = rollout(state, U, config.dt, params, config.substeps)
    res, _ = _tracking(X, ref, weights)
    D, E = _input_residual_matrix(weights, config.horizon)
    r_u = D @ U.ravel() - E @ np.asarray(u_prev, dtype=float)
    return float(np.sum(res * res) + r_u @ r_u)


# ----------------------------------------------------------------------------- solver


@dataclasses.dataclass
class MPCProgress:
    """A solve under way (:meth:`MPC.begin`); :meth:`MPC.advance` updates it in place.

    Attributes:
      state, target, u_prev: the problem (the target as :meth:`MPC._target` rows).
      cap: iteration cap; capped_mode: a cap given by the caller (no model at the last iterate).
      u: the current iterate, flat (2H,); cost: J(u) (None before the first model).
      traj: the trajectory at u (from the line search), reused by the model.
      model: (gradient, Gauss-Newton Hessian, exact Hessian or None) at u; None until evaluated.
      it: iterations (steps) taken; done, converged, capped: the stop and its reason.
    """

    state: tuple
    target: tuple
    u_prev: np.ndarray
    cap: int
    capped_mode: bool
    u: np.ndarray
    cost: float | None = None
    traj: tuple | None = None
    model: tuple | None = None
    it: int = 0
    use_full: bool = False  # Gauss-Newton first; Newton once its rate is slow
    pg_old: float = np.inf
    step_size: float = np.inf
    u_last: np.ndarray | None = None
    g_last: np.ndarray | None = None
    done: bool = False
    converged: bool = False
    capped: bool = False


class MPC:
    """The nominal MPC, set up once (weights, vehicle, config), warm-started across calls.

    ``solve(state, reference, u_prev)`` starts from the shifted previous solution (zeros at
    first; ``reset()`` forgets it) and returns an :class:`MPCSolution`.
    """

    def __init__(
        self,
        weights: MPCWeights = DEFAULT_WEIGHTS,
        params: BicycleParams = DEFAULT_PARAMS,
        config: MPCConfig = DEFAULT_CONFIG,
        *,
        tol: float = 1e-5,
        max_iter: int | None = None,
        exact_hessian: bool = True,
    ) -> None:
        _check_weights(weights)
        if config.horizon < 1 or config.substeps < 1 or not config.dt > 0:
            raise ValueError(f"MPCConfig needs horizon, substeps >= 1 and dt > 0; got {config}")
        self.weights, self.params, self.config = weights, params, config
        self.tol = float(tol)
        self.exact_hessian = bool(exact_hessian)
        self.max_iter = config.iterations if max_iter is None else int(max_iter)
        H = config.horizon
        self._D, self._E = _input_residual_matrix(weights, H)
        self._HD = 2.0 * self._D.T @ self._D
        self._lo = np.tile([params.a_min, params.delta_min], H)
        self._hi = np.tile([params.a_max, params.delta_max], H)
        self._near = 1e-9 * (self._hi - self._lo)  # "at a bound"
        self._target_cache: tuple[np.ndarray, np.ndarray] | None = None
        self.U_prev: np.ndarray | None = None

    def reset(self) -> None:
        self.U_prev = None

    def _target(self, reference: Reference) -> tuple[np.ndarray, np.ndarray]:
        """The reference as states R (H, 4) and the weighted tracking rows C (H, 3, 4), with
        residuals ``res_k = C_k (x_{k+1} - R_k)``; cached for the last reference seen."""
        H = self.config.horizon
        R = np.column_stack([np.broadcast_to(np.asarray(r, float), (H,)) for r in reference])
        cached = self._target_cache
        if cached is None or not np.array_equal(cached[0], R):
            cached = self._target_cache = (R, _tracking_rows(R[:, 2], self.weights))
        return cached

    def _cost(self, u: np.ndarray, state, target, u_prev: np.ndarray):
        """(J(u), the trajectory ``(X, stages)``) at the flat inputs u (2H,)."""
        cfg = self.config
        traj = _trajectory(state, u.reshape(-1, 2), cfg.dt, self.params.wheelbase, cfg.substeps)
        R, C = target
        res = (C @ (traj[0][1:] - R)[:, :, None]).ravel()  # res_k = C_k (x_{k+1} - r_k)
        r_u = self._D @ u - self._E @ u_prev
        return float(res @ res + r_u @ r_u), traj

    def _model(self, u: np.ndarray, state, target, u_prev: np.ndarray, traj=None, full=False):
        """Cost, exact gradient and Gauss-Newton Hessian at the flat inputs u (2H,); with
        ``full``, also the exact Hessian (``None`` otherwise). ``traj``: the trajectory at u
        from :meth:`_cost` (the accepted line-search trial), reused."""
        cfg, H = self.config, self.config.horizon
        U = u.reshape(H, 2)
        if traj is None:
            traj = _trajectory(state, U, cfg.dt, self.params.wheelbase, cfg.substeps)
        X, st = traj
        R, C = target
        parts = _partials(st, self.params.wheelbase, cfg.substeps)
        G = _sensitivities(parts, H)  # (H + 1, 4, H, 2): d x_k / d u
        res = (C @ (X[1:] - R)[:, :, None])[:, :, 0]
        Jt = (C @ G[1:].reshape(H, 4, 2 * H)).reshape(3 * H, 2 * H)
        rt = res.ravel()
        r_u = self._D @ u - self._E @ u_prev
        cost = float(rt @ rt + r_u @ r_u)
        g = 2.0 * (Jt.T @ rt + self._D.T @ r_u)
        hess = 2.0 * (Jt.T @ Jt) + self._HD
        if not full:
            return cost, g, hess, None
        # costates p_{k+1} = dJ/dx_{k+1} (total), then the second-order dynamics term
        # sum_k Z_k^T (p_{k+1} . d2f/dz2) Z_k over z = (psi_k, v_k, a_k, delta_k)
        A, _ = _ab(parts)
        direct = 2.0 * np.einsum("kij,ki->kj", C, res)  # (H, 4)
        p = np.empty((H, 4))
        p[-1] = direct[-1]
        for k in range(H - 2, -1, -1):
            p[k] = direct[k] + A[k + 1].T @ p[k + 1]
        M = _second_order(X[:-1], U, p, cfg.dt, self.params.wheelbase, cfg.substeps)
        Z = np.zeros((H, 4, 2 * H))
        Z[:, :2] = G[:-1, 2:].reshape(H, 2, 2 * H)
        Z[np.arange(H), 2, 2 * np.arange(H)] = 1.0
        Z[np.arange(H), 3, 2 * np.arange(H) + 1] = 1.0
        second = np.einsum("kia,kij,kjb->ab", Z, M, Z)
        return cost, g, hess, hess + 0.5 * (second + second.T)

    def begin(
        self,
        state: ArrayLike,
        reference: Reference,
        u_prev: ArrayLike,
        U_init: ArrayLike | None = None,
        max_iter: int | None = None,
    ) -> MPCProgress:
        """Start a solve (no work yet): :meth:`advance` iterates it, :meth:`result` ends it.

        ``solve(...)`` is ``result(advance(begin(...)))``; splitting the iterations over several
        calls (the controller's planning ahead) computes exactly the same iterates.
        """
        H = self.config.horizon
        if U_init is not None:
            U0 = np.asarray(U_init, dtype=float).reshape(H, 2)
        elif self.U_prev is not None:
            U0 = shift_warm_start(self.U_prev)
        else:
            U0 = np.zeros((H, 2))
        return MPCProgress(
            state=tuple(float(x) for x in state),
            target=self._target(reference),
            u_prev=np.asarray(u_prev, dtype=float),
            cap=self.max_iter if max_iter is None else int(max_iter),
            capped_mode=max_iter is not None,
            u=np.minimum(np.maximum(U0.ravel(), self._lo), self._hi),
        )

    def advance(self, p: MPCProgress, iterations: int | None = None) -> MPCProgress:
        """Run up to ``iterations`` more iterations of ``p`` (None: to the end), in place.

        An iteration is the model at the current iterate (deferred from the step that reached
        it; then the convergence tests) followed by one projected step with its line search.
        """
        done = 0
        while not p.done and (iterations is None or done < iterations):
            self._iteration(p)
            done += 1
        return p

    def _iteration(self, p: MPCProgress) -> None:
        lo, hi = self._lo, self._hi
        if p.model is None:
            p.cost, g, hess, full = self._model(
                p.u, p.state, p.target, p.u_prev, p.traj, p.use_full
            )
            p.model = (g, hess, full)
            if p.it > 0:  # after a step: switch to Newton if Gauss-Newton is slow; converged?
                pg = np.max(np.abs(p.u - np.minimum(np.maximum(p.u - g, lo), hi)))
                if self.exact_hessian and not p.use_full and pg > 0.1 * p.pg_old:
                    p.use_full = True
                    full = self._model(p.u, p.state, p.target, p.u_prev, p.traj, True)[3]
                    p.model = (g, hess, full)
                p.pg_old = pg
                if pg <= self.tol or p.step_size <= 1e-12:
                    p.converged = p.done = True
                    return
        if p.it >= p.cap:
            p.done = True
            return
        p.it += 1
        g, hess, full = p.model
        u = p.u
        active = ((u <= lo + self._near) & (g > 0)) | ((u >= hi - self._near) & (g < 0))
        any_active = bool(active.any())
        if any_active:
            free = ~active
            d = g / np.maximum(np.diag(hess), 1e-12)
            if free.any():
                d[free] = _newton_or_gn(full, hess, free, g)
            g_d = g[free] @ d[free]
        else:  # (the common case: the same numbers without the masks)
            d = _newton_or_gn(full, hess, ~active, g)
            g_d = g @ d
        alpha = 1.0
        for _ in range(30):
            trial = np.minimum(np.maximum(u - alpha * d, lo), hi)
            du = u - trial
            decrease = alpha * g_d + (g[active] @ du[active] if any_active else 0.0)
            c_trial, traj = self._cost(trial, p.state, p.target, p.u_prev)
            if c_trial <= p.cost - 1e-4 * decrease:
                break
            alpha *= 0.5
        else:
            p.converged = p.done = True  # no descent left at rounding level
            return
        p.u_last, p.u, p.cost, p.traj = u, trial, c_trial, traj
        p.step_size = float(np.max(np.abs(du)))
        p.g_last, p.model = g, None  # the model at the new iterate: the next iteration's start
        if p.it == p.cap and p.capped_mode:  # no model at the last iterate (report only)
            p.capped = p.done = True

    def result(self, p: MPCProgress) -> MPCSolution:
        """The :class:`MPCSolution` of a finished solve (or of one stopped early: then the last
        iterate, ``grad_norm`` that of the iterate before); it warm-starts the next
        :meth:`begin`."""
        H = self.config.horizon
        lo, hi = self._lo, self._hi
        U = p.u.reshape(H, 2)
        self.U_prev = U
        at, g = (p.u_last, p.g_last) if p.model is None else (p.u, p.model[0])
        grad_norm = float(np.linalg.norm(at - np.minimum(np.maximum(at - g, lo), hi)))
        return MPCSolution(U[0].copy(), U, p.cost, grad_norm, p.it, p.converged)

    def solve(
        self,
        state: ArrayLike,
        reference: Reference,
        u_prev: ArrayLike,
        U_init: ArrayLike | None = None,
        max_iter: int | None = None,
    ) -> MPCSolution:
        """Solve the NLP from the warm start; see the module docstring for the method.

        Args:
          state: (x, y, psi, v) now (a VehicleState or any 4-sequence).
          reference: :class:`Reference` of (H,) arrays (or scalars, broadcast).
          u_prev: (2,) the input applied at the previous step.
          U_init: (H, 2) start; default the shifted previous solution (zeros on the first call).
          max_iter: iteration cap of this call (the controller's warm replans, as the batch
            path's ``mpc_warm_iterations``). Given, a solve stopped by it skips the model at its
            last iterate (saves a Jacobian pass; ``converged`` False, ``grad_norm`` that of the
            previous iterate). Default ``self.max_iter``, with the model evaluated throughout.
        """
        return self.result(self.advance(self.begin(state, reference, u_prev, U_init, max_iter)))


def solve_mpc(
    state: ArrayLike,
    reference: Reference,
    U_warm: ArrayLike | None,
    u_prev: ArrayLike,
    weights: MPCWeights = DEFAULT_WEIGHTS,
    params: BicycleParams = DEFAULT_PARAMS,
    config: MPCConfig = DEFAULT_CONFIG,
    **opts,
) -> MPCSolution:
    """One stateless solve from ``U_warm`` (H, 2) (None: zeros), as ``wbjax.mpc.solve_mpc``.

    ``U_warm`` is used as given (not shifted). ``opts``: ``tol``, ``max_iter`` of :class:`MPC`.
    """
    return MPC(weights, params, config, **opts).solve(state, reference, u_prev, U_warm)
