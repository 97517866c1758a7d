"""Figure of an imported scenario over its lanelets (matplotlib, Agg): the road, the route's
reference path, the ego's start, and each obstacle's track, solid where the ego's sensor sees it
and dotted where it is hidden."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wbjax.outputs import atomic_write
from wbjax.scenario_import.model import ImportedScenario, SourceScenario

__all__ = ["import_figure"]

_COLOURS = {"pedestrian": "tab:red", "bicycle": "tab:orange", "motorcycle": "tab:purple"}


def import_figure(src: SourceScenario, sc: ImportedScenario, path: str | Path) -> Path:
    """Draws the scenario and writes it to ``path`` (PNG or any format matplotlib knows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(8, 8))
    for ll in src.lanelets.values():
        poly = np.concatenate([ll.left, ll.right[::-1]])
        ax.add_patch(Polygon(poly, closed=True, fc="0.92", ec="0.75", lw=0.5))
    for i in sc.route:
        ll = src.lanelets[i]
        poly = np.concatenate([ll.left, ll.right[::-1]])
        ax.add_patch(Polygon(poly, closed=True, fc="0.82", ec="0.6", lw=0.5))
    c = sc.centerline
    ax.plot(c[:, 0], c[:, 1], "k--", lw=1, label="reference path")
    x, y, psi, _ = sc.start
    ax.plot([x], [y], "ks", ms=6, label="ego start (rear axle)")
    ax.plot(sc.sensor[:, 0], sc.sensor[:, 1], "k-", lw=0.8, alpha=0.5, label="nominal ego's sensor")
    t = np.arange(sc.steps + 1) * sc.dt
    seen = set()
    for ob in sc.obstacles:
        if ob.disc and ob.source_id in seen:
            continue
        seen.add(ob.source_id)
        discs = [o for o in sc.obstacles if o.source_id == ob.source_id]
        xy = np.mean(
            [np.stack([np.interp(t, o.waypoints[:, 0], o.waypoints[:, 1]),
                       np.interp(t, o.waypoints[:, 0], o.waypoints[:, 2])], 1) for o in discs],
            axis=0,
        )  # fmt: skip
        vis = sc.visibility[:, sc.visibility_ids.index(ob.source_id)]
        colour = _COLOURS.get(ob.type, "tab:blue")
        hidden = np.where(vis, np.nan, 1.0)[:, None] * xy
        shown = np.where(vis, 1.0, np.nan)[:, None] * xy
        ax.plot(hidden[:, 0], hidden[:, 1], ":", color=colour, lw=1)
        ax.plot(shown[:, 0], shown[:, 1], "-", color=colour, lw=1.5)
        ax.annotate(str(ob.source_id), xy[0], fontsize=6, color=colour)
    ax.plot([], [], "-", color="0.3", label="obstacle, visible")
    ax.plot([], [], ":", color="0.3", label="obstacle, hidden or absent")
    pad = 30.0  # the region the nominal ego drives through
    ax.set_xlim(sc.sensor[:, 0].min() - pad, sc.sensor[:, 0].max() + pad)
    ax.set_ylim(sc.sensor[:, 1].min() - pad, sc.sensor[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{sc.name}: route {' -> '.join(map(str, sc.route))}, {sc.steps * sc.dt:.2f} s")
    ax.legend(loc="best", fontsize=7)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".").lower() or "png"  # (the temporary name has no such suffix)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, bbox_inches="tight", format=fmt))
    plt.close(fig)
    return path
