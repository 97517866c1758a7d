"""The command line's persistent compilation cache (``wbjax.compile_cache``, ``wbjax.cli.cache``).

What is checked: a second ``wbjax reproduce`` in a fresh process compiles nothing (JAX's own
monitoring events: every compile request is a persistent-cache hit, none is written) and, with
the export cache (``wbjax.export_cache``), neither traces nor lowers the closed loop, and gives
the same results bit for bit as the plain path (JAX's cache only); ``--no-cache`` reads and
writes nothing; the key changes with each of the wbjax, jax and jaxlib versions and with any
edit of the sources; the platform conventions of the default root; the flag and
environment-variable precedence; bad values (exit status 2 naming the flag or variable; the
default root failing is a warning); the CLI leaves JAX's settings as it found them, and
importing the module changes none.

Every test names its cache directory explicitly (``--cache-dir`` or ``WBJAX_CACHE_DIR`` in a
child's environment), independent of the suite's own ``WBJAX_CACHE_DIR``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import matplotlib
import pandas as pd
import pytest

from wbjax import cli, compile_cache, export_cache
from wbjax.cli import cache as cache_cli

# A child that runs ``wbjax.cli.main(argv)`` and prints JAX's compilation-cache events.
_CHILD = textwrap.dedent(
    """
    import collections, json, sys
    from jax import monitoring
    counts = collections.Counter()
    monitoring.register_event_listener(lambda event, **kw: counts.update([event]))
    monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: counts.update([event, f"{event}:{kw.get('fun_name')}"]))
    from wbjax.cli import main
    rc = main(sys.argv[1:])
    print(json.dumps({"rc": rc, **counts}))
    """
)
REQUESTS = "/jax/compilation_cache/compile_requests_use_cache"
HITS = "/jax/compilation_cache/cache_hits"
WRITES = "/jax/compilation_cache/cache_misses"  # recorded when an entry is written
COMPILES = "/jax/core/compile/backend_compile_duration"  # every compile or cache load
TRACES = "/jax/core/compile/jaxpr_trace_duration"  # ":NAME": the traces of the function NAME
LOWERINGS = "/jax/core/compile/jaxpr_to_mlir_module_duration"  # ":jit(NAME)": its lowerings


# XLA's backend optimisation turned down in the children (part of JAX's cache key, the same for
# both runs): this checks the caching, not the speed, and keeps the compilations short.
FAST_XLA = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def _child_env(**extra: str | None) -> dict[str, str]:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "MPLCONFIGDIR": matplotlib.get_cachedir()}
    env["XLA_FLAGS"] = FAST_XLA
    env.pop(cache_cli.ENV_VAR, None)
    for name, value in extra.items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    return env


def _run_child(argv: list[str], env: dict[str, str]) -> dict:
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, *argv],
        capture_output=True, text=True, timeout=600, env=env, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert counts["rc"] == 0, proc.stderr[-3000:]
    return counts


# ----------------------------------------------------------------------------- no recompilation


@pytest.mark.slow
def test_second_reproduce_compiles_nothing_traces_nothing_and_gives_the_same_bits(tmp_path):
    """The plain path (JAX's cache only) writes its executables; with the export cache a cold
    run stores the lowered closed loop, and a warm one in a fresh process neither traces nor
    lowers it and compiles nothing; the three give the same results bit for bit."""
    root = tmp_path / "cache"
    argv = ["reproduce", "--runs", "2", "--scenarios", "2", "--methods", "WB-CVaR-CBF",
            "--chunk-size", "2", "--trajectories", "0", "--no-progress",
            "--cache-dir", str(root)]  # fmt: skip
    plain = _run_child([*argv, "--out", str(tmp_path / "a")], _child_env(WBJAX_EXPORT_CACHE="0"))
    (keyed,) = root.iterdir()
    assert keyed.name == compile_cache.cache_key()
    written = [p.name for p in compile_cache.entries(keyed)]
    assert plain[WRITES] == len(written) > 0  # everything compiled was written
    assert any(name.startswith("jit_batch-") for name in written)  # the closed loop among them
    assert plain[f"{TRACES}:batch"] > 0 and not (keyed / export_cache.SUBDIR).exists()

    env = _child_env(WBJAX_EXPORT_CACHE="1")
    first = _run_child([*argv, "--out", str(tmp_path / "b")], env)  # cold: stores the program
    (stored,) = (keyed / export_cache.SUBDIR).iterdir()
    assert stored.name.startswith("batch-") and stored.suffix == export_cache.SUFFIX
    assert first[f"{TRACES}:batch"] > 0 and first[f"{LOWERINGS}:jit(batch)"] > 0  # to export it
    written = [p.name for p in compile_cache.entries(keyed)]
    assert any(name.startswith("jit_call_batch-") for name in written)  # the stored program's
    data = stored.read_bytes()

    second = _run_child([*argv, "--out", str(tmp_path / "c")], env)  # warm, a fresh process
    assert second.get(f"{TRACES}:batch", 0) == second.get(f"{LOWERINGS}:jit(batch)", 0) == 0
    assert second[f"{LOWERINGS}:jit(call_batch)"] == 1  # the stored module, parsed
    assert second.get(WRITES, 0) == 0
    assert second[HITS] == second[REQUESTS] == second[COMPILES] > 0  # every one loaded
    assert [p.name for p in compile_cache.entries(keyed)] == written
    assert list((keyed / export_cache.SUBDIR).iterdir()) == [stored]
    assert stored.read_bytes() == data
    for name in ("runs.parquet", "summary.csv"):
        read = pd.read_parquet if name.endswith(".parquet") else pd.read_csv
        a = read(tmp_path / "a" / name)
        for other in ("b", "c"):
            pd.testing.assert_frame_equal(a, read(tmp_path / other / name), check_exact=True)


def test_no_cache_writes_nothing_and_the_variable_moves_the_root(tmp_path):
    env_root, xdg = tmp_path / "env", tmp_path / "xdg"
    env = _child_env(WBJAX_CACHE_DIR=str(env_root), XDG_CACHE_HOME=str(xdg))
    argv = ["demo", "--steps", "2", "--out"]
    off = _run_child([*argv, str(tmp_path / "off"), "--no-cache"], env)
    assert off.get(REQUESTS, 0) == off.get(WRITES, 0) == 0 and off[COMPILES] > 0
    assert not env_root.exists() and not (xdg / "wbjax").exists()

    on = _run_child([*argv, str(tmp_path / "on")], env)  # positive control: the same, cached
    assert on[WRITES] == len(compile_cache.entries(env_root / compile_cache.cache_key())) > 0
    assert not (xdg / "wbjax").exists()  # the variable wins over the platform default


# ----------------------------------------------------------------------------- the key


def test_the_key_changes_with_every_version_and_the_sources(tmp_path):
    base = dict(wbjax_version="0.1.0", jax_version="0.10.2", jaxlib_version="0.10.2",
                sources="ab" * 32)  # fmt: skip
    key = compile_cache.cache_key(**base)
    assert key == "wbjax-0.1.0_jax-0.10.2_jaxlib-0.10.2_src-abababababababab"
    changed = [
        compile_cache.cache_key(**{**base, name: value})
        for name, value in [("wbjax_version", "0.1.1"), ("jax_version", "0.10.3"),
                            ("jaxlib_version", "0.10.3"), ("sources", "cd" * 32)]
    ]  # fmt: skip
    assert len({key, *changed}) == 5
    dirs = {compile_cache.keyed_dir(tmp_path, k) for k in (key, *changed)}
    assert len(dirs) == 5 and all(d.parent == tmp_path for d in dirs)
    # this installation's key names its versions
    here = compile_cache.cache_key()
    assert f"wbjax-{cli.__version__}_" in here
    assert f"_jax-{jax.__version__}_" in here
    assert compile_cache.keyed_dir(tmp_path) == tmp_path / here
    assert compile_cache.cache_key(sources="/..:" + "0" * 12).endswith("_src-_.._000000000000")


def test_the_source_hash_follows_every_edit(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("x = 1\n")
    (pkg / "sub" / "b.py").write_text("y = 2\n")
    (pkg / "notes.txt").write_text("not source")
    h0 = compile_cache.source_hash(pkg)
    assert h0 == compile_cache.source_hash(pkg) and len(h0) == 64
    (pkg / "notes.txt").write_text("changed, still not source")
    assert compile_cache.source_hash(pkg) == h0
    (pkg / "sub" / "b.py").write_text("y = 3\n")
    h1 = compile_cache.source_hash(pkg)
    (pkg / "sub" / "b.py").rename(pkg / "b.py")  # the same bytes elsewhere
    h2 = compile_cache.source_hash(pkg)
    (pkg / "c.py").write_text("")
    h3 = compile_cache.source_hash(pkg)
    assert len({h0, h1, h2, h3}) == 4


# ----------------------------------------------------------------------------- where


@pytest.mark.parametrize(
    "platform, environ, expected",
    [
        ("linux", {}, "/home/u/.cache/wbjax"),
        ("linux", {"XDG_CACHE_HOME": "/xdg"}, "/xdg/wbjax"),
        ("linux", {"XDG_CACHE_HOME": "relative"}, "/home/u/.cache/wbjax"),  # XDG: absolute only
        ("freebsd14", {"XDG_CACHE_HOME": ""}, "/home/u/.cache/wbjax"),
        ("darwin", {"XDG_CACHE_HOME": "/xdg"}, "/home/u/Library/Caches/wbjax"),
        ("win32", {"LOCALAPPDATA": "/lad"}, "/lad/wbjax/Cache"),
        ("win32", {}, "/home/u/AppData/Local/wbjax/Cache"),
    ],
)
def test_the_default_root_follows_the_platform(platform, environ, expected):
    root = compile_cache.user_cache_root(platform, environ, home=Path("/home/u"))
    assert root == Path(expected)


def _args(*argv: str) -> argparse.Namespace:
    return cli.build_parser().parse_args(["demo", *argv])


def test_precedence_flag_then_variable_then_default(tmp_path):
    env = {cache_cli.ENV_VAR: str(tmp_path / "env")}
    assert cache_cli.choose(_args("--cache-dir", str(tmp_path / "f")), env) == (
        tmp_path / "f", "--cache-dir",
    )  # fmt: skip
    assert cache_cli.choose(_args(), env) == (tmp_path / "env", cache_cli.ENV_VAR)
    assert cache_cli.choose(_args(), {cache_cli.ENV_VAR: ""}) == (None, "default")
    assert cache_cli.choose(_args("--no-cache"), env) == (None, "--no-cache")
    # commands that never compile have no cache flags
    assert not hasattr(cli.build_parser().parse_args(["presets"]), "cache_dir")


# ----------------------------------------------------------------------------- bad values


def test_a_bad_flag_or_variable_exits_2_naming_it(tmp_path, capsys, monkeypatch):
    afile = tmp_path / "file"
    afile.write_text("x")
    for argv in (["--cache-dir", str(afile)], ["--cache-dir", str(afile / "sub")],
                 ["--cache-dir", "x", "--no-cache"]):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            cli.main(["demo", *argv])
        assert exc.value.code == 2
        assert "--cache-dir" in capsys.readouterr().err
    monkeypatch.setenv(cache_cli.ENV_VAR, str(afile / "sub"))
    out = tmp_path / "out"
    assert cli.main(["demo", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert cache_cli.ENV_VAR in err and "which is a file" in err
    assert not out.exists()  # refused before any work


def test_a_root_that_cannot_be_made_is_an_error_if_named_a_warning_if_default(
    tmp_path, capsys, monkeypatch
):
    afile = tmp_path / "file"
    afile.write_text("x")
    for source in ("--cache-dir", cache_cli.ENV_VAR):
        with contextlib.ExitStack() as stack, pytest.raises(cache_cli.CacheError, match=source):
            cache_cli.enter(cache_cli.Choice(afile / "sub", source), stack, "demo")
    monkeypatch.setenv("XDG_CACHE_HOME", str(afile / "sub"))
    monkeypatch.setattr(sys, "platform", "linux")
    with contextlib.ExitStack() as stack:
        cache_cli.enter(cache_cli.Choice(None, "default"), stack, "demo")
        assert jax.config.jax_enable_compilation_cache is False
    err = capsys.readouterr().err
    assert "warning" in err and "running without it" in err and str(afile) in err


# ----------------------------------------------------------------------------- JAX's state


def test_the_cache_block_restores_jax_settings_and_the_environment(tmp_path, monkeypatch):
    names = ("jax_compilation_cache_dir", *compile_cache.SETTINGS)
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "2.5")  # the user's own
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    before = {n: getattr(jax.config, n) for n in names}
    env_before = {n.upper(): os.environ.get(n.upper()) for n in names}
    with compile_cache.persistent_cache(tmp_path / "c") as d:
        assert d == tmp_path / "c" and d.is_dir()
        assert jax.config.jax_compilation_cache_dir == str(d)
        assert {n: getattr(jax.config, n) for n in compile_cache.SETTINGS} == (
            compile_cache.SETTINGS
        )
        # for the worker processes the block starts (JAX reads these at import)
        assert os.environ["JAX_COMPILATION_CACHE_DIR"] == str(d)
        assert os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0.0"
        code = "import jax; print(jax.config.jax_compilation_cache_dir)"
        child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               timeout=120, check=True)  # fmt: skip
        assert child.stdout.strip() == str(d)
    assert {n: getattr(jax.config, n) for n in names} == before
    assert {n.upper(): os.environ.get(n.upper()) for n in names} == env_before
    with compile_cache.persistent_cache(None):
        assert jax.config.jax_enable_compilation_cache is False
        assert os.environ["JAX_ENABLE_COMPILATION_CACHE"] == "False"
    assert {n: getattr(jax.config, n) for n in names} == before
    assert {n.upper(): os.environ.get(n.upper()) for n in names} == env_before


def test_importing_the_module_changes_no_jax_setting():
    code = (
        "import jax, json; names = ['jax_compilation_cache_dir', "
        "'jax_enable_compilation_cache', 'jax_persistent_cache_min_compile_time_secs', "
        "'jax_persistent_cache_min_entry_size_bytes']; "
        "before = [getattr(jax.config, n) for n in names]; import wbjax.compile_cache; "
        "print(json.dumps(before == [getattr(jax.config, n) for n in names]))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, env=_child_env(), check=False)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "true"
