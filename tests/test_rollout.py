"""The closed loop: reproducibility, common random numbers, one compilation, the filter's logic.

All tests share one recording config (one compilation of the closed loop for the module) and
run a handful of float32 runs of the paper's scenarios.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from wbjax import fusion, methods, mpc, rollout, scenarios, sensors
from wbjax.dynamics import DEFAULT_PARAMS, VehicleState, bicycle_step

CFG = rollout.RolloutConfig(record=True)
BATCH = rollout.batch_simulator(CFG)
N = 6


def _run(scenario, name, keys, controller=rollout.DEFAULT_CONTROLLER_PARAMS):
    return jax.device_get(BATCH(scenario, rollout.method(name), keys, controller))


@pytest.fixture(scope="module")
def scen2():
    return scenarios.paper_scenario(2)


@pytest.fixture(scope="module")
def compiled_before():
    """Compilations of CFG's batch simulator before this module's runs: another module (test_sil's
    reference run) may have compiled the same config for other shapes earlier in the session."""
    return rollout.n_compiled(CFG)


@pytest.fixture(scope="module")
def runs(scen2, compiled_before):
    keys = rollout.run_keys(0, N)
    return keys, {name: _run(scen2, name, keys) for name in methods.METHODS}


def _assert_tree_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_run_is_bit_reproducible_from_its_key(scen2, runs):
    """The same keys in the same batch layout give the same runs to the last bit (the layout
    matters only through XLA's shape-dependent vectorisation of reductions, in the last bits;
    ``study.evaluate`` fixes it by run index, see test_study). Changing only the other runs
    of the batch does not change run 3."""
    keys, out = runs
    again = _run(scen2, "WB-CVaR-CBF", keys)
    _assert_tree_equal(out["WB-CVaR-CBF"], again)
    others = keys.at[jnp.array([0, 1, 2, 4, 5])].set(rollout.run_keys(99, 5))
    mixed = _run(scen2, "WB-CVaR-CBF", others)
    _assert_tree_equal(
        jax.tree.map(lambda x: x[3], out["WB-CVaR-CBF"]), jax.tree.map(lambda x: x[3], mixed)
    )


def test_all_methods_see_identical_noise(runs):
    """Each method's recorded readings are truth + bias + std * step_noise(key, k): the same
    standard draws for every method, whatever path its own AV took."""
    keys, out = runs
    suite = sensors.preset(2)
    steps = jnp.arange(CFG.timing.n_steps)
    for name, (_, tr) in out.items():
        for r in (0, N - 1):
            noise = jax.vmap(
                lambda k, r=r: rollout.step_noise(keys[r], k, CFG.samples, jnp.float32)
            )(steps)
            gps = tr.state[r, :, :2] + suite.gps.bias + suite.gps.std * noise.sensors.gps
            obs = (
                tr.obstacle[r][:, None]
                + suite.obstacle.bias
                + suite.obstacle.std * noise.sensors.obstacle
            )
            np.testing.assert_array_equal(tr.gps[r], np.asarray(gps), err_msg=name)
            # to 1e-5 m, not bitwise: XLA contracts truth + bias + std * z into an FMA
            np.testing.assert_allclose(tr.readings[r], np.asarray(obs), atol=1e-5, err_msg=name)


def test_one_compilation_for_every_method_and_scenario(runs, compiled_before):
    for k in (1, 3):
        scen = scenarios.paper_scenario(k, detect_range=12.0)
        for name in ("CBF", "WB-CVaR-CBF"):
            _run(scen, name, rollout.run_keys(1, N))
    # every method of the runs fixture and these scenarios: one compilation between them (none
    # if an earlier module compiled these shapes already)
    assert rollout.n_compiled(CFG) - compiled_before <= 1
    assert rollout.n_compiled(CFG) >= 1


def test_metrics_agree_with_the_trajectory(runs, scen2):
    _, out = runs

    def final(state, u):
        s = bicycle_step(VehicleState(*state), u, CFG.timing.dt, DEFAULT_PARAMS)
        return jnp.stack(s)

    for m, tr in out.values():
        end = jax.vmap(final)(tr.state[:, -1], tr.u_safe[:, -1])
        d_end = np.linalg.norm(np.asarray(end)[:, :2] - np.asarray(scen2.obstacle[-1]), axis=1)
        np.testing.assert_allclose(
            m.min_distance, np.minimum(tr.distance.min(axis=1), d_end), rtol=1e-6
        )
        np.testing.assert_array_equal(m.success, m.min_distance > scenarios.CLEARANCE_SUCCESS)
        np.testing.assert_array_equal(m.filter_steps, tr.filtered.sum(axis=1))
        np.testing.assert_array_equal(m.infeasible_steps, (~tr.feasible).sum(axis=1))
        np.testing.assert_allclose(m.max_decel, np.maximum(-tr.u_safe[..., 0].min(axis=1), 0))
        np.testing.assert_allclose(m.max_lateral, np.abs(tr.state[..., 1]).max(axis=1))


def test_none_never_filters_and_collides(runs):
    m, tr = runs[1]["none"]
    assert np.all(m.filter_steps == 0)
    np.testing.assert_array_equal(tr.u_safe, tr.u_nom)
    # the MPC alone drives the collision course: the VRU hits the AV
    assert np.all(~m.success) and np.all(m.min_distance < 1.0)


def test_filters_keep_the_clearance(runs):
    for name in methods.PAPER_METHODS:
        m, tr = runs[1][name]
        assert np.all(m.success), name
        assert np.all(m.infeasible_steps == 0), name
        assert np.all(m.active_steps > 0), name
        box = np.asarray([DEFAULT_PARAMS.a_min, DEFAULT_PARAMS.delta_min])
        assert np.all(tr.u_safe >= box) and np.all(tr.u_safe[..., 0] <= DEFAULT_PARAMS.a_max)


def test_late_detection_gates_the_filter():
    """With detect_range the readings and the filter start only once the VRU is in range; an
    infeasible filter then takes the least-violation action, or u_nom with the naive fallback."""
    scen = scenarios.paper_scenario(2, detect_range=9.0)
    keys = rollout.run_keys(7, N)
    m, tr = _run(scen, "WB-CVaR-CBF", keys)
    in_range = tr.distance <= 9.0
    np.testing.assert_array_equal(tr.present.any(axis=-1), in_range)
    np.testing.assert_array_equal(
        tr.filtered, np.logical_or.accumulate(in_range, axis=1) & in_range
    )
    assert np.any(~tr.feasible)  # 9 m at 8 m/s is too late for the 5.8 m margin
    naive = rollout.DEFAULT_CONTROLLER_PARAMS._replace(nominal_fallback=True)
    m2, tr2 = _run(scen, "WB-CVaR-CBF", keys, naive)
    first = np.argmax(~tr2.feasible, axis=1)
    for r in range(N):
        if np.any(~tr2.feasible[r]):
            k = first[r]
            np.testing.assert_array_equal(tr2.u_safe[r, k], tr2.u_nom[r, k])
            # the same step without the fallback brakes harder than u_nom
            assert tr.u_safe[r, k, 0] < tr.u_nom[r, k, 0]
    assert np.mean(m2.success) <= np.mean(m.success)


FAST_MPC = {"layout": "scalar", "tol": 1e-4}
"""Issue 20's cheaper MPC options (``RolloutConfig(mpc_layout="scalar", mpc_tol=1e-4)``)."""


