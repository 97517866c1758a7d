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

**Sensor processes** (the closed loop's world, :func:`sense`): the GPS error as a stationary
first-order Gauss-Markov process (std ``sigma_gps``, correlation time ``gps_tau``), each obstacle
sensor with an update rate and a latency (a reading made every period from the obstacle's true
position then, available ``latency`` later and stamped with its generation time), and LiDAR and
camera optionally in the car's frame (their absolute reading carries the GPS error). The
equations, and the numpy twin that the SIL world and the IPOPT reference use, are in
:mod:`wbjax.rt.sensors` (tested equal on the same draws). ``gps_tau = 0``, ``rate = inf`` (one
reading per control step), ``latency = 0`` and the absolute frame are the paper's model, and
:func:`sense` then gives the readings of ``readings_from_noise`` bit for bit. The state the
processes need (:class:`SensorState`) lives in the rollout's carry; every setting is a traced leaf
of :class:`SensorSuite`.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.typing import ArrayLike, DTypeLike

from wbjax.rt.sensors import TIME_TOL, SensingSpec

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
        dropout: (3,) probability that each obstacle sensor's reading is lost.
        gps_tau: () correlation time of the GPS error, s (0: i.i.d. per step).
        rate: (3,) obstacle sensors' update rates, Hz (inf: one reading per control step).
        latency: (3,) their latencies, s.
        relative: (3,) bool: the sensor measures in the car's frame (its absolute reading
            carries the GPS error); LiDAR and camera with ``relative_frame``, never V2X.
    """

    gps: SensorModel
    obstacle: SensorModel
    dropout: Array
    gps_tau: Array
    rate: Array
    latency: Array
    relative: Array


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
    *,
    gps_tau: ArrayLike = 0.0,
    rate: ArrayLike = math.inf,
    latency: ArrayLike = 0.0,
    relative_frame: ArrayLike = False,
) -> SensorSuite:
    """Builds a suite from scalars (or (2,) per-axis values); traceable, so sweeps can vmap it.

    Args:
        sigma_gps: GPS std in metres, scalar (both axes) or (2,).
        mu_gps: GPS bias in metres, scalar (applied to both axes) or (2,).
        lidar: (mu, sigma) of the lidar, each scalar or (2,).
        camera: (mu, sigma) of the camera.
        v2x: (mu, sigma) of the V2X link.
        dropout: probability each obstacle sensor's reading is lost, scalar or (3,).
        dtype: float dtype; default float32 unless an input is a float64 array.
        gps_tau: GPS error correlation time, s (0: i.i.d., the paper's model).
        rate: obstacle sensors' rates, Hz, scalar or (3,) (inf: one reading per control step).
        latency: their latencies, s, scalar or (3,).
        relative_frame: LiDAR and camera measure in the car's frame.

    Returns:
        The SensorSuite (defaults: the paper's scenario 1, synchronous i.i.d. readings).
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
    rel = jnp.asarray(relative_frame, bool)
    return SensorSuite(
        gps=gps,
        obstacle=obstacle,
        dropout=drop,
        gps_tau=jnp.asarray(gps_tau, dtype),
        rate=jnp.broadcast_to(jnp.asarray(rate, dtype), (N_OBSTACLE_SENSORS,)),
        latency=jnp.broadcast_to(jnp.asarray(latency, dtype), (N_OBSTACLE_SENSORS,)),
        relative=jnp.stack([rel, rel, jnp.asarray(False)]),
    )


def with_sensing(suite: SensorSuite, spec: SensingSpec) -> SensorSuite:
    """``suite`` with the processes of ``spec`` (``wbjax.rt.sensors.SensingSpec``): GPS
    correlation time, rates, latencies and frame; the noise levels are kept."""
    dtype = suite.obstacle.std.dtype
    rel = spec.relative()
    return suite._replace(
        gps_tau=jnp.asarray(spec.gps_tau, dtype),
        rate=jnp.asarray(spec.rates, dtype),
        latency=jnp.asarray(spec.latencies, dtype),
        relative=jnp.asarray(rel, bool),
    )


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


# ----------------------------------------------------------------------------- processes

N_SENSOR_NORMALS = 11
"""Standard normals of one step's (or one reading index's) sensor draws: GPS (2), obstacle
sensors (3 x 2), dropout (3, as ``Phi(z)``); the first 11 of ``rollout.step_noise``'s."""


def noise_from_normals(z: Array) -> Noise:
    """The :class:`Noise` of 11 standard normals: ``gps = z[0:2]``, ``obstacle = z[2:8]``
    as (3, 2), ``dropout_u = Phi(z[8:11])``."""
    return Noise(
        gps=z[0:2],
        obstacle=z[2:8].reshape(N_OBSTACLE_SENSORS, 2),
        dropout_u=jax.scipy.special.ndtr(z[8:11]),
    )


def reading_noise(key: Array, n: ArrayLike, dtype: DTypeLike) -> Noise:
    """The sensor draws of index ``n`` of the run with key ``key``: ``noise_from_normals`` of
    ``normal(fold_in(key, n), (11,))``, the same numbers as ``rollout.step_noise(key, n)``'s
    sensor part (JAX's partitionable threefry gives a draw's prefix the same bits; tested)."""
    z = jax.random.normal(jax.random.fold_in(key, n), (N_SENSOR_NORMALS,), dtype)
    return noise_from_normals(z)


class SensorState(NamedTuple):
    """What the sensor processes carry from step to step.

    Attributes:
        gps_error: (2,) the GPS error ``e_{k-1}`` of the previous step.
        history: (T, 3) per control step j: the GPS error ``e_j`` (2) and the true AV-obstacle
            distance (the frame and the detection range of a reading made at ``t_j``).
    """

    gps_error: Array
    history: Array


class Sensed(NamedTuple):
    """The readings of one control step.

    Attributes:
        gps: (2,) the GPS reading.
        obstacle: (3, 2) each obstacle sensor's newest arrived reading (finite where not
            delivered).
        stamp: (3,) its generation time, s.
        delivered: (3,) bool: it has arrived, was not lost, and was made within range.
        cov: (3, 2, 2) the nominal covariances ``diag(std^2)`` the sensors report.
    """

    gps: Array
    obstacle: Array
    stamp: Array
    delivered: Array
    cov: Array


def sensing_init(n_steps: int, dtype: DTypeLike) -> SensorState:
    """The state before step 0 (``n_steps``: the run's length, static)."""
    return SensorState(jnp.zeros((2,), dtype), jnp.zeros((n_steps, 3), dtype))


def _periods(rate: Array, dt: float) -> Array:
    inf = jnp.isinf(rate)
    return jnp.where(inf, jnp.asarray(dt, rate.dtype), 1.0 / jnp.where(inf, 1.0, rate))


def _grid(t: Array, dt: float) -> tuple[Array, Array]:
    """``(i, frac)`` with ``t = (i + frac) dt``; within ``TIME_TOL`` of the grid: ``frac = 0``."""
    x = t / dt
    r = jnp.round(x)
    on = jnp.abs(x - r) < TIME_TOL
    i = jnp.where(on, r, jnp.floor(x))
    return i.astype(jnp.int32), jnp.where(on, 0.0, x - i)


def sense(
    state: SensorState,
    suite: SensorSuite,
    key: Array,
    k: Array,
    step: Noise,
    av_position: Array,
    distance: Array,
    track: Array,
    detect_range: Array,
    dt: float,
) -> tuple[Sensed, SensorState]:
    """One control step of the sensor processes (``wbjax.rt.sensors`` has the equations).

    Args:
        state: the processes' state after step k - 1 (:func:`sensing_init` before step 0).
        suite: the sensors and their processes.
        key: the run's key (readings of another index than k draw :func:`reading_noise`).
        k: the step (traced int), time ``t_k = k dt``.
        step: step k's sensor draws (``rollout.step_noise(key, k).sensors``).
        av_position: (2,) the true AV position at ``t_k``.
        distance: the true AV-obstacle distance at ``t_k``.
        track: (T + 1, 2) the obstacle's true position at the control steps.
        detect_range: readings are made only within this distance, m.
        dt: the control period, s (static).

    Returns:
        (:class:`Sensed`, the new state).
    """
    dtype = track.dtype
    t = k.astype(dtype) * dt
    # GPS: e_k = phi e_{k-1} + sigma sqrt(1 - phi^2) z_k (e_0 = sigma z_0, stationary); the sum
    # keeps the order of truth + bias + sigma z so that tau = 0 (phi = 0, exact zeros) gives
    # today's readings bit for bit
    tau = suite.gps_tau
    phi = jnp.where(tau > 0, jnp.exp(-dt / jnp.where(tau > 0, tau, 1.0)), 0.0).astype(dtype)
    phi = jnp.where(k == 0, jnp.zeros((), dtype), phi)
    c = suite.gps.std * jnp.sqrt(1.0 - phi * phi)
    carried = phi * state.gps_error
    e = carried + c * step.gps
    gps = av_position + suite.gps.bias + carried + c * step.gps
    history = lax.dynamic_update_index_in_dim(
        state.history, jnp.concatenate([e, distance[None]]).astype(dtype), k, 0
    )

    # the newest arrived reading per obstacle sensor: n = floor((t - latency) / P)
    P = _periods(suite.rate, dt)
    n = jnp.floor((t - suite.latency) / P + TIME_TOL).astype(jnp.int32)
    stamp = n.astype(dtype) * P
    arrived = n >= 0

    def own_draws(_):
        noise = jax.vmap(lambda m: reading_noise(key, m, dtype))(jnp.maximum(n, 0))
        s = jnp.arange(N_OBSTACLE_SENSORS)
        return noise.obstacle[s, s], noise.dropout_u[s, s]

    # n does not depend on the run (k and the suite are unbatched): a real branch under vmap
    z_obs, u = lax.cond(jnp.all(n == k), lambda _: (step.obstacle, step.dropout_u), own_draws, None)

    i, frac = _grid(jnp.maximum(stamp, 0.0), dt)
    i = jnp.clip(i, 0, track.shape[0] - 2)
    truth = track[i] + frac[:, None] * (track[i + 1] - track[i])
    j = jnp.clip(_grid(jnp.maximum(stamp, 0.0), dt)[0], 0, k)
    at_gen = history[j]  # (3, 3): the GPS error and the distance when each reading was made
    frame = jnp.where(suite.relative[:, None], at_gen[:, :2], 0.0)
    obstacle = truth + suite.obstacle.bias + frame + suite.obstacle.std * z_obs
    delivered = arrived & (u >= suite.dropout) & (at_gen[:, 2] <= detect_range)
    sensed = Sensed(
        gps=gps, obstacle=obstacle, stamp=stamp, delivered=delivered,
        cov=nominal_cov(suite.obstacle),
    )  # fmt: skip
    return sensed, SensorState(e, history)
