"""WB-Gauss-CBF: the barrier condition as a Gaussian, its CVaR in closed form, a 2-D SOC filter.

**Model.** The barrier condition ``CBC(u) = a . u + b`` (``wbjax.cbf.barrier_row``) depends on the
AV position ``p`` and the obstacle position ``o``. With ``p ~ N(gps, diag(sigma_gps^2))`` and
``o ~ N(m, S)`` (the fused obstacle), the same distributions the sampled CVaR filter draws from,
the row ``r = (a_0, a_1, b)`` is propagated to first order (:func:`barrier_moments`)::

    r_bar = r(gps, m),    Sigma = J_p diag(sigma_gps^2) J_p^T + J_o S J_o^T,   J = dr/d(p, o),

so ``CBC(u) ~ N(mu(u), sigma(u)^2)`` with ``g = (u_0, u_1, 1)``, ``mu = r_bar . g`` and
``sigma = sqrt(g^T Sigma g)``. The lower-tail CVaR of a Gaussian is closed form,
``CVaR_eps = mu - kappa(eps) sigma`` with ``kappa = phi(Phi^-1(eps)) / eps`` (2.063 at eps = 0.05;
:func:`gaussian_cvar_factor`): the same risk measure as the sampled filter, under the Gaussian
assumption, with no samples and no sorting. ``r_bar`` is exactly WB-CBF's point row, so this is
WB-CBF's constraint tightened by ``kappa sigma(u)``.

**Filter** (:func:`solve_gaussian_cvar`)::

    min_u 1/2 ||u - u_nom||^2   s.t.   c(u) = r_bar . g - kappa ||Sigma^1/2 g|| >= 0,  u in box,

a second-order cone constraint (convex). ``c`` is concave and positively homogeneous of degree 1
in ``g``, so its tangent at any ``g_k`` is ``grad c(g_k) . g`` (Euler) and, by concavity,
``c(g) <= grad c(g_k) . g`` for all g: the halfspace ``grad c(g_k) . g >= 0`` holds the feasible
set and is tight at ``g_k``. The solver is therefore the same exact-in-2-D Kelley scheme as
``wbjax.cvar_qp`` (whose projection and least-violation routines it reuses): at most
``iters`` steps, each adding the tangent cut at the current point and projecting ``u_nom``
exactly onto box ∩ cuts; when that set is empty the problem is infeasible and the step maximises
the cut model over the box instead (the least-violation action, ``feasible=False``). The cut
model is an outer approximation, so a projection satisfying ``c >= -tol`` is optimal (the
certificate) and the loop stops there; a safe ``u_nom`` costs one evaluation of ``c``. Kelley
converges only linearly on the curved boundary, so where it stops short of the certificate a
few Newton steps on the KKT conditions finish the solve.

**Batches.** Under ``vmap`` a ``while_loop`` runs until its slowest member stops, and every
member computes every part of every step: with K constraints the least-violation maximiser
enumerates O((cuts + K)^3) candidates (6,949 at K = 27) at each step even where the projection
found its point, and members that have stopped still project. With ``GaussOptions.compact`` (the
default) the projection is computed only for the members still stepping and the maximiser only
for those whose box ∩ cuts is empty (:func:`_unless`: gathered members); the results are the
plain vmap's bit for bit. The constraint evaluations and the Newton polish stay batch-wide (their
floating-point sums are ordered by XLA according to the batch's shape, so gathering would change
their last bits).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import ndtri

from wbjax.cbf import barrier_row
from wbjax.cvar_qp import (
    QPSolution,
    _combinations,
    _defining,
    _maximize_model,
    _maximize_table,
    _on_pending,
    _per_constraint,
    _project,
    _projection_table,
    cut_memory,
    cut_slots,
)
from wbjax.cvar_qp import SolverOptions as CutOptions

Array = jax.Array

__all__ = [
    "GaussOptions",
    "DEFAULT_GAUSS",
    "gaussian_cvar_factor",
    "barrier_moments",
    "solve_gaussian_cvar",
]


class GaussOptions(NamedTuple):
    """Static settings of :func:`solve_gaussian_cvar`.

    Attributes:
        iters: most cutting-plane steps; the solver stops earlier at the first feasible
            projection (then optimal), and returns ``u_nom`` clipped when that is feasible.
        cuts: size of the cut memory; once full the oldest cut is overwritten (any cut set is a
            valid outer model, so the certificate stays exact).
        rtol: relative feasibility tolerance; ``None`` picks 1e-6 for float32, 1e-9 for float64.
        compact: under ``vmap``, compute each step's projection only for the members still
            stepping and its least-violation maximiser only for those whose projection found
            box ∩ cuts empty (:func:`_unless`; the same results bit for bit). False: the plain
            vmap, in which every member computes both at every step until the slowest member
            stops (the reference of the tests and benchmarks).
    """

    iters: int = 16
    cuts: int = 6
    rtol: float | None = None
    compact: bool = True


DEFAULT_GAUSS = GaussOptions()


def gaussian_cvar_factor(eps: Array) -> Array:
    """``kappa(eps) = phi(Phi^-1(eps)) / eps``, so ``CVaR_eps(N(mu, s^2)) = mu - kappa s``.

    The mean of the worst eps-fraction of a standard normal is ``-phi(z_eps) / eps``.
    """
    eps = jnp.asarray(eps)
    z = ndtri(eps)
    return jnp.exp(-0.5 * z * z) / jnp.sqrt(2.0 * jnp.pi).astype(eps.dtype) / eps


def barrier_moments(
    gps: Array,
    gps_std: Array,
    obstacle_mean: Array,
    obstacle_cov: Array,
    psi: Array,
    v: Array,
    v_o: Array,
    params,
    wheelbase: Array,
    delta_lin: Array,
) -> tuple[Array, Array]:
    """First-order mean (3,) and covariance (3, 3) of the row ``(a_0, a_1, b)`` (module doc).

    Args:
        gps: (2,) AV position estimate; gps_std: (2,) its per-axis std.
        obstacle_mean: (2,), obstacle_cov: (2, 2): the fused obstacle Gaussian.
        psi, v, v_o, params, wheelbase, delta_lin: as in ``wbjax.cbf.barrier_row``.
    """

    def row(p, o):
        a, b = barrier_row(p, psi, v, o, v_o, params, wheelbase, delta_lin)
        return jnp.concatenate([a, jnp.reshape(b, (1,))])

    mean = row(gps, obstacle_mean)
    jp, jo = jax.jacfwd(row, argnums=(0, 1))(gps, obstacle_mean)  # (3, 2) each
    var = gps_std**2
    # unrolled small products (XLA:CPU's batched dot is slow on tiny operands)
    cov_p = jnp.sum(jp[:, None, :] * jp[None, :, :] * var[None, None, :], axis=-1)
    jo_s = jnp.sum(jo[:, :, None] * obstacle_cov[None, :, :], axis=1)  # (3, 2) = J_o S
    cov_o = jnp.sum(jo_s[:, None, :] * jo[None, :, :], axis=-1)
    return mean, cov_p + cov_o


class _State(NamedTuple):
    g: Array  # (C, 2) cut normals
    h: Array  # (C,) cut offsets
    used: Array  # (C,) bool
    u: Array  # (2,) current point
    cut_g: Array  # (K, 2) normals of each c_k's tangent cut at u (the next cuts)
    cut_h: Array  # (K,) offsets of those cuts
    value: Array  # (K,) c_k(u)
    slot: Array  # int: next cut slot (cyclic)
    empty: Array  # bool: box ∩ cuts was empty at the last step
    done: Array  # bool: u is feasible, every active c_k(u) >= -tol (so optimal: outer model)
    it: Array  # int32: steps taken
    stamp: Array  # (C,) int32 when each slot was written
    protect: Array  # (4,) the cuts that define u (kept when new cuts come, K > 1)
    model: Array  # the cut model's value at u (before u's own cuts)
    best_u: Array  # (2,) K > 1, infeasible: the iterate of largest min_k c_k so far
    best: Array  # its min_k c_k


def _constraint(u: Array, mean: Array, cov: Array, kappa: Array):
    """``c(u)``, and the tangent cut ``(normal (2,), offset)`` of c at u (module doc)."""
    g = jnp.concatenate([u, jnp.ones((1,), u.dtype)])
    sg = jnp.sum(cov * g[None, :], axis=1)  # Sigma g
    var = g @ sg
    tiny = jnp.finfo(u.dtype).tiny
    pos = var > tiny
    sigma = jnp.where(pos, jnp.sqrt(jnp.where(pos, var, 1.0)), 0.0)
    grad = mean - kappa * jnp.where(pos, sg / jnp.where(pos, sigma, 1.0), 0.0)
    return mean @ g - kappa * sigma, grad[:2], grad[2]


def _value(u, mean, cov, kappa):
    return _constraint(u, mean, cov, kappa)[0]


def _polish(u0, u_nom, mean, cov, kappa, u_min, u_max, tol_u, tol_c, empty, steps: int = 4):
    """Newton on the KKT conditions from Kelley's point (Kelley converges only linearly on a
    curved boundary). Two candidates: the projection onto the curve ``c = 0`` alone
    (``u = u_nom + lam grad c(u)``, ``c(u) = 0``; Newton in (u, lam)) and, when u0 lies on a box
    side, the root of c along that side (scalar Newton). Of the candidates that lie in the box
    and satisfy ``c >= -tol`` (u0 itself included), the nearest to ``u_nom`` is returned; each is
    feasible, and at convergence the optimum is one of them. Infeasible problems keep u0.
    """
    grad = jax.grad(_value)
    hess = jax.jacfwd(grad)
    dtype = u0.dtype

    def curve_step(_, z):
        u, lam = z[:2], z[2]
        gc, hc = grad(u, mean, cov, kappa), hess(u, mean, cov, kappa)
        r = jnp.concatenate([u - u_nom - lam * gc, _value(u, mean, cov, kappa)[None]])
        jac = jnp.zeros((3, 3), dtype)
        jac = jac.at[:2, :2].set(jnp.eye(2, dtype=dtype) - lam * hc)
        jac = jac.at[:2, 2].set(-gc).at[2, :2].set(gc)
        dz = jnp.linalg.solve(jac, -r)
        return jnp.where(jnp.all(jnp.isfinite(dz)), z + dz, z)

    g0 = grad(u0, mean, cov, kappa)
    lam0 = jnp.sqrt(jnp.sum((u0 - u_nom) ** 2) / jnp.maximum(jnp.sum(g0**2), 1e-30))
    z = jax.lax.fori_loop(0, steps, curve_step, jnp.concatenate([u0, lam0[None]]))
    on_curve = z[:2]

    # the box side u0 lies on (the nearest one); Newton on the free coordinate
    dist = jnp.abs(jnp.stack([u0 - u_min, u_max - u0]))  # (2 sides, 2 axes)
    axis = jnp.argmin(jnp.min(dist, axis=0))  # the fixed coordinate
    free = 1 - axis
    unit = jnp.eye(2, dtype=dtype)[free]

    def edge_step(_, u):
        c, gc = _value(u, mean, cov, kappa), grad(u, mean, cov, kappa)
        d = -c / jnp.where(jnp.abs(gc[free]) > 1e-30, gc[free], 1e-30)
        return jnp.where(jnp.isfinite(d), u + d * unit, u)

    on_edge = jax.lax.fori_loop(0, steps, edge_step, u0)

    cands = jnp.stack([u0, on_curve, on_edge])
    inside = jnp.all((cands >= u_min - tol_u) & (cands <= u_max + tol_u), axis=1)
    vals = jax.vmap(lambda u: _value(u, mean, cov, kappa))(cands)
    ok = inside & (vals >= -tol_c) & jnp.all(jnp.isfinite(cands), axis=1)
    score = jnp.where(ok, jnp.sum((cands - u_nom) ** 2, axis=1), jnp.inf)
    best = jnp.argmin(score)
    pick = jnp.where(jnp.isfinite(score[best]) & ~empty, cands[best], u0)
    return jnp.clip(pick, u_min, u_max)


def _polish_k(u0, u_nom, mean, cov, kappa, active, u_min, u_max, tol_u, tol_c, steps: int = 4):
    """:func:`_polish` for K > 1 constraints: Newton from Kelley's point on every active set of at
    most two constraints that can hold the optimum in the plane. Candidates: u0; for each k the
    projection onto the curve ``c_k = 0`` alone and the root of ``c_k`` along the box side u0 lies
    on; for each pair (j, k) the point where ``c_j = c_k = 0`` (2-D Newton). Of those in the box
    with every active ``c >= -tol``, the nearest to ``u_nom`` is returned (u0 if none).
    """
    dtype = u0.dtype
    grad = jax.grad(_value)
    hess = jax.jacfwd(grad)

    def on_curve(m, c):
        def curve_step(_, z):
            u, lam = z[:2], z[2]
            gc, hc = grad(u, m, c, kappa), hess(u, m, c, kappa)
            r = jnp.concatenate([u - u_nom - lam * gc, _value(u, m, c, kappa)[None]])
            jac = jnp.zeros((3, 3), dtype)
            jac = jac.at[:2, :2].set(jnp.eye(2, dtype=dtype) - lam * hc)
            jac = jac.at[:2, 2].set(-gc).at[2, :2].set(gc)
            dz = jnp.linalg.solve(jac, -r)
            return jnp.where(jnp.all(jnp.isfinite(dz)), z + dz, z)

        g0 = grad(u0, m, c, kappa)
        lam0 = jnp.sqrt(jnp.sum((u0 - u_nom) ** 2) / jnp.maximum(jnp.sum(g0**2), 1e-30))
        return jax.lax.fori_loop(0, steps, curve_step, jnp.concatenate([u0, lam0[None]]))[:2]

    dist = jnp.abs(jnp.stack([u0 - u_min, u_max - u0]))
    free = 1 - jnp.argmin(jnp.min(dist, axis=0))  # the coordinate free along u0's nearest side
    unit = jnp.eye(2, dtype=dtype)[free]

    def on_edge(m, c):
        def edge_step(_, u):
            v, gc = _value(u, m, c, kappa), grad(u, m, c, kappa)
            d = -v / jnp.where(jnp.abs(gc[free]) > 1e-30, gc[free], 1e-30)
            return jnp.where(jnp.isfinite(d), u + d * unit, u)

        return jax.lax.fori_loop(0, steps, edge_step, u0)

    def on_pair(mj, cj, mk, ck):
        def pair_step(_, u):
            r = jnp.stack([_value(u, mj, cj, kappa), _value(u, mk, ck, kappa)])
            jac = jnp.stack([grad(u, mj, cj, kappa), grad(u, mk, ck, kappa)])
            du = jnp.linalg.solve(jac, -r)
            return jnp.where(jnp.all(jnp.isfinite(du)), u + du, u)

        return jax.lax.fori_loop(0, steps, pair_step, u0)

    j, k = _combinations(mean.shape[0], 2)
    cands = jnp.concatenate(
        [
            u0[None],
            jax.vmap(on_curve)(mean, cov),
            jax.vmap(on_edge)(mean, cov),
            jax.vmap(on_pair)(mean[j], cov[j], mean[k], cov[k]),
        ]
    )
    owners = jnp.concatenate([jnp.ones((1,), bool), active, active, active[j] & active[k]])
    inside = jnp.all((cands >= u_min - tol_u) & (cands <= u_max + tol_u), axis=1)
    vals = jax.vmap(lambda u: jax.vmap(lambda m, c: _value(u, m, c, kappa))(mean, cov))(cands)
    safe = jnp.all(~active[None, :] | (vals >= -tol_c), axis=1)
    ok = owners & inside & safe & jnp.all(jnp.isfinite(cands), axis=1)
    score = jnp.where(ok, jnp.sum((cands - u_nom) ** 2, axis=1), jnp.inf)
    best = jnp.argmin(score)
    pick = jnp.where(jnp.isfinite(score[best]), cands[best], u0)
    return jnp.clip(pick, u_min, u_max)


def _tol_c(mean, cov, u_scale, rtol):
    spread = jnp.sqrt(jnp.maximum(jnp.max(jnp.diag(cov)), 0.0))
    return rtol * (1.0 + jnp.abs(mean[2]) + (jnp.max(jnp.abs(mean[:2])) + spread) * u_scale)


class _Problem(NamedTuple):
    """One instance as the Kelley loop sees it (every leaf an array: a batch is a pytree)."""

    mean: Array  # (K, 3)
    cov: Array  # (K, 3, 3)
    u_nom: Array  # (2,)
    kappa: Array  # the CVaR factor of eps
    active: Array  # (K,) bool
    u_min: Array
    u_max: Array
    tol_u: Array
    tol_c: Array


def _at(prob: _Problem, u: Array):
    """Every constraint at u: values (K,), tangent cuts (K, 2), (K,)."""
    return _per_constraint(lambda m, c: _constraint(u, m, c, prob.kappa), prob.mean, prob.cov)


def _holds(prob: _Problem, value: Array) -> Array:
    return ~prob.active | (value >= -prob.tol_c)


def _start(prob: _Problem, memory: int) -> _State:
    """The state before the first step: no cuts, at ``u_nom`` clipped to the box (done if safe)."""
    dtype = prob.u_nom.dtype
    u_box = jnp.clip(prob.u_nom, prob.u_min, prob.u_max)
    value0, cut_g0, cut_h0 = _at(prob, u_box)
    return _State(
        g=jnp.zeros((memory, 2), dtype),
        h=jnp.zeros((memory,), dtype),
        used=jnp.zeros((memory,), bool),
        u=u_box,
        cut_g=cut_g0,
        cut_h=cut_h0,
        value=value0,
        slot=jnp.zeros((), jnp.int32),
        empty=jnp.asarray(False),
        done=jnp.all(_holds(prob, value0)),
        it=jnp.zeros((), jnp.int32),
        stamp=jnp.zeros((memory,), jnp.int32),
        protect=jnp.full((4,), memory),
        model=jnp.asarray(jnp.inf, dtype),
        best_u=u_box,
        best=jnp.asarray(-jnp.inf, dtype),
    )


@functools.cache
def _unless(f):
    """``f(*args)`` where not ``skip``, zeros where ``skip``: ``_unless(f)(skip, *args)``.

    Under ``vmap`` ``f`` is computed only for the members that do not skip (gathered in chunks,
    ``cvar_qp._on_pending``), each on its own data as alone; a plain vmap computes it for
    every member. For the parts of a Kelley step that are dear and whose bits do not depend on
    the batch's shape (the projection and the maximiser: elementwise operations, comparisons,
    min / max / argmin, no floating-point sums; checked bit for bit by the tests). The
    constraint evaluation is not one of them (XLA's sum over Sigma g is ordered by the shape).
    """

    @jax.custom_batching.custom_vmap
    def lazy(skip, *args):
        out = f(*args)
        return jax.tree.map(lambda x: jnp.where(skip, jnp.zeros_like(x), x), out)

    @lazy.def_vmap
    def _batched(axis_size, in_batched, skip, *args):
        skip, *args = _broadcast(axis_size, in_batched, (skip, *args))
        shapes = jax.eval_shape(f, *(x[0] for x in args))
        zeros = jax.tree.map(lambda s: jnp.zeros((axis_size, *s.shape), s.dtype), shapes)
        out = _on_pending(f, ~skip, tuple(args), zeros, axis_size)
        return out, jax.tree.map(lambda _: True, out)

    # Forward mode: f's own derivative, masked alike (custom_vmap's jvp fails under vmap).
    @jax.custom_jvp
    def unless(skip, *args):
        return lazy(skip, *args)

    @unless.defjvp
    def _jvp(primals, tangents):
        skip, *args = primals
        out, d_out = jax.jvp(f, tuple(args), tuple(tangents[1:]))

        def mask(x):
            return x if x.dtype == jax.dtypes.float0 else jnp.where(skip, jnp.zeros_like(x), x)

        return jax.tree.map(mask, out), jax.tree.map(mask, d_out)

    return unless


def _broadcast(axis_size: int, in_batched, args):
    """``args`` with every unbatched leaf broadcast to the batch (a batching rule's inputs)."""
    return jax.tree.map(
        lambda x, bt: x if bt else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))),
        args, type(args)(in_batched),
    )  # fmt: skip


