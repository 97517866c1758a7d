"""Golden outputs of the Gaussian-CVaR filter with K > 1 constraints, made with main's code before
its batching rule (issue 20), so that ``tests/test_gauss_cbf.py`` and ``tests/test_rollout_k.py``
can show that the rule gives the same bits.

Made with (main at commit 2a8f8d9, its package exported beside the worktree)::

    git archive 2a8f8d9 wbjax | tar -x -C /tmp/golden-2a8f8d9
    cd tests && PYTHONPATH=/tmp/golden-2a8f8d9 ../.venv/bin/python data/make_gauss_k_golden.py

It writes ``tests/data/gauss_k_golden.npz``:

* ``k{K}_in_{mean,cov,u,eps,active}``: the instances of :func:`instances` for K = 3 and 9 (random
  scenes of K obstacles, some constraints switched off, and adversarial ones: every constraint
  the same, zero covariances, a violated-everywhere constraint, a thin strip between two
  near-antiparallel rows, obstacles within a few metres, u_nom outside the box or on a corner);
* ``k{K}_{dtype}_{field}``: every ``QPSolution`` field of ``jit(vmap(solve_gaussian_cvar))`` on
  them, float64 for both K and float32 for K = 9, and with one Kelley step (``iters=1``:
  the Newton polish finishes most solves) for K = 9 (``k9_short64_*``); and ``jit`` without
  vmap, one instance at a time, on :data:`ONE_ROWS` (``k{K}_one64_*``: XLA orders some
  floating-point sums by the batch's shape, so an instance alone need not give the batch's bits);
* ``loop/{case}/{part}/{field}``: every field of the K = 2 closed loop of ``WB-Gauss-CBF`` in
  ``tests/test_rollout_k.py``'s ``both`` and ``swapped`` cases (its fixture ``k2``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from wbjax import gauss_cbf, rollout, scenarios  # noqa: E402
from wbjax.rt.cbf import BarrierParams  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from make_k_rollout_golden import CONFIG, N_RUNS, TIMING, cases  # noqa: E402

LO, HI = np.array([-6.0, -0.5]), np.array([3.0, 0.5])
KS = (3, 9)
N_RANDOM = 48
FIELDS = ("u", "gamma", "cvar", "feasible", "converged", "iters", "residual")
SHORT = gauss_cbf.GaussOptions(iters=1)
ONE_ROWS = tuple(range(0, 63, 7))  # the instances also solved one at a time (jit, no vmap)


def _moments(o, v_o, psi, v, gps_std, S, u_nom):
    params = BarrierParams(*(jnp.asarray(x, jnp.float64) for x in BarrierParams()))
    return gauss_cbf.barrier_moments(
        jnp.zeros(2), gps_std, o, S, psi, v, v_o, params, jnp.asarray(2.7), u_nom[1]
    )


_MOMENTS = jax.jit(jax.vmap(_moments, in_axes=(0, 0, None, None, None, 0, None)))


def _scene(rng, k, near=False):
    """K obstacles around one AV (as tests/test_gauss_cbf.py's ``_case``), their row moments."""
    d = rng.uniform(1.5, 4.0, k) if near else rng.uniform(6.5, 25.0, k)
    ang = rng.uniform(-1.2, 1.2, k)
    o = np.stack([d * np.cos(ang), d * np.sin(ang)], axis=1)
    heading = rng.uniform(-np.pi, np.pi, k)
    speed = rng.uniform(0.0, 6.0, k)
    v_o = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    S = np.stack([np.diag(rng.uniform(0.01, 0.3, 2) ** 2) for _ in range(k)])
    psi, v = rng.uniform(-0.3, 0.3), rng.uniform(2.0, 10.0)
    gps_std = np.full(2, rng.choice([0.1, 0.5, 1.0]))
    u_nom = np.array([rng.uniform(-6.0, 3.0), rng.uniform(-0.5, 0.5)])
    m, c = _MOMENTS(o, v_o, psi, v, gps_std, S, u_nom)
    return np.asarray(m), np.asarray(c), u_nom


def instances(k: int, seed: int = 20) -> dict:
    """Random and adversarial K-constraint instances (module doc), as stacked arrays."""
    rng = np.random.default_rng(seed + k)
    rows = []

    def add(m, c, u, eps, active=None):
        act = np.ones(k, bool) if active is None else np.asarray(active, bool)
        rows.append((m, c, np.asarray(u, float), float(eps), act))

    eps_set = (0.01, 0.05, 0.2, 0.5)
    for i in range(N_RANDOM):
        m, c, u = _scene(rng, k, near=i % 6 == 5)
        active = rng.random(k) < 0.7 if i % 3 == 2 else None
        add(m, c, u, rng.choice(eps_set), active)
    m, c, u = _scene(rng, k)
    add(m, c, u, 0.05, np.zeros(k, bool))  # nothing active
    m, c, u = _scene(rng, k)
    add(np.repeat(m[:1], k, 0), np.repeat(c[:1], k, 0), u, 0.05)  # K copies of one constraint
    add(np.repeat(m[:1], k, 0), np.repeat(c[:1], k, 0), [-1.0, 0.2], 0.2)
    add(m, np.zeros_like(c), u, 0.05)  # zero covariances: sigma = 0
    bad = m.copy()
    bad[1] = (0.0, 0.0, -100.0)  # violated everywhere: infeasible
    add(bad, c, u, 0.05)
    strip = m.copy()
    strip[0] = (1.0, 0.0, 2.5)  # u0 >= -2.5
    strip[1] = (-1.0, 1e-7, -2.4)  # u0 <= -2.4 (near-antiparallel: a thin strip)
    zc = c.copy()
    zc[:2] = 0.0
    add(strip, zc, [1.0, 0.3], 0.05)
    add(strip, zc, [-2.45, 0.0], 0.05)
    strip[1, 2] = -2.6  # the strip closed: infeasible by 0.1
    add(strip, zc, [1.0, 0.3], 0.05)
    m, c, u = _scene(rng, k, near=True)
    for u in ([20.0, 5.0], [-30.0, -3.0], list(LO), list(HI), [LO[0], HI[1]]):
        add(m, c, u, 0.05)  # outside the box, on its corners
    for eps in (1e-3, 0.9):
        add(m, c, [1.0, 0.0], eps)
    return {
        f: np.stack([r[i] for r in rows])
        for i, f in enumerate(("mean", "cov", "u", "eps", "active"))
    }


def _one(options=gauss_cbf.DEFAULT_GAUSS):
    def one(m, c, u, e, a):
        return gauss_cbf.solve_gaussian_cvar(m, c, u, e, LO, HI, active=a, options=options)

    return one


def _args(data: dict, dtype) -> tuple:
    return (*(jnp.asarray(data[f], dtype) for f in ("mean", "cov", "u", "eps")),
            jnp.asarray(data["active"]))  # fmt: skip


def solve_batch(data: dict, dtype, options=gauss_cbf.DEFAULT_GAUSS):
    """``jit(vmap(solve_gaussian_cvar))`` on ``data`` in ``dtype`` (numpy fields)."""
    sol = jax.jit(jax.vmap(_one(options)))(*_args(data, dtype))
    return {f: np.asarray(v) for f, v in jax.device_get(sol)._asdict().items()}


def loop_cases() -> dict:
    """The K = 2 scenarios of tests/test_rollout_k.py's ``both`` and ``swapped`` cases."""
    a = cases()["iid2"]
    b = scenarios.paper_scenario(2, timing=TIMING, time_to_collision=2.6, side=-1.0,
                                 dtype=jnp.float64)  # fmt: skip

    def stack(*scens, ids=None):
        first = scens[0]
        k_form = first._replace(
            obstacle=jnp.stack([s.obstacle for s in scens], axis=1),
            obstacle_velocity=jnp.stack([s.obstacle_velocity for s in scens], axis=1),
            barrier=first.barrier._replace(
                clearance=jnp.stack([s.barrier.clearance for s in scens])
            ),
            visible=None,
            ids=None if ids is None else jnp.asarray(ids, jnp.int32),
        )
        return rollout.complete_obstacles(k_form)

    return {"both": stack(a, b), "swapped": stack(b, a, ids=[1, 0])}


def run_loop(scen) -> dict:
    """Every field of the K = 2 WB-Gauss-CBF loop (``part/field``)."""
    batch = rollout.batch_simulator(CONFIG)
    method = rollout.method("WB-Gauss-CBF", dtype=jnp.float64)
    keys = rollout.run_keys(0, N_RUNS)
    m, tr = jax.device_get(batch(scen, method, keys, rollout.DEFAULT_CONTROLLER_PARAMS))
    out = {}
    for part, tup in (("run", m.run), ("obstacles", m.obstacles), ("traj", tr)):
        for field, value in tup._asdict().items():
            if value is not None:
                out[f"{part}/{field}"] = np.asarray(value)
    return out


def main() -> None:
    out = {}
    for k in KS:
        data = instances(k)
        out.update({f"k{k}_in_{f}": v for f, v in data.items()})
        dtypes = (("64", jnp.float64),) + ((("32", jnp.float32),) if k == max(KS) else ())
        for tag, dtype in dtypes:
            sol = solve_batch(data, dtype)
            out.update({f"k{k}_{tag}_{f}": sol[f] for f in FIELDS})
        one = jax.jit(_one())  # one instance at a time (XLA orders some sums by the shape)
        sols = [jax.device_get(one(*(x[i] for x in _args(data, jnp.float64)))) for i in ONE_ROWS]
        for f in FIELDS:
            out[f"k{k}_one64_{f}"] = np.stack([np.asarray(getattr(x, f)) for x in sols])
        if k == max(KS):  # one Kelley step: the Newton polish finishes most feasible solves
            sol = solve_batch(data, jnp.float64, SHORT)
            out.update({f"k{k}_short64_{f}": sol[f] for f in FIELDS})
    for case, scen in loop_cases().items():
        out.update({f"loop/{case}/{key}": v for key, v in run_loop(scen).items()})
    path = HERE / "gauss_k_golden.npz"
    np.savez_compressed(path, **out)
    print(f"wrote {path}: {len(out)} arrays")


if __name__ == "__main__":
    main()
