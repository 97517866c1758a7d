"""The obstacle tracker in numpy (no JAX): the vehicle controller's and the IPOPT reference's.

The constant-velocity Kalman filter of :mod:`wbjax.tracker` (its JAX twin, whose docstring has
the equations), written for irregular message times: a :class:`Track` carries its time ``t``
and :func:`track_update` predicts from it to the measurement's time in one step (``F(a) F(b) =
F(a + b)`` and the white-noise ``Q`` composes exactly, so this equals the JAX twin's one period
at a time; tested). State ``x = (px, py, vx, vy)``, covariance ``P`` (4, 4).

:func:`compensate` is the latency compensation of :func:`wbjax.tracker.compensate`: readings of
age ``a`` moved to now with the track's velocity, ``z + a v``, their covariances inflated by
``a^2 P_vv + q a^3/3 I``, from the track predicted to now (no track: ``v = 0``,
``P_vv = v0_std^2 I``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["Track", "track_update", "track_predict", "track_prior", "compensate"]


class Track(NamedTuple):
    """Constant-velocity track: ``x = (px, py, vx, vy)``, covariance ``P`` (4, 4), time ``t``."""

    x: np.ndarray
    P: np.ndarray
    t: float


def track_update(track: Track | None, z, R, t: float, accel_std: float, v0_std: float) -> Track:
    """Predict ``track`` to ``t`` and update with the position ``z`` (2,), noise ``R`` (2, 2).

    ``track=None`` starts a new one at ``(z, 0)`` with ``P = diag(R, v0_std^2 I)``.
    """
    z, R = np.asarray(z, float), np.asarray(R, float)
    if track is None:
        P = np.zeros((4, 4))
        P[:2, :2] = R
        P[2:, 2:] = v0_std**2 * np.eye(2)
        return Track(np.concatenate([z, [0.0, 0.0]]), P, float(t))
    dt = max(float(t) - track.t, 0.0)
    q = accel_std**2
    P = _predict_cov(track.P.tolist(), dt, q)
    x = track.x.tolist()
    x = [x[0] + dt * x[2], x[1] + dt * x[3], x[2], x[3]]
    # update with H = [I 0]: K = P H^T S^-1, S = P_pp + R (2 x 2, closed-form inverse);
    # x += K (z - x_p), P -= K P_p. (Python floats: numpy's per-call cost dominates at 4 x 4.)
    (r00, r01), (r10, r11) = R.tolist()
    s00, s01, s10, s11 = P[0][0] + r00, P[0][1] + r01, P[1][0] + r10, P[1][1] + r11
    det = s00 * s11 - s01 * s10
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    K = [(p[0] * i00 + p[1] * i10, p[0] * i01 + p[1] * i11) for p in P]
    e0, e1 = float(z[0]) - x[0], float(z[1]) - x[1]
    x = [xi + k0 * e0 + k1 * e1 for xi, (k0, k1) in zip(x, K, strict=True)]
    P = [[P[i][j] - K[i][0] * P[0][j] - K[i][1] * P[1][j] for j in range(4)] for i in range(4)]
    P = np.array(P)
    return Track(np.array(x), 0.5 * (P + P.T), float(t))


def track_predict(track: Track, t: float, accel_std: float) -> Track:
    """The track predicted to ``t`` (no measurement)."""
    dt = max(float(t) - track.t, 0.0)
    x = track.x
    x = np.array([x[0] + dt * x[2], x[1] + dt * x[3], x[2], x[3]])
    return Track(x, np.array(_predict_cov(track.P.tolist(), dt, accel_std**2)), float(t))


def track_prior(
    track: Track | None, t: float, accel_std: float, v0_std: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(v, P_vv)`` of the track predicted to ``t``; no track: ``(0, v0_std^2 I)``."""
    if track is None:
        return np.zeros(2), v0_std**2 * np.eye(2)
    pred = track_predict(track, t, accel_std)
    return pred.x[2:].copy(), pred.P[2:, 2:].copy()


def compensate(z, R, age, v, Pvv, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """Readings ``z`` (..., 2), covariances ``R`` (..., 2, 2), ages ``age`` (...,) moved to now:
    ``(z + a v, R + a^2 P_vv + q a^3/3 I)`` (module docstring)."""
    z, R, a = np.asarray(z, float), np.asarray(R, float), np.asarray(age, float)
    q = accel_std**2
    z_now = z + a[..., None] * np.asarray(v, float)
    R_now = R + a[..., None, None] ** 2 * np.asarray(Pvv, float)
    R_now = R_now + (q * a[..., None, None] ** 3 / 3) * np.eye(2)
    return z_now, R_now


def _predict_cov(P0: list, dt: float, q: float) -> list:
    """``F P F^T + Q`` (4 x 4 lists) for ``F = [[I, dt I], [0, I]]`` and the white-acceleration
    ``Q``, block by block: ``P_pp + dt (P_pv + P_vp) + dt^2 P_vv``, ``P_pv + dt P_vv``,
    ``P_vv``, plus ``q (dt^3/3, dt^2/2, dt)`` on the blocks' diagonals."""
    out = [[0.0] * 4 for _ in range(4)]
    for i in range(2):
        for j in range(2):
            pv, vp, vv = P0[i][j + 2], P0[i + 2][j], P0[i + 2][j + 2]
            out[i][j] = P0[i][j] + dt * (pv + P0[j][i + 2]) + dt * dt * vv
            out[i][j + 2] = pv + dt * vv
            out[i + 2][j] = vp + dt * vv
            out[i + 2][j + 2] = vv
    for i in range(2):
        out[i][i] += q * dt**3 / 3
        out[i][i + 2] += q * dt**2 / 2
        out[i + 2][i] += q * dt**2 / 2
        out[i + 2][i + 2] += q * dt
    return out