def _step(prob: _Problem, st: _State, limit: int, compact: bool) -> _State:
    """One Kelley step (module doc): the cuts, the projection (or the maximiser), the next cuts.

    ``compact``: the projection and the maximiser through :func:`_unless`, skipped for a member
    that has stopped (a batched ``while_loop`` computes its step and throws it away) and the
    maximiser also where the projection found its point (it is used only where box ∩ cuts is
    empty); the kept values are the same.
    """
    n_con, memory = prob.mean.shape[0], st.g.shape[0]
    projection_rows = jnp.asarray(_projection_table(memory))
    maximize_rows = jnp.asarray(_maximize_table(memory))
    u_nom, u_min, u_max, tol_u, tol_c = prob.u_nom, prob.u_min, prob.u_max, prob.tol_u, prob.tol_c
    active = prob.active
    all_ok = jnp.all(_holds(prob, st.value))
    if n_con == 1:  # the one-constraint rule: the tangent cut at every step
        keep = active & (~_holds(prob, st.value) | all_ok)
    else:  # the violated constraints' cuts; least violation: those below the model at u
        below = active & (st.model - st.value > tol_c)
        keep = jnp.where(st.empty, below, active & (~_holds(prob, st.value) | all_ok))
    idx, stamp = cut_slots(keep, st.slot, st.stamp, st.used, st.protect, memory)
    g = st.g.at[idx].set(st.cut_g, mode="drop")
    h = st.h.at[idx].set(st.cut_h, mode="drop")
    used = st.used.at[idx].set(True, mode="drop")
    args = (u_nom, g, h, used, u_min, u_max, tol_u)
    if compact:
        stopped = ~_running(st, limit)
        p, found, best_p = _unless(_project)(stopped, *args)
        q, best_q = _unless(_maximize_model)(stopped | found, *args)
    else:
        p, found, best_p = _project(*args)
        q, best_q = _maximize_model(*args)
    u = jnp.where(found, p, q)
    protect = jnp.where(found, _defining(projection_rows[best_p]), _defining(maximize_rows[best_q]))
    value, cut_g, cut_h = _at(prob, u)  # the certificate and the next cuts
    done = found & jnp.all(_holds(prob, value))
    model = jnp.min(jnp.where(used, g @ u + h, jnp.inf))
    smallest = jnp.min(jnp.where(active, value, jnp.inf))
    if n_con > 1:  # least violation: stop on its certificate (model at u = min_k c_k(u))
        done = done | (~found & (model - smallest <= tol_c))
    better = ~found & (smallest > st.best)
    return _State(
        g, h, used, u, cut_g, cut_h, value, st.slot + jnp.sum(keep, dtype=jnp.int32),
        ~found, done, st.it + 1, stamp, protect, model, jnp.where(better, u, st.best_u),
        jnp.where(better, smallest, st.best),
    )  # fmt: skip


