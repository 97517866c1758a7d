"""The one obstacle tracker: the JAX twin (``wbjax.tracker``, one period at a time) against the
numpy one (``wbjax.rt.tracker``, the vehicle controller's and the IPOPT reference's, predicting
over the time since its last update), and the latency compensation of both; float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wbjax import tracker as jt
from wbjax.rt import tracker as nt

DT = 0.05
ACCEL, V0 = 1.0, 5.0


def _sequence(seed: int, n: int = 40):
    """Measurements of a constant-velocity target, unseen before the first and now and then."""
    rng = np.random.default_rng(seed)
    v = np.array([0.3, -4.5])
    for k in range(n):
        z = np.array([20.0, 10.0]) + v * k * DT + rng.normal(scale=0.2, size=2)
        R = np.diag(rng.uniform(0.01, 0.5, 2))
        R[0, 1] = R[1, 0] = 0.3 * np.sqrt(R[0, 0] * R[1, 1])  # not diagonal: a general R
        seen = k > 2 and k % 7 != 3 and k not in (20, 21, 22)
        yield k, z, R, seen


def test_jax_twin_equals_the_numpy_tracker_with_gaps():
    """Per step: the JAX twin's posterior (predict one period, update if seen) equals the numpy
    track updated at the seen steps only and predicted to now (``track_predict``) to 1e-12."""
    step = jax.jit(lambda tr, z, R, seen: jt.step(tr, z, R, seen, DT, ACCEL, V0))
    tr = jt.init(jnp.float64)
    track = None
    seen_once = False
    for k, z, R, seen in _sequence(0):
        t = k * DT
        tr = step(tr, jnp.asarray(z), jnp.asarray(R), seen)
        if seen:
            track = nt.track_update(track, z, R, t, ACCEL, V0)
        seen_once |= seen
        assert bool(tr.ready) == seen_once
        if track is None:
            continue
        now = nt.track_predict(track, t, ACCEL)
        np.testing.assert_allclose(np.asarray(tr.p), now.x[:2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(tr.v), now.x[2:], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(tr.Ppp), now.P[:2, :2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(tr.Ppv), now.P[:2, 2:], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(tr.Pvv), now.P[2:, 2:], rtol=0, atol=1e-12)
    assert track is not None and np.allclose(track.x[2:], [0.3, -4.5], atol=1.0)


def test_prior_and_compensation_twins_agree():
    """The prior used by the latency compensation (the track predicted to now; none yet:
    ``v = 0, P_vv = v0^2 I``) and the compensated readings, JAX against numpy."""
    rng = np.random.default_rng(3)
    z = rng.normal(size=(3, 2)) * 5
    R = np.stack([np.diag(rng.uniform(0.01, 1.0, 2)) for _ in range(3)])
    age = np.array([0.1, 0.0, 0.45])
    # before the first measurement
    pred = jt.predict(jt.init(jnp.float64), DT, ACCEL)
    v_j, P_j = jt.prior(pred, V0)
    v_n, P_n = nt.track_prior(None, 0.0, ACCEL, V0)
    np.testing.assert_array_equal(np.asarray(v_j), v_n)
    np.testing.assert_array_equal(np.asarray(P_j), P_n)
    # after some measurements, one step after the last update
    tr, track = jt.init(jnp.float64), None
    for k, zk, Rk, seen in _sequence(1, 12):
        tr = jt.step(tr, jnp.asarray(zk), jnp.asarray(Rk), seen, DT, ACCEL, V0)
        if seen:
            track = nt.track_update(track, zk, Rk, k * DT, ACCEL, V0)
    t_now = 12 * DT
    v_j, P_j = jt.prior(jt.predict(tr, DT, ACCEL), V0)
    v_n, P_n = nt.track_prior(track, t_now, ACCEL, V0)
    np.testing.assert_allclose(np.asarray(v_j), v_n, atol=1e-12)
    np.testing.assert_allclose(np.asarray(P_j), P_n, atol=1e-12)
    zj, Rj = jt.compensate(jnp.asarray(z), jnp.asarray(R), jnp.asarray(age), v_j, P_j, ACCEL)
    zn, Rn = nt.compensate(z, R, age, v_n, P_n, ACCEL)
    np.testing.assert_allclose(np.asarray(zj), zn, atol=1e-12)
    np.testing.assert_allclose(np.asarray(Rj), Rn, atol=1e-12)
    # the closed form, written out: z + a v and R + a^2 P_vv + q a^3 / 3 I; age 0 changes nothing
    np.testing.assert_allclose(zn, z + age[:, None] * v_n)
    want = R + age[:, None, None] ** 2 * P_n + (ACCEL**2 * age**3 / 3)[:, None, None] * np.eye(2)
    np.testing.assert_allclose(Rn, want)
    np.testing.assert_array_equal(zn[1], z[1])
    np.testing.assert_array_equal(Rn[1], R[1])


def test_compensated_reading_of_a_constant_velocity_target_is_current():
    """A target at constant velocity, tracked exactly: a reading ``age`` old moved by the
    compensation lands on the target's current position."""
    v = np.array([0.0, -4.5])
    track = nt.Track(np.array([3.0, 7.0, *v]), np.diag([0.01, 0.01, 0.0, 0.0]), 1.0)
    t, age = 1.2, 0.3
    truth_then = track.x[:2] + v * (t - age - track.t)
    v_n, P_n = nt.track_prior(track, t, 0.0, V0)
    z_now, _ = nt.compensate(truth_then[None], np.eye(2)[None], np.array([age]), v_n, P_n, 0.0)
    np.testing.assert_allclose(z_now[0], track.x[:2] + v * (t - track.t), atol=1e-12)
