"""``wbjax sweep``: grids over risk level, sensor weights, noise and more, on one machine or Dask.

A sweep is a TOML file (documented with examples in ``sweeps/README.md``)::

    [sweep]
    scenarios = [2, 3]                   # the paper's scenarios (sensor presets)
    methods = ["WB-CVaR-CBF", "WB-Gauss-CBF"]
    runs = 1000                          # runs per cell
    seed = 0                             # optional (0); run r's key is fold_in(PRNGKey(seed), r)
    # optional: chunk_size = 2048 (runs per compiled call), n_steps = 120 (control steps per run)

    [grid]                               # any of GRID_KEYS; the grid is the Cartesian product
    eps = [0.01, 0.05, 0.1]
    weights = [[0.4, 0.4, 0.2], [0.6, 0.3, 0.1]]

The cells are ``scenarios x methods x grid`` (in that nesting order, grid axes in
:data:`GRID_KEYS` order). A parameter the grid leaves out keeps its default (:data:`DEFAULTS`, or
the scenario preset's value for the sensor noise). Every grid value is traced data of the one
compiled closed loop (``rollout.batch_simulator``) except ``samples`` (I, J), a static shape:
a sweep compiles once per distinct ``samples`` value, whatever its methods and other axes.

**Files** in ``DIR``: ``cells/cell{index}.parquet`` (one summary row per cell, written atomically
as soon as the cell is done), ``results.parquet`` (all finished cells in cell order, rewritten
atomically after each one: the cell's parameters, then :data:`metrics.SUMMARY_COLUMNS` by name),
``sweep.json`` (the validated config; ``--resume`` refuses a different one), ``timings.json`` and
the figures (:func:`write_plots`). A crash loses at most the cells in progress; ``--resume``
skips every cell whose file exists.

**Distribution**: one task per cell. ``client`` (a ``dask.distributed.Client``: ``--local-cluster
N`` starts N single-threaded worker processes, ``--scheduler ADDRESS`` connects to a running
scheduler whose workers have wbjax installed) runs :func:`run_cell` on the workers; the driver
writes the files. A cell's runs are evaluated by ``study.evaluate`` with the sweep's chunk size,
the same per-run batch layout in every process, so the results equal the single-process ones bit
for bit (tested).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from wbjax import config_types, outputs
from wbjax.config_types import ConfigError, read_text

__all__ = [
    "GRID_KEYS",
    "DEFAULTS",
    "PARAM_COLUMNS",
    "SweepSpec",
    "parse_config",
    "load_config",
    "cells",
    "pending_cells",
    "build_cell",
    "run_cell",
    "run_sweep",
    "write_plots",
    "run_and_report",
]

GRID_KEYS = (
    "eps",
    "weights",
    "sigma_gps",
    "sigma_lidar",
    "sigma_camera",
    "sigma_v2x",
    "mu_v2x",
    "samples",
    "vru_speed",
    "detect_range",
    "cbf_gains",
    "v2x_dropout",
)
"""The ``[grid]`` keys, in the order the cells nest."""

DEFAULTS: dict[str, Any] = {
    "eps": 0.05,
    "weights": (0.4, 0.4, 0.2),
    "samples": (10, 10),
    "vru_speed": 4.5,
    "detect_range": math.inf,
    "cbf_gains": (1.0, 1.0),
    "v2x_dropout": 0.0,
}
"""Values of the axes a grid leaves out; the sensor axes default to the scenario's preset."""

_SWEEP_KEYS = {"scenarios", "methods", "runs", "seed", "chunk_size", "n_steps"}

PARAM_COLUMNS = (
    "cell",
    "scenario",
    "method",
    "eps",
    "w_lidar",
    "w_camera",
    "w_v2x",
    "sigma_gps",
    "sigma_lidar",
    "sigma_camera",
    "sigma_v2x",
    "mu_v2x",
    "samples_i",
    "samples_j",
    "vru_speed",
    "detect_range",
    "alpha1",
    "alpha2",
    "v2x_dropout",
)
"""The parameter columns of ``results.parquet`` (every cell's full parameter set)."""

