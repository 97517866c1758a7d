"""``wbjax.rt.controller``: one test per fault of issue 8 item 4 that the controller owns, the
methods, determinism, the tracker and a closed-loop avoidance.

Tolerances: fused estimates are compared with ``rt.fusion`` called directly, exactly (the same
code on the same numbers); the filter's answer with ``rt.cvar_qp.solve`` on the same rows to
1e-9 (exact solver, warm start changes only the iteration path).
"""

import numpy as np
import pytest
from rt_world import STDS, World

from wbjax.rt import cbf, fusion
from wbjax.rt.controller import (
    DEFAULT_CONFIG,
    Controller,
    ControllerConfig,
    StepInputs,
    config_from_dict,
    config_to_dict,
    track_update,
)
from wbjax.rt.cvar_qp import solve
from wbjax.rt.dynamics import VehicleState, bicycle_step
from wbjax.rt.messages import (
    Detection,
    GnssFix,
    InvalidMessage,
    VehicleFeedback,
    reject_reason,
    validate,
)
from wbjax.rt.mpc import MPC, TimedReference, shift_warm_start, straight_lane


def _inputs(world: World, sensors=("lidar", "camera", "v2x")) -> StepInputs:
    return StepInputs(world.t, world.detections(sensors), world.gnss(), world.feedback())


def test_stale_sensor_drops_out_and_weights_renormalise():
    ctl = Controller(ControllerConfig(max_age=0.2))
    w = World()
    ctl.step(_inputs(w))  # all three at t = 0
    first_v2x = ctl.state.detections["v2x"]
    for _ in range(5):  # v2x silent from now on: stale after 0.2 s
        w.advance([0.0, 0.0])
        ctl.step(_inputs(w, ("lidar", "camera")))
    rec = ctl.last
    assert rec.present == (True, True, False)
    assert ctl.state.detections["v2x"] is first_v2x
    d = ctl.state.detections
    means = np.array([d["lidar"].position, d["camera"].position])
    covs = np.array([d["lidar"].covariance, d["camera"].covariance])
    want = fusion.barycenter(means, covs, np.array([0.5, 0.5]))  # 0.4 : 0.4 renormalised
    np.testing.assert_array_equal(rec.fused_mean, want.mean)
    np.testing.assert_array_equal(rec.fused_cov, want.cov)
    assert rec.status in ("ok", "infeasible")


def test_missing_sensor_never_seen():
    ctl = Controller()
    w = World()
    ctl.step(_inputs(w, ("camera",)))
    rec = ctl.last
    assert rec.present == (False, True, False)
    np.testing.assert_array_equal(rec.fused_mean, ctl.state.detections["camera"].position)
    np.testing.assert_allclose(rec.fused_cov, STDS["camera"] ** 2 * np.eye(2), rtol=1e-12)


@pytest.mark.parametrize("stale", [False, True])
def test_no_obstacle_sensor_is_a_cautious_stop(stale):
    ctl = Controller(ControllerConfig(stop_decel=2.5))
    w = World()
    if stale:
        ctl.step(_inputs(w))
        for _ in range(10):  # 0.5 s without detections > max_age 0.25 s
            w.advance([0.0, 0.0])
            cmd = ctl.step(StepInputs(w.t, (), w.gnss(), w.feedback()))
    else:
        cmd = ctl.step(StepInputs(w.t, (), w.gnss(), w.feedback()))
    assert cmd.brake and cmd.accel == -2.5 and cmd.status == "stop:no_obstacle_sensor"
    assert ctl.last.present == (False, False, False)


def test_no_localisation_is_a_cautious_stop():
    w = World()
    cmd = Controller().step(StepInputs(w.t, w.detections(), None, w.feedback()))
    assert cmd.brake and cmd.status == "stop:no_gnss"
    cmd = Controller().step(StepInputs(w.t, w.detections(), w.gnss(), None))
    assert cmd.brake and cmd.status == "stop:no_feedback"
    fb = VehicleFeedback(w.t, 8.0, 0.0, None)  # no heading from odometry nor GNSS
    cmd = Controller().step(StepInputs(w.t, w.detections(), w.gnss(), fb))
    assert cmd.brake and cmd.status == "stop:no_heading"


