"""The JAX CVaR-CBF solver against exact references: the corpus's constructed optima, the exact
LP for least violation, sorting for the CVaR, the numpy/OSQP twin, and finite differences.

The corpus has instances of many sizes N; they are padded to one shape with ``sample_mask`` so
the whole corpus is one compiled, vmapped call per dtype.
"""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from k_reference import clarabel_filter, fingerprint
from qp_corpus import (
    FEASIBLE_KINDS,
    K_FEASIBLE_KINDS,
    K_KINDS,
    cvar_by_sorting,
    instance_scale,
    make_corpus_with_info,
    make_k_corpus,
    min_cvar,
)

from wbjax import cvar_qp
from wbjax.rt import cvar_qp as rt_qp

CORPUS = make_corpus_with_info(seed=0, n=2000)


def _padded(dtype):
    n_max = max(inst.A.shape[0] for inst, _ in CORPUS)
    A = np.zeros((len(CORPUS), n_max, 2))
    b = np.zeros((len(CORPUS), n_max))
    mask = np.zeros((len(CORPUS), n_max), bool)
    for r, (inst, _) in enumerate(CORPUS):
        n = inst.A.shape[0]
        A[r, :n], b[r, :n], mask[r, :n] = inst.A, inst.b, True
    stack = lambda f: np.stack([getattr(inst, f) for inst, _ in CORPUS])  # noqa: E731
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return (
        cast(A), cast(b), cast(stack("u_nom")), cast(stack("eps")),
        cast(stack("u_min")), cast(stack("u_max")), jnp.asarray(mask),
    )  # fmt: skip


@functools.cache
def _solve_corpus(dtype):
    batched = jax.jit(
        jax.vmap(lambda A, b, u, e, lo, hi, m: cvar_qp.solve(A, b, u, e, lo, hi, sample_mask=m))
    )
    return jax.tree.map(np.asarray, batched(*_padded(dtype)))


def _kinds():
    return np.array([inst.kind for inst, _ in CORPUS])


@pytest.mark.parametrize("dtype, tol", [(jnp.float64, 1e-4), (jnp.float32, 1e-3)])
def test_feasible_instances_match_exact_optimum(dtype, tol):
    sol = _solve_corpus(dtype)
    feasible = np.isin(_kinds(), FEASIBLE_KINDS)
    u_ref = np.stack([info.u_ref for _, info in CORPUS])
    err = np.max(np.abs(sol.u - u_ref), axis=1)
    assert sol.feasible[feasible].all()
    assert sol.converged[feasible].all()
    assert np.all(err[feasible] <= tol), f"worst u error {err[feasible].max():.3g}"
    if dtype == jnp.float64:  # the method is exact: far inside the contract's 1e-4
        assert err[feasible].max() < 1e-7


@pytest.mark.parametrize("dtype, rtol", [(jnp.float64, 1e-9), (jnp.float32, 1e-4)])
def test_infeasible_instances_return_least_violation(dtype, rtol):
    sol = _solve_corpus(dtype)
    infeasible = _kinds() == "infeasible"
    assert infeasible.sum() > 100
    for r in np.flatnonzero(infeasible):
        inst, info = CORPUS[r]
        assert not sol.feasible[r]
        assert sol.converged[r]
        # info.m_star is the exact LP maximum of the CVaR over the box.
        gap = info.m_star - sol.cvar[r]
        assert -rtol * info.scale <= gap <= rtol * info.scale, (r, gap, info.scale)
        assert np.all(sol.u[r] >= inst.u_min - 1e-6) and np.all(sol.u[r] <= inst.u_max + 1e-6)


def test_cvar_field_equals_sorting():
    sol = _solve_corpus(jnp.float64)
    for r in range(0, len(CORPUS), 7):
        inst, info = CORPUS[r]
        exact = cvar_by_sorting(inst.A @ sol.u[r] + inst.b, inst.eps)
        assert abs(sol.cvar[r] - exact) <= 1e-10 * info.scale


