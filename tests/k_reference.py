"""An independent reference for the K-constraint CVaR filter: Clarabel on the epigraph form.

For K CVaR constraints (A (K, N, 2), b (K, N), eps, box) the filter is the QP in
x = (u (2), gamma (K), s (K N))::

    min 1/2 ||u - u_nom||^2
    s.t. gamma_k - 1/(N eps) sum_n s_kn >= level,  s_kn >= gamma_k - (A_k u + b_k)_n,  s >= 0,
         u_min <= u <= u_max,

with ``level = 0`` (Rockafellar-Uryasev: the largest left side over gamma_k is CVaR_k(u)). The
least-violation answer (all K constraints cannot hold in the box) is found in two stages: the LP
``m* = max_{u, t} t s.t. gamma_k - 1/(N eps) sum_n s_kn >= t`` (the largest smallest CVaR), then
the QP above with ``level = m* - delta`` (the nearest point to u_nom among the maximisers, to
``delta``). Clarabel is an interior-point conic solver, nothing shared with the code under test.

``cvxpy_filter`` states the same problem in cvxpy's modelling language (its ``cvar``-free
epigraph, solved by Clarabel through cvxpy) to cross-check this module's hand-built matrices.
"""

from __future__ import annotations

from typing import NamedTuple

import clarabel
import numpy as np
import scipy.sparse as sp


class Reference(NamedTuple):
    u: np.ndarray
    m_star: float  # max over the box of min_k CVaR_k (the LP)
    feasible: bool  # m_star >= -feas_tol
    status: str


def _settings(tol: float = 1e-11) -> clarabel.DefaultSettings:
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs = s.tol_gap_rel = tol
    s.tol_feas = tol
    s.tol_ktratio = 100 * tol
    s.max_iter = 1000
    return s


def _rows(A: np.ndarray, b: np.ndarray, eps: float, u_min, u_max, with_t: bool):
    """``G x <= h`` of the epigraph: the CVaR rows first, ``-(gamma_k - sum_n s_kn / (N eps))
    [+ t] <= 0`` (the caller sets their right side for a level), then ``gamma_k - A_kn u - s_kn
    <= b_kn``, ``-s <= 0``, ``u <= u_max``, ``-u <= -u_min``."""
    k, n, m = A.shape
    kn = k * n
    nv = m + k + kn + int(with_t)
    col_g, col_s = m, m + k  # first columns of gamma and s
    r, c, v = [], [], []

    def put(rows, cols, vals):
        r.append(np.asarray(rows).ravel())
        c.append(np.asarray(cols).ravel())
        v.append(np.broadcast_to(vals, np.shape(rows)).ravel())

    ks = np.arange(k)
    put(ks, col_g + ks, -1.0)  # CVaR rows
    put(np.repeat(ks, n), col_s + np.arange(kn), 1.0 / (n * eps))
    if with_t:
        put(ks, np.full(k, nv - 1), 1.0)
    rows = k + np.arange(kn)  # slack rows
    for j in range(m):
        put(rows, np.full(kn, j), -A.reshape(kn, m)[:, j])
    put(rows, col_g + np.repeat(ks, n), 1.0)
    put(rows, col_s + np.arange(kn), -1.0)
    put(k + kn + np.arange(kn), col_s + np.arange(kn), -1.0)  # -s <= 0
    put(k + 2 * kn + np.arange(m), np.arange(m), 1.0)  # box
    put(k + 2 * kn + m + np.arange(m), np.arange(m), -1.0)
    G = sp.csc_matrix(
        (np.concatenate(v), (np.concatenate(r), np.concatenate(c))), shape=(k + 2 * kn + 2 * m, nv)
    )
    h = np.concatenate([np.zeros(k), b.ravel(), np.zeros(kn), u_max, -u_min])
    return G, h, nv


def _solve(P, q, G, h):
    solver = clarabel.DefaultSolver(
        P, q, G, h, [clarabel.NonnegativeConeT(G.shape[0])], _settings()
    )
    sol = solver.solve()
    return np.asarray(sol.x), str(sol.status)


def max_min_cvar(A, b, eps, u_min, u_max) -> tuple[float, np.ndarray, str]:
    """The LP ``max_{u in box} min_k CVaR_k(u)`` by Clarabel: (value, u, status)."""
    A, b = np.asarray(A, float), np.asarray(b, float)
    G, h, nv = _rows(A, b, eps, u_min, u_max, with_t=True)
    q = np.zeros(nv)
    q[-1] = -1.0
    x, status = _solve(sp.csc_matrix((nv, nv)), q, G, h)
    return float(x[-1]), x[:2], status


def clarabel_filter(A, b, u_nom, eps, u_min, u_max, *, feas_tol=1e-9) -> Reference:
    """The filter's answer by Clarabel (module doc); ``feas_tol`` is relative to the CBC scale."""
    A, b = np.asarray(A, float), np.asarray(b, float)
    u_min, u_max, u_nom = (np.asarray(x, float) for x in (u_min, u_max, u_nom))
    k, n, m = A.shape
    bound = np.maximum(np.abs(u_min), np.abs(u_max))
    scale = 1.0 + np.abs(b).max() + (np.abs(A) @ bound).max()
    m_star, _, st_lp = max_min_cvar(A, b, eps, u_min, u_max)
    feasible = m_star >= -feas_tol * scale
    level = 0.0 if feasible else m_star - 1e-10 * scale
    G, h, nv = _rows(A, b, eps, u_min, u_max, with_t=False)
    h = h.copy()
    h[:k] = -level  # level - (gamma_k - sum s / (N eps)) <= 0
    P = sp.csc_matrix((np.ones(m), (np.arange(m), np.arange(m))), shape=(nv, nv))
    q = np.zeros(nv)
    q[:m] = -u_nom
    x, status = _solve(P, q, G, h)
    return Reference(np.clip(x[:m], u_min, u_max), m_star, bool(feasible), f"{st_lp}/{status}")


