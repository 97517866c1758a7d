"""``wbjax tune``'s loop with only the tuned method's filter against the full loop, in one run.

Compiles and runs ``tune.objective_and_grad`` and ``tune.run_figures`` on the setting of
``tests/test_tune.py`` (scenario 3 with the AV 2.5 s from the crossing, ``--steps`` control
steps, ``--runs`` runs, float64, WB-CVaR-CBF), first with ``RolloutConfig.filters`` as
``tune.setup`` sets it (``("none", "cvar")``), then with all four filters (None), each the wall
time of the first call (tracing, compilation and the run; no persistent cache: the processes'
JAX cache is off unless ``JAX_COMPILATION_CACHE_DIR`` is set), and checks that every output leaf
is the same bit for bit. Writes ``bench/results/tune_filters.json``:

    .venv/bin/python bench/tune_filters.py [--steps 30] [--runs 4] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _results import git_commit, stamp, write  # noqa: E402

from wbjax import rollout, scenarios, tune  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--runs", type=int, default=4)
    p.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "tune_filters.json"
    )
    args = p.parse_args()
    load = os.getloadavg()
    full = rollout.RolloutConfig(timing=scenarios.Timing(n_steps=args.steps))
    spec = tune.TuneSpec(n_steps=args.steps, dtype="float64")
    pruned = tune.setup(spec)[2]
    knobs = tune.Knobs(jnp.asarray((0.1, 0.1, 0.8)), 0.0625, jnp.asarray([1.0, 1.5]))
    inputs = (
        tune.to_raw(knobs, jnp.float64),
        scenarios.paper_scenario(3, timing=full.timing, dtype=jnp.float64, time_to_collision=2.5),
        rollout.method("WB-CVaR-CBF", dtype=jnp.float64),
        rollout.run_keys(0, args.runs, tune.TRAIN_OFFSET),
        rollout.DEFAULT_CONTROLLER_PARAMS,
        tune.DEFAULT_LOSS,
    )
    seconds, out = {}, {}
    for name, config in (("tuned_filter_only", pruned), ("all_four", full)):
        for part, make in (("gradient", tune.objective_and_grad), ("forward", tune.run_figures)):
            t0 = time.perf_counter()
            out[name, part] = jax.tree.leaves(jax.device_get(make(config)(*inputs)))
            seconds[f"{name}/{part}_s"] = time.perf_counter() - t0
            print(f"{name:18s} {part:8s} {seconds[f'{name}/{part}_s']:6.1f} s", flush=True)
    same = {
        part: all(
            np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
            for a, b in zip(out["tuned_filter_only", part], out["all_four", part], strict=True)
        )
        for part in ("gradient", "forward")
    }
    print(f"the same bits: {same}")
    record = stamp(
        load,
        git_commit=git_commit(),
        steps=args.steps,
        runs=args.runs,
        filters=list(pruned.filters),
        first_call_wall=seconds,
        bit_for_bit=same,
    )
    write(args.out, record)


if __name__ == "__main__":
    main()
