"""Golden outputs of ``wbjax.tune``'s forward and gradient passes with the full closed loop (all
four filters compiled, ``RolloutConfig.filters=None``, as ``tune`` compiled it before issue 20's
``filters``), so that ``tests/test_tune.py`` can show that the loop ``tune.setup`` now compiles
(only the tuned method's filter) gives the same bits.

Made with (main at commit 209d0f9, before ``tune.setup`` set ``filters``)::

    git archive 209d0f9 wbjax | tar -x -C /tmp/golden-209d0f9
    cd tests && PYTHONPATH=/tmp/golden-209d0f9 ../.venv/bin/python data/make_tune_golden.py

It writes ``tests/data/tune_golden.npz``: ``grad/{i}``, the leaves of
``tune.objective_and_grad(config)`` (J, the six loss terms, the metrics, dJ) and ``fwd/{i}``,
those of ``tune.run_figures(config)``, on ``tests/test_tune.py``'s finite-difference setting
(scenario 3 with the AV 2.5 s from the crossing, 30 steps, 4 runs, float64, the poor start
(0.1, 0.1, 0.8), eps 0.0625, gains (1, 1.5)).
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from wbjax import rollout, scenarios, tune  # noqa: E402

N_STEPS, RUNS = 30, 4


def main() -> None:
    config = rollout.RolloutConfig(timing=scenarios.Timing(n_steps=N_STEPS))
    assert config.filters is None
    knobs = tune.Knobs(jnp.asarray((0.1, 0.1, 0.8)), 0.0625, jnp.asarray([1.0, 1.5]))
    args = (
        tune.to_raw(knobs, jnp.float64),
        scenarios.paper_scenario(3, timing=config.timing, dtype=jnp.float64, time_to_collision=2.5),
        rollout.method("WB-CVaR-CBF", dtype=jnp.float64),
        rollout.run_keys(0, RUNS, tune.TRAIN_OFFSET),
        rollout.DEFAULT_CONTROLLER_PARAMS,
        tune.DEFAULT_LOSS,
    )
    out = {}
    for part, make in (("grad", tune.objective_and_grad), ("fwd", tune.run_figures)):
        leaves = jax.tree.leaves(jax.device_get(make(config)(*args)))
        out.update({f"{part}/{i}": np.asarray(x) for i, x in enumerate(leaves)})
    path = Path(__file__).parent / "tune_golden.npz"
    np.savez_compressed(path, **out)
    print(f"wrote {path} ({len(out)} arrays)")


if __name__ == "__main__":
    main()
