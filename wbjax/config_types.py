"""The value types of flags and config files, checked in one place (no JAX, no argparse).

Every checker takes what a user wrote, either a command-line string (``"0.4,0.4,0.2"``) or a
parsed TOML value (``[0.4, 0.4, 0.2]``), and returns the typed value or raises
:class:`ConfigError` with a message about the value alone; the caller names the place
(argparse prefixes ``argument --seed:``, a TOML loader ``[sweep] seed:``). ``wbjax.cli.flags``
turns each into an argparse ``type=``; the sweep, tune and vehicle TOML loaders call them
directly.

Rules shared by every entry point:

* **integers** are integers: ``1.5``, ``true`` and ``"1e3"`` are refused;
* **numbers** are finite unless the type says ``inf`` is allowed (``positive_or_inf``: a range
  such as ``--detect-range``, where ``inf`` means "unlimited"); ``nan`` is always refused; the
  sweep's grid values must also be float32 numbers (:func:`float32`: ``eps = 1e-300`` would be
  0 in the closed loop, ``mu_v2x = 1e300`` inf);
* **seeds** are integers in ``[0, 2^32)`` (:data:`SEED_RANGE`): ``PRNGKey(seed)`` keeps the low
  32 bits of a seed in JAX's default 32-bit mode, so larger seeds would alias smaller ones
  (``4294967301`` would give the runs of ``5``), and negative ones the seeds ``2^32 - s``;
* **sensor weights** are three positive finite numbers (lidar, camera, v2x) that sum to 1
  within 1e-6, or, where a type says so, any positive triple normalised to sum 1;
* **paths**: an output directory may not be an existing file, nor lie under one, nor under
  ``/proc`` or ``/sys``; an input file must exist and be a file.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Integral, Real
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "SEED_RANGE",
    "SENSOR_NAMES",
    "WEIGHT_SUM_TOL",
    "integer",
    "positive_int",
    "nonnegative_int",
    "seed",
    "number",
    "float32",
    "positive_float",
    "positive_or_inf",
    "open_unit",
    "numbers",
    "sensor_weights",
    "sensor_name",
    "choice",
    "name_list",
    "out_dir",
    "out_file",
    "in_file",
    "read_text",
]

SEED_RANGE = (0, 2**32)
"""Seeds are integers ``lo <= seed < hi`` (see the module docstring)."""

SENSOR_NAMES = ("lidar", "camera", "v2x")
"""The obstacle sensors, in the order of every weight triple."""

WEIGHT_SUM_TOL = 1e-6
"""How far from 1 the sum of sensor weights may be."""

FLOAT32_MAX = 3.4028234663852886e38
FLOAT32_TINY = 1.1754943508222875e-38
"""The largest and the smallest positive normal float32: the batch path's default dtype."""


class ConfigError(ValueError):
    """A value, flag or config file the user must fix; the message says what and where."""


def _is_int(x: Any) -> bool:
    """An integer (Python's or numpy's), not a bool."""
    return isinstance(x, Integral) and not isinstance(x, bool)


def _is_number(x: Any) -> bool:
    """A real number (Python's or numpy's), not a bool."""
    return isinstance(x, Real) and not isinstance(x, bool)


def integer(x: Any, *, lo: int | None = None, hi: int | None = None) -> int:
    """An integer ``lo <= x <= hi`` (either bound optional), from an int or a decimal string."""
    if isinstance(x, str):
        try:
            x = int(x.strip())
        except ValueError:
            raise ConfigError(f"expected an integer, got {x!r}") from None
    if not _is_int(x):
        raise ConfigError(f"expected an integer, got {x!r}")
    if lo is not None and x < lo:
        raise ConfigError(f"must be >= {lo}, got {x}")
    if hi is not None and x > hi:
        raise ConfigError(f"must be <= {hi}, got {x}")
    return int(x)


def positive_int(x: Any) -> int:
    """An integer >= 1."""
    if isinstance(x, str):
        try:
            x = int(x.strip())
        except ValueError:
            raise ConfigError(f"expected an integer >= 1, got {x!r}") from None
    return integer(x, lo=1)


