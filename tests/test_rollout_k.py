"""The closed loop with K obstacles (issue 15 part B): K = 1 gives main's bits, a hidden obstacle
changes nothing, the obstacle order does not matter, and the filter's step is the K-constraint
QP of the numpy/OSQP solver.

Two compilations for the module (K = 1 and K = 2, float64, 50 steps, 4 x 4 samples, 2 runs),
shared by every test through module-scoped fixtures.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbjax import fusion, rollout, scenarios, sensors
from wbjax.cbf import barrier_rows
from wbjax.methods import METHODS
from wbjax.rt import cvar_qp as rt_qp

sys.path.insert(0, str(Path(__file__).parent / "data"))
from make_k_rollout_golden import CONFIG, N_RUNS, TIMING, cases  # noqa: E402

GOLDEN = np.load(Path(__file__).parent / "data" / "k_rollout_golden.npz")
BATCH = rollout.batch_simulator(CONFIG)
KEYS = rollout.run_keys(0, N_RUNS)
F64 = jnp.float64


def _run(scen, name):
    m = rollout.method(name, dtype=F64)
    return jax.device_get(BATCH(scen, m, KEYS, rollout.DEFAULT_CONTROLLER_PARAMS))


def stack(*scens, visible=None, ids=None):
    """The K-obstacle form of one-obstacle scenarios that differ only in their obstacle."""
    first = scens[0]
    k_form = first._replace(
        obstacle=jnp.stack([s.obstacle for s in scens], axis=1),
        obstacle_velocity=jnp.stack([s.obstacle_velocity for s in scens], axis=1),
        barrier=first.barrier._replace(clearance=jnp.stack([s.barrier.clearance for s in scens])),
        visible=visible,
        ids=None if ids is None else jnp.asarray(ids, jnp.int32),
    )
    return rollout.complete_obstacles(k_form)


@pytest.fixture(scope="module")
def compiled_before():
    return rollout.n_compiled(CONFIG)


@pytest.fixture(scope="module")
def k1(compiled_before):
    """Every method of both golden cases through the K = 1 form."""
    return {(c, n): _run(stack(s), n) for c, s in cases().items() for n in METHODS}


@pytest.fixture(scope="module")
def pair():
    """Scenario 2's crossing VRU (at 2 s) and a second one from the south (at 2.6 s)."""
    a = cases()["iid2"]
    b = scenarios.paper_scenario(2, timing=TIMING, time_to_collision=2.6, side=-1.0, dtype=F64)
    return a, b


FILTER_METHODS = ("none", "CBF", "WB-CBF", "WB-CVaR-CBF", "WB-Gauss-CBF", "WB-CVaR-CBF-lc")


@pytest.fixture(scope="module")
def k2(pair, k1):
    """K = 2: the second obstacle never visible (and far), both visible, and both swapped."""
    a, b = pair
    far = b._replace(obstacle=b.obstacle + 1000.0)
    hidden = jnp.ones((TIMING.n_steps + 1, 2), bool).at[:, 1].set(False)
    out = {}
    for n in FILTER_METHODS:
        out["hidden", n] = _run(stack(a, far, visible=hidden), n)
        out["both", n] = _run(stack(a, b), n)
        out["swapped", n] = _run(stack(b, a, ids=[1, 0]), n)
    return out


def test_k1_gives_mains_bits_for_every_output(k1):
    """Every RunMetrics and Trajectory field of the K = 1 form equals main's one-obstacle loop
    (tests/data/make_k_rollout_golden.py, main at 50324d4) bit for bit, i.i.d. and realistic
    sensing with dropout; the per-obstacle metrics are the run's."""
    for (case, name), (m, tr) in k1.items():
        for part in (m.run, tr):
            for field, value in part._asdict().items():
                want = GOLDEN[f"{case}/{name}/{field}"]
                got = np.asarray(value)
                if field in rollout._PER_OBSTACLE_FIELDS:
                    got = got[:, :, 0]  # the K axis
                np.testing.assert_array_equal(got, want, err_msg=f"{case} {name} {field}")
        np.testing.assert_array_equal(m.obstacles.min_distance[:, 0], m.run.min_distance)
        np.testing.assert_array_equal(m.obstacles.t_min_distance[:, 0], m.run.t_min_distance)
        np.testing.assert_array_equal(~m.obstacles.contact[:, 0], m.run.success)
        np.testing.assert_array_equal(m.obstacles.margin_violation[:, 0], m.run.margin_violation)


