"""The reference closed loop (numpy + IPOPT) against the JAX batch path, run by run.

Both paths run the same scenario, method and keys in float64. The JAX path here runs its MPC to
convergence (``mpc_warm_iterations=50``) so that the comparison checks the rest of the loop
(readings, fusion, tracker, barrier rows, filter, plant) at 1e-4: with the default 4 warm
iterations the truncated iLQR alone moves u_nom by up to ~1e-3 in the evasive manoeuvre
(measured by ``wbjax crossval`` over 50 runs per scenario, README), which would hide the rest.
Runs are shortened to 80 steps (4 s: the crossing and the evasion happen at 3-4 s), and every
test shares one compiled batch simulator.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from wbjax import crossval, rollout, sensors
from wbjax.cli import crossval as crossval_cli
from wbjax.reference import closed_loop
from wbjax.rt.sensors import REALISTIC
from wbjax.scenarios import Timing, paper_scenario

N_STEPS = 80
CONFIG = rollout.RolloutConfig(timing=Timing(n_steps=N_STEPS), mpc_warm_iterations=50, record=True)
CONTROL_TOL = 1e-4
"""Filtered-control agreement asked of these runs: IPOPT's filter and MPC at tol 1e-12 are within
~3e-6 of the exact answers (``reference.cvar_qp``); measured worst here ~3e-6. The issue's bar is
1e-3."""


@pytest.fixture(scope="module")
def scenario():
    return paper_scenario(2, timing=CONFIG.timing, mpc_config=CONFIG.mpc, dtype=jnp.float64)


def _jax(scenario, m, keys):
    metrics, traj = rollout.batch_simulator(CONFIG)(
        scenario, m, keys, rollout.DEFAULT_CONTROLLER_PARAMS
    )
    return jax.tree.map(np.asarray, metrics), jax.tree.map(np.asarray, traj)


@pytest.mark.parametrize("name", ["CBF", "WB-CVaR-CBF"])
def test_reference_matches_jax_run_by_run(scenario, name: str) -> None:
    m = rollout.method(name, dtype=jnp.float64)
    keys = rollout.run_keys(0, 2)
    metrics, traj = _jax(scenario, m, keys)
    for r in range(2):
        ref = closed_loop.simulate_reference(scenario, m, keys[r], CONFIG)
        assert set(ref.mpc_status) == {"Solve_Succeeded"}
        one = {f: getattr(traj, f)[r] for f in rollout.Trajectory._fields}
        row = crossval.compare_run(one, {f: getattr(metrics, f)[r] for f in metrics._fields}, ref)
        # the filter acted (so the comparison covers it) and the loop evaded on both paths
        assert ref.metrics.filter_steps == N_STEPS and ref.metrics.active_steps > 10
        assert not row["diverged"] and row["max_pos_div"] < 1e-3
        assert row["max_du_safe"] < CONTROL_TOL, row
        assert row["jax_success"] == row["ref_success"]
        assert abs(row["jax_min_distance"] - row["ref_min_distance"]) < 1e-3
        assert ref.metrics.infeasible_steps == int(metrics.infeasible_steps[r])
        assert ref.metrics.active_steps == int(metrics.active_steps[r])
        # same draws: the obstacle readings and their fusion agree to rounding; the GPS reading
        # carries the (tiny) position difference of the two loops
        for f, atol in (("readings", 1e-9), ("present", 0), ("gps", 1e-4)):
            if f in rollout.Trajectory._fields:  # recorded by newer rollouts only
                np.testing.assert_allclose(getattr(ref.trajectory, f), one[f], atol=atol)
        np.testing.assert_allclose(ref.trajectory.fused, one["fused"], atol=1e-9)
        np.testing.assert_allclose(ref.trajectory.velocity, one["velocity"], atol=1e-6)


def test_reference_matches_jax_under_realistic_sensing_with_compensation() -> None:
    """The realistic sensor processes (Gauss-Markov GPS, rates, latencies, the car's frame) and
    latency compensation, written once per path (``wbjax.sensors`` / ``wbjax.tracker`` and their
    numpy twins): the same readings, ages, fused estimate, velocity and u_safe as the JAX path;
    the filter starts when the first readings arrive (0.1 s)."""
    suite = sensors.with_sensing(sensors.preset(2, jnp.float64), REALISTIC)
    sc = paper_scenario(2, timing=CONFIG.timing, mpc_config=CONFIG.mpc, dtype=jnp.float64,
                        suite=suite)  # fmt: skip
    m = rollout.method("WB-CVaR-CBF-lc", dtype=jnp.float64)
    keys = rollout.run_keys(0, 2)
    metrics, traj = _jax(sc, m, keys)
    ref = closed_loop.simulate_reference(sc, m, keys[1], CONFIG)
    one = {f: getattr(traj, f)[1] for f in rollout.Trajectory._fields}
    row = crossval.compare_run(one, {f: getattr(metrics, f)[1] for f in metrics._fields}, ref)
    assert ref.metrics.filter_steps == N_STEPS - 2 and ref.metrics.active_steps > 10
    assert not row["diverged"] and row["max_du_safe"] < CONTROL_TOL, row
    for f, atol in (("readings", 1e-9), ("present", 0), ("age", 1e-12), ("gps", 1e-4)):
        np.testing.assert_allclose(getattr(ref.trajectory, f), one[f], atol=atol, err_msg=f)
    np.testing.assert_allclose(ref.trajectory.fused, one["fused"], atol=1e-6)
    np.testing.assert_allclose(ref.trajectory.velocity, one["velocity"], atol=1e-6)
    np.testing.assert_allclose(ref.trajectory.true_cbc, one["true_cbc"], atol=1e-3)
    assert ref.metrics.true_cbc_violations == int(metrics.true_cbc_violations[1])


def test_run_noise_is_step_noise() -> None:
    key = rollout.run_keys(3, 5)[4]
    noise = closed_loop.run_noise(key, 12, (10, 10))
    one = rollout.step_noise(key, 11, (10, 10), jnp.float64)
    for a, b in zip(jax.tree.leaves(noise), jax.tree.leaves(one), strict=True):
        np.testing.assert_array_equal(a[11], np.asarray(b))
    with pytest.raises(ValueError, match="dtype"):
        closed_loop.run_noise(key, 2, (10, 10), dtype="float16")


def test_crossval_cli_writes_the_csv(tmp_path) -> None:
    """2 runs of 80 steps with 50 warm iterations: the batch shape and config the tests above
    compiled (scenario and method are traced), so the CLI reuses that compilation."""
    parser = argparse.ArgumentParser()
    crossval_cli.add_arguments(parser)
    args = parser.parse_args(
        ["--runs", "2", "--scenario", "1", "--method", "WB-CBF", "--steps", str(N_STEPS)]
        + ["--mpc-warm-iterations", "50", "--no-progress", "--out", str(tmp_path)]
    )
    assert crossval_cli.run(args) == 0
    df = pd.read_csv(tmp_path / "crossval.csv")
    assert len(df) == 2
    for col in ("max_du_safe", "diverge_step", "max_pos_div", "jax_min_distance",
                "ref_min_distance", "jax_success", "ref_success"):  # fmt: skip
        assert col in df.columns
    assert (df.max_du_safe < CONTROL_TOL).all() and (df.diverge_step == -1).all()
    assert (tmp_path / "crossval.json").exists()


def test_crossval_flags_are_checked() -> None:
    parser = argparse.ArgumentParser()
    crossval_cli.add_arguments(parser)
    bad_flags = (
        ["--runs", "0"],
        ["--mpc-warm-iterations", "2,x"],
        ["--dtypes", "float16"],
        ["--method", "WB-Gauss-CBF"],  # no reference NLP for the Gaussian filter
    )
    for bad in bad_flags:
        with pytest.raises(SystemExit):
            parser.parse_args(bad)


def test_reference_refuses_a_filter_it_does_not_implement() -> None:
    """The CLI's method list is the reference's, and a Gaussian-filter Method is refused."""
    parser = argparse.ArgumentParser()
    crossval_cli.add_arguments(parser)
    choices = next(a.choices for a in parser._actions if a.dest == "method")
    assert list(choices) == list(closed_loop.REFERENCE_METHODS)
    with pytest.raises(ValueError, match="no 'gauss' filter"):
        closed_loop._method_parts(rollout.method("WB-Gauss-CBF"))


class _Stop(Exception):
    """Raised by the stubs below once they have what the test needs (nothing compiled)."""


@pytest.mark.parametrize("flag", [False, True])
def test_crossval_fast_mpc_reaches_the_jax_config_and_only_its_manifest(tmp_path, monkeypatch,
                                                                         flag):  # fmt: skip
    """``wbjax crossval --fast-mpc``: the JAX path's RolloutConfig is the default one with
    ``rollout.FAST_MPC`` and crossval.json's config records it (written before the runs);
    without the flag the config and the manifest are as before the option. The batch simulator
    is stubbed (stops at its config)."""
    seen = []

    def fake_simulator(config):
        seen.append(config)
        raise _Stop

    monkeypatch.setattr(rollout, "batch_simulator", fake_simulator)
    parser = argparse.ArgumentParser()
    crossval_cli.add_arguments(parser)
    args = parser.parse_args(
        ["--runs", "2", "--steps", str(N_STEPS), "--no-progress", "--out", str(tmp_path)]
        + (["--fast-mpc"] if flag else [])
    )
    with pytest.raises(_Stop):
        crossval_cli.run(args)
    default = rollout.RolloutConfig(timing=Timing(n_steps=N_STEPS), record=True)
    assert seen == [default._replace(**rollout.FAST_MPC) if flag else default]
    config = json.loads((tmp_path / "crossval.json").read_text())["config"]
    assert config.get("fast_mpc", "absent") == (True if flag else "absent")
    assert (config["scenario"], config["runs"], config["n_steps"]) == (2, 2, N_STEPS)


def test_crossval_fast_mpc_reaches_the_float32_subprocess(monkeypatch, tmp_path):
    """The float32 batch (a subprocess) gets ``fast_mpc`` through its argv, both ways."""
    calls, runs = [], []

    def fake_run(cmd, **kw):
        calls.append(cmd)
        raise _Stop

    monkeypatch.setattr(crossval.subprocess, "run", fake_run)
    for fast in (False, True):
        with pytest.raises(_Stop):
            crossval._jax_runs_float32(2, "WB-CVaR-CBF", 0, 2, 4, N_STEPS, None, fast)
    monkeypatch.setattr(crossval, "jax_runs", lambda *a: runs.append(a) or ({}, {}))
    for cmd in calls:
        crossval._float32_worker([*cmd[3:-1], str(tmp_path / "f32.npz")])
    assert [cmd[-2] for cmd in calls] == ["0", "1"]
    assert [r[-1] for r in runs] == [False, True]
    assert runs[0][:-1] == (2, "WB-CVaR-CBF", 0, 2, 4, N_STEPS, crossval.DEFAULT_SENSING)
