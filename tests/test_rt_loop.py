"""``wbjax.rt.loop``: the config checks, the watchdog (overrun and a raising controller), send
failure and bus-off, frames counted in a run, the log and the replay's determinism, the CLI.

Runs on python-can's ``virtual`` interface, one fresh channel per test. Timing-based tests use a
slow controller (0.25 s per step against a 0.15 s timeout) or the ``now`` argument of ``cycle``,
so they do not depend on the machine's speed.
"""

import gc
import json
import time
import uuid
import weakref

import can
import pytest
from rt_world import World

from wbjax.cli import main as cli_main
from wbjax.rt.controller import Controller
from wbjax.rt.loop import (
    DEFAULT_VEHICLE_TOML,
    ConfigError,
    CycleGC,
    VehicleLoop,
    load_vehicle_config,
    read_log,
    replay,
)


@pytest.fixture
def cfg():
    c = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    return c._replace(can=c.can._replace(channel=f"test-{uuid.uuid4().hex}"))


def _listener(cfg):
    return can.Bus(interface="virtual", channel=cfg.can.channel)


def _post_world(loop, world, now):
    world.t = now
    for m in (*world.detections(), world.gnss(), world.feedback()):
        loop.post(m)


def _clock_from_zero():
    """The monotonic clock started at 0 (the world's obstacle moves with its time: on the host's
    uptime, ~6 h, it would be 100 km away and its detections absurd)."""
    t0 = time.monotonic()
    return lambda: time.monotonic() - t0


def _sent_commands(bus, adapter):
    out = []
    while (f := bus.recv(timeout=0.0)) is not None:
        if f.arbitration_id == 0x100:
            out.append(adapter.mapping.db.decode_message(0x100, f.data))
    return out


def test_example_config_loads():
    c = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    assert c.can.interface == "virtual" and c.loop.rate_hz == 20.0
    assert c.controller.method == "WB-CVaR-CBF" and c.controller.weights == (0.4, 0.4, 0.2)


@pytest.mark.parametrize(
    "text, match",
    [
        ("[loop]\nrate = 20\n", r"loop\.rate: unknown key"),
        ("[loop]\nrate_hz = -1\n", r"loop\.rate_hz: must be > 0"),
        ("[loop]\nrate_hz = 20\ncommand_timeout_s = 0.01\n", r"loop\.command_timeout_s"),
        ('[can]\ninterface = "nope"\n', r"can\.interface: unknown python-can interface"),
        ('[can]\nmapping = "missing.toml"\n', r"can\.mapping"),
        ("[controller]\neps = 2.0\n", r"controller\.eps: must be in \(0, 1\)"),
        ('[controller]\nmethod = "MPC"\n', r"controller\.method"),
        ("[cann]\n", r"cann: unknown section"),
    ],
)
def test_bad_config_names_the_key(tmp_path, text, match):
    p = tmp_path / "vehicle.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_vehicle_config(p)


class SlowController(Controller):
    def step(self, inputs):
        time.sleep(0.25)
        return super().step(inputs)


def test_overrun_is_logged_and_brakes_after_the_timeout(cfg, tmp_path):
    listener = _listener(cfg)
    log = tmp_path / "run.jsonl"
    world = World()
    with VehicleLoop(cfg, controller=SlowController(cfg.controller), log_path=log) as loop:
        _post_world(loop, world, 0.0)
        sent = loop.cycle(now=0.0)
        res = loop._finish("cycles")
    assert sent.status == "watchdog" and sent.brake and sent.accel == -cfg.controller.stop_decel
    assert res.overruns == 1 and res.watchdog_brakes == 1
    _, cycles, _ = read_log(log)
    assert cycles[0]["overrun"] and cycles[0]["sent"]["status"] == "watchdog"
    assert cycles[0]["record"]["command"]["status"] != "watchdog"  # the late one, not sent
    (frame,) = _sent_commands(listener, loop.adapter)
    assert frame["BRAKE"] == 1 and frame["ACCEL_CMD"] == pytest.approx(-3.0)
    listener.shutdown()


class FlakyController(Controller):
    fail = False

    def step(self, inputs):
        if self.fail:
            raise RuntimeError("solver bug")
        return super().step(inputs)


