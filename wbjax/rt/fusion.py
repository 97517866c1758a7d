"""Sensor fusion for the vehicle path: numpy twin of :mod:`wbjax.fusion` (no JAX).

Same functions, same semantics, same algorithm and step count (here an upper bound: the
barycenter stops at the rounding floor), so the two paths agree to rounding (tested to 1e-10
in float64). Written for one fusion problem per call (S = 3 sensors, d = 2 on the vehicle at
20 Hz): the 2x2 square root and its derivative are closed form, masked sensors are dropped by
indexing, and the paper's isotropic inputs cost one residual evaluation (~0.1 ms).

Every fusion function has the signature ``f(means, covs, weights, mask=None) -> Gaussian`` with
means (S, d), covs (S, d, d), weights (S,), mask (S,) bool; masked sensors are dropped (their
values may be NaN) and the weights of the rest renormalised. When no sensor is active the result
is the fallback ``N(0, FALLBACK_VARIANCE * I)``; :func:`fuse` also returns the flag ``valid``.

:func:`validate_inputs` is the edge check shared with the JAX path (which re-exports it).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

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
    "validate_inputs",
]

DEFAULT_ITERS = {"newton": 10, "fixed_point": 50}
"""Default :func:`barycenter` step counts by method (why: :func:`wbjax.fusion.barycenter`)."""

_TINY64 = float(np.finfo(np.float64).tiny)
_EPS64 = float(np.finfo(np.float64).eps)

FALLBACK_VARIANCE = 1.0e6
"""Per-axis variance (m^2) of the all-masked fallback ``N(0, 1e6 I)``: std 1 km, "unknown"."""


class Gaussian(NamedTuple):
    """A Gaussian ``N(mean, cov)``: mean (d,), cov (d, d)."""

    mean: np.ndarray
    cov: np.ndarray


class FusionResult(NamedTuple):
    """A fused Gaussian with a status: ``valid`` is False when every sensor was masked."""

    mean: np.ndarray
    cov: np.ndarray
    valid: bool


# ----------------------------------------------------------------------------- linear algebra


def _sqrtm(m: np.ndarray) -> np.ndarray:
    """Principal square root of SPD matrices (..., d, d).

    d == 2: ``sqrt(M) = (M + s I) / sqrt(tr M + 2 s)``, ``s = sqrt(det M)`` (Cayley-Hamilton);
    otherwise ``V diag(sqrt(lambda)) V^T`` from ``eigh``.
    """
    if m.shape[-1] == 2:
        a, b, c, e = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
        s = np.sqrt(np.maximum(a * e - b * c, 0.0))
        t = np.sqrt(np.maximum(a + e + 2.0 * s, np.finfo(m.dtype).tiny))
        return (m + s[..., None, None] * np.eye(2, dtype=m.dtype)) / t[..., None, None]
    lam, v = np.linalg.eigh(m)
    return (v * np.sqrt(np.maximum(lam, 0.0))[..., None, :]) @ np.swapaxes(v, -1, -2)


def _sqrtm_jvp(m: np.ndarray, x: np.ndarray, dm: np.ndarray) -> np.ndarray:
    """Directional derivative of :func:`_sqrtm` at ``m`` (root ``x``) along ``dm`` (broadcast).

    d == 2: differentiate the closed form; otherwise solve ``x dX + dX x = dm`` in the
    eigenbasis, ``dX_ij = dm_ij / (r_i + r_j)``.
    """
    tiny = np.finfo(m.dtype).tiny
    if m.shape[-1] == 2:
        a, b, c, e = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
        da, db, dc, de = dm[..., 0, 0], dm[..., 0, 1], dm[..., 1, 0], dm[..., 1, 1]
        s = np.sqrt(np.maximum(a * e - b * c, 0.0))
        t = np.sqrt(np.maximum(a + e + 2.0 * s, tiny))
        ddet = da * e + a * de - db * c - b * dc
        ds = np.where(s > tiny, ddet / np.where(s > tiny, 2.0 * s, 1.0), 0.0)
        dt = (da + de + 2.0 * ds) / (2.0 * t)
        eye = np.eye(2, dtype=m.dtype)
        return (dm + ds[..., None, None] * eye) / t[..., None, None] - x * (dt / t)[..., None, None]
    lam, v = np.linalg.eigh(m)
    r = np.sqrt(np.maximum(lam, 0.0))
    denom = r[..., :, None] + r[..., None, :]
    vt = np.swapaxes(v, -1, -2)
    dm_eig = vt @ _sym(dm) @ v
    dx_eig = np.where(denom > tiny, dm_eig / np.where(denom > tiny, denom, 1.0), 0.0)
    return v @ dx_eig @ vt


def _inv(m: np.ndarray) -> np.ndarray:
    """Inverse of (..., d, d) matrices; the adjugate formula for d == 2."""
    if m.shape[-1] == 2:
        a, b, c, e = m[..., 0, 0], m[..., 0, 1], m[..., 1, 0], m[..., 1, 1]
        adj = np.stack([np.stack([e, -b], -1), np.stack([-c, a], -1)], -2)
        return adj / (a * e - b * c)[..., None, None]
    return np.linalg.inv(m)


def _float64_2d(means, covs, weights) -> bool:
    """float64 arrays of d = 2 (the inputs of :func:`_barycenter_at_start_2d`)."""
    return (
        isinstance(means, np.ndarray)
        and isinstance(covs, np.ndarray)
        and isinstance(weights, np.ndarray)
        and means.dtype == covs.dtype == weights.dtype == np.float64
        and means.ndim == 2
        and means.shape[1] == 2
        and covs.shape == (means.shape[0], 2, 2)
        and weights.shape == (means.shape[0],)
    )


def _sym(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + np.swapaxes(m, -1, -2))


# ----------------------------------------------------------------------------- masking


def _active(means, covs, weights, mask):
    """The active sensors' (means, covs, weights renormalised to sum 1); None if there are none."""
    means, covs, weights = np.asarray(means), np.asarray(covs), np.asarray(weights)
    dtype = np.result_type(means, covs, weights, np.float32)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if not mask.any():
            return None, means.shape[-1], dtype
        means, covs, weights = means[mask], covs[mask], weights[mask]
    means, covs, weights = means.astype(dtype), _sym(covs.astype(dtype)), weights.astype(dtype)
    return (means, covs, weights / weights.sum()), means.shape[-1], dtype


