"""Tests of wbjax.fusion (JAX) and its numpy twin wbjax.rt.fusion.

References: POT's Bures-Wasserstein barycenter, the closed form for commuting covariances, the
fixed-point equation evaluated with scipy's ``sqrtm``, central finite differences, textbook
properties of the baselines. Tolerances are float64 unless stated:

* 1e-9 relative against POT: POT's fixed point (run here to a step of 1e-13) is the looser of
  the two; our Newton solve reaches ~1e-15 (the residual test checks it to 1e-12).
* 1e-6 relative for gradients against central differences with step 1e-6 (truncation ~1e-12
  times the third derivative, rounding ~1e-10; the margin covers ill-conditioned inputs).
* 1e-10 between the JAX and numpy paths (the same algorithm, different rounding).

Compilation dominates the run time on a small CPU, so the tests share a few jitted functions
and two problem shapes, (S, d) = (3, 2) (the paper's) and (4, 3), and always pass a mask.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import ot
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from wbjax import fusion as F
from wbjax.rt import fusion as R

NAMES = sorted(F.FUSIONS)
SHAPES = [(3, 2), (4, 3)]  # (sensors S, dimension d)

# Jitted once at module level so that tests (and hypothesis examples) reuse the compilation.
_FUSE = {name: jax.jit(functools.partial(F.fuse, name)) for name in NAMES}
_BARY = jax.jit(F.barycenter, static_argnames=("method", "iters"))


def fuse(name, means, covs, w, mask=None):
    """``F.fuse(name, ...)`` jitted; an all-True mask stands in for None (one compilation)."""
    return _FUSE[name](means, covs, w, np.ones(len(w), bool) if mask is None else mask)


def bary(means, covs, w, **kw):
    return _BARY(means, covs, w, np.ones(len(w), bool), **kw)


def rand_spd(rng, d, cond=10.0, scale=1.0):
    """A randomly rotated SPD matrix with eigenvalues log-uniform in [scale, scale * cond]."""
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    lam = scale * np.exp(rng.uniform(0.0, np.log(cond), d))
    lam[0], lam[-1] = scale, scale * cond
    return (q * lam) @ q.T


def problem(seed, n, d, cond=10.0):
    """Seeded random fusion inputs: means (n, d), covs (n, d, d), weights (n,) on the simplex."""
    rng = np.random.default_rng(seed)
    covs = np.stack([rand_spd(rng, d, cond, np.exp(rng.uniform(-2, 1))) for _ in range(n)])
    return rng.normal(size=(n, d)), covs, rng.dirichlet(np.ones(n) * 2.0)


def rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def bw_residual(cov, covs, w):
    """``|S - sum_s w_s (S^1/2 C_s S^1/2)^1/2| / |S|`` with scipy's sqrtm (independent)."""
    r = np.real(scipy.linalg.sqrtm(cov))
    h = sum(wi * np.real(scipy.linalg.sqrtm(r @ c @ r)) for wi, c in zip(w, covs, strict=True))
    return rel(h, cov)


# ----------------------------------------------------------------------------- barycenter values


def _pot(means, covs, w):
    return ot.gaussian.bures_wasserstein_barycenter(
        means, covs, w, method="fixed_point", num_iter=100_000, eps=1e-13
    )


def _pad(means, covs, w, n):
    """Pad to n sensors with masked NaN ones (mask semantics: the same problem)."""
    k, d = means.shape
    nan = np.full((n - k, d), np.nan)
    mask = np.arange(n) < k
    return (
        np.concatenate([means, nan]),
        np.concatenate([covs, np.full((n - k, d, d), np.nan)]),
        np.concatenate([w, nan[:, 0]]),
        mask,
    )


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("n", [3, 4, 5])
def test_barycenter_matches_pot(d, n):
    for seed in range(3):
        means, covs, w = problem(100 * d + 10 * n + seed, n, d)
        mb, cb = _pot(means, covs, w)
        if (n, d) in SHAPES:
            mean, cov = fuse("wb", means, covs, w)[:2]
        else:  # padded to 5 sensors: one compilation per d for the other sensor counts
            mean, cov = fuse("wb", *_pad(means, covs, w, 5))[:2]
        assert rel(mean, mb) < 1e-12
        assert rel(cov, cb) < 1e-9
        np.testing.assert_allclose(R.barycenter(means, covs, w).cov, cb, rtol=1e-9)


