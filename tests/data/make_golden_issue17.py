"""Golden outputs of the code before issue 17, for the "a new option never changes old results"
tests (``tests/test_rollout.py::test_default_steer_rate_reproduces_the_golden_runs``,
``tests/test_rt_controller.py::test_default_options_reproduce_the_golden_commands``).

Made once from main's commit 4a784e6 (before issue 17's changes), in a worktree of it, with the
settings of the test suite (tests/conftest.py: x64 enabled, CPU):

    git worktree add /tmp/wbjax-base 4a784e6
    PYTHONPATH=/tmp/wbjax-base .venv/bin/python tests/data/make_golden_issue17.py

It writes ``rollout_golden_4a784e6.npz`` (the batch rollout of tests/test_rollout.py's fixture:
scenario 2, ``run_keys(0, 6)``, ``RolloutConfig(record=True)``, float32; u_safe and the
minimum distance of four methods) and ``controller_golden_4a784e6.json`` (the vehicle
controller's commands, default config, on tests/rt_world.py's crossing, 120 steps, seeds 0-1).
"""

import json
import os
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def rollout_golden() -> None:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    jax.config.update("jax_enable_x64", True)  # as tests/conftest.py

    from wbjax import rollout, scenarios

    cfg = rollout.RolloutConfig(record=True)
    batch = rollout.batch_simulator(cfg)
    keys = rollout.run_keys(0, 6)
    sc = scenarios.paper_scenario(2)
    out = {}
    for name in ("none", "CBF", "WB-CVaR-CBF", "WB-Gauss-CBF"):
        m, tr = jax.device_get(batch(sc, rollout.method(name), keys, rollout.DEFAULT_CONTROLLER))
        out[f"{name}/u_safe"] = np.asarray(tr.u_safe)
        out[f"{name}/min_distance"] = np.asarray(m.min_distance)
    np.savez_compressed(HERE / "rollout_golden_4a784e6.npz", **out)


def controller_golden() -> None:
    from rt_world import World

    from wbjax.rt.controller import Controller, StepInputs
    from wbjax.rt.messages import message_to_dict

    runs = []
    for seed in (0, 1):
        world, ctl, steer, cmds = World(seed=seed), Controller(), 0.0, []
        for _ in range(120):
            cmd = ctl.step(
                StepInputs(world.t, world.detections(), world.gnss(), world.feedback(steer))
            )
            cmds.append(message_to_dict(cmd))
            world.advance((cmd.accel, cmd.steer))
            steer = cmd.steer
        runs.append(cmds)
    (HERE / "controller_golden_4a784e6.json").write_text(json.dumps(runs) + "\n")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent))  # tests/ (rt_world)
    import wbjax

    print(f"wbjax from {Path(wbjax.__file__).parent}")
    controller_golden()
    rollout_golden()
