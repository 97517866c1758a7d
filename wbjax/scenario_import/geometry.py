"""Plane geometry for the importer (numpy): polylines, poses, shapes and their disc covers."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "arc_length",
    "merge_polylines",
    "point_at",
    "heading_at",
    "resample",
    "project",
    "distance_to_polyline",
    "unwrapped_heading",
    "curvature",
    "rotate",
    "Disc",
    "disc_cover",
]


def arc_length(poly: ArrayLike) -> np.ndarray:
    """(n,) cumulative arc length of an (n, 2) polyline, starting at 0."""
    p = np.asarray(poly, float)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def merge_polylines(parts: list[np.ndarray], tol: float = 1e-6) -> np.ndarray:
    """Concatenates polylines end to start, dropping repeated points (closer than ``tol``)."""
    pts: list[np.ndarray] = []
    for part in parts:
        for q in np.asarray(part, float):
            if not pts or np.linalg.norm(q - pts[-1]) > tol:
                pts.append(q)
    return np.asarray(pts)


def point_at(poly: ArrayLike, s: ArrayLike) -> np.ndarray:
    """Points at arc lengths ``s`` (clamped to the polyline), shape (..., 2)."""
    p = np.asarray(poly, float)
    cum = arc_length(p)
    s = np.clip(np.asarray(s, float), 0.0, cum[-1])
    return np.stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])], axis=-1)


def heading_at(poly: ArrayLike, s: ArrayLike) -> np.ndarray:
    """Heading (rad) of the segment that contains arc length ``s`` (the last one at the end)."""
    p = np.asarray(poly, float)
    cum = arc_length(p)
    seg = np.clip(np.searchsorted(cum, np.asarray(s, float), side="right") - 1, 0, len(p) - 2)
    d = p[seg + 1] - p[seg]
    return np.arctan2(d[..., 1], d[..., 0])


def resample(poly: ArrayLike, ds: float) -> np.ndarray:
    """Points every ``ds`` metres of arc length along the polyline, its end point included."""
    cum = arc_length(poly)
    n = max(1, math.ceil(cum[-1] / ds - 1e-9))
    return point_at(poly, np.linspace(0.0, cum[-1], n + 1))


def project(poly: ArrayLike, point: ArrayLike) -> tuple[float, float]:
    """Arc length of the polyline point closest to ``point``, and the distance to it."""
    p = np.asarray(poly, float)
    q = np.asarray(point, float)
    a, d = p[:-1], np.diff(p, axis=0)
    dd = np.sum(d * d, axis=1)
    s = np.clip(np.sum((q - a) * d, axis=1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    dist = np.linalg.norm(a + s[:, None] * d - q, axis=1)
    k = int(np.argmin(dist))
    return float(arc_length(p)[k] + s[k] * math.sqrt(dd[k])), float(dist[k])


def distance_to_polyline(poly: ArrayLike, points: ArrayLike) -> np.ndarray:
    """Distance of each of the (n, 2) points to the polyline (its segments)."""
    p = np.asarray(poly, float)
    q = np.asarray(points, float)[:, None, :]
    a, d = p[None, :-1], np.diff(p, axis=0)[None]
    dd = np.sum(d * d, axis=-1)
    s = np.clip(np.sum((q - a) * d, axis=-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return np.min(np.linalg.norm(a + s[..., None] * d - q, axis=-1), axis=1)


def unwrapped_heading(poly: ArrayLike) -> np.ndarray:
    """(n,) heading at each vertex (that of the following segment; the last repeats), unwrapped:
    continuous, so a route that turns through +-pi has no 2 pi jumps."""
    d = np.diff(np.asarray(poly, float), axis=0)
    psi = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return np.concatenate([psi, psi[-1:]])


def curvature(poly: ArrayLike) -> np.ndarray:
    """(n,) curvature d psi / ds at each vertex (central differences of the unwrapped heading)."""
    psi = unwrapped_heading(poly)[:-1]  # per segment
    cum = arc_length(poly)
    mid = 0.5 * (cum[:-1] + cum[1:])
    if len(psi) < 2:
        return np.zeros(len(cum))
    return np.interp(cum, mid, np.gradient(psi, mid))


def rotate(points: ArrayLike, psi: ArrayLike) -> np.ndarray:
    """Rotates body-frame points (..., V, 2) by psi (...), counter-clockwise."""
    p = np.asarray(points, float)
    c, s = np.cos(psi)[..., None], np.sin(psi)[..., None]
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], axis=-1)


class Disc(NamedTuple):
    """A disc in the obstacle's body frame: centre offset (x forward, y left) and radius, m."""

    x: float
    y: float
    radius: float


def disc_cover(
    outline: ArrayLike | None,
    circle: tuple[float, float, float] | None,
    *,
    single: bool = False,
    lateral_slack: float = 0.5,
    max_discs: int = 8,
) -> list[Disc]:
    """Discs covering a shape: one per equal section of its bounding box along its length.

    A circle is its own disc. Any other shape is replaced by its body-frame bounding box,
    length L (along the heading) and width W; it is cut into n equal sections of L / n x W,
    each covered by the disc that circumscribes it, radius ``sqrt((L / 2n)^2 + (W / 2)^2)``,
    centred on the box's axis. n is the smallest count whose lateral over-coverage
    ``radius - W / 2`` is at most ``lateral_slack`` (0.5 m: a 5 m x 1.8 m car gets 3 discs of
    1.23 m, a 2 m x 0.52 m bicycle 2 discs of 0.56 m), at most ``max_discs``; ``single``: one
    disc, ``radius = sqrt(L^2 + W^2) / 2`` (half the diagonal).

    Args:
        outline: (V, 2) body-frame outline (None for a circle).
        circle: (x, y, r) body-frame circle (None for an outline).
    """
    if circle is not None:
        return [Disc(float(circle[0]), float(circle[1]), float(circle[2]))]
    p = np.asarray(outline, float)
    x0, y0 = p.min(axis=0)
    x1, y1 = p.max(axis=0)
    L, W = x1 - x0, y1 - y0
    yc = 0.5 * (y0 + y1)
    if single:
        return [Disc(0.5 * (x0 + x1), yc, 0.5 * math.hypot(L, W))]
    n = 1
    while n < max_discs and math.hypot(L / (2 * n), W / 2) - W / 2 > lateral_slack:
        n += 1
    r = math.hypot(L / (2 * n), W / 2)
    return [Disc(x0 + (i + 0.5) * L / n, yc, r) for i in range(n)]