def test_last_command_not_repeated_past_the_timeout(cfg):
    world = World()
    ctl = FlakyController(cfg.controller)
    with VehicleLoop(cfg, controller=ctl) as loop:
        _post_world(loop, world, 0.0)
        first = loop.cycle(now=0.0)
        assert first.status in ("ok", "infeasible")
        ctl.fail = True
        assert loop.cycle(now=0.05) == first  # within the timeout: held
        assert loop.cycle(now=0.10) == first
        late = loop.cycle(now=0.20)  # 0.2 s > 0.15 s: brake
        assert late.status == "watchdog" and late.brake
        assert loop.stats["controller_errors"] == 3


class FailingBus(can.BusABC):
    def __init__(self, off: bool = False):
        super().__init__(channel="fail")
        self.off, self.sent = off, 0

    def send(self, msg, timeout=None):
        if not self.off:
            raise can.CanOperationError("tx buffer full")
        self.sent += 1

    def _recv_internal(self, timeout):
        return None, False

    @property
    def state(self):
        return can.BusState.ERROR if self.off else can.BusState.ACTIVE


@pytest.mark.parametrize("off", [False, True], ids=["send_fails", "bus_off"])
def test_failed_send_or_bus_off_stops_commanding(cfg, tmp_path, off):
    bus = FailingBus(off=off)
    log = tmp_path / "run.jsonl"
    with VehicleLoop(cfg, bus=bus, log_path=log) as loop:
        res = loop.run(cycles=5)
        assert loop.cycle() is None  # stays stopped
    assert not res.ok and res.cycles == 1 and res.reason.startswith("send_failed")
    assert ("bus-off" in res.reason) == off
    assert bus.sent == 0
    _, cycles, footer = read_log(log)
    assert len(cycles) == 1 and cycles[0]["fault"] and footer["ok"] is False


def test_run_counts_bad_frames_logs_and_replays_exactly(cfg, tmp_path):
    log = tmp_path / "run.jsonl"
    world = World(seed=4)
    injector = _listener(cfg)

    with VehicleLoop(cfg, log_path=log, clock=_clock_from_zero()) as loop:

        def sleep(s):  # the "world": sensors posted in-process, junk frames on the bus
            _post_world(loop, world, loop.clock())
            injector.send(can.Message(arbitration_id=0x7AB, data=b"\x01" * 8, is_extended_id=False))
            injector.send(can.Message(arbitration_id=0x200, data=b"\x01\x02", is_extended_id=False))
            time.sleep(s)

        loop.sleep = sleep
        _post_world(loop, world, loop.clock())
        res = loop.run(cycles=12)
    injector.shutdown()
    assert res.ok and res.cycles == 12 and res.reason == "cycles"
    assert res.can_counts["unknown_id"] >= 10 and res.can_counts["malformed"] >= 10
    header, cycles, footer = read_log(log)
    assert header["controller"]["method"] == "WB-CVaR-CBF" and footer["cycles"] == 12
    rec = cycles[-1]["record"]
    for key in ("fused_mean", "fused_cov", "u_nom", "u_safe", "feasible", "timings_ms"):
        assert key in rec
    assert {"step_ms", "encode_send_ms", "cycle_ms"} <= set(cycles[-1]["timings_ms"])
    assert sum(c["record"]["command"]["status"] in ("ok", "infeasible") for c in cycles) >= 11

    res = replay(log, tmp_path / "replay")
    assert res.identical and res.cycles == 12
    summary = json.loads((tmp_path / "replay" / "replay_summary.json").read_text())
    assert summary["identical"] and summary["mismatches"] == 0

    # a tampered log is caught
    lines = log.read_text().splitlines()
    rec = json.loads(lines[5])
    rec["record"]["command"]["accel"] += 1e-12
    lines[5] = json.dumps(rec)
    log.write_text("\n".join(lines) + "\n")
    res = replay(log)
    assert res.mismatches == 1 and res.first_mismatch == rec["k"]