@pytest.mark.parametrize(("n", "d"), SHAPES)
def test_fixed_point_method_matches_pot(n, d):
    means, covs, w = problem(d, n, d)
    _, cov = bary(means, covs, w, method="fixed_point")
    assert rel(cov, _pot(means, covs, w)[1]) < 1e-9


@pytest.mark.parametrize(("n", "d"), SHAPES)
@pytest.mark.parametrize("method", ["newton", "fixed_point"])
def test_barycenter_commuting_closed_form(n, d, method):
    rng = np.random.default_rng(d)
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    lam = np.exp(rng.uniform(-3, 2, size=(n, d)))
    covs = np.einsum("ij,sj,kj->sik", q, lam, q)
    w = rng.dirichlet(np.ones(n))
    root = np.einsum("ij,j,kj->ik", q, w @ np.sqrt(lam), q)  # S^1/2 = sum_s w_s C_s^1/2
    _, cov = bary(rng.normal(size=(n, d)), covs, w, method=method)
    assert rel(cov, root @ root) < 1e-12


def test_barycenter_paper_sensors_are_exact():
    """The paper's isotropic lidar / camera / v2x: S^1/2 = (0.4*0.1 + 0.4*0.2 + 0.2*1.0) I."""
    covs = np.stack([s**2 * np.eye(2) for s in (0.1, 0.2, 1.0)])
    w = np.array([0.4, 0.4, 0.2])
    for cov in (
        bary(np.zeros((3, 2)), covs, w, iters=0).cov,
        fuse("wb", np.zeros((3, 2)), covs, w).cov,
    ):
        np.testing.assert_allclose(cov, 0.32**2 * np.eye(2), rtol=1e-14)


@pytest.mark.parametrize(("n", "d"), SHAPES)
@pytest.mark.parametrize("cond", [10.0, 1e3])
def test_barycenter_fixed_point_residual(n, d, cond):
    for seed in range(3):
        means, covs, w = problem(seed, n, d, cond)
        cov = fuse("wb", means, covs, w).cov
        assert bw_residual(np.asarray(cov), covs, w) < 1e-12


def test_dtype_follows_inputs():
    means, covs, w = problem(0, 3, 2)
    args32 = [np.asarray(x, np.float32) for x in (means, covs, w)]
    for name in NAMES:
        g32, g64 = fuse(name, *args32), fuse(name, means, covs, w)
        assert g32.mean.dtype == g32.cov.dtype == jnp.float32
        assert g64.cov.dtype == jnp.float64
        np.testing.assert_allclose(g32.cov, g64.cov, rtol=1e-4, atol=1e-6)
        r32 = R.FUSIONS[name](*args32)
        assert r32.mean.dtype == r32.cov.dtype == np.float32
        np.testing.assert_allclose(r32.cov, g64.cov, rtol=1e-4, atol=1e-6)


def test_sweep_over_weights_and_mask_compiles_once():
    f = jax.jit(lambda m, c, w, k: F.barycenter(m, c, w, k))  # a fresh cache
    means, covs, _ = problem(0, 3, 2)
    for k in range(4):
        w = np.random.default_rng(k).dirichlet(np.ones(3))
        f(means, covs, w, np.array([True, k % 2 == 0, True]))
    assert f._cache_size() == 1


def test_mask_none_means_all_sensors_and_unpacks():
    means, covs, w = problem(0, 3, 2)
    mean, cov = jax.jit(F.barycenter)(means, covs, w)  # the design contract: a 2-tuple
    m2, c2, valid = fuse("wb", means, covs, w)
    np.testing.assert_allclose(mean, m2, rtol=1e-14)
    np.testing.assert_allclose(cov, c2, rtol=1e-14)
    assert bool(valid)
    assert bool(jax.jit(F.fuse, static_argnums=0)(F.mean_fusion, means, covs, w).valid)
    assert R.fuse("wb", means, covs, w).valid is True
    assert set(F.FUSIONS) == set(R.FUSIONS) == {"wb", "mean", "product", "ci"}


def test_unknown_method_raises():
    with pytest.raises(ValueError, match="method must be one of"):
        F.barycenter(*problem(0, 3, 2), method="sinkhorn")
    with pytest.raises(ValueError, match="method must be one of"):
        R.barycenter(*problem(0, 3, 2), method="sinkhorn")


