"""``wbjax sweep``: grids over risk level, sensor weights, noise and more, on one machine or Dask.

The configuration (the TOML format, its validation, the cells) is ``wbjax.sweep_config``. Every
grid value is traced data of the one compiled closed loop (``rollout.batch_simulator``) except
``samples`` (I, J), a static shape: a sweep compiles once per distinct ``samples`` value,
whatever its methods and other axes.

**Files** in ``DIR``: ``sweep.json`` (the validated config, written first: the directory's
manifest; another config, or files without it, are refused unless ``force``),
``cells/cell{index}.parquet`` (one summary row per cell, written atomically as soon as the cell
is done), ``results.parquet`` (all finished cells in cell order, rewritten atomically after each
one: the cell's parameters, then :data:`metrics.SUMMARY_COLUMNS` by name), ``timings.json`` and
the figures (``wbjax.figures.sweep``). A crash loses at most the cells in progress; ``resume``
skips every cell whose file exists.

**Distribution**: one task per cell. ``client`` (a ``dask.distributed.Client``: ``--local-cluster
N`` starts N single-threaded worker processes, ``--scheduler ADDRESS`` connects to a running
scheduler whose workers have wbjax installed) runs :func:`run_cell` on the workers; the driver
writes the files. A cell's runs are evaluated by ``study.evaluate`` with the sweep's chunk size,
the same per-run batch layout in every process, so the results equal the single-process ones bit
for bit (tested).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import pandas as pd
from tqdm import tqdm

from wbjax import (
    metrics,
    outputs,
    rollout,
    scenario_build,
    scenario_file,
    scenarios,
    sensors,
    study,
)
from wbjax.config_types import ConfigError
from wbjax.figures.sweep import write_plots
from wbjax.precision import x64_scope
from wbjax.rt.cbf import BarrierParams
from wbjax.sweep_config import (
    DEFAULTS,
    PARAM_COLUMNS,
    SweepSpec,
    cells,
    check_out,
    varied_axes,
)

__all__ = [
    "DEGENERATE_KEY",
    "pending_cells",
    "build_cell",
    "run_cell",
    "run_sweep",
    "run_and_report",
]


DEGENERATE_KEY = "_degenerate"
"""The key of :func:`run_cell`'s row holding ``metrics.degenerate``'s verdict."""


def _cell_file(out: Path, cell: dict) -> Path:
    return out / "cells" / f"cell{cell['cell']:06d}.parquet"


def pending_cells(spec: SweepSpec, out: str | Path) -> list[dict]:
    """The cells of ``spec`` whose file is not in ``out/cells`` yet (what a resume runs)."""
    return [c for c in cells(spec) if not _cell_file(Path(out), c).exists()]


def _config(timing, cell: dict, fast_mpc: bool):
    """A cell's ``RolloutConfig``: its samples; ``rollout.FAST_MPC`` with ``fast_mpc``."""
    config = rollout.RolloutConfig(timing=timing, samples=(cell["samples_i"], cell["samples_j"]))
    return rollout.with_fast_mpc(config, fast_mpc)


def build_cell(cell: dict, n_steps: int = 120, fast_mpc: bool = False):
    """``(scenario, method, config)`` of a cell: the paper scenario with the cell's sensors,
    speeds, detection range and gains; ``rollout.method`` with its weights and eps; the cheaper
    MPC (``rollout.FAST_MPC``) with ``fast_mpc``. A cell of a scenario file
    (``scenario_file``): :func:`build_file_cell`."""
    if cell.get("scenario_file"):
        return build_file_cell(cell, fast_mpc)
    k = cell["scenario"]
    k = int(k) if isinstance(k, str) else k  # a paper cell of a sweep with scenario files
    timing = scenarios.Timing(n_steps=n_steps)
    config = _config(timing, cell, fast_mpc)
    suite = sensors.make_suite(
        sigma_gps=cell["sigma_gps"],
        mu_gps=0.0,
        lidar=(0.0, cell["sigma_lidar"]),
        camera=(0.0, cell["sigma_camera"]),
        v2x=(cell["mu_v2x"], cell["sigma_v2x"]),
        dropout=jnp.asarray([0.0, 0.0, cell["v2x_dropout"]]),
        dtype=jnp.float32,
        gps_tau=cell.get("gps_tau", 0.0),
        rate=jnp.asarray([cell.get(f"rate_{s}", math.inf) for s in sensors.OBSTACLE_SENSORS]),
        latency=jnp.asarray([cell.get(f"latency_{s}", 0.0) for s in sensors.OBSTACLE_SENSORS]),
        relative_frame=bool(cell.get("relative_frame", False)),
    )
    scen = scenarios.paper_scenario(
        k,
        timing=timing,
        mpc_config=config.mpc,
        vru_speed=cell["vru_speed"],
        detect_range=cell["detect_range"],
        barrier=BarrierParams(BarrierParams().clearance, cell["alpha1"], cell["alpha2"]),
        suite=suite,
    )
    weights = (cell["w_lidar"], cell["w_camera"], cell["w_v2x"])
    method = rollout.method(cell["method"], weights=weights, eps=cell["eps"])
    return scen, method, config


