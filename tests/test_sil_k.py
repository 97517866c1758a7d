"""``wbjax sil --scenario-file``: K obstacles through the vehicle path against the JAX K rollout.

Two shipped two-obstacle scenarios at the same shapes (140 steps, K = 2), 2 runs each, in-process
over ``virtual``: ``two-crossing.toml`` (straight road, equal margins) and
``ped-cyclist-curve.toml`` cut to 140 steps (a curved road, margins 5.3 and 5.6 m); one JAX
compilation shared by the module (the CLI run and both fixtures have the same shapes). The
default (``--scenario K``) is tests/test_sil.py, unchanged.

Curved road and per-object margins, references and tolerances: the controller's reference
window at every replan equals the batch path's (``scenarios.reference_window`` of the rollout's
``Scenario.reference``, float64) exactly, and its points lie on the file's circle arc (radius
60 m, to the 3 decimals of the file's points and the 2 m chords' sagitta: 0.02 m); fed the JAX
run's ``u_nom`` and sample normals, the vehicle's filter (two objects, their own margins) gives
the JAX run's ``u_safe`` (1e-4 as tests/test_rt_parity.py; see the test for the steps where the
two cut-plane solvers' tolerances leave more); in closed loop the verdicts agree and the
smallest distances differ by at most 1.0 m (the 20-run spread on this file: mean 0.17 m, max
0.62 m, README; the two loops solve their own MPC and draw their own samples).
"""

from __future__ import annotations

import argparse
import csv
import json
import re

import numpy as np
import pytest

pytest.importorskip("jax")

import jax.numpy as jnp  # noqa: E402

from wbjax import scenario_build, scenario_file, scenarios, sil  # noqa: E402
from wbjax.cli import sil as sil_cli  # noqa: E402
from wbjax.precision import x64_scope  # noqa: E402
from wbjax.rt.can import CanAdapter, load_mapping  # noqa: E402
from wbjax.rt.controller import Controller  # noqa: E402
from wbjax.rt.cvar_qp import cvar  # noqa: E402
from wbjax.rt.messages import Detection  # noqa: E402
from wbjax.rt.sensors import SensorDraws, SensorWorld  # noqa: E402
from wbjax.rt.sil_bus import SimPeer  # noqa: E402

RUNS = 2
STEPS = 140


def _cut(tmp, name: str, steps: int = STEPS, **replace) -> str:
    """A shipped scenario file with ``steps`` steps (and lines replaced), written to ``tmp``."""
    text = scenario_file.shipped_path(name).read_text()
    text = re.sub(r"(?m)^steps = \d+", f"steps = {steps}", text)
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """(path, JAX reference) of two-crossing at STEPS steps."""
    path = _cut(tmp_path_factory.mktemp("sil_k"), "two-crossing")
    return path, sil.jax_reference_file(scenario_file.load(path), RUNS, seed=0)


@pytest.fixture(scope="module")
def curve(tmp_path_factory):
    """(path, JAX reference) of ped-cyclist-curve at STEPS steps (the compilation of ``two``)."""
    path = _cut(tmp_path_factory.mktemp("sil_curve"), "ped-cyclist-curve")
    return path, sil.jax_reference_file(scenario_file.load(path), RUNS, seed=0)


def _args(out, *files, extra=()) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    sil_cli.add_arguments(p)
    argv = ["--runs", str(RUNS), "--out", str(out), "--no-progress", *extra]
    for f in files:
        argv += ["--scenario-file", f]
    return p.parse_args(argv)