def test_agrees_with_vehicle_path_twin_and_osqp():
    """The numpy cutting planes (vehicle default) and OSQP (its cross-check) on a subsample."""
    sol = _solve_corpus(jnp.float64)
    for r in range(0, len(CORPUS), 20):
        inst, info = CORPUS[r]
        args = (inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        for method in ("cuts", "osqp"):
            twin = rt_qp.solve(*args, method=method)
            assert bool(twin.feasible) == bool(sol.feasible[r])
            if twin.feasible:
                np.testing.assert_allclose(sol.u[r], twin.u, atol=1e-4)
            else:
                assert abs(twin.cvar - sol.cvar[r]) <= 1e-6 * info.scale


def test_iteration_budget_is_respected_and_reported():
    sol = _solve_corpus(jnp.float64)
    opts = cvar_qp.DEFAULT_OPTIONS
    assert sol.iters.min() >= 1 and sol.iters.max() <= 2 * opts.max_iters
    inactive = _kinds() == "inactive"
    assert np.all(sol.iters[inactive] == 1)  # u_nom is certified by its own cut
    assert np.all(sol.residual >= 0) and np.all(np.isfinite(sol.residual))


# ---------------------------------------------------------------------------------------------
# Single-instance behaviour.

LO, HI = jnp.array([-6.0, -0.5]), jnp.array([3.0, 0.5])
_solve = jax.jit(cvar_qp.solve)
_solve_halfspace = jax.jit(cvar_qp.solve_halfspace)


def _instance(seed, n=100, shift=0.0):
    rng = np.random.default_rng(seed)
    row = np.array([rng.normal(), 20 * rng.normal()])
    A = row + rng.normal(size=(n, 2)) * np.array([0.3, 5.0])
    b = rng.normal(size=n) * 5 + shift
    u_nom = np.array([rng.uniform(-6, 3), rng.uniform(-0.5, 0.5)])
    return jnp.asarray(A), jnp.asarray(b), jnp.asarray(u_nom)


def test_no_recompilation_when_eps_or_data_change():
    f = jax.jit(cvar_qp.solve)
    for seed, eps in [(0, 0.05), (1, 0.2), (2, 0.011), (3, 0.5)]:
        A, b, u = _instance(seed, shift=3.0)
        f(A, b, u, jnp.asarray(eps), LO, HI).u.block_until_ready()
    assert f._cache_size() == 1


def test_never_nan_for_extreme_finite_input():
    cases = [
        (jnp.zeros((5, 2)), jnp.full(5, -1.0)),  # constant violated rows: infeasible everywhere
        (jnp.zeros((5, 2)), jnp.full(5, 1.0)),  # constant satisfied rows
        (jnp.ones((3, 2)) * 1e12, jnp.full(3, -1e15)),
        (jnp.array([[1e-30, 0.0]]), jnp.array([-1e-30])),
        (jnp.tile(jnp.array([[1.0, 2.0]]), (50, 1)), jnp.zeros(50)),  # identical rows (ties)
    ]
    for A, b in cases:
        for u_nom in (jnp.zeros(2), jnp.array([1e6, -1e6])):
            for dtype in (jnp.float64, jnp.float32):
                sol = _solve(A.astype(dtype), b.astype(dtype), u_nom.astype(dtype), 0.1, LO, HI)
                for leaf in sol:
                    assert np.all(np.isfinite(np.asarray(leaf))), (A, b, u_nom, sol)
                assert np.all(sol.u >= LO - 1e-6) and np.all(sol.u <= HI + 1e-6)


def test_constant_violated_rows_flag_infeasible():
    sol = _solve(jnp.zeros((5, 2)), jnp.full(5, -1.0), jnp.array([1.0, 0.1]), 0.1, LO, HI)
    assert not sol.feasible and sol.converged
    np.testing.assert_allclose(sol.cvar, -1.0)
    np.testing.assert_allclose(sol.u, [1.0, 0.1])  # every box point ties: the nearest to u_nom


def test_one_row_matches_closed_form_halfspace_projection():
    rng = np.random.default_rng(4)
    for _ in range(50):
        a = jnp.asarray(rng.normal(size=2) * np.array([1.0, 20.0]))
        b = jnp.asarray(rng.normal() * 5)
        u_nom = jnp.asarray([rng.uniform(-1, 2), rng.uniform(-0.2, 0.2)])
        sol = _solve_halfspace(a, b, u_nom, LO, HI)
        same = _solve(a[None], b[None], u_nom, 0.3, LO, HI)
        np.testing.assert_allclose(sol.u, same.u, atol=1e-12)
        viol = a @ u_nom + b
        if viol >= 0:
            np.testing.assert_allclose(sol.u, u_nom, atol=1e-12)
        else:
            proj = u_nom - viol / (a @ a) * a
            if np.all(proj >= LO) and np.all(proj <= HI):
                np.testing.assert_allclose(sol.u, proj, atol=1e-10)
            assert sol.cvar >= -1e-9 or not sol.feasible


def test_warm_start_gives_the_same_answer():
    for seed in range(10):
        A, b, u = _instance(seed, shift=15.0)
        cold = _solve(A, b, u, 0.05, LO, HI)
        warm = jax.jit(cvar_qp.solve)(A, b, u, 0.05, LO, HI, cold.u + 0.01)
        np.testing.assert_allclose(warm.u, cold.u, atol=1e-8)
        assert warm.iters <= cold.iters + 1


def test_mask_equals_dropping_rows():
    A, b, u = _instance(7, n=60, shift=10.0)
    keep = np.arange(60) % 3 != 0
    full = _solve(A[keep], b[keep], u, 0.1, LO, HI)
    masked = jax.jit(cvar_qp.solve)(A, b.at[~keep].set(-1e9), u, 0.1, LO, HI, None, keep)
    np.testing.assert_allclose(masked.u, full.u, atol=1e-9)
    np.testing.assert_allclose(masked.cvar, full.cvar, atol=1e-9)


def test_cvar_function_exact_with_fractional_boundary():
    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 100, 333):
        c = rng.normal(size=n) * 10
        for eps in (0.01, 0.05, 0.137, 0.5, 0.99):
            value, _ = cvar_qp.cvar(jnp.asarray(c), eps)
            assert abs(float(value) - cvar_by_sorting(c, eps)) < 1e-10 * (1 + np.abs(c).max())


