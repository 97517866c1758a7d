"""``wbjax sweep``: config validation, one compilation for a 12-cell grid, kill and resume, Dask.

One tiny sweep (scenario 2, 2 methods x 2 eps x 3 weights = 12 cells, 8 runs of 40 steps) is run
in this process once (module fixture) and is the reference every other path must reproduce to
the last bit: a two-worker local Dask cluster, a subprocess SIGKILLed after 5 cells and resumed
here, the command line. The reference's one compilation is also written to a persistent JAX
compilation cache in the module's temporary directory, which the Dask workers and the
subprocess read, so they load that executable instead of compiling again (a cache miss would
only cost time).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from wbjax import cli, metrics, rollout, scenarios, sensors, study, sweep, sweep_config
from wbjax.config_types import ConfigError

REPO = Path(__file__).resolve().parents[1]

TINY = """
[sweep]
scenarios = [2]
methods = ["WB-CVaR-CBF", "WB-Gauss-CBF"]
runs = 8
seed = 1
chunk_size = 8
n_steps = 40

[grid]
eps = [0.05, 0.2]
weights = [[0.4, 0.4, 0.2], [0.6, 0.2, 0.2], [0.2, 0.2, 0.6]]
"""


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    (d / "tiny.toml").write_text(TINY)
    return d


@pytest.fixture(scope="module")
def spec(workdir):
    return sweep_config.load_config(workdir / "tiny.toml")


@pytest.fixture(scope="module")
def reference(spec, workdir):
    """The uninterrupted single-process sweep: (results frame, compilations it added)."""
    from jax.experimental.compilation_cache import compilation_cache

    config = sweep.build_cell(sweep_config.cells(spec)[0], spec.n_steps)[2]
    before = rollout.n_compiled(config)
    # this one compilation also goes to the persistent cache the workers and subprocess read
    jax.config.update("jax_compilation_cache_dir", str(workdir / "jax_cache"))
    compilation_cache.reset_cache()
    try:
        results = sweep.run_sweep(spec, workdir / "single", plots=False, log=lambda s: None)
    finally:
        jax.config.update("jax_compilation_cache_dir", None)
        compilation_cache.reset_cache()
    return results, rollout.n_compiled(config) - before


# ----------------------------------------------------------------------------- validation


def _parse(text: str):
    import tomllib

    return sweep_config.parse_config(tomllib.loads(text))


BASE = '[sweep]\nscenarios = [2]\nmethods = ["WB-CVaR-CBF"]\nruns = 10\n'


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("[grid]\nepsilon = [0.1]\n", r"unknown key\(s\) \['epsilon'\]"),
        ("[grid]\neps = [0.0]\n", r"eps: 0.0 must be > 0"),
        ("[grid]\neps = [1.0]\n", r"eps: 1.0 must be < 1"),
        ('[grid]\neps = ["0.1"]\n', "eps: expected a number"),
        ("[grid]\neps = 0.1\n", "eps: expected a non-empty list"),
        ("[grid]\neps = []\n", "eps: expected a non-empty list"),
        ("[grid]\neps = [0.1, 0.1]\n", "eps: repeated values"),
        ("[grid]\nweights = [[0.5, 0.5]]\n", "weights: expected 3 positive numbers"),
        ("[grid]\nweights = [[0.5, 0.6, -0.1]]\n", "must be 3 positive finite numbers"),
        ("[grid]\nweights = [[0.5, 0.5, 0.5]]\n", "must sum to 1"),
        ("[grid]\nweights = [0.4, 0.4, 0.2]\n", "weights: expected a list of lists"),
        ("[grid]\nsamples = [[10, 0]]\n", "samples: .* must be >= 1"),
        ("[grid]\nsamples = [[10.0, 10]]\n", "samples: each entry must be 2 integers"),
        ("[grid]\nsigma_gps = [-0.5]\n", "sigma_gps: -0.5 must be > 0"),
        ("[grid]\nv2x_dropout = [1.0]\n", "v2x_dropout: 1.0 must be < 1"),
        ("[grid]\ncbf_gains = [[1.0]]\n", "cbf_gains: each entry must be 2 numbers"),
        ("[grid]\ndetect_range = [0]\n", "detect_range: 0 must be > 0"),
        ("[grids]\neps = [0.1]\n", r"unknown table\(s\) \['grids'\]"),
        ("[grid]\ngps_tau = [-1.0]\n", "gps_tau: -1.0 must be >= 0"),
        ("[grid]\ngps_tau = [nan]\n", "gps_tau: expected a finite number"),
        ("[grid]\nrate_v2x = [0.0]\n", "rate_v2x: 0.0 must be > 0"),
        ("[grid]\nrate_lidar = [-10]\n", "rate_lidar: -10 must be > 0"),
        ("[grid]\nlatency_camera = [-0.1]\n", "latency_camera: -0.1 must be >= 0"),
        ("[grid]\nlatency_v2x = [inf]\n", "latency_v2x: expected a finite number"),
        ("[grid]\nlatency_v2x = [6.0]\n", r"latency_v2x: 6.0 s must be shorter than the run"),
        ("[grid]\nrelative_frame = [1]\n", "relative_frame: expected true or false"),
    ],
)
def test_grid_validation_names_the_fault(extra, match):
    with pytest.raises(ConfigError, match=match):
        _parse(BASE + extra)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('[sweep]\nscenarios = [2]\nmethods = ["WB-CVaR-CBF"]\n', "missing 'runs'"),
        ('[sweep]\nscenarios = [4]\nmethods = ["CBF"]\nruns = 1\n', "scenarios: 1, 2 and/or 3"),
        ('[sweep]\nscenarios = [2]\nmethods = ["MPC"]\nruns = 1\n', r"unknown \['MPC'\]"),
        ('[sweep]\nscenarios = [2]\nmethods = ["CBF"]\nruns = 0\n', "runs: must be >= 1"),
        ('[sweep]\nscenarios = [2]\nmethods = ["CBF"]\nruns = 1.5\n', "runs: expected an integer"),
        ('[sweep]\nscenarios = [2]\nmethods = ["CBF"]\nruns = 1\nseed = true\n', "seed"),
        ('[sweep]\nscenarios = [2]\nmethods = ["CBF"]\nruns = 1\nworkers = 2\n', "unknown key"),
        (BASE + "fast_mpc = 1\n", r"\[sweep\] fast_mpc: expected true or false, got 1"),
        (BASE + 'fast_mpc = "yes"\n', r"\[sweep\] fast_mpc: expected true or false"),
        ("[grid]\neps = [0.1]\n", r"missing the \[sweep\] table"),
    ],
)
def test_sweep_table_validation_names_the_fault(text, match):
    with pytest.raises(ConfigError, match=match):
        _parse(text)


def test_load_config_reports_file_and_syntax_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        sweep_config.load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep\nruns = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        sweep_config.load_config(bad)
    bad.write_text(BASE + "[grid]\neps = [2.0]\n")
    with pytest.raises(ConfigError, match=r"bad.toml: \[grid\] eps"):
        sweep_config.load_config(bad)


def test_cli_rejects_bad_configs_and_flags(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(BASE + "[grid]\nweights = [[1, 2]]\n")
    assert cli.main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "weights: expected 3 positive numbers" in capsys.readouterr().err
    for argv in (["--local-cluster", "0"], ["--local-cluster", "2", "--scheduler", "tcp://x:1"]):
        with pytest.raises(SystemExit) as exc:
            cli.main(["sweep", str(bad), *argv])
        assert exc.value.code == 2


def test_cli_reports_an_unreachable_scheduler(tmp_path, capsys):
    import dask
    import distributed  # noqa: F401  (its config defaults must exist before config.set)

    good = tmp_path / "good.toml"
    good.write_text(BASE)
    for address, match in [("tcp://127.0.0.1:1", "Timed out"), ("nohost", "missing port")]:
        with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
            argv = ["sweep", str(good), "--out", str(tmp_path / "o"), "--scheduler", address]
            assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert "cannot connect to the Dask scheduler" in err and match in err, err
    assert not (tmp_path / "o" / "results.parquet").exists()


def test_shipped_configs_parse_and_expand():
    expect = {"paper": 12, "risk_levels": 32, "sensor_weights": 72, "noise": 60, "dropout": 24}
    expect["all_methods"] = 21
    expect |= {"calibration_iid": 20, "calibration_realistic": 30, "latency_tau": 36}
    for name, n in expect.items():
        spec = sweep_config.load_config(REPO / "sweeps" / f"{name}.toml")
        assert len(sweep_config.cells(spec)) == n, name
    w = sweep_config.load_config(REPO / "sweeps" / "sensor_weights.toml").grid[0][1]
    assert all(min(x) >= 0.1 - 1e-12 and abs(sum(x) - 1) < 1e-9 for x in w)


def test_default_cell_is_the_paper_scenario_bit_for_bit():
    """A cell at the defaults builds exactly reproduce's scenario and method (so paper.toml's
    cells are reproduce's), including the preset sensors this module mirrors."""
    spec = _parse('[sweep]\nscenarios = [1, 2, 3]\nmethods = ["WB-CVaR-CBF"]\nruns = 1\n')
    for cell in sweep_config.cells(spec):
        scen, method, config = sweep.build_cell(cell)
        ref = scenarios.paper_scenario(cell["scenario"])
        assert config == rollout.DEFAULT_ROLLOUT
        for a, b in zip(jax.tree.leaves(scen), jax.tree.leaves(ref), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            assert np.asarray(a).dtype == np.asarray(b).dtype
        for a, b in zip(method, rollout.method("WB-CVaR-CBF"), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        preset = sensors.preset(cell["scenario"])
        assert np.float32(cell["sigma_gps"]) == preset.gps.std[0]
        assert np.float32(cell["mu_v2x"]) == preset.obstacle.bias[2, 0]


def test_sensing_axes_build_the_suite():
    """The sensor-process axes reach the scenario's suite (wbjax.sensors.with_sensing's)."""
    from wbjax.rt.sensors import SensingSpec

    text = BASE + (
        "[grid]\ngps_tau = [0.0, 30.0]\nrate_v2x = [inf, 2.0]\nlatency_v2x = [0.5]\n"
        "relative_frame = [true]\n"
    )
    spec = _parse(text)
    cells = sweep.cells(spec)
    assert len(cells) == 4 and {c["rate_v2x"] for c in cells} == {float("inf"), 2.0}
    scen = sweep.build_cell(cells[3])[0]
    want = sensors.with_sensing(
        sensors.preset(2),
        SensingSpec(gps_tau=30.0, rates=(float("inf"), float("inf"), 2.0),
                    latencies=(0.0, 0.0, 0.5), relative_frame=True),
    )  # fmt: skip
    for a, b in zip(jax.tree.leaves(scen.suite), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert json.loads(json.dumps(spec.to_json()))["grid"]["rate_v2x"] == ["inf", 2.0]


# ----------------------------------------------------------------------------- the sweep


def test_sweep_compiles_once_for_all_methods_and_cells(reference, spec):
    results, compiled = reference
    assert len(results) == 12 and results["cell"].tolist() == list(range(12))
    assert set(results["method"]) == {"WB-CVaR-CBF", "WB-Gauss-CBF"}
    assert compiled == 1  # 12 cells over eps, weights and two methods: one compilation
    names = list(results.columns)
    assert names[: len(sweep_config.PARAM_COLUMNS)] == list(sweep_config.PARAM_COLUMNS)
    assert set(metrics.SUMMARY_COLUMNS) <= set(names)


def test_a_cell_row_is_the_summary_of_its_runs(reference, spec):
    """Cell 4 (WB-CVaR-CBF, eps 0.2, weights 0.6/0.2/0.2) against study.evaluate on a scenario
    and method built here from the public constructors."""
    results, _ = reference
    row = results.iloc[4]
    assert (row["method"], row["eps"], row["w_lidar"]) == ("WB-CVaR-CBF", 0.2, 0.6)
    timing = scenarios.Timing(n_steps=40)
    suite = sensors.make_suite(sigma_gps=0.5, lidar=(0.0, 0.1), camera=(0.0, 0.2), v2x=(0.0, 1.0))
    scen = scenarios.paper_scenario(2, timing=timing, suite=suite)
    runs = study.evaluate(
        scen, rollout.method("WB-CVaR-CBF", weights=(0.6, 0.2, 0.2), eps=0.2), n_runs=8, seed=1,
        config=rollout.RolloutConfig(timing=timing), chunk_size=8,
    )  # fmt: skip
    runs.insert(0, "method", "WB-CVaR-CBF")
    runs.insert(0, "scenario", 2)
    ref = metrics.summarize(runs).iloc[0]
    for col in metrics.SUMMARY_COLUMNS:
        assert row[col] == ref[col] or (pd.isna(row[col]) and pd.isna(ref[col])), col


def _env(workdir, **extra):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(workdir / "jax_cache"))
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env.update(extra)
    return env


def test_two_worker_local_cluster_equals_one_process(reference, spec, workdir, monkeypatch):
    """A running two-worker cluster, reached as a user would: ``wbjax sweep --scheduler``."""
    from dask.distributed import Client, LocalCluster

    results, _ = reference
    for key, value in _env(workdir).items():
        monkeypatch.setenv(key, value)  # the workers inherit it (and the compilation cache)
    out = workdir / "dask"
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, memory_limit=0
    ) as cluster:  # fmt: skip
        argv = ["sweep", str(workdir / "tiny.toml"), "--out", str(out), "--no-progress"]
        argv += ["--no-plots", "--scheduler", cluster.scheduler_address]
        assert cli.main(argv) == 0
        config = sweep.build_cell(sweep_config.cells(spec)[0], spec.n_steps)[2]
        with Client(cluster) as client:
            per_worker = client.run(lambda: rollout.n_compiled(config))
    assert json.loads((out / "timings.json").read_text())["workers"] == 2
    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "results.parquet"),
        pd.read_parquet(workdir / "single" / "results.parquet"),
        check_exact=True,
    )
    assert sorted(per_worker.values()) == [1, 1]  # both workers ran cells, one compile each


