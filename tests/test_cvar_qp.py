"""The JAX CVaR-CBF solver against exact references: the corpus's constructed optima, the exact
LP for least violation, sorting for the CVaR, the numpy/OSQP twin, and finite differences.

The corpus has instances of many sizes N; they are padded to one shape with ``sample_mask`` so
the whole corpus is one compiled, vmapped call per dtype.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_corpus import FEASIBLE_KINDS, cvar_by_sorting, instance_scale, make_corpus_with_info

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

    for r in range(0, len(insts), 5):
        np.testing.assert_allclose(grad_b[r], jax.grad(loss_one)(b[r], r), atol=1e-10)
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
