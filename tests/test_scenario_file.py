"""Scenario files (wbjax.scenario_file) and curved roads (wbjax.road).

References: the paper's presets (``wbjax.scenarios.paper_scenario``: the shipped paper files must
give the same Scenario leaves, bit for bit, in both dtypes; the closed loop on them is compared in
tests/test_rollout.py, which holds the compiled rollout); closed forms for the road (a circle of
radius R drawn as a polyline: arc length R phi, heading phi, curvature 1/R, to the polyline's
chord error); hand-computed waypoint tracks; the CommonRoad importer's output (issue 16).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbjax import road as road_lib
from wbjax import scenario_build as sb
from wbjax import scenario_file as sf
from wbjax import scenarios

GOOD = """
name = "t"
steps = 40
sensing = "scenario2"
[ego]
start = [0.0, 0.0, 0.0, 8.0]
[road]
centerline = [[0.0, 0.0], [100.0, 0.0]]
speed = 8.0
[[obstacle]]
radius = 1.0
waypoints = [[0.0, 32.0, 18.0], [10.0, 32.0, -27.0]]
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------- the paper's files


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("k", scenarios.PAPER_SCENARIOS)
def test_paper_files_equal_the_presets_bit_for_bit(k, dtype):
    got, timing = sb.to_scenario(sf.shipped(f"paper{k}"), dtype=dtype)
    ref = scenarios.paper_scenario(k, dtype=dtype)
    assert timing == scenarios.Timing()
    assert jax.tree.structure(got) == jax.tree.structure(ref)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(np.signbit(a), np.signbit(b))


def test_every_shipped_file_loads_and_the_k_spec_has_the_part_b_shapes():
    for name in sf.SHIPPED:
        spec = sf.shipped(name)
        assert spec.name == name and spec.description
        k, t1 = spec.n_obstacles, spec.steps + 1
        track, vel = spec.tracks()
        assert track.shape == vel.shape == (t1, k, 2)
        assert spec.visibility().shape == (t1, k) and spec.radii().shape == (k,)
        assert np.all(np.isfinite(track))
    assert {sf.shipped(n).n_obstacles for n in sf.SHIPPED} == {1, 2, 3}
    curve = sf.shipped("ped-cyclist-curve")
    assert abs(np.median(curve.road.kappa[curve.road.s > 25]) - 1 / 60) < 1e-3
    stops = sf.shipped("ped-stops")
    seen = stops.visibility()[:, 0]
    assert not seen[: int(1.0 / stops.dt)].any() and seen[int(1.0 / stops.dt) :].all()
    _, vel = stops.tracks()
    assert np.all(vel[int(3.5 / stops.dt) :, 0] == 0.0)  # stopped in the lane
    assert stops.tracks()[0][-1, 0, 1] == 0.5


def test_k_obstacle_files_build_the_k_form_and_the_one_obstacle_form_refuses_them():
    """K > 1 or visibility windows: the K form, its arrays those of the spec (float64); asking
    for the one-obstacle form of such a file is a clear error naming the file."""
    for name in ("two-crossing", "ped-stops"):
        spec = sf.shipped(name)
        scen, timing = sb.to_scenario(spec, dtype=jnp.float64)
        tracks, vel = spec.tracks()
        np.testing.assert_array_equal(np.asarray(scen.obstacle), tracks)
        np.testing.assert_array_equal(np.asarray(scen.obstacle_velocity), vel)
        np.testing.assert_array_equal(np.asarray(scen.visible), spec.visibility())
        np.testing.assert_array_equal(np.asarray(scen.barrier.clearance), spec.clearances())
        np.testing.assert_array_equal(np.asarray(scen.contact), spec.clearances() - spec.safety)
        np.testing.assert_array_equal(np.asarray(scen.ids), np.arange(spec.n_obstacles))
        assert timing.n_steps == spec.steps
        with pytest.raises(sf.ScenarioFileError, match=rf"{name}.toml: \[\[obstacle\]\]"):
            sb.to_scenario(spec, multi=False)


# ----------------------------------------------------------------------------- tracks