# the presets' sensor values (mirrors wbjax.sensors' presets; checked against them in the tests)
_PRESET_SENSORS = {
    1: dict(sigma_gps=0.1, sigma_lidar=0.1, sigma_camera=0.2, sigma_v2x=1.0, mu_v2x=0.0),
    2: dict(sigma_gps=0.5, sigma_lidar=0.1, sigma_camera=0.2, sigma_v2x=1.0, mu_v2x=0.0),
    3: dict(sigma_gps=0.5, sigma_lidar=0.1, sigma_camera=0.2, sigma_v2x=1.0, mu_v2x=-1.0),
}


# ----------------------------------------------------------------------------- validation


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _number(key: str, x, *, lo=None, hi=None, lo_open=True, hi_open=True, finite=True) -> float:
    """A grid value: ``config_types.number`` within the bounds, and a float32 number."""
    if not _is_number(x):  # (TOML: a string "0.1" is not a number here)
        raise ConfigError(f"[grid] {key}: expected a number, got {x!r}")
    try:
        v = config_types.number(x, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open,
                                allow_inf=not finite)  # fmt: skip
        return config_types.float32(v)
    except ConfigError as e:
        raise ConfigError(f"[grid] {key}: {e}") from None


def _value(key: str, x):
    """One validated grid value (a float, or a tuple for the list-valued axes)."""
    if key == "eps":
        return _number(key, x, lo=0.0, hi=1.0)
    if key in ("sigma_gps", "sigma_lidar", "sigma_camera", "sigma_v2x", "vru_speed"):
        return _number(key, x, lo=0.0)
    if key == "mu_v2x":
        return _number(key, x)
    if key == "detect_range":
        return _number(key, x, lo=0.0, finite=False)
    if key == "v2x_dropout":
        return _number(key, x, lo=0.0, hi=1.0, lo_open=False)
    if key == "weights":
        if not isinstance(x, list):
            raise ConfigError(f"[grid] weights: each entry must be a list [lidar, camera, v2x], "
                              f"got {x!r}")  # fmt: skip
        try:
            return config_types.sensor_weights(x)
        except ConfigError as e:
            raise ConfigError(f"[grid] weights: {e}") from None
    if key == "samples":
        ok = isinstance(x, list) and len(x) == 2
        if not ok or not all(isinstance(n, int) and not isinstance(n, bool) for n in x):
            raise ConfigError(f"[grid] samples: each entry must be 2 integers [I, J], got {x!r}")
        if min(x) < 1:
            raise ConfigError(f"[grid] samples: {x!r} must be >= 1")
        return (int(x[0]), int(x[1]))
    if key == "cbf_gains":
        if not isinstance(x, list) or len(x) != 2 or not all(_is_number(a) for a in x):
            raise ConfigError(
                f"[grid] cbf_gains: each entry must be 2 numbers [alpha1, alpha2] (1/s), got {x!r}"
            )
        return (_number("cbf_gains", x[0], lo=0.0), _number("cbf_gains", x[1], lo=0.0))
    raise AssertionError(key)


