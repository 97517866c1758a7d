"""Monte Carlo studies: batches of closed-loop runs, chunked, sharded, written as they finish.

``evaluate`` runs ``n_runs`` keys of one (scenario, method) cell through the cached compiled batch
(``rollout.batch_simulator``) in chunks of ``chunk_size`` runs, so memory stays bounded whatever
the run count. With several local JAX devices each device gets ``chunk_size`` runs of a chunk
(data parallel, the same per-device layout as one device, so the results do not depend on the
device count, to the last bit, for a given ``chunk_size``). Run r always has the key
``fold_in(PRNGKey(seed), r)``: the same for every method and scenario (common random numbers).

``reproduce`` is the paper's study (``wbjax reproduce``): the three scenarios times the paper's
three methods plus ``none``, and any scenario files (``StudySpec.scenario_files``: a scenario by
name, K obstacles, its own run length), each cell's per-run figures written to ``DIR/cells/`` as
soon as the cell is done, and ``summary.csv`` rewritten after every cell, every file atomically and
``study.json`` first, so an interrupted study keeps what it computed and ``resume`` finishes it.

A scenario file's runs also get the criticality columns (``evaluate``'s ``radii``: TTC minimum and
PET from each run's path, ``wbjax.criticality``; their summaries ``metrics.CRITICALITY_COLUMNS``)
and, with trajectories, ``trajectories_NAME.npz`` (the first runs' paths of every method, taken
from the study's own batches); the paper's scenarios run as before, without them.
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

from wbjax import criticality as criticality_lib
from wbjax import methods, metrics, outputs, rollout, scenario_build, scenarios, sensors
from wbjax import scenario_file as scenario_files_lib
from wbjax.rt.sensors import DEFAULT_SENSING, SensingSpec

__all__ = [
    "evaluate",
    "record_runs",
    "StudySpec",
    "reproduce",
    "check_out",
    "spec_record",
    "REPRODUCE_METHODS",
    "study_scenario",
    "StudyScenario",
    "study_scenarios",
]

REPRODUCE_METHODS = ("none", *methods.PAPER_METHODS)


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
    controller: rollout.ControllerParams = rollout.DEFAULT_CONTROLLER_PARAMS,
    chunk_size: int = 2048,
    first_run: int = 0,
    on_chunk: Callable[[int], None] | None = None,
    radii: tuple[float, Sequence[float]] | None = None,
    paths: list | None = None,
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
        radii: ``(R_v, (R_o,k, ...))``, the ego's and each obstacle's disc radius: also the
            criticality columns (``wbjax.criticality.run_criticality`` on each run's path, the
            batch run with ``RolloutConfig.path``): ``ttc_min_s`` (the smallest over the
            obstacles) and ``pet_s`` (the smallest over the obstacles whose paths cross the
            ego's, NaN if none), and with K obstacles ``ttc_min_s_k``, ``pet_s_k`` per obstacle.
            None (default): without them, the batch as before.
        paths: with ``radii``, a list that receives each chunk's AV paths, (runs, T + 1, 4)
            numpy arrays (``RolloutConfig.path``), in run order.

    Returns:
        DataFrame with ``run`` and the :class:`rollout.RunMetrics` fields (then the criticality
        and per-obstacle columns, where there are any).
    """
    if n_runs < 1:
        raise ValueError(f"n_runs must be >= 1, got {n_runs}")
    if config.record:
        raise ValueError("evaluate() summarises runs; use record_runs() for trajectories")
    rollout.check_compiled(method, config)
    sharding, n_dev = _device_sharding()
    # Each device gets chunk_size runs: the same per-device batch shape, and the same position
    # of run r in it (r mod chunk_size), as a single device, so the results are bit-identical.
    # (XLA vectorises reductions by batch shape, so a run's last bits depend on the shape.)
    chunk = max(1, min(chunk_size, n_runs)) * n_dev
    config = config if radii is None else config._replace(path=True)
    batch = rollout.stored_batch_simulator(config)
    parts = []
    for start in range(first_run, first_run + n_runs, chunk):
        count = min(chunk, first_run + n_runs - start)
        keys = rollout.run_keys(seed, chunk, start)  # full chunk: one compiled shape
        if sharding is not None:
            keys = jax.device_put(keys, sharding)
        out = batch(scenario, method, keys, controller)
        crit = None
        if radii is not None:
            out, chunk_paths = out
            crit = _criticality(scenario, config, radii, chunk_paths)
            if paths is not None:
                paths.append(np.asarray(jax.device_get(chunk_paths))[:count])
        out = jax.device_get(out)
        per_obstacle = {}
        if isinstance(out, rollout.KRunMetrics):  # K obstacles: the run's and each obstacle's
            out, obstacles = out
            for f, v in obstacles._asdict().items():
                for j in range(np.shape(v)[1]):
                    per_obstacle[f"{f}_{j}"] = np.asarray(v)[:count, j]
        part = {f: np.asarray(v)[:count] for f, v in out._asdict().items()}
        if crit is not None:
            ttc, gap = (np.asarray(v)[:count] for v in crit)
            part["ttc_min_s"] = ttc.min(axis=1)
            part["pet_s"] = np.fmin.reduce(gap, axis=1)  # NaN only where no obstacle crosses
            if per_obstacle:
                for j in range(ttc.shape[1]):
                    per_obstacle[f"ttc_min_s_{j}"] = ttc[:, j]
                    per_obstacle[f"pet_s_{j}"] = gap[:, j]
        part["run"] = np.arange(start, start + count)
        parts.append(pd.DataFrame({**part, **per_obstacle}))
        if on_chunk is not None:
            on_chunk(count)
    frame = pd.concat(parts, ignore_index=True)
    extra = [c for c in frame.columns if c not in ("run", *rollout.RunMetrics._fields)]
    return frame[["run", *rollout.RunMetrics._fields, *extra]]


