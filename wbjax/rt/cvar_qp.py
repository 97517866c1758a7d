"""The CVaR control-barrier-function filter for the vehicle path (numpy, OSQP; no JAX).

The problem, for u in R^m (m = 2 here: acceleration m/s^2, steering rad) and N barrier samples
``CBC_n(u) = A[n] @ u + b[n]``::

    min_{u, gamma}  1/2 ||u - u_nom||^2
    s.t.  gamma - 1/(N eps) sum_n [gamma - (A u + b)_n]^+ >= 0,   u_min <= u <= u_max.

With K obstacles, A is (K, N, m) and b (K, N): one such CVaR constraint per obstacle, all of them
required (``active`` (K,) switches constraints off: an obstacle that is not seen). The filter is
then the projection onto the intersection of the K constraint sets and the box; when that is
empty, the least-violation answer is the box point that maximises the smallest CVaR,
``max_{u in box} min_k CVaR_k(u)`` (K = 1: the box point of largest CVaR), nearest u_nom among
ties. A (N, m), b (N,) is the one-obstacle call: the same operations and results as before.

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
  the model's maximum equals the true CVaR there (to tol). With K constraints every point is
  checked against all of them and each violated one adds its cut (phase 2: each one below the
  model's maximum); the model is the minimum over all cuts, an upper bound of ``min_k CVaR_k``.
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
    "check_active",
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

    Returns float64 arrays ``(A, b, u_nom (m,), eps, u_min (m,), u_max (m,))`` with A (N, m), b
    (N,) for one constraint or A (K, N, m), b (K, N) for K constraints, as given.
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    u_nom = np.asarray(u_nom, dtype=float)
    u_min = np.asarray(u_min, dtype=float)
    u_max = np.asarray(u_max, dtype=float)
    if A.ndim == 3:
        if A.shape[0] < 1 or A.shape[1] < 1 or A.shape[2] < 1:
            raise ValueError(f"A must have shape (K, N, m) with K, N, m >= 1; got {A.shape}")
        if b.shape != A.shape[:2]:
            raise ValueError(
                f"b must have shape (K, N) = {A.shape[:2]} to match A {A.shape}; got {b.shape}"
            )
    else:
        if A.ndim != 2 or A.shape[0] < 1 or A.shape[1] < 1:
            raise ValueError(f"A must have shape (N, m) with N >= 1, m >= 1; got {A.shape}")
        n = A.shape[0]
        if b.shape != (n,):
            raise ValueError(f"b must have shape (N,) = ({n},) to match A {A.shape}; got {b.shape}")
    m = A.shape[-1]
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


def check_active(active, n_constraints: int) -> np.ndarray:
    """``active`` as a (K,) bool array (all True when None); ``ValueError`` on a wrong shape."""
    if active is None:
        return np.ones(n_constraints, bool)
    out = np.asarray(active)
    if out.shape != (n_constraints,) or out.dtype != bool:
        raise ValueError(
            f"active must be a (K,) = ({n_constraints},) bool array; got {out.dtype} {out.shape}"
        )
    return out


def _magnitude(A: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """A bound on |CBC_n(u)| over the box: the unit of the solvers' absolute tolerances.

    A (K, N, m), b (K, N): the largest over the constraints (each one's own operations)."""
    if A.ndim == 2:
        A, b = A[None], b[None]
    bound = np.maximum(np.abs(lo), np.abs(hi))
    return max(
        float(np.abs(b_k).max() + (np.abs(A_k) @ bound).max())
        for A_k, b_k in zip(A, b, strict=True)
    )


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


def _at(parts, v):
    """Every constraint at v: ``(min CVaR, its VaR, [(cvar_k, var_k, gc_k, c_k)])``."""
    if len(parts) == 1:
        e = _cut(*parts[0], v)
        return e[0], e[1], (e,)
    evals = [_cut(A, AB, b, ne, v) for A, AB, b, ne in parts]
    k = min(range(len(evals)), key=lambda i: evals[i][0])
    return evals[k][0], evals[k][1], evals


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
      A, b: barrier rows (N, 2) and offsets (N,), or (K, N, 2) and (K, N) for K constraints.
      u_nom: (2,) nominal input; u_min, u_max: (2,) box.
      eps: risk level in (0, 1).
      warm_u: optional point (e.g. the previous step's solution) whose cuts are added first.
      tol: relative tolerance; its unit is ``scale = 1 + max_n |CBC_n(v0)| + |g0| . max(|lo|,
        |hi|)`` (v0 = clip(u_nom), g0 the first cut's slope; the largest over the constraints),
        a bound on the CBC values' size. ``feasible`` iff the smallest exact CVaR at the result
        is >= -tol * scale. The cut loop stops at a tenth of that: a projection is accepted when
        every CVaR is >= -0.1 tol scale, and the infeasible phase when the cut model's maximum
        exceeds the best smallest true CVaR by at most that.
      max_cuts: cap on the number of points at which the CVaRs are evaluated (one O(N)
        partition per constraint each).

    Returns:
      ``QPSolution`` (``cvar``: the smallest CVaR at u; ``gamma``: that constraint's VaR);
      ``iters`` counts the points at which the CVaRs were evaluated.
    """
    if A.ndim == 2:  # one constraint
        parts = [(A, np.column_stack([A, b]), b, A.shape[0] * eps)]
    else:
        ne = A.shape[1] * eps
        parts = [(A_k, np.column_stack([A_k, b_k]), b_k, ne) for A_k, b_k in zip(A, b, strict=True)]
    lo, hi = u_min, u_max
    bound = np.maximum(np.abs(lo), np.abs(hi))

    v = np.minimum(np.maximum(u_nom, lo), hi)
    value, var, evals = _at(parts, v)
    if len(evals) == 1:
        c_max, g_max = np.abs(evals[0][3]).max(), np.abs(evals[0][2][:2]) @ bound
    else:
        c_max = max(np.abs(e[3]).max() for e in evals)
        g_max = max(np.abs(e[2][:2]) @ bound for e in evals)
    tol_abs = tol * (1.0 + c_max + g_max)
    stop = 0.1 * tol_abs
    if value >= -stop:
        return _solution(v, value, var, tol_abs, True, 1, "optimal")
    tol_u = 1e-10 * (1.0 + bound.max())
    # cuts[:K] = [g | c0] of every cut; lines[:L] = [unit normal | offset] of the box sides and
    # of every sloped cut, n . v >= offset.
    n_con = len(parts)
    cuts = np.empty((n_con * (max_cuts + 2), 3))
    lines = np.empty((n_con * (max_cuts + 2) + 4, 3))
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

    def add_violated(evals, below: float) -> None:
        """The cuts of the constraints whose CVaR is below ``below`` (all, if none is)."""
        if len(evals) == 1:
            add(evals[0][2])
            return
        low = [e for e in evals if e[0] < below]
        for e in low or evals:
            add(e[2])

    add_violated(evals, -stop)
    iters = 1
    if warm_u is not None:
        add_violated(_at(parts, np.minimum(np.maximum(warm_u, lo), hi))[2], -stop)
        iters += 1

    # Phase 1: project u_nom onto the box and the cuts; stop once the projection is in C.
    while not empty:
        v = _project(u_nom, lines[:L, :2], lines[:L, 2], tol_u)
        if v is None:
            break  # box and cuts have no common point: C is empty
        v = np.minimum(np.maximum(v, lo), hi)  # vertices may sit a rounding error outside
        value, var, evals = _at(parts, v)
        iters += 1
        if value >= -stop:
            return _solution(v, value, var, tol_abs, True, iters, "optimal")
        if iters >= max_cuts:
            return _solution(v, value, var, tol_abs, False, iters, "max_iter")
        add_violated(evals, -stop)

    # Phase 2: C is empty; maximise the smallest CVaR over the box through its cut model.
    best = (-np.inf, 0.0, v)
    while True:
        v, model = _model_max(u_nom, cuts[:K], lo, hi, stop)
        v = np.minimum(np.maximum(v, lo), hi)
        value, var, evals = _at(parts, v)
        iters += 1
        if value > best[0]:
            best = (value, var, v)
        if model - best[0] <= stop:
            return _solution(best[2], best[0], best[1], tol_abs, True, iters, "infeasible")
        if iters >= max_cuts:
            return _solution(best[2], best[0], best[1], tol_abs, False, iters, "max_iter")
        for e in evals:  # each constraint below the model at v (the smallest one always is)
            if model - e[0] > stop:
                add(e[2])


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
    """OSQP on the epigraph form of the filter, set up once for K constraints, N samples, m inputs.

    Variables ``x = (u (m), gamma (K), sigma, s (K N))``; rows (``l <= M x <= u``)::

        rows 0..K-1     gamma_k + sigma - 1/(N eps) sum_n s_kn  in [0, inf)  (the CVaR rows)
        next K N rows   A_kn u - gamma_k + s_kn          in [-b_kn, inf) (s_kn >= gamma_k - CBC_kn)
        next K N rows   s_kn                              in [0, inf)
        next m rows     u                                 in [u_min, u_max]
        last row        sigma                             in [0, 0] or [0, inf)

    cost ``1/2 ||u - u_nom||^2 + q_sigma sigma``. K = 1 (the default) is the one-obstacle layout.
    The sparsity pattern is fixed; OSQP is set up on the first solve (so its Ruiz scaling sees
    real data) and afterwards a solve writes the values of A and of -1/(N eps) into the known
    slots of M's CSC data (``Ax``), updates q, l, u, and warm-starts. ``warm_start``:
    ``"solution"`` (default) starts ADMM at the previous solution's u with gamma and s recomputed
    for the new samples (gamma = VaR, s = (gamma - c)^+) and zero duals; ``"nominal"`` does the
    same at clip(u_nom) (best for unrelated instances); ``"previous"`` keeps OSQP's last iterate
    (poor here: the samples are redrawn every step, so the old s and duals carry no information;
    measured p99 25 ms against 9 ms for "solution").

    Infeasibility, two phases in the same workspace. Phase 1 pins sigma = 0: the plain QP. If OSQP
    reports it primal infeasible, or stops unsolved at a point whose smallest exact CVaR is below
    -tol, phase 2 frees sigma >= 0 at cost ``q_sigma = M``: the elastic (exact-penalty) problem
    ``min 1/2 ||u - u_nom||^2 - M min(0, min_k CVaR_k(u))`` (one sigma shared by the K rows),
    whose solution for M above a finite threshold is exactly the box point of largest smallest
    CVaR nearest u_nom (the CVaRs are piecewise linear).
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
        n_constraints: int = 1,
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
        n, nk = int(n_samples), int(n_constraints)
        m = self.u_min.shape[0]
        if n < 1 or nk < 1 or self.u_max.shape != (m,):
            raise ValueError(
                f"need n_samples >= 1, n_constraints >= 1 and u_min, u_max of one shape; got "
                f"{n}, {nk}, {m}"
            )
        self.n, self.k, self.m = n, nk, m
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
        # M in CSC, column by column, with the slots of A and of -1/(N eps) recorded.
        kn = nk * n
        r_a, r_s, r_box = nk, nk + kn, nk + 2 * kn  # first rows of the blocks
        rows, indptr = [], [0]
        for j in range(m):
            rows += [*range(r_a, r_a + kn), r_box + j]
            indptr.append(len(rows))
        for k in range(nk):  # gamma_k
            rows += [k, *range(r_a + k * n, r_a + (k + 1) * n)]
            indptr.append(len(rows))
        rows += [*range(nk), r_box + m]  # sigma
        indptr.append(len(rows))
        for i in range(kn):  # s_i (constraint i // n)
            rows += [i // n, r_a + i, r_s + i]
            indptr.append(len(rows))
        data = np.ones(len(rows))
        g0 = m * (kn + 1)
        for k in range(nk):
            data[g0 + k * (n + 1) + 1 : g0 + (k + 1) * (n + 1)] = -1.0
        self._slot_a = np.concatenate([j * (kn + 1) + np.arange(kn) for j in range(m)])
        s0 = g0 + nk * (n + 1) + nk + 1
        self._slot_eps = s0 + 3 * np.arange(kn)
        self._sigma = m + nk
        self._nv, self._nc = m + nk + 1 + kn, nk + 2 * kn + m + 1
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
        n, nk, m = self.n, self.k, self.m
        kn = nk * n
        self._data[self._slot_a] = A.reshape(kn, m).T.ravel()
        self._data[self._slot_eps] = -1.0 / (n * eps)
        self._q[:m] = -u_nom
        self._q[self._sigma] = 0.0
        self._l[nk : nk + kn] = -b.ravel()
        self._l[nk + 2 * kn : nk + 2 * kn + m] = lo
        self._u[nk + 2 * kn : nk + 2 * kn + m] = hi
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
          A (N, m), b (N,): barrier rows (K = 1), or A (K, N, m), b (K, N); u_nom (m,); eps in
            (0, 1); u_min, u_max: (m,) box for this call (default: the box given at
            construction).

        Returns:
          ``QPSolution``; ``iters`` is the number of ADMM iterations (both phases); ``status``
          OSQP's status text of the last phase, ``"elastic: ..."`` for phase 2, with
          ``"+refined"`` when the crossover moved or certified the point.
        """
        lo = self.u_min if u_min is None else np.asarray(u_min, dtype=float)
        hi = self.u_max if u_max is None else np.asarray(u_max, dtype=float)
        if A.ndim == 2:
            A, b = A[None], b[None]
        n, m = self.n, self.m
        ne = n * eps
        self._load(A, b, u_nom, eps, lo, hi)
        parts = [(A_k, np.column_stack([A_k, b_k]), b_k, ne) for A_k, b_k in zip(A, b, strict=True)]
        if self.warm_start != "previous":
            start = u_nom if self.warm_start == "nominal" or self._u_prev is None else self._u_prev
            v = np.minimum(np.maximum(start, lo), hi)
            evals = _at(parts, v)[2]
            x0 = np.concatenate(
                [v, [e[1] for e in evals], [0.0], *(np.maximum(e[1] - e[3], 0.0) for e in evals)]
            )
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
            need_phase2 = _at(parts, u)[0] < -tol_abs
        if need_phase2:
            h = (hi - lo) / 2.0
            s_c = max(float(np.mean(np.concatenate([np.abs(A_k) @ h for A_k in A]))), 1e-12)
            self._q[self._sigma] = self.penalty * float(h @ h) / s_c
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
        value, var, _ = _at(parts, u)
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
    active: np.ndarray | None = None,
    **opts,
) -> QPSolution:
    """The CVaR filter, ``wbjax.rt.cvar_qp.solve`` of the design's contract.

    ``min_u 1/2 ||u - u_nom||^2  s.t.  CVaR_eps(A_k u + b_k) >= 0 (every active k), u_min <= u <=
    u_max``, or, when no box point meets the constraints, the box point of largest smallest CVaR
    (``feasible=False``).

    Args:
      A: (N, m) barrier rows, ``CBC_n(u) = A[n] @ u + b[n]``; b: (N,). Or A (K, N, m), b (K, N):
        one CVaR constraint per obstacle.
      u_nom: (m,) nominal input (may lie outside the box).
      eps: risk level in (0, 1).
      u_min, u_max: (m,) actuator box, u_min <= u_max.
      method: ``"cuts"`` (default; exact cutting planes, m = 2; falls back to OSQP if it stops
        on its cut cap) or ``"osqp"`` (``CvarQP``, any m, cached per (K, N, m, opts)).
      active: optional (K,) bool: only the True constraints count. With none active the answer
        is u_nom clipped to the box (``cvar`` and ``gamma`` are ``+inf``: the empty minimum).
      **opts: ``tol``, ``max_cuts`` for cuts; ``CvarQP`` keyword arguments for osqp.

    Raises:
      ValueError: on shape mismatch, eps outside (0, 1), u_min > u_max or non-finite input.
    """
    A, b, u_nom, eps, u_min, u_max = check_inputs(A, b, u_nom, eps, u_min, u_max)
    if A.ndim == 3:
        keep = check_active(active, A.shape[0])
        if not keep.all():
            A, b = A[keep], b[keep]
            if A.shape[0] == 0:
                u = np.minimum(np.maximum(u_nom, u_min), u_max)
                return QPSolution(u, math.inf, math.inf, True, True, 0, 0.0, "optimal")
        k = A.shape[0]
    elif active is not None:
        raise ValueError("active needs A of shape (K, N, m)")
    else:
        k = 1
    n, m = A.shape[-2], A.shape[-1]
    if method == "cuts":
        if m != 2:
            raise ValueError(f"method='cuts' needs m = 2 inputs; got m = {m} (use method='osqp')")
        sol = solve_cuts(A, b, u_nom, eps, u_min, u_max, **opts)
        if sol.converged:
            return sol
        opts = {"tol": opts["tol"]} if "tol" in opts else {}
    elif method != "osqp":
        raise ValueError(f"method must be 'cuts' or 'osqp'; got {method!r}")
    key = (k, n, m, tuple(sorted(opts.items())))
    qp = _QP_CACHE.get(key)
    if qp is None:
        qp = _QP_CACHE[key] = CvarQP(n, u_min, u_max, n_constraints=k, **opts)
    return qp.solve(A, b, u_nom, eps, u_min, u_max)
