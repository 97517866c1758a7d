"""The vehicle path's CVaR filter (``wbjax.rt.cvar_qp``) against solver-independent references.

References (``qp_corpus``): each feasible instance's exact solution is known by construction (the
projection's optimality condition, see that module), the CVaR by a full sort, and the largest
CVaR over the box by HiGHS. Tolerances:

* cutting planes: 1e-7 in u. The method is exact: it stops when the projection onto its outer
  approximation has CVaR >= -1e-9 scale, so u is off by at most about 1e-9 scale / |slope|.
* OSQP with its crossover (``refine=True``): 1e-6 in u (the brief asks 1e-4; the crossover ends on
  the same certificate as the cutting planes).
* OSQP alone (``refine=False``): ADMM on this degenerate LP-like QP is not exact; measured on the
  corpus at the default settings about 98% of feasible instances within 1e-3 of the box
  half-width; the test asks 90% and a median below 1e-6, enough to catch a wrong formulation.
* infeasible instances: CVaR within 1e-4 x scale of ``max_cvar_over_box`` (HiGHS, tolerance
  1e-10), never above it by more than 1e-9 x scale.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from qp_corpus import (
    FEASIBLE_KINDS,
    K_FEASIBLE_KINDS,
    U_MAX,
    U_MIN,
    cvar_by_sorting,
    make_corpus_with_info,
    make_k_corpus,
    max_cvar_over_box,
    min_cvar,
)

from wbjax.rt.cvar_qp import _QP_CACHE, CvarCuts, CvarQP, QPSolution, cvar, solve, solve_cuts


@pytest.fixture(scope="module")
def corpus():
    return make_corpus_with_info(0, 2000)


@pytest.fixture(scope="module")
def lp_max(corpus):
    """max_cvar_over_box for every infeasible instance (index -> value)."""
    return {
        i: max_cvar_over_box(inst.A, inst.b, inst.eps, inst.u_min, inst.u_max)[0]
        for i, (inst, _) in enumerate(corpus)
        if inst.kind == "infeasible"
    }


def _check(inst, info, sol: QPSolution, lp_value, tol_u: float) -> list[str]:
    """Everything a solution must satisfy; returns the failures (empty when fine)."""
    bad = []
    exact = cvar_by_sorting(inst.A @ sol.u + inst.b, inst.eps)
    if not np.all((sol.u >= inst.u_min) & (sol.u <= inst.u_max)):
        bad.append(f"u outside the box: {sol.u}")
    if not np.isfinite([sol.gamma, sol.cvar, sol.residual]).all():
        bad.append("non-finite field")
    if abs(sol.cvar - exact) > 1e-12 * (1.0 + np.abs(inst.A @ sol.u + inst.b).max()):
        bad.append(f"cvar field {sol.cvar} != sorted {exact}")
    if sol.residual != max(0.0, -sol.cvar):
        bad.append("residual != max(0, -cvar)")
    if inst.kind in FEASIBLE_KINDS:
        err = np.max(np.abs(sol.u - info.u_ref))
        if err > tol_u:
            bad.append(f"|u - u_ref| = {err:.2e}")
        if not sol.feasible:
            bad.append(f"flagged infeasible, cvar {sol.cvar:.2e}")
    else:
        if sol.feasible:
            bad.append("infeasible instance flagged feasible")
        if (lp_value - sol.cvar) > 1e-4 * info.scale or sol.cvar > lp_value + 1e-9 * info.scale:
            bad.append(f"cvar {sol.cvar:.6e} vs max over box {lp_value:.6e}")
    return bad


def test_cuts_on_corpus(corpus, lp_max):
    """Module-level ``solve`` (cutting planes, with input checks) on all 2,000 instances."""
    failures, iters = [], []
    for i, (inst, info) in enumerate(corpus):
        sol = solve(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        iters.append(sol.iters)
        bad = _check(inst, info, sol, lp_max.get(i), tol_u=1e-7)
        if not sol.converged or sol.status not in ("optimal", "infeasible"):
            bad.append(f"status {sol.status}, converged {sol.converged}")
        if bad:
            failures.append((i, inst.kind, inst.A.shape[0], bad))
    assert not failures, failures[:10]
    assert max(iters) <= 20  # measured: at most 6 CVaR evaluations


def test_osqp_on_corpus(corpus, lp_max):
    """``CvarQP`` (one per N, reused) on all 2,000: refined answers exact, raw ones close."""
    qps: dict[int, CvarQP] = {}
    failures, raw_err = [], []
    for i, (inst, info) in enumerate(corpus):
        n = inst.A.shape[0]
        qp = qps.setdefault(n, CvarQP(n, U_MIN, U_MAX, warm_start="nominal"))
        sol = qp.solve(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        bad = _check(inst, info, sol, lp_max.get(i), tol_u=1e-6)
        if not sol.converged or not sol.status.endswith("+refined"):
            bad.append(f"status {sol.status}")
        if bad:
            failures.append((i, inst.kind, n, bad))
        if inst.kind in FEASIBLE_KINDS:
            h = (inst.u_max - inst.u_min) / 2.0
            raw_err.append(np.max(np.abs(qp.last_osqp[0] - info.u_ref) / h))
    assert not failures, failures[:10]
    raw_err = np.array(raw_err)
    assert np.mean(raw_err <= 1e-3) >= 0.9, np.mean(raw_err <= 1e-3)
    assert np.median(raw_err) <= 1e-6


def test_osqp_module_level_and_box_override(corpus):
    """``solve(method="osqp")`` and a per-call box on a few instances of each kind."""
    for inst, _ in corpus[:60]:
        sol = solve(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max, method="osqp")
        ref = solve_cuts(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        assert np.max(np.abs(sol.u - ref.u)) <= 1e-6
        assert sol.feasible == ref.feasible
    # one CvarQP built for the default box, called with a narrower one
    inst = next(i for i, _ in corpus if i.kind == "active" and i.A.shape[0] == 100)
    qp = CvarQP(100, U_MIN, U_MAX, refine=False, eps_abs=1e-7, eps_rel=1e-7, max_iter=20000)
    lo, hi = U_MIN / 2, U_MAX / 2
    sol = qp.solve(inst.A, inst.b, inst.u_nom, inst.eps, lo, hi)
    ref = solve_cuts(inst.A, inst.b, inst.u_nom, inst.eps, lo, hi)
    assert np.all((sol.u >= lo) & (sol.u <= hi))
    assert np.max(np.abs(sol.u - ref.u)) <= 1e-4


def _closed_loop(n: int, steps: int, seed: int = 1):
    """Slowly changing instances as at 20 Hz (fresh sample noise each step)."""
    rng = np.random.default_rng(seed)
    h = (U_MAX - U_MIN) / 2
    for t in range(steps):
        a0 = np.array([-1.5 + 0.5 * np.sin(t / 15.0), 18.0 + 6.0 * np.sin(t / 23.0)])
        A = a0 + 0.1 * np.abs(a0) * rng.normal(size=(n, 2))
        level = float(np.abs(a0) @ h) * (0.75 * np.cos(2 * np.pi * t / 50.0) + 0.1)
        b = level - A @ np.array([-1.0, 0.3]) + 0.1 * rng.normal(size=n)
        yield A, b, np.array([0.8 * np.sin(t / 4.0), 0.15 * np.cos(t / 5.5)])


def test_warm_started_solvers_match_cold_on_a_sequence():
    """Warm starts (``CvarCuts``, ``CvarQP`` defaults) give the cold cutting-plane answers."""
    cuts = CvarCuts(U_MIN, U_MAX)
    qp = CvarQP(100, U_MIN, U_MAX)
    kinds = set()
    for A, b, u_nom in _closed_loop(100, 150):
        cold = solve_cuts(A, b, u_nom, 0.05, U_MIN, U_MAX)
        warm = cuts.solve(A, b, u_nom, 0.05)
        viaqp = qp.solve(A, b, u_nom, 0.05)
        assert np.max(np.abs(warm.u - cold.u)) <= 1e-7
        assert np.max(np.abs(viaqp.u - cold.u)) <= 1e-6
        assert warm.feasible == cold.feasible == viaqp.feasible
        kinds.add((cold.feasible, cold.iters == 1))
    assert len(kinds) == 3  # the run crosses slack, active and infeasible steps


@pytest.mark.parametrize("eps", [0.01, 0.3, 0.99])
def test_single_sample_is_a_halfspace_projection(eps):
    """N = 1: CVaR = the single row, so the filter projects onto a halfspace (closed form)."""
    a, b0 = np.array([0.5, 12.0]), -2.0
    u_nom = np.array([0.2, 0.05])  # a . u_nom + b0 = -1.3 < 0
    u_star = u_nom + (-(a @ u_nom + b0) / (a @ a)) * a  # inside the box here
    for method in ("cuts", "osqp"):
        sol = solve(a[None, :], np.array([b0]), u_nom, eps, U_MIN, U_MAX, method=method)
        assert np.max(np.abs(sol.u - u_star)) <= 1e-8, method
        assert sol.feasible and abs(sol.cvar) <= 1e-9
    # infeasible with N = 1: the best box corner
    sol = solve(a[None, :], np.array([-20.0]), u_nom, eps, U_MIN, U_MAX)
    assert not sol.feasible
    np.testing.assert_allclose(sol.u, U_MAX)
    np.testing.assert_allclose(sol.cvar, a @ U_MAX - 20.0)


def test_osqp_general_m():
    """``CvarQP`` handles m != 2 (no crossover there): a 3-input halfspace projection."""
    a = np.array([[1.0, 2.0, -1.0]])
    u_nom = np.zeros(3)
    lo, hi = -np.ones(3), np.ones(3)
    qp = CvarQP(1, lo, hi, eps_abs=1e-8, eps_rel=1e-8, max_iter=20000)
    sol = qp.solve(a, np.array([-1.0]), u_nom, 0.1)
    np.testing.assert_allclose(sol.u, a[0] / 6.0, atol=1e-5)


def test_cvar_matches_sorting():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 7, 100, 401):
        for eps in (0.01, 0.05, 0.1, 1 / 3, 0.5, 0.9):
            c = rng.normal(size=n)
            c[: n // 3] = c[0]  # ties
            assert cvar(c, eps) == pytest.approx(cvar_by_sorting(c, eps), abs=1e-12)


_GOOD = dict(A=np.ones((3, 2)), b=np.zeros(3), u_nom=np.zeros(2), eps=0.1, u_min=U_MIN, u_max=U_MAX)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(A=np.ones(3)), "A must have shape"),
        (dict(A=np.ones((0, 2)), b=np.zeros(0)), "A must have shape"),
        (dict(b=np.zeros(4)), "b must have shape"),
        (dict(u_nom=np.zeros(3)), "u_nom must have shape"),
        (dict(u_min=np.zeros(3)), "u_min must have shape"),
        (dict(eps=0.0), "eps must lie in"),
        (dict(eps=1.0), "eps must lie in"),
        (dict(eps=-0.2), "eps must lie in"),
        (dict(eps=float("nan")), "eps must lie in"),
        (dict(eps="x"), "eps must be a number"),
        (dict(u_min=np.array([1.0, 0.0]), u_max=np.array([0.0, 1.0])), "u_min must be <= u_max"),
        (dict(A=np.array([[1.0, np.nan]] * 3)), "A must be finite"),
        (dict(b=np.array([0.0, np.inf, 0.0])), "b must be finite"),
        (dict(u_nom=np.array([np.nan, 0.0])), "u_nom must be finite"),
        (dict(u_max=np.array([np.inf, 0.5])), "u_max must be finite"),
    ],
)
@pytest.mark.parametrize("method", ["cuts", "osqp"])
def test_bad_input_raises(change, match, method):
    with pytest.raises(ValueError, match=match):
        solve(**{**_GOOD, **change}, method=method)


def test_bad_method_and_dimension():
    with pytest.raises(ValueError, match="method must be"):
        solve(**_GOOD, method="nope")
    with pytest.raises(ValueError, match="needs m = 2"):
        solve(np.ones((3, 3)), np.zeros(3), np.zeros(3), 0.1, -np.ones(3), np.ones(3))


def test_k1_equals_main_bit_for_bit(corpus):
    """K = 1 through the K-constraint twin gives main's bits (tests/data/make_k1_golden.py, main
    at 4a784e6), cuts and osqp on every 10th corpus instance, as (N, 2) and as (1, N, 2). OSQP
    warm-starts from its cached workspace's last solution, so the cache starts empty as it did
    for the golden run, and the solves run in the same order."""
    golden = np.load(Path(__file__).parent / "data" / "k1_golden.npz")
    fields = ("u", "gamma", "cvar", "feasible", "converged", "iters", "residual", "status")
    for axis in (False, True):
        _QP_CACHE.clear()
        for method in ("cuts", "osqp"):
            sols = []
            for inst, _ in corpus[::10]:
                A, b = (inst.A[None], inst.b[None]) if axis else (inst.A, inst.b)
                sols.append(solve(A, b, inst.u_nom, inst.eps, inst.u_min, inst.u_max,
                                  method=method))  # fmt: skip
            for f in fields:
                got = np.array([getattr(s, f) for s in sols])
                np.testing.assert_array_equal(got, golden[f"rt_{method}_{f}"], err_msg=f)
    _QP_CACHE.clear()


# ---------------------------------------------------------------------------------------------
# K constraints: the K corpus (qp_corpus.make_k_corpus, K = 2..4) against Clarabel's answers
# (tests/data/k_reference.npz, checked current in test_cvar_qp.py) and the exact constructions.


@pytest.fixture(scope="module")
def k_corpus():
    return make_k_corpus(0, 1200)


def test_k_cuts_on_corpus(k_corpus):
    """Cutting planes with K constraints: u within 1e-4 of Clarabel's on every instance, within
    1e-7 of the exact construction for the feasible kinds (1e-4 at two-constraint vertices, see
    test_cvar_qp), the smallest CVaR at the least-violation point equal to the LP's maximum to
    1e-8 x scale; as (K, N, 2) and, with an extra violated constraint switched off, (K+1, N, 2)."""
    ref = np.load(Path(__file__).parent / "data" / "k_reference.npz")
    for r, (inst, info) in enumerate(k_corpus):
        sol = solve(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        assert sol.converged and sol.status in ("optimal", "infeasible"), (r, sol.status)
        assert np.max(np.abs(sol.u - ref["u"][r])) <= 1e-4, r
        assert sol.feasible == bool(ref["feasible"][r]), r
        value, _ = min_cvar(inst.A, inst.b, inst.eps, sol.u)
        assert abs(value - sol.cvar) <= 1e-12 * (1 + np.abs(inst.b).max()), r
        if inst.kind in K_FEASIBLE_KINDS:
            tol = 1e-4 if inst.kind == "two_active" else 1e-7
            assert np.max(np.abs(sol.u - info.u_ref)) <= tol, (r, inst.kind)
        else:
            assert abs(value - info.m_star) <= 1e-8 * info.scale, r
        if r % 10 == 0:
            A = np.concatenate([inst.A, np.ones((1, *inst.A.shape[1:]))])
            b = np.concatenate([inst.b, np.full((1, inst.b.shape[1]), -1e3)])
            active = np.arange(len(A)) < len(inst.A)
            off = solve(A, b, inst.u_nom, inst.eps, inst.u_min, inst.u_max, active=active)
            np.testing.assert_array_equal(off.u, sol.u)


def test_k_osqp_on_a_subsample(k_corpus):
    """OSQP on the K-constraint epigraph (with its crossover) on every 10th instance: the cutting
    planes' answers to 1e-6; without the crossover, the ADMM point near them."""
    for r in range(0, len(k_corpus), 10):
        inst, _ = k_corpus[r]
        args = (inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        fast = solve(*args)
        sol = solve(*args, method="osqp")
        assert sol.feasible == fast.feasible, r
        assert np.max(np.abs(sol.u - fast.u)) <= 1e-6, (r, sol.status)
    qp = CvarQP(k_corpus[1][0].A.shape[1], U_MIN, U_MAX, n_constraints=k_corpus[1][0].A.shape[0],
                refine=False, eps_abs=1e-7, eps_rel=1e-7, max_iter=20000)  # fmt: skip
    inst, info = k_corpus[1]
    sol = qp.solve(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
    assert np.max(np.abs(sol.u - info.u_ref)) <= 1e-3


def test_k_no_active_constraint_and_bad_mask():
    A, b = np.ones((2, 3, 2)), np.full((2, 3), -5.0)
    u_nom = np.array([5.0, 0.1])
    sol = solve(A, b, u_nom, 0.1, U_MIN, U_MAX, active=np.array([False, False]))
    np.testing.assert_array_equal(sol.u, np.clip(u_nom, U_MIN, U_MAX))
    assert sol.feasible and sol.cvar == np.inf and sol.status == "optimal"
    with pytest.raises(ValueError, match="active must be"):
        solve(A, b, u_nom, 0.1, U_MIN, U_MAX, active=np.array([1, 0]))
    with pytest.raises(ValueError, match="b must have shape"):
        solve(A, b[:, :2], u_nom, 0.1, U_MIN, U_MAX)
    with pytest.raises(ValueError, match="active needs A"):
        solve(A[0], b[0], u_nom, 0.1, U_MIN, U_MAX, active=np.array([True]))
