"""The CVaR control-barrier-function filter: an exact outer-approximation projection solver in JAX.

Problem (u in R^2, N barrier-condition samples ``CBC_n(u) = A[n] @ u + b[n]``, risk level eps)::

    min_{u, gamma}  1/2 ||u - u_nom||^2
    s.t.            gamma - 1/(N eps) sum_n [gamma - (A u + b)_n]^+ >= 0,   u_min <= u <= u_max.

``max_gamma`` of the constraint's left side is ``CVaR_eps(A u + b)``, the mean of the worst
(smallest) eps-fraction of the samples with a fractional weight on the boundary sample
(Rockafellar-Uryasev).
It equals ``min_w w . (A u + b)`` over the capped simplex ``{0 <= w_n <= 1/(N eps), sum w = 1}``,
so the feasible set is the intersection of the halfspaces ``(A^T w) . u + b . w >= 0``, one per w:
a convex polygon in the plane.

Method (Kelley's outer approximation, exact in 2-D). Each step

1. evaluates the exact tail weights ``w_k`` of ``A u_k + b`` at the current point (the VaR by
   bisection on the sample count, then snapped to a sample: no sort, no shape depends on eps);
2. adds the cut ``(A^T w_k) . u + b . w_k >= 0``, a valid outer halfspace that is tight at ``u_k``;
3. projects ``u_nom`` exactly onto the box intersected with all cuts so far. In the plane the
   projection is ``u_nom`` itself, its projection onto one constraint line, or a vertex of two
   lines; all candidates are enumerated in closed form and the nearest feasible one is kept.

A projection that satisfies the true CVaR constraint is optimal (it is the projection onto a
superset that lies in the set): that is the convergence certificate. If the box and the cuts leave
nothing, the problem is certainly infeasible and the solver maximises the cut model
``min_k (g_k . u + h_k)`` over the box instead (the LP optimum is a box corner, a point on a box
edge where two cuts are equal, or a point where three cuts are equal: enumerated), adding cuts at
the maximiser; the result is the least-violation box point, flagged ``feasible=False``.

Gradients: the loop runs without gradients; the answer is then recomputed once from the final cut
set, whose cuts are rebuilt from their stored tail patterns as differentiable functions of
``A, b, eps``. Autodiff through that last closed-form step is the derivative of the active-set
KKT solution (implicit differentiation at the solution), exact wherever the active set is stable.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wbjax.rt.cvar_qp import check_inputs

Array = jax.Array

# Tail-pattern codes stored per cut: 2 = strictly in the tail (weight 1/(N eps)),
# 1 = on the VaR boundary (shares the remaining mass), 0 = outside the tail.
_TAIL, _BOUNDARY = 2, 1


class SolverOptions(NamedTuple):
    """Static solver settings (they set loop counts and shapes: changing them recompiles).

    Attributes:
      max_iters: budget of projection steps, and again of least-violation steps.
      cuts: size of the cut memory; once full, the oldest cut is overwritten (any cut set is a
        valid outer model, so the certificates stay exact).
      var_steps: bisection steps for the VaR threshold of each sample set.
      rtol: relative feasibility tolerance; ``None`` picks 1e-6 for float32, 1e-9 for float64.
    """

    max_iters: int = 10
    cuts: int = 6
    var_steps: int = 30
    rtol: float | None = None


DEFAULT_OPTIONS = SolverOptions()


class QPSolution(NamedTuple):
    """Result of :func:`solve` (all fields arrays; batch with ``vmap``).

    Attributes:
      u: (2,) the filtered command.
      gamma: VaR_eps of ``A u + b`` (the boundary sample's value).
      cvar: CVaR_eps of ``A u + b`` (the constraint value; >= 0 when feasible).
      feasible: some box point satisfies the constraint and ``u`` does.
      converged: the optimality certificate holds (feasible: ``cvar >= -tol``; infeasible: the
        cut model's value at ``u`` equals the true CVaR within tol).
      iters: cutting-plane steps used until the certificate first held (``max_iters`` if never).
      residual: constraint violation ``max(0, -cvar)`` when a feasible point was found, otherwise
        the least-violation optimality gap (model value minus true CVaR at ``u``).
    """

    u: Array
    gamma: Array
    cvar: Array
    feasible: Array
    converged: Array
    iters: Array
    residual: Array


class _LoopState(NamedTuple):
    cuts: _Cuts
    slot: Array  # next cut slot (cyclic)
    it: Array  # model solves so far
    done: Array  # certificate holds
    empty: Array  # box ∩ cuts is empty: the problem is infeasible
    u: Array  # current model answer
    meta: Array  # (6,) its two defining rows
    codes4: Array  # (4, N) tail patterns of the cuts those rows name


class _Cuts(NamedTuple):
    codes: Array  # (K, N) int8 tail pattern of each cut (to rebuild it with gradients)
    g: Array  # (K, 2) cut normals A^T w
    h: Array  # (K,) cut offsets b . w
    used: Array  # (K,) bool


# --------------------------------------------------------------------------------------------
# CVaR of a sample vector, exactly, without sorting.


def _var_threshold(c: Array, eps: Array, steps: int, n: Array) -> Array:
    """VaR_eps(c) = the smallest sample g with #{c_n <= g} >= n eps (bisection, then snap).

    Invariant: ``#{c <= lo} < n eps <= #{c <= hi}``. After ``steps`` halvings the answer is the
    smallest sample above ``lo``. ``n`` is the number of real samples (masked ones sit above).
    """
    target = n * eps
    cmin, cmax = jnp.min(c), jnp.max(c)
    lo0 = cmin - (1.0 + jnp.abs(cmin))  # strictly below every sample

    def halve(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        enough = jnp.sum(c <= mid) >= target
        return jnp.where(enough, lo, mid), jnp.where(enough, mid, hi)

    lo, _ = jax.lax.fori_loop(0, steps, halve, (lo0, cmax))
    return jnp.min(jnp.where(c > lo, c, jnp.inf))


def _tail_codes(c: Array, eps: Array, steps: int, n: Array) -> tuple[Array, Array]:
    gamma = _var_threshold(c, eps, steps, n)
    codes = jnp.where(c < gamma, _TAIL, jnp.where(c == gamma, _BOUNDARY, 0)).astype(jnp.int8)
    return codes, gamma


def _weights_from_codes(codes: Array, eps: Array, dtype, n: Array) -> Array:
    """Capped-simplex weights of a tail pattern: 1/(n eps) in the tail, the rest on the boundary."""
    cap = 1.0 / (n * eps)
    tail = (codes == _TAIL).astype(dtype)
    boundary = (codes == _BOUNDARY).astype(dtype)
    n_tail = jnp.sum(tail, axis=-1, keepdims=True)
    n_boundary = jnp.sum(boundary, axis=-1, keepdims=True)
    rest = jnp.clip(1.0 - n_tail * cap, 0.0, 1.0) / jnp.maximum(n_boundary, 1.0)
    return tail * cap + boundary * rest


def cvar(
    c: Array, eps: Array, var_steps: int = 30, mask: Array | None = None
) -> tuple[Array, Array]:
    """Lower-tail ``CVaR_eps(c)`` and ``VaR_eps(c)`` of samples ``c`` (N,), exactly.

    ``CVaR = (1/(N eps)) sum_{c_n < VaR} c_n + (1 - #{c_n < VaR}/(N eps)) VaR``, over the samples
    where ``mask`` is True (all by default). Differentiable in ``c`` and ``eps`` (the tail
    pattern is held fixed).
    """
    n = c.shape[0] if mask is None else jnp.sum(mask).astype(c.dtype)
    if mask is not None:
        c = jnp.where(mask, c, _above(c, mask))
    codes, gamma = _tail_codes(
        jax.lax.stop_gradient(c), jax.lax.stop_gradient(eps), var_steps, jax.lax.stop_gradient(n)
    )
    w = _weights_from_codes(codes, eps, c.dtype, n)
    return w @ c, gamma


def _above(c: Array, mask: Array) -> Array:
    """A value above every real sample (where masked samples are parked, out of every tail)."""
    top = jnp.max(jnp.where(mask, jnp.abs(c), 0.0))
    return jax.lax.stop_gradient(2.0 * top + 1.0)


# --------------------------------------------------------------------------------------------
# Closed-form models in the plane.


def _safe_div(num: Array, den: Array, ok: Array) -> Array:
    return num / jnp.where(ok, den, 1.0)


def _halfspaces(g: Array, h: Array, used: Array, u_min: Array, u_max: Array):
    """Cuts and the four box sides as halfspaces ``nx u0 + ny u1 + off >= 0`` with unit normals."""
    dtype = g.dtype
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    # Unused cut slots become the always-satisfied halfspace 0 . u + 1 >= 0.
    nx = jnp.concatenate([jnp.where(used, g[:, 0], 0.0), jnp.stack([one, -one, zero, zero])])
    ny = jnp.concatenate([jnp.where(used, g[:, 1], 0.0), jnp.stack([zero, zero, one, -one])])
    off = jnp.concatenate(
        [jnp.where(used, h, 1.0), jnp.stack([-u_min[0], u_max[0], -u_min[1], u_max[1]])]
    )
    sq = nx**2 + ny**2
    has_line = sq > jnp.finfo(dtype).tiny ** 0.5
    scale = jnp.sqrt(jnp.where(has_line, sq, 1.0))
    return nx / scale, ny / scale, off / scale, has_line


def _intersect(ax, ay, ar, bx, by, br, ok):
    """Solve ``ax p0 + ay p1 = ar, bx p0 + by p1 = br`` (Cramer); ``valid`` where not parallel."""
    det = ax * by - ay * bx
    scale = jnp.sqrt((ax**2 + ay**2) * (bx**2 + by**2))
    valid = ok & (jnp.abs(det) > 1e-9 * scale)
    p0 = _safe_div(ar * by - ay * br, det, valid)
    p1 = _safe_div(ax * br - bx * ar, det, valid)
    return p0, p1, valid


@functools.cache
def _combinations(m: int, r: int) -> np.ndarray:
    """All index r-tuples i_1 < ... < i_r of range(m), as an (r, C) array (static gathers)."""
    if m < r:
        return np.zeros((r, 0), np.int32)
    return np.array(list(itertools.combinations(range(m), r)), np.int32).T


def _project(u_nom, g, h, used, u_min, u_max, tol):
    """Exact projection of ``u_nom`` onto {box} ∩ {cuts}; ``found`` is False when it is empty.

    Candidates: ``u_nom``, its projection onto each line, and every pairwise vertex; the nearest
    candidate inside all halfspaces is the projection. Returns (point, found, candidate index).
    """
    nx, ny, off, has_line = _halfspaces(g, h, used, u_min, u_max)
    ux, uy = u_nom[0], u_nom[1]
    d = nx * ux + ny * uy + off
    lx, ly = ux - d * nx, uy - d * ny
    i, j = _combinations(nx.shape[0], 2)
    vx, vy, v_ok = _intersect(
        nx[i], ny[i], -off[i], nx[j], ny[j], -off[j], has_line[i] & has_line[j]
    )
    cx = jnp.concatenate([ux[None], lx, vx])
    cy = jnp.concatenate([uy[None], ly, vy])
    valid = jnp.concatenate([jnp.ones((1,), bool), has_line, v_ok])
    slack = cx[:, None] * nx[None, :] + cy[:, None] * ny[None, :] + off[None, :]
    inside = valid & jnp.all(slack >= -tol, axis=1)
    score = jnp.where(inside, (cx - ux) ** 2 + (cy - uy) ** 2, jnp.inf)
    best = jnp.argmin(score)
    return jnp.stack([cx[best], cy[best]]), jnp.isfinite(score[best]), best


def _model_value(p: Array, g: Array, h: Array, used: Array) -> Array:
    """Cut model ``min_k (g_k . p + h_k)`` (an upper bound of the CVaR) at a point ``p`` (2,)."""
    return jnp.min(jnp.where(used, g @ p + h, jnp.inf))


def _maximize_model(u_nom, g, h, used, u_min, u_max, tol):
    """argmax over the box of the cut model, nearest ``u_nom`` among ties (vertex enumeration).

    The LP ``max t s.t. t <= g_k . u + h_k, u in box`` attains its optimum at a box corner, at a
    point of a box edge where two cuts are equal, or at a point where three cuts are equal;
    ``u_nom`` clipped to the box joins the candidates so that flat ties resolve to it.
    Returns (point, candidate index).
    """
    gx, gy = jnp.where(used, g[:, 0], 0.0), jnp.where(used, g[:, 1], 0.0)
    gh = jnp.where(used, h, 0.0)
    k = gx.shape[0]
    lo, hi = u_min, u_max
    inner = jnp.clip(u_nom, lo, hi)  # a maximiser when the model is flat, so ties go to it
    xs = [jnp.stack([lo[0], lo[0], hi[0], hi[0], inner[0]])]
    ys = [jnp.stack([lo[1], hi[1], lo[1], hi[1], inner[1]])]
    oks = [jnp.ones((5,), bool)]
    p, q = _combinations(k, 2)  # cut_p == cut_q  <=>  dx u0 + dy u1 = dh
    dx, dy, dh = gx[p] - gx[q], gy[p] - gy[q], gh[q] - gh[p]
    pair_ok = used[p] & used[q]
    for value in (lo[0], hi[0]):  # vertical edges: u0 fixed, solve for u1
        ok = pair_ok & (jnp.abs(dy) > 1e-12 * (1.0 + jnp.abs(dx)))
        xs.append(jnp.full(dy.shape, value))
        ys.append(_safe_div(dh - dx * value, dy, ok))
        oks.append(ok)
    for value in (lo[1], hi[1]):  # horizontal edges: u1 fixed, solve for u0
        ok = pair_ok & (jnp.abs(dx) > 1e-12 * (1.0 + jnp.abs(dy)))
        xs.append(_safe_div(dh - dy * value, dx, ok))
        ys.append(jnp.full(dx.shape, value))
        oks.append(ok)
    a, b, c = _combinations(k, 3)
    tx, ty, t_ok = _intersect(
        gx[a] - gx[b], gy[a] - gy[b], gh[b] - gh[a],
        gx[a] - gx[c], gy[a] - gy[c], gh[c] - gh[a],
        used[a] & used[b] & used[c],
    )  # fmt: skip
    cx = jnp.concatenate([*xs, tx])
    cy = jnp.concatenate([*ys, ty])
    ok = jnp.concatenate([*oks, t_ok])
    ok = ok & (cx >= lo[0] - tol) & (cx <= hi[0] + tol) & (cy >= lo[1] - tol) & (cy <= hi[1] + tol)
    cx, cy = jnp.clip(cx, lo[0], hi[0]), jnp.clip(cy, lo[1], hi[1])
    vals = cx[:, None] * g[None, :, 0] + cy[:, None] * g[None, :, 1] + h[None, :]
    vals = jnp.where(ok, jnp.min(jnp.where(used[None, :], vals, jnp.inf), axis=1), -jnp.inf)
    top = jnp.max(vals)
    near_top = ok & (vals >= top - tol * (1.0 + jnp.abs(top)))
    score = jnp.where(near_top, (cx - u_nom[0]) ** 2 + (cy - u_nom[1]) ** 2, jnp.inf)
    best = jnp.argmin(score)
    return jnp.stack([cx[best], cy[best]]), best


# Each enumerated candidate is the solution of two linear equations; the tables below record
# which, so the chosen point can be rebuilt from live data with gradients. A row is
# (type, p, q) with p, q indices into the halfspace list (cuts 0..K-1, then the box sides
# K..K+3: u0 >= lo0, u0 <= hi0, u1 >= lo1, u1 <= hi1).
_AXIS, _LINE, _PERP, _EQ = 0, 1, 2, 3


@functools.cache
def _projection_table(k: int) -> np.ndarray:
    m = k + 4
    rows = [(_AXIS, 0, 0, _AXIS, 1, 1)]
    rows += [(_LINE, p, p, _PERP, p, p) for p in range(m)]
    rows += [(_LINE, p, p, _LINE, q, q) for p, q in _combinations(m, 2).T]
    return np.array(rows, np.int32)


@functools.cache
def _maximize_table(k: int) -> np.ndarray:
    rows = [(_LINE, k + sx, k + sx, _LINE, k + sy, k + sy) for sx in (0, 1) for sy in (2, 3)]
    rows += [(_AXIS, 0, 0, _AXIS, 1, 1)]  # u_nom, clipped to the box afterwards
    for side in range(4):
        rows += [(_LINE, k + side, k + side, _EQ, p, q) for p, q in _combinations(k, 2).T]
    rows += [(_EQ, a, b, _EQ, a, c) for a, b, c in _combinations(k, 3).T]
    return np.array(rows, np.int32).reshape(-1, 6)


def _rebuild(meta, codes4, A, b, eps, n, u_nom, u_min, u_max, k):
    """The point defined by ``meta`` = two rows (type, p, q), from live data (differentiable).

    ``codes4`` (4, N) holds the tail patterns of the cuts named at positions (p_a, q_a, p_b, q_b).
    """
    dtype = A.dtype
    g, h = _cuts_from_codes(codes4, A, b, eps, n)
    idx = meta[jnp.array([1, 2, 4, 5])]
    side = jnp.clip(idx - k, 0, 3)
    box_n = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype)[side]
    box_h = jnp.stack([-u_min[0], u_max[0], -u_min[1], u_max[1]])[side]
    is_cut = (idx < k)[:, None]
    normal = jnp.where(is_cut, g, box_n)
    offset = jnp.where(is_cut[:, 0], h, box_h)
    eye = jnp.eye(2, dtype=dtype)

    def row(kind, first, second, axis):
        n1, n2 = normal[first], normal[second]
        perp = jnp.stack([-n1[1], n1[0]])
        vec = jnp.select(
            [kind == _AXIS, kind == _LINE, kind == _PERP], [eye[axis], n1, perp], n1 - n2
        )
        rhs = jnp.select(
            [kind == _AXIS, kind == _LINE, kind == _PERP],
            [u_nom[axis], -offset[first], perp @ u_nom],
            offset[second] - offset[first],
        )
        return vec, rhs

    va, ra = row(meta[0], 0, 1, jnp.clip(meta[1], 0, 1))
    vb, rb = row(meta[3], 2, 3, jnp.clip(meta[4], 0, 1))
    p0, p1, _ = _intersect(va[0], va[1], ra, vb[0], vb[1], rb, jnp.array(True))
    return jnp.stack([p0, p1])


def _cuts_from_codes(codes: Array, A: Array, b: Array, eps: Array, n: Array):
    w = _weights_from_codes(codes, eps, A.dtype, n)
    return w @ A, w @ b


# --------------------------------------------------------------------------------------------
# The solver.


def _tolerances(A, b, u_min, u_max, rtol):
    """Feasibility tolerances in u (distance) and in CBC units, relative to the data's scale."""
    u_scale = 1.0 + jnp.max(jnp.abs(jnp.stack([u_min, u_max])))
    c_scale = 1.0 + jnp.max(jnp.abs(b)) + jnp.max(jnp.abs(A)) * u_scale
    return rtol * u_scale, jax.lax.stop_gradient(rtol * c_scale)


class _Problem(NamedTuple):
    A: Array
    b: Array
    u_nom: Array
    eps: Array
    n: Array
    u_min: Array
    u_max: Array
    warm: Array
    tol_u: Array
    tol_c: Array


def _add_cut(prob: _Problem, cuts: _Cuts, slot, u, options: SolverOptions, keep=True):
    """Write the cut tight at ``u`` into slot ``slot % K``; also return its value ``CVaR(u)``."""
    codes = _tail_codes(prob.A @ u + prob.b, prob.eps, options.var_steps, prob.n)[0]
    w = _weights_from_codes(codes, prob.eps, prob.A.dtype, prob.n)
    g, h = w @ prob.A, w @ prob.b
    i = slot % options.cuts
    new = _Cuts(
        cuts.codes.at[i].set(jnp.where(keep, codes, cuts.codes[i])),
        cuts.g.at[i].set(jnp.where(keep, g, cuts.g[i])),
        cuts.h.at[i].set(jnp.where(keep, h, cuts.h[i])),
        cuts.used.at[i].set(cuts.used[i] | keep),
    )
    return new, g @ u + h


def _involved_codes(cuts: _Cuts, meta: Array, k: int) -> Array:
    return cuts.codes[jnp.clip(meta[jnp.array([1, 2, 4, 5])], 0, k - 1)]


def _initial_state(prob: _Problem, options: SolverOptions, with_warm: bool) -> _LoopState:
    k, dtype = options.cuts, prob.A.dtype
    cuts = _Cuts(
        jnp.zeros((k, prob.A.shape[0]), jnp.int8),
        jnp.zeros((k, 2), dtype),
        jnp.zeros((k,), dtype),
        jnp.zeros((k,), bool),
    )
    # One initial cut: at the warm start if given (its cut is usually the active one), else at
    # u_nom (whose cut certifies it in one step when it is safe).
    starts = [prob.warm] if with_warm else [jnp.clip(prob.u_nom, prob.u_min, prob.u_max)]
    for slot, u0 in enumerate(starts):
        cuts, _ = _add_cut(prob, cuts, slot, u0, options)
    meta0 = jnp.asarray(_projection_table(k))[0]
    false = jnp.array(False)
    return _LoopState(
        cuts, jnp.array(len(starts)), jnp.array(0), false, false, starts[0], meta0,
        _involved_codes(cuts, meta0, k),
    )  # fmt: skip


def _project_phase(
    prob: _Problem, state: _LoopState, options: SolverOptions, limit: int | None = None
) -> _LoopState:
    """Cutting planes toward the projection, until certified, empty, or ``limit`` steps."""
    k = options.cuts
    table = jnp.asarray(_projection_table(k))
    limit = options.max_iters if limit is None else limit

    def running(st):
        return (st.it < limit) & ~st.done & ~st.empty

    def step(st):
        c = st.cuts
        u_k, found, best = _project(
            prob.u_nom, c.g, c.h, c.used, prob.u_min, prob.u_max, prob.tol_u
        )
        cuts, cvar_k = _add_cut(prob, c, st.slot, u_k, options, keep=found)
        return _LoopState(
            cuts, st.slot + found, st.it + 1, found & (cvar_k >= -prob.tol_c), ~found,
            jnp.where(found, u_k, st.u), jnp.where(found, table[best], st.meta),
            jnp.where(found, _involved_codes(c, table[best], k), st.codes4),
        )  # fmt: skip

    return jax.lax.while_loop(running, step, state)


def _maximize_phase(prob: _Problem, state: _LoopState, options: SolverOptions) -> _LoopState:
    """For an empty model (infeasible problem): cutting planes toward the CVaR's box maximiser."""
    k = options.cuts
    table = jnp.asarray(_maximize_table(k))

    def running(st):
        return (st.it < 2 * options.max_iters) & ~st.done & st.empty

    def step(st):
        c = st.cuts
        u_k, best = _maximize_model(
            prob.u_nom, c.g, c.h, c.used, prob.u_min, prob.u_max, prob.tol_c
        )
        model_k = _model_value(u_k, c.g, c.h, c.used)
        cuts, cvar_k = _add_cut(prob, c, st.slot, u_k, options)
        return _LoopState(
            cuts, st.slot + 1, st.it + 1, model_k - cvar_k <= prob.tol_c, st.empty, u_k,
            table[best], _involved_codes(c, table[best], k),
        )  # fmt: skip

    return jax.lax.while_loop(running, step, state)


def _search(prob: _Problem, options: SolverOptions, with_warm: bool) -> _LoopState:
    state = _project_phase(prob, _initial_state(prob, options, with_warm), options)
    return _maximize_phase(prob, state, options)


@functools.cache
def _searcher(options: SolverOptions, with_warm: bool):
    """The search for one problem, with a batching rule that compacts the infeasible ones.

    Under ``vmap`` a ``while_loop`` runs until every batch member is done, so one slow or
    infeasible instance would make the whole batch pay for its steps. The rule runs two
    projection steps on the whole batch, then the remaining projection steps and the
    least-violation phase only on the (gathered) instances that still need them, in chunks of
    ``ceil(B / 16)``. Results are identical to the plain vmap; only the cost changes.
    """

    @jax.custom_batching.custom_vmap
    def search(prob):
        return _search(prob, options, with_warm)

    @search.def_vmap
    def _batched(axis_size, in_batched, prob):
        (batched,) = in_batched
        prob = jax.tree.map(
            lambda x, bt: x if bt else jnp.broadcast_to(x, (axis_size, *jnp.shape(x))),
            prob, batched,
        )  # fmt: skip
        state = jax.vmap(lambda p: _initial_state(p, options, with_warm))(prob)
        head = min(2, options.max_iters)  # most instances are certified within two steps
        state = jax.vmap(lambda p, s: _project_phase(p, s, options, head))(prob, state)
        projecting = ~state.done & ~state.empty & (state.it < options.max_iters)
        state = _compacted(_project_phase, prob, state, projecting, options, axis_size)
        maximizing = state.empty & ~state.done
        state = _compacted(_maximize_phase, prob, state, maximizing, options, axis_size)
        return state, jax.tree.map(lambda _: True, state)

    return search


def _compacted(phase, prob, state, pending, options: SolverOptions, batch: int):
    """Run ``phase`` only on the batch members where ``pending``, gathered in chunks."""
    chunk = max(1, -(-batch // 16))

    def more(carry):
        return jnp.any(carry[1])

    def run_chunk(carry):
        state, pending = carry
        # Unused slots point past the end (index `batch`): gathers clamp them to a real member
        # (solved and thrown away), scatters drop them. A fill index inside the batch would
        # duplicate it, and a scatter with duplicate indices may keep either write: the member
        # could stay pending forever (seen: a hang with many infeasible steps).
        idx = jnp.nonzero(pending, size=chunk, fill_value=batch)[0]
        sub_prob = jax.tree.map(lambda x: x.at[idx].get(mode="clip"), prob)
        sub_state = jax.tree.map(lambda x: x.at[idx].get(mode="clip"), state)
        sub_state = jax.vmap(lambda p, s: phase(p, s, options))(sub_prob, sub_state)

        def put(full, sub):
            return full.at[idx].set(sub, mode="drop")

        state = jax.tree.map(put, state, sub_state)
        pending = pending.at[idx].set(False, mode="drop")
        return state, pending

    state, _ = jax.lax.while_loop(more, run_chunk, (state, pending))
    return state


def solve(
    A: Array,
    b: Array,
    u_nom: Array,
    eps: Array,
    u_min: Array,
    u_max: Array,
    warm_u: Array | None = None,
    sample_mask: Array | None = None,
    *,
    options: SolverOptions = DEFAULT_OPTIONS,
) -> QPSolution:
    """Solve the CVaR-CBF filter QP for one instance (see the module docstring).

    Args:
      A: (N, 2) barrier-condition gradients, ``CBC_n(u) = A[n] @ u + b[n]``.
      b: (N,) barrier-condition offsets.
      u_nom: (2,) nominal command.
      eps: risk level in (0, 1); traced (no shape depends on it).
      u_min, u_max: (2,) actuator box.
      warm_u: optional (2,) warm start (e.g. the previous control step's answer): the first
        cut is placed there instead of at ``u_nom``.
      sample_mask: optional (N,) bool; only the True rows are samples (N_eff of them), so
        instances of different sizes can share one compiled shape.
      options: static :class:`SolverOptions`.

    Returns:
      :class:`QPSolution`. Never NaN or inf for finite input. Batch with ``jax.vmap``.
    """
    dtype = jnp.result_type(A, b, u_nom)
    A, b, u_nom = (jnp.asarray(x, dtype) for x in (A, b, u_nom))
    u_min, u_max = jnp.asarray(u_min, dtype), jnp.asarray(u_max, dtype)
    eps = jnp.asarray(eps, dtype)
    rtol = options.rtol if options.rtol is not None else (1e-6 if dtype == jnp.float32 else 1e-9)
    if sample_mask is None:
        n = jnp.asarray(A.shape[0], dtype)
        tol_u, tol_c = _tolerances(A, b, u_min, u_max, rtol)
    else:
        sample_mask = jnp.asarray(sample_mask, bool)
        n = jnp.sum(sample_mask).astype(dtype)
        A = jnp.where(sample_mask[:, None], A, 0.0)
        b_real = jnp.where(sample_mask, b, 0.0)
        tol_u, tol_c = _tolerances(A, b_real, u_min, u_max, rtol)
        # Parked rows: 0 . u + (a value above every real row anywhere in the box).
        u_abs = jnp.max(jnp.abs(jnp.stack([u_min, u_max])))
        reach = jnp.abs(b_real) + jnp.sum(jnp.abs(A), axis=1) * u_abs
        b = jnp.where(sample_mask, b, _above(reach, sample_mask))

    # ---- the cutting-plane search, without gradients ----------------------------------
    stop = jax.lax.stop_gradient
    warm = jnp.clip(u_nom if warm_u is None else jnp.asarray(warm_u, dtype), u_min, u_max)
    prob = _Problem(*(stop(x) for x in (A, b, u_nom, eps, n, u_min, u_max, warm, tol_u, tol_c)))
    state = _searcher(options, warm_u is not None)(prob)

    # ---- the answer, rebuilt from its active constraints with gradients -----------------
    u = _rebuild(state.meta, state.codes4, A, b, eps, n, u_nom, u_min, u_max, options.cuts)
    u = jnp.where(jnp.all(jnp.isfinite(u)), u, state.u)  # guard: degenerate rebuild
    u = u + jax.lax.stop_gradient(jnp.clip(u, u_min, u_max) - u)  # in the box, to rounding
    # The newest cut was taken at state.u (= u up to rounding): its tail pattern gives the CVaR.
    cuts = state.cuts
    last = cuts.codes[(state.slot - 1) % options.cuts]
    c = A @ u + b
    value = _weights_from_codes(last, eps, dtype, n) @ c
    on_boundary = last == _BOUNDARY
    gamma = jnp.sum(jnp.where(on_boundary, c, 0.0)) / jnp.maximum(jnp.sum(on_boundary), 1)
    model_gap = _model_value(jax.lax.stop_gradient(u), cuts.g, cuts.h, cuts.used) - value
    feasible = ~state.empty & (value >= -tol_c)
    residual = jnp.where(
        state.empty, jnp.maximum(jax.lax.stop_gradient(model_gap), 0.0), jnp.maximum(-value, 0.0)
    )
    return QPSolution(u, gamma, value, feasible, state.done, state.it.astype(jnp.int32), residual)


def solve_halfspace(a: Array, b: Array, u_nom: Array, u_min: Array, u_max: Array) -> QPSolution:
    """The one-row CBF-QP ``min 1/2||u - u_nom||^2 s.t. a . u + b >= 0, box`` in closed form.

    Same result type as :func:`solve` (CVaR of one sample is the sample itself, for any eps);
    infeasible rows give the box point maximising ``a . u + b`` nearest ``u_nom``.
    """
    options = SolverOptions(max_iters=2, cuts=2, var_steps=1)
    return solve(a[None, :], jnp.reshape(b, (1,)), u_nom, 0.5, u_min, u_max, options=options)


def validate(A, b, u_nom, eps, u_min, u_max) -> None:
    """Check one problem's inputs at the edge (outside jit); raise ``ValueError`` on bad input.

    The vehicle path's checks (shapes, finiteness, eps in (0, 1), ordered box), plus m = 2.
    """
    A = check_inputs(A, b, u_nom, eps, u_min, u_max)[0]
    if A.shape[1] != 2:
        raise ValueError(f"this solver is for u in R^2 (acceleration, steering); A is {A.shape}")
