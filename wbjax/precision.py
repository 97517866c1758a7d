"""JAX's 64-bit mode as a scope, never a global switch.

Library functions that compute in float64 (``wbjax crossval``, ``wbjax sil``'s reference,
``wbjax tune --dtype float64``, a float64 sweep's Dask workers) enter :func:`x64_scope` around
their work instead of calling ``jax.config.update("jax_enable_x64", True)``, so a caller's
mode is left as it was, and functions compiled inside the scope are cached apart from the
others.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import jax

__all__ = ["x64_enabled", "x64_scope"]


def x64_enabled() -> bool:
    """Whether JAX's 64-bit mode is on here (globally or in an enclosing scope)."""
    return bool(jax.config.jax_enable_x64)


@contextlib.contextmanager
def x64_scope(enabled: bool | None = True) -> Iterator[None]:
    """JAX's 64-bit mode set to ``enabled`` inside the ``with`` block (``None``: unchanged)."""
    if enabled is None or bool(enabled) == x64_enabled():
        yield
        return
    if hasattr(jax, "enable_x64"):  # jax >= 0.7: a configuration state
        with jax.enable_x64(bool(enabled)):
            yield
    else:  # pragma: no cover - older jax
        from jax.experimental import disable_x64, enable_x64

        with enable_x64() if enabled else disable_x64():
            yield