@pytest.mark.parametrize("options", [{}, FAST_MPC], ids=["default", "scalar-tol1e-4"])
def test_closed_loop_mpc_accuracy(runs, scen2, options):
    """At replanning steps, u_nom (``mpc_warm_iterations`` iLQR iterations from the shifted plan
    with feedback) against the same solve run to convergence (30 iterations from the same warm
    start, same state and previous input). The chain of plans is replayed in float64 along the
    recorded (float32) trajectory; it reproduces the recorded u_nom to float32 accuracy (in
    float32 the projected-gradient residual stalls near 0.04, so convergence is measured in
    float64, as ``wbjax crossval`` does). With the second-order
    state term (``solve_mpc(second_order=True)``) the default 4 warm iterations reach the
    converged plan to 1e-3 also during the avoidance, the car ~8 m off the lane with the steering
    overridden (measured ~3e-4; Gauss-Newton alone: up to ~0.1 m/s^2 after 2 iterations;
    README, "MPC"). With issue 20's options (the passes on entries, the early exit at 1e-4,
    still at most 4 iterations) the same bar holds along the same recorded trajectory."""
    _, tr = runs[1]["WB-CVaR-CBF"]
    H, every = CFG.mpc.horizon, CFG.timing.replan_every
    ks = np.arange(0, CFG.timing.n_steps, every)
    f64 = jnp.float64
    states = jnp.asarray(tr.state[:, ks], f64)
    u_prev = jnp.concatenate([jnp.zeros_like(tr.u_safe[:, :1]), tr.u_safe[:, ks[1:] - 1]], 1)
    u_prev = jnp.asarray(u_prev, f64)
    reference = jax.tree.map(lambda x: jnp.asarray(x, f64), scen2.reference)

    def solve(state, u_p, j, previous, iterations, **kw):
        ref = scenarios.reference_window(reference, j, H)
        policy = mpc.shift_policy(previous)
        return mpc.solve_mpc(
            VehicleState(*state), ref, policy.U, u_p, mpc.MPCWeights(), DEFAULT_PARAMS, CFG.mpc,
            iterations, policy=policy, **kw,
        )  # fmt: skip

    @jax.jit
    @jax.vmap
    def replay(states, u_prev):
        """The rollout's chain of plans, and each plan run to convergence from its warm start."""
        plan0 = mpc.zero_solution(H, states.dtype)

        def body(previous, xs):
            state, u_p, j = xs
            warm = solve(state, u_p, j, previous, CFG.mpc_warm_iterations, **options)
            converged = solve(state, u_p, j, previous, 30)
            return warm, (warm.u0, converged.u0, converged.grad_norm)

        return lax.scan(body, plan0, (states, u_prev, jnp.arange(len(ks))))[1]

    got, want, residual = jax.device_get(replay(states, u_prev))
    np.testing.assert_allclose(got, tr.u_nom[:, ks], atol=5e-3)  # the rollout's chain
    assert residual.max() < 1e-5  # converged
    err = np.abs(got - want).max(axis=-1)
    avoiding = np.abs(tr.state[:, ks, 1]) > 4.0
    assert avoiding.sum() > 10
    assert err.max() < 1e-3, err.max()


