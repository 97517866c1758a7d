"""From a read scenario (:class:`.model.SourceScenario`) to the project's scenario (numpy only).

The conversion, step by step (each choice is documented in ``docs/commonroad.md``):

1. **Ego start.** CommonRoad gives the vehicle centre; wbjax's bicycle state is the rear-axle
   midpoint (``wbjax.dynamics``). With the project's wheelbase L = 2.7 m and the axles taken
   symmetric about the centre, ``rear = centre - (L / 2) (cos psi, sin psi)``
   (``rear_axle_offset``). Speed: ``--ego-speed`` or the planning problem's.
2. **Route.** The start lanelet contains the ego's centre (the best-aligned one if several do);
   the goal lanelets are those the file names, else those whose centre line runs through the goal
   region (and within its orientation interval, if any). A shortest-path search over successor
   links (length-weighted) finds the goal lanelets reachable from the start; among them the one
   whose centre line runs longest inside the goal region wins (ties: the shorter route). The
   route's centre lines are merged, extended past the goal along the straightest successors when
   the run needs more road, cut at the ego's projection, and resampled every ``ds`` metres.
3. **Obstacles.** Every dynamic obstacle except the ego's own record (a dynamic obstacle that
   starts at the ego's pose, as OpenSCENARIO conversions write it), as discs
   (:func:`.geometry.disc_cover`) whose centres follow the recorded states (waypoints at the
   file's own time steps, relative to the planning problem's initial step).
4. **Retiming** (``retime``): the chosen obstacle's track is shifted in time so that it reaches
   the ego's reference path (the first moment its covering disc touches it, coming from the
   side) when the nominal ego (on the reference at constant speed) does; with
   ``time_to_collision`` both get there at that time and the ego's start moves along the route
   to ``v * time_to_collision`` before the crossing. A retimed track stays in the scene for the
   whole run: it waits at its first state before it starts and at its last after it ends.
5. **Visibility**: per control step, the line of sight from the nominal ego's sensor (the vehicle
   centre, ``sensor_offset`` ahead of the rear axle) to each obstacle's recorded position,
   blocked by the other obstacles' shapes and the static obstacles (:mod:`wbjax.occlusion`); an
   obstacle is also invisible outside its recorded time span. Written as visibility windows.
6. **Near the route** (``near_route`` R, off by default): an obstacle is kept when its one-disc
   cover (the circle, or the disc of half the bounding box's diagonal) comes within R m of the
   part of the reference path that the nominal ego drives over during the run (from its start
   to ``v * horizon`` along the route), at some control step at which the obstacle is present;
   the retimed obstacle is always kept. The others are left out of the file (a note lists them)
   but still occlude the kept ones: the visibility is computed with every obstacle first.
"""

from __future__ import annotations

import heapq
import math
from typing import NamedTuple

import numpy as np

from wbjax import occlusion
from wbjax.scenario_import import geometry as geo
from wbjax.scenario_import.model import (
    VRU_TYPES,
    ImportedObstacle,
    ImportedScenario,
    Lanelet,
    MovingObstacle,
    ScenarioImportError,
    SourceScenario,
)

__all__ = ["ImportOptions", "build", "ego_reference_point", "route_lanelets"]

WHEELBASE = 2.7
"""The project's wheelbase, m (``wbjax.rt.dynamics.DEFAULT_PARAMS.wheelbase``; a test keeps the
two equal; imported here as a number so that the importer loads without JAX)."""


