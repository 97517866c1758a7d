"""The sensing flags of ``reproduce``, ``sil``, ``crossval`` and ``tune`` (``wbjax.cli.sensing``):
the same group on each command, the preset plus overrides as one ``SensingSpec``, bad values
refused with status 2 naming the flag before any work, and the spec handed to the library.

No closed loop runs here: the library calls are replaced by recorders (the studies themselves
are tested in test_study.py, test_crossval.py, test_rt_parity.py and test_sensing.py).
"""

from __future__ import annotations

import math

import pytest

from wbjax import cli
from wbjax import config_types as ct
from wbjax.cli import sensing as sensing_flags
from wbjax.rt.sensors import DEFAULT_SENSING, REALISTIC

COMMANDS = {
    "reproduce": [],
    "sil": ["--scenario", "2"],
    "crossval": [],
    "tune": [],
}


def _parse(name: str, *argv: str):
    parser = cli.build_parser()
    return parser.parse_args([name, *COMMANDS[name], *argv])


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_has_the_group_and_defaults_to_iid(name):
    args = _parse(name)
    assert sensing_flags.spec(args) == DEFAULT_SENSING
    args = _parse(name, "--sensing", "realistic")
    assert sensing_flags.spec(args) == REALISTIC


@pytest.mark.parametrize("name", COMMANDS)
def test_overrides_change_only_the_values_given(name):
    args = _parse(
        name, "--sensing", "realistic", "--gps-tau", "inf", "--rates", "v2x=2",
        "--latencies", "camera=0,v2x=0.45", "--no-relative-frame",
    )  # fmt: skip
    got = sensing_flags.spec(args)
    assert got.gps_tau == math.inf
    assert got.rates == (REALISTIC.rates[0], REALISTIC.rates[1], 2.0)
    assert got.latencies == (REALISTIC.latencies[0], 0.0, 0.45)
    assert got.relative_frame is False
    one = sensing_flags.spec(_parse(name, "--latencies", "v2x=0.2"))
    assert one == DEFAULT_SENSING.replace(latencies=(0.0, 0.0, 0.2))


@pytest.mark.parametrize("name", COMMANDS)
@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--gps-tau", "-1"], "--gps-tau"),
        (["--gps-tau", "nan"], "--gps-tau"),
        (["--rates", "lidar=0"], "--rates"),
        (["--rates", "camera=nan"], "--rates"),
        (["--rates", "radar=10"], "--rates"),
        (["--rates", "v2x"], "--rates"),
        (["--latencies", "v2x=-0.1"], "--latencies"),
        (["--latencies", "v2x=inf"], "--latencies"),
        (["--latencies", "lidar=0.1,lidar=0.2"], "--latencies"),
        (["--sensing", "perfect"], "--sensing"),
    ],
)
def test_bad_values_exit_2_naming_the_flag(name, argv, flag, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([name, *COMMANDS[name], *argv])
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err


@pytest.mark.parametrize(
    "name, argv",
    [
        ("reproduce", ["--latencies", "v2x=6"]),  # the run lasts 120 x 0.05 s = 6 s
        ("sil", ["--latencies", "lidar=7.5"]),
        ("crossval", ["--steps", "20", "--latencies", "camera=1.0"]),  # 20 steps: 1 s
        ("tune", ["--horizon", "40", "--latencies", "v2x=2.5"]),
    ],
)
def test_a_latency_beyond_the_run_exits_2_before_any_work(name, argv, tmp_path, capsys):
    out = tmp_path / "never"
    assert cli.main([name, *COMMANDS[name], *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--latencies" in err and "shorter than the run" in err, err
    assert not out.exists()


def test_the_spec_reaches_the_library(monkeypatch, tmp_path):
    """Each command passes the flags' spec to its library call (recorders stand in for them)."""
    from wbjax import crossval, sil, study, tune

    seen = {}

    def recorder(name):
        def record(*args, **kw):
            spec = kw.get("sensing") or getattr(args[0], "sensing", None)
            seen[name] = spec
            raise SystemExit(0)

        return record

    monkeypatch.setattr(study, "check_out", recorder("reproduce"))
    monkeypatch.setattr(sil, "run_and_report", recorder("sil"))
    monkeypatch.setattr(crossval, "cross_validate", recorder("crossval"))
    monkeypatch.setattr(tune, "check_out", recorder("tune"))
    argv = ["--sensing", "realistic", "--latencies", "v2x=0.5", "--out", str(tmp_path / "o")]
    for name in COMMANDS:
        with pytest.raises(SystemExit):
            cli.main([name, *COMMANDS[name], *argv])
    want = REALISTIC.replace(latencies=(0.1, 0.1, 0.5))
    assert seen == {name: want for name in COMMANDS}


def test_the_checkers_accept_toml_tables_and_refuse_junk():
    assert ct.sensor_rates({"lidar": 10, "v2x": math.inf}) == {"lidar": 10.0, "v2x": math.inf}
    assert ct.sensor_latencies("camera=0.1, v2x=0.3") == {"camera": 0.1, "v2x": 0.3}
    for bad in ("", "lidar=", "lidar=x", 3, {"radar": 1}):
        with pytest.raises(ct.ConfigError):
            ct.sensor_rates(bad)
    assert ct.gps_tau("0") == 0.0 and ct.gps_tau(math.inf) == math.inf
    with pytest.raises(ct.ConfigError):
        ct.gps_tau(True)
