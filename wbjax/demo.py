"""The fusion demo: how well each fusion locates a fixed obstacle from the paper's sensors.

For one scenario preset (:func:`wbjax.sensors.preset`), a fixed true obstacle position ``Zo`` and
AV position, ``T`` independent steps of readings are drawn (step ``t`` from
``jax.random.split(jax.random.key(seed), T)[t]``) and fused by every rule in :data:`FUSION_RULES`.
Per method, over the T steps, with ``e_t = m_t - Zo`` the error of the fused mean ``m_t`` and
``P_t`` the fused covariance:

* ``bias_x, bias_y``: ``mean_t e_t`` (m); ``rms_error``: ``sqrt(mean_t |e_t|^2)`` (radial, m);
* ``error_std_x, error_std_y``: the empirical std of ``e_t`` (m, ``ddof = 1``; 0 when T = 1);
* ``fused_std_x, fused_std_y``: ``mean_t sqrt(diag P_t)``, the std the fusion claims (m);
* ``coverage_95``: the fraction of steps with ``e_t^T P_t^-1 e_t <= CHI2_2_95`` (truth inside
  the fused Gaussian's 95% ellipse), and ``coverage_se = sqrt(c (1 - c) / T)``, its binomial
  standard error. A calibrated fusion covers 0.95; a biased or overconfident one less.

The fusion runs under one ``jit`` of a ``vmap`` over the step keys (compiled once per T; the
scenario, weights and positions are traced). The statistics are numpy, outside jit.
"""

from __future__ import annotations

import math
import platform
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pandas as pd

import wbjax
from wbjax import outputs, sensors
from wbjax.fusion import FUSIONS, validate_inputs

__all__ = [
    "CHI2_2_95",
    "DEFAULT_AV_POSITION",
    "DEFAULT_OBSTACLE_POSITION",
    "DEFAULT_STEPS",
    "FUSION_RULES",
    "FUSION_LABELS",
    "PAPER_WEIGHTS",
    "RESULT_COLUMNS",
    "WRITE_DECIMALS",
    "FusionDemoRun",
    "preset_table",
    "draw_and_fuse",
    "summarize",
    "fusion_demo",
    "write_fusion_demo",
]

CHI2_2_95 = -2.0 * math.log(0.05)
"""The 0.95 quantile of chi2 with 2 degrees of freedom, ``-2 ln 0.05 = 5.9915``."""

PAPER_WEIGHTS: tuple[float, float, float] = (0.4, 0.4, 0.2)
"""The paper's barycenter weights (lidar, camera, V2X)."""

DEFAULT_STEPS = 200
DEFAULT_AV_POSITION: tuple[float, float] = (0.0, 0.0)
"""True AV position (m); it only enters the GPS reading, which no fusion uses."""
DEFAULT_OBSTACLE_POSITION: tuple[float, float] = (10.0, 2.0)
"""True obstacle position (m), 10 m ahead of the AV and 2 m to its left."""

FUSION_RULES: tuple[str, ...] = ("wb", "mean", "product", "ci")
"""Fusions compared, :data:`wbjax.fusion.FUSIONS` keys: the paper's method first."""

FUSION_LABELS: dict[str, str] = {
    "wb": "W2 barycenter (paper)",
    "mean": "mean (CBF baseline)",
    "product": "product (Bayes)",
    "ci": "covariance intersection",
}

RESULT_COLUMNS: tuple[str, ...] = (
    "method",
    "bias_x",
    "bias_y",
    "rms_error",
    "error_std_x",
    "error_std_y",
    "fused_std_x",
    "fused_std_y",
    "coverage_95",
    "coverage_se",
)
"""Columns of :func:`summarize`'s table, one row per method (units: module docstring)."""

WRITE_DECIMALS = 6
"""Decimals of the figures in the written CSV and JSON (metres; coverage fractions)."""

_SENSOR_NAMES = ("gps", *sensors.OBSTACLE_SENSORS)


class FusionDemoRun(NamedTuple):
    """The raw draws and fusions of one demo run (numpy arrays).

    Attributes:
        scenario: preset number.
        seed: PRNG seed.
        weights: (3,) barycenter / CI weights, ``OBSTACLE_SENSORS`` order.
        av_position: (2,) true AV position, m.
        obstacle_position: (2,) true obstacle position, m.
        readings: (T, 3, 2) obstacle readings per step and sensor, m.
        reading_covs: (T, 3, 2, 2) the nominal covariances the sensors report, m^2.
        present: (T, 3) bool, sensor present at the step.
        means: (M, T, 2) fused means per method (``FUSION_RULES`` order) and step, m.
        covs: (M, T, 2, 2) fused covariances, m^2.
    """

    scenario: int
    seed: int
    weights: np.ndarray
    av_position: np.ndarray
    obstacle_position: np.ndarray
    readings: np.ndarray
    reading_covs: np.ndarray
    present: np.ndarray
    means: np.ndarray
    covs: np.ndarray


