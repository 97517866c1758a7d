"""The export cache (``wbjax.export_cache``): keys, the file, the wrapper's paths and fallbacks.

Checked on a small jitted function (milliseconds to compile) whose Python body counts its traces:
the stored program gives the plain function's results bit for bit, cold and warm; a warm call
(a fresh wrapper after ``jax.clear_caches()``: what a second process sees) traces nothing; a
change of the static configuration or of the input shape is a new entry; the entry holds JAX's
serialization of the flat program and the output structure; a corrupt or torn entry, or a
well-formed one whose program does not load (not JAX's serialization, another program, outputs
that do not fit), warns, is traced again and rewritten; no scope, tracers (``jax.grad``) and
host callbacks take the plain path. The closed loop itself, through the command line in fresh
processes, is checked in ``tests/test_compile_cache.py`` (one compilation there, shared).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbjax import compile_cache, export_cache, rollout
from wbjax.cli import cache as cache_cli
from wbjax.export_cache import ExportCacheWarning


class Opts(NamedTuple):
    """A static configuration of the test function."""

    power: int = 2
    scale: float = 0.1


TRACES = {"n": 0}


def _function(opts: Opts):
    @jax.jit
    def f(x, params):
        TRACES["n"] += 1
        y = params.a * x**opts.power * opts.scale + params.b
        return rollout.ObstacleMetrics(y, jnp.sum(y), None, (x > 0, params.b * 2))

    return f


class Params(NamedTuple):
    a: jax.Array
    b: float


ARGS = (jnp.linspace(-1.0, 2.0, 5, dtype=jnp.float32), Params(jnp.float32(1.7), 0.3))


def _bits(tree) -> list[tuple]:
    leaves, treedef = jax.tree.flatten(tree)
    return [str(treedef)] + [(np.asarray(x).dtype, np.asarray(x).tobytes()) for x in leaves]


def _fresh(opts: Opts | None = None):
    """A wrapper as a new process makes it: no traces or compilations in memory."""
    opts = Opts() if opts is None else opts
    jax.clear_caches()
    return export_cache.forward("tiny", _function(opts), opts)


def _entries(directory):
    return sorted(directory.glob(f"*{export_cache.SUFFIX}"))


# ----------------------------------------------------------------------------- the key


def test_the_static_description_is_complete_exact_and_refuses_ids():
    text = export_cache.describe_static(Opts(3, 0.1 + 0.2))
    assert text == f"{__name__}.Opts(power=3, scale=0.30000000000000004)"
    assert export_cache.describe_static(Opts(3, 0.3)) != text  # floats exactly (repr)
    config = rollout.DEFAULT_ROLLOUT
    described = export_cache.describe_static(config)
    for field in rollout.RolloutConfig._fields:
        assert f"{field}=" in described
    wheelbase = config.params.wheelbase + 4e-16  # the next float
    changed = [config._replace(steer_rate=0.5), config._replace(samples=(10, 9)),
               config._replace(mpc=config.mpc._replace(horizon=11)), config._replace(path=True),
               config._replace(params=config.params._replace(wheelbase=wheelbase))]  # fmt: skip
    assert len({described, *map(export_cache.describe_static, changed)}) == 6

    @dataclasses.dataclass(frozen=True)
    class Frozen:
        x: tuple = (1, math.inf, None)

    assert export_cache.describe_static(Frozen()).endswith("Frozen(x=(1, inf, None,))")
    for bad in (jnp.zeros(2), np.zeros(2), lambda: 0, object(), Opts(2, jnp.float32(1))):
        with pytest.raises(TypeError, match="no deterministic description"):
            export_cache.describe_static(bad)


def test_the_key_changes_with_every_ingredient():
    leaves, treedef = jax.tree.flatten(ARGS)
    signature = export_cache.abstract_signature(leaves)
    base = dict(name="tiny", static="S", treedef=str(treedef), signature=signature,
                environment={"a": "1"})  # fmt: skip
    python_float = "~float64[]" if jax.config.jax_enable_x64 else "~float32[]"
    assert signature == ("float32[5]", "float32[]", python_float)  # weak, and by the x64 mode
    key = export_cache.program_key(**base)
    assert key == export_cache.program_key(**base) and len(key) == 64
    changed = [
        {"name": "other"}, {"static": "T"}, {"treedef": str(jax.tree.structure((ARGS,)))},
        {"signature": ("float32[6]", *signature[1:])},
        {"signature": (*signature[:2], python_float[1:])},
        {"environment": {"a": "2"}}, {"environment": {"a": "1", "b": "1"}},
    ]  # fmt: skip
    keys = {export_cache.program_key(**{**base, **c}) for c in changed}
    assert len({key, *keys}) == len(changed) + 1
    env = export_cache._environment()
    assert env["jax_enable_x64"] == repr(jax.config.jax_enable_x64)
    assert env["backend"] == jax.default_backend() and env["jax"] == jax.__version__
    path = export_cache.entry_path("/d", "tiny", key)
    assert path.as_posix() == f"/d/tiny-{key}.wbjx"


def test_output_structures_round_trip_and_foreign_ones_are_refused():
    trees = [
        rollout.ObstacleMetrics(1, 2, None, (3, [4, 5])),
        (rollout.RunMetrics(*range(12)), np.zeros(3)),
        rollout.KRunMetrics(rollout.RunMetrics(*range(12)), rollout.ObstacleMetrics(1, 2, 3, 4)),
    ]
    for tree in trees:
        treedef = jax.tree.structure(tree)
        assert export_cache.decode_tree(export_cache.encode_tree(treedef)) == treedef
    with pytest.raises(TypeError, match="cannot store"):
        export_cache.encode_tree(jax.tree.structure({"a": 1}))
    with pytest.raises(TypeError, match="cannot store"):
        export_cache.encode_tree(jax.tree.structure(Opts(1, 2.0)))  # not wbjax's
    with pytest.raises(ValueError, match="not wbjax's"):
        export_cache.decode_tree({"namedtuple": ["os", "path", []], "children": []})


# ----------------------------------------------------------------------------- the wrapper


def test_cold_then_warm_equal_the_plain_function_and_warm_traces_nothing(tmp_path):
    plain = _bits(_function(Opts())(*ARGS))
    with export_cache.scope(tmp_path) as d:
        assert d == tmp_path
        TRACES["n"] = 0
        cold = _fresh()(*ARGS)
        assert TRACES["n"] == 1  # traced once, to export
        (entry,) = _entries(tmp_path)
        assert entry.name.startswith("tiny-")
        warm_call = _fresh()
        warm = warm_call(*ARGS)
        assert TRACES["n"] == 1  # the stored program: nothing traced
        again = warm_call(*ARGS)  # in this process: the compiled program, nothing read
        assert TRACES["n"] == 1
    assert _bits(cold) == _bits(warm) == _bits(again) == plain
    assert [p.name for p in tmp_path.iterdir()] == [entry.name]  # no temporary file left


def test_a_new_static_option_or_shape_is_a_new_entry(tmp_path):
    with export_cache.scope(tmp_path):
        _fresh()(*ARGS)
        first = _entries(tmp_path)
        other = Opts(2, 0.25)
        TRACES["n"] = 0
        out = _fresh(other)(*ARGS)
        assert TRACES["n"] == 1 and len(_entries(tmp_path)) == 2  # not the stale program
        assert _bits(out) == _bits(_function(other)(*ARGS))
        longer = (jnp.linspace(-1.0, 2.0, 7, dtype=jnp.float32), ARGS[1])
        TRACES["n"] = 0
        out = _fresh()(*longer)
        assert TRACES["n"] == 1 and len(_entries(tmp_path)) == 3
        assert _bits(out) == _bits(_function(Opts())(*longer))
        weak = (ARGS[0], Params(jnp.float32(1.7), jnp.float32(0.3)))  # b no longer weak
        _fresh()(*weak)
        assert len(_entries(tmp_path)) == 4
        assert set(first) < set(_entries(tmp_path))


@pytest.mark.parametrize(
    "damage", [lambda b: b[:-7], lambda b: b[:40] + bytes([b[40] ^ 1]) + b[41:], lambda b: b""]
)
def test_a_corrupt_entry_warns_is_traced_again_and_rewritten(tmp_path, damage):
    plain = _bits(_function(Opts())(*ARGS))
    with export_cache.scope(tmp_path):
        _fresh()(*ARGS)
        (entry,) = _entries(tmp_path)
        good = entry.read_bytes()
        entry.write_bytes(damage(good))
        TRACES["n"] = 0
        with pytest.warns(ExportCacheWarning, match="cannot read"):
            out = _fresh()(*ARGS)
        assert TRACES["n"] == 1
        assert _entries(tmp_path) == [entry]
        export_cache.unpack(entry.read_bytes())  # rewritten: a good entry again
        TRACES["n"] = 0
        warm = _fresh()(*ARGS)
        assert TRACES["n"] == 0
    assert _bits(out) == _bits(warm) == plain


def _forged(header: dict, program: bytes) -> bytes:
    """A well-formed entry (its checksum right) holding ``program``."""
    body = export_cache.json.dumps(header).encode() + b"\n" + program
    digest = export_cache.hashlib.sha256(body).hexdigest().encode()
    return export_cache.MAGIC + digest + b"\n" + body


def _other_program() -> bytes:
    """JAX's serialization of another program: one float32[3] input, one output."""
    return bytes(jax.export.export(jax.jit(lambda x: (x + 1,)))(jnp.zeros(3)).serialize())