def _fallback(d: int, dtype) -> Gaussian:
    return Gaussian(np.zeros(d, dtype), FALLBACK_VARIANCE * np.eye(d, dtype=dtype))


# ----------------------------------------------------------------------------- fusions


def _is_spd(m: np.ndarray) -> bool:
    if m.shape[-1] == 2:
        return bool(m[0, 0] > 0 and m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0] > 0)
    return bool(np.linalg.eigvalsh(m)[0] > 0)


class _Parts(NamedTuple):
    """``F(S) = S - H(S)``, ``H(S) = sum_s w_s X_s``, ``X_s = M_s^1/2``, ``M_s = R C_s R``."""

    f: np.ndarray
    r: np.ndarray  # S^1/2
    h: np.ndarray
    m: np.ndarray  # (S, d, d)
    x: np.ndarray  # (S, d, d)


def _bw_parts(cov, covs, w) -> _Parts:
    r = _sqrtm(cov)
    m = r @ covs @ r
    x = _sqrtm(m)
    h = np.einsum("s,sij->ij", w, x)
    return _Parts(cov - h, r, h, m, x)


@functools.lru_cache(maxsize=16)
def _vech_basis(d: int, dtype: np.dtype) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The symmetric unit matrices of the d(d+1)/2 upper-triangle coordinates, and those indices.

    Cached (read-only use): it is needed at every Newton step.
    """
    iu = np.triu_indices(d)
    n = len(iu[0])
    basis = np.zeros((n, d, d), dtype)
    basis[np.arange(n), iu[0], iu[1]] = 1.0
    basis[np.arange(n), iu[1], iu[0]] = 1.0
    return basis, iu


def _bw_jacobian(cov, covs, w, p: _Parts) -> np.ndarray:
    """``dvech(F) / dvech(S)``, (n, n), column by column from the closed-form JVP."""
    basis, iu = _vech_basis(cov.shape[-1], cov.dtype)
    dr = _sqrtm_jvp(cov, p.r, basis)  # (n, d, d)
    dm = dr[:, None] @ covs @ p.r + p.r @ covs @ dr[:, None]  # (n, S, d, d)
    dh = np.einsum("s,nsij->nij", w, _sqrtm_jvp(p.m, p.x, dm))
    return (basis - dh)[:, iu[0], iu[1]].T


def _converged(f: np.ndarray, cov: np.ndarray) -> bool:
    """``|F(S)| <= 32 eps |S|``: at the rounding floor, further steps change nothing."""
    return bool(np.sum(f * f) <= (32.0 * np.finfo(cov.dtype).eps) ** 2 * np.sum(cov * cov))


def _newton_candidate(cov, covs, w, p: _Parts):
    """The Newton step ``S - J^-1 F`` with its parts, or None unless SPD with a smaller |F|."""
    _, iu = _vech_basis(cov.shape[-1], cov.dtype)
    with np.errstate(all="ignore"):
        try:
            dx = np.linalg.solve(_bw_jacobian(cov, covs, w, p), -p.f[iu])
        except np.linalg.LinAlgError:
            return None
        newton = cov.copy()
        newton[iu] += dx
        newton[iu[1], iu[0]] = newton[iu]
        if not _is_spd(newton):
            return None
        q = _bw_parts(newton, covs, w)
        return (newton, q) if np.sum(q.f * q.f) < np.sum(p.f * p.f) else None


def _solve_cov(covs, w, method: str, iters: int) -> np.ndarray:
    """``iters`` steps (at most) of ``method`` from ``(sum_s w_s C_s^1/2)^2``."""
    root = np.einsum("s,sij->ij", w, _sqrtm(covs))
    cov = root @ root
    p = _bw_parts(cov, covs, w)
    for _ in range(iters):
        if _converged(p.f, cov):
            break
        step = _newton_candidate(cov, covs, w, p) if method == "newton" else None
        if step is None:  # the Alvarez-Esteban fixed-point step
            r_inv = _inv(p.r)
            cov = _sym(r_inv @ p.h @ p.h @ r_inv)
            p = _bw_parts(cov, covs, w)
        else:
            cov, p = step
    return cov


def _sqrt2(a: float, b: float, e: float) -> tuple[float, float, float]:
    """:func:`_sqrtm` of the symmetric 2x2 ``[[a, b], [b, e]]`` in floats: (a, b, e) of the root."""
    s = math.sqrt(max(a * e - b * b, 0.0))
    t = math.sqrt(max(a + e + 2.0 * s, _TINY64))
    return (a + s) / t, b / t, (e + s) / t


def _mul2(p: tuple, q: tuple) -> tuple[float, float, float, float]:
    """2x2 product of row-major (p00, p01, p10, p11) tuples (symmetric ones as (a, b, b, e))."""
    return (
        p[0] * q[0] + p[1] * q[2],
        p[0] * q[1] + p[1] * q[3],
        p[2] * q[0] + p[3] * q[2],
        p[2] * q[1] + p[3] * q[3],
    )


def _barycenter_at_start_2d(means, covs, weights, mask) -> Gaussian | None:
    """:func:`barycenter` in Python floats for float64 d = 2 inputs, when its start
    ``S_0 = (sum_s w_s C_s^1/2)^2`` already meets the rounding-floor test (one residual
    evaluation; the paper's isotropic readings, whose roots commute); else None.

    The same formulas as the numpy path (Cayley-Hamilton roots, ``F(S_0)``, ``_converged``), so
    the same result to rounding; saves the numpy calls' overhead on 2x2 arrays.
    """
    ml, cl, wl = means.tolist(), covs.tolist(), weights.tolist()
    on = range(len(wl)) if mask is None else [i for i, x in enumerate(mask) if x]
    if not on:
        return None
    total = 0.0
    for i in on:
        total += wl[i]
    w = [wl[i] / total for i in on]
    cs = [(cl[i][0][0], 0.5 * (cl[i][0][1] + cl[i][1][0]), cl[i][1][1]) for i in on]
    mean = [0.0, 0.0]
    root = [0.0, 0.0, 0.0]
    for wi, i, c in zip(w, on, cs, strict=True):
        mean[0] += wi * ml[i][0]
        mean[1] += wi * ml[i][1]
        r = _sqrt2(*c)
        root = [root[0] + wi * r[0], root[1] + wi * r[1], root[2] + wi * r[2]]
    ra, rb, re = root
    cov = _mul2((ra, rb, rb, re), (ra, rb, rb, re))
    sa, sb, se = _sqrt2(cov[0], 0.5 * (cov[1] + cov[2]), cov[3])
    half = (sa, sb, sb, se)
    h = [0.0, 0.0, 0.0, 0.0]
    for wi, (a, b, e) in zip(w, cs, strict=True):
        m = _mul2(_mul2(half, (a, b, b, e)), half)
        x = _sqrt2(m[0], 0.5 * (m[1] + m[2]), m[3])
        h = [h[0] + wi * x[0], h[1] + wi * x[1], h[2] + wi * x[1], h[3] + wi * x[2]]
    f2 = sum((ci - hi) ** 2 for ci, hi in zip(cov, h, strict=True))
    if f2 > (32.0 * _EPS64) ** 2 * sum(ci * ci for ci in cov):
        return None
    return Gaussian(np.array(mean), np.array([[cov[0], cov[1]], [cov[2], cov[3]]]))


def barycenter(
    means, covs, weights, mask=None, *, method: str = "newton", iters: int | None = None
) -> Gaussian:
    """2-Wasserstein barycenter of ``N(means[s], covs[s])`` with weights ``w`` (numpy).

    Mean ``sum_s w_s m_s``; covariance the SPD root of ``S = sum_s w_s (S^1/2 C_s S^1/2)^1/2``,
    by ``iters`` steps of ``method`` (safeguarded Newton, or the Alvarez-Esteban fixed point
    ``S <- S^-1/2 (sum_s w_s (S^1/2 C_s S^1/2)^1/2)^2 S^-1/2``) from
    ``S_0 = (sum_s w_s C_s^1/2)^2``, as :func:`wbjax.fusion.barycenter`. Unlike the JAX path it
    stops early once ``|F(S)| <= 32 eps |S|`` (the rounding floor), so ``iters`` is an upper
    bound: the paper's isotropic inputs take one residual evaluation (in Python floats for
    float64 d = 2, :func:`_barycenter_at_start_2d`). Results agree with the JAX path to rounding.
    """
    if method not in DEFAULT_ITERS:
        raise ValueError(f"method must be one of {sorted(DEFAULT_ITERS)}, got {method!r}")
    iters = DEFAULT_ITERS[method] if iters is None else int(iters)
    if iters >= 1 and _float64_2d(means, covs, weights):
        fast = _barycenter_at_start_2d(means, covs, weights, mask)
        if fast is not None:
            return fast
    act, d, dtype = _active(means, covs, weights, mask)
    if act is None:
        return _fallback(d, dtype)
    m, c, w = act
    return Gaussian(w @ m, _solve_cov(c, w, method, iters))


def mean_fusion(means, covs, weights, mask=None) -> Gaussian:
    """The CBF baseline: plain average ``m = mean_s m_s``, ``P = mean_s C_s / S`` (weights unused).

    ``P`` is the covariance of the average of S independent readings.
    """
    act, d, dtype = _active(means, covs, weights, mask)
    if act is None:
        return _fallback(d, dtype)
    m, c, _ = act
    n = m.shape[0]
    return Gaussian(m.mean(axis=0), c.sum(axis=0) / (n * n))


def product_fusion(means, covs, weights, mask=None) -> Gaussian:
    """Bayesian product of independent Gaussians (weights unused).

    ``P^-1 = sum_s C_s^-1``, ``m = P sum_s C_s^-1 m_s``.
    """
    act, d, dtype = _active(means, covs, weights, mask)
    if act is None:
        return _fallback(d, dtype)
    m, c, _ = act
    return _information_sum(m, _inv(c), np.ones(m.shape[0], dtype))


def covariance_intersection(means, covs, weights, mask=None) -> Gaussian:
    """Covariance intersection: ``P^-1 = sum_s w_s C_s^-1``, ``m = P sum_s w_s C_s^-1 m_s``."""
    act, d, dtype = _active(means, covs, weights, mask)
    if act is None:
        return _fallback(d, dtype)
    m, c, w = act
    return _information_sum(m, _inv(c), w)


def _information_sum(m, c_inv, w) -> Gaussian:
    info = np.einsum("s,sij->ij", w, c_inv)
    p = _sym(_inv(info))
    return Gaussian(p @ np.einsum("s,sij,sj->i", w, c_inv, m), p)


FUSIONS: dict[str, Callable[..., Gaussian]] = {
    "wb": barycenter,
    "mean": mean_fusion,
    "product": product_fusion,
    "ci": covariance_intersection,
}
"""Fusion functions by name, as :data:`wbjax.fusion.FUSIONS`."""


def fuse(fusion: str | Callable[..., Gaussian], means, covs, weights, mask=None) -> FusionResult:
    """Run ``fusion`` (a callable or a :data:`FUSIONS` key) and attach ``valid = any(mask)``."""
    fn = FUSIONS[fusion] if isinstance(fusion, str) else fusion
    g = fn(means, covs, weights, mask)
    valid = True if mask is None else bool(np.any(mask))
    return FusionResult(g.mean, g.cov, valid)


# ----------------------------------------------------------------------------- validation


def validate_inputs(
    means,
    covs,
    weights,
    mask=None,
    *,
    sym_rtol: float = 1e-6,
    sum_atol: float = 1e-6,
) -> None:
    """Check fusion inputs at the edge (config loading, message parsing); never inside jit.

    Args:
      means: (S, d) sensor means.
      covs: (S, d, d) sensor covariances: symmetric to ``sym_rtol`` (relative to the largest
        entry) and positive definite.
      weights: (S,) weights, positive, summing to 1 within ``sum_atol``.
      mask: optional (S,) bool; masked sensors' means and covariances are not checked (they may
        be NaN, e.g. a dropped message). All masked is allowed (the result is flagged invalid).

    Raises:
      ValueError: naming the offending argument, sensor and value.
    """
    means, covs, weights = np.asarray(means), np.asarray(covs), np.asarray(weights)
    if means.ndim != 2 or means.shape[0] < 1 or means.shape[1] < 1:
        raise ValueError(f"means must have shape (S, d) with S, d >= 1, got shape {means.shape}")
    n, d = means.shape
    if covs.shape != (n, d, d):
        raise ValueError(
            f"covs must have shape (S, d, d) = {(n, d, d)} to match means {means.shape}, "
            f"got shape {covs.shape}"
        )
    if weights.shape != (n,):
        raise ValueError(
            f"weights must have shape (S,) = {(n,)} to match means {means.shape}, "
            f"got shape {weights.shape}"
        )
    if mask is None:
        active = np.ones(n, dtype=bool)
    else:
        active = np.asarray(mask)
        if active.shape != (n,):
            raise ValueError(
                f"mask must have shape (S,) = {(n,)} to match means {means.shape}, "
                f"got shape {active.shape}"
            )
        if active.dtype != np.bool_:
            raise ValueError(f"mask must be a bool array, got dtype {active.dtype}")
    for name, x in (("means", means), ("covs", covs), ("weights", weights)):
        if not np.issubdtype(x.dtype, np.number) or np.issubdtype(x.dtype, np.complexfloating):
            raise ValueError(f"{name} must be real numbers, got dtype {x.dtype}")
    if not np.all(np.isfinite(weights)):
        raise ValueError(f"weights must be finite, got {weights.tolist()}")
    if np.any(weights <= 0):
        bad = int(np.flatnonzero(weights <= 0)[0])
        raise ValueError(f"weights must be positive, got weights[{bad}] = {weights[bad]}")
    total = float(weights.sum())
    if abs(total - 1.0) > sum_atol:
        raise ValueError(f"weights must sum to 1 (within {sum_atol:g}), got sum {total:.9g}")
    for s in np.flatnonzero(active):
        if not np.all(np.isfinite(means[s])):
            raise ValueError(f"means[{s}] is not finite: {means[s].tolist()}")
        c = covs[s].astype(np.float64)
        if not np.all(np.isfinite(c)):
            raise ValueError(f"covs[{s}] is not finite: {c.tolist()}")
        asym = float(np.max(np.abs(c - c.T)))
        scale = float(np.max(np.abs(c)))
        if asym > sym_rtol * max(scale, np.finfo(np.float64).tiny):
            raise ValueError(
                f"covs[{s}] is not symmetric: max |C - C^T| = {asym:.3g} "
                f"> {sym_rtol:g} * max |C| = {sym_rtol * scale:.3g}"
            )
        lam_min = float(np.linalg.eigvalsh(_sym(c))[0])
        if not lam_min > 0.0:
            raise ValueError(
                f"covs[{s}] is not positive definite: smallest eigenvalue {lam_min:.6g} "
                "(must be > 0)"
            )
