"""The references: the corpus and its exact solutions, the LP, and IPOPT (``wbjax.reference``).

* ``cvar_by_sorting`` against the Rockafellar-Uryasev maximum over gamma (brute force over the
  sample values, where the maximum is attained).
* the corpus: kinds in equal shares, the N and eps it promises, determinism, and each instance's
  exact solution certified by an LP that does not use the construction: u_ref is the projection
  of u_nom onto ``C = {u in box : CVaR(A u + b) >= 0}`` iff ``max_{v in C} (u_nom - u_ref) . (v -
  u_ref) <= 0`` (HiGHS on the epigraph form of C; allowance 1e-7 x |u_nom - u_ref| x box size).
* IPOPT on every 7th instance (286 of them, all kinds): within 1e-4 of the exact solution in u
  (interior point at tol 1e-12: measured within 3e-6), cvar field = sorted CVaR, infeasible ones
  flagged with CVaR within 1e-4 x scale of ``max_cvar_over_box``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from qp_corpus import (
    FEASIBLE_KINDS,
    KINDS,
    U_MAX,
    U_MIN,
    cvar_by_sorting,
    make_corpus,
    make_corpus_with_info,
    make_k_corpus,
    max_cvar_over_box,
    min_cvar,
)
from scipy.optimize import linprog

from wbjax.reference.cvar_qp import _SOLVERS, ReferenceSolution, solve_ipopt


@pytest.fixture(scope="module")
def corpus():
    return make_corpus_with_info(0, 2000)


def _ru_brute(c: np.ndarray, eps: float) -> float:
    """max_gamma gamma - 1/(N eps) sum [gamma - c]^+ (piecewise linear: attained at a sample)."""
    return max(float(x - np.maximum(x - c, 0.0).sum() / (c.size * eps)) for x in c)


@pytest.mark.parametrize("n", [1, 2, 3, 7, 10, 100, 333])
@pytest.mark.parametrize("eps", [0.01, 0.05, 0.1, 0.3, 0.5, 0.77])
def test_cvar_by_sorting_is_the_ru_maximum(n, eps):
    c = np.random.default_rng(n).normal(size=n)
    assert cvar_by_sorting(c, eps) == pytest.approx(_ru_brute(c, eps), abs=1e-12)


def test_cvar_by_sorting_special_cases():
    c = np.array([3.0, -1.0, 2.0, 0.5])
    assert cvar_by_sorting(c, 0.1) == -1.0  # N eps < 1: the minimum
    assert cvar_by_sorting(c, 0.5) == pytest.approx((-1.0 + 0.5) / 2)  # N eps = 2
    assert cvar_by_sorting(c, 0.625) == pytest.approx((-1.0 + 0.5 + 0.5 * 2.0) / 2.5)
    assert cvar_by_sorting(c, 0.999) == pytest.approx(
        (-1.0 + 0.5 + 2.0 + (3.996 - 3) * 3.0) / 3.996
    )


def test_max_cvar_over_box_bounds_sampled_points(corpus):
    rng = np.random.default_rng(0)
    for inst, _ in corpus[:50]:
        value, u = max_cvar_over_box(inst.A, inst.b, inst.eps, inst.u_min, inst.u_max)
        assert np.all((u >= inst.u_min) & (u <= inst.u_max))
        pts = rng.uniform(inst.u_min, inst.u_max, size=(200, 2))
        best = max(cvar_by_sorting(inst.A @ p + inst.b, inst.eps) for p in pts)
        assert value >= best - 1e-12


def test_corpus_shape_and_determinism(corpus):
    insts = [inst for inst, _ in corpus]
    kinds = [inst.kind for inst in insts]
    assert {k: kinds.count(k) for k in KINDS} == {k: 400 for k in KINDS}
    ns = np.array([inst.A.shape[0] for inst in insts])
    ne = np.array([inst.A.shape[0] * inst.eps for inst in insts])
    eps = np.array([inst.eps for inst in insts])
    assert ns.min() == 1 and ns.max() <= 400 and {1, 2, 3, 7} <= set(ns.tolist())
    assert np.mean(np.abs(ns - 100) <= 30) >= 0.4
    assert eps.min() >= 0.01 and eps.max() <= 0.5
    assert np.sum(ne < 1) >= 100 and np.sum(np.abs(ne - np.round(ne)) > 1e-6) >= 1000
    assert np.any([not np.array_equal(inst.u_min, U_MIN) for inst in insts])
    # u_nom inside the box for inactive, sometimes outside otherwise (never by > 20% of h)
    for inst in insts:
        h = (inst.u_max - inst.u_min) / 2
        assert np.all(inst.u_nom >= inst.u_min - 0.2 * h) and np.all(
            inst.u_nom <= inst.u_max + 0.2 * h
        )
    outside = [np.any((i.u_nom < i.u_min) | (i.u_nom > i.u_max)) for i in insts]
    assert 0.1 <= np.mean(outside) <= 0.6
    again = make_corpus(0, 30)
    for a, b in zip(again, insts[:30], strict=True):
        assert a.kind == b.kind and np.array_equal(a.A, b.A) and np.array_equal(a.b, b.b)
        assert np.array_equal(a.u_nom, b.u_nom) and a.eps == b.eps
    assert not np.array_equal(make_corpus(1, 1)[0].A, insts[0].A)


def test_corpus_kinds_hold(corpus):
    """The properties each kind promises, checked by sorting (m* by the LP, translation)."""
    for inst, info in corpus:

        def cv(u, inst=inst):
            return cvar_by_sorting(inst.A @ u + inst.b, inst.eps)

        in_box = np.all((inst.u_nom >= inst.u_min) & (inst.u_nom <= inst.u_max))
        if inst.kind == "inactive":
            assert in_box and cv(inst.u_nom) > 0 and np.array_equal(info.u_ref, inst.u_nom)
        elif inst.kind == "active":
            assert cv(inst.u_nom) < 0 and info.on_face == 0 and info.cvar_active
        elif inst.kind == "box_active":
            assert info.on_face >= 1
        elif inst.kind == "near_infeasible":
            assert 1e-3 * info.scale <= info.m_star <= 1e-2 * info.scale * (1 + 1e-9)
        else:
            assert info.m_star <= -1e-3 * info.scale
        if inst.kind in FEASIBLE_KINDS:
            assert cv(info.u_ref) >= -1e-12 * (1 + np.abs(inst.b).max())
            if info.cvar_active:
                assert abs(cv(info.u_ref)) <= 1e-12 * (1 + np.abs(inst.b).max())


def _lp_certificate(inst, u_ref) -> float:
    """max_{v in C} d . (v - u_ref), d = u_nom - u_ref, C = {box, CVaR(A v + b) >= 0} (HiGHS)."""
    n = inst.A.shape[0]
    d = inst.u_nom - u_ref
    cost = np.concatenate([-d, [0.0], np.zeros(n)])
    a_ub = sp.vstack(
        [
            sp.hstack([sp.csr_matrix(-inst.A), np.ones((n, 1)), -sp.identity(n)]),  # gamma - c <= s
            sp.csr_matrix(
                np.concatenate([[0.0, 0.0, -1.0], np.full(n, 1.0 / (n * inst.eps))])[None, :]
            ),  # gamma - sum s / (N eps) >= 0
        ],
        format="csr",
    )
    b_ub = np.concatenate([inst.b, [0.0]])
    bounds = [(lo, hi) for lo, hi in zip(inst.u_min, inst.u_max, strict=True)]
    bounds += [(None, None)] + [(0, None)] * n
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs-ds")
    assert res.status == 0, res.message
    return float(-res.fun - d @ u_ref)


def test_corpus_solutions_are_certified_by_lp(corpus):
    """u_ref is the projection (independent LP certificate) on 400 feasible instances."""
    checked = 0
    for inst, info in corpus[1::5] + corpus[2::5] + corpus[3::5] + corpus[4::5]:
        if inst.kind not in FEASIBLE_KINDS or checked >= 400:
            continue
        checked += 1
        d = inst.u_nom - info.u_ref
        if not np.any(d):
            continue  # u_ref = u_nom: nothing to certify beyond feasibility
        gap = _lp_certificate(inst, info.u_ref)
        size = np.linalg.norm(d) * np.linalg.norm(inst.u_max - inst.u_min)
        assert gap <= 1e-7 * size, (inst.kind, gap, size)
    assert checked == 400


@pytest.fixture(scope="module")
def ipopt_runs(corpus):
    sub = corpus[::7]
    return sub, [
        solve_ipopt(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max) for inst, _ in sub
    ]


def test_ipopt_on_corpus(ipopt_runs):
    sub, sols = ipopt_runs
    assert {inst.kind for inst, _ in sub} == set(KINDS)
    failures = []
    for (inst, info), sol in zip(sub, sols, strict=True):
        assert isinstance(sol, ReferenceSolution)
        bad = []
        exact = cvar_by_sorting(inst.A @ sol.u + inst.b, inst.eps)
        if abs(sol.cvar - exact) > 1e-12 * (1 + np.abs(inst.b).max()):
            bad.append("cvar field")
        if not np.all((sol.u >= inst.u_min) & (sol.u <= inst.u_max)):
            bad.append("outside box")
        if not sol.converged or sol.residual != max(0.0, -sol.cvar):
            bad.append(f"status {sol.status}")
        if inst.kind in FEASIBLE_KINDS:
            if np.max(np.abs(sol.u - info.u_ref)) > 1e-4 or not sol.feasible:
                bad.append(f"u err {np.max(np.abs(sol.u - info.u_ref)):.1e}, {sol.feasible}")
        else:
            value, _ = max_cvar_over_box(inst.A, inst.b, inst.eps, inst.u_min, inst.u_max)
            if sol.feasible or abs(value - sol.cvar) > 1e-4 * info.scale:
                bad.append(f"cvar {sol.cvar} vs max {value}")
            if not sol.status.startswith("least-violation"):
                bad.append(sol.status)
        if bad:
            failures.append((inst.kind, inst.A.shape[0], inst.eps, bad))
    assert not failures, failures[:10]


def test_ipopt_agrees_with_cutting_planes(ipopt_runs):
    from wbjax.rt.cvar_qp import solve as rt_solve

    sub, sols = ipopt_runs
    for (inst, _), sol in zip(sub, sols, strict=True):
        fast = rt_solve(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        assert fast.feasible == sol.feasible
        if fast.feasible:
            assert np.max(np.abs(fast.u - sol.u)) <= 1e-4


def test_ipopt_cache_and_single_sample():
    a, b0 = np.array([[0.5, 12.0]]), np.array([-2.0])
    u_nom = np.array([0.2, 0.05])
    sol = solve_ipopt(a, b0, u_nom, 0.05, U_MIN, U_MAX)
    u_star = u_nom + (-(a[0] @ u_nom + b0[0]) / (a[0] @ a[0])) * a[0]
    assert np.max(np.abs(sol.u - u_star)) <= 1e-6 and sol.feasible
    built = len(_SOLVERS)
    solve_ipopt(a, b0 + 0.1, u_nom, 0.2, U_MIN, U_MAX)
    assert len(_SOLVERS) == built  # same N: no new NLP


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(b=np.zeros(4)), "b must have shape"),
        (dict(eps=1.0), "eps must lie in"),
        (dict(u_min=np.array([1.0, 0.0]), u_max=np.array([0.0, 1.0])), "u_min must be <= u_max"),
        (dict(A=np.array([[1.0, np.nan]] * 3)), "A must be finite"),
    ],
)
def test_ipopt_bad_input_raises(change, match):
    good = dict(
        A=np.ones((3, 2)), b=np.zeros(3), u_nom=np.zeros(2), eps=0.1, u_min=U_MIN, u_max=U_MAX
    )
    with pytest.raises(ValueError, match=match):
        solve_ipopt(**{**good, **change})


def test_k1_equals_main_bit_for_bit(ipopt_runs):
    """K = 1 through the K-constraint NLPs gives main's bits (tests/data/make_k1_golden.py, main
    at 4a784e6) on every 7th corpus instance; and a (1, N, 2) call builds no other NLP."""
    golden = np.load(Path(__file__).parent / "data" / "k1_golden.npz")
    sub, sols = ipopt_runs
    for f in ("u", "gamma", "cvar", "feasible", "converged", "iters", "residual", "status"):
        got = np.array([getattr(s, f) for s in sols])
        np.testing.assert_array_equal(got, golden[f"ipopt_{f}"], err_msg=f)
    for r in (0, 1, 3):
        inst = sub[r][0]
        again = solve_ipopt(inst.A[None], inst.b[None], inst.u_nom, inst.eps, inst.u_min,
                            inst.u_max)  # fmt: skip
        np.testing.assert_array_equal(again.u, sols[r].u)
        assert again.status == sols[r].status


def test_ipopt_with_k_constraints():
    """IPOPT on the K-constraint epigraph NLP, every 19th instance of the K corpus (64, every
    kind, K = 2..4): u within 1e-4 of Clarabel's (tests/data/k_reference.npz), infeasible ones
    flagged with the smallest CVaR equal to the LP's maximum to 1e-4 x scale."""
    ref = np.load(Path(__file__).parent / "data" / "k_reference.npz")
    corpus = make_k_corpus(0, 1200)
    kinds = set()
    for r in range(0, len(corpus), 19):
        inst, info = corpus[r]
        sol = solve_ipopt(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        kinds.add((inst.kind, inst.A.shape[0]))
        assert sol.converged, (r, sol.status)
        assert np.max(np.abs(sol.u - ref["u"][r])) <= 1e-4, (r, inst.kind, sol.status)
        assert sol.feasible == bool(ref["feasible"][r]), r
        value, _ = min_cvar(inst.A, inst.b, inst.eps, sol.u)
        assert sol.cvar == value
        if not sol.feasible:
            assert sol.status.startswith("least-violation")
            assert abs(value - info.m_star) <= 1e-4 * info.scale, r
    assert len(kinds) >= 15
