"""``wbjax reproduce`` killed at any point leaves the old complete results or a partial study
that ``--resume`` completes bit for bit; another study's directory is refused unless
``--force``, which swaps the old contents out in one step.

The kills are real (SIGKILL through ``wbjax.outputs.kill_point`` in a subprocess). In the
subprocess ``study.evaluate`` is replaced by a fast deterministic stand-in, since what is
tested here is the file protocol, not the closed loop (whose determinism ``test_study`` checks);
the last test resumes a real study in-process and compares it with the uninterrupted one.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from wbjax import outputs, study
from wbjax.config_types import ConfigError

REPO = Path(__file__).resolve().parents[1]

_CHILD = """
import json, sys
import numpy as np, pandas as pd
from wbjax import rollout, study

def fake_evaluate(scenario, method, *, n_runs, seed, controller, chunk_size, on_chunk=None,
                  **kw):
    # a deterministic stand-in: figures from (scenario, method, seed, run)
    code = int(np.asarray(method.filter)) * 10 + int(np.asarray(method.fusion))
    r = np.arange(n_runs)
    base = 6.0 + 0.01 * code + 0.001 * seed + 0.0001 * float(np.asarray(scenario.suite.gps.std)[0])
    frame = {f: np.zeros(n_runs, np.float32) for f in rollout.RunMetrics._fields}
    frame["min_distance"] = (base + 0.1 * np.sin(r)).astype(np.float32)
    frame["success"] = frame["min_distance"] > 2.8
    frame["run"] = r
    return pd.DataFrame(frame)[["run", *rollout.RunMetrics._fields]]

study.evaluate = fake_evaluate
spec = study.StudySpec(**json.loads(sys.argv[1]))
study.reproduce(spec, sys.argv[2], resume="--resume" in sys.argv, force="--force" in sys.argv,
                log=lambda s: None)
"""

SPEC_A = dict(runs=5, seed=1, scenarios=[2, 3], methods=["none", "CBF"], trajectories=0)
SPEC_B = {**SPEC_A, "seed": 2}


def _run(spec: dict, out: Path, *flags: str, kill: str | None = None) -> int:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop("WBJAX_KILL_AT", None)
    if kill:
        env["WBJAX_KILL_AT"] = kill
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, json.dumps(spec), str(out), *flags],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    if proc.returncode not in (0, -signal.SIGKILL):
        raise AssertionError(proc.stderr[-3000:])
    return proc.returncode


def _results(out: Path) -> dict[str, object]:
    """What a reader finds in ``out``: the manifest and every result file's content."""
    got = {"study.json": json.loads((out / "study.json").read_text())}
    for p in sorted(out.rglob("*")):
        if p.is_file() and p.suffix in (".csv", ".parquet"):
            frame = pd.read_csv(p) if p.suffix == ".csv" else pd.read_parquet(p)
            got[str(p.relative_to(out))] = frame
    return got


def _same(a: dict, b: dict) -> bool:
    if set(a) != set(b):
        return False
    for k in a:
        if k == "study.json":
            keep = ("spec", "complete", "figures")
            if {x: a[k].get(x) for x in keep} != {x: b[k].get(x) for x in keep}:
                return False
            if set(a[k]["seconds_per_cell"]) != set(b[k]["seconds_per_cell"]):
                return False
        else:
            try:
                pd.testing.assert_frame_equal(a[k], b[k], check_exact=True)
            except AssertionError:
                return False
    return True


@pytest.fixture(scope="module")
def straight(tmp_path_factory) -> dict[str, dict]:
    """Studies A and B run without interruption (``"A_dir"``: A's directory, to copy)."""
    base = tmp_path_factory.mktemp("straight")
    found = {}
    for name, spec in (("A", SPEC_A), ("B", SPEC_B)):
        assert _run(spec, base / name) == 0
        found[name] = _results(base / name)
        assert found[name]["study.json"]["complete"] is True
    found["A_dir"] = base / "A"
    return found


def _copy_of_a(straight, tmp_path) -> Path:
    out = tmp_path / "study"
    shutil.copytree(straight["A_dir"], out)
    return out


# kill points of study.reproduce (4 cells): after the swap, mid-cell (file written, manifest not
# yet), after a cell, before the figures
KILLS = ["manifest", "cell-file:1", "cell:3", "runs"]


