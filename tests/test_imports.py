"""The package's import graph: no cycles, the command line above the library, argparse only in it.

The graph is read from the sources (``ast``), so an import deferred into a function body counts
as much as one at the top, and ``importlib.import_module`` of a literal name counts too. ``from
a.b import c`` is an edge to ``a.b.c`` when that is a module, else to ``a.b``. A package's
``__init__`` importing its children is an edge like any other; the implicit import of a parent
package by its child is not (every child does it).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import wbjax

PKG = Path(wbjax.__file__).parent
REPO = PKG.parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PKG.rglob("*.py")}


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The wbjax modules ``path`` imports (resolved to modules of the package)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")
                up = up[: len(up) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                       for a in node.names]  # fmt: skip
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
        ):
            targets = [node.args[0].value]
        for t in targets:
            while t and t not in modules:  # ``import wbjax.rt.can`` -> the module itself
                t = t.rpartition(".")[0]
            if t.startswith("wbjax") and t != name:
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, modules) for name, path in modules.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph (as a path a -> ... -> a), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if m not in state and (found := visit(m)):
                return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_the_graph_sees_every_module_and_real_edges():
    graph = _graph()
    assert {"wbjax.cli", "wbjax.cli.sweep", "wbjax.rollout", "wbjax.rt.loop"} <= set(graph)
    assert "wbjax.cli.sweep" in graph["wbjax.cli"]
    assert "wbjax.config_types" in graph["wbjax.cli.flags"]
    assert "wbjax.rollout" in graph["wbjax.study"]


def test_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycles():
    cycle = _cycle(_graph())
    assert cycle is None, " -> ".join(cycle)


def test_the_command_line_sits_above_the_library():
    graph = _graph()
    entry = ("wbjax.cli", "wbjax.__main__")  # ``python -m wbjax`` is the command line's alias
    library = {n: deps for n, deps in graph.items() if not n.startswith(entry)}
    upward = {
        n: sorted(d for d in deps if d.startswith("wbjax.cli")) for n, deps in library.items()
    }
    upward = {n: d for n, d in upward.items() if d}
    assert not upward, f"library modules import wbjax.cli: {upward}"


def test_only_the_command_line_imports_argparse():
    offenders = []
    for path in PKG.rglob("*.py"):
        if "cli" in path.relative_to(PKG).parts[:1]:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            if any(n.split(".")[0] == "argparse" for n in names):
                offenders.append(str(path.relative_to(REPO)))
    assert not offenders, f"argparse outside wbjax/cli/: {sorted(set(offenders))}"


_CHILD = """
import sys
import wbjax.cli
heavy = sorted(m for m in ("jax", "jaxlib", "pandas", "matplotlib", "casadi", "optax", "dask")
               if m in sys.modules)
print(",".join(heavy))
"""


def test_the_command_line_imports_nothing_heavy():
    """``wbjax --help`` and every flag check run before JAX (or pandas, matplotlib) loads."""
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=60, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "", f"importing wbjax.cli loads {proc.stdout.strip()}"


def _is_config_update(node: ast.AST) -> bool:
    return (
        isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "update"
        and isinstance(node.func.value, ast.Attribute)
        and node.func.value.attr == "config"
    )


def _restoring_scopes(tree: ast.AST) -> set[int]:
    """Line numbers of the ``jax.config.update`` calls inside a ``@contextlib.contextmanager``
    function whose ``try`` sets the settings and whose ``finally`` sets them back (a scope, as
    ``wbjax.compile_cache.persistent_cache``; its restoring is tested in test_compile_cache)."""
    allowed = set()
    for fn in ast.walk(tree):
        if not isinstance(fn, ast.FunctionDef) or not any(
            ast.unparse(d).endswith("contextmanager") for d in fn.decorator_list
        ):
            continue
        for t in ast.walk(fn):
            if isinstance(t, ast.Try) and any(
                _is_config_update(n) for f in t.finalbody for n in ast.walk(f)
            ):
                allowed |= {n.lineno for n in ast.walk(fn) if _is_config_update(n)}
    return allowed


def test_no_library_function_changes_global_jax_configuration():
    """64-bit work runs in ``wbjax.precision.x64_scope``; nothing calls ``jax.config.update``
    outside a scope that restores what it set (a context manager with the restore in its
    ``finally``: the compilation cache's)."""
    offenders = []
    for path in PKG.rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        allowed = _restoring_scopes(tree)
        for node in ast.walk(tree):
            if _is_config_update(node) and node.lineno not in allowed:
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, f"global JAX configuration changed at {offenders}"


def test_the_restoring_scope_rule_still_catches_a_bare_update():
    """The exemption above is narrow: a bare update, or one in a context manager that does not
    restore in ``finally``, is still an offender."""
    bare = "import jax\ndef f():\n    jax.config.update('jax_enable_x64', True)\n"
    no_finally = (
        "import contextlib, jax\n@contextlib.contextmanager\ndef f():\n"
        "    jax.config.update('jax_enable_x64', True)\n    yield\n"
    )
    scoped = (
        "import contextlib, jax\n@contextlib.contextmanager\ndef f():\n    try:\n"
        "        jax.config.update('a', 1)\n        yield\n    finally:\n"
        "        jax.config.update('a', 0)\n"
    )
    assert _restoring_scopes(ast.parse(bare)) == set()
    assert _restoring_scopes(ast.parse(no_finally)) == set()
    assert _restoring_scopes(ast.parse(scoped)) == {5, 8}


def test_library_modules_import_jax_at_the_top():
    """No lazy ``import jax`` inside library functions (issue 19: the command line stays light by
    importing the library late, not the library by importing JAX late). The one exception is
    ``precision.x64_scope``'s fallback for JAX versions without ``jax.enable_x64``."""
    offenders = []
    for path in PKG.rglob("*.py"):
        if "cli" in path.relative_to(PKG).parts[:1]:
            continue
        tree = ast.parse(path.read_text(), str(path))
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    names = [node.module or ""]
                if any(n.split(".")[0] in ("jax", "jaxlib") for n in names):
                    offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    offenders = [o for o in offenders if not o.startswith("wbjax/precision.py:")]
    assert not offenders, f"JAX imported inside functions at {offenders}"