# ---------------------------------------------------------------------------------------------
# Gradients: implicit differentiation at the solution vs central finite differences (float64).


def _active_interior_instances():
    """Instances whose solution has the CVaR active and the box inactive (a stable active set)."""
    out = []
    for inst, info in CORPUS:
        if inst.kind != "active" or inst.A.shape[0] < 20:
            continue
        span = inst.u_max - inst.u_min
        if np.all(info.u_ref > inst.u_min + 0.05 * span) and np.all(
            info.u_ref < inst.u_max - 0.05 * span
        ):
            out.append(inst)
        if len(out) == 6:
            break
    return out


N_PAD = 400  # every gradient instance is padded to one shape: one compilation for all


def _u_of(A, b, u_nom, eps, lo, hi, mask):
    return cvar_qp.solve(A, b, u_nom, eps, lo, hi, sample_mask=mask).u


_u_jit = jax.jit(_u_of)
_jac_fwd = jax.jit(jax.jacfwd(_u_of, argnums=(0, 1, 2, 3)))
_jac_rev = jax.jit(jax.jacrev(_u_of, argnums=(0, 1, 2, 3)))


@pytest.mark.parametrize("inst", _active_interior_instances(), ids=lambda i: f"N{i.A.shape[0]}")
def test_gradients_match_finite_differences(inst):
    n = inst.A.shape[0]
    mask = jnp.arange(N_PAD) < n
    A = jnp.zeros((N_PAD, 2)).at[:n].set(inst.A)
    b = jnp.zeros(N_PAD).at[:n].set(inst.b)
    u_nom, eps = jnp.asarray(inst.u_nom), jnp.asarray(inst.eps)
    lo, hi = jnp.asarray(inst.u_min), jnp.asarray(inst.u_max)
    jac = _jac_fwd(A, b, u_nom, eps, lo, hi, mask)
    jac_rev = _jac_rev(A, b, u_nom, eps, lo, hi, mask)
    for fwd, rev in zip(jac, jac_rev, strict=True):
        np.testing.assert_allclose(fwd, rev, atol=1e-10)
    assert np.all(np.asarray(jac[0])[:, n:] == 0) and np.all(np.asarray(jac[1])[:, n:] == 0)
    rng = np.random.default_rng(0)
    h = 1e-6
    directions = [
        rng.normal(size=A.shape) * np.asarray(mask)[:, None],
        rng.normal(size=b.shape) * np.asarray(mask),
        rng.normal(size=2),
        np.array(1.0),
    ]
    for arg, direction in enumerate(directions):
        d = jnp.asarray(direction)
        args_p = [A, b, u_nom, eps]
        args_m = [A, b, u_nom, eps]
        step = h * (inst.eps if arg == 3 else 1.0)
        args_p[arg] = args_p[arg] + step * d
        args_m[arg] = args_m[arg] - step * d
        fd = (_u_jit(*args_p, lo, hi, mask) - _u_jit(*args_m, lo, hi, mask)) / (2 * step)
        analytic = jnp.tensordot(jac[arg], d, axes=d.ndim)
        np.testing.assert_allclose(analytic, fd, rtol=1e-5, atol=1e-7 * (1 + np.abs(fd).max()))
        assert np.abs(analytic).max() > 0  # an active constraint moves u


