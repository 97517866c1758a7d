"""Studies: chunking and device sharding leave every run unchanged; wbjax reproduce's files.

One compilation of the default (non-recording) closed loop is shared by the module; the sharded
run is a subprocess with two forced host devices (its own compilation).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from wbjax import cli, metrics, rollout, scenarios, study

REPO = Path(__file__).resolve().parents[1]
SCEN = scenarios.paper_scenario(2)


@pytest.fixture(scope="module")
def eight_runs():
    return study.evaluate(SCEN, rollout.method("WB-CVaR-CBF"), n_runs=8, seed=3, chunk_size=4)


def test_evaluate_is_reproducible_and_indexes_runs(eight_runs):
    again = study.evaluate(SCEN, rollout.method("WB-CVaR-CBF"), n_runs=8, seed=3, chunk_size=4)
    pd.testing.assert_frame_equal(eight_runs, again, check_exact=True)
    assert eight_runs["run"].tolist() == list(range(8))
    # runs 4..7 alone (first_run=4): the same chunk layout, so the same bits
    tail = study.evaluate(
        SCEN, rollout.method("WB-CVaR-CBF"), n_runs=4, seed=3, chunk_size=4, first_run=4
    )
    pd.testing.assert_frame_equal(
        eight_runs.iloc[4:].reset_index(drop=True), tail, check_exact=True
    )


_SHARDED = """
import os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
os.environ["JAX_PLATFORMS"] = "cpu"
import jax
jax.config.update("jax_enable_x64", True)
from wbjax import rollout, scenarios, study
assert jax.local_device_count() == 2, jax.devices()
runs = study.evaluate(scenarios.paper_scenario(2), rollout.method("WB-CVaR-CBF"), n_runs=8,
                      seed=3, chunk_size=4)
