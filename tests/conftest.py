"""Test-wide settings: float64 available (references are checked in float64), CPU only, and one
persistent JAX compilation cache shared by the suite's processes.

The cache (JAX's own: keyed by the computation's HLO, the compile options and the JAX/jaxlib
versions, so a hit is the executable a fresh compile would make) lets the pytest-xdist workers and
the CLI subprocesses the tests start reuse each other's compilations of the same closed loop.
Its root is ``$TMPDIR/wbjax-test-jax-cache-<uid>`` unless ``WBJAX_TEST_CACHE_DIR`` names another
directory (``WBJAX_TEST_CACHE_DIR=off`` runs the suite without it); the CLI is given the root
(``WBJAX_CACHE_DIR``) and uses ``ROOT/KEY`` (``wbjax.compile_cache.keyed_dir``), and so do the
test processes and any other subprocess (``JAX_COMPILATION_CACHE_DIR``), so all of them read and
write one directory. Tests of the CLI's own cache flags pass their own directory.
"""

import os
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")


def _test_cache_dir() -> str | None:
    chosen = os.environ.get("WBJAX_TEST_CACHE_DIR")
    if chosen == "off":
        return None
    path = Path(
        chosen
        or Path(tempfile.gettempdir())
        / f"wbjax-test-jax-cache-{getattr(os, 'getuid', lambda: 0)()}"
    )
    path.mkdir(parents=True, exist_ok=True)
    return str(path)


_CACHE = _test_cache_dir()
if _CACHE is not None:
    # read by JAX at import, here and in every subprocess a test starts (they inherit os.environ)
    os.environ.setdefault("WBJAX_CACHE_DIR", _CACHE)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# The CLI's export cache (wbjax.export_cache) off for the suite: a CLI run then compiles the plain
# closed loop that the test processes compile too, and shares their entries of the cache above
# (the export cache's own tests turn it on).
os.environ.setdefault("WBJAX_EXPORT_CACHE", "0")

import jax  # noqa: E402

from wbjax.compile_cache import keyed_dir  # noqa: E402

if _CACHE is not None and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    # the directory the CLI uses under the root, for this process and its other subprocesses
    _KEYED = keyed_dir(_CACHE)
    _KEYED.mkdir(parents=True, exist_ok=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(_KEYED)
    jax.config.update("jax_compilation_cache_dir", str(_KEYED))

jax.config.update("jax_enable_x64", True)
