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

from pathlib import Path
from typing import NamedTuple

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from k_reference import gauss_filter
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


_BARRIER_MOMENTS = jax.jit(gauss_cbf.barrier_moments)  # one compilation for every case


def _moments(c):
    jparams = BarrierParams(*(jnp.asarray(x, jnp.float64) for x in PARAMS))
    m, C = _BARRIER_MOMENTS(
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


# the batch filter (shared by the tests below: one compilation each); SHORT: one Kelley step, so
# that the Newton polish finishes most feasible solves (with the default budget Kelley certifies
# every feasible instance here by itself)
SHORT = gauss_cbf.GaussOptions(iters=1)
_SOLVE = jax.jit(jax.vmap(lambda m, c, u, e: gauss_cbf.solve_gaussian_cvar(m, c, u, e, LO, HI)))
_SOLVE_SHORT = jax.jit(
    jax.vmap(lambda m, c, u, e: gauss_cbf.solve_gaussian_cvar(m, c, u, e, LO, HI, options=SHORT))
)


def test_filter_matches_ipopt(ipopt):
    qp, lv, cfun = ipopt
    rng = np.random.default_rng(0)
    cases = [_case(rng) for _ in range(200)]
    moments = [_moments(c) for c in cases]
    M = np.stack([m for m, _ in moments])
    C = np.stack([c for _, c in moments])
    U = np.stack([c["u_nom"] for c in cases])
    E = np.array([c["eps"] for c in cases])
    sol = jax.device_get(_SOLVE(M, C, U, E))
    sol_short = jax.device_get(_SOLVE_SHORT(M, C, U, E))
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
            if sol_short.iters[i] == SHORT.iters:  # Kelley stopped short: polished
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


def test_k1_equals_main_bit_for_bit():
    """K = 1 through the K-constraint filter gives main's bits (tests/data/make_k1_golden.py,
    main at 4a784e6) on the 200 cases above: default and one-Kelley-step options in float64 (the
    compiled filters above), the default in float32, and (1, 3) / (1, 3, 3) inputs with active =
    [True]."""
    golden = np.load(Path(__file__).parent / "data" / "k1_golden.npz")
    args = [golden[f"gauss_in_{x}"] for x in ("mean", "cov", "u", "eps")]

    def one_axis(m, c, u, e):
        return gauss_cbf.solve_gaussian_cvar(
            m[None], c[None], u, e, LO, HI, active=jnp.array([True])
        )

    runs = [
        ("gauss64", _SOLVE, jnp.float64),
        ("gauss164", _SOLVE_SHORT, jnp.float64),
        ("gauss32", _SOLVE, jnp.float32),
        ("gauss64", jax.jit(jax.vmap(one_axis)), jnp.float64),
    ]
    for tag, fn, dtype in runs:
        sol = jax.device_get(fn(*(jnp.asarray(x, dtype) for x in args)))
        for f in ("u", "gamma", "cvar", "feasible", "converged", "iters", "residual"):
            got = np.asarray(getattr(sol, f))
            np.testing.assert_array_equal(got, golden[f"{tag}_{f}"], err_msg=f"{tag} {f}")


# ---------------------------------------------------------------------------------------------
# K constraints (one per obstacle): 200 scenes of 2..4 obstacles around one AV, padded to K = 4
# (the extra constraints violated garbage, switched off with `active`), against IPOPT on
# ``min 1/2||u - u_nom||^2 s.t. c_k(u) >= 0 (every k), box`` and, where IPOPT finds it infeasible,
# on the least-violation problem ``max t s.t. c_k(u) >= t`` (the same tolerances as above:
# feasible, objective to 1e-7 (1 + f relative), u to 1e-3, every c_k >= -1e-7; infeasible, the
# largest smallest c_k to 1e-6). Clarabel on the second-order-cone form (tests/k_reference.py)
# agrees where it reports Solved (it stalls at "AlmostSolved" on some rank-2 covariances).

K_PAD = 4


def _k_scenes(n=200, seed=7):
    """Scenes of 2..4 obstacles (positions, velocities, covariances as _case) around one AV."""
    rng = np.random.default_rng(seed)
    egos, counts, obstacles = [], [], []
    for _ in range(n):
        egos.append(_case(rng))
        counts.append(int(rng.integers(2, K_PAD + 1)))
        obstacles += [{**egos[-1], **{f: _case(rng)[f] for f in ("o", "v_o", "S")}}
                      for _ in range(counts[-1])]  # fmt: skip
    stack = {f: jnp.asarray(np.stack([c[f] for c in obstacles])) for f in obstacles[0]}
    moments = jax.jit(jax.vmap(_moments_traced))(stack)
    M, C = (np.asarray(x) for x in moments)
    ends = np.cumsum(counts)
    return [(M[e - k : e], C[e - k : e], ego["u_nom"], ego["eps"])
            for ego, k, e in zip(egos, counts, ends, strict=True)]  # fmt: skip


def _moments_traced(c):
    jparams = BarrierParams(*(jnp.asarray(x, jnp.float64) for x in PARAMS))
    return gauss_cbf.barrier_moments(
        jnp.zeros(2), c["gps_std"], c["o"], c["S"], c["psi"], c["v"], c["v_o"], jparams,
        jnp.asarray(2.7), c["u_nom"][1],
    )  # fmt: skip


@pytest.fixture(scope="module")
def k_scenes():
    scenes = _k_scenes()
    M = np.zeros((len(scenes), K_PAD, 3))
    C = np.tile(np.eye(3), (len(scenes), K_PAD, 1, 1))
    act = np.zeros((len(scenes), K_PAD), bool)
    M[:, :, 2] = -100.0  # garbage: violated everywhere
    for i, (m, c, _, _) in enumerate(scenes):
        M[i, : len(m)], C[i, : len(m)], act[i, : len(m)] = m, c, True
    U = np.stack([s[2] for s in scenes])
    E = np.array([s[3] for s in scenes])
    return scenes, (M, C, U, E, act)


_SOLVE_K = jax.jit(
    jax.vmap(lambda m, c, u, e, a: gauss_cbf.solve_gaussian_cvar(m, c, u, e, LO, HI, active=a))
)


def _ipopt_k(k):
    """IPOPT on the K-constraint SOC filter and on its least-violation problem."""
    u, t, p = ca.SX.sym("u", 2), ca.SX.sym("t"), ca.SX.sym("p", 12 * k + 3)
    u_nom, kappa = p[12 * k : 12 * k + 2], p[12 * k + 2]
    g = ca.vertcat(u, 1)
    cs = []
    for j in range(k):
        mean, cov = p[3 * j : 3 * j + 3], ca.reshape(p[3 * k + 9 * j : 3 * k + 9 * j + 9], 3, 3)
        cs.append(ca.dot(mean, g) - kappa * ca.sqrt(ca.mtimes([g.T, cov, g]) + 1e-30))
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-12,
            "ipopt.bound_relax_factor": 0.0, "ipopt.constr_viol_tol": 1e-12}  # fmt: skip
    f = 0.5 * ca.sumsqr(u - u_nom)
    qp = ca.nlpsol(f"qp{k}", "ipopt", {"x": u, "p": p, "f": f, "g": ca.vertcat(*cs)}, opts)
    x = ca.vertcat(u, t)
    lv_g = ca.vertcat(*(c - t for c in cs))
    lv = ca.nlpsol(f"lv{k}", "ipopt", {"x": x, "p": p, "f": -t + 1e-9 * f, "g": lv_g}, opts)
    return qp, lv