BAD = [
    (Detection("lidar", 0.0, (np.nan, 1.0), ((0.01, 0), (0, 0.01))), "non_finite"),
    (Detection("camera", 0.0, (np.inf, 1.0), ((0.01, 0), (0, 0.01))), "non_finite"),
    (Detection("v2x", 0.0, (2e5, 1.0), ((1, 0), (0, 1))), "absurd_position"),
    (Detection("lidar", 0.0, (1.0, 1.0), ((1, 2), (2, 1))), "covariance_not_spd"),
    (Detection("radar", 0.0, (1.0, 1.0), ((1, 0), (0, 1))), "unknown_sensor"),
    (GnssFix(0.0, (1e6, 0.0), 0.5), "absurd_position"),
    (GnssFix(0.0, (0.0, 0.0), -0.5), "absurd_std"),
    (VehicleFeedback(0.0, 250.0, 0.0, 0.0), "absurd_speed"),
    (VehicleFeedback(0.0, 8.0, np.nan, 0.0), "non_finite"),
    (VehicleFeedback(0.0, 8.0, 0.0, 0.0, 1e3), "absurd_yaw_rate"),
]


@pytest.mark.parametrize("msg, reason", BAD)
def test_bad_message_rejected_with_its_reason(msg, reason):
    assert reject_reason(msg) == reason
    with pytest.raises(InvalidMessage, match=reason):
        validate(msg)


def test_bad_messages_are_dropped_and_counted():
    w = World()
    good = _inputs(w)
    ctl = Controller()
    bad_det = BAD[0][0]
    cmd = ctl.step(
        StepInputs(w.t, (*good.detections, bad_det, BAD[2][0]), BAD[5][0], good.feedback)
    )
    assert cmd.status == "stop:no_gnss"  # the only fix was absurd
    cmd = ctl.step(StepInputs(w.t, good.detections, good.gnss, BAD[7][0]))
    assert ctl.state.feedback == good.feedback  # the absurd one did not replace it
    assert ctl.state.rejected == {
        "Detection.non_finite": 1,
        "Detection.absurd_position": 1,
        "GnssFix.absurd_position": 1,
        "VehicleFeedback.absurd_speed": 1,
    }
    assert ctl.state.detections["lidar"] == good.detections[0]  # the NaN one did not replace it
    future = Detection.isotropic("lidar", w.t + 1.0, (1.0, 1.0), 0.1)
    ctl.step(StepInputs(w.t, (future,), good.gnss, good.feedback))
    assert ctl.state.rejected["Detection.future_stamp"] == 1
    assert np.isfinite(cmd.accel) and np.isfinite(cmd.steer)


def test_wrong_shapes_raise_at_construction():
    with pytest.raises(InvalidMessage, match="bad_shape"):
        Detection("lidar", 0.0, (1.0, 2.0, 3.0), ((1, 0), (0, 1)))
    with pytest.raises(InvalidMessage, match="bad_type"):
        GnssFix("soon", (0.0, 0.0))


def test_infeasible_filter_gives_the_least_violation_brake():
    """A VRU standing 6 m ahead in the lane at 12 m/s: no box input keeps the CVaR >= 0."""
    ctl = Controller()
    o = (7.0, 0.0)
    dets = tuple(Detection.isotropic(s, 0.0, o, STDS[s]) for s in STDS)
    cmd = ctl.step(
        StepInputs(0.0, dets, GnssFix(0.0, (0.0, 0.0), 0.1), VehicleFeedback(0.0, 12.0, 0.0, 0.0))
    )
    rec = ctl.last
    assert not cmd.feasible and cmd.status == "infeasible" and not rec.feasible
    assert cmd.accel < -3.0  # it brakes (hard)
    c = ctl.config
    A, b = cbf.barrier_rows(
        rec.av_samples,
        rec.obstacle_samples,
        0.0,
        12.0,
        rec.obstacle_velocity,
        c.barrier,
        c.vehicle.wheelbase,
        delta_lin=float(rec.u_nom[1]),
    )
    ref = solve(A, b, rec.u_nom, c.eps, ctl.u_min, ctl.u_max)
    assert not ref.feasible
    np.testing.assert_allclose([cmd.accel, cmd.steer], ref.u, atol=1e-9)


