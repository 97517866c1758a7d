"""The CVaR control-barrier-function filter: an exact outer-approximation projection solver in JAX.

Problem (u in R^2; K constraints, one per obstacle, each over its own N barrier-condition samples
``CBC_kn(u) = A[k, n] @ u + b[k, n]``; risk level eps)::

    min_{u, gamma}  1/2 ||u - u_nom||^2
    s.t.            gamma_k - 1/(N eps) sum_n [gamma_k - (A_k u + b_k)_n]^+ >= 0   (k = 1..K),
                    u_min <= u <= u_max.

``max_gamma`` of a constraint's left side is ``CVaR_eps(A_k u + b_k)``, the mean of the worst
(smallest) eps-fraction of its samples with a fractional weight on the boundary sample
(Rockafellar-Uryasev). It equals ``min_w w . (A_k u + b_k)`` over the capped simplex
``{0 <= w_n <= 1/(N eps), sum w = 1}``, so each constraint's feasible set is the intersection of
the halfspaces ``(A_k^T w) . u + b_k . w >= 0``, one per w, and the filter's feasible set (all K
of them and the box) is a convex polygon in the plane. ``A`` (N, 2), ``b`` (N,) is the one-obstacle
call (K = 1; the same operations and the same bits as before K constraints existed). A constraint
can be switched off with ``active`` (K,) (an obstacle no sensor sees: it contributes nothing),
traced, so visibility changes never recompile.

Method (Kelley's outer approximation, exact in 2-D). Each step

1. evaluates the exact tail weights ``w_k`` of every constraint at the current point (the VaR by
   bisection on the sample count, then snapped to a sample: no sort, no shape depends on eps);
2. adds the cut ``(A_k^T w_k) . u + b_k . w_k >= 0`` of **every violated constraint** to one
   shared cut memory: each is a valid outer halfspace of the feasible set, tight at ``u_k``;
3. projects ``u_nom`` exactly onto the box intersected with all cuts so far. In the plane the
   projection is ``u_nom`` itself, its projection onto one constraint line, or a vertex of two
   lines; all candidates are enumerated in closed form and the nearest feasible one is kept.

A projection that satisfies all K true CVaR constraints is optimal (it is the projection onto a
superset that lies in the set): that is the convergence certificate. If the box and the cuts leave
nothing, the problem is certainly infeasible, and the solver returns the **least-violation**
answer: the box point that maximises the smallest CVaR, ``max_{u in box} min_k CVaR_k(u)``
(nearest ``u_nom`` among ties), flagged ``feasible=False``. It maximises the cut model
``min_c (g_c . u + h_c)`` over all cuts of all constraints, an upper bound of ``min_k CVaR_k``
(the LP optimum is a box corner, a point on a box edge where two cuts are equal, or a point where
three cuts are equal: enumerated), adding the cut of every constraint that lies below the model
at the maximiser, until the model's value there equals the smallest true CVaR (the certificate).
With K = 1 that is the box point of largest CVaR.

The cut memory holds ``cuts`` cuts for one constraint and ``cuts + K - 1`` for K constraints
(:func:`cut_memory`); once full, the oldest cuts are overwritten, with K > 1 never those that define
the current point (any cut set is a valid outer model, so the certificates stay exact).

Gradients: the loop runs without gradients; the answer is then recomputed once from the final cut
set, whose cuts are rebuilt from their stored tail patterns (and the constraint each came from) as
differentiable functions of ``A, b, eps``. Autodiff through that last closed-form step is the
derivative of the active-set KKT solution (implicit differentiation at the solution), exact
wherever the active set is stable.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wbjax.rt.cvar_qp import check_active, check_inputs

Array = jax.Array

# Tail-pattern codes stored per cut: 2 = strictly in the tail (weight 1/(N eps)),
# 1 = on the VaR boundary (shares the remaining mass), 0 = outside the tail.
_TAIL, _BOUNDARY = 2, 1


class SolverOptions(NamedTuple):
    """Static solver settings (they set loop counts and shapes: changing them recompiles).

    Attributes:
      max_iters: budget of projection steps, and again of least-violation steps.
      cuts: size of the cut memory for one constraint; with K constraints the memory holds
        ``cuts + K - 1`` (:func:`cut_memory`). Once full, the oldest cut is overwritten (any
        cut set is a valid outer model, so the certificates stay exact).
      var_steps: bisection steps for the VaR threshold of each sample set.
      rtol: relative feasibility tolerance; ``None`` picks 1e-6 for float32, 1e-9 for float64.
    """

    max_iters: int = 10
    cuts: int = 6
    var_steps: int = 30
    rtol: float | None = None


DEFAULT_OPTIONS = SolverOptions()


def cut_memory(options: SolverOptions, n_constraints: int) -> int:
    """Cuts held for ``n_constraints`` constraints: ``options.cuts`` for one, ``options.cuts +
    K - 1`` for K > 1.

    A step adds up to K cuts (one per violated constraint); with K > 1 they go to the unused or
    oldest slots but never to those of the (at most four) cuts that define the current point
    (:func:`cut_slots`), so ``cuts + K - 1 >= K + 4`` slots always have room, and the model that
    produced the current point survives the step (each projection is then no nearer u_nom than
    the last). The enumerations cost O(memory^3) (projection) and O(memory^4) (least violation,
    infeasible problems only) small closed-form operations, against O(K N var_steps) for the
    tail weights.
    """
    return options.cuts if n_constraints == 1 else options.cuts + n_constraints - 1


_NEVER = 2**30


def cut_slots(keep: Array, slot: Array, stamp: Array, used: Array, protect: Array, memory: int):
    """Slots for the cuts where ``keep`` (K,) (``memory``, out of range, for the others), and the
    slots' new write stamps.

    K = 1: the next slot of the cyclic memory (the one-constraint rule). K > 1: the unused slots
    first, then the oldest, never one of ``protect`` (indices of the cuts defining the current
    point; indices >= memory are ignored).
    """
    rank = jnp.cumsum(keep) - 1
    if keep.shape[0] == 1:
        idx = jnp.where(keep, (slot + rank) % memory, memory)
    else:
        held = jnp.zeros((memory,), bool).at[protect].set(True, mode="drop")
        score = jnp.where(held, _NEVER, jnp.where(used, stamp, -_NEVER))
        order = jnp.argsort(score)  # oldest first
        idx = jnp.where(keep, order[jnp.clip(rank, 0, memory - 1)], memory)
    return idx, stamp.at[idx].set((slot + rank).astype(stamp.dtype), mode="drop")


class QPSolution(NamedTuple):
    """Result of :func:`solve` (all fields arrays; batch with ``vmap``).

    Attributes:
      u: (2,) the filtered command.
      gamma: VaR_eps of the binding constraint's samples at ``u`` (its boundary sample's value).
      cvar: the smallest CVaR_eps over the active constraints at ``u`` (>= 0 when feasible; with
        K = 1 the constraint's CVaR). ``+inf`` when no constraint is active (an empty minimum;
        then ``u`` is ``u_nom`` clipped to the box, and ``gamma`` is ``+inf`` too).
      feasible: some box point satisfies every active constraint and ``u`` does.
      converged: the optimality certificate holds (feasible: every active ``cvar_k >= -tol``;
        infeasible: the cut model's value at ``u`` equals the smallest true CVaR within tol).
      iters: cutting-plane steps used until the certificate first held (``max_iters`` if never).
      residual: constraint violation ``max(0, -cvar)`` when a feasible point was found, otherwise
        the least-violation optimality gap (model value minus smallest true CVaR at ``u``).
    """

    u: Array
    gamma: Array
    cvar: Array
    feasible: Array
    converged: Array
    iters: Array
    residual: Array


class _Cuts(NamedTuple):
    codes: Array  # (C, N) int8 tail pattern of each cut (to rebuild it with gradients)
    owner: Array  # (C,) int32 the constraint each cut belongs to
    g: Array  # (C, 2) cut normals A_k^T w
    h: Array  # (C,) cut offsets b_k . w
    used: Array  # (C,) bool
    stamp: Array  # (C,) int32 when each slot was written


class _LoopState(NamedTuple):
    cuts: _Cuts
    slot: Array  # next cut slot (cyclic)
    it: Array  # model solves so far
    done: Array  # certificate holds
    empty: Array  # box ∩ cuts is empty: the problem is infeasible
    u: Array  # current model answer
    meta: Array  # (6,) its two defining rows
    codes4: Array  # (4, N) tail patterns of the cuts those rows name
    owner4: Array  # (4,) their constraints
    codes_u: Array  # (K, N) every constraint's tail pattern at u


class _Eval(NamedTuple):
    """Every constraint at one point: tail patterns (K, N), cuts (K, 2), (K,), CVaRs (K,)."""

    codes: Array
    g: Array
    h: Array
    value: Array


def _per_constraint(f, *args):
    """``f`` (written for one constraint) over the leading K axis of ``args``.

    K = 1 calls ``f`` on the single constraint and restores the axis, so the one-obstacle solve
    runs exactly the operations it ran before K constraints existed (the same bits); K > 1 vmaps.
    """
    if args[0].shape[0] == 1:
        return jax.tree.map(lambda x: x[None], f(*(x[0] for x in args)))
    return jax.vmap(f)(*args)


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


def _rebuild(meta, codes4, owner4, A, b, eps, n, u_nom, u_min, u_max, k):
    """The point defined by ``meta`` = two rows (type, p, q), from live data (differentiable).

    ``codes4`` (4, N) holds the tail patterns of the cuts named at positions (p_a, q_a, p_b, q_b),
    ``owner4`` (4,) their constraints.
    """
    dtype = A.dtype
    g, h = _cuts_from_codes(codes4, owner4, A, b, eps, n)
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


def _cuts_from_codes(codes: Array, owner: Array, A: Array, b: Array, eps: Array, n: Array):
    """Cut normals and offsets of tail patterns ``codes`` (R, N) of constraints ``owner`` (R,)."""
    if A.shape[0] == 1:  # one constraint: the one-constraint operations (same bits)
        w = _weights_from_codes(codes, eps, A.dtype, n[0])
        return w @ A[0], w @ b[0]
    w = _weights_from_codes(codes, eps, A.dtype, n[owner][:, None])
    return jnp.einsum("rn,rnm->rm", w, A[owner]), jnp.sum(w * b[owner], axis=-1)


# --------------------------------------------------------------------------------------------
# The solver.


def _tolerances(A, b, u_min, u_max, rtol):
    """Feasibility tolerances in u (distance) and in CBC units, relative to the data's scale."""
    u_scale = 1.0 + jnp.max(jnp.abs(jnp.stack([u_min, u_max])))
    c_scale = 1.0 + jnp.max(jnp.abs(b)) + jnp.max(jnp.abs(A)) * u_scale
    return rtol * u_scale, jax.lax.stop_gradient(rtol * c_scale)


class _Problem(NamedTuple):
    A: Array  # (K, N, 2)
    b: Array  # (K, N)
    u_nom: Array
    eps: Array
    n: Array  # (K,) real samples per constraint
    u_min: Array
    u_max: Array
    warm: Array
    tol_u: Array
    tol_c: Array
    active: Array  # (K,) bool


def _evaluate_one(A, b, n, u, eps, steps: int):
    """One constraint at ``u``: its tail pattern, the cut tight there and its CVaR."""
    codes = _tail_codes(A @ u + b, eps, steps, n)[0]
    w = _weights_from_codes(codes, eps, A.dtype, n)
    g, h = w @ A, w @ b
    return codes, g, h, g @ u + h


def _evaluate(prob: _Problem, u: Array, options: SolverOptions) -> _Eval:
    def one(A, b, n):
        return _evaluate_one(A, b, n, u, prob.eps, options.var_steps)

    return _Eval(*_per_constraint(one, prob.A, prob.b, prob.n))


def _add_cuts(cuts: _Cuts, slot, ev: _Eval, keep: Array, memory: int, protect: Array):
    """Write the cuts where ``keep`` (K,) into free slots (:func:`cut_slots`); next slot count."""
    idx, stamp = cut_slots(keep, slot, cuts.stamp, cuts.used, protect, memory)
    owner = jnp.arange(keep.shape[0], dtype=jnp.int32)

    def put(full, new):
        return full.at[idx].set(new, mode="drop")

    new = _Cuts(
        put(cuts.codes, ev.codes), put(cuts.owner, owner), put(cuts.g, ev.g),
        put(cuts.h, ev.h), put(cuts.used, jnp.ones_like(keep)), stamp,
    )  # fmt: skip
    return new, slot + jnp.sum(keep)


def _defining(meta: Array) -> Array:
    """The cut indices a candidate row names (box sides and axes included: harmless)."""
    return meta[jnp.array([1, 2, 4, 5])]


def _cut_rule(ok: Array, active: Array, gate: Array = True) -> tuple[Array, Array]:
    """(every active constraint holds, which cuts to keep): the violated ones, or all when none
    is (with K = 1: always the one cut, as the one-constraint solver does)."""
    all_ok = jnp.all(ok)
    return all_ok, gate & active & (~ok | all_ok)


def _involved(cuts: _Cuts, meta: Array, memory: int) -> tuple[Array, Array]:
    idx = jnp.clip(meta[jnp.array([1, 2, 4, 5])], 0, memory - 1)
    return cuts.codes[idx], cuts.owner[idx]


def _initial_state(prob: _Problem, options: SolverOptions, with_warm: bool) -> _LoopState:
    n_con, n_rows = prob.A.shape[0], prob.A.shape[1]
    memory, dtype = cut_memory(options, n_con), prob.A.dtype
    cuts = _Cuts(
        jnp.zeros((memory, n_rows), jnp.int8),
        jnp.zeros((memory,), jnp.int32),
        jnp.zeros((memory, 2), dtype),
        jnp.zeros((memory,), dtype),
        jnp.zeros((memory,), bool),
        jnp.zeros((memory,), jnp.int32),
    )
    # The first cuts: at the warm start if given (its cut is usually the active one), else at
    # u_nom (whose cut certifies it in one step when it is safe).
    u0 = prob.warm if with_warm else jnp.clip(prob.u_nom, prob.u_min, prob.u_max)
    ev = _evaluate(prob, u0, options)
    _, keep = _cut_rule(~prob.active | (ev.value >= -prob.tol_c), prob.active)
    cuts, slot = _add_cuts(cuts, jnp.array(0), ev, keep, memory, jnp.full((4,), memory))
    meta0 = jnp.asarray(_projection_table(memory))[0]
    false = jnp.array(False)
    codes4, owner4 = _involved(cuts, meta0, memory)
    return _LoopState(
        cuts, slot, jnp.array(0), false, false, u0, meta0, codes4, owner4, ev.codes
    )  # fmt: skip


def _project_phase(
    prob: _Problem, state: _LoopState, options: SolverOptions, limit: int | None = None
) -> _LoopState:
    """Cutting planes toward the projection, until certified, empty, or ``limit`` steps."""
    memory = cut_memory(options, prob.A.shape[0])
    table = jnp.asarray(_projection_table(memory))
    limit = options.max_iters if limit is None else limit

    def running(st):
        return (st.it < limit) & ~st.done & ~st.empty

    def step(st):
        c = st.cuts
        u_k, found, best = _project(
            prob.u_nom, c.g, c.h, c.used, prob.u_min, prob.u_max, prob.tol_u
        )
        ev = _evaluate(prob, u_k, options)
        all_ok, keep = _cut_rule(~prob.active | (ev.value >= -prob.tol_c), prob.active, found)
        cuts, slot = _add_cuts(c, st.slot, ev, keep, memory, _defining(table[best]))
        codes4, owner4 = _involved(c, table[best], memory)
        return _LoopState(
            cuts, slot, st.it + 1, found & all_ok, ~found,
            jnp.where(found, u_k, st.u), jnp.where(found, table[best], st.meta),
            jnp.where(found, codes4, st.codes4), jnp.where(found, owner4, st.owner4),
            jnp.where(found, ev.codes, st.codes_u),
        )  # fmt: skip

    return jax.lax.while_loop(running, step, state)


def _maximize_phase(prob: _Problem, state: _LoopState, options: SolverOptions) -> _LoopState:
    """For an empty model (infeasible problem): cutting planes toward the box maximiser of the
    smallest CVaR."""
    memory = cut_memory(options, prob.A.shape[0])
    table = jnp.asarray(_maximize_table(memory))

    def running(st):
        return (st.it < 2 * options.max_iters) & ~st.done & st.empty

    def step(st):
        c = st.cuts
        u_k, best = _maximize_model(
            prob.u_nom, c.g, c.h, c.used, prob.u_min, prob.u_max, prob.tol_c
        )
        model_k = _model_value(u_k, c.g, c.h, c.used)
        ev = _evaluate(prob, u_k, options)
        all_ok, keep = _cut_rule(~prob.active | (model_k - ev.value <= prob.tol_c), prob.active)
        cuts, slot = _add_cuts(c, st.slot, ev, keep, memory, _defining(table[best]))
        codes4, owner4 = _involved(c, table[best], memory)
        return _LoopState(
            cuts, slot, st.it + 1, all_ok, st.empty, u_k, table[best], codes4, owner4, ev.codes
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
    return _on_pending(lambda p, s: phase(p, s, options), pending, (prob, state), state, batch)


def _on_pending(f, pending: Array, args, out, batch: int):
    """``out`` (a pytree of (B, ...) arrays) with ``f(*member_args)`` written into the members
    where ``pending`` (B,), computed for those members only.

    The pending members are gathered ``ceil(B / 16)`` at a time (a ``while_loop`` over chunks,
    none when nothing is pending), ``f`` is vmapped over each chunk and its results scattered
    back; every leaf of ``args`` has the batch axis first. Each member's result is what ``f``
    gives it alone, so ``out`` where pending equals ``vmap(f)(*args)`` there; only the cost
    changes (the number of pending members, not the batch).
    """
    chunk = max(1, -(-batch // 16))

    def more(carry):
        return jnp.any(carry[1])

    def run_chunk(carry):
        out, pending = carry
        # Unused slots point past the end (index `batch`): gathers clamp them to a real member
        # (solved and thrown away), scatters drop them. A fill index inside the batch would
        # duplicate it, and a scatter with duplicate indices may keep either write: the member
        # could stay pending forever (seen: a hang with many infeasible steps).
        idx = jnp.nonzero(pending, size=chunk, fill_value=batch)[0]
        sub = jax.tree.map(lambda x: x.at[idx].get(mode="clip"), args)
        new = jax.vmap(f)(*sub)

        def put(full, part):
            return full.at[idx].set(part, mode="drop")

        out = jax.tree.map(put, out, new)
        pending = pending.at[idx].set(False, mode="drop")
        return out, pending

    out, _ = jax.lax.while_loop(more, run_chunk, (out, pending))
    return out


def _final_one(A, b, n, last, u, eps):
    """One constraint's CVaR and VaR at ``u`` from its tail pattern there (differentiable)."""
    c = A @ u + b
    value = _weights_from_codes(last, eps, A.dtype, n) @ c
    on_boundary = last == _BOUNDARY
    gamma = jnp.sum(jnp.where(on_boundary, c, 0.0)) / jnp.maximum(jnp.sum(on_boundary), 1)
    return value, gamma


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
    active: Array | None = None,
    options: SolverOptions = DEFAULT_OPTIONS,
) -> QPSolution:
    """Solve the CVaR-CBF filter QP for one instance (see the module docstring).

    Args:
      A: (N, 2) barrier-condition gradients, ``CBC_n(u) = A[n] @ u + b[n]`` (one constraint), or
        (K, N, 2): one CVaR constraint per leading index (one per obstacle).
      b: (N,) or (K, N) barrier-condition offsets.
      u_nom: (2,) nominal command.
      eps: risk level in (0, 1); traced (no shape depends on it).
      u_min, u_max: (2,) actuator box.
      warm_u: optional (2,) warm start (e.g. the previous control step's answer): the first
        cuts are placed there instead of at ``u_nom``.
      sample_mask: optional (N,) or (K, N) bool; only the True rows are samples (N_eff of them,
        per constraint), so instances of different sizes can share one compiled shape.
      active: optional (K,) bool; only the True constraints count (an obstacle that is not
        visible contributes none). Traced: changing it never recompiles. All by default.
      options: static :class:`SolverOptions`.

    Returns:
      :class:`QPSolution`. Never NaN for finite input (and never inf unless no constraint is
      active: see ``QPSolution.cvar``). Batch with ``jax.vmap``.
    """
    dtype = jnp.result_type(A, b, u_nom)
    A, b, u_nom = (jnp.asarray(x, dtype) for x in (A, b, u_nom))
    u_min, u_max = jnp.asarray(u_min, dtype), jnp.asarray(u_max, dtype)
    eps = jnp.asarray(eps, dtype)
    if A.ndim == 2:  # one constraint
        A, b = A[None], b[None]
    n_con, n_rows = A.shape[0], A.shape[1]
    if A.shape != (n_con, n_rows, 2) or b.shape != (n_con, n_rows):
        raise ValueError(f"A must be (N, 2) or (K, N, 2) with b (N,) or (K, N); got {A.shape}, "
                         f"{b.shape}")  # fmt: skip
    all_active = active is None
    active = jnp.ones((n_con,), bool) if all_active else jnp.asarray(active, bool)
    rtol = options.rtol if options.rtol is not None else (1e-6 if dtype == jnp.float32 else 1e-9)
    if sample_mask is None:
        n = jnp.full((n_con,), n_rows, dtype)
        b_real = b
    else:
        sample_mask = jnp.broadcast_to(jnp.asarray(sample_mask, bool), (n_con, n_rows))
        n = jnp.sum(sample_mask, axis=-1).astype(dtype)
        A = jnp.where(sample_mask[..., None], A, 0.0)
        b_real = jnp.where(sample_mask, b, 0.0)
        # Parked rows: 0 . u + (a value above every real row of their constraint in the box).
        u_abs = jnp.max(jnp.abs(jnp.stack([u_min, u_max])))
        reach = jnp.abs(b_real) + jnp.sum(jnp.abs(A), axis=-1) * u_abs
        top = jnp.max(jnp.where(sample_mask, jnp.abs(reach), 0.0), axis=-1, keepdims=True)
        b = jnp.where(sample_mask, b, jax.lax.stop_gradient(2.0 * top + 1.0))
    if all_active:
        tol_u, tol_c = _tolerances(A, b_real, u_min, u_max, rtol)
    else:  # the scale of the active constraints only (an inactive one's data is ignored)
        tol_u, tol_c = _tolerances(
            jnp.where(active[:, None, None], A, 0.0), jnp.where(active[:, None], b_real, 0.0),
            u_min, u_max, rtol,
        )  # fmt: skip

    # ---- the cutting-plane search, without gradients ----------------------------------
    stop = jax.lax.stop_gradient
    warm = jnp.clip(u_nom if warm_u is None else jnp.asarray(warm_u, dtype), u_min, u_max)
    prob = _Problem(
        *(stop(x) for x in (A, b, u_nom, eps, n, u_min, u_max, warm, tol_u, tol_c)), active
    )
    state = _searcher(options, warm_u is not None)(prob)

    # ---- the answer, rebuilt from its active constraints with gradients -----------------
    memory = cut_memory(options, n_con)
    u = _rebuild(state.meta, state.codes4, state.owner4, A, b, eps, n, u_nom, u_min, u_max, memory)
    u = jnp.where(jnp.all(jnp.isfinite(u)), u, state.u)  # guard: degenerate rebuild
    u = u + jax.lax.stop_gradient(jnp.clip(u, u_min, u_max) - u)  # in the box, to rounding
    # The newest cuts were taken at state.u (= u up to rounding): their tail patterns give the
    # CVaRs; the smallest over the active constraints is the answer's.
    values, gammas = _per_constraint(
        lambda A_k, b_k, n_k, last: _final_one(A_k, b_k, n_k, last, u, eps),
        A, b, n, state.codes_u,
    )  # fmt: skip
    values = jnp.where(active, values, jnp.inf)
    binding = jnp.argmin(values)
    value, gamma = values[binding], jnp.where(active[binding], gammas[binding], jnp.inf)
    cuts = state.cuts
    model_gap = _model_value(jax.lax.stop_gradient(u), cuts.g, cuts.h, cuts.used) - value
    feasible = ~state.empty & (value >= -tol_c)
    residual = jnp.where(
        state.empty, jnp.maximum(jax.lax.stop_gradient(model_gap), 0.0), jnp.maximum(-value, 0.0)
    )
    return QPSolution(u, gamma, value, feasible, state.done, state.it.astype(jnp.int32), residual)


def cvars(
    A: Array, b: Array, u: Array, eps: Array, sample_mask: Array | None = None,
    active: Array | None = None,
) -> Array:  # fmt: skip
    """``CVaR_eps(A_k u + b_k)`` of each constraint (K,) at a point ``u`` (``+inf`` where not
    ``active``); A (K, N, 2), b (K, N), ``sample_mask`` (K, N) as in :func:`solve`."""
    A, b = jnp.asarray(A), jnp.asarray(b)
    masks = jnp.ones(b.shape, bool) if sample_mask is None else jnp.asarray(sample_mask, bool)
    masks = jnp.broadcast_to(masks, b.shape)
    values = jax.vmap(lambda A_k, b_k, m_k: cvar(A_k @ u + b_k, eps, mask=m_k)[0])(A, b, masks)
    return values if active is None else jnp.where(jnp.asarray(active, bool), values, jnp.inf)


def solve_halfspace(a: Array, b: Array, u_nom: Array, u_min: Array, u_max: Array) -> QPSolution:
    """The one-row CBF-QP ``min 1/2||u - u_nom||^2 s.t. a . u + b >= 0, box`` in closed form.

    Same result type as :func:`solve` (CVaR of one sample is the sample itself, for any eps);
    infeasible rows give the box point maximising ``a . u + b`` nearest ``u_nom``.
    """
    options = SolverOptions(max_iters=2, cuts=2, var_steps=1)
    return solve(a[None, :], jnp.reshape(b, (1,)), u_nom, 0.5, u_min, u_max, options=options)


def validate(A, b, u_nom, eps, u_min, u_max, active=None) -> None:
    """Check one problem's inputs at the edge (outside jit); raise ``ValueError`` on bad input.

    The vehicle path's checks (shapes (N, 2) / (N,) or (K, N, 2) / (K, N), finiteness, eps in
    (0, 1), ordered box, ``active`` a (K,) bool array), plus m = 2.
    """
    A = check_inputs(A, b, u_nom, eps, u_min, u_max)[0]
    if A.shape[-1] != 2:
        raise ValueError(f"this solver is for u in R^2 (acceleration, steering); A is {A.shape}")
    if active is not None:
        if A.ndim != 3:
            raise ValueError("active needs A of shape (K, N, 2)")
        check_active(active, A.shape[0])
