"""Issue 16 part B: the criticality columns of the study (TTC minimum and PET, per run and per
obstacle), the shipped CommonRoad files through ``wbjax reproduce --scenario-file`` end to end,
the importer's ``--near-route`` and the runs figure over the lanelets (``wbjax scenario plot``).

Compilations: the closed loop with the path (``RolloutConfig.path``) once per imported file (the
pedestrian file: one obstacle, 5 s; Flensburg within 2 m of the route: K discs, 1.5 s) and the
Flensburg loop without the path once; 2 runs per cell, shared through module-scoped fixtures.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from wbjax import criticality, metrics, rollout, study
from wbjax.cli import main
from wbjax.rt import criticality as rt_crit

DATA = Path(__file__).parent / "data" / "commonroad"
PED = DATA / "OSC_PedestrianCollision-1_1_T-1.xml"
BIKE = DATA / "DEU_Flensburg-10_1_T-1.xml"
METHODS = ("none", "CBF", "WB-CVaR-CBF")
RUN = jax.jit(criticality.run_criticality)
TOL = {"rtol": 1e-4, "atol": 1e-4}


# --- the measures on constructed runs, by hand ------------------------------------------------


def _straight(t, x0, v):
    """A path (T, 4) along +x at speed v(t) (array), x(t) given: psi = 0."""
    return np.stack([x0, np.zeros_like(t), np.zeros_like(t), v], axis=1)


def test_pet_and_ttc_of_a_crossing_by_hand():
    """Ego at 10 m/s along y = 0 through (0, 0) at t = 4 s, disc 2.3 m; a pedestrian at 1.5 m/s
    along x = 0 through (0, 0) at t = 5 s, disc 0.5 m: the ego covers the conflict point during
    4 +- 0.23 s, the pedestrian from 5 - 1/3 s, so PET = 4.6667 - 4.23 = 0.43667 s. Their relative
    line passes 15 / |(-10, 1.5)| = 1.48 m < 2.8 m: contact, TTC minimum 0. A far static obstacle:
    no crossing (NaN), never on a collision course (inf)."""
    dt = 0.1
    t = np.arange(101) * dt
    path = _straight(t, -40 + 10 * t, np.full_like(t, 10.0))
    ped = np.stack([np.zeros_like(t), -7.5 + 1.5 * t], axis=1)
    far = np.broadcast_to([100.0, 100.0], (len(t), 2))
    pos = np.stack([ped, far], axis=1)
    vel = np.stack([np.broadcast_to([0.0, 1.5], ped.shape), np.zeros_like(far)], axis=1)
    got = jax.device_get(RUN(dt, path, pos, vel, 2.3, [0.5, 0.5]))
    assert got.pet[0] == pytest.approx((5 - 0.5 / 1.5) - (4 + 0.23), abs=1e-9)
    assert np.isnan(got.pet[1])
    assert got.ttc_min[0] == 0.0
    assert got.ttc_min[1] == np.inf


def test_ttc_of_an_ego_that_stops_by_hand():
    """The same ego stops dead at x = -20 m after t = 2 s; the pedestrian passes 1/3 s later than
    above. While the ego moves the relative motion is one straight line (a collision course:
    r_0 = (40, -8), w = (-10, 1.5), miss distance 20 / |w| = 1.98 m < 2.8 m), so
    TTC(t) = tau_0 - t with tau_0 the first root of |r_0 + w tau| = 2.8 m: the minimum is
    tau_0 - 2 at the last moving sample; then the pedestrian passes 20 m ahead (inf). The paths
    never cross: PET NaN."""
    dt = 0.1
    t = np.arange(101) * dt
    moving = t <= 2 + 1e-9
    path = _straight(t, -40 + 10 * np.minimum(t, 2.0), np.where(moving, 10.0, 0.0))
    ped = np.stack([np.zeros_like(t), -8 + 1.5 * t], axis=1)[:, None, :]
    vel = np.broadcast_to([0.0, 1.5], ped.shape)
    a, b, c = 10**2 + 1.5**2, 40 * -10 + -8 * 1.5, 40**2 + 8**2 - 2.8**2
    tau0 = (-b - math.sqrt(b * b - a * c)) / a  # the first root, written out
    got = jax.device_get(RUN(dt, path, ped, vel, 2.3, [0.5]))
    assert got.ttc_min[0] == pytest.approx(tau0 - 2.0, abs=1e-9)
    assert np.isnan(got.pet[0])


def test_batch_criticality_equals_run_criticality():
    """Grouped runs (3 paths in groups of 2: a remainder) give each run's own figures (to the
    last bits: a batched and a single evaluation may round differently, 1e-12 relative)."""
    rng = np.random.default_rng(3)
    t = np.arange(31) * 0.1
    paths = np.stack([_straight(t, -15 + (8 + k) * t, np.full_like(t, 8.0 + k)) for k in range(3)])
    paths[:, :, 1] += rng.normal(0, 0.05, (3, len(t)))
    pos = np.stack([np.stack([np.zeros_like(t), -4 + 1.5 * t], 1), np.full((len(t), 2), 30.0)], 1)
    vel = np.stack([np.broadcast_to([0.0, 1.5], (len(t), 2)), np.zeros((len(t), 2))], 1)
    radii = jnp.asarray([0.5, 1.0])
    got = jax.device_get(criticality.batch_criticality(0.1, paths, pos, vel, 2.3, radii,
                                                       batch_size=2))  # fmt: skip
    for r in range(3):
        one = jax.device_get(RUN(0.1, paths[r], pos, vel, 2.3, radii))
        np.testing.assert_allclose(got.ttc_min[r], one.ttc_min, rtol=1e-12)
        np.testing.assert_allclose(got.pet[r], one.pet, rtol=1e-12)
    assert np.isfinite(got.pet[:, 0]).all() and np.isnan(got.pet[:, 1]).all()


# --- the shipped files through the study -------------------------------------------------------


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """The two shipped files imported as the README does, on short horizons (and Flensburg with
    ``--near-route 2``): ``{name: (toml path, ImportedScenario, read source)}``."""
    si = pytest.importorskip("wbjax.scenario_import")
    pytest.importorskip("commonroad")
    d = tmp_path_factory.mktemp("imported")
    out = {}
    for key, xml, opts in (
        ("ped", PED, si.ImportOptions(retime="auto", time_to_collision=4.0, horizon=5.0)),
        ("bike", BIKE, si.ImportOptions(horizon=1.5, near_route=2.0)),
    ):
        src = si.read(xml)
        sc = si.build(src, opts)
        out[key] = (si.write_toml(sc, d / f"{key}.toml"), sc, src)
    return out


@pytest.fixture(scope="module")
def ran(imported, tmp_path_factory):
    """``study.reproduce`` on both files: 2 runs per cell, 2 trajectories (from the kept paths)."""
    out = tmp_path_factory.mktemp("study")
    spec = study.StudySpec(
        runs=2, scenarios=(), methods=METHODS, chunk_size=2, trajectories=2,
        scenario_files=tuple(str(p) for p, _, _ in imported.values()),
    )  # fmt: skip
    summary = study.reproduce(spec, out, log=lambda _: None)
    cells = {c.label: c for c in study.study_scenarios(spec)}
    return spec, out, summary, pd.read_parquet(out / "runs.parquet"), cells


def _paths(spec, cell, name):
    """The cell's paths again, from the same compiled batch (the study's chunk shape)."""
    batch = rollout.batch_simulator(cell.config._replace(path=True))
    keys = rollout.run_keys(spec.seed, spec.runs)
    _, paths = batch(cell.scenario, rollout.method(name), keys, rollout.DEFAULT_CONTROLLER_PARAMS)
    return np.asarray(paths, float)


def test_imported_files_run_end_to_end(ran, imported):
    spec, out, summary, runs, cells = ran
    ped, bike = (imported[k][1] for k in ("ped", "bike"))
    assert set(runs["scenario"]) == {ped.name, bike.name}
    assert len(runs) == 2 * len(METHODS) * 2
    k = len(bike.obstacles)
    for j in range(k):  # per obstacle, like the other per-obstacle columns (K form only)
        assert {f"ttc_min_s_{j}", f"pet_s_{j}", f"min_distance_{j}"} <= set(runs.columns)
    assert "ttc_min_s_0" not in runs[runs["scenario"] == ped.name].dropna(axis=1).columns
    assert set(metrics.CRITICALITY_COLUMNS) <= set(summary.columns)
    # the MPC alone runs into the retimed pedestrian: contact, TTC 0; the filters keep clear
    p = runs[runs["scenario"] == ped.name].set_index("method")
    assert (p.loc["none", "ttc_min_s"] == 0).all() and not p.loc["none", "success"].any()
    assert p.loc["WB-CVaR-CBF", "success"].all() and (p.loc["WB-CVaR-CBF", "ttc_min_s"] > 0).all()
    # K form: success (no contact with any disc) is exactly "TTC minimum above 0"
    b = runs[runs["scenario"] == bike.name]
    np.testing.assert_array_equal(b["success"].to_numpy(), b["ttc_min_s"].to_numpy() > 0)
    per = b[[f"ttc_min_s_{j}" for j in range(k)]].to_numpy()
    np.testing.assert_array_equal(b["ttc_min_s"].to_numpy(), per.min(axis=1))
    gaps = b[[f"pet_s_{j}" for j in range(k)]].to_numpy()
    np.testing.assert_array_equal(b["pet_s"].to_numpy(), np.fmin.reduce(gaps, axis=1))
    for name in (ped.name, bike.name):
        assert (out / f"trajectories_{name}.png").stat().st_size > 0
        assert (out / "cells" / f"{name}_WB-CVaR-CBF.parquet").exists()


def test_criticality_columns_match_the_numpy_twin(ran):
    """The columns against ``wbjax.rt.criticality`` (float64) on the same runs' paths. The
    columns are float32 sums of float32 paths: a long TTC is a near-grazing course, whose root
    cancels (``b^2 - |w|^2 c``), 1.6e-5 relative seen at 80 s; hence 1e-4 s + 1e-4 relative (the
    float64 twins agree to 1e-9 in ``tests/test_criticality.py`` and by hand above)."""
    spec, _, _, runs, cells = ran
    for label, cell in cells.items():
        track = np.asarray(cell.scenario.obstacle, float)
        vel = np.asarray(cell.scenario.obstacle_velocity, float)
        if track.ndim == 2:
            track, vel = track[:, None], vel[:, None]
        r_e, r_o = cell.radii[0], np.asarray(cell.radii[1])
        t = np.arange(track.shape[0]) * cell.config.timing.dt
        for name in METHODS:
            paths = _paths(spec, cell, name)
            rows = runs[(runs["scenario"] == label) & (runs["method"] == name)]
            for r, path in enumerate(paths):
                ve = path[:, 3:4] * np.stack([np.cos(path[:, 2]), np.sin(path[:, 2])], 1)
                ttc = rt_crit.ttc_min(path[:, :2], ve, track, vel, r_e + r_o)
                gap = np.array(
                    [rt_crit.pet(t, path[:, :2], track[:, j], r_e, r_o[j]).pet
                     for j in range(track.shape[1])]
                )  # fmt: skip
                np.testing.assert_allclose(rows["ttc_min_s"].iloc[r], ttc.min(), **TOL)
                want = np.fmin.reduce(gap)
                np.testing.assert_allclose(rows["pet_s"].iloc[r], want, **TOL)
                if track.shape[1] > 1:
                    got = rows[[f"ttc_min_s_{j}" for j in range(len(r_o))]].iloc[r].to_numpy()
                    np.testing.assert_allclose(got.astype(float), ttc, **TOL)
                    got = rows[[f"pet_s_{j}" for j in range(len(r_o))]].iloc[r].to_numpy()
                    np.testing.assert_allclose(got.astype(float), gap, **TOL)


@pytest.mark.slow
def test_the_path_changes_no_other_column(ran, imported):
    """Flensburg (K form) without the criticality columns: every other column bit for bit."""
    spec, _, _, runs, cells = ran
    cell = cells[imported["bike"][1].name]
    for name in ("none", "WB-CVaR-CBF"):
        plain = study.evaluate(cell.scenario, rollout.method(name), n_runs=2, config=cell.config,
                               chunk_size=2)  # fmt: skip
        rows = runs[(runs["scenario"] == cell.label) & (runs["method"] == name)]
        rows = rows[plain.columns].reset_index(drop=True)
        pd.testing.assert_frame_equal(plain, rows, check_exact=True, check_dtype=False)


def test_trajectories_file_and_the_runs_figure(ran, imported, tmp_path):
    """``trajectories_NAME.npz`` holds the runs' states (the paths of the batch, bit for bit) and
    ``wbjax scenario plot`` draws them over the lanelets; a bad runs file is exit status 2."""
    spec, out, _, runs, cells = ran
    name = imported["ped"][1].name
    data = np.load(out / f"trajectories_{name}.npz")
    assert list(data["methods"]) == list(METHODS)
    cell = cells[name]
    for m in METHODS:
        np.testing.assert_array_equal(data[f"state_{m}"], _paths(spec, cell, m)[:, :-1])
        rows = runs[(runs["scenario"] == name) & (runs["method"] == m)]
        np.testing.assert_array_equal(data[f"success_{m}"], rows["success"].to_numpy())
    fig = tmp_path / "runs.png"
    assert main(["scenario", "plot", str(PED), str(out / f"trajectories_{name}.npz"),
                 "--out", str(fig)]) == 0  # fmt: skip
    assert fig.stat().st_size > 10_000
    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    assert main(["scenario", "plot", str(PED), str(bad), "--out", str(fig)]) == 2


# --- --near-route -------------------------------------------------------------------------------


def test_near_route_keeps_exactly_the_obstacles_near_the_driven_route(imported):
    """Each road user's one-disc cover (the circle, or half the bounding box's diagonal) on the
    control grid against the stretch of the file's reference path that the nominal ego drives
    (shapely, from the written centre line: within 0.1 m of the importer's lanelet path): the
    kept users come within R = 2 m, the dropped ones do not; the kept discs equal the full
    import's (the dropped users still occlude), and a note names the dropped ones."""
    shapely = pytest.importorskip("shapely")
    from shapely.ops import substring

    from wbjax.scenario_import import ImportOptions, build

    _, near, src = imported["bike"]
    full = build(src, ImportOptions(horizon=1.5))
    kept = {ob.source_id for ob in near.obstacles}
    every = {ob.source_id for ob in full.obstacles}
    assert 0 < len(kept) < len(every)
    t = np.arange(near.steps + 1) * near.dt
    driven = substring(shapely.LineString(near.centerline), 0.0, near.speed * t[-1])
    by_id = {ob.id: ob for ob in src.obstacles}
    for oid in every:
        ob = by_id[oid]
        times = (ob.steps - src.problem.step) * src.dt
        on = t[(t >= times[0] - 1e-9) & (t <= times[-1] + 1e-9)]
        xy = np.stack([np.interp(on, times, ob.xy[:, 0]), np.interp(on, times, ob.xy[:, 1])], 1)
        if ob.body.circle is not None:
            reach = ob.body.circle[2]
        else:
            reach = 0.5 * math.hypot(*np.ptp(ob.body.outline, axis=0))
        d = min(driven.distance(shapely.Point(p)) for p in xy) - reach
        assert d <= 2.1 if oid in kept else d > 1.9, (oid, d)
    for a in near.obstacles:
        b = next(o for o in full.obstacles if o.name == a.name)
        np.testing.assert_array_equal(a.waypoints, b.waypoints)
        assert a.visible == b.visible
    assert any("--near-route 2 m: left out" in n for n in near.notes)


@pytest.mark.parametrize("value", ["0", "-1", "nan"])
def test_near_route_bad_value_is_exit_2(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["scenario", "import", str(PED), "--near-route", value,
              "--out", str(tmp_path / "x.toml")])  # fmt: skip
    assert e.value.code == 2
    assert "--near-route" in capsys.readouterr().err


def test_paper_cells_get_no_criticality_columns():
    """The paper's scenarios keep their outputs: no radii, so no path and no new columns."""
    cells = study.study_scenarios(study.StudySpec(runs=1, scenarios=(2,)))
    assert cells[0].radii is None
    assert cells[0].config._replace(filters=None) == rollout.DEFAULT_ROLLOUT
    assert not cells[0].config.path
    frame = pd.DataFrame(
        {"scenario": [2], "method": ["CBF"], "success": [True], "min_distance": [6.0],
         "infeasible_steps": [0], "active_steps": [1], "max_decel": [1.0], "max_lateral": [0.5],
         "progress": [50.0]}
    )  # fmt: skip
    assert not set(metrics.CRITICALITY_COLUMNS) & set(metrics.summarize(frame).columns)