@pytest.mark.parametrize("method", ["CBF", "WB-CBF", "WB-CVaR-CBF"])
def test_methods_rows_and_estimates(method):
    ctl = Controller(ControllerConfig(method=method))
    w = World()
    inp = _inputs(w)
    ctl.step(inp)
    rec = ctl.last
    means = np.array([d.position for d in inp.detections])
    covs = np.array([d.covariance for d in inp.detections])
    if method == "CBF":
        np.testing.assert_allclose(rec.fused_mean, means.mean(axis=0), rtol=1e-15)
    else:
        want = fusion.barycenter(means, covs, np.array([0.4, 0.4, 0.2]))
        np.testing.assert_array_equal(rec.fused_mean, want.mean)
    if method == "WB-CVaR-CBF":
        assert rec.av_samples.shape == (10, 2) and rec.obstacle_samples.shape == (10, 2)
    else:
        assert rec.av_samples is None


def test_reproducible_and_seeded():
    def run(seed):
        ctl = Controller(ControllerConfig(seed=seed))
        w = World(seed=5)
        out = []
        for _ in range(8):
            cmd = ctl.step(_inputs(w))
            out.append((cmd, ctl.last.av_samples.copy()))
            w.advance([cmd.accel, cmd.steer])
        return out

    a, b, c = run(0), run(0), run(1)
    assert [x[0] for x in a] == [x[0] for x in b]
    assert all(np.array_equal(x[1], y[1]) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0][1], c[0][1])


def test_tracker_recovers_a_constant_velocity():
    track, v = None, np.array([0.3, -4.5])
    R = 0.01 * np.eye(2)
    for k in range(41):
        t = 0.05 * k
        track = track_update(track, np.array([20.0, 10.0]) + v * t, R, t, 2.0, 5.0)
    np.testing.assert_allclose(track.x[2:], v, atol=0.05)  # 2 s of exact positions


