"""Reads a CommonRoad XML file into plain data (:class:`.model.SourceScenario`).

The only module of wbjax that imports ``commonroad-io`` (the optional extra
``pip install "wbjax[commonroad]"``). Positions are those of the file: states of the shapes'
origins (the centre, for CommonRoad's shapes without an origin shift) and the ego's centre.
"""

from __future__ import annotations

import logging
import math
import warnings
from pathlib import Path

import numpy as np

from wbjax.scenario_import.model import (
    Body,
    Goal,
    Lanelet,
    MovingObstacle,
    Problem,
    ScenarioImportError,
    SourceScenario,
    StaticObstacle,
)

try:
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.geometry.obstacle_shapes.circle_obstacle_shape import CircleObstacleShape
    from commonroad.scenario.state import InitialState
except ImportError as exc:  # pragma: no cover - exercised through a blocked import in the tests
    raise ImportError(
        'reading CommonRoad files needs the optional extra: pip install "wbjax[commonroad]" '
        "(commonroad-io)"
    ) from exc

__all__ = ["read_commonroad"]


def _outline(geom) -> list[np.ndarray]:
    """Exterior rings of a shapely (multi)polygon, each (V, 2) without the closing vertex."""
    parts = getattr(geom, "geoms", [geom])
    out = []
    for g in parts:
        ring = np.asarray(g.exterior.coords, float)
        if len(ring) > 1 and np.allclose(ring[0], ring[-1]):
            ring = ring[:-1]
        out.append(ring)
    return out


def _body(shape) -> Body:
    """The shape in its body frame (its occupancy at the origin, orientation 0)."""
    if isinstance(shape, CircleObstacleShape):
        r = float(shape.radius)
        a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
        return Body("circle", np.stack([r * np.cos(a), r * np.sin(a)], 1), (0.0, 0.0, r))
    origin = InitialState(position=np.zeros(2), orientation=0.0, time_step=0)
    occ = shape.compute_occupancy_for_state(origin)
    rings = _outline(occ.shapely_object)
    kind = "rectangle" if type(shape).__name__ == "RectObstacleShape" else "polygon"
    if len(rings) > 1:  # a shape group: its convex hull covers it (for discs and sight)
        import shapely

        hull = shapely.MultiPoint(np.concatenate(rings)).convex_hull
        rings = _outline(hull)
        kind = "polygon"
    return Body(kind, rings[0])


def _goal_polygons(position) -> list[np.ndarray]:
    if position is None:
        return []
    subs = getattr(position, "occupancies", None)
    if subs is not None:
        return [p for o in subs for p in _goal_polygons(o)]
    if hasattr(position, "radius") and hasattr(position, "circle_center"):
        c = position.circle_center
        a = np.linspace(0, 2 * math.pi, 64, endpoint=False)
        r = float(position.radius)
        return [np.stack([c.x + r * np.cos(a), c.y + r * np.sin(a)], 1)]
    return _outline(position.shapely_object)


def _interval(value) -> tuple[float, float] | None:
    if value is None:
        return None
    if hasattr(value, "start") and hasattr(value, "end"):
        return float(value.start), float(value.end)
    return float(value), float(value)


def _states(ob):
    states = [ob.initial_state]
    pred = ob.prediction
    if pred is not None and hasattr(pred, "trajectory"):
        states += list(pred.trajectory.state_list)
    elif pred is not None:
        raise ScenarioImportError(
            f"dynamic obstacle {ob.obstacle_id} has a {type(pred).__name__}, not a trajectory; "
            "only trajectory predictions can be imported"
        )
    return states


def read_commonroad(path: str | Path) -> SourceScenario:
    """Reads the scenario, its first planning problem (lowest id) and its obstacles.

    Raises:
        ScenarioImportError: unreadable file, no planning problem, or an unsupported obstacle.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioImportError(f"{path}: no such file")
    logging.getLogger("commonroad").setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scenario, problems = CommonRoadFileReader(str(path)).open()
    except Exception as exc:  # lxml / commonroad-io raise many kinds; name the file and cause
        raise ScenarioImportError(
            f"{path}: not a readable CommonRoad scenario ({type(exc).__name__}: {exc})"
        ) from exc
    pp = problems.planning_problem_dict if problems is not None else {}
    if not pp:
        raise ScenarioImportError(
            f"{path}: no planning problem (the file has no <planningProblem>: the ego's start "
            "and goal are missing)"
        )
    pid = min(pp)
    problem = pp[pid]
    init = problem.initial_state
    polys, lanelets_goal, steps, orient = [], [], None, None
    goal_lanelets = problem.goal.lanelets_of_goal_position or {}
    for k, st in enumerate(problem.goal.state_list):
        polys += _goal_polygons(getattr(st, "position", None))
        lanelets_goal += list(goal_lanelets.get(k, []))
        ts = _interval(getattr(st, "time_step", None))
        if ts is not None:
            steps = (
                (int(ts[0]), int(ts[1]))
                if steps is None
                else (min(steps[0], int(ts[0])), max(steps[1], int(ts[1])))
            )
        if getattr(st, "orientation", None) is not None:
            orient = _interval(st.orientation)
    goal = Goal(tuple(polys), tuple(dict.fromkeys(lanelets_goal)), steps, orient)
    v0 = getattr(init, "velocity", 0.0)
    prob = Problem(
        id=int(pid),
        step=int(init.time_step),
        x=float(init.position[0]),
        y=float(init.position[1]),
        psi=float(init.orientation),
        v=float(v0 if not hasattr(v0, "start") else 0.5 * (v0.start + v0.end)),
        goal=goal,
    )
    lanelets = {
        int(ll.lanelet_id): Lanelet(
            id=int(ll.lanelet_id),
            center=np.asarray(ll.center_vertices, float),
            left=np.asarray(ll.left_vertices, float),
            right=np.asarray(ll.right_vertices, float),
            successors=tuple(int(s) for s in ll.successor),
            predecessors=tuple(int(s) for s in ll.predecessor),
        )
        for ll in scenario.lanelet_network.lanelets
    }
    moving = []
    for ob in sorted(scenario.dynamic_obstacles, key=lambda o: o.obstacle_id):
        sts = _states(ob)
        moving.append(
            MovingObstacle(
                id=int(ob.obstacle_id),
                type=str(ob.obstacle_type.value),
                body=_body(ob.obstacle_shape),
                steps=np.array([int(s.time_step) for s in sts]),
                xy=np.array([np.asarray(s.position, float) for s in sts]),
                psi=np.array([float(s.orientation) for s in sts]),
            )
        )
    statics = [
        StaticObstacle(
            id=int(ob.obstacle_id),
            type=str(ob.obstacle_type.value),
            body=_body(ob.obstacle_shape),
            xy=np.asarray(ob.initial_state.position, float),
            psi=float(getattr(ob.initial_state, "orientation", 0.0) or 0.0),
        )
        for ob in sorted(scenario.static_obstacles, key=lambda o: o.obstacle_id)
    ]
    return SourceScenario(
        name=str(scenario.scenario_id),
        path=str(path),
        dt=float(scenario.dt),
        lanelets=lanelets,
        obstacles=tuple(moving),
        statics=tuple(statics),
        problem=prob,
    )
