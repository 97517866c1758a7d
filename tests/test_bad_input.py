"""Bad input through the real command line: exit status 2, a message naming the flag, key or
file, and nothing left behind.

Each case runs ``python -m wbjax ...`` in a fresh subprocess (the installed command as a user
meets it). The cases are the ones issue 19 lists, and their obvious siblings. Flag errors are
found while parsing, before JAX is imported, so each case costs a Python start (~0.3 s);
config-file errors are found before any computation.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
GOLDEN_LOG = REPO / "tests" / "data" / "golden" / "main" / "sil" / "logs" / "run_0001.jsonl"
VEHICLE = (REPO / "wbjax" / "rt" / "data" / "vehicle.toml").read_text()
SWEEP = '[sweep]\nscenarios = [2]\nmethods = ["CBF"]\nruns = 2\nn_steps = 10\n'


def _files(tmp: Path) -> dict[str, Path]:
    """The input files the cases refer to, as ``{NAME}`` placeholders."""
    f = {"TMP": tmp, "FILE": tmp / "a_file"}
    f["FILE"].write_text("")
    f["LATIN1_SWEEP"] = tmp / "latin1.toml"
    f["LATIN1_SWEEP"].write_bytes((SWEEP + "# caf\xe9\n").encode("latin-1"))
    f["SWEEP"] = tmp / "sweep.toml"
    f["SWEEP"].write_text(SWEEP)
    f["TINY_EPS_SWEEP"] = tmp / "tiny_eps.toml"  # eps = 0 in float32: a 100% of infeasible steps
    f["TINY_EPS_SWEEP"].write_text(SWEEP + "[grid]\neps = [0.05, 1e-300]\n")
    f["HUGE_BIAS_SWEEP"] = tmp / "huge_bias.toml"  # inf in float32
    f["HUGE_BIAS_SWEEP"].write_text(SWEEP + "[grid]\nmu_v2x = [1e300]\n")
    f["LATIN1_VEHICLE"] = tmp / "latin1_vehicle.toml"
    f["LATIN1_VEHICLE"].write_bytes((VEHICLE + "# caf\xe9\n").encode("latin-1"))
    f["NODEV_VEHICLE"] = tmp / "nodev.toml"
    f["NODEV_VEHICLE"].write_text(
        VEHICLE.replace('interface = "virtual"', 'interface = "socketcan"').replace(
            'channel = "wbjax"', 'channel = "wbjaxnodev0"'
        )
    )
    f["VEHICLE"] = tmp / "vehicle.toml"
    f["VEHICLE"].write_text(VEHICLE)
    lines = GOLDEN_LOG.read_text().splitlines(keepends=True)  # (made before logs had footers)
    assert json.loads(lines[0])["type"] == "header" and json.loads(lines[-1])["type"] == "cycle"
    logs = {
        "NULL_LOG": lines[:3] + ["null\n"] + lines[3:],
        "LIST_LOG": [lines[0], "[1, 2]\n"] + lines[1:],
        "HEADER_ONLY_LOG": lines[:1],
        "CUT_LOG": lines[:6],
        "NO_HEADER_LOG": lines[1:],
    }
    for name, content in logs.items():
        f[name] = tmp / f"{name.lower()}.jsonl"
        f[name].write_text("".join(content))
    return f


def _run(argv: list[str], tmp: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run(
        [sys.executable, "-m", "wbjax", *argv], cwd=tmp, env=env, capture_output=True,
        text=True, timeout=120,
    )  # fmt: skip


OUT = "{TMP}/out"
"""Where each case would write: it must not exist afterwards."""

CASES = [
    # seeds: a documented range [0, 2^32), no aliasing, no overflow deep inside a run
    ("seed beyond 64 bits", ["reproduce", "--seed", str(2**64 + 1), "--out", OUT],
     ["--seed", "[0, 2^32)"]),
    ("seed that aliases a small one", ["reproduce", "--seed", "4294967301", "--out", OUT],
     ["--seed", "alias"]),
    ("negative seed", ["demo", "--seed", "-1", "--out", OUT], ["--seed", "[0, 2^32)"]),
    ("tune seed", ["tune", "--seed", str(2**40), "--out", OUT], ["--seed"]),
    ("sil seed", ["sil", "--scenario", "2", "--seed", "1.5", "--out", OUT], ["--seed"]),
    # output directories that can never be written
    ("out under /proc", ["demo", "--out", "/proc/wbjax-test"], ["--out", "/proc"]),
    ("out under a file", ["reproduce", "--out", "{FILE}/sub"], ["--out", "which is a file"]),
    ("out is a file", ["sweep", "{SWEEP}", "--out", "{FILE}"], ["--out", "not a directory"]),
    # numbers with explicit inf rules
    ("tune lr inf", ["tune", "--lr", "inf", "--out", OUT], ["--lr", "finite"]),
    ("tune lr nan", ["tune", "--lr", "nan", "--out", OUT], ["--lr", "finite"]),
    ("tune held-out beyond the training offset", ["tune", "--held-out", "2000000", "--out", OUT],
     ["--held-out", "1,000,000"]),
    ("tune init overflowing", ["tune", "--init", "1e308,1e308,1e308", "--out", OUT],
     ["--init", "overflows"]),
    ("tune gains inf", ["tune", "--gains", "inf,1", "--out", OUT], ["--gains", "positive"]),
    ("reproduce detect-range nan", ["reproduce", "--detect-range", "nan", "--out", OUT],
     ["--detect-range", "finite"]),
    ("crossval diverge inf", ["crossval", "--diverge-m", "inf", "--out", OUT],
     ["--diverge-m", "finite"]),
    ("sil eps 1", ["sil", "--scenario", "2", "--eps", "1", "--out", OUT], ["--eps", "< 1"]),
    ("sil runs 0", ["sil", "--scenario", "2", "--runs", "0", "--out", OUT], ["--runs", ">= 1"]),
    ("vehicle duration 0", ["vehicle", "--config", "{FILE}", "--duration", "0"],
     ["--duration", "> 0"]),
    # the ROS 2 and CommonRoad commands (issues 18, 16): the same flag types
    ("bag run out under /proc", ["bag", "run", "{FILE}", "--topics", "{FILE}", "--out",
     "/proc/wbjax.mcap"], ["--out", "/proc"]),
    ("bag run log under a file", ["bag", "run", "{FILE}", "--topics", "{FILE}", "--out",
     "{TMP}/o.mcap", "--log", "{FILE}/v.jsonl"], ["--log", "which is a file"]),
    ("bag export negative start", ["bag", "export", "{FILE}", "--out", OUT, "--start-ns", "-1"],
     ["--start-ns", ">= 0"]),
    ("ros2-node duration 0", ["ros2-node", "--config", "{FILE}", "--duration", "0"],
     ["--duration", "> 0"]),
    ("ros2-node log under /proc", ["ros2-node", "--config", "{FILE}", "--log", "/proc/n.jsonl"],
     ["--log", "/proc"]),
    ("scenario import out under a file", ["scenario", "import", "{FILE}", "--out",
     "{FILE}/s.toml"], ["--out", "which is a file"]),
    ("scenario import ego-speed inf", ["scenario", "import", "{FILE}", "--out", "{TMP}/s.toml",
     "--ego-speed", "inf"], ["--ego-speed", "finite"]),
    # the Dask scheduler
    ("empty scheduler address", ["sweep", "{SWEEP}", "--scheduler", "", "--out", OUT],
     ["--scheduler", "empty"]),
    # sweep grid values the float32 closed loop cannot hold (they reported SR 100%)
    ("sweep eps 1e-300", ["sweep", "{TINY_EPS_SWEEP}", "--out", OUT],
     ["tiny_eps.toml", "[grid] eps", "underflows float32"]),
    ("sweep mu_v2x 1e300", ["sweep", "{HUGE_BIAS_SWEEP}", "--out", OUT],
     ["huge_bias.toml", "[grid] mu_v2x", "overflows float32"]),
    # config files that are not UTF-8
    ("sweep TOML not UTF-8", ["sweep", "{LATIN1_SWEEP}", "--out", OUT],
     ["latin1.toml", "not UTF-8"]),
    ("vehicle config not UTF-8", ["vehicle", "--config", "{LATIN1_VEHICLE}"],
     ["latin1_vehicle.toml", "not UTF-8"]),
    # the vehicle's bus and log
    ("missing CAN device", ["vehicle", "--config", "{NODEV_VEHICLE}", "--duration", "0.1"],
     ["can.interface 'socketcan'", "wbjaxnodev0", "cannot open the bus"]),
    ("log under /proc", ["vehicle", "--config", "{VEHICLE}", "--log", "/proc/wbjax.jsonl"],
     ["--log", "/proc"]),
    ("log under a file", ["vehicle", "--config", "{VEHICLE}", "--log", "{FILE}/v.jsonl"],
     ["--log", "which is a file"]),
    # replay: logs that are not complete vehicle logs (rc 1 means "a command differs")
    ("replay a null line", ["replay", "{NULL_LOG}", "--out", OUT],
     ["null_log.jsonl:4", "not a log record", "NoneType"]),
    ("replay a list line", ["replay", "{LIST_LOG}", "--out", OUT],
     ["list_log.jsonl:2", "not a log record", "list"]),
    ("replay a header only", ["replay", "{HEADER_ONLY_LOG}", "--out", OUT],
     ["no footer", "after 0 cycles"]),
    ("replay a cut-off log", ["replay", "{CUT_LOG}", "--out", OUT],
     ["no footer", "after 5 cycles", "--allow-incomplete"]),
    ("replay without a header", ["replay", "{NO_HEADER_LOG}", "--out", OUT], ["no header"]),
    ("replay a header only, allowed", ["replay", "{HEADER_ONLY_LOG}", "--allow-incomplete",
     "--out", OUT], ["0 cycles", "nothing to compare"]),
]  # fmt: skip


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    return _files(tmp_path_factory.mktemp("bad_input"))


@pytest.mark.parametrize(("argv", "needles"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_exits_2_naming_it_and_writes_nothing(argv, needles, files, tmp_path):
    names = {**files, "TMP": tmp_path}
    argv = [a.format(**names) for a in argv]
    proc = _run(argv, tmp_path)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    err = " ".join(proc.stderr.split())
    for needle in needles:
        assert needle in err, (needle, err[-800:])
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing else either


def test_a_cut_off_log_replays_when_allowed(files, tmp_path):
    """The sibling that succeeds: --allow-incomplete replays the 5 cycles there are and says
    how many it compared."""
    proc = _run(["replay", str(files["CUT_LOG"]), "--allow-incomplete"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["cycles"] == 5 and out["compared"] == 5 and out["complete"] is False
    assert out["identical"] is True


def test_the_cases_run_before_jax_is_imported(files, tmp_path):
    """A parse error costs no JAX import: the flag check runs in the light ``wbjax.cli``."""
    code = (
        "import sys, wbjax.cli\n"
        "try:\n    wbjax.cli.main(['tune', '--lr', 'inf'])\n"
        "except SystemExit as e:\n    print(e.code, 'jax' in sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.stdout.split() == ["2", "False"], proc.stderr


def test_table_covers_the_commands():
    commands = {c[1][0] for c in CASES}
    assert {"reproduce", "demo", "tune", "sweep", "crossval", "sil", "vehicle", "replay", "bag",
            "ros2-node", "scenario"} <= commands  # fmt: skip
    assert json.dumps(CASES)  # (plain data)
