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

Solver: box-constrained iLQR (control-limited DDP) with a fixed iteration count, warm-started
from the shifted previous solution; see ``solve_mpc``. The backward pass is Gauss-Newton plus
DDP's second-order dynamics term on the state block (``_costate_curvature``): pure Gauss-Newton
converges only linearly where the residuals are large (the car ~8 m off the lane after an
avoidance), ~0.3-0.5 per iteration. Two other schemes were tried and measured first: projected
gradient / projected Nesterov with a diagonal per-channel step (the steering block's curvature
spans ~1e3, the delta -> psi -> y chain growing like v^4; max |du0| vs IPOPT stayed 0.2-0.3 after
200 iterations), and projected Newton on the condensed problem with the exact Hessian (accurate,
but ~11 ms per solve in a vmapped batch, ~100x too slow for the Monte Carlo study). iLQR's
stage-wise Riccati sweep costs O(H) small matrix products.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.typing import ArrayLike

from wbjax import _scalar as sc
from wbjax._small import inv2
from wbjax._small import mm as _mm
from wbjax._small import mtm as _mtm
from wbjax._small import mtv as _mtv
from wbjax._small import mv as _mv
from wbjax.dynamics import (
    DEFAULT_PARAMS,
    BicycleParams,
    VehicleState,
    bicycle_step,
    input_box,
    integrate,
    rollout_open_loop,
)
from wbjax.rt.mpc import DEFAULT_CONFIG, MPCConfig, MPCWeights

Array = jax.Array

