"""Sensor fusion of Gaussian measurements: the 2-Wasserstein barycenter and three baselines.

Every fusion function has the signature ``f(means, covs, weights, mask=None) -> Gaussian``:

* ``means`` (S, d), ``covs`` (S, d, d) SPD, ``weights`` (S,) positive and summing to 1;
* ``mask`` (S,) bool, optional: False drops a sensor and renormalises the other weights. A masked
  sensor's inputs are replaced by harmless values before any arithmetic, so NaN there (a dropped
  message) changes neither the result nor its gradients.
* The result ``Gaussian(mean, cov)`` unpacks as ``mean, cov = f(...)`` (the design contract).
  When every sensor is masked it is the fallback ``N(0, FALLBACK_VARIANCE * I)`` (finite, "the
  obstacle could be anywhere"); :func:`fuse` returns the same numbers as a
  ``FusionResult(mean, cov, valid)`` whose ``valid = any(mask)`` flags that case.

All functions are pure and jit / vmap / grad safe, with a fixed amount of work (no tolerance
loops); the dtype follows the inputs (float32 stays float32). Validate user input at the edge
with :func:`validate_inputs` (numpy, outside jit); the traced functions never raise.

The numpy twin for the vehicle path is :mod:`wbjax.rt.fusion`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wbjax._small import inv2
from wbjax.rt.fusion import DEFAULT_ITERS, FALLBACK_VARIANCE, validate_inputs

__all__ = [
    "DEFAULT_ITERS",
    "FALLBACK_VARIANCE",
    "FUSIONS",
    "FusionResult",
    "Gaussian",
    "barycenter",
    "covariance_intersection",
    "fuse",
    "mean_fusion",
    "product_fusion",
    "sqrtm",
    "validate_inputs",
]


class Gaussian(NamedTuple):
    """A Gaussian ``N(mean, cov)``: mean (d,), cov (d, d)."""

    mean: jax.Array
    cov: jax.Array


class FusionResult(NamedTuple):
    """A fused Gaussian with a status: ``valid`` (bool scalar) is False when all were masked."""

    mean: jax.Array
    cov: jax.Array
    valid: jax.Array


# ----------------------------------------------------------------------------- linear algebra


def _sqrtm2(m: jax.Array) -> jax.Array:
    """Closed-form principal square root of a 2x2 SPD matrix.

    ``sqrt(M) = (M + s I) / t`` with ``s = sqrt(det M)``, ``t = sqrt(tr M + 2 s)``
    (Cayley-Hamilton). Smooth at isotropic ``M`` (where ``eigh`` gradients break); both square
    roots are guarded with a double ``where`` so that a singular ``M`` gives finite gradients.
    """
    tiny = jnp.finfo(m.dtype).tiny
    det = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    pos = det > tiny
    s = jnp.where(pos, jnp.sqrt(jnp.where(pos, det, 1.0)), 0.0)
    t2 = m[0, 0] + m[1, 1] + 2.0 * s
    t_ok = t2 > tiny
    t = jnp.where(t_ok, jnp.sqrt(jnp.where(t_ok, t2, 1.0)), 1.0)
    return (m + s * jnp.eye(2, dtype=m.dtype)) / t


@jax.custom_jvp
def _sqrtm_eigh(m: jax.Array) -> jax.Array:
    """Principal square root ``V diag(sqrt(lambda)) V^T`` of a symmetric PSD matrix."""
    lam, v = jnp.linalg.eigh(m)
    return (v * jnp.sqrt(jnp.maximum(lam, 0.0))) @ v.T


@_sqrtm_eigh.defjvp
def _sqrtm_eigh_jvp(primals, tangents):
    """``dX`` solves ``X dX + dX X = dM``: in the eigenbasis ``dX_ij = dM_ij / (r_i + r_j)``.

    Unlike differentiating ``eigh`` (``1 / (lambda_i - lambda_j)``), this is finite for repeated
    eigenvalues; it is only undefined where ``r_i + r_j = 0`` (singular), set to 0 there.
    """
    (m,), (dm,) = primals, tangents
    lam, v = jnp.linalg.eigh(m)
    r = jnp.sqrt(jnp.maximum(lam, 0.0))
    denom = r[:, None] + r[None, :]
    ok = denom > jnp.finfo(m.dtype).tiny
    dm_eig = v.T @ (0.5 * (dm + dm.T)) @ v
    dx_eig = jnp.where(ok, dm_eig / jnp.where(ok, denom, 1.0), 0.0)
    return (v * r) @ v.T, v @ dx_eig @ v.T


def sqrtm(m: jax.Array) -> jax.Array:
    """Principal square root of a symmetric positive (semi-)definite (d, d) matrix.

    d == 2: closed form (:func:`_sqrtm2`); otherwise ``eigh`` with a Sylvester-equation JVP, so
    gradients stay finite for repeated eigenvalues.
    """
    return _sqrtm2(m) if m.shape[-1] == 2 else _sqrtm_eigh(m)


def _inv(m: jax.Array) -> jax.Array:
    """Inverse of a (d, d) matrix; the adjugate formula for d == 2."""
    if m.shape[-1] == 2:
        return inv2(m)
    return jnp.linalg.inv(m)


def _sym(m: jax.Array) -> jax.Array:
    return 0.5 * (m + jnp.swapaxes(m, -1, -2))


# ----------------------------------------------------------------------------- masking


class _Prepared(NamedTuple):
    means: jax.Array  # (S, d), masked rows replaced by 0
    covs: jax.Array  # (S, d, d), symmetrised, masked ones replaced by I
    weights: jax.Array  # (S,), renormalised over the active sensors, 0 for masked ones
    active: jax.Array  # (S,) 0/1 in the input dtype
    valid: jax.Array  # bool scalar: any sensor active


def _prepare(means, covs, weights, mask) -> _Prepared:
    """Make masked sensors harmless and renormalise the weights.

    When every sensor is masked, every sensor becomes ``N(0, I)`` with uniform weight, so the
    fusion maths runs on finite, well-posed numbers (and has finite gradients); :func:`_finish`
    then swaps in the fallback.
    """
    dtype = jnp.result_type(means, covs, weights)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    means, covs, weights = (jnp.asarray(x, dtype) for x in (means, covs, weights))
    n, d = means.shape
    mask = jnp.ones(n, bool) if mask is None else jnp.asarray(mask, bool)
    valid = jnp.any(mask)
    keep = mask | ~valid  # all masked: keep every (harmless) sensor
    means = jnp.where(mask[:, None], means, 0.0)
    covs = jnp.where(mask[:, None, None], _sym(covs), jnp.eye(d, dtype=dtype))
    active = keep.astype(dtype)
    w = jnp.where(mask, weights, jnp.where(valid, 0.0, 1.0))
    return _Prepared(means, covs, w / jnp.sum(w), active, valid)


def _finish(mean: jax.Array, cov: jax.Array, valid: jax.Array) -> Gaussian:
    d = mean.shape[-1]
    fallback_cov = jnp.asarray(FALLBACK_VARIANCE, cov.dtype) * jnp.eye(d, dtype=cov.dtype)
    return Gaussian(jnp.where(valid, mean, 0.0), jnp.where(valid, cov, fallback_cov))


# ----------------------------------------------------------------------------- fusions


def _vech(m: jax.Array) -> jax.Array:
    """The d(d+1)/2 upper-triangle coordinates of a symmetric (d, d) matrix."""
    return m[np.triu_indices(m.shape[-1])]


def _unvech(x: jax.Array, d: int) -> jax.Array:
    """The symmetric (d, d) matrix with upper-triangle coordinates ``x``."""
    idx = np.zeros((d, d), int)
    iu = np.triu_indices(d)
    idx[iu] = idx[iu[1], iu[0]] = np.arange(len(iu[0]))
    return x[idx]


def _is_spd(m: jax.Array) -> jax.Array:
    if m.shape[-1] == 2:
        return (m[0, 0] > 0) & (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0] > 0)
    return jnp.linalg.eigvalsh(m)[0] > 0


def _bw_residual(cov, covs, w):
    """``F(S) = S - H(S)``, ``H(S) = sum_s w_s (S^1/2 C_s S^1/2)^1/2``; returns (F, S^1/2, H)."""
    r = sqrtm(cov)
    h = jnp.einsum("s,sij->ij", w, jax.vmap(lambda c: sqrtm(r @ c @ r))(covs))
    return cov - h, r, h


def _bw_linearize(cov, covs, w):
    """``vech(F(S))`` and the (n, n) Jacobian ``dvech(F) / dvech(S)``, n = d(d+1)/2."""
    d = cov.shape[-1]
    x = _vech(cov)
    f, lin = jax.linearize(lambda x: _vech(_bw_residual(_unvech(x, d), covs, w)[0]), x)
    return f, jax.vmap(lin, out_axes=1)(jnp.eye(x.shape[0], dtype=x.dtype))


def _fixed_point_step(cov, covs, w):
    """Alvarez-Esteban et al.: ``S <- S^-1/2 H(S)^2 S^-1/2``."""
    _, r, h = _bw_residual(cov, covs, w)
    r_inv = _inv(r)
    return _sym(r_inv @ h @ h @ r_inv)


def _newton_step(cov, covs, w):
    """A Newton step on ``F(S) = 0``; the fixed-point step instead unless SPD and |F| drops.

    The fixed-point step reuses ``H(S) = S - F(S)`` from the linearisation. (Damping the Newton
    step to stay in the SPD cone was tried and is worse: near the boundary the Newton direction
    itself points out of the cone.)
    """
    d = cov.shape[-1]
    f, jac = _bw_linearize(cov, covs, w)
    newton = cov + _unvech(jnp.linalg.solve(jac, -f), d)
    f_mat, f_new = _unvech(f, d), _bw_residual(newton, covs, w)[0]
    ok = _is_spd(newton) & (jnp.sum(f_new * f_new) < jnp.sum(f_mat * f_mat))
    h = cov - f_mat
    r_inv = _inv(sqrtm(cov))
    return jnp.where(ok, newton, _sym(r_inv @ h @ h @ r_inv))


_STEPS = {"newton": _newton_step, "fixed_point": _fixed_point_step}


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3))
def _bw_cov(covs: jax.Array, w: jax.Array, method: str, iters: int) -> jax.Array:
    """Barycenter covariance: ``iters`` steps of ``method`` from ``(sum_s w_s C_s^1/2)^2``."""
    root = jnp.einsum("s,sij->ij", w, jax.vmap(sqrtm)(covs))
    step = _STEPS[method]
    return jax.lax.fori_loop(0, iters, lambda _, cov: step(cov, covs, w), root @ root)


@_bw_cov.defjvp
def _bw_cov_jvp(method, iters, primals, tangents):
    """Implicit function theorem at ``F(S; C, w) = 0``: ``dF/dS dS = -dF/d(C, w) d(C, w)``."""
    covs, w = primals
    cov = _bw_cov(covs, w, method, iters)
    _, df = jax.jvp(lambda c, ww: _bw_residual(cov, c, ww)[0], primals, tangents)
    dx = jnp.linalg.solve(_bw_linearize(cov, covs, w)[1], -_vech(df))
    return cov, _unvech(dx, cov.shape[-1])


def barycenter(
    means, covs, weights, mask=None, *, method: str = "newton", iters: int | None = None
) -> Gaussian:
    """2-Wasserstein barycenter of the Gaussians ``N(means[s], covs[s])`` with weights ``w``.

    ``argmin_{N(m, S)} sum_s w_s W2^2(N(m, S), N(m_s, C_s))`` has ``m = sum_s w_s m_s`` and ``S``
    the unique SPD root of ``F(S) = S - sum_s w_s (S^1/2 C_s S^1/2)^1/2``. Both methods start at
    ``S_0 = (sum_s w_s C_s^1/2)^2``, exact when the ``C_s`` commute (the paper's isotropic
    sensors), and run a fixed, static number of steps:

    * ``"fixed_point"``: Alvarez-Esteban et al. (2016),
      ``S <- S^-1/2 (sum_s w_s (S^1/2 C_s S^1/2)^1/2)^2 S^-1/2``. Linear convergence that slows
      with the sensors' anisotropy.
    * ``"newton"`` (default): Newton's method on ``F`` in the d(d+1)/2 coordinates of ``S``,
      taking the fixed-point step instead whenever the Newton step leaves the SPD cone or does
      not reduce ``|F|``. Quadratic near the root.

    Worst relative error over 200 seeded problems (4 sensors, each covariance randomly rotated
    with condition number kappa, scales spread over 100x; float64):

    ============  ====================================  ===================================
    kappa         newton                                fixed_point
    ============  ====================================  ===================================
    10            1e-11 after 3 steps, floor after 4    5e-8 after 10, floor after 30
    100           7e-12 after 4, floor after 5          1e-11 after 50
    1e3           2e-13 after 7                         1e-4 after 50
    1e4           7e-7 (d=2) / 2e-12 (d=3) after 10     1e-2 after 50
    ============  ====================================  ===================================

    Default ``iters`` (:data:`DEFAULT_ITERS`): 10 Newton steps, the float64 floor up to kappa
    ~1e3 with three steps to spare (the paper's isotropic sensors are exact at step 0); 50
    fixed-point steps. Near-singular inputs (kappa ~1e8) converge slowly: 1e-7 to 1e-10 after 10.
    The loop has a fixed trip count, so a vmapped batch runs evenly; derivatives (forward and
    reverse) come from the implicit function theorem at the returned ``S``, not from unrolling.

    Args:
      means: (S, d) sensor means.
      covs: (S, d, d) SPD sensor covariances.
      weights: (S,) positive weights (renormalised over the active sensors).
      mask: optional (S,) bool, False drops a sensor.
      method: ``"newton"`` or ``"fixed_point"`` (static).
      iters: number of steps (static); ``None`` takes ``DEFAULT_ITERS[method]``.

    Returns:
      ``Gaussian(mean (d,), cov (d, d))``; the fallback when all sensors are masked.
    """
    if method not in _STEPS:
        raise ValueError(f"method must be one of {sorted(_STEPS)}, got {method!r}")
    iters = DEFAULT_ITERS[method] if iters is None else int(iters)
    p = _prepare(means, covs, weights, mask)
    mean = p.weights @ p.means
    cov = _bw_cov(p.covs, p.weights, method, iters)
    return _finish(mean, cov, p.valid)


def mean_fusion(means, covs, weights, mask=None) -> Gaussian:
    """The paper's CBF baseline: the plain average of the S active readings (weights unused).

    ``m = (1/S) sum_s m_s``; ``P = (1/S) sum_s C_s / S``, the covariance of the average of S
    independent readings. ``weights`` is accepted for the uniform signature.
    """
    p = _prepare(means, covs, weights, mask)
    n = jnp.sum(p.active)
    mean = p.active @ p.means / n
    cov = jnp.einsum("s,sij->ij", p.active, p.covs) / (n * n)
    return _finish(mean, cov, p.valid)


def product_fusion(means, covs, weights, mask=None) -> Gaussian:
    """Bayesian fusion of independent readings: the normalised product of the Gaussians.

    ``P^-1 = sum_s C_s^-1``, ``m = P sum_s C_s^-1 m_s`` over the active sensors. ``weights`` is
    accepted for the uniform signature but not used (the textbook, unweighted product).
    """
    p = _prepare(means, covs, weights, mask)
    return _information_sum(p, p.active)


def covariance_intersection(means, covs, weights, mask=None) -> Gaussian:
    """Covariance intersection (Julier & Uhlmann) with the given weights.

    ``P^-1 = sum_s w_s C_s^-1``, ``m = P sum_s w_s C_s^-1 m_s``: consistent for any unknown
    cross-correlation between the sensors.
    """
    p = _prepare(means, covs, weights, mask)
    return _information_sum(p, p.weights)


def _information_sum(p: _Prepared, w: jax.Array) -> Gaussian:
    """``P = (sum_s w_s C_s^-1)^-1``, ``m = P sum_s w_s C_s^-1 m_s``."""
    c_inv = jax.vmap(_inv)(p.covs)
    cov = _sym(_inv(jnp.einsum("s,sij->ij", w, c_inv)))
    mean = cov @ jnp.einsum("s,sij,sj->i", w, c_inv, p.means)
    return _finish(mean, cov, p.valid)


FUSIONS: dict[str, Callable[..., Gaussian]] = {
    "wb": barycenter,
    "mean": mean_fusion,
    "product": product_fusion,
    "ci": covariance_intersection,
}
"""Fusion functions by name (``wb`` is the paper's method, the others are baselines)."""


def fuse(fusion: str | Callable[..., Gaussian], means, covs, weights, mask=None) -> FusionResult:
    """Run ``fusion`` (a callable or a :data:`FUSIONS` key; static) and attach its status.

    Returns ``FusionResult(mean, cov, valid)`` with ``valid = any(mask)`` (True without a mask);
    when ``valid`` is False, ``(mean, cov)`` is the fallback ``N(0, FALLBACK_VARIANCE * I)``.
    """
    fn = FUSIONS[fusion] if isinstance(fusion, str) else fusion
    g = fn(means, covs, weights, mask)
    valid = jnp.asarray(True) if mask is None else jnp.any(jnp.asarray(mask, bool))
    return FusionResult(g.mean, g.cov, valid)
