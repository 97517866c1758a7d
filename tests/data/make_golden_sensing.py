"""Writes tests/data/golden_default_sensing.npz: per-run figures of the closed loop on the code of
the commit it is run on, for ``tests/test_sensing.py``'s bit-for-bit check of the default sensing.

    JAX_PLATFORMS=cpu .venv/bin/python tests/data/make_golden_sensing.py

Settings as in the test suite (``tests/conftest.py``: x64 on, scenarios in float32), through
``study.evaluate`` with ``chunk_size = CHUNK`` (the batch layout fixes a run's last bits; 4 is
tests/test_study.py's, so the suite compiles that shape once for both). Cells:
the paper's three scenarios x every method of ``rollout.METHODS`` at that commit, plus late
detection (``detect_range`` 12 m) with V2X dropout 0.5 and the naive fallback in scenario 2.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from wbjax import rollout, scenarios, sensors, study  # noqa: E402

HERE = Path(__file__).resolve().parent
RUNS = 12
CHUNK = 4
SEED = 5
FIELDS = (
    "min_distance",
    "t_min_distance",
    "success",
    "filter_steps",
    "active_steps",
    "infeasible_steps",
    "max_decel",
    "max_lateral",
    "progress",
    "final_speed",
)
BASE_METHODS = (
    "none",
    "CBF",
    "WB-CBF",
    "WB-CVaR-CBF",
    "Bayes-CVaR-CBF",
    "CI-CVaR-CBF",
    "WB-Gauss-CBF",
    "WB-CVaR-CBF-adaptive",
)


def _default_controller():
    """The rollout's default controller settings (renamed ``DEFAULT_CONTROLLER_PARAMS`` in
    issue 19; the golden outputs were made with the old name at 4a784e6)."""
    params = getattr(rollout, "DEFAULT_CONTROLLER_PARAMS", None)
    return params if params is not None else rollout.DEFAULT_CONTROLLER


def cells():
    """(name, scenario, method name, controller) of every golden cell."""
    default = _default_controller()
    out = []
    for k in scenarios.PAPER_SCENARIOS:
        for m in BASE_METHODS:
            out.append((f"s{k}/{m}", scenarios.paper_scenario(k), m, default))
    suite = sensors.make_suite(
        sigma_gps=0.5, lidar=(0.0, 0.1), camera=(0.0, 0.2), v2x=(0.0, 1.0),
        dropout=jnp.asarray([0.0, 0.0, 0.5]), dtype=jnp.float32,
    )  # fmt: skip
    late = scenarios.paper_scenario(2, detect_range=12.0, suite=suite)
    naive = default._replace(nominal_fallback=True)
    for m in ("CBF", "WB-CVaR-CBF", "WB-CVaR-CBF-adaptive", "WB-Gauss-CBF"):
        out.append((f"late_dropout/{m}", late, m, default))
        out.append((f"late_dropout_naive/{m}", late, m, naive))
    return out


def main() -> int:
    data = {}
    for name, scen, m, controller in cells():
        frame = study.evaluate(
            scen, rollout.method(m), n_runs=RUNS, seed=SEED, controller=controller,
            chunk_size=CHUNK,
        )  # fmt: skip
        for f in FIELDS:
            data[f"{name}/{f}"] = frame[f].to_numpy()
        print(name, float(frame["min_distance"].mean()), flush=True)
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=HERE, capture_output=True, text=True, check=True
    ).stdout.strip()
    path = HERE / "golden_default_sensing.npz"
    np.savez_compressed(path, **data)
    meta = {
        "commit": commit,
        "command": "JAX_PLATFORMS=cpu .venv/bin/python tests/data/make_golden_sensing.py",
        "runs_per_cell": RUNS,
        "chunk_size": CHUNK,
        "seed": SEED,
        "jax": jax.__version__,
        "x64": True,
        "scenario_dtype": "float32",
        "fields": list(FIELDS),
        "cells": [c[0] for c in cells()],
    }
    (HERE / "golden_default_sensing.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
