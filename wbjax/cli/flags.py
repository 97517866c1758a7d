"""argparse ``type=`` converters: the checkers of :mod:`wbjax.config_types` for flags.

argparse reports a converter's ``ArgumentTypeError`` as ``argument --flag: <message>`` with exit
status 2; :func:`flag` turns a checker's :class:`~wbjax.config_types.ConfigError` into one, so
that the command line and the config files share one set of rules and messages.
"""

from __future__ import annotations

import argparse
import functools
from collections.abc import Callable
from typing import TypeVar

from wbjax import config_types as ct
from wbjax.methods import METHODS

__all__ = [
    "flag",
    "positive_int",
    "nonnegative_int",
    "seed",
    "positive_float",
    "positive_or_inf",
    "open_unit",
    "sensor_weights",
    "normalized_weights",
    "gps_tau",
    "sensor_rates",
    "sensor_latencies",
    "out_dir",
    "out_file",
    "in_file",
    "scenario_list",
    "method_list",
    "int_list",
    "port",
    "address",
    "SEED_HELP",
    "FAST_MPC_HELP",
]

T = TypeVar("T")

SEED_HELP = "an integer in [0, 2^32)"
"""How every ``--seed`` help text states the range (``wbjax.config_types.SEED_RANGE``)."""

FAST_MPC_HELP = (
    "the cheaper MPC (the same iLQR written on entries, each replan stopping once its plan "
    "moves by < 1e-4): ~0.4x the run time; minimum distances within 1e-4 m of the default's, "
    "not bit for bit"
)
"""The help text of ``--fast-mpc`` (``rollout.FAST_MPC``) in reproduce, sweep, tune and crossval,
before its default."""


def flag(check: Callable[[str], T], name: str | None = None) -> Callable[[str], T]:
    """``check`` as an argparse converter (``ConfigError`` -> ``ArgumentTypeError``)."""

    @functools.wraps(check)
    def convert(text: str) -> T:
        try:
            return check(text)
        except ct.ConfigError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    if name is not None:
        convert.__name__ = name
    return convert


positive_int = flag(ct.positive_int)
nonnegative_int = flag(ct.nonnegative_int)
seed = flag(ct.seed)
positive_float = flag(ct.positive_float)
positive_or_inf = flag(ct.positive_or_inf)
open_unit = flag(ct.open_unit)
sensor_weights = flag(ct.sensor_weights)
normalized_weights = flag(functools.partial(ct.sensor_weights, normalize=True), "weights")
gps_tau = flag(ct.gps_tau)
sensor_rates = flag(ct.sensor_rates)
sensor_latencies = flag(ct.sensor_latencies)
out_dir = flag(ct.out_dir)
out_file = flag(ct.out_file)
in_file = flag(ct.in_file)


def _scenario_list(text: str) -> tuple[int, ...]:
    """Comma-separated paper scenarios, a non-empty subset of 1,2,3 (e.g. ``1,3``)."""
    try:
        values = tuple(int(p) for p in text.split(","))
    except ValueError:
        raise ct.ConfigError(f"expected e.g. 1,2,3, got {text!r}") from None
    bad = [v for v in values if v not in (1, 2, 3)]
    if bad or len(set(values)) != len(values):
        raise ct.ConfigError(f"scenarios are 1, 2, 3 without repeats, got {text!r}")
    return values


scenario_list = flag(_scenario_list, "scenario_list")
method_list = flag(lambda text: ct.name_list(text, list(METHODS), "method"), "method_list")


def _int_list(text: str) -> tuple[int, ...]:
    """Comma-separated integers >= 1."""
    try:
        values = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise ct.ConfigError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise ct.ConfigError(f"expected integers >= 1, got {text!r}")
    return values


int_list = flag(_int_list, "int_list")
port = flag(lambda text: ct.integer(text, lo=1, hi=65535), "port")


def _address(text: str) -> str:
    """A non-empty network address (``tcp://host:8786``)."""
    if not text.strip():
        raise ct.ConfigError(
            "an empty address; give one such as tcp://host:8786, or leave the flag out"
        )
    return text.strip()


address = flag(_address, "address")
