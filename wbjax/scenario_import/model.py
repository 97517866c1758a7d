"""Plain data of a scenario to import (what the CommonRoad reader produces) and of its result.

Everything here is numpy and plain Python: the conversion (:mod:`.convert`) and its tests run
without ``commonroad-io``; only :mod:`.commonroad` reads XML into these types.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "ScenarioImportError",
    "Body",
    "Lanelet",
    "MovingObstacle",
    "StaticObstacle",
    "Goal",
    "Problem",
    "SourceScenario",
    "ImportedObstacle",
    "ImportedScenario",
    "VRU_TYPES",
]

VRU_TYPES = ("pedestrian", "bicycle")
"""Obstacle types that ``--retime auto`` considers (pedestrians and cyclists)."""


class ScenarioImportError(ValueError):
    """A scenario that cannot be imported; the message names the file and what is missing."""


class Body(NamedTuple):
    """An obstacle's shape in its body frame (x forward along its orientation, y left), m.

    Attributes:
        kind: "rectangle", "circle" or "polygon" (CommonRoad's shape; groups become "polygon").
        outline: (V, 2) outline vertices (a circle: a 16-gon inscribed in it, for plots only).
        circle: (x, y, r) for a circle, else None (circles block sight as exact discs).
    """

    kind: str
    outline: np.ndarray
    circle: tuple[float, float, float] | None = None


class Lanelet(NamedTuple):
    """One lanelet: id, (n, 2) centre, left and right bounds, successor and predecessor ids."""

    id: int
    center: np.ndarray
    left: np.ndarray
    right: np.ndarray
    successors: tuple[int, ...]
    predecessors: tuple[int, ...]


class MovingObstacle(NamedTuple):
    """A dynamic obstacle's recorded states (CommonRoad: the shape's origin, usually its centre).

    Attributes:
        id: CommonRoad obstacle id.
        type: CommonRoad obstacle type in lower case ("pedestrian", "bicycle", "car", ...).
        body: its shape.
        steps: (n,) integer time steps of the states, increasing.
        xy: (n, 2) positions, m.
        psi: (n,) orientations, rad.
    """

    id: int
    type: str
    body: Body
    steps: np.ndarray
    xy: np.ndarray
    psi: np.ndarray


class StaticObstacle(NamedTuple):
    """A static obstacle: id, type, shape and its pose (xy (2,), psi)."""

    id: int
    type: str
    body: Body
    xy: np.ndarray
    psi: float


class Goal(NamedTuple):
    """The planning problem's goal region (any field may be empty/None).

    Attributes:
        polygons: world-frame polygons (V, 2) of the goal positions (circles as polygons).
        lanelets: goal lanelet ids given by the file.
        steps: (first, last) goal time steps, or None.
        orientation: (low, high) goal orientation interval in rad, or None.
    """

    polygons: tuple[np.ndarray, ...]
    lanelets: tuple[int, ...]
    steps: tuple[int, int] | None
    orientation: tuple[float, float] | None


class Problem(NamedTuple):
    """The ego's planning problem: id, initial step, start (x, y, psi, v) of the vehicle centre
    (CommonRoad's reference point), and the goal."""

    id: int
    step: int
    x: float
    y: float
    psi: float
    v: float
    goal: Goal


class SourceScenario(NamedTuple):
    """A scenario as read from a file (see :mod:`.commonroad`)."""

    name: str
    path: str
    dt: float
    lanelets: dict[int, Lanelet]
    obstacles: tuple[MovingObstacle, ...]
    statics: tuple[StaticObstacle, ...]
    problem: Problem


class ImportedObstacle(NamedTuple):
    """One disc of an imported obstacle, as written into the scenario file.

    Attributes:
        name: "<type>-<CommonRoad id>" plus "/<disc>" when the shape needs several discs.
        source_id: CommonRoad obstacle id.
        type: CommonRoad type (lower case).
        disc: index of this disc among the obstacle's discs.
        radius: disc radius, m.
        waypoints: (n, 3) [t (s), x, y], increasing t from 0, piecewise linear in time.
        visible: [[t0, t1], ...] visibility windows (line of sight and existence).
        shift_s: the time shift applied by ``--retime`` (0 otherwise), s.
    """

    name: str
    source_id: int
    type: str
    disc: int
    radius: float
    waypoints: np.ndarray
    visible: list[list[float]]
    shift_s: float = 0.0


class ImportedScenario(NamedTuple):
    """The converted scenario (the fields of the scenario file and what made them).

    Attributes:
        name: scenario name.
        dt: control period, s.
        steps: run length in control steps.
        sensing: sensing preset name.
        start: (x, y, psi, v) of the ego's reference point (the rear-axle midpoint).
        speed: reference speed, m/s.
        centerline: (n, 2) reference path, resampled, starting at the ego's projection on it.
        heading: (n,) its unwrapped heading, rad; ``curvature`` (n,), 1/m.
        route: lanelet ids of the route, in order (the goal lanelet and any run-out included).
        obstacles: the obstacles' discs.
        visibility: (steps + 1, N) per control step and obstacle (one column per CommonRoad
            obstacle, ``visibility_ids`` its ids): line of sight and existence.
        sensor: (steps + 1, 2) the nominal ego's sensor position that visibility was computed
            from (the vehicle centre of the ego driving the reference at ``speed``).
        notes: what the import decided (dropped records, capped horizon, retiming), one line each.
        source: the source file and its CommonRoad ids (for the file's header).
    """

    name: str
    dt: float
    steps: int
    sensing: str
    start: tuple[float, float, float, float]
    speed: float
    centerline: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    route: tuple[int, ...]
    obstacles: tuple[ImportedObstacle, ...]
    visibility: np.ndarray
    visibility_ids: tuple[int, ...]
    sensor: np.ndarray
    notes: tuple[str, ...]
    source: str
