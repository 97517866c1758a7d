"""Sensor models: noisy GPS and obstacle (lidar, camera, V2X) position readings.

Every measurement is Gaussian with a bias and a per-axis standard deviation (the paper writes
``sigma`` and means the std), in ENU metres::

    Zv_hat   ~ N(Zv + bias_gps, diag(std_gps^2))           (GPS, AV position)
    Zo_hat_s ~ N(Zo + bias_s,   diag(std_s^2))             s in OBSTACLE_SENSORS

Sampling is reparameterised, ``reading = truth + bias + std * z`` with ``z ~ N(0, I)``, so
gradients with respect to ``bias`` and ``std`` flow (``d reading / d std = z``). An obstacle
sensor is missing at a step with probability ``dropout_s`` (``present = u >= dropout`` with
``u ~ U[0, 1)``), so ``dropout = 0`` never drops and ``dropout = 1`` always does.

Randomness. ``draw_noise(key)`` draws the standard normals and uniforms of one step;
``draw_noise(key, n_steps)`` draws a whole run, step ``t`` from ``jax.random.split(key,
n_steps)[t]``, so that::

    draw_noise(key, T)[t] == draw_noise(jax.random.split(key, T)[t])
    sample_readings(key, ...) == readings_from_noise(draw_noise(key), ...)

The same key gives the same draws on every path (one step or a whole run, jit or not, vmapped or
not); runs that share a key share their noise (common random numbers across methods).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike

Array = jax.Array

OBSTACLE_SENSORS: tuple[str, ...] = ("lidar", "camera", "v2x")
"""Fixed order of the obstacle sensors along every stacked (3, ...) axis."""

N_OBSTACLE_SENSORS = len(OBSTACLE_SENSORS)


class SensorModel(NamedTuple):
    """One Gaussian position sensor (or a stack of them along leading axes).

    Attributes:
        bias: (..., 2) mean error in metres, added to the truth.
        std: (..., 2) per-axis standard deviation in metres (covariance ``diag(std^2)``).
    """

    bias: Array
    std: Array


class SensorSuite(NamedTuple):
    """The AV's GPS and the three obstacle sensors; every leaf is an array (a traced pytree).

    Attributes:
        gps: SensorModel with bias (2,), std (2,).
        obstacle: SensorModel with bias (3, 2), std (3, 2), rows in ``OBSTACLE_SENSORS`` order.
        dropout: (3,) probability that each obstacle sensor is missing at a step.
    """

    gps: SensorModel
    obstacle: SensorModel
    dropout: Array


class Readings(NamedTuple):
    """What the controller receives at one step.

    Attributes:
        gps: (2,) measured AV position, metres.
        obstacle: (3, 2) measured obstacle position per sensor, metres (a missing sensor's row is
            still a finite draw; use ``present`` to drop it).
        obstacle_cov: (3, 2, 2) nominal sensor covariances ``diag(std^2)`` the fusion is told; the
            bias is unknown to the controller and is not in here.
        present: (3,) bool, False where the sensor dropped out at this step.
    """

    gps: Array
    obstacle: Array
    obstacle_cov: Array
    present: Array


class Noise(NamedTuple):
    """Standardised randomness of one step (or ``n_steps`` stacked on a leading axis).

    Attributes:
        gps: (..., 2) standard normals for the GPS.
        obstacle: (..., 3, 2) standard normals for the obstacle sensors.
        dropout_u: (..., 3) uniforms in [0, 1); sensor s is present iff ``u_s >= dropout_s``.
    """

    gps: Array
    obstacle: Array
    dropout_u: Array


# ----------------------------------------------------------------------------- construction


def _infer_dtype(*values: object) -> DTypeLike:
    """float64 if any input leaf is a float64 array, else float32 (Python scalars are weak)."""
    for leaf in jax.tree_util.tree_leaves(values):
        if getattr(leaf, "dtype", None) == jnp.float64:
            return jnp.float64
    return jnp.float32


def _axes2(value: ArrayLike, dtype: DTypeLike) -> Array:
    """A scalar or (2,) value as a (2,) array (a scalar applies to both axes)."""
    return jnp.broadcast_to(jnp.asarray(value, dtype=dtype), (2,))


def make_suite(
    sigma_gps: ArrayLike = 0.1,
    mu_gps: ArrayLike = 0.0,
    lidar: tuple[ArrayLike, ArrayLike] = (0.0, 0.1),
    camera: tuple[ArrayLike, ArrayLike] = (0.0, 0.2),
    v2x: tuple[ArrayLike, ArrayLike] = (0.0, 1.0),
    dropout: ArrayLike = 0.0,
    dtype: DTypeLike | None = None,
) -> SensorSuite:
    """Builds a suite from scalars (or (2,) per-axis values); traceable, so sweeps can vmap it.

    Args:
        sigma_gps: GPS std in metres, scalar (both axes) or (2,).
        mu_gps: GPS bias in metres, scalar (applied to both axes) or (2,).
        lidar: (mu, sigma) of the lidar, each scalar or (2,).
        camera: (mu, sigma) of the camera.
        v2x: (mu, sigma) of the V2X link.
        dropout: probability each obstacle sensor is missing, scalar or (3,).
        dtype: float dtype; default float32 unless an input is a float64 array.

    Returns:
        The SensorSuite (defaults: the paper's scenario 1).
    """
    if dtype is None:
        dtype = _infer_dtype(sigma_gps, mu_gps, lidar, camera, v2x, dropout)
    sensors = (lidar, camera, v2x)
    gps = SensorModel(bias=_axes2(mu_gps, dtype), std=_axes2(sigma_gps, dtype))
    obstacle = SensorModel(
        bias=jnp.stack([_axes2(mu, dtype) for mu, _ in sensors]),
        std=jnp.stack([_axes2(sigma, dtype) for _, sigma in sensors]),
    )
    drop = jnp.broadcast_to(jnp.asarray(dropout, dtype=dtype), (N_OBSTACLE_SENSORS,))
    return SensorSuite(gps=gps, obstacle=obstacle, dropout=drop)


PRESETS: dict[int, str] = {
    1: "low GPS noise, low obstacle-sensor noise",
    2: "high GPS noise, low obstacle-sensor noise",
    3: "high GPS noise, biased V2X",
}
"""The paper's three scenarios, ``k -> name``; ``preset(k)`` builds one."""

_PRESET_VALUES: dict[int, dict[str, object]] = {
    1: dict(sigma_gps=0.1, mu_gps=0.0, lidar=(0.0, 0.1), camera=(0.0, 0.2), v2x=(0.0, 1.0)),
    2: dict(sigma_gps=0.5, mu_gps=0.0, lidar=(0.0, 0.1), camera=(0.0, 0.2), v2x=(0.0, 1.0)),
    3: dict(sigma_gps=0.5, mu_gps=0.0, lidar=(0.0, 0.1), camera=(0.0, 0.2), v2x=(-1.0, 1.0)),
}


def preset(k: int, dtype: DTypeLike = jnp.float32) -> SensorSuite:
    """The sensor suite of the paper's scenario ``k`` in {1, 2, 3}.

    GPS bias 0 everywhere; sigma_gps 0.1 (k=1) or 0.5 (k=2, 3); lidar (mu, sigma) = (0, 0.1),
    camera (0, 0.2), V2X (0, 1.0), except V2X bias -1 in scenario 3. The paper writes
    ``mu_v2x = -1`` as a scalar for a 2-D position; it is applied to both axes, bias (-1, -1) m.
    No dropout (the paper does not model signal loss).

    Raises:
        ValueError: if ``k`` is not a preset.
    """
    if k not in _PRESET_VALUES:
        raise ValueError(f"unknown sensor preset {k!r}; choose one of {sorted(PRESETS)}")
    return make_suite(**_PRESET_VALUES[k], dtype=dtype)


def nominal_cov(model: SensorModel) -> Array:
    """The covariance ``diag(std^2)`` a sensor reports, shape (..., 2, 2)."""
    return model.std[..., :, None] ** 2 * jnp.eye(2, dtype=model.std.dtype)


# ----------------------------------------------------------------------------- sampling


def _draw_noise_step(key: Array, dtype: DTypeLike) -> Noise:
    k_gps, k_obs, k_drop = jax.random.split(key, 3)
    return Noise(
        gps=jax.random.normal(k_gps, (2,), dtype=dtype),
        obstacle=jax.random.normal(k_obs, (N_OBSTACLE_SENSORS, 2), dtype=dtype),
        dropout_u=jax.random.uniform(k_drop, (N_OBSTACLE_SENSORS,), dtype=dtype),
    )


def draw_noise(key: Array, n_steps: int | None = None, dtype: DTypeLike = jnp.float32) -> Noise:
    """Draws the standard noise of one step, or of ``n_steps`` steps up front.

    Args:
        key: PRNG key.
        n_steps: static number of steps; None draws a single step (no leading axis).
        dtype: float dtype of the draws.

    Returns:
        Noise with fields (2,), (3, 2), (3,), or with a leading (n_steps,) axis; step ``t`` of a
        run equals ``draw_noise(jax.random.split(key, n_steps)[t])``.
    """
    if n_steps is None:
        return _draw_noise_step(key, dtype)
    keys = jax.random.split(key, n_steps)
    return jax.vmap(lambda k: _draw_noise_step(k, dtype))(keys)


def readings_from_noise(
    noise: Noise, suite: SensorSuite, av_position: ArrayLike, obstacle_position: ArrayLike
) -> Readings:
    """Applies one step's standard noise: ``reading = truth + bias + std * z``.

    Args:
        noise: one step of Noise (no leading axis).
        suite: the sensors.
        av_position: (2,) true AV position, metres.
        obstacle_position: (2,) true obstacle position, metres.

    Returns:
        Readings; ``present = dropout_u >= dropout``.
    """
    gps = av_position + suite.gps.bias + suite.gps.std * noise.gps
    obstacle = (
        jnp.asarray(obstacle_position)[None, :]
        + suite.obstacle.bias
        + suite.obstacle.std * noise.obstacle
    )
    return Readings(
        gps=gps,
        obstacle=obstacle,
        obstacle_cov=nominal_cov(suite.obstacle),
        present=noise.dropout_u >= suite.dropout,
    )


def sample_readings(
    key: Array, suite: SensorSuite, av_position: ArrayLike, obstacle_position: ArrayLike
) -> Readings:
    """Samples one step of readings; equals ``readings_from_noise(draw_noise(key), ...)``.

    The draws are in the dtype of ``suite.obstacle.std``.
    """
    noise = draw_noise(key, dtype=jnp.asarray(suite.obstacle.std).dtype)
    return readings_from_noise(noise, suite, av_position, obstacle_position)