def _criticality(scenario, config, radii, paths) -> criticality_lib.RunCriticality:
    """(B, K) TTC minima and PETs of a batch's paths against the scenario's obstacles."""
    track = jnp.asarray(scenario.obstacle)
    velocity = jnp.asarray(scenario.obstacle_velocity)
    if track.ndim == 2:  # the one-obstacle form
        track, velocity = track[:, None, :], velocity[:, None, :]
    ego_radius, obstacle_radii = radii
    if len(obstacle_radii) != track.shape[1]:
        raise ValueError(f"radii: {len(obstacle_radii)} radii for {track.shape[1]} obstacles")
    return jax.device_get(
        criticality_lib.batch_criticality(
            config.timing.dt, paths, track, velocity, ego_radius, tuple(obstacle_radii)
        )
    )


def record_runs(
    scenario: scenarios.Scenario,
    method: rollout.Method,
    runs: Sequence[int],
    *,
    seed: int = 0,
    config: rollout.RolloutConfig = rollout.DEFAULT_ROLLOUT,
    controller: rollout.ControllerParams = rollout.DEFAULT_CONTROLLER_PARAMS,
) -> tuple[rollout.RunMetrics, rollout.Trajectory]:
    """Full trajectories of the given run indices (same keys, hence the same runs as evaluate);
    for a K-obstacle scenario the metrics are ``rollout.KRunMetrics``."""
    rollout.check_compiled(method, config)
    config = config._replace(record=True)
    base = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda r: jax.random.fold_in(base, r))(jnp.asarray(list(runs)))
    out = rollout.stored_batch_simulator(config)(scenario, method, keys, controller)
    return jax.device_get(out)


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """What ``wbjax reproduce`` runs (validated at construction).

    Attributes:
        runs: runs per (scenario, method) cell.
        seed: study seed.
        scenarios: paper scenario numbers.
        methods: method names (:data:`methods.METHODS`).
        detect_range: late detection range in metres (inf: the paper's setting).
        nominal_fallback: keep u_nom when the filter is infeasible (instead of least violation).
        chunk_size: runs per compiled call.
        trajectories: runs recorded per scenario for the trajectory figure.
        sensing: the sensor processes (``wbjax.rt.sensors.SensingSpec``; default the paper's
            i.i.d. model, ``SENSING_PRESETS["realistic"]`` for ``--sensing realistic``).
        scenario_files: scenario files (``wbjax.scenario_file``) run after the paper scenarios,
            each under its ``name`` (unique, not ``scenario1`` .. ``scenario3``), with its own run
            length, obstacles and sensing (the sensor processes of ``sensing`` on top, and
            ``detect_range`` instead of the file's when finite).
        fast_mpc: the cheaper MPC settings (``rollout.FAST_MPC``) in every cell; default off
            (the default MPC, bit for bit as before).
    """

    runs: int = 1000
    seed: int = 0
    scenarios: tuple[int, ...] = scenarios.PAPER_SCENARIOS
    methods: tuple[str, ...] = REPRODUCE_METHODS
    detect_range: float = math.inf
    nominal_fallback: bool = False
    chunk_size: int = 2048
    trajectories: int = 8
    sensing: SensingSpec = DEFAULT_SENSING
    scenario_files: tuple[str, ...] = ()
    fast_mpc: bool = False

    def __post_init__(self):
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        bad = [k for k in self.scenarios if k not in scenarios.PAPER_SCENARIOS]
        if bad or not (self.scenarios or self.scenario_files):
            raise ValueError(f"scenarios must be a non-empty subset of (1, 2, 3), got {bad}")
        unknown = [m for m in self.methods if m not in methods.METHODS]
        if unknown or not self.methods:
            raise ValueError(f"unknown methods {unknown}; choose from {list(methods.METHODS)}")
        if not self.detect_range > 0:
            raise ValueError(f"detect_range must be > 0 m, got {self.detect_range}")
        if self.chunk_size < 1 or self.trajectories < 0:
            raise ValueError("chunk_size must be >= 1 and trajectories >= 0")
        if not isinstance(self.sensing, SensingSpec):
            raise ValueError(f"sensing must be a SensingSpec, got {self.sensing!r}")
        if self.scenarios:
            timing = rollout.DEFAULT_ROLLOUT.timing
            self.sensing.check_run(timing.n_steps, timing.dt)
        names = [f"scenario{k}" for k in self.scenarios]
        for path in self.scenario_files:  # ScenarioFileError (a ValueError) names file and key
            spec = scenario_files_lib.load(path)
            if spec.name in names:
                raise scenario_files_lib.ScenarioFileError(
                    f"{path}: name: {spec.name!r} is already a scenario of this study"
                )
            names.append(spec.name)
            try:
                self.sensing.check_run(spec.steps, spec.dt)
            except ValueError as e:
                raise scenario_files_lib.ScenarioFileError(f"{path}: steps: {e}") from None