runs.to_parquet(sys.argv[1])
"""


def test_two_devices_give_identical_results(eight_runs, tmp_path):
    out = tmp_path / "sharded.parquet"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run(
        [sys.executable, "-c", _SHARDED, str(out)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    pd.testing.assert_frame_equal(pd.read_parquet(out), eight_runs, check_exact=True)


def test_reproduce_cli_writes_the_study(tmp_path):
    out = tmp_path / "rep"
    # 4 runs and 6 trajectories: the batch shapes test_rollout and the fixture already compiled
    argv = ["reproduce", "--runs", "4", "--scenarios", "2", "--methods", "none,WB-CVaR-CBF"]
    argv += ["--trajectories", "6", "--no-progress", "--out", str(out)]
    assert cli.main(argv) == 0
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary.columns[:9]) == list(metrics.SUMMARY_COLUMNS[:9])
    assert summary[["scenario", "method"]].values.tolist() == [[2, "none"], [2, "WB-CVaR-CBF"]]
    runs = pd.read_parquet(out / "runs.parquet")
    assert len(runs) == 8 and set(runs["method"]) == {"none", "WB-CVaR-CBF"}
    # the summary is computed from the per-run file
    pd.testing.assert_frame_equal(metrics.summarize(runs), summary, check_dtype=False)
    assert (out / "cells" / "scenario2_WB-CVaR-CBF.parquet").exists()
    assert (out / "trajectories_scenario2.png").stat().st_size > 10_000
    meta = json.loads((out / "study.json").read_text())
    assert meta["spec"]["runs"] == 4 and meta["figures"] == ["trajectories_scenario2.png"]
    # the same study through the library gives the same runs (same keys, same layout)
    again = study.evaluate(SCEN, rollout.method("WB-CVaR-CBF"), n_runs=4, seed=0)
    mine = runs[runs["method"] == "WB-CVaR-CBF"].drop(columns=["scenario", "method"])
    # a paper preset's runs have no criticality columns (those are the scenario files', issue 16)
    assert set(mine.columns) == set(again.columns)
    pd.testing.assert_frame_equal(mine.reset_index(drop=True), again, check_dtype=False)


@pytest.mark.parametrize(
    "flags",
    [
        ["--scenarios", "4"],
        ["--scenarios", "1,1"],
        ["--methods", "MPC-CBF"],
        ["--runs", "0"],
        ["--detect-range", "-3"],
    ],
)
def test_reproduce_rejects_bad_flags(flags, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", *flags])
    assert exc.value.code == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, match",
    [
        (["--gps-tau", "-1"], "--gps-tau"),
        (["--gps-tau", "nan"], "--gps-tau"),
        (["--rates", "camera=0"], "--rates"),
        (["--rates", "v2x=-5"], "--rates"),
        (["--rates", "radar=10"], "--rates"),
        (["--rates", "lidar=nan"], "--rates"),
        (["--latencies", "v2x=-0.1"], "--latencies"),
        (["--latencies", "v2x=inf"], "--latencies"),
        (["--latencies", "lidar=0.1,lidar=0.2"], "--latencies"),
        (["--sensing", "perfect"], "--sensing"),
    ],
)
def test_bad_sensing_flags_are_refused(flags, match, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["reproduce", *flags])
    assert exc.value.code == 2
    assert match in capsys.readouterr().err


def test_latency_longer_than_the_run_is_refused(tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main(["reproduce", "--latencies", "v2x=6", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--latencies" in err and "shorter than the run" in err
    assert not out.exists()


def test_reproduce_cli_under_realistic_sensing(tmp_path):
    """--sensing realistic with one value overridden: the study runs the processes (the same
    runs as the library's), study.json records them, summary.csv has the margin columns."""
    from wbjax.rt.sensors import REALISTIC

    out = tmp_path / "real"
    argv = ["reproduce", "--runs", "4", "--scenarios", "2", "--methods", "WB-CVaR-CBF-lc"]
    argv += ["--sensing", "realistic", "--latencies", "v2x=0.5", "--trajectories", "0"]
    assert cli.main([*argv, "--no-progress", "--out", str(out)]) == 0
    spec = REALISTIC.replace(latencies=(0.1, 0.1, 0.5))
    meta = json.loads((out / "study.json").read_text())
    assert meta["spec"]["sensing"] == spec.to_json()
    summary = pd.read_csv(out / "summary.csv")
    assert list(summary.columns[-6:]) == list(metrics.MARGIN_COLUMNS)
    runs = pd.read_parquet(out / "runs.parquet")
    s = study.StudySpec(runs=4, scenarios=(2,), methods=("WB-CVaR-CBF-lc",), sensing=spec)
    again = study.evaluate(
        study.study_scenario(2, s), rollout.method("WB-CVaR-CBF-lc"), n_runs=4, seed=0
    )
    pd.testing.assert_frame_equal(
        runs.drop(columns=["scenario", "method"]), again, check_dtype=False
    )
    iid = study.evaluate(SCEN, rollout.method("WB-CVaR-CBF-lc"), n_runs=4, seed=0)
    assert not np.array_equal(iid["min_distance"], again["min_distance"])


def test_study_spec_validation():
    with pytest.raises(ValueError, match="scenarios"):
        study.StudySpec(scenarios=(5,))
    with pytest.raises(ValueError, match="methods"):
        study.StudySpec(methods=("foo",))
    with pytest.raises(ValueError, match="record"):
        study.evaluate(
            SCEN, rollout.method("CBF"), n_runs=1, config=rollout.RolloutConfig(record=True)
        )


_TWO = """
name = "two-tiny"
steps = 20
sensing = "scenario2"
[ego]
start = [0.0, 0.0, 0.0, 8.0]
[road]
centerline = [[0.0, 0.0], [60.0, 0.0]]
speed = 8.0
[[obstacle]]
name = "north"
radius = 0.5
waypoints = [[0.0, 12.0, 4.0], [4.0, 12.0, -8.0]]
[[obstacle]]
name = "south"
radius = 0.8
waypoints = [[0.0, 15.0, -5.0], [4.0, 15.0, 7.0]]
visible = [[0.5, 4.0]]
"""


def test_reproduce_runs_a_scenario_file_with_two_obstacles(tmp_path):
    """A two-obstacle file through ``--scenario-file``: cells named by the file, the run-level
    and per-obstacle figures, and the same runs as the library's evaluate of its scenario."""
    from wbjax import scenario_build, scenario_file

    path = tmp_path / "two.toml"
    path.write_text(_TWO)
    out = tmp_path / "rep"
    argv = ["reproduce", "--runs", "2", "--scenario-file", str(path), "--methods"]
    argv += ["none,WB-CVaR-CBF", "--trajectories", "0", "--no-progress", "--out", str(out)]
    assert cli.main(argv) == 0
    summary = pd.read_csv(out / "summary.csv")
    assert summary[["scenario", "method"]].values.tolist() == [
        ["two-tiny", "none"], ["two-tiny", "WB-CVaR-CBF"]
    ]  # fmt: skip
    runs = pd.read_parquet(out / "runs.parquet")
    assert (out / "cells" / "two-tiny_WB-CVaR-CBF.parquet").exists()
    per = runs[["min_distance_0", "min_distance_1"]].to_numpy()
    np.testing.assert_array_equal(runs["min_distance"], per.min(axis=1))
    np.testing.assert_array_equal(runs["success"], ~runs[["contact_0", "contact_1"]].any(axis=1))
    meta = json.loads((out / "study.json").read_text())
    assert meta["spec"]["scenario_files"] == [str(path)] and meta["spec"]["scenarios"] == []
    spec = scenario_file.load(path)
    scen, timing = scenario_build.to_scenario(spec)
    # the loop the study compiled (its methods' filters only: the full loop's bits, tested in
    # test_rollout), so that this evaluate reuses the study's compilation
    config = rollout.DEFAULT_ROLLOUT._replace(
        timing=timing, filters=rollout.filters_of(("none", "WB-CVaR-CBF"))
    )
    again = study.evaluate(scen, rollout.method("WB-CVaR-CBF"), n_runs=2, seed=0, config=config)
    mine = runs[runs["method"] == "WB-CVaR-CBF"].drop(columns=["scenario", "method"])
    # a scenario file's runs also have the criticality columns (issue 16), the others unchanged
    crit = {"ttc_min_s", "pet_s", "ttc_min_s_0", "pet_s_0", "ttc_min_s_1", "pet_s_1"}
    assert set(mine.columns) - set(again.columns) == crit
    mine = mine[again.columns]
    pd.testing.assert_frame_equal(mine.reset_index(drop=True), again, check_dtype=False)


def test_the_paper_file_reproduces_the_paper_scenario(tmp_path):
    """``--scenario-file paper2.toml`` gives scenario 2's runs bit for bit (4 runs: the batch
    shape the other tests compiled), labelled by the file's name."""
    from wbjax import scenario_file

    out = tmp_path / "rep"
    argv = [
        "reproduce",
        "--runs",
        "4",
        "--scenario-file",
        str(scenario_file.shipped_path("paper2")),
    ]
    argv += ["--methods", "WB-CVaR-CBF", "--trajectories", "0", "--no-progress", "--out", str(out)]
    assert cli.main(argv) == 0
    runs = pd.read_parquet(out / "runs.parquet")
    assert set(runs["scenario"]) == {"paper2"}
    again = study.evaluate(SCEN, rollout.method("WB-CVaR-CBF"), n_runs=4, seed=0)
    mine = runs.drop(columns=["scenario", "method"]).reset_index(drop=True)
    # the file's runs also have the criticality columns (issue 16); the others bit for bit
    assert set(mine.columns) - set(again.columns) == {"ttc_min_s", "pet_s"}
    pd.testing.assert_frame_equal(mine[again.columns], again, check_dtype=False, check_exact=True)


@pytest.mark.parametrize(
    "edit, key",
    [
        (("steps = 20", "steps = 20\nspeed = 3"), "top level: unknown key"),
        (("[4.0, 12.0, -8.0]", "[0.0, 12.0, -8.0]"), "[[obstacle]] #1: waypoints: times"),
        (("radius = 0.8", 'radius = "big"'), "[[obstacle]] #2: radius"),
        (("[[0.0, 0.0], [60.0, 0.0]]", "[]"), "[road] centerline"),
    ],
)
def test_a_bad_scenario_file_exits_2_naming_the_file_and_the_key(tmp_path, capsys, edit, key):
    path = tmp_path / "bad.toml"
    path.write_text(_TWO.replace(*edit))
    out = tmp_path / "never"
    assert cli.main(["reproduce", "--scenario-file", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--scenario-file" in err and str(path) in err and key in err, err
    assert not out.exists()


def test_two_scenarios_of_one_name_are_refused(tmp_path, capsys):
    path = tmp_path / "two.toml"
    path.write_text(_TWO)
    argv = ["reproduce", "--scenario-file", str(path), "--scenario-file", str(path)]
    assert cli.main([*argv, "--out", str(tmp_path / "never")]) == 2
    assert "name: 'two-tiny' is already a scenario" in capsys.readouterr().err
