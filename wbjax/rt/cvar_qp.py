"""The CVaR control-barrier-function filter for the vehicle path (numpy, OSQP; no JAX).

The problem, for u in R^m (m = 2 here: acceleration m/s^2, steering rad) and N barrier samples
``CBC_n(u) = A[n] @ u + b[n]``::

    min_{u, gamma}  1/2 ||u - u_nom||^2
    s.t.  gamma - 1/(N eps) sum_n [gamma - (A u + b)_n]^+ >= 0,   u_min <= u <= u_max.

Maximising the left side over gamma gives ``CVaR_eps(A u + b)``, the mean of the worst eps-fraction
of the samples (Rockafellar-Uryasev): with the samples sorted ascending and k = floor(N eps), the k
smallest carry weight 1/(N eps) and the next one the rest, 1 - k/(N eps). Equivalently
``CVaR(c) = min_{w in W} w . c`` over the capped simplex ``W = {0 <= w <= 1/(N eps), sum w = 1}``,
so the constraint ``CVaR(A u + b) >= 0`` is concave and piecewise linear in u, and the filter is the
Euclidean projection of u_nom onto ``C = {u in box : CVaR(A u + b) >= 0}``. When C is empty the
filter returns a box point of largest CVaR (least violation), nearest u_nom among ties, with
``feasible=False``.

Two solvers, the same answers:

* ``CvarCuts`` / ``solve_cuts``: exact outer approximation (Kelley cutting planes), pure numpy, 2-D.
  Every tail weight vector w in W gives a valid cut ``(A^T w) . u + b . w >= 0`` of C. Project
  u_nom exactly onto the box and the cuts so far (closed form in 2-D: u_nom, a foot on one line, or
  a vertex of two lines); if the true CVaR there is >= -tol the projection lies in C, and being the
  projection onto a superset of C it is the projection onto C: stop. Otherwise add the cut of the
  exact tail weights at that point, which cuts it off. The CVaR has finitely many pieces, so this
  ends. If box and cuts have no common point, C is empty: maximise the cut model
  ``min_k (g_k . u + c_k)`` over the box (an LP whose optimum is a box corner, a point on a side
  where two cuts are equal, or a point where three are equal) and add cuts at the maximiser until
  the model's maximum equals the true CVaR there (to tol).
* ``CvarQP``: OSQP on the epigraph QP with one slack per sample, set up once per N (fixed sparsity,
  values updated), warm-started. The cross-check and fallback; see its docstring for the
  infeasibility scheme and the settings.

``solve(A, b, u_nom, eps, u_min, u_max)`` is the contract entry point (``wbjax.rt.cvar_qp.solve``):
it validates the inputs, runs the cutting-plane solver and falls back to OSQP if that one stops
without a certificate.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

__all__ = [
    "QPSolution",
    "CvarCuts",
    "CvarQP",
    "cvar",
    "check_inputs",
    "solve",
    "solve_cuts",
]


class QPSolution(NamedTuple):
    """Result of one filter solve.

    Attributes:
      u: (m,) the filtered input, inside the box.
      gamma: the CVaR's auxiliary variable at ``u`` (the eps-quantile, VaR, of the samples).
      cvar: ``CVaR_eps(A u + b)`` recomputed exactly at ``u`` (partition, not the solver's value).
      feasible: ``cvar >= -tol``; False when the constraint cannot be met in the box (then ``u``
        maximises the CVaR over the box).
      converged: the solver stopped on its optimality certificate (not on an iteration cap).
      iters: exact CVaR evaluations for the cutting planes, ADMM iterations for ``CvarQP``.
      residual: ``max(0, -cvar)``, the constraint violation at ``u``.
      status: a short word: ``"optimal"``, ``"infeasible"`` (least-violation point returned),
        ``"max_iter"``, or OSQP's status text for ``CvarQP``.
    """

    u: np.ndarray
    gamma: float
    cvar: float
    feasible: bool
    converged: bool
    iters: int
    residual: float
    status: str


# ------------------------------------------------------------------------------------------
# Exact CVaR
# ------------------------------------------------------------------------------------------


def _tail(c: np.ndarray, ne: float) -> tuple[np.ndarray, int, int]:
    """Indices of the k = floor(N eps) smallest samples, the boundary sample j, and k."""
    n = c.shape[0]
    k = min(int(ne), n - 1)
    if k == 0:
        return c[:0].astype(np.intp), int(np.argmin(c)), 0
    idx = np.argpartition(c, k)
    return idx[:k], int(idx[k]), k


def cvar(c: np.ndarray, eps: float) -> float:
    """Lower-tail ``CVaR_eps`` of samples ``c`` (N,), exactly.

    ``(sum_{i<k} c_(i) + (N eps - k) c_(k)) / (N eps)`` with ``c_(i)`` the ascending order
    statistics (0-based) and k = floor(N eps); the minimum when N eps < 1. O(N) by
    ``np.argpartition``.
    """
    c = np.asarray(c, dtype=float)
    ne = c.shape[0] * float(eps)
    tail, j, k = _tail(c, ne)
    return float((c[tail].sum() + (ne - k) * c[j]) / ne)


def _cut(A: np.ndarray, AB: np.ndarray, b: np.ndarray, ne: float, u: np.ndarray):
    """At u: ``(cvar, var, gc, c)`` with the exact tail weights w at u.

    ``gc = w @ [A | b]`` holds the cut ``g = A^T w`` (first m entries) and ``c0 = b . w`` (last):
    ``g . v + c0 >= CVaR(A v + b)`` for every v (w is feasible in the min over W), with equality
    at v = u. ``c = A u + b`` is returned too.
    """
    c = A @ u + b
    tail, j, k = _tail(c, ne)
    frac = ne - k
    gc = (AB[tail].sum(axis=0) + frac * AB[j]) / ne
    return float((c[tail].sum() + frac * c[j]) / ne), float(c[j]), gc, c


# ------------------------------------------------------------------------------------------
# Input checks (at the edge)
# ------------------------------------------------------------------------------------------


def check_inputs(A, b, u_nom, eps, u_min, u_max):
    """Validate and convert the filter's inputs; raise ``ValueError`` with a clear message.

    Returns float64 arrays ``(A (N, m), b (N,), u_nom (m,), eps, u_min (m,), u_max (m,))``.
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    u_nom = np.asarray(u_nom, dtype=float)
    u_min = np.asarray(u_min, dtype=float)
    u_max = np.asarray(u_max, dtype=float)
    if A.ndim != 2 or A.shape[0] < 1 or A.shape[1] < 1:
        raise ValueError(f"A must have shape (N, m) with N >= 1, m >= 1; got {A.shape}")
    n, m = A.shape
    if b.shape != (n,):
        raise ValueError(f"b must have shape (N,) = ({n},) to match A {A.shape}; got {b.shape}")
    for name, v in (("u_nom", u_nom), ("u_min", u_min), ("u_max", u_max)):
        if v.shape != (m,):
            raise ValueError(
                f"{name} must have shape (m,) = ({m},) to match A {A.shape}; got {v.shape}"
            )
    try:
        eps = float(eps)
    except (TypeError, ValueError):
        raise ValueError(f"eps must be a number in (0, 1); got {eps!r}") from None
    if not 0.0 < eps < 1.0:
        raise ValueError(f"eps must lie in the open interval (0, 1); got {eps}")
    if not math.isfinite(A.sum() + b.sum() + u_nom.sum() + u_min.sum() + u_max.sum()):
        for name, v in (("A", A), ("b", b), ("u_nom", u_nom), ("u_min", u_min), ("u_max", u_max)):
            if not np.all(np.isfinite(v)):  # (the sum can also overflow on finite input)
                raise ValueError(f"{name} must be finite (no NaN or inf)")
    if np.any(u_min > u_max):
        raise ValueError(f"u_min must be <= u_max elementwise; got u_min={u_min}, u_max={u_max}")
    return A, b, u_nom, eps, u_min, u_max


def _magnitude(A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """A bound on |CBC_n(u)| over the box: the unit of the solvers' absolute tolerances."""
    return float(np.abs(b).max() + (np.abs(A) @ np.maximum(np.abs(lo), np.abs(hi))).max())


def _solution(u, value, var, tol_abs, converged, iters, status) -> QPSolution:
    feasible = value >= -tol_abs
    if status == "optimal" and not feasible:
        status = "infeasible"
    return QPSolution(
        u=u,
        gamma=var,
        cvar=value,
        feasible=bool(feasible),
        converged=bool(converged),
        iters=int(iters),
        residual=max(0.0, -value),
        status=status,
    )


# ------------------------------------------------------------------------------------------
# Cutting planes (2-D)
# ------------------------------------------------------------------------------------------

_PAIRS: dict[int, tuple[np.ndarray, np.ndarray]] = {}
_TRIPLES: dict[int, np.ndarray] = {}


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    if n not in _PAIRS:
        _PAIRS[n] = np.triu_indices(n, 1)
    return _PAIRS[n]


def _triples(n: int) -> np.ndarray:
    if n not in _TRIPLES:
        flat = np.fromiter(
            itertools.chain.from_iterable(itertools.combinations(range(n), 3)), np.intp
        )
        _TRIPLES[n] = flat.reshape(-1, 3)
    return _TRIPLES[n]


def _project(u_nom, normals, offsets, tol_u):
    """Exact projection of u_nom onto ``{v : normals @ v >= offsets}`` (unit normals), 2-D.

    Candidates: u_nom, its foot on every line, every vertex of two lines; the nearest candidate
    meeting all constraints (to ``tol_u``, a distance) is the projection. Returns None when no
    candidate does, i.e. the polygon is empty.
    """
    gap = offsets - normals @ u_nom
    if gap.max() <= tol_u:
        return u_nom
    i, j = _pairs(normals.shape[0])
    ni, nj = normals[i], normals[j]
    det = ni[:, 0] * nj[:, 1] - ni[:, 1] * nj[:, 0]
    det[np.abs(det) <= 1e-12] = np.nan  # parallel lines: no vertex (NaN fails every test below)
    ri, rj = offsets[i], offsets[j]
    cand = np.concatenate(
        [
            u_nom + gap[:, None] * normals,
            np.column_stack(
                [(ri * nj[:, 1] - rj * ni[:, 1]) / det, (ni[:, 0] * rj - nj[:, 0] * ri) / det]
            ),
        ]
    )
    ok = (cand @ normals.T - offsets).min(axis=1) >= -tol_u
    if not ok.any():
        return None
    cand = cand[ok]
    d = cand - u_nom
    return cand[np.argmin(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])]


def _model_max(u_nom, GC, lo, hi, tol_v):
    """Maximise ``phi(v) = min_k (G[k] . v + c[k])`` over the box (``GC = [G | c]``).

    Among maximisers (to ``tol_v``) the one nearest u_nom is returned.

    The LP's optimum is a vertex of ``{(v, t) : t <= G v + c, box}``: a box corner, a point on a
    box side where two cuts are equal, or a point where three cuts are equal. All are enumerated.
    Returns ``(v, phi(v))``.
    """
    K = GC.shape[0]
    cands = [np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])]
    if K >= 2:
        i, j = _pairs(K)
        d = GC[i] - GC[j]  # d[:, :2] . v + d[:, 2] = 0 on the kink line of cuts i and j
        with np.errstate(divide="ignore", invalid="ignore"):
            x1 = -(d[:, 2:3] + d[:, 0:1] * np.array([lo[0], hi[0]])) / d[:, 1:2]  # v0 fixed
            x0 = -(d[:, 2:3] + d[:, 1:2] * np.array([lo[1], hi[1]])) / d[:, 0:1]  # v1 fixed
        cands.append(np.column_stack([np.repeat([[lo[0], hi[0]]], len(i), 0).ravel(), x1.ravel()]))
        cands.append(np.column_stack([x0.ravel(), np.repeat([[lo[1], hi[1]]], len(i), 0).ravel()]))
    if K >= 3:
        t = _triples(K)
        d1, d2 = GC[t[:, 0]] - GC[t[:, 1]], GC[t[:, 0]] - GC[t[:, 2]]
        det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        det[np.abs(det) <= 1e-14] = np.nan
        cands.append(
            np.column_stack(
                [
                    (d2[:, 2] * d1[:, 1] - d1[:, 2] * d2[:, 1]) / det,
                    (d1[:, 2] * d2[:, 0] - d2[:, 2] * d1[:, 0]) / det,
                ]
            )
        )
    cand = np.concatenate(cands)
    cand = cand[np.all((cand >= lo) & (cand <= hi), axis=1)]  # drops NaN (no vertex) too
    phi = (cand @ GC[:, :2].T + GC[:, 2]).min(axis=1)
    near = cand[phi >= phi.max() - tol_v]
    d = near - u_nom
    v = near[np.argmin(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])]
    return v, float((GC[:, :2] @ v + GC[:, 2]).min())


