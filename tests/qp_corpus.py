"""Instances and exact references for the CVaR filter QP (a helper module, not a test file).

The problem, for u in R^2 (acceleration m/s^2, steering rad) and N barrier samples
``c_n(u) = A[n] @ u + b[n]``::

    min_{u in [u_min, u_max]}  1/2 ||u - u_nom||^2   s.t.   CVaR_eps(A u + b) >= 0,

with ``CVaR_eps(c)`` the mean of the worst (smallest) eps-fraction of the samples
(Rockafellar-Uryasev): sorted ascending, the k = floor(N eps) smallest carry weight 1/(N eps) and
the next one carries the remaining mass 1 - k/(N eps). When no box point meets the constraint the
filter must return the box point of largest CVaR.

Everything here is solver-independent (numpy sorting, HiGHS through ``scipy.optimize.linprog``,
and the projection's optimality condition), so the solvers under test are checked against it.

* ``cvar_by_sorting(c, eps)``: the exact CVaR by a full sort.
* ``max_cvar_over_box(A, b, eps, u_min, u_max)``: max over the box of the CVaR, by the LP.
* ``make_corpus(seed, n)``: ``QPInstance`` tuples of five kinds in equal shares;
  ``make_corpus_with_info`` adds each instance's exact solution and scale (``InstanceInfo``).

How each kind's exact solution is known. Translation equivariance,
``CVaR(A u + b + t) = CVaR(A u + b) + t``, places the constraint level, and the projection's
optimality condition gives the solution: u* solves the problem iff u* is feasible and
``u_nom - u* = -t g + sum_f s_f n_f`` with t >= 0 (t = 0 unless CVaR(u*) = 0), g a supergradient
of the CVaR at u* (``A^T w`` for the tail weights w at u*) and s_f >= 0 on the outward normals
n_f of the box faces u* lies on. So each feasible kind draws u*, shifts b to set CVaR(u*), and
builds u_nom from that cone; the kinds then hold by construction:

* ``inactive``: u_nom in the box and CVaR(u_nom) > 0 (u* = u_nom);
* ``active``: CVaR(u_nom) < 0, u* inside the box with CVaR(u*) = 0;
* ``box_active``: u* on a box side or corner, the constraint active or slack there;
* ``near_infeasible``: m* = max_box CVaR in [1e-3, 1e-2] x scale; u* on the boundary of the
  small feasible set (inside the box or on the side through the maximiser);
* ``infeasible``: m* in [-0.3, -1e-3] x scale; the reference is the LP maximiser.

``scale`` is ``instance_scale``: the mean over samples of the half-range of c_n over the box.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

KINDS = ("inactive", "active", "box_active", "near_infeasible", "infeasible")
FEASIBLE_KINDS = KINDS[:4]

U_MIN = np.array([-6.0, -0.5])
U_MAX = np.array([3.0, 0.5])


class QPInstance(NamedTuple):
    """One filter problem: rows ``A`` (N, 2), ``b`` (N,), ``u_nom`` (2,), ``eps``, box, kind."""

    A: np.ndarray
    b: np.ndarray
    u_nom: np.ndarray
    eps: float
    u_min: np.ndarray
    u_max: np.ndarray
    kind: str


class InstanceInfo(NamedTuple):
    """What the construction knows about an instance.

    Attributes:
      scale: ``instance_scale(A, u_min, u_max)``, the unit of the CBC values.
      u_ref: the exact solution for feasible kinds (by construction); for ``infeasible`` the LP
        maximiser of the CVaR over the box (a maximiser; unique for these random draws).
      m_star: max over the box of the CVaR for ``near_infeasible`` and ``infeasible`` (by the
        LP and translation); NaN where it was not computed.
      cvar_ref: the exact CVaR at ``u_ref``.
      on_face: number of box faces ``u_ref`` lies on (0, 1 or 2).
      cvar_active: whether the CVaR constraint is active at ``u_ref`` (CVaR(u_ref) = 0 set by
        the shift of b), for feasible kinds.
    """

    scale: float
    u_ref: np.ndarray
    m_star: float
    cvar_ref: float
    on_face: int
    cvar_active: bool


def cvar_by_sorting(c: np.ndarray, eps: float) -> float:
    """Lower-tail CVaR of samples ``c`` (N,) at level eps in (0, 1), by a full sort.

    With ``c`` sorted ascending and k = floor(N eps): ``(sum_{i<k} c_i + (N eps - k) c_k) /
    (N eps)``, i.e. weight 1/(N eps) on the k smallest and 1 - k/(N eps) on the next; for
    N eps < 1 that is the minimum. Equals ``max_gamma gamma - 1/(N eps) sum_n [gamma - c_n]^+``.
    """
    c = np.sort(np.asarray(c, dtype=float).ravel())
    n = c.size
    ne = n * float(eps)
    k = min(int(np.floor(ne)), n - 1)
    return float((c[:k].sum() + (ne - k) * c[k]) / ne)


def tail_supergradient(A: np.ndarray, b: np.ndarray, eps: float, u: np.ndarray):
    """Return ``(cvar, g)``: CVaR(A u + b) and the supergradient ``A^T w`` (sorting weights)."""
    c = A @ u + b
    order = np.argsort(c, kind="stable")
    n = c.size
    ne = n * float(eps)
    k = min(int(np.floor(ne)), n - 1)
    w = np.zeros(n)
    w[order[:k]] = 1.0 / ne
    w[order[k]] = (ne - k) / ne
    return float(w @ c), A.T @ w


def max_cvar_over_box(
    A: np.ndarray, b: np.ndarray, eps: float, u_min: np.ndarray, u_max: np.ndarray
) -> tuple[float, np.ndarray]:
    """Largest CVaR over the box, by the LP (HiGHS); returns ``(value, u)``.

    The LP in (u, gamma, s)::

        max  gamma - 1/(N eps) sum_n s_n   s.t.  s_n >= gamma - (A u + b)_n,  s >= 0,
             u_min <= u <= u_max.

    ``value`` is ``cvar_by_sorting(A u + b, eps)`` at the LP's (box-clipped) u: an exact CVaR at
    an attained point, equal to the LP optimum to HiGHS's tolerance (about 1e-10 here).
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    n, m = A.shape
    cost = np.zeros(m + 1 + n)
    cost[m] = -1.0
    cost[m + 1 :] = 1.0 / (n * eps)
    a_ub = sp.hstack(
        [sp.csr_matrix(-A), sp.csr_matrix(np.ones((n, 1))), -sp.identity(n, format="csr")],
        format="csr",
    )
    bounds = np.empty((m + 1 + n, 2))
    bounds[:m, 0], bounds[:m, 1] = u_min, u_max
    bounds[m] = (-np.inf, np.inf)
    bounds[m + 1 :] = (0.0, np.inf)
    res = linprog(
        cost,
        A_ub=a_ub,
        b_ub=b,
        bounds=bounds,
        method="highs-ds",
        options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10},
    )
    if res.status != 0:  # pragma: no cover - the LP is always feasible and bounded
        raise RuntimeError(f"max_cvar_over_box: HiGHS failed: {res.message}")
    u = np.clip(res.x[:m], u_min, u_max)
    return cvar_by_sorting(A @ u + b, eps), u


