"""Crash-safe output files and directories (no JAX).

**Files.** Every output file is written under a temporary name in its own directory
(``.NAME.PID.tmp``) and renamed over ``NAME`` (``os.replace``, atomic on POSIX): a reader, or a
process killed at any instant, sees the old file or the new one, never a truncated one.

**Directories.** A study's directory holds a *manifest* (``study.json``, ``sweep.json``, ...: its
configuration and whether it is complete), written first, before any result, so that the
directory always says what it holds. :func:`claim` decides what may be done with a directory:

* empty or missing: a fresh study (``resume`` too: nothing to resume is a fresh start);
* holding the same study: ``resume`` continues it, skipping what is done (without ``resume``
  it is refused: the message says to pass ``--resume`` or ``--force``);
* holding another study (a different configuration, an unreadable manifest, or result files
  without a manifest): refused unless ``force``;
* ``force``: the old contents are swapped out in one step (:func:`replace_dir`: a fresh
  directory holding only the new manifest takes the old one's place by an atomic exchange,
  then the old one is deleted), so a kill leaves either the old complete results or the new
  study's resumable start, never a mix.

:func:`kill_point` is the hook the crash tests use (``WBJAX_KILL_AT=NAME[:N]`` SIGKILLs the
process the N-th time it passes the point ``NAME``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import shutil
import signal
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from wbjax.config_types import ConfigError

__all__ = [
    "atomic_write",
    "atomic_write_text",
    "atomic_write_json",
    "read_manifest",
    "claim",
    "replace_dir",
    "start",
    "kill_point",
]


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


def atomic_write(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """Calls ``write(tmp)`` (e.g. ``frame.to_parquet``) and renames ``tmp`` over ``path``."""
    path = Path(path)
    tmp = _tmp(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """``path`` holds ``text`` (UTF-8), written atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def atomic_write_json(path: str | Path, record: Any) -> Path:
    """``path`` holds ``record`` as indented JSON, written atomically."""
    return atomic_write_text(path, json.dumps(record, indent=2) + "\n")


def read_manifest(path: Path) -> dict:
    """A manifest's JSON object; an empty or invalid one is a :class:`ConfigError`."""
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not a readable manifest ({type(e).__name__}: {e})") from None
    if not isinstance(record, dict):
        raise ConfigError(f"{path}: not a manifest (a JSON object), got {type(record).__name__}")
    return record


def _visible(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if not p.name.startswith("."))


def claim(
    out: str | Path,
    manifest: str,
    config: dict,
    *,
    resume: bool = False,
    force: bool = False,
    what: str = "study",
    config_key: str = "config",
    resumable: bool = True,
) -> dict | None:
    """Checks what ``out`` holds before a study writes into it (see the module docstring).

    Args:
        out: the output directory.
        manifest: the manifest's file name (``study.json``).
        config: the new study's configuration (JSON-able), as its manifest stores it.
        resume: continue an unfinished study of the same configuration.
        force: replace whatever ``out`` holds.
        what: the kind of output, for the messages (``"study"``, ``"sweep"``).
        config_key: the manifest's key holding the configuration.
        resumable: whether the command has ``--resume`` (for the messages).

    Returns:
        The existing manifest when resuming (or None: nothing to resume, start fresh).

    Raises:
        ConfigError: ``out`` holds another study, or this one without ``resume``.
    """
    out = Path(out)
    if not out.exists():
        return None  # (``resume`` with nothing to resume: a fresh start)
    if not out.is_dir():
        raise ConfigError(f"{out} exists and is not a directory")
    entries = _visible(out)
    if not entries:
        return None
    if force:
        return None  # the caller swaps the old contents out (replace_dir)
    path = out / manifest
    hint = "pass --force to replace it, or choose another --out"
    if not path.exists():
        shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
        raise ConfigError(
            f"{out} holds files ({shown}) but no {manifest}: not a {what} this command can "
            f"resume or add to; {hint}"
        )
    old = read_manifest(path)
    if old.get(config_key) != config:
        raise ConfigError(f"{out} holds a different {what} (its {manifest}); {hint}")
    if not resume:
        state = {True: " (complete)", False: " (unfinished)"}.get(old.get("complete"), "")
        again = "pass --resume to continue it, or " if resumable else "pass "
        raise ConfigError(
            f"{out} already holds this {what}{state}; {again}--force to run it again from "
            "scratch, or choose another --out"
        )
    return old


_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swaps the directories ``a`` and ``b`` in one step (Linux ``renameat2``); False if the
    system cannot."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError, TypeError):
        return False
    at_fdcwd = -100
    rc = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE)
    return rc == 0


def replace_dir(out: str | Path, seed_files: dict[str, str]) -> None:
    """Replaces the contents of ``out`` by a fresh directory holding only ``seed_files``
    (name -> text, the new manifest), in one step where the system allows (module docstring).

    On systems without an atomic exchange the old directory is renamed aside first and the new
    one moved in (a kill between the two renames leaves the old results in ``.OUT.old-*``).
    """
    out = Path(out)
    fresh = out.with_name(f".{out.name}.new-{uuid.uuid4().hex[:8]}")
    fresh.mkdir(parents=True)
    for name, text in seed_files.items():
        atomic_write_text(fresh / name, text)
    if out.exists():
        if _exchange(fresh, out):
            shutil.rmtree(fresh)  # (now the old contents)
            return
        old = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(out, old)
        os.rename(fresh, out)
        shutil.rmtree(old)
    else:
        os.rename(fresh, out)


def start(out: str | Path, manifest: str, record: dict, *, force: bool = False) -> Path:
    """Begins a study in ``out`` (checked by :func:`claim`): its manifest ``record`` written
    first; with ``force`` a non-empty ``out`` is replaced in one step (:func:`replace_dir`)."""
    out = Path(out)
    if force and out.is_dir() and any(out.iterdir()):
        replace_dir(out, {manifest: json.dumps(record, indent=2) + "\n"})
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / manifest, record)
    return out


_passes: dict[str, int] = {}


def kill_point(name: str) -> None:
    """Testing hook: ``WBJAX_KILL_AT=NAME[:N]`` SIGKILLs this process the N-th time (default
    the first) it reaches the point ``NAME`` (a crash at that instant, for the resume tests)."""
    spec = os.environ.get("WBJAX_KILL_AT")
    if not spec:
        return
    target, _, count = spec.partition(":")
    if target != name:
        return
    _passes[name] = _passes.get(name, 0) + 1
    if _passes[name] >= int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)