def test_gradient_flows_to_eps_and_is_nonzero_when_active():
    inst = _active_interior_instances()[0]
    n = inst.A.shape[0]
    mask = jnp.arange(N_PAD) < n
    A = jnp.zeros((N_PAD, 2)).at[:n].set(inst.A)
    b = jnp.zeros(N_PAD).at[:n].set(inst.b)
    jac_eps = _jac_rev(
        A,
        b,
        jnp.asarray(inst.u_nom),
        jnp.asarray(inst.eps),
        jnp.asarray(inst.u_min),
        jnp.asarray(inst.u_max),
        mask,
    )[3]
    g = np.asarray(jac_eps)
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0.0


def test_instance_scale_helper_is_positive():
    inst, _ = CORPUS[0]
    assert instance_scale(inst.A, inst.u_min, inst.u_max) > 0


def test_batched_rule_equals_one_at_a_time_and_keeps_gradients():
    """vmap goes through the compacting batching rule; answers equal unbatched solves, and
    reverse-mode gradients through a vmapped batch (as tuning needs) match per-instance ones."""
    idx = list(range(0, 200, 7))  # a mix of every kind, infeasible included
    insts = [CORPUS[r][0] for r in idx]
    n = max(i.A.shape[0] for i in insts)
    A = jnp.stack([jnp.zeros((n, 2)).at[: i.A.shape[0]].set(i.A) for i in insts])
    b = jnp.stack([jnp.zeros(n).at[: i.A.shape[0]].set(i.b) for i in insts])
    mask = jnp.stack([jnp.arange(n) < i.A.shape[0] for i in insts])
    u_nom = jnp.stack([i.u_nom for i in insts])
    eps = jnp.asarray([i.eps for i in insts])
    lo = jnp.stack([jnp.asarray(i.u_min) for i in insts])
    hi = jnp.stack([jnp.asarray(i.u_max) for i in insts])

    def one(A, b, u, e, lo, hi, m):
        return cvar_qp.solve(A, b, u, e, lo, hi, sample_mask=m)

    batched = jax.jit(jax.vmap(one))(A, b, u_nom, eps, lo, hi, mask)
    single = jax.jit(one)
    for r in range(len(insts)):
        s = single(A[r], b[r], u_nom[r], eps[r], lo[r], hi[r], mask[r])
        np.testing.assert_allclose(batched.u[r], s.u, atol=1e-12)
        assert bool(batched.feasible[r]) == bool(s.feasible)
    assert not batched.feasible.all() and batched.feasible.any()

    def loss(b):
        return jnp.sum(jax.vmap(one)(A, b, u_nom, eps, lo, hi, mask).u ** 2)

    grad_b = jax.jit(jax.grad(loss))(b)

    def loss_one(br, r):
        return jnp.sum(one(A[r], br, u_nom[r], eps[r], lo[r], hi[r], mask[r]).u ** 2)

    grad_one = jax.jit(jax.grad(loss_one))  # one compilation for every r (r is traced)
    for r in range(0, len(insts), 5):
        np.testing.assert_allclose(grad_b[r], grad_one(b[r], r), atol=1e-10)
    assert np.all(np.isfinite(grad_b))


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(A=np.ones((3, 3)), u_nom=np.zeros(3), u_min=-np.ones(3), u_max=np.ones(3)), r"R\^2"),
        (dict(b=np.ones(4)), "b must have shape"),
        (dict(eps=1.5), "eps"),
        (dict(u_nom=np.array([np.nan, 0.0])), "finite"),
        (dict(u_min=np.array([4.0, -0.5])), "u_min must be <= u_max"),
    ],
)
def test_validate_rejects_bad_input_with_a_clear_message(change, message):
    good = dict(
        A=np.ones((3, 2)),
        b=np.zeros(3),
        u_nom=np.zeros(2),
        eps=0.1,
        u_min=np.array([-6.0, -0.5]),
        u_max=np.array([3.0, 0.5]),
    )
    cvar_qp.validate(**good)
    with pytest.raises(ValueError, match=message):
        cvar_qp.validate(**{**good, **change})


