"""How sensitive are a scenario's per-run verdicts to rounding? The JAX rollout against itself.

Each scenario file's K-obstacle closed loop (``wbjax.rollout.batch_simulator``, the study's
defaults) runs the same runs (``rollout.run_keys(seed, runs)``) in float64 and in float32, and
the script prints, per file, how many runs get the same verdict (success: no contact) in both and
the gap between their minimum distances. A scenario whose verdicts flip with the dtype sits on an
edge where rounding decides the outcome, so no second implementation (the vehicle path's SIL,
the IPOPT reference) can be expected to agree with it run by run, only in distribution::

    python bench/verdict_sensitivity.py FILE.toml [FILE.toml ...] --runs 20 --method WB-CVaR-CBF
        # -> bench/results/verdict_sensitivity.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from wbjax import rollout, scenario_build, scenario_file
from wbjax.precision import x64_scope

HERE = Path(__file__).resolve().parent


def verdicts(spec, runs: int, seed: int, method: str, dtype: str) -> dict:
    """The runs' success and minimum distance in ``dtype`` (float64 inside an x64 scope)."""
    with x64_scope(dtype == "float64"):
        d = jnp.float64 if dtype == "float64" else jnp.float32
        sc, timing = scenario_build.to_scenario(spec, dtype=d, multi=True)
        m = rollout.method(method, eps=0.05, dtype=d)
        run = rollout.batch_simulator(rollout.RolloutConfig(timing=timing))
        metrics, _ = run(sc, m, rollout.run_keys(seed, runs), rollout.DEFAULT_CONTROLLER_PARAMS)
        met = metrics  # RunMetrics: the run-level figures (success: no contact)
        return {
            "success": np.asarray(met.success).astype(bool).tolist(),
            "min_distance_m": np.asarray(met.min_distance, float).tolist(),
        }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", help="scenario files (TOML)")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--method", default="WB-CVaR-CBF")
    p.add_argument("--out", default=str(HERE / "results" / "verdict_sensitivity.json"))
    args = p.parse_args()
    results = []
    for path in args.files:
        spec = scenario_file.load(path)
        row = {"file": str(path), "name": spec.name}
        for dtype in ("float64", "float32"):
            t = time.perf_counter()
            row[dtype] = verdicts(spec, args.runs, args.seed, args.method, dtype)
            row[dtype]["wall_s"] = time.perf_counter() - t
        s64, s32 = (np.array(row[d]["success"]) for d in ("float64", "float32"))
        d64, d32 = (row[d]["min_distance_m"] for d in ("float64", "float32"))
        gap = np.abs(np.subtract(d64, d32))
        row.update(
            agree=int((s64 == s32).sum()),
            success_rate_float64=float(s64.mean()),
            success_rate_float32=float(s32.mean()),
            min_distance_gap_mean_m=float(gap.mean()),
            min_distance_gap_max_m=float(gap.max()),
        )
        results.append(row)
        print(
            f"{spec.name}: verdict agreement float64 vs float32: {row['agree']}/{args.runs}; "
            f"success float64 {100 * s64.mean():.1f}%, float32 {100 * s32.mean():.1f}%; "
            f"|min distance float64 - float32| mean {gap.mean():.3f} m, max {gap.max():.3f} m",
            flush=True,
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"runs": args.runs, "seed": args.seed, "method": args.method,
            "machine": platform.platform(), "load_average": os.getloadavg()}  # fmt: skip
    out.write_text(json.dumps({"meta": meta, "results": results}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
