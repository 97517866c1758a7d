"""The CVaR filter by IPOPT through CasADi, on the epigraph NLP (as the paper solves it).

For u in R^m, N barrier samples ``CBC_n(u) = A[n] @ u + b[n]`` and risk level eps in (0, 1)::

    min_{u, gamma, s}  1/2 ||u - u_nom||^2
    s.t.  gamma - 1/(N eps) sum_n s_n >= 0,   s_n >= gamma - CBC_n(u),   s_n >= 0,
          u_min <= u <= u_max,

which is ``min 1/2 ||u - u_nom||^2 s.t. CVaR_eps(A u + b) >= 0`` over the box, since the largest
``gamma - 1/(N eps) sum_n [gamma - c_n]^+`` over gamma is the lower-tail CVaR (Rockafellar-Uryasev).

When IPOPT does not solve it (it reports the problem infeasible, or fails otherwise), the
least-violation problem is solved with the same machinery::

    max_{u, gamma, s}  gamma - 1/(N eps) sum_n s_n - mu/2 ||u - u_nom||^2   (same s rows, box)

i.e. the box point of largest CVaR, nearest u_nom among ties; ``mu = 1e-6 s / |h|^2`` (h the box
half-widths, s the rows' mean half-range over the box) makes the maximiser unique and moves the
CVaR by at most about 1e-6 s. If that maximum is >= -tol the problem was feasible after all and
the QP is re-solved from the maximiser.

The NLPs are built once per (N, m, tol) and cached, so repeated calls measure solves, not symbol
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


_SOLVERS: dict[tuple[int, int, float, str], ca.Function] = {}


def _solver(n: int, m: int, tol: float, kind: str) -> ca.Function:
    """IPOPT on the epigraph NLP (``kind="qp"``) or the least-violation NLP (``"maxcvar"``).

    x = (u (m), gamma, s (N)); parameters p = (A row-major (N m), b (N), u_nom (m), eps, mu).
    """
    key = (n, m, tol, kind)
    if key in _SOLVERS:
        return _SOLVERS[key]
    x = ca.SX.sym("x", m + 1 + n)
    p = ca.SX.sym("p", n * m + n + m + 2)
    u, gamma, s = x[:m], x[m], x[m + 1 :]
    A = ca.reshape(p[: n * m], m, n).T
    b = p[n * m : n * m + n]
    u_nom = p[n * m + n : n * m + n + m]
    eps, mu = p[-2], p[-1]
    slack_rows = s - gamma + ca.mtimes(A, u) + b  # s_n - gamma + CBC_n(u) >= 0
    F = gamma - ca.sum1(s) / (n * eps)
    if kind == "qp":
        f = 0.5 * ca.sumsqr(u - u_nom)
        g = ca.vertcat(F, slack_rows)
    else:
        f = -F + 0.5 * mu * ca.sumsqr(u - u_nom)
        g = slack_rows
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
    solver = ca.nlpsol(f"cvar_{kind}_{n}", "ipopt", {"x": x, "p": p, "f": f, "g": g}, opts)
    _SOLVERS[key] = solver
    return solver


def _run(solver, x0, p, lbx, ubx, n_g):
    out = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=np.zeros(n_g), ubg=np.full(n_g, np.inf))
    st = solver.stats()
    return np.asarray(out["x"]).ravel(), st["return_status"], int(st.get("iter_count", 0))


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
      A: (N, m) rows, b: (N,), u_nom: (m,), eps in (0, 1), u_min <= u_max: (m,) box.
      tol: IPOPT's ``tol`` (also its absolute dual, constraint and complementarity tolerances).
        1e-12 by default: at 1e-9 IPOPT stops with complementarity ``y_n slack_n ~ 1e-9`` on
        nearly active rows, multipliers y ~ 1e-6 survive and move u by up to 4e-4 (measured on
        the test corpus); at 1e-12 u is within about 3e-6 of the exact solution, for about the
        same number of iterations.
      feas_tol: ``feasible`` iff the exact CVaR at u is >= -feas_tol * (1 + max |b| + max_n
        |A_n| . max(|u_min|, |u_max|)).

    Raises:
      ValueError: on bad shapes, eps outside (0, 1), u_min > u_max or non-finite input.
    """
    A, b, u_nom, eps, u_min, u_max = check_inputs(A, b, u_nom, eps, u_min, u_max)
    n, m = A.shape
    bound = np.maximum(np.abs(u_min), np.abs(u_max))
    tol_abs = feas_tol * (1.0 + np.abs(b).max() + (np.abs(A) @ bound).max())
    h = (u_max - u_min) / 2.0
    s_c = max(float(np.mean(np.abs(A) @ h)), 1e-12)
    mu = 1e-6 * s_c / max(float(h @ h), 1e-12)
    p = np.concatenate([A.ravel(), b, u_nom, [eps, mu]])
    lbx = np.concatenate([u_min, [-np.inf], np.zeros(n)])
    ubx = np.concatenate([u_max, [np.inf], np.full(n, np.inf)])

    def start(u: np.ndarray) -> np.ndarray:
        c = A @ u + b
        gamma = float(np.sort(c)[min(int(n * eps), n - 1)])
        return np.concatenate([u, [gamma], np.maximum(gamma - c, 0.0)])

    x, status, iters = _run(
        _solver(n, m, tol, "qp"), start(np.clip(u_nom, u_min, u_max)), p, lbx, ubx, n + 1
    )
    converged = status in _OK
    if not converged:
        xl, st_l, it_l = _run(
            _solver(n, m, tol, "maxcvar"), start(np.clip(u_nom, u_min, u_max)), p, lbx, ubx, n
        )
        iters += it_l
        u_l = np.clip(xl[:m], u_min, u_max)
        if cvar_sorted(A @ u_l + b, eps) < -tol_abs:  # infeasible: the least-violation point
            x, status, converged = xl, "least-violation: " + st_l, st_l in _OK
        else:  # feasible after all: re-solve the QP from the maximiser
            x2, st2, it2 = _run(_solver(n, m, tol, "qp"), start(u_l), p, lbx, ubx, n + 1)
            iters += it2
            x, status, converged = x2, st2, st2 in _OK
    u = np.clip(x[:m], u_min, u_max)
    value = cvar_sorted(A @ u + b, eps)
    return ReferenceSolution(
        u=u,
        gamma=float(x[m]),
        cvar=value,
        feasible=bool(value >= -tol_abs),
        converged=bool(converged),
        iters=iters,
        residual=max(0.0, -value),
        status=status,
    )