_KILLED = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
from wbjax import sweep, sweep_config
sweep.run_sweep(sweep_config.load_config(sys.argv[1]), sys.argv[2], plots=False)
"""


def test_killed_sweep_resumes_to_the_same_results(reference, spec, workdir):
    results, _ = reference
    out = workdir / "killed"
    proc = subprocess.run(
        [sys.executable, "-c", _KILLED, str(workdir / "tiny.toml"), str(out)],
        cwd=REPO, env=_env(workdir, WBJAX_KILL_AT="sweep-cell:5"), capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-3000:]
    # every finished cell is on disk, and results.parquet holds exactly those
    assert sorted(p.name for p in (out / "cells").iterdir()) == [
        f"cell{i:06d}.parquet" for i in range(5)
    ]
    partial = pd.read_parquet(out / "results.parquet")
    pd.testing.assert_frame_equal(partial, results.iloc[:5], check_exact=True)
    with pytest.raises(ConfigError, match="pass --resume"):
        sweep.run_sweep(spec, out, plots=False)
    other = sweep_config.SweepSpec(**{**spec.__dict__, "seed": 2})
    with pytest.raises(ConfigError, match="different sweep"):
        sweep.run_sweep(other, out, resume=True, plots=False)
    assert len(sweep.pending_cells(spec, out)) == 7
    resumed = sweep.run_sweep(spec, out, resume=True, plots=False, log=lambda s: None)
    pd.testing.assert_frame_equal(resumed, results, check_exact=True)
    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "results.parquet"),
        pd.read_parquet(workdir / "single" / "results.parquet"),
        check_exact=True,
    )
    assert json.loads((out / "timings.json").read_text())["cells_run"] == 7


def test_stray_cells_and_broken_manifests_are_refused_and_force_replaces(reference, spec, workdir):
    """A directory with cells but no sweep.json (another run's leftovers) is never reused, an
    empty sweep.json is an error, not a crash; --force swaps the old contents out."""
    results, _ = reference
    out = workdir / "stray"
    (out / "cells").mkdir(parents=True)
    shutil.copy(workdir / "single" / "cells" / "cell000000.parquet", out / "cells")
    with pytest.raises(ConfigError, match="no sweep.json"):
        sweep.run_sweep(spec, out, resume=True, plots=False)
    (out / "sweep.json").write_text("")
    with pytest.raises(ConfigError, match="not a readable manifest"):
        sweep.run_sweep(spec, out, resume=True, plots=False)
    one = sweep_config.SweepSpec(**{**spec.__dict__, "methods": spec.methods[:1],
                             "grid": (("eps", (0.05,)),)})  # fmt: skip
    got = sweep.run_sweep(one, out, force=True, plots=False, log=lambda s: None)
    assert sorted(p.name for p in (out / "cells").iterdir()) == ["cell000000.parquet"]
    assert json.loads((out / "sweep.json").read_text())["config"] == one.to_json()
    cols = [c for c in results.columns if c != "cell"]
    pd.testing.assert_frame_equal(got[cols], results.iloc[:1][cols], check_exact=True)


def test_cli_writes_results_and_figures(reference, workdir, capsys):
    results, _ = reference
    out = workdir / "cli"
    argv = ["sweep", str(workdir / "tiny.toml"), "--out", str(out), "--no-progress", "--runs", "8"]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "12 cells" in text and "cells/min" in text
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), results)
    for name in ("sr_mdp_vs_eps.png", "sr_simplex_scenario2.png"):
        assert (out / name).stat().st_size > 10_000
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["config"]["grid"]["eps"] == [0.05, 0.2]


def test_a_degenerate_cell_is_printed_and_recorded(tmp_path, monkeypatch):
    """A cell whose filter was infeasible at every step gets a warning with the share, in the
    log and in timings.json, and its row stays as computed (run_cell stubbed: no compilation)."""
    spec = _parse(BASE + "[grid]\neps = [0.05, 0.2]\n")
    summary = {c: 1.0 for c in metrics.SUMMARY_COLUMNS if c not in ("scenario", "method")}

    def fake_run_cell(cell, *args, on_chunk=None):
        reason = "the filter was infeasible at 100.0% of its steps" if cell["cell"] == 1 else None
        return {**cell, **summary, sweep.DEGENERATE_KEY: reason}

    monkeypatch.setattr(sweep, "run_cell", fake_run_cell)
    lines = []
    results = sweep.run_sweep(spec, tmp_path / "s", plots=False, log=lines.append)
    assert lines == [
        "warning: cell 1 is degenerate: the filter was infeasible at 100.0% of its steps"
    ]
    timing = json.loads((tmp_path / "s" / "timings.json").read_text())
    assert timing["degenerate_cells"] == {"1": "the filter was infeasible at 100.0% of its steps"}
    assert sweep.DEGENERATE_KEY not in results.columns
    assert sweep.DEGENERATE_KEY not in pd.read_parquet(
        tmp_path / "s" / "cells" / "cell000001.parquet"
    )


# ----------------------------------------------------------------------------- scenario files


def _with_files(tmp_path, files, extra=""):
    cfg = tmp_path / "k.toml"
    names = ", ".join(f'"{f}"' for f in files)
    cfg.write_text(f'[sweep]\nscenario_files = [{names}]\nmethods = ["CBF"]\nruns = 2\n{extra}')
    return cfg


def test_scenario_files_resolve_against_the_sweep_file_and_label_cells(tmp_path):
    """Paths relative to the sweep file; cells of the paper scenarios then the files', labelled
    by name (paper ones as "2"), the axes a grid leaves out at the file's values; a paper sweep's
    manifest has no scenario_files key (its sweep.json as before)."""
    (tmp_path / "sub").mkdir()
    for name in ("two-crossing", "group-of-three"):
        src = REPO / "wbjax" / "data" / "scenarios" / f"{name}.toml"
        shutil.copy(src, tmp_path / "sub" / src.name)
    cfg = _with_files(
        tmp_path, ["sub/two-crossing.toml", "sub/group-of-three.toml"],
        "scenarios = [2]\n[grid]\neps = [0.05, 0.1]\n",
    )  # fmt: skip
    spec = sweep_config.load_config(cfg)
    assert spec.scenario_files == (str(tmp_path / "sub" / "two-crossing.toml"),
                                   str(tmp_path / "sub" / "group-of-three.toml"))  # fmt: skip
    assert spec.to_json()["scenario_files"] == list(spec.scenario_files)
    cs = sweep_config.cells(spec)
    assert [c["scenario"] for c in cs] == ["2", "2", "two-crossing", "two-crossing",
                                           "group-of-three", "group-of-three"]  # fmt: skip
    assert [c["scenario_file"] for c in cs[:2]] == ["", ""]
    g3 = cs[-1]
    assert g3["v2x_dropout"] == 0.2 and g3["sigma_gps"] == 0.5 and np.isnan(g3["vru_speed"])
    assert "scenario_files" not in _parse(BASE).to_json()
    assert "scenario_file" not in sweep_config.cells(_parse(BASE))[0]


def test_a_paper_scenario_file_cell_is_the_paper_cell_bit_for_bit(tmp_path):
    """``paper2.toml`` through build_file_cell builds the paper scenario 2 cell's scenario,
    method and config, bit for bit (the independent path: the preset and build_cell)."""
    cfg = _with_files(tmp_path, [str(REPO / "wbjax" / "data" / "scenarios" / "paper2.toml")],
                      "scenarios = [2]\n")  # fmt: skip
    paper, file = sweep_config.cells(sweep_config.load_config(cfg))
    a, b = sweep.build_cell(paper), sweep.build_cell(file)
    assert a[2] == b[2]
    assert jax.tree.structure(a[:2]) == jax.tree.structure(b[:2])
    for x, y in zip(jax.tree.leaves(a[:2]), jax.tree.leaves(b[:2]), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize(
    ("files", "extra", "needles"),
    [
        (["missing.toml"], "", ["[sweep] scenario_files", "missing.toml", "cannot read"]),
        (["bad.toml"], "", ["[sweep] scenario_files", "bad.toml", "steps"]),
        (["two.toml", "two.toml"], "", ["[sweep] scenario_files", "name"]),
        (["two.toml"], "[grid]\nvru_speed = [4.0]\n", ["[grid] vru_speed", "scenario_files"]),
        (["two.toml"], "[grid]\nlatency_v2x = [7.0]\n", ["[grid] latency_v2x", "two.toml"]),
    ],
)
def test_cli_bad_scenario_files_exit_2_naming_file_and_key(tmp_path, capsys, files, extra,
                                                           needles):  # fmt: skip
    text = (REPO / "wbjax" / "data" / "scenarios" / "two-crossing.toml").read_text()
    (tmp_path / "two.toml").write_text(text)
    (tmp_path / "bad.toml").write_text(text.replace("steps = 140", 'steps = "140"'))
    cfg = _with_files(tmp_path, files, extra)
    assert cli.main(["sweep", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert all(n in err for n in needles), err
    assert not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- the cheaper MPC


def test_fast_mpc_key_reaches_every_cell_config_and_only_its_manifest(tmp_path):
    """``[sweep] fast_mpc = true``: every cell's RolloutConfig (paper and scenario-file cells)
    is the default one with ``rollout.FAST_MPC``; without the key (or ``false``) the configs
    and ``sweep.json``'s config are as before the option (old sweeps resume)."""
    two = REPO / "wbjax" / "data" / "scenarios" / "two-crossing.toml"
    text = f'[sweep]\nscenarios = [2]\nscenario_files = ["{two}"]\nmethods = ["CBF"]\nruns = 2\n'
    plain, off, fast = (_parse(text + extra) for extra in ("", "fast_mpc = false\n",
                                                           "fast_mpc = true\n"))  # fmt: skip
    assert (plain.fast_mpc, off.fast_mpc, fast.fast_mpc) == (False, False, True)
    assert plain == off and plain.to_json() == off.to_json()
    assert "fast_mpc" not in plain.to_json() and fast.to_json()["fast_mpc"] is True
    assert {k: v for k, v in fast.to_json().items() if k != "fast_mpc"} == plain.to_json()
    cells = sweep_config.cells(plain)
    assert cells == sweep_config.cells(fast) and len(cells) == 2
    for cell in cells:
        default = sweep.build_cell(cell, plain.n_steps)[2]
        assert (default.mpc_layout, default.mpc_tol) == ("array", None)
        assert sweep.build_cell(cell, plain.n_steps, fast_mpc=False)[2] == default
        assert sweep.build_cell(cell, fast.n_steps, fast.fast_mpc)[2] == (
            default._replace(**rollout.FAST_MPC)
        )


@pytest.mark.parametrize("flag", [False, True])
def test_cli_fast_mpc_reaches_the_cells_and_the_manifest(tmp_path, monkeypatch, flag):
    """``wbjax sweep --fast-mpc`` turns the option on whatever the file says (here ``false``):
    each cell's run gets it and builds its config with ``rollout.FAST_MPC``; ``sweep.json``
    records it. Without the flag nothing changes (run_cell stubbed: no compilation)."""
    cfg = tmp_path / "s.toml"
    cfg.write_text(BASE + "fast_mpc = false\n[grid]\neps = [0.05, 0.2]\n")
    summary = {c: 1.0 for c in metrics.SUMMARY_COLUMNS if c not in ("scenario", "method")}
    seen = []

    def fake_run_cell(cell, runs, seed, chunk_size, n_steps, x64=None, fast_mpc=False,
                      on_chunk=None):  # fmt: skip
        seen.append(sweep.build_cell(cell, n_steps, fast_mpc)[2])
        return {**cell, **summary, sweep.DEGENERATE_KEY: None}

    monkeypatch.setattr(sweep, "run_cell", fake_run_cell)
    out = tmp_path / "o"
    argv = ["sweep", str(cfg), "--out", str(out), "--no-progress", "--no-plots", "--no-cache"]
    assert cli.main(argv + (["--fast-mpc"] if flag else [])) == 0
    default = rollout.RolloutConfig(timing=scenarios.Timing(n_steps=120), samples=(10, 10))
    assert seen == [default._replace(**rollout.FAST_MPC) if flag else default] * 2
    config = json.loads((out / "sweep.json").read_text())["config"]
    assert config.get("fast_mpc", "absent") == (True if flag else "absent")