def solve_cuts(
    A: np.ndarray,
    b: np.ndarray,
    u_nom: np.ndarray,
    eps: float,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    warm_u: np.ndarray | None = None,
    tol: float = 1e-8,
    max_cuts: int = 60,
) -> QPSolution:
    """The filter by exact cutting planes (2-D inputs); no input validation (see ``solve``).

    Args:
      A, b: barrier rows (N, 2) and offsets (N,).
      u_nom: (2,) nominal input; u_min, u_max: (2,) box.
      eps: risk level in (0, 1).
      warm_u: optional point (e.g. the previous step's solution) whose cut is added first.
      tol: relative tolerance; its unit is ``scale = 1 + max_n |CBC_n(v0)| + |g0| . max(|lo|,
        |hi|)`` (v0 = clip(u_nom), g0 the first cut's slope), a bound on the CBC values' size.
        ``feasible`` iff the exact CVaR at the result is >= -tol * scale. The cut loop stops at a
        tenth of that: a projection is accepted when its CVaR is >= -0.1 tol scale, and the
        infeasible phase when the cut model's maximum exceeds the best true CVaR by at most that.
      max_cuts: cap on the number of exact CVaR evaluations (one O(N) partition each).

    Returns:
      ``QPSolution``; ``iters`` counts exact CVaR evaluations (one per cut).
    """
    ne = A.shape[0] * eps
    lo, hi = u_min, u_max
    AB = np.column_stack([A, b])
    bound = np.maximum(np.abs(lo), np.abs(hi))

    v = np.minimum(np.maximum(u_nom, lo), hi)
    value, var, gc, c = _cut(A, AB, b, ne, v)
    tol_abs = tol * (1.0 + np.abs(c).max() + np.abs(gc[:2]) @ bound)
    stop = 0.1 * tol_abs
    if value >= -stop:
        return _solution(v, value, var, tol_abs, True, 1, "optimal")
    tol_u = 1e-10 * (1.0 + bound.max())
    # cuts[:K] = [g | c0] of every cut; lines[:L] = [unit normal | offset] of the box sides and
    # of every sloped cut, n . v >= offset.
    cuts = np.empty((max_cuts + 2, 3))
    lines = np.empty((max_cuts + 6, 3))
    lines[:4] = [[1.0, 0.0, lo[0]], [-1.0, 0.0, -hi[0]], [0.0, 1.0, lo[1]], [0.0, -1.0, -hi[1]]]
    K, L, empty = 0, 4, False

    def add(gc: np.ndarray) -> None:
        nonlocal K, L, empty
        cuts[K] = gc
        K += 1
        norm = math.hypot(gc[0], gc[1])
        if norm > 1e-300:
            lines[L] = gc / -norm
            lines[L, :2] *= -1.0
            L += 1
        elif gc[2] < -stop:
            empty = True  # a cut with no slope and a negative value: C is empty

    add(gc)
    iters = 1
    if warm_u is not None:
        add(_cut(A, AB, b, ne, np.minimum(np.maximum(warm_u, lo), hi))[2])
        iters += 1

    # Phase 1: project u_nom onto the box and the cuts; stop once the projection is in C.
    while not empty:
        v = _project(u_nom, lines[:L, :2], lines[:L, 2], tol_u)
        if v is None:
            break  # box and cuts have no common point: C is empty
        v = np.minimum(np.maximum(v, lo), hi)  # vertices may sit a rounding error outside
        value, var, gc, _ = _cut(A, AB, b, ne, v)
        iters += 1
        if value >= -stop:
            return _solution(v, value, var, tol_abs, True, iters, "optimal")
        if iters >= max_cuts:
            return _solution(v, value, var, tol_abs, False, iters, "max_iter")
        add(gc)

    # Phase 2: C is empty; maximise the CVaR over the box through its cut model.
    best = (-np.inf, 0.0, v)
    while True:
        v, model = _model_max(u_nom, cuts[:K], lo, hi, stop)
        v = np.minimum(np.maximum(v, lo), hi)
        value, var, gc, _ = _cut(A, AB, b, ne, v)
        iters += 1
        if value > best[0]:
            best = (value, var, v)
        if model - best[0] <= stop:
            return _solution(best[2], best[0], best[1], tol_abs, True, iters, "infeasible")
        if iters >= max_cuts:
            return _solution(best[2], best[0], best[1], tol_abs, False, iters, "max_iter")
        add(gc)


