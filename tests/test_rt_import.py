"""The vehicle path imports no JAX: every module under wbjax.rt imports where ``import jax`` fails.

Modules are found with ``pkgutil.walk_packages``, so future rt modules are covered without edits.
"""

import ast
import json
import pathlib
import subprocess
import sys

import wbjax.rt

RT_DIR = pathlib.Path(wbjax.rt.__file__).parent
REPO = RT_DIR.parent.parent

_CHILD = """
import importlib, importlib.util, json, pkgutil, sys
for name in ("jax", "jaxlib"):
    sys.modules[name] = None  # any later `import jax` (or jax.numpy) raises ImportError
import wbjax.rt
names = ["wbjax.rt"] + [
    m.name for m in pkgutil.walk_packages(wbjax.rt.__path__, "wbjax.rt.")
]
optional = any(importlib.util.find_spec(m) is None for m in ("rosbags", "mcap", "cyclonedds"))
for name in names:
    if optional and name.startswith("wbjax.rt.ros2."):
        continue  # the ros2 extra is not installed: those modules are optional (issue 18)
    importlib.import_module(name)
print(json.dumps(names))
"""


def test_rt_modules_import_without_jax():
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env={"PYTHONPATH": str(REPO), "PATH": "", "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == 0, proc.stderr
    names = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "wbjax.rt" in names and "wbjax.rt.fusion" in names
    found = {
        ".".join(("wbjax",) + p.relative_to(RT_DIR.parent).with_suffix("").parts)
        for p in RT_DIR.rglob("*.py")
        if p.name != "__init__.py"
    }
    assert found <= set(names), f"not imported: {found - set(names)}"


def test_rt_sources_have_no_jax_import():
    """Also catches an ``import jax`` deferred into a function body."""
    offenders = []
    for path in RT_DIR.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                mods = [node.module or ""]
            else:
                continue
            if any(m == "jax" or m.startswith(("jax.", "jaxlib")) for m in mods):
                offenders.append(f"{path.relative_to(REPO)}:{node.lineno}")
    assert not offenders, f"JAX imported on the vehicle path: {offenders}"
