"""Golden outputs of the one-constraint filters, made with main's code before the K-constraint
solvers (issue 15), so that the tests (``*k1_golden*``) can show that K = 1 through the new code
gives the same bits.

Made with (main at commit 4a784e6, its package exported beside the worktree)::

    git archive 4a784e6 wbjax | tar -x -C /tmp/golden-4a784e6
    cd tests && PYTHONPATH=/tmp/golden-4a784e6 ../.venv/bin/python data/make_k1_golden.py

It writes ``tests/data/k1_golden.npz``: every ``QPSolution`` field of the filters below, on the
inputs the existing tests use (so the comparisons reuse their compiled functions):

* ``wbjax.cvar_qp.solve`` on the seeded corpus (``qp_corpus.make_corpus_with_info(0, 2000)``)
  padded with ``sample_mask``, vmapped, float64 and float32 (``cvar64_*``, ``cvar32_*``); ten
  N = 100 instances one at a time, cold and warm-started (``single*``); the Jacobians of u in
  (A, b, u_nom, eps) on the six gradient-test instances (``jac*``); ``solve_halfspace`` on the
  50 rows of the one-row test (``half_*``);
* ``wbjax.gauss_cbf.solve`` on the 200 cases of its IPOPT test, default and one-Kelley-step
  options, float64 and float32 (``gauss*``; inputs stored as ``gauss_in_*``);
* ``wbjax.rt.cvar_qp.solve`` (cuts and osqp) on every 10th corpus instance (``rt_*``);
* ``wbjax.reference.cvar_qp.solve_ipopt`` on every 7th corpus instance (``ipopt_*``);
* the closed loop: ``RolloutConfig(record=True)``, 6 runs (keys ``run_keys(0, 6)``) of every
  method in the paper's scenario 2: RunMetrics and the recorded ``u_safe`` / ``feasible``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # tests/ (qp_corpus)

from qp_corpus import make_corpus_with_info  # noqa: E402

import wbjax  # noqa: E402
from wbjax import cvar_qp, gauss_cbf, rollout, scenarios  # noqa: E402
from wbjax.reference.cvar_qp import solve_ipopt  # noqa: E402
from wbjax.rt import cvar_qp as rt_qp  # noqa: E402
from wbjax.rt.cbf import BarrierParams  # noqa: E402

FIELDS = ("u", "gamma", "cvar", "feasible", "converged", "iters", "residual")
LO, HI = np.array([-6.0, -0.5]), np.array([3.0, 0.5])


def padded_corpus(corpus, dtype):
    n_max = max(inst.A.shape[0] for inst, _ in corpus)
    A = np.zeros((len(corpus), n_max, 2))
    b = np.zeros((len(corpus), n_max))
    mask = np.zeros((len(corpus), n_max), bool)
    for r, (inst, _) in enumerate(corpus):
        n = inst.A.shape[0]
        A[r, :n], b[r, :n], mask[r, :n] = inst.A, inst.b, True
    stack = lambda f: np.stack([getattr(inst, f) for inst, _ in corpus])  # noqa: E731
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return (
        cast(A), cast(b), cast(stack("u_nom")), cast(stack("eps")),
        cast(stack("u_min")), cast(stack("u_max")), jnp.asarray(mask),
    )  # fmt: skip


def active_interior_instances(corpus):
    """As ``tests/test_cvar_qp.py``: active, box-inactive instances with N >= 20 (six)."""
    out = []
    for inst, info in corpus:
        if inst.kind != "active" or inst.A.shape[0] < 20:
            continue
        span = inst.u_max - inst.u_min
        if np.all(info.u_ref > inst.u_min + 0.05 * span) and np.all(
            info.u_ref < inst.u_max - 0.05 * span
        ):
            out.append(inst)
        if len(out) == 6:
            break
    return out


def instance(seed, n=100, shift=0.0):
    """As ``tests/test_cvar_qp.py``'s ``_instance``."""
    rng = np.random.default_rng(seed)
    row = np.array([rng.normal(), 20 * rng.normal()])
    A = row + rng.normal(size=(n, 2)) * np.array([0.3, 5.0])
    b = rng.normal(size=n) * 5 + shift
    u_nom = np.array([rng.uniform(-6, 3), rng.uniform(-0.5, 0.5)])
    return jnp.asarray(A), jnp.asarray(b), jnp.asarray(u_nom)


