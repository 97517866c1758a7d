"""Criticality measures (TTC, PET, minimum distance): hand computations, a dense-sampling
reference for PET, and the JAX twin against the numpy one."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbjax import criticality as jcrit
from wbjax.rt import criticality as crit

# ----------------------------------------------------------------------------- TTC by hand


@pytest.mark.parametrize(
    "r,w,R,expected",
    [
        # head-on: 50 m apart closing at 15 m/s, contact at 2.8 m: (50 - 2.8) / 15
        ((50.0, 0.0), (-15.0, 0.0), 2.8, (50 - 2.8) / 15),
        # lateral offset 3 m < R = 5: (20 - 10 tau)^2 + 9 = 25 -> tau = 1.6
        ((20.0, 3.0), (-10.0, 0.0), 5.0, 1.6),
        # crossing at right angles: r = (30, -40), w = (-6, 8) (straight at the ego), |r| = 50,
        # |w| = 10: (50 - 10 tau) = 2 -> tau = 4.8
        ((30.0, -40.0), (-6.0, 8.0), 2.0, 4.8),
        # moving apart
        ((10.0, 0.0), (1.0, 0.0), 2.8, math.inf),
        # passes 6 m to the side, R = 5: never
        ((20.0, 6.0), (-10.0, 0.0), 5.0, math.inf),
        # standing still relative to each other, apart
        ((10.0, 0.0), (0.0, 0.0), 2.8, math.inf),
        # already touching
        ((2.0, 0.0), (5.0, 0.0), 2.8, 0.0),
    ],
)
def test_ttc_hand_cases(r, w, R, expected):
    got = crit.ttc(r, w, R)
    got_j = float(jcrit.ttc(jnp.asarray(r), jnp.asarray(w), R))
    if math.isinf(expected):
        assert np.isinf(got) and math.isinf(got_j)
    else:
        assert got == pytest.approx(expected, abs=1e-12)
        assert got_j == pytest.approx(expected, abs=1e-12)


def test_ttc_min_over_a_sampled_run():
    # closing at 15 m/s from 50 m, sampled every 0.5 s for 2 s: distances 50 ... 20, the
    # minimum TTC is at the last sample, (20 - 2.8) / 15
    t = np.arange(5) * 0.5
    pe = np.stack([10.0 * t, 0 * t], 1)
    po = np.stack([50.0 - 5.0 * t, 0 * t], 1)
    ve = crit.velocities(pe, 0.5)
    vo = crit.velocities(po, 0.5)
    np.testing.assert_allclose(ve, np.tile([10.0, 0.0], (5, 1)))
    assert crit.ttc_min(pe, ve, po, vo, 2.8) == pytest.approx((20 - 2.8) / 15, abs=1e-12)
    # K = 2: the second obstacle stands 5 m to the side of the ego's line and is never reached
    po2 = np.stack([po, np.stack([60 + 0 * t, 5.0 + 0 * t], 1)], 1)
    vo2 = np.stack([vo, np.zeros_like(vo)], 1)
    got = crit.ttc_min(pe, ve, po2, vo2, np.array([2.8, 2.8]))
    assert got[0] == pytest.approx((20 - 2.8) / 15) and np.isinf(got[1])
    got_j = jcrit.ttc_min(jnp.asarray(pe), jnp.asarray(ve), jnp.asarray(po2), jnp.asarray(vo2), 2.8)
    np.testing.assert_allclose(np.asarray(got_j), got)


def test_min_distance_by_hand():
    pe = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    po = np.array([[[3.0, 4.0], [0.0, 9.0]], [[1.0, 2.0], [1.0, 7.0]], [[5.0, 4.0], [2.0, 1.0]]])
    d, k = crit.min_distance(pe, po)
    np.testing.assert_allclose(d, [2.0, 1.0])
    np.testing.assert_array_equal(k, [1, 2])
    dj, kj = jcrit.min_distance(jnp.asarray(pe), jnp.asarray(po))
    np.testing.assert_allclose(np.asarray(dj), d)
    np.testing.assert_array_equal(np.asarray(kj), k)


def test_ttc_jax_has_finite_gradients_and_vmaps():
    f = lambda r: jcrit.ttc(r, jnp.array([-10.0, 0.0]), 5.0)  # noqa: E731
    g = jax.grad(f)(jnp.array([20.0, 3.0]))
    # tau = (x - 4) / 10 for y = 3: d tau / dx = 1/10 - dy terms: check by finite differences
    h = 1e-6
    fd = [
        (float(f(jnp.array([20.0 + h, 3.0]))) - float(f(jnp.array([20.0 - h, 3.0])))) / (2 * h),
        (float(f(jnp.array([20.0, 3.0 + h]))) - float(f(jnp.array([20.0, 3.0 - h])))) / (2 * h),
    ]
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6)
    # no NaN from the guarded branches (never meets: inf value, zero gradient)
    g_never = jax.grad(lambda r: jnp.minimum(f(r), 100.0))(jnp.array([20.0, 9.0]))
    assert np.all(np.isfinite(np.asarray(g_never)))
    rng = np.random.default_rng(1)
    r, w = rng.normal(size=(64, 2)) * 20, rng.normal(size=(64, 2)) * 8
    got = jax.jit(jax.vmap(lambda a, b: jcrit.ttc(a, b, 2.8)))(jnp.asarray(r), jnp.asarray(w))
    np.testing.assert_allclose(np.asarray(got), crit.ttc(r, w, 2.8), rtol=1e-12)


# ----------------------------------------------------------------------------- PET by hand


def _crossing(dt=0.1, T=51):
    """Ego east at 10 m/s through (0, 0) at t = 2.03 s; pedestrian north at 2 m/s, at (0, 0) at
    t = 3.03 s (both start off the sample grid's crossing instants)."""
    t = np.arange(T) * dt
    pe = np.stack([-20.3 + 10.0 * t, 0 * t], 1)
    po = np.stack([0 * t, -6.06 + 2.0 * t], 1)
    return t, pe, po


def test_pet_point_users():
    t, pe, po = _crossing()
    e = crit.pet(t, pe, po)
    assert e.t_ego == pytest.approx(2.03, abs=1e-12)
    assert e.t_obstacle == pytest.approx(3.03, abs=1e-12)
    assert e.pet == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(e.point, [0.0, 0.0], atol=1e-12)


def test_pet_discs():
    # ego disc 1 m covers (0, 0) for 0.1 s each side of 2.03 s: out at 2.13; pedestrian disc
    # 0.5 m from 0.25 s before 3.03 s: in at 2.78. PET = 2.78 - 2.13 = 0.65 s
    t, pe, po = _crossing()
    e = crit.pet(t, pe, po, ego_radius=1.0, obs_radius=0.5)
    assert e.pet == pytest.approx(0.65, abs=1e-12)
    # the pedestrian first (it leaves at 1.0 s, the ego reaches (0, 0) at 2.03 s)
    po_early = po + np.array([0.0, 4.06])  # at (0, 0) at t = 1.0 s
    e2 = crit.pet(t, pe, po_early, ego_radius=1.0, obs_radius=0.5)
    assert e2.t_obstacle == pytest.approx(1.0, abs=1e-12)
    assert e2.pet == pytest.approx((2.03 - 0.1) - (1.0 + 0.25), abs=1e-12)
    # overlapping occupancy: both at (0, 0) at once -> 0
    po_same = po + np.array([0.0, 2.0])  # at (0, 0) at t = 2.03
    assert crit.pet(t, pe, po_same, 1.0, 0.5).pet == 0.0


def test_pet_no_crossing_is_nan():
    t, pe, _ = _crossing()
    parallel = pe + np.array([0.0, 3.0])
    e = crit.pet(t, pe, parallel)
    assert math.isnan(e.pet) and math.isnan(e.t_ego)
    # the pedestrian stops 1 m short of the ego's line
    po = np.stack([0 * t, np.minimum(-6.0 + 2.0 * t, -1.0)], 1)
    assert math.isnan(crit.pet(t, pe, po).pet)
    with pytest.raises(ValueError, match="increasing"):
        crit.pet(t[::-1], pe, pe)


def _dense_pet(t, pe, po, re, ro, n=200_001):
    """Reference: sample both piecewise-linear tracks on a fine grid, find the conflict point as
    the closest pair of path points, and read the occupancy intervals off the grid."""
    tt = np.linspace(t[0], t[-1], n)
    de = np.stack([np.interp(tt, t, pe[:, 0]), np.interp(tt, t, pe[:, 1])], 1)
    do = np.stack([np.interp(tt, t, po[:, 0]), np.interp(tt, t, po[:, 1])], 1)
    e = crit.first_crossing(t, pe, po)
    c = e[2]
    ins = []
    for d, r, tp in ((de, re, e[0]), (do, ro, e[1])):
        inside = np.linalg.norm(d - c, axis=1) <= r
        k = int(np.argmin(np.abs(tt - tp)))
        lo, hi = k, k
        while lo > 0 and inside[lo - 1]:
            lo -= 1
        while hi < n - 1 and inside[hi + 1]:
            hi += 1
        ins.append((tt[lo], tt[hi]))
    (ei, eo), (oi, oo) = ins
    return max(oi - eo, ei - oo, 0.0)


def test_pet_against_dense_sampling_on_curved_tracks():
    # a turning ego and a weaving cyclist: occupancy intervals span several samples
    t = np.arange(41) * 0.25
    ang = 0.15 * t
    pe = np.stack([8 * np.sin(ang) / 0.15, 8 * (1 - np.cos(ang)) / 0.15 - 20], 1)
    po = np.stack([30 + 0.8 * np.sin(1.3 * t), -40 + 5.0 * t], 1)
    for re, ro in ((0.0, 0.0), (1.8, 1.0), (3.0, 0.3)):
        got = crit.pet(t, pe, po, re, ro)
        assert not math.isnan(got.pet)
        ref = _dense_pet(t, pe, po, re, ro)
        dt_grid = (t[-1] - t[0]) / 200_000
        assert got.pet == pytest.approx(ref, abs=3 * dt_grid)


def test_pet_jax_matches_numpy_on_a_seeded_corpus():
    rng = np.random.default_rng(7)
    t = np.arange(30) * 0.2
    cases = []
    for _ in range(60):
        pe = np.cumsum(rng.normal([1.5, 0.0], 0.6, size=(30, 2)), 0)
        po = (
            pe[15]
            + np.cumsum(rng.normal([0.0, 1.2], 0.8, size=(30, 2)), 0)
            - 12 * np.array([rng.normal(0, 0.3), 1.0]) * 1.2
        )
        cases.append((pe, po, rng.uniform(0, 2.0), rng.uniform(0, 1.0)))
    f = jax.jit(jax.vmap(jcrit.pet, in_axes=(None, 0, 0, 0, 0)))
    out = f(
        jnp.asarray(t),
        jnp.asarray(np.stack([c[0] for c in cases])),
        jnp.asarray(np.stack([c[1] for c in cases])),
        jnp.asarray([c[2] for c in cases]),
        jnp.asarray([c[3] for c in cases]),
    )
    n_crossed = 0
    for k, (pe, po, re, ro) in enumerate(cases):
        ref = crit.pet(t, pe, po, re, ro)
        got = float(out.pet[k])
        if math.isnan(ref.pet):
            assert math.isnan(got) and not bool(out.crossed[k])
            continue
        n_crossed += 1
        assert got == pytest.approx(ref.pet, abs=1e-9)
        assert float(out.t_ego[k]) == pytest.approx(ref.t_ego, abs=1e-9)
        assert float(out.t_obstacle[k]) == pytest.approx(ref.t_obstacle, abs=1e-9)
    assert n_crossed >= 20  # the corpus exercises crossings, not only misses
