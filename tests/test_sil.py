"""``wbjax sil``: the vehicle loop on a CAN bus against the JAX rollout of the same noise.

In-process over python-can's ``virtual`` interface (a few short runs); the separate-process
transport over ``udp_multicast`` runs once when msgpack (which that interface needs) is there.
"""

from __future__ import annotations

import argparse
import csv
import functools
import importlib.util
import json

import can
import numpy as np
import pytest

pytest.importorskip("jax")

from wbjax import sil  # noqa: E402
from wbjax.cli import sil as sil_cli  # noqa: E402
from wbjax.rt.can import CanAdapter, load_mapping  # noqa: E402
from wbjax.rt.messages import Detection, GnssFix, VehicleFeedback  # noqa: E402
from wbjax.rt.sil_bus import TICK_NEW_RUN, SimPeer, TickBus, parse_tick, tick_frame  # noqa: E402

RUNS = 3  # the same batch shape as tests/test_rt_parity.py: one JAX compilation for both


@functools.cache
def _ref():
    return sil.jax_reference(2, RUNS, seed=0)


def _args(out, **kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    sil_cli.add_arguments(p)
    argv = ["--scenario", "2", "--runs", str(RUNS), "--out", str(out), "--no-progress"]
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


def test_cli_inprocess_agrees_with_jax_and_writes_the_csv(tmp_path, capsys):
    _ref()
    assert sil_cli.run(_args(tmp_path, transport="inprocess", logs=True)) == 0
    rows = list(csv.DictReader((tmp_path / "sil.csv").open()))
    assert len(rows) == RUNS
    for col in ("run", "success", "min_distance_m", "jax_success", "jax_min_distance_m"):
        assert col in rows[0]
    ref = _ref()
    for r, row in enumerate(rows):
        assert int(row["run"]) == r
        assert int(row["jax_success"]) == int(ref.success[r])
        assert float(row["jax_min_distance_m"]) == pytest.approx(ref.min_distance[r], abs=1e-6)
        assert row["success"] == row["jax_success"]
        # the same world and noise, a different computation: close, not equal
        assert abs(float(row["min_distance_m"]) - float(row["jax_min_distance_m"])) < 0.3
        assert int(row["stop_cycles"]) == 0 and int(row["infeasible_cycles"]) == 0
    summary = json.loads((tmp_path / "sil_summary.json").read_text())
    assert summary["agreement"] == 1.0 and summary["runs"] == RUNS
    assert "verdict agreement SIL vs JAX: 3/3" in capsys.readouterr().out
    # the vehicle logs replay exactly (the SIL vehicle is the real loop)
    from wbjax.rt.loop import replay

    assert replay(tmp_path / "logs" / "run_0000.jsonl").identical


def test_deterministic_and_jax_samples_bring_it_closer(tmp_path):
    ref = _ref()
    a = sil.run_sil(ref, tmp_path / "a", transport="inprocess", progress=False)
    b = sil.run_sil(ref, tmp_path / "b", transport="inprocess", progress=False)
    assert a == b  # simulated time: nothing depends on the host
    c = sil.run_sil(ref, tmp_path / "c", transport="inprocess", jax_samples=True, progress=False)
    d_own = np.mean([abs(x.min_distance_m - x.jax_min_distance_m) for x in a])
    d_jax = np.mean([abs(x.min_distance_m - x.jax_min_distance_m) for x in c])
    assert all(x.agree for x in a + c)
    assert d_jax < 0.3 and d_own < 0.3


@pytest.mark.skipif(
    importlib.util.find_spec("msgpack") is None, reason="udp_multicast needs msgpack"
)
def test_separate_process_over_udp_multicast_equals_inprocess(tmp_path):
    ref = _ref()
    one = ref._replace(runs=ref.runs[:1])
    a = sil.run_sil(one, tmp_path / "p", transport="process", progress=False)
    b = sil.run_sil(one, tmp_path / "i", transport="inprocess", progress=False)
    assert a == b


def test_sim_peer_frames_decode_into_the_same_messages():
    mapping = load_mapping("wbjax")
    peer, adapter = SimPeer(mapping), CanAdapter(mapping)
    dets = (
        Detection.isotropic("lidar", 0.0, (31.234, 17.5), 0.1),
        Detection.isotropic("v2x", 0.0, (30.0, -2.25), 1.0),
    )
    fix = GnssFix(0.0, (12.34, -0.56), 0.5)
    fb = VehicleFeedback(0.0, 7.89, 0.0123, 0.0456)
    frames = peer.report_frames(dets, fix, fb)
    out = [adapter.decode(f, 1.0) for f in frames]
    got = [m for m in out if isinstance(m, Detection)]
    assert [d.sensor for d in got] == ["lidar", "v2x"]
    assert np.allclose([d.position for d in got], [d.position for d in dets], atol=0.005)
    assert np.allclose([d.covariance for d in got], [d.covariance for d in dets], atol=1e-3)
    g = next(m for m in out if isinstance(m, GnssFix))
    assert np.allclose(g.position, fix.position, atol=0.005) and g.std == pytest.approx(0.5)
    f = adapter.feedback()
    assert f.speed == pytest.approx(7.89, abs=0.005)
    assert f.heading == pytest.approx(0.0456, abs=1e-4)
    assert f.steering == pytest.approx(0.0123, abs=1e-4)
    assert adapter.counts == {}
    # commands: what the adapter encodes, the peer decodes
    from wbjax.rt.messages import Command

    accel, steer, fields = peer.decode_commands(
        adapter.encode(Command(0.0, -2.5, 0.1, False, True, False, "infeasible"), 0.05)
    )
    assert accel == pytest.approx(-2.5, abs=1e-3) and steer == pytest.approx(0.1, abs=1e-4)
    assert fields["feasible"] == 0.0 and fields["brake"] == 0.0


def test_dbw_mapping_lacks_sensor_reports_for_sil():
    with pytest.raises(ValueError, match="detection"):
        SimPeer(load_mapping("dbw_example"))


def test_tick_bus_queues_frames_before_the_tick():
    a = can.Bus(interface="virtual", channel="tick-test")
    b = TickBus(can.Bus(interface="virtual", channel="tick-test"))
    try:
        a.send(can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False))
        a.send(tick_frame(7, 3, TICK_NEW_RUN))
        assert b.wait_tick(1.0) == (7, 3, TICK_NEW_RUN)
        f = b.recv(timeout=0.0)
        assert f is not None and f.arbitration_id == 0x300
        assert b.recv(timeout=0.0) is None
        assert b.wait_tick(0.05) is None
        assert parse_tick(f) is None
    finally:
        a.shutdown()
        b.shutdown()
