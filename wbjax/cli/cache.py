"""The compilation-cache flags of the sub-commands that compile with JAX (wbjax.compile_cache).

``--cache-dir DIR`` (else ``$WBJAX_CACHE_DIR``, else the user's cache directory) is the cache's
root; the executables go to ``ROOT/KEY/`` (wbjax, jax and jaxlib versions and wbjax's source
hash), and the closed loop's lowered program to ``ROOT/KEY/export/`` (:mod:`wbjax.export_cache`:
a second run neither traces nor lowers it; ``WBJAX_EXPORT_CACHE=0`` keeps only JAX's cache).
``--no-cache`` turns both off: nothing is read or written.

Bad values: a root the user named (``--cache-dir`` or ``WBJAX_CACHE_DIR``) that is a file, lies
under a file or under /proc, /sys, /dev, or cannot be created is an error (exit status 2, the
message naming the flag or the variable), as for every other flag; the platform's default root
failing (a read-only home) is a warning on stderr, and the command runs without the cache, since
nobody asked for that directory.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

from wbjax import config_types as ct
from wbjax.cache_root import ENV_VAR, user_cache_root
from wbjax.cli import flags

__all__ = [
    "ENV_VAR",
    "EXPORT_ENV_VAR",
    "add_arguments",
    "Choice",
    "choose",
    "CacheError",
    "export_enabled",
    "enter",
]

EXPORT_ENV_VAR = "WBJAX_EXPORT_CACHE"
"""``0``, ``off``, ``false`` or ``no``: no export cache (JAX's compilation cache only)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--cache-dir DIR`` and ``--no-cache`` (mutually exclusive)."""
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--cache-dir",
        type=flags.out_dir,
        default=None,
        metavar="DIR",
        help="root of JAX's persistent compilation cache (executables in DIR/<wbjax, jax, "
        f"jaxlib versions, source hash>/); default: ${ENV_VAR} if set, else the user's cache "
        "directory (~/.cache/wbjax or $XDG_CACHE_HOME/wbjax on Linux, ~/Library/Caches/wbjax "
        "on macOS, %%LOCALAPPDATA%%\\wbjax\\Cache on Windows)",
    )
    group.add_argument(
        "--no-cache",
        action="store_true",
        help="compile without the persistent cache (nothing read or written); default: off",
    )


class Choice(NamedTuple):
    """Where the cache's root is and who chose it."""

    root: Path | None  # None: no cache
    source: str  # "--cache-dir", ENV_VAR, "default" or "--no-cache"


class CacheError(Exception):
    """A cache root the user named is unusable (the message names the flag or variable)."""


def choose(args: argparse.Namespace, environ: Mapping[str, str] = os.environ) -> Choice:
    """The root by precedence ``--no-cache`` > ``--cache-dir`` > ``$WBJAX_CACHE_DIR`` > the
    platform default (``root`` None for the default: :func:`enter` asks the library).

    Raises:
        CacheError: ``WBJAX_CACHE_DIR`` is a file, lies under one or under a system directory.
    """
    if getattr(args, "no_cache", False):
        return Choice(None, "--no-cache")
    if getattr(args, "cache_dir", None) is not None:
        return Choice(args.cache_dir, "--cache-dir")
    text = environ.get(ENV_VAR, "")
    if text:  # an empty variable counts as unset
        try:
            return Choice(ct.out_dir(text), ENV_VAR)
        except ct.ConfigError as e:
            raise CacheError(f"{ENV_VAR}: {e}") from None
    return Choice(None, "default")


def export_enabled(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether the export cache goes with the compilation cache (``$WBJAX_EXPORT_CACHE``)."""
    return environ.get(EXPORT_ENV_VAR, "").strip().lower() not in ("0", "off", "false", "no")


def enter(choice: Choice, stack, command: str) -> None:
    """Enters ``wbjax.compile_cache.persistent_cache`` for ``choice`` on ``stack`` (an
    ``ExitStack``): the keyed directory under the root, or no cache; and
    ``wbjax.export_cache.scope`` of its ``export/`` folder (off without the cache, or with
    :func:`export_enabled` false).

    Raises:
        CacheError: a root the user named cannot be created (the default's failure is a
            warning, and the cache is off).
    """
    from wbjax import compile_cache, export_cache

    if choice.source == "--no-cache":
        stack.enter_context(compile_cache.persistent_cache(None))
        stack.enter_context(export_cache.scope(None))
        return
    root = user_cache_root() if choice.root is None else choice.root
    directory = compile_cache.keyed_dir(root)
    try:
        stack.enter_context(compile_cache.persistent_cache(directory))
    except OSError as e:
        reason = f"cannot create the compilation cache {str(directory)!r}: {e.strerror or e}"
        if choice.source != "default":
            raise CacheError(f"{choice.source}: {reason}") from None
        print(f"wbjax {command}: warning: {reason}; running without it", file=sys.stderr)
        stack.enter_context(compile_cache.persistent_cache(None))
        stack.enter_context(export_cache.scope(None))
        return
    exports = directory / export_cache.SUBDIR if export_enabled() else None
    stack.enter_context(export_cache.scope(exports))
