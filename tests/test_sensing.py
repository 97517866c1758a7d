"""Sensor processes (issue 14): the default is today's model bit for bit, the processes are traced
data of the one compiled loop, the Gauss-Markov GPS error has its stated statistics, rates and
latencies give the readings and ages they should, and the JAX and numpy twins agree.

The closed-loop checks share one compilation of the default batch simulator at the golden batch
shape (4 runs, as tests/test_study.py) and, for the recorded runs, test_rollout's (6 runs,
``record=True``).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from wbjax import rollout, scenarios, sensors, study
from wbjax.reference.closed_loop import sensor_draws
from wbjax.rt import sensors as rt_sensors
from wbjax.rt.sensors import REALISTIC, SensingError, SensingSpec

DATA = Path(__file__).resolve().parent / "data"
sys.path.insert(0, str(DATA))
import make_golden_sensing as golden  # noqa: E402

sys.path.pop(0)

DT = 0.05


# ----------------------------------------------------------------------------- bit for bit


def test_default_sensing_reproduces_main_bit_for_bit():
    """Every method in the paper's three scenarios, and late detection with V2X dropout (with
    and without the naive fallback): 384 runs, each figure equal to the last bit to the
    output of main's code before the sensor processes (tests/data/golden_default_sensing.*)."""
    data = np.load(DATA / "golden_default_sensing.npz")
    meta = json.loads((DATA / "golden_default_sensing.json").read_text())
    assert len(meta["commit"]) == 40 and meta["runs_per_cell"] == golden.RUNS
    cells = golden.cells()
    assert [c[0] for c in cells] == meta["cells"]
    for name, scen, m, controller in cells:
        frame = study.evaluate(
            scen, rollout.method(m), n_runs=golden.RUNS, seed=golden.SEED,
            controller=controller, chunk_size=golden.CHUNK,
        )  # fmt: skip
        for f in golden.FIELDS:
            np.testing.assert_array_equal(frame[f].to_numpy(), data[f"{name}/{f}"], err_msg=name)


def _suite(k: int, spec: SensingSpec, dtype=jnp.float32):
    return sensors.with_sensing(sensors.preset(k, dtype), spec)


def test_sweeping_the_processes_does_not_recompile():
    """gps_tau, rates, latencies, relative_frame and latency compensation are traced data: a
    sweep over them (and over methods) runs through the one compiled closed loop."""
    keys_runs = dict(n_runs=golden.CHUNK, seed=1, chunk_size=golden.CHUNK)
    study.evaluate(scenarios.paper_scenario(2), rollout.method("CBF"), **keys_runs)
    before = rollout.n_compiled()
    specs = [
        SensingSpec(gps_tau=30.0),
        SensingSpec(rates=(10.0, 30.0, 2.0)),
        SensingSpec(latencies=(0.1, 0.0, 0.5)),
        SensingSpec(relative_frame=True),
        REALISTIC,
    ]
    for spec in specs:
        scen = scenarios.paper_scenario(2, suite=_suite(2, spec))
        for m in ("WB-CVaR-CBF", "WB-CVaR-CBF-lc"):
            out = study.evaluate(scen, rollout.method(m), **keys_runs)
            assert np.isfinite(out["min_distance"]).all()
    assert rollout.n_compiled() == before


# ----------------------------------------------------------------------------- processes alone


def _run_sense(suite, key, n_steps, av, track, detect_range=math.inf):
    """``sensors.sense`` scanned over ``n_steps`` steps: per step (gps, obstacle, stamp,
    delivered); ``av`` (T, 2) the true AV positions, ``track`` (T + 1, 2) the obstacle's."""
    dtype = track.dtype
    samples = (1, 1)

    def body(state, k):
        noise = rollout.step_noise(key, k, samples, dtype).sensors
        d = jnp.linalg.norm(av[k] - track[k])
        out, state = sensors.sense(
            state, suite, key, k, noise, av[k], d, track, jnp.asarray(detect_range, dtype), DT
        )
        return state, (out.gps, out.obstacle, out.stamp, out.delivered)

    _, out = lax.scan(body, sensors.sensing_init(n_steps, dtype), jnp.arange(n_steps))
    return out


_SENSE = jax.jit(_run_sense, static_argnums=2)