def instance_scale(A: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> float:
    """Mean over samples of the half-range of ``c_n(u)`` over the box: ``mean |A| @ (hi-lo)/2``."""
    return float(np.mean(np.abs(A) @ ((np.asarray(u_max) - np.asarray(u_min)) / 2.0)))


# ------------------------------------------------------------------------------------------
# Drawing instances
# ------------------------------------------------------------------------------------------


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _draw_n(rng: np.random.Generator) -> int:
    r = rng.uniform()
    if r < 0.10:
        return int(rng.choice([1, 2, 3, 7]))
    if r < 0.20:
        return int(rng.integers(4, 21))
    if r < 0.40:
        return 100
    if r < 0.65:
        return int(np.clip(np.rint(rng.normal(100.0, 20.0)), 1, 400))
    return int(rng.integers(1, 401))


def _draw_eps(rng: np.random.Generator) -> float:
    if rng.uniform() < 0.15:
        return float(rng.choice([0.05, 0.1, 0.2]))
    return _log_uniform(rng, 0.01, 0.5)


def _draw_box(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    if rng.uniform() < 0.7:
        return U_MIN.copy(), U_MAX.copy()
    return U_MIN * rng.uniform(0.7, 1.3, 2), U_MAX * rng.uniform(0.7, 1.3, 2)


def _draw_rows(rng: np.random.Generator, n: int, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Correlated rows: one barrier row ``a0`` plus sample noise (position noise), and offsets."""
    a0 = np.array(
        [
            rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 3.0),
            rng.choice([-1.0, 1.0]) * rng.uniform(5, 30),
        ]
    )
    rho = _log_uniform(rng, 0.01, 0.5)
    mix = rng.normal(size=(n, 2)) @ np.array([[1.0, 0.0], [rng.uniform(-0.8, 0.8), 1.0]])
    A = a0 + rho * np.abs(a0) * mix
    if n > 5 and rng.uniform() < 0.15:  # a few outlying samples
        bad = rng.choice(n, size=max(1, n // 20), replace=False)
        A[bad] += 3.0 * rho * np.abs(a0) * rng.normal(size=(bad.size, 2))
    scale = float(np.abs(a0) @ h)
    b = rng.normal(0.0, scale) + _log_uniform(rng, 0.01, 1.0) * scale * rng.normal(size=n)
    return A, b


def _cone_nom(
    rng: np.random.Generator,
    u_star: np.ndarray,
    g: np.ndarray | None,
    normals: list[np.ndarray],
    h: np.ndarray,
) -> np.ndarray:
    """u_nom = u* - t g + sum_f s_f n_f, sizes drawn in box-normalised units (|.| / h)."""
    step = np.zeros(2)
    if g is not None:
        step -= _log_uniform(rng, 1e-3, 0.5) * g / np.linalg.norm(g / h)
    for nf in normals:
        step += _log_uniform(rng, 1e-3, 0.3) * nf * h
    return u_star + step


def _in_slack_box(u: np.ndarray, lo: np.ndarray, hi: np.ndarray, h: np.ndarray) -> bool:
    return bool(np.all(u >= lo - 0.2 * h) and np.all(u <= hi + 0.2 * h))


def _face_point(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, corner: bool):
    """A random point on a box side (or a corner) and the outward normals of its faces."""
    u = rng.uniform(lo, hi)
    normals = []
    coords = [0, 1] if corner else [int(rng.choice([0, 1], p=[0.35, 0.65]))]
    for j in coords:
        side = int(rng.integers(2))
        u[j] = hi[j] if side else lo[j]
        nf = np.zeros(2)
        nf[j] = 1.0 if side else -1.0
        normals.append(nf)
    return u, normals


def _faces_at(u: np.ndarray, lo: np.ndarray, hi: np.ndarray, h: np.ndarray) -> list[np.ndarray]:
    normals = []
    for j in range(2):
        for bound, sign in ((lo[j], -1.0), (hi[j], 1.0)):
            if abs(u[j] - bound) <= 1e-12 * h[j]:
                nf = np.zeros(2)
                nf[j] = sign
                normals.append(nf)
    return normals


def _try_instance(rng: np.random.Generator, kind: str):
    """One draw of ``kind``; returns ``(QPInstance, InstanceInfo)`` or None to re-draw."""
    n = _draw_n(rng)
    eps = _draw_eps(rng)
    lo, hi = _draw_box(rng)
    h = (hi - lo) / 2.0
    A, b0 = _draw_rows(rng, n, h)
    scale = instance_scale(A, lo, hi)
    m_star = float("nan")

    def shifted(u: np.ndarray, level: float) -> np.ndarray:
        """b so that CVaR(A u + b) = level (translation equivariance)."""
        return b0 - cvar_by_sorting(A @ u + b0, eps) + level

    cvar_active = False
    if kind == "inactive":
        u_star = rng.uniform(lo, hi)
        b = shifted(u_star, _log_uniform(rng, 1e-3, 0.3) * scale)
        u_nom = u_star.copy()
        normals = []
    elif kind == "active":
        u_star = rng.uniform(lo + 0.02 * h, hi - 0.02 * h)
        b = shifted(u_star, 0.0)
        _, g = tail_supergradient(A, b, eps, u_star)
        u_nom = _cone_nom(rng, u_star, g, [], h)
        normals, cvar_active = [], True
    elif kind == "box_active":
        u_star, normals = _face_point(rng, lo, hi, corner=rng.uniform() < 0.2)
        if rng.uniform() < 0.4:  # constraint slack at the face point: u* = clip(u_nom)
            b = shifted(u_star, _log_uniform(rng, 1e-3, 0.3) * scale)
            u_nom = _cone_nom(rng, u_star, None, normals, h)
        else:
            b = shifted(u_star, 0.0)
            _, g = tail_supergradient(A, b, eps, u_star)
            u_nom = _cone_nom(rng, u_star, g, normals, h)
            cvar_active = True
    elif kind == "near_infeasible":
        m0, u_top = max_cvar_over_box(A, b0, eps, lo, hi)
        u_top = np.where(np.abs(u_top - lo) <= 1e-12 * h, lo, u_top)
        u_top = np.where(np.abs(u_top - hi) <= 1e-12 * h, hi, u_top)
        level = _log_uniform(rng, 1e-3, 1e-2) * scale
        b1 = b0 + (level - m0)
        m_star = level
        faces = _faces_at(u_top, lo, hi, h)
        direction = rng.normal(size=2) * h
        if faces and rng.uniform() < 0.5:  # walk along a side through the maximiser
            nf = faces[int(rng.integers(len(faces)))]
            direction -= (direction @ nf) * nf
        elif faces:  # walk into the box
            for nf in faces:
                direction -= max(0.0, direction @ nf) * nf * 1.5
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hi = np.where(direction > 0, (hi - u_top) / direction, (lo - u_top) / direction)
        t_max = float(np.min(np.where(np.isfinite(t_hi) & (t_hi >= 0), t_hi, np.inf)))
        if not np.isfinite(t_max) or t_max <= 0:
            return None

        def level_at(t: float) -> float:
            return cvar_by_sorting(A @ np.clip(u_top + t * direction, lo, hi) + b1, eps)

        if level_at(t_max) >= 0.0:
            return None  # the feasible set reaches the box here: re-draw
        t_lo, t_up = 0.0, t_max
        for _ in range(80):
            mid = 0.5 * (t_lo + t_up)
            t_lo, t_up = (mid, t_up) if level_at(mid) >= 0.0 else (t_lo, mid)
        u_star = np.clip(u_top + t_lo * direction, lo, hi)
        # re-shift by the (tiny) bisection residual so that CVaR(u*) = 0 up to rounding
        correction = cvar_by_sorting(A @ u_star + b1, eps)
        b = b1 - correction
        m_star -= correction
        normals = _faces_at(u_star, lo, hi, h)
        _, g = tail_supergradient(A, b, eps, u_star)
        u_nom = _cone_nom(rng, u_star, g, normals, h)
        cvar_active = True
    elif kind == "infeasible":
        m0, u_top = max_cvar_over_box(A, b0, eps, lo, hi)
        level = -_log_uniform(rng, 1e-3, 0.3) * scale
        b = b0 + (level - m0)
        m_star = level
        u_star = u_top
        u_nom = rng.uniform(lo - 0.1 * h, hi + 0.1 * h)
        normals = _faces_at(u_star, lo, hi, h)
    else:
        raise ValueError(f"unknown kind {kind!r}; expected one of {KINDS}")

    if not _in_slack_box(u_nom, lo, hi, h):
        return None
    cvar_ref = cvar_by_sorting(A @ u_star + b, eps)
    if kind == "active" and not cvar_by_sorting(A @ u_nom + b, eps) < 0.0:
        return None
    if kind == "box_active" and np.all(np.isclose(u_nom, u_star, rtol=0, atol=1e-12)):
        return None
    inst = QPInstance(A, b, u_nom, float(eps), lo, hi, kind)
    info = InstanceInfo(scale, u_star, m_star, cvar_ref, len(normals), cvar_active)
    return inst, info


def _freeze(x):
    if isinstance(x, np.ndarray):
        x = np.array(x, dtype=float)
        x.flags.writeable = False
    return x


@functools.lru_cache(maxsize=4)
def _corpus(seed: int, n: int) -> tuple:
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i])
        kind = KINDS[i % len(KINDS)]
        for _ in range(200):
            drawn = _try_instance(rng, kind)
            if drawn is not None:
                break
        else:  # pragma: no cover
            raise RuntimeError(f"could not draw a {kind!r} instance (seed {seed}, index {i})")
        inst, info = drawn
        out.append(
            (
                QPInstance(*(_freeze(x) for x in inst)),
                InstanceInfo(*(_freeze(x) for x in info)),
            )
        )
    return tuple(out)


def make_corpus_with_info(seed: int = 0, n: int = 2000) -> list[tuple[QPInstance, InstanceInfo]]:
    """``(QPInstance, InstanceInfo)`` pairs; instance i depends only on ``(seed, i)``.

    Kinds cycle through ``KINDS`` (equal shares). Arrays are read-only (the result is cached).
    """
    return list(_corpus(int(seed), int(n)))


def make_corpus(seed: int = 0, n: int = 2000) -> list[QPInstance]:
    """``n`` filter instances, the five ``KINDS`` in equal shares, deterministic from ``seed``.

    N from 1 to 400 (1, 2, 3, 7 and other small N; about half near 100), eps log-uniform in
    [0.01, 0.5] (plus 0.05, 0.1, 0.2), bicycle-like rows (acceleration coefficient O(1),
    steering coefficient O(5-30), a common row plus correlated sample noise), box
    (-6, -0.5)..(3, 0.5) or a scaled copy, u_nom inside or up to 20% of the half-width outside.
    """
    return [inst for inst, _ in _corpus(int(seed), int(n))]


# ------------------------------------------------------------------------------------------
# K constraints (one CVaR constraint per obstacle)
# ------------------------------------------------------------------------------------------
#
# ``min 1/2 ||u - u_nom||^2 s.t. CVaR_eps(A_k u + b_k) >= 0 (k = 1..K), u in box``, the feasible
# set the intersection of K concave constraint sets. The kinds, with exact references by the same
# optimality argument as above (KKT: u_nom - u* = -sum_j t_j g_j + sum_f s_f n_f, t, s >= 0, g_j
# a supergradient of CVaR_j at u*, only the active constraints and faces take part):
#
# * ``inactive``: every CVaR_k(u_nom) > 0, u_nom in the box;
# * ``active``: one constraint active at an interior u*, the others slack there;
# * ``two_active``: two constraints active at an interior u* (a vertex of the feasible set);
# * ``box_active``: u* on a box side or corner, one constraint active (or all slack);
# * ``near_infeasible``: max_box min_k CVaR_k in [1e-3, 1e-2] x scale; u* on the boundary of the
#   small feasible set, where the smallest CVaR is 0;
# * ``infeasible``: max_box min_k CVaR_k in [-0.3, -1e-3] x scale; the reference is the LP
#   maximiser of the smallest CVaR and its value.
#
# Translation: shifting every b_k by the same c shifts min_k CVaR_k by c, so m* is set exactly.

K_KINDS = ("inactive", "active", "two_active", "box_active", "near_infeasible", "infeasible")
K_FEASIBLE_KINDS = K_KINDS[:5]


class KInstance(NamedTuple):
    """K constraints: ``A`` (K, N, 2), ``b`` (K, N), ``u_nom`` (2,), ``eps``, box, kind."""

    A: np.ndarray
    b: np.ndarray
    u_nom: np.ndarray
    eps: float
    u_min: np.ndarray
    u_max: np.ndarray
    kind: str


class KInfo(NamedTuple):
    """What the construction knows: ``scale`` (the largest ``instance_scale`` of the K sets),
    ``u_ref`` (exact solution for feasible kinds; the LP maximiser for ``infeasible``),
    ``m_star`` (max over the box of the smallest CVaR, where computed, else NaN), ``n_active``
    (constraints active at u_ref, by construction)."""

    scale: float
    u_ref: np.ndarray
    m_star: float
    n_active: int


def min_cvar(A: np.ndarray, b: np.ndarray, eps: float, u: np.ndarray) -> tuple[float, int]:
    """``min_k CVaR_k(A_k u + b_k)`` by sorting, and the k attaining it."""
    values = [cvar_by_sorting(A_k @ u + b_k, eps) for A_k, b_k in zip(A, b, strict=True)]
    k = int(np.argmin(values))
    return values[k], k


def max_min_cvar_over_box(A, b, eps, u_min, u_max) -> tuple[float, np.ndarray]:
    """``max_{u in box} min_k CVaR_k(u)`` by the LP (HiGHS); returns ``(value, u)``.

    Variables (u (2), t, gamma (K), s (K N)): ``max t s.t. t <= gamma_k - 1/(N eps) sum_n s_kn,
    s_kn >= gamma_k - (A_k u + b_k)_n, s >= 0``, box. ``value`` is the sorted smallest CVaR at the
    LP's (box-clipped) u.
    """
    A = np.asarray(A, float)
    b = np.asarray(b, float)
    k, n, m = A.shape
    nv = m + 1 + k + k * n
    cost = np.zeros(nv)
    cost[m] = -1.0
    rows = []
    # t - gamma_k + 1/(N eps) sum_n s_kn <= 0
    top = sp.lil_matrix((k, nv))
    for j in range(k):
        top[j, m] = 1.0
        top[j, m + 1 + j] = -1.0
        top[j, m + 1 + k + j * n : m + 1 + k + (j + 1) * n] = 1.0 / (n * eps)
    rows.append(top.tocsr())
    # gamma_k - A_kn u - s_kn <= b_kn
    gam = sp.kron(sp.identity(k), np.ones((n, 1)))
    rows.append(
        sp.hstack(
            [sp.csr_matrix(-A.reshape(k * n, m)), sp.csr_matrix((k * n, 1)), gam,
             -sp.identity(k * n)],
            format="csr",
        )  # fmt: skip
    )
    a_ub = sp.vstack(rows, format="csr")
    b_ub = np.concatenate([np.zeros(k), b.ravel()])
    bounds = [(lo, hi) for lo, hi in zip(u_min, u_max, strict=True)]
    bounds += [(None, None)] * (1 + k) + [(0, None)] * (k * n)
    res = linprog(
        cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs-ds",
        options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10},
    )  # fmt: skip
    if res.status != 0:  # pragma: no cover - always feasible and bounded
        raise RuntimeError(f"max_min_cvar_over_box: HiGHS failed: {res.message}")
    u = np.clip(res.x[:m], u_min, u_max)
    return min_cvar(A, b, eps, u)[0], u


def _draw_n_k(rng: np.random.Generator) -> int:
    return int(min(_draw_n(rng), 200))


def _try_k_instance(rng: np.random.Generator, kind: str, k: int):
    """One draw of ``kind`` with ``k`` constraints; ``(KInstance, KInfo)`` or None to re-draw."""
    n = _draw_n_k(rng)
    eps = _draw_eps(rng)
    lo, hi = _draw_box(rng)
    h = (hi - lo) / 2.0
    drawn = [_draw_rows(rng, n, h) for _ in range(k)]
    A = np.stack([a for a, _ in drawn])
    b0 = np.stack([b for _, b in drawn])
    scale = max(instance_scale(A_k, lo, hi) for A_k in A)
    m_star = float("nan")

    def shifted(u: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """b with CVaR_k(A_k u + b_k) = levels[k] for every k."""
        return np.stack(
            [b0[j] - cvar_by_sorting(A[j] @ u + b0[j], eps) + levels[j] for j in range(k)]
        )

    def slack_levels(active: list[int]) -> np.ndarray:
        levels = np.array([_log_uniform(rng, 1e-3, 0.3) * scale for _ in range(k)])
        levels[active] = 0.0
        return levels

    def supergrads(b: np.ndarray, u: np.ndarray, active: list[int]) -> list[np.ndarray]:
        return [tail_supergradient(A[j], b[j], eps, u)[1] for j in active]

    def nom(u_star, grads, normals):
        step = np.zeros(2)
        for g in grads:
            step -= _log_uniform(rng, 1e-3, 0.5) * g / np.linalg.norm(g / h)
        for nf in normals:
            step += _log_uniform(rng, 1e-3, 0.3) * nf * h
        return u_star + step

    n_active = 0
    if kind == "inactive":
        u_star = rng.uniform(lo, hi)
        b = shifted(u_star, slack_levels([]))
        u_nom = u_star.copy()
    elif kind in ("active", "two_active"):
        u_star = rng.uniform(lo + 0.02 * h, hi - 0.02 * h)
        active = [int(j) for j in rng.choice(k, size=1 if kind == "active" else 2, replace=False)]
        b = shifted(u_star, slack_levels(active))
        u_nom = nom(u_star, supergrads(b, u_star, active), [])
        n_active = len(active)
        if min_cvar(A, b, eps, u_nom)[0] >= 0.0:
            return None
    elif kind == "box_active":
        u_star, normals = _face_point(rng, lo, hi, corner=rng.uniform() < 0.2)
        active = [] if rng.uniform() < 0.4 else [int(rng.integers(k))]
        b = shifted(u_star, slack_levels(active))
        u_nom = nom(u_star, supergrads(b, u_star, active), normals)
        n_active = len(active)
        if np.all(np.isclose(u_nom, u_star, rtol=0, atol=1e-12)):
            return None
    elif kind == "near_infeasible":
        m0, u_top = max_min_cvar_over_box(A, b0, eps, lo, hi)
        level = _log_uniform(rng, 1e-3, 1e-2) * scale
        b1 = b0 + (level - m0)
        m_star = level
        direction = rng.normal(size=2) * h
        for nf in _faces_at(u_top, lo, hi, h):  # walk into the box
            direction -= max(0.0, direction @ nf) * nf * 1.5
        with np.errstate(divide="ignore", invalid="ignore"):
            t_hi = np.where(direction > 0, (hi - u_top) / direction, (lo - u_top) / direction)
        t_max = float(np.min(np.where(np.isfinite(t_hi) & (t_hi >= 0), t_hi, np.inf)))
        if not np.isfinite(t_max) or t_max <= 0:
            return None

        def level_at(t: float) -> float:
            return min_cvar(A, b1, eps, np.clip(u_top + t * direction, lo, hi))[0]

        if level_at(0.0) <= 0.0 or level_at(t_max) >= 0.0:
            return None
        t_lo, t_up = 0.0, t_max
        for _ in range(80):
            mid = 0.5 * (t_lo + t_up)
            t_lo, t_up = (mid, t_up) if level_at(mid) >= 0.0 else (t_lo, mid)
        u_star = np.clip(u_top + t_lo * direction, lo, hi)
        value, j = min_cvar(A, b1, eps, u_star)
        b = b1 - value  # the smallest CVaR at u* is 0 up to rounding
        m_star -= value
        values = [cvar_by_sorting(A[i] @ u_star + b[i], eps) for i in range(k)]
        if sorted(values)[1] < 1e-6 * scale:
            return None  # two constraints nearly tie at u*: re-draw (one active by construction)
        normals = _faces_at(u_star, lo, hi, h)
        u_nom = nom(u_star, supergrads(b, u_star, [j]), normals)
        n_active = 1
    elif kind == "infeasible":
        m0, u_top = max_min_cvar_over_box(A, b0, eps, lo, hi)
        level = -_log_uniform(rng, 1e-3, 0.3) * scale
        b = b0 + (level - m0)
        m_star = level
        u_star = u_top
        u_nom = rng.uniform(lo - 0.1 * h, hi + 0.1 * h)
    else:
        raise ValueError(f"unknown kind {kind!r}; expected one of {K_KINDS}")

    if not _in_slack_box(u_nom, lo, hi, h):
        return None
    inst = KInstance(A, b, u_nom, float(eps), lo, hi, kind)
    return inst, KInfo(scale, u_star, m_star, n_active)


@functools.lru_cache(maxsize=4)
def _k_corpus(seed: int, n: int) -> tuple:
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, 1_000_003, i])
        kind = K_KINDS[i % len(K_KINDS)]
        k = 2 + (i // len(K_KINDS)) % 3
        for _ in range(200):
            drawn = _try_k_instance(rng, kind, k)
            if drawn is not None:
                break
        else:  # pragma: no cover
            raise RuntimeError(f"could not draw a {kind!r} K instance (seed {seed}, index {i})")
        inst, info = drawn
        out.append((KInstance(*(_freeze(x) for x in inst)), KInfo(*(_freeze(x) for x in info))))
    return tuple(out)


def make_k_corpus(seed: int = 0, n: int = 1200) -> list[tuple[KInstance, KInfo]]:
    """``n`` filter instances with K = 2, 3, 4 CVaR constraints, ``(KInstance, KInfo)`` pairs.

    Kinds cycle through ``K_KINDS`` (equal shares) and K through 2, 3, 4 within each kind;
    instance i depends only on ``(seed, i)``. N from 1 to 200 (the draws of ``make_corpus``,
    capped), the same for the K constraints of an instance; eps and box as ``make_corpus``; each
    constraint's rows drawn independently (its own obstacle). Arrays are read-only (cached).
    """
    return list(_k_corpus(int(seed), int(n)))