# ----------------------------------------------------------------------------- gradients


def _loss(means, covs, w, mask, g_mean, g_cov, name):
    mean, cov = F.FUSIONS[name](means, covs, w, mask)
    return mean @ g_mean + jnp.sum(cov * g_cov)


_GRAD = jax.jit(jax.grad(_loss, argnums=(0, 1, 2)), static_argnums=6)


def grad(means, covs, w, g_mean, g_cov, name="wb", mask=None):
    """Gradients of ``mean . g_mean + <cov, g_cov>`` w.r.t. (means, covs, weights), jitted."""
    mask = np.ones(len(w), bool) if mask is None else mask
    return _GRAD(means, covs, w, mask, g_mean, g_cov, name)


def _check_grads(means, covs, w, name="wb", rtol=1e-6, h=1e-6):
    rng = np.random.default_rng(7)
    d = means.shape[1]
    g_mean, g_cov = rng.normal(size=d), rng.normal(size=(d, d))
    gm, gc, gw = grad(means, covs, w, g_mean, g_cov, name)

    def loss(m, c, ww):  # the forward pass is the shared jitted one
        res = fuse(name, m, c, ww)
        return float(res.mean @ g_mean + np.sum(res.cov * g_cov))

    def fd(dm, dc, dw):
        up = loss(means + h * dm, covs + h * dc, w + h * dw)
        return (up - loss(means - h * dm, covs - h * dc, w - h * dw)) / (2 * h)

    zm, zc, zw = np.zeros_like(means), np.zeros_like(covs), np.zeros_like(w)
    scale = max(np.abs(gc).max(), np.abs(gw).max(), np.abs(gm).max())
    close = functools.partial(np.testing.assert_allclose, rtol=rtol, atol=rtol * scale)
    for s in range(means.shape[0]):
        e = zw.copy()
        e[s] = 1.0
        close(fd(zm, zc, e), gw[s])
        for i in range(d):
            e = zm.copy()
            e[s, i] = 1.0
            close(fd(e, zc, zw), gm[s, i])
            for j in range(i, d):
                e = zc.copy()
                e[s, i, j] = e[s, j, i] = 1.0  # symmetric perturbation
                close(fd(zm, e, zw), gc[s, i, j] + gc[s, j, i] if i != j else gc[s, i, i])


@pytest.mark.parametrize(("n", "d"), SHAPES)
def test_barycenter_gradients_match_finite_differences(n, d):
    _check_grads(*problem(3, n, d))


def test_barycenter_gradients_isotropic_inputs():
    """Isotropic sensors (the paper's): the closed-form 2x2 root is smooth there."""
    covs = np.stack([s**2 * np.eye(2) for s in (0.1, 0.2, 1.0)])
    _check_grads(np.random.default_rng(0).normal(size=(3, 2)), covs, np.array([0.4, 0.4, 0.2]))


@pytest.mark.parametrize("name", ["mean", "product", "ci"])
def test_baseline_gradients_match_finite_differences(name):
    _check_grads(*problem(4, 3, 2), name=name)


@pytest.mark.parametrize(("n", "d"), SHAPES)
@pytest.mark.parametrize("kind", ["isotropic", "near_singular", "identical"])
def test_gradients_finite_for_degenerate_covariances(n, d, kind):
    rng = np.random.default_rng(1)
    if kind == "isotropic":
        covs = np.stack([s * np.eye(d) for s in np.geomspace(0.01, 1.0, n)])
    elif kind == "near_singular":  # eigenvalues 1e-8 and 1
        covs = np.stack([rand_spd(rng, d, cond=1e8, scale=1e-8) for _ in range(n)])
    else:
        covs = np.stack([rand_spd(rng, d)] * n)
    means, w = rng.normal(size=(n, d)), rng.dirichlet(np.ones(n))
    g = rng.normal(size=d), rng.normal(size=(d, d))
    for name in NAMES:
        grads = grad(means, covs, w, *g, name)
        assert all(np.all(np.isfinite(x)) for x in grads), name
    if kind == "near_singular":  # converges slowly there: 2e-10 (d=2), 2e-7 (d=3) here
        assert bw_residual(np.asarray(fuse("wb", means, covs, w).cov), covs, w) < 1e-5


