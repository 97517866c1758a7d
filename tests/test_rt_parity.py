"""Parity of the vehicle path (``wbjax.rt``) with the JAX batch path on recorded inputs (float64).

The JAX rollout (``rollout.simulate``, ``record=True``, x64) of scenario 2 gives, at each step k
of a run, the true AV state, all of the step's noise (``rollout.step_noise``) and what the JAX
controller computed: the fused mean, the tracker's obstacle velocity, ``u_nom`` and ``u_safe``.
The vehicle path's ``Controller`` is fed, step by step, the same inputs as messages: the three
detections ``truth + bias + std z`` with the sensors' nominal covariances, the GNSS fix with
sigma_gps, odometry with the true heading and speed; the same CVaR sample normals
(``Controller(normals=...)``); and the JAX ``u_nom`` (the MPCs differ: the JAX one plans from the
true state with 2 iLQR iterations, the vehicle's from the GNSS fix, so its ``nominal`` is
replaced by the recorded plan input). Then every input of the fusion, the tracker, the barrier
rows and the filter is the same, and at every step of every run:

* fused mean (the W2 barycenter; ``CBF``: the plain mean): ``|rt - jax| <= 1e-9``;
* tracker velocity: ``<= 1e-9``;
* ``u_safe``: ``<= 1e-4`` (both solve the CVaR-CBF QP to its tolerance), feasibility equal.

Under the realistic sensor processes (``wbjax.rt.sensors.REALISTIC``: Gauss-Markov GPS, rates,
latencies, the car's frame) the simulator's numpy twin makes the same readings, sent as
detections stamped with their generation time when they arrive, and the same holds for
``WB-CVaR-CBF`` (which fuses each reading as if current) and ``WB-CVaR-CBF-lc`` (which moves each
to now by its age): the vehicle path's latency compensation equals the batch path's.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

pytest.importorskip("jax")

from wbjax.rt.controller import Controller  # noqa: E402
from wbjax.rt.sensors import REALISTIC  # noqa: E402
from wbjax.sil import World, controller_config, jax_reference  # noqa: E402

RUNS = 3


@functools.cache
def _ref(method: str, sensing=None):
    return jax_reference(2, RUNS, seed=0, method=method, sensing=sensing)


class _FedNominal(Controller):
    """The controller with the JAX run's u_nom in place of its own MPC."""

    def __init__(self, config, u_nom, **kw) -> None:
        super().__init__(config, **kw)
        self.u_nom = u_nom

    def nominal(self, s, t, gps, heading):
        k = s.k
        return self.u_nom[k].copy(), self.u_nom[k : k + 1], t, 0


def _replay(ref, r: int):
    world = World(ref, r)
    traj = ref.traj
    config = controller_config(ref, receipt_stamps=False)  # the detections carry their stamps
    ctl = _FedNominal(config, traj["u_nom"][r], normals=world.normals)
    out = {"fused": [], "velocity": [], "u_safe": [], "feasible": []}
    steer = 0.0
    for k in range(ref.scenario.n_steps):
        inputs = world.inputs(k, traj["state"][r, k], steer)
        if "readings" in traj:  # the rollout records its readings: ours are the same numbers
            np.testing.assert_allclose(inputs.gnss.position, traj["gps"][r, k], atol=1e-12)
            np.testing.assert_allclose(world.last.obstacle, traj["readings"][r, k], atol=1e-12)
            np.testing.assert_array_equal(world.last.delivered, traj["present"][r, k])
        ctl.step(inputs)
        rec = ctl.last
        # before the first reading arrives (latency) the vehicle stops, the batch path waits
        waiting = rec.status == "stop:no_obstacle_sensor" and not traj["filtered"][r, k]
        assert rec.status in ("ok", "infeasible") or waiting, rec.status
        nan = np.full(2, np.nan)  # a stop step (nothing fused yet)
        out["fused"].append(nan if rec.fused_mean is None else rec.fused_mean)
        out["velocity"].append(nan if rec.obstacle_velocity is None else rec.obstacle_velocity)
        out["u_safe"].append(rec.u_safe)
        out["feasible"].append(rec.feasible)
        steer = float(traj["u_safe"][r, k, 1])
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("method", ["WB-CVaR-CBF", "WB-CBF", "CBF"])
def test_fused_estimate_and_u_safe_match_the_jax_path(method):
    ref = _ref(method)
    traj = ref.traj
    assert traj["filtered"].all()  # detect_range = inf: the filter acts from step 0
    for r in range(RUNS):
        got = _replay(ref, r)
        err_fused = np.abs(got["fused"] - traj["fused"][r]).max()
        err_vel = np.abs(got["velocity"] - traj["velocity"][r]).max()
        err_u = np.abs(got["u_safe"] - traj["u_safe"][r]).max()
        assert err_fused <= 1e-9, (method, r, err_fused)
        assert err_vel <= 1e-9, (method, r, err_vel)
        assert err_u <= 1e-4, (method, r, err_u)
        np.testing.assert_array_equal(got["feasible"], traj["feasible"][r])
        # the filter did something in these runs (the comparison is not of u_nom with itself)
        assert np.abs(traj["u_safe"][r] - traj["u_nom"][r]).max() > 0.1


