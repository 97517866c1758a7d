"""Roads from a polyline centerline: arc length, resampling, unwrapped heading, curvature.

A centerline is a polyline ``P_0 .. P_{M-1}`` (metres, ENU). Its arc length at vertex i is
``S_i = sum_{j<i} |P_{j+1} - P_j|``; the point at arc length s on segment i (``S_i <= s <=
S_{i+1}``) is ``P_i + (s - S_i) d_i`` with ``d_i`` the segment's unit direction, exactly on the
polyline (:func:`point_at`; on an axis-aligned segment the arithmetic is exact).

Heading and curvature come from the polyline **resampled** every ``spacing`` metres of arc length
(:func:`make_road`, 0.5 m by default): at each sample ``s_j`` the heading is the direction of the
chord from ``point_at(s_j - w/2)`` to ``point_at(s_j + w/2)`` (``window`` w, 2 m by default,
clamped to the ends), unwrapped along s (no 2 pi jumps, so a road that turns through more than pi
keeps a continuous heading), and the curvature ``kappa_j = (psi_{j+1} - psi_{j-1}) / (s_{j+1} -
s_{j-1})`` (1/m, positive to the left; one-sided at the ends). Between samples both are linear in
s (:func:`heading_at`, :func:`curvature_at`). The chord averages the polyline over the window: a
circle drawn with points every w metres or closer gets a constant curvature 1/R (to O(w^2 / R^2));
a single corner of angle theta turns the heading over w metres, curvature theta / w there.

Everything here is numpy in a chosen float dtype (the rollout's float32, or float64), without JAX,
so the batch path and the vehicle path build the same reference.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "Road",
    "make_road",
    "point_at",
    "heading_at",
    "curvature_at",
    "project",
    "reference_arrays",
]


class Road(NamedTuple):
    """A polyline centerline with its resampled heading and curvature (float64 numpy).

    Attributes:
        vertices: (M, 2) the polyline, metres.
        cum: (M,) arc length at each vertex, ``cum[0] = 0``.
        directions: (M - 1, 2) unit direction of each segment.
        s: (J,) the resampling grid, ``0, spacing, ..., length``.
        psi: (J,) unwrapped heading at each sample, rad.
        kappa: (J,) curvature at each sample, 1/m.
    """

    vertices: np.ndarray
    cum: np.ndarray
    directions: np.ndarray
    s: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray

    @property
    def length(self) -> float:
        """Total arc length, metres."""
        return float(self.cum[-1])


def make_road(centerline, spacing: float = 0.5, window: float = 2.0) -> Road:
    """The :class:`Road` of a centerline polyline (module docstring).

    Args:
        centerline: (M, 2) points, M >= 2, no two consecutive points equal.
        spacing: resampling step for heading and curvature, metres.
        window: length of the chord that gives the heading, metres.

    Raises:
        ValueError: fewer than 2 points, a zero-length segment, or non-finite points.
    """
    P = np.asarray(centerline, dtype=float)
    if P.ndim != 2 or P.shape[1] != 2 or P.shape[0] < 2:
        raise ValueError(f"a centerline needs at least 2 points [x, y]; got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("centerline points must be finite")
    seg = np.diff(P, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    if np.any(lengths <= 0.0):
        i = int(np.argmin(lengths))
        raise ValueError(f"centerline points {i} and {i + 1} coincide (a zero-length segment)")
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    directions = seg / lengths[:, None]
    n = max(2, int(np.ceil(cum[-1] / spacing)) + 1)
    s = np.linspace(0.0, cum[-1], n)
    bare = Road(P, cum, directions, s, s, s)
    half = 0.5 * min(window, cum[-1])
    ahead = np.stack(point_at(bare, np.minimum(s + half, cum[-1])), axis=-1)
    behind = np.stack(point_at(bare, np.maximum(s - half, 0.0)), axis=-1)
    chord = ahead - behind
    psi = np.unwrap(np.arctan2(chord[:, 1], chord[:, 0]))
    kappa = np.gradient(psi, s)
    return Road(P, cum, directions, s, psi, kappa)


def _segment(road: Road, s: np.ndarray) -> np.ndarray:
    """Index of the segment holding arc length s (the last segment for s >= length)."""
    return np.clip(np.searchsorted(road.cum, s, side="right") - 1, 0, len(road.directions) - 1)


def point_at(road: Road, s, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` at arc length s (any shape), on the polyline, computed in ``dtype``:
    ``P_i + (s - S_i) d_i``. s beyond the ends extends the end segments."""
    s = np.asarray(s, dtype=dtype)
    i = _segment(road, s)
    p = road.vertices.astype(dtype)[i]
    d = road.directions.astype(dtype)[i]
    offset = s - road.cum.astype(dtype)[i]
    return p[..., 0] + offset * d[..., 0], p[..., 1] + offset * d[..., 1]


def _interp(road: Road, table: np.ndarray, s, dtype) -> np.ndarray:
    s = np.asarray(s, dtype=dtype)
    grid, values = road.s.astype(dtype), table.astype(dtype)
    j = np.clip(np.searchsorted(grid, s, side="right") - 1, 0, len(grid) - 2)
    w = (s - grid[j]) / (grid[j + 1] - grid[j])
    return values[j] + w * (values[j + 1] - values[j])


def heading_at(road: Road, s, dtype=np.float64) -> np.ndarray:
    """Unwrapped heading (rad) at arc length s, linear in s between samples."""
    return _interp(road, road.psi, s, dtype)


def curvature_at(road: Road, s, dtype=np.float64) -> np.ndarray:
    """Curvature (1/m, positive to the left) at arc length s, linear in s between samples."""
    return _interp(road, road.kappa, s, dtype)


def project(road: Road, point) -> tuple[float, float]:
    """Arc length of the polyline point nearest ``point`` (2,), and the distance to it (m)."""
    q = np.asarray(point, dtype=float)
    rel = q[None, :] - road.vertices[:-1]
    seg_len = np.diff(road.cum)
    t = np.clip(np.sum(rel * road.directions, axis=1), 0.0, seg_len)
    foot = road.vertices[:-1] + t[:, None] * road.directions
    dist = np.hypot(*(q[None, :] - foot).T)
    i = int(np.argmin(dist))
    return float(road.cum[i] + t[i]), float(dist[i])


def reference_arrays(road: Road, s0: float, speed: float, n: int, dt: float, dtype=np.float64):
    """The MPC's reference along the road at constant speed, on the MPC's grid: ``(x, y, psi,
    v)`` (n,) each, entry j the target for time ``t_j = (j + 1) dt`` at arc length ``s_j = s0 +
    speed t_j`` (:func:`point_at`, :func:`heading_at`), speed ``speed``; computed in ``dtype``.

    The one definition of both paths: the batch path's ``Scenario.reference``
    (``wbjax.scenario_build.to_scenario``) and the vehicle path's
    ``rt.mpc.TimedReference`` (``wbjax sil`` on a scenario file)."""
    dtype = np.dtype(dtype)
    t_ref = (np.arange(n, dtype=dtype) + 1) * dtype.type(dt)
    s = dtype.type(s0) + dtype.type(speed) * t_ref
    x, y = point_at(road, s, dtype)
    psi = heading_at(road, s, dtype)
    v = dtype.type(speed) * np.ones((n,), dtype)
    return x, y, psi, v