class CvarCuts:
    """Stateful cutting-plane filter for a closed loop: warm-starts from the previous solution.

    ``solve(A, b, u_nom, eps, u_min=None, u_max=None)`` adds the cut at the previous step's
    solution (a valid cut for the new data, since any tail weights give one) before iterating.
    No validation here; use the module-level ``solve`` at an untrusted edge.
    """

    def __init__(
        self,
        u_min: np.ndarray,
        u_max: np.ndarray,
        *,
        tol: float = 1e-8,
        max_cuts: int = 60,
    ) -> None:
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        self.tol, self.max_cuts = tol, max_cuts
        self.u_prev: np.ndarray | None = None

    def solve(self, A, b, u_nom, eps, u_min=None, u_max=None) -> QPSolution:
        sol = solve_cuts(
            A,
            b,
            u_nom,
            eps,
            self.u_min if u_min is None else u_min,
            self.u_max if u_max is None else u_max,
            warm_u=self.u_prev,
            tol=self.tol,
            max_cuts=self.max_cuts,
        )
        self.u_prev = sol.u
        return sol


# ------------------------------------------------------------------------------------------
# OSQP on the epigraph QP
# ------------------------------------------------------------------------------------------


class CvarQP:
    """OSQP on the epigraph form of the filter, set up once for N samples and m inputs.

    Variables ``x = (u (m), gamma, sigma, s (N))``; rows (``l <= K x <= u``)::

        row 0          gamma + sigma - 1/(N eps) sum_n s_n  in [0, inf)   (the CVaR row)
        rows 1..N      A_n u - gamma + s_n                  in [-b_n, inf) (s_n >= gamma - CBC_n)
        rows N+1..2N   s_n                                  in [0, inf)
        rows 2N+1..    u                                    in [u_min, u_max]
        last row       sigma                                in [0, 0] or [0, inf)

    cost ``1/2 ||u - u_nom||^2 + q_sigma sigma``. The sparsity pattern is fixed; OSQP is set up
    on the first solve (so its Ruiz scaling sees real data) and afterwards a solve writes the
    values of A and of -1/(N eps) into the known slots of K's CSC data (``Ax``), updates q, l, u,
    and warm-starts. ``warm_start``: ``"solution"`` (default) starts ADMM at the previous
    solution's u with gamma and s recomputed for the new samples (gamma = VaR, s = (gamma - c)^+)
    and zero duals; ``"nominal"`` does the same at clip(u_nom) (best for unrelated instances);
    ``"previous"`` keeps OSQP's last iterate (poor here: the samples are redrawn every step, so
    the old s and duals carry no information; measured p99 25 ms against 9 ms for "solution").

    Infeasibility, two phases in the same workspace. Phase 1 pins sigma = 0: the plain QP. If OSQP
    reports it primal infeasible, or stops unsolved at a point whose exact CVaR is below -tol,
    phase 2 frees sigma >= 0 at cost ``q_sigma = M``: the elastic (exact-penalty) problem
    ``min 1/2 ||u - u_nom||^2 - M min(0, CVaR(A u + b))``, whose solution for M above a finite
    threshold is exactly the max-CVaR box point nearest u_nom (the CVaR is piecewise linear).
    Why not the elastic form alone: a large M dominates OSQP's cost scaling and slows ADMM badly
    on feasible instances (measured: errors up to 1e-1 at M = 1e3-1e5 after 4000 iterations),
    while phase 1 is the plain QP; and why not OSQP's infeasibility certificate alone: it gives
    no usable u. ``M = penalty * |h|^2 / s`` with h the box half-widths and s the mean half-range
    of the rows over the box (cost per unit of CBC).

    ADMM converges slowly on this LP-like, degenerate form (zero cost on gamma and s; gamma not
    unique when N eps is an integer; zero duals when the constraint is slack, so OSQP's polish
    often fails). With ``refine=True`` (default) the OSQP point is handed to the exact
    cutting-plane solver as its warm start (a crossover), which certifies or corrects it in one
    or two O(N) cuts; ``last_osqp`` keeps OSQP's own answer for cross-checks.
    """

    def __init__(
        self,
        n_samples: int,
        u_min: np.ndarray,
        u_max: np.ndarray,
        *,
        max_iter: int = 4000,
        eps_abs: float = 1e-5,
        eps_rel: float = 1e-5,
        polish: bool = True,
        rho: float = 0.1,
        adaptive_rho: bool = True,
        scaling: int = 10,
        penalty: float = 1e4,
        refine: bool = True,
        tol: float = 1e-8,
        warm_start: str = "solution",
    ) -> None:
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)
        n = int(n_samples)
        m = self.u_min.shape[0]
        if n < 1 or self.u_max.shape != (m,):
            raise ValueError(f"need n_samples >= 1 and u_min, u_max of one shape; got {n}, {m}")
        self.n, self.m = n, m
        if warm_start not in ("previous", "nominal", "solution"):
            raise ValueError(
                f"warm_start must be 'solution', 'nominal' or 'previous'; got {warm_start!r}"
            )
        self.penalty, self.refine, self.tol = float(penalty), bool(refine), float(tol)
        self.warm_start = warm_start
        self.settings = dict(
            max_iter=int(max_iter),
            eps_abs=float(eps_abs),
            eps_rel=float(eps_rel),
            polishing=bool(polish),
            rho=float(rho),
            adaptive_rho=bool(adaptive_rho),
            scaling=int(scaling),
            verbose=False,
            warm_starting=True,
        )
        # K in CSC, column by column, with the slots of A and of -1/(N eps) recorded.
        rows, indptr = [], [0]
        for j in range(m):
            rows += [*range(1, n + 1), 2 * n + 1 + j]
            indptr.append(len(rows))
        rows += [0, *range(1, n + 1)]  # gamma
        indptr.append(len(rows))
        rows += [0, 2 * n + m + 1]  # sigma
        indptr.append(len(rows))
        for i in range(n):  # s_i
            rows += [0, 1 + i, n + 1 + i]
            indptr.append(len(rows))
        data = np.ones(len(rows))
        g0 = m * (n + 1)
        data[g0 + 1 : g0 + 1 + n] = -1.0
        self._slot_a = np.concatenate([j * (n + 1) + np.arange(n) for j in range(m)])
        self._slot_eps = g0 + (n + 1) + 2 + 3 * np.arange(n)
        self._nv, self._nc = m + 2 + n, 2 * n + m + 2
        self._K = sp.csc_matrix(
            (data, np.array(rows), np.array(indptr)), shape=(self._nc, self._nv)
        )
        self._P = sp.csc_matrix(
            (np.ones(m), np.arange(m), np.r_[np.arange(m + 1), np.full(self._nv - m, m)]),
            shape=(self._nv, self._nv),
        )
        self._data = data
        self._q = np.zeros(self._nv)
        self._l = np.zeros(self._nc)
        self._u = np.full(self._nc, np.inf)
        self._u[-1] = 0.0
        self._solver: osqp.OSQP | None = None
        self._u_prev: np.ndarray | None = None
        self.last_osqp: tuple[np.ndarray, str, int] | None = None

    def _load(self, A, b, u_nom, eps, lo, hi) -> None:
        n, m = self.n, self.m
        self._data[self._slot_a] = A.T.ravel()
        self._data[self._slot_eps] = -1.0 / (n * eps)
        self._q[:m] = -u_nom
        self._q[m + 1] = 0.0
        self._l[1 : n + 1] = -b
        self._l[2 * n + 1 : 2 * n + 1 + m] = lo
        self._u[2 * n + 1 : 2 * n + 1 + m] = hi
        self._u[-1] = 0.0
        if self._solver is None:  # set up once, on the first data (so OSQP's scaling fits it)
            self._K.data = self._data.copy()
            self._solver = osqp.OSQP()
            self._solver.setup(self._P, self._q, self._K, self._l, self._u, **self.settings)
        else:
            self._solver.update(q=self._q, l=self._l, u=self._u, Ax=self._data)

    def solve(self, A, b, u_nom, eps, u_min=None, u_max=None) -> QPSolution:
        """Solve one instance (no validation; see the module-level ``solve``).

        Args:
          A (N, m), b (N,): barrier rows; u_nom (m,); eps in (0, 1);
          u_min, u_max: (m,) box for this call (default: the box given at construction).

        Returns:
          ``QPSolution``; ``iters`` is the number of ADMM iterations (both phases); ``status``
          OSQP's status text of the last phase, ``"elastic: ..."`` for phase 2, with
          ``"+refined"`` when the crossover moved or certified the point.
        """
        lo = self.u_min if u_min is None else np.asarray(u_min, dtype=float)
        hi = self.u_max if u_max is None else np.asarray(u_max, dtype=float)
        n, m = self.n, self.m
        ne = n * eps
        self._load(A, b, u_nom, eps, lo, hi)
        AB = np.column_stack([A, b])
        if self.warm_start != "previous":
            start = u_nom if self.warm_start == "nominal" or self._u_prev is None else self._u_prev
            v = np.minimum(np.maximum(start, lo), hi)
            _, var, _, c = _cut(A, AB, b, ne, v)
            x0 = np.concatenate([v, [var, 0.0], np.maximum(var - c, 0.0)])
            self._solver.warm_start(x=x0, y=np.zeros(self._nc))
        res = self._solver.solve(raise_error=False)
        iters = res.info.iter
        status = res.info.status
        x = res.x
        solved = res.info.status_val in (osqp.SolverStatus.OSQP_SOLVED,)
        u = np.minimum(np.maximum(x[:m], lo), hi) if np.all(np.isfinite(x[:m])) else None
        need_phase2 = u is None or res.info.status_val in (
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
            osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
        )
        tol_abs = self.tol * (1.0 + _magnitude(A, b, lo, hi))
        if not need_phase2 and not solved:
            need_phase2 = _cut(A, AB, b, ne, u)[0] < -tol_abs
        if need_phase2:
            h = (hi - lo) / 2.0
            s_c = max(float(np.mean(np.abs(A) @ h)), 1e-12)
            self._q[m + 1] = self.penalty * float(h @ h) / s_c
            self._u[-1] = np.inf
            self._solver.update(q=self._q, u=self._u)
            res = self._solver.solve(raise_error=False)
            iters += res.info.iter
            status = "elastic: " + res.info.status
            solved = res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
            x = res.x
            u = (
                np.minimum(np.maximum(x[:m], lo), hi)
                if np.all(np.isfinite(x[:m]))
                else np.minimum(np.maximum(u_nom, lo), hi)
            )
        self.last_osqp = (u, status, iters)
        self._u_prev = u
        if self.refine and m == 2:
            fine = solve_cuts(A, b, u_nom, eps, lo, hi, warm_u=u, tol=self.tol)
            if fine.converged:
                self._u_prev = fine.u
                return fine._replace(converged=True, iters=iters, status=status + "+refined")
        value, var, _, _ = _cut(A, AB, b, ne, u)
        return _solution(u, value, var, tol_abs, solved, iters, status)