def build_file_cell(cell: dict, fast_mpc: bool = False):
    """``(scenario, method, config)`` of a scenario file's cell: the file's scenario
    (``scenario_build.to_scenario``: its road, K obstacles, run length, barrier margins) with
    the cell's sensor noise, V2X dropout and sensor processes (the file's biases and LiDAR and
    camera dropouts kept), detection range and class-K gains; its samples (and
    ``rollout.FAST_MPC`` with ``fast_mpc``); its method."""
    spec = scenario_file.load(cell["scenario_file"])
    scen, timing = scenario_build.to_scenario(spec)
    config = _config(timing, cell, fast_mpc)
    base = scen.suite
    dropout = base.dropout.at[2].set(cell["v2x_dropout"])
    suite = sensors.make_suite(
        sigma_gps=cell["sigma_gps"],
        mu_gps=base.gps.bias,
        lidar=(base.obstacle.bias[0], cell["sigma_lidar"]),
        camera=(base.obstacle.bias[1], cell["sigma_camera"]),
        v2x=(cell["mu_v2x"], cell["sigma_v2x"]),
        dropout=dropout,
        dtype=jnp.float32,
        gps_tau=cell.get("gps_tau", 0.0),
        rate=jnp.asarray([cell.get(f"rate_{s}", math.inf) for s in sensors.OBSTACLE_SENSORS]),
        latency=jnp.asarray([cell.get(f"latency_{s}", 0.0) for s in sensors.OBSTACLE_SENSORS]),
        relative_frame=bool(cell.get("relative_frame", False)),
    )
    f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    scen = scen._replace(
        suite=suite,
        detect_range=f(cell["detect_range"]),
        barrier=scen.barrier._replace(alpha1=f(cell["alpha1"]), alpha2=f(cell["alpha2"])),
    )
    weights = (cell["w_lidar"], cell["w_camera"], cell["w_v2x"])
    method = rollout.method(cell["method"], weights=weights, eps=cell["eps"])
    return scen, method, config


def run_cell(
    cell: dict,
    runs: int,
    seed: int,
    chunk_size: int,
    n_steps: int,
    x64: bool | None = None,
    fast_mpc: bool = False,
    on_chunk: Callable[[int], None] | None = None,
) -> dict:
    """One cell's summary row: its parameters and ``metrics.summarize``'s columns, and under
    :data:`DEGENERATE_KEY` ``metrics.degenerate``'s verdict (None, or why the cell's SR says
    nothing about its filter; printed, not stored in the cell's file).

    Runs on a Dask worker as well as in the driver (``x64``: JAX's x64 mode of the driver; the
    cell runs in a scope of that mode, so that every process runs the same program and none has
    its global setting changed). ``fast_mpc``: the sweep's ``fast_mpc`` (:func:`build_cell`).
    """
    with x64_scope(x64):
        scen, method, config = build_cell(cell, n_steps, fast_mpc)
        frame = study.evaluate(
            scen, method, n_runs=runs, seed=seed, config=config, chunk_size=chunk_size,
            on_chunk=on_chunk,
        )  # fmt: skip
    frame.insert(0, "method", cell["method"])
    frame.insert(0, "scenario", cell["scenario"])
    summary = metrics.summarize(frame).iloc[0].to_dict()
    row = {**cell, **{k: summary[k] for k in metrics.SUMMARY_COLUMNS if k in summary}}
    return {**row, DEGENERATE_KEY: metrics.degenerate(frame)}