def test_rollout_barycenter_is_exact_for_sensor_covariances():
    """fusion_iters=0 (the rollout's default) equals 10 Newton steps for diagonal covariances.
    Jitted, as in the rollout: one compilation per ``iters`` (eager, each call re-traced its
    loops: ~15x slower)."""
    bary = jax.jit(fusion.barycenter, static_argnames="iters")
    rng = np.random.default_rng(1)
    for _ in range(20):
        std = rng.uniform(0.05, 2.0, (3, 2))
        covs = jnp.asarray(std[:, :, None] ** 2 * np.eye(2))
        means = jnp.asarray(rng.normal(size=(3, 2)))
        w = jnp.asarray(rng.dirichlet(np.ones(3)))
        a = bary(means, covs, w, iters=0)
        b = bary(means, covs, w, iters=10)
        np.testing.assert_allclose(a.cov, b.cov, rtol=1e-12)
        np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12)


def test_dropout_fixed_weights_hold_and_adaptive_renormalises():
    """Camera and V2X drop out (30%, 50% of the steps). WB-CVaR-CBF (fixed weights) fuses every
    sensor delivered at least once, a dropped one at its last delivered reading; the adaptive
    method fuses the fresh readings only, weights renormalised. Checked against numpy: the
    delivered mask from step_noise's uniforms, the zero-order hold of the recorded fresh readings
    and the barycenter mean ``sum_s w_s x_s / sum_s w_s`` over the fused sensors (float32: 1e-5 m).
    """
    drop = np.array([0.0, 0.3, 0.5])
    suite = sensors.make_suite(sigma_gps=0.5, dropout=drop, dtype=jnp.float32)
    scen = scenarios.paper_scenario(2, suite=suite)
    keys = rollout.run_keys(5, N)
    steps = jnp.arange(CFG.timing.n_steps)
    uniforms = jax.vmap(
        lambda key: jax.vmap(
            lambda k: rollout.step_noise(key, k, CFG.samples, jnp.float32).sensors.dropout_u
        )(steps)
    )(keys)
    delivered = np.asarray(uniforms) >= drop  # (N, T, 3)
    w = np.asarray(methods.PAPER_WEIGHTS)
    fused = {}
    for name in ("WB-CVaR-CBF", "WB-CVaR-CBF-adaptive"):
        assert bool(rollout.method(name).hold) == (name == "WB-CVaR-CBF")
        _, tr = _run(scen, name, keys)
        fresh = np.asarray(tr.readings, np.float64)
        if name == "WB-CVaR-CBF":
            x, mask = fresh.copy(), delivered.copy()
            for t in range(1, x.shape[1]):
                x[:, t] = np.where(delivered[:, t, :, None], fresh[:, t], x[:, t - 1])
                mask[:, t] |= mask[:, t - 1]
        else:
            x, mask = fresh, delivered
        np.testing.assert_array_equal(tr.present, mask, err_msg=name)
        ww = w * mask
        ref = np.sum((ww / ww.sum(-1, keepdims=True))[..., None] * x, axis=-2)
        np.testing.assert_allclose(tr.fused, ref, atol=1e-5, err_msg=name)
        fused[name] = np.asarray(tr.fused)
    assert np.max(np.abs(fused["WB-CVaR-CBF"] - fused["WB-CVaR-CBF-adaptive"])) > 0.1


