"""K obstacles in the vehicle path (issue 15 item 3): object ids, one track per id, the track cap
and age, one CVaR constraint per seen object, and the CAN id field.

References and tolerances: the two-object controller against an independent re-computation of
each step from the building blocks (``rt.fusion.barycenter`` and ``rt.tracker.track_update`` per
object, the samples drawn here from ``Generator(PCG64([seed, k]))``, ``rt.cbf.barrier_rows``) and
``rt.cvar_qp.solve`` called directly, cold, with both constraints (A (2, N, 2)): fused means and
tracks to 1e-12, u_safe to 1e-9 (the exact solver; the controller's warm start changes only the
iteration path). Object 0 alone, and the default ``track_max_age``, change no command: compared
bit for bit (``message_to_dict`` of every command, float64 reprs).
"""

from __future__ import annotations

import json
import math
import uuid

import can
import numpy as np
import pytest
from rt_world import STDS, World

from wbjax.rt import cbf, fusion
from wbjax.rt.can.adapter import CanAdapter, object_ids
from wbjax.rt.can.integrity import CHECKSUMS
from wbjax.rt.can.mapping import MappingError, load_mapping
from wbjax.rt.controller import Controller, ControllerConfig, StepInputs, config_from_dict
from wbjax.rt.cvar_qp import cvar, solve
from wbjax.rt.dynamics import collision_course, input_box, obstacle_position
from wbjax.rt.loop import DEFAULT_VEHICLE_TOML, VehicleLoop, load_vehicle_config, replay
from wbjax.rt.messages import (
    Detection,
    InvalidMessage,
    message_from_dict,
    message_to_dict,
    reject_reason,
)
from wbjax.rt.sil_bus import SimPeer
from wbjax.rt.tracker import track_update

SENSORS = ("lidar", "camera", "v2x")
OTHER = 7  # the second object's id


