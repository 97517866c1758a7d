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

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from wbjax import crossval, rollout
from wbjax.cli import crossval as crossval_cli
from wbjax.reference import closed_loop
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


def test_tracker_step_is_the_rollout_tracker() -> None:
    rng = np.random.default_rng(0)
    ctl = rollout.ControllerParams()
    tr_j = rollout._tracker_init(jnp.float64)
    tr_n = closed_loop.tracker_init()
    for k in range(30):
        z = rng.normal(size=2) + 0.2 * k
        R = np.diag(rng.uniform(0.01, 1.0, 2))
        seen = bool(k % 7 != 3 and k > 1)  # unseen before the first detection and now and then
        tr_j = rollout._tracker_step(tr_j, jnp.asarray(z), jnp.asarray(R), seen, 0.05, ctl)
        tr_n = closed_loop.tracker_step(tr_n, z, R, seen, 0.05, 1.0, 5.0)
        assert bool(tr_j.ready) == tr_n.ready
        for f in ("p", "v", "Ppp", "Ppv", "Pvv"):
            np.testing.assert_allclose(getattr(tr_n, f), np.asarray(getattr(tr_j, f)), atol=1e-12)


def test_run_noise_is_step_noise() -> None:
    key = rollout.run_keys(3, 5)[4]
    noise = closed_loop.run_noise(key, 12, (10, 10))
    one = rollout.step_noise(key, 11, (10, 10), jnp.float64)
    for a, b in zip(jax.tree.leaves(noise), jax.tree.leaves(one), strict=True):
        np.testing.assert_array_equal(a[11], np.asarray(b))
    with pytest.raises(ValueError, match="dtype"):
        closed_loop.run_noise(key, 2, (10, 10), dtype="float16")


def test_crossval_cli_writes_the_csv(tmp_path) -> None:
    parser = argparse.ArgumentParser()
    crossval_cli.add_arguments(parser)
    args = parser.parse_args(
        ["--runs", "1", "--scenario", "1", "--method", "WB-CBF", "--steps", str(N_STEPS)]
        + ["--mpc-warm-iterations", "50", "--no-progress", "--out", str(tmp_path)]
    )
    assert crossval_cli.run(args) == 0
    df = pd.read_csv(tmp_path / "crossval.csv")
    assert len(df) == 1
    for col in ("max_du_safe", "diverge_step", "max_pos_div", "jax_min_distance",
                "ref_min_distance", "jax_success", "ref_success"):  # fmt: skip
        assert col in df.columns
    assert df.max_du_safe[0] < CONTROL_TOL and df.diverge_step[0] == -1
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