def test_track_update_equals_the_matrix_kalman_filter():
    """The float-by-float tracker against the textbook matrix form (``F P F^T + Q``,
    ``K = P H^T (H P H^T + R)^-1``) over 30 updates at random intervals: 1e-12 relative."""
    rng = np.random.default_rng(8)
    q, I2, O2 = 1.0, np.eye(2), np.zeros((2, 2))
    H = np.hstack([I2, O2])
    track, x, P, t = None, None, None, 0.0
    for k in range(30):
        z, A = 10.0 * rng.normal(size=2), rng.normal(size=(2, 2))
        R = A @ A.T + 0.01 * I2
        if k == 0:
            x, P = np.r_[z, 0.0, 0.0], np.block([[R, O2], [O2, 25.0 * I2]])
        else:
            dt = t - track.t
            F = np.block([[I2, dt * I2], [O2, I2]])
            Q = q * np.block([[dt**3 / 3 * I2, dt**2 / 2 * I2], [dt**2 / 2 * I2, dt * I2]])
            x, P = F @ x, F @ P @ F.T + Q
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            x, P = x + K @ (z - H @ x), (np.eye(4) - K @ H) @ P
            P = 0.5 * (P + P.T)
        track = track_update(track, z, R, t, 1.0, 5.0)
        np.testing.assert_allclose(track.x, x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(track.P, P, rtol=1e-12, atol=1e-12 * np.abs(P).max())
        t += rng.uniform(0.0, 0.2)


def test_avoids_the_crossing_vru_in_closed_loop():
    ctl = Controller()
    w = World(seed=2)
    dmin, steer = np.inf, 0.0
    for _ in range(100):  # 5 s: the VRU crosses at t = 3 s
        cmd = ctl.step(StepInputs(w.t, w.detections(), w.gnss(), w.feedback(steer)))
        steer = cmd.steer
        w.advance([cmd.accel, cmd.steer])
        dmin = min(dmin, w.distance())
    assert dmin > 2.8, dmin  # the paper's success criterion


def _closed_loop(ctl: Controller, world: World, steps: int, on_step=None):
    """``steps`` steps of 0.05 s with the commands applied; ``on_step(k, inputs, cmd)`` after
    each."""
    steer = 0.0
    for k in range(steps):
        inputs = StepInputs(world.t, world.detections(), world.gnss(), world.feedback(steer))
        cmd = ctl.step(inputs)
        if on_step is not None:
            on_step(k, inputs, cmd)
        steer = cmd.steer
        world.advance([cmd.accel, cmd.steer])


def _measured(inputs: StepInputs) -> VehicleState:
    return VehicleState(*inputs.gnss.position, inputs.feedback.heading, inputs.feedback.speed)


def test_plan_ahead_is_the_replan_from_the_predicted_state():
    """At 20 Hz every warm replan (k = 2, 4, ...) finishes the solve begun at step k - 1, and its
    plan is the whole warm solve posed there from the predicted state
    ``bicycle_step(measured state, command, t_r - t)`` with ``u_prev`` the command, by an
    independent MPC from the same warm start: equal to 1e-9 (``rt.dynamics.bicycle_step`` and the
    controller's float ``predict`` agree to rounding, ~1e-15; the split solve itself is exact,
    ``test_rt_mpc.py``)."""
    ctl = Controller()
    ref = straight_lane(ctl.config.v_ref, ctl.config.y_ref, ctl.config.mpc.horizon)
    posed, checked = {}, []

    def on_step(k, inputs, cmd):
        rec = ctl.last
        assert rec.mpc_planned_ahead == (k >= 2 and k % 2 == 0), k
        assert (rec.mpc_iters > 0) == (k % 2 == 0), k  # replans at 10 Hz
        if k in posed:
            x_pred, u_prev, warm = posed.pop(k)
            want = MPC().solve(x_pred, ref, u_prev, U_init=warm, max_iter=2)
            np.testing.assert_allclose(ctl.state.plan, want.U, rtol=0, atol=1e-9)
            checked.append(k)
        assert (ctl.ahead is not None) == (k % 2 == 1), k
        if ctl.ahead is not None:
            t_r = ctl.state.plan_time + ctl.config.mpc.dt
            assert abs(ctl.ahead.time - t_r) < 1e-12
            x_pred = bicycle_step(_measured(inputs), [cmd.accel, cmd.steer], t_r - inputs.time)
            warm = shift_warm_start(ctl.state.plan)
            posed[k + 1] = (np.asarray(x_pred), np.array([cmd.accel, cmd.steer]), warm)

    _closed_loop(ctl, World(seed=3), 40, on_step)
    assert checked == list(range(2, 40, 2))


def test_without_plan_ahead_the_replan_uses_the_measured_state():
    """``mpc_plan_ahead = False``: each replan is the warm solve from the step's own measured
    state (the controller before planning ahead), exactly."""
    ctl = Controller(ControllerConfig(mpc_plan_ahead=False))
    ref = straight_lane(ctl.config.v_ref, ctl.config.y_ref, ctl.config.mpc.horizon)
    twin = MPC()

    def on_step(k, inputs, cmd):
        assert ctl.ahead is None and not ctl.last.mpc_planned_ahead
        if k % 2 == 0:
            u_prev = np.asarray(u_before[0])
            want = twin.solve(_measured(inputs), ref, u_prev, max_iter=2 if k else None)
            np.testing.assert_array_equal(ctl.state.plan, want.U)
        u_before[0] = (cmd.accel, cmd.steer)

    u_before = [(0.0, 0.0)]
    _closed_loop(ctl, World(seed=3), 20, on_step)


def test_a_missed_step_or_a_stop_discards_the_plan_ahead():
    ctl = Controller(ControllerConfig(max_age=0.04))  # a detection is stale after one step
    w = World(seed=4)
    for _ in range(2):  # step 1 begins the replan for t = 0.1
        cmd = ctl.step(_inputs(w))
        w.advance([cmd.accel, cmd.steer])
    assert ctl.ahead is not None and abs(ctl.ahead.time - 0.1) < 1e-12
    w.advance([cmd.accel, cmd.steer])  # the tick at t = 0.1 is missed
    ctl.step(_inputs(w))
    assert not ctl.last.mpc_planned_ahead and ctl.last.mpc_iters > 0  # solved here instead
    assert ctl.ahead is not None  # (t = 0.15 + 0.05 reaches the next replan time, 0.25)
    w.advance([cmd.accel, cmd.steer])
    cmd = ctl.step(_inputs(w, ()))  # no obstacle sensor: a cautious stop
    assert cmd.status == "stop:no_obstacle_sensor" and ctl.ahead is None
    w.advance([cmd.accel, cmd.steer])
    ctl.step(_inputs(w))
    assert not ctl.last.mpc_planned_ahead and ctl.last.mpc_iters > 0  # a cold plan


def test_plan_ahead_keeps_the_closed_loop_close_to_replanning_in_the_step():
    """The same world with and without planning ahead: both avoid the crossing VRU and their
    closest approaches differ by less than 0.25 m (the plans differ by 50 ms of GNSS noise; the
    SIL's 100 runs against JAX are the statistical check)."""
    dmin = {}
    for ahead in (True, False):
        ctl, w = Controller(ControllerConfig(mpc_plan_ahead=ahead)), World(seed=2)
        distances = []
        _closed_loop(ctl, w, 100, lambda k, i, c, w=w, d=distances: d.append(w.distance()))
        dmin[ahead] = min(distances)
    assert min(dmin.values()) > 2.8, dmin
    assert abs(dmin[True] - dmin[False]) < 0.25, dmin


def test_config_round_trip_and_errors_name_the_key():
    cfg = ControllerConfig(method="WB-CBF", weights=(0.5, 0.3, 0.2))
    assert config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match=r"controller\.eps"):
        config_from_dict({"eps": 1.5})
    with pytest.raises(ValueError, match=r"controller\.methd: unknown key"):
        config_from_dict({"methd": "CBF"})
    with pytest.raises(ValueError, match=r"controller\.barrier\.alpha3: unknown key"):
        config_from_dict({"barrier": {"alpha3": 1.0}})
    with pytest.raises(ValueError, match=r"controller\.weights"):
        config_from_dict({"weights": [0.5, 0.5]})


