"""Sensor processes in numpy (no JAX): the twin of :mod:`wbjax.sensors`, for the SIL world and
the IPOPT reference stack, and the validated settings every path shares.

The world model (the same equations as the JAX path, tested equal on the same draws):

* **GPS** error ``e_k`` (per axis) is a stationary first-order Gauss-Markov process with std
  ``sigma`` and correlation time ``tau``, sampled at the control steps ``t_k = k dt``::

      e_0 = sigma z_0,   e_k = phi e_{k-1} + sigma sqrt(1 - phi^2) z_k,   phi = exp(-dt / tau)

  so ``E e_k = 0``, ``std e_k = sigma`` and ``corr(e_k, e_{k+j}) = exp(-j dt / tau)``;
  ``tau = 0`` is ``phi = 0``: the i.i.d. readings of the paper, ``e_k = sigma z_k``; ``tau = inf``
  is a constant per-run error. The reading is ``gps_k = p_k + bias + e_k``.
* **Obstacle sensor** s (lidar, camera, v2x) makes reading ``n = 0, 1, ...`` at ``t_n = n P_s``
  (``P_s = 1 / rate_s``; ``rate = inf`` means one reading per control step, ``P_s = dt``) from
  the obstacle's true position then, and the reading arrives ``latency_s`` later, stamped with
  ``t_n``. At step k the controller sees the newest arrived reading,
  ``n_s(k) = floor((t_k - latency_s) / P_s)`` (none while it is negative), of age
  ``t_k - t_n >= latency_s``. Its value::

      z = o(t_n) + bias_s + std_s zeta_{n,s}  [+ e_{j(t_n)} if relative_s]

  with ``o(t)`` the obstacle track interpolated linearly between control steps (exact for a
  constant velocity) and, in the **relative frame** (LiDAR and camera measure the obstacle from
  the car: absolute = GPS pose + relative reading), the GPS error of the fix at or before
  ``t_n``, ``j(t) = floor(t / dt)``. Reading n is lost with probability ``dropout_s``
  (``u_{n,s} < dropout_s``) and made only when the obstacle is within ``detect_range`` of the
  AV at ``t_j``. A control step sees at most the newest arrived reading: with a rate above the
  control rate, a lost newest reading is not replaced by an older one.
* **Randomness**: ``zeta_{n,s}`` and ``u_{n,s}`` are the sensor draws of index n, the same
  numbers as step n of ``rollout.step_noise`` (its first 11 normals, ``Noise`` of
  :mod:`wbjax.sensors`); ``z_k`` of the GPS is step k's. So with ``rate = inf`` and ``latency =
  m dt`` the world is today's, delayed by m steps, on the same draws.

Floor operations use a tolerance of 1e-3 of a period (a time on the grid up to rounding counts
as on it); times on the control grid snap to it, so the default settings (``tau = 0``,
``rate = inf``, ``latency = 0``) reproduce the synchronous i.i.d. readings exactly.

Shapes: per obstacle sensor, a trailing axis of 3 (``OBSTACLE_SENSORS`` order); nothing here
depends on there being one obstacle: a leading obstacle axis broadcasts through the reading
functions.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

__all__ = [
    "OBSTACLE_SENSORS",
    "TIME_TOL",
    "SensingSpec",
    "DEFAULT_SENSING",
    "REALISTIC",
    "SENSING_PRESETS",
    "SensingError",
    "parse_sensor_values",
    "gauss_markov_coefficients",
    "periods",
    "reading_schedule",
    "grid_index",
    "obstacle_at",
    "SensorDraws",
    "SensorWorld",
    "WorldReadings",
    "max_index",
]

OBSTACLE_SENSORS: tuple[str, ...] = ("lidar", "camera", "v2x")
"""Fixed order of the obstacle sensors (as ``wbjax.sensors`` and ``rt.messages.SENSORS``)."""

TIME_TOL = 1e-3
"""Tolerance of the floor operations, in units of the period they divide by."""


class SensingError(ValueError):
    """A sensing setting the user must fix (the message names it)."""


@dataclasses.dataclass(frozen=True)
class SensingSpec:
    """The sensor processes' settings, plain Python numbers (validated at construction).

    Attributes:
        gps_tau: GPS error correlation time, s (0: i.i.d. per step, today's model; inf: a
            constant per-run error).
        rates: (lidar, camera, v2x) update rates, Hz (inf: one reading per control step).
        latencies: (lidar, camera, v2x) latencies, s (0: available at once).
        relative_frame: LiDAR and camera measure relative to the car (their absolute reading
            carries the GPS error).
    """

    gps_tau: float = 0.0
    rates: tuple[float, float, float] = (math.inf, math.inf, math.inf)
    latencies: tuple[float, float, float] = (0.0, 0.0, 0.0)
    relative_frame: bool = False

    def __post_init__(self) -> None:
        tau = _float("gps_tau", self.gps_tau)
        if math.isnan(tau) or tau < 0:
            raise SensingError(f"gps_tau must be >= 0 s (inf allowed), got {self.gps_tau!r}")
        rates = _triple("rates", self.rates)
        for name, r in zip(OBSTACLE_SENSORS, rates, strict=True):
            if math.isnan(r) or not r > 0:
                raise SensingError(f"rate of {name} must be > 0 Hz (inf allowed), got {r!r}")
        lats = _triple("latencies", self.latencies)
        for name, x in zip(OBSTACLE_SENSORS, lats, strict=True):
            if not (math.isfinite(x) and x >= 0):
                raise SensingError(f"latency of {name} must be finite and >= 0 s, got {x!r}")
        if not isinstance(self.relative_frame, bool | np.bool_):
            raise SensingError(f"relative_frame must be true or false, got {self.relative_frame!r}")
        object.__setattr__(self, "gps_tau", tau)
        object.__setattr__(self, "rates", rates)
        object.__setattr__(self, "latencies", lats)
        object.__setattr__(self, "relative_frame", bool(self.relative_frame))

    @property
    def is_default(self) -> bool:
        """True for today's model (i.i.d. GPS, synchronous readings, absolute frame)."""
        return self == DEFAULT_SENSING

    def check_run(self, n_steps: int, dt: float) -> None:
        """Refuses latencies at or beyond the run's length ``n_steps dt`` (no reading would ever
        arrive in time to matter).

        Raises:
            SensingError: naming the sensor.
        """
        length = n_steps * dt
        for name, x in zip(OBSTACLE_SENSORS, self.latencies, strict=True):
            if x >= length:
                raise SensingError(
                    f"latency of {name} ({x:g} s) must be shorter than the run ({length:g} s)"
                )

    def relative(self) -> tuple[bool, bool, bool]:
        """Per sensor: measured in the car's frame (LiDAR and camera when ``relative_frame``)."""
        return (self.relative_frame, self.relative_frame, False)

    def to_json(self) -> dict:
        """JSON-able dict (inf as the string "inf"); :meth:`from_json` reads it back."""
        enc = lambda x: "inf" if math.isinf(x) else x  # noqa: E731
        return {
            "gps_tau": enc(self.gps_tau),
            "rates": dict(zip(OBSTACLE_SENSORS, map(enc, self.rates), strict=True)),
            "latencies": dict(zip(OBSTACLE_SENSORS, self.latencies, strict=True)),
            "relative_frame": self.relative_frame,
        }

    @classmethod
    def from_json(cls, d: dict) -> SensingSpec:
        """The spec of a :meth:`to_json` dict."""
        dec = lambda x: math.inf if x == "inf" else x  # noqa: E731
        return cls(
            gps_tau=dec(d["gps_tau"]),
            rates=tuple(dec(d["rates"][s]) for s in OBSTACLE_SENSORS),
            latencies=tuple(d["latencies"][s] for s in OBSTACLE_SENSORS),
            relative_frame=d["relative_frame"],
        )

    def describe(self) -> str:
        """One line describing the processes, for the commands' headers and logs."""
        if self.is_default:
            return "sensing iid (the paper's model)"
        j = self.to_json()
        rates = ",".join(f"{k}={v}" for k, v in j["rates"].items())
        lats = ",".join(f"{k}={v:g}" for k, v in j["latencies"].items())
        frame = "relative" if self.relative_frame else "absolute"
        return (
            f"sensing: gps_tau {j['gps_tau']} s, rates {rates} Hz, latencies {lats} s, "
            f"{frame} frame"
        )

    def replace(self, **changes) -> SensingSpec:
        """A copy with ``changes`` (validated)."""
        return dataclasses.replace(self, **changes)


