"""WB-Gauss-CBF (wbjax.gauss_cbf): the Gaussian CVaR factor, the row moments, the SOC filter.

References, each independent of the code under test:

* ``kappa(eps)``: scipy's normal pdf/ppf and a quadrature of ``z phi(z)`` over the lower tail
  (1e-10: both are double-precision evaluations of the same integral);
* the row moments: central finite differences (step 1e-6 m) of the vehicle path's numpy barrier
  row ``wbjax.rt.cbf.barrier_row``; relative 1e-6 (FD truncation ~1e-10, rounding ~1e-9 / step);
* the filter: IPOPT through CasADi on ``min 1/2||u - u_nom||^2 s.t. mu(u) - kappa sigma(u) >= 0``
  over the box (tol 1e-12), and on the least-violation problem ``max c(u)`` when IPOPT finds it
  infeasible. Feasible: the objectives agree to 1e-7 (1 + f relative) and ours satisfies
  ``c >= -1e-7``; u itself agrees to 1e-3 only, because on some instances the constraint's
  boundary has nearly the curvature of the objective's level circle at the optimum, so u moves
  by ~1e-4 along it for an objective change of 1e-8 (seen: instance with a rank-2 Sigma, as every
  propagated Sigma is: the row depends on p - o only). Infeasible: the maximal ``c`` agrees to
  1e-6. The same feasible checks hold for the Newton polish alone (one Kelley step).
"""

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, stats

from wbjax import gauss_cbf
from wbjax.rt import cbf as rt_cbf
from wbjax.rt.cbf import BarrierParams

LO, HI = np.array([-6.0, -0.5]), np.array([3.0, 0.5])
PARAMS = BarrierParams()


def test_gaussian_cvar_factor_matches_scipy_and_quadrature():
    for eps in (0.01, 0.05, 0.2, 0.5, 0.9):
        z = stats.norm.ppf(eps)
        ref = stats.norm.pdf(z) / eps
        tail, _ = integrate.quad(lambda t: t * stats.norm.pdf(t), -np.inf, z, epsabs=1e-13)
        got = float(gauss_cbf.gaussian_cvar_factor(jnp.asarray(eps, jnp.float64)))
        assert abs(got - ref) < 1e-10
        assert abs(got - (-tail / eps)) < 1e-10


def _case(rng):
    d, ang = rng.uniform(6.5, 25.0), rng.uniform(-1.2, 1.2)
    return dict(
        o=np.array([d * np.cos(ang), d * np.sin(ang)]),
        v_o=np.array([0.0, -4.5]) * rng.uniform(0.0, 1.5),
        psi=rng.uniform(-0.3, 0.3),
        v=rng.uniform(2.0, 10.0),
        gps_std=np.full(2, rng.choice([0.1, 0.5, 1.0])),
        S=np.diag(rng.uniform(0.01, 0.3, 2) ** 2),
        u_nom=np.array([rng.uniform(-6.0, 3.0), rng.uniform(-0.5, 0.5)]),
        eps=float(rng.choice([0.01, 0.05, 0.2, 0.5])),
    )


def _moments(c):
    jparams = BarrierParams(*(jnp.asarray(x, jnp.float64) for x in PARAMS))
    m, C = gauss_cbf.barrier_moments(
        jnp.zeros(2), jnp.asarray(c["gps_std"]), jnp.asarray(c["o"]), jnp.asarray(c["S"]),
        jnp.asarray(c["psi"]), jnp.asarray(c["v"]), jnp.asarray(c["v_o"]), jparams,
        jnp.asarray(2.7), jnp.asarray(c["u_nom"][1]),
    )  # fmt: skip
    return np.asarray(m), np.asarray(C)