def test_waypoints_are_linear_in_time_and_held_outside():
    ob = sf.ObstacleSpec("p", 0.5, np.array([[1.0, 0.0, 0.0], [3.0, 4.0, 2.0], [4.0, 4.0, 2.0]]))
    t = np.array([0.0, 1.0, 2.0, 3.0, 3.5, 4.0, 9.0])
    p, v = ob.position(t)
    np.testing.assert_array_equal(p, [[0, 0], [0, 0], [2, 1], [4, 2], [4, 2], [4, 2], [4, 2]])
    # velocity: segment i from t_i on (right-continuous), the last one closed, 0 outside
    np.testing.assert_array_equal(v, [[0, 0], [2, 1], [2, 1], [0, 0], [0, 0], [0, 0], [0, 0]])
    jp, jv = sb.obstacle_track(ob, jnp.asarray(t))
    np.testing.assert_allclose(np.asarray(jp), p, atol=0)
    np.testing.assert_allclose(np.asarray(jv), v, atol=0)
    one = sf.ObstacleSpec("s", 0.5, np.array([[2.0, 5.0, -1.0]]))  # a single waypoint: standing
    p, v = one.position(t)
    assert np.all(p == [5.0, -1.0]) and np.all(v == 0)
    w = sf.ObstacleSpec("w", 0.5, ob.waypoints, visible=((0.5, 1.0), (3.0, 3.5)))
    np.testing.assert_array_equal(w.seen(t), [False, True, False, True, True, False, False])
    assert not sf.ObstacleSpec("n", 0.5, ob.waypoints, visible=()).seen(t).any()


# ----------------------------------------------------------------------------- curved roads


def _arc(radius: float, phi_end: float, step: float) -> np.ndarray:
    phi = np.linspace(0.0, phi_end, int(np.ceil(radius * phi_end / step)) + 1)
    return np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi))], axis=1)


def test_circle_arc_gives_arc_length_unwrapped_heading_and_curvature():
    """A left circle of radius 20 m through 1.5 turns (heading past 2 pi: unwrapped), points
    every 1 m. Polyline arc length = chord sum (exact), within R phi (1 - O(step^2 / R^2));
    heading = phi(s) and curvature = 1/R to the chord error (step^2 / (24 R^2) relative)."""
    R, phi_end = 20.0, 3 * math.pi
    road = road_lib.make_road(_arc(R, phi_end, 1.0))
    assert abs(road.length - R * phi_end) < 1e-3 * R * phi_end
    s = np.linspace(2.0, road.length - 2.0, 400)
    phi_true = s / road.length * phi_end
    np.testing.assert_allclose(road_lib.heading_at(road, s), phi_true, atol=2e-3)
    np.testing.assert_allclose(road_lib.curvature_at(road, s), 1 / R, rtol=2e-3)
    x, y = road_lib.point_at(road, s)
    np.testing.assert_allclose(np.hypot(x, y - R), R, atol=1.0**2 / (8 * R) + 1e-9)  # chord sag
    assert road_lib.heading_at(road, road.length - 1.0) > 2 * math.pi  # no wrap to (-pi, pi]
    half = road_lib.make_road(_arc(R, 2.0, 1.0))  # projection: a point 1 m outside the arc
    s0, dist = road_lib.project(half, [(R + 1) * math.sin(1.0), R - (R + 1) * math.cos(1.0)])
    assert abs(s0 - R * 1.0) < 1e-2 and abs(dist - 1.0) < 1e-2


def test_straight_axis_road_is_exact_and_right_turns_are_negative():
    road = road_lib.make_road([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]])
    s = np.arange(0.0, 100.0, 0.1, dtype=np.float32)
    x, y = road_lib.point_at(road, s, np.float32)
    assert np.array_equal(x, s) and np.all(y == 0)  # the arithmetic is exact on an axis
    assert np.all(road_lib.heading_at(road, s, np.float32) == 0)
    right = road_lib.make_road(_arc(30.0, 1.0, 1.0) * np.array([1.0, -1.0]))
    assert np.all(right.kappa[5:-5] < 0)


