"""Second-order barrier rows: against autodiff along the flow, finite differences, physics, twin.

The reference is the definition: ``z = (x, y, psi, v, ox, oy)`` flows by ``z' = F(z, u)`` (exact
bicycle with ``tan(delta)``, obstacle at constant velocity, ``u`` held), ``h(z) = ||p - o|| - D``,
``h' = dh . F`` and ``h'' = d(h') . F`` by nested ``jax.jvp``. The closed form in ``wbjax.cbf`` is
checked against it, and its ``h'``/``h''`` against a finite difference of ``h`` along a DOP853
integration (scipy; independent of JAX).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wbjax import cbf
from wbjax import dynamics as dyn
from wbjax.rt import cbf as rtcbf

L = 2.7
A_BOX = (-6.0, 3.0)
DELTA_BOX = (-0.5, 0.5)
PARAMS = cbf.BarrierParams(clearance=5.8, alpha1=0.7, alpha2=1.9)  # unequal: k1, k0 distinct


def _flow(z, u, v_o, wheelbase=L):
    """``F(z, u)``, ``z = (x, y, psi, v, ox, oy)``: exact bicycle, constant-velocity obstacle."""
    a, delta = u[0], u[1]
    return jnp.stack(
        [
            z[3] * jnp.cos(z[2]),
            z[3] * jnp.sin(z[2]),
            z[3] * jnp.tan(delta) / wheelbase,
            a,
            v_o[0],
            v_o[1],
        ]
    )


def _h(z, clearance):
    return jnp.linalg.norm(z[:2] - z[4:6]) - clearance


def _h_derivatives(z, u, v_o, clearance):
    """``(h, h', h'')`` along the flow by nested forward-mode derivatives."""
    f = lambda zz: _flow(zz, u, v_o)  # noqa: E731
    h_dot = lambda zz: jax.jvp(lambda w: _h(w, clearance), (zz,), (f(zz),))[1]  # noqa: E731
    h_ddot = jax.jvp(h_dot, (z,), (f(z),))[1]
    return _h(z, clearance), h_dot(z), h_ddot


def _random_cases(seed, n, min_dist=0.3, max_dist=40.0):
    """Random states, obstacles and inputs in the box: a dict of float64 arrays, batch n."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-50, 50, (n, 2))
    dist = rng.uniform(min_dist, max_dist, n)
    ang = rng.uniform(-np.pi, np.pi, n)
    o = p + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    return dict(
        p=p,
        psi=rng.uniform(-np.pi, np.pi, n),
        v=rng.uniform(0.0, 15.0, n),
        o=o,
        v_o=rng.uniform(-6.0, 6.0, (n, 2)),
        u=np.stack([rng.uniform(*A_BOX, n), rng.uniform(*DELTA_BOX, n)], axis=-1),
    )


def _cbc_rows(c, params, delta_lin):
    """``a_row . u + b`` for a batch of cases (vmapped ``barrier_row``)."""

    def one(p, psi, v, o, v_o, u, dl):
        a_row, b = cbf.barrier_row(p, psi, v, o, v_o, params, L, dl)
        return a_row @ u + b

    return jax.vmap(one)(c["p"], c["psi"], c["v"], c["o"], c["v_o"], c["u"], delta_lin)


def _cbc_reference(c, params):
    """``(h'' + (a1 + a2) h' + a1 a2 h, |h''| + (a1 + a2)|h'| + a1 a2 |h|)`` by autodiff."""

    def one(p, psi, v, o, v_o, u):
        z = jnp.concatenate([p, jnp.stack([psi, v]), o])
        h, hd, hdd = _h_derivatives(z, u, v_o, params.clearance)
        k1, k0 = params.alpha1 + params.alpha2, params.alpha1 * params.alpha2
        return hdd + k1 * hd + k0 * h, jnp.abs(hdd) + k1 * jnp.abs(hd) + k0 * jnp.abs(h)

    return jax.vmap(one)(c["p"], c["psi"], c["v"], c["o"], c["v_o"], c["u"])


# ----------------------------------------------------------------------------- the maths


def test_rows_equal_autodiff_along_flow_when_linearised_at_delta():
    """Exact at ``delta_lin = delta``. Tolerance 1e-9 relative to the sum of the terms'
    magnitudes: both sides are ~20 float64 operations (error ~1e-14 of the scale)."""
    c = _random_cases(0, 2000)
    got = _cbc_rows(c, PARAMS, c["u"][:, 1])
    ref, scale = _cbc_reference(c, PARAMS)
    np.testing.assert_array_less(np.abs(got - ref), 1e-9 * (scale + 1.0))


@pytest.mark.parametrize("at_zero", [True, False])
def test_linearisation_leaves_the_tan_remainder(at_zero):
    """``CBC_exact - CBC_lin = (v^2 / L)(n . e_n)(tan(delta) - tan(d0) - sec^2(d0)(delta - d0))``
    at ``delta_lin = d0``; at ``d0 = 0`` that is ``(v^2 / L)(n . e_n)(tan(delta) - delta)``.
    Closed form, 1e-9 relative (as above). ``d0 != 0`` also checks the slope ``sec^2(d0)``, which
    cancels out of the exact test."""
    c = _random_cases(1, 2000)
    d0 = np.zeros(len(c["v"])) if at_zero else np.random.default_rng(11).uniform(-0.5, 0.5, 2000)
    got = _cbc_rows(c, PARAMS, d0)
    ref, scale = _cbc_reference(c, PARAMS)
    r = c["p"] - c["o"]
    n = r / np.linalg.norm(r, axis=-1, keepdims=True)
    n_en = -n[:, 0] * np.sin(c["psi"]) + n[:, 1] * np.cos(c["psi"])
    delta = c["u"][:, 1]
    tan_lin = np.tan(d0) + (delta - d0) / np.cos(d0) ** 2
    remainder = c["v"] ** 2 / L * n_en * (np.tan(delta) - tan_lin)
    assert np.max(np.abs(remainder)) > 1.0  # the check is not vacuous
    np.testing.assert_array_less(np.abs((ref - got) - remainder), 1e-9 * (scale + 1.0))


def test_row_is_the_input_jacobian_of_the_exact_condition():
    """``a_row = d CBC_exact / d u`` at ``u = (a, delta_lin)`` (the row is the tangent plane of
    the exact condition there), by ``jax.jacfwd`` of the autodiff reference; 1e-9 relative."""
    c = _random_cases(12, 500)

    def one(p, psi, v, o, v_o, u):
        z = jnp.concatenate([p, jnp.stack([psi, v]), o])

        def cbc(u):
            h, hd, hdd = _h_derivatives(z, u, v_o, PARAMS.clearance)
            return hdd + (PARAMS.alpha1 + PARAMS.alpha2) * hd + PARAMS.alpha1 * PARAMS.alpha2 * h

        a_row, _ = cbf.barrier_row(p, psi, v, o, v_o, PARAMS, L, u[1])
        return a_row, jax.jacfwd(cbc)(u)

    a_rows, jac = jax.jit(jax.vmap(one))(c["p"], c["psi"], c["v"], c["o"], c["v_o"], c["u"])
    assert np.max(np.abs(jac[:, 1])) > 1.0  # steering authority is exercised
    np.testing.assert_array_less(np.abs(a_rows - jac), 1e-9 * (1.0 + np.abs(jac)))


def _h_along_integration(z0, u, v_o, clearance, taus):
    """``h(z(tau))`` for each tau (either sign), DOP853 at rtol = atol = 1e-13 with u held."""
    a, delta = u

    def f(_, z):
        return [
            z[3] * np.cos(z[2]),
            z[3] * np.sin(z[2]),
            z[3] * np.tan(delta) / L,
            a,
            v_o[0],
            v_o[1],
        ]

    out = []
    for tau in taus:
        if tau == 0.0:
            z = z0
        else:
            sol = solve_ivp(f, (0.0, tau), z0, method="DOP853", rtol=1e-13, atol=1e-13)
            z = sol.y[:, -1]
        out.append(np.hypot(z[0] - z[4], z[1] - z[5]) - clearance)
    return np.array(out)


def test_row_derivatives_against_finite_differences_of_integration():
    """``h'`` and ``h''`` read off the rows (``CBC`` with gains (1, 0) and (0, 0)) against central
    differences of ``h`` along an exact integration, Richardson-extrapolated (error O(tau^4)).

    Tolerances: ``h'`` 1e-8, ``h''`` 1e-7 relative to ``1 + |h'| + |h''|``. At tau = 5 ms the
    extrapolated differences are truncation-limited (measured 1.2e-10 and 6e-10 here, falling
    as tau^4); smaller tau is limited by the 1e-13 integration error over 1/tau^2 for h''.
    Speeds start at 1 m/s so that braking does not reach v = 0 inside +-tau (where the bicycle
    would stop rather than reverse).
    """
    c = _random_cases(2, 24, min_dist=3.0, max_dist=30.0)
    c["v"] = np.maximum(c["v"], 1.0)
    zero, unit = cbf.BarrierParams(5.8, 0.0, 0.0), cbf.BarrierParams(5.8, 1.0, 0.0)
    hdd_rows = np.asarray(_cbc_rows(c, zero, c["u"][:, 1]))  # h''
    hd_rows = np.asarray(_cbc_rows(c, unit, c["u"][:, 1])) - hdd_rows  # h'
    tau = 0.005
    for k in range(len(c["v"])):
        z0 = np.concatenate([c["p"][k], [c["psi"][k], c["v"][k]], c["o"][k]])
        taus = [-tau, -tau / 2, 0.0, tau / 2, tau]
        hm, hm2, h0, hp2, hp = _h_along_integration(z0, c["u"][k], c["v_o"][k], 5.8, taus)
        d1 = lambda lo, hi, t: (hi - lo) / (2 * t)  # noqa: E731
        d2 = lambda lo, hi, t, h0=h0: (hi - 2 * h0 + lo) / t**2  # noqa: E731
        hd_fd = (4 * d1(hm2, hp2, tau / 2) - d1(hm, hp, tau)) / 3
        hdd_fd = (4 * d2(hm2, hp2, tau / 2) - d2(hm, hp, tau)) / 3
        scale = 1.0 + abs(hd_fd) + abs(hdd_fd)
        assert abs(hd_rows[k] - hd_fd) < 1e-8 * scale, (k, hd_rows[k], hd_fd)
        assert abs(hdd_rows[k] - hdd_fd) < 1e-7 * scale, (k, hdd_rows[k], hdd_fd)


def test_row_h_dot_against_the_project_integrator():
    """The rows' ``h'`` against ``wbjax.dynamics.bicycle_step`` (same rear-axle model): one-sided
    differences of ``h`` over 0.5, 1 and 2 ms, Richardson-extrapolated twice (error O(t^3), measured
    2.3e-9 here); 1e-7 relative to ``1 + |h'|``. Speeds >= 1 m/s, so braking does not stop the car
    within the step."""
    c = _random_cases(9, 64, min_dist=3.0, max_dist=30.0)
    c["v"] = np.maximum(c["v"], 1.0)
    zero, unit = cbf.BarrierParams(5.8, 0.0, 0.0), cbf.BarrierParams(5.8, 1.0, 0.0)
    hd_rows = np.asarray(_cbc_rows(c, unit, c["u"][:, 1]) - _cbc_rows(c, zero, c["u"][:, 1]))
    state = dyn.VehicleState(c["p"][:, 0], c["p"][:, 1], c["psi"], c["v"])
    track = dyn.ObstacleTrack(c["o"], c["v_o"])

    @jax.jit
    def h_after(t):
        step = lambda s, u: dyn.bicycle_step(s, u, t, substeps=4)  # noqa: E731
        s = jax.vmap(step)(state, c["u"])
        o = jax.vmap(dyn.obstacle_position, (0, None))(track, t)
        return jnp.hypot(s.x - o[:, 0], s.y - o[:, 1]) - 5.8

    h0 = np.linalg.norm(c["p"] - c["o"], axis=-1) - 5.8
    d1, d2, d4 = ((np.asarray(h_after(t)) - h0) / t for t in (5e-4, 1e-3, 2e-3))
    r1, r2 = 2 * d1 - d2, 2 * d2 - d4  # O(t^2)
    hd_fd = (4 * r1 - r2) / 3  # O(t^3)
    np.testing.assert_array_less(np.abs(hd_rows - hd_fd), 1e-7 * (1 + np.abs(hd_fd)))


# ----------------------------------------------------------------------------- shapes, transforms


def _pair_inputs(seed, I=3, J=4, dtype=np.float64):
    rng = np.random.default_rng(seed)
    av = rng.normal([0.0, 0.0], 0.5, (I, 2)).astype(dtype)
    obs = rng.normal([12.0, 3.0], 1.0, (J, 2)).astype(dtype)
    psi, v = dtype(0.3), dtype(8.0)
    v_o = np.array([0.5, -4.5], dtype)
    return av, obs, psi, v, v_o


def test_barrier_rows_ordering_and_shapes():
    av, obs, psi, v, v_o = _pair_inputs(3)
    I, J = len(av), len(obs)
    A, b = cbf.barrier_rows(av, obs, psi, v, v_o, PARAMS, L, 0.1)
    assert A.shape == (I * J, 2) and b.shape == (I * J,)
    row = jax.jit(cbf.barrier_row)
    for i in range(I):
        for j in range(J):
            a_row, b_ij = row(av[i], psi, v, obs[j], v_o, PARAMS, L, 0.1)
            np.testing.assert_allclose(A[i * J + j], a_row, rtol=1e-14, atol=0)
            np.testing.assert_allclose(b[i * J + j], b_ij, rtol=1e-14, atol=0)


def test_vmap_over_a_batch_matches_a_loop():
    c = _random_cases(4, 8)
    dl = c["u"][:, 1]
    row = lambda p, psi, v, o, v_o, d: cbf.barrier_row(p, psi, v, o, v_o, PARAMS, L, d)  # noqa: E731
    A, b = jax.vmap(row)(c["p"], c["psi"], c["v"], c["o"], c["v_o"], dl)
    assert A.shape == (8, 2) and b.shape == (8,)
    row_jit = jax.jit(row)
    for k in range(8):
        a_k, b_k = row_jit(c["p"][k], c["psi"][k], c["v"][k], c["o"][k], c["v_o"][k], dl[k])
        np.testing.assert_allclose(A[k], a_k, rtol=1e-14)
        np.testing.assert_allclose(b[k], b_k, rtol=1e-14)
    # and a batch of whole problems through barrier_rows
    av, obs, psi, v, v_o = _pair_inputs(5)
    psis = jnp.array([0.0, 0.3, -1.0])
    A3, b3 = jax.vmap(lambda s: cbf.barrier_rows(av, obs, s, v, v_o, PARAMS, L))(psis)
    assert A3.shape == (3, len(av) * len(obs), 2)
    np.testing.assert_allclose(b3[1], cbf.barrier_rows(av, obs, 0.3, v, v_o, PARAMS, L)[1])


def test_jit_matches_eager_and_gains_are_traced():
    av, obs, psi, v, v_o = _pair_inputs(6)
    traces = []

    def rows(av, obs, psi, v, v_o, params, delta_lin):
        traces.append(None)
        return cbf.barrier_rows(av, obs, psi, v, v_o, params, L, delta_lin)

    jitted = jax.jit(rows)
    for a1, a2, dl in [(1.0, 1.0, 0.0), (0.5, 2.0, 0.2), (3.0, 0.1, -0.3)]:
        params = cbf.BarrierParams(*(jnp.asarray(x) for x in (5.8, a1, a2)))
        A_j, b_j = jitted(av, obs, psi, v, v_o, params, jnp.asarray(dl))
        A_e, b_e = cbf.barrier_rows(av, obs, psi, v, v_o, cbf.BarrierParams(5.8, a1, a2), L, dl)
        np.testing.assert_allclose(A_j, A_e, rtol=1e-13)
        np.testing.assert_allclose(b_j, b_e, rtol=1e-13)
    assert len(traces) == 1  # a sweep over gains and delta_lin compiles once


@pytest.mark.parametrize("traced_params", [False, True])
def test_float32_inputs_stay_float32(traced_params):
    av, obs, psi, v, v_o = _pair_inputs(7, dtype=np.float32)
    params = cbf.BarrierParams()
    if traced_params:
        params = cbf.BarrierParams(*(np.float32(x) for x in params))
    A, b = jax.jit(cbf.barrier_rows)(av, obs, psi, v, v_o, params, np.float32(L))
    assert A.dtype == jnp.float32 and b.dtype == jnp.float32
    a_row, b0 = cbf.barrier_row(av[0], psi, v, obs[0], v_o, params, L, np.float32(0.1))
    assert a_row.dtype == jnp.float32 and b0.dtype == jnp.float32
    A64, b64 = cbf.barrier_rows(*(x.astype(np.float64) for x in (av, obs, psi, v, v_o)),
                                cbf.BarrierParams(), L)  # fmt: skip
    np.testing.assert_allclose(A, A64, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(b, b64, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_coincident_positions_are_finite_with_finite_gradients(dtype):
    """At ``p == o`` the safe norm gives ``n = 0``: rows and d b / d(p, o) stay finite."""
    p = np.array([1.0, -2.0], dtype)
    psi, v, v_o = dtype(0.4), dtype(8.0), np.array([0.0, -4.5], dtype)
    a_row, b = cbf.barrier_row(p, psi, v, p, v_o, PARAMS, L, dtype(0.1))
    assert np.all(np.isfinite(a_row)) and np.isfinite(b)
    np.testing.assert_array_equal(a_row, 0.0)  # n = 0: no input authority at the singularity
    b_of = lambda p, o: cbf.barrier_row(p, psi, v, o, v_o, PARAMS, L, dtype(0.1))[1]  # noqa: E731
    grads = jax.jit(lambda p, o: (jax.grad(b_of, (0, 1))(p, o), jax.jacfwd(b_of, (0, 1))(p, o)))
    for g in jax.tree.leaves(grads(p, p)):
        assert np.all(np.isfinite(g)), g
    A, bs = cbf.barrier_rows(np.stack([p, p]), p[None], psi, v, v_o, PARAMS, L)
    assert np.all(np.isfinite(A)) and np.all(np.isfinite(bs))


# ----------------------------------------------------------------------------- physics


def test_braking_helps_when_the_obstacle_is_ahead():
    """Obstacle straight ahead: ``n = -e_t``, so ``a_row[0] = -1`` and braking raises the CBC."""
    for psi in (0.0, 0.7, -2.5):
        e_t = np.array([np.cos(psi), np.sin(psi)])
        p, o = np.array([3.0, -1.0]), np.array([3.0, -1.0]) + 15.0 * e_t
        a_row, b = cbf.barrier_row(p, psi, 8.0, o, np.zeros(2), PARAMS, L)
        np.testing.assert_allclose(a_row, [-1.0, 0.0], atol=1e-12)
        brake, coast = np.array([-4.0, 0.0]), np.zeros(2)
        assert a_row @ brake + b > a_row @ coast + b


def test_steering_away_from_an_obstacle_on_the_left_helps():
    """Obstacle ahead-left: ``n . e_n < 0``, so ``a_row[1] < 0`` and steering right (delta < 0,
    away) raises the CBC, both in the linearised row and in the exact ``tan`` reference."""
    for psi in (0.0, 1.2):
        e_t, e_n = np.array([np.cos(psi), np.sin(psi)]), np.array([-np.sin(psi), np.cos(psi)])
        p = np.array([0.0, 0.0])
        o = p + 12.0 * e_t + 2.0 * e_n
        a_row, b = cbf.barrier_row(p, psi, 8.0, o, np.zeros(2), PARAMS, L)
        assert a_row[1] < 0
        right, left = np.array([0.0, -0.3]), np.array([0.0, 0.3])
        assert a_row @ right + b > a_row @ left + b
        c = dict(p=p[None], psi=np.array([psi]), v=np.array([8.0]), o=o[None], v_o=np.zeros((1, 2)))
        exact = [float(_cbc_reference(dict(c, u=u[None]), PARAMS)[0][0]) for u in (right, left)]
        assert exact[0] > exact[1]


# ----------------------------------------------------------------------------- numpy twin


def test_numpy_twin_equals_jax():
    """``wbjax.rt.cbf`` against ``wbjax.cbf`` on random inputs, incl. a coincident pair; 1e-10
    relative to ``1 + |value|`` (same float64 formula; only the summation order may differ)."""
    assert rtcbf.BarrierParams() == cbf.BarrierParams()
    assert rtcbf.BarrierParams._fields == cbf.BarrierParams._fields
    rng = np.random.default_rng(8)
    rows_jx, row_jx = jax.jit(cbf.barrier_rows), jax.jit(cbf.barrier_row)
    for trial in range(5):
        I, J = (10, 10) if trial else (1, 3)
        av = rng.normal(0.0, 1.0, (I, 2)) + rng.uniform(-20, 20, 2)
        obs = rng.normal(0.0, 2.0, (J, 2)) + rng.uniform(-20, 20, 2)
        if trial == 1:
            obs[3] = av[2]  # coincident: the safe norm
        psi, v = rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 15.0)
        v_o = rng.uniform(-6, 6, 2)
        params = (5.8, *rng.uniform(0.1, 3.0, 2))
        dl = rng.uniform(*DELTA_BOX)
        A_np, b_np = rtcbf.barrier_rows(av, obs, psi, v, v_o, rtcbf.BarrierParams(*params), L, dl)
        A_jx, b_jx = rows_jx(av, obs, psi, v, v_o, cbf.BarrierParams(*params), L, dl)
        assert isinstance(A_np, np.ndarray) and A_np.shape == (I * J, 2) and b_np.shape == (I * J,)
        np.testing.assert_array_less(np.abs(A_np - A_jx), 1e-10 * (1 + np.abs(A_jx)))
        np.testing.assert_array_less(np.abs(b_np - b_jx), 1e-10 * (1 + np.abs(b_jx)))
        a_np, b0 = rtcbf.barrier_row(av[0], psi, v, obs[-1], v_o, rtcbf.BarrierParams(*params), L)
        a_jx, b0_jx = row_jx(av[0], psi, v, obs[-1], v_o, cbf.BarrierParams(*params), L)
        assert isinstance(b0, float)
        np.testing.assert_array_less(np.abs(a_np - a_jx), 1e-10 * (1 + np.abs(a_jx)))
        assert abs(b0 - b0_jx) < 1e-10 * (1 + abs(b0_jx))
        h_np = rtcbf.barrier(av[0], obs[0], 5.8)
        assert abs(h_np - cbf.barrier(av[0], obs[0], 5.8)) < 1e-12
