"""``wbjax crossval``: the JAX batch path against the paper's stack (IPOPT), run by run.

Both paths run the same scenario, method and keys, so run r sees the same sensor draws and samples
on both (``rollout.step_noise``): the batch path is ``rollout.batch_simulator`` with
``RolloutConfig(record=True)``; the reference is ``wbjax.reference.closed_loop.simulate_reference``
(numpy, IPOPT-converged MPC and filter, float64). Per run, with ``p^J_k, p^R_k`` the AV positions at
the start of step k on the two paths:

* **divergence step** ``k_div``: the first k with ``||p^J_k - p^R_k|| > diverge_m`` (1e-2 m by
  default); ``k_div = n_steps`` (and ``diverged = False``) when there is none. Steps
  ``0 .. k_div - 1`` start from states within ``diverge_m`` of each other;
* **control difference** ``max_du_safe = max_{k < k_div} ||u^J_k - u^R_k||_inf`` of the filtered
  control (m/s^2 and rad in one max), with the step where it occurs and, for the diagnosis,
  ``max_du_nom`` the same for the MPC's nominal input; ``cause`` at that step: ``"mpc"`` if the
  nominal inputs differ by more than ``control_tol`` there, ``"infeasible"`` if either filter was
  infeasible, ``"filter"`` otherwise (``""`` when ``max_du_safe <= control_tol``);
* ``max_pos_div``: the largest ``||p^J_k - p^R_k||`` over the whole run;
* each path's minimum distance and success (``rollout.RunMetrics``).

The float64 batch path runs in this process with JAX's x64 mode on and the scenario built in
float64. A float32 batch path (``dtypes=("float32",)``) needs x64 off, so it runs in a subprocess,
and its draws are float32 normals (a different stream from the float64 ones): those rows compare
with a reference fed the same float32 draws (cast to float64).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from tqdm import tqdm

from wbjax import outputs, rollout, scenario_build, scenario_file, sensors
from wbjax.precision import x64_scope
from wbjax.reference.closed_loop import run_noise, sensor_draws, simulate_reference
from wbjax.rt.sensors import DEFAULT_SENSING, SensingSpec, max_index
from wbjax.scenario_file import ScenarioFileError, ScenarioSpec
from wbjax.scenarios import Timing, paper_scenario

__all__ = [
    "CONTROL_TOL",
    "DIVERGE_M",
    "compare_run",
    "check_out",
    "crossval",
    "cross_validate",
    "load_scenario_files",
    "steps_of",
    "jax_runs",
    "summarize",
]

DIVERGE_M = 1e-2
"""Position difference (m) beyond which the two trajectories count as diverged."""

CONTROL_TOL = 1e-3
"""The bar on the per-step filtered-control difference (m/s^2 and rad)."""

_CSV_NAME = "crossval.csv"


# ----------------------------------------------------------------------------- the two paths


def _setup(scenario, method: str, dtype: str, n_steps: int, sensing=None, fast_mpc=False):
    """(scenario, method, config) of a run of ``n_steps`` steps in ``dtype``; ``sensing`` a
    ``wbjax.rt.sensors.SensingSpec`` (default: the paper's i.i.d. model). ``scenario``: the
    paper's 1, 2 or 3, or a ``wbjax.scenario_file.ScenarioSpec`` (the K-obstacle form,
    ``scenario_build.to_scenario(multi=True)``, cut to ``n_steps`` steps). ``fast_mpc``: the
    config with ``rollout.FAST_MPC`` (the JAX path's MPC; the reference ignores them)."""

    dt = jnp.float64 if dtype == "float64" else jnp.float32
    if isinstance(scenario, ScenarioSpec):
        spec = dataclasses.replace(scenario, steps=n_steps)
        sc, timing = scenario_build.to_scenario(spec, dtype=dt, multi=True)
        if sensing is not None and not sensing.is_default:
            sensing.check_run(timing.n_steps, timing.dt)
            sc = sc._replace(suite=sensors.with_sensing(sc.suite, sensing))
        config = rollout.with_fast_mpc(rollout.RolloutConfig(timing=timing), fast_mpc)
        return sc, rollout.method(method, dtype=dt), config
    timing = Timing(n_steps=n_steps)
    config = rollout.with_fast_mpc(rollout.RolloutConfig(timing=timing), fast_mpc)
    suite = None
    if sensing is not None and not sensing.is_default:
        sensing.check_run(timing.n_steps, timing.dt)
        suite = sensors.with_sensing(sensors.preset(scenario, dt), sensing)
    sc = paper_scenario(scenario, timing=timing, mpc_config=config.mpc, dtype=dt, suite=suite)
    return sc, rollout.method(method, dtype=dt), config


def jax_runs(
    scenario: int,
    method: str,
    seed: int,
    runs: int,
    mpc_warm_iterations: int = 4,
    n_steps: int = 120,
    sensing=None,
    fast_mpc: bool = False,
) -> tuple[dict, dict]:
    """The batch path's runs ``0 .. runs - 1`` of ``run_keys(seed)``, in this process's dtype.

    float64 when JAX's x64 mode is on (the scenario is built in float64), float32 otherwise;
    the cheaper MPC (``rollout.FAST_MPC``) with ``fast_mpc``.

    Returns:
        (metrics, trajectory): dicts of numpy arrays with a leading run axis, the fields of
        ``rollout.RunMetrics`` and ``rollout.Trajectory``.
    """

    dtype = "float64" if jax.config.jax_enable_x64 else "float32"
    sc, m, config = _setup(scenario, method, dtype, n_steps, sensing, fast_mpc)
    config = config._replace(record=True, mpc_warm_iterations=mpc_warm_iterations)
    keys = rollout.run_keys(seed, runs)
    metrics, traj = rollout.batch_simulator(config)(sc, m, keys, rollout.DEFAULT_CONTROLLER_PARAMS)
    metrics, traj = jax.block_until_ready((metrics, traj))
    if isinstance(metrics, rollout.KRunMetrics):  # K obstacles: the run-level figures
        metrics = metrics.run
    to_np = lambda t: {k: np.asarray(v) for k, v in t._asdict().items()}  # noqa: E731
    return to_np(metrics), to_np(traj)


def _float32_worker(argv: list[str]) -> None:
    """Subprocess entry: ``scenario method seed runs warm n_steps sensing.json fast out.npz``
    (``fast``: 1 for ``fast_mpc``, else 0), x64 off (float32)."""
    scenario, method, seed, runs, warm, n_steps, sensing, fast, out = argv
    spec = SensingSpec.from_json(json.loads(sensing))
    scenario = int(scenario) if scenario.isdigit() else scenario_file.load(scenario)
    metrics, traj = jax_runs(scenario, method, int(seed), int(runs), int(warm), int(n_steps), spec,
                             fast == "1")  # fmt: skip
    np.savez(
        out, **{f"m_{k}": v for k, v in metrics.items()}, **{f"t_{k}": v for k, v in traj.items()}
    )


def _jax_runs_float32(
    scenario, method, seed, runs, warm, n_steps, sensing=None, fast_mpc=False
) -> tuple[dict, dict]:
    """:func:`jax_runs` in float32: in a subprocess with ``JAX_ENABLE_X64=0``."""
    sensing = json.dumps((sensing or DEFAULT_SENSING).to_json())
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "f32.npz"
        code = (
            "import sys; from wbjax.crossval import _float32_worker; _float32_worker(sys.argv[1:])"
        )
        which = scenario.path if isinstance(scenario, ScenarioSpec) else scenario
        fast = int(fast_mpc)
        args = [str(x) for x in (which, method, seed, runs, warm, n_steps, sensing, fast, out)]
        env = {**os.environ, "JAX_ENABLE_X64": "0"}
        done = subprocess.run(
            [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True
        )
        if done.returncode != 0:
            raise RuntimeError(f"the float32 batch run failed:\n{done.stderr[-2000:]}")
        data = np.load(out)
        metrics = {k[2:]: data[k] for k in data.files if k.startswith("m_")}
        traj = {k[2:]: data[k] for k in data.files if k.startswith("t_")}
    return metrics, traj


# ----------------------------------------------------------------------------- comparison


def compare_run(
    jax_traj: dict,
    jax_metrics: dict,
    ref,
    *,
    diverge_m: float = DIVERGE_M,
    control_tol: float = CONTROL_TOL,
) -> dict:
    """One CSV row: the two paths' records of one run compared (see the module docstring).

    Args:
        jax_traj: the run's ``Trajectory`` fields as numpy arrays (leading axis n_steps).
        jax_metrics: the run's ``RunMetrics`` fields (scalars).
        ref: the run's ``reference.closed_loop.ReferenceRun``.
        diverge_m: the divergence threshold on the position difference, m.
        control_tol: the bar on the control difference (for ``cause``).
    """
    rt, rm = ref.trajectory, ref.metrics
    n = rt.state.shape[0]
    dp = np.linalg.norm(np.asarray(jax_traj["state"])[:, :2] - rt.state[:, :2], axis=1)
    du = np.max(np.abs(np.asarray(jax_traj["u_safe"]) - rt.u_safe), axis=1)
    dn = np.max(np.abs(np.asarray(jax_traj["u_nom"]) - rt.u_nom), axis=1)
    beyond = np.flatnonzero(dp > diverge_m)
    k_div = int(beyond[0]) if beyond.size else n
    k_max = int(np.argmax(du[:k_div])) if k_div > 0 else 0
    max_du = float(du[k_max]) if k_div > 0 else 0.0
    infeasible = (not bool(jax_traj["feasible"][k_max])) or (not bool(rt.feasible[k_max]))
    if max_du <= control_tol:
        cause = ""
    elif dn[k_max] > control_tol:
        cause = "mpc"
    elif infeasible:
        cause = "infeasible"
    else:
        cause = "filter"
    over = np.flatnonzero(du[:k_div] > control_tol)
    return {
        "diverged": bool(beyond.size),
        "diverge_step": k_div if beyond.size else -1,
        "compared_steps": k_div,
        "max_du_safe": max_du,
        "max_du_safe_step": k_max,
        "first_over_tol_step": int(over[0]) if over.size else -1,
        "max_du_nom": float(dn[:k_div].max()) if k_div > 0 else 0.0,
        "cause": cause,
        "max_pos_div": float(dp.max()),
        "jax_min_distance": float(jax_metrics["min_distance"]),
        "ref_min_distance": float(rm.min_distance),
        "jax_success": bool(jax_metrics["success"]),
        "ref_success": bool(rm.success),
        "jax_infeasible_steps": int(jax_metrics["infeasible_steps"]),
        "ref_infeasible_steps": int(rm.infeasible_steps),
        "jax_active_steps": int(jax_metrics["active_steps"]),
        "ref_active_steps": int(rm.active_steps),
        "ref_mpc_unconverged": sum(s != "Solve_Succeeded" for s in ref.mpc_status),
        "ref_seconds": float(ref.seconds),
    }


def crossval(
    scenario: int | ScenarioSpec,
    method: str,
    runs: int,
    seed: int = 0,
    *,
    warm_iterations: tuple[int, ...] = (4,),
    dtypes: tuple[str, ...] = ("float64",),
    diverge_m: float = DIVERGE_M,
    n_steps: int | None = 120,
    progress: bool = True,
    sensing=None,
    fast_mpc: bool = False,
):
    """Cross-validate ``runs`` runs (see the module docstring), in a JAX x64 scope.

    Args:
        scenario: the paper's scenario, 1, 2 or 3, or a scenario file's
            (``wbjax.scenario_file.ScenarioSpec``): the K-obstacle form on both paths
            (``reference.closed_loop`` with one CVaR constraint per obstacle), the rows'
            ``scenario`` its ``name``.
        method: a ``methods.METHODS`` name.
        runs: runs ``0 .. runs - 1`` of ``run_keys(seed)``.
        seed: the base seed.
        warm_iterations: the JAX path's ``mpc_warm_iterations`` settings to compare (one batch
            run each; the reference is run once).
        dtypes: the JAX path's dtypes, ``"float64"`` and/or ``"float32"`` (see the module
            docstring: float32 draws need a second reference run per run).
        diverge_m: the divergence threshold, m.
        n_steps: control steps per run (120: the paper scenario's 6 s); with a scenario file
            at most its ``steps`` (None: its ``steps``).
        progress: show a tqdm bar over the reference runs.
        sensing: the sensor processes, a ``wbjax.rt.sensors.SensingSpec`` (default: i.i.d.);
            both paths see the same processes on the same draws.
        fast_mpc: the JAX path with the cheaper MPC settings (``rollout.FAST_MPC``); default
            off (the default MPC, bit for bit as before).

    Returns:
        A pandas DataFrame, one row per (run, dtype, warm iteration count).
    """

    bad = sorted(set(dtypes) - {"float64", "float32"})
    if bad:
        raise ValueError(f"dtypes must be float64 and/or float32, got {bad}")
    if not isinstance(fast_mpc, bool):
        raise ValueError(f"fast_mpc must be True or False, got {fast_mpc!r}")
    n_steps = steps_of(scenario, n_steps)
    with x64_scope(True):
        return _crossval(scenario, method, runs, seed, warm_iterations, dtypes, diverge_m,
                         n_steps, progress, sensing, fast_mpc)  # fmt: skip


def steps_of(scenario: int | ScenarioSpec, n_steps: int | None) -> int:
    """The run length of ``scenario``: ``n_steps`` (None: 120, or a file's ``steps``).

    Raises:
        ScenarioFileError: ``n_steps`` beyond a file's ``steps`` (its road and tracks end).
    """
    if not isinstance(scenario, ScenarioSpec):
        return 120 if n_steps is None else n_steps
    if n_steps is None:
        return scenario.steps
    if n_steps > scenario.steps:
        raise ScenarioFileError(
            f"{scenario.path or scenario.name}: steps: --steps {n_steps} is beyond the file's "
            f"{scenario.steps} steps"
        )
    return n_steps


def _crossval(
    scenario, method, runs, seed, warm_iterations, dtypes, diverge_m, n_steps, progress, sensing,
    fast_mpc,
):  # fmt: skip
    sc, m, config = _setup(scenario, method, "float64", n_steps, sensing)  # (the reference's)
    label = scenario.name if isinstance(scenario, ScenarioSpec) else scenario
    keys = rollout.run_keys(seed, runs)
    batches = {}
    for dtype in dtypes:
        for warm in warm_iterations:
            t0 = time.perf_counter()
            if dtype == "float64":
                batches[dtype, warm] = jax_runs(
                    scenario, method, seed, runs, warm, n_steps, sensing, fast_mpc
                )
            else:
                batch = _jax_runs_float32(
                    scenario, method, seed, runs, warm, n_steps, sensing, fast_mpc
                )
                batches[dtype, warm] = batch
            batches[dtype, warm] += (time.perf_counter() - t0,)
    rows = []
    total = runs * len(dtypes)
    name = label if isinstance(scenario, ScenarioSpec) else f"s{scenario}"
    bar = tqdm(total=total, desc=f"reference {name} {method}", disable=not progress)
    for dtype in dtypes:
        for r in range(runs):
            noise = run_noise(keys[r], config.timing.n_steps, config.samples, dtype=dtype)
            n_draws = 1 + max_index(
                np.asarray(sc.suite.rate), np.asarray(sc.suite.latency), n_steps, config.timing.dt
            )
            draws = sensor_draws(keys[r], n_draws, dtype) if n_draws > n_steps else None
            ref = simulate_reference(sc, m, keys[r], config, noise=noise, draws=draws, dtype=dtype)
            bar.update()
            for warm in warm_iterations:
                metrics, traj, seconds = batches[dtype, warm]
                one = {k: v[r] for k, v in traj.items()}
                row = compare_run(
                    one, {k: v[r] for k, v in metrics.items()}, ref, diverge_m=diverge_m
                )
                head = {
                    "scenario": label,
                    "method": method,
                    "seed": seed,
                    "run": r,
                    "jax_dtype": dtype,
                    "mpc_warm_iterations": warm,
                }
                rows.append({**head, **row, "jax_batch_seconds": seconds})
    bar.close()
    return pd.DataFrame(rows)


def _mdp(min_distance, success) -> float:
    d = np.asarray(min_distance)[np.asarray(success, bool)]
    return float(d.mean()) if d.size else float("nan")


def summarize(df, control_tol: float = CONTROL_TOL):
    """Per (scenario, method, dtype, warm iterations): agreement, verdicts and the MDPs.

    Columns: runs; ``agree`` (runs with ``max_du_safe <= control_tol`` until divergence) and the
    worst ``max_du_safe``; ``diverged`` runs; ``same_success`` (fraction); the success rates and
    MDPs (mean minimum distance over each path's successful runs) and ``d_mdp``; the largest
    per-run |min distance difference|; the counts of ``cause``.
    """

    out = []
    keys = ["scenario", "method", "jax_dtype", "mpc_warm_iterations"]
    for key, g in df.groupby(keys, sort=False):
        mdp_j = _mdp(g.jax_min_distance, g.jax_success)
        mdp_r = _mdp(g.ref_min_distance, g.ref_success)
        causes = g.cause[g.cause != ""].value_counts().to_dict()
        out.append(
            {
                **dict(zip(keys, key, strict=True)),
                "runs": len(g),
                "agree": int((g.max_du_safe <= control_tol).sum()),
                "worst_du_safe": float(g.max_du_safe.max()),
                "median_du_safe": float(g.max_du_safe.median()),
                "diverged": int(g.diverged.sum()),
                "same_success": float((g.jax_success == g.ref_success).mean()),
                "jax_sr": float(g.jax_success.mean()),
                "ref_sr": float(g.ref_success.mean()),
                "jax_mdp": mdp_j,
                "ref_mdp": mdp_r,
                "d_mdp": abs(mdp_j - mdp_r),
                "max_d_min_distance": float((g.jax_min_distance - g.ref_min_distance).abs().max()),
                "causes": ",".join(f"{k}:{v}" for k, v in causes.items()),
            }
        )
    return pd.DataFrame(out)


# ----------------------------------------------------------------------------- the command


def _print_summary(summary) -> None:
    for row in summary.itertuples(index=False):
        print(
            f"scenario {row.scenario} {row.method} jax {row.jax_dtype} "
            f"(MPC {row.mpc_warm_iterations} warm iterations) vs reference, {row.runs} runs:\n"
            f"  u_safe agrees to {CONTROL_TOL:g} until divergence in {row.agree}/{row.runs} runs "
            f"(worst {row.worst_du_safe:.2e}, median {row.median_du_safe:.2e}; "
            f"causes {row.causes or '-'}); diverged {row.diverged}/{row.runs}\n"
            f"  same verdict {100 * row.same_success:.1f}%; SR jax {100 * row.jax_sr:.1f}% "
            f"ref {100 * row.ref_sr:.1f}%; MDP jax {row.jax_mdp:.4f} ref {row.ref_mdp:.4f} m "
            f"(|d| {row.d_mdp:.4f}); max per-run |d min distance| {row.max_d_min_distance:.4f} m"
        )


def check_out(out: str | Path, config: dict, *, force: bool = False) -> None:
    """Whether :func:`cross_validate` may write into ``out`` (empty, missing, or ``force``).

    Raises:
        ConfigError: ``out`` holds files and not ``force``.
    """
    outputs.claim(out, "crossval.json", config, force=force, what="cross-validation",
                  resumable=False)  # fmt: skip


def load_scenario_files(
    paths, n_steps: int | None = None, sensing: SensingSpec = DEFAULT_SENSING
) -> list[ScenarioSpec]:
    """The scenario files of ``wbjax crossval --scenario-file``, loaded and checked at the edge:
    valid files with unique names, ``n_steps`` (None: each file's ``steps``) within each file's
    run, a run length the sensor processes of ``sensing`` allow.

    Raises:
        ScenarioFileError: naming the file and the key.
    """
    specs = scenario_file.load_files(paths)
    for spec in specs:
        steps = steps_of(spec, n_steps)
        try:
            sensing.check_run(steps, spec.dt)
        except ValueError as e:
            raise ScenarioFileError(f"{spec.path}: steps: {e}") from None
    return specs


def cross_validate(
    out: str | Path,
    *,
    scenario: int | None,
    method: str,
    runs: int,
    seed: int = 0,
    warm_iterations: tuple[int, ...] = (4,),
    dtypes: tuple[str, ...] = ("float64",),
    diverge_m: float = DIVERGE_M,
    n_steps: int | None = 120,
    progress: bool = True,
    argv: list[str] | None = None,
    force: bool = False,
    sensing: SensingSpec = DEFAULT_SENSING,
    scenario_files: tuple[str, ...] = (),
    fast_mpc: bool = False,
):
    """``wbjax crossval``: ``out/crossval.json`` first (the configuration, ``complete:
    false``), :func:`crossval`, then ``out/crossval.csv`` and ``out/crossval.json`` (the summary
    and ``argv``, complete), each written atomically, and the summary printed; returns the
    summary frame. ``out`` must be empty or missing unless ``force``.

    ``scenario_files`` run after the paper ``scenario`` (None: none), each under its ``name``
    (the ``scenario`` column), ``n_steps`` steps (None: the file's; 120 for the paper's).
    ``fast_mpc``: the JAX path's cheaper MPC (:func:`crossval`), in the configuration only when
    on (``crossval.json`` as before the option otherwise)."""
    out = Path(out)
    specs = load_scenario_files(scenario_files, n_steps, sensing) if scenario_files else []
    if scenario is None and not specs:
        raise ValueError("give a paper scenario or scenario files")
    config = dict(scenario=scenario, method=method, runs=runs, seed=seed,
                  warm_iterations=list(warm_iterations), dtypes=list(dtypes),
                  diverge_m=diverge_m, n_steps=n_steps, sensing=sensing.to_json())  # fmt: skip
    if scenario_files:
        config["scenario_files"] = [str(p) for p in scenario_files]
    if fast_mpc:
        config["fast_mpc"] = True
    check_out(out, config, force=force)
    outputs.start(out, "crossval.json", {"config": config, "complete": False}, force=force)
    t0 = time.perf_counter()
    frames = [
        crossval(
            case,
            method,
            runs,
            seed,
            warm_iterations=tuple(warm_iterations),
            dtypes=tuple(dtypes),
            diverge_m=diverge_m,
            n_steps=n_steps,
            progress=progress,
            sensing=sensing,
            fast_mpc=fast_mpc,
        )
        for case in ([] if scenario is None else [scenario]) + specs
    ]
    df = frames[0] if len(frames) == 1 else pd.concat(frames, ignore_index=True)
    summary = summarize(df)
    csv = out / _CSV_NAME
    outputs.atomic_write(csv, lambda tmp: df.to_csv(tmp, index=False))
    info = {
        "argv": argv,
        "diverge_m": diverge_m,
        "control_tol": CONTROL_TOL,
        "sensing": sensing.to_json(),
        "seconds": time.perf_counter() - t0,
        "summary": summary.to_dict("records"),
        "config": config,
        "complete": True,
    }
    outputs.atomic_write_json(out / "crossval.json", info)
    _print_summary(summary)
    print(f"wrote {csv}")
    print(f"wrote {out / 'crossval.json'}")
    return summary