def test_batched_rule_with_one_pending_member_first():
    """Regression: member 0 infeasible, the other 39 slack, so the least-violation phase runs on
    one gathered member in a chunk of ceil(40/16) = 3 slots. The unused slots once duplicated
    index 0, and the scatter could keep the stale write: the loop never ended. Now it ends and
    every member equals its one-at-a-time answer (bitwise)."""
    n, batch = 4, 40
    A = jnp.tile(jnp.array([[1.0, 0.0]]), (batch, n, 1))
    b = jnp.full((batch, n), 100.0).at[0].set(-100.0)  # a - 100 >= 0: infeasible in the box
    u_nom = jnp.zeros((batch, 2))
    lo, hi = jnp.array([-6.0, -0.5]), jnp.array([3.0, 0.5])
    batched = jax.jit(jax.vmap(lambda A, b, u: cvar_qp.solve(A, b, u, 0.25, lo, hi)))(A, b, u_nom)
    one = jax.jit(lambda A, b, u: cvar_qp.solve(A, b, u, 0.25, lo, hi))
    assert not bool(batched.feasible[0]) and bool(jnp.all(batched.feasible[1:]))
    assert float(batched.u[0, 0]) == 3.0  # the most acceleration: least violation
    for i in (0, 1, batch - 1):
        ref = one(A[i], b[i], u_nom[i])
        np.testing.assert_array_equal(batched.u[i], ref.u)
        assert bool(batched.feasible[i]) == bool(ref.feasible)


# ---------------------------------------------------------------------------------------------
# K = 1 through the K-constraint solver: the same bits as main's one-constraint solver (golden
# outputs made by tests/data/make_k1_golden.py with main's code at 4a784e6, on the inputs of the
# tests above, so these checks reuse their compiled functions).

GOLDEN = np.load(Path(__file__).parent / "data" / "k1_golden.npz")
FIELDS = ("u", "gamma", "cvar", "feasible", "converged", "iters", "residual")


def _assert_golden(sol, tag):
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(sol, f)), GOLDEN[f"{tag}_{f}"], err_msg=f)


@pytest.mark.parametrize("dtype, tag", [(jnp.float64, "cvar64"), (jnp.float32, "cvar32")])
def test_k1_corpus_equals_main_bit_for_bit(dtype, tag):
    _assert_golden(_solve_corpus(dtype), tag)


def _golden_singles():
    out = []
    for seed in range(10):
        A, b, u = _instance(seed, shift=15.0)
        out.append((A, b, u))
    return out


def test_k1_single_warm_halfspace_and_gradients_equal_main_bit_for_bit():
    cold = [_solve(A, b, u, 0.05, LO, HI) for A, b, u in _golden_singles()]
    _assert_golden(jax.tree.map(lambda *x: np.stack(x), *cold), "single")
    warm = [
        jax.jit(cvar_qp.solve)(A, b, u, 0.05, LO, HI, c.u + 0.01)
        for (A, b, u), c in zip(_golden_singles(), cold, strict=True)
    ]
    _assert_golden(jax.tree.map(lambda *x: np.stack(x), *warm), "singlewarm")
    rng = np.random.default_rng(4)
    half = []
    for _ in range(50):
        a = jnp.asarray(rng.normal(size=2) * np.array([1.0, 20.0]))
        b = jnp.asarray(rng.normal() * 5)
        u_nom = jnp.asarray([rng.uniform(-1, 2), rng.uniform(-0.2, 0.2)])
        half.append(_solve_halfspace(a, b, u_nom, LO, HI))
    _assert_golden(jax.tree.map(lambda *x: np.stack(x), *half), "half")
    for name, fn in (("jacfwd", _jac_fwd), ("jacrev", _jac_rev)):
        jacs = []
        for inst in _active_interior_instances():
            n = inst.A.shape[0]
            mask = jnp.arange(N_PAD) < n
            A = jnp.zeros((N_PAD, 2)).at[:n].set(inst.A)
            b = jnp.zeros(N_PAD).at[:n].set(inst.b)
            args = (inst.u_nom, inst.eps, inst.u_min, inst.u_max)
            jacs.append(fn(A, b, *(jnp.asarray(x) for x in args), mask))
        for arg in range(4):
            got = np.stack([np.asarray(j[arg]) for j in jacs])
            np.testing.assert_array_equal(got, GOLDEN[f"{name}_{arg}"], err_msg=f"{name} {arg}")


def test_k1_explicit_constraint_axis_and_mask_equal_main_bit_for_bit():
    """A (1, N, 2), b (1, N) with active = [True]: the same bits as the (N, 2) call of main."""

    @jax.jit
    def one(A, b, u, active):
        return cvar_qp.solve(A[None], b[None], u, 0.05, LO, HI, active=active)

    sols = [one(A, b, u, jnp.array([True])) for A, b, u in _golden_singles()]
    _assert_golden(jax.tree.map(lambda *x: np.stack(x), *sols), "single")
    off = one(*_golden_singles()[0], jnp.array([False]))  # no active constraint: u_nom, clipped
    np.testing.assert_array_equal(off.u, jnp.clip(_golden_singles()[0][2], LO, HI))
    assert bool(off.feasible) and bool(off.converged) and float(off.cvar) == np.inf
    assert one._cache_size() == 1  # the mask is traced