def test_k_constraints_match_ipopt(k_scenes):
    scenes, args = k_scenes
    sol = jax.device_get(_SOLVE_K(*args))
    kappa = np.asarray(gauss_cbf.gaussian_cvar_factor(jnp.asarray(args[3])))
    nlps = {k: _ipopt_k(k) for k in range(2, K_PAD + 1)}
    n_feasible = n_infeasible = n_two = n_clarabel = 0
    for i, (m, c, u_nom, _) in enumerate(scenes):
        k = len(m)
        qp, lv = nlps[k]
        p = np.concatenate([m.ravel(), *(ck.ravel(order="F") for ck in c), u_nom, [kappa[i]]])
        x0 = np.clip(u_nom, LO, HI)
        r = qp(x0=x0, p=p, lbx=LO, ubx=HI, lbg=0.0, ubg=np.inf)
        if qp.stats()["return_status"] in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
            ref = _Ref(np.asarray(r["x"]).ravel(), np.nan, True)
        else:
            r = lv(x0=np.append(x0, -1e3), p=p, lbx=np.append(LO, -np.inf),
                   ubx=np.append(HI, np.inf), lbg=0.0, ubg=np.inf)  # fmt: skip
            ref = _Ref(np.asarray(r["x"]).ravel()[:2], float(np.asarray(r["x"]).ravel()[2]), False)
        clar = gauss_filter(m, c, u_nom, kappa[i], LO, HI)
        if clar.status.endswith("/Solved"):  # the second reference, where it is sure
            n_clarabel += 1
            assert clar.feasible == ref.feasible, i
            np.testing.assert_allclose(clar.u, ref.u, atol=1e-3)
        values = np.array(
            [_c_numpy(sol.u[i], mk, ck, kappa[i]) for mk, ck in zip(m, c, strict=True)]
        )
        assert abs(values.min() - sol.cvar[i]) < 1e-9, i  # cvar: the smallest c_k at u
        assert bool(sol.feasible[i]) == ref.feasible, i
        if ref.feasible:
            n_feasible += 1
            f_ref = 0.5 * np.sum((ref.u - u_nom) ** 2)
            f_ours = 0.5 * np.sum((sol.u[i] - u_nom) ** 2)
            assert abs(f_ours - f_ref) <= 1e-7 * (1.0 + f_ref), i
            assert values.min() >= -1e-7, i
            np.testing.assert_allclose(sol.u[i], ref.u, atol=1e-3)
            n_two += int(np.sum(np.abs(values) < 1e-6) >= 2)
        else:
            n_infeasible += 1
            assert abs(ref.m_star - values.min()) < 1e-6, i
    assert n_feasible > 80 and n_infeasible > 10 and n_two >= 5  # every regime is exercised
    assert n_clarabel > 150
    assert np.mean(sol.converged) >= 0.99
    # switching constraints off is traced (no recompilation) and drops them: the one-constraint
    # filter's answers (to its accuracy: K = 4 holds more cuts, so Kelley's path differs)
    first = args[4].copy()
    first[:, 1:] = False
    sol1 = jax.device_get(_SOLVE_K(*args[:4], first))
    one = jax.device_get(_SOLVE(*(x[:, 0] for x in args[:2]), *args[2:4]))
    np.testing.assert_array_equal(sol1.feasible, one.feasible)
    f1, f0 = (0.5 * np.sum((x - args[2]) ** 2, axis=1) for x in (sol1.u, one.u))
    feas = one.feasible
    assert np.all(np.abs(f1 - f0)[feas] <= 1e-7 * (1 + f0[feas]))
    np.testing.assert_allclose(sol1.u, one.u, atol=1e-3)
    assert _SOLVE_K._cache_size() == 1