def gauss_case(rng):
    """As ``tests/test_gauss_cbf.py``'s ``_case``."""
    d, ang = rng.uniform(6.5, 25.0), rng.uniform(-1.2, 1.2)
    return dict(
        o=np.array([d * np.cos(ang), d * np.sin(ang)]),
        v_o=np.array([0.0, -4.5]) * rng.uniform(0.0, 1.5),
        psi=rng.uniform(-0.3, 0.3),
        v=rng.uniform(2.0, 10.0),
        gps_std=np.full(2, rng.choice([0.1, 0.5, 1.0])),
        S=np.diag(rng.uniform(0.01, 0.3, 2) ** 2),
        u_nom=np.array([rng.uniform(-6.0, 3.0), rng.uniform(-0.5, 0.5)]),
        eps=float(rng.choice([0.01, 0.05, 0.2, 0.5])),
    )


def gauss_moments(c):
    jparams = BarrierParams(*(jnp.asarray(x, jnp.float64) for x in BarrierParams()))
    m, C = gauss_cbf.barrier_moments(
        jnp.zeros(2), jnp.asarray(c["gps_std"]), jnp.asarray(c["o"]), jnp.asarray(c["S"]),
        jnp.asarray(c["psi"]), jnp.asarray(c["v"]), jnp.asarray(c["v_o"]), jparams,
        jnp.asarray(2.7), jnp.asarray(c["u_nom"][1]),
    )  # fmt: skip
    return np.asarray(m), np.asarray(C)