def test_cli_vehicle_and_replay(cfg, tmp_path, capsys):
    text = DEFAULT_VEHICLE_TOML.read_text().replace(
        'channel = "wbjax"', f'channel = "{cfg.can.channel}"'
    )
    conf = tmp_path / "vehicle.toml"
    conf.write_text(text)
    log = tmp_path / "v.jsonl"
    assert cli_main(["vehicle", "--config", str(conf), "--duration", "0.3", "--log", str(log)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["ok"] and out["cycles"] >= 3  # nothing sends sensors: cautious stops
    _, cycles, _ = read_log(log)
    assert all(c["sent"]["brake"] for c in cycles)
    assert cli_main(["replay", str(log), "--out", str(tmp_path / "r")]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nrate_hz = 'fast'\n")
    assert cli_main(["vehicle", "--config", str(bad)]) == 2
    assert "loop.rate_hz" in capsys.readouterr().err


class _Node:
    """A reference cycle (``self.me = self``): only the cyclic collector frees it."""

    def __init__(self) -> None:
        self.me = self


def test_cycle_gc_collects_between_cycles_and_restores_the_collector():
    """Inside ``CycleGC`` no automatic collection runs, ``collect()`` frees every garbage cycle
    made since (nothing accumulates over 50 "cycles" of 2,000), and leaving restores the
    collector (enabled, nothing frozen)."""
    was_enabled = gc.isenabled()
    alive = weakref.WeakSet()
    with CycleGC() as collector:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        for _ in range(50):
            for _ in range(2000):
                alive.add(_Node())
            assert len(alive) == 2000  # no collection inside the "cycle"
            assert collector.collect() >= 2000
            assert len(alive) == 0
    assert gc.isenabled() == was_enabled and gc.get_freeze_count() == 0


@pytest.mark.parametrize("between", [True, False])
def test_run_restores_the_collector(cfg, between):
    cfg = cfg._replace(loop=cfg.loop._replace(gc_between_cycles=between))
    world = World()
    states = []

    class Probe(Controller):
        def step(self, inputs):
            states.append((gc.isenabled(), gc.get_freeze_count() > 0))
            return super().step(inputs)

    clock = _clock_from_zero()
    with VehicleLoop(
        cfg, controller=Probe(cfg.controller), clock=clock, sleep=lambda s: None
    ) as loop:
        _post_world(loop, world, clock())
        res = loop.run(cycles=3)
    assert res.cycles == 3
    assert states == [(not between, between)] * 3
    assert gc.isenabled() and gc.get_freeze_count() == 0


class WildController(Controller):
    """Returns a command outside the box (a controller bug the encoder must not hide)."""

    def step(self, inputs):
        cmd = super().step(inputs)
        return type(cmd)(cmd.stamp, -12.0, cmd.steer, cmd.brake, True, True, "ok")


def test_a_clamp_is_counted_and_logged_never_silent(cfg, tmp_path):
    log = tmp_path / "run.jsonl"
    with VehicleLoop(cfg, controller=WildController(cfg.controller), log_path=log) as loop:
        loop.cycle(now=0.0)
        loop.cycle(now=0.05)
        res = loop._finish("cycles")
    assert res.clamps == {"clamped:WBJAX_COMMAND.ACCEL_CMD": 2}
    _, cycles, footer = read_log(log)
    assert [c.get("clamped") for c in cycles] == [["clamped:WBJAX_COMMAND.ACCEL_CMD"]] * 2
    assert footer["clamps"] == {"clamped:WBJAX_COMMAND.ACCEL_CMD": 2}


@pytest.mark.parametrize("bad_time", [-0.05, float("nan")], ids=["backwards", "nan"])
def test_watchdog_brakes_when_the_command_age_is_not_sane(cfg, bad_time):
    """A clock that goes back (a negative age) or a NaN time never repeats the last command."""
    world = World()
    ctl = FlakyController(cfg.controller)
    with VehicleLoop(cfg, controller=ctl) as loop:
        _post_world(loop, world, 0.0)
        first = loop.cycle(now=0.0)
        assert first.status in ("ok", "infeasible")
        ctl.fail = True
        late = loop.cycle(now=bad_time)
        assert late.status == "watchdog" and late.brake


def test_an_error_outside_the_controller_brakes_logs_the_footer_and_is_raised(cfg, tmp_path):
    log = tmp_path / "run.jsonl"
    listener = _listener(cfg)
    with VehicleLoop(cfg, log_path=log, sleep=lambda s: None) as loop:
        real = loop.adapter.encode
        calls = []

        def encode(*a, **kw):  # the third encode fails (a bug), the brake after it works
            calls.append(1)
            if len(calls) == 3:
                raise OverflowError("boom")
            return real(*a, **kw)

        loop.adapter.encode = encode
        with pytest.raises(OverflowError):
            loop.run(cycles=10)
    _, cycles, footer = read_log(log)
    assert len(cycles) == 2 and footer["ok"] is False and "OverflowError" in footer["reason"]
    frames = _sent_commands(listener, loop.adapter)
    assert frames[-1]["BRAKE"] == 1 and frames[-1]["ACCEL_CMD"] == pytest.approx(-3.0)
    listener.shutdown()