def test_forward_mode_jvp_matches_reverse():
    means, covs, w = problem(5, 3, 2)
    dc = np.random.default_rng(0).normal(size=covs.shape)
    dc = dc + np.swapaxes(dc, -1, -2)
    g_mean, g_cov = np.ones(2), np.eye(2)
    mask = np.ones(3, bool)
    loss = functools.partial(_loss, means, w=w, mask=mask, g_mean=g_mean, g_cov=g_cov, name="wb")
    _, tangent = jax.jit(lambda c, t: jax.jvp(loss, (c,), (t,)))(covs, dc)
    reverse = grad(means, covs, w, g_mean, g_cov)[1]
    np.testing.assert_allclose(tangent, np.sum(reverse * dc), rtol=1e-12)


# ----------------------------------------------------------------------------- properties

_FLOAT = functools.partial(st.floats, allow_nan=False, allow_subnormal=False, width=64)


@st.composite
def fusion_inputs(draw):
    n, d = draw(st.sampled_from(SHAPES))
    factor = draw(hnp.arrays(np.float64, (n, d, d), elements=_FLOAT(-2.0, 2.0)))
    covs = factor @ np.swapaxes(factor, -1, -2) + 0.05 * np.eye(d)
    means = draw(hnp.arrays(np.float64, (n, d), elements=_FLOAT(-10.0, 10.0)))
    raw = draw(hnp.arrays(np.float64, (n,), elements=_FLOAT(0.05, 1.0)))
    return means, covs, raw / raw.sum()


SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(fusion_inputs())
def test_barycenter_cov_is_spd(inputs):
    cov = fuse("wb", *inputs).cov
    np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), rtol=0, atol=1e-12)
    assert np.linalg.eigvalsh(cov)[0] > 0