def main() -> None:
    out: dict[str, np.ndarray] = {}
    commit = subprocess.run(
        ["git", "-C", str(HERE), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    out["wbjax_file"] = np.array(wbjax.__file__)
    out["worktree_head"] = np.array(commit)
    corpus = make_corpus_with_info(seed=0, n=2000)

    # ---- cvar_qp.solve -------------------------------------------------------------------
    batched = jax.jit(
        jax.vmap(lambda A, b, u, e, lo, hi, m: cvar_qp.solve(A, b, u, e, lo, hi, sample_mask=m))
    )
    for tag, dtype in (("cvar64", jnp.float64), ("cvar32", jnp.float32)):
        sol = jax.device_get(batched(*padded_corpus(corpus, dtype)))
        for f in FIELDS:
            out[f"{tag}_{f}"] = np.asarray(getattr(sol, f))

    # one at a time (N = 100, no mask), cold and warm, as test_warm_start_gives_the_same_answer
    one = jax.jit(cvar_qp.solve)
    cold, warm = [], []
    for seed in range(10):
        A, b, u = instance(seed, shift=15.0)
        c = one(A, b, u, 0.05, LO, HI)
        cold.append(jax.device_get(c))
        warm.append(jax.device_get(jax.jit(cvar_qp.solve)(A, b, u, 0.05, LO, HI, c.u + 0.01)))
    for tag, sols in (("single", cold), ("singlewarm", warm)):
        for f in FIELDS:
            out[f"{tag}_{f}"] = np.stack([np.asarray(getattr(s, f)) for s in sols])

    # Jacobians as test_gradients_match_finite_differences (padded to 400 rows, masked)
    n_pad = 400

    def u_of(A, b, u_nom, eps, lo, hi, mask):
        return cvar_qp.solve(A, b, u_nom, eps, lo, hi, sample_mask=mask).u

    jacs = {"jacfwd": jax.jit(jax.jacfwd(u_of, argnums=(0, 1, 2, 3))),
            "jacrev": jax.jit(jax.jacrev(u_of, argnums=(0, 1, 2, 3)))}  # fmt: skip
    for name, fn in jacs.items():
        js = []
        for inst in active_interior_instances(corpus):
            n = inst.A.shape[0]
            mask = jnp.arange(n_pad) < n
            A = jnp.zeros((n_pad, 2)).at[:n].set(inst.A)
            b = jnp.zeros(n_pad).at[:n].set(inst.b)
            js.append(
                jax.device_get(
                    fn(
                        A,
                        b,
                        jnp.asarray(inst.u_nom),
                        jnp.asarray(inst.eps),
                        jnp.asarray(inst.u_min),
                        jnp.asarray(inst.u_max),
                        mask,
                    )
                )
            )
        for arg in range(4):
            out[f"{name}_{arg}"] = np.stack([np.asarray(j[arg]) for j in js])

    # the one-row filter as test_one_row_matches_closed_form_halfspace_projection
    half = jax.jit(cvar_qp.solve_halfspace)
    rng = np.random.default_rng(4)
    sols = []
    for _ in range(50):
        a = jnp.asarray(rng.normal(size=2) * np.array([1.0, 20.0]))
        b = jnp.asarray(rng.normal() * 5)
        u_nom = jnp.asarray([rng.uniform(-1, 2), rng.uniform(-0.2, 0.2)])
        sols.append(jax.device_get(half(a, b, u_nom, jnp.asarray(LO), jnp.asarray(HI))))
    for f in FIELDS:
        out[f"half_{f}"] = np.stack([np.asarray(getattr(s, f)) for s in sols])

    # ---- gauss_cbf.solve as test_filter_matches_ipopt (200 cases, float64) -----------------
    rng = np.random.default_rng(0)
    cases = [gauss_case(rng) for _ in range(200)]
    moments = [gauss_moments(c) for c in cases]
    M = np.stack([m for m, _ in moments])
    C = np.stack([c for _, c in moments])
    U = np.stack([c["u_nom"] for c in cases])
    E = np.array([c["eps"] for c in cases])
    out["gauss_in_mean"], out["gauss_in_cov"], out["gauss_in_u"], out["gauss_in_eps"] = M, C, U, E
    for tag, opts in (("gauss", gauss_cbf.DEFAULT_GAUSS), ("gauss1", gauss_cbf.GaussOptions(1))):
        fn = jax.jit(jax.vmap(lambda m, c, u, e, o=opts: gauss_cbf.solve(m, c, u, e, LO, HI,
                                                                          options=o)))  # fmt: skip
        for suffix, dtype in (("64", jnp.float64), ("32", jnp.float32)):
            a = (jnp.asarray(x, dtype) for x in (M, C, U, E))
            sol = jax.device_get(fn(*a))
            for f in FIELDS:
                out[f"{tag}{suffix}_{f}"] = np.asarray(getattr(sol, f))

    # ---- the numpy twin and IPOPT ----------------------------------------------------------
    rt_fields = (*FIELDS, "status")
    for method in ("cuts", "osqp"):
        sols = []
        for r in range(0, len(corpus), 10):
            inst = corpus[r][0]
            sols.append(
                rt_qp.solve(
                    inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max, method=method
                )  # fmt: skip
            )
        for f in rt_fields:
            out[f"rt_{method}_{f}"] = np.array([getattr(s, f) for s in sols])
    sols = []
    for r in range(0, len(corpus), 7):
        inst = corpus[r][0]
        sols.append(solve_ipopt(inst.A, inst.b, inst.u_nom, inst.eps, inst.u_min, inst.u_max))
    for f in rt_fields:
        out[f"ipopt_{f}"] = np.array([getattr(s, f) for s in sols])

    # ---- the closed loop -------------------------------------------------------------------
    cfg = rollout.RolloutConfig(record=True)
    batch = rollout.batch_simulator(cfg)
    keys = rollout.run_keys(0, 6)
    scen = scenarios.paper_scenario(2)
    for name in rollout.METHODS:
        metrics, traj = jax.device_get(
            batch(scen, rollout.method(name), keys, rollout.DEFAULT_CONTROLLER)
        )
        for f, v in metrics._asdict().items():
            out[f"loop_{name}_{f}"] = np.asarray(v)
        out[f"loop_{name}_u_safe"] = np.asarray(traj.u_safe)
        out[f"loop_{name}_feasible"] = np.asarray(traj.feasible)

    path = HERE / "k1_golden.npz"
    np.savez_compressed(path, **out)
    print(f"wrote {path} ({len(out)} arrays) with {wbjax.__file__}")


if __name__ == "__main__":
    main()