class ImportOptions(NamedTuple):
    """What ``wbjax scenario import`` can choose (defaults: the file's own values).

    Attributes:
        ego_speed: start and reference speed, m/s (None: the planning problem's initial speed).
        retime: CommonRoad id of the obstacle to retime, "auto", or None.
        time_to_collision: when the retimed obstacle and the ego reach the crossing, s.
        horizon: run length, s (None: to the goal's last time step, capped by the road ahead).
        dt: control period of the scenario file, s.
        sensing: the file's sensing preset name.
        discs: "auto" (several discs along long shapes) or "one" (one disc per obstacle).
        rear_axle_offset: centre minus rear axle along the heading, m.
        sensor_offset: sensor position ahead of the rear axle, m (the vehicle centre).
        ds: spacing of the resampled reference path, m.
        preview_s: road the reference must have beyond the run (the MPC's look-ahead), s.
        route: lanelet ids to use as the route instead of the search (in order), or None.
        near_route: keep only the obstacles that come within this many metres of the ego's
            route during the run (``--near-route R``; module docstring, 6), or None: all.
    """

    ego_speed: float | None = None
    retime: str | None = None
    time_to_collision: float | None = None
    horizon: float | None = None
    dt: float = 0.05
    sensing: str = "scenario2"
    discs: str = "auto"
    rear_axle_offset: float = WHEELBASE / 2
    sensor_offset: float = WHEELBASE / 2
    ds: float = 1.0
    preview_s: float = 1.2
    route: tuple[int, ...] | None = None
    near_route: float | None = None


_ROAD_MARGIN = 2.0  # metres of road kept beyond the preview


def ego_reference_point(x: float, y: float, psi: float, offset: float) -> tuple[float, float]:
    """The rear-axle midpoint of a vehicle whose centre is (x, y) with heading psi."""
    return x - offset * math.cos(psi), y - offset * math.sin(psi)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _lanelet_polygon(ll: Lanelet) -> np.ndarray:
    return np.concatenate([ll.left, ll.right[::-1]])


def _points_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    return occlusion.points_inside(points, np.broadcast_to(poly, (len(points), *poly.shape)))


def _start_lanelets(src: SourceScenario) -> list[int]:
    pr = src.problem
    c = np.array([pr.x, pr.y])
    found = []
    for ll in src.lanelets.values():
        if _points_in_polygon(c[None], _lanelet_polygon(ll))[0]:
            s, _ = geo.project(ll.center, c)
            mis = abs(float(_wrap(geo.heading_at(ll.center, s) - pr.psi)))
            found.append((mis, ll.id))
    if not found:
        raise ScenarioImportError(
            f"{src.path}: the ego's start ({pr.x:.2f}, {pr.y:.2f}) lies on no lanelet, so no "
            "route can be found"
        )
    found.sort()
    return [i for mis, i in found if mis < math.pi / 2] or [found[0][1]]


def _inside_length(ll: Lanelet, src: SourceScenario) -> float:
    """Length of the lanelet's centre line inside the goal region (within its orientation)."""
    goal = src.problem.goal
    cum = geo.arc_length(ll.center)
    s = np.arange(0.0, cum[-1], 0.25) + 0.125
    if s.size == 0:
        return 0.0
    pts = geo.point_at(ll.center, s)
    inside = np.zeros(len(s), bool)
    for poly in goal.polygons:
        inside |= _points_in_polygon(pts, poly)
    if goal.orientation is not None:
        lo, hi = goal.orientation
        mid = 0.5 * (lo + hi)
        psi = geo.heading_at(ll.center, s)
        inside &= np.abs(_wrap(psi - mid)) <= 0.5 * (hi - lo) + 1e-9
    return float(inside.sum() * 0.25)


def _lanelet_length(ll: Lanelet) -> float:
    return float(geo.arc_length(ll.center)[-1])


def _shortest_paths(src: SourceScenario, start: int) -> dict[int, tuple[float, list[int]]]:
    """Dijkstra over successor links: lanelet -> (length of the lanelets after start, path)."""
    best: dict[int, tuple[float, list[int]]] = {start: (0.0, [start])}
    heap = [(0.0, start)]
    while heap:
        d, k = heapq.heappop(heap)
        if d > best[k][0]:
            continue
        for n in src.lanelets[k].successors:
            if n not in src.lanelets:
                continue
            nd = d + _lanelet_length(src.lanelets[n])
            if n not in best or nd < best[n][0]:
                best[n] = (nd, [*best[k][1], n])
                heapq.heappush(heap, (nd, n))
    return best


