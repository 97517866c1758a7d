"""Nominal MPC (JAX, box-constrained iLQR) against IPOPT on the same NLP; warm start; loop.

Tolerances: u0 to 1e-3 (the brief's) and cost to 1e-6 relative; both solvers reach ~1e-7 in u
(IPOPT at tol 1e-12, JAX after 15 iterations), so the margins are wide.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbjax import mpc
from wbjax.dynamics import DEFAULT_PARAMS, VehicleState, bicycle_step
from wbjax.reference.mpc import solve_mpc_ipopt

P = DEFAULT_PARAMS
CFG = mpc.MPCConfig()
W = mpc.MPCWeights()
H = CFG.horizon
REF = mpc.straight_lane(8.0, 0.0, H)
LO = np.array([P.a_min, P.delta_min])
HI = np.array([P.a_max, P.delta_max])


def _cases(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    states = np.stack(
        [
            rng.uniform(-5, 5, n),
            rng.uniform(-3, 3, n),
            rng.uniform(-0.3, 0.3, n),
            rng.uniform(2, 12, n),
        ],
        axis=1,
    )
    u_prev = rng.uniform(LO, HI, (n, 2))
    return states, u_prev


@jax.jit
def _batch_cold(states, u_prev):
    def one(s, u):
        return mpc.solve_mpc(VehicleState(*s), REF, jnp.zeros((H, 2)), u, W, P, CFG)

    return jax.vmap(one)(states, u_prev)


@pytest.fixture(scope="module")
def agreement():
    states, u_prev = _cases(200)
    sol = _batch_cold(jnp.asarray(states), jnp.asarray(u_prev))
    ref = [solve_mpc_ipopt(s, REF, u, W, P, CFG) for s, u in zip(states, u_prev, strict=True)]
    return states, u_prev, sol, ref


def test_matches_ipopt(agreement):
    _, _, sol, ref = agreement
    assert all(status == "Solve_Succeeded" for _, _, status in ref)  # also: v > 0 on horizon
    U_ip = np.stack([U for U, _, _ in ref])
    cost_ip = np.array([c for _, c, _ in ref])
    du0 = np.abs(np.asarray(sol.u0) - U_ip[:, 0]).max()
    assert du0 < 1e-3, du0
    rel = (np.asarray(sol.cost) - cost_ip) / cost_ip
    assert rel.max() < 1e-6, rel.max()
    assert np.asarray(sol.grad_norm).max() < 1e-4


def test_box_respected(agreement):
    _, _, sol, _ = agreement
    U = np.asarray(sol.U)
    assert np.all(U >= LO) and np.all(U <= HI)
    assert np.any(U == LO) or np.any(U == HI)  # the box is active somewhere in the set


@functools.partial(jax.jit, static_argnames="k")
def _batch_iters(states, U0, u_prev, k=4):
    """``k`` iterations from U0; the iteration carries only U, so k calls of 1 == 1 call of k."""

    def one(s, U, u):
        return mpc.solve_mpc(VehicleState(*s), REF, U, u, W, P, CFG, iterations=k)

    return jax.vmap(one)(states, U0, u_prev)


def test_cost_non_increasing(agreement):
    states, u_prev, sol, _ = agreement
    states, u_prev = jnp.asarray(states), jnp.asarray(u_prev)
    U = jnp.zeros((states.shape[0], H, 2))
    costs = []
    for _ in range(5):  # 0, 4, ..., 16 iterations
        out = _batch_iters(states, U, u_prev)
        U = out.U
        costs.append(np.asarray(out.cost))
    costs = np.stack(costs)
    assert np.all(np.diff(costs, axis=0) <= 1e-12 * costs[:-1])
    assert np.all(costs[-1] <= np.asarray(sol.cost) * (1 + 1e-9))


def test_warm_start_fewer_iterations(agreement):
    """From the shifted previous plan, 2 iterations put u0 within 1e-3 of the converged answer
    (the closed loop's budget) and 4 within 1e-5; 4 cold iterations are far worse."""
    states, _, sol, _ = agreement

    def next_problem(s, u0):
        return jnp.stack(bicycle_step(VehicleState(*s), u0, CFG.dt, P, CFG.substeps))

    nxt = jax.vmap(next_problem)(jnp.asarray(states), sol.u0)
    target = _batch_cold(nxt, sol.u0)  # 15 iterations from U = 0
    shifted = jax.vmap(mpc.shift_warm_start)(sol.U)
    warm2 = _batch_iters(nxt, shifted, sol.u0, k=2)
    warm4 = _batch_iters(nxt, shifted, sol.u0)
    cold4 = _batch_iters(nxt, jnp.zeros_like(sol.U), sol.u0)
    err = lambda s: np.abs(np.asarray(s.u0 - target.u0)).max()  # noqa: E731
    assert err(warm2) < 1e-3, err(warm2)
    assert err(warm4) < 1e-5, err(warm4)
    assert err(cold4) > 1e2 * err(warm4), (err(cold4), err(warm4))


def test_shift_warm_start():
    U = jnp.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(mpc.shift_warm_start(U), [[2, 3], [4, 5], [4, 5]])


def test_no_recompile_on_weights_or_reference():
    @jax.jit
    def f(state, v_ref, weights):
        ref = mpc.straight_lane(v_ref, 0.0, H)
        return mpc.solve_mpc(state, ref, jnp.zeros((H, 2)), jnp.zeros(2), weights, P, CFG)

    s = VehicleState(*map(jnp.asarray, (0.0, 1.0, 0.1, 6.0)))
    for v_ref, q_y in [(8.0, 1.0), (6.0, 2.0), (10.0, 0.5)]:
        w = mpc.MPCWeights(*[jnp.asarray(x, float) for x in W])._replace(q_y=jnp.asarray(q_y))
        f(s, jnp.asarray(v_ref), w).u0.block_until_ready()
    assert f._cache_size() == 1


def test_closed_loop_converges_to_lane():
    ref = mpc.straight_lane(8.0, 0.0, H)

    def step(carry, _):
        s, U, u_prev = carry
        sol = mpc.solve_mpc(s, ref, mpc.shift_warm_start(U), u_prev, W, P, CFG, iterations=10)
        return (bicycle_step(s, sol.u0, CFG.dt, P, CFG.substeps), sol.U, sol.u0), sol.u0

    s0 = VehicleState(*map(jnp.asarray, (0.0, 2.5, -0.2, 5.0)))
    (s, _, _), us = jax.jit(
        lambda s0: jax.lax.scan(step, (s0, jnp.zeros((H, 2)), jnp.zeros(2)), None, length=100)
    )(s0)
    assert abs(float(s.y)) < 0.05 and abs(float(s.v) - 8.0) < 0.05
    assert np.all(np.asarray(us) >= LO) and np.all(np.asarray(us) <= HI)


def test_costate_curvature_is_dt_times_the_vector_fields_hessian():
    """``_costate_curvature`` (closed form) against forward-over-reverse autodiff of
    ``dt * vs . F(s, u)`` for the continuous bicycle, float64, to 1e-12 relative."""
    L, dt = P.wheelbase, 0.1

    def field(w):  # F(s, u) of the kinematic bicycle
        x, y, psi, v, a, delta = w
        return jnp.stack([v * jnp.cos(psi), v * jnp.sin(psi), v * jnp.tan(delta) / L, a])

    rng = np.random.default_rng(3)
    for _ in range(20):
        vs = jnp.asarray(rng.normal(0, 50, 4))
        w = jnp.asarray(np.r_[rng.normal(0, 5, 2), rng.uniform(-1, 1), rng.uniform(0, 12),
                              rng.uniform(-6, 3), rng.uniform(-0.5, 0.5)])  # fmt: skip
        full = dt * jax.hessian(lambda w, vs=vs: jnp.dot(vs, field(w)))(w)
        Hss, Hus = mpc._costate_curvature(vs, w[:4], w[4:], dt, L)
        scale = np.abs(full).max()
        np.testing.assert_allclose(Hss, full[:4, :4], atol=1e-12 * scale)
        np.testing.assert_allclose(Hus, full[4:, :4], atol=1e-12 * scale)


def test_second_order_and_gauss_newton_reach_the_same_plan(agreement):
    """Both backward passes converge to the same KKT point from U = 0 (30 iterations, float64):
    the second-order term changes the path, not the answer."""
    states, u_prev, *_ = agreement

    @functools.partial(jax.jit, static_argnums=2)
    def plans(states, u_prev, second_order):
        def one(s, u):
            U0 = jnp.zeros((H, 2))
            sol = mpc.solve_mpc(
                VehicleState(*s), REF, U0, u, W, P, CFG, 30, second_order=second_order
            )
            return sol.U

        return jax.vmap(one)(states, u_prev)

    args = jnp.asarray(states[:50]), jnp.asarray(u_prev[:50])
    np.testing.assert_allclose(plans(*args, True), plans(*args, False), atol=1e-6)


# ----------------------------------------------------------------------------- issue 20's options


@functools.partial(jax.jit, static_argnames=("k", "layout", "tol"))
def _batch_options(states, policy, u_prev, k=4, layout="array", tol=None):
    """``k`` iterations from the feedback warm start ``policy`` with the given options."""

    def one(s, pol, u):
        return mpc.solve_mpc(
            VehicleState(*s), REF, pol.U, u, W, P, CFG, k, policy=pol, layout=layout, tol=tol
        )

    return jax.vmap(one)(states, policy, u_prev)


@pytest.fixture(scope="module")
def next_problems(agreement):
    """One MPC step after the agreement cases: the next states, the applied input (the plan's
    u0 with a perturbed steering, as a safety filter's override would leave it) and the shifted
    plan with feedback."""
    states, _, sol, _ = agreement
    u_applied = sol.u0.at[:, 1].add(0.05)

    def next_state(s, u):
        return jnp.stack(bicycle_step(VehicleState(*s), u, CFG.dt, P, CFG.substeps))

    nxt = jax.vmap(next_state)(jnp.asarray(states), u_applied)
    return nxt, jax.vmap(mpc.shift_policy)(sol), u_applied


def test_scalar_layout_is_the_same_solver(agreement, next_problems):
    """``layout="scalar"`` (the backward and forward passes on entries) against the default
    layout, float64: cold (4 iterations from U = 0, the box active in the set) and warm with
    feedback (4 iterations). The same maths in another rounding order: measured ~2e-9 at most
    on closed-loop replans (the truncated iterations amplify the last bits a little), 1e-7 asked."""
    states, u_prev, *_ = agreement
    states, u_prev = jnp.asarray(states), jnp.asarray(u_prev)
    zero = mpc.MPCPolicy(
        U=jnp.zeros((len(states), H, 2)), X=jnp.zeros((len(states), H + 1, 4)),
        K=jnp.zeros((len(states), H, 2, 6)), p0=u_prev,
    )  # fmt: skip
    for args in ((states, zero, u_prev), next_problems):
        a = _batch_options(*args)
        b = _batch_options(*args, layout="scalar")
        np.testing.assert_allclose(b.U, a.U, atol=1e-7)
        np.testing.assert_allclose(b.K, a.K, atol=1e-6 * np.abs(a.K).max())
        np.testing.assert_allclose(b.cost, a.cost, rtol=1e-9)


def test_early_exit(next_problems):
    """``tol``: 1e-4 leaves u0 within 1e-3 of the converged plan (30 iterations) while the
    vmapped while loop keeps each member's own stop (three members alone equal to themselves in
    the batch). "The same" to 1e-8: another batch size compiles to differently fused code
    (other FMA contractions), and the iterations amplify those last bits (measured up to
    6.5e-10)."""
    nxt, policy, u_applied = next_problems
    target = _batch_options(nxt, policy, u_applied, k=30)
    early = _batch_options(nxt, policy, u_applied, tol=1e-4, layout="scalar")
    assert np.abs(np.asarray(early.u0 - target.u0)).max() < 1e-3
    full = _batch_options(nxt, policy, u_applied, layout="scalar")  # 4 iterations, all members
    assert np.abs(np.asarray(early.U - full.U)).max() > 1e-9  # some members stopped earlier
    for i in (0, 7, 33):  # member i alone: a batch of its copies (the same compiled solve)
        copies = jax.tree.map(lambda x, i=i: x[jnp.full(len(nxt), i)], next_problems)
        alone = _batch_options(*copies, tol=1e-4, layout="scalar")
        np.testing.assert_allclose(alone.U[0], early.U[i], atol=1e-8)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"layout": "dense"}, "layout must be one of"),
        ({"tol": 0.0}, "tol must be None or a finite number > 0"),
        ({"tol": float("inf")}, "tol must be"),
        ({"tol": "1e-4"}, "tol must be"),
    ],
)
def test_bad_options_are_refused(kw, match):
    with pytest.raises(ValueError, match=match):
        mpc.solve_mpc(VehicleState(0.0, 0.0, 0.0, 8.0), REF, jnp.zeros((H, 2)), jnp.zeros(2), W,
                      P, CFG, 1, **kw)  # fmt: skip


