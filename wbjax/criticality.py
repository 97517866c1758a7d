"""Criticality measures in JAX for the batch path: TTC, PET and the minimum distance.

The definitions are those of the numpy twin ``wbjax.rt.criticality`` (its module docstring):
constant-velocity time to collision ``tau = c / (-b + sqrt(b^2 - |w|^2 c))`` with
``c = |r|^2 - R^2``, ``b = r . w``; the post-encroachment time at the first crossing of the two
centre paths, ``PET = max(0, in_second - out_first)`` over the discs' occupancy intervals of the
conflict point; the minimum centre distance.

Everything is pure, jit/vmap-safe and written for one run (vmap over runs at the call site);
``ttc`` is the per-step function a ``lax.scan`` folds with ``jnp.minimum`` into ``ttc_min_s``.
Shapes are static (T, K); no NaN enters a gradient (``jnp.where`` guards every sqrt and divide).
Paths that never cross give a NaN PET, as in the numpy twin.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

Array = jax.Array

__all__ = [
    "ttc",
    "ttc_min",
    "min_distance",
    "Encroachment",
    "first_crossing",
    "pet",
    "RunCriticality",
    "run_criticality",
    "batch_criticality",
]


def ttc(rel_pos: ArrayLike, rel_vel: ArrayLike, radius: ArrayLike) -> Array:
    """Constant-velocity time to collision, elementwise over leading axes (``inf``: never).

    Args:
        rel_pos: (..., 2) obstacle minus ego position, m.
        rel_vel: (..., 2) obstacle minus ego velocity, m/s.
        radius: collision distance R, m (broadcasts against (...)).
    """
    r, w = jnp.asarray(rel_pos), jnp.asarray(rel_vel)
    R = jnp.asarray(radius, r.dtype)
    c = jnp.sum(r * r, axis=-1) - R**2
    b = jnp.sum(r * w, axis=-1)
    a = jnp.sum(w * w, axis=-1)
    disc = b * b - a * c
    meets = (b < 0) & (disc >= 0) & (c > 0)
    den = -b + jnp.sqrt(jnp.where(meets, disc, 1.0))
    tau = jnp.where(meets, c / jnp.where(meets, den, 1.0), jnp.inf)
    return jnp.where(c <= 0, jnp.zeros_like(tau), tau)


def ttc_min(
    ego_pos: ArrayLike, ego_vel: ArrayLike, obs_pos: ArrayLike, obs_vel: ArrayLike, radius
) -> Array:
    """The smallest TTC over the steps per obstacle: ego (T, 2), obstacles (T, K, 2) -> (K,)."""
    pe, ve = jnp.asarray(ego_pos), jnp.asarray(ego_vel)
    return jnp.min(ttc(obs_pos - pe[:, None, :], obs_vel - ve[:, None, :], radius), axis=0)


def min_distance(ego_pos: ArrayLike, obs_pos: ArrayLike) -> tuple[Array, Array]:
    """The smallest centre distance and its step per obstacle: (T, 2), (T, K, 2) -> (K,), (K,)."""
    d = jnp.linalg.norm(jnp.asarray(obs_pos) - jnp.asarray(ego_pos)[:, None, :], axis=-1)
    return jnp.min(d, axis=0), jnp.argmin(d, axis=0)


class Encroachment(NamedTuple):
    """PET figures of one pair (NaN when the paths do not cross): pet, t_ego, t_obstacle (s),
    point (2,) m, and ``crossed`` (bool)."""

    pet: Array
    t_ego: Array
    t_obstacle: Array
    point: Array
    crossed: Array


def first_crossing(t: Array, ego_pos: Array, obs_pos: Array):
    """First crossing of the two centre paths: ``(crossed, t_ego, t_obstacle, point, i, j)``.

    ``i``, ``j`` are the ego's and the obstacle's segment indices; the values are garbage (but
    finite) when ``crossed`` is False. Same rule as the numpy twin: smallest ego time, ties to the
    earliest obstacle time; parallel segments never intersect. O(T^2) segment pairs.
    """
    p, d = ego_pos[:-1, None, :], jnp.diff(ego_pos, axis=0)[:, None, :]
    q, e = obs_pos[None, :-1, :], jnp.diff(obs_pos, axis=0)[None, :, :]
    cross = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]
    qp = q - p
    ok = jnp.abs(cross) > 1e-12
    safe = jnp.where(ok, cross, 1.0)
    s = (qp[..., 0] * e[..., 1] - qp[..., 1] * e[..., 0]) / safe
    u = (qp[..., 0] * d[..., 1] - qp[..., 1] * d[..., 0]) / safe
    hit = ok & (s >= 0) & (s <= 1) & (u >= 0) & (u <= 1)
    dt = jnp.diff(t)
    te = jnp.where(hit, t[:-1, None] + s * dt[:, None], jnp.inf)
    to = jnp.where(hit, t[None, :-1] + u * dt[None, :], jnp.inf)
    first = te == jnp.min(te)
    flat = jnp.argmin(jnp.where(first, to, jnp.inf))
    i, j = jnp.unravel_index(flat, te.shape)
    crossed = jnp.any(hit)
    point = ego_pos[i] + s[i, j] * (ego_pos[i + 1] - ego_pos[i])
    return crossed, te[i, j], to[i, j], point, i, j


def _roots(p0, p1, c, r):
    """Lower and upper fractions s where ``|p0 + s (p1 - p0) - c| = r`` (clamped finite)."""
    d = p1 - p0
    f = p0 - c
    a = d @ d
    b = f @ d
    disc = b * b - a * (f @ f - r * r)
    good = (a > 0) & (disc >= 0)
    sq = jnp.sqrt(jnp.where(good, disc, 0.0))
    a_safe = jnp.where(good, a, 1.0)
    return jnp.where(good, (-b - sq) / a_safe, 0.0), jnp.where(good, (-b + sq) / a_safe, 1.0)


def _occupancy(t, pos, c, r, t_pass, seg):
    """``[in, out]`` around ``t_pass`` (on segment ``seg``) while the disc of radius r covers c."""
    n = t.shape[0]
    idx = jnp.arange(n)
    outside = jnp.linalg.norm(pos - c, axis=1) > r
    after = outside & (idx > seg)
    m_out = jnp.where(jnp.any(after), jnp.argmax(after) - 1, n - 2)
    s_out = _roots(pos[m_out], pos[m_out + 1], c, r)[1]
    out = jnp.where(jnp.any(after), t[m_out] + s_out * (t[m_out + 1] - t[m_out]), t[-1])
    before = outside & (idx <= seg)
    m_in = jnp.where(jnp.any(before), n - 1 - jnp.argmax(before[::-1]), 0)
    m_in = jnp.minimum(m_in, n - 2)
    s_in = _roots(pos[m_in], pos[m_in + 1], c, r)[0]
    inn = jnp.where(jnp.any(before), t[m_in] + s_in * (t[m_in + 1] - t[m_in]), t[0])
    point = r == 0
    return jnp.where(point, t_pass, inn), jnp.where(point, t_pass, out)


def pet(
    t: ArrayLike,
    ego_pos: ArrayLike,
    obs_pos: ArrayLike,
    ego_radius: ArrayLike = 0.0,
    obs_radius: ArrayLike = 0.0,
) -> Encroachment:
    """Post-encroachment time of one pair: t (T,), positions (T, 2); vmap over obstacles/runs."""
    t = jnp.asarray(t)
    pe, po = jnp.asarray(ego_pos, t.dtype), jnp.asarray(obs_pos, t.dtype)
    crossed, te, to, c, i, j = first_crossing(t, pe, po)
    e_in, e_out = _occupancy(t, pe, c, jnp.asarray(ego_radius, t.dtype), te, i)
    o_in, o_out = _occupancy(t, po, c, jnp.asarray(obs_radius, t.dtype), to, j)
    gap = jnp.maximum(jnp.maximum(o_in - e_out, e_in - o_out), 0.0)
    nan = jnp.asarray(jnp.nan, t.dtype)
    return Encroachment(
        pet=jnp.where(crossed, gap, nan),
        t_ego=jnp.where(crossed, te, nan),
        t_obstacle=jnp.where(crossed, to, nan),
        point=jnp.where(crossed, c, nan),
        crossed=crossed,
    )


class RunCriticality(NamedTuple):
    """The criticality figures of one closed-loop run, per obstacle (K,): ``ttc_min`` (s,
    ``inf``: never on a collision course) and ``pet`` (s, NaN: the paths do not cross)."""

    ttc_min: Array
    pet: Array


def run_criticality(
    dt: ArrayLike,
    path: ArrayLike,
    obs_pos: ArrayLike,
    obs_vel: ArrayLike,
    ego_radius: ArrayLike,
    obs_radius: ArrayLike,
) -> RunCriticality:
    """TTC minimum and PET of one run against each obstacle.

    The ego is the rollout's reference point (the rear-axle midpoint, ``path[:, :2]``) moving at
    ``v (cos psi, sin psi)`` (the kinematic bicycle's rear-axle velocity); the samples are the
    control grid ``t_k = k dt``, k = 0 .. T. TTC with the collision distance
    ``R = ego_radius + obs_radius_k`` (the run's contact distance), PET with the discs
    ``ego_radius`` and ``obs_radius_k`` occupying the conflict point.

    Args:
        dt: control period, s.
        path: (T + 1, 4) the AV's state (x, y, psi, v) at every step and at the end
            (``rollout.RolloutConfig.path``).
        obs_pos, obs_vel: (T + 1, K, 2) the obstacles' true positions and velocities.
        ego_radius: R_v, m; obs_radius: (K,) R_o,k, m.
    """
    path = jnp.asarray(path)
    dtype = path.dtype
    pe = path[:, :2]
    ve = path[:, 3:4] * jnp.stack([jnp.cos(path[:, 2]), jnp.sin(path[:, 2])], axis=-1)
    po, vo = jnp.asarray(obs_pos, dtype), jnp.asarray(obs_vel, dtype)
    r_e = jnp.asarray(ego_radius, dtype)
    r_o = jnp.asarray(obs_radius, dtype)
    t = jnp.arange(path.shape[0], dtype=dtype) * jnp.asarray(dt, dtype)
    tau = ttc_min(pe, ve, po, vo, r_e + r_o)
    gap = jax.vmap(lambda p, r: pet(t, pe, p, r_e, r).pet, in_axes=(1, 0))(po, r_o)
    return RunCriticality(tau, gap)


def batch_criticality(
    dt, paths, obs_pos, obs_vel, ego_radius, obs_radius, *, batch_size: int | None = None
) -> RunCriticality:
    """:func:`run_criticality` over a batch of paths (B, T + 1, 4) of one scenario: (B, K) each.

    PET's crossing search holds (T, T) segment pairs per obstacle, so the runs go through in
    groups of ``batch_size`` (default: about 4M pairs at a time) rather than all vmapped at once.
    """
    paths = jnp.asarray(paths)
    n_steps, n_obs = paths.shape[1], jnp.shape(obs_pos)[1]
    if batch_size is None:
        batch_size = max(1, min(paths.shape[0], 2**22 // (n_obs * n_steps * n_steps)))
    return _batch_criticality(
        jnp.asarray(dt, paths.dtype), paths, jnp.asarray(obs_pos), jnp.asarray(obs_vel),
        jnp.asarray(ego_radius), jnp.asarray(obs_radius), batch_size,
    )  # fmt: skip


@functools.partial(jax.jit, static_argnums=6)
def _batch_criticality(dt, paths, obs_pos, obs_vel, ego_radius, obs_radius, batch_size):
    def one(path):
        return run_criticality(dt, path, obs_pos, obs_vel, ego_radius, obs_radius)

    return jax.lax.map(one, paths, batch_size=batch_size)
