"""Smoke test of bench/qp.py: a tiny run end to end, and the keys of the JSON it writes.

Runs the script in a subprocess (as a user would) into a temporary folder, without IPOPT or
float64 and at batch 100, so the two XLA compilations dominate; XLA's backend optimisation is
turned down to keep them short (this checks the plumbing, not the speed). About 10-15 s.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "bench" / "qp.py"


def test_qp_bench_quick_writes_all_keys(tmp_path: Path) -> None:
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true",
        "JAX_PLATFORMS": "cpu",
    }
    cmd = [sys.executable, str(BENCH), "--quick", "--no-ipopt", "--no-f64", "--batches", "100"]
    cmd += ["--rt-steps", "50", "--out", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "solves/s" in done.stdout

    result = json.loads((tmp_path / "qp.json").read_text())
    for key in ("command", "load_average_start", "load_average_end", "machine", "config"):
        assert key in result
    for key in ("platform", "cpu_count", "jax", "osqp", "casadi"):
        assert key in result["machine"]
    assert set(result["one_at_a_time"]) == {"cuts", "osqp", "osqp_raw"}
    rows = result["jax"]
    assert {(r["mix"], r["start"]) for r in rows} == {
        (mix, start)
        for mix in ("closed_loop", "feasible", "infeasible20", "feasible+1inf")
        for start in ("cold", "warm")
    }
    for r in rows:
        assert r["dtype"] == "float32" and r["batch"] == 100
        assert len(r["times_s"]) >= 5 and r["solves_per_s"] > 0
        assert sum(r["iters_hist"].values()) == 100
        assert r["feasible_flag_mismatches"] == 0
        assert r["max_du_feasible"] < 1e-2  # float32 answers near the exact reference
    shares = next(r["shares"] for r in rows if r["mix"] == "infeasible20")
    assert abs(shares["infeasible"] - 0.2) < 1e-9


def test_rollout_k_bench_family_is_k_live_crossings():
    """bench/rollout_k.py's scenes (checked without compiling anything): the K-instance holds
    the family's first K pedestrians, always visible, each on the lane (y = 0) when the nominal
    ego (8 m/s from x = 0) is at its crossing line, so every constraint matters."""
    sys.path.insert(0, str(BENCH.parent))
    import rollout_k

    from wbjax import scenario_file

    specs = {k: scenario_file.parse(rollout_k.family_document(k), f"K={k}") for k in rollout_k.KS}
    for k, spec in specs.items():
        assert spec.n_obstacles == k
        assert spec.visibility().all()
        xy, _ = spec.tracks()  # (T + 1, K, 2) on the control grid
        np.testing.assert_array_equal(xy[:, :k], specs[8].tracks()[0][:, :k])
        t = spec.times()
        for j in range(k):
            x_cross = xy[0, j, 0]
            i = int(np.argmin(np.abs(xy[:, j, 1])))  # when it is on the lane centre
            assert abs(xy[i, j, 1]) < 0.05
            assert abs(8.0 * t[i] - x_cross) < 1.0  # the nominal ego is there then
