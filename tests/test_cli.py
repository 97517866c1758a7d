"""Tests of the ``wbjax`` command line (wbjax.cli) and the fusion demo behind it (wbjax.demo).

The CLI runs in-process through ``main(argv)`` (argparse exits raise ``SystemExit``); one
subprocess call checks the installed entry point. The demo's figures are checked against an
independent numpy computation: the paper's sensors are isotropic, so every fusion has a closed
form (the barycenter's covariance is ``(sum_s w_s sigma_s)^2 I``). Tolerance 1e-5: the demo
runs in float32 (readings ~10 m, so ~1e-6 rounding) and writes 6 decimals.
"""

import argparse
import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from wbjax import cli, demo, sensors

STEPS = 20
SEED = 7


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = cli.build_parser()
    (action,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _exit_code(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    return exc.value.code


# ----------------------------------------------------------------------------- help


def test_top_level_help_lists_every_command(capsys):
    assert _exit_code(["--help"]) == 0
    out = capsys.readouterr().out
    assert "--version" in out
    for name in cli.COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_subcommand_help_documents_every_flag(name, capsys):
    assert _exit_code([name, "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # undo argparse's line wrapping
    assert cli.COMMANDS[name].description.split(".")[0] in out
    for action in _subparsers()[name]._actions:
        if action.help == argparse.SUPPRESS or "-h" in action.option_strings:
            continue
        for flag in action.option_strings:
            assert flag in out
        assert "default" in action.help, f"{name} {action.option_strings}: no default in help"


def test_demo_help_states_the_demo_constants():
    text = cli.COMMANDS["demo"].description
    x, y = demo.DEFAULT_OBSTACLE_POSITION
    assert f"({x:g}, {y:g}) m" in text
    assert tuple(demo.DEFAULT_AV_POSITION) == (0.0, 0.0) and "origin" in text


def test_demo_defaults_match_the_library():
    """The CLI repeats the demo's defaults (so --help imports no JAX); they must agree."""
    args = cli.build_parser().parse_args(["demo"])
    assert args.steps == demo.DEFAULT_STEPS
    assert args.weights == demo.PAPER_WEIGHTS
    scenario = next(a for a in _subparsers()["demo"]._actions if a.dest == "scenario")
    assert tuple(scenario.choices) == tuple(sorted(sensors.PRESETS))


def test_version(capsys):
    assert _exit_code(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"wbjax {cli.__version__}"


def test_no_command_is_an_error(capsys):
    assert _exit_code([]) == 2
    assert "COMMAND" in capsys.readouterr().err


def test_register_refuses_duplicates():
    with pytest.raises(ValueError, match="already registered"):
        cli.register("demo", lambda p: None, lambda a: 0, help="x", description="x")


def test_installed_entry_point_help():
    exe = Path(sys.executable).with_name("wbjax")
    cmd = [str(exe), "--help"] if exe.exists() else [sys.executable, "-m", "wbjax", "--help"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "demo" in proc.stdout and "presets" in proc.stdout


# ----------------------------------------------------------------------------- demo


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory) -> tuple[Path, str]:
    """One end-to-end ``wbjax demo`` run into a not-yet-existing nested directory."""
    out = tmp_path_factory.mktemp("demo") / "nested" / "out"
    argv = ["demo", "--scenario", "3", "--seed", str(SEED), "--steps", str(STEPS)]
    argv += ["--weights", "0.5,0.3,0.2", "--out", str(out)]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main(argv) == 0
    return out, buf.getvalue()


def test_demo_writes_the_three_files(demo_out):
    out, printed = demo_out
    table = pd.read_csv(out / "fusion_demo.csv")
    assert tuple(table.columns) == demo.RESULT_COLUMNS
    assert tuple(table["method"]) == demo.FUSION_RULES
    assert np.all(np.isfinite(table.drop(columns="method").to_numpy()))
    assert ((table["coverage_95"] >= 0) & (table["coverage_95"] <= 1)).all()

    record = json.loads((out / "fusion_demo.json").read_text())
    assert set(record) == {"inputs", "sensors", "results", "versions"}
    inputs = record["inputs"]
    assert (inputs["scenario"], inputs["seed"], inputs["steps"]) == (3, SEED, STEPS)
    assert inputs["weights"] == {"lidar": 0.5, "camera": 0.3, "v2x": 0.2}
    assert {"wbjax", "jax", "numpy"} <= set(record["versions"])
    pd.testing.assert_frame_equal(pd.DataFrame(record["results"]), table, check_exact=False)
    v2x = next(s for s in record["sensors"] if s["sensor"] == "v2x")
    assert (v2x["bias_x"], v2x["bias_y"]) == (-1.0, -1.0)

    png = (out / "fusion_demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000

    for method in demo.FUSION_RULES:
        assert method in printed
    assert "fusion_demo.png" in printed


def _numpy_reference(weights: np.ndarray) -> pd.DataFrame:
    """The demo's figures from scratch: readings per key (no jit, no vmap), closed-form fusions.

    With sensor stds ``sigma_s`` (isotropic) and readings ``z_s``:
    mean: ``sum_s z_s / 3``, std ``sqrt(sum_s sigma_s^2) / 3``; barycenter: ``sum_s w_s z_s``,
    std ``sum_s w_s sigma_s``; product / CI: information weights ``a_s = c_s / sigma_s^2`` with
    ``c = 1`` / ``c = w``, mean ``sum_s a_s z_s / sum_s a_s``, std ``1 / sqrt(sum_s a_s)``.
    """
    suite = sensors.preset(3)
    truth = np.asarray(demo.DEFAULT_OBSTACLE_POSITION)
    av = np.asarray(demo.DEFAULT_AV_POSITION)
    keys = jax.random.split(jax.random.key(SEED), STEPS)
    z = np.stack(
        [np.asarray(sensors.sample_readings(k, suite, av, truth).obstacle) for k in keys]
    ).astype(np.float64)  # (T, 3, 2)
    sigma = np.asarray(suite.obstacle.std, np.float64)[:, 0]
    info = {"product": 1.0 / sigma**2, "ci": weights / sigma**2}
    fused = {
        "wb": (z.transpose(0, 2, 1) @ weights, weights @ sigma),
        "mean": (z.mean(axis=1), np.sqrt(np.sum(sigma**2)) / 3),
        **{m: (z.transpose(0, 2, 1) @ a / a.sum(), 1 / np.sqrt(a.sum())) for m, a in info.items()},
    }
    rows = []
    for method in demo.FUSION_RULES:
        mean, std = fused[method]
        err = mean - truth
        cover = np.mean(np.sum(err**2, axis=1) / std**2 <= 5.991464547107979)
        rows.append(
            {
                "method": method,
                "bias_x": err[:, 0].mean(),
                "bias_y": err[:, 1].mean(),
                "rms_error": np.sqrt(np.mean(np.sum(err**2, axis=1))),
                "error_std_x": err[:, 0].std(ddof=1),
                "error_std_y": err[:, 1].std(ddof=1),
                "fused_std_x": std,
                "fused_std_y": std,
                "coverage_95": cover,
                "coverage_se": np.sqrt(cover * (1 - cover) / STEPS),
            }
        )
    return pd.DataFrame(rows)


def test_demo_figures_match_numpy(demo_out):
    out, _ = demo_out
    table = pd.read_csv(out / "fusion_demo.csv")
    ref = _numpy_reference(np.array([0.5, 0.3, 0.2]))
    cols = [c for c in demo.RESULT_COLUMNS if c not in ("method", "coverage_95", "coverage_se")]
    np.testing.assert_allclose(table[cols].to_numpy(), ref[cols].to_numpy(), rtol=0, atol=1e-5)
    # Coverage counts steps, so it is exact unless a step sits on the ellipse (not at this seed).
    np.testing.assert_allclose(table["coverage_95"], ref["coverage_95"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(table["coverage_se"], ref["coverage_se"], rtol=0, atol=1e-6)


def test_demo_fusion_compiles_once(demo_out):
    """Scenario, seed and weights are traced: new values reuse the compiled batch."""
    before = demo._fuse_steps._cache_size()
    assert before >= 1
    for scenario, seed, w in [(1, 1, (0.2, 0.3, 0.5)), (2, 2, (1 / 3, 1 / 3, 1 / 3))]:
        demo.draw_and_fuse(scenario=scenario, seed=seed, steps=STEPS, weights=w)
    assert demo._fuse_steps._cache_size() == before


def test_simulate_validates_at_the_edge():
    with pytest.raises(ValueError, match="steps"):
        demo.draw_and_fuse(steps=0)
    with pytest.raises(ValueError, match="sum to 1"):
        demo.draw_and_fuse(steps=1, weights=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="preset"):
        demo.draw_and_fuse(scenario=4, steps=1)


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["--weights", "0.5,0.5,0.5"], ["--weights", "sum to 1", "1.5"]),
        (["--weights", "a,b,c"], ["--weights", "numbers", "'a,b,c'"]),
        (["--weights", "0.5,0.5"], ["--weights", "3 comma-separated"]),
        (["--weights", "1,0,0"], ["--weights", "positive"]),
        (["--scenario", "4"], ["--scenario", "invalid choice: 4"]),
        (["--steps", "0"], ["--steps", ">= 1"]),
        (["--steps", "ten"], ["--steps", "integer"]),
    ],
)
def test_demo_bad_flags_exit_2_naming_the_problem(argv, needles, tmp_path, capsys):
    assert _exit_code(["demo", *argv, "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err
    for needle in needles:
        assert needle in err
    assert not (tmp_path / "never").exists()  # refused before any work


def test_demo_out_must_not_be_a_file(tmp_path, capsys):
    path = tmp_path / "file"
    path.write_text("")
    assert _exit_code(["demo", "--out", str(path)]) == 2
    assert "not a directory" in capsys.readouterr().err


# ----------------------------------------------------------------------------- presets


def test_presets_table_and_json(capsys):
    assert cli.main(["presets"]) == 0
    text = capsys.readouterr().out
    assert "v2x" in text and "biased V2X" in text
    assert cli.main(["presets", "--json"]) == 0
    rows = pd.DataFrame(json.loads(capsys.readouterr().out))
    assert len(rows) == 3 * 4
    row = rows[(rows.scenario == 3) & (rows.sensor == "v2x")].iloc[0]
    assert (row.bias_x, row.bias_y, row.std_x) == (-1.0, -1.0, 1.0)
    gps = rows[rows.sensor == "gps"].set_index("scenario").std_x
    assert gps.to_dict() == {1: 0.1, 2: 0.5, 3: 0.5}
