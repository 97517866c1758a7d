"""The fusion demo: how well each fusion locates a fixed obstacle from the paper's sensors.

For one scenario preset (:func:`wbjax.sensors.preset`), a fixed true obstacle position ``Zo`` and
AV position, ``T`` independent steps of readings are drawn (step ``t`` from
``jax.random.split(jax.random.key(seed), T)[t]``) and fused by every method in :data:`METHODS`.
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
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import wbjax
from wbjax import outputs, sensors
from wbjax.fusion import FUSIONS, validate_inputs

__all__ = [
    "CHI2_2_95",
    "DEFAULT_AV_POSITION",
    "DEFAULT_OBSTACLE_POSITION",
    "DEFAULT_STEPS",
    "METHODS",
    "METHOD_LABELS",
    "PAPER_WEIGHTS",
    "RESULT_COLUMNS",
    "WRITE_DECIMALS",
    "FusionDemoRun",
    "plot_fusion_demo",
    "preset_table",
    "simulate",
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

METHODS: tuple[str, ...] = ("wb", "mean", "product", "ci")
"""Fusions compared, :data:`wbjax.fusion.FUSIONS` keys: the paper's method first."""

METHOD_LABELS: dict[str, str] = {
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
        means: (M, T, 2) fused means per method (``METHODS`` order) and step, m.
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
        fused = [FUSIONS[m](r.obstacle, r.obstacle_cov, weights, r.present) for m in METHODS]
        means = jnp.stack([g.mean for g in fused])
        covs = jnp.stack([g.cov for g in fused])
        return r.obstacle, r.obstacle_cov, r.present, means, covs

    return jax.vmap(one)(keys)


def simulate(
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
        for i, m in enumerate(METHODS)
    ]
    return pd.DataFrame(rows, columns=list(RESULT_COLUMNS))


def fusion_demo(
    scenario: int = 3,
    seed: int = 0,
    steps: int = DEFAULT_STEPS,
    weights: Sequence[float] = PAPER_WEIGHTS,
) -> pd.DataFrame:
    """``summarize(simulate(...))``: the demo's table (see the module docstring)."""
    return summarize(simulate(scenario=scenario, seed=seed, steps=steps, weights=weights))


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
    run: FusionDemoRun, table: pd.DataFrame, out_dir: Path, *, force: bool = False
) -> list[Path]:
    """Writes ``fusion_demo.csv``, ``.json`` and ``.png`` into ``out_dir`` (created if missing;
    with ``force`` whatever it held is swapped out first), each atomically, the JSON last.

    The figures are written rounded to :data:`WRITE_DECIMALS` decimals (the fusion runs in
    float32, so further digits are rounding noise).

    Returns:
        The three paths written.
    """
    out_dir = Path(out_dir)
    csv, js, png = (out_dir / f"fusion_demo.{ext}" for ext in ("csv", "json", "png"))
    table = table.round(WRITE_DECIMALS)
    record = _record(run, table)
    if force and out_dir.is_dir() and any(out_dir.iterdir()):
        outputs.replace_dir(out_dir, {})
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_fusion_demo(run, png)
    outputs.atomic_write(csv, lambda tmp: table.to_csv(tmp, index=False))
    outputs.atomic_write_json(js, record)  # last: the record says the demo is complete
    return [csv, js, png]


def check_out(out_dir: str | Path, *, force: bool = False) -> None:
    """Whether :func:`write_fusion_demo` may write into ``out_dir`` (empty, missing or
    ``force``).

    Raises:
        ConfigError: ``out_dir`` holds files and not ``force``.
    """
    outputs.claim(out_dir, "fusion_demo.json", {}, force=force, what="demo", config_key="inputs",
                  resumable=False)  # fmt: skip


# ----------------------------------------------------------------------------- plot

_SENSOR_COLORS = {"lidar": "tab:blue", "camera": "tab:green", "v2x": "tab:orange"}
_METHOD_COLORS = {"wb": "tab:red", "mean": "tab:purple", "product": "tab:brown", "ci": "tab:cyan"}
_CHI2_2_1SIGMA = 1.0  # the "1-sigma" ellipse: Mahalanobis radius 1


def _ellipse(mean: np.ndarray, cov: np.ndarray, chi2: float, n: int = 120) -> np.ndarray:
    """(n, 2) points of ``{x : (x - mean)^T cov^-1 (x - mean) = chi2}``."""
    t = np.linspace(0.0, 2.0 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)], axis=-1)
    return mean + math.sqrt(chi2) * circle @ np.linalg.cholesky(cov).T


