"""The record a benchmark writes: its command line, the machine, the load average, one JSON file.

Imported by the ``bench/*.py`` scripts (run as ``python bench/NAME.py``, so ``bench/`` is on the
path)::

    load0 = os.getloadavg()
    ...                                       # the measurement
    write(path, stamp(load0, **figures))      # command, machine, load averages, the figures
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any


def command() -> str:
    """The command line that ran this script: ``python bench/NAME.py ARGS``."""
    return " ".join(["python", f"bench/{Path(sys.argv[0]).name}", *sys.argv[1:]])


def machine(**extra: Any) -> dict:
    """The platform, the CPU count and the Python version (and ``extra``, e.g. library versions)."""
    return {
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        **extra,
    }


def stamp(load_start, **fields: Any) -> dict:
    """``fields`` after ``command``, ``machine``, ``load_average_start`` (``load_start``, taken
    before the measurement) and ``load_average_end`` (now); a field of the same name replaces
    the stamp's (e.g. a ``machine`` with more in it)."""
    return {
        "command": command(),
        "machine": machine(),
        "load_average_start": list(load_start),
        "load_average_end": list(os.getloadavg()),
        **fields,
    }


def git_commit() -> str:
    """The tree's short commit, `` (wbjax/ modified)`` after it when the library has uncommitted
    changes; "" outside a git checkout."""
    here = Path(__file__).resolve().parent
    try:
        run = lambda *a: subprocess.run(a, capture_output=True, text=True, cwd=here, timeout=10)  # noqa: E731
        commit = run("git", "rev-parse", "--short", "HEAD").stdout.strip()
        dirty = run("git", "status", "--porcelain", "--", "../wbjax").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return commit + (" (wbjax/ modified)" if commit and dirty else "")


def write(path: str | Path, record: dict, *, indent: int = 2, say: bool = True) -> Path:
    """Writes ``record`` as JSON to ``path`` (its folder created); ``say``: print ``wrote PATH``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=indent) + "\n")
    if say:
        print(f"wrote {path}")
    return path
