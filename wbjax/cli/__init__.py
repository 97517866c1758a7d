"""The ``wbjax`` command line: a registry of sub-commands, each a thin module over the library.

Each sub-command is one module of this package (:data:`COMMAND_MODULES`) holding its name,
its help texts, its flags and the call into the library, nothing else:

* ``NAME``, ``HELP`` (one line) and ``DESCRIPTION`` (its ``--help``);
* ``add_arguments(parser)`` declares its flags (every help text ends with its default), typed
  with :mod:`wbjax.cli.flags` (the argparse face of :mod:`wbjax.config_types`);
* ``run(args) -> int`` calls the library with plain keywords and returns the exit status;
* ``COMPILES = True`` (optional) when it compiles with JAX: it then gets ``--cache-dir`` and
  ``--no-cache`` (:mod:`wbjax.cli.cache`) and runs inside JAX's persistent compilation cache
  (:mod:`wbjax.compile_cache`), set up by :func:`main` before ``run`` and undone after it.

Flags are checked while parsing, so a bad flag exits with status 2 and a message naming it
before any work starts and before JAX is imported: the modules of this package import only the
standard library, :mod:`wbjax.config_types` and :mod:`wbjax.methods` at the top; the library
(which imports JAX) is imported inside ``run``. That also keeps ``wbjax --help`` fast.

Adding a sub-command: a module with the five names above, imported and listed in
:data:`COMMAND_MODULES`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Callable, Sequence
from typing import NamedTuple

from wbjax import __version__
from wbjax.cli import (
    bag,
    cache,
    crossval,
    demo,
    presets,
    replay,
    reproduce,
    ros2_node,
    scenario,
    sil,
    sweep,
    tune,
    vehicle,
)

__all__ = ["COMMAND_MODULES", "COMMANDS", "Command", "register", "build_parser", "main"]

AddArguments = Callable[[argparse.ArgumentParser], None]
Run = Callable[[argparse.Namespace], int]


class Command(NamedTuple):
    """A registered sub-command: its flags, its action and its help texts."""

    add_arguments: AddArguments
    run: Run
    help: str
    description: str
    compiles: bool = False


COMMANDS: dict[str, Command] = {}
"""Sub-commands by name, in registration order (the order ``wbjax --help`` lists them)."""

COMMAND_MODULES = (
    demo,
    presets,
    reproduce,
    crossval,
    sil,
    sweep,
    tune,
    scenario,
    vehicle,
    replay,
    bag,
    ros2_node,
)
"""The sub-command modules of this package, in the order ``wbjax --help`` lists them."""


def register(
    name: str,
    add_arguments: AddArguments,
    run: Run,
    *,
    help: str,
    description: str,
    compiles: bool = False,
) -> None:
    """Registers the sub-command ``name`` (``help``: one line; ``description``: its --help;
    ``compiles``: it compiles with JAX, so it gets the compilation-cache flags)."""
    if name in COMMANDS:
        raise ValueError(f"sub-command {name!r} is already registered")
    COMMANDS[name] = Command(add_arguments, run, help, description, compiles)


for _m in COMMAND_MODULES:
    register(
        _m.NAME, _m.add_arguments, _m.run, help=_m.HELP, description=_m.DESCRIPTION,
        compiles=getattr(_m, "COMPILES", False),
    )  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-parser per registered command."""
    parser = argparse.ArgumentParser(
        prog="wbjax",
        description=(
            "Risk-aware safe control of autonomous vehicles with Wasserstein-barycenter sensor "
            "fusion. Each sub-command writes machine-readable results into --out DIR."
        ),
    )
    parser.add_argument("--version", action="version", version=f"wbjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, cmd in COMMANDS.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.description)
        cmd.add_arguments(p)
        if cmd.compiles:
            cache.add_arguments(p)
        p.set_defaults(_run=cmd.run, _compiles=cmd.compiles)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs ``wbjax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    Bad flags raise ``SystemExit(2)`` from argparse with a message on stderr; a bad
    ``WBJAX_CACHE_DIR`` (or a cache root that cannot be created) returns 2 with a message.
    """
    args = build_parser().parse_args(argv)
    try:
        with contextlib.ExitStack() as stack:
            if args._compiles:
                try:
                    cache.enter(cache.choose(args), stack, args.command)
                except cache.CacheError as e:
                    print(f"wbjax {args.command}: error: {e}", file=sys.stderr)
                    return 2
            return int(args._run(args))
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
