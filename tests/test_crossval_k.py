"""The IPOPT reference closed loop with K obstacles, and ``wbjax crossval --scenario-file``.

The JAX K rollout of the shipped ``two-crossing.toml`` cut to 100 steps, 2 runs, float64: the
shapes of tests/test_sil_k.py (one compilation, shared through the persistent cache); the
reference runs one of them. The paper-scenario crossval is tests/test_crossval.py, unchanged.
"""

from __future__ import annotations

import argparse
import re

import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("casadi")

from wbjax import crossval, rollout, scenario_file  # noqa: E402
from wbjax.cli import crossval as crossval_cli  # noqa: E402
from wbjax.precision import x64_scope  # noqa: E402
from wbjax.reference.closed_loop import simulate_reference  # noqa: E402
from wbjax.scenarios import Timing, paper_scenario  # noqa: E402

RUNS, STEPS = 2, 100


def _cut(tmp, name: str, steps: int = STEPS) -> str:
    text = scenario_file.shipped_path(name).read_text()
    path = tmp / f"{name}.toml"
    path.write_text(re.sub(r"(?m)^steps = \d+", f"steps = {steps}", text))
    return str(path)


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """(spec, JAX runs (metrics, trajectories), the reference of run 0) of two-crossing."""
    spec = scenario_file.load(_cut(tmp_path_factory.mktemp("cv_k"), "two-crossing"))
    with x64_scope(True):
        metrics, traj = crossval.jax_runs(spec, "WB-CVaR-CBF", 0, RUNS, n_steps=STEPS)
        sc, m, config = crossval._setup(spec, "WB-CVaR-CBF", "float64", STEPS)
        ref = simulate_reference(sc, m, rollout.run_keys(0, RUNS)[0], config)
    return spec, metrics, traj, ref


def test_k_reference_agrees_with_the_jax_k_rollout(two):
    """Run by run as ``wbjax crossval`` compares: the filtered control within CONTROL_TOL
    (1e-3) at every step (measured 3.6e-5, the MPC's 4 warm iterations against IPOPT's
    converged plan), no divergence, the same verdict and per-obstacle distances."""
    _, metrics, traj, ref = two
    one = {k: v[0] for k, v in traj.items()}
    row = crossval.compare_run(one, {k: v[0] for k, v in metrics.items()}, ref)
    assert not row["diverged"] and row["compared_steps"] == STEPS
    assert row["max_du_safe"] <= crossval.CONTROL_TOL
    assert row["jax_success"] == row["ref_success"]
    assert abs(row["jax_min_distance"] - row["ref_min_distance"]) < 1e-2
    assert row["ref_infeasible_steps"] == row["jax_infeasible_steps"] == 0
    # both pedestrians were constrained, each with its own readings and fusion
    rt = ref.trajectory
    assert rt.fused.shape == (STEPS, 2, 2) and rt.present.shape == (STEPS, 2, 3)
    np.testing.assert_allclose(rt.readings, one["readings"], atol=1e-9)
    assert ref.obstacles.min_distance.shape == (2,)
    assert np.all(ref.obstacles.min_distance > 0) and rt.filtered.any()


@pytest.mark.parametrize("method", ["WB-CVaR-CBF", "CBF"])
def test_hidden_second_obstacle_equals_the_one_obstacle_reference(method):
    """K = 2 whose second obstacle is never visible runs the one-obstacle reference's steps:
    the same trajectory bit for bit (its filter NLP is the same K = 1 problem), metrics to
    1e-12 (the distances are norms of (K, 2) rows)."""
    timing = Timing(n_steps=30)
    cfg = rollout.RolloutConfig(timing=timing)
    with x64_scope(True):
        sc = paper_scenario(2, timing=timing, dtype=jnp.float64)
        sc2 = sc._replace(
            obstacle=jnp.stack([sc.obstacle, sc.obstacle + 100.0], 1),
            obstacle_velocity=jnp.stack([sc.obstacle_velocity] * 2, 1),
            barrier=sc.barrier._replace(clearance=jnp.full((2,), sc.barrier.clearance)),
            visible=jnp.ones((31, 2), bool).at[:, 1].set(False),
            contact=jnp.full((2,), 2.8),
            ids=jnp.arange(2, dtype=jnp.int32),
        )
        key = rollout.run_keys(0, 1)[0]
        a = simulate_reference(sc, method, key, cfg)
        b = simulate_reference(sc2, method, key, cfg)
    for f in ("state", "gps", "u_nom", "u_safe", "filtered", "feasible"):
        np.testing.assert_array_equal(getattr(a.trajectory, f), getattr(b.trajectory, f), f)
    for f in ("readings", "present", "fused", "velocity", "distance", "true_cbc"):
        np.testing.assert_array_equal(getattr(a.trajectory, f), getattr(b.trajectory, f)[:, 0])
    assert not b.trajectory.present[:, 1].any()
    for f, x in a.metrics._asdict().items():
        assert getattr(b.metrics, f) == pytest.approx(x, abs=1e-12), f
    assert a.metrics.filter_steps > 0 and a.metrics.active_steps > 0


def _args(out, *argv) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    crossval_cli.add_arguments(p)
    return p.parse_args(["--out", str(out), "--no-progress", *argv])


def test_cli_bad_scenario_files_exit_2_naming_file_and_key(tmp_path, capsys):
    path = _cut(tmp_path, "two-crossing", steps=40)
    assert crossval_cli.run(_args(tmp_path / "a", "--scenario-file", path, "--steps", "41")) == 2
    err = capsys.readouterr().err
    assert "--scenario-file" in err and path in err and "steps" in err
    missing = str(tmp_path / "missing.toml")
    assert crossval_cli.run(_args(tmp_path / "b", "--scenario-file", missing)) == 2
    assert "missing.toml" in capsys.readouterr().err
    twice = ["--scenario-file", path, "--scenario-file", path]
    assert crossval_cli.run(_args(tmp_path / "c", *twice)) == 2
    assert "name" in capsys.readouterr().err
    assert not any((tmp_path / d).exists() for d in "abc")
