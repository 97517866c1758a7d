"""Cells per minute of ``wbjax sweep``: in one process and on a two-worker local Dask cluster.

The same sweep (scenario 2, WB-CVaR-CBF and WB-Gauss-CBF over 6 risk levels: 12 cells of
``--runs`` runs) runs through the command line in a fresh subprocess per mode, so each mode pays
its own start-up and compilation, as a user's first sweep does. Per mode it prints and writes
(``bench/results/sweep.json``): the wall time of the sweep, cells per minute over the whole sweep
(compilation included), and the steady rate after the first cell of each process (the cells
that carried the compilation): ``(n - w) / (t_n - t_w)`` with w processes and t_i the time the
i-th cell finished. The results of the two modes are checked to be identical.

    python bench/sweep.py                  # 12 cells x 500 runs, both modes
    python bench/sweep.py --runs 100       # quicker
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _results import stamp, write

HERE = Path(__file__).resolve().parent

CONFIG = """
[sweep]
scenarios = [2]
methods = ["WB-CVaR-CBF", "WB-Gauss-CBF"]
runs = {runs}
seed = 0

[grid]
eps = [0.01, 0.02, 0.05, 0.1, 0.2, 0.5]
"""


def _mode(config: Path, out: Path, workers: int | None) -> dict:
    cmd = [sys.executable, "-m", "wbjax", "sweep", str(config), "--out", str(out)]
    cmd += ["--no-plots", "--no-progress"]
    if workers:
        cmd += ["--local-cluster", str(workers)]
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-3000:])
    timing = json.loads((out / "timings.json").read_text())
    t = sorted(timing["cell_finish_s"])
    n, w = len(t), workers or 1
    steady = 60.0 * (n - w) / (t[-1] - t[w - 1]) if n > w and t[-1] > t[w - 1] else None
    return {
        "workers": workers,
        "cells": n,
        "runs_per_cell": timing["runs_per_cell"],
        "process_wall_s": wall,
        "sweep_wall_s": timing["wall_s"],
        "cells_per_minute_including_compile": 60.0 * n / timing["wall_s"],
        "cells_per_minute_steady": steady,
        "first_cell_s": t[0],
        "command": " ".join(cmd[1:]),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=500, help="runs per cell; default: 500")
    parser.add_argument("--out", type=Path, default=HERE / "results", help="JSON folder")
    args = parser.parse_args()
    load0 = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        config = tmp / "bench.toml"
        config.write_text(CONFIG.format(runs=args.runs))
        for workers in (None, 2):
            out = tmp / f"out{workers or 1}"
            row = _mode(config, out, workers)
            rows.append(row)
            label = "one process" if workers is None else f"local cluster, {workers} workers"
            steady = row["cells_per_minute_steady"]
            print(
                f"{label:28s}: {row['cells']} cells x {row['runs_per_cell']} runs in "
                f"{row['sweep_wall_s']:.1f} s: {row['cells_per_minute_including_compile']:.2f} "
                f"cells/min incl. compile, {steady:.2f} cells/min steady",
                flush=True,
            )
        import pandas as pd

        a = pd.read_parquet(tmp / "out1" / "results.parquet")
        b = pd.read_parquet(tmp / "out2" / "results.parquet")
        pd.testing.assert_frame_equal(a, b, check_exact=True)
        print("results identical in both modes")
    write(args.out / "sweep.json", stamp(load0, modes=rows, results_identical=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
