"""The lowered program on disk: a warm run skips tracing and lowering (``jax.export``).

JAX's persistent compilation cache (:mod:`wbjax.compile_cache`) stores the *executable*, but its
key is the lowered program, so every process still traces and lowers the closed loop in Python
before it can look the executable up (~10 s of trace and ~2 s of lowering for the paper's study).
:func:`forward` wraps a jitted function so that, inside :func:`scope`, its lowered StableHLO is
stored once per program (``jax.export``) and a later process calls the stored program instead:
it parses the module and looks its executable up in JAX's cache, tracing nothing of the function.

**Where.** ``DIR/NAME-H.wbjx``, ``DIR`` the :func:`scope`'s directory (the CLI's is
``ROOT/KEY/export``, beside JAX's entries, so an edit of wbjax or an upgrade of jax or jaxlib
starts empty), ``H`` (:func:`program_key`) a SHA-256 over everything that determines the program:
the function's name, :func:`describe_static` of its static configuration, the inputs' pytree
structure and abstract values (shape, dtype, weak type), the JAX settings that change tracing
(:data:`TRACE_FLAGS`, x64 among them), the backend, its device kind and the jax/jaxlib versions.

**The file.** A line ``wbjax-export 2 <sha256 of the rest>``, a JSON header (the output's
pytree structure, :func:`encode_tree`) and the program as JAX serializes it
(``Exported.serialize()``, read back by ``jax.export.deserialize``; the ``flatbuffers``
package). The checksum comes first because a torn flatbuffer can deserialize without error.
The program is exported with flat inputs and flat outputs (a tuple of arrays), and the output
NamedTuples are rebuilt from the header: JAX serializes custom pytree nodes only once each type
is registered with ``jax.export.register_namedtuple_serialization``, a global registry that would
have to list every output type of every wbjax program (a forgotten one is a program that cannot
be stored) and refuses a second registration (a reloaded module); the header needs neither.
Written atomically (a temporary file, then ``os.replace``).

**Fallback.** Outside a scope (``--no-cache``), with several devices, under a transformation
(tracer inputs: ``jax.grad``, ``vmap``), with ``jax_disable_jit``, or for inputs whose structure
has no deterministic description, the plain jitted function runs. An entry that is unreadable,
torn or corrupt (its checksum), or whose rebuilt program fails, is reported by a warning and the
function is traced and exported again, overwriting it. A function that ``jax.export`` refuses
(host callbacks) warns and runs plain. The stored program is the one the cold run called: cold
and warm runs compile the same module, and it computes what the plain jitted function computes,
bit for bit (tested).
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import enum
import functools
import hashlib
import importlib
import json
import os
import tempfile
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jaxlib
import numpy as np
from jax import export

__all__ = [
    "SUBDIR",
    "SUFFIX",
    "TRACE_FLAGS",
    "ExportCacheWarning",
    "scope",
    "current_directory",
    "describe_static",
    "abstract_signature",
    "program_key",
    "entry_path",
    "encode_tree",
    "decode_tree",
    "pack",
    "unpack",
    "forward",
]

SUBDIR = "export"
"""The export cache's folder under the compilation cache's ``ROOT/KEY/``."""

SUFFIX = ".wbjx"
MAGIC = b"wbjax-export 2 "

TRACE_FLAGS = (
    "jax_enable_x64",
    "jax_default_prng_impl",
    "jax_threefry_partitionable",
    "jax_numpy_dtype_promotion",
    "jax_numpy_rank_promotion",
    "jax_default_matmul_precision",
    "jax_enable_checks",
    "jax_random_seed_offset",
    "jax_softmax_custom_jvp",
    "jax_use_simplified_jaxpr_constants",
    "jax_embedded_constants_max_bytes",
)
"""JAX settings that change what tracing makes of a function: part of :func:`program_key`."""


class ExportCacheWarning(UserWarning):
    """An export-cache entry could not be used or written; the function was traced instead."""


_DIRECTORY: contextvars.ContextVar[Path | None] = contextvars.ContextVar(
    "wbjax_export_cache", default=None
)


@contextlib.contextmanager
def scope(directory: str | Path | None) -> Iterator[Path | None]:
    """Within the block, :func:`forward` functions store and load their programs in
    ``directory`` (created on the first write); ``None``: off, the plain jitted functions."""
    token = _DIRECTORY.set(None if directory is None else Path(directory))
    try:
        yield _DIRECTORY.get()
    finally:
        _DIRECTORY.reset(token)


def current_directory() -> Path | None:
    """The directory of the innermost :func:`scope` (None: off)."""
    return _DIRECTORY.get()


# ----------------------------------------------------------------------------- the key


def describe_static(value: Any) -> str:
    """A complete, deterministic description of a static configuration: NamedTuples and
    dataclasses by qualified type name and every field, tuples, lists, dicts (sorted keys),
    enums, and ``None``/bool/int/str/float/numpy scalars by ``repr`` (exact for floats).

    Raises:
        TypeError: on anything else (an array, a function, an object whose repr may hold an
            id): such a configuration cannot key a stored program.
    """
    if value is None or isinstance(value, (bool, int, float, complex, str, bytes, np.generic)):
        return repr(value)
    if isinstance(value, enum.Enum):
        return f"{_type_name(type(value))}.{value.name}"
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # a NamedTuple
        fields = ", ".join(f"{f}={describe_static(getattr(value, f))}" for f in value._fields)
        return f"{_type_name(type(value))}({fields})"
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = ", ".join(
            f"{f.name}={describe_static(getattr(value, f.name))}" for f in dataclasses.fields(value)
        )
        return f"{_type_name(type(value))}({fields})"
    if isinstance(value, (tuple, list)):
        inner = ", ".join(describe_static(v) for v in value)
        return f"({inner},)" if isinstance(value, tuple) else f"[{inner}]"
    if isinstance(value, dict):
        items = sorted((describe_static(k), describe_static(v)) for k, v in value.items())
        return "{" + ", ".join(f"{k}: {v}" for k, v in items) + "}"
    raise TypeError(f"no deterministic description of a static {type(value).__name__}")


def _type_name(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def abstract_signature(leaves: Sequence[Any]) -> tuple[str, ...]:
    """Each input leaf's abstract value as JAX prints it: dtype, shape, ``~`` if weakly typed
    (``float32[2,3]``, ``~float32[]``)."""
    return tuple(str(jax.typeof(leaf)) for leaf in leaves)


def _environment() -> dict[str, str]:
    """The JAX settings, backend and versions that a stored program depends on."""
    device = jax.devices()[0]
    return {
        **{name: repr(getattr(jax.config, name, None)) for name in TRACE_FLAGS},
        "backend": jax.default_backend(),
        "device_kind": device.device_kind,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
    }


def program_key(
    name: str,
    static: str,
    treedef: str,
    signature: Sequence[str],
    environment: dict[str, str],
) -> str:
    """SHA-256 (hex) of the JSON of everything that determines a stored program: the function's
    name, its static configuration's description, the inputs' pytree structure and abstract
    signature, and the environment (JAX settings, backend, device kind, versions)."""
    record = {
        "name": name,
        "static": static,
        "treedef": treedef,
        "signature": list(signature),
        "environment": dict(sorted(environment.items())),
    }
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


def entry_path(directory: str | Path, name: str, key: str) -> Path:
    """``directory / NAME-KEY.wbjx``: the one file of a program."""
    return Path(directory) / f"{name}-{key}{SUFFIX}"


# ----------------------------------------------------------------------------- the file


def encode_tree(treedef: jax.tree_util.PyTreeDef) -> Any:
    """A JSON form of a pytree structure made of leaves, ``None``, tuples, lists and
    NamedTuples of wbjax (the outputs of wbjax's programs); :func:`decode_tree` inverts it.

    Raises:
        TypeError: on another node type.
    """
    if treedef.num_nodes == 1 and treedef.num_leaves == 1:
        return "*"
    kind, _ = treedef.node_data()
    children = [encode_tree(c) for c in treedef.children()]
    if kind is type(None):
        return None
    if kind in (tuple, list):
        return {kind.__name__: children}
    if issubclass(kind, tuple) and hasattr(kind, "_fields") and kind.__module__.startswith("wbjax"):
        return {"namedtuple": [kind.__module__, kind.__qualname__, list(kind._fields)],
                "children": children}  # fmt: skip
    raise TypeError(f"cannot store an output of type {kind.__name__}")


def decode_tree(data: Any) -> jax.tree_util.PyTreeDef:
    """The pytree structure :func:`encode_tree` described (ValueError if it does not fit)."""
    return jax.tree.structure(_prototype(data), is_leaf=lambda x: x is _LEAF)


_LEAF = object()


def _prototype(data: Any) -> Any:
    if data == "*":
        return _LEAF
    if data is None:
        return None
    if "tuple" in data:
        return tuple(_prototype(c) for c in data["tuple"])
    if "list" in data:
        return [_prototype(c) for c in data["list"]]
    module, qualname, fields = data["namedtuple"]
    if not module.startswith("wbjax"):
        raise ValueError(f"stored output type {module}.{qualname} is not wbjax's")
    cls = importlib.import_module(module)
    for part in qualname.split("."):
        cls = getattr(cls, part)
    if list(getattr(cls, "_fields", ())) != fields:
        raise ValueError(f"stored output type {module}.{qualname} has other fields now")
    return cls(*(_prototype(c) for c in data["children"]))


def pack(exported: export.Exported, out_tree: jax.tree_util.PyTreeDef) -> bytes:
    """The file of a program exported with flat inputs and flat outputs whose outputs, unflattened,
    have the structure ``out_tree`` (see the module docstring)."""
    if exported.ordered_effects or exported.unordered_effects:
        raise ValueError("a program with effects is not stored")
    if out_tree.num_leaves != len(exported.out_avals):
        raise ValueError("the output structure does not fit the program's outputs")
    header = {"out_tree": encode_tree(out_tree)}
    body = json.dumps(header).encode() + b"\n" + bytes(exported.serialize())
    return MAGIC + hashlib.sha256(body).hexdigest().encode() + b"\n" + body


def unpack(data: bytes) -> tuple[dict, bytes]:
    """``(header, serialized program)`` of a file :func:`pack` wrote.

    Raises:
        ValueError: not such a file, torn, or corrupt (its checksum).
    """
    first, sep, body = data.partition(b"\n")
    if not first.startswith(MAGIC) or not sep:
        raise ValueError("not a wbjax export-cache entry")
    if hashlib.sha256(body).hexdigest().encode() != first[len(MAGIC) :]:
        raise ValueError("checksum mismatch (a torn or corrupt file)")
    header, sep, program = body.partition(b"\n")
    if not sep:
        raise ValueError("no program")
    return json.loads(header), program


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


# ----------------------------------------------------------------------------- the wrapper


def _warn(message: str) -> None:
    warnings.warn(f"wbjax export cache: {message}", ExportCacheWarning, stacklevel=4)


def _plain_only(leaves: Sequence[Any], treedef_text: str) -> bool:
    """Whether these inputs must run the plain jitted function (module docstring)."""
    return (
        jax.config.jax_disable_jit
        or len(jax.devices()) != 1
        or " at 0x" in treedef_text  # an aux datum printed with its id: no stable key
        or any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)
    )


def forward(name: str, jitted: Callable, static: Any) -> Callable:
    """``jitted`` (a ``jax.jit`` function of positional pytree arguments) through the export
    cache of the current :func:`scope` (see the module docstring); forward evaluation only.

    Args:
        name: the program's name (the file's prefix, the stored module's name).
        jitted: the jitted function; its static configuration must be ``static`` alone.
        static: what ``jitted`` closes over that shapes the program (:func:`describe_static`).

    Returns:
        A function of the same arguments and results (the plain ``jitted`` outside a scope).
    """
    static_text = describe_static(static)
    loaded: dict[tuple[Path, str], Callable] = {}  # in this process: program key -> callable

    def call(*args):
        directory = current_directory()
        leaves, treedef = jax.tree.flatten(args)
        treedef_text = str(treedef)
        if directory is None or _plain_only(leaves, treedef_text):
            return jitted(*args)
        key = program_key(
            name, static_text, treedef_text, abstract_signature(leaves), _environment()
        )
        program = loaded.get((directory, key))
        if program is None:
            program = _load_or_export(
                name, jitted, treedef, leaves, entry_path(directory, name, key)
            )
            loaded[(directory, key)] = program
        return program(*leaves)

    return functools.wraps(jitted)(call)


def _load_or_export(
    name: str, jitted: Callable, treedef, leaves: Sequence[Any], path: Path
) -> Callable:
    """The compiled program at ``path`` for these inputs (read, else exported and written
    there); the plain ``jitted`` of the inputs if the export path fails (with a warning)."""

    def plain(*flat):
        return jitted(*jax.tree.unflatten(treedef, flat))

    out_trees = []

    def flat_outputs(*flat):
        outputs, out_tree = jax.tree.flatten(plain(*flat))
        out_trees.append(out_tree)
        return tuple(outputs)

    plain.__name__ = flat_outputs.__name__ = name
    if path.exists():
        program = _compile(name, _read(name, path), leaves, path)
        if program is not None:
            return program
    try:
        exported = export.export(jax.jit(flat_outputs))(*leaves)
        data = pack(exported, out_trees[-1])
    except Exception as e:  # noqa: BLE001 (export refuses, e.g. host callbacks)
        _warn(f"{name} cannot be exported ({type(e).__name__}: {e}); running it plain")
        return plain
    try:
        _write_atomic(path, data)
    except OSError as e:
        _warn(f"cannot write {path} ({e.strerror or e})")
    program = _compile(name, unpack(data), leaves, path)
    return plain if program is None else program


def _read(name: str, path: Path) -> tuple[dict, bytes] | None:
    try:
        return unpack(path.read_bytes())
    except (OSError, ValueError) as e:
        _warn(f"cannot read {path} ({e}); tracing {name} again")
        return None


def _compile(
    name: str, stored: tuple[dict, bytes] | None, leaves: Sequence[Any], path: Path
) -> Callable | None:
    """The stored program compiled for these inputs (JAX's persistent cache, if on, supplies
    the executable), its flat outputs unflattened to the stored structure; None, with a
    warning and the entry removed, if it does not load."""
    if stored is None:
        return None
    header, serialized = stored
    try:
        out_tree = decode_tree(header["out_tree"])
        program = export.deserialize(bytearray(serialized))
        if out_tree.num_leaves != len(program.out_avals):
            raise ValueError("the stored output structure does not fit the program")

        def run(*flat):
            return program.call(*flat)

        run.__name__ = f"call_{name}"
        compiled = jax.jit(run).trace(*leaves).lower().compile()
    except Exception as e:  # noqa: BLE001 (a program that does not parse or fit)
        _warn(f"the program in {path} does not load ({type(e).__name__}: {e}); tracing again")
        with contextlib.suppress(OSError):
            path.unlink()
        return None

    def call(*flat):
        return jax.tree.unflatten(out_tree, compiled(*flat))

    return call