def test_the_one_obstacle_form_keeps_its_types_and_shapes():
    """The (T + 1, 2) scenario (today's call) returns RunMetrics and a Trajectory without the K
    axis (its values: main's, by the golden reproduce outputs); K-only fields are refused."""
    scen, method = cases()["real3"], rollout.method("WB-CVaR-CBF", dtype=F64)
    m, tr = jax.eval_shape(lambda k: rollout.simulate(scen, method, k, CONFIG), KEYS[1])
    T = TIMING.n_steps
    assert isinstance(m, rollout.RunMetrics) and m.min_distance.shape == ()
    assert tr.obstacle.shape == (T, 2) and tr.readings.shape == (T, 3, 2)
    assert tr.distance.shape == (T,) and tr.present.shape == (T, 3)
    bad = scen._replace(visible=jnp.ones((T + 1, 1), bool))
    with pytest.raises(ValueError, match="visible needs obstacle"):
        jax.eval_shape(lambda k: rollout.simulate(bad, method, k, CONFIG), KEYS[1])


# 1e-9 (relative and absolute), the filters' float64 feasibility tolerance (rtol 1e-9): the K = 2
# loop runs the K-constraint solver (its K > 1 cut rules, another QP for the point filter) and
# vmaps over the obstacles where the K = 1 loop runs the one-constraint solver on the one
# obstacle; both are exact to that tolerance (measured on the default 10 x 10 loop: up to 2.3e-11
# on CBF's true_cbc, 5.9e-10 on WB-Gauss-CBF's u_safe, 3e-15 on the others' controls).
TOL = 1e-9


def _close(x, y, name, what):
    x, y = np.asarray(x), np.asarray(y)
    if x.dtype == bool or np.issubdtype(x.dtype, np.integer):
        np.testing.assert_array_equal(x, y, err_msg=f"{name} {what}")
    else:
        np.testing.assert_allclose(x, y, rtol=TOL, atol=TOL, err_msg=f"{name} {what}")


def test_an_obstacle_never_visible_changes_nothing(k1, k2):
    """K = 2 whose second obstacle is never visible equals the K = 1 run: metrics, obstacle 1's
    records, and the controls."""
    for name in FILTER_METHODS:
        (m1, t1), (m2, t2) = k1["iid2", name], k2["hidden", name]
        for field, value in m1.run._asdict().items():
            _close(getattr(m2.run, field), value, name, field)
        for field in ("fused", "velocity", "distance", "true_cbc", "present"):
            _close(getattr(t2, field)[:, :, 0], getattr(t1, field)[:, :, 0], name, field)
        _close(t2.u_safe, t1.u_safe, name, "u_safe")
        assert not t2.present[:, :, 1].any() and np.all(t2.velocity[:, :, 1] == 0)


def test_obstacle_order_does_not_matter(k2):
    """Swapping the obstacles (with their identities) swaps the per-obstacle outputs and leaves
    the run's; and the second obstacle matters (the run differs from the hidden one's)."""
    for name in FILTER_METHODS:
        (m, t), (ms, ts) = k2["both", name], k2["swapped", name]
        for field, value in m.run._asdict().items():
            _close(getattr(ms.run, field), value, name, field)
        for field, value in m.obstacles._asdict().items():
            _close(getattr(ms.obstacles, field)[:, ::-1], value, name, field)
        for field in ("fused", "velocity", "distance", "true_cbc", "readings", "obstacle"):
            _close(getattr(ts, field)[:, :, ::-1], getattr(t, field), name, field)
        _close(ts.u_safe, t.u_safe, name, "u_safe")
        np.testing.assert_array_equal(m.run.min_distance, np.min(m.obstacles.min_distance, axis=1))
        np.testing.assert_array_equal(m.run.success, ~np.any(m.obstacles.contact, axis=1))
        if name != "none":
            assert np.max(np.abs(t.u_safe - k2["hidden", name][1].u_safe)) > 1e-2