def _float(name: str, x) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float | np.floating | np.integer):
        raise SensingError(f"{name}: expected a number, got {x!r}")
    return float(x)


def _triple(name: str, xs) -> tuple[float, float, float]:
    if not isinstance(xs, Sequence) or isinstance(xs, str) or len(xs) != 3:
        raise SensingError(f"{name}: expected 3 numbers (lidar, camera, v2x), got {xs!r}")
    a, b, c = (_float(name, x) for x in xs)
    return a, b, c


DEFAULT_SENSING = SensingSpec()
"""Today's (the paper's) model: i.i.d. GPS, a synchronous reading per step, no latency."""

REALISTIC = SensingSpec(
    gps_tau=60.0,
    rates=(10.0, 20.0, 10.0),
    latencies=(0.1, 0.1, 0.3),
    relative_frame=True,
)
"""``--sensing realistic``: rates, latencies and GNSS correlation from published figures (the
README's "Realistic sensing" names the sources):

* GNSS error correlation time 60 s (first-order Gauss-Markov models of GNSS position error use
  time constants of tens of seconds to minutes, multipath with minutes);
* LiDAR 10 Hz (a spinning LiDAR's common rotation rate) with 0.1 s latency (one scan);
* camera 20 Hz (automotive cameras run at 10-30 Hz; 20 Hz keeps reading times on the 20 Hz
  control grid) with 0.1 s latency (exposure, transfer and detection);
* V2X (ETSI CAM) 10 Hz, the top of the 1-10 Hz CAM generation range for a VRU moving fast,
  with 0.3 s latency (the middle of the 0.1-0.5 s seen from generation to use);
* LiDAR and camera in the car's frame.
"""