@pytest.mark.parametrize(
    "forge",
    [
        lambda header: _forged(header, b"not a serialized program"),
        lambda header: _forged(header, _other_program()),  # other inputs and outputs
        lambda header: _forged({"out_tree": {"tuple": ["*", "*"]}}, _other_program()),
        lambda header: _forged({"out_tree": {"namedtuple": ["os", "path", []]}}, b""),
    ],
)
def test_a_stored_program_that_does_not_load_warns_and_is_replaced(tmp_path, forge):
    with export_cache.scope(tmp_path):
        _fresh()(*ARGS)
        (entry,) = _entries(tmp_path)
        header, _ = export_cache.unpack(entry.read_bytes())
        entry.write_bytes(forge(header))
        TRACES["n"] = 0
        with pytest.warns(ExportCacheWarning, match="does not load"):
            out = _fresh()(*ARGS)
        assert TRACES["n"] == 1
        assert _bits(out) == _bits(_function(Opts())(*ARGS))
        header, program = export_cache.unpack(entry.read_bytes())  # a good entry again
        assert jax.export.deserialize(bytearray(program)).fun_name == "tiny"
        TRACES["n"] = 0
        _fresh()(*ARGS)
        assert TRACES["n"] == 0


def test_the_entry_is_jax_serialization_of_the_flat_program(tmp_path):
    with export_cache.scope(tmp_path):
        _fresh()(*ARGS)
    (entry,) = _entries(tmp_path)
    data = entry.read_bytes()
    assert data.startswith(export_cache.MAGIC)
    header, program = export_cache.unpack(data)
    treedef = jax.tree.structure(_function(Opts())(*ARGS))
    assert export_cache.decode_tree(header["out_tree"]) == treedef
    exported = jax.export.deserialize(bytearray(program))
    leaves = jax.tree.leaves(ARGS)
    assert exported.in_tree == jax.tree.structure((tuple(leaves), {}))
    assert exported.out_tree == jax.tree.structure((0,) * treedef.num_leaves)
    shapes = [(a.shape, a.dtype) for a in exported.in_avals]  # weak types: in the key, not here
    assert shapes == [(jnp.shape(x), jax.typeof(x).dtype) for x in leaves]
    got = exported.call(*leaves)
    assert _bits(jax.tree.unflatten(treedef, got)) == _bits(_function(Opts())(*ARGS))