def _plot_step(ax: Axes, run: FusionDemoRun, step: int) -> None:
    """One step: readings (dots) with 1-sigma (dashed) and 95% (solid) ellipses, the fused
    means (squares) with their 95% ellipses, the truth (star)."""
    for s, name in enumerate(sensors.OBSTACLE_SENSORS):
        if not run.present[step, s]:
            continue
        m, c, col = run.readings[step, s], run.reading_covs[step, s], _SENSOR_COLORS[name]
        ax.plot(*_ellipse(m, c, _CHI2_2_1SIGMA).T, color=col, lw=1.0, ls="--")
        ax.plot(*_ellipse(m, c, CHI2_2_95).T, color=col, lw=1.0, label=f"{name} reading, 95%")
        ax.plot(*m, "o", color=col, ms=5)
    for i, meth in enumerate(METHODS):
        m, c, col = run.means[i, step], run.covs[i, step], _METHOD_COLORS[meth]
        lw = 2.4 if meth == "wb" else 1.4
        ax.plot(*_ellipse(m, c, CHI2_2_95).T, color=col, lw=lw, label=f"{METHOD_LABELS[meth]}, 95%")
        ax.plot(*m, "s", color=col, ms=5, mec="k", mew=0.5)
    ax.plot(*run.obstacle_position, "k*", ms=13, label="truth", zorder=5)


def _zoom_limits(run: FusionDemoRun, step: int) -> tuple[np.ndarray, np.ndarray]:
    """A square window around the truth holding the lidar, camera, product and CI ellipses."""
    pts = [run.obstacle_position[None]]
    for s in range(2):  # lidar, camera
        pts.append(_ellipse(run.readings[step, s], run.reading_covs[step, s], CHI2_2_95))
    for i in (METHODS.index("product"), METHODS.index("ci")):
        pts.append(_ellipse(run.means[i, step], run.covs[i, step], CHI2_2_95))
    pts = np.concatenate(pts)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    half = 0.55 * float(np.max(pts.max(axis=0) - pts.min(axis=0)))
    return centre - half, centre + half


def _plot_step_panel(ax: Axes, run: FusionDemoRun, step: int) -> None:
    """:func:`_plot_step` with a zoomed inset (lower right) on the tight ellipses."""
    _plot_step(ax, run, step)
    ax.set_title(f"one step (step {step}): sensor readings and fused Gaussians")
    inset = ax.inset_axes((0.62, 0.02, 0.36, 0.36))
    _plot_step(inset, run, step)
    lo, hi = _zoom_limits(run, step)
    inset.set_xlim(lo[0], hi[0])
    inset.set_ylim(lo[1], hi[1])
    inset.set_aspect("equal")
    inset.tick_params(labelsize=7)
    inset.set_title("zoom", fontsize=8, pad=2)
    ax.indicate_inset_zoom(inset, edgecolor="0.4")


_SCATTER_MARKERS = {"wb": "o", "mean": "^", "product": "+", "ci": "x"}


def _plot_scatter(ax: Axes, run: FusionDemoRun) -> None:
    """The T fused means per method (their average: big X), each method's 95% ellipse (step 0
    covariance) drawn around the truth (dotted), the truth (star)."""
    for i, meth in enumerate(METHODS):
        col, mk = _METHOD_COLORS[meth], _SCATTER_MARKERS[meth]
        ax.scatter(*run.means[i].T, s=14, marker=mk, color=col, alpha=0.5, lw=0.9,
                   label=f"{METHOD_LABELS[meth]}")  # fmt: skip
        ax.plot(*_ellipse(run.obstacle_position, run.covs[i, 0], CHI2_2_95).T, color=col,
                lw=1.2, ls=":")  # fmt: skip
    for i, meth in enumerate(METHODS):
        ax.plot(*run.means[i].mean(axis=0), "X", color=_METHOD_COLORS[meth], ms=11, mec="k",
                mew=0.8, zorder=6)  # fmt: skip
    ax.plot(*run.obstacle_position, "k*", ms=13, label="truth", zorder=7)
    ax.set_title(f"{run.means.shape[1]} fused means (X: average); dotted: claimed 95% around truth")


def plot_fusion_demo(run: FusionDemoRun, path: Path, step: int = 0) -> None:
    """Saves the demo figure to ``path``: one step's fusion (left), the T fused means (right).

    Uses matplotlib's Agg canvas directly (no pyplot, no global backend change).
    """
    fig = Figure(figsize=(15, 8), layout="constrained")
    FigureCanvasAgg(fig)
    left, right = fig.subplots(1, 2)
    _plot_step_panel(left, run, step)
    _plot_scatter(right, run)
    for ax in (left, right):
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east x (m)")
        ax.set_ylabel("north y (m)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=9)
    w = ", ".join(f"{n} {x:g}" for n, x in zip(sensors.OBSTACLE_SENSORS, run.weights, strict=True))
    fig.suptitle(
        f"Fusion demo, scenario {run.scenario} ({sensors.PRESETS[run.scenario]}), "
        f"seed {run.seed}, weights {w}; dashed: 1-sigma, solid: 95% ellipse"
    )
    outputs.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
