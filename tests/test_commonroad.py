"""CommonRoad import: the shipped files against commonroad-io's own reading of them, the route
against the lanelets, occlusion against shapely, retiming, errors and the missing extra."""

import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import shapely
from commonroad.common.file_reader import CommonRoadFileReader

from wbjax import occlusion
from wbjax.rt.dynamics import DEFAULT_PARAMS
from wbjax.scenario_import import (
    ImportOptions,
    MissingExtraError,
    ScenarioImportError,
    build,
    import_commonroad,
    read,
    to_toml,
)
from wbjax.scenario_import import convert as build_mod
from wbjax.scenario_import import geometry as geo
from wbjax.scenario_import.model import (
    Body,
    Goal,
    Lanelet,
    MovingObstacle,
    Problem,
    SourceScenario,
    StaticObstacle,
)

DATA = Path(__file__).parent / "data" / "commonroad"
PED = DATA / "OSC_PedestrianCollision-1_1_T-1.xml"
BIKE = DATA / "DEU_Flensburg-10_1_T-1.xml"


def _open(path):
    return CommonRoadFileReader(str(path)).open()


@pytest.fixture(scope="module")
def files():
    """Each shipped file: (commonroad scenario, planning problem, imported, imported one-disc)."""
    out = {}
    for path in (PED, BIKE):
        scenario, problems = _open(path)
        problem = problems.planning_problem_dict[min(problems.planning_problem_dict)]
        src = read(path)
        out[path.name] = (
            scenario,
            problem,
            build(src, ImportOptions()),
            build(src, ImportOptions(discs="one")),
        )
    return out


def _track(ob, t):
    """The waypoint track of an imported disc at times t (piecewise linear)."""
    wp = ob.waypoints
    return np.stack([np.interp(t, wp[:, 0], wp[:, 1]), np.interp(t, wp[:, 0], wp[:, 2])], 1)


def test_wheelbase_matches_the_bicycle_model():
    assert build_mod.WHEELBASE == DEFAULT_PARAMS.wheelbase


@pytest.mark.parametrize("name", [PED.name, BIKE.name])
def test_obstacle_tracks_match_the_xml_states(files, name):
    scenario, problem, sc, one = files[name]
    t_end = sc.steps * sc.dt
    t0 = problem.initial_state.time_step
    checked = 0
    for cr in scenario.dynamic_obstacles:
        discs = [ob for ob in sc.obstacles if ob.source_id == cr.obstacle_id]
        single = [ob for ob in one.obstacles if ob.source_id == cr.obstacle_id]
        if not discs:
            continue  # the ego's own record (checked below)
        assert len(single) == 1
        states = [cr.initial_state, *cr.prediction.trajectory.state_list]
        steps = np.array([s.time_step for s in states])
        tt = (steps - t0) * scenario.dt
        keep = (tt >= 0) & (tt <= t_end + 1e-9)
        pos = np.array([s.position for s in states])[keep]
        psi = np.array([s.orientation for s in states])[keep]
        # one disc: centred on the recorded position at the file's own time steps
        np.testing.assert_allclose(_track(single[0], tt[keep]), pos, rtol=0, atol=1e-6)
        # several discs: each on the body axis at its offset, together centred on the position
        mean = np.mean([_track(ob, tt[keep]) for ob in discs], axis=0)
        np.testing.assert_allclose(mean, pos, rtol=0, atol=1e-6)
        for ob in discs:
            rel = _track(ob, tt[keep]) - pos
            along = rel[:, 0] * np.cos(psi) + rel[:, 1] * np.sin(psi)
            across = -rel[:, 0] * np.sin(psi) + rel[:, 1] * np.cos(psi)
            np.testing.assert_allclose(across, 0.0, atol=1e-6)
            np.testing.assert_allclose(along, along[0], atol=1e-6)
        checked += 1
    assert checked == len({ob.source_id for ob in sc.obstacles})
    assert checked >= 1


@pytest.mark.parametrize("name", [PED.name, BIKE.name])
def test_ego_start_is_the_rear_axle_of_the_commonroad_centre(files, name):
    _, problem, sc, _ = files[name]
    s = problem.initial_state
    half = DEFAULT_PARAMS.wheelbase / 2
    x, y, psi, v = sc.start
    assert x == pytest.approx(s.position[0] - half * math.cos(s.orientation), abs=1e-12)
    assert y == pytest.approx(s.position[1] - half * math.sin(s.orientation), abs=1e-12)
    assert psi == s.orientation and v == s.velocity == sc.speed
    # the sensor (the vehicle centre of the nominal ego, which drives the reference path) starts
    # at CommonRoad's position moved onto the lane centre (the egos start 0.06 m and 0.15 m off it)
    _, off = geo.project(sc.centerline, sc.start[:2])
    assert off < 0.2
    assert np.linalg.norm(sc.sensor[0] - s.position) < 0.2