def route_lanelets(src: SourceScenario) -> list[int]:
    """The lanelet route from the start to the goal region (module docstring, step 2).

    Raises:
        ScenarioImportError: no start lanelet, a goal region on no lanelet, or no connection.
    """
    starts = _start_lanelets(src)
    goal = src.problem.goal
    if goal.lanelets:
        candidates = {i: 1.0 for i in goal.lanelets if i in src.lanelets}
        what = f"goal lanelets {sorted(goal.lanelets)}"
    elif goal.polygons:
        candidates = {i: _inside_length(ll, src) for i, ll in src.lanelets.items()}
        candidates = {i: v for i, v in candidates.items() if v > 0}
        what = "the goal region"
        if not candidates:
            raise ScenarioImportError(
                f"{src.path}: the goal region of planning problem {src.problem.id} overlaps no "
                "lanelet (in the goal's orientation), so no route can be found"
            )
    else:
        return starts[:1]  # no goal position: the route starts here and follows the road
    options = []
    for st in starts:
        paths = _shortest_paths(src, st)
        for g, inside in candidates.items():
            if g in paths:
                options.append((-inside, paths[g][0], paths[g][1]))
    if not options:
        raise ScenarioImportError(
            f"{src.path}: no route: the lanelet network does not connect the start lanelet "
            f"{starts[0]} to {what} (successor links only)"
        )
    options.sort(key=lambda o: (o[0], o[1]))
    return options[0][2]


def _extend(src: SourceScenario, route: list[int], need: float) -> list[int]:
    """Appends the straightest successors until the route is ``need`` metres long (or ends)."""
    route = list(route)
    total = sum(_lanelet_length(src.lanelets[i]) for i in route)
    while total < need:
        last = src.lanelets[route[-1]]
        nxt = [n for n in last.successors if n in src.lanelets and n not in route]
        if not nxt:
            break
        end_psi = geo.heading_at(last.center, _lanelet_length(last))

        def turn(n, end_psi=end_psi):
            c = src.lanelets[n].center
            return abs(float(_wrap(geo.heading_at(c, 0.0) - end_psi))) + abs(
                float(_wrap(geo.heading_at(c, _lanelet_length(src.lanelets[n])) - end_psi))
            )

        n = min(nxt, key=turn)
        route.append(n)
        total += _lanelet_length(src.lanelets[n])
    return route


def _check_route(src: SourceScenario, route: tuple[int, ...]) -> list[int]:
    for i in route:
        if i not in src.lanelets:
            raise ScenarioImportError(f"--route: {src.path} has no lanelet {i}")
    for a, b in zip(route, route[1:], strict=False):
        if b not in src.lanelets[a].successors:
            raise ScenarioImportError(f"--route: lanelet {b} is not a successor of lanelet {a}")
    return list(route)


def _is_ego_record(ob: MovingObstacle, src: SourceScenario) -> bool:
    pr = src.problem
    k = np.nonzero(ob.steps == pr.step)[0]
    if k.size == 0:
        return False
    close = np.linalg.norm(ob.xy[k[0]] - [pr.x, pr.y]) < 0.5
    return bool(close and abs(float(_wrap(ob.psi[k[0]] - pr.psi))) < 0.2)


