"""JAX's persistent compilation cache for the command line: where it lives, its key, its scope.

Every ``wbjax`` sub-command that compiles with JAX (``reproduce``, ``sweep``, ``tune``,
``crossval``, ``sil``, ``demo``) runs inside :func:`persistent_cache`, so a second invocation
loads the closed loop's executable from disk instead of compiling it again. Importing this
module changes no JAX setting; only :func:`persistent_cache` does, and only inside its block.

**Where.** ``ROOT/KEY/``: ``ROOT`` is ``--cache-dir``, else ``$WBJAX_CACHE_DIR``, else the
user's cache directory by platform convention (:func:`wbjax.cache_root.user_cache_root`); ``KEY``
(:func:`cache_key`) names the wbjax version, the jax and jaxlib versions and a hash of wbjax's
own source files. JAX's own key (the entry's file name) already covers the lowered program, the
compile options, the XLA flags and the backend; the explicit ``KEY`` makes an upgrade of wbjax or
JAX, or an edit of an editable checkout, start from an empty directory rather than trust that.
Clearing the cache is deleting ``ROOT`` (or one ``ROOT/KEY``). ``ROOT/KEY/export/`` holds the
lowered programs of :mod:`wbjax.export_cache` (the CLI enters both; :func:`entries` lists JAX's).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
from collections.abc import Iterator
from pathlib import Path

import jax
import jaxlib
from jax.experimental.compilation_cache import compilation_cache as _jax_cache

import wbjax
from wbjax.cache_root import APP_NAME, ENV_VAR, user_cache_root

__all__ = [
    "ENV_VAR",
    "APP_NAME",
    "user_cache_root",
    "source_hash",
    "cache_key",
    "keyed_dir",
    "SETTINGS",
    "persistent_cache",
    "entries",
]

SETTINGS = {
    "jax_enable_compilation_cache": True,
    "jax_persistent_cache_min_compile_time_secs": 0.0,
    "jax_persistent_cache_min_entry_size_bytes": 0,
}
"""JAX settings inside :func:`persistent_cache` besides the directory: every executable is
written, however quick its compilation (the closed loop's small helpers too, so a second run
compiles nothing) and however small."""


def source_hash(package_dir: Path | None = None) -> str:
    """SHA-256 (hex) of wbjax's ``*.py`` files: their paths relative to the package and their
    bytes, in sorted order. Constant for an installed release, changed by any edit of a
    checkout (an editable install)."""
    root = Path(wbjax.__file__).resolve().parent if package_dir is None else Path(package_dir)
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]", "_", text)


def cache_key(
    wbjax_version: str | None = None,
    jax_version: str | None = None,
    jaxlib_version: str | None = None,
    sources: str | None = None,
) -> str:
    """The cache's sub-directory name: ``wbjax-V_jax-V_jaxlib-V_src-H`` (H: the first 16 hex
    digits of :func:`source_hash`); each argument defaults to this installation's value."""
    parts = (
        ("wbjax", wbjax.__version__ if wbjax_version is None else wbjax_version),
        ("jax", jax.__version__ if jax_version is None else jax_version),
        ("jaxlib", jaxlib.__version__ if jaxlib_version is None else jaxlib_version),
        ("src", (source_hash() if sources is None else sources)[:16]),
    )
    return "_".join(f"{name}-{_safe(value)}" for name, value in parts)


def keyed_dir(root: str | Path, key: str | None = None) -> Path:
    """``root / key`` (default :func:`cache_key`): the directory JAX's cache uses."""
    return Path(root) / (cache_key() if key is None else key)


def entries(directory: str | Path) -> list[Path]:
    """The executables stored in a cache directory (JAX's files, not its access-time stamps)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if p.is_file() and not p.name.endswith("-atime"))


_NAMES = ("jax_compilation_cache_dir", *SETTINGS)


@contextlib.contextmanager
def persistent_cache(directory: str | Path | None) -> Iterator[Path | None]:
    """Within the block, JAX's persistent compilation cache is ``directory`` (created), or off
    (``None``); the previous settings are restored after it.

    JAX reads its cache settings when it first compiles; the block resets JAX's cache object on
    entry and on exit, so the settings take effect even in a process that compiled before
    (``wbjax.cli.main`` called twice in one process, as the tests do) and the caller's own cache
    settings hold again afterwards. The same settings are in ``os.environ`` (``JAX_...``) for the
    block, so that worker processes it starts (``wbjax sweep --local-cluster``) use them too.

    Raises:
        OSError: ``directory`` cannot be created or written.
    """
    if directory is not None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        if not os.access(directory, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied", str(directory))
    before = {name: getattr(jax.config, name) for name in _NAMES}
    env_before = {name.upper(): os.environ.get(name.upper()) for name in _NAMES}
    wanted = (
        {"jax_compilation_cache_dir": str(directory), **SETTINGS}
        if directory is not None
        else {"jax_enable_compilation_cache": False}
    )
    try:
        for name, value in wanted.items():
            jax.config.update(name, value)
            os.environ[name.upper()] = str(value)
        _jax_cache.reset_cache()
        yield directory
    finally:
        for name, value in before.items():
            jax.config.update(name, value)
        for name, value in env_before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        _jax_cache.reset_cache()