# ----------------------------------------------------------------------------- the sweep


def _atomic_parquet(frame, path: Path) -> None:
    outputs.atomic_write(path, lambda tmp: frame.to_parquet(tmp, index=False))


def _column_order(frame):
    summary = [c for c in metrics.SUMMARY_COLUMNS if c not in PARAM_COLUMNS]
    frame = frame.copy()
    for c in summary:  # cells written before a summary column existed
        if c not in frame:
            frame[c] = math.nan
    extra = ["scenario_file"] if "scenario_file" in frame else []  # a sweep with files
    return frame[list(PARAM_COLUMNS) + extra + summary]


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    resume: bool = False,
    force: bool = False,
    client=None,
    progress: Callable[[int], None] | None = None,
    on_cell: Callable[[dict], None] | None = None,
    plots: bool = True,
    log: Callable[[str], None] = print,
):
    """Runs the sweep's missing cells (module docstring) and returns ``results.parquet``'s frame.

    Args:
        spec: the validated sweep.
        out: the output directory (created).
        resume: continue a sweep in ``out`` (same config), skipping the cells already written;
            without it an ``out`` that holds a sweep is refused.
        force: replace whatever ``out`` holds (swapped out in one step, ``outputs.replace_dir``).
        client: a ``dask.distributed.Client`` to run the cells on (None: this process).
        progress: called with a number of finished runs (a progress bar's ``update``).
        on_cell: called with each finished cell's row.
        plots: write the figures at the end.

    Raises:
        ConfigError: ``out`` holds another sweep (or files but no readable ``sweep.json``), or
            this sweep without ``resume``.
    """
    out = Path(out)
    config = spec.to_json()
    check_out(spec, out, resume=resume, force=force)
    manifest = {"config": config, "hash": _hash(config)}
    if force or not (out / "sweep.json").exists():
        outputs.start(out, "sweep.json", manifest, force=force)
    (out / "cells").mkdir(exist_ok=True)
    todo = cells(spec)
    rows = {c["cell"]: None for c in todo}
    for c in todo:
        path = _cell_file(out, c)
        if path.exists():  # (a cell written before a parameter column existed: its defaults)
            rows[c["cell"]] = {**c, **pd.read_parquet(path).iloc[0].to_dict()}
    pending = [c for c in todo if rows[c["cell"]] is None]
    if resume and len(pending) < len(todo):
        log(f"resume: {len(todo) - len(pending)} of {len(todo)} cells already written")

    x64 = bool(jax.config.jax_enable_x64)
    t0 = time.perf_counter()
    done_now = 0
    finish_s = []

    degenerate = {}

    def finish(cell: dict, row: dict) -> None:
        nonlocal done_now
        finish_s.append(time.perf_counter() - t0)
        reason = row.pop(DEGENERATE_KEY, None)
        if reason:
            degenerate[cell["cell"]] = reason
            log(f"warning: cell {cell['cell']} is degenerate: {reason}")
        _atomic_parquet(pd.DataFrame([row]), _cell_file(out, cell))
        rows[cell["cell"]] = row
        finished = [r for r in rows.values() if r is not None]
        _atomic_parquet(_column_order(pd.DataFrame(finished)), out / "results.parquet")
        done_now += 1
        if on_cell is not None:
            on_cell(row)
        outputs.kill_point("sweep-cell")  # (the crash tests: WBJAX_KILL_AT=sweep-cell:N)

    args = (spec.runs, spec.seed, spec.chunk_size, spec.n_steps, x64, spec.fast_mpc)
    if client is None:
        for cell in pending:
            finish(cell, run_cell(cell, *args, on_chunk=progress))
    else:
        from dask.distributed import as_completed

        futures = {client.submit(run_cell, c, *args, pure=False): c for c in pending}
        for fut in as_completed(futures):
            row = fut.result()
            finish(futures[fut], row)
            if progress is not None:
                progress(spec.runs)
    wall = time.perf_counter() - t0
    results = _column_order(pd.DataFrame([rows[c["cell"]] for c in todo]))
    _atomic_parquet(results, out / "results.parquet")
    timing = {
        "cells_run": len(pending),
        "cells_total": len(todo),
        "runs_per_cell": spec.runs,
        "wall_s": wall,
        "cells_per_minute": 60.0 * len(pending) / wall if pending and wall > 0 else None,
        "workers": None if client is None else len(client.scheduler_info()["workers"]),
        "cell_finish_s": finish_s,
        "jax": jax.__version__,
        "degenerate_cells": {str(k): v for k, v in sorted(degenerate.items())},
    }
    outputs.atomic_write_json(out / "timings.json", timing)
    if plots:
        for path in write_plots(results, out):
            log(f"wrote {path}")
    return results