def cvxpy_filter(A, b, u_nom, eps, u_min, u_max) -> np.ndarray:
    """The feasible filter QP in cvxpy (Clarabel underneath), for a cross-check of the above."""
    import cvxpy as cp

    k, n, _ = A.shape
    u = cp.Variable(2)
    gamma = cp.Variable(k)
    cons = [u >= u_min, u <= u_max]
    for j in range(k):
        s = cp.pos(gamma[j] - (A[j] @ u + b[j]))
        cons.append(gamma[j] - cp.sum(s) / (n * eps) >= 0)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(u - u_nom)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    return np.asarray(u.value)


def fingerprint(corpus) -> str:
    """sha256 of every array and number of a K corpus (to tie stored answers to it)."""
    import hashlib

    digest = hashlib.sha256()
    for inst, _ in corpus:
        for x in (inst.A, inst.b, inst.u_nom, inst.u_min, inst.u_max):
            digest.update(np.ascontiguousarray(x, float).tobytes())
        digest.update(repr((inst.eps, inst.kind)).encode())
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------
# The Gaussian filter with K constraints: second-order cones.


def _soc_rows(mean, cov, kappa, with_t: bool):
    """``c_k(u) = r_k . g - kappa ||L_k^T g|| >= t`` (g = (u, 1), Sigma_k = L_k L_k^T) as
    Clarabel's ``A x + s = b, s in SOC(1 + rank)``: ``s = ((r_k . g - t) / kappa, L_k^T g)``,
    L_k^T from the eigendecomposition without its null directions (a propagated Sigma has rank
    2: the row depends on p - o only; a zero row in the cone stalls the interior point)."""
    rows, rhs = [], []
    nv = 2 + int(with_t)
    for r, S in zip(mean, cov, strict=True):
        w, V = np.linalg.eigh(0.5 * (S + S.T))
        keep = w > 1e-12 * max(w.max(), 1e-300)
        LT = (V[:, keep] * np.sqrt(w[keep])).T  # L^T with L L^T = Sigma
        top = np.zeros(nv)
        top[:2] = -r[:2] / kappa
        if with_t:
            top[2] = 1.0 / kappa
        body = np.zeros((len(LT), nv))
        body[:, :2] = -LT[:, :2]
        rows.append(np.vstack([top, body]))
        rhs.append(np.concatenate([[r[2] / kappa], LT[:, 2]]))
    return rows, rhs


def gauss_filter(mean, cov, u_nom, kappa, u_min, u_max, *, feas_tol=1e-9) -> Reference:
    """``min 1/2 ||u - u_nom||^2 s.t. c_k(u) >= 0 (k = 1..K), box`` by Clarabel (SOCs); when the
    LP-like ``max t s.t. c_k(u) >= t`` ends below 0, the nearest point to u_nom with every
    ``c_k >= t* - delta`` (the least-violation answer). ``m_star`` is that t*."""
    mean, cov = np.asarray(mean, float), np.asarray(cov, float)
    u_nom, u_min, u_max = (np.asarray(x, float) for x in (u_nom, u_min, u_max))
    box_g = np.vstack([np.eye(2), -np.eye(2)])
    box_h = np.concatenate([u_max, -u_min])

    def solve(with_t, level):
        rows, rhs = _soc_rows(mean, cov, kappa, with_t)
        nv = 2 + int(with_t)
        G = np.vstack([np.hstack([box_g, np.zeros((4, nv - 2))]), *rows])
        h = np.concatenate([box_h, *rhs])
        starts = 4 + np.cumsum([0] + [len(r) for r in rows[:-1]])
        if not with_t:  # c_k >= level: r . g - level - kappa ||L^T g|| >= 0
            h[starts] -= level / kappa
        cones = [clarabel.NonnegativeConeT(4)] + [clarabel.SecondOrderConeT(len(r)) for r in rows]
        if with_t:
            P, q = sp.csc_matrix((nv, nv)), np.array([0.0, 0.0, -1.0])
        else:
            P, q = sp.csc_matrix(np.eye(2)), -u_nom
        solver = clarabel.DefaultSolver(P, q, sp.csc_matrix(G), h, cones, _settings(1e-9))
        sol = solver.solve()
        return np.asarray(sol.x), str(sol.status)

    x, st_lp = solve(True, 0.0)
    m_star = float(x[2])
    scale = 1.0 + np.abs(mean).max() * (1 + np.abs(np.concatenate([u_min, u_max])).max())
    feasible = m_star >= -feas_tol * scale
    x, status = solve(False, 0.0 if feasible else m_star - 1e-10 * scale)
    return Reference(np.clip(x[:2], u_min, u_max), m_star, bool(feasible), f"{st_lp}/{status}")