# ---------------------------------------------------------------------------------------------
# K constraints (one per obstacle): the K corpus (tests/qp_corpus.py, K = 2..4, 1,200 instances,
# every kind feasible and infeasible) against Clarabel on the epigraph form (tests/k_reference.py;
# answers stored by tests/data/make_k_reference.py, a subsample re-solved live) and against the
# corpus's exact constructions. The corpus is padded to K = 4 constraints (the extra ones filled
# with violated garbage rows and switched off with `active`) and N = 200 samples (sample_mask):
# one compilation per dtype.

K_CORPUS = make_k_corpus(0, 1200)
K_REF = np.load(Path(__file__).parent / "data" / "k_reference.npz")
K_PAD, N_PAD_K = 4, 200


def _k_padded(dtype, corpus=K_CORPUS):
    size = len(corpus)
    A = np.zeros((size, K_PAD, N_PAD_K, 2))
    b = np.zeros((size, K_PAD, N_PAD_K))
    mask = np.zeros((size, K_PAD, N_PAD_K), bool)
    active = np.zeros((size, K_PAD), bool)
    rng = np.random.default_rng(0)
    for r, (inst, _) in enumerate(corpus):
        k, n, _ = inst.A.shape
        A[r, :k, :n], b[r, :k, :n], mask[r, :, :n], active[r, :k] = inst.A, inst.b, True, True
        A[r, k:] = 10.0 * rng.normal(size=(K_PAD - k, N_PAD_K, 2))  # switched-off garbage:
        b[r, k:] = -1e3  # violated everywhere in the box, so a leak would show
    stack = lambda f: np.stack([getattr(inst, f) for inst, _ in corpus])  # noqa: E731
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return (
        cast(A), cast(b), cast(stack("u_nom")), cast(stack("eps")), cast(stack("u_min")),
        cast(stack("u_max")), jnp.asarray(mask), jnp.asarray(active),
    )  # fmt: skip


def _k_solve(A, b, u, e, lo, hi, m, a):
    return cvar_qp.solve(A, b, u, e, lo, hi, sample_mask=m, active=a)


@functools.cache
def _solve_k_corpus(dtype):
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(_k_solve))(*_k_padded(dtype)))


def _k_kinds():
    return np.array([inst.kind for inst, _ in K_CORPUS])


def test_k_corpus_shape_and_reference_file_are_current():
    kinds = _k_kinds()
    ks = np.array([inst.A.shape[0] for inst, _ in K_CORPUS])
    assert len(K_CORPUS) >= 1000 and set(ks) == {2, 3, 4}
    assert {k: int(np.sum(kinds == k)) for k in K_KINDS} == {k: 200 for k in K_KINDS}
    assert str(K_REF["fingerprint"]) == fingerprint(K_CORPUS)  # stored answers: this corpus's
    assert np.array_equal(K_REF["feasible"], kinds != "infeasible")
    for r in range(0, len(K_CORPUS), 40):  # Clarabel again, live
        inst, _ = K_CORPUS[r]
        ref = clarabel_filter(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max)
        np.testing.assert_allclose(ref.u, K_REF["u"][r], rtol=0, atol=1e-7)
        np.testing.assert_allclose(ref.m_star, K_REF["m_star"][r], rtol=1e-9, atol=1e-12)


def test_k_constraints_agree_with_clarabel_to_1e4_in_float64():
    """Every instance: u within 1e-4 of Clarabel's (feasible: the projection; infeasible: the
    box point of largest smallest CVaR nearest u_nom); infeasible ones flagged, with the
    smallest CVaR at u equal to Clarabel's LP maximum to 1e-8 x scale."""
    sol = _solve_k_corpus(jnp.float64)
    err = np.max(np.abs(sol.u - K_REF["u"]), axis=1)
    assert np.all(err <= 1e-4), f"worst {err.max():.3g} at {np.argmax(err)}"
    np.testing.assert_array_equal(sol.feasible, K_REF["feasible"])
    assert sol.converged.all()
    for r in np.flatnonzero(~K_REF["feasible"]):
        inst, info = K_CORPUS[r]
        value, _ = min_cvar(inst.A, inst.b, inst.eps, sol.u[r])
        assert abs(value - K_REF["m_star"][r]) <= 1e-8 * info.scale, r
        assert abs(value - sol.cvar[r]) <= 1e-10 * info.scale, r  # the cvar field: the smallest


