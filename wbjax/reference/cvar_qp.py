"""The CVaR filter by IPOPT through CasADi, on the epigraph NLP (as the paper solves it).

For u in R^m, N barrier samples ``CBC_n(u) = A[n] @ u + b[n]`` and risk level eps in (0, 1)::

    min_{u, gamma, s}  1/2 ||u - u_nom||^2
    s.t.  gamma - 1/(N eps) sum_n s_n >= 0,   s_n >= gamma - CBC_n(u),   s_n >= 0,
          u_min <= u <= u_max,

which is ``min 1/2 ||u - u_nom||^2 s.t. CVaR_eps(A u + b) >= 0`` over the box, since the largest
``gamma - 1/(N eps) sum_n [gamma - c_n]^+`` over gamma is the lower-tail CVaR (Rockafellar-Uryasev).
With K obstacles (A (K, N, m), b (K, N)) there is one such constraint per obstacle, each with its
own ``gamma_k`` and slacks ``s_k``.

When IPOPT does not solve it (it reports the problem infeasible, or fails otherwise), the
least-violation problem is solved with the same machinery::

    max_{u, gamma, s}  gamma - 1/(N eps) sum_n s_n - mu/2 ||u - u_nom||^2   (same s rows, box)

i.e. the box point of largest CVaR, nearest u_nom among ties; with K constraints the box point
of largest smallest CVaR, ``max t - mu/2 ||u - u_nom||^2 s.t. t <= gamma_k - 1/(N eps) sum_n
s_kn`` (one epigraph variable t); ``mu = 1e-6 s / |h|^2`` (h the box
half-widths, s the rows' mean half-range over the box) makes the maximiser unique and moves the
CVaR by at most about 1e-6 s. If that maximum is >= -tol the problem was feasible after all and
the QP is re-solved from the maximiser.

The NLPs are built once per (K, N, m, tol) and cached, so repeated calls measure solves, not symbol
construction. IPOPT prints nothing.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from wbjax.rt.cvar_qp import QPSolution, check_inputs, cvar

__all__ = ["ReferenceSolution", "solve_ipopt", "cvar_sorted"]

_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


ReferenceSolution = QPSolution
"""IPOPT's answer, in the vehicle path's result type. Fields: u (box-clipped); gamma (IPOPT's);
cvar (exact, at u); feasible (``cvar >= -tol_abs``); converged (IPOPT reported success on the
problem returned); iters (IPOPT iterations, all solves); residual (``max(0, -cvar)``); status
(IPOPT's ``return_status`` of the last solve, prefixed ``"least-violation: "`` for that problem).
"""

cvar_sorted = cvar
"""Exact lower-tail CVaR of samples (the vehicle path's; re-exported for compatibility)."""


_SOLVERS: dict[tuple[int, int, int, float, str], ca.Function] = {}


def _solver(n: int, m: int, tol: float, kind: str, k: int = 1) -> ca.Function:
    """IPOPT on the epigraph NLP (``kind="qp"``) or the least-violation NLP (``"maxcvar"``).

    x = (u (m), gamma (K), s (K N)[, t]); parameters p = (A row-major (K N m), b (K N), u_nom
    (m), eps, mu). With K = 1 the least-violation objective is the CVaR itself (no t).
    """
    key = (k, n, m, tol, kind)
    if key in _SOLVERS:
        return _SOLVERS[key]
    with_t = kind != "qp" and k > 1
    x = ca.SX.sym("x", m + k + k * n + int(with_t))
    p = ca.SX.sym("p", k * n * m + k * n + m + 2)
    u, gamma = x[:m], x[m : m + k]
    u_nom = p[k * n * m + k * n : k * n * m + k * n + m]
    eps, mu = p[-2], p[-1]
    F, slack_rows = [], []
    for j in range(k):
        s = x[m + k + j * n : m + k + (j + 1) * n]
        A = ca.reshape(p[j * n * m : (j + 1) * n * m], m, n).T
        b = p[k * n * m + j * n : k * n * m + (j + 1) * n]
        slack_rows.append(s - gamma[j] + ca.mtimes(A, u) + b)  # s_n - gamma + CBC_n(u) >= 0
        F.append(gamma[j] - ca.sum1(s) / (n * eps))
    if kind == "qp":
        f = 0.5 * ca.sumsqr(u - u_nom)
        g = ca.vertcat(*F, *slack_rows)
    elif not with_t:
        f = -F[0] + 0.5 * mu * ca.sumsqr(u - u_nom)
        g = slack_rows[0]
    else:
        t = x[-1]
        f = -t + 0.5 * mu * ca.sumsqr(u - u_nom)
        g = ca.vertcat(*(F_j - t for F_j in F), *slack_rows)
    opts = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": tol,
        "ipopt.dual_inf_tol": tol,  # absolute (unscaled) stopping tests, not only the scaled one
        "ipopt.constr_viol_tol": tol,
        "ipopt.compl_inf_tol": tol,
        "ipopt.max_iter": 3000,
        "ipopt.hessian_constant": "yes",
        "ipopt.jac_c_constant": "yes",
        "ipopt.jac_d_constant": "yes",
    }
    name = f"cvar_{kind}_{n}" if k == 1 else f"cvar_{kind}_{k}x{n}"
    solver = ca.nlpsol(name, "ipopt", {"x": x, "p": p, "f": f, "g": g}, opts)
    _SOLVERS[key] = solver
    return solver


def _run(solver, x0, p, lbx, ubx, n_g):
    out = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=np.zeros(n_g), ubg=np.full(n_g, np.inf))
    st = solver.stats()
    return np.asarray(out["x"]).ravel(), st["return_status"], int(st.get("iter_count", 0))


def _min_cvar(A: np.ndarray, b: np.ndarray, u: np.ndarray, eps: float) -> tuple[float, int]:
    """The smallest exact CVaR over the K constraints at u, and which constraint it is."""
    values = [cvar_sorted(A_k @ u + b_k, eps) for A_k, b_k in zip(A, b, strict=True)]
    j = int(np.argmin(values))
    return values[j], j


def solve_ipopt(
    A: np.ndarray,
    b: np.ndarray,
    u_nom: np.ndarray,
    eps: float,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    tol: float = 1e-12,
    feas_tol: float = 1e-7,
) -> ReferenceSolution:
    """Solve the CVaR filter with IPOPT (see the module docstring for the maths).

    Args:
      A: (N, m) rows, b: (N,) (one constraint) or A (K, N, m), b (K, N) (one per obstacle);
        u_nom: (m,), eps in (0, 1), u_min <= u_max: (m,) box.
      tol: IPOPT's ``tol`` (also its absolute dual, constraint and complementarity tolerances).
        1e-12 by default: at 1e-9 IPOPT stops with complementarity ``y_n slack_n ~ 1e-9`` on
        nearly active rows, multipliers y ~ 1e-6 survive and move u by up to 4e-4 (measured on
        the test corpus); at 1e-12 u is within about 3e-6 of the exact solution, for about the
        same number of iterations.
      feas_tol: ``feasible`` iff the smallest exact CVaR at u is >= -feas_tol * (1 + max |b| +
        max_n |A_n| . max(|u_min|, |u_max|)) (the largest over the constraints).

    Returns:
      ``cvar`` is the smallest CVaR at u, ``gamma`` the binding constraint's IPOPT gamma.

    Raises:
      ValueError: on bad shapes, eps outside (0, 1), u_min > u_max or non-finite input.
    """
    A, b, u_nom, eps, u_min, u_max = check_inputs(A, b, u_nom, eps, u_min, u_max)
    if A.ndim == 2:
        A, b = A[None], b[None]
    k, n, m = A.shape
    bound = np.maximum(np.abs(u_min), np.abs(u_max))
    tol_abs = feas_tol * max(
        1.0 + np.abs(b_k).max() + (np.abs(A_k) @ bound).max() for A_k, b_k in zip(A, b, strict=True)
    )
    h = (u_max - u_min) / 2.0
    s_c = max(float(np.mean(np.concatenate([np.abs(A_k) @ h for A_k in A]))), 1e-12)
    mu = 1e-6 * s_c / max(float(h @ h), 1e-12)
    p = np.concatenate([A.ravel(), b.ravel(), u_nom, [eps, mu]])
    lbx = np.concatenate([u_min, np.full(k, -np.inf), np.zeros(k * n)])
    ubx = np.concatenate([u_max, np.full(k, np.inf), np.full(k * n, np.inf)])
    with_t = k > 1
    lbx_l = np.concatenate([lbx, [-np.inf]]) if with_t else lbx
    ubx_l = np.concatenate([ubx, [np.inf]]) if with_t else ubx

    def start(u: np.ndarray, t: bool = False) -> np.ndarray:
        gammas, slacks = [], []
        for A_k, b_k in zip(A, b, strict=True):
            c = A_k @ u + b_k
            gamma = float(np.sort(c)[min(int(n * eps), n - 1)])
            gammas.append(gamma)
            slacks.append(np.maximum(gamma - c, 0.0))
        x0 = np.concatenate([u, gammas, *slacks])
        return np.concatenate([x0, [_min_cvar(A, b, u, eps)[0]]]) if t else x0

    n_qp, n_lv = k + k * n, k * n + (k if with_t else 0)
    u0 = np.clip(u_nom, u_min, u_max)
    x, status, iters = _run(_solver(n, m, tol, "qp", k), start(u0), p, lbx, ubx, n_qp)
    converged = status in _OK
    if not converged:
        xl, st_l, it_l = _run(
            _solver(n, m, tol, "maxcvar", k), start(u0, with_t), p, lbx_l, ubx_l, n_lv
        )
        iters += it_l
        u_l = np.clip(xl[:m], u_min, u_max)
        if _min_cvar(A, b, u_l, eps)[0] < -tol_abs:  # infeasible: the least-violation point
            x, status, converged = xl, "least-violation: " + st_l, st_l in _OK
        else:  # feasible after all: re-solve the QP from the maximiser
            x2, st2, it2 = _run(_solver(n, m, tol, "qp", k), start(u_l), p, lbx, ubx, n_qp)
            iters += it2
            x, status, converged = x2, st2, st2 in _OK
    u = np.clip(x[:m], u_min, u_max)
    value, j = _min_cvar(A, b, u, eps)
    return ReferenceSolution(
        u=u,
        gamma=float(x[m + j]),
        cvar=value,
        feasible=bool(value >= -tol_abs),
        converged=bool(converged),
        iters=iters,
        residual=max(0.0, -value),
        status=status,
    )