@pytest.fixture(scope="module")
def gm_errors():
    """GPS errors ``gps - truth - bias`` of 4,000 runs x 120 steps (float64), per tau."""
    T, B = 120, 4000
    av = jnp.zeros((T, 2), jnp.float64)
    track = jnp.ones((T + 1, 2), jnp.float64) * 50.0

    @jax.jit
    def errors(tau, keys):
        suite = sensors.make_suite(sigma_gps=0.5, mu_gps=0.3, dtype=jnp.float64, gps_tau=tau)
        gps = jax.vmap(lambda k: _run_sense(suite, k, T, av, track)[0])(keys)
        return gps - 0.3

    keys = rollout.run_keys(11, B)
    return {tau: np.asarray(errors(jnp.asarray(tau), keys)) for tau in (0.0, 0.5, math.inf)}


@pytest.mark.parametrize("tau", [0.0, 0.5, math.inf])
def test_gauss_markov_gps_error_is_stationary_with_the_stated_autocorrelation(gm_errors, tau):
    """Std 0.5 m at every time (stationary from the start) and lag-k autocorrelation
    ``exp(-k dt / tau)`` (tau = 0: 0; inf: 1), within 4 standard errors of 4,000 runs."""
    e = gm_errors[tau]  # (B, T, 2)
    B = e.shape[0]
    se_std = 0.5 / math.sqrt(2 * B)
    for k in (0, 1, 60, 119):
        std = e[:, k].std(axis=0)
        np.testing.assert_allclose(std, 0.5, atol=4 * se_std, err_msg=f"step {k}")
        np.testing.assert_allclose(e[:, k].mean(axis=0), 0.0, atol=4 * 0.5 / math.sqrt(B))
    t0 = 10
    for lag in (1, 5, 20, 100):
        rho = 0.0 if tau == 0 else math.exp(-lag * DT / tau)
        se = max((1 - rho**2) / math.sqrt(B), 1e-9)
        for axis in (0, 1):
            r = np.corrcoef(e[:, t0, axis], e[:, t0 + lag, axis])[0, 1]
            assert abs(r - rho) <= 4 * se + 1e-12, (tau, lag, axis, r, rho)


def _twin_setup(spec: SensingSpec, n_steps: int = 100, dropout=(0.1, 0.2, 0.3)):
    dtype = jnp.float64
    suite = sensors.with_sensing(
        sensors.make_suite(
            sigma_gps=0.5, mu_gps=(0.2, -0.1), lidar=(0.05, 0.1), camera=(0.0, 0.2),
            v2x=(-1.0, 1.0), dropout=jnp.asarray(dropout, dtype), dtype=dtype,
        ),
        spec,
    )  # fmt: skip
    t = np.arange(n_steps + 1) * DT
    track = np.stack([30.0 + 0.0 * t, 12.0 - 4.5 * t], axis=1)
    av = np.stack([8.0 * t[:-1], 0.3 * np.sin(t[:-1])], axis=1)
    return suite, track, av