SENSING_PRESETS: dict[str, SensingSpec] = {"iid": DEFAULT_SENSING, "realistic": REALISTIC}
"""``--sensing NAME`` presets; ``iid`` is the default model."""


def parse_sensor_values(text: str, what: str, unit: str) -> dict[str, float]:
    """``lidar=X,camera=Y,v2x=Z`` (any subset, any order) as ``{sensor: value}``.

    Raises:
        SensingError: on an unknown sensor, a repeated one or a value that is not a number.
    """
    out: dict[str, float] = {}
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts:
        raise SensingError(f"{what}: expected e.g. lidar=X,camera=Y,v2x=Z ({unit}), got {text!r}")
    for part in parts:
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or name not in OBSTACLE_SENSORS:
            raise SensingError(
                f"{what}: expected SENSOR=VALUE with SENSOR in {', '.join(OBSTACLE_SENSORS)}, "
                f"got {part!r}"
            )
        if name in out:
            raise SensingError(f"{what}: {name} given twice in {text!r}")
        try:
            out[name] = float(value)
        except ValueError:
            raise SensingError(f"{what}: {name}={value!r} is not a number ({unit})") from None
    return out


# ----------------------------------------------------------------------------- the equations


def gauss_markov_coefficients(tau: float, dt: float) -> tuple[float, float]:
    """``(phi, sqrt(1 - phi^2))`` of the step ``e_k = phi e_{k-1} + sigma sqrt(1 - phi^2) z_k``;
    ``tau = 0``: ``(0, 1)`` (i.i.d.)."""
    phi = math.exp(-dt / tau) if tau > 0 else 0.0
    return phi, math.sqrt(1.0 - phi * phi)


def periods(rates, dt: float) -> np.ndarray:
    """Reading periods ``P_s = 1 / rate_s`` (``dt`` where the rate is inf), s."""
    r = np.asarray(rates, float)
    return np.where(np.isinf(r), dt, 1.0 / np.where(np.isinf(r), 1.0, r))


