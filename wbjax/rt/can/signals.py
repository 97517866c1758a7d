"""The one clamp of a physical value into a DBC signal (no JAX).

Every value the vehicle path writes into a frame, the loop's commands (``rt.can.adapter``) and
the simulator's reports (``rt.sil_bus``), goes through :func:`fit`: the value is clamped into
the signal's **writable range**, the DBC's ``[minimum, maximum]`` intersected with what the
signal's bits can hold (``raw_to_scaled`` of the smallest and largest raw integer of its length
and sign), and rounded to an integer for integer-valued signals. :func:`fit` says what it did
(``"clamped"``, ``"non_finite"``), so that the caller counts and logs it: a clamp is never
silent.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

__all__ = ["SignalRange", "signal_range", "fit"]


class SignalRange(NamedTuple):
    """The physical values a signal can carry: ``lo <= value <= hi``; ``integer``: written as an
    integer (one-bit flags and unscaled integer signals)."""

    lo: float
    hi: float
    integer: bool


@functools.lru_cache(maxsize=4096)
def _range(signal: Any) -> SignalRange:
    n = signal.length
    if signal.is_float:
        raw_lo, raw_hi = -math.inf, math.inf
    elif signal.is_signed:
        raw_lo, raw_hi = -(1 << (n - 1)), (1 << (n - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << n) - 1
    if math.isfinite(raw_lo):
        a = float(signal.conversion.raw_to_scaled(raw_lo, False))
        b = float(signal.conversion.raw_to_scaled(raw_hi, False))
        lo, hi = min(a, b), max(a, b)
    else:
        lo, hi = -math.inf, math.inf
    if signal.minimum is not None:
        lo = max(lo, float(signal.minimum))
    if signal.maximum is not None:
        hi = min(hi, float(signal.maximum))
    integer = n == 1 or (signal.scale == 1 and signal.offset == 0 and not signal.is_float)
    return SignalRange(lo, hi, integer)


def signal_range(signal: Any) -> SignalRange:
    """The writable range of a cantools signal (module docstring); cached per signal."""
    return _range(signal)


def fit(signal: Any, value: float) -> tuple[float | int, str | None]:
    """``(value to encode, what happened)`` for the physical ``value`` of ``signal``.

    The value is clamped into :func:`signal_range` (``"clamped"`` when it was outside); a NaN or
    infinite value becomes the in-range value closest to 0 (``"non_finite"``; never on the wire
    for a command, which is finite by construction). Integer signals get ``round(value)``.
    """
    r = _range(signal)
    what = None
    if not math.isfinite(value):
        value, what = min(max(0.0, r.lo), r.hi), "non_finite"
    elif value < r.lo:
        value, what = r.lo, "clamped"
    elif value > r.hi:
        value, what = r.hi, "clamped"
    if r.integer:
        return int(round(value)), what
    return value, what