# ----------------------------------------------------------------------------- issue 17


def _golden_loop(ctl: Controller, seed: int, steps: int = 120):
    from wbjax.rt.messages import message_to_dict

    world, steer, cmds = World(seed=seed), 0.0, []
    for _ in range(steps):
        cmd = ctl.step(StepInputs(world.t, world.detections(), world.gnss(), world.feedback(steer)))
        cmds.append(message_to_dict(cmd))
        world.advance((cmd.accel, cmd.steer))
        steer = cmd.steer
    return cmds


def test_default_options_reproduce_the_golden_commands():
    """The new options off (no steer_rate; the clock checks and the freshness bound that normal
    runs never trip): the commands of main's code before issue 17, bit for bit
    (tests/data/controller_golden_4a784e6.json, made by tests/data/make_golden_issue17.py)."""
    import json
    from pathlib import Path

    golden = json.loads(
        (Path(__file__).parent / "data" / "controller_golden_4a784e6.json").read_text()
    )
    for seed, want in zip((0, 1), golden, strict=True):
        assert _golden_loop(Controller(), seed) == want


# ----------------------------------------------------------------------------- curved roads


def _lane_as_timed_reference(config: ControllerConfig, n: int = 80) -> TimedReference:
    """The default straight lane written as a time-parameterised reference (x along the lane
    at v_ref, which a heading-0 lane's lateral error ignores)."""
    x = tuple(config.v_ref * 0.1 * (j + 1) for j in range(n))
    return TimedReference(x, (config.y_ref,) * n, (0.0,) * n, (config.v_ref,) * n)


def test_a_timed_reference_of_the_straight_lane_gives_the_golden_commands():
    """The window path (``reference`` given, sliced per replan) on the default lane: the golden
    commands of the default controller bit for bit, as the default (no reference) gives them."""
    import json
    from pathlib import Path

    golden = json.loads(
        (Path(__file__).parent / "data" / "controller_golden_4a784e6.json").read_text()
    )
    cfg = ControllerConfig(reference=_lane_as_timed_reference(DEFAULT_CONFIG))
    assert _golden_loop(Controller(cfg), 0) == golden[0]


def test_the_measured_heading_is_moved_onto_the_references_branch():
    """A road heading east on the branch 2 pi (a road that turned a full circle) with the
    sensor's heading near 0: the controller moves the reading by 2 pi
    (``on_reference_branch``), so the golden loop's commands are those of the lane at heading 0
    (1e-6: cos and sin of 2 pi + x against x, rounding through 120 steps), not a full turn; a
    wrapped reading of a heading -4.5 rad road goes back to -4.5 (1e-12)."""
    import json
    from pathlib import Path

    golden = json.loads(
        (Path(__file__).parent / "data" / "controller_golden_4a784e6.json").read_text()
    )
    lane = _lane_as_timed_reference(DEFAULT_CONFIG)
    turned = lane._replace(psi=(2 * np.pi,) * len(lane.psi))
    got = _golden_loop(Controller(ControllerConfig(reference=turned)), 0)
    for a, b in zip(got, golden[0], strict=True):
        assert a["status"] == b["status"]
        assert abs(a["accel"] - b["accel"]) < 1e-6 and abs(a["steer"] - b["steer"]) < 1e-6
    south_west = Controller(ControllerConfig(reference=lane._replace(psi=(-4.5,) * 80)))
    assert south_west.on_reference_branch(-4.5 + 2 * np.pi, 1.0) == pytest.approx(-4.5, abs=1e-12)


