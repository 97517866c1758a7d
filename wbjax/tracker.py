"""The obstacle tracker of the batch path (JAX), and the latency compensation that uses it.

A constant-velocity Kalman filter on the fused obstacle position, state ``x = (p, v)`` with
covariance blocks ``P_pp, P_pv, P_vv`` (2 x 2 each), stepped once per control period ``dt``:

* **predict**: ``F = [[I, dt I], [0, I]]`` and white-noise acceleration of intensity
  ``q = accel_std^2``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) I``::

      p <- p + dt v,  P_pp <- P_pp + dt (P_pv + P_pv^T) + dt^2 P_vv + q dt^3/3 I,
      P_pv <- P_pv + dt P_vv + q dt^2/2 I,  P_vv <- P_vv + q dt I;

* **update** with a measurement ``z ~ N(p, R)`` when one was made: ``S = P_pp + R``,
  ``K_p = P_pp S^-1``, ``K_v = P_pv^T S^-1``, ``p += K_p nu``, ``v += K_v nu`` (``nu = z - p``),
  ``P_pp -= K_p P_pp``, ``P_pv -= K_p P_pv``, ``P_vv -= K_v P_pv``. The first measurement
  starts the track at ``p = z, v = 0, P = diag(R, init_speed_std^2 I)``.

The numpy twin (``wbjax.rt.tracker``, used by the IPOPT reference and the vehicle controller)
predicts over the time since its last update instead of one period at a time: the same filter,
since ``F(a) F(b) = F(a + b)`` and the white-noise ``Q`` composes exactly (tested equal).

**Latency compensation** (:func:`compensate`): a reading of age ``a`` (now minus its generation
time) is predicted forward with the track's velocity and its covariance inflated by the
uncertainty of that prediction, the track's prior at the current time (``v``, ``P_vv``; before
the track starts ``v = 0``, ``P_vv = init_speed_std^2 I``)::

    z' = z + a v,        R' = R + a^2 P_vv + q a^3/3 I.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike, DTypeLike

from wbjax._small import inv2, mm, mv

Array = jax.Array

__all__ = ["Tracker", "init", "predict", "update", "step", "prior", "compensate"]


class Tracker(NamedTuple):
    """Constant-velocity Kalman filter state (module docstring)."""

    p: Array  # (2,)
    v: Array  # (2,)
    Ppp: Array  # (2, 2)
    Ppv: Array  # (2, 2)
    Pvv: Array  # (2, 2)
    ready: Array  # bool: started by a first measurement


def init(dtype: DTypeLike) -> Tracker:
    """A tracker that has not seen the obstacle yet (all zeros, ``ready = False``)."""
    z, Z = jnp.zeros((2,), dtype), jnp.zeros((2, 2), dtype)
    return Tracker(z, z, Z, Z, Z, jnp.asarray(False))


def predict(tr: Tracker, dt: float, accel_std: ArrayLike) -> Tracker:
    """The prior one period ``dt`` later (module docstring)."""
    dtype = tr.p.dtype
    eye = jnp.eye(2, dtype=dtype)
    q = jnp.asarray(accel_std, dtype) ** 2
    Ppp = tr.Ppp + dt * (tr.Ppv + tr.Ppv.T) + dt**2 * tr.Pvv + q * dt**3 / 3 * eye
    Ppv = tr.Ppv + dt * tr.Pvv + q * dt**2 / 2 * eye
    Pvv = tr.Pvv + q * dt * eye
    p = tr.p + dt * tr.v
    return Tracker(p, tr.v, Ppp, Ppv, Pvv, tr.ready)


def update(pred: Tracker, z: Array, R: Array, seen: Array, init_speed_std: ArrayLike) -> Tracker:
    """The posterior from the prior ``pred`` and the measurement ``z ~ N(p, R)`` if ``seen``
    (the first one starts the track; unseen: the prior)."""
    dtype = z.dtype
    eye = jnp.eye(2, dtype=dtype)
    S_inv = inv2(pred.Ppp + R)
    Kp, Kv = mm(pred.Ppp, S_inv), mm(pred.Ppv.T, S_inv)
    nu = z - pred.p
    upd = Tracker(
        p=pred.p + mv(Kp, nu),
        v=pred.v + mv(Kv, nu),
        Ppp=pred.Ppp - mm(Kp, pred.Ppp),
        Ppv=pred.Ppv - mm(Kp, pred.Ppv),
        Pvv=pred.Pvv - mm(Kv, pred.Ppv),
        ready=jnp.asarray(True),
    )
    v0 = jnp.asarray(init_speed_std, dtype) ** 2 * eye
    first = Tracker(z, jnp.zeros_like(z), R, jnp.zeros_like(R), v0, jnp.asarray(True))
    pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(a, x, y), *b)  # noqa: E731
    return pick(seen & pred.ready, (upd, pick(seen, (first, pred))))


def step(
    tr: Tracker,
    z: Array,
    R: Array,
    seen: Array,
    dt: float,
    accel_std: ArrayLike,
    init_speed_std: ArrayLike,
) -> Tracker:
    """One period: :func:`predict`, then :func:`update` with ``z`` if ``seen``."""
    return update(predict(tr, dt, accel_std), z, R, seen, init_speed_std)


def prior(pred: Tracker, init_speed_std: ArrayLike) -> tuple[Array, Array]:
    """``(v, P_vv)`` of the prior ``pred`` for :func:`compensate`; before the track starts,
    ``(0, init_speed_std^2 I)``."""
    dtype = pred.v.dtype
    v0 = jnp.asarray(init_speed_std, dtype) ** 2 * jnp.eye(2, dtype=dtype)
    return jnp.where(pred.ready, pred.v, 0.0), jnp.where(pred.ready, pred.Pvv, v0)


def compensate(
    z: Array, R: Array, age: Array, v: Array, Pvv: Array, accel_std: ArrayLike
) -> tuple[Array, Array]:
    """Readings ``z`` (..., 2) with covariances ``R`` (..., 2, 2) and ages ``age`` (...,),
    predicted to now: ``(z + a v, R + a^2 P_vv + q a^3/3 I)`` (module docstring)."""
    dtype = z.dtype
    q = jnp.asarray(accel_std, dtype) ** 2
    a = age[..., None]
    z_now = z + a * v
    eye = jnp.eye(2, dtype=dtype)
    R_now = R + a[..., None] ** 2 * Pvv + (q * a[..., None] ** 3 / 3) * eye
    return z_now, R_now