def _interp_track(t: np.ndarray, times: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of (n, ...) values at times t, held at the ends."""
    flat = values.reshape(len(times), -1)
    out = np.stack([np.interp(t, times, flat[:, j]) for j in range(flat.shape[1])], axis=-1)
    return out.reshape(len(t), *values.shape[1:])


class _Crossing(NamedTuple):
    obstacle: MovingObstacle
    t_obstacle: float  # when it reaches the reference path (s, relative to the start)
    s: float  # arc length of the crossing on the merged route polyline


def _reach(ob: MovingObstacle, times: np.ndarray, path: np.ndarray, s0: float):
    """When and where the obstacle first reaches the route ahead of arc length s0.

    It reaches the path when its centre comes within its own radius (the one covering disc's,
    :func:`.geometry.disc_cover` with ``single``) of it: its disc touches the path. The track is
    linear between states and searched on a 1/50-step grid (2 ms at dt 0.1 s). Returns None if
    it never gets there, or if it is already there at its first state (nothing to retime).
    """
    cum = geo.arc_length(path)
    k0 = max(0, int(np.searchsorted(cum, s0, side="right")) - 1)
    ahead = np.concatenate([geo.point_at(path, [s0]), path[k0 + 1 :]])
    r = geo.disc_cover(ob.body.outline, ob.body.circle, single=True)[0].radius
    fine = np.linspace(times[0], times[-1], 50 * (len(times) - 1) + 1)
    pts = _interp_track(fine, times, ob.xy)
    near = geo.distance_to_polyline(ahead, pts) <= r
    if not near.any() or near[0]:
        return None
    k = int(np.argmax(near))
    s, _ = geo.project(ahead, pts[k])
    return _Crossing(ob, float(fine[k]), s0 + s)


def build(src: SourceScenario, opts: ImportOptions | None = None) -> ImportedScenario:
    """Converts a read scenario into the project's scenario (module docstring).

    Raises:
        ScenarioImportError: with a message naming the file and what is missing or wrong.
    """
    opts = ImportOptions() if opts is None else opts
    pr = src.problem
    notes: list[str] = []
    if opts.discs not in ("auto", "one"):
        raise ScenarioImportError(f"--discs must be 'auto' or 'one', got {opts.discs!r}")
    if opts.time_to_collision is not None and opts.retime is None:
        raise ScenarioImportError("--time-to-collision needs --retime (an obstacle id or auto)")
    if opts.time_to_collision is not None and not opts.time_to_collision > 0:
        raise ScenarioImportError(
            f"--time-to-collision must be > 0 s, got {opts.time_to_collision}"
        )
    if opts.horizon is not None and not opts.horizon > 0:
        raise ScenarioImportError(f"--horizon must be > 0 s, got {opts.horizon}")
    if opts.near_route is not None and not opts.near_route > 0:
        raise ScenarioImportError(f"--near-route must be > 0 m, got {opts.near_route}")
    v = float(pr.v if opts.ego_speed is None else opts.ego_speed)
    if not v > 0:
        raise ScenarioImportError(
            f"{src.path}: the ego's initial speed is {pr.v} m/s; give --ego-speed V > 0"
            if opts.ego_speed is None
            else f"--ego-speed must be > 0 m/s, got {opts.ego_speed}"
        )
    if not src.obstacles:
        raise ScenarioImportError(f"{src.path}: no dynamic obstacle (nothing for the ego to meet)")
    own = [ob for ob in src.obstacles if _is_ego_record(ob, src)]
    obstacles = [ob for ob in src.obstacles if ob not in own]
    for ob in own:
        notes.append(
            f"dropped dynamic obstacle {ob.id} ({ob.type}): it is the ego's own record (it starts "
            "at the planning problem's initial pose)"
        )
    if not obstacles:
        raise ScenarioImportError(
            f"{src.path}: no dynamic obstacle besides the ego's own record (obstacle {own[0].id})"
        )

    # --- route
    route = _check_route(src, opts.route) if opts.route else route_lanelets(src)
    if opts.horizon is not None:
        wanted = opts.horizon
    elif pr.goal.steps is not None:
        wanted = (pr.goal.steps[1] - pr.step) * src.dt
    else:
        wanted = (max(int(ob.steps[-1]) for ob in obstacles) - pr.step) * src.dt
    rear = np.array(ego_reference_point(pr.x, pr.y, pr.psi, opts.rear_axle_offset))
    first = src.lanelets[route[0]]
    s_first, _ = geo.project(first.center, rear)
    need = s_first + v * (wanted + opts.preview_s) + _ROAD_MARGIN
    if opts.time_to_collision is not None:
        need += v * opts.time_to_collision
    route = _extend(src, route, need)
    path = geo.merge_polylines([src.lanelets[i].center for i in route])
    s_start = s_first  # the first lanelet leads the merged polyline
    start = (float(rear[0]), float(rear[1]), float(pr.psi), v)

    # --- times of every obstacle relative to the planning problem's initial step
    times = {ob.id: (ob.steps - pr.step) * src.dt for ob in obstacles}
    shifts = {ob.id: 0.0 for ob in obstacles}
    if opts.retime is not None:
        shift, s_start, start = _retime(src, opts, obstacles, times, path, s_start, start, v, notes)
        shifts.update(shift)

    # --- horizon
    road = geo.arc_length(path)[-1] - s_start - _ROAD_MARGIN
    capacity = road / v - opts.preview_s
    if opts.horizon is not None:
        if opts.horizon > capacity + 1e-9:
            raise ScenarioImportError(
                f"--horizon {opts.horizon} s: the route ({' -> '.join(map(str, route))}) has "
                f"{road:.1f} m of road ahead of the ego, enough for {max(capacity, 0):.2f} s at "
                f"{v:g} m/s plus the {opts.preview_s:g} s look-ahead; lower --horizon or "
                "--ego-speed"
            )
        horizon = opts.horizon
    else:
        horizon = wanted
        if wanted > capacity:
            horizon = math.floor(capacity / opts.dt) * opts.dt
            notes.append(
                f"horizon capped at {horizon:.2f} s (the goal's last step is {wanted:.2f} s): "
                f"the route has {road:.1f} m of road ahead at {v:g} m/s"
            )
    steps = int(round(horizon / opts.dt))
    if steps < 1:
        raise ScenarioImportError(
            f"{src.path}: the route leaves no road for a run at {v:g} m/s "
            f"({road:.1f} m ahead of the ego)"
        )
    t_grid = np.arange(steps + 1) * opts.dt

    # --- reference path from the ego's start
    cum = geo.arc_length(path)
    k0 = int(np.searchsorted(cum, s_start, side="right"))
    ahead = np.concatenate([geo.point_at(path, [s_start]), path[k0:]])
    centerline = geo.resample(geo.merge_polylines([ahead]), opts.ds)

    # --- nominal ego and its sensor over the run
    s_ego = s_start + v * t_grid
    ego_xy = geo.point_at(path, s_ego)
    ego_psi = geo.heading_at(path, s_ego)
    sensor = ego_xy + opts.sensor_offset * np.stack([np.cos(ego_psi), np.sin(ego_psi)], 1)

    # --- obstacles on the grid (shifted times), their outlines, existence
    K = len(obstacles)
    centres = np.zeros((steps + 1, K, 2))
    exists = np.zeros((steps + 1, K), bool)
    outlines, out_owner, out_present, discs_b, disc_owner, disc_present = [], [], [], [], [], []
    for k, ob in enumerate(obstacles):
        tk = times[ob.id] + shifts[ob.id]
        psi = np.unwrap(ob.psi)
        centres[:, k] = _interp_track(t_grid, tk, ob.xy)
        psi_g = _interp_track(t_grid, tk, psi[:, None])[:, 0]
        if shifts[ob.id]:  # a retimed track stays in the scene, held at its ends
            exists[:, k] = True
        else:
            exists[:, k] = (t_grid >= tk[0] - 1e-9) & (t_grid <= tk[-1] + 1e-9)
        if ob.body.circle is not None:
            cx, cy, r = ob.body.circle
            off = geo.rotate(np.array([[cx, cy]]), psi_g)[:, 0]
            discs_b.append(np.concatenate([centres[:, k] + off, np.full((steps + 1, 1), r)], 1))
            disc_owner.append(k)
            disc_present.append(exists[:, k])
        else:
            outlines.append(centres[:, k, None, :] + geo.rotate(ob.body.outline, psi_g))
            out_owner.append(k)
            out_present.append(exists[:, k])
    for st in src.statics:
        if st.body.circle is not None:
            cx, cy, r = st.body.circle
            off = geo.rotate(np.array([[cx, cy]]), np.array(st.psi))[0]
            discs_b.append(np.tile([*(st.xy + off), r], (steps + 1, 1)))
            disc_owner.append(-1)
            disc_present.append(np.ones(steps + 1, bool))
        else:
            poly = st.xy + geo.rotate(st.body.outline, np.array(st.psi))
            outlines.append(np.broadcast_to(poly, (steps + 1, *poly.shape)))
            out_owner.append(-1)
            out_present.append(np.ones(steps + 1, bool))
    polys = _pad_polygons(outlines, steps + 1)
    vis = occlusion.visibility(
        sensor,
        centres,
        polygons=polys,
        polygon_owner=np.asarray(out_owner, int),
        polygon_present=np.stack(out_present, 1) if out_present else None,
        discs=np.stack(discs_b, 1) if discs_b else None,
        disc_owner=np.asarray(disc_owner, int),
        disc_present=np.stack(disc_present, 1) if disc_present else None,
    )
    vis &= exists

    # --- the scenario file's obstacles (one entry per disc)
    out: list[ImportedObstacle] = []
    t_end = steps * opts.dt
    far = []
    if opts.near_route is not None:
        driven = geo.point_at(path, np.linspace(s_start, s_start + v * t_end, steps + 1))
    for k, ob in enumerate(obstacles):
        tk = times[ob.id] + shifts[ob.id]
        if tk[-1] < 0 or tk[0] > t_end:
            notes.append(f"obstacle {ob.id} ({ob.type}) is not present during the run; left out")
            continue
        if opts.near_route is not None and not shifts[ob.id]:
            reach = geo.disc_cover(ob.body.outline, ob.body.circle, single=True)[0].radius
            gap = geo.distance_to_polyline(driven, centres[exists[:, k], k]) - reach
            if not np.any(gap <= opts.near_route):
                far.append(f"{ob.id} ({ob.type}, {gap.min():.1f} m)")
                continue
        cover = geo.disc_cover(ob.body.outline, ob.body.circle, single=opts.discs == "one")
        win = occlusion.windows(vis[:, k], opts.dt)
        for j, d in enumerate(cover):
            off = geo.rotate(np.array([[d.x, d.y]]), np.unwrap(ob.psi))[:, 0]
            wp = _waypoints(tk, ob.xy + off, t_end, hold=bool(shifts[ob.id]))
            name = f"{ob.type}-{ob.id}" + (f"/{j}" if len(cover) > 1 else "")
            out.append(ImportedObstacle(name, ob.id, ob.type, j, d.radius, wp, win, shifts[ob.id]))
    if far:
        notes.append(
            f"--near-route {opts.near_route:g} m: left out {len(far)} obstacles that stay farther "
            f"from the ego's route during the run (they still occlude the others): {', '.join(far)}"
        )
    if far and not out:
        raise ScenarioImportError(
            f"{src.path}: no dynamic obstacle comes within --near-route {opts.near_route:g} m "
            "of the ego's route during the run"
        )

    return ImportedScenario(
        name=src.name,
        dt=opts.dt,
        steps=steps,
        sensing=opts.sensing,
        start=start,
        speed=v,
        centerline=centerline,
        heading=geo.unwrapped_heading(centerline),
        curvature=geo.curvature(centerline),
        route=tuple(route),
        obstacles=tuple(out),
        visibility=vis,
        visibility_ids=tuple(ob.id for ob in obstacles),
        sensor=sensor,
        notes=tuple(notes),
        source=src.path,
    )


def _pad_polygons(outlines: list[np.ndarray], n: int) -> np.ndarray | None:
    """(n, M, V, 2) with each outline padded by repeating its last vertex to the largest V."""
    if not outlines:
        return None
    V = max(o.shape[-2] for o in outlines)
    padded = [
        np.concatenate([o, np.repeat(o[..., -1:, :], V - o.shape[-2], axis=-2)], axis=-2)
        for o in outlines
    ]
    return np.stack(padded, axis=1)


def _waypoints(t: np.ndarray, xy: np.ndarray, t_end: float, hold: bool) -> np.ndarray:
    """[t, x, y] rows of a track cut to the run: from t = 0 (interpolated if it started
    earlier) to the first state at or after the run's end; with ``hold`` (a retimed track) a row
    at 0 repeats its first state if it starts later, and one at the run's end its last state if
    it ends earlier."""
    keep = t >= 0
    rows = []
    if not keep[0] and keep.any():
        i = int(np.argmax(keep))
        a = -t[i - 1] / (t[i] - t[i - 1])
        rows.append([0.0, *(xy[i - 1] + a * (xy[i] - xy[i - 1]))])
    elif hold and t[0] > 0:
        rows.append([0.0, *xy[0]])
    last = int(np.searchsorted(t, t_end - 1e-9))
    for i in range(len(t)):
        if keep[i] and i <= last and (not rows or t[i] > rows[-1][0] + 1e-12):
            rows.append([float(t[i]), *xy[i]])
    if hold and rows[-1][0] < t_end:
        rows.append([float(t_end), *rows[-1][1:]])
    return np.asarray(rows, float)


def _retime(src, opts, obstacles, times, path, s_start, start, v, notes):
    """Shifts the chosen obstacle (module docstring, step 4): ``(shifts, s_start, start)``."""
    if opts.retime == "auto":
        found = []
        for ob in obstacles:
            if ob.type in VRU_TYPES:
                c = _reach(ob, times[ob.id], path, s_start)
                if c is not None:
                    found.append(c)
        if not found:
            vrus = [ob.id for ob in obstacles if ob.type in VRU_TYPES]
            raise ScenarioImportError(
                f"--retime auto: no pedestrian or cyclist in {src.path} reaches the ego's "
                f"reference path from the side (pedestrians and cyclists: {vrus or 'none'}); "
                "name an obstacle with --retime ID"
            )
        cx = min(found, key=lambda c: (c.s, c.t_obstacle))
    else:
        try:
            oid = int(opts.retime)
        except ValueError:
            raise ScenarioImportError(
                f"--retime must be an obstacle id or 'auto', got {opts.retime!r}"
            ) from None
        match = [ob for ob in obstacles if ob.id == oid]
        if not match:
            raise ScenarioImportError(
                f"--retime {oid}: {src.path} has no dynamic obstacle {oid} (ids: "
                f"{sorted(ob.id for ob in obstacles)})"
            )
        cx = _reach(match[0], times[oid], path, s_start)
        if cx is None:
            raise ScenarioImportError(
                f"--retime {oid}: obstacle {oid} never reaches the ego's reference path, or is "
                "on it from its first state (nothing to retime)"
            )
    ob = cx.obstacle
    if opts.time_to_collision is not None:
        arrive = float(opts.time_to_collision)
        new_start = cx.s - v * arrive
        if new_start < 0:
            raise ScenarioImportError(
                f"--time-to-collision {arrive:g} s: the ego would start {v * arrive:.1f} m before "
                f"the crossing, but the route begins {cx.s:.1f} m before it"
            )
        p = geo.point_at(path, new_start)
        psi = float(geo.heading_at(path, new_start))
        start = (float(p[0]), float(p[1]), psi, v)
        notes.append(
            f"--time-to-collision {arrive:g} s: the ego starts on the route {v * arrive:.1f} m "
            f"before the crossing with obstacle {ob.id} (moved {new_start - s_start:+.1f} m along "
            "the route)"
        )
        s_start = new_start
    else:
        arrive = (cx.s - s_start) / v
    shift = arrive - cx.t_obstacle
    notes.append(
        f"retimed obstacle {ob.id} ({ob.type}) by {shift:+.3f} s: it reaches the ego's "
        f"reference path at t = {arrive:.3f} s, when the nominal ego does"
    )
    return {ob.id: shift}, s_start, start