def _running(st: _State, limit: int) -> Array:
    return (st.it < limit) & ~st.done


def _search(prob: _Problem, start: _State, iters: int, compact: bool) -> tuple[_State, Array]:
    """Kelley from ``start`` (at most ``iters`` steps), then the Newton polish where it stopped
    short of the certificate on a feasible problem; the final state and the answer."""
    st = jax.lax.while_loop(
        lambda s: _running(s, iters), lambda s: _step(prob, s, iters, compact), start
    )
    if prob.mean.shape[0] > 1:  # least violation: the best iterate (Kelley's need not improve)
        st = st._replace(u=jnp.where(st.empty, st.best_u, st.u))
    kelley = jnp.clip(st.u, prob.u_min, prob.u_max)
    k_args = (prob.kappa, prob.u_min, prob.u_max, prob.tol_u, prob.tol_c)

    # The Newton polish only where Kelley stopped short of the certificate on a feasible
    # problem (it keeps an infeasible one's point): a while_loop that runs at most once, so a
    # batch in which every member is done skips it.
    def polish(carry):
        u, _ = carry
        if prob.mean.shape[0] == 1:
            return _polish(u, prob.u_nom, prob.mean[0], prob.cov[0], *k_args, st.empty), True
        kappa, u_min, u_max, tol_u, tol_c = k_args
        u = _polish_k(u, prob.u_nom, prob.mean, prob.cov, kappa, prob.active, u_min, u_max,
                      tol_u, tol_c)  # fmt: skip
        return jnp.where(st.empty, carry[0], u), True

    u, _ = jax.lax.while_loop(lambda carry: ~carry[1], polish, (kelley, st.done | st.empty))
    return st, u