def reading_schedule(
    t: float, rates, latencies, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The newest reading arrived by time ``t`` per sensor: ``(n (3,) int, t_n (3,), arrived
    (3,) bool)``; ``n = floor((t - latency) / P + TIME_TOL)``, ``t_n = n P`` (module doc)."""
    P = periods(rates, dt)
    n = np.floor((t - np.asarray(latencies, float)) / P + TIME_TOL).astype(np.int64)
    return n, n * P, n >= 0


def grid_index(t, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(i, frac)``: ``t = (i + frac) dt`` with ``i`` integer, ``frac`` in [0, 1); a time
    within ``TIME_TOL`` steps of the grid snaps to it (``frac = 0``)."""
    x = np.asarray(t, float) / dt
    r = np.round(x)
    on = np.abs(x - r) < TIME_TOL
    i = np.where(on, r, np.floor(x))
    return i.astype(np.int64), np.where(on, 0.0, x - i)


def obstacle_at(track: np.ndarray, t, dt: float) -> np.ndarray:
    """The obstacle position at times ``t`` (...,) from its track at the control steps
    (``track`` (T + 1, 2)), linear between steps; shape (..., 2)."""
    i, frac = grid_index(t, dt)
    i = np.clip(i, 0, track.shape[0] - 2)
    lo, hi = track[i], track[i + 1]
    return lo + frac[..., None] * (hi - lo)


class SensorDraws(NamedTuple):
    """The standard draws by index (a leading index axis): ``gps`` (N, 2), ``obstacle`` (N, 3, 2)
    normals and ``dropout_u`` (N, 3) uniforms; index n is step n of ``rollout.step_noise``."""

    gps: np.ndarray
    obstacle: np.ndarray
    dropout_u: np.ndarray


class WorldReadings(NamedTuple):
    """What the sensors deliver at one control step (numpy, float64).

    Attributes:
        gps: (2,) the GPS reading ``p + bias + e``.
        gps_error: (2,) ``e`` (the process's state).
        obstacle: (3, 2) each sensor's newest arrived reading (finite even where not delivered).
        stamp: (3,) its generation time ``t_n``, s.
        index: (3,) its reading index n (-1: none arrived yet).
        delivered: (3,) bool: it arrived, was not lost and the obstacle was in range.
        new: (3,) bool: delivered and first seen at this step (a message to send).
        cov: (3, 2, 2) the nominal covariances ``diag(std^2)`` the sensors report.
    """

    gps: np.ndarray
    gps_error: np.ndarray
    obstacle: np.ndarray
    stamp: np.ndarray
    index: np.ndarray
    delivered: np.ndarray
    new: np.ndarray
    cov: np.ndarray


class SensorWorld:
    """The sensor processes of one run, stepped once per control step (module docstring).

    Args:
        gps_tau: GPS error correlation time, s.
        rates, latencies: (3,) the obstacle sensors' rates (Hz, inf: every step) and latencies.
        relative: (3,) bool, the sensors measuring in the car's frame.
        gps_bias, gps_std: (2,) GPS bias and std, m.
        obs_bias, obs_std: (3, 2) obstacle sensors' biases and stds, m.
        dropout: (3,) loss probability per reading.
        detect_range: the obstacle is seen only within this distance of the AV, m.
        track: (T + 1, 2) the true obstacle position at the control steps.
        dt: control period, s.
        draws: the run's :class:`SensorDraws` for indices ``0 .. N - 1`` (N at least the largest
            reading index of the run: :func:`max_index` + 1), or a callable ``n -> (z_gps (2,),
            z_obs (3, 2), u (3,))``.
        visible: optional (T + 1,) bool, the obstacle's visibility windows on the control grid
            (a scenario file's ``visible``): a reading made at a step where it is not visible is
            never delivered, as the K-obstacle rollout has it (its distance counts as NaN, never
            within ``detect_range``); None (the default): always visible.
    """

    def __init__(
        self,
        *,
        gps_tau: float,
        rates,
        latencies,
        relative,
        gps_bias,
        gps_std,
        obs_bias,
        obs_std,
        dropout,
        detect_range: float,
        track: np.ndarray,
        dt: float,
        draws: SensorDraws | Callable[[int], tuple[np.ndarray, np.ndarray, np.ndarray]],
        visible=None,
    ) -> None:
        self.rates = np.asarray(rates, float)
        self.latencies = np.asarray(latencies, float)
        self.gps_bias, self.gps_std = np.asarray(gps_bias, float), np.asarray(gps_std, float)
        self.obs_bias, self.obs_std = np.asarray(obs_bias, float), np.asarray(obs_std, float)
        self.dropout = np.asarray(dropout, float)
        self.detect_range = float(detect_range)
        self.track = np.asarray(track, float)
        self.dt = float(dt)
        self.draws = draws
        self.visible = None if visible is None else np.asarray(visible, bool)
        self.phi, self.root = gauss_markov_coefficients(float(gps_tau), self.dt)
        self.relative = np.asarray(relative, bool)
        self.cov = self.obs_std[:, :, None] ** 2 * np.eye(2)
        self.gps_error = np.zeros(2)
        self.history: list[tuple[np.ndarray, float]] = []  # per step: (GPS error, distance)
        self.last_index = np.full(3, -1, np.int64)

    def _draw(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if callable(self.draws):
            return self.draws(n)
        d = self.draws
        if not 0 <= n < d.gps.shape[0]:
            raise IndexError(f"draw index {n} beyond the {d.gps.shape[0]} draws given")
        return d.gps[n], d.obstacle[n], d.dropout_u[n]

    def step(self, k: int, av_position) -> WorldReadings:
        """The readings of control step k (steps must come in order 0, 1, 2, ...)."""
        if k != len(self.history):
            raise ValueError(f"steps must be consecutive from 0: got {k} after {len(self.history)}")
        pos = np.asarray(av_position, float)
        t = k * self.dt
        z_gps, _, _ = self._draw(k)
        phi, root = (0.0, 1.0) if k == 0 else (self.phi, self.root)  # e_0 = sigma z_0
        # e_k = phi e_{k-1} + sigma sqrt(1 - phi^2) z_k, in the JAX path's order of operations
        e = phi * self.gps_error + self.gps_std * root * z_gps
        gps = pos + self.gps_bias + phi * self.gps_error + self.gps_std * root * z_gps
        self.gps_error = e
        distance = float(np.linalg.norm(pos - self.track[k]))
        if self.visible is not None and not self.visible[k]:
            distance = math.nan  # never within detect_range (the K-obstacle rollout's NaN)
        self.history.append((e, distance))

        n, t_n, arrived = reading_schedule(t, self.rates, self.latencies, self.dt)
        j, _ = grid_index(t_n, self.dt)
        j = np.clip(j, 0, k)
        obs = np.empty((3, 2))
        delivered = np.zeros(3, bool)
        truth = obstacle_at(self.track, np.maximum(t_n, 0.0), self.dt)
        for s in range(3):
            ns = max(int(n[s]), 0)
            _, z_obs, u = self._draw(ns)
            e_j, d_j = self.history[int(j[s])]
            rel = e_j if self.relative[s] else np.zeros(2)
            obs[s] = truth[s] + self.obs_bias[s] + rel + self.obs_std[s] * z_obs[s]
            delivered[s] = bool(arrived[s]) and u[s] >= self.dropout[s] and d_j <= self.detect_range
        new = delivered & (n > self.last_index)
        self.last_index = np.where(delivered, np.maximum(self.last_index, n), self.last_index)
        return WorldReadings(
            gps=gps,
            gps_error=e,
            obstacle=obs,
            stamp=t_n,
            index=np.where(arrived, n, -1),
            delivered=delivered,
            new=new,
            cov=self.cov,
        )


def max_index(rates, latencies, n_steps: int, dt: float) -> int:
    """The largest draw index a run of ``n_steps`` steps uses (GPS steps and reading indices)."""
    n, _, _ = reading_schedule((n_steps - 1) * dt, rates, latencies, dt)
    return int(max(n_steps - 1, *n.tolist()))