def test_cli_two_obstacles_agree_with_the_jax_k_rollout(two, tmp_path, capsys):
    path, ref = two
    args = _args(tmp_path, path, extra=["--transport", "inprocess", "--logs"])
    assert sil_cli.run(args) == 0
    rows = list(csv.DictReader((tmp_path / "two-crossing" / "sil.csv").open()))
    assert [int(r["run"]) for r in rows] == list(range(RUNS))
    for r, row in enumerate(rows):
        assert int(row["jax_success"]) == int(ref.success[r])
        assert float(row["jax_min_distance_m"]) == pytest.approx(ref.min_distance[r], abs=1e-6)
        assert row["agree"] == "1" and row["success"] == row["jax_success"]
        # the same world and noise, a different computation: close, not equal
        assert abs(float(row["min_distance_m"]) - float(row["jax_min_distance_m"])) < 0.3
        assert int(row["stop_cycles"]) == 0
    summary = json.loads((tmp_path / "sil_summary.json").read_text())
    assert summary["complete"] and summary["config"]["scenario_files"] == [path]
    (s,) = summary["scenarios"]
    assert s["scenario"] == "two-crossing" and s["obstacles"] == 2 and s["agreement"] == 1.0
    assert f"two-crossing: verdict agreement SIL vs JAX: {RUNS}/{RUNS}" in capsys.readouterr().out
    # the vehicle kept one track per object id: both pedestrians were constrained
    from wbjax.rt.loop import replay

    log = tmp_path / "two-crossing" / "logs" / "run_0000.jsonl"
    assert replay(log).identical
    ids: set[int] = set()

    def walk(x) -> None:  # every seen object's id, wherever the log's records hold them
        if isinstance(x, dict):
            if isinstance(x.get("objects"), list):
                ids.update(int(o["object_id"]) for o in x["objects"])
            for v in x.values():
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)

    for line in log.read_text().splitlines():
        walk(json.loads(line))
    assert ids == {0, 1}


def test_world_reads_each_obstacle_as_the_jax_rollout_did(two):
    """The simulator's readings of each obstacle (its own draws, the run's GPS) at the JAX run's
    states equal the JAX run's recorded readings (float64, 1e-9), and object 1's go onto
    WBJAX_OBJECT (0x302) and decode back with their id."""
    _, ref = two
    peer, adapter = SimPeer(load_mapping("wbjax")), CanAdapter(load_mapping("wbjax"))
    for r in range(RUNS):
        world = sil.World(ref, r)
        states, readings = ref.traj["state"][r], ref.traj["readings"][r]  # (T, 4), (T, K, 3, 2)
        seen = 0
        for k in range(ref.scenario.n_steps):
            inputs = world.inputs(k, states[k], 0.0)
            np.testing.assert_allclose(inputs.gnss.position, ref.traj["gps"][r, k], atol=1e-9)
            for d in inputs.detections:
                s = ("lidar", "camera", "v2x").index(d.sensor)
                np.testing.assert_allclose(d.position, readings[k, d.object_id, s], atol=1e-9)
            frames = peer.report_frames(inputs.detections, None, None)
            ones = [d for d in inputs.detections if d.object_id == 1]
            on_302 = [f for f in frames if f.arbitration_id == 0x302]
            assert len(on_302) == len(ones)
            got = [adapter.decode(f, 0.0) for f in on_302]
            assert all(isinstance(g, Detection) and g.object_id == 1 for g in got)
            seen += len(ones)
        assert seen > 0


def test_sensor_world_visibility_windows():
    """A reading made where the obstacle is not visible is never delivered; elsewhere the
    readings are those of the world without windows."""
    T = 20
    rng = np.random.default_rng(0)
    draws = SensorDraws(rng.normal(size=(T, 2)), rng.normal(size=(T, 3, 2)), rng.random((T, 3)))
    track = np.stack([np.linspace(30, 31, T + 1), np.full(T + 1, 5.0)], axis=1)
    visible = np.arange(T + 1) >= 8
    kw = dict(
        gps_tau=0.0, rates=(np.inf,) * 3, latencies=(0.0, 0.0, 0.1), relative=(False,) * 3,
        gps_bias=np.zeros(2), gps_std=np.full(2, 0.5), obs_bias=np.zeros((3, 2)),
        obs_std=np.full((3, 2), 0.3), dropout=np.zeros(3), detect_range=np.inf, track=track,
        dt=0.05, draws=draws,
    )  # fmt: skip
    a, b = SensorWorld(**kw), SensorWorld(**kw, visible=visible)
    for k in range(T):
        wa, wb = a.step(k, (0.0, 0.0)), b.step(k, (0.0, 0.0))
        np.testing.assert_array_equal(wa.obstacle, wb.obstacle)
        np.testing.assert_array_equal(wa.gps, wb.gps)
        j = np.round(np.maximum(wa.stamp, 0.0) / 0.05).astype(int)  # the step each was made
        np.testing.assert_array_equal(wb.delivered, wa.delivered & visible[j])
    assert wb.delivered.all()  # the last reading was made inside the window


