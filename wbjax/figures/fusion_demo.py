"""The figure of the fusion demo (``wbjax demo``), drawn from its run."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from wbjax import sensors
from wbjax.demo import CHI2_2_95, FUSION_LABELS, FUSION_RULES, FusionDemoRun
from wbjax.outputs import atomic_write

__all__ = ["plot_fusion_demo"]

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
    for i, meth in enumerate(FUSION_RULES):
        m, c, col = run.means[i, step], run.covs[i, step], _METHOD_COLORS[meth]
        lw = 2.4 if meth == "wb" else 1.4
        ax.plot(*_ellipse(m, c, CHI2_2_95).T, color=col, lw=lw, label=f"{FUSION_LABELS[meth]}, 95%")
        ax.plot(*m, "s", color=col, ms=5, mec="k", mew=0.5)
    ax.plot(*run.obstacle_position, "k*", ms=13, label="truth", zorder=5)


def _zoom_limits(run: FusionDemoRun, step: int) -> tuple[np.ndarray, np.ndarray]:
    """A square window around the truth holding the lidar, camera, product and CI ellipses."""
    pts = [run.obstacle_position[None]]
    for s in range(2):  # lidar, camera
        pts.append(_ellipse(run.readings[step, s], run.reading_covs[step, s], CHI2_2_95))
    for i in (FUSION_RULES.index("product"), FUSION_RULES.index("ci")):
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
    for i, meth in enumerate(FUSION_RULES):
        col, mk = _METHOD_COLORS[meth], _SCATTER_MARKERS[meth]
        ax.scatter(*run.means[i].T, s=14, marker=mk, color=col, alpha=0.5, lw=0.9,
                   label=f"{FUSION_LABELS[meth]}")  # fmt: skip
        ax.plot(*_ellipse(run.obstacle_position, run.covs[i, 0], CHI2_2_95).T, color=col,
                lw=1.2, ls=":")  # fmt: skip
    for i, meth in enumerate(FUSION_RULES):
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
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
