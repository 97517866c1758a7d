"""Monte Carlo studies: batches of closed-loop runs, chunked, sharded, written as they finish.

``evaluate`` runs ``n_runs`` keys of one (scenario, method) cell through the cached compiled batch
(``rollout.batch_simulator``) in chunks of ``chunk_size`` runs, so memory stays bounded whatever
the run count. With several local JAX devices each device gets ``chunk_size`` runs of a chunk
(data parallel, the same per-device layout as one device, so the results do not depend on the
device count, to the last bit, for a given ``chunk_size``). Run r always has the key
``fold_in(PRNGKey(seed), r)``: the same for every method and scenario (common random numbers).

``reproduce`` is the paper's study (``wbjax reproduce``): the three scenarios times the paper's
three methods plus ``none``, each cell's per-run figures appended to ``DIR/cells/`` as soon as the
cell is done, and ``summary.csv`` rewritten after every cell, so an interrupted study keeps what
it computed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from wbjax import metrics, rollout, scenarios

__all__ = [
    "evaluate",
    "record_runs",
    "StudySpec",
    "reproduce",
    "REPRODUCE_METHODS",
]

REPRODUCE_METHODS = ("none", *rollout.PAPER_METHODS)


def _device_sharding():
    devices = jax.local_devices()
    if len(devices) == 1:
        return None, 1
    mesh = jax.sharding.Mesh(np.array(devices), ("runs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs")), len(devices)


def evaluate(
    scenario: scenarios.Scenario,
    method: rollout.Method,
    *,
    n_runs: int,
    seed: int = 0,
    config: rollout.RolloutConfig = rollout.DEFAULT_ROLLOUT,
    controller: rollout.Controller = rollout.DEFAULT_CONTROLLER,
    chunk_size: int = 2048,
    first_run: int = 0,
    on_chunk: Callable[[int], None] | None = None,
) -> pd.DataFrame:
    """Per-run figures of runs ``first_run .. first_run + n_runs - 1`` (one row per run).

    Args:
        scenario, method: the cell (traced data: no recompilation across cells).
        n_runs: number of runs.
        seed: study seed; run r's key is ``fold_in(PRNGKey(seed), r)``.
        config: static rollout settings (``record`` must be False here).
        controller: traced controller settings.
        chunk_size: runs per compiled call and device (the batch layout: results are bit-for-bit
            reproducible for a given chunk_size, whatever the device count).
        first_run: index of the first run (to extend a study or split it into tasks).
        on_chunk: called with the number of runs finished after each chunk (progress bars).

    Returns:
        DataFrame with ``run`` and the :class:`rollout.RunMetrics` fields.
    """
    if n_runs < 1:
        raise ValueError(f"n_runs must be >= 1, got {n_runs}")
    if config.record:
        raise ValueError("evaluate() summarises runs; use record_runs() for trajectories")
    sharding, n_dev = _device_sharding()
    # Each device gets chunk_size runs: the same per-device batch shape, and the same position
    # of run r in it (r mod chunk_size), as a single device, so the results are bit-identical.
    # (XLA vectorises reductions by batch shape, so a run's last bits depend on the shape.)
    chunk = max(1, min(chunk_size, n_runs)) * n_dev
    batch = rollout.batch_simulator(config)
    parts = []
    for start in range(first_run, first_run + n_runs, chunk):
        count = min(chunk, first_run + n_runs - start)
        keys = rollout.run_keys(seed, chunk, start)  # full chunk: one compiled shape
        if sharding is not None:
            keys = jax.device_put(keys, sharding)
        out = jax.device_get(batch(scenario, method, keys, controller))
        part = {f: np.asarray(v)[:count] for f, v in out._asdict().items()}
        part["run"] = np.arange(start, start + count)
        parts.append(pd.DataFrame(part))
        if on_chunk is not None:
            on_chunk(count)
    frame = pd.concat(parts, ignore_index=True)
    return frame[["run", *rollout.RunMetrics._fields]]


def record_runs(
    scenario: scenarios.Scenario,
    method: rollout.Method,
    runs: Sequence[int],
    *,
    seed: int = 0,
    config: rollout.RolloutConfig = rollout.DEFAULT_ROLLOUT,
    controller: rollout.Controller = rollout.DEFAULT_CONTROLLER,
) -> tuple[rollout.RunMetrics, rollout.Trajectory]:
    """Full trajectories of the given run indices (same keys, hence the same runs as evaluate)."""
    config = config._replace(record=True)
    base = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda r: jax.random.fold_in(base, r))(jnp.asarray(list(runs)))
    out = rollout.batch_simulator(config)(scenario, method, keys, controller)
    return jax.device_get(out)


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """What ``wbjax reproduce`` runs (validated at construction).

    Attributes:
        runs: runs per (scenario, method) cell.
        seed: study seed.
        scenarios: paper scenario numbers.
        methods: method names (:data:`rollout.METHODS`).
        detect_range: late detection range in metres (inf: the paper's setting).
        nominal_fallback: keep u_nom when the filter is infeasible (instead of least violation).
        chunk_size: runs per compiled call.
        trajectories: runs recorded per scenario for the trajectory figure.
    """

    runs: int = 1000
    seed: int = 0
    scenarios: tuple[int, ...] = scenarios.PAPER_SCENARIOS
    methods: tuple[str, ...] = REPRODUCE_METHODS
    detect_range: float = math.inf
    nominal_fallback: bool = False
    chunk_size: int = 2048
    trajectories: int = 8

    def __post_init__(self):
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        bad = [k for k in self.scenarios if k not in scenarios.PAPER_SCENARIOS]
        if bad or not self.scenarios:
            raise ValueError(f"scenarios must be a non-empty subset of (1, 2, 3), got {bad}")
        unknown = [m for m in self.methods if m not in rollout.METHODS]
        if unknown or not self.methods:
            raise ValueError(f"unknown methods {unknown}; choose from {list(rollout.METHODS)}")
        if not self.detect_range > 0:
            raise ValueError(f"detect_range must be > 0 m, got {self.detect_range}")
        if self.chunk_size < 1 or self.trajectories < 0:
            raise ValueError("chunk_size must be >= 1 and trajectories >= 0")


def _cell_path(out: Path, k: int, name: str) -> Path:
    return out / "cells" / f"scenario{k}_{name}.parquet"


def reproduce(
    spec: StudySpec,
    out: Path,
    *,
    progress: Callable[[int], None] | None = None,
    log: Callable[[str], None] = print,
) -> pd.DataFrame:
    """Runs the study, writing ``out/cells/*.parquet`` as cells finish, then ``runs.parquet``,
    ``summary.csv``, ``study.json`` (spec, timings, versions) and the trajectory figures.

    Returns:
        The summary DataFrame (one row per cell, :data:`metrics.SUMMARY_COLUMNS`).
    """
    out = Path(out)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    controller = rollout.DEFAULT_CONTROLLER._replace(nominal_fallback=spec.nominal_fallback)
    frames, timings = [], {}
    for k in spec.scenarios:
        scen = scenarios.paper_scenario(k, detect_range=spec.detect_range)
        for name in spec.methods:
            t0 = time.perf_counter()
            runs = evaluate(
                scen,
                rollout.method(name),
                n_runs=spec.runs,
                seed=spec.seed,
                controller=controller,
                chunk_size=spec.chunk_size,
                on_chunk=progress,
            )
            timings[f"scenario{k}/{name}"] = time.perf_counter() - t0
            runs.insert(0, "method", name)
            runs.insert(0, "scenario", k)
            runs.to_parquet(_cell_path(out, k, name), index=False)
            frames.append(runs)
            metrics.summarize(pd.concat(frames, ignore_index=True)).to_csv(
                out / "summary.csv", index=False
            )
    all_runs = pd.concat(frames, ignore_index=True)
    all_runs.to_parquet(out / "runs.parquet", index=False)
    summary = metrics.summarize(all_runs)
    summary.to_csv(out / "summary.csv", index=False)
    figures = []
    if spec.trajectories:
        from wbjax import plots  # matplotlib only when figures are asked for

        for k in spec.scenarios:
            scen = scenarios.paper_scenario(k, detect_range=spec.detect_range)
            path = out / f"trajectories_scenario{k}.png"
            runs = range(spec.trajectories)
            recorded = {
                name: record_runs(
                    scen, rollout.method(name), runs, seed=spec.seed, controller=controller
                )
                for name in plots.COMPARED
            }
            plots.trajectories(scen, k, recorded, path)
            figures.append(path.name)
    meta = {
        "spec": {**dataclasses.asdict(spec), "detect_range": str(spec.detect_range)},
        "seconds_per_cell": timings,
        "figures": figures,
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.local_devices()],
    }
    (out / "study.json").write_text(json.dumps(meta, indent=2))
    return summary
