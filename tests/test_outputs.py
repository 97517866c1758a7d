"""Crash-safe outputs (``wbjax.outputs``): atomic files, directory claims, the atomic swap."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from wbjax import outputs
from wbjax.config_types import ConfigError


def test_atomic_write_replaces_whole_or_not_at_all(tmp_path):
    path = tmp_path / "a.json"
    outputs.atomic_write_json(path, {"x": 1})
    assert json.loads(path.read_text()) == {"x": 1}

    def half_then_fail(tmp):
        tmp.write_text('{"x": 2, "trunc')
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError):
        outputs.atomic_write(path, half_then_fail)
    assert json.loads(path.read_text()) == {"x": 1}  # the old file, whole
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]  # no temporary left


def test_a_kill_mid_write_leaves_the_old_file(tmp_path):
    """SIGKILL while the new content is being written: the old file stays, whole."""
    path = tmp_path / "summary.csv"
    path.write_text("old,complete\n")
    code = (
        "import os, signal, sys\nfrom wbjax import outputs\n"
        "def write(tmp):\n    tmp.write_text('new,par')\n    os.kill(os.getpid(), signal.SIGKILL)\n"
        f"outputs.atomic_write({str(path)!r}, write)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert proc.returncode == -9
    assert path.read_text() == "old,complete\n"


def test_claim_rules(tmp_path):
    cfg = {"runs": 4}
    out = tmp_path / "study"
    assert outputs.claim(out, "study.json", cfg) is None  # missing: fresh
    out.mkdir()
    assert outputs.claim(out, "study.json", cfg, resume=True) is None  # empty: fresh
    (out / "cells").mkdir()
    with pytest.raises(ConfigError, match="no study.json"):  # stray files, no manifest
        outputs.claim(out, "study.json", cfg, resume=True)
    (out / "study.json").write_text("")
    with pytest.raises(ConfigError, match="not a readable manifest"):  # an empty manifest
        outputs.claim(out, "study.json", cfg, resume=True)
    (out / "study.json").write_text("[1]")
    with pytest.raises(ConfigError, match="not a manifest"):
        outputs.claim(out, "study.json", cfg, resume=True)
    outputs.atomic_write_json(out / "study.json", {"config": {"runs": 8}, "complete": True})
    with pytest.raises(ConfigError, match="different study.*--force"):
        outputs.claim(out, "study.json", cfg, resume=True)
    outputs.atomic_write_json(out / "study.json", {"config": cfg, "complete": False})
    with pytest.raises(ConfigError, match=r"already holds this study \(unfinished\).*--resume"):
        outputs.claim(out, "study.json", cfg)
    assert outputs.claim(out, "study.json", cfg, resume=True)["complete"] is False
    assert outputs.claim(out, "study.json", {"runs": 8}, force=True) is None


def test_replace_dir_swaps_in_one_step(tmp_path):
    out = tmp_path / "study"
    out.mkdir()
    (out / "summary.csv").write_text("old")
    outputs.replace_dir(out, {"study.json": '{"config": 1}'})
    assert sorted(p.name for p in out.iterdir()) == ["study.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["study"]  # the old one deleted
    outputs.replace_dir(tmp_path / "new", {"m.json": "{}"})  # a missing directory is created
    assert (tmp_path / "new" / "m.json").read_text() == "{}"


def test_kill_point_counts_passes(monkeypatch):
    monkeypatch.delenv("WBJAX_KILL_AT", raising=False)
    outputs.kill_point("cell")  # no hook set: nothing happens
    code = "from wbjax import outputs\nfor i in range(5):\n    print(i, flush=True)\n" \
           "    outputs.kill_point('cell')\n"  # fmt: skip
    env = {**os.environ, "WBJAX_KILL_AT": "cell:3"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=60)  # fmt: skip
    assert proc.returncode == -9 and proc.stdout.split() == ["0", "1", "2"]