def test_the_ego_record_of_the_openscenario_file_is_dropped(files):
    scenario, _, sc, _ = files[PED.name]
    assert {ob.source_id for ob in sc.obstacles} == {35}
    assert any("34" in n and "ego" in n for n in sc.notes)
    assert sc.obstacles[0].type == "pedestrian" and sc.obstacles[0].radius == pytest.approx(0.3)


def _lanelet_centres(scenario, ids):
    ln = scenario.lanelet_network
    return [np.asarray(ln.find_lanelet_by_id(i).center_vertices) for i in ids]


def _dist_to_lines(points, lines):
    return np.min([geo.distance_to_polyline(c, points) for c in lines], axis=0)


@pytest.mark.parametrize("name", [PED.name, BIKE.name])
def test_reference_path_follows_the_lanelet_centre_lines(files, name):
    scenario, _, sc, _ = files[name]
    lines = _lanelet_centres(scenario, sc.route)
    c = sc.centerline
    # every point of the reference path (its vertices and 0.1 m steps between them) lies within
    # 0.5 m of the route's lanelet centre lines ...
    fine = geo.point_at(c, np.arange(0, geo.arc_length(c)[-1], 0.1))
    assert _dist_to_lines(fine, lines).max() <= 0.5
    # ... and the path covers the run at the reference speed plus the look-ahead
    assert geo.arc_length(c)[-1] >= sc.speed * (sc.steps * sc.dt + 1.0)
    # it is resampled every metre, and its heading is continuous (unwrapped)
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    assert seg.max() <= 1.0 + 1e-9
    assert np.abs(np.diff(sc.heading)).max() < 0.5
    # each successive lanelet of the route is a successor of the one before
    ln = scenario.lanelet_network
    for a, b in zip(sc.route, sc.route[1:], strict=False):
        assert b in ln.find_lanelet_by_id(a).successor


def test_the_route_is_the_one_the_recorded_ego_drove(files):
    # the OpenSCENARIO file also records the ego (obstacle 34): its whole track lies on the route
    scenario, _, sc, _ = files[PED.name]
    ego = scenario.obstacle_by_id(34)
    track = np.array([s.position for s in ego.prediction.trajectory.state_list])
    assert sc.route == (5, 7, 19)
    lines = _lanelet_centres(scenario, sc.route)
    assert _dist_to_lines(track, lines).max() < 0.5


def test_flensburg_route_turns_and_the_horizon_is_capped(files):
    _, _, sc, _ = files[BIKE.name]
    assert sc.route[:2] == (203, 1397)  # the file's goal lanelet
    turn = abs(sc.heading[-1] - sc.heading[0])
    assert turn > math.radians(120)  # a curved route, unwrapped through the turn
    assert any("horizon capped" in n for n in sc.notes)


# ----------------------------------------------------------------------------- occlusion


def _shapely_visible(sensor, target, blockers):
    line = shapely.LineString([sensor, target])
    for b in blockers:
        if line.intersects(b) and not line.touches(b):
            return False
    return True