def test_k_constraints_exact_against_the_construction():
    """Exact by construction (KKT) for the feasible kinds and by the LP (HiGHS) for infeasible:
    float64 to 1e-4 in u (1e-10 except near-antiparallel two-constraint vertices, where the
    certificate's tolerance 1e-9 x scale moves u along the thin feasible strip), float32 to 2e-3
    in u (one float32 rounding of the constraint values, 1e-7 x scale, moves the vertex of two
    constraints by up to about 1e-3); the certificate holds in both dtypes."""
    kinds = _k_kinds()
    feasible_kind = np.isin(kinds, K_FEASIBLE_KINDS)
    u_ref = np.stack([info.u_ref for _, info in K_CORPUS])
    for dtype, tol in ((jnp.float64, 1e-4), (jnp.float32, 2e-3)):
        sol = _solve_k_corpus(dtype)
        assert sol.converged.all(), dtype
        np.testing.assert_array_equal(sol.feasible, feasible_kind)
        err = np.max(np.abs(sol.u - u_ref), axis=1)
        assert np.all(err[feasible_kind] <= tol), (dtype, err[feasible_kind].max())
        if dtype == jnp.float64:
            assert np.all(err[feasible_kind & (kinds != "two_active")] <= 1e-10)
            assert np.all(err[~feasible_kind] <= 1e-8)
        for r in np.flatnonzero(~feasible_kind):
            inst, info = K_CORPUS[r]
            value, _ = min_cvar(inst.A, inst.b, inst.eps, sol.u[r].astype(float))
            # the tolerances of the one-constraint test (least violation): 1e-9 x scale in
            # float64, 1e-4 x scale in float32 (the maximiser is picked among the model's values
            # within (1 + |max|) tol_c of its maximum, nearest u_nom)
            rtol = 1e-9 if dtype == jnp.float64 else 1e-4
            assert abs(info.m_star - value) <= rtol * info.scale, (dtype, r)
    sol = _solve_k_corpus(jnp.float64)
    assert sol.iters.max() <= 2 * cvar_qp.DEFAULT_OPTIONS.max_iters
    assert np.all(sol.iters[kinds == "inactive"] == 1)  # u_nom certified by its own cuts


_K_SINGLE = jax.jit(_k_solve)


def _k_single_args(r, dtype=jnp.float64):
    args = _k_padded(dtype, K_CORPUS[r : r + 1])
    return tuple(x[0] for x in args)


def test_k_batched_rule_equals_one_at_a_time_and_mask_is_traced():
    sol = _solve_k_corpus(jnp.float64)
    picks = list(range(0, len(K_CORPUS), 97))  # every kind, K = 2..4
    for r in picks:
        one = _K_SINGLE(*_k_single_args(r))
        np.testing.assert_array_equal(np.asarray(one.u), sol.u[r])
        assert bool(one.feasible) == bool(sol.feasible[r])
    # switching constraints off: no recompilation, and an off constraint is as good as absent
    r = next(i for i, (inst, _) in enumerate(K_CORPUS) if inst.kind == "two_active")
    A, b, u, e, lo, hi, m, a = _k_single_args(r)
    inst, _ = K_CORPUS[r]
    k = inst.A.shape[0]
    for off in range(k):
        act = a.at[off].set(False)
        got = _K_SINGLE(A, b, u, e, lo, hi, m, act)
        keep = [j for j in range(k) if j != off]
        ref = clarabel_filter(inst.A[keep], inst.b[keep], inst.u_nom, inst.eps, inst.u_min,
                              inst.u_max)  # fmt: skip
        np.testing.assert_allclose(np.asarray(got.u), ref.u, atol=1e-6)
    none = _K_SINGLE(A, b, u, e, lo, hi, m, jnp.zeros_like(a))
    np.testing.assert_array_equal(np.asarray(none.u), np.clip(inst.u_nom, inst.u_min, inst.u_max))
    assert bool(none.feasible) and float(none.cvar) == np.inf
    assert _K_SINGLE._cache_size() == 1


def _k_gradient_instances():
    """Stable active sets inside the box: one and two constraints active, K = 2..4. N eps must
    be above 1 (below, the CVaR is the smallest sample whatever eps) and not an integer: there
    the CVaR has a kink in eps (the tail count changes), and the derivative in eps is one-sided
    (measured: the analytic one is the left difference)."""
    out = []
    for r, (inst, info) in enumerate(K_CORPUS):
        if inst.kind not in ("active", "two_active") or inst.A.shape[1] < 20:
            continue
        ne = inst.A.shape[1] * inst.eps
        if ne < 1 or abs(ne - round(ne)) < 1e-6:
            continue
        span = inst.u_max - inst.u_min
        inside = np.all(info.u_ref > inst.u_min + 0.05 * span) and np.all(
            info.u_ref < inst.u_max - 0.05 * span
        )
        if inside and sum(x.kind == inst.kind for x in (K_CORPUS[i][0] for i in out)) < 3:
            out.append(r)
        if len(out) == 6:
            break
    return out