class _Ref(NamedTuple):
    u: np.ndarray
    m_star: float
    feasible: bool


def _c_numpy(u, mean, cov, kappa):
    g = np.array([u[0], u[1], 1.0])
    return float(mean @ g - kappa * np.sqrt(max(g @ cov @ g, 0.0)))


# ---------------------------------------------------------------------------------------------
# The compact steps (issue 20): under vmap a Kelley step projects only for the members still
# stepping and maximises only where box ∩ cuts is empty (gauss_cbf._unless). The results are
# main's bits: every QPSolution field of main's code before the change
# (tests/data/make_gauss_k_golden.py, main at 2a8f8d9) on random and adversarial instances with
# K = 3 and 9 (float64; K = 9 in float32 too), batched (jit(vmap)) and one at a time (jit); a
# member's result does not depend on where it stands in its batch (the compact steps gather
# members in chunks). bench/gauss_k.py also checks the compact steps against the plain vmap
# (compact=False) bit for bit on its batches (K = 3, 9, 27).

GAUSS_K = np.load(Path(__file__).parent / "data" / "gauss_k_golden.npz")
FIELDS = ("u", "gamma", "cvar", "feasible", "converged", "iters", "residual")


def _solve_k(options=gauss_cbf.DEFAULT_GAUSS):
    def one(m, c, u, e, a):
        return gauss_cbf.solve_gaussian_cvar(m, c, u, e, LO, HI, active=a, options=options)

    return one


_RULE = jax.jit(jax.vmap(_solve_k()))
_ONE = jax.jit(_solve_k())


def _golden_k(k, dtype):
    args = [jnp.asarray(GAUSS_K[f"k{k}_in_{f}"], dtype) for f in ("mean", "cov", "u", "eps")]
    return (*args, jnp.asarray(GAUSS_K[f"k{k}_in_active"]))


def _assert_golden(sol, k, tag, rows=slice(None)):
    for f in FIELDS:
        got = np.asarray(getattr(sol, f))
        np.testing.assert_array_equal(got, GAUSS_K[f"k{k}_{tag}_{f}"][rows], err_msg=f"K={k} {f}")


@pytest.mark.parametrize("k", [3, 9])
def test_compact_steps_give_mains_bits(k):
    args = _golden_k(k, jnp.float64)
    sol = jax.device_get(_RULE(*args))
    _assert_golden(sol, k, "64")
    # the paths are exercised: safe u_nom (no step), members still stepping after others
    # stopped, infeasible ones (the maximiser)
    iters, feasible = np.asarray(sol.iters), np.asarray(sol.feasible)
    assert np.sum(iters == 0) >= 3 and np.sum(iters > 2) >= 3 and np.sum(~feasible) >= 3
    # each member's result does not depend on where it stands in its batch
    rev = jax.device_get(_RULE(*(x[::-1] for x in args)))
    _assert_golden(rev, k, "64", slice(None, None, -1))
    if k == 9:  # main's bits one at a time (jit alone; one K: it is one more compilation)
        for j, i in enumerate(range(0, len(args[0]), 7)):
            _assert_golden(jax.device_get(_ONE(*(x[i] for x in args))), k, "one64", j)
        _assert_golden(jax.device_get(_RULE(*_golden_k(k, jnp.float32))), k, "32")