# ----------------------------------------------------------------------------- computation


@jax.jit
def _fuse_steps(keys, suite, weights, av_position, obstacle_position):
    """Readings and every method's fusion at each key: ``vmap`` of one step over ``keys``."""

    def one(key):
        r = sensors.sample_readings(key, suite, av_position, obstacle_position)
        fused = [FUSIONS[m](r.obstacle, r.obstacle_cov, weights, r.present) for m in FUSION_RULES]
        means = jnp.stack([g.mean for g in fused])
        covs = jnp.stack([g.cov for g in fused])
        return r.obstacle, r.obstacle_cov, r.present, means, covs

    return jax.vmap(one)(keys)


def draw_and_fuse(
    scenario: int = 3,
    seed: int = 0,
    steps: int = DEFAULT_STEPS,
    weights: Sequence[float] = PAPER_WEIGHTS,
    av_position: Sequence[float] = DEFAULT_AV_POSITION,
    obstacle_position: Sequence[float] = DEFAULT_OBSTACLE_POSITION,
) -> FusionDemoRun:
    """Draws ``steps`` independent steps of readings and fuses each with every method.

    Args:
        scenario: sensor preset in {1, 2, 3}.
        seed: PRNG seed; step ``t`` uses ``jax.random.split(jax.random.key(seed), steps)[t]``.
        steps: number of steps T >= 1.
        weights: (3,) positive weights summing to 1 (lidar, camera, V2X).
        av_position: (2,) true AV position, m.
        obstacle_position: (2,) true obstacle position, m.

    Returns:
        The :class:`FusionDemoRun`.

    Raises:
        ValueError: unknown scenario, ``steps < 1`` or invalid weights.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    suite = sensors.preset(scenario)
    dtype = suite.obstacle.std.dtype
    w = np.asarray(weights, dtype=np.float64)
    validate_inputs(np.zeros((3, 2)), np.asarray(sensors.nominal_cov(suite.obstacle)), w)
    av = np.asarray(av_position, dtype=np.float64)
    obs = np.asarray(obstacle_position, dtype=np.float64)
    keys = jax.random.split(jax.random.key(seed), steps)
    out = _fuse_steps(
        keys, suite, jnp.asarray(w, dtype), jnp.asarray(av, dtype), jnp.asarray(obs, dtype)
    )
    readings, reading_covs, present, means, covs = (np.asarray(x) for x in out)
    return FusionDemoRun(
        scenario=int(scenario),
        seed=int(seed),
        weights=w,
        av_position=av,
        obstacle_position=obs,
        readings=readings,
        reading_covs=reading_covs,
        present=present,
        means=np.moveaxis(means, 1, 0).astype(np.float64),
        covs=np.moveaxis(covs, 1, 0).astype(np.float64),
    )


def _method_stats(means: np.ndarray, covs: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Error, claimed std and 95% coverage of one method's (T, 2) means and (T, 2, 2) covs."""
    err = means - truth
    n = err.shape[0]
    std = err.std(axis=0, ddof=1) if n > 1 else np.zeros(2)
    maha = np.einsum("ti,ti->t", err, np.linalg.solve(covs, err[..., None])[..., 0])
    coverage = float(np.mean(maha <= CHI2_2_95))
    fused_std = np.sqrt(np.diagonal(covs, axis1=-2, axis2=-1)).mean(axis=0)
    return {
        "bias_x": float(err[:, 0].mean()),
        "bias_y": float(err[:, 1].mean()),
        "rms_error": float(np.sqrt(np.mean(np.sum(err * err, axis=-1)))),
        "error_std_x": float(std[0]),
        "error_std_y": float(std[1]),
        "fused_std_x": float(fused_std[0]),
        "fused_std_y": float(fused_std[1]),
        "coverage_95": coverage,
        "coverage_se": math.sqrt(coverage * (1.0 - coverage) / n),
    }


def summarize(run: FusionDemoRun) -> pd.DataFrame:
    """The per-method figures of a run: one row per method, columns :data:`RESULT_COLUMNS`."""
    rows = [
        {"method": m, **_method_stats(run.means[i], run.covs[i], run.obstacle_position)}
        for i, m in enumerate(FUSION_RULES)
    ]
    return pd.DataFrame(rows, columns=list(RESULT_COLUMNS))