def study_scenario(k: int, spec: StudySpec) -> scenarios.Scenario:
    """Paper scenario ``k`` with the study's detection range and sensor processes."""
    if spec.sensing.is_default:  # the paper's suite, built as before
        return scenarios.paper_scenario(k, detect_range=spec.detect_range)
    suite = sensors.with_sensing(sensors.preset(k), spec.sensing)
    return scenarios.paper_scenario(k, detect_range=spec.detect_range, suite=suite)


@dataclasses.dataclass(frozen=True)
class StudyScenario:
    """One scenario of a study: its label (``scenario`` column), the cell key's prefix, the
    rollout scenario and config, and for a scenario file the disc radii ``(R_v, (R_o,k, ...))``
    that give its runs the criticality columns (``evaluate``'s ``radii``; None for the paper's
    scenarios, whose outputs stay as they were)."""

    label: int | str
    key: str
    scenario: scenarios.Scenario
    config: rollout.RolloutConfig
    radii: tuple[float, tuple[float, ...]] | None = None
    names: tuple[str, ...] = ()


def study_scenarios(spec: StudySpec) -> list[StudyScenario]:
    """The study's scenarios in order: the paper's (label ``k``, key ``scenario{k}``), then the
    files' (label and key the file's ``name``; with files the paper labels are ``str(k)``, so
    that the ``scenario`` column has one type)."""
    text = bool(spec.scenario_files)
    # only the filters of the study's methods are compiled (the others' branches a stub: ~3 s
    # less XLA for a study without the Gaussian filter; the same bits)
    base = rollout.with_fast_mpc(
        rollout.DEFAULT_ROLLOUT._replace(filters=rollout.filters_of(spec.methods)), spec.fast_mpc
    )
    out = [
        StudyScenario(str(k) if text else k, f"scenario{k}", study_scenario(k, spec), base)
        for k in spec.scenarios
    ]
    for path in spec.scenario_files:
        file_spec = scenario_files_lib.load(path)
        scen, timing = scenario_build.to_scenario(file_spec)
        if not spec.sensing.is_default:
            scen = scen._replace(suite=sensors.with_sensing(scen.suite, spec.sensing))
        if math.isfinite(spec.detect_range):
            scen = scen._replace(
                detect_range=jnp.asarray(spec.detect_range, scen.detect_range.dtype)
            )
        config = base._replace(timing=timing)
        radii = (file_spec.ego_radius, tuple(ob.radius for ob in file_spec.obstacles))
        names = tuple(ob.name for ob in file_spec.obstacles)
        out.append(StudyScenario(file_spec.name, file_spec.name, scen, config, radii, names))
    return out


