"""The command line's edges: the flag/config value types (``wbjax.config_types``), the flags'
defaults against the library's, and the method-name table against ``rollout``.

The CLI repeats a few library defaults so that parsing imports no JAX; these tests keep the two
equal. The value types are checked against hand-written expectations (each rule of the module
docstring once, with a case on each side of it).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import pytest

from wbjax import cli, methods
from wbjax import config_types as ct


def _defaults(name: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    cli.COMMANDS[name].add_arguments(parser)
    required = {"sil": ["--scenario", "2"], "sweep": ["x.toml"], "vehicle": ["--config", "x"]}
    required["replay"] = ["log.jsonl"]
    return parser.parse_args(required.get(name, []))


# ----------------------------------------------------------------------------- defaults


def test_tune_flags_default_to_the_tune_spec():
    from wbjax import tune
    from wbjax.cli import sensing as sensing_flags
    from wbjax.cli import tune as tune_cli

    spec = dataclasses.asdict(tune.TuneSpec())
    spec.pop("sensing")  # the sensing flags' group: their spec is the default one
    assert tune_cli.DEFAULTS == spec
    args = _defaults("tune")
    assert sensing_flags.spec(args) == tune.TuneSpec().sensing
    flags = {"learning_rate": "lr", "n_steps": "horizon"}
    for field, value in spec.items():
        assert getattr(args, flags.get(field, field)) == value, field
    assert tune_cli.EPS_RANGE == tune.EPS_RANGE and tune_cli.GROUPS == tune.GROUPS
    assert tune_cli.OPTIMIZERS == tune.OPTIMIZERS and tune_cli.TRAIN_OFFSET == tune.TRAIN_OFFSET
    assert tune_cli.TUNE_METHODS == tune.TUNE_METHODS


def test_sensing_presets_are_the_library_presets():
    from wbjax.cli import sensing as sensing_flags
    from wbjax.rt.sensors import SENSING_PRESETS

    assert sensing_flags.PRESETS == tuple(SENSING_PRESETS)
    from wbjax import config_types, sweep_config
    from wbjax.rt.sensors import OBSTACLE_SENSORS
    from wbjax.scenarios import Timing

    assert config_types.SENSOR_NAMES == OBSTACLE_SENSORS
    assert sweep_config.CONTROL_DT == Timing().dt


def test_reproduce_flags_default_to_the_study_spec():
    from wbjax import study

    args, spec = _defaults("reproduce"), study.StudySpec()
    for field in ("runs", "seed", "scenarios", "methods", "detect_range", "chunk_size"):
        assert getattr(args, field) == getattr(spec, field), field
    assert args.trajectories == spec.trajectories
    assert args.nominal_fallback is spec.nominal_fallback
    assert args.fast_mpc is spec.fast_mpc is False


def test_fast_mpc_reaches_every_cell_and_only_its_manifest():
    """``--fast-mpc``: every cell's RolloutConfig gets ``rollout.FAST_MPC`` (paper scenarios and
    scenario files alike); without it the configs and the manifest are as before the option
    (so an old study.json still resumes)."""
    from wbjax import rollout, study
    from wbjax.cli import reproduce as reproduce_cli
    from wbjax.rt.sensors import DEFAULT_SENSING

    two = str(Path(rollout.__file__).parent / "data" / "scenarios" / "two-crossing.toml")
    args = _defaults("reproduce")
    args.fast_mpc, args.scenario_file = True, [two]
    fast = reproduce_cli._spec(args, (2,), DEFAULT_SENSING)
    plain = study.StudySpec(scenarios=(2,), scenario_files=(two,))
    assert fast == study.StudySpec(scenarios=(2,), scenario_files=(two,), fast_mpc=True)
    for cell_fast, cell_plain in zip(
        study.study_scenarios(fast), study.study_scenarios(plain), strict=True
    ):
        assert cell_fast.config == cell_plain.config._replace(**rollout.FAST_MPC)
        assert (cell_plain.config.mpc_layout, cell_plain.config.mpc_tol) == ("array", None)
    assert "fast_mpc" not in study.spec_record(plain)
    assert study.spec_record(fast)["fast_mpc"] is True
    assert {k: v for k, v in study.spec_record(fast).items() if k != "fast_mpc"} == (
        study.spec_record(plain)
    )


def test_fast_mpc_is_one_flag_off_by_default_in_every_command():
    """``--fast-mpc``: the same flag, off by default, with the same help text (before its
    default) in reproduce, sweep, tune and crossval."""
    from wbjax.cli import flags

    for name in ("reproduce", "sweep", "tune", "crossval"):
        parser = argparse.ArgumentParser()
        cli.COMMANDS[name].add_arguments(parser)
        (action,) = [a for a in parser._actions if "--fast-mpc" in a.option_strings]
        assert action.nargs == 0 and action.const is True, name  # store_true
        assert action.help.startswith(flags.FAST_MPC_HELP + "; "), name
        assert _defaults(name).fast_mpc is False, name


def test_crossval_and_sil_defaults_match_the_library():
    from wbjax import crossval
    from wbjax.cli import crossval as crossval_cli

    assert crossval_cli.DIVERGE_M == crossval.DIVERGE_M
    assert _defaults("crossval").diverge_m == crossval.DIVERGE_M


def test_the_method_table_is_the_rollouts():
    from wbjax import rollout
    from wbjax.reference import closed_loop

    assert rollout.METHODS is methods.METHODS
    assert closed_loop.REFERENCE_METHODS == methods.REFERENCE_METHODS
    assert "WB-Gauss-CBF" not in methods.REFERENCE_METHODS


# ----------------------------------------------------------------------------- value types


@pytest.mark.parametrize(
    ("check", "value", "expect"),
    [
        (ct.positive_int, "3", 3),
        (ct.positive_int, 3, 3),
        (ct.seed, "0", 0),
        (ct.seed, str(2**32 - 1), 2**32 - 1),
        (ct.positive_float, "1e-300", 1e-300),
        (ct.positive_or_inf, "inf", math.inf),
        (ct.positive_or_inf, math.inf, math.inf),
        (ct.open_unit, 0.5, 0.5),
        (ct.sensor_weights, "0.4,0.4,0.2", (0.4, 0.4, 0.2)),
        (ct.sensor_weights, [0.5, 0.3, 0.2], (0.5, 0.3, 0.2)),
        (ct.sensor_name, "v2x", "v2x"),
    ],
)
def test_value_types_accept(check, value, expect):
    assert check(value) == expect


@pytest.mark.parametrize(
    ("check", "value", "match"),
    [
        (ct.positive_int, "0", ">= 1"),
        (ct.positive_int, "1.5", "integer"),
        (ct.positive_int, 2.0, "integer"),
        (ct.positive_int, True, "integer"),
        (ct.seed, "-1", r"\[0, 2\^32\)"),
        (ct.seed, str(2**32 + 5), "alias"),
        (ct.seed, str(2**64 + 1), r"\[0, 2\^32\)"),
        (ct.seed, "x", "seed"),
        (ct.positive_float, "inf", "finite"),
        (ct.positive_float, "nan", "finite"),
        (ct.positive_float, "0", "> 0"),
        (ct.positive_float, 10**400, "finite"),
        (ct.positive_or_inf, "nan", "finite"),
        (ct.positive_or_inf, "-inf", "> 0"),
        (ct.open_unit, 1.0, "< 1"),
        (ct.open_unit, "1e-400", "> 0"),
        (ct.sensor_weights, "0.5,0.5", "3 comma-separated"),
        (ct.sensor_weights, "0.5,0.5,0.5", "sum to 1"),
        (ct.sensor_weights, "1,0,0", "positive"),
        (ct.sensor_weights, [0.5, "a", 0.5], "numbers"),
        (ct.sensor_name, "radar", "lidar, camera, v2x"),
    ],
)
def test_value_types_refuse_with_a_reason(check, value, match):
    with pytest.raises(ct.ConfigError, match=match):
        check(value)


def test_normalized_weights_divide_by_their_sum_and_refuse_an_overflowing_one():
    assert ct.sensor_weights("1,1,8", normalize=True) == (0.1, 0.1, 0.8)
    w = (0.4, 0.4, 0.2)
    assert ct.sensor_weights(",".join(map(str, w)), normalize=True) == tuple(x / sum(w) for x in w)
    with pytest.raises(ct.ConfigError, match="overflows"):
        ct.sensor_weights("1e308,1e308,1e308", normalize=True)


def test_out_dir_refuses_files_and_system_trees(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    assert ct.out_dir(str(tmp_path / "new" / "deeper")) == tmp_path / "new" / "deeper"
    for bad, match in [(f, "not a directory"), (f / "sub", "which is a file"),
                       ("/proc/wbjax", "/proc")]:  # fmt: skip
        with pytest.raises(ct.ConfigError, match=match):
            ct.out_dir(str(bad))


def test_read_text_names_a_non_utf8_file(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes("# caf\xe9\n".encode("latin-1"))
    with pytest.raises(ct.ConfigError, match="latin1.toml: not UTF-8"):
        ct.read_text(p)
    with pytest.raises(ct.ConfigError, match="cannot read"):
        ct.read_text(tmp_path / "missing.toml")
