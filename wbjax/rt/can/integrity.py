"""Message integrity on the CAN bus: checksums, rolling counters and their complements (no JAX).

**Checksums** are functions ``fn(data, frame_id) -> int`` of the frame's bytes *other than the
checksum's own byte* (in order) and the frame's arbitration ID; the result is stored in the
checksum signal (one whole byte of the frame, either byte order), masked to 8 bits. Built in:

* ``sum8``: ``sum(data) mod 256``;
* ``xor8``: the XOR of the bytes;
* ``crc8``: CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF, no
  reflection; check value 0x4B for ``b"123456789"``);
* ``crc8_id``: the same CRC over the arbitration ID (4 bytes, little-endian) followed by the
  bytes, so that a frame moved to another ID fails (a "data ID", as in AUTOSAR's end-to-end
  profiles); wbjax's own sensor frames use it.

**Another algorithm** is registered by name with :func:`register_checksum` before the mapping
that names it is loaded (a mapping's ``plugins = ["module"]`` imports such a module first)::

    from wbjax.rt.can.integrity import register_checksum

    def tesla(data: bytes, frame_id: int) -> int:      # the bytes plus both ID bytes
        return (sum(data) + (frame_id & 0xFF) + (frame_id >> 8)) & 0xFF

    register_checksum("tesla", tesla)

**Rolling counter** of a message: its value on frame ``n`` (0, 1, ...) is
``(start + n) mod 2^width`` (width: the DBC signal's length, any position in the frame). Its
**complement** is the bitwise complement of the counter within the complement signal's width,
``~counter & (2^width_c - 1)`` (PACMod's GLOBAL_CMD: 4-bit counter, 4-bit complement).
On a received frame, :func:`counter_ok` accepts the first frame of a sequence and then a counter
that advanced by ``1 .. max_delta`` (mod ``2^width``) from the last accepted one: a repeated
counter (a frozen sender, a replayed frame) or a jump is rejected. The adapter resynchronises
on the frame after a rejected one when it follows that one (a sender that restarted), so a
single stale frame costs nothing but itself.
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Callable

__all__ = [
    "CHECKSUMS",
    "ChecksumFn",
    "register_checksum",
    "crc8_j1850",
    "crc8_j1850_id",
    "checksum",
    "complement",
    "counter_ok",
]

ChecksumFn = Callable[[bytes, int], int]
"""``fn(data: bytes, frame_id: int) -> int``: ``data`` is the frame without the checksum byte."""


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850 = _crc8_table(0x1D)


def crc8_j1850(data: bytes, frame_id: int = 0) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, final XOR 0xFF (``frame_id`` unused)."""
    crc = 0xFF
    for byte in data:
        crc = _J1850[crc ^ byte]
    return crc ^ 0xFF


def crc8_j1850_id(data: bytes, frame_id: int = 0) -> int:
    """CRC-8 SAE J1850 of ``frame_id`` (4 bytes, little-endian) followed by ``data``."""
    return crc8_j1850(int(frame_id).to_bytes(4, "little") + bytes(data))


CHECKSUMS: dict[str, ChecksumFn] = {
    "sum8": lambda data, frame_id=0: sum(data) & 0xFF,
    "xor8": lambda data, frame_id=0: functools.reduce(operator.xor, data, 0),
    "crc8": crc8_j1850,
    "crc8_id": crc8_j1850_id,
}
"""Checksum algorithms by name (extend with :func:`register_checksum`)."""


def register_checksum(name: str, fn: ChecksumFn, *, replace: bool = False) -> None:
    """Make ``fn`` available to mappings as ``checksum = { ..., algorithm = name }``.

    Raises:
      ValueError: if ``name`` is taken (unless ``replace``) or ``fn`` is not callable.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a checksum name must be a non-empty string, got {name!r}")
    if not callable(fn):
        raise ValueError(f"checksum {name!r}: expected a function (data, frame_id) -> int")
    if name in CHECKSUMS and not replace:
        raise ValueError(f"checksum {name!r} is already registered (pass replace=True)")
    CHECKSUMS[name] = fn


def checksum(algorithm: str, frame: bytes, byte_index: int, frame_id: int = 0) -> int:
    """The checksum of ``frame`` over every byte but ``byte_index`` (where it is stored)."""
    data = bytes(frame[:byte_index]) + bytes(frame[byte_index + 1 :])
    return int(CHECKSUMS[algorithm](data, frame_id)) & 0xFF


def complement(counter: int, width: int) -> int:
    """``~counter`` within ``width`` bits."""
    return ~int(counter) & ((1 << width) - 1)


def counter_ok(previous: int | None, value: int, width: int, max_delta: int) -> bool:
    """True when ``value`` follows ``previous`` by ``1 .. max_delta`` mod ``2^width`` (or
    ``previous`` is None: the first frame of a sequence)."""
    if previous is None:
        return True
    return 1 <= (int(value) - int(previous)) % (1 << width) <= max_delta