def _k_u(A, b, u, e, lo, hi, m, a):
    return cvar_qp.solve(A, b, u, e, lo, hi, sample_mask=m, active=a).u


_K_JAC_FWD = jax.jit(jax.jacfwd(_k_u, argnums=(0, 1, 2, 3)))
_K_JAC_REV = jax.jit(jax.jacrev(_k_u, argnums=(0, 1, 2, 3)))


@pytest.mark.parametrize("r", _k_gradient_instances())
def test_k_gradients_match_finite_differences(r):
    """Implicit gradients with K constraints (one or two active) against central differences
    (float64, step 1e-6; the same tolerances as the one-constraint test)."""
    A, b, u_nom, eps, lo, hi, mask, active = _k_single_args(r)
    jac = _K_JAC_FWD(A, b, u_nom, eps, lo, hi, mask, active)
    jac_rev = _K_JAC_REV(A, b, u_nom, eps, lo, hi, mask, active)
    for fwd, rev in zip(jac, jac_rev, strict=True):
        np.testing.assert_allclose(fwd, rev, atol=1e-10)
    real = np.asarray(mask & active[:, None])
    assert np.all(np.asarray(jac[0])[:, ~real] == 0) and np.all(np.asarray(jac[1])[:, ~real] == 0)
    rng = np.random.default_rng(r)
    h = 1e-6
    directions = [
        rng.normal(size=A.shape) * real[..., None],
        rng.normal(size=b.shape) * real,
        rng.normal(size=2),
        np.array(1.0),
    ]
    u_at = lambda *x: np.asarray(_K_SINGLE(*x, lo, hi, mask, active).u)  # noqa: E731
    for arg, direction in enumerate(directions):
        d = jnp.asarray(direction)
        step = h * (float(eps) if arg == 3 else 1.0)
        plus = [A, b, u_nom, eps]
        minus = [A, b, u_nom, eps]
        plus[arg] = plus[arg] + step * d
        minus[arg] = minus[arg] - step * d
        fd = (u_at(*plus) - u_at(*minus)) / (2 * step)
        analytic = jnp.tensordot(jac[arg], d, axes=d.ndim)
        np.testing.assert_allclose(analytic, fd, rtol=1e-5, atol=1e-7 * (1 + np.abs(fd).max()))
        if arg == 2 and K_CORPUS[r][0].kind == "two_active":  # a vertex: u_nom moves nothing
            assert np.all(np.asarray(jac[2]) == 0)
        else:
            assert np.abs(analytic).max() > 0  # an active constraint moves u


def test_k_cvars_helper_and_validation():
    inst, _ = next((i, f) for i, f in K_CORPUS if i.kind == "two_active" and len(i.A) == 2)
    u = np.array([0.3, -0.1])
    got = np.asarray(cvar_qp.cvars(inst.A, inst.b, u, inst.eps))
    rows = zip(inst.A, inst.b, strict=True)
    ref = [cvar_by_sorting(A_k @ u + b_k, inst.eps) for A_k, b_k in rows]
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10 * (1 + np.abs(inst.b).max()))
    off = np.asarray(cvar_qp.cvars(inst.A, inst.b, u, inst.eps, active=np.array([True, False])))
    assert off[0] == got[0] and off[1] == np.inf
    lo, hi = np.array([-6.0, -0.5]), np.array([3.0, 0.5])
    cvar_qp.validate(inst.A, inst.b, np.zeros(2), 0.1, lo, hi, active=np.array([True, True]))
    with pytest.raises(ValueError, match=r"b must have shape \(K, N\)"):
        cvar_qp.validate(inst.A, inst.b[:, :-1], np.zeros(2), 0.1, lo, hi)
    with pytest.raises(ValueError, match="active must be"):
        cvar_qp.validate(inst.A, inst.b, np.zeros(2), 0.1, lo, hi, active=np.array([True]))
    with pytest.raises(ValueError, match="active needs A"):
        cvar_qp.validate(inst.A[0], inst.b[0], np.zeros(2), 0.1, lo, hi, active=np.array([True]))
    with pytest.raises(ValueError, match="A must be"):
        cvar_qp.solve(jnp.ones((2, 3, 3, 2)), jnp.ones((2, 3, 3)), jnp.zeros(2), 0.1, lo, hi)
