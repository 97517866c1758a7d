"""The figures of a sweep (``wbjax sweep``), drawn from its results frame."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from wbjax.outputs import atomic_write  # noqa: E402
from wbjax.sweep_config import varied_axes  # noqa: E402

__all__ = ["write_plots"]


_AXIS_LABELS = {
    "eps": "risk level eps",
    "sigma_gps": "GPS std (m)",
    "sigma_lidar": "LiDAR std (m)",
    "sigma_camera": "camera std (m)",
    "sigma_v2x": "V2X std (m)",
    "mu_v2x": "V2X bias, both axes (m)",
    "vru_speed": "VRU speed (m/s)",
    "detect_range": "detection range (m)",
    "v2x_dropout": "V2X dropout probability",
    "alpha1": "CBF gain alpha1 (1/s)",
    "alpha2": "CBF gain alpha2 (1/s)",
    "samples_i": "AV samples I",
    "samples_j": "obstacle samples J",
}


def _mdp_band(group):
    n_ok = np.maximum(np.round(group["success_rate"] * group["runs"]), 1.0)
    half = 1.959963984540054 * group["mdp_std_m"].fillna(0.0) / np.sqrt(n_ok)
    return group["mdp_m"] - half, group["mdp_m"] + half


def _line_label(method: str, row, others: Sequence[str]) -> str:
    extra = ", ".join(f"{c}={row[c]:g}" for c in others)
    return f"{method} ({extra})" if extra else method


def write_plots(results, out: str | Path) -> list[Path]:
    """The sweep's figures in ``out`` (PNG); returns their paths.

    * ``sr_mdp_vs_{axis}.png`` for each swept scalar axis (eps, noise levels, V2X bias and
      dropout, speeds, ranges, gains): per scenario, SR with its 95% Wilson band and MDP with the
      95% interval of its mean, one line per method and combination of the other swept axes;
    * ``sr_simplex_scenario{k}.png`` when the weights are swept: SR (top) and MDP (bottom) over
      the weight simplex, one triangle per method (averaged over any other swept axes).
    """
    out = Path(out)
    varied = varied_axes(results)
    weight_cols = ("w_lidar", "w_camera", "w_v2x")
    scalar_axes = [c for c in varied if c not in weight_cols]
    paths = []
    scen = list(dict.fromkeys(results["scenario"]))
    for axis in scalar_axes:
        others = [c for c in varied if c != axis]
        fig, axes = plt.subplots(
            2, len(scen), figsize=(5.5 * len(scen), 7.5), squeeze=False, sharex=True
        )
        for j, k in enumerate(scen):
            sub = results[results["scenario"] == k]
            for key, g in sub.groupby(["method", *others], sort=False):
                key = key if isinstance(key, tuple) else (key,)
                g = g.sort_values(axis)
                label = _line_label(key[0], g.iloc[0], others)
                x = g[axis].to_numpy(float)
                (line,) = axes[0, j].plot(x, 100 * g["success_rate"], marker="o", ms=3, label=label)
                axes[0, j].fill_between(
                    x, 100 * g["sr_ci_low"], 100 * g["sr_ci_high"], color=line.get_color(),
                    alpha=0.2, lw=0,
                )  # fmt: skip
                lo, hi = _mdp_band(g)
                axes[1, j].plot(x, g["mdp_m"], marker="o", ms=3, color=line.get_color())
                axes[1, j].fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            axes[0, j].set_title(f"scenario {k}, {int(sub['runs'].iloc[0])} runs per point")
            axes[0, j].set_ylabel("success rate (%), 95% Wilson band")
            axes[1, j].set_ylabel("MDP (m), 95% interval of the mean")
            axes[1, j].set_xlabel(_AXIS_LABELS.get(axis, axis))
            if axis in ("eps", "detect_range") and np.all(sub[axis] > 0):
                axes[1, j].set_xscale("log")
            axes[0, j].grid(alpha=0.3)
            axes[1, j].grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        path = out / f"sr_mdp_vs_{axis}.png"
        atomic_write(path, lambda tmp, fig=fig: fig.savefig(tmp, dpi=110, format="png"))
        plt.close(fig)
        paths.append(path)
    if any(c in varied for c in weight_cols):
        for k in scen:
            sub = results[results["scenario"] == k]
            methods = list(dict.fromkeys(sub["method"]))
            fig, axes = plt.subplots(
                2, len(methods), figsize=(4.8 * len(methods), 8.4), squeeze=False
            )
            for j, name in enumerate(methods):
                g = sub[sub["method"] == name].groupby(list(weight_cols), as_index=False)
                g = g[["success_rate", "mdp_m"]].mean()
                x = g["w_camera"] + 0.5 * g["w_v2x"]
                y = g["w_v2x"] * math.sqrt(3) / 2
                for i, (col, scale, label) in enumerate(
                    (("success_rate", 100.0, "SR (%)"), ("mdp_m", 1.0, "MDP (m)"))
                ):
                    ax = axes[i, j]
                    values = scale * g[col]
                    # SR on one scale for all methods; MDP on each method's own range
                    ref = sub[col] if col == "success_rate" else g[col]
                    lo, hi = scale * np.nanmin(ref), scale * np.nanmax(ref)
                    if not hi > lo:  # one value everywhere: a unit range (SR capped at 100%)
                        lo, hi = (lo - 1, hi) if col == "success_rate" else (lo - 0.5, hi + 0.5)
                    sc = ax.scatter(
                        x, y, c=values, cmap="viridis", s=140, marker="h", vmin=lo, vmax=hi
                    )
                    ax.plot([0, 1, 0.5, 0], [0, 0, math.sqrt(3) / 2, 0], color="0.4", lw=0.8)
                    ax.text(0.0, -0.07, "LiDAR", ha="center", fontsize=8)
                    ax.text(1.0, -0.07, "camera", ha="center", fontsize=8)
                    ax.text(0.5, math.sqrt(3) / 2 + 0.03, "V2X", ha="center", fontsize=8)
                    ax.set_aspect("equal")
                    ax.set_axis_off()
                    ax.set_title(f"{name}: {label} over the weight simplex", fontsize=9)
                    fig.colorbar(sc, ax=ax, shrink=0.7, label=label)
            fig.suptitle(
                f"scenario {k}, {int(sub['runs'].iloc[0])} runs per point; a corner is a "
                "sensor's weight 1"
            )
            fig.tight_layout()
            path = out / f"sr_simplex_scenario{k}.png"
            atomic_write(path, lambda tmp, fig=fig: fig.savefig(tmp, dpi=110, format="png"))
            plt.close(fig)
            paths.append(path)
    return paths