_QP_CACHE: dict[tuple, CvarQP] = {}


def solve(
    A: np.ndarray,
    b: np.ndarray,
    u_nom: np.ndarray,
    eps: float,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    method: str = "cuts",
    **opts,
) -> QPSolution:
    """The CVaR filter, ``wbjax.rt.cvar_qp.solve`` of the design's contract.

    ``min_u 1/2 ||u - u_nom||^2  s.t.  CVaR_eps(A u + b) >= 0, u_min <= u <= u_max``, or, when no
    box point meets the constraint, the box point of largest CVaR (``feasible=False``).

    Args:
      A: (N, m) barrier rows, ``CBC_n(u) = A[n] @ u + b[n]``; b: (N,).
      u_nom: (m,) nominal input (may lie outside the box).
      eps: risk level in (0, 1).
      u_min, u_max: (m,) actuator box, u_min <= u_max.
      method: ``"cuts"`` (default; exact cutting planes, m = 2; falls back to OSQP if it stops
        on its cut cap) or ``"osqp"`` (``CvarQP``, any m, cached per (N, m, opts)).
      **opts: ``tol``, ``max_cuts`` for cuts; ``CvarQP`` keyword arguments for osqp.

    Raises:
      ValueError: on shape mismatch, eps outside (0, 1), u_min > u_max or non-finite input.
    """
    A, b, u_nom, eps, u_min, u_max = check_inputs(A, b, u_nom, eps, u_min, u_max)
    n, m = A.shape
    if method == "cuts":
        if m != 2:
            raise ValueError(f"method='cuts' needs m = 2 inputs; got m = {m} (use method='osqp')")
        sol = solve_cuts(A, b, u_nom, eps, u_min, u_max, **opts)
        if sol.converged:
            return sol
        opts = {"tol": opts["tol"]} if "tol" in opts else {}
    elif method != "osqp":
        raise ValueError(f"method must be 'cuts' or 'osqp'; got {method!r}")
    key = (n, m, tuple(sorted(opts.items())))
    qp = _QP_CACHE.get(key)
    if qp is None:
        qp = _QP_CACHE[key] = CvarQP(n, u_min, u_max, **opts)
    return qp.solve(A, b, u_nom, eps, u_min, u_max)