def test_row_moments_match_finite_differences_of_the_numpy_row():
    rng = np.random.default_rng(1)
    for _ in range(10):
        c = _case(rng)

        def row(p, o, c=c):
            a, b = rt_cbf.barrier_row(p, c["psi"], c["v"], o, c["v_o"], PARAMS, 2.7, c["u_nom"][1])
            return np.array([a[0], a[1], b])

        p0, h = np.zeros(2), 1e-6
        jp = np.stack([(row(p0 + h * e, c["o"]) - row(p0 - h * e, c["o"])) / (2 * h)
                       for e in np.eye(2)], axis=1)  # fmt: skip
        jo = np.stack([(row(p0, c["o"] + h * e) - row(p0, c["o"] - h * e)) / (2 * h)
                       for e in np.eye(2)], axis=1)  # fmt: skip
        ref_cov = jp @ np.diag(c["gps_std"] ** 2) @ jp.T + jo @ c["S"] @ jo.T
        m, C = _moments(c)
        np.testing.assert_allclose(m, row(p0, c["o"]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(C, ref_cov, rtol=1e-6, atol=1e-6 * np.abs(ref_cov).max())


@pytest.fixture(scope="module")
def ipopt():
    u, p = ca.SX.sym("u", 2), ca.SX.sym("p", 15)
    mean, cov, u_nom, kappa = p[0:3], ca.reshape(p[3:12], 3, 3), p[12:14], p[14]
    g = ca.vertcat(u, 1)
    c = ca.dot(mean, g) - kappa * ca.sqrt(ca.mtimes([g.T, cov, g]) + 1e-30)
    # no bound relaxation (IPOPT's default 1e-8 moves u by ~1e-7 on steep rows)
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
            "ipopt.bound_relax_factor": 0.0, "ipopt.constr_viol_tol": 1e-12}  # fmt: skip
    qp = ca.nlpsol("qp", "ipopt", {"x": u, "p": p, "f": 0.5 * ca.sumsqr(u - u_nom), "g": c}, opts)
    lv = ca.nlpsol("lv", "ipopt", {"x": u, "p": p, "f": -c + 1e-9 * ca.sumsqr(u - u_nom)}, opts)
    return qp, lv, ca.Function("c", [u, p], [c])


def test_filter_matches_ipopt(ipopt):
    qp, lv, cfun = ipopt
    rng = np.random.default_rng(0)
    cases = [_case(rng) for _ in range(200)]
    moments = [_moments(c) for c in cases]
    M = np.stack([m for m, _ in moments])
    C = np.stack([c for _, c in moments])
    U = np.stack([c["u_nom"] for c in cases])
    E = np.array([c["eps"] for c in cases])
    solve = jax.jit(jax.vmap(gauss_cbf.solve_gaussian_cvar, (0, 0, 0, 0, None, None)))
    sol = jax.device_get(solve(M, C, U, E, LO, HI))
    # one Kelley step, so that the Newton polish finishes most feasible solves (with the
    # default budget Kelley certifies every feasible instance here by itself)
    short = gauss_cbf.GaussOptions(iters=1)
    solve_short = jax.jit(
        jax.vmap(lambda *a: gauss_cbf.solve_gaussian_cvar(*a, LO, HI, options=short), (0, 0, 0, 0))
    )
    sol_short = jax.device_get(solve_short(M, C, U, E))
    n_polished = 0
    kappa = np.asarray(gauss_cbf.gaussian_cvar_factor(jnp.asarray(E)))
    n_feasible = n_infeasible = 0
    for i in range(len(cases)):
        p = np.concatenate([M[i], C[i].ravel(order="F"), U[i], [kappa[i]]])
        x0 = np.clip(U[i], LO, HI)
        r = qp(x0=x0, p=p, lbx=LO, ubx=HI, lbg=0.0, ubg=np.inf)
        ours_c = float(cfun(sol.u[i], p))
        assert abs(ours_c - sol.cvar[i]) < 1e-9  # the reported constraint value is c(u)
        if qp.stats()["return_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            n_feasible += 1
            f_ref = 0.5 * np.sum((np.asarray(r["x"]).ravel() - U[i]) ** 2)
            f_ours = 0.5 * np.sum((sol.u[i] - U[i]) ** 2)
            assert bool(sol.feasible[i]), i
            assert abs(f_ours - f_ref) <= 1e-7 * (1.0 + f_ref), i
            assert ours_c >= -1e-7, i
            np.testing.assert_allclose(sol.u[i], np.asarray(r["x"]).ravel(), atol=1e-3)
            if sol_short.iters[i] == short.iters:  # Kelley stopped short: polished
                n_polished += 1
                f_short = 0.5 * np.sum((sol_short.u[i] - U[i]) ** 2)
                assert abs(f_short - f_ref) <= 1e-7 * (1.0 + f_ref), i
                assert float(cfun(sol_short.u[i], p)) >= -1e-7, i
        else:
            n_infeasible += 1
            r = lv(x0=x0, p=p, lbx=LO, ubx=HI)
            assert not bool(sol.feasible[i]), i
            assert abs(-float(r["f"]) - ours_c) < 1e-6, i
    assert n_feasible > 100 and n_infeasible > 10  # both regimes are exercised
    assert n_polished > 20
    assert np.mean(sol.converged) >= 0.99
    # u_nom inside the safe set is returned unchanged
    inside = (sol.cvar > 0) & np.all((U >= LO) & (U <= HI), axis=1)
    inside &= np.all(np.abs(sol.u - U) < 1e-12, axis=1)
    assert inside.sum() > 50
    # the early exits are exercised: a safe u_nom takes no step, a feasible problem stops at
    # the first certified projection (the checks above hold for both)
    assert np.sum(sol.iters == 0) > 50
    assert np.sum(sol.feasible & (sol.iters > 0) & (sol.iters < 16)) > 20
