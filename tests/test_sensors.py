"""Sensor presets, sampling statistics, determinism, dropout and reparameterised gradients."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbjax import sensors

N_DRAWS = 20_000
ZEROS32, ONES32 = jnp.zeros(2, jnp.float32), jnp.ones(2, jnp.float32)


@functools.partial(jax.jit, static_argnames="n")
def _many_readings(key, suite, av, obs, n=N_DRAWS):
    noise = sensors.draw_noise(key, n, dtype=suite.obstacle.std.dtype)
    return jax.vmap(lambda z: sensors.readings_from_noise(z, suite, av, obs))(noise)


@pytest.mark.parametrize(
    ("k", "sigma_gps", "v2x_bias"), [(1, 0.1, 0.0), (2, 0.5, 0.0), (3, 0.5, -1.0)]
)
def test_presets_have_paper_values(k, sigma_gps, v2x_bias):
    suite = sensors.preset(k)
    assert k in sensors.PRESETS
    # every number float32; the frame flags (issue 14) bool
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(suite._replace(relative=())))
    assert suite.relative.dtype == jnp.bool_ and not suite.relative.any()
    # the paper's model: i.i.d. GPS, a synchronous reading per step, no latency
    assert float(suite.gps_tau) == 0.0 and np.isinf(suite.rate).all() and not suite.latency.any()
    np.testing.assert_array_equal(suite.gps.bias, [0.0, 0.0])
    np.testing.assert_allclose(suite.gps.std, [sigma_gps, sigma_gps])
    np.testing.assert_allclose(suite.obstacle.std, [[0.1, 0.1], [0.2, 0.2], [1.0, 1.0]])
    np.testing.assert_array_equal(suite.obstacle.bias, [[0, 0], [0, 0], [v2x_bias, v2x_bias]])
    np.testing.assert_array_equal(suite.dropout, [0.0, 0.0, 0.0])
    assert sensors.OBSTACLE_SENSORS == ("lidar", "camera", "v2x")
    assert sensors.preset(k, jnp.float64).gps.std.dtype == jnp.float64


def test_unknown_preset_raises():
    with pytest.raises(ValueError, match="preset"):
        sensors.preset(4)


def test_make_suite_broadcasts_and_takes_dtype_from_inputs():
    suite = sensors.make_suite(
        sigma_gps=(0.3, 0.4), mu_gps=0.1, lidar=(0.0, 0.05), v2x=((-1.0, 0.5), 2.0), dropout=0.2
    )
    np.testing.assert_allclose(suite.gps.std, [0.3, 0.4])
    np.testing.assert_allclose(suite.gps.bias, [0.1, 0.1])
    np.testing.assert_allclose(suite.obstacle.bias[2], [-1.0, 0.5])
    np.testing.assert_allclose(suite.obstacle.std[:, 0], [0.05, 0.2, 2.0])
    np.testing.assert_allclose(suite.dropout, [0.2, 0.2, 0.2])
    assert suite.gps.std.dtype == jnp.float32
    assert sensors.make_suite(sigma_gps=jnp.asarray(0.3, jnp.float64)).gps.std.dtype == jnp.float64
    for a, b in zip(
        jax.tree.leaves(sensors.make_suite()), jax.tree.leaves(sensors.preset(1)), strict=True
    ):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_sample_moments_match_bias_and_std(dtype):
    """n = 20000 draws per axis; each mean within 5 std / sqrt(n) of the truth + bias, each sample
    std within 5 std / sqrt(2 (n - 1)) of the std (5 sigma of the estimators, fixed key)."""
    suite = sensors.make_suite(
        sigma_gps=(0.5, 0.3),
        mu_gps=(0.2, -0.1),
        v2x=(-1.0, 1.0),
        camera=((0.3, 0.0), 0.2),
        dtype=dtype,
    )
    av, obs = jnp.asarray([10.0, -2.0], dtype), jnp.asarray([30.0, 4.0], dtype)
    r = _many_readings(jax.random.key(0), suite, av, obs)
    assert r.gps.dtype == dtype
    n = N_DRAWS
    cases = [(r.gps, av + suite.gps.bias, suite.gps.std)]
    cases.append((r.obstacle, obs + suite.obstacle.bias, suite.obstacle.std))
    for samples, mean, std in cases:
        samples = np.asarray(samples, np.float64)
        mean, std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        assert (np.abs(samples.mean(0) - mean) < 5 * std / np.sqrt(n)).all()
        assert (np.abs(samples.std(0, ddof=1) - std) < 5 * std / np.sqrt(2 * (n - 1))).all()
    # Axes and sensors are independent: sample correlations within 5 / sqrt(n).
    flat = np.concatenate([r.gps, r.obstacle.reshape(n, 6)], axis=1).astype(np.float64)
    corr = np.corrcoef(flat.T) - np.eye(8)
    assert np.abs(corr).max() < 5 / np.sqrt(n)


def test_readings_report_nominal_covariance_not_bias():
    suite = sensors.preset(3, jnp.float64)
    r = sensors.sample_readings(jax.random.key(1), suite, jnp.zeros(2), jnp.ones(2))
    assert r.gps.shape == (2,) and r.obstacle.shape == (3, 2) and r.present.shape == (3,)
    assert r.present.dtype == jnp.bool_
    np.testing.assert_allclose(
        r.obstacle_cov, np.stack([np.diag(s**2) for s in suite.obstacle.std])
    )
    np.testing.assert_allclose(sensors.nominal_cov(suite.gps), 0.25 * np.eye(2))


def test_same_key_same_draws_on_every_path():
    suite = sensors.preset(2, jnp.float64)
    av, obs = jnp.asarray([1.0, 2.0]), jnp.asarray([20.0, 5.0])
    key = jax.random.key(7)
    a = sensors.sample_readings(key, suite, av, obs)
    b = jax.jit(sensors.sample_readings)(key, suite, av, obs)
    c = sensors.readings_from_noise(sensors.draw_noise(key, dtype=jnp.float64), suite, av, obs)
    for x, y, z in zip(a, b, c, strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    # A whole run drawn up front: step t is the single draw of split(key, T)[t].
    run = sensors.draw_noise(key, 30, dtype=jnp.float64)
    keys = jax.random.split(key, 30)
    for t in (0, 17, 29):
        step = sensors.draw_noise(keys[t], dtype=jnp.float64)
        for x, y in zip(jax.tree.map(lambda f, t=t: f[t], run), step, strict=True):
            np.testing.assert_array_equal(x, y)
    other = sensors.sample_readings(jax.random.key(8), suite, av, obs)
    assert not np.array_equal(a.obstacle, other.obstacle)
    # Legacy uint32 keys work too.
    old = sensors.sample_readings(jax.random.PRNGKey(7), suite, av, obs)
    np.testing.assert_array_equal(old.gps, a.gps)


def test_dropout_off_means_all_present():
    r = _many_readings(jax.random.key(2), sensors.preset(1), ZEROS32, ONES32)
    assert np.asarray(r.present).all()


def test_dropout_frequency():
    """Missing fraction within 5 binomial standard errors of p (fixed key); p = 1 never present."""
    p = np.array([0.1, 0.3, 1.0])
    suite = sensors.make_suite(dropout=jnp.asarray(p, jnp.float32))
    r = _many_readings(jax.random.key(3), suite, ZEROS32, ONES32)
    missing = 1.0 - np.asarray(r.present).mean(0)
    se = np.sqrt(p * (1 - p) / N_DRAWS)
    assert (np.abs(missing - p) <= 5 * se).all()
    assert missing[2] == 1.0
    assert np.isfinite(np.asarray(r.obstacle)).all()


def test_gradients_wrt_std_are_the_drawn_normals():
    key = jax.random.key(4)
    suite = sensors.preset(2, jnp.float64)
    av, obs = jnp.asarray([1.0, 2.0]), jnp.asarray([20.0, 5.0])
    noise = sensors.draw_noise(key, dtype=jnp.float64)

    def obstacle_reading(std):
        s = suite._replace(obstacle=suite.obstacle._replace(std=std))
        return sensors.sample_readings(key, s, av, obs).obstacle

    def gps_reading(std):
        return sensors.sample_readings(
            key, suite._replace(gps=suite.gps._replace(std=std)), av, obs
        ).gps

    jac = np.asarray(jax.jacobian(obstacle_reading)(suite.obstacle.std)).reshape(6, 6)
    np.testing.assert_allclose(jac, np.diag(np.asarray(noise.obstacle).ravel()), rtol=0, atol=1e-15)
    jac = np.asarray(jax.jacobian(gps_reading)(suite.gps.std))
    np.testing.assert_allclose(jac, np.diag(np.asarray(noise.gps)), rtol=0, atol=1e-15)

    def gps_bias(bias):
        return sensors.sample_readings(
            key, suite._replace(gps=suite.gps._replace(bias=bias)), av, obs
        ).gps

    np.testing.assert_allclose(jax.jacobian(gps_bias)(suite.gps.bias), np.eye(2), atol=1e-15)


def test_noise_sweep_compiles_once_and_vmaps():
    traces = []

    @jax.jit
    def mean_gps(key, suite):
        traces.append(1)
        return sensors.sample_readings(key, suite, jnp.zeros(2), jnp.zeros(2)).gps

    key = jax.random.key(5)
    for k in sensors.PRESETS:
        mean_gps(key, sensors.preset(k))
    mean_gps(key, sensors.make_suite(sigma_gps=0.3, v2x=(-2.0, 3.0), dropout=0.5))
    assert len(traces) == 1

    sigmas = jnp.linspace(0.1, 1.0, 8, dtype=jnp.float32)
    sweep = jax.vmap(
        lambda s: sensors.sample_readings(
            key, sensors.make_suite(sigma_gps=s), jnp.zeros(2), jnp.zeros(2)
        )
    )
    r = sweep(sigmas)
    assert r.gps.shape == (8, 2) and r.obstacle_cov.shape == (8, 3, 2, 2)
    # Common random numbers: the same key, so the reading scales with sigma.
    np.testing.assert_allclose(
        r.gps / sigmas[:, None], np.broadcast_to(r.gps[0] / sigmas[0], (8, 2)), rtol=1e-5
    )