def test_occlusion_on_the_bicycle_file_matches_shapely(files):
    """At the XML's own steps, the line of sight from the imported sensor path to each obstacle,
    blocked by the other obstacles' occupancies as commonroad-io computes them (shapely)."""
    scenario, problem, sc, _ = files[BIKE.name]
    t0 = problem.initial_state.time_step
    ratio = round(scenario.dt / sc.dt)
    ids = list(sc.visibility_ids)
    obs = [scenario.obstacle_by_id(i) for i in ids]
    n_hidden = 0
    for j in range(sc.steps // ratio + 1):
        k = j * ratio
        step = t0 + j
        occ = {}
        for ob in obs:
            o = ob.occupancy_at_time(step)
            if o is None:
                continue
            shp = o.shape if hasattr(o, "shape") else o
            occ[ob.obstacle_id] = shp.shapely_object
        for col, ob in enumerate(obs):
            state = ob.state_at_time(step)
            if state is None:
                assert not sc.visibility[k, col]
                continue
            others = [g for i, g in occ.items() if i != ob.obstacle_id]
            expected = _shapely_visible(sc.sensor[k], state.position, others)
            assert bool(sc.visibility[k, col]) == expected, (ob.obstacle_id, step)
            n_hidden += not expected
    assert n_hidden > 50  # dense traffic hides many road users somewhere in the run
    # the crossing bicycle 312 is hidden behind traffic for part of the run and seen for part
    col = ids.index(312)
    assert sc.visibility[:, col].any() and not sc.visibility[:, col].all()


def _straight(length=200.0, width=3.5):
    x = np.linspace(0, length, 21)
    z = np.zeros_like(x)
    return Lanelet(
        1,
        np.stack([x, z], 1),
        np.stack([x, z + width / 2], 1),
        np.stack([x, z - width / 2], 1),
        (),
        (),
    )


def _rect(length, width):
    return np.array(
        [
            [-length / 2, -width / 2],
            [length / 2, -width / 2],
            [length / 2, width / 2],
            [-length / 2, width / 2],
        ]
    )


def _occlusion_case(parked_dynamic: bool):
    """Ego (centre at x = 10.35) east at 8 m/s; a car (4.5 m x 1.8 m) parked at (40, 3); a
    pedestrian in front of it at x = 43, 4.5 m left of the lane centre, walking into the lane at
    1 m/s: hidden behind the car from the start until the sight line clears the car's corner."""
    dt = 0.1
    steps = np.arange(61)
    ped = MovingObstacle(
        id=2,
        type="pedestrian",
        body=Body("circle", _rect(0.6, 0.6), (0.0, 0.0, 0.3)),
        steps=steps,
        xy=np.stack([np.full(61, 43.0), 4.5 - 1.0 * steps * dt], 1),
        psi=np.full(61, -math.pi / 2),
    )
    car_body = Body("rectangle", _rect(4.5, 1.8))
    moving = [ped]
    statics = []
    if parked_dynamic:
        moving.append(
            MovingObstacle(3, "car", car_body, steps, np.tile([40.0, 3.0], (61, 1)), np.zeros(61))
        )
    else:
        statics.append(StaticObstacle(3, "parkedVehicle", car_body, np.array([40.0, 3.0]), 0.0))
    goal = Goal((), (1,), (0, 60), None)
    src = SourceScenario(
        "constructed-occlusion",
        "<constructed>",
        dt,
        {1: _straight()},
        tuple(moving),
        tuple(statics),
        Problem(1, 0, 10.35, 0.0, 0.0, 8.0, goal),
    )
    return src


@pytest.mark.parametrize("parked_dynamic", [False, True])
def test_pedestrian_behind_a_parked_car_is_seen_when_the_line_of_sight_clears(parked_dynamic):
    src = _occlusion_case(parked_dynamic)
    sc = build(src, ImportOptions(horizon=5.0))
    col = sc.visibility_ids.index(2)
    vis = sc.visibility[:, col]
    t = np.arange(sc.steps + 1) * sc.dt
    # independent reference: shapely, the sensor on the lane centre at the vehicle centre
    sensor = np.stack([10.35 + 8.0 * t, 0 * t], 1)
    np.testing.assert_allclose(sc.sensor, sensor, atol=1e-9)
    car = shapely.Polygon(_rect(4.5, 1.8) + [40.0, 3.0])
    ped = np.stack([np.full_like(t, 43.0), 4.5 - 1.0 * t], 1)
    expected = np.array([_shapely_visible(s, p, [car]) for s, p in zip(sensor, ped, strict=True)])
    # closed form of the moment the sight line clears the car's corner (42.25, 2.1): the corner
    # lies on the segment sensor -> pedestrian when (43 - xs)(2.1) = (42.25 - xs) y_p
    f = lambda tt: (43 - (10.35 + 8 * tt)) * 2.1 - (42.25 - (10.35 + 8 * tt)) * (4.5 - tt)  # noqa: E731
    from scipy.optimize import brentq

    t_clear = brentq(f, 0.0, 3.5)
    k_clear = int(np.floor(t_clear / sc.dt)) + 1
    assert 5 < k_clear < sc.steps
    np.testing.assert_array_equal(vis, expected)
    np.testing.assert_array_equal(vis, t > t_clear)  # hidden up to the step, seen from it on
    assert not vis[k_clear - 1] and vis[k_clear]
    # the written windows select exactly these steps
    ob = next(o for o in sc.obstacles if o.source_id == 2)
    np.testing.assert_array_equal(occlusion.mask_from_windows(ob.visible, sc.steps, sc.dt), vis)
    if parked_dynamic:  # the car does not hide behind its own outline
        car_vis = sc.visibility[:, sc.visibility_ids.index(3)]
        assert car_vis[: k_clear + 1].all()


def test_visibility_windows_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(50):
        m = rng.random(40) < 0.6
        w = occlusion.windows(m, 0.05)
        np.testing.assert_array_equal(occlusion.mask_from_windows(w, 39, 0.05), m)
        # the bounds sit between steps, so strict comparisons give the same steps
        t = np.arange(40) * 0.05
        strict = np.zeros(40, bool)
        for a, b in w:
            strict |= (t > a) & (t < b) | ((a == 0) & (t == 0))
        np.testing.assert_array_equal(strict, m)
    assert occlusion.windows([False, True, True, False, True], 0.1) == [[0.05, 0.25], [0.35, 0.45]]


def test_segment_blocking_by_hand():
    sq = _rect(2.0, 2.0)  # [-1, 1]^2
    b = occlusion.segment_blocked_by_polygon
    assert b([-3, 0], [3, 0], sq)  # straight through
    assert not b([-3, 2], [3, 2], sq)  # passes above
    assert not b([-3, 1], [3, 1], sq)  # grazes the top edge
    assert not b([-2, 0], [0, 2], sq)  # touches the corner (-1, 1)
    assert b([-3, 0], [0, 0], sq)  # ends inside
    assert b([-0.5, 0], [0.5, 0], sq)  # wholly inside
    d = occlusion.segment_blocked_by_disc
    assert d([-3, 0.5], [3, 0.5], [0, 0], 1.0)
    assert not d([-3, 1.0], [3, 1.0], [0, 0], 1.0)  # tangent
    assert not d([2, 0], [5, 0], [0, 0], 1.0)  # the disc is behind the start


# ----------------------------------------------------------------------------- discs


@pytest.mark.parametrize(
    "length,width,n,radius",
    [
        (5.0, 1.8, 3, math.hypot(5 / 6, 0.9)),
        (2.0, 0.516369588542702, 2, math.hypot(0.5, 0.516369588542702 / 2)),
        (11.817843347861656, 2.6408725646980122, 5, math.hypot(11.817843347861656 / 10, 1.3204)),
        (1.0, 1.0, 1, math.hypot(0.5, 0.5)),
    ],
)
def test_disc_cover_counts_and_covers(length, width, n, radius):
    discs = geo.disc_cover(_rect(length, width), None)
    assert len(discs) == n
    assert discs[0].radius == pytest.approx(radius, abs=1e-4)
    assert discs[0].radius - width / 2 <= 0.5 + 1e-12
    # every point of the rectangle lies in some disc
    g = np.stack(
        np.meshgrid(
            np.linspace(-length / 2, length / 2, 81), np.linspace(-width / 2, width / 2, 21)
        ),
        -1,
    ).reshape(-1, 2)
    c = np.array([[d.x, d.y] for d in discs])
    assert np.all(
        np.min(np.linalg.norm(g[:, None] - c[None], axis=-1) - discs[0].radius, 1) <= 1e-9
    )
    one = geo.disc_cover(_rect(length, width), None, single=True)
    assert len(one) == 1 and one[0].radius == pytest.approx(math.hypot(length, width) / 2)
    assert geo.disc_cover(None, (0.0, 0.0, 0.3)) == [geo.Disc(0.0, 0.0, 0.3)]


# ----------------------------------------------------------------------------- retiming


def _nominal_ego(sc, t):
    """The nominal ego's rear axle at time t: on the reference path at the reference speed."""
    return geo.point_at(sc.centerline, sc.speed * t)


@pytest.mark.parametrize("ttc", [None, 4.0])
def test_retime_auto_puts_the_pedestrian_on_a_collision_course(ttc):
    src = read(PED)
    sc = build(src, ImportOptions(retime="auto", time_to_collision=ttc))
    (ped,) = sc.obstacles
    note = next(n for n in sc.notes if n.startswith("retimed obstacle 35"))
    arrive = float(re.search(r"at t = ([0-9.]+) s", note).group(1))
    if ttc is not None:
        assert arrive == pytest.approx(ttc)
    p = _track(ped, np.array([arrive]))[0]
    # at that moment the pedestrian's disc touches the reference path where the ego is
    d_path = geo.distance_to_polyline(sc.centerline, p[None])[0]
    assert d_path == pytest.approx(ped.radius, abs=0.02)
    assert np.linalg.norm(p - _nominal_ego(sc, arrive)) < ped.radius + 0.1
    # the shift moved the whole track: the XML's states at their shifted times
    scenario, _ = _open(PED)
    states = scenario.obstacle_by_id(35).prediction.trajectory.state_list
    tt = np.array([s.time_step for s in states]) * scenario.dt + ped.shift_s
    inside = (tt >= 0) & (tt <= sc.steps * sc.dt)
    pos = np.array([s.position for s in states])[inside]
    np.testing.assert_allclose(_track(ped, tt[inside]), pos, atol=1e-6)


def test_retime_the_flensburg_bicycle():
    sc = build(read(BIKE), ImportOptions(retime="auto", discs="one"))
    bike = next(o for o in sc.obstacles if o.source_id == 312)
    assert bike.shift_s != 0
    assert all(o.shift_s == 0 for o in sc.obstacles if o.source_id != 312)


@pytest.mark.parametrize(
    "opts,match",
    [
        (ImportOptions(retime="999"), r"no dynamic obstacle 999 \(ids: \[35\]\)"),
        (ImportOptions(retime="x"), "--retime must be an obstacle id or 'auto'"),
        (ImportOptions(time_to_collision=4.0), "--time-to-collision needs --retime"),
        (ImportOptions(retime="35", time_to_collision=60.0), "--time-to-collision 60 s"),
        (ImportOptions(horizon=60.0), "--horizon 60.0 s: the route"),
        (ImportOptions(ego_speed=-1.0), "--ego-speed must be > 0"),
        (ImportOptions(discs="three"), "--discs"),
    ],
)
def test_bad_options_are_clear_errors(opts, match):
    with pytest.raises(ScenarioImportError, match=match):
        build(read(PED), opts)


def test_retime_a_cyclist_who_never_reaches_the_path_is_an_error():
    with pytest.raises(ScenarioImportError, match="--retime 311: obstacle 311 never reaches"):
        build(read(BIKE), ImportOptions(retime="311", discs="one"))


# ----------------------------------------------------------------------------- malformed files


def _edit(tmp_path, source, pattern, repl="", name="edited.xml"):
    text = source.read_text()
    new, n = re.subn(pattern, repl, text, flags=re.S)
    assert n >= 1
    out = tmp_path / name
    out.write_text(new)
    return out


def test_no_planning_problem(tmp_path):
    f = _edit(tmp_path, PED, r"<planningProblem .*?</planningProblem>")
    with pytest.raises(ScenarioImportError, match="no planning problem"):
        import_commonroad(f)


def test_no_dynamic_obstacle(tmp_path):
    f = _edit(tmp_path, PED, r"<dynamicObstacle .*?</dynamicObstacle>\s*")
    with pytest.raises(ScenarioImportError, match="no dynamic obstacle"):
        import_commonroad(f)


def test_only_the_ego_record(tmp_path):
    f = _edit(tmp_path, PED, r'<dynamicObstacle id="35">.*?</dynamicObstacle>\s*')
    with pytest.raises(ScenarioImportError, match="besides the ego's own record"):
        import_commonroad(f)


def test_no_route_between_start_and_goal(tmp_path):
    # cut lanelet 5 (the start) from its successors: the goal region is no longer reachable
    f = _edit(tmp_path, PED, r'<successor ref="[678]"/>\s*')
    with pytest.raises(ScenarioImportError, match="no route: the lanelet network does not connect"):
        import_commonroad(f)


def test_unreadable_and_missing_files(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad><lanelet")
    with pytest.raises(ScenarioImportError, match="not a readable CommonRoad scenario"):
        import_commonroad(bad)
    with pytest.raises(ScenarioImportError, match="no such file"):
        import_commonroad(tmp_path / "absent.xml")


# ----------------------------------------------------------------------------- file and extra


def test_the_scenario_file_reads_back_exactly(files):
    _, _, sc, _ = files[BIKE.name]
    doc = tomllib.loads(to_toml(sc, "wbjax scenario import x.xml --out y.toml"))
    assert doc["name"] == sc.name and doc["dt"] == sc.dt and doc["steps"] == sc.steps
    assert (
        doc["sensing"] == "scenario2" and "route along lanelets 203 -> 1397" in doc["description"]
    )
    assert set(doc) == {"name", "description", "dt", "steps", "sensing", "ego", "road", "obstacle"}
    assert doc["ego"]["start"] == list(sc.start)
    np.testing.assert_array_equal(np.array(doc["road"]["centerline"]), sc.centerline)
    assert doc["road"]["speed"] == sc.speed
    assert len(doc["obstacle"]) == len(sc.obstacles)
    n_never = 0
    for got, ob in zip(doc["obstacle"], sc.obstacles, strict=True):
        assert got["radius"] == ob.radius and got["name"] == ob.name
        assert set(got) == {"name", "radius", "waypoints", "visible"}  # issue 15's keys
        np.testing.assert_array_equal(np.array(got["waypoints"]), ob.waypoints)
        if ob.visible:
            assert got["visible"] == ob.visible
        else:  # never visible: a window after the run (issue 15's format needs one)
            assert not occlusion.mask_from_windows(got["visible"], sc.steps, sc.dt).any()
            n_never += 1
        assert np.all(np.diff(ob.waypoints[:, 0]) > 0) and ob.waypoints[0, 0] >= 0
    assert n_never > 0  # car 36 is hidden for the whole run


def test_commonroad_is_imported_only_by_the_reader():
    root = Path(__file__).parents[1] / "wbjax"
    users = [
        p.relative_to(root).as_posix()
        for p in root.rglob("*.py")
        if re.search(r"^\s*(from|import)\s+commonroad\b", p.read_text(), re.M)
    ]
    assert users == ["scenario_import/commonroad.py"]
    code = (
        "import sys, wbjax.cli, wbjax.scenario_import;"
        "assert not any(m.split('.')[0] == 'commonroad' for m in sys.modules), 'imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_missing_extra_says_how_to_install(monkeypatch):
    for name in [m for m in sys.modules if m.split(".")[0] == "commonroad"] + ["commonroad"]:
        monkeypatch.setitem(sys.modules, name, None)  # as if commonroad-io were absent
    monkeypatch.delitem(sys.modules, "wbjax.scenario_import.commonroad", raising=False)
    with pytest.raises(MissingExtraError, match=r'pip install "wbjax\[commonroad\]"'):
        read(PED)


# ----------------------------------------------------------------------------- command line


def test_cli_import_writes_a_scenario_file(tmp_path, capsys):
    from wbjax.cli import main

    out = tmp_path / "sub" / "ped.toml"
    fig = tmp_path / "ped.png"
    rc = main(["scenario", "import", str(PED), "--retime", "auto", "--time-to-collision", "4",
               "--out", str(out), "--plot", str(fig)])  # fmt: skip
    assert rc == 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 10_000
    doc = tomllib.loads(out.read_text())
    assert doc["steps"] == 184 and len(doc["obstacle"]) == 1
    assert "--retime auto --time-to-collision 4 --plot" in out.read_text().splitlines()[1]
    printed = capsys.readouterr().out
    assert "route: lanelets 5 -> 7 -> 19" in printed and "retimed obstacle 35" in printed
    # a retimed pedestrian stays in the scene: visible over the whole run (no other road user)
    assert doc["obstacle"][0]["visible"] == [[0.0, (184 + 0.5) * 0.05]]


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--time-to-collision", "4"], "--time-to-collision needs --retime"),
        (["--horizon", "60"], "--horizon 60.0 s"),
        (["--retime", "7"], "no dynamic obstacle 7"),
    ],
)
def test_cli_errors_exit_2_with_the_reason(tmp_path, capsys, argv, message):
    from wbjax.cli import main

    out = tmp_path / "x.toml"
    assert main(["scenario", "import", str(PED), *argv, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_cli_bad_file_and_bad_flags(tmp_path, capsys):
    from wbjax.cli import main

    f = _edit(tmp_path, PED, r"<planningProblem .*?</planningProblem>")
    assert main(["scenario", "import", str(f), "--out", str(tmp_path / "x.toml")]) == 2
    assert "no planning problem" in capsys.readouterr().err
    for bad in (["--retime", "ped"], ["--ego-speed", "0"], ["--horizon", "inf"]):
        with pytest.raises(SystemExit) as e:
            main(["scenario", "import", str(PED), *bad, "--out", str(tmp_path / "x.toml")])
        assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["scenario", "import", str(PED)])  # --out is required
    assert e.value.code == 2


def test_cli_without_the_extra_says_how_to_install(tmp_path, capsys, monkeypatch):
    from wbjax.cli import main

    for name in [m for m in sys.modules if m.split(".")[0] == "commonroad"] + ["commonroad"]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.delitem(sys.modules, "wbjax.scenario_import.commonroad", raising=False)
    assert main(["scenario", "import", str(PED), "--out", str(tmp_path / "x.toml")]) == 2
    assert 'pip install "wbjax[commonroad]"' in capsys.readouterr().err