def solve_gaussian_cvar(
    mean: Array,
    cov: Array,
    u_nom: Array,
    eps: Array,
    u_min: Array,
    u_max: Array,
    *,
    active: Array | None = None,
    options: GaussOptions = DEFAULT_GAUSS,
) -> QPSolution:
    """The Gaussian-CVaR CBF filter for one instance (module doc); vmap for a batch.

    With K constraints (one per obstacle) every ``c_k(u) >= 0`` must hold; Kelley adds the
    tangent cut of every violated constraint at each step (one shared cut memory of
    ``wbjax.cvar_qp.cut_memory`` cuts), the certificate is that every active ``c_k >= -tol`` at
    a projection, and an infeasible problem returns the box point maximising ``min_k c_k``.
    Under ``vmap`` each Kelley step projects (and maximises) only for the members that need it
    (``options.compact``, :func:`_unless`): the same results bit for bit, at a fraction of the
    cost.

    Args:
        mean: (3,) mean of ``(a_0, a_1, b)``; cov: (3, 3) its covariance (PSD). Or (K, 3) and
            (K, 3, 3): one constraint per obstacle.
        u_nom: (2,) nominal command; eps: risk level in (0, 1), traced.
        u_min, u_max: (2,) actuator box.
        active: optional (K,) bool: only the True constraints count (traced, no recompilation).
        options: static :class:`GaussOptions`.

    Returns:
        ``wbjax.cvar_qp.QPSolution``: ``cvar`` is the smallest active ``c_k(u)`` (the Gaussian
        CVaR of the condition; ``+inf`` when none is active), ``gamma`` that constraint's VaR
        ``mu - z_{1-eps} sigma``; never NaN for finite input.
    """
    dtype = jnp.result_type(mean, cov, u_nom)
    mean, cov, u_nom = (jnp.asarray(x, dtype) for x in (mean, cov, u_nom))
    if mean.ndim == 1:  # one constraint
        mean, cov = mean[None], cov[None]
    n_con = mean.shape[0]
    if mean.shape != (n_con, 3) or cov.shape != (n_con, 3, 3):
        raise ValueError(f"mean must be (3,) or (K, 3), cov (3, 3) or (K, 3, 3); got "
                         f"{mean.shape}, {cov.shape}")  # fmt: skip
    all_active = active is None
    active = jnp.ones((n_con,), bool) if all_active else jnp.asarray(active, bool)
    u_min, u_max = jnp.asarray(u_min, dtype), jnp.asarray(u_max, dtype)
    eps = jnp.asarray(eps, dtype)
    kappa = gaussian_cvar_factor(eps)
    rtol = options.rtol if options.rtol is not None else (1e-6 if dtype == jnp.float32 else 1e-9)
    u_scale = 1.0 + jnp.max(jnp.abs(jnp.stack([u_min, u_max])))
    tol_u = rtol * u_scale
    tol_c = jnp.max(
        jnp.where(active, _per_constraint(lambda m, c: _tol_c(m, c, u_scale, rtol), mean, cov), 0.0)
    )
    memory = cut_memory(CutOptions(cuts=options.cuts), n_con)
    prob = _Problem(mean, cov, u_nom, kappa, active, u_min, u_max, tol_u, tol_c)

    # Early exit: the box projection of u_nom is the answer whenever it is safe (most control
    # steps), and Kelley stops at the first projection that is feasible. Under a plain vmap a
    # while_loop runs until every member stops (the batching rule runs each member's own steps).
    st, u = _search(prob, _start(prob, memory), options.iters, options.compact)
    values, _, _ = _at(prob, u)
    g3 = jnp.concatenate([u, jnp.ones((1,), dtype)])

    def var_one(m, c):
        sigma = jnp.sqrt(jnp.maximum(g3 @ c @ g3, 0.0))
        return m @ g3 + ndtri(eps) * sigma

    values = jnp.where(active, values, jnp.inf)
    binding = jnp.argmin(values)
    value = values[binding]
    gamma = jnp.where(active[binding], _per_constraint(var_one, mean, cov)[binding], jnp.inf)
    # feasible: box ∩ cuts is not empty (the cuts prove infeasibility when it is); whether u
    # satisfies every c_k(u) >= -tol is the certificate, ``converged``
    feasible = ~st.empty
    # infeasible: the certificate is that the cut model's value at u equals min_k c_k(u)
    model = jnp.min(jnp.where(st.used, st.g @ u + st.h, jnp.inf))
    gap = jnp.maximum(model - value, 0.0)
    converged = jnp.where(st.empty, gap <= tol_c, value >= -tol_c)
    residual = jnp.where(st.empty, gap, jnp.maximum(-value, 0.0))
    return QPSolution(u, gamma, value, feasible, converged, st.it, residual)