def test_a_curved_k1_file_builds_a_reference_along_the_road(tmp_path):
    pts = _arc(60.0, 1.2, 2.0)
    text = GOOD.replace("[[0.0, 0.0], [100.0, 0.0]]", str(pts.tolist()))
    spec = sf.load(_write(tmp_path, text))
    scen, timing = sb.to_scenario(spec, dtype=jnp.float64)
    ref = scen.reference
    t = (np.arange(len(ref.x)) + 1) * 0.1
    x, y = road_lib.point_at(spec.road, 8.0 * t)
    np.testing.assert_allclose(ref.x, x, atol=1e-12)
    np.testing.assert_allclose(ref.y, y, atol=1e-12)
    np.testing.assert_allclose(ref.psi, 8.0 * t / 60.0, atol=5e-3)  # heading phi = s / R
    assert np.all(ref.v == 8.0) and timing.n_steps == 40


# ----------------------------------------------------------------------------- validation


BAD = [
    ("extra = 1\n" + GOOD, r"top level: unknown key\(s\) \['extra'\]"),
    (GOOD.replace("radius = 1.0", "radius = 1.0\nspeed = 3"), r"\[\[obstacle\]\] #1: unknown"),
    (GOOD.replace("[ego]\n", "[ego]\nheading = 0\n"), r"\[ego\]: unknown key\(s\) \['heading'\]"),
    (GOOD.replace('steps = 40', 'steps = "40"'), r"steps: expected an integer, got '40'"),
    (GOOD.replace("steps = 40", "steps = 40.0"), r"steps: expected an integer"),
    (GOOD.replace("speed = 8.0", 'speed = "fast"'), r"\[road\] speed: expected a number"),
    (GOOD.replace("radius = 1.0", "radius = true"), r"#1: radius: expected a number"),
    (GOOD.replace("[10.0, 32.0, -27.0]", "[-1.0, 32.0, -27.0]"),
     r"#1: waypoints: times must increase strictly: row 2 has t = -1.0 after t = 0.0"),
    (GOOD.replace("[10.0, 32.0, -27.0]", "[0.0, 32.0, -27.0]"), r"#1: waypoints: times must"),
    (GOOD.replace("[[0.0, 0.0], [100.0, 0.0]]", "[]"), r"\[road\] centerline: needs at least 2"),
    (GOOD.replace("[[0.0, 0.0], [100.0, 0.0]]", "[[0.0, 0.0]]"), r"centerline: needs at least 2"),
    (GOOD.replace("[100.0, 0.0]]", "[20.0, 0.0]]"),
     r"\[road\] centerline: too short for the run: the reference needs 24.0 m .* has 20.0 m"),
    (GOOD.replace("[100.0, 0.0]]", "[0.0, 0.0]]"), r"centerline: .*coincide"),
    (GOOD.replace("[100.0, 0.0]]", "[100.0]]"), r"centerline: entry 2 must be \[x, y\] points"),
    (GOOD.replace('"scenario2"', '"scenario9"'), r"sensing: unknown preset 'scenario9'"),
    (GOOD.replace("[ego]\nstart = [0.0, 0.0, 0.0, 8.0]\n", ""), r"\[ego\]: missing"),
    (GOOD.replace("start = [0.0, 0.0, 0.0, 8.0]", "start = [0.0, 0.0, 8.0]"),
     r"\[ego\] start: entry 1 must be \[x, y, heading, speed\]"),
    (GOOD.split("[[obstacle]]")[0], r"\[\[obstacle\]\]: missing"),
    (GOOD.replace("waypoints = [[0.0, 32.0, 18.0], [10.0, 32.0, -27.0]]\n", ""),
     r"#1: waypoints: missing"),
    (GOOD + "visible = [[3.0, 1.0]]\n", r"#1: visible: window 1 \[3.0, 1.0\]: t_on must be"),
    (GOOD.replace("steps = 40", "steps = 40\ndt = 0.03"), r"dt: the MPC step 0.1 s must be"),
    (GOOD.replace('sensing = "scenario2"', "[sensing]\nsigma_gps = -1"),
     r"\[sensing\] sigma_gps: must be > 0"),
    (GOOD.replace('sensing = "scenario2"', "[sensing]\nsigma = 1"), r"\[sensing\]: unknown"),
    (GOOD + "[[obstacle]]\nname = 'obstacle1'\nradius = 1.0\nwaypoints = [[0.0, 1.0, 1.0]]\n",
     r"\[\[obstacle\]\] name: names must be unique"),
    ("name = 't'\nsteps = [", r"not valid TOML"),
]  # fmt: skip