@pytest.mark.parametrize(
    "spec",
    [
        SensingSpec(),
        SensingSpec(gps_tau=2.0, rates=(10.0, 30.0, 4.0), latencies=(0.1, 0.07, 0.5)),
        SensingSpec(
            gps_tau=30.0, rates=(10.0, 20.0, 10.0), latencies=(0.1, 0.1, 0.3), relative_frame=True
        ),  # fmt: skip
    ],
)
def test_jax_and_numpy_twins_equal_on_the_same_draws(spec):
    """``wbjax.sensors.sense`` and ``wbjax.rt.sensors.SensorWorld`` (the SIL world's and the
    reference's) give the same readings, stamps and deliveries on the same draws, float64."""
    n_steps, detect_range = 100, 25.0
    suite, track, av = _twin_setup(spec, n_steps)
    key = rollout.run_keys(5, 3)[2]
    gps, obs, stamp, delivered = jax.device_get(
        _SENSE(suite, key, n_steps, jnp.asarray(av), jnp.asarray(track), detect_range)
    )
    n_draws = rt_sensors.max_index(spec.rates, spec.latencies, n_steps, DT) + 1
    world = rt_sensors.SensorWorld(
        gps_tau=spec.gps_tau, rates=spec.rates, latencies=spec.latencies,
        relative=spec.relative(), gps_bias=(0.2, -0.1), gps_std=(0.5, 0.5),
        obs_bias=[(0.05, 0.05), (0.0, 0.0), (-1.0, -1.0)],
        obs_std=[(0.1, 0.1), (0.2, 0.2), (1.0, 1.0)], dropout=(0.1, 0.2, 0.3),
        detect_range=detect_range, track=track, dt=DT, draws=sensor_draws(key, n_draws),
    )  # fmt: skip
    n_delivered = 0
    for k in range(n_steps):
        w = world.step(k, av[k])
        np.testing.assert_allclose(w.gps, gps[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(w.stamp, stamp[k], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(w.delivered, delivered[k])
        np.testing.assert_allclose(w.obstacle, obs[k], rtol=0, atol=1e-12)
        n_delivered += w.delivered.sum()
    # the out-of-range start, the losses and the arrivals all happened
    assert 0.3 * 3 * n_steps < n_delivered < 0.95 * 3 * n_steps


def test_default_sense_is_todays_readings():
    """With the default processes ``sense`` gives ``readings_from_noise`` of the step's own draws:
    every reading made and delivered at its step, the GPS i.i.d."""
    n_steps = 100  # the twin test's compiled shape
    suite, track, av = _twin_setup(SensingSpec(), n_steps, dropout=(0.0, 0.0, 0.0))
    key = rollout.run_keys(2, 1)[0]
    gps, obs, stamp, delivered = jax.device_get(
        _SENSE(suite, key, n_steps, jnp.asarray(av), jnp.asarray(track), math.inf)
    )
    for k in range(0, n_steps, 7):
        noise = rollout.step_noise(key, k, (1, 1), jnp.float64).sensors
        old = sensors.readings_from_noise(noise, suite, jnp.asarray(av[k]), jnp.asarray(track[k]))
        np.testing.assert_array_equal(gps[k], np.asarray(old.gps))
        np.testing.assert_allclose(obs[k], np.asarray(old.obstacle), rtol=0, atol=1e-13)
        np.testing.assert_allclose(stamp[k], k * DT, rtol=0, atol=1e-13)
        assert delivered[k].all()


def test_reading_noise_is_the_prefix_of_step_noise():
    key = rollout.run_keys(0, 4)[3]
    for n in (0, 7, 250):
        a = sensors.reading_noise(key, n, jnp.float32)
        b = rollout.step_noise(key, n, (10, 10), jnp.float32).sensors
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ----------------------------------------------------------------------------- in the closed loop

REC = rollout.RolloutConfig(record=True)
N_REC = 6  # test_rollout's recorded batch shape: its compilation is shared


def _record(scen, name, keys):
    return jax.device_get(
        rollout.batch_simulator(REC)(
            scen, rollout.method(name), keys, rollout.DEFAULT_CONTROLLER_PARAMS
        )
    )


def test_latency_and_rate_give_the_age_and_position_of_each_reading():
    """Rates 10 / 30 / 4 Hz and latencies 0.1 / 0.07 / 0.5 s: at step k the fused reading of
    sensor s is reading ``n = floor((t_k - L_s) rate_s)``, made at ``t_n = n / rate_s`` from the
    obstacle's position then, so its age is ``t_k - t_n`` and its value ``o(t_n) + bias_s +
    std_s z`` with z the draws of index n (absolute frame)."""
    spec = SensingSpec(rates=(10.0, 30.0, 4.0), latencies=(0.1, 0.07, 0.5))
    scen = scenarios.paper_scenario(3, suite=_suite(3, spec))
    keys = rollout.run_keys(4, N_REC)
    _, tr = _record(scen, "WB-CVaR-CBF", keys)
    T = REC.timing.n_steps
    t = np.arange(T) * DT
    rates, lats = np.array(spec.rates), np.array(spec.latencies)
    n = np.floor((t[:, None] - lats) * rates + 1e-3).astype(int)  # (T, 3)
    t_n = n / rates
    arrived = n >= 0
    np.testing.assert_array_equal(tr.present[0], arrived)  # no dropout: held from the first
    np.testing.assert_allclose(tr.age[0], np.where(arrived, t[:, None] - t_n, 0.0), atol=2e-6)
    track = np.asarray(scen.obstacle, np.float64)
    v = np.asarray(scen.obstacle_velocity[0], np.float64)
    suite = scen.suite
    for r in (0, N_REC - 1):
        for k in range(T):
            for s in range(3):
                if not arrived[k, s]:
                    continue
                z = np.asarray(sensors.reading_noise(keys[r], int(n[k, s]), jnp.float32).obstacle)
                truth = track[0] + v * t_n[k, s]
                want = (
                    truth
                    + np.asarray(suite.obstacle.bias[s])
                    + np.asarray(suite.obstacle.std[s]) * z[s]
                )
                np.testing.assert_allclose(tr.readings[r, k, s], want, atol=2e-5)


def test_a_pure_delay_replays_the_synchronous_readings_later():
    """rate = inf (one reading per step) and latency 3 dt: the readings at step k are the
    synchronous world's readings of step k - 3, on the same draws."""
    keys = rollout.run_keys(6, N_REC)
    base = scenarios.paper_scenario(2)
    delayed = scenarios.paper_scenario(2, suite=_suite(2, SensingSpec(latencies=(0.15,) * 3)))
    _, tr0 = _record(base, "WB-CBF", keys)
    _, tr3 = _record(delayed, "WB-CBF", keys)
    np.testing.assert_allclose(tr3.readings[:, 3:], tr0.readings[:, :-3], atol=1e-5)
    assert not tr3.present[:, :3].any() and tr3.present[:, 3:].all()
    np.testing.assert_allclose(tr3.age[:, 3:], 0.15, atol=1e-6)


def test_relative_frame_readings_carry_the_gps_error():
    """In the car's frame the LiDAR and camera readings are ``truth + bias + e_gps + std z``
    with the GPS error of the step they were made at; V2X stays absolute."""
    keys = rollout.run_keys(8, N_REC)
    base = scenarios.paper_scenario(2, suite=_suite(2, SensingSpec(gps_tau=30.0)))
    rel = scenarios.paper_scenario(
        2, suite=_suite(2, SensingSpec(gps_tau=30.0, relative_frame=True))
    )
    _, tr0 = _record(base, "WB-CBF", keys)
    _, tr1 = _record(rel, "WB-CBF", keys)
    e_gps = tr1.gps - tr1.state[..., :2]  # bias 0: the GPS error of each step
    want = tr0.readings[..., :2, :] + e_gps[..., None, :]
    np.testing.assert_allclose(tr1.readings[..., :2, :], want, atol=2e-5)
    np.testing.assert_allclose(tr1.readings[..., 2, :], tr0.readings[..., 2, :], atol=1e-6)
    # the GPS error of the whole run, correlated over 30 s: nearly constant over 6 s
    assert np.abs(np.diff(e_gps, axis=1)).max() < 0.15


def test_run_metrics_of_the_new_columns_agree_with_the_trajectory():
    """margin_violation is ``min_distance < 5.8``; true_cbc_violations counts the active steps
    whose recorded true barrier condition is negative."""
    keys = rollout.run_keys(9, N_REC)
    scen = scenarios.paper_scenario(2, suite=_suite(2, REALISTIC))
    for name in ("CBF", "WB-CVaR-CBF"):
        m, tr = _record(scen, name, keys)
        np.testing.assert_array_equal(m.margin_violation, m.min_distance < 5.8)
        active = tr.filtered & (np.abs(tr.u_safe - tr.u_nom).max(axis=-1) > 1e-3)
        np.testing.assert_array_equal(m.active_steps, active.sum(axis=1))
        np.testing.assert_array_equal(m.true_cbc_violations, (active & (tr.true_cbc < 0)).sum(1))


# ----------------------------------------------------------------------------- settings


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(gps_tau=-1.0), "gps_tau"),
        (dict(gps_tau=math.nan), "gps_tau"),
        (dict(rates=(10.0, 0.0, 10.0)), "rate of camera"),
        (dict(rates=(10.0, 10.0, -2.0)), "rate of v2x"),
        (dict(rates=(math.nan, 10.0, 10.0)), "rate of lidar"),
        (dict(latencies=(0.0, -0.1, 0.0)), "latency of camera"),
        (dict(latencies=(0.0, 0.0, math.inf)), "latency of v2x"),
        (dict(latencies=(0.0, 0.0)), "latencies"),
        (dict(relative_frame="yes"), "relative_frame"),
    ],
)
def test_bad_sensing_settings_are_refused(kw, match):
    with pytest.raises(SensingError, match=match):
        SensingSpec(**kw)


def test_latency_longer_than_the_run_is_refused_and_values_parse():
    with pytest.raises(SensingError, match="shorter than the run"):
        SensingSpec(latencies=(0.0, 0.0, 6.0)).check_run(120, DT)
    SensingSpec(latencies=(0.0, 0.0, 5.9)).check_run(120, DT)
    assert rt_sensors.parse_sensor_values("v2x=2, lidar=10", "--rates", "Hz") == {
        "v2x": 2.0,
        "lidar": 10.0,
    }
    for bad in ("radar=3", "lidar=x", "lidar=1,lidar=2", "", "lidar"):
        with pytest.raises(SensingError):
            rt_sensors.parse_sensor_values(bad, "--rates", "Hz")
    assert SensingSpec().is_default and not REALISTIC.is_default
