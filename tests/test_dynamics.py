"""Kinematic bicycle, stopping, obstacle tracks: against solve_ivp, closed forms, FD, numpy twin."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from wbjax import dynamics as dyn
from wbjax.rt import dynamics as rtdyn

DT = 0.05
P = dyn.BicycleParams()


def _as_array(state) -> np.ndarray:
    return np.asarray(jnp.stack(state))


def _reference_step(x, u, dt=DT, params=P) -> np.ndarray:
    """DOP853 at rtol = atol = 1e-12 with u held; a terminal event at v = 0 stops the car."""
    a, delta = u

    def f(_, s):
        return [
            s[3] * np.cos(s[2]),
            s[3] * np.sin(s[2]),
            s[3] * np.tan(delta) / params.wheelbase,
            a,
        ]

    def stop(_, s):
        return s[3]

    stop.terminal, stop.direction = True, -1
    if a < 0 and x[3] <= 0:  # already at rest and braking: held
        return np.array([x[0], x[1], x[2], 0.0])
    sol = solve_ivp(
        f, (0.0, dt), x, method="DOP853", rtol=1e-12, atol=1e-12, events=stop if a < 0 else None
    )
    y = sol.y[:, -1].copy()
    if sol.status == 1:
        y[3] = 0.0
    return y


def _random_cases(n, seed=0, v_max=20.0):
    rng = np.random.default_rng(seed)
    xs = np.stack(
        [
            rng.uniform(-50, 50, n),
            rng.uniform(-50, 50, n),
            rng.uniform(-np.pi, np.pi, n),
            rng.uniform(0, v_max, n),
        ],
        axis=1,
    )
    us = np.stack([rng.uniform(P.a_min, P.a_max, n), rng.uniform(P.delta_min, P.delta_max, n)], 1)
    return xs, us


@jax.jit
def _batch_step(xs, us):
    return jax.vmap(lambda x, u: jnp.stack(dyn.bicycle_step(dyn.VehicleState(*x), u, DT, P)))(
        xs, us
    )


def test_step_matches_reference_integration():
    """Worst per-step position error 2.2e-8 m over the box, v in [0, 20] m/s; tolerance 1e-7 m.

    The reference is deterministic (fixed seed), so the 4.5x margin cannot flake.
    """
    xs, us = _random_cases(300)
    ref = np.array([_reference_step(x, u) for x, u in zip(xs, us, strict=True)])
    got = np.asarray(_batch_step(jnp.asarray(xs), jnp.asarray(us)))
    pos_err = np.hypot(*(got[:, :2] - ref[:, :2]).T)
    assert pos_err.max() < 1e-7
    # psi' and v' are polynomial in t under a zero-order hold: RK4 is exact up to rounding.
    assert np.abs(got[:, 2:] - ref[:, 2:]).max() < 1e-12
    assert (got[:, 3] >= 0).all()


def test_rk4_converges_at_fourth_order():
    """Halving the sub-step divides the worst error by ~16 (order 4); 4 sub-steps < 1e-8 m."""
    xs, us = _random_cases(100, seed=1)
    ref = np.array([_reference_step(x, u) for x, u in zip(xs, us, strict=True)])
    errs = {}
    for n in (1, 2, 4):
        step = jax.vmap(
            lambda x, u, n=n: jnp.stack(dyn.bicycle_step(dyn.VehicleState(*x), u, DT, P, n))
        )
        got = np.asarray(step(jnp.asarray(xs), jnp.asarray(us)))
        errs[n] = np.hypot(*(got[:, :2] - ref[:, :2]).T).max()
    assert 8 < errs[1] / errs[2] < 32
    assert errs[4] < 1e-8


def test_rollout_matches_reference_integration():
    """100 steps (5 s) of random inputs from v = 8 m/s: measured 2.7e-10 m; tolerance 1e-8 m."""
    rng = np.random.default_rng(2)
    us = np.stack([rng.uniform(-2.0, 2.0, 100), rng.uniform(-0.3, 0.3, 100)], axis=1)
    x0 = np.array([0.0, 0.0, 0.1, 8.0])
    ref = [x0]
    for u in us:
        ref.append(_reference_step(ref[-1], u))
    ref = np.array(ref)
    got = dyn.rollout_open_loop(dyn.VehicleState(*jnp.asarray(x0)), jnp.asarray(us), DT, P)
    got = np.stack([np.asarray(c) for c in got], axis=1)
    assert got.shape == (101, 4)
    assert np.hypot(*(got[:, :2] - ref[:, :2]).T).max() < 1e-8
    assert np.abs(got[:, 2:] - ref[:, 2:]).max() < 1e-10


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.5])
def test_straight_braking_stops_at_analytic_distance(psi):
    """v0 = 8, a = -6: the car stops after v0^2 / (2 |a|) = 5.333 m and stays; v == 0 exactly."""
    v0, a = 8.0, -6.0
    state = dyn.VehicleState(*jnp.asarray([1.0, -2.0, psi, v0]))
    us = jnp.tile(jnp.asarray([a, 0.0]), (40, 1))  # 2 s, the stop is at 1.333 s
    traj = dyn.rollout_open_loop(state, us, DT, P)
    v = np.asarray(traj.v)
    assert (v >= 0).all()
    assert v[-1] == 0.0
    assert (np.diff(v) <= 0).all()
    dist = v0**2 / (2 * abs(a))
    np.testing.assert_allclose(traj.x[-1], 1.0 + dist * np.cos(psi), atol=1e-12)
    np.testing.assert_allclose(traj.y[-1], -2.0 + dist * np.sin(psi), atol=1e-12)
    stopped = v == 0
    assert stopped.sum() >= 10
    for field in traj:
        assert np.ptp(np.asarray(field)[stopped]) == 0.0  # held at rest


def test_braking_while_steering_never_reverses():
    xs, _ = _random_cases(200, seed=3, v_max=0.5)
    us = np.stack([np.full(200, -6.0), np.linspace(-0.5, 0.5, 200)], axis=1)
    got = np.asarray(_batch_step(jnp.asarray(xs), jnp.asarray(us)))
    ref = np.array([_reference_step(x, u) for x, u in zip(xs, us, strict=True)])
    assert (got[:, 3] == 0.0).sum() == (ref[:, 3] == 0.0).sum() > 80
    assert (got[:, 3] >= 0).all()
    assert np.abs(got - ref).max() < 1e-10


def test_straight_line_is_exact():
    state = dyn.VehicleState(*jnp.asarray([3.0, 4.0, 0.4, 7.0]))
    traj = dyn.rollout_open_loop(state, jnp.zeros((50, 2)), DT, P)
    t = DT * np.arange(51)
    np.testing.assert_allclose(traj.x, 3.0 + 7.0 * np.cos(0.4) * t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.y, 4.0 + 7.0 * np.sin(0.4) * t, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(traj.v, 7.0)


@pytest.mark.parametrize("delta", [0.1, -0.3, 0.5])
def test_constant_speed_circle(delta):
    """Radius L / tan(delta), centre left (delta > 0) of the heading; 200 steps within 1e-8 m."""
    v, psi0, x0, y0 = 8.0, 0.3, 1.0, 2.0
    r = P.wheelbase / np.tan(delta)
    cx, cy = x0 - r * np.sin(psi0), y0 + r * np.cos(psi0)
    us = jnp.tile(jnp.asarray([0.0, delta]), (200, 1))
    traj = dyn.rollout_open_loop(dyn.VehicleState(*jnp.asarray([x0, y0, psi0, v])), us, DT, P)
    psi = psi0 + v * np.tan(delta) / P.wheelbase * DT * np.arange(201)
    np.testing.assert_allclose(traj.psi, psi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj.x, cx + r * np.sin(psi), rtol=0, atol=1e-8)
    np.testing.assert_allclose(traj.y, cy - r * np.cos(psi), rtol=0, atol=1e-8)


def test_input_box_and_clipping():
    u_min, u_max = dyn.input_box(P)
    np.testing.assert_array_equal(u_min, [-6.0, -0.5])
    np.testing.assert_array_equal(u_max, [3.0, 0.5])
    np.testing.assert_array_equal(dyn.clip_input(jnp.asarray([-9.0, 0.7]), P), [-6.0, 0.5])
    np.testing.assert_array_equal(dyn.clip_input(jnp.asarray([5.0, -0.9]), P), [3.0, -0.5])
    np.testing.assert_array_equal(dyn.clip_input(jnp.asarray([1.0, 0.2]), P), [1.0, 0.2])
    state = dyn.VehicleState(*jnp.asarray([0.0, 0.0, 0.0, 5.0]))
    out = dyn.bicycle_step(state, jnp.asarray([10.0, 2.0]), DT, P)
    clipped = dyn.bicycle_step(state, jnp.asarray([3.0, 0.5]), DT, P)
    np.testing.assert_array_equal(_as_array(out), _as_array(clipped))
    u32 = jnp.asarray([9.0, 0.1], dtype=jnp.float32)
    assert dyn.clip_input(u32, P).dtype == jnp.float32


@jax.jit
def _flat_step(z):
    return jnp.stack(dyn.bicycle_step(dyn.VehicleState(*z[:4]), z[4:], DT, P))


@pytest.mark.parametrize(
    "z",
    [
        [0.0, 0.0, 0.2, 0.0, -3.0, 0.1],  # at rest, braking
        [0.0, 0.0, 0.2, 0.0, 0.0, 0.1],  # at rest, a = 0
        [0.0, 0.0, 0.2, 0.0, 2.0, 0.1],  # at rest, accelerating
        [0.0, 0.0, 0.2, 5.0, 0.0, 0.1],  # a = 0
        [0.0, 0.0, 0.2, 0.1, -6.0, 0.1],  # stops within the step
    ],
)
def test_gradients_finite_at_kinks(z):
    jac = jax.jacobian(_flat_step)(jnp.asarray(z))
    assert np.isfinite(np.asarray(jac)).all()
    grad = jax.grad(lambda z: _flat_step(z).sum())(jnp.asarray(z))
    assert np.isfinite(np.asarray(grad)).all()


@pytest.mark.parametrize(
    "z",
    [
        [1.0, -2.0, 0.4, 7.0, 1.2, 0.23],  # generic
        [1.0, -2.0, 0.4, 0.2, -5.0, -0.31],  # stops within the step: tau = -v / a
    ],
)
def test_jacobian_matches_finite_differences(z):
    """Central differences, h = 1e-6: truncation ~1e-12, rounding ~1e-10.

    Measured 3e-10; tolerance 1e-8.
    """
    z = np.asarray(z)
    jac = np.asarray(jax.jacobian(_flat_step)(jnp.asarray(z)))
    h = 1e-6
    fd = np.stack(
        [
            (
                np.asarray(_flat_step(jnp.asarray(z + h * e)))
                - np.asarray(_flat_step(jnp.asarray(z - h * e)))
            )
            / (2 * h)
            for e in np.eye(6)
        ],
        axis=1,
    )
    np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-8)


def test_vmap_batch_equals_single_steps_and_keeps_float32():
    xs, us = _random_cases(16, seed=4)
    batch = np.asarray(_batch_step(jnp.asarray(xs), jnp.asarray(us)))
    for i in range(16):
        single = dyn.bicycle_step(dyn.VehicleState(*jnp.asarray(xs[i])), jnp.asarray(us[i]), DT, P)
        np.testing.assert_allclose(batch[i], _as_array(single), rtol=0, atol=1e-12)
    rollouts = jax.vmap(lambda x, u: dyn.rollout_open_loop(dyn.VehicleState(*x), u, DT, P))(
        jnp.asarray(xs, jnp.float32), jnp.tile(jnp.asarray(us, jnp.float32)[:, None], (1, 10, 1))
    )
    assert rollouts.x.shape == (16, 11)
    assert all(f.dtype == jnp.float32 for f in rollouts)


@pytest.mark.parametrize(("side", "av_start"), [(1.0, (0.0, 0.0)), (-1.0, (-3.0, 2.5))])
def test_collision_course_meets_at_time_to_collision(side, av_start):
    v_ref, vru, ttc = 8.0, 4.5, 2.5  # 50 steps of 0.05 s
    track = dyn.collision_course(v_ref, vru, ttc, side=side, av_start=jnp.asarray(av_start))
    state = dyn.VehicleState(*jnp.asarray([av_start[0], av_start[1], 0.0, v_ref]))
    traj = dyn.rollout_open_loop(state, jnp.zeros((50, 2)), DT, P)
    av = np.array([traj.x[-1], traj.y[-1]])
    np.testing.assert_allclose(av, dyn.obstacle_position(track, ttc), rtol=0, atol=1e-9)
    np.testing.assert_allclose(track.vel, [0.0, -side * vru])  # perpendicular, toward the lane
    assert side * (track.p0[1] - av_start[1]) > 0  # starts on its side


@pytest.mark.parametrize(("enter", "width"), [(10.0, 2.8), (10.0, 5.8), (3.0, 2.8)])
def test_entry_time_by_simulation(enter, width):
    """Dense-time simulation: entry distance is v w / u for any T; T puts the AV per the doc."""
    v_ref, vru = 8.0, 4.5
    ttc = float(dyn.time_to_collision_for_entry(v_ref, vru, enter, width))
    track = dyn.collision_course(v_ref, vru, ttc)
    t = np.linspace(0.0, ttc, 200_001)
    offset = np.abs(np.asarray(dyn.obstacle_position(track, jnp.asarray(t)))[:, 1])
    inside = offset <= width + 1e-12
    t_e = t[np.argmax(inside)]
    av_dist_at_entry = v_ref * (ttc - t_e)
    np.testing.assert_allclose(t_e, ttc - width / vru, atol=2 * (t[1] - t[0]))
    np.testing.assert_allclose(av_dist_at_entry, dyn.entry_distance(v_ref, vru, width), atol=1e-3)
    av_dist_at_start = v_ref * ttc
    if enter >= v_ref * width / vru:
        np.testing.assert_allclose(av_dist_at_start, enter, rtol=1e-12)
        assert av_dist_at_entry <= enter + 1e-3
        assert offset[0] >= width  # starts outside the path
    else:  # raised so the VRU starts on the band edge
        np.testing.assert_allclose(offset[0], width, rtol=1e-12)
    # The entry distance does not depend on T.
    for other in (ttc + 1.0, ttc + 3.7):
        tr = dyn.collision_course(v_ref, vru, other)
        t_in = (float(tr.p0[1]) - width) / vru
        np.testing.assert_allclose(v_ref * (other - t_in), v_ref * width / vru, rtol=1e-12)


def test_rt_twin_matches_jax():
    xs, us = _random_cases(200, seed=5)
    us = us * 1.5  # some outside the box: clipping
    xs[:50, 3] = np.linspace(0.0, 0.3, 50)  # many stop within the step
    us[:50, 0] = -np.abs(us[:50, 0]) - 0.5
    got = np.asarray(_batch_step(jnp.asarray(xs), jnp.asarray(us)))
    rt = np.array(
        [rtdyn.bicycle_step(rtdyn.VehicleState(*x), u, DT) for x, u in zip(xs, us, strict=True)]
    )
    np.testing.assert_allclose(rt, got, rtol=0, atol=1e-10)
    assert rtdyn.BicycleParams() == tuple(P)
    assert rtdyn.SUBSTEPS == dyn.SUBSTEPS
    for side, start in [(1.0, (0.0, 0.0)), (-1.0, (2.0, -1.0))]:
        tr = dyn.collision_course(8.0, 4.5, 1.7, side, jnp.asarray(start))
        tr_rt = rtdyn.collision_course(8.0, 4.5, 1.7, side, start)
        np.testing.assert_allclose(tr_rt.p0, tr.p0, rtol=0, atol=1e-10)
        np.testing.assert_allclose(tr_rt.vel, tr.vel, rtol=0, atol=1e-10)
        ts = np.array([0.0, 0.3, 2.2])
        np.testing.assert_allclose(
            rtdyn.obstacle_position(tr_rt, ts),
            dyn.obstacle_position(tr, jnp.asarray(ts)),
            atol=1e-10,
        )


def test_rt_dynamics_imports_without_jax():
    code = "import sys; sys.modules['jax'] = None; import wbjax.rt.dynamics"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_saturation_passes_gradient_at_its_bounds():
    """An input exactly on a bound has full derivative (jnp.clip would give 1/2)."""
    DEFAULT_PARAMS, VehicleState = dyn.DEFAULT_PARAMS, dyn.VehicleState
    bicycle_step, clip_input = dyn.bicycle_step, dyn.clip_input

    u_on_bound = jnp.array([DEFAULT_PARAMS.a_min, DEFAULT_PARAMS.delta_max])
    jac = jax.jacfwd(lambda u: clip_input(u, DEFAULT_PARAMS))(u_on_bound)
    np.testing.assert_array_equal(jac, np.eye(2))
    outside = jax.jacfwd(lambda u: clip_input(u, DEFAULT_PARAMS))(u_on_bound * 2)
    np.testing.assert_array_equal(outside, np.zeros((2, 2)))
    state = VehicleState(*jnp.array([0.0, 0.0, 0.0, 8.0]))
    dv = jax.grad(lambda u: bicycle_step(state, u, 0.05, DEFAULT_PARAMS).v)(u_on_bound)
    np.testing.assert_allclose(dv[0], 0.05, rtol=1e-12)  # v' = a over one step