def test_reference_window_is_sliced_per_replan_and_clamped():
    """``reference_at(t)``: entries ``round((t - t0) / mpc.dt) ..`` + H, hand-indexed; before
    t0 the first H, past the end the last H (the batch path's clamped slice)."""
    n, H = 30, DEFAULT_CONFIG.mpc.horizon
    ref = TimedReference(*(tuple(float(100 * f + j) for j in range(n)) for f in range(4)), t0=2.0)
    ctl = Controller(ControllerConfig(reference=ref))
    for t, j in [(2.0, 0), (2.1, 1), (2.3000000000000003, 3), (1.0, 0), (3.56, 16), (9.0, 20)]:
        got = ctl.reference_at(t)
        for f in range(4):
            np.testing.assert_array_equal(got[f], 100 * f + np.arange(j, j + H, dtype=float))
    lane = Controller()
    assert lane.reference_at(5.0) is lane.reference  # default: the straight lane, always


def test_reference_and_object_clearance_round_trip_and_bad_values_name_the_key():
    ref = _lane_as_timed_reference(DEFAULT_CONFIG, 12)
    cfg = ControllerConfig(reference=ref, object_clearance={0: 2.8, 7: 3.1})
    d = config_to_dict(cfg)
    assert d["object_clearance"] == {"0": 2.8, "7": 3.1} and d["reference"]["t0"] == 0.0
    assert config_from_dict(d) == cfg
    assert config_from_dict(config_to_dict(DEFAULT_CONFIG)) == DEFAULT_CONFIG
    bad = [
        ({"object_clearance": {"a": 2.0}}, r"controller\.object_clearance\.a: an object id"),
        ({"object_clearance": {"1": -2.0}}, r"controller\.object_clearance\.1: the margin"),
        ({"object_clearance": 2.0}, r"controller\.object_clearance: expected a table"),
        ({"reference": {**d["reference"], "x": [0.0]}}, r"controller\.reference: x, y, psi"),
        ({"reference": {**d["reference"], "psi": "up"}}, r"controller\.reference\.psi"),
        ({"reference": {**d["reference"], "z": [0.0]}}, r"controller\.reference\.z: unknown"),
    ]
    for table, match in bad:
        with pytest.raises(ValueError, match=match):
            config_from_dict(table)


def _steady(ctl: Controller, world: World, n: int = 5) -> None:
    for _ in range(n):
        cmd = ctl.step(_inputs(world))
        assert cmd.status in ("ok", "infeasible")
        world.t += 0.05


@pytest.mark.parametrize(
    "bad_time, fault",
    [(0.5, "backwards"), (float("nan"), "non_finite"), (float("inf"), "non_finite")],
)
def test_clock_fault_holds_the_stop_until_time_is_sane_and_fresh_messages_arrive(bad_time, fault):
    """The bug of the issue: a clock that went back made 5 s of stale data count as fresh."""
    w = World()
    w.t = 1.0
    ctl = Controller()
    _steady(ctl, w)  # t = 1.0 .. 1.2
    # the step's time goes back (or is NaN/inf), with messages stamped in the old time base
    old = _inputs(w)
    cmd = ctl.step(old._replace(time=bad_time))
    assert cmd.status == f"stop:clock:{fault}" and cmd.brake and cmd.accel == -3.0
    assert ctl.state.gnss is None and ctl.state.detections == {} and ctl.state.track is None
    # no input: the stop holds (nothing from before the fault is fresh)
    t_next = (bad_time if np.isfinite(bad_time) else 1.25) + 0.05
    cmd = ctl.step(StepInputs(t_next))
    assert cmd.brake and cmd.status.startswith("stop:")
    # stale messages (stamped before the fault) do not count either
    w.t = 1.1 if not np.isfinite(bad_time) else bad_time - 0.01
    cmd = ctl.step(_inputs(w)._replace(time=t_next + 0.05))
    assert cmd.brake, cmd.status
    # fresh messages in the sane time base: back to normal
    w.t = t_next + 0.1
    cmd = ctl.step(_inputs(w))
    assert cmd.status in ("ok", "infeasible") and not cmd.brake
    assert ctl.clock_faults == 1


