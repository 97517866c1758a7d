"""``wbjax sil --scenario-file``: K obstacles through the vehicle path against the JAX K rollout.

One shipped two-obstacle scenario (``two-crossing.toml``, cut to 100 steps), 2 runs, in-process
over ``virtual``; one JAX compilation shared by the module (the CLI run and the fixture have the
same shapes). The default (``--scenario K``) is tests/test_sil.py, unchanged.
"""

from __future__ import annotations

import argparse
import csv
import json
import re

import numpy as np
import pytest

pytest.importorskip("jax")

from wbjax import scenario_file, sil  # noqa: E402
from wbjax.cli import sil as sil_cli  # noqa: E402
from wbjax.rt.can import CanAdapter, load_mapping  # noqa: E402
from wbjax.rt.messages import Detection  # noqa: E402
from wbjax.rt.sensors import SensorDraws, SensorWorld  # noqa: E402
from wbjax.rt.sil_bus import SimPeer  # noqa: E402

RUNS = 2
STEPS = 100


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


@pytest.mark.parametrize(
    "name, replace, needle",
    [
        ("ped-cyclist-curve", {}, "[road] centerline"),
        (
            "two-crossing",
            {"radius = 0.5\nwaypoints = [[0.0, 40.0": "radius = 0.8\nwaypoints = [[0.0, 40.0"},
            "[[obstacle]] radius",
        ),  # fmt: skip
        ("two-crossing", {"steps = 100": "steps = 100\nsteps = 3"}, "not valid TOML"),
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