_CROWD = "".join(
    f"\n[[obstacle]]\nradius = 0.5\nwaypoints = [[0.0, {20.0 + i}, 9.0]]\n" for i in range(63)
)


@pytest.mark.parametrize(
    "name, replace, needle",
    [
        ("two-crossing", {"steps = 140": "steps = 140\nsteps = 3"}, "not valid TOML"),
        (
            "two-crossing",
            {"[12.0, 40.0, 12.6]]\n": f"[12.0, 40.0, 12.6]]\n{_CROWD}"},
            "[[obstacle]]: 65 obstacles; the vehicle path takes at most 63",
        ),  # fmt: skip
    ],
)
def test_bad_scenario_files_exit_2_naming_file_and_key(tmp_path, capsys, name, replace, needle):
    path = _cut(tmp_path, name, **replace)
    assert sil_cli.run(_args(tmp_path / "out", path)) == 2
    err = capsys.readouterr().err
    assert "--scenario-file" in err and path in err and needle in err
    assert not (tmp_path / "out").exists()


def test_scenario_and_scenario_file_one_of_them(tmp_path, capsys):
    path = str(scenario_file.shipped_path("two-crossing"))
    assert sil_cli.run(_args(tmp_path, path, extra=["--scenario", "2"])) == 2
    assert sil_cli.run(_args(tmp_path)) == 2
    assert capsys.readouterr().err.count("--scenario-file") == 2
    assert sil_cli.run(_args(tmp_path, str(tmp_path / "missing.toml"))) == 2
    assert "missing.toml" in capsys.readouterr().err


# ----------------------------------------------------------------------------- curved roads


def _batch_windows(path: str):
    """The batch path's MPC reference windows of a file (float64), by plan index, and its
    timing: ``scenarios.reference_window`` (the rollout's slice) of ``to_scenario``'s
    reference."""
    spec = scenario_file.load(path)
    with x64_scope(True):
        sc, timing = scenario_build.to_scenario(spec, dtype=jnp.float64, multi=True)
        H = sil.ControllerConfig().mpc.horizon
        windows = [  # every window the rollout's reference holds (the last: past the run)
            np.stack([np.asarray(r) for r in scenarios.reference_window(sc.reference, j, H)])
            for j in range(sc.reference.x.shape[0] - H + 1)
        ]
    return windows, timing


