"""Wall time of ``wbjax reproduce`` without the persistent compilation cache, cold and warm.

Each invocation is a fresh process (``python -m wbjax reproduce ...``), timed from start to
exit, in this order: ``--no-cache`` (the behaviour before the cache), an empty cache directory
(cold: compiles and writes), the same directory again (warm: loads). Two studies:

* ``paper``: the paper's 900-run study of ``bench/reproduce.py`` (3 scenarios x the 3 paper
  methods x 100 runs, no figures): ``--runs 100 --methods CBF,WB-CBF,WB-CVaR-CBF
  --trajectories 0``;
* ``default``: ``wbjax reproduce --runs 100`` as it stands (the ``none`` rows too, and the
  trajectory figures, which compile the recording loop as well);
* ``paper-fast``: ``paper`` with ``--fast-mpc`` (issue 20's cheaper MPC, ``rollout.FAST_MPC``).

``--export`` measures the export cache (``wbjax.export_cache``: the lowered closed loop stored, so
a warm run neither traces nor lowers it) side by side with JAX's cache alone, in one cache
directory and in this order: ``cold-jax`` and ``warm-jax`` (``WBJAX_EXPORT_CACHE=0``: JAX's cache
only, the behaviour before the export cache), ``cold`` and ``warm`` (the export cache on, the
default), then ``--repeats`` more pairs of ``warm-jax`` and ``warm`` alternately, so that both see
the same load; every invocation's results are checked bit for bit against ``cold-jax``'s (the
plain path). It writes ``bench/results/export_cache.json``.

Per invocation it records the process's wall seconds, the study's own "s wall" line (after
imports), the load average at start and end, and the cache's entries and bytes; and it checks
that the three invocations of a study wrote the same ``summary.csv`` and ``runs.parquet``, bit
for bit. Prints a table and writes ``bench/results/compile_cache.json``::

    python bench/compile_cache.py                  # both studies
    python bench/compile_cache.py --studies paper --repeats 2
    python bench/compile_cache.py --export --studies paper --repeats 2
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd
from _results import write

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

STUDIES = {
    "paper": ["--runs", "100", "--methods", "CBF,WB-CBF,WB-CVaR-CBF", "--trajectories", "0"],
    "default": ["--runs", "100"],
}
STUDIES["paper-fast"] = [*STUDIES["paper"], "--fast-mpc"]


def _entries(root: Path) -> tuple[int, int]:
    files = [p for p in root.rglob("*") if p.is_file()] if root.exists() else []
    return len(files), sum(p.stat().st_size for p in files)


def _invoke(study: str, mode: str, cache: Path, out: Path) -> dict:
    argv = [sys.executable, "-m", "wbjax", "reproduce", *STUDIES[study], "--no-progress",
            "--out", str(out), "--force"]  # fmt: skip
    argv += ["--no-cache"] if mode == "no-cache" else ["--cache-dir", str(cache)]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("WBJAX_CACHE_DIR", None)
    env["WBJAX_EXPORT_CACHE"] = "0" if mode.endswith("-jax") else "1"
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.run(argv, capture_output=True, text=True, env=env, cwd=REPO, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    found = re.search(r"; ([0-9.]+) s wall", proc.stdout)
    n, size = _entries(cache)
    return {
        "study": study,
        "mode": mode,
        "process_wall_s": wall,
        "study_wall_s": float(found.group(1)) if found else None,
        "load_average_start": load0,
        "load_average_end": os.getloadavg(),
        "cache_files": n if mode != "no-cache" else None,
        "cache_bytes": size if mode != "no-cache" else None,
        "command": " ".join(argv[1:]),
    }


def _same(a: Path, b: Path) -> bool:
    for name, read in (("summary.csv", pd.read_csv), ("runs.parquet", pd.read_parquet)):
        try:
            pd.testing.assert_frame_equal(read(a / name), read(b / name), check_exact=True)
        except AssertionError:
            return False
    return True


def _print(row: dict) -> None:
    print(
        f"round {row['round']} {row['study']:<8} {row['mode']:<9} {row['process_wall_s']:7.1f} s "
        f"(study {row['study_wall_s']} s) load {row['load_average_start'][0]:.1f}"
        f"-{row['load_average_end'][0]:.1f}",
        flush=True,
    )


def _export_rounds(studies: list[str], repeats: int, tmp: Path) -> list[dict]:
    """The ``--export`` sequence of each study (module docstring)."""
    rows = []
    for study in studies:
        cache = tmp / f"cache-{study}"
        modes = ["cold-jax", "warm-jax", "cold", "warm"] + ["warm-jax", "warm"] * repeats
        plain = None
        for i, mode in enumerate(modes):
            out = tmp / f"out-{study}-{i}-{mode}"
            row = _invoke(study, mode, cache, out)
            row["round"] = 1 if i < 4 else 2 + (i - 4) // 2
            plain = out if plain is None else plain
            row["results_identical_to_cold_jax"] = _same(plain, out)
            rows.append(row)
            _print(row)
        print(
            f"  all bit for bit identical: {all(r['results_identical_to_cold_jax'] for r in rows)}"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--studies", default="paper,default", help="default: paper,default")
    ap.add_argument("--repeats", type=int, default=1, help="rounds; default: 1")
    ap.add_argument("--export", action="store_true", help="the export cache's sequence")
    ap.add_argument("--out", type=Path, default=None, help="default: bench/results/...json")
    args = ap.parse_args()
    name = "export_cache.json" if args.export else "compile_cache.json"
    args.out = HERE / "results" / name if args.out is None else args.out
    tmp = Path(tempfile.mkdtemp(prefix="wbjax-cache-bench-"))
    rows = []
    try:
        if args.export:
            rows = _export_rounds(args.studies.split(","), args.repeats, tmp)
        for r in range(0 if args.export else args.repeats):
            for study in args.studies.split(","):
                cache = tmp / f"cache-{study}-{r}"
                outs = {}
                for mode in ("no-cache", "cold", "warm"):
                    outs[mode] = tmp / f"out-{study}-{r}-{mode}"
                    row = _invoke(study, mode, cache, outs[mode])
                    row["round"] = r + 1
                    rows.append(row)
                    _print(row)
                same = all(_same(outs["no-cache"], outs[m]) for m in ("cold", "warm"))
                for row in rows[-3:]:
                    row["results_identical_to_no_cache"] = same
                print(f"  results of the three bit for bit identical: {same}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    record = {
        "rows": rows,
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
    }
    write(args.out, record)


if __name__ == "__main__":
    main()
