"""The paper study's summary with issue 20's cheaper MPC options against the default.

The cells, seed, chunking and summary of ``wbjax reproduce --runs N`` (``study.study_scenarios``,
``study.evaluate``, ``metrics.summarize``; the CLI has no flag for the options), once with the
default ``RolloutConfig`` and once with ``mpc_layout="scalar", mpc_tol=1e-4``; prints both
summaries' success rates and MDPs and the largest differences (the bar: MDP within 1 cm, issue
20), and the largest per-run difference of the minimum distance.

    python bench/mpc_study_diff.py --runs 100      # -> bench/results/mpc_study_diff.json
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
from _results import stamp, write

from wbjax import metrics, rollout, study

HERE = Path(__file__).resolve().parent
FAST = {"mpc_layout": "scalar", "mpc_tol": 1e-4}


def run_study(spec: study.StudySpec, options: dict) -> pd.DataFrame:
    controller = rollout.DEFAULT_CONTROLLER_PARAMS._replace(nominal_fallback=spec.nominal_fallback)
    frames = []
    for cell in study.study_scenarios(spec):
        for name in spec.methods:
            runs = study.evaluate(
                cell.scenario, rollout.method(name), n_runs=spec.runs, seed=spec.seed,
                config=cell.config._replace(**options), controller=controller,
                chunk_size=spec.chunk_size,
            )  # fmt: skip
            runs.insert(0, "method", name)
            runs.insert(0, "scenario", cell.label)
            frames.append(runs)
    return pd.concat(frames, ignore_index=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100, help="runs per cell; default: 100")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "mpc_study_diff.json")
    args = parser.parse_args()
    load0 = os.getloadavg()
    spec = study.StudySpec(runs=args.runs)
    old, new = run_study(spec, {}), run_study(spec, FAST)
    s_old, s_new = metrics.summarize(old), metrics.summarize(new)
    keys = ["scenario", "method"]
    both = s_old[[*keys, "success_rate", "mdp_m"]].merge(
        s_new[[*keys, "success_rate", "mdp_m"]], on=keys, suffixes=("_default", "_fast")
    )
    both["d_mdp_m"] = (both.mdp_m_fast - both.mdp_m_default).abs()
    both["d_success_rate"] = (both.success_rate_fast - both.success_rate_default).abs()
    print(both.to_string(index=False))
    d_min = np.abs(new.min_distance.to_numpy() - old.min_distance.to_numpy())
    same_success = float((new.success.to_numpy() == old.success.to_numpy()).mean())
    print(
        f"max |d MDP| {both.d_mdp_m.max():.2e} m (bar 1e-2), max |d SR| "
        f"{both.d_success_rate.max():.3f}, max per-run |d min distance| {d_min.max():.2e} m, "
        f"same success {100 * same_success:.2f}% of {len(old)} runs"
    )
    out = {
        "runs_per_cell": args.runs,
        "fast_options": FAST,
        "max_abs_d_mdp_m": float(both.d_mdp_m.max()),
        "max_abs_d_success_rate": float(both.d_success_rate.max()),
        "max_abs_d_min_distance_m": float(d_min.max()),
        "same_success_fraction": same_success,
        "cells": json.loads(both.to_json(orient="records")),
    }
    write(args.out, stamp(load0, **out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
