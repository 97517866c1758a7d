"""The nominal MPC's NLP by IPOPT through CasADi (single shooting, as ``wbjax.mpc``).

Same cost J(U) (see ``wbjax.mpc``), horizon, input box and discrete dynamics: the input is held
over each step (zero-order hold) and the kinematic bicycle is integrated with classical RK4 on
``config.substeps`` equal sub-steps, written in CasADi symbols. The input box is IPOPT's variable
bounds, so the rollout never sees an input outside it (``bicycle_step``'s clip is the identity
there). The no-reverse stop logic of ``bicycle_step`` is **not** modelled: the reference is valid
while v stays positive along the solution, which ``solve_mpc_ipopt`` reports (``status`` gets the
suffix ``" (v <= 0 on the horizon)"`` otherwise).

The solver is built once per (config, params) and cached; state, reference, previous input and
weights are NLP parameters. IPOPT prints nothing.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from wbjax.mpc import Reference
from wbjax.rt.dynamics import DEFAULT_PARAMS, BicycleParams
from wbjax.rt.mpc import DEFAULT_CONFIG, MPCConfig, MPCWeights

__all__ = ["solve_mpc_ipopt"]

_SOLVERS: dict[tuple, ca.Function] = {}
_ROLLOUTS: dict[tuple, ca.Function] = {}
_N_W = len(MPCWeights._fields)


def _f(s, u, wheelbase):
    return ca.vertcat(
        s[3] * ca.cos(s[2]), s[3] * ca.sin(s[2]), s[3] * ca.tan(u[1]) / wheelbase, u[0]
    )


def _step(s, u, dt, substeps, wheelbase):
    h = dt / substeps
    for _ in range(substeps):
        k1 = _f(s, u, wheelbase)
        k2 = _f(s + h / 2 * k1, u, wheelbase)
        k3 = _f(s + h / 2 * k2, u, wheelbase)
        k4 = _f(s + h * k3, u, wheelbase)
        s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def _symbols(config: MPCConfig, params: BicycleParams):
    """Decision U (2H, row-major (a_0, delta_0, a_1, ...)), parameters, cost and states."""
    H = config.horizon
    U = ca.SX.sym("U", 2 * H)
    p = ca.SX.sym("p", 4 + 4 * H + 2 + _N_W)
    x0 = p[:4]
    ref = ca.reshape(p[4 : 4 + 4 * H], H, 4)  # columns x, y, psi, v
    u_prev = p[4 + 4 * H : 6 + 4 * H]
    w = MPCWeights(*[p[6 + 4 * H + i] for i in range(_N_W)])
    s, u_last, J, vs = x0, u_prev, 0, []
    for k in range(H):
        u = U[2 * k : 2 * k + 2]
        s = _step(s, u, config.dt, config.substeps, params.wheelbase)
        vs.append(s[3])
        xr, yr, pr, vr = ref[k, 0], ref[k, 1], ref[k, 2], ref[k, 3]
        e_y = -ca.sin(pr) * (s[0] - xr) + ca.cos(pr) * (s[1] - yr)
        track = w.q_y * e_y**2 + w.q_psi * (s[2] - pr) ** 2 + w.q_v * (s[3] - vr) ** 2
        J += (w.terminal if k == H - 1 else 1) * track
        J += w.r_a * u[0] ** 2 + w.r_delta * u[1] ** 2
        J += w.s_a * (u[0] - u_last[0]) ** 2 + w.s_delta * (u[1] - u_last[1]) ** 2
        u_last = u
    return U, p, J, ca.vertcat(*vs)


def _solver(
    config: MPCConfig, params: BicycleParams, tol: float
) -> tuple[ca.Function, ca.Function]:
    key = (tuple(config), tuple(params), tol)
    if key not in _SOLVERS:
        U, p, J, vs = _symbols(config, params)
        opts = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.dual_inf_tol": tol,
            "ipopt.compl_inf_tol": tol,
            "ipopt.max_iter": 500,
            "ipopt.bound_relax_factor": 0.0,  # U exactly inside the box (as the JAX clip)
        }
        _SOLVERS[key] = ca.nlpsol("mpc_ipopt", "ipopt", {"x": U, "p": p, "f": J}, opts)
        _ROLLOUTS[key] = ca.Function("mpc_speeds", [U, p], [vs])
    return _SOLVERS[key], _ROLLOUTS[key]


def solve_mpc_ipopt(
    state,
    reference: Reference,
    u_prev,
    weights: MPCWeights,
    params: BicycleParams = DEFAULT_PARAMS,
    config: MPCConfig = DEFAULT_CONFIG,
    U_init=None,
    *,
    tol: float = 1e-12,
) -> tuple[np.ndarray, float, str]:
    """Solves ``min_U J(U)`` over the input box with IPOPT.

    Args:
        state: (x, y, psi, v) at the current step (any 4-sequence, e.g. a VehicleState).
        reference: Reference with (H,) arrays.
        u_prev: (2,) input applied at the previous step.
        weights: MPCWeights (floats).
        params: vehicle parameters (wheelbase, input box).
        config: the MPC config (horizon, dt, substeps; iterations is not used).
        U_init: (H, 2) initial guess; default the neutral start U = 0.
        tol: IPOPT's tol (also its absolute dual and complementarity tolerances).

    Returns:
        (U (H, 2), cost J(U), status): IPOPT's return_status, with a suffix when v <= 0 somewhere
        on the horizon (outside the model's validity, see the module docstring).
    """
    H = config.horizon
    solver, speeds = _solver(config, params, tol)
    ref = np.stack([np.broadcast_to(np.asarray(r, float), (H,)) for r in reference], axis=1)
    p = np.concatenate(
        [
            np.asarray([float(s) for s in state]),
            ref.T.ravel(),  # column-major (H, 4) as casadi reshapes
            np.asarray(u_prev, float).ravel(),
            np.asarray([float(w) for w in weights]),
        ]
    )
    x0 = np.zeros(2 * H) if U_init is None else np.asarray(U_init, float).ravel()
    lbx = np.tile([params.a_min, params.delta_min], H)
    ubx = np.tile([params.a_max, params.delta_max], H)
    out = solver(x0=x0, p=p, lbx=lbx, ubx=ubx)
    status = solver.stats()["return_status"]
    U = np.clip(np.asarray(out["x"]).ravel(), lbx, ubx)
    if float(np.min(np.asarray(speeds(U, p)))) <= 0.0:
        status += " (v <= 0 on the horizon)"
    return U.reshape(H, 2), float(out["f"]), status