@pytest.mark.parametrize("kill", KILLS)
def test_a_killed_forced_study_leaves_a_resumable_partial(kill, straight, tmp_path):
    """B replacing A with --force, killed: the directory is B's partial (never A's files
    beside B's), and --resume finishes it to exactly the uninterrupted B."""
    out = _copy_of_a(straight, tmp_path)
    assert _run(SPEC_B, out, "--force", kill=kill) == -signal.SIGKILL
    partial = _results(out)
    manifest = partial["study.json"]
    assert manifest["spec"]["seed"] == 2 and manifest["complete"] is False
    done = set(manifest["seconds_per_cell"])
    cells = {k for k in partial if k.startswith("cells/")}
    want = {f"cells/scenario{c.split('/')[0][8:]}_{c.split('/')[1]}.parquet" for c in done}
    assert want <= cells  # every cell the manifest lists is on disk ...
    for k in cells:  # ... and every cell on disk is B's (A's never survive the swap)
        pd.testing.assert_frame_equal(partial[k], straight["B"][k], check_exact=True)
    if "summary.csv" in partial:  # the table of exactly B's finished cells, never A's
        rows = partial["summary.csv"][["scenario", "method"]].values.tolist()
        assert {f"scenario{k}/{m}" for k, m in rows} == done
        assert partial["summary.csv"]["runs"].eq(5).all()
    assert "runs.parquet" not in partial or kill == "runs"
    with pytest.raises(ConfigError, match="pass --resume"):
        study.check_out(study.StudySpec(**SPEC_B), out)
    assert _run(SPEC_B, out, "--resume") == 0
    assert _same(_results(out), straight["B"])


def test_a_killed_study_in_a_fresh_directory_resumes(straight, tmp_path):
    out = tmp_path / "study"
    assert _run(SPEC_A, out, kill="cell:2") == -signal.SIGKILL
    assert _run(SPEC_A, out, "--resume") == 0
    assert _same(_results(out), straight["A"])


def test_another_study_is_refused_and_the_old_one_kept(straight, tmp_path):
    out = _copy_of_a(straight, tmp_path)
    before = _results(out)
    for flags in ((), ("--resume",)):
        with pytest.raises(ConfigError, match="different study"):
            study.check_out(study.StudySpec(**SPEC_B), out, resume=bool(flags))
    with pytest.raises(ConfigError, match=r"already holds this study \(complete\)"):
        study.check_out(study.StudySpec(**SPEC_A), out)
    assert _same(before, straight["A"])
    # B with --force killed after the check, before the swap: A stays, whole and complete
    assert _run(SPEC_B, out, "--force", kill="claimed") == -signal.SIGKILL
    assert _same(_results(out), straight["A"])


def test_the_command_line_refuses_another_study_with_status_2(straight, tmp_path):
    out = _copy_of_a(straight, tmp_path)
    argv = ["reproduce", "--runs", "5", "--seed", "2", "--scenarios", "2,3", "--methods",
            "none,CBF", "--trajectories", "0", "--out", str(out)]  # fmt: skip
    proc = subprocess.run([sys.executable, "-m", "wbjax", *argv], capture_output=True,
                          text=True, timeout=120, cwd=REPO)  # fmt: skip
    assert proc.returncode == 2 and "different study" in proc.stderr and "--force" in proc.stderr
    assert _same(_results(out), straight["A"])


def test_a_real_study_resumed_equals_the_straight_one(tmp_path):
    """The real closed loop (4 runs, the shapes test_study compiles): drop a finished cell
    from a complete study, resume, and get the same files bit for bit."""
    spec = study.StudySpec(runs=4, scenarios=(2,), methods=("none", "WB-CVaR-CBF"),
                           trajectories=0)  # fmt: skip
    out = tmp_path / "real"
    study.reproduce(spec, out, log=lambda s: None)
    whole = _results(out)
    record = json.loads((out / "study.json").read_text())
    del record["seconds_per_cell"]["scenario2/WB-CVaR-CBF"]
    record["complete"] = False
    outputs.atomic_write_json(out / "study.json", record)
    (out / "cells" / "scenario2_WB-CVaR-CBF.parquet").unlink()
    (out / "runs.parquet").unlink()
    lines = []
    study.reproduce(spec, out, resume=True, log=lines.append)
    assert lines == [f"resume: 1 cells already written in {out}"]
    assert _same(_results(out), whole)
