"""Where the persistent compilation cache lives, without importing JAX.

The command line parses ``--cache-dir`` / ``$WBJAX_CACHE_DIR`` before anything imports JAX, and
:mod:`wbjax.compile_cache` (which does import it) uses the same names: both take them from here.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

__all__ = ["ENV_VAR", "APP_NAME", "user_cache_root"]

ENV_VAR = "WBJAX_CACHE_DIR"
"""The environment variable that moves the cache's root (``--cache-dir`` wins over it)."""

APP_NAME = "wbjax"


def user_cache_root(
    platform: str = sys.platform,
    environ: Mapping[str, str] = os.environ,
    home: Path | None = None,
) -> Path:
    """The platform's per-user cache directory for wbjax (no environment override here).

    Linux and other POSIX: ``$XDG_CACHE_HOME/wbjax`` (an absolute ``XDG_CACHE_HOME`` only, as the
    XDG spec says), else ``~/.cache/wbjax``; macOS: ``~/Library/Caches/wbjax``; Windows:
    ``%LOCALAPPDATA%\\wbjax\\Cache``, else ``~\\AppData\\Local\\wbjax\\Cache``.
    """
    home = Path.home() if home is None else Path(home)
    if platform == "darwin":
        return home / "Library" / "Caches" / APP_NAME
    if platform in ("win32", "cygwin"):
        local = environ.get("LOCALAPPDATA", "")
        base = Path(local) if local else home / "AppData" / "Local"
        return base / APP_NAME / "Cache"
    xdg = environ.get("XDG_CACHE_HOME", "")
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / APP_NAME
    return home / ".cache" / APP_NAME