@pytest.mark.parametrize("text, message", BAD)
def test_bad_files_raise_a_clear_error_naming_the_file_and_the_key(tmp_path, text, message):
    path = _write(tmp_path, text, "bad.toml")
    with pytest.raises(sf.ScenarioFileError, match=message) as info:
        sf.load(path)
    assert str(info.value).startswith(f"{path}: ")


def test_good_file_and_unreadable_path(tmp_path):
    spec = sf.load(_write(tmp_path, GOOD))
    assert spec.n_obstacles == 1 and spec.dt == 0.05 and spec.detect_range == math.inf
    np.testing.assert_array_equal(spec.clearances(), [5.8])
    with pytest.raises(sf.ScenarioFileError, match=r"absent.toml: cannot read the file"):
        sf.load(tmp_path / "absent.toml")
    table = GOOD.replace('sensing = "scenario2"', "[sensing]\npreset = 'scenario3'\nsigma_v2x = 2")
    suite = sb.suite_of(sf.load(_write(tmp_path, table, "t.toml")))
    ref = scenarios.paper_scenario(3).suite
    np.testing.assert_array_equal(suite.obstacle.std[2], [2.0, 2.0])
    np.testing.assert_array_equal(suite.obstacle.bias, ref.obstacle.bias)
    np.testing.assert_array_equal(suite.gps.std, ref.gps.std)


def test_commonroad_imports_load(tmp_path):
    """Issue 16's importer writes this format: its files load and validate."""
    from wbjax.scenario_import import import_commonroad, to_toml

    for xml in sorted((Path(__file__).parent / "data" / "commonroad").glob("*.xml")):
        text = to_toml(import_commonroad(xml), "test")
        spec = sf.parse(tomllib.loads(text), xml.name)
        assert spec.n_obstacles >= 1 and spec.tracks()[0].shape[1] == spec.n_obstacles


def test_cli_check_exit_status_and_messages(tmp_path, capsys):
    from wbjax.cli import main

    good = sf.shipped_path("group-of-three")
    assert main(["scenario", "check", str(good)]) == 0
    out = capsys.readouterr().out
    assert "ok, 3 obstacle(s)" in out and "ped-b" in out
    bad = _write(tmp_path, GOOD.replace("[10.0, 32.0, -27.0]", "[0.0, 1.0, 2.0]"), "bad.toml")
    assert main(["scenario", "check", str(bad), str(good)]) == 2
    captured = capsys.readouterr()
    assert f"{bad}: [[obstacle]] #1: waypoints: times must increase strictly" in captured.err
    assert "ok, 3 obstacle(s)" in captured.out  # the good file is still checked


def test_cli_check_plot_dir(tmp_path, capsys):
    """``--plot-dir``: one PNG per file that validates (named after the scenario), none for a
    bad one; a --plot-dir that is a file is a flag error (status 2)."""
    from wbjax.cli import main

    good = sf.shipped_path("ped-cyclist-curve")
    bad = _write(tmp_path, GOOD.replace("[10.0, 32.0, -27.0]", "[0.0, 1.0, 2.0]"), "bad.toml")
    figs = tmp_path / "figs"
    assert main(["scenario", "check", str(good), str(bad), "--plot-dir", str(figs)]) == 2
    assert [p.name for p in figs.iterdir()] == ["ped-cyclist-curve.png"]
    assert (figs / "ped-cyclist-curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["scenario", "check", str(good), "--plot-dir", str(good)])
    assert exc.value.code == 2 and "--plot-dir" in capsys.readouterr().err


def test_loader_constants_match_the_library_and_loading_needs_no_jax():
    import subprocess
    import sys

    from wbjax.dynamics import DEFAULT_PARAMS
    from wbjax.mpc import DEFAULT_CONFIG
    from wbjax.rt.cbf import BarrierParams

    assert (sf.MPC_DT, sf.MPC_HORIZON) == (DEFAULT_CONFIG.dt, DEFAULT_CONFIG.horizon)
    assert sf.EGO_RADIUS + 1.0 + sf.SAFETY_DISTANCE == BarrierParams().clearance
    assert DEFAULT_PARAMS.wheelbase == 2.7
    code = (
        "import sys, wbjax.scenario_file as sf;"
        "[sf.describe(sf.shipped(n)) for n in sf.SHIPPED];"
        "assert 'jax' not in sys.modules, 'jax imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