def _hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- the command


def run_and_report(
    spec: SweepSpec,
    out: str | Path,
    *,
    source: str | Path = "sweep",
    resume: bool = False,
    force: bool = False,
    scheduler: str | None = None,
    local_cluster: int | None = None,
    plots: bool = True,
    progress: bool = True,
):
    """``wbjax sweep``: run ``spec`` into ``out`` (in this process, on a local Dask cluster of
    ``local_cluster`` workers, or on the scheduler at ``scheduler``) with a progress bar, and
    print the results table; returns the results frame.

    Args:
        spec: the sweep (``sweep_config.load_config``).
        out: the output directory.
        source: where the spec came from (its file), for the messages.

    Raises:
        ConfigError: an ``out`` holding another sweep, an unreachable scheduler.
    """
    out = Path(out)
    check_out(spec, out, resume=resume, force=force)  # before connecting to a cluster
    n_cells = len(cells(spec))
    samples = {v for k, vs in spec.grid if k == "samples" for v in vs} or {DEFAULTS["samples"]}
    n_scen = len(spec.scenarios) + len(spec.scenario_files)
    print(
        f"sweep {source}: {n_cells} cells ({n_scen} scenarios x "
        f"{len(spec.methods)} methods x {n_cells // (n_scen * len(spec.methods))} "
        f"grid points), {spec.runs} runs per cell, seed {spec.seed}"
        f"{'; the cheaper MPC (fast_mpc)' if spec.fast_mpc else ''}; compiles the closed loop "
        f"{len(samples)} time(s) per process (~20 s each) -> {out}",
        flush=True,
    )
    client = cluster = None
    if scheduler or local_cluster:
        from dask.distributed import Client, LocalCluster

        if local_cluster:
            cluster = LocalCluster(
                n_workers=local_cluster, threads_per_worker=1, processes=True,
                dashboard_address=None, memory_limit=0,
            )  # fmt: skip
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler)
            except (OSError, ValueError, TimeoutError) as e:
                raise ConfigError(
                    f"cannot connect to the Dask scheduler {scheduler!r}: {e}"
                ) from None
        n_workers = len(client.scheduler_info()["workers"])
        print(f"dask: {n_workers} workers at {client.scheduler.address}")
        if n_workers == 0:
            print("dask: the scheduler has no workers yet; the cells wait until workers join")
    n_done = n_cells - len(pending_cells(spec, out)) if resume and not force else 0
    done = {"cells": n_done}
    try:
        with tqdm(
            total=(n_cells - n_done) * spec.runs, unit="run", disable=not progress,
            smoothing=0.1, postfix=f"cells {n_done}/{n_cells}",
        ) as bar:  # fmt: skip

            def on_cell(row):
                done["cells"] += 1
                bar.set_postfix_str(f"cells {done['cells']}/{n_cells}")

            results = run_sweep(
                spec, out, resume=resume, force=force, client=client, progress=bar.update,
                on_cell=on_cell, plots=plots, log=tqdm.write,
            )  # fmt: skip
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    varied = varied_axes(results)
    show = ["scenario", "method", *varied, "runs", "success_rate", "sr_ci_low", "sr_ci_high"]
    show += ["mdp_m", "infeasible_steps"]
    print(results[show].to_string(index=False, float_format=lambda x: f"{x:.4g}"))
    timing = json.loads((out / "timings.json").read_text())
    for cell, reason in timing["degenerate_cells"].items():
        print(f"warning: cell {cell} is degenerate (its SR is not the filter's): {reason}")
    if timing["cells_per_minute"]:
        print(f"{timing['cells_run']} cells in {timing['wall_s']:.1f} s: "
              f"{timing['cells_per_minute']:.2f} cells/min")  # fmt: skip
    print(f"wrote {out / 'results.parquet'}")
    sys.stdout.flush()
    return results
