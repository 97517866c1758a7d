"""The vehicle path's MPC (``wbjax.rt.mpc``) against IPOPT on the same NLP and the JAX cost.

Tolerances: u0 within 1e-3 of IPOPT (the brief's bar); the solver stops at a projected-gradient
residual of 1e-5 and the Hessian's smallest eigenvalue is at least 2 r_a = 0.1, so the expected
error is ~1e-4 at worst (measured ~1e-6). Cost within 1e-6 relative. The cost function itself is
compared with ``wbjax.mpc.mpc_cost`` (JAX, float64) to 1e-12 relative, stopping case included.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from rt_world import textbook_step

from wbjax import mpc as jmpc
from wbjax.dynamics import VehicleState as JState
from wbjax.reference.mpc import solve_mpc_ipopt
from wbjax.rt import mpc
from wbjax.rt.dynamics import DEFAULT_PARAMS as P
from wbjax.rt.dynamics import VehicleState, bicycle_step

CFG = mpc.MPCConfig()
W = mpc.MPCWeights()
H = CFG.horizon
REF = mpc.straight_lane(8.0, 0.0, H)
LO = np.array([P.a_min, P.delta_min])
HI = np.array([P.a_max, P.delta_max])


def _cases(n: int, seed: int = 0):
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
    return states, rng.uniform(LO, HI, (n, 2))


def test_config_and_weights_equal_the_batch_paths():
    assert jmpc.MPCConfig is mpc.MPCConfig and jmpc.MPCWeights is mpc.MPCWeights  # one of each


@pytest.fixture(scope="module")
def agreement():
    states, u_prev = _cases(50)
    cfg = jmpc.MPCConfig(*CFG)
    ref = jmpc.Reference(*REF)
    ours = [mpc.solve_mpc(s, REF, None, u) for s, u in zip(states, u_prev, strict=True)]
    ip = [
        solve_mpc_ipopt(s, ref, u, jmpc.MPCWeights(), P, cfg)
        for s, u in zip(states, u_prev, strict=True)
    ]
    return ours, ip


def test_first_input_matches_ipopt_on_50_states(agreement):
    ours, ip = agreement
    assert all(status == "Solve_Succeeded" for _, _, status in ip)
    du0 = max(np.abs(s.u0 - U[0]).max() for s, (U, _, _) in zip(ours, ip, strict=True))
    assert du0 < 1e-3, du0
    rel = max((s.cost - c) / c for s, (_, c, _) in zip(ours, ip, strict=True))
    assert rel < 1e-6, rel
    assert all(s.converged for s in ours)


def test_box_respected(agreement):
    ours, _ = agreement
    U = np.stack([s.U for s in ours])
    assert np.all(U >= LO) and np.all(U <= HI)
    assert np.any(U == LO) or np.any(U == HI)  # the box is active somewhere in the set


def test_cost_equals_the_jax_cost_including_a_stop():
    rng = np.random.default_rng(3)
    states, u_prev = _cases(5, seed=1)
    states[0, 3] = 0.3  # brakes to a stop within the horizon
    jcfg = jmpc.MPCConfig(*CFG)
    for s, up in zip(states, u_prev, strict=True):
        U = rng.uniform(LO, HI, (H, 2))
        if s[3] < 1:
            U[:, 0] = -4.0
        ours = mpc.mpc_cost(U, s, REF, up, W, P, CFG)
        theirs = float(
            jmpc.mpc_cost(
                jnp.asarray(U),
                JState(*s),
                jmpc.Reference(*REF),
                jnp.asarray(up),
                jmpc.MPCWeights(),
                P,
                jcfg,
            )
        )
        assert abs(ours - theirs) <= 1e-12 * max(1.0, abs(theirs)), (ours, theirs)


def test_warm_start_converges_in_fewer_iterations():
    states, u_prev = _cases(10, seed=2)
    cold, warm = [], []
    for s, up in zip(states, u_prev, strict=True):
        m = mpc.MPC()
        sol = m.solve(s, REF, up)
        cold.append(sol.iters)
        # the next problem: the state after the plan's first step, a small perturbation
        nxt = mpc.rollout(s, sol.U[:1], CFG.dt, P, CFG.substeps)[1] + np.array([0, 0.05, 0, 0])
        warm.append(m.solve(nxt, REF, sol.u0).iters)
    assert np.mean(warm) < np.mean(cold), (warm, cold)


def test_bad_weights_rejected():
    with pytest.raises(ValueError, match="r_a"):
        mpc.MPC(mpc.MPCWeights(r_a=0.0))
    with pytest.raises(ValueError, match=">= 0"):
        mpc.MPC(mpc.MPCWeights(q_y=-1.0))


@pytest.mark.parametrize("substeps", [1, 2, 3])
def test_closed_form_jacobians_equal_forward_mode(substeps):
    rng = np.random.default_rng(substeps)
    for case in range(20):
        s = np.array([0.0, rng.normal(), 0.3 * rng.normal(), rng.uniform(0.0, 12.0)])
        U = rng.uniform(LO, HI, (H, 2))
        if case % 5 == 0:  # braking to a stop within the horizon (the stopping steps)
            s[3], U[:, 0] = rng.uniform(0.0, 1.0), P.a_min
        X = mpc.rollout(s, U, CFG.dt, P, substeps)
        A1, B1 = mpc._jacobians(X[:-1], U, CFG.dt, P.wheelbase, substeps)
        A2, B2 = mpc._jacobians_rk4(X[:-1], U, CFG.dt, P.wheelbase, substeps)
        np.testing.assert_allclose(A1, A2, rtol=0, atol=1e-13)
        np.testing.assert_allclose(B1, B2, rtol=0, atol=1e-13)


def test_warm_iteration_cap_is_close_to_the_converged_plan():
    """The controller's warm replans (2 iterations, as the batch path) on the closed-loop-like
    sequence of test_warm_start...: u0 within 1e-2 of the converged solve (the cap is a
    latency budget; the converged solver is the one held to IPOPT's 1e-3 above)."""
    states, u_prev = _cases(10, seed=3)
    for s, up in zip(states, u_prev, strict=True):
        m = mpc.MPC()
        sol = m.solve(s, REF, up)
        nxt = mpc.rollout(s, sol.U[:1], CFG.dt, P, CFG.substeps)[1] + np.array([0, 0.05, 0, 0])
        capped = m.solve(nxt, REF, sol.u0, max_iter=2)
        assert capped.iters <= 2
        full = mpc.MPC().solve(nxt, REF, sol.u0, U_init=mpc.shift_warm_start(sol.U))
        assert np.abs(capped.u0 - full.u0).max() < 1e-2, (capped.u0, full.u0)


def _horizon_cases(rng, n: int):
    """States and in-box inputs, every fourth braking to a stop within the horizon and every
    eighth stopping mid-horizon (the stopping steps of the rollout)."""
    for case in range(n):
        s = np.array([rng.normal(), rng.normal(), 0.3 * rng.normal(), rng.uniform(0.0, 12.0)])
        U = rng.uniform(LO, HI, (H, 2))
        if case % 4 == 0:
            s[3], U[:, 0] = rng.uniform(0.0, 1.0), P.a_min
        if case % 8 == 1:
            s[3], U[3:6, 0] = 1.5, P.a_min
        yield s, U


@pytest.mark.parametrize("substeps", [1, 2, 3])
def test_vectorised_trajectory_equals_the_scalar_rollout(substeps):
    """The solver's rollout (scalar heading/speed recursion, vectorised stages, prefix sums)
    against the scalar RK4 ``rollout``: 1e-12 absolute (rounding of sums over 10 steps of
    ~1 m; measured ~1e-14)."""
    for s, U in _horizon_cases(np.random.default_rng(substeps), 40):
        X, st = mpc._trajectory(tuple(s), U, CFG.dt, P.wheelbase, substeps)
        np.testing.assert_allclose(X, mpc.rollout(s, U, CFG.dt, P, substeps), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(st.stops, st.tau < CFG.dt)


@pytest.mark.parametrize("substeps", [1, 2])
def test_prefix_sum_sensitivities_equal_the_recursion(substeps):
    """``d x_k / d u`` by prefix sums against ``G_{k+1} = A_k G_k + B_k E_k`` on the closed-form
    Jacobians (themselves tested against forward mode above): 1e-13 (rounding)."""
    for s, U in _horizon_cases(np.random.default_rng(10 + substeps), 40):
        X, st = mpc._trajectory(tuple(s), U, CFG.dt, P.wheelbase, substeps)
        A, B = mpc._jacobians(X[:-1], U, CFG.dt, P.wheelbase, substeps)
        Gs = np.zeros((H + 1, 4, 2 * H))
        for k in range(H):
            Gs[k + 1] = A[k] @ Gs[k]
            Gs[k + 1][:, 2 * k : 2 * k + 2] += B[k]
        G = mpc._sensitivities(mpc._partials(st, P.wheelbase, substeps), H)
        np.testing.assert_allclose(G.reshape(H + 1, 4, 2 * H), Gs, rtol=0, atol=1e-13)


def test_one_integrator_against_generic_rk4():
    """``predict`` and ``bicycle_step`` (both ``rt.dynamics.rk4_step``, the one numpy
    integrator) against a textbook RK4 on ``bicycle_derivative`` (``rt_world.textbook_step``),
    braking to a stop and inputs outside the box included: 1e-12."""
    rng = np.random.default_rng(4)
    for case in range(30):
        s = VehicleState(rng.normal(), rng.normal(), 0.3 * rng.normal(), rng.uniform(0, 12))
        u = rng.uniform(2 * LO, 2 * HI)
        if case % 5 == 0:
            s, u = s._replace(v=0.2), np.array([-5.0, 0.1])
        dt = rng.uniform(0.01, 0.1)
        ref = textbook_step(s, u, dt, P, CFG.substeps)
        np.testing.assert_allclose(mpc.predict(s, u, dt, P, CFG.substeps), ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(bicycle_step(s, u, dt, P, CFG.substeps), ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("max_iter", [2, None])
def test_split_solve_equals_the_whole_solve(max_iter):
    """``begin`` / ``advance(1)`` / ``advance`` / ``result`` (the controller's replan begun a
    step early) computes the same iterates as ``solve``: equal exactly, warm capped and cold."""
    states, u_prev = _cases(10, seed=5)
    for s, up in zip(states, u_prev, strict=True):
        whole, split = mpc.MPC(), mpc.MPC()
        for m in (whole, split):
            m.solve(s + np.array([-1.0, 0.3, 0.05, 0.5]), REF, up)  # a previous plan to warm from
        want = whole.solve(s, REF, up, max_iter=max_iter)
        p = split.begin(s, REF, up, max_iter=max_iter)
        split.advance(p, 1)
        assert p.it == 1 and p.model is None  # the next model is the second part's
        got = split.result(split.advance(p))
        np.testing.assert_array_equal(got.U, want.U)
        assert (got.iters, got.converged, got.cost, got.grad_norm) == (
            want.iters,
            want.converged,
            want.cost,
            want.grad_norm,
        )
        np.testing.assert_array_equal(split.U_prev, whole.U_prev)
