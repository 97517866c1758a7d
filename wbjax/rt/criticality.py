"""Criticality measures over trajectories (numpy, no JAX): TTC, PET and the minimum distance.

The batch path's twin is ``wbjax.criticality``; both follow these definitions.

**Time to collision (constant velocity).** At one instant, with relative position
``r = p_o - p_e`` and relative velocity ``w = v_o - v_e`` (obstacle minus ego), the two discs
touch when ``|r + w tau| = R`` (``R`` the sum of the radii, the collision distance). The TTC is
the smallest ``tau >= 0`` solving it: 0 if ``|r| <= R`` already, ``inf`` if the users never get
that close at their current velocities (``r . w >= 0``, or the closest approach
``|r|^2 - (r . w)^2 / |w|^2 > R^2``), else, with ``c = |r|^2 - R^2 > 0``, ``b = r . w < 0``
and ``disc = b^2 - |w|^2 c >= 0``::

    tau = c / (-b + sqrt(disc))          (= (-b - sqrt(disc)) / |w|^2, the first root)

``ttc_min`` is its minimum over the run's steps.

**Post-encroachment time.** For two users whose centre paths cross (piecewise-linear tracks
sampled at common times ``t``), the conflict point ``c`` is the first point of the ego's path that
lies on the obstacle's path (segment intersections, first along the ego's path; parallel or
collinear overlaps are not crossings). User ``i`` occupies ``c`` while its disc of radius
``r_i`` covers it: the time interval ``[in_i, out_i]`` around its passage through ``c``
(the motion between samples is linear, so the interval ends are roots of a quadratic). Then::

    PET = max(0, in_second - out_first)

the gap between the first user leaving the conflict point and the second reaching it. With
``r_i = 0`` it is ``|t_ego(c) - t_obstacle(c)|``. PET = 0 means both discs covered ``c`` at one
instant (a collision when ``r_e + r_o`` is the collision distance). Paths that do not cross have
no PET (NaN).

**Minimum distance**: the smallest centre distance over the samples, per obstacle (the MDP's
per-run figure).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "ttc",
    "ttc_min",
    "min_distance",
    "velocities",
    "Encroachment",
    "first_crossing",
    "pet",
]


def ttc(rel_pos: ArrayLike, rel_vel: ArrayLike, radius: ArrayLike) -> np.ndarray:
    """Constant-velocity time to collision (module docstring), elementwise over leading axes.

    Args:
        rel_pos: (..., 2) obstacle position minus ego position, m.
        rel_vel: (..., 2) obstacle velocity minus ego velocity, m/s.
        radius: collision distance R (sum of the radii), m; broadcasts against (...).

    Returns:
        (...) TTC in s: 0 when already within R, ``inf`` when the discs never meet.
    """
    r = np.asarray(rel_pos, float)
    w = np.asarray(rel_vel, float)
    R = np.asarray(radius, float)
    c = np.sum(r * r, axis=-1) - R**2
    b = np.sum(r * w, axis=-1)
    a = np.sum(w * w, axis=-1)
    disc = b * b - a * c
    meets = (b < 0) & (disc >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = c / (-b + np.sqrt(np.where(meets, disc, 0.0)))
    out = np.where(meets, tau, np.inf)
    return np.where(c <= 0, 0.0, out)


def velocities(positions: ArrayLike, dt: float) -> np.ndarray:
    """Velocities of a track sampled every ``dt``: forward differences, the last one repeated.

    Matches piecewise-linear motion between samples (the velocity over ``[t_k, t_k+1)``).

    Args:
        positions: (T, ..., 2), T >= 2.
    """
    p = np.asarray(positions, float)
    if p.shape[0] < 2:
        raise ValueError("need at least two samples for a velocity")
    v = np.diff(p, axis=0) / dt
    return np.concatenate([v, v[-1:]], axis=0)


def ttc_min(
    ego_pos: ArrayLike,
    ego_vel: ArrayLike,
    obs_pos: ArrayLike,
    obs_vel: ArrayLike,
    radius: ArrayLike,
) -> np.ndarray:
    """The smallest constant-velocity TTC over the steps, per obstacle.

    Args:
        ego_pos, ego_vel: (T, 2) the ego's position and velocity at each step.
        obs_pos, obs_vel: (T, K, 2) (or (T, 2) for one obstacle) the obstacles'.
        radius: collision distance per obstacle, scalar or (K,), m.

    Returns:
        (K,) (or a scalar for one obstacle) TTC minimum in s, ``inf`` if never on a collision
        course.
    """
    pe, ve = np.asarray(ego_pos, float), np.asarray(ego_vel, float)
    po, vo = np.asarray(obs_pos, float), np.asarray(obs_vel, float)
    one = po.ndim == 2
    if one:
        po, vo = po[:, None, :], vo[:, None, :]
    tau = ttc(po - pe[:, None, :], vo - ve[:, None, :], np.asarray(radius, float))
    out = np.min(tau, axis=0)
    return out[0] if one else out


def min_distance(ego_pos: ArrayLike, obs_pos: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """The smallest centre distance over the samples and its sample index, per obstacle.

    Args:
        ego_pos: (T, 2); obs_pos: (T, K, 2) or (T, 2).

    Returns:
        (distance, index), each (K,) (scalars for one obstacle).
    """
    pe = np.asarray(ego_pos, float)
    po = np.asarray(obs_pos, float)
    d = np.linalg.norm(po - (pe if po.ndim == 2 else pe[:, None, :]), axis=-1)
    k = np.argmin(d, axis=0)
    return np.take_along_axis(d, np.expand_dims(k, 0), 0)[0], k


class Encroachment(NamedTuple):
    """Post-encroachment figures of one ego/obstacle pair (NaN when the paths do not cross).

    Attributes:
        pet: post-encroachment time, s (module docstring).
        t_ego, t_obstacle: when each centre passes the conflict point, s.
        point: (2,) the conflict point, m.
    """

    pet: float
    t_ego: float
    t_obstacle: float
    point: np.ndarray


_NO_CROSSING = Encroachment(np.nan, np.nan, np.nan, np.full(2, np.nan))


def first_crossing(
    t: ArrayLike, ego_pos: ArrayLike, obs_pos: ArrayLike
) -> tuple[float, float, np.ndarray] | None:
    """The first point of the ego's path on the obstacle's path, and when each passes it.

    Segments ``[p_k, p_k+1]`` of both polylines are intersected exactly (``p + s d = q + u e``,
    ``s, u`` in [0, 1]); parallel segments never intersect. Among the intersections the one with
    the smallest ego time is taken, ties broken by the earliest obstacle time.

    Returns:
        ``(t_ego, t_obstacle, point)``, or None when the paths do not cross.
    """
    t = np.asarray(t, float)
    pe, po = np.asarray(ego_pos, float), np.asarray(obs_pos, float)
    p, d = pe[:-1, None, :], np.diff(pe, axis=0)[:, None, :]  # (T-1, 1, 2)
    q, e = po[None, :-1, :], np.diff(po, axis=0)[None, :, :]  # (1, T-1, 2)
    cross = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    qp = q - p
    ok = np.abs(cross) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (qp[..., 0] * e[..., 1] - qp[..., 1] * e[..., 0]) / cross
        u = (qp[..., 0] * d[..., 1] - qp[..., 1] * d[..., 0]) / cross
    hit = ok & (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1)
    if not hit.any():
        return None
    dt = np.diff(t)
    te = np.where(hit, t[:-1, None] + s * dt[:, None], np.inf)
    to = np.where(hit, t[None, :-1] + u * dt[None, :], np.inf)
    first = te == te.min()
    i, j = np.unravel_index(np.argmin(np.where(first, to, np.inf)), te.shape)
    point = pe[i] + s[i, j] * (pe[i + 1] - pe[i])
    return float(te[i, j]), float(to[i, j]), point


def _segment_roots(p0: np.ndarray, p1: np.ndarray, c: np.ndarray, r: float):
    """Fractions s in R where ``|p0 + s (p1 - p0) - c| = r`` (lower, upper); NaN if none."""
    d = p1 - p0
    f = p0 - c
    a = d @ d
    b = f @ d
    cc = f @ f - r * r
    disc = b * b - a * cc
    if a == 0 or disc < 0:
        return np.nan, np.nan
    sq = np.sqrt(disc)
    return (-b - sq) / a, (-b + sq) / a


def _occupancy(t: np.ndarray, pos: np.ndarray, c: np.ndarray, r: float, t_pass: float):
    """The interval ``[in, out]`` around ``t_pass`` during which the disc of radius r covers c.

    Linear motion between samples: the distance to c is convex on each segment, so the interval
    ends lie on the segment whose end sample (for ``out``) or start sample (for ``in``) is the
    first (last) sample outside the disc after (before) ``t_pass``; the track is held at its ends
    (an interval reaching the end of the track is cut there).
    """
    if r == 0:
        return t_pass, t_pass
    i = int(np.clip(np.searchsorted(t, t_pass, side="right") - 1, 0, len(t) - 2))
    dist = np.linalg.norm(pos - c, axis=1)
    outside = dist > r
    after = np.nonzero(outside[i + 1 :])[0]
    if after.size:
        m = i + after[0]  # segment m ends outside
        s = _segment_roots(pos[m], pos[m + 1], c, r)[1]
        out = t[m] + s * (t[m + 1] - t[m])
    else:
        out = t[-1]
    before = np.nonzero(outside[: i + 1])[0]
    if before.size:
        m = before[-1]  # segment m starts outside
        s = _segment_roots(pos[m], pos[m + 1], c, r)[0]
        inn = t[m] + s * (t[m + 1] - t[m])
    else:
        inn = t[0]
    return inn, out


def pet(
    t: ArrayLike,
    ego_pos: ArrayLike,
    obs_pos: ArrayLike,
    ego_radius: float = 0.0,
    obs_radius: float = 0.0,
) -> Encroachment:
    """Post-encroachment time of one ego/obstacle pair (module docstring).

    Args:
        t: (T,) increasing sample times, s, T >= 2.
        ego_pos, obs_pos: (T, 2) centre positions, m (linear motion between samples).
        ego_radius, obs_radius: the discs that occupy the conflict point, m (0: the centres).

    Returns:
        :class:`Encroachment` (all NaN when the paths do not cross).
    """
    t = np.asarray(t, float)
    pe, po = np.asarray(ego_pos, float), np.asarray(obs_pos, float)
    if t.ndim != 1 or len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("t must be increasing with at least two samples")
    found = first_crossing(t, pe, po)
    if found is None:
        return _NO_CROSSING
    te, to, c = found
    e_in, e_out = _occupancy(t, pe, c, float(ego_radius), te)
    o_in, o_out = _occupancy(t, po, c, float(obs_radius), to)
    gap = max(o_in - e_out, e_in - o_out, 0.0)
    return Encroachment(float(gap), te, to, c)
