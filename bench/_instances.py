"""Filter instances for bench/qp.py: the closed-loop-like sequence, its exact reference, mixes.

The sequence is ``sequence`` of bench/qp_rt_latency.py (N samples, eps, a barrier row drifting
as at 20 Hz, fresh sample noise every step, a margin cycling through slack, active and
infeasible every 500 steps, a slowly varying u_nom), imported from there so both benches see
the same instances. ``closed_loop_pool`` walks it once with the vehicle path's warm-started
cutting planes (``CvarCuts``: exact, checked against solver-independent references in tests/),
timing every call, and keeps each step's data and answer. Step ``t`` of the pool is then a
closed-loop step whose warm start is the answer of step ``t - 1``.

``mix_steps`` picks the steps of a batch for one of ``MIXES``:

* ``closed_loop``: steps 1..B in order (the sequence's own slack/active/infeasible shares);
* ``feasible``: the first B feasible steps;
* ``infeasible20``: the first 0.8 B feasible and the first 0.2 B infeasible steps (the test
  corpus's 20% infeasible share, tests/qp_corpus.py, on this sequence's instances);
* ``feasible+1inf``: the ``feasible`` batch with its last step swapped for one infeasible step.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
from qp_rt_latency import U_MAX, U_MIN, sequence

from wbjax.rt.cvar_qp import CvarCuts

MIXES = ("closed_loop", "feasible", "infeasible20", "feasible+1inf")


class Pool(NamedTuple):
    """A walked closed-loop-like sequence (L steps; float64 numpy arrays).

    Attributes:
      A: (L, N, 2), b: (L, N), u_nom: (L, 2): the instances, step by step.
      u_ref: (L, 2) the warm-started cutting-plane answer of each step (the reference).
      feasible: (L,) the reference's flag; slack: (L,) clip(u_nom) is already feasible (one
        exact CVaR evaluation: ``iters == 1``); iters: (L,) the reference's CVaR evaluations.
      wall_s, cpu_s: (L,) ``perf_counter`` and ``thread_time`` around each ``CvarCuts.solve``.
      eps: the risk level; u_min, u_max: (2,) the box.
    """

    A: np.ndarray
    b: np.ndarray
    u_nom: np.ndarray
    u_ref: np.ndarray
    feasible: np.ndarray
    slack: np.ndarray
    iters: np.ndarray
    wall_s: np.ndarray
    cpu_s: np.ndarray
    eps: float
    u_min: np.ndarray
    u_max: np.ndarray


def closed_loop_pool(
    n: int,
    eps: float,
    *,
    min_steps: int,
    n_feasible: int,
    n_infeasible: int,
    seed: int = 0,
    max_steps: int = 2_000_000,
) -> Pool:
    """Walk the sequence until it has ``min_steps`` steps and, among steps >= 1, at least
    ``n_feasible`` feasible and ``n_infeasible`` infeasible ones.

    Raises:
      RuntimeError: if ``max_steps`` steps do not hold enough of both.
    """
    cuts = CvarCuts(U_MIN, U_MAX)
    rows: list[tuple] = []
    n_feas = n_inf = 0
    for t, (A, b, u_nom) in enumerate(sequence(n, max_steps, seed, False)):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        sol = cuts.solve(A, b, u_nom, eps)
        wall = time.perf_counter() - t0
        cpu = time.thread_time() - c0
        rows.append((A, b, u_nom, sol.u, sol.feasible, sol.iters == 1, sol.iters, wall, cpu))
        if t >= 1:
            n_feas += bool(sol.feasible)
            n_inf += not sol.feasible
        if t + 1 >= min_steps and n_feas >= n_feasible and n_inf >= n_infeasible:
            break
    else:
        raise RuntimeError(
            f"{max_steps} steps hold {n_feas} feasible and {n_inf} infeasible instances; "
            f"need {n_feasible} and {n_infeasible}"
        )
    cols = [np.array(c) for c in zip(*rows, strict=True)]
    return Pool(*cols, eps=float(eps), u_min=U_MIN.copy(), u_max=U_MAX.copy())


def mix_steps(pool: Pool, mix: str, size: int) -> np.ndarray:
    """Step indices (all >= 1, so each has a previous step) of a batch of ``size`` for ``mix``."""
    steps = np.arange(1, pool.feasible.shape[0])
    feas, infeas = steps[pool.feasible[1:]], steps[~pool.feasible[1:]]
    if mix == "closed_loop":
        out = steps[:size]
    elif mix == "feasible":
        out = feas[:size]
    elif mix == "infeasible20":
        k = int(round(0.2 * size))
        out = np.sort(np.concatenate([feas[: size - k], infeas[:k]]))
    elif mix == "feasible+1inf":
        out = np.concatenate([feas[: size - 1], infeas[:1]])
    else:
        raise ValueError(f"unknown mix {mix!r}; expected one of {MIXES}")
    if out.shape[0] != size:
        raise ValueError(f"pool too small for {size} steps of mix {mix!r}")
    return out


def shares(pool: Pool, steps: np.ndarray) -> dict[str, float]:
    """Slack / active / infeasible shares of the given steps (by the reference)."""
    feas, slack = pool.feasible[steps], pool.slack[steps]
    return {
        "slack": float(np.mean(slack)),
        "active": float(np.mean(feas & ~slack)),
        "infeasible": float(np.mean(~feas)),
    }
