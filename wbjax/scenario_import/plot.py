"""Figures over a CommonRoad file's lanelets (matplotlib, Agg).

:func:`import_figure`: an imported scenario: the road, the route's reference path, the ego's
start, and each obstacle's track, solid where the ego's sensor sees it and dotted where it is
hidden. :func:`runs_figure`: closed-loop runs of a study on an imported file (the
``trajectories_NAME.npz`` that ``wbjax reproduce --scenario-file`` writes), one panel per method.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wbjax.outputs import atomic_write
from wbjax.scenario_import.model import ImportedScenario, SourceScenario

__all__ = ["import_figure", "runs_figure", "draw_lanelets"]

_COLOURS = {"pedestrian": "tab:red", "bicycle": "tab:orange", "motorcycle": "tab:purple"}


def draw_lanelets(ax, src: SourceScenario, route=()) -> None:
    """The file's lanelets on ``ax``: light grey, the ``route``'s darker."""
    from matplotlib.patches import Polygon

    for ll in src.lanelets.values():
        poly = np.concatenate([ll.left, ll.right[::-1]])
        ax.add_patch(Polygon(poly, closed=True, fc="0.92", ec="0.75", lw=0.5))
    for i in route:
        ll = src.lanelets[i]
        poly = np.concatenate([ll.left, ll.right[::-1]])
        ax.add_patch(Polygon(poly, closed=True, fc="0.82", ec="0.6", lw=0.5))


def _save(fig, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".").lower() or "png"  # (the temporary name has no such suffix)
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=120, bbox_inches="tight", format=fmt))
    plt.close(fig)
    return path


def _kind(name: str) -> str:
    """The road user's type of a scenario-file obstacle name ``<type>-<id>[/<disc>]``."""
    return name.split("-")[0]


def runs_figure(src: SourceScenario, runs: str | Path, path: str | Path, title: str = "") -> Path:
    """Recorded closed-loop runs over the file's lanelets, one panel per method (three a row):
    the reference
    (dashed), each obstacle's true track (one line per road user: the mean of its discs;
    pedestrians red, cyclists orange, motor vehicles blue; a dot at its start, a cross at its
    end), and the AV's paths (rear axle; green where the run kept clear of every obstacle, red
    where it made contact).

    Args:
        src: the CommonRoad file as read (``wbjax.scenario_import.read``).
        runs: a ``trajectories_NAME.npz`` of ``wbjax reproduce`` (``wbjax.study``).
        path: the figure to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = np.load(runs)
    methods = [str(m) for m in data["methods"]]
    names = [str(n) for n in data["obstacle_names"]]
    track, ref = data["obstacle"], data["reference"]
    users: dict[str, list[int]] = {}
    for j, n in enumerate(names):
        users.setdefault(n.split("/")[0], []).append(j)
    states = [data[f"state_{m}"] for m in methods]
    xy = np.concatenate([s[..., :2].reshape(-1, 2) for s in states] + [ref])
    lo, hi = xy.min(axis=0) - 15.0, xy.max(axis=0) + 15.0
    cols = min(3, len(methods))
    rows = -(-len(methods) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.0 * cols, 6.0 * rows), squeeze=False)
    for ax in axes.flat[len(methods) :]:
        ax.set_axis_off()
    for ax, m, st in zip(axes.flat, methods, states, strict=False):
        draw_lanelets(ax, src)
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=0.8, label="reference path")
        for user, idx in users.items():
            p = track[:, idx].mean(axis=1)
            colour = _COLOURS.get(_kind(user), "tab:blue")
            ax.plot(p[:, 0], p[:, 1], "-", color=colour, lw=1.2, alpha=0.8)
            ax.plot(*p[0], "o", color=colour, ms=3)
            ax.plot(*p[-1], "x", color=colour, ms=4)
            ax.annotate(user, p[0], fontsize=6, color=colour)
        ok = data[f"success_{m}"]
        for r in range(st.shape[0]):
            ax.plot(st[r, :, 0], st[r, :, 1], color="tab:green" if ok[r] else "tab:red",
                    lw=1.0, alpha=0.7)  # fmt: skip
        ax.plot([], [], color="tab:green", label="AV, no contact")
        ax.plot([], [], color="tab:red", label="AV, contact")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{title or src.name}: {m} ({int(ok.sum())}/{len(ok)} runs without contact)",
                     fontsize=9)  # fmt: skip
        ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def import_figure(src: SourceScenario, sc: ImportedScenario, path: str | Path) -> Path:
    """Draws the scenario and writes it to ``path`` (PNG or any format matplotlib knows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8))
    draw_lanelets(ax, src, sc.route)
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
    return _save(fig, path)
