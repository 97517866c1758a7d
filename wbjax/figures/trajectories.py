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

_R_VEHICLE = 1.8


def trajectories(scenario: Scenario, k: int | str, recorded: dict, path: Path) -> None:
    """``path``: per method of :data:`COMPARED`, the AV paths of the recorded runs (the same keys
    for both methods), the VRUs' paths, and at each run's closest approach the nearest VRU's disc,
    the success clearance (AV centre outside it) and the barrier's margin D around it, with the AV
    disc; the lane reference (grey) when it is not the straight ``y = 0`` lane.

    Args:
        scenario: the scenario the runs ran (its barrier margins, contact distances and lane are
            drawn); one obstacle or K (``wbjax.rollout.simulate``).
        k: the scenario's number or name (for the titles).
        recorded: method name -> ``(metrics, rollout.Trajectory)`` of its runs, as
            ``study.record_runs`` returns them (numpy arrays with a leading run axis; metrics
            ``RunMetrics`` or ``KRunMetrics``).
        path: the PNG to write.
    """
    title = f"scenario {k}" if isinstance(k, int) else str(k)
    clearance = np.atleast_1d(np.asarray(scenario.barrier.clearance, float))
    contact = (
        np.full(clearance.shape, CLEARANCE_SUCCESS)
        if scenario.contact is None
        else np.asarray(scenario.contact, float)
    )
    ref = scenario.reference
    straight = np.allclose(np.asarray(ref.y), 0.0) and np.allclose(np.asarray(ref.psi), 0.0)
    fig, axes = plt.subplots(1, len(COMPARED), figsize=(6.5 * len(COMPARED), 5.2), sharey=True)
    for ax, name in zip(np.atleast_1d(axes), COMPARED, strict=True):
        m, tr = recorded[name]
        m = getattr(m, "run", m)  # KRunMetrics: the run-level figures
        runs = range(len(np.asarray(m.success)))
        track = np.asarray(tr.obstacle)
        if track.ndim == 3:  # one obstacle: (R, T, 2)
            track = track[:, :, None, :]
        distance = np.asarray(tr.distance).reshape(track.shape[:3])
        n_obs = track.shape[2]
        for j in range(n_obs):
            obs = track[0, :, j]
            label = "VRU path" if j == 0 else None
            ax.plot(obs[:, 0], obs[:, 1], color="0.35", lw=1.2, ls="--", label=label)
            if np.linalg.norm(obs[-1] - obs[-8]) > 1e-6:
                ax.annotate(
                    "", xy=obs[-1], xytext=obs[-8], arrowprops=dict(arrowstyle="->", color="0.35")
                )
        if not straight:
            ax.plot(np.asarray(ref.x), np.asarray(ref.y), color="0.75", lw=3, zorder=0,
                    label="lane reference")  # fmt: skip
        n_ok = int(np.sum(m.success))
        for r in range(len(runs)):
            xy = np.asarray(tr.state[r, :, :2])
            ok = bool(m.success[r])
            color = "tab:blue" if ok else "tab:red"
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.0, alpha=0.8)
            i, j = np.unravel_index(int(np.argmin(distance[r])), distance[r].shape)
            o = track[r, i, j]
            ax.add_patch(Circle(o, contact[j] - _R_VEHICLE, color="0.3", alpha=0.25))
            ax.add_patch(Circle(xy[i], _R_VEHICLE, fill=False, color=color, lw=0.7, alpha=0.6))
            if r == 0:
                ax.add_patch(
                    Circle(
                        o,
                        contact[j],
                        fill=False,
                        color="tab:red",
                        ls=":",
                        lw=1.0,
                        label=f"{contact[j]:.1f} m clearance (success)",
                    )
                )
                D = float(clearance[j])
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
        if straight:
            ax.axhline(0.0, color="0.8", lw=0.8, zorder=0)
        ax.set_title(f"{title}: {name} ({n_ok}/{len(runs)} runs succeed)")
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal", adjustable="box")  # the limits hold every path (datalim cropped x)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    np.atleast_1d(axes)[0].set_ylabel("y (m)")
    fig.suptitle("AV paths (blue: success, red: collision), same sensor noise for both filters")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, format="png"))
    plt.close(fig)