def _from_paths(cell: StudyScenario, kept: tuple) -> tuple:
    """``record_runs``'s answer, for the trajectory figures, from the AV paths (R, T + 1, 4) and
    ``success`` (R,) of the first runs that ``evaluate`` kept (no second compilation): the
    states, the true obstacle tracks and the centre distances at every step."""
    paths, success = kept
    track = np.asarray(cell.scenario.obstacle)
    n_steps = paths.shape[1] - 1
    single = track.ndim == 2
    k_track = track[:, None, :] if single else track
    distance = np.linalg.norm(paths[:, :, None, :2] - k_track[None], axis=-1)[:, :n_steps]
    obstacle = np.broadcast_to(k_track[:n_steps], (len(paths), *k_track[:n_steps].shape))
    empty = rollout.Trajectory(*([None] * len(rollout.Trajectory._fields)))
    tr = empty._replace(
        state=paths[:, :n_steps],
        obstacle=obstacle[:, :, 0] if single else obstacle,
        distance=distance[..., 0] if single else distance,
    )
    metrics_ = rollout.RunMetrics(*([None] * len(rollout.RunMetrics._fields)))
    return metrics_._replace(success=np.asarray(success, bool)), tr


def _save_paths(tmp: Path, cell: StudyScenario, recorded: dict) -> None:
    """``trajectories_KEY.npz`` of a scenario file's cell: per recorded method ``state_METHOD``
    (R, T, 4) and ``success_METHOD`` (R,), the true ``obstacle`` tracks (T, K, 2), their
    ``obstacle_names`` and the ``reference`` (n, 2) (``wbjax scenario plot`` draws them)."""
    arrays = {}
    track = None
    for name, (m, tr) in recorded.items():
        arrays[f"state_{name}"] = np.asarray(tr.state)
        arrays[f"success_{name}"] = np.asarray(getattr(m, "run", m).success)
        track = np.asarray(tr.obstacle)[0]
    if track.ndim == 2:  # the one-obstacle form
        track = track[:, None, :]
    ref = cell.scenario.reference
    with open(tmp, "wb") as f:  # (a file object: numpy would add .npz to the temporary name)
        np.savez(
            f, **arrays, obstacle=track, obstacle_names=np.array(cell.names),
            reference=np.stack([np.asarray(ref.x), np.asarray(ref.y)], axis=1),
            methods=np.array(list(recorded)), dt=np.asarray(cell.config.timing.dt),
        )  # fmt: skip


def _cell_path(out: Path, key: str, name: str) -> Path:
    return out / "cells" / f"{key}_{name}.parquet"


MANIFEST = "study.json"
"""The study's manifest: its spec, the cells finished (with their seconds), ``complete``."""


def spec_record(spec: StudySpec) -> dict:
    """The JSON form of ``spec`` that ``study.json`` holds (``detect_range`` as a string,
    tuples as lists: what reading the manifest back gives)."""
    record = {
        **dataclasses.asdict(spec),
        "detect_range": str(spec.detect_range),
        "sensing": spec.sensing.to_json(),
    }
    if not spec.scenario_files:  # the manifest of a paper study, as before scenario files
        del record["scenario_files"]
    if not spec.fast_mpc:  # the manifest as before the option (old studies resume)
        del record["fast_mpc"]
    return json.loads(json.dumps(record))


def check_out(spec: StudySpec, out: str | Path, *, resume: bool = False, force: bool = False):
    """Whether ``reproduce(spec, out, resume=, force=)`` may write into ``out`` (see
    ``wbjax.outputs.claim``); returns the manifest of the study to resume, or None.

    Raises:
        ConfigError: ``out`` holds another study (or this one, without ``resume``/``force``).
    """
    return outputs.claim(
        out, MANIFEST, spec_record(spec), resume=resume, force=force, config_key="spec"
    )