__all__ = [
    "Reference",
    "MPCSolution",
    "MPCPolicy",
    "zero_solution",
    "shift_policy",
    "cross_track_error",
    "straight_lane",
    "shift_warm_start",
    "rollout",
    "mpc_cost",
    "solve_mpc",
    "check_mpc_options",
    "LAYOUTS",
]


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
            KKT point of the box-constrained NLP); NaN when solved with ``residual=False``.
        X: (H + 1, 4) the predicted states ``x_0 .. x_H``.
        K: (H, 2, 6) the last iLQR feedback gains on ``z = (x, u_prev)`` (see ``MPCPolicy``).
    """

    u0: Array
    U: Array
    cost: Array
    grad_norm: Array
    X: Array
    K: Array


class MPCPolicy(NamedTuple):
    """A warm start with feedback: ``u_k = clip(U_k + K_k (z_k - zbar_k))`` rolled out from the
    actual state, ``zbar_k = (X_k, u_{k-1})`` with ``u_{-1} = p0`` (see ``shift_policy``).

    After the safety filter changed the applied input, the state is off the previous plan's
    prediction; the feedback corrects the warm start to first order in that deviation, so the
    few iterations of a closed-loop replan start much nearer the new optimum.
    """

    U: Array
    X: Array
    K: Array
    p0: Array


def zero_solution(horizon: int, dtype) -> MPCSolution:
    """An all-zero MPCSolution ("no plan yet"): its shifted policy is ``U = 0``, no feedback."""
    z = jnp.zeros((), dtype)
    return MPCSolution(
        u0=jnp.zeros((2,), dtype), U=jnp.zeros((horizon, 2), dtype), cost=z, grad_norm=z,
        X=jnp.zeros((horizon + 1, 4), dtype), K=jnp.zeros((horizon, 2, 6), dtype),
    )  # fmt: skip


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


def cross_track_error(x: Array, y: Array, x_ref: Array, y_ref: Array, psi_ref: Array) -> Array:
    """``e_y = -sin(psi_ref) (x - x_ref) + cos(psi_ref) (y - y_ref)``: signed offset from the
    reference point, left of the reference heading positive."""
    return -jnp.sin(psi_ref) * (x - x_ref) + jnp.cos(psi_ref) * (y - y_ref)


def shift_policy(sol: MPCSolution) -> MPCPolicy:
    """The previous solution one MPC step later: every sequence shifted by one (the last entry
    repeated), ``p0`` the input it planned for the step just taken."""
    shift = lambda x: jnp.concatenate([x[1:], x[-1:]], axis=0)  # noqa: E731
    return MPCPolicy(U=shift(sol.U), X=shift(sol.X), K=shift(sol.K), p0=sol.U[0])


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
    e_y = cross_track_error(xs.x, xs.y, reference.x, reference.y, reference.psi)
    track = (
        w.q_y * e_y**2 + w.q_psi * (xs.psi - reference.psi) ** 2 + w.q_v * (xs.v - reference.v) ** 2
    )
    c = jnp.ones_like(track).at[-1].set(w.terminal)
    dU = jnp.diff(jnp.concatenate([u_prev[None], U], axis=0), axis=0)
    inputs = w.r_a * U[:, 0] ** 2 + w.r_delta * U[:, 1] ** 2
    rates = w.s_a * dU[:, 0] ** 2 + w.s_delta * dU[:, 1] ** 2
    return jnp.sum(c * track) + jnp.sum(inputs) + jnp.sum(rates)


def _box_qp2(P: Array, q: Array, lo: Array, hi: Array) -> tuple[Array, Array]:
    """``argmin 1/2 d^T P d + q^T d`` over the box ``lo <= d <= hi`` (2-D, P positive definite).

    Exact by enumeration: the minimiser is the unconstrained one if it lies in the box, else the
    1-D minimiser (clamped) along one of the four edges. Returns ``(d, free)`` with ``free`` (2,)
    True for the components not at a bound.
    """
    det = P[0, 0] * P[1, 1] - P[0, 1] * P[1, 0]
    inner = -jnp.stack([P[1, 1] * q[0] - P[0, 1] * q[1], P[0, 0] * q[1] - P[1, 0] * q[0]]) / det
    inner_ok = jnp.all((inner >= lo) & (inner <= hi))
    cands, frees = [inner], [jnp.array([True, True])]
    for fixed in (0, 1):
        other = 1 - fixed
        for bound in (lo[fixed], hi[fixed]):
            raw = -(q[other] + P[other, fixed] * bound) / P[other, other]
            val = jnp.clip(raw, lo[other], hi[other])
            d = jnp.zeros(2, P.dtype).at[fixed].set(bound).at[other].set(val)
            free = jnp.zeros(2, bool).at[other].set((raw > lo[other]) & (raw < hi[other]))
            cands.append(d)
            frees.append(free)
    cands, frees = jnp.stack(cands), jnp.stack(frees)
    Pc = cands[:, 0, None] * P[0][None, :] + cands[:, 1, None] * P[1][None, :]  # (P d)^T
    obj = jnp.sum((0.5 * Pc + q[None, :]) * cands, axis=1)
    obj = obj.at[0].set(jnp.where(inner_ok, obj[0], jnp.inf))
    best = jnp.argmin(obj)
    return cands[best], frees[best]


def _floor_eigenvalues(P: Array, floor: Array) -> Array:
    """``P + max(0, floor - lambda_min(P)) I`` for a symmetric 2x2 P: positive definite with
    every eigenvalue at least ``floor`` (the Levenberg-Marquardt shift of DDP)."""
    P = 0.5 * (P + P.T)
    half_tr = 0.5 * (P[0, 0] + P[1, 1])
    half_gap = jnp.sqrt(0.25 * (P[0, 0] - P[1, 1]) ** 2 + P[0, 1] ** 2)
    shift = jnp.maximum(floor - (half_tr - half_gap), 0.0)
    return P + shift * jnp.eye(2, dtype=P.dtype)


def _costate_curvature(
    vs: Array, s: Array, u: Array, dt: float, wheelbase: ArrayLike
) -> tuple[Array, Array]:
    """``dt d2/d(s,u)2 [vs . F(s, u)]``, blocks (s, s) (4, 4) and (u, s) (2, 4): the curvature of
    the dynamics weighted by the next state's value gradient ``vs``, to first order in dt
    (``F = (v cos psi, v sin psi, v tan(delta) / L, a)``, the bicycle's vector field).

    Nonzero: ``(psi, psi) = -v (vx cos psi + vy sin psi)``, ``(psi, v) = -vx sin psi +
    vy cos psi``, ``(delta, v) = vpsi sec^2(delta) / L``.
    """
    vx, vy, vpsi = vs[0], vs[1], vs[2]
    c, sn = jnp.cos(s[2]), jnp.sin(s[2])
    pp = -s[3] * (vx * c + vy * sn)
    pv = -vx * sn + vy * c
    dv = vpsi / (jnp.cos(u[1]) ** 2 * wheelbase)
    z = jnp.zeros_like(pp)
    Hss = dt * jnp.stack(
        [jnp.stack([z, z, z, z]), jnp.stack([z, z, z, z]),
         jnp.stack([z, z, pp, pv]), jnp.stack([z, z, pv, z])]
    )  # fmt: skip
    Hus = dt * jnp.stack([jnp.stack([z, z, z, z]), jnp.stack([z, z, z, dv])])
    return Hss, Hus


def _gains(Quu: Array, Quz: Array, free: Array) -> Array:
    """Feedback ``K`` (2, nz) of the clamped stage QP: ``-Quu_FF^-1 Quz_F`` on the free rows."""
    both = free[0] & free[1]
    K_both = -_mm(inv2(Quu), Quz)
    K_one = -Quz / jnp.diag(Quu)[:, None]  # row i alone free
    K = jnp.where(both, K_both, jnp.where(free[:, None], K_one, 0.0))
    return K


_A_STRUCTURE = ((1.0, 0.0, None, None), (0.0, 1.0, None, None), (0.0, 0.0, 1.0, None),
                (0.0, 0.0, 0.0, 1.0))  # fmt: skip
"""The RK4 step's exact zeros and ones in ``F_s``: x and y enter no derivative, psi none of v's,
and the step adds ``psi``, ``v`` to themselves (``x' = x + ..``): the forward-mode tangents of those
entries are exactly 0 and 1."""

_B_STRUCTURE = ((None, None), (None, None), (None, None), (None, 0.0))
"""``F_u``: the steering does not enter ``v' = v + tau a``."""


def _box_qp2_scalar(P, q, lo, hi):
    """:func:`_box_qp2` on entries (``wbjax._scalar``): the same candidates, objectives and
    first-minimum choice (a chain of strict comparisons instead of ``argmin``)."""
    det = P[0][0] * P[1][1] - P[0][1] * P[1][0]
    inner = (-(P[1][1] * q[0] - P[0][1] * q[1]) / det, -(P[0][0] * q[1] - P[1][0] * q[0]) / det)
    inner_ok = (inner[0] >= lo[0]) & (inner[0] <= hi[0]) & (inner[1] >= lo[1]) & (inner[1] <= hi[1])

    def objective(d):
        Pd = (d[0] * P[0][0] + d[1] * P[1][0], d[0] * P[0][1] + d[1] * P[1][1])
        return (0.5 * Pd[0] + q[0]) * d[0] + (0.5 * Pd[1] + q[1]) * d[1]

    best_obj = jnp.where(inner_ok, objective(inner), jnp.inf)
    best_d, best_free = inner, (jnp.asarray(True), jnp.asarray(True))
    for fixed in (0, 1):
        other = 1 - fixed
        for bound in (lo[fixed], hi[fixed]):
            raw = -(q[other] + P[other][fixed] * bound) / P[other][other]
            val = jnp.clip(raw, lo[other], hi[other])
            d = (bound, val) if fixed == 0 else (val, bound)
            f_other = (raw > lo[other]) & (raw < hi[other])
            free = (jnp.asarray(False), f_other) if fixed == 0 else (f_other, jnp.asarray(False))
            obj = objective(d)
            take = obj < best_obj
            best_obj = jnp.where(take, obj, best_obj)
            best_d = tuple(jnp.where(take, a, b) for a, b in zip(d, best_d, strict=True))
            best_free = tuple(jnp.where(take, a, b) for a, b in zip(free, best_free, strict=True))
    return best_d, best_free


def _backward_scalar(V, xs, R, S, quu_floor, u_min, u_max, dt, wheelbase, second_order):
    """One DDP stage of ``solve_mpc``'s backward pass on entries (``wbjax._scalar``, the
    ``layout="scalar"`` option): the same maths as its ``backward``, every 2x2 to 6x6 product
    written out entry by entry, the exact zeros and ones of ``F_s``, ``F_u`` and of the rate
    terms skipped."""
    vs, vp, Vss, Vsp, Vpp = V
    A, B, ls, lss, u, p, s = xs
    A, B = sc.fill(A, _A_STRUCTURE), sc.fill(B, _B_STRUCTURE)
    du = (u[0] - p[0], u[1] - p[1])
    lu = tuple(2 * R[i] * u[i] + 2 * S[i] * du[i] for i in range(2))
    Qs = sc.vadd(ls, sc.mtv(A, vs))
    Qp = tuple(-2 * S[i] * du[i] for i in range(2))
    Qu = sc.vadd(lu, sc.mtv(B, vs), vp)
    VssA, VssB = sc.mm(Vss, A), sc.mm(Vss, B)
    Qss = sc.madd(lss, sc.mtm(A, VssA))
    Qus = sc.madd(sc.mtm(B, VssA), sc.mtm(Vsp, A))
    Qup = sc.diag(tuple(-2 * S[i] for i in range(2)))
    Qpp = sc.diag(tuple(2 * S[i] for i in range(2)))
    BVsp = sc.mtm(B, Vsp)
    Quu = sc.madd(sc.diag(tuple(2 * (R[i] + S[i]) for i in range(2))), sc.mtm(B, VssB), BVsp,
                  sc.T(BVsp), Vpp)  # fmt: skip
    if second_order:
        c, sn = jnp.cos(s[2]), jnp.sin(s[2])
        pp = dt * (-s[3] * (vs[0] * c + vs[1] * sn))
        pv = dt * (-vs[0] * sn + vs[1] * c)
        dv = dt * (vs[2] / (jnp.cos(u[1]) ** 2 * wheelbase))
        Qss = tuple(list(r) for r in Qss)
        Qss[2][2], Qss[2][3], Qss[3][2] = Qss[2][2] + pp, Qss[2][3] + pv, Qss[3][2] + pv
        Qss = tuple(tuple(r) for r in Qss)
        Qus = (Qus[0], (*Qus[1][:3], Qus[1][3] + dv))
        Quu = sc.sym(Quu)
        half_tr = 0.5 * (Quu[0][0] + Quu[1][1])
        half_gap = jnp.sqrt(0.25 * (Quu[0][0] - Quu[1][1]) ** 2 + Quu[0][1] ** 2)
        shift = jnp.maximum(quu_floor - (half_tr - half_gap), 0.0)
        Quu = ((Quu[0][0] + shift, Quu[0][1]), (Quu[1][0], Quu[1][1] + shift))
    lo = (u_min[0] - u[0], u_min[1] - u[1])
    hi = (u_max[0] - u[0], u_max[1] - u[1])
    d, free = _box_qp2_scalar(Quu, Qu, lo, hi)
    Quz = tuple(Qus[i] + Qup[i] for i in range(2))  # rows (2, 6)
    det = Quu[0][0] * Quu[1][1] - Quu[0][1] * Quu[1][0]
    inv = ((Quu[1][1] / det, -Quu[0][1] / det), (-Quu[1][0] / det, Quu[0][0] / det))
    K_both = sc.mscale(-1.0, sc.mm(inv, Quz))
    both = free[0] & free[1]
    K = tuple(
        tuple(
            jnp.where(both, sc.dense(K_both[i][j], det),
                      jnp.where(free[i], sc.dense(sc.neg(Quz[i][j]), det) / Quu[i][i], 0.0))
            for j in range(6)
        )
        for i in range(2)
    )  # fmt: skip
    Ks = tuple(r[:4] for r in K)
    Kp = tuple(r[4:] for r in K)
    g = sc.vadd(sc.mv(Quu, d), Qu)
    QuuKs, QuuKp = sc.mm(Quu, Ks), sc.mm(Quu, Kp)
    vs = sc.vadd(Qs, sc.mtv(Ks, g), sc.mtv(Qus, d))
    vp = sc.vadd(Qp, sc.mtv(Kp, g), sc.mtv(Qup, d))
    Vss = sc.sym(sc.madd(Qss, sc.mtm(Ks, QuuKs), sc.mtm(Ks, Qus), sc.mtm(Qus, Ks)))
    Vsp = sc.madd(sc.mtm(Ks, QuuKp), sc.mtm(Ks, Qup), sc.mtm(Qus, Kp))
    Vpp = sc.sym(sc.madd(Qpp, sc.mtm(Kp, QuuKp), sc.mtm(Kp, Qup), sc.mtm(Qup, Kp)))
    dense = lambda m: jax.tree.map(lambda x: sc.dense(x, det), m)  # noqa: E731
    return (vs, vp, dense(Vss), dense(Vsp), dense(Vpp)), (d, K)


LAYOUTS = ("array", "scalar")
"""``solve_mpc(layout=)``: the backward pass on (batch, m, n) arrays or on entries."""


def check_mpc_options(layout: str, tol: float | None, prefix: str = "") -> None:
    """Raises ValueError naming ``prefix + "layout"`` / ``prefix + "tol"`` for a bad value."""
    if layout not in LAYOUTS:
        raise ValueError(f"{prefix}layout must be one of {LAYOUTS}, got {layout!r}")
    if tol is not None and not (isinstance(tol, (int, float)) and 0 < tol < float("inf")):
        raise ValueError(f"{prefix}tol must be None or a finite number > 0, got {tol!r}")


def solve_mpc(
    state: VehicleState,
    reference: Reference,
    U_warm: ArrayLike,
    u_prev: ArrayLike,
    weights: MPCWeights,
    params: BicycleParams = DEFAULT_PARAMS,
    config: MPCConfig = DEFAULT_CONFIG,
    iterations: int | None = None,
    policy: MPCPolicy | None = None,
    second_order: bool = True,
    residual: bool = True,
    layout: str = "array",
    tol: float | None = None,
) -> MPCSolution:
    """Solves ``min_U J(U)`` s.t. ``u_min <= u_k <= u_max`` by box-constrained iLQR.

    Control-limited DDP (Tassa, Mansard & Todorov 2014). The state is augmented with the
    previous input, ``z = (x, y, psi, v, a_prev, delta_prev)``, so the rate terms are stage
    costs; the costs are quadratic in z and u, the dynamics are linearised along the current
    trajectory (``F_z, F_u`` by forward-mode autodiff of ``dynamics.integrate``, all stages at
    once; it equals the plant's step while v > 0, and where the car stops within a step the
    linearisation is only a model: the rollouts and the costs always use the exact
    ``bicycle_step``, so the line search stays exact). Per iteration (a fixed number,
    ``lax.fori_loop``, so a vmapped batch runs evenly):

    * backward: ``Q_uu = l_uu + F_u^T V_zz F_u``, ``Q_u``, ``Q_uz``; with ``second_order`` the
      state blocks also get DDP's term ``V_s' . f_ss`` and ``V_s' . f_us`` (the dynamics'
      curvature weighted by the next state's value gradient, to first order in dt:
      ``_costate_curvature``), while ``Q_uu`` keeps the Gauss-Newton form, floored to
      eigenvalues >= min(r + s) (the exact ``V_s' . f_uu`` is strongly negative for the
      saturated steering of an avoidance and, measured, slowed convergence where it was
      included). The stage QP ``min_d 1/2 d^T Q_uu d + Q_u^T d`` over the box shifted by
      ``u_k`` is solved exactly (``_box_qp2``), ``K = -Q_uu,FF^-1 Q_uz,F`` on its free
      components (zero on the clamped ones), and V is propagated with the clamped policy;
    * forward: ``u_k = clip(u_k + alpha d_k + K_k (z_k - zbar_k))`` for alpha in {1, 1/4},
      rolled out together; the cheapest of them and the current iterate is kept, so the cost
      never increases.

    Measured on the replanning steps of closed-loop avoidances (float64, against the same
    solve run to convergence from the same warm start, ``test_rollout``): Gauss-Newton alone
    leaves up to ~0.09 m/s^2 in u0 after 2 iterations and ~0.05 after 3; with the second-order
    term 2 iterations leave ~1e-2, 3 leave ~2e-3 and 4 ~3e-4. From U = 0 about 10 iterations
    reach IPOPT's answer to ~1e-7 (``test_mpc``).

    Args:
        state: current VehicleState (scalar leaves).
        reference: Reference (H,) arrays (``straight_lane`` for the lane).
        U_warm: (H, 2) initial inputs (``shift_warm_start`` of the previous solution, or zeros).
        u_prev: (2,) input applied at the previous step (enters the rate cost).
        weights: MPCWeights (traced).
        params: vehicle parameters.
        config: static MPCConfig.
        iterations: static override of ``config.iterations`` (e.g. fewer when warm).
        policy: optional feedback warm start (``shift_policy`` of the previous solution); the
            cheaper of it and ``U_warm`` starts the iterations.
        second_order: add DDP's state-block curvature term (default; False: Gauss-Newton).
        residual: compute ``grad_norm`` (one reverse pass through the rollout); the closed
            loop passes False and gets NaN.
        layout: ``"array"`` (default) or ``"scalar"``: the backward pass on entries
            (``_backward_scalar``: the same maths, every product written out and the exact
            zeros and ones of ``F_s``, ``F_u`` skipped; under vmap each entry is one (batch,)
            array and a stage a few wide fusions): measured ~2x cheaper per vmapped closed-loop
            solve (``bench/mpc_profile.py``), equal to the default to ~1e-9 in float64.
        tol: early exit (None: the fixed count): stop after the first iteration that moves the
            plan by less than ``tol`` (``max |U_new - U| < tol``), at most ``iterations``
            (``lax.while_loop``; vmapped, until the batch's slowest member stops; forward-mode
            derivatives, as ``wbjax.tune`` takes, go through it, reverse mode does not).

    Returns:
        MPCSolution; dtype follows ``U_warm``.
    """
    check_mpc_options(layout, tol, "")
    n_iter = config.iterations if iterations is None else iterations
    U0 = jnp.asarray(U_warm)
    dtype = U0.dtype
    H = U0.shape[0]
    u_min, u_max = input_box(params, dtype)
    U0 = jnp.clip(U0, u_min, u_max)
    u_prev = jnp.asarray(u_prev, dtype)
    state = VehicleState(*(jnp.asarray(c, dtype) for c in state))
    s0 = jnp.stack(state)
    refs = jnp.stack([jnp.broadcast_to(jnp.asarray(r, dtype), (H,)) for r in reference], axis=1)
    c = jnp.ones((H,), dtype).at[-1].set(jnp.asarray(weights.terminal, dtype))
    w = weights
    R = jnp.stack([jnp.asarray(w.r_a, dtype), jnp.asarray(w.r_delta, dtype)])
    S = jnp.stack([jnp.asarray(w.s_a, dtype), jnp.asarray(w.s_delta, dtype)])

    def vehicle(s: Array, u: Array) -> Array:
        return jnp.stack(bicycle_step(VehicleState(*s), u, config.dt, params, config.substeps))

    def smooth(s: Array, u: Array) -> Array:  # the same map where v stays > 0 (linearised)
        return jnp.stack(integrate(VehicleState(*s), u, config.dt, params, config.substeps))

    def track(s: Array, r: Array, ck: Array) -> Array:
        e_y = cross_track_error(s[0], s[1], r[0], r[1], r[2])
        return ck * (w.q_y * e_y**2 + w.q_psi * (s[2] - r[2]) ** 2 + w.q_v * (s[3] - r[3]) ** 2)

    def total(X: Array, U: Array) -> Array:
        # X: (H + 1, 4) vehicle states s_0..s_H
        P = jnp.concatenate([u_prev[None], U[:-1]])
        inputs = jnp.sum(R * U**2 + S * (U - P) ** 2)
        return jnp.sum(jax.vmap(track)(X[1:], refs, c)) + inputs

    def rollout_x(U: Array) -> Array:
        _, Xn = lax.scan(lambda s, u: (vehicle(s, u),) * 2, s0, U)
        return jnp.concatenate([s0[None], Xn])

    def forward(U_bar, X_bar, d, K, alpha, p_bar0=u_prev):
        P_bar = jnp.concatenate([p_bar0[None], U_bar[:-1]])

        def body(carry, xs):
            s, p = carry
            u_bar, s_bar, p_bar, d_k, K_k = xs
            dz = jnp.concatenate([s - s_bar, p - p_bar])
            u = jnp.clip(u_bar + alpha * d_k + _mv(K_k, dz), u_min, u_max)
            s_next = vehicle(s, u)
            return (s_next, u), (s_next, u)

        _, (Xn, U) = lax.scan(body, (s0, u_prev), (U_bar, X_bar[:-1], P_bar, d, K))
        X = jnp.concatenate([s0[None], Xn])
        return X, U, total(X, U)

    def forward_entries(U_bar, X_bar, d, K, alpha, p_bar0=u_prev):
        """``forward`` on entries (``layout="scalar"``): the same rollout, the feedback
        ``K_k dz`` written out."""
        P_bar = jnp.concatenate([p_bar0[None], U_bar[:-1]])
        lo, hi = sc.entries(u_min), sc.entries(u_max)

        def body(carry, xs):
            s, p = carry
            u_bar, s_bar, p_bar, d_k, K_k = xs
            dz = (*(a - b for a, b in zip(s, s_bar, strict=True)),
                  *(a - b for a, b in zip(p, p_bar, strict=True)))  # fmt: skip
            u = tuple(
                jnp.clip(u_bar[i] + alpha * d_k[i] + sc.dot(K_k[i], dz), lo[i], hi[i])
                for i in range(2)
            )
            s_next = tuple(
                bicycle_step(VehicleState(*s), jnp.stack(u), config.dt, params, config.substeps)
            )
            return (s_next, u), (s_next, u)

        xs = (sc.entries(U_bar), sc.entries(X_bar[:-1]), sc.entries(P_bar), sc.entries(d),
              sc.matrix(K))  # fmt: skip
        carry0 = (sc.entries(s0), sc.entries(u_prev))
        _, (Xn, U) = lax.scan(body, carry0, xs)
        X = jnp.concatenate([s0[None], sc.stack(Xn, U_bar[:, 0])])
        U = sc.stack(U, U_bar[:, 0])
        return X, U, total(X, U)

    def jac_entries(X: Array, U: Array) -> tuple[Array, Array]:
        """``jac`` with the 4 tangents that are not exact (psi, v, a, delta; the x and y columns
        of ``F_s`` are unit vectors): ``(F_s, F_u)``, (H, 4, 4) and (H, 4, 2)."""
        e4, e2 = jnp.eye(4, dtype=dtype), jnp.eye(2, dtype=dtype)
        ds = jnp.stack([e4[2], e4[3], 0 * e4[0], 0 * e4[0]])
        du = jnp.stack([0 * e2[0], 0 * e2[0], e2[0], e2[1]])

        def one(s, u):
            T = jax.vmap(lambda a, b: jax.jvp(smooth, (s, u), (a, b))[1])(ds, du)  # (4, 4)
            return jnp.concatenate([e4[:, :2], T[:2].T], axis=1), T[2:].T

        return jax.vmap(one)(X, U)

    track_grad = jax.vmap(jax.grad(track))
    track_hess = jax.vmap(jax.hessian(track))
    jac = jax.vmap(jax.jacfwd(smooth, argnums=(0, 1)))
    alphas = jnp.asarray(_ALPHAS, dtype)
    I2 = jnp.eye(2, dtype=dtype)
    quu_floor = jnp.min(R + S)  # second order: V_ss may be indefinite; Q_uu kept >= this

    def backward(V, xs):
        """One DDP stage on z = (s, p): s' = f(s, u) (A, B), p' = u; see the docstring."""
        vs, vp, Vss, Vsp, Vpp = V
        A, B, ls, lss, u_k, p_k, s_k = xs
        lu = 2 * R * u_k + 2 * S * (u_k - p_k)
        Qs = ls + _mtv(A, vs)
        Qp = -2 * S * (u_k - p_k)
        Qu = lu + _mtv(B, vs) + vp
        VssA, VssB = _mm(Vss, A), _mm(Vss, B)
        Qss = lss + _mtm(A, VssA)
        Qus = _mtm(B, VssA) + _mtm(Vsp, A)
        Qup = -2 * S[:, None] * I2
        Qpp = 2 * S[:, None] * I2
        BVsp = _mtm(B, Vsp)
        Quu = 2 * (R + S)[:, None] * I2 + _mtm(B, VssB) + BVsp + BVsp.T + Vpp
        if second_order:  # DDP's curvature of the dynamics on the state block (docstring)
            Hss, Hus = _costate_curvature(vs, s_k, u_k, config.dt, params.wheelbase)
            Qss, Qus = Qss + Hss, Qus + Hus
            Quu = _floor_eigenvalues(Quu, quu_floor)
        d, free = _box_qp2(Quu, Qu, u_min - u_k, u_max - u_k)
        K = _gains(Quu, jnp.concatenate([Qus, Qup], axis=1), free)
        Ks, Kp = K[:, :4], K[:, 4:]
        g = _mv(Quu, d) + Qu
        QuuKs, QuuKp = _mm(Quu, Ks), _mm(Quu, Kp)
        vs = Qs + _mtv(Ks, g) + _mtv(Qus, d)
        vp = Qp + _mtv(Kp, g) + _mtv(Qup, d)
        Vss = Qss + _mtm(Ks, QuuKs) + _mtm(Ks, Qus) + _mtm(Qus, Ks)
        Vsp = _mtm(Ks, QuuKp) + _mtm(Ks, Qup) + _mtm(Qus, Kp)
        Vpp = Qpp + _mtm(Kp, QuuKp) + _mtm(Kp, Qup) + _mtm(Qup, Kp)
        return (vs, vp, 0.5 * (Vss + Vss.T), Vsp, 0.5 * (Vpp + Vpp.T)), (d, K)

    def backward_entries(V_H, A, B, ls, lss, U, P, X):
        """The backward scan on entries (``_backward_scalar``): (H,) arrays per entry."""
        V = (sc.entries(V_H[0]), sc.entries(V_H[1]), sc.matrix(V_H[2]), sc.matrix(V_H[3]),
             sc.matrix(V_H[4]))  # fmt: skip
        xs = (sc.entries(A, _A_STRUCTURE), sc.entries(B, _B_STRUCTURE), sc.entries(ls),
              sc.matrix(lss), sc.entries(U), sc.entries(P), sc.entries(X))  # fmt: skip
        R_, S_ = sc.entries(R), sc.entries(S)

        def stage(V, xs):
            return _backward_scalar(V, xs, R_, S_, quu_floor, u_min, u_max, config.dt,
                                    params.wheelbase, second_order)  # fmt: skip

        _, (d, K) = lax.scan(stage, V, xs, reverse=True)
        return sc.stack(d, U[:, 0]), sc.stack(K, U[:, 0])

    # the tracking cost is quadratic in the state: its Hessian is the same at every iterate
    lss_t = track_hess(jnp.zeros((H, 4), dtype), refs, c)
    lss = jnp.concatenate([jnp.zeros((1, 4, 4), dtype), lss_t[:-1]])

    def iteration(_, carry):
        U, X, J, _ = carry
        A, B = (jac if layout == "array" else jac_entries)(X[:-1], U)  # (H, 4, 4), (H, 4, 2)
        ls_t = track_grad(X[1:], refs, c)  # (H, 4): tracking cost of s_1..s_H
        # stage k carries the tracking cost of s_k (none for s_0); s_H's is the terminal V
        ls = jnp.concatenate([jnp.zeros((1, 4), dtype), ls_t[:-1]])
        P = jnp.concatenate([u_prev[None], U[:-1]])
        z2, z42 = jnp.zeros((2,), dtype), jnp.zeros((4, 2), dtype)
        V_H = (ls_t[-1], z2, lss_t[-1], z42, jnp.zeros((2, 2), dtype))
        if layout == "array":
            _, (d, K) = lax.scan(backward, V_H, (A, B, ls, lss, U, P, X[:-1]), reverse=True)
        else:
            d, K = backward_entries(V_H, A, B, ls, lss, U, P, X[:-1])
        if layout == "scalar":  # the first cheapest of the steps and the current iterate
            Xs, Us, Js = jax.vmap(lambda a: forward_entries(U, X, d, K, a))(alphas)
            best = (X, U, J)
            for i in reversed(range(len(alphas))):  # reversed, <=: argmin's first minimum
                take = Js[i] <= best[2]
                cand = (Xs[i], Us[i], Js[i])
                best = tuple(jnp.where(take, a, b) for a, b in zip(cand, best, strict=True))
            return best[1], best[0], best[2], K
        Xs, Us, Js = jax.vmap(lambda a: forward(U, X, d, K, a))(alphas)
        # alpha = 0 reproduces the current iterate: kept unless a step lowers the cost
        Xs, Us, Js = (jnp.concatenate([a, b[None]]) for a, b in ((Xs, X), (Us, U), (Js, J)))
        best = jnp.argmin(Js)
        return Us[best], Xs[best], Js[best], K

    X0 = rollout_x(U0)
    J0 = total(X0, U0)
    K0 = jnp.zeros((H, 2, 6), dtype)
    if policy is not None:
        pol = jax.tree.map(lambda x: jnp.asarray(x, dtype), policy)
        zero_d = jnp.zeros_like(pol.U)
        fwd = forward if layout == "array" else forward_entries
        X1, U1, J1 = fwd(pol.U, pol.X, zero_d, pol.K, jnp.zeros((), dtype), pol.p0)
        better = J1 < J0
        U0, X0, J0 = (jnp.where(better, a, b) for a, b in ((U1, U0), (X1, X0), (J1, J0)))
    if tol is None:
        U, X, J, K = lax.fori_loop(0, n_iter, iteration, (U0, X0, J0, K0))
    else:
        tol_ = jnp.asarray(tol, dtype)

        def go_on(carry):
            i, _, step = carry
            return (i < n_iter) & (step >= tol_)

        def step_body(carry):
            i, state_, _ = carry
            new_state = iteration(i, state_)
            step = jnp.max(jnp.abs(new_state[0] - state_[0]))
            return i + 1, new_state, step

        inf = jnp.asarray(jnp.inf, dtype)
        _, (U, X, J, K), _ = lax.while_loop(go_on, step_body, (0, (U0, X0, J0, K0), inf))

    def cost(U: Array) -> Array:
        return mpc_cost(U, state, reference, u_prev, weights, params, config)

    grad_norm = jnp.full((), jnp.nan, dtype)
    if residual:
        g = jax.grad(cost)(U)
        grad_norm = jnp.linalg.norm(U - jnp.clip(U - g, u_min, u_max))
    return MPCSolution(u0=U[0], U=U, cost=J, grad_norm=grad_norm, X=X, K=K)


_ALPHAS = (1.0, 0.25)
"""Line-search steps tried besides alpha = 0 (the current iterate)."""