@pytest.mark.parametrize("method", ["WB-CVaR-CBF", "WB-CVaR-CBF-lc"])
def test_realistic_sensing_and_latency_compensation_match_the_jax_path(method):
    """From the first step the batch path filters (before the first reading arrives the vehicle
    path makes a cautious stop, the batch path passes u_nom): fused mean, velocity and u_safe as
    in the default case, with the readings' ages from their stamps."""
    ref = _ref(method, REALISTIC)
    traj = ref.traj
    for r in range(RUNS):
        got = _replay(ref, r)
        k0 = int(np.argmax(traj["filtered"][r]))
        assert 1 <= k0 <= 3 and traj["filtered"][r, k0:].all()
        err_fused = np.abs(got["fused"][k0:] - traj["fused"][r, k0:]).max()
        err_vel = np.abs(got["velocity"][k0:] - traj["velocity"][r, k0:]).max()
        err_u = np.abs(got["u_safe"][k0:] - traj["u_safe"][r, k0:]).max()
        assert err_fused <= 1e-9, (method, r, err_fused)
        assert err_vel <= 1e-9, (method, r, err_vel)
        assert err_u <= 1e-4, (method, r, err_u)
        np.testing.assert_array_equal(got["feasible"][k0:], traj["feasible"][r, k0:])
        assert np.abs(traj["u_safe"][r] - traj["u_nom"][r]).max() > 0.1
        # the readings were old: the compensation had something to do
        assert traj["age"][r, k0:].max() >= 0.3


def test_latency_compensation_moves_each_reading_by_its_age():
    """The two methods see the same readings (the same draws; the absolute readings do not
    depend on the AV's path) and fuse them with the same barycenter weights, so their fused
    means differ by exactly ``sum_s w_s age_s v``, v the compensating run's tracked velocity of
    the step before (its prior): 0.5-1 m here, the VRU's 4.5 m/s times the readings' ages."""
    a, b = _ref("WB-CVaR-CBF", REALISTIC).traj, _ref("WB-CVaR-CBF-lc", REALISTIC).traj
    np.testing.assert_array_equal(a["readings"], b["readings"])
    np.testing.assert_array_equal(a["age"], b["age"])
    w = np.array([0.4, 0.4, 0.2])
    for r in range(RUNS):
        ks = np.flatnonzero(b["present"][r].all(axis=1))[1:]  # every sensor in, a prior
        shift = (w * b["age"][r, ks]).sum(axis=1)[:, None] * b["velocity"][r, ks - 1]
        np.testing.assert_allclose(b["fused"][r, ks] - a["fused"][r, ks], shift, atol=1e-9)
        assert np.median(np.linalg.norm(shift, axis=1)) > 0.5


def test_own_samples_and_mpc_differ_but_stay_close():
    """Without the fed u_nom and normals the vehicle path is its own computation: the fused
    estimate is still the JAX one (same readings), the commands differ (documents the gap)."""
    ref = _ref("WB-CVaR-CBF")
    traj, world = ref.traj, World(ref, 0)
    ctl = Controller(controller_config(ref))
    fused, du = [], []
    for k in range(ref.scenario.n_steps):
        ctl.step(world.inputs(k, traj["state"][0, k], 0.0))
        fused.append(ctl.last.fused_mean)
        du.append(np.abs(ctl.last.u_safe - traj["u_safe"][0, k]).max())
    assert np.abs(np.asarray(fused) - traj["fused"][0]).max() <= 1e-9
    assert max(du) > 1e-4  # not the same computation ...
    assert np.median(du) < 0.5  # ... but the same controller