def _int(table: str, key: str, x, lo: int) -> int:
    if not isinstance(x, int) or isinstance(x, bool):
        raise ConfigError(f"[{table}] {key}: expected an integer, got {x!r}")
    if x < lo:
        raise ConfigError(f"[{table}] {key}: must be >= {lo}, got {x}")
    return x


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A validated sweep (see the module docstring); build it with :func:`parse_config`.

    Attributes:
        scenarios: paper scenarios.
        methods: ``rollout.METHODS`` names.
        runs: runs per cell.
        seed: sweep seed.
        grid: ``((key, values), ...)`` in :data:`GRID_KEYS` order, only the keys given.
        chunk_size: runs per compiled call (the batch layout; keep it to compare runs).
        n_steps: control steps per run (120: the paper scenario's 6 s).
    """

    scenarios: tuple[int, ...]
    methods: tuple[str, ...]
    runs: int
    seed: int = 0
    grid: tuple[tuple[str, tuple], ...] = ()
    chunk_size: int = 2048
    n_steps: int = 120

    def to_json(self) -> dict:
        """A JSON-able dict (inf as the string "inf"), for sweep.json and resume checks."""

        def enc(v):
            if isinstance(v, tuple):
                return [enc(x) for x in v]
            return "inf" if isinstance(v, float) and math.isinf(v) else v

        d = dataclasses.asdict(self)
        d["grid"] = {k: enc(vs) for k, vs in self.grid}
        return {k: enc(v) if k != "grid" else v for k, v in d.items()}


def parse_config(data: dict) -> SweepSpec:
    """Validates a parsed TOML document (see the module docstring).

    Raises:
        ConfigError: naming the table and key at fault (unknown key, wrong type, value out of
            range, empty list, duplicate value).
    """
    from wbjax import rollout  # light: no compilation

    unknown = sorted(set(data) - {"sweep", "grid"})
    if unknown:
        raise ConfigError(f"unknown table(s) {unknown}; a sweep has [sweep] and [grid]")
    if "sweep" not in data or not isinstance(data["sweep"], dict):
        raise ConfigError("missing the [sweep] table (scenarios, methods, runs)")
    sw = data["sweep"]
    bad = sorted(set(sw) - _SWEEP_KEYS)
    if bad:
        raise ConfigError(f"[sweep]: unknown key(s) {bad}; allowed: {sorted(_SWEEP_KEYS)}")
    for key in ("scenarios", "methods", "runs"):
        if key not in sw:
            raise ConfigError(f"[sweep]: missing {key!r}")
    scen = sw["scenarios"]
    if not isinstance(scen, list) or not scen:
        raise ConfigError(f"[sweep] scenarios: expected a non-empty list of 1, 2, 3, got {scen!r}")
    if any(s not in (1, 2, 3) or isinstance(s, bool) for s in scen) or len(set(scen)) < len(scen):
        raise ConfigError(f"[sweep] scenarios: 1, 2 and/or 3 without repeats, got {scen!r}")
    meth = sw["methods"]
    if not isinstance(meth, list) or not meth or not all(isinstance(m, str) for m in meth):
        raise ConfigError(f"[sweep] methods: expected a non-empty list of names, got {meth!r}")
    wrong = [m for m in meth if m not in rollout.METHODS]
    if wrong:
        raise ConfigError(f"[sweep] methods: unknown {wrong}; choose from {list(rollout.METHODS)}")
    if len(set(meth)) < len(meth):
        raise ConfigError(f"[sweep] methods: repeated names in {meth}")
    seed = sw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**31:
        raise ConfigError(f"[sweep] seed: expected an integer in [0, 2^31), got {seed!r}")
    grid_in = data.get("grid", {})
    if not isinstance(grid_in, dict):
        raise ConfigError("[grid] must be a table")
    bad = sorted(set(grid_in) - set(GRID_KEYS))
    if bad:
        raise ConfigError(f"[grid]: unknown key(s) {bad}; allowed: {list(GRID_KEYS)}")
    grid = []
    for key in GRID_KEYS:
        if key not in grid_in:
            continue
        values = grid_in[key]
        if not isinstance(values, list) or not values:
            raise ConfigError(f"[grid] {key}: expected a non-empty list of values, got {values!r}")
        if key in ("weights", "samples", "cbf_gains") and not isinstance(values[0], list):
            raise ConfigError(f"[grid] {key}: expected a list of lists, e.g. {key} = [[...], ...]")
        parsed = tuple(_value(key, v) for v in values)
        if len(set(parsed)) < len(parsed):
            raise ConfigError(f"[grid] {key}: repeated values in {values}")
        grid.append((key, parsed))
    return SweepSpec(
        scenarios=tuple(scen),
        methods=tuple(meth),
        runs=_int("sweep", "runs", sw["runs"], 1),
        seed=seed,
        grid=tuple(grid),
        chunk_size=_int("sweep", "chunk_size", sw.get("chunk_size", 2048), 1),
        n_steps=_int("sweep", "n_steps", sw.get("n_steps", 120), 2),
    )


def load_config(path: str | Path) -> SweepSpec:
    """Reads and validates a sweep TOML file.

    Raises:
        ConfigError: on a missing or non-UTF-8 file, a TOML syntax error or an invalid config.
    """
    path = Path(path)
    text = read_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    try:
        return parse_config(data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


# ----------------------------------------------------------------------------- cells


def cells(spec: SweepSpec) -> list[dict]:
    """Every cell's full parameter set (:data:`PARAM_COLUMNS`), in cell order."""
    axes = [vs for _, vs in spec.grid]
    names = [k for k, _ in spec.grid]
    out = []
    for k, name in itertools.product(spec.scenarios, spec.methods):
        for combo in itertools.product(*axes):
            p = {**DEFAULTS, **_PRESET_SENSORS[k], **dict(zip(names, combo, strict=True))}
            w, (i, j), (a1, a2) = p["weights"], p["samples"], p["cbf_gains"]
            out.append(
                {
                    "cell": len(out),
                    "scenario": k,
                    "method": name,
                    "eps": p["eps"],
                    "w_lidar": w[0],
                    "w_camera": w[1],
                    "w_v2x": w[2],
                    "sigma_gps": p["sigma_gps"],
                    "sigma_lidar": p["sigma_lidar"],
                    "sigma_camera": p["sigma_camera"],
                    "sigma_v2x": p["sigma_v2x"],
                    "mu_v2x": p["mu_v2x"],
                    "samples_i": i,
                    "samples_j": j,
                    "vru_speed": p["vru_speed"],
                    "detect_range": p["detect_range"],
                    "alpha1": a1,
                    "alpha2": a2,
                    "v2x_dropout": p["v2x_dropout"],
                }
            )
    return out


DEGENERATE_KEY = "_degenerate"
"""The key of :func:`run_cell`'s row holding ``metrics.degenerate``'s verdict."""


def _cell_file(out: Path, cell: dict) -> Path:
    return out / "cells" / f"cell{cell['cell']:06d}.parquet"


def pending_cells(spec: SweepSpec, out: str | Path) -> list[dict]:
    """The cells of ``spec`` whose file is not in ``out/cells`` yet (what a resume runs)."""
    return [c for c in cells(spec) if not _cell_file(Path(out), c).exists()]


def build_cell(cell: dict, n_steps: int = 120):
    """``(scenario, method, config)`` of a cell: the paper scenario with the cell's sensors,
    speeds, detection range and gains; ``rollout.method`` with its weights and eps."""
    import jax.numpy as jnp

    from wbjax import rollout, scenarios, sensors
    from wbjax.rt.cbf import BarrierParams

    k = cell["scenario"]
    timing = scenarios.Timing(n_steps=n_steps)
    config = rollout.RolloutConfig(timing=timing, samples=(cell["samples_i"], cell["samples_j"]))
    suite = sensors.make_suite(
        sigma_gps=cell["sigma_gps"],
        mu_gps=0.0,
        lidar=(0.0, cell["sigma_lidar"]),
        camera=(0.0, cell["sigma_camera"]),
        v2x=(cell["mu_v2x"], cell["sigma_v2x"]),
        dropout=jnp.asarray([0.0, 0.0, cell["v2x_dropout"]]),
        dtype=jnp.float32,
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


def run_cell(
    cell: dict,
    runs: int,
    seed: int,
    chunk_size: int,
    n_steps: int,
    x64: bool | None = None,
    on_chunk: Callable[[int], None] | None = None,
) -> dict:
    """One cell's summary row: its parameters and ``metrics.summarize``'s columns, and under
    :data:`DEGENERATE_KEY` ``metrics.degenerate``'s verdict (None, or why the cell's SR says
    nothing about its filter; printed, not stored in the cell's file).

    Runs on a Dask worker as well as in the driver (``x64``: JAX's x64 mode of the driver; the
    cell runs in a scope of that mode, so that every process runs the same program and none has
    its global setting changed).
    """
    from wbjax import metrics, study
    from wbjax.precision import x64_scope

    with x64_scope(x64):
        scen, method, config = build_cell(cell, n_steps)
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
    from wbjax import metrics

    summary = [c for c in metrics.SUMMARY_COLUMNS if c not in PARAM_COLUMNS]
    return frame[list(PARAM_COLUMNS) + summary]


def check_out(spec: SweepSpec, out: str | Path, *, resume: bool = False, force: bool = False):
    """Whether :func:`run_sweep` may write ``spec`` into ``out`` (``wbjax.outputs.claim``).

    Raises:
        ConfigError: ``out`` holds another sweep, files without ``sweep.json`` (stray cells of
            some other run: never reused), an unreadable ``sweep.json``, or this sweep without
            ``resume``.
    """
    return outputs.claim(out, "sweep.json", spec.to_json(), resume=resume, force=force,
                         what="sweep")  # fmt: skip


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
    import pandas as pd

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
        if path.exists():
            rows[c["cell"]] = pd.read_parquet(path).iloc[0].to_dict()
    pending = [c for c in todo if rows[c["cell"]] is None]
    if resume and len(pending) < len(todo):
        log(f"resume: {len(todo) - len(pending)} of {len(todo)} cells already written")

    import jax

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

    args = (spec.runs, spec.seed, spec.chunk_size, spec.n_steps, x64)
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


# ----------------------------------------------------------------------------- figures

_AXIS_LABELS = {
    "eps": "risk level eps",
    "sigma_gps": "GPS std (m)",
    "sigma_lidar": "LiDAR std (m)",
    "sigma_camera": "camera std (m)",
    "sigma_v2x": "V2X std (m)",
    "mu_v2x": "V2X bias, both axes (m)",
    "vru_speed": "VRU speed (m/s)",
    "detect_range": "detection range (m)",
    "v2x_dropout": "V2X dropout probability",
    "alpha1": "CBF gain alpha1 (1/s)",
    "alpha2": "CBF gain alpha2 (1/s)",
    "samples_i": "AV samples I",
    "samples_j": "obstacle samples J",
}


def _varied(results) -> list[str]:
    """The swept parameters: those that take several values within a scenario (the presets'
    differences between scenarios are not axes)."""
    cols = [c for c in PARAM_COLUMNS if c not in ("cell", "scenario", "method")]
    counts = results.groupby("scenario", sort=False)[cols].nunique().max()
    return [c for c in cols if counts[c] > 1]


def _mdp_band(group):
    import numpy as np

    n_ok = np.maximum(np.round(group["success_rate"] * group["runs"]), 1.0)
    half = 1.959963984540054 * group["mdp_std_m"].fillna(0.0) / np.sqrt(n_ok)
    return group["mdp_m"] - half, group["mdp_m"] + half


def _line_label(method: str, row, others: Sequence[str]) -> str:
    extra = ", ".join(f"{c}={row[c]:g}" for c in others)
    return f"{method} ({extra})" if extra else method


def write_plots(results, out: str | Path) -> list[Path]:
    """The sweep's figures in ``out`` (PNG); returns their paths.

    * ``sr_mdp_vs_{axis}.png`` for each swept scalar axis (eps, noise levels, V2X bias and
      dropout, speeds, ranges, gains): per scenario, SR with its 95% Wilson band and MDP with the
      95% interval of its mean, one line per method and combination of the other swept axes;
    * ``sr_simplex_scenario{k}.png`` when the weights are swept: SR (top) and MDP (bottom) over
      the weight simplex, one triangle per method (averaged over any other swept axes).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out = Path(out)
    varied = _varied(results)
    weight_cols = ("w_lidar", "w_camera", "w_v2x")
    scalar_axes = [c for c in varied if c not in weight_cols]
    paths = []
    scen = list(dict.fromkeys(results["scenario"]))
    for axis in scalar_axes:
        others = [c for c in varied if c != axis]
        fig, axes = plt.subplots(
            2, len(scen), figsize=(5.5 * len(scen), 7.5), squeeze=False, sharex=True
        )
        for j, k in enumerate(scen):
            sub = results[results["scenario"] == k]
            for key, g in sub.groupby(["method", *others], sort=False):
                key = key if isinstance(key, tuple) else (key,)
                g = g.sort_values(axis)
                label = _line_label(key[0], g.iloc[0], others)
                x = g[axis].to_numpy(float)
                (line,) = axes[0, j].plot(x, 100 * g["success_rate"], marker="o", ms=3, label=label)
                axes[0, j].fill_between(
                    x, 100 * g["sr_ci_low"], 100 * g["sr_ci_high"], color=line.get_color(),
                    alpha=0.2, lw=0,
                )  # fmt: skip
                lo, hi = _mdp_band(g)
                axes[1, j].plot(x, g["mdp_m"], marker="o", ms=3, color=line.get_color())
                axes[1, j].fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
            axes[0, j].set_title(f"scenario {k}, {int(sub['runs'].iloc[0])} runs per point")
            axes[0, j].set_ylabel("success rate (%), 95% Wilson band")
            axes[1, j].set_ylabel("MDP (m), 95% interval of the mean")
            axes[1, j].set_xlabel(_AXIS_LABELS.get(axis, axis))
            if axis in ("eps", "detect_range") and np.all(sub[axis] > 0):
                axes[1, j].set_xscale("log")
            axes[0, j].grid(alpha=0.3)
            axes[1, j].grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        path = out / f"sr_mdp_vs_{axis}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    if any(c in varied for c in weight_cols):
        for k in scen:
            sub = results[results["scenario"] == k]
            methods = list(dict.fromkeys(sub["method"]))
            fig, axes = plt.subplots(
                2, len(methods), figsize=(4.8 * len(methods), 8.4), squeeze=False
            )
            for j, name in enumerate(methods):
                g = sub[sub["method"] == name].groupby(list(weight_cols), as_index=False)
                g = g[["success_rate", "mdp_m"]].mean()
                x = g["w_camera"] + 0.5 * g["w_v2x"]
                y = g["w_v2x"] * math.sqrt(3) / 2
                for i, (col, scale, label) in enumerate(
                    (("success_rate", 100.0, "SR (%)"), ("mdp_m", 1.0, "MDP (m)"))
                ):
                    ax = axes[i, j]
                    values = scale * g[col]
                    # SR on one scale for all methods; MDP on each method's own range
                    ref = sub[col] if col == "success_rate" else g[col]
                    lo, hi = scale * np.nanmin(ref), scale * np.nanmax(ref)
                    if not hi > lo:  # one value everywhere: a unit range (SR capped at 100%)
                        lo, hi = (lo - 1, hi) if col == "success_rate" else (lo - 0.5, hi + 0.5)
                    sc = ax.scatter(
                        x, y, c=values, cmap="viridis", s=140, marker="h", vmin=lo, vmax=hi
                    )
                    ax.plot([0, 1, 0.5, 0], [0, 0, math.sqrt(3) / 2, 0], color="0.4", lw=0.8)
                    ax.text(0.0, -0.07, "LiDAR", ha="center", fontsize=8)
                    ax.text(1.0, -0.07, "camera", ha="center", fontsize=8)
                    ax.text(0.5, math.sqrt(3) / 2 + 0.03, "V2X", ha="center", fontsize=8)
                    ax.set_aspect("equal")
                    ax.set_axis_off()
                    ax.set_title(f"{name}: {label} over the weight simplex", fontsize=9)
                    fig.colorbar(sc, ax=ax, shrink=0.7, label=label)
            fig.suptitle(
                f"scenario {k}, {int(sub['runs'].iloc[0])} runs per point; a corner is a "
                "sensor's weight 1"
            )
            fig.tight_layout()
            path = out / f"sr_simplex_scenario{k}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            paths.append(path)
    return paths


# ----------------------------------------------------------------------------- the command


def run_and_report(
    config: str | Path,
    *,
    out: str | Path | None = None,
    runs: int | None = None,
    resume: bool = False,
    force: bool = False,
    scheduler: str | None = None,
    local_cluster: int | None = None,
    plots: bool = True,
    progress: bool = True,
):
    """``wbjax sweep``: load ``config``, run it (in this process, on a local Dask cluster of
    ``local_cluster`` workers, or on the scheduler at ``scheduler``) with a progress bar, and
    print the results table; returns the results frame.

    Args:
        config: the sweep TOML file.
        out: the output directory (default ``out/sweep/<config's stem>``).
        runs: runs per cell, overriding the file's.

    Raises:
        ConfigError: a bad config, an ``out`` holding another sweep, an unreachable scheduler.
    """
    import sys

    config = Path(config)
    spec = load_config(config)
    if runs is not None:
        spec = dataclasses.replace(spec, runs=runs)
    out = Path(out) if out is not None else Path("out/sweep") / config.stem
    check_out(spec, out, resume=resume, force=force)  # before connecting to a cluster
    n_cells = len(cells(spec))
    samples = {v for k, vs in spec.grid if k == "samples" for v in vs} or {DEFAULTS["samples"]}
    print(
        f"sweep {config}: {n_cells} cells ({len(spec.scenarios)} scenarios x "
        f"{len(spec.methods)} methods x {n_cells // (len(spec.scenarios) * len(spec.methods))} "
        f"grid points), {spec.runs} runs per cell, seed {spec.seed}; compiles the closed loop "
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
    from tqdm import tqdm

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
    varied = _varied(results)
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
