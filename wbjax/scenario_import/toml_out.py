"""Writes an :class:`.model.ImportedScenario` as a scenario file (the format of issue 15,
``docs/scenarios.md``): top-level ``name``, ``description``, ``dt``, ``steps``, ``sensing``;
``[ego] start``; ``[road] centerline, speed``; one ``[[obstacle]]`` per disc with ``name``
(``<type>-<CommonRoad id>[/<disc>]``), ``radius``, ``waypoints``, ``visible``. The format has no
type key: the type is in the name and in a comment above each obstacle. The header comments say
where the file came from and what the import decided."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from wbjax.scenario_import.model import ImportedScenario

__all__ = ["to_toml", "write_toml"]


def _num(x: float) -> str:
    """A TOML float that reads back to the same float64 (repr is the shortest round trip)."""
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"cannot write {x} into a scenario file")
    return repr(x)


def _str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _rows(a: np.ndarray, indent: str = "    ") -> str:
    if len(a) == 0:
        return "[]"
    body = ",\n".join(indent + "[" + ", ".join(_num(v) for v in row) + "]" for row in a)
    return "[\n" + body + ",\n]"


def _description(sc: ImportedScenario) -> str:
    kinds: dict[str, int] = {}
    for i in sorted({ob.source_id for ob in sc.obstacles}):
        t = next(ob.type for ob in sc.obstacles if ob.source_id == i)
        kinds[t] = kinds.get(t, 0) + 1
    users = ", ".join(f"{n} {t}" for t, n in kinds.items())
    return (
        f"CommonRoad scenario {sc.name} ({Path(sc.source).name}), imported by wbjax scenario "
        f"import: route along lanelets {' -> '.join(map(str, sc.route))}; {users} "
        f"({len(sc.obstacles)} discs)"
    )


def to_toml(sc: ImportedScenario, command: str = "") -> str:
    """The scenario file's text."""
    lines = [
        f"# Imported from the CommonRoad scenario {sc.name} ({sc.source})",
        "# by `wbjax scenario import`" + (f": {command}" if command else ""),
        f"# route: lanelets {' -> '.join(map(str, sc.route))}",
        "# ego start: the rear-axle midpoint (CommonRoad's vehicle centre moved back by half the"
        " wheelbase)",
    ]
    lines += [f"# note: {n}" for n in sc.notes]
    lines += [
        f"name = {_str(sc.name)}",
        f"description = {_str(_description(sc))}",
        f"dt = {_num(sc.dt)}",
        f"steps = {int(sc.steps)}",
        f"sensing = {_str(sc.sensing)}",
        "",
        "[ego]",
        "start = [" + ", ".join(_num(v) for v in sc.start) + "]",
        "",
        "[road]",
        f"centerline = {_rows(sc.centerline)}",
        f"speed = {_num(sc.speed)}",
    ]
    never = [[round((sc.steps + 1) * sc.dt, 9), round((sc.steps + 2) * sc.dt, 9)]]
    for ob in sc.obstacles:
        if not ob.visible:
            lines += ["", "# never visible during the run: one window after its end (the format"
                      " needs at least one)"]  # fmt: skip
        lines += [
            "",
            f"# {ob.type}, CommonRoad obstacle {ob.source_id}, disc {ob.disc + 1} of "
            f"{sum(o.source_id == ob.source_id for o in sc.obstacles)}"
            + (f", retimed by {ob.shift_s:+.6f} s" if ob.shift_s else ""),
            "[[obstacle]]",
            f"name = {_str(ob.name)}",
            f"radius = {_num(ob.radius)}",
            f"waypoints = {_rows(ob.waypoints)}",
            "visible = ["
            + ", ".join(f"[{_num(a)}, {_num(b)}]" for a, b in (ob.visible or never))
            + "]",
        ]
    return "\n".join(lines) + "\n"


def write_toml(sc: ImportedScenario, path: str | Path, command: str = "") -> Path:
    """Writes the file atomically (a temporary file renamed into place)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(to_toml(sc, command))
    tmp.replace(path)
    return path