def nonnegative_int(x: Any) -> int:
    """An integer >= 0."""
    return integer(x, lo=0)


def seed(x: Any) -> int:
    """A PRNG seed: an integer in ``[0, 2^32)`` (:data:`SEED_RANGE`)."""
    lo, hi = SEED_RANGE
    try:
        value = integer(x)
    except ConfigError:
        raise ConfigError(f"expected a seed, an integer in [0, 2^32), got {x!r}") from None
    if not lo <= value < hi:
        raise ConfigError(
            f"a seed is an integer in [0, 2^32) = [0, {hi - 1}] (larger seeds would alias "
            f"smaller ones in JAX's 32-bit keys), got {value}"
        )
    return value


def number(
    x: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = True,
    hi_open: bool = True,
    allow_inf: bool = False,
) -> float:
    """A float (not nan; finite unless ``allow_inf``) inside the given bounds.

    ``lo_open`` / ``hi_open``: the bound itself is excluded (``x > lo``) or allowed (``x >= lo``).
    """
    if isinstance(x, str):
        try:
            v = float(x.strip())
        except ValueError:
            raise ConfigError(f"expected a number, got {x!r}") from None
    elif _is_number(x):
        try:
            v = float(x)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(f"expected a finite number, got {x!r}") from None
    else:
        raise ConfigError(f"expected a number, got {x!r}")
    if math.isnan(v) or (not allow_inf and math.isinf(v)):
        raise ConfigError(f"expected a finite number, got {x!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ConfigError(f"{x!r} must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise ConfigError(f"{x!r} must be {'<' if hi_open else '<='} {hi:g}")
    return v


def float32(v: float) -> float:
    """``v`` if float32 represents it as a finite normal number (or exactly 0, or inf where the
    caller allowed it): a value the float32 closed loop would turn into inf or 0 is refused."""
    if math.isfinite(v) and abs(v) > FLOAT32_MAX:
        raise ConfigError(f"{v!r} overflows float32 (the closed loop's dtype; largest 3.4e38)")
    if v != 0 and abs(v) < FLOAT32_TINY:
        raise ConfigError(f"{v!r} underflows float32 (the closed loop's dtype; smallest 1.2e-38)")
    return v


def positive_float(x: Any) -> float:
    """A finite number > 0."""
    return number(x, lo=0.0)


def positive_or_inf(x: Any) -> float:
    """A number > 0, ``inf`` allowed (a range that may be unlimited)."""
    return number(x, lo=0.0, allow_inf=True)


def open_unit(x: Any) -> float:
    """A number in the open interval (0, 1) (a risk level or a probability)."""
    return number(x, lo=0.0, hi=1.0)


def numbers(x: Any, n: int, what: str) -> tuple[float, ...]:
    """``n`` finite numbers from ``"a,b,c"`` or a list; ``what`` names them (``"L,C,V"``)."""
    parts = [p.strip() for p in x.split(",")] if isinstance(x, str) else x
    if not isinstance(parts, Sequence) or isinstance(parts, str) or len(parts) != n:
        raise ConfigError(f"expected {n} comma-separated numbers ({what}), got {x!r}")
    try:
        return tuple(number(p) for p in parts)
    except ConfigError:
        raise ConfigError(
            f"expected {n} comma-separated finite numbers ({what}), got {x!r}"
        ) from None


def sensor_weights(x: Any, *, normalize: bool = False) -> tuple[float, float, float]:
    """Sensor weights (lidar, camera, v2x): three positive finite numbers.

    Args:
        x: ``"0.4,0.4,0.2"`` or ``[0.4, 0.4, 0.2]``.
        normalize: False: they must sum to 1 within :data:`WEIGHT_SUM_TOL` and are returned as
            given; True: any positive triple, returned divided by its sum (which must be finite).
    """
    text = isinstance(x, str)
    parts = [p.strip() for p in x.split(",")] if text else x
    shape = "comma-separated positive numbers L,C,V" if text else "positive numbers"
    if not isinstance(parts, Sequence) or isinstance(parts, str) or len(parts) != 3:
        raise ConfigError(f"expected 3 {shape} (lidar, camera, v2x), got {x!r}")
    try:
        values = tuple(number(p, allow_inf=True) for p in parts)
    except ConfigError:
        raise ConfigError(f"expected 3 {shape} (lidar, camera, v2x), got {x!r}") from None
    if not all(0 < v < math.inf for v in values):
        raise ConfigError(f"weights must be 3 positive finite numbers, got {x!r}")
    total = sum(values)
    if normalize:
        if not math.isfinite(total):
            raise ConfigError(f"weights {x!r}: their sum overflows; scale them down")
        lidar, camera, v2x = (v / total for v in values)
        return lidar, camera, v2x
    if abs(total - 1.0) > WEIGHT_SUM_TOL:
        raise ConfigError(f"weights must sum to 1 (within 1e-6), got {x!r} with sum {total:.9g}")
    lidar, camera, v2x = values
    return lidar, camera, v2x


def choice(x: Any, options: Sequence[str], what: str) -> str:
    """One of ``options`` (exact spelling)."""
    if not isinstance(x, str) or x not in options:
        raise ConfigError(f"unknown {what} {x!r}; choose from {', '.join(options)}")
    return x


def sensor_name(x: Any) -> str:
    """One of :data:`SENSOR_NAMES`."""
    return choice(x, SENSOR_NAMES, "sensor")


def name_list(x: Any, options: Sequence[str], what: str) -> tuple[str, ...]:
    """A non-empty list of distinct names out of ``options``, from ``"a,b"`` or a list."""
    values = [p.strip() for p in x.split(",")] if isinstance(x, str) else x
    if not isinstance(values, Sequence) or isinstance(values, str) or not values:
        raise ConfigError(f"expected a non-empty list of {what}s, got {x!r}")
    bad = [v for v in values if not isinstance(v, str) or v not in options]
    if bad:
        raise ConfigError(f"unknown {what}s {bad}; choose from {list(options)}")
    if len(set(values)) != len(values):
        raise ConfigError(f"repeated {what}s in {list(values)}")
    return tuple(values)


_SYSTEM_DIRS = (Path("/proc"), Path("/sys"), Path("/dev"))


def _writable_place(path: Path, shown: str) -> None:
    """Refuses a path under ``/proc``, ``/sys``, ``/dev`` or under an existing file."""
    resolved = path.resolve()
    for system in _SYSTEM_DIRS:
        if resolved == system or system in resolved.parents:
            raise ConfigError(f"{shown!r} lies under {system}, which holds no user files")
    for parent in resolved.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{shown!r} lies under {str(parent)!r}, which is a file")
            break


def out_dir(x: Any) -> Path:
    """An output directory (created later if missing).

    Refused: an existing non-directory, a path under an existing file, a path under ``/proc``,
    ``/sys`` or ``/dev``.
    """
    if not isinstance(x, str | Path) or not str(x):
        raise ConfigError(f"expected a directory path, got {x!r}")
    path = Path(x)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{str(x)!r} exists and is not a directory")
    _writable_place(path, str(x))
    return path


def out_file(x: Any) -> Path:
    """An output file (its directory created later if missing): not an existing directory, not
    under a file, not under ``/proc``, ``/sys`` or ``/dev``."""
    if not isinstance(x, str | Path) or not str(x):
        raise ConfigError(f"expected a file path, got {x!r}")
    path = Path(x)
    if path.is_dir():
        raise ConfigError(f"{str(x)!r} is a directory, not a file")
    _writable_place(path, str(x))
    return path


def in_file(x: Any) -> Path:
    """An existing file to read."""
    if not isinstance(x, str | Path) or not str(x):
        raise ConfigError(f"expected a file path, got {x!r}")
    path = Path(x)
    if not path.exists():
        raise ConfigError(f"{str(x)!r}: no such file")
    if path.is_dir():
        raise ConfigError(f"{str(x)!r} is a directory, not a file")
    return path


def read_text(path: str | Path) -> str:
    """A config file's text as UTF-8; an unreadable or non-UTF-8 file is a :class:`ConfigError`
    naming it."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"cannot read {str(path)!r}: {e.strerror or e}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {e.start}: {data[e.start : e.start + 1]!r})"
        ) from None