def test_future_stamped_message_is_a_clock_fault_and_new_fixes_are_taken_after():
    w = World()
    ctl = Controller()
    _steady(ctl, w, 3)
    ahead = _inputs(w)
    future_fix = GnssFix(w.t + 5.0, ahead.gnss.position, 0.5)  # 5 s in the future
    cmd = ctl.step(ahead._replace(gnss=future_fix))
    assert cmd.status == "stop:clock:future_stamp" and cmd.brake
    assert ctl.state.rejected["GnssFix.future_stamp"] == 1
    assert ctl.state.rejected["Detection.clock_fault"] == 3  # the step's others dropped too
    # the next step's new fix is taken (it was ignored after a future one before)
    w.t += 0.05
    cmd = ctl.step(_inputs(w))
    assert cmd.status in ("ok", "infeasible") and ctl.state.gnss.stamp == w.t
    # 5 s of no input afterwards: stops, never "ok" on the old data
    for i in range(1, 100):
        cmd = ctl.step(StepInputs(w.t + 0.05 * i))
        if i * 0.05 > 0.3:
            assert cmd.brake


def test_freshness_has_a_lower_bound():
    ctl = Controller()
    assert ctl._fresh(1.0, 1.0, 0.25) and ctl._fresh(0.75, 1.0, 0.25)
    assert ctl._fresh(1.04, 1.0, 0.25)  # within future_tolerance (0.05 s): now
    assert not ctl._fresh(1.06, 1.0, 0.25) and not ctl._fresh(0.7, 1.0, 0.25)


def test_config_steer_rate_is_checked():
    for bad in (0.0, -1.0, float("inf"), float("nan"), "fast", True):
        with pytest.raises(ValueError, match=r"controller\.steer_rate"):
            config_from_dict({"steer_rate": bad})
    assert config_from_dict({"steer_rate": 1}).steer_rate == 1.0
    assert config_from_dict({}).steer_rate is None
    with pytest.raises(ValueError, match=r"controller\.max_age: must be finite"):
        config_from_dict({"max_age": float("inf")})


def test_steer_rate_box_around_the_measured_angle_and_measured_u_prev():
    """With a steering rate limit the filter's box is the reachable interval around the
    *measured* angle (not the last command) and the MPC's previous input is the measured one."""
    rate, p = 0.4, 0.05
    ctl = Controller(ControllerConfig(steer_rate=rate, control_period=p))
    lo, hi = ctl.steer_box(0.1)
    assert (lo[0], hi[0]) == (-6.0, 3.0)
    assert (lo[1], hi[1]) == pytest.approx((0.1 - rate * p, 0.1 + rate * p))
    lo, hi = ctl.steer_box(0.6)  # measured beyond the box (a sensor offset): clipped first
    assert (lo[1], hi[1]) == pytest.approx((0.5 - rate * p, 0.5))
    world = World(seed=2, ttc=2.0)  # a close crossing: the filter steers hard
    steer_meas, worst = 0.0, 0.0
    mpc_u_prev = []
    real_nominal = ctl.nominal
    ctl.nominal = lambda s, *a: (mpc_u_prev.append(s.u_prev), real_nominal(s, *a))[1]
    for _ in range(60):
        cmd = ctl.step(
            StepInputs(world.t, world.detections(), world.gnss(), world.feedback(steer_meas))
        )
        rec = ctl.last
        if rec.status in ("ok", "infeasible"):
            assert rec.steer_box == pytest.approx(
                (max(-0.5, steer_meas - rate * p), min(0.5, steer_meas + rate * p))
            )
            assert mpc_u_prev[-1][1] == steer_meas
        worst = max(worst, abs(cmd.steer - steer_meas))
        world.advance((cmd.accel, cmd.steer))
        steer_meas = cmd.steer  # an actuator that follows within its rate
    assert worst <= rate * p + 1e-9
    assert worst == pytest.approx(rate * p, abs=1e-6)  # the limit was reached: it binds here