def test_method_validation():
    with pytest.raises(ValueError, match="unknown method"):
        rollout.method("MPC-CBF")
    with pytest.raises(ValueError, match="weights"):
        rollout.method("WB-CBF", weights=(0.5, 0.5))
    with pytest.raises(ValueError, match="eps"):
        rollout.method("WB-CVaR-CBF", eps=1.0)
    with pytest.raises(ValueError, match="MPC step"):
        scenarios.paper_scenario(1, timing=scenarios.Timing(replan_every=3))


def test_default_steer_rate_reproduces_the_golden_runs(runs):
    """``RolloutConfig.steer_rate`` (issue 17) defaults to None: today's loop bit for bit, against
    the outputs of main's code before the option existed (tests/data/rollout_golden_4a784e6.npz,
    made by tests/data/make_golden_issue17.py on commit 4a784e6)."""
    from pathlib import Path

    assert CFG.steer_rate is None
    golden = np.load(Path(__file__).parent / "data" / "rollout_golden_4a784e6.npz")
    _, out = runs
    for name in ("none", "CBF", "WB-CVaR-CBF", "WB-Gauss-CBF"):
        metrics, traj = out[name]
        np.testing.assert_array_equal(np.asarray(traj.u_safe), golden[f"{name}/u_safe"])
        np.testing.assert_array_equal(
            np.asarray(metrics.min_distance), golden[f"{name}/min_distance"]
        )


def test_default_mpc_options_reproduce_the_golden_runs(runs):
    """``RolloutConfig.mpc_layout`` / ``mpc_tol`` (issue 20) default to today's MPC (``"array"``,
    no early exit): the runs fixture's loop, bit for bit main's (the golden files of the test
    above, made before the options existed)."""
    assert CFG.mpc_layout == "array" and CFG.mpc_tol is None
    assert CFG == rollout.RolloutConfig(record=True, mpc_layout="array", mpc_tol=None)
    golden = np.load(Path(__file__).parent / "data" / "rollout_golden_4a784e6.npz")
    metrics, traj = runs[1]["WB-CVaR-CBF"]
    np.testing.assert_array_equal(np.asarray(traj.u_safe), golden["WB-CVaR-CBF/u_safe"])
    np.testing.assert_array_equal(
        np.asarray(metrics.min_distance), golden["WB-CVaR-CBF/min_distance"]
    )


