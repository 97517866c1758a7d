"""A scenario file drawn from its data (``wbjax scenario check --plot-dir``): the road, the
nominal ego and every obstacle's track over the run (matplotlib, Agg).

The nominal ego is the reference the MPC tracks, ``s(t) = s0 + speed t`` along the centerline
(no filter, no noise): where it meets an obstacle's track at the same time marker, that obstacle
is on a collision course with the unfiltered car. Obstacle tracks are drawn solid where the
sensors can see them (``visible`` windows; ``detect_range`` comes on top) and dotted where not.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from wbjax import road as road_lib  # noqa: E402
from wbjax.outputs import atomic_write  # noqa: E402
from wbjax.scenario_file import ScenarioSpec  # noqa: E402

__all__ = ["scenario_figure"]

_COLOURS = ("tab:red", "tab:purple", "tab:green", "tab:orange", "tab:brown", "tab:pink")


def scenario_figure(spec: ScenarioSpec, path: str | Path, *, every: float = 1.0) -> Path:
    """Draws ``spec`` and writes the PNG ``path`` (atomically); returns the path.

    Args:
        spec: a validated scenario (``wbjax.scenario_file.load``).
        path: the PNG to write.
        every: seconds between the time markers on the ego's and the obstacles' tracks.
    """
    t = spec.times()
    s = spec.s0 + spec.speed * t
    ex, ey = road_lib.point_at(spec.road, np.minimum(s, spec.road.length))
    tracks, _ = spec.tracks()
    seen = spec.visibility()
    marks = np.flatnonzero(np.abs(t / every - np.round(t / every)) < 1e-6)

    fig, ax = plt.subplots(figsize=(7.5, 6.0))
    c = spec.centerline
    ax.plot(c[:, 0], c[:, 1], color="0.75", lw=8, solid_capstyle="butt", label="road centerline")
    ax.plot(ex, ey, "k-", lw=1.2, label=f"nominal ego ({spec.speed:g} m/s along the road)")
    ax.plot(ex[marks], ey[marks], "k.", ms=5)
    ax.add_patch(Circle((ex[0], ey[0]), spec.ego_radius, fill=False, color="k", lw=0.8))
    for k, ob in enumerate(spec.obstacles):
        colour = _COLOURS[k % len(_COLOURS)]
        xy = tracks[:, k]
        shown = np.where(seen[:, k, None], xy, np.nan)
        hidden = np.where(seen[:, k, None], np.nan, xy)
        kind = f" ({ob.type})" if ob.type else ""
        ax.plot(shown[:, 0], shown[:, 1], "-", color=colour, lw=1.6, label=f"{ob.name}{kind}")
        ax.plot(hidden[:, 0], hidden[:, 1], ":", color=colour, lw=1.2)
        ax.plot(xy[marks, 0], xy[marks, 1], ".", color=colour, ms=5)
        ax.add_patch(Circle(xy[0], ob.radius, color=colour, alpha=0.35))
        # the obstacle and the nominal ego at the moment they are closest
        i = int(np.argmin(np.hypot(xy[:, 0] - ex, xy[:, 1] - ey)))
        ax.plot([ex[i], xy[i, 0]], [ey[i], xy[i, 1]], "--", color=colour, lw=0.7)
        ax.annotate(f"t = {t[i]:.2f} s", xy[i], fontsize=7, color=colour,
                    xytext=(4, 4 + 9 * k), textcoords="offset points")  # fmt: skip
    if not seen.all():
        ax.plot([], [], ":", color="0.3", label="not visible to the sensors")
    ax.set_aspect("equal")
    ax.autoscale_view()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    span = max(y1 - y0, 0.4 * (x1 - x0))  # straight roads: room to see crossings
    ax.set_ylim((y0 + y1 - span) / 2, (y0 + y1 + span) / 2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{spec.name}: {spec.steps * spec.dt:.2f} s, dots every {every:g} s", fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=7)
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=90, format="png", bbox_inches="tight"))
    plt.close(fig)
    return path
