"""The trajectory figures of ``wbjax reproduce``, drawn from recorded runs (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from wbjax.outputs import atomic_write  # noqa: E402
from wbjax.scenarios import CLEARANCE_SUCCESS, Scenario  # noqa: E402

__all__ = ["trajectories", "COMPARED"]

COMPARED = ("CBF", "WB-CVaR-CBF")
"""The baseline and the proposed filter, side by side (as in the paper's trajectory figure)."""

_R_VEHICLE, _R_OBSTACLE = 1.8, 1.0


def trajectories(scenario: Scenario, k: int, recorded: dict, path: Path) -> None:
    """``path``: per method of :data:`COMPARED`, the AV paths of the recorded runs (the same keys
    for both methods), the VRU's path, and at each run's closest approach the VRU disc (1 m), the
    success clearance (2.8 m, AV centre outside it) and the barrier's margin D around the VRU,
    with the AV disc.

    Args:
        scenario: the scenario the runs ran (its barrier margin is drawn).
        k: the scenario's number (for the titles).
        recorded: method name -> ``(rollout.RunMetrics, rollout.Trajectory)`` of its runs, as
            ``study.record_runs`` returns them (numpy arrays with a leading run axis).
        path: the PNG to write.
    """
    fig, axes = plt.subplots(1, len(COMPARED), figsize=(6.5 * len(COMPARED), 5.2), sharey=True)
    for ax, name in zip(np.atleast_1d(axes), COMPARED, strict=True):
        m, tr = recorded[name]
        runs = range(len(np.asarray(m.success)))
        obs = np.asarray(tr.obstacle[0])
        ax.plot(obs[:, 0], obs[:, 1], color="0.35", lw=1.2, ls="--", label="VRU path")
        ax.annotate("", xy=obs[-1], xytext=obs[-8], arrowprops=dict(arrowstyle="->", color="0.35"))
        n_ok = int(np.sum(m.success))
        for r in range(len(runs)):
            xy = np.asarray(tr.state[r, :, :2])
            ok = bool(m.success[r])
            color = "tab:blue" if ok else "tab:red"
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.0, alpha=0.8)
            i = int(np.argmin(np.asarray(tr.distance[r])))
            o = np.asarray(tr.obstacle[r, i])
            ax.add_patch(Circle(o, _R_OBSTACLE, color="0.3", alpha=0.25))
            ax.add_patch(Circle(xy[i], _R_VEHICLE, fill=False, color=color, lw=0.7, alpha=0.6))
            if r == 0:
                ax.add_patch(
                    Circle(
                        o,
                        CLEARANCE_SUCCESS,
                        fill=False,
                        color="tab:red",
                        ls=":",
                        lw=1.0,
                        label="2.8 m clearance (success)",
                    )
                )
                D = float(np.asarray(scenario.barrier.clearance))
                ax.add_patch(
                    Circle(
                        o,
                        D,
                        fill=False,
                        color="tab:orange",
                        ls="--",
                        lw=1.0,
                        label=f"barrier margin D = {D:.1f} m",
                    )
                )
        ax.axhline(0.0, color="0.8", lw=0.8, zorder=0)
        ax.set_title(f"scenario {k}: {name} ({n_ok}/{len(runs)} runs succeed)")
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("y (m)")
    fig.suptitle("AV paths (blue: success, red: collision), same sensor noise for both filters")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
