"""Golden outputs of the one-obstacle closed loop, made with main's code before the K-obstacle
rollout (issue 15 part B), so that ``tests/test_rollout_k.py`` can show that K = 1 through the new
loop gives the same bits.

Made with (main at commit 50324d4, its package exported beside the worktree)::

    git archive 50324d4 wbjax | tar -x -C /tmp/golden-50324d4
    cd tests && PYTHONPATH=/tmp/golden-50324d4 ../.venv/bin/python data/make_k_rollout_golden.py

It writes ``tests/data/k_rollout_golden.npz``: every field of ``RunMetrics`` and ``Trajectory``
(float64, :data:`CONFIG`: a small recording loop of 50 steps; keys ``run_keys(0, 2)``) of every
method in the two scenarios of :func:`cases` (the paper's scenario 2 with the crossing at 2 s;
scenario 3 with realistic sensing and 10 % dropout), as ``{case}/{method}/{field}``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from wbjax import rollout, scenarios, sensors  # noqa: E402
from wbjax.methods import METHODS  # noqa: E402
from wbjax.rt.sensors import SENSING_PRESETS  # noqa: E402

HERE = Path(__file__).resolve().parent
TIMING = scenarios.Timing(n_steps=50)
CONFIG = rollout.RolloutConfig(
    record=True,
    timing=TIMING,
    samples=(4, 4),
    mpc_warm_iterations=2,
)
"""A smaller loop than the default (4 x 4 samples, 2 warm MPC iterations): less to compile, the
same code paths."""
N_RUNS = 2


def cases() -> dict:
    """The one-obstacle scenarios (float64) of the golden file (the test builds them alike)."""
    f64 = jnp.float64
    real = sensors.with_sensing(sensors.preset(3, f64), SENSING_PRESETS["realistic"])
    real = real._replace(dropout=jnp.full((3,), 0.1, f64))
    return {
        "iid2": scenarios.paper_scenario(2, timing=TIMING, time_to_collision=2.0, dtype=f64),
        "real3": scenarios.paper_scenario(
            3, timing=TIMING, time_to_collision=2.0, suite=real, dtype=f64
        ),
    }


def main() -> None:
    batch = rollout.batch_simulator(CONFIG)
    keys = rollout.run_keys(0, N_RUNS)
    out = {}
    for case, scen in cases().items():
        for name in METHODS:
            m, tr = jax.device_get(
                batch(scen, rollout.method(name, dtype=jnp.float64), keys,
                      rollout.DEFAULT_CONTROLLER_PARAMS)
            )  # fmt: skip
            for part in (m, tr):
                for field, value in part._asdict().items():
                    out[f"{case}/{name}/{field}"] = np.asarray(value)
    np.savez_compressed(HERE / "k_rollout_golden.npz", **out)
    print(f"wrote {len(out)} arrays with {rollout.__file__}", file=sys.stderr)


if __name__ == "__main__":
    main()