def test_compiled_filters_give_the_full_loops_bits(scen2, runs):
    """``RolloutConfig.filters`` (issue 20) compiles only some filters (the others' branches a
    stub): the methods it compiles give the full loop's runs bit for bit (every field), one
    outside it is refused at the edge (``check_compiled``) and gets NaN, infeasible steps in the
    loop itself; None (the default) is the full loop (the golden tests above)."""
    assert CFG.filters is None
    config = CFG._replace(filters=rollout.filters_of(("CBF", "WB-CBF", "WB-CVaR-CBF")))
    assert config.filters == ("none", "point", "cvar")
    pruned = rollout.batch_simulator(config)
    keys, out = runs
    for name in ("none", "CBF", "WB-CBF", "WB-CVaR-CBF"):
        rollout.check_compiled(rollout.method(name), config)
        got = jax.device_get(pruned(scen2, rollout.method(name), keys,
                                    rollout.DEFAULT_CONTROLLER_PARAMS))  # fmt: skip
        _assert_tree_equal(got, out[name])
    gauss = rollout.method("WB-Gauss-CBF")
    with pytest.raises(ValueError, match="'gauss' is not compiled in RolloutConfig.filters"):
        rollout.check_compiled(gauss, config)
    metrics, traj = jax.device_get(pruned(scen2, gauss, keys, rollout.DEFAULT_CONTROLLER_PARAMS))
    assert np.all(metrics.infeasible_steps == metrics.filter_steps)
    assert np.all(metrics.filter_steps > 0) and np.isnan(traj.u_safe).any()


@pytest.mark.parametrize("filters", [("point", "cvar"), ("none", "none"), ["none"], ("none", "x")])
def test_bad_filters_are_refused(scen2, filters):
    with pytest.raises(ValueError, match="RolloutConfig.filters must be None or a tuple"):
        rollout.simulate(scen2, rollout.method("none"), rollout.run_keys(0, 1)[0],
                         CFG._replace(filters=filters))  # fmt: skip


@pytest.mark.parametrize(
    "kw, match",
    [({"mpc_layout": "entries"}, "RolloutConfig.mpc_layout must be one of"),
     ({"mpc_tol": -1e-4}, "RolloutConfig.mpc_tol must be None or a finite number > 0")],
)  # fmt: skip
def test_bad_mpc_options_are_refused(scen2, kw, match):
    with pytest.raises(ValueError, match=match):
        rollout.batch_simulator(rollout.RolloutConfig(**kw))(
            scen2, rollout.method("CBF"), rollout.run_keys(0, 1), rollout.DEFAULT_CONTROLLER_PARAMS
        )


def test_k1_closed_loop_equals_main_bit_for_bit(runs):
    """The closed loop with the K-constraint filters (K = 1) gives main's bits: every method,
    6 runs of scenario 2 (tests/data/make_k1_golden.py, main at 4a784e6)."""
    golden = np.load(Path(__file__).parent / "data" / "k1_golden.npz")
    _, by_name = runs
    compared = 0
    for name, (metrics, traj) in by_name.items():
        # every method and field main had (those added since, e.g. by issue 14, have no golden)
        fields = [k[len(f"loop_{name}_") :] for k in golden.files if k.startswith(f"loop_{name}_")]
        fields = [f for f in fields if f not in ("u_safe", "feasible")]
        if not fields:
            continue
        compared += 1
        assert set(fields) <= set(metrics._fields), (name, fields)
        for f in fields:
            v = getattr(metrics, f)
            np.testing.assert_array_equal(np.asarray(v), golden[f"loop_{name}_{f}"], err_msg=name)
        np.testing.assert_array_equal(traj.u_safe, golden[f"loop_{name}_u_safe"], err_msg=name)
        np.testing.assert_array_equal(traj.feasible, golden[f"loop_{name}_feasible"], err_msg=name)
    assert compared == 8  # the eight methods of main at 4a784e6 (none included)


def test_paper_scenario_file_runs_bit_for_bit_as_the_preset(runs):
    """wbjax/data/scenarios/paper2.toml through the closed loop: the preset's runs, bit for bit,
    for every method (the preset's own runs are the `runs` fixture)."""
    from wbjax import scenario_build, scenario_file

    keys, by_name = runs
    scen, timing = scenario_build.to_scenario(scenario_file.shipped("paper2"))
    assert timing == CFG.timing
    for name in rollout.METHODS:
        _assert_tree_equal(_run(scen, name, keys), by_name[name])