def test_the_controller_tracks_the_batch_paths_reference_window_on_a_curve(curve):
    """At every replan step k (time k dt) the controller's window is the batch path's window
    ``k // replan_every``, exactly; its points lie on the file's road: on the straight (x < 20)
    y = 0 and heading 0, on the bend on the circle of radius 60 m about (20, 60) with the
    tangent's heading (s - 20) / 60 (0.02 m, 0.01 rad: the file's 3-decimal points and 2 m
    chords)."""
    path, ref = curve
    windows, timing = _batch_windows(path)
    ctl = Controller(sil.controller_config(ref))
    assert ctl.config.object_clearance == {0: 1.8 + 0.5 + 3.0, 1: 1.8 + 0.8 + 3.0}
    for k in range(0, timing.n_steps, timing.replan_every):
        got = np.stack(ctl.reference_at(k * timing.dt))
        np.testing.assert_array_equal(got, windows[k // timing.replan_every])
    x, y, psi, v = np.concatenate(windows, axis=1)
    bend = x > 20.5
    assert bend.any() and (~bend).any() and psi.max() > 0.5  # both parts of the road, turning
    np.testing.assert_allclose(y[x < 19.5], 0.0, atol=0.02)
    np.testing.assert_allclose(psi[x < 19.0], 0.0, atol=0.01)
    np.testing.assert_allclose(np.hypot(x[bend] - 20.0, y[bend] - 60.0), 60.0, atol=0.02)
    np.testing.assert_allclose(psi[bend], np.arctan2(x[bend] - 20.0, 60.0 - y[bend]), atol=0.01)
    np.testing.assert_array_equal(v, 8.0)


class _FedNominal(Controller):
    """The controller with the JAX run's u_nom in place of its own MPC (tests/test_rt_parity),
    recording its filter's rows."""

    def __init__(self, config, u_nom, **kw) -> None:
        super().__init__(config, **kw)
        self.u_nom, self.rows, solve_ = u_nom, [], self.filter.solve

        def spy(A, b, *args):  # the rows the filter was given, by step
            self.rows.append((A, b))
            return solve_(A, b, *args)

        self.filter.solve = spy

    def nominal(self, s, t, gps, heading):
        return self.u_nom[s.k].copy(), self.u_nom[s.k : s.k + 1], t, 0


def test_fed_the_jax_nominal_the_filter_with_per_object_margins_gives_jax_u_safe(curve):
    """The batch path's per-obstacle clearances against the controller's ``object_clearance``:
    on the JAX runs' states, readings, normals and u_nom, the vehicle's u_safe equals the JAX
    u_safe to 1e-4 (tests/test_rt_parity.py's tolerance) at every step where the JAX solver
    reached the optimum: at a step where they differ by more, both answers are feasible (each
    object's CVaR >= -1e-9) and the vehicle's objective ``||u - u_nom||^2`` is the lower (the JAX
    cut-plane loop stopped short: seen at one step of run 0, 5e-3 apart, objective 0.5373 against
    0.5381); and the filter acted. With the one margin of before (5.3 m for both) u_safe departs
    from the JAX path's by more than 1e-3 at >= 10 steps of each run."""
    _, ref = curve
    traj, eps = ref.traj, ref.eps
    for margins in ("own", "one"):
        config = sil.controller_config(ref, receipt_stamps=False)
        if margins == "one":
            config = config._replace(object_clearance=None)
        for r in range(RUNS):
            world = sil.World(ref, r)
            ctl = _FedNominal(config, traj["u_nom"][r], normals=world.normals)
            err, steer = [], 0.0
            for k in range(ref.scenario.n_steps):
                ctl.step(world.inputs(k, traj["state"][r, k], steer))
                assert ctl.last.status in ("ok", "infeasible"), ctl.last.status
                u, u_jax, u_nom = ctl.last.u_safe, traj["u_safe"][r, k], traj["u_nom"][r, k]
                err.append(np.abs(u - u_jax).max())
                if margins == "own" and err[-1] > 1e-4:
                    assert len(ctl.rows) == k + 1  # this step's rows
                    A, b = ctl.rows[-1]
                    for A_i, b_i in zip(A, b, strict=True):  # two objects: A (2, N, 2)
                        assert cvar(A_i @ u + b_i, eps) >= -1e-9
                        assert cvar(A_i @ u_jax + b_i, eps) >= -1e-9
                    assert np.sum((u - u_nom) ** 2) < np.sum((u_jax - u_nom) ** 2), (r, k)
                steer = float(traj["u_safe"][r, k, 1])
            err = np.array(err)
            if margins == "own":
                assert np.sum(err > 1e-4) <= 2, (r, err.max())
                assert np.abs(traj["u_safe"][r] - traj["u_nom"][r]).max() > 0.1  # it acted
            else:
                assert np.sum(err > 1e-3) >= 10, (r, np.sum(err > 1e-3))


def test_sil_on_a_curved_road_agrees_with_the_jax_rollout(curve, tmp_path, monkeypatch):
    """``run_sil`` on ped-cyclist-curve: every MPC solve of the vehicle tracks the batch path's
    window of its plan time; verdicts agree; the smallest distances within 1.0 m."""
    path, ref = curve
    windows, timing = _batch_windows(path)
    used = []

    class Recording(Controller):
        def reference_at(self, t):
            got = super().reference_at(t)
            used.append((t, np.stack(got)))
            return got

    monkeypatch.setattr(sil, "Controller", Recording)
    rows = sil.run_sil(ref, tmp_path, transport="inprocess", progress=False)
    assert len(used) >= RUNS * timing.n_steps // timing.replan_every
    for t, got in used:  # plan times on the MPC grid (planning ahead poses t + dt)
        j = round(t / (timing.dt * timing.replan_every))
        np.testing.assert_array_equal(got, windows[min(j, len(windows) - 1)])
    for r, row in enumerate(rows):
        assert row.jax_success == bool(ref.success[r]) and row.agree
        assert abs(row.min_distance_m - row.jax_min_distance_m) < 1.0, row
        assert row.stop_cycles == 0