def test_no_scope_tracers_and_callbacks_take_the_plain_path(tmp_path):
    f = _fresh()
    assert export_cache.current_directory() is None
    assert _bits(f(*ARGS)) == _bits(_function(Opts())(*ARGS))
    with export_cache.scope(tmp_path):
        with export_cache.scope(None):  # --no-cache
            f(*ARGS)
        grad = jax.grad(lambda a: f(ARGS[0], Params(a, 0.3)).t_min_distance)(jnp.float32(1.7))
        assert grad == pytest.approx(float(jnp.sum(ARGS[0] ** 2 * 0.1)), rel=1e-6)
        assert not tmp_path.exists() or not _entries(tmp_path)

        @jax.jit
        def with_callback(x):
            jax.experimental.io_callback(lambda v: None, None, x, ordered=True)
            return (x + 1,)

        g = export_cache.forward("callback", with_callback, None)
        with pytest.warns(ExportCacheWarning, match="cannot be exported"):
            (y,) = g(ARGS[0])
        np.testing.assert_array_equal(y, ARGS[0] + 1)
        assert not _entries(tmp_path)


def test_the_command_line_scope_follows_the_cache_and_the_variable(tmp_path, monkeypatch):
    chosen = cache_cli.Choice(tmp_path, "--cache-dir")
    expected = compile_cache.keyed_dir(tmp_path) / export_cache.SUBDIR
    for value, directory in (("1", expected), ("", expected), ("0", None), ("off", None)):
        monkeypatch.setenv(cache_cli.EXPORT_ENV_VAR, value)
        with contextlib.ExitStack() as stack:
            cache_cli.enter(chosen, stack, "reproduce")
            assert export_cache.current_directory() == directory
        assert export_cache.current_directory() is None
    monkeypatch.setenv(cache_cli.EXPORT_ENV_VAR, "1")
    with contextlib.ExitStack() as stack:
        cache_cli.enter(cache_cli.Choice(None, "--no-cache"), stack, "reproduce")
        assert export_cache.current_directory() is None
    assert not expected.exists()  # created by the first write only
