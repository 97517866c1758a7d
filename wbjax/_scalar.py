"""Small matrices as nested tuples of scalars, with structural zeros and ones known at trace time.

Under ``vmap`` every entry is one contiguous (batch,) array, so a chain of products is one
elementwise fusion over the batch (XLA:CPU vectorises it across the batch), and a zero or a one
known when tracing (``ZERO``, ``ONE``: plain Python floats) costs nothing: ``mul(ZERO, x)`` is
``ZERO``, ``mul(ONE, x)`` is ``x``, ``add(ZERO, x)`` is ``x``. Exact: an entry that is a structural
zero contributes an exact zero to every sum, which these helpers skip.

A vector is a tuple of entries, a matrix a tuple of rows.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

ZERO = 0.0
ONE = 1.0

Entry = Any


def _is(x, c: float) -> bool:
    return isinstance(x, float) and x == c


def add(a: Entry, b: Entry) -> Entry:
    if _is(a, 0.0):
        return b
    if _is(b, 0.0):
        return a
    return a + b


def mul(a: Entry, b: Entry) -> Entry:
    if _is(a, 0.0) or _is(b, 0.0):
        return ZERO
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    return a * b


def neg(a: Entry) -> Entry:
    return ZERO if _is(a, 0.0) else -a


def total(terms) -> Entry:
    """Sum in order (left to right), skipping structural zeros."""
    out = ZERO
    for t in terms:
        out = add(out, t)
    return out


def dot(a, b) -> Entry:
    return total(mul(x, y) for x, y in zip(a, b, strict=True))


def T(a):
    return tuple(zip(*a, strict=True))


def mm(a, b):
    """``a @ b``."""
    bt = T(b)
    return tuple(tuple(dot(row, col) for col in bt) for row in a)


def mtm(a, b):
    """``a.T @ b``."""
    return mm(T(a), b)


def mv(a, x):
    return tuple(dot(row, x) for row in a)


def mtv(a, x):
    return mv(T(a), x)


def madd(*ms):
    return tuple(tuple(total(e) for e in zip(*rows, strict=True)) for rows in zip(*ms, strict=True))


def vadd(*vs):
    return tuple(total(e) for e in zip(*vs, strict=True))


def mscale(c: Entry, a):
    return tuple(tuple(mul(c, x) for x in row) for row in a)


def sym(a):
    """``(a + a.T) / 2``."""
    n = len(a)
    return tuple(
        tuple(a[i][i] if i == j else mul(0.5, add(a[i][j], a[j][i])) for j in range(n))
        for i in range(n)
    )


def diag(v):
    n = len(v)
    return tuple(tuple(v[i] if i == j else ZERO for j in range(n)) for i in range(n))


def dense(x, like):
    """An entry as an array (a structural constant broadcast like ``like``)."""
    return jnp.zeros_like(like) + x if isinstance(x, float) else x


def entries(x, structure=None):
    """The last axis (vector) or last two (matrix: a nested ``structure``) of an array as nested
    tuples of arrays. ``structure``: the same nesting, ``None`` for an entry taken from ``x``, a
    float for one that is exactly that constant, left out here (``None``, no pytree leaf: it can
    pass through ``lax.scan``) and put back by :func:`fill`."""
    if structure is None:
        return tuple(x[..., i] for i in range(x.shape[-1]))
    if isinstance(structure[0], tuple):
        return tuple(
            tuple(x[..., i, j] if c is None else None for j, c in enumerate(row))
            for i, row in enumerate(structure)
        )
    return tuple(x[..., i] if c is None else None for i, c in enumerate(structure))


def fill(a, structure):
    """:func:`entries`' left-out constants put back."""
    if isinstance(structure[0], tuple):
        return tuple(fill(r, st) for r, st in zip(a, structure, strict=True))
    return tuple(x if c is None else c for x, c in zip(a, structure, strict=True))


def matrix(x):
    """A (..., m, n) array as a tuple of rows of (...) arrays."""
    return tuple(tuple(x[..., i, j] for j in range(x.shape[-1])) for i in range(x.shape[-2]))


def stack(a, like):
    """Nested tuples back to an array (entries broadcast like ``like``)."""
    if isinstance(a[0], tuple):
        return jnp.stack([jnp.stack([dense(x, like) for x in row], -1) for row in a], -2)
    return jnp.stack([dense(x, like) for x in a], -1)