def test_entry_products_match_numpy():
    """``wbjax._scalar``'s products on nested entries, structural zeros and ones among them,
    against numpy's on the dense matrices (float64 rounding)."""
    from wbjax import _scalar as sc

    rng = np.random.default_rng(3)
    a, b, x = rng.normal(size=(4, 4)), rng.normal(size=(4, 2)), rng.normal(size=4)
    a_st = mpc._A_STRUCTURE
    a_dense = np.where(np.array([[c is None for c in r] for r in a_st]), a,
                       np.array([[0.0 if c is None else c for c in r] for r in a_st]))  # fmt: skip
    A = sc.fill(sc.entries(jnp.asarray(a), a_st), a_st)
    B, X = sc.matrix(jnp.asarray(b)), sc.entries(jnp.asarray(x))
    dense = lambda m: np.asarray(sc.stack(m, jnp.zeros(())))  # noqa: E731
    np.testing.assert_allclose(dense(sc.mm(A, B)), a_dense @ b, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(dense(sc.mtm(A, B)), a_dense.T @ b, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(dense(sc.mtv(A, X)), a_dense.T @ x, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(dense(sc.mv(A, X)), a_dense @ x, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(dense(sc.sym(A)), (a_dense + a_dense.T) / 2, atol=1e-15)
    assert sc.mm(A, B)[3][1] is B[3][1]  # a unit row and column: no product traced