def reproduce(
    spec: StudySpec,
    out: Path,
    *,
    resume: bool = False,
    force: bool = False,
    progress: Callable[[int], None] | None = None,
    log: Callable[[str], None] = print,
) -> pd.DataFrame:
    """Runs the study into ``out``: ``study.json`` first (the spec, ``complete: false``), then
    ``cells/*.parquet`` as cells finish (``summary.csv`` of the cells so far rewritten after
    each, ``study.json`` listing them), then ``runs.parquet``, ``summary.csv``, the trajectory
    figures and ``study.json`` again (``complete: true``, timings, versions).

    Every file is written atomically (``wbjax.outputs``). ``out`` must be empty or missing,
    or hold this study with ``resume`` (its finished cells are kept, the others run), or
    anything with ``force`` (swapped out in one step before the study starts). A study killed
    at any point leaves the old results (if it had not started) or a partial one that
    ``resume`` completes, bit for bit as a straight run.

    Returns:
        The summary DataFrame (one row per cell, :data:`metrics.SUMMARY_COLUMNS`).

    Raises:
        ConfigError: ``out`` holds another study, or this one without ``resume`` or ``force``.
    """
    out = Path(out)
    old = check_out(spec, out, resume=resume, force=force)
    record = {
        "spec": spec_record(spec),
        "complete": False,
        "seconds_per_cell": dict(old.get("seconds_per_cell", {})) if old else {},
        "figures": [],
    }
    outputs.kill_point("claimed")
    outputs.start(out, MANIFEST, record, force=force)
    outputs.kill_point("manifest")
    (out / "cells").mkdir(exist_ok=True)
    if record["seconds_per_cell"]:
        log(f"resume: {len(record['seconds_per_cell'])} cells already written in {out}")
    controller = rollout.DEFAULT_CONTROLLER_PARAMS._replace(nominal_fallback=spec.nominal_fallback)
    frames = []
    kept: dict[str, tuple] = {}  # a scenario file's cell: the AV paths of its first runs
    study = study_scenarios(spec)
    for cell in study:
        for name in spec.methods:
            key, path = f"{cell.key}/{name}", _cell_path(out, cell.key, name)
            if key in record["seconds_per_cell"] and path.exists():
                frames.append(pd.read_parquet(path))
                if progress is not None:
                    progress(spec.runs)
                continue
            t0 = time.perf_counter()
            chunks = [] if cell.radii is not None and spec.trajectories else None
            runs = evaluate(
                cell.scenario,
                rollout.method(name),
                n_runs=spec.runs,
                seed=spec.seed,
                config=cell.config,
                controller=controller,
                chunk_size=spec.chunk_size,
                on_chunk=progress,
                radii=cell.radii,
                paths=chunks,
            )
            if chunks is not None:
                n_kept = min(spec.trajectories, spec.runs)
                kept[key] = (np.concatenate(chunks)[:n_kept], runs["success"].to_numpy()[:n_kept])
            runs.insert(0, "method", name)
            runs.insert(0, "scenario", cell.label)
            outputs.atomic_write(path, lambda tmp, runs=runs: runs.to_parquet(tmp, index=False))
            frames.append(runs)
            reason = metrics.degenerate(runs)
            if reason:
                record.setdefault("degenerate", {})[key] = reason
                log(f"warning: {key} is degenerate: {reason}")
            outputs.kill_point("cell-file")
            record["seconds_per_cell"][key] = time.perf_counter() - t0
            outputs.atomic_write_json(out / MANIFEST, record)
            summary = metrics.summarize(pd.concat(frames, ignore_index=True))
            outputs.atomic_write(
                out / "summary.csv", lambda tmp, s=summary: s.to_csv(tmp, index=False)
            )
            outputs.kill_point("cell")
    all_runs = pd.concat(frames, ignore_index=True)
    outputs.atomic_write(out / "runs.parquet", lambda tmp: all_runs.to_parquet(tmp, index=False))
    summary = metrics.summarize(all_runs)
    outputs.atomic_write(out / "summary.csv", lambda tmp: summary.to_csv(tmp, index=False))
    outputs.kill_point("runs")
    if spec.trajectories:
        # matplotlib only when figures are drawn: its import is ~0.5 s of a warm 900-run study
        from wbjax.figures import trajectories

        compared = rollout.filters_of((*spec.methods, *trajectories.COMPARED))
        for cell in study:
            path = out / f"trajectories_{cell.key}.png"
            runs = range(spec.trajectories)
            recorded = {
                name: _from_paths(cell, kept[f"{cell.key}/{name}"])
                if f"{cell.key}/{name}" in kept
                else record_runs(
                    cell.scenario,
                    rollout.method(name),
                    runs,
                    seed=spec.seed,
                    config=cell.config._replace(filters=compared),
                    controller=controller,
                )  # fmt: skip
                for name in trajectories.COMPARED
            }
            trajectories.trajectories(cell.scenario, cell.label, recorded, path)
            record["figures"].append(path.name)
            if cell.radii is not None:  # a scenario file: its runs' paths, for other figures
                paths_of = {
                    n: _from_paths(cell, kept[f"{cell.key}/{n}"])
                    for n in spec.methods
                    if f"{cell.key}/{n}" in kept
                }
                for n, r in recorded.items():  # (cells a resumed study had already written)
                    paths_of.setdefault(n, r)
                npz = out / f"trajectories_{cell.key}.npz"
                outputs.atomic_write(npz, lambda tmp, c=cell, r=paths_of: _save_paths(tmp, c, r))
                record["figures"].append(npz.name)
            outputs.kill_point("figure")
    record.update(
        complete=True,
        jax=jax.__version__,
        devices=[str(d) for d in jax.local_devices()],
    )
    outputs.atomic_write_json(out / MANIFEST, record)
    return summary