@SETTINGS
@given(fusion_inputs(), st.randoms(use_true_random=False))
def test_fusions_invariant_to_sensor_order(inputs, random):
    means, covs, w = inputs
    perm = list(range(len(w)))
    random.shuffle(perm)
    for name in NAMES:
        a = fuse(name, means, covs, w)
        b = fuse(name, means[perm], covs[perm], w[perm])
        np.testing.assert_allclose(b.mean, a.mean, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(b.cov, a.cov, rtol=1e-9, atol=1e-12)


@SETTINGS
@given(fusion_inputs())
def test_identical_readings(inputs):
    """Every sensor reports N(m, C): WB and CI return it; mean and product give C / S."""
    means, covs, w = inputs
    n = len(w)
    same_m, same_c = np.repeat(means[:1], n, 0), np.repeat(covs[:1], n, 0)
    want = {"wb": covs[0], "ci": covs[0], "mean": covs[0] / n, "product": covs[0] / n}
    for name in NAMES:
        res = fuse(name, same_m, same_c, w)
        np.testing.assert_allclose(res.mean, means[0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res.cov, want[name], rtol=1e-9, atol=1e-12)


@SETTINGS
@given(fusion_inputs())
def test_product_fusion_textbook(inputs):
    means, covs, w = inputs
    mean, cov = fuse("product", means, covs, w)[:2]
    info = np.linalg.inv(covs)
    np.testing.assert_allclose(np.linalg.inv(cov), info.sum(0), rtol=1e-9, atol=1e-9)
    want = cov @ np.einsum("sij,sj->i", info, means)
    np.testing.assert_allclose(mean, want, rtol=1e-9, atol=1e-9)
    for c in covs:  # fusing more information never adds uncertainty: P <= C_s (Loewner)
        assert np.linalg.eigvalsh(c - cov)[0] >= -1e-10 * np.abs(c).max()


@SETTINGS
@given(fusion_inputs())
def test_covariance_intersection_textbook(inputs):
    means, covs, w = inputs
    mean, cov = fuse("ci", means, covs, w)[:2]
    info = np.einsum("s,sij->ij", w, np.linalg.inv(covs))
    np.testing.assert_allclose(np.linalg.inv(cov), info, rtol=1e-9, atol=1e-9)
    want = np.linalg.solve(info, np.einsum("s,sij,sj->i", w, np.linalg.inv(covs), means))
    np.testing.assert_allclose(mean, want, rtol=1e-9, atol=1e-9)


@SETTINGS
@given(fusion_inputs())
def test_mean_fusion_textbook(inputs):
    means, covs, w = inputs
    mean, cov = fuse("mean", means, covs, w)[:2]
    n = len(w)
    np.testing.assert_allclose(mean, means.mean(0), rtol=1e-12, atol=1e-12)
    # atol: XLA:CPU flushes subnormal results to zero, and products of the drawn factors can be
    # subnormal (a hypothesis example had an off-diagonal 1e-309)
    np.testing.assert_allclose(cov, covs.sum(0) / n**2, rtol=1e-12, atol=1e-300)


# ----------------------------------------------------------------------------- masking


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(("n", "d"), SHAPES)
def test_masked_nan_sensor_equals_dropping_it(name, n, d):
    means, covs, w = problem(11, n, d)
    keep = np.ones(n, bool)
    keep[1] = False
    bad_m, bad_c, bad_w = means.copy(), covs.copy(), w.copy()
    bad_m[1], bad_c[1], bad_w[1] = np.nan, np.nan, np.nan
    got = fuse(name, bad_m, bad_c, bad_w, keep)
    # Dropped: by the JAX path for the paper's shape (a 2-sensor compilation); by the numpy
    # twin, which drops by indexing, for both shapes.
    dropped = (means[keep], covs[keep], w[keep] / w[keep].sum())
    wants = [R.FUSIONS[name](*dropped)] + ([fuse(name, *dropped)] if d == 2 else [])
    for want in wants:
        np.testing.assert_allclose(got.mean, want.mean, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(got.cov, want.cov, rtol=1e-10, atol=1e-14)
    g = np.ones(d), np.eye(d)
    grads = grad(bad_m, bad_c, bad_w, *g, name, mask=keep)  # NaN does not reach gradients
    assert all(np.all(np.isfinite(x)) and np.all(x[1] == 0) for x in grads)


@pytest.mark.parametrize("name", NAMES)
def test_all_masked_is_invalid_and_finite(name):
    means, covs, w = problem(0, 3, 2)
    means[0] = covs[1] = np.nan
    none = np.zeros(3, bool)
    res = fuse(name, means, covs, w, none)
    assert not bool(res.valid)
    np.testing.assert_array_equal(res.mean, np.zeros(2))
    np.testing.assert_array_equal(res.cov, F.FALLBACK_VARIANCE * np.eye(2))
    grads = grad(means, covs, w, np.ones(2), np.eye(2), name, mask=none)
    assert all(np.all(np.isfinite(x)) for x in grads)
    rt = R.fuse(name, means, covs, w, none)
    assert rt.valid is False
    np.testing.assert_array_equal(rt.mean, res.mean)
    np.testing.assert_array_equal(rt.cov, res.cov)
    assert bool(fuse(name, means, covs, w, np.array([False, False, True])).valid)


# ----------------------------------------------------------------------------- batching


def test_vmap_over_10000_problems():
    n_batch, rng = 10_000, np.random.default_rng(0)
    factor = rng.normal(size=(n_batch, 3, 2, 2))
    covs = factor @ np.swapaxes(factor, -1, -2) + 0.01 * np.eye(2)
    means, w = rng.normal(size=(n_batch, 3, 2)), rng.dirichlet(np.ones(3), size=n_batch)
    mask = rng.random((n_batch, 3)) > 0.2
    mean, cov = jax.jit(jax.vmap(F.barycenter))(means, covs, w, mask)
    assert mean.shape == (n_batch, 2) and cov.shape == (n_batch, 2, 2)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))
    for k in (0, 1, 4_999, 9_999):
        want = fuse("wb", means[k], covs[k], w[k], mask[k])
        np.testing.assert_allclose(mean[k], want.mean, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(cov[k], want.cov, rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------------------------- rt twin


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(("n", "d"), SHAPES)
def test_rt_twin_equals_jax(name, n, d):
    for seed in range(3):
        means, covs, w = problem(seed, n, d, cond=100.0)
        mask = np.ones(n, bool)
        mask[seed] = seed == 0
        for m in (None, mask):
            got = R.FUSIONS[name](means, covs, w, m)
            want = fuse(name, means, covs, w, m)
            np.testing.assert_allclose(got.mean, want.mean, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(got.cov, want.cov, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("aniso", [False, True])
def test_rt_float_path_equals_jax_and_the_numpy_iteration(aniso):
    """rt's Python-float path for d = 2 (taken when ``S_0`` is already at the rounding floor: the
    paper's isotropic readings, whose roots commute) equals the JAX path to 1e-10 and rt's own
    numpy iteration to 1e-13; a non-commuting problem falls through to the numpy iteration."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        means = 10.0 * rng.normal(size=(3, 2))
        covs = np.array([np.eye(2) * s * s for s in rng.uniform(0.1, 2.0, 3)])
        if aniso:  # sensors 0 and 2 elongated along different axes: their roots do not commute
            covs[0, 0, 1] = covs[0, 1, 0] = 0.5 * np.sqrt(covs[0, 0, 0] * covs[0, 1, 1])
            covs[2, 0, 0] *= 4.0
        w = rng.dirichlet(np.ones(3))
        for mask in (None, np.array([True, False, True])):
            fast = R._barycenter_at_start_2d(means, covs, w, mask)
            assert (fast is None) == aniso
            got = R.barycenter(means, covs, w, mask)
            want = fuse("wb", means, covs, w, mask)
            np.testing.assert_allclose(got.mean, want.mean, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(got.cov, want.cov, rtol=1e-10, atol=1e-12)
            act = R._active(means, covs, w, mask)[0]
            ref = R._solve_cov(act[1], act[2], "newton", R.DEFAULT_ITERS["newton"])
            np.testing.assert_allclose(got.cov, ref, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(got.mean, act[2] @ act[0], rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize(("n", "d"), SHAPES)
def test_rt_fixed_point_method_equals_jax(n, d):
    means, covs, w = problem(2, n, d)
    got = R.barycenter(means, covs, w, method="fixed_point")
    want = bary(means, covs, w, method="fixed_point")
    np.testing.assert_allclose(got.cov, want.cov, rtol=1e-10)


# ----------------------------------------------------------------------------- validation


def _good():
    means, covs, w = problem(0, 3, 2)
    return {"means": means, "covs": covs, "weights": w, "mask": None}


def _set(key, fn):
    def make():
        args = _good()
        args[key] = fn(args[key])
        return args

    return make


def _bad_sensor(key, s, value):
    def fn(x):
        x = x.copy()
        x[s] = value
        return x

    return _set(key, fn)


BAD = {
    "means_ndim": (_set("means", lambda m: m[0]), r"means must have shape \(S, d\)"),
    "covs_shape": (
        _set("covs", lambda c: c[:, :1]),
        r"covs must have shape .*got shape \(3, 1, 2\)",
    ),
    "weights_shape": (_set("weights", lambda w: w[:2]), r"weights must have shape .*\(2,\)"),
    "mask_shape": (_set("mask", lambda _: np.ones(2, bool)), "mask must have shape"),
    "mask_dtype": (_set("mask", lambda _: np.ones(3)), "mask must be a bool array"),
    "weights_negative": (
        _bad_sensor("weights", 1, -0.1),
        r"weights must be positive.*weights\[1\]",
    ),
    "weights_sum": (_set("weights", lambda w: 0.9 * w), "weights must sum to 1.*got sum 0.9"),
    "weights_nan": (_bad_sensor("weights", 0, np.nan), "weights must be finite"),
    "means_nan": (_bad_sensor("means", 2, np.nan), r"means\[2\] is not finite"),
    "covs_inf": (_bad_sensor("covs", 0, np.inf), r"covs\[0\] is not finite"),
    "covs_asym": (_bad_sensor("covs", 1, [[1.0, 0.5], [0.0, 1.0]]), r"covs\[1\] is not symmetric"),
    "covs_not_pd": (
        _bad_sensor("covs", 2, [[1.0, 0.0], [0.0, -0.25]]),
        r"covs\[2\] is not positive definite: smallest eigenvalue -0.25",
    ),
    "covs_complex": (_set("covs", lambda c: c.astype(complex)), "covs must be real"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_validate_inputs_rejects(case):
    make, message = BAD[case]
    with pytest.raises(ValueError, match=message):
        F.validate_inputs(**make())


def test_validate_inputs_accepts_good_and_masked_nan():
    F.validate_inputs(**_good())
    args = _good()
    args["means"][1] = np.nan
    args["covs"][1] = np.nan
    args["mask"] = np.array([True, False, True])
    R.validate_inputs(**args)
    args["mask"] = np.zeros(3, bool)
    R.validate_inputs(**args)
    assert F.validate_inputs is R.validate_inputs