class TwoObjects(World):
    """The paper's crossing (object 0) and a second pedestrian crossing from the other side
    0.5 s later (object ``OTHER``)."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed=seed)
        self.tracks = {0: self.track, OTHER: collision_course(8.0, 4.5, 3.5, side=-1.0)}

    def objects(self, ids=(0, OTHER), sensors=SENSORS) -> tuple[Detection, ...]:
        out = []
        for i in ids:
            o = obstacle_position(self.tracks[i], self.t)
            for s in sensors:
                z = o + STDS[s] * self.rng.standard_normal(2)
                out.append(Detection.isotropic(s, self.t, z, STDS[s], object_id=i))
        return tuple(out)


def _step_inputs(w: TwoObjects, ids=(0, OTHER), steer: float = 0.0) -> StepInputs:
    return StepInputs(w.t, w.objects(ids), w.gnss(), w.feedback(steer))


class Reference:
    """The step re-computed from the building blocks, every sensor of every object present."""

    def __init__(self, config: ControllerConfig, normals=None) -> None:
        self.c, self.normals, self.tracks = config, normals, {}
        w = np.asarray(config.weights, float)
        self.w = w / w.sum()
        self.lo, self.hi = input_box(config.vehicle)

    def step(self, k: int, inputs: StepInputs, u_nom: np.ndarray):
        c, t = self.c, inputs.time
        ids = sorted({d.object_id for d in inputs.detections})
        fused, v_o = {}, {}
        for i in ids:
            dets = {d.sensor: d for d in inputs.detections if d.object_id == i}
            means = np.array([dets[s].position for s in SENSORS])
            covs = np.array([dets[s].covariance for s in SENSORS])
            wb = fusion.barycenter(means, covs, self.w)
            self.tracks[i] = track_update(
                self.tracks.get(i), wb.mean, wb.cov, t, c.accel_std, c.v0_std
            )
            v_o[i] = self.tracks[i].x[2:]
            fused[i] = fusion.mean_fusion(means, covs, self.w) if c.method == "CBF" else wb
        if self.normals is None:
            rng = np.random.Generator(np.random.PCG64([c.seed, k]))
            z_av = rng.standard_normal((c.n_av, 2))
            z_ob = {i: rng.standard_normal((c.n_obs, 2)) for i in ids}
        else:
            z_av, z = self.normals(k)
            z_ob = {i: z[i] for i in ids}
        gps = np.asarray(inputs.gnss.position)
        one_row = c.method in ("WB-CBF", "CBF")  # the rows of (gps, m)
        av = gps[None] if one_row else gps + inputs.gnss.std * z_av
        rows = []
        for i in ids:
            ob = fused[i].mean + z_ob[i] @ np.linalg.cholesky(fused[i].cov).T
            ob = fused[i].mean[None] if one_row else ob
            fb = inputs.feedback
            args = (fb.heading, fb.speed, v_o[i], c.barrier, c.vehicle.wheelbase)
            rows.append(cbf.barrier_rows(av, ob, *args, delta_lin=float(u_nom[1])))
        A, b = np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])
        both = solve(A, b, u_nom, c.eps, self.lo, self.hi)
        first = solve(rows[0][0], rows[0][1], u_nom, c.eps, self.lo, self.hi)
        return fused, both, first, rows


def _normals_table(config: ControllerConfig, steps: int):
    rng = np.random.default_rng(11)
    z_av = rng.standard_normal((steps, config.n_av, 2))
    z_ob = rng.standard_normal((steps, OTHER + 1, config.n_obs, 2))
    return lambda k: (z_av[k], z_ob[k])


@pytest.mark.parametrize(
    "method, draws",
    [("WB-CVaR-CBF", "generator"), ("WB-CVaR-CBF", "normals"), ("WB-CBF", "-"), ("CBF", "-")],
)
def test_two_objects_equal_the_filter_called_with_both_constraints(method, draws):
    config = ControllerConfig(method=method)
    normals = _normals_table(config, 60) if draws == "normals" else None
    ctl, ref = Controller(config, normals=normals), Reference(config, normals)
    w, steer, second_binds = TwoObjects(seed=3), 0.0, 0
    for k in range(60):
        inputs = _step_inputs(w, steer=steer)
        cmd = ctl.step(inputs)
        rec = ctl.last
        assert cmd.status in ("ok", "infeasible"), cmd.status
        fused, both, first, rows = ref.step(k, inputs, rec.u_nom)
        assert [o.object_id for o in rec.objects] == [0, OTHER]
        for o in rec.objects:
            np.testing.assert_allclose(o.fused_mean, fused[o.object_id].mean, rtol=0, atol=1e-12)
            np.testing.assert_allclose(o.fused_cov, fused[o.object_id].cov, rtol=0, atol=1e-12)
            want_v = ref.tracks[o.object_id].x[2:]
            np.testing.assert_allclose(o.obstacle_velocity, want_v, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rec.u_safe, both.u, rtol=0, atol=1e-9)
        assert rec.feasible == both.feasible
        # each object's CVaR at u_safe, and the smallest is the filter's
        for o, (A_i, b_i) in zip(rec.objects, rows, strict=True):
            assert o.cvar == pytest.approx(cvar(A_i @ both.u + b_i, config.eps), abs=1e-9)
        assert rec.qp.cvar == pytest.approx(min(o.cvar for o in rec.objects), abs=1e-12)
        if both.feasible:
            assert min(o.cvar for o in rec.objects) >= -1e-6
        second_binds += float(np.abs(both.u - first.u).max()) > 1e-6
        w.advance((cmd.accel, cmd.steer))
        steer = cmd.steer
    assert second_binds >= 3  # the second constraint changed the answer: not a vacuous check


class _FixedNominal(Controller):
    """A controller whose nominal input is always (0, 0), recording the rows its filter got."""

    def __init__(self, config) -> None:
        super().__init__(config)
        self.rows, solve_ = [], self.filter.solve

        def spy(A, b, *args):
            self.rows.append((np.array(A), np.array(b)))
            return solve_(A, b, *args)

        self.filter.solve = spy

    def nominal(self, s, t, gps, heading):
        return np.zeros(2), np.zeros((1, 2)), t, 0


def test_each_object_gets_its_own_barrier_margin():
    """``object_clearance``: object i's rows use ``D_i``. ``b = ... + alpha1 alpha2 (rho - D)``
    is the only place D enters, so against the default margin D = 5.8 on the same inputs, object
    i's ``A`` is unchanged and ``b_i(D_i) - b_i(5.8) = alpha1 alpha2 (5.8 - D_i)`` (hand
    computed; 1e-12), an object not in the map keeps 5.8 (difference 0 exactly); the margin
    changes the command."""
    gains = cbf.BarrierParams(5.8, 0.8, 1.5)
    mine = ControllerConfig(barrier=gains, object_clearance={OTHER: 3.3})
    both = [_FixedNominal(ControllerConfig(barrier=gains)), _FixedNominal(mine)]
    w, differ = TwoObjects(seed=5), 0
    for _ in range(40):
        inputs = _step_inputs(w)
        cmds = [ctl.step(inputs) for ctl in both]
        w.advance((cmds[0].accel, cmds[0].steer))
        differ += abs(cmds[0].accel - cmds[1].accel) + abs(cmds[0].steer - cmds[1].steer) > 1e-6
    assert len(both[0].rows) == len(both[1].rows) == 40
    for (A0, b0), (A1, b1) in zip(both[0].rows, both[1].rows, strict=True):
        assert A0.shape[0] == 2  # both objects constrained (ids 0, OTHER in that order)
        np.testing.assert_array_equal(A1, A0)
        np.testing.assert_array_equal(b1[0], b0[0])  # object 0: not in the map, 5.8
        np.testing.assert_allclose(b1[1] - b0[1], 0.8 * 1.5 * (5.8 - 3.3), rtol=0, atol=1e-12)
    assert differ > 0
    assert both[1].barrier_of(OTHER).clearance == 3.3 and both[1].barrier_of(0) == gains


def _closed_loop(config: ControllerConfig, schedule, steps: int = 120, seed: int = 1):
    """Commands (as dicts) and the controllers' records of a closed loop in which step k sends
    the detections of ``schedule(k)`` (a tuple of object ids; the sensors of all of them)."""
    ctl, w, steer, out = Controller(config), TwoObjects(seed=seed), 0.0, []
    for k in range(steps):
        cmd = ctl.step(StepInputs(w.t, w.objects(schedule(k)), w.gnss(), w.feedback(steer)))
        out.append(message_to_dict(cmd))
        w.advance((cmd.accel, cmd.steer))
        steer = cmd.steer
    return out, ctl


def test_object_zero_is_the_single_obstacle_of_before():
    """Messages without an id are object 0: the old closed loop and its golden commands
    (tests/data/controller_golden_4a784e6.json, main's code before issue 17) bit for bit, and
    detections with ``object_id=0`` given explicitly the same."""
    from pathlib import Path

    golden = json.loads(
        (Path(__file__).parent / "data" / "controller_golden_4a784e6.json").read_text()
    )
    for seed, want in zip((0, 1), golden, strict=True):
        ctl, world, steer, cmds = Controller(), World(seed=seed), 0.0, []
        for _ in range(120):
            dets = tuple(
                Detection(d.sensor, d.stamp, d.position, d.covariance, object_id=0)
                for d in world.detections()
            )
            cmd = ctl.step(StepInputs(world.t, dets, world.gnss(), world.feedback(steer)))
            cmds.append(message_to_dict(cmd))
            world.advance((cmd.accel, cmd.steer))
            steer = cmd.steer
        assert cmds == want
        assert list(ctl.state.objects) == [0]


def test_default_track_max_age_changes_no_command():
    """The default drop age (max_age + track_timeout) against never dropping, on a run whose
    object 0 is silent for 1.5 s (it is dropped, then seen again) and whose object 7 leaves for
    good: the same commands bit for bit; the objects were dropped (memory freed)."""

    def schedule(k):
        return (0,) * (not 20 <= k < 50) + (OTHER,) * (k < 30)

    cmds, ctl = _closed_loop(ControllerConfig(), schedule)
    never, ctl_never = _closed_loop(ControllerConfig(track_max_age=1e6), schedule)
    assert cmds == never
    assert sum(c["status"] == "stop:no_obstacle_sensor" for c in cmds) >= 10  # the gap is seen
    assert set(ctl.state.objects) == {0} and set(ctl_never.state.objects) == {0, OTHER}


def test_object_dropped_after_track_max_age_and_restarted_when_seen_again():
    config = ControllerConfig(track_max_age=0.5)
    ctl, w = Controller(config), TwoObjects(seed=5)
    lo, hi = input_box(config.vehicle)
    for _ in range(10):  # both seen for 0.5 s
        ctl.step(_step_inputs(w))
        w.advance((0.0, 0.0))
    last_seen = ctl.state.objects[OTHER].last_seen
    assert np.abs(ctl.state.objects[OTHER].track.x[2:]).max() > 0.5  # it has a velocity
    while not w.t - last_seen > 0.5:  # (the controller's test)
        ctl.step(_step_inputs(w, ids=(0,)))
        rec = ctl.last
        stale = w.t - last_seen > config.max_age
        assert (OTHER in ctl.state.objects) and [o.object_id for o in rec.objects] == (
            [0] if stale else [0, OTHER]
        )
        if stale:  # its constraint is gone: the one-object filter on object 0's rows
            obj = ctl.state.objects[0]
            assert obj.track.t == w.t and rec.objects[0].cvar == rec.qp.cvar
            av, ob = rec.av_samples, rec.obstacle_samples
            fb = w.feedback()
            args = (fb.heading, fb.speed, rec.objects[0].obstacle_velocity, config.barrier)
            A, b = cbf.barrier_rows(
                av, ob, *args, config.vehicle.wheelbase, delta_lin=float(rec.u_nom[1])
            )
            np.testing.assert_allclose(
                rec.u_safe, solve(A, b, rec.u_nom, config.eps, lo, hi).u, rtol=0, atol=1e-9
            )
        w.advance((0.0, 0.0))
    ctl.step(_step_inputs(w, ids=(0,)))
    assert set(ctl.state.objects) == {0}  # older than track_max_age: dropped
    ctl.step(_step_inputs(w))  # seen again: a new track, at rest, from this step's fusion
    track = ctl.state.objects[OTHER].track
    assert track.t == w.t and np.array_equal(track.x[2:], [0.0, 0.0])
    np.testing.assert_array_equal(track.x[:2], ctl.last.objects[1].fused_mean)


def test_a_flood_of_ids_is_capped_counted_and_flagged():
    config = ControllerConfig(max_tracks=4, track_max_age=0.3)
    ctl, w = Controller(config), TwoObjects(seed=2)
    ctl.step(_step_inputs(w))
    w.advance((0.0, 0.0))
    flood = tuple(
        Detection.isotropic("lidar", w.t, (30.0 + 0.01 * i, 40.0), 0.1, object_id=100 + i)
        for i in range(1000)
    )
    ctl.step(StepInputs(w.t, w.objects() + flood, w.gnss(), w.feedback()))
    assert sorted(ctl.state.objects) == [0, OTHER, 100, 101]  # the first two new ids fit
    assert ctl.last.tracks_refused == 998
    assert ctl.state.rejected == {"Detection.track_cap": 998}
    assert ctl.last.status in ("ok", "infeasible") and len(ctl.last.objects) == 4
    assert ctl.last.to_dict()["tracks_refused"] == 998  # in the log
    # thousands more over time: the state never holds more than max_tracks objects
    for k in range(40):
        w.advance((0.0, 0.0))
        many = tuple(
            Detection.isotropic("camera", w.t, (30.0, 41.0), 0.2, object_id=2000 + 50 * k + j)
            for j in range(50)
        )
        ctl.step(StepInputs(w.t, w.objects() + many, w.gnss(), w.feedback()))
        assert len(ctl.state.objects) <= 4 and {0, OTHER} <= set(ctl.state.objects)
    # the flooded ids age out (0.3 s): room again for a new id
    for _ in range(8):
        w.advance((0.0, 0.0))
        ctl.step(_step_inputs(w))
    assert sorted(ctl.state.objects) == [0, OTHER] and ctl.last.tracks_refused == 0
    new = Detection.isotropic("lidar", w.t, (20.0, 5.0), 0.1, object_id=3)
    ctl.step(StepInputs(w.t, w.objects() + (new,), w.gnss(), w.feedback()))
    assert sorted(ctl.state.objects) == [0, 3, OTHER]


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("max_tracks", 0, r"controller\.max_tracks: must be in \[1, 1024\]"),
        ("max_tracks", 2000, r"controller\.max_tracks"),
        ("max_tracks", 1.5, r"controller\.max_tracks: expected int"),
        ("track_max_age", 0.0, r"controller\.track_max_age: must be finite and > 0"),
        ("track_max_age", math.inf, r"controller\.track_max_age"),
        ("track_max_age", "1", r"controller\.track_max_age: expected a number"),
    ],
)
def test_bad_track_settings_name_the_key(key, value, match):
    with pytest.raises(ValueError, match=match):
        config_from_dict({key: value})


def test_object_id_at_the_message_edge_and_in_old_logs():
    d = Detection.isotropic("lidar", 1.0, (2.0, 3.0), 0.5)
    assert d.object_id == 0 and reject_reason(d) is None
    old = message_to_dict(d)
    del old["object_id"]  # a log of before object ids
    assert message_from_dict(old) == d
    five = Detection.isotropic("lidar", 1.0, (2.0, 3.0), 0.5, object_id=5.0)  # integral float
    assert five.object_id == 5 and isinstance(five.object_id, int)
    for x in (np.int64(5), np.uint8(5), np.float32(5.0)):  # numpy's numbers: the same int
        assert Detection.isotropic("lidar", 1.0, (2.0, 3.0), 0.5, object_id=x) == five
    assert message_from_dict(json.loads(json.dumps(message_to_dict(five)))) == five
    for bad in (-1, 2**31, 1.5, math.nan, True):
        det = Detection.isotropic("lidar", 1.0, (2.0, 3.0), 0.5, object_id=bad)
        assert reject_reason(det) == "bad_object_id", bad
    with pytest.raises(InvalidMessage, match="object_id must be an integer"):
        Detection.isotropic("lidar", 1.0, (2.0, 3.0), 0.5, object_id="3")
    ctl = Controller()
    w = World()
    bad = Detection.isotropic("lidar", w.t, (2.0, 3.0), 0.5, object_id=-1)
    ctl.step(StepInputs(w.t, (bad,), w.gnss(), w.feedback()))
    assert ctl.state.rejected == {"Detection.bad_object_id": 1} and ctl.state.objects == {}


# ------------------------------------------------------------------------------ CAN


def _object_frame(db, sensor, object_id, counter, x=10.0, y=-3.0, std=0.2):
    msg = db.get_message_by_name("WBJAX_OBJECT")
    values = {"SENSOR": sensor, "OBJECT_ID": object_id, "POS_X": x, "POS_Y": y, "STD": std}
    raw = bytearray(msg.encode({**values, "COUNTER": counter, "CHECKSUM": 0}, strict=False))
    raw[7] = CHECKSUMS["crc8_id"](bytes(raw[:7]), msg.frame_id) & 0xFF
    return can.Message(arbitration_id=msg.frame_id, data=bytes(raw), is_extended_id=False)


def test_object_ids_follow_the_dbc_range_of_the_object_id_signal():
    # the shipped mapping: WBJAX_DETECTION (object 0) and WBJAX_OBJECT's OBJECT_ID [0|62]
    mapping = load_mapping("wbjax")
    sig = mapping.db.get_message_by_name("WBJAX_OBJECT").get_signal_by_name("OBJECT_ID")
    assert (sig.minimum, sig.maximum) == (0, 62)
    assert object_ids(mapping) == range(63)
    # only the id-less detection message: object 0 alone; no detection message: none
    plain = mapping._replace(
        detection=tuple(m for m in mapping.detection if m.name != "WBJAX_OBJECT")
    )
    assert object_ids(plain) == range(1)
    assert object_ids(load_mapping("dbw_example")) == range(0)


def test_can_object_frames_decode_with_their_id_and_bad_ids_are_rejected():
    a = CanAdapter(load_mapping("wbjax"))
    db = a.mapping.db
    # interleaved objects and sensors, each (sensor, object) its own sequence: all accepted
    got = [
        a.decode(_object_frame(db, s, i, c % 16), 1.0)
        for c in range(20)
        for i in (0, 5, 62)
        for s in (0, 2)
    ]
    assert all(isinstance(m, Detection) for m in got) and a.counts == {}
    assert [m.object_id for m in got[:6]] == [0, 0, 5, 5, 62, 62]
    assert got[3].sensor == "v2x" and got[3].position == pytest.approx((10.0, -3.0), abs=5e-3)
    # id 63: outside the DBC range [0, 62]: rejected and counted
    assert a.decode(_object_frame(db, 0, 63, 0), 1.0) is None
    assert a.counts == {"bad_object_id": 1}
    # (lidar, 5) is at 19 % 16 = 3: a repeat is rejected, the next one accepted
    assert a.decode(_object_frame(db, 0, 5, 3), 1.0) is None
    assert a.counts == {"bad_object_id": 1, "bad_counter": 1}
    assert isinstance(a.decode(_object_frame(db, 0, 5, 4), 1.0), Detection)
    # the old detection frame is object 0 (its bytes as before)
    peer = SimPeer(a.mapping)
    (old,) = peer.report_frames((Detection.isotropic("lidar", 0.0, (1.0, 2.0), 0.1),), None, None)
    assert old.arbitration_id == 0x300
    assert a.decode(old, 2.0).object_id == 0


def test_counter_sequences_of_a_flood_of_ids_are_bounded(monkeypatch):
    """A DBC whose object ids are wide would give a sequence per id: at most MAX_SEQUENCES are
    kept (here patched to 8), the least recently heard forgotten, and its next frame accepted
    as a first one."""
    from wbjax.rt.can import adapter as adapter_module

    monkeypatch.setattr(adapter_module, "MAX_SEQUENCES", 8)
    a = CanAdapter(load_mapping("wbjax"))
    db = a.mapping.db
    for c in range(3):
        for i in range(20):
            assert isinstance(a.decode(_object_frame(db, 1, i, c), 0.0), Detection)
            assert len(a._sequences) <= 8
    assert set(a._sequences) == {((0x302, False), (1, i)) for i in range(12, 20)}
    # a remembered sequence still rejects a repeat
    assert a.decode(_object_frame(db, 1, 19, 2), 0.0) is None and a.counts == {"bad_counter": 1}


def test_sim_peer_sends_ids_on_the_object_frame_and_they_decode_back():
    m = load_mapping("wbjax")
    peer, a = SimPeer(m), CanAdapter(m)
    dets = (
        Detection.isotropic("camera", 0.0, (31.0, 17.5), 0.2),
        Detection.isotropic("camera", 0.0, (-20.25, 3.5), 0.2, object_id=4),
        Detection.isotropic("v2x", 0.0, (600.0, -600.0), 1.0, object_id=4),
    )
    frames = peer.report_frames(dets, None, None)
    assert [f.arbitration_id for f in frames] == [0x300, 0x302, 0x302] and peer.clamps == {}
    back = [a.decode(f, 0.0) for f in frames]
    for d, b in zip(dets, back, strict=True):
        assert (b.sensor, b.object_id) == (d.sensor, d.object_id)
        np.testing.assert_allclose(b.position, d.position, rtol=0, atol=5e-3)
        np.testing.assert_allclose(b.covariance, d.covariance, rtol=0, atol=1e-12)
    # a mapping without an object_id signal cannot carry other ids: a clear error
    old = SimPeer(m._replace(detection=m.detection[:1]))
    assert old.report_frames(dets[:1], None, None)[0].data == frames[0].data
    with pytest.raises(ValueError, match=r"object id 4 needs a \[\[detection\]\] message"):
        old.report_frames(dets[1:2], None, None)


@pytest.mark.parametrize(
    "signals, match",
    [
        ('{ SENSOR = "sensor", OBJECT_ID = { field = "object_id", scale = 2 }, POS_X = "x" }',
         r"detection\[0\]\.signals\.OBJECT_ID: object_id is mapped as it is"),
        ('{ SENSOR = "sensor", POS_X = "object_id" }',
         r"detection\[0\]\.signals\.POS_X: POS_X must be an unsigned integer signal"),
    ],
)  # fmt: skip
def test_mapping_checks_the_object_id_signal(tmp_path, signals, match):
    from wbjax.rt.can.mapping import DATA_DIR

    (tmp_path / "wbjax.dbc").write_text((DATA_DIR / "wbjax.dbc").read_text())
    text = (
        'dbc = "wbjax.dbc"\n[[command.messages]]\nname = "WBJAX_COMMAND"\n'
        'signals = { ACCEL_CMD = "accel" }\n'
        f'[[detection]]\nname = "WBJAX_OBJECT"\nsignals = {signals}\n'
    )
    (tmp_path / "m.toml").write_text(text)
    with pytest.raises(MappingError, match=match):
        load_mapping(tmp_path / "m.toml")
    bad_per = text.replace(
        "[[detection]]\n", '[[detection]]\ncounter = { signal = "COUNTER", per = [] }\n'
    ).replace(signals, '{ SENSOR = "sensor" }')
    (tmp_path / "m.toml").write_text(bad_per)
    with pytest.raises(MappingError, match=r"detection\[0\]\.counter\.per: expected a signal"):
        load_mapping(tmp_path / "m.toml")


def test_two_objects_over_can_through_the_loop_log_and_replay(tmp_path):
    """The vehicle loop on a virtual bus, fed the two objects as CAN frames by the simulator's
    encoder: both tracked, two constraints, and the log replays exactly."""
    cfg = load_vehicle_config(DEFAULT_VEHICLE_TOML)
    cfg = cfg._replace(can=cfg.can._replace(channel=f"objects-{uuid.uuid4().hex}"))
    sim = can.Bus(interface="virtual", channel=cfg.can.channel)
    log = tmp_path / "run.jsonl"
    w = TwoObjects(seed=6)
    with VehicleLoop(cfg, log_path=log, simulated=True) as loop:
        peer = SimPeer(loop.adapter.mapping)
        for k in range(12):
            w.t = 0.05 * k
            for f in peer.report_frames(w.objects(), w.gnss(), w.feedback()):
                sim.send(f)
            loop.cycle(now=w.t)
        rec = loop.controller.last
    sim.shutdown()
    assert [o.object_id for o in rec.objects] == [0, OTHER] and rec.status in ("ok", "infeasible")
    assert loop.adapter.counts == {} and peer.clamps == {}
    res = replay(log, tmp_path / "replay")
    assert res.identical and res.cycles == 12
