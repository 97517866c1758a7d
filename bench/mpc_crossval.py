"""``wbjax crossval``'s comparison with issue 20's cheaper MPC options, beside the default.

The JAX batch path (float64, x64 on, as ``wbjax crossval`` runs it) with the default
``RolloutConfig`` and with ``mpc_layout="scalar", mpc_tol=1e-4``, each against the same reference
runs (numpy + IPOPT, ``wbjax.reference.closed_loop``), run by run with ``wbjax.crossval``'s own
``compare_run`` and ``summarize`` (the ``mpc_warm_iterations`` column names the variant). The bar
is ``crossval.CONTROL_TOL`` (1e-3) on the filtered control until divergence.

    python bench/mpc_crossval.py --runs 10      # -> bench/results/mpc_crossval.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd
from _results import stamp, write

from wbjax import crossval, rollout
from wbjax.precision import x64_scope
from wbjax.reference.closed_loop import run_noise, simulate_reference

HERE = Path(__file__).resolve().parent
VARIANTS = {"default": {}, "scalar+tol1e-4": {"mpc_layout": "scalar", "mpc_tol": 1e-4}}


def one_scenario(scenario: int, method: str, runs: int, n_steps: int) -> pd.DataFrame:
    keys = rollout.run_keys(0, runs)
    batches = {}
    for name, opts in VARIANTS.items():
        sc, m, config = crossval._setup(scenario, method, "float64", n_steps)
        cfg = config._replace(record=True, **opts)
        metrics, traj = rollout.batch_simulator(cfg)(sc, m, keys, rollout.DEFAULT_CONTROLLER_PARAMS)
        to_np = lambda t: {k: np.asarray(v) for k, v in t._asdict().items()}  # noqa: E731
        batches[name] = (to_np(metrics), to_np(traj))
    rows = []
    for r in range(runs):
        noise = run_noise(keys[r], config.timing.n_steps, config.samples, dtype="float64")
        ref = simulate_reference(sc, m, keys[r], config, noise=noise, dtype="float64")
        for name, (metrics, traj) in batches.items():
            row = crossval.compare_run(
                {k: v[r] for k, v in traj.items()}, {k: v[r] for k, v in metrics.items()}, ref
            )
            head = {"scenario": scenario, "method": method, "seed": 0, "run": r}
            rows.append({**head, "jax_dtype": "float64", "mpc_warm_iterations": name, **row})
    return pd.DataFrame(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10, help="runs per scenario; default: 10")
    parser.add_argument("--scenarios", default="1,2,3", help="default: %(default)s")
    parser.add_argument("--method", default="WB-CVaR-CBF", help="default: %(default)s")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "mpc_crossval.json")
    args = parser.parse_args()
    load0, t0 = os.getloadavg(), time.perf_counter()
    with x64_scope(True):
        df = pd.concat(
            [one_scenario(int(k), args.method, args.runs, 120) for k in args.scenarios.split(",")],
            ignore_index=True,
        )
    summary = crossval.summarize(df)
    cols = ["scenario", "mpc_warm_iterations", "runs", "agree", "worst_du_safe", "diverged",
            "same_success", "jax_mdp", "ref_mdp", "d_mdp", "max_d_min_distance"]  # fmt: skip
    print(summary[cols].to_string(index=False))
    worst_nom = df.groupby(["scenario", "mpc_warm_iterations"]).max_du_nom.max()
    print(worst_nom.to_string())
    out = {
        "jax": jax.__version__,
        "wall_s": time.perf_counter() - t0,
        "control_tol": crossval.CONTROL_TOL,
        "variants": {k: dict(v) for k, v in VARIANTS.items()},
        "summary": json.loads(summary.to_json(orient="records")),
        "worst_du_nom": {f"{k[0]}/{k[1]}": float(v) for k, v in worst_nom.items()},
        "worst_du_safe_by_variant": df.groupby("mpc_warm_iterations").max_du_safe.max().to_dict(),
    }
    write(args.out, stamp(load0, **out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
