"""Line-of-sight visibility (numpy): which obstacles a sensor can see, step by step.

An obstacle is visible at a step when the straight segment from the sensor to the obstacle's
centre meets no other shape present at that step: the outlines (polygons) and discs of the
other road users, and static obstacles. A segment is blocked by a polygon when it crosses one of
its edges properly or has an end point strictly inside it; by a disc when it comes closer to the
centre than the radius. Touching a shape (grazing an edge or a vertex, tangent to a disc) does not
block: the sensor sees past the corner. Visibility is for one sensor point; a target standing
inside another shape (a pedestrian beside a van, overlapping its outline) counts as hidden.

:func:`visibility` works on whole runs at once, arrays over (steps, targets, blockers, vertices);
:func:`windows` turns a per-step mask into the time windows of a scenario file, padded by half a
step on each side so that reading them back with any comparison of the bounds (``<`` or ``<=``)
selects exactly the visible steps (:func:`mask_from_windows`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "points_inside",
    "segment_blocked_by_polygon",
    "segment_blocked_by_disc",
    "visibility",
    "windows",
    "mask_from_windows",
]


def _orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """z of (b - a) x (c - a): > 0 when c is left of a->b."""
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        c[..., 0] - a[..., 0]
    )


def points_inside(point: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Strictly-inside test (crossing number) of ``point`` (..., 2) in ``poly`` (..., V, 2).

    Points on the boundary may go either way; the segment test treats boundary contact through
    the proper-crossing rule instead.
    """
    p = point[..., None, :]
    a = poly
    b = np.roll(poly, -1, axis=-2)
    straddle = (a[..., 1] > p[..., 1]) != (b[..., 1] > p[..., 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[..., 0] + (p[..., 1] - a[..., 1]) * (b[..., 0] - a[..., 0]) / (
            b[..., 1] - a[..., 1]
        )
    hits = straddle & (p[..., 0] < x_at)
    return (np.sum(hits, axis=-1) % 2) == 1


def segment_blocked_by_polygon(a: ArrayLike, b: ArrayLike, poly: ArrayLike) -> np.ndarray:
    """Does the segment a->b pass through the polygon's interior? Broadcasts over leading axes.

    Args:
        a, b: (..., 2) segment ends.
        poly: (..., V, 2) simple polygon (either orientation; a repeated last vertex is allowed,
            so outlines with fewer vertices can be padded).
    """
    a, b, poly = (np.asarray(x, float) for x in (a, b, poly))
    c = poly
    d = np.roll(poly, -1, axis=-2)
    A, B = a[..., None, :], b[..., None, :]
    o1, o2 = _orient(A, B, c), _orient(A, B, d)
    o3, o4 = _orient(c, d, A), _orient(c, d, B)
    crosses = (o1 * o2 < 0) & (o3 * o4 < 0)
    return np.any(crosses, axis=-1) | points_inside(a, poly) | points_inside(b, poly)


def segment_blocked_by_disc(
    a: ArrayLike, b: ArrayLike, centre: ArrayLike, radius: ArrayLike
) -> np.ndarray:
    """Does the segment a->b come closer than ``radius`` to ``centre``? Broadcasts."""
    a, b, c = (np.asarray(x, float) for x in (a, b, centre))
    d = b - a
    dd = np.sum(d * d, axis=-1)
    s = np.clip(np.sum((c - a) * d, axis=-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    closest = a + s[..., None] * d
    return np.linalg.norm(c - closest, axis=-1) < np.asarray(radius, float)


def visibility(
    sensor: ArrayLike,
    targets: ArrayLike,
    polygons: ArrayLike | None = None,
    polygon_owner: ArrayLike | None = None,
    polygon_present: ArrayLike | None = None,
    discs: ArrayLike | None = None,
    disc_owner: ArrayLike | None = None,
    disc_present: ArrayLike | None = None,
) -> np.ndarray:
    """Per step and target: is the line of sight from the sensor to the target clear?

    Args:
        sensor: (T, 2) sensor position at each step.
        targets: (T, K, 2) the targets' centres.
        polygons: (T, M, V, 2) blocking outlines (static obstacles repeated over T).
        polygon_owner: (M,) index of the target each outline belongs to (it never hides its own
            target), -1 for shapes that belong to no target (static obstacles).
        polygon_present: (T, M) bool, the outline exists at that step (default: always).
        discs: (T, D, 3) blocking discs (x, y, radius), with ``disc_owner`` (D,) and
            ``disc_present`` (T, D) as for polygons.

    Returns:
        (T, K) bool.
    """
    s = np.asarray(sensor, float)
    tg = np.asarray(targets, float)
    T, K = tg.shape[:2]
    blocked = np.zeros((T, K), bool)
    ends_a = np.broadcast_to(s[:, None, :], (T, K, 2))
    if polygons is not None and np.asarray(polygons).size:
        P = np.asarray(polygons, float)
        owner = np.asarray(polygon_owner, int)
        present = np.ones(P.shape[:2], bool) if polygon_present is None else polygon_present
        hit = segment_blocked_by_polygon(
            ends_a[:, :, None, :], tg[:, :, None, :], P[:, None, :, :, :]
        )  # (T, K, M)
        hit &= np.asarray(present, bool)[:, None, :]
        hit &= owner[None, None, :] != np.arange(K)[None, :, None]
        blocked |= hit.any(axis=-1)
    if discs is not None and np.asarray(discs).size:
        D = np.asarray(discs, float)
        owner = np.asarray(disc_owner, int)
        present = np.ones(D.shape[:2], bool) if disc_present is None else disc_present
        hit = segment_blocked_by_disc(
            ends_a[:, :, None, :], tg[:, :, None, :], D[:, None, :, :2], D[:, None, :, 2]
        )
        hit &= np.asarray(present, bool)[:, None, :]
        hit &= owner[None, None, :] != np.arange(K)[None, :, None]
        blocked |= hit.any(axis=-1)
    return ~blocked


def windows(mask: ArrayLike, dt: float) -> list[list[float]]:
    """Time windows ``[[t0, t1], ...]`` of the runs of True in a per-step mask (step k at k dt).

    Each run of steps ``k0 .. k1`` becomes ``[max(0, (k0 - 1/2) dt), (k1 + 1/2) dt]``: the
    half-step padding keeps every bound between two steps, so the windows select the same steps
    whatever the reader's comparison (values rounded to 1e-9 s).
    """
    m = np.asarray(mask, bool)
    out = []
    k = 0
    n = len(m)
    while k < n:
        if m[k]:
            j = k
            while j + 1 < n and m[j + 1]:
                j += 1
            out.append([round(max(0.0, (k - 0.5) * dt), 9), round((j + 0.5) * dt, 9)])
            k = j + 1
        else:
            k += 1
    return out


def mask_from_windows(win: ArrayLike, n_steps: int, dt: float) -> np.ndarray:
    """Per-step mask (n_steps + 1,) of the windows: step k is in when ``t0 <= k dt <= t1``."""
    t = np.arange(n_steps + 1) * dt
    m = np.zeros(n_steps + 1, bool)
    for t0, t1 in win:
        m |= (t >= t0) & (t <= t1)
    return m