def test_gauss_k2_loop_gives_mains_bits(k2):
    """The K = 2 WB-Gauss-CBF loop (both obstacles, and swapped) gives main's bits for every
    field, through the Gaussian filter's batching rule (tests/data/make_gauss_k_golden.py, main
    at 2a8f8d9, before the rule)."""
    golden = np.load(Path(__file__).parent / "data" / "gauss_k_golden.npz")
    for case in ("both", "swapped"):
        m, tr = k2[case, "WB-Gauss-CBF"]
        parts = {"run": m.run, "obstacles": m.obstacles, "traj": tr}
        keys = [key for key in golden.files if key.startswith(f"loop/{case}/")]
        assert len(keys) >= 25  # every RunMetrics, per-obstacle and Trajectory field
        for key in keys:
            _, _, part, field = key.split("/")
            got = np.asarray(getattr(parts[part], field))
            np.testing.assert_array_equal(got, golden[key], err_msg=f"{case} {part} {field}")


def test_one_compilation_per_k(k1, k2, compiled_before):
    """Every method, sensing model, visibility and obstacle order ran through two compilations:
    one per K."""
    assert rollout.n_compiled(CONFIG) - compiled_before == 2


def _k_problem(scens, key, k, gps, readings, state, velocity, u_nom):
    """The K-constraint CVaR problem of step k rebuilt from its records (with no dropout every
    sensor is fused: the W2 barycenter of the recorded readings), and the fused means."""
    suite, method = scens[0].suite, rollout.method("WB-CVaR-CBF", dtype=F64)
    cov = sensors.nominal_cov(suite.obstacle)
    av = gps + suite.gps.std * rollout.step_noise(key, k, CONFIG.samples, F64).av
    A, B, means = [], [], []
    for j, scen in enumerate(scens):
        fused = fusion.barycenter(readings[j], cov, method.weights)
        z = rollout.step_noise(rollout.obstacle_key(key, j), k, CONFIG.samples, F64).obstacle
        obs = fused.mean + z @ jnp.linalg.cholesky(fused.cov).T
        a, b = barrier_rows(
            av, obs, state[2], state[3], velocity[j], scen.barrier, CONFIG.params.wheelbase,
            u_nom[1],
        )  # fmt: skip
        A.append(a)
        B.append(b)
        means.append(fused.mean)
    return jnp.stack(A), jnp.stack(B), jnp.stack(means)


def test_filter_step_is_the_k_constraint_qp_of_the_numpy_and_osqp_solvers(pair, k2):
    """At steps where both obstacles are watched and the filter acts, the recorded command is the
    projection onto both CVaR constraints, each over its own I x J samples, as the numpy cutting
    planes and OSQP solve it (rebuilt from the records: the W2 barycenter of the recorded
    readings, the run's AV samples and each obstacle's own samples)."""
    m, tr = k2["both", "WB-CVaR-CBF"]
    problem = jax.jit(lambda *args: _k_problem(pair, *args))
    lo, hi = (np.asarray(x) for x in rollout.input_box(CONFIG.params, F64))
    checked = 0
    for r in range(N_RUNS):
        steps = np.flatnonzero(tr.filtered[r] & np.all(tr.present[r], axis=(1, 2)))
        moved = np.max(np.abs(tr.u_safe[r] - tr.u_nom[r]), axis=1) > 1e-2
        for k in [s for s in steps if moved[s]][:3]:
            A, B, means = jax.device_get(problem(
                KEYS[r], k, tr.gps[r, k], tr.readings[r, k], tr.state[r, k], tr.velocity[r, k],
                tr.u_nom[r, k],
            ))  # fmt: skip
            np.testing.assert_allclose(means, tr.fused[r, k], rtol=0, atol=1e-12)
            args = (A, B, np.asarray(tr.u_nom[r, k]), 0.05, lo, hi)
            cuts = rt_qp.solve(*args, method="cuts")
            qp = rt_qp.solve(*args, method="osqp")
            np.testing.assert_allclose(tr.u_safe[r, k], cuts.u, rtol=0, atol=1e-9)
            np.testing.assert_allclose(tr.u_safe[r, k], qp.u, rtol=0, atol=1e-4)
            assert cuts.feasible == tr.feasible[r, k]
            checked += 1
    assert checked >= 3
