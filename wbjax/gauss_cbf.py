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
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import ndtri

from wbjax.cbf import barrier_row
from wbjax.cvar_qp import QPSolution, _maximize_model, _project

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
    """

    iters: int = 16
    cuts: int = 6
    rtol: float | None = None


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
    g: Array  # (K, 2) cut normals
    h: Array  # (K,) cut offsets
    used: Array  # (K,) bool
    u: Array  # (2,) current point
    cut_g: Array  # (2,) normal of c's tangent cut at u (the next cut)
    cut_h: Array  # offset of that cut
    empty: Array  # bool: box ∩ cuts was empty at the last step
    done: Array  # bool: u is feasible, c(u) >= -tol (so optimal: the cuts are an outer model)
    it: Array  # int32: steps taken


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


def solve_gaussian_cvar(
    mean: Array,
    cov: Array,
    u_nom: Array,
    eps: Array,
    u_min: Array,
    u_max: Array,
    *,
    options: GaussOptions = DEFAULT_GAUSS,
) -> QPSolution:
    """The Gaussian-CVaR CBF filter for one instance (module doc); vmap for a batch.

    Args:
        mean: (3,) mean of ``(a_0, a_1, b)``; cov: (3, 3) its covariance (PSD).
        u_nom: (2,) nominal command; eps: risk level in (0, 1), traced.
        u_min, u_max: (2,) actuator box.
        options: static :class:`GaussOptions`.

    Returns:
        ``wbjax.cvar_qp.QPSolution``: ``cvar`` is ``c(u)`` (the Gaussian CVaR of the condition),
        ``gamma`` its VaR ``mu - z_{1-eps} sigma``; never NaN for finite input.
    """
    dtype = jnp.result_type(mean, cov, u_nom)
    mean, cov, u_nom = (jnp.asarray(x, dtype) for x in (mean, cov, u_nom))
    u_min, u_max = jnp.asarray(u_min, dtype), jnp.asarray(u_max, dtype)
    eps = jnp.asarray(eps, dtype)
    kappa = gaussian_cvar_factor(eps)
    rtol = options.rtol if options.rtol is not None else (1e-6 if dtype == jnp.float32 else 1e-9)
    u_scale = 1.0 + jnp.max(jnp.abs(jnp.stack([u_min, u_max])))
    tol_u = rtol * u_scale
    spread = jnp.sqrt(jnp.maximum(jnp.max(jnp.diag(cov)), 0.0))
    tol_c = rtol * (1.0 + jnp.abs(mean[2]) + (jnp.max(jnp.abs(mean[:2])) + spread) * u_scale)
    k = options.cuts

    def step(st: _State) -> _State:
        slot = st.it % k
        g, h = st.g.at[slot].set(st.cut_g), st.h.at[slot].set(st.cut_h)
        used = st.used.at[slot].set(True)
        p, found, _ = _project(u_nom, g, h, used, u_min, u_max, tol_u)
        q, _ = _maximize_model(u_nom, g, h, used, u_min, u_max, tol_u)
        u = jnp.where(found, p, q)
        value, cut_g, cut_h = _constraint(u, mean, cov, kappa)  # the certificate and next cut
        return _State(g, h, used, u, cut_g, cut_h, ~found, found & (value >= -tol_c), st.it + 1)

    def running(st: _State) -> Array:
        return (st.it < options.iters) & ~st.done

    # Early exit: the box projection of u_nom is the answer whenever it is safe (most control
    # steps), and Kelley stops at the first projection that is feasible. Under vmap a while_loop
    # runs until every member stops, so a batch far from the obstacle costs one evaluation of c.
    u_box = jnp.clip(u_nom, u_min, u_max)
    value0, cut_g0, cut_h0 = _constraint(u_box, mean, cov, kappa)
    start = _State(
        g=jnp.zeros((k, 2), dtype),
        h=jnp.zeros((k,), dtype),
        used=jnp.zeros((k,), bool),
        u=u_box,
        cut_g=cut_g0,
        cut_h=cut_h0,
        empty=jnp.asarray(False),
        done=value0 >= -tol_c,
        it=jnp.zeros((), jnp.int32),
    )
    st = jax.lax.while_loop(running, step, start)
    kelley = jnp.clip(st.u, u_min, u_max)

    # The Newton polish only where Kelley stopped short of the certificate on a feasible
    # problem (it keeps an infeasible one's point): a while_loop that runs at most once, so a
    # batch in which every member is done skips it.
    def polish(carry):
        u, _ = carry
        return _polish(u, u_nom, mean, cov, kappa, u_min, u_max, tol_u, tol_c, st.empty), True

    u, _ = jax.lax.while_loop(lambda carry: ~carry[1], polish, (kelley, st.done | st.empty))
    value, _, _ = _constraint(u, mean, cov, kappa)
    g3 = jnp.concatenate([u, jnp.ones((1,), dtype)])
    sigma = jnp.sqrt(jnp.maximum(g3 @ cov @ g3, 0.0))
    gamma = mean @ g3 + ndtri(eps) * sigma
    # feasible: box ∩ cuts is not empty (the cuts prove infeasibility when it is); whether u
    # satisfies c(u) >= -tol is the certificate, ``converged``
    feasible = ~st.empty
    # infeasible: the certificate is that the cut model's value at u equals c(u) (Kelley's gap)
    model = jnp.min(jnp.where(st.used, st.g @ u + st.h, jnp.inf))
    gap = jnp.maximum(model - value, 0.0)
    converged = jnp.where(st.empty, gap <= tol_c, value >= -tol_c)
    residual = jnp.where(st.empty, gap, jnp.maximum(-value, 0.0))
    return QPSolution(u, gamma, value, feasible, converged, st.it, residual)
