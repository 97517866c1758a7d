"""Outputs of the command line bit for bit equal to those of main's code before issue 19.

``tests/data/golden/main/`` holds small runs of every sub-command made by
``tests/data/golden/make.sh`` from the commit named in ``tests/data/golden/README.md``; the
whole set is compared by ``python tests/data/golden/compare.py`` (see that README). Here the
cheap ones run again through the real command line in a subprocess (32-bit JAX, as a user runs
it, not this test session's 64-bit mode): ``demo`` and ``replay`` (no JAX at all), and the
stored vehicle logs replay to the stored commands.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

GOLDEN = Path(__file__).parent / "data" / "golden"
sys.path.insert(0, str(GOLDEN))
from compare import compare_tree  # noqa: E402

MAIN = GOLDEN / "main"


def _wbjax(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "wbjax", *argv], capture_output=True, text=True, timeout=300
    )


def test_compare_sees_a_changed_result(tmp_path):
    """The comparison is not vacuous: one changed figure in a copy is found."""
    import shutil

    import pandas as pd

    copy = tmp_path / "copy"
    shutil.copytree(MAIN / "reproduce", copy)
    assert compare_tree(MAIN / "reproduce", copy) == []
    frame = pd.read_csv(copy / "summary.csv")
    frame["success_rate"] = frame["success_rate"] * (1 + 1e-15)  # the last bit of the CBF rows
    frame.to_csv(copy / "summary.csv", index=False)
    assert compare_tree(MAIN / "reproduce", copy)


def test_demo_outputs_are_unchanged(tmp_path):
    out = tmp_path / "demo"
    proc = _wbjax("demo", "--scenario", "3", "--seed", "7", "--steps", "20",
                  "--weights", "0.5,0.3,0.2", "--out", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert compare_tree(MAIN / "demo", out) == []


@pytest.mark.parametrize("run", [1])
def test_replay_of_the_stored_logs_is_unchanged(tmp_path, run):
    log = MAIN / "sil" / "logs" / f"run_{run:04d}.jsonl"
    out = tmp_path / "replay"
    # (main's vehicle logs of wbjax sil ended without a footer line; now one is written)
    proc = _wbjax("replay", str(log), "--allow-incomplete", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    if run == 1:  # the stored replay was made from run 1's log
        assert compare_tree(MAIN / "replay", out) == []