def fusion_demo(
    scenario: int = 3,
    seed: int = 0,
    steps: int = DEFAULT_STEPS,
    weights: Sequence[float] = PAPER_WEIGHTS,
) -> pd.DataFrame:
    """``summarize(draw_and_fuse(...))``: the demo's table (see the module docstring)."""
    return summarize(draw_and_fuse(scenario=scenario, seed=seed, steps=steps, weights=weights))


def preset_table(scenarios: Sequence[int] | None = None) -> pd.DataFrame:
    """The paper's sensor presets, one row per (scenario, sensor).

    Columns: ``scenario``, ``name``, ``sensor`` (gps, lidar, camera, v2x), ``bias_x``,
    ``bias_y``, ``std_x``, ``std_y`` (m), rounded to 6 decimals (the presets are float32).
    """
    rows = []
    for k in sorted(sensors.PRESETS) if scenarios is None else scenarios:
        suite = sensors.preset(k)
        bias = np.vstack([suite.gps.bias, suite.obstacle.bias])
        std = np.vstack([suite.gps.std, suite.obstacle.std])
        for s, name in enumerate(_SENSOR_NAMES):
            b, sd = np.round(bias[s].astype(float), 6), np.round(std[s].astype(float), 6)
            rows.append(
                {
                    "scenario": k,
                    "name": sensors.PRESETS[k],
                    "sensor": name,
                    "bias_x": float(b[0]) + 0.0,  # + 0.0 turns -0.0 into 0.0
                    "bias_y": float(b[1]) + 0.0,
                    "std_x": float(sd[0]),
                    "std_y": float(sd[1]),
                }
            )
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------- output


def _versions() -> dict[str, str]:
    return {
        "wbjax": wbjax.__version__,
        "jax": jax.__version__,
        "numpy": np.__version__,
        "pandas": pd.__version__,
        "matplotlib": matplotlib.__version__,
        "python": platform.python_version(),
    }


def _record(run: FusionDemoRun, table: pd.DataFrame) -> dict:
    """The JSON document: inputs, sensor preset, per-method figures, versions."""
    return {
        "inputs": {
            "scenario": run.scenario,
            "scenario_name": sensors.PRESETS[run.scenario],
            "seed": run.seed,
            "steps": int(run.readings.shape[0]),
            "weights": dict(zip(sensors.OBSTACLE_SENSORS, run.weights.tolist(), strict=True)),
            "av_position": run.av_position.tolist(),
            "obstacle_position": run.obstacle_position.tolist(),
            "chi2_2_95": CHI2_2_95,
        },
        "sensors": preset_table([run.scenario])
        .drop(columns=["scenario", "name"])
        .to_dict("records"),
        "results": table.to_dict("records"),
        "versions": _versions(),
    }


def write_fusion_demo(
    run: FusionDemoRun,
    table: pd.DataFrame,
    out_dir: Path,
    *,
    draw: Callable[[FusionDemoRun, Path], None] | None = None,
    force: bool = False,
) -> list[Path]:
    """Writes ``fusion_demo.csv``, ``.json`` and ``.png`` into ``out_dir`` (created if missing;
    with ``force`` whatever it held is swapped out first), each atomically, the JSON last.

    The figures are written rounded to :data:`WRITE_DECIMALS` decimals (the fusion runs in
    float32, so further digits are rounding noise).

    Args:
        draw: the figure, ``draw(run, path)`` (``wbjax.figures.fusion_demo.plot_fusion_demo``;
            None: no PNG).

    Returns:
        The paths written.
    """
    out_dir = Path(out_dir)
    csv, js, png = (out_dir / f"fusion_demo.{ext}" for ext in ("csv", "json", "png"))
    table = table.round(WRITE_DECIMALS)
    record = _record(run, table)
    if force and out_dir.is_dir() and any(out_dir.iterdir()):
        outputs.replace_dir(out_dir, {})
    out_dir.mkdir(parents=True, exist_ok=True)
    if draw is not None:
        draw(run, png)
    outputs.atomic_write(csv, lambda tmp: table.to_csv(tmp, index=False))
    outputs.atomic_write_json(js, record)  # last: the record says the demo is complete
    return [csv, js] + ([png] if draw is not None else [])


def check_out(out_dir: str | Path, *, force: bool = False) -> None:
    """Whether :func:`write_fusion_demo` may write into ``out_dir`` (empty, missing or
    ``force``).

    Raises:
        ConfigError: ``out_dir`` holds files and not ``force``.
    """
    outputs.claim(out_dir, "fusion_demo.json", {}, force=force, what="demo", config_key="inputs",
                  resumable=False)  # fmt: skip