def test_curved_road_file_is_followed(tmp_path):
    """A K = 1 scenario file on a left bend (radius 40 m from the start, points every 2 m): the
    MPC alone follows the road (centre within 0.3 m of the polyline, heading along it), with the
    obstacle standing far off the road (never in the way)."""
    from wbjax import road as road_lib
    from wbjax import scenario_build, scenario_file

    phi = np.linspace(0.0, 2.0, 41)
    pts = np.stack([40 * np.sin(phi), 40 * (1 - np.cos(phi))], axis=1)
    text = f"""
name = "bend"
steps = 120
sensing = "scenario1"
[ego]
start = [0.0, 0.0, 0.0, 8.0]
[road]
centerline = {pts.tolist()}
speed = 8.0
[[obstacle]]
radius = 1.0
waypoints = [[0.0, -50.0, -50.0]]
"""
    (tmp_path / "bend.toml").write_text(text)
    spec = scenario_file.load(tmp_path / "bend.toml")
    scen, _ = scenario_build.to_scenario(spec)
    _, traj = _run(scen, "none", rollout.run_keys(0, N))
    xy = np.asarray(traj.state)[:, :, :2].astype(float)
    off = [[road_lib.project(spec.road, p)[1] for p in run] for run in xy]
    assert np.max(off) < 0.3, np.max(off)
    s_end = road_lib.project(spec.road, xy[0, -1])[0]
    assert s_end > 40.0  # it went round the bend, not straight on
    psi = np.asarray(traj.state)[0, -1, 2]
    assert abs(psi - road_lib.heading_at(spec.road, s_end)) < 0.05


def _scan_eqn(jaxpr):
    """The closed loop's scan (the 120-step one) in a traced batch program."""
    for eqn in jaxpr.eqns:
        if eqn.primitive is lax.scan_p and eqn.params["length"] == CFG.timing.n_steps:
            return eqn
        for value in eqn.params.values():
            inner = getattr(value, "jaxpr", None)  # a ClosedJaxpr's jaxpr (e.g. pjit's)
            found = _scan_eqn(inner) if inner is not None else None
            if found is not None:
                return found
    return None


def test_batched_carry_gives_the_plain_vmaps_program(scen2):
    """``batch_simulator`` hands the loop its carry already batched (``_carry_batch_axes``), so
    vmapping the scan batches the step once instead of iterating to the fixed point: the scan it
    builds, batched step included, is the plain ``vmap(simulate)``'s, equation for equation,
    with the same operands batched (the lowered body then is the same program: same bits)."""
    keys = rollout.run_keys(0, 3)
    method, ctrl = rollout.method("WB-CVaR-CBF"), rollout.DEFAULT_CONTROLLER_PARAMS

    def plain(scenario, method, keys, controller):
        return jax.vmap(lambda k: rollout.simulate(scenario, method, k, CFG, controller))(keys)

    ours = BATCH.trace(scen2, method, keys, ctrl).jaxpr.jaxpr
    theirs = jax.jit(plain).trace(scen2, method, keys, ctrl).jaxpr.jaxpr
    a, b = _scan_eqn(ours), _scan_eqn(theirs)
    assert a is not None and b is not None
    assert str(a.params["jaxpr"]) == str(b.params["jaxpr"])
    assert {k: v for k, v in a.params.items() if k != "jaxpr"} == {
        k: v for k, v in b.params.items() if k != "jaxpr"
    }
    assert [v.aval for v in a.invars] == [v.aval for v in b.invars]  # batched the same way


def test_alias_padding_keeps_large_batches_off_4kib_multiples():
    """``alias_padding`` (the scalar MPC layout's batch padding): none below 4 KiB per array or
    away from a multiple, else the fewest runs that move ``n * itemsize mod 4096`` into
    [64, 4032] bytes."""
    for n, itemsize, want in ((6, 4, 0), (1000, 4, 0), (2000, 4, 0), (2048, 4, 16),
                              (2040, 4, 24), (1024, 8, 8), (4096, 4, 16)):  # fmt: skip
        p = rollout.alias_padding(n, itemsize)
        assert p == want, (n, itemsize, p)
        if p:
            assert 64 <= ((n + p) * itemsize) % 4096 <= 4032
            assert not 64 <= ((n + p - 1) * itemsize) % 4096 <= 4032
