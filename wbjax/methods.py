"""The compared methods by name: what each fuses and filters with (plain data, no JAX).

A method is a fusion rule and a safety filter. The batch path turns a name into traced data
(``wbjax.rollout.method``); the paper's IPOPT stack (``wbjax.reference.closed_loop``) and the
vehicle path (``wbjax.rt.controller``) implement the subsets named here. Kept free of JAX so that
the command line can check a method name before anything heavy is imported.
"""

from __future__ import annotations

__all__ = [
    "FUSIONS",
    "FILTERS",
    "METHODS",
    "PAPER_METHODS",
    "ADAPTIVE_METHODS",
    "PAPER_WEIGHTS",
    "REFERENCE_FILTERS",
    "REFERENCE_METHODS",
    "VEHICLE_METHODS",
]

FUSIONS = ("wb", "mean", "product", "ci")
"""Fusion rules by code (index); names as in ``wbjax.fusion.FUSIONS``."""

FILTERS = ("none", "point", "cvar", "gauss")
"""Safety filters by code: MPC only, the one-row CBF at the point estimates, the sampled
CVaR-CBF, the closed-form Gaussian-CVaR CBF (``wbjax.gauss_cbf``)."""

METHODS: dict[str, tuple[str, str]] = {
    "none": ("wb", "none"),
    "CBF": ("mean", "point"),
    "WB-CBF": ("wb", "point"),
    "WB-CVaR-CBF": ("wb", "cvar"),
    "Bayes-CVaR-CBF": ("product", "cvar"),
    "CI-CVaR-CBF": ("ci", "cvar"),
    "WB-Gauss-CBF": ("wb", "gauss"),
    "WB-CVaR-CBF-adaptive": ("wb", "cvar"),
}
"""Method name -> (fusion rule, filter). ``none`` is the MPC alone (the reference row); the last
four go beyond the paper: product (Bayesian) fusion, covariance intersection, the Gaussian CVaR in
closed form, and weights renormalised over the fresh readings under dropout
(:data:`ADAPTIVE_METHODS`)."""

PAPER_METHODS = ("CBF", "WB-CBF", "WB-CVaR-CBF")
"""The paper's three filters."""

ADAPTIVE_METHODS = ("WB-CVaR-CBF-adaptive",)
"""Methods that renormalise over the fresh readings under dropout; the others hold
(``wbjax.rollout``'s module docstring)."""

PAPER_WEIGHTS = (0.4, 0.4, 0.2)
"""The paper's sensor weights (lidar, camera, v2x)."""

REFERENCE_FILTERS = ("none", "point", "cvar")
"""The filters the reference stack has NLPs for (not ``gauss``: ``wbjax.gauss_cbf`` has its own
IPOPT check in the tests)."""

REFERENCE_METHODS = tuple(m for m, (_, f) in METHODS.items() if f in REFERENCE_FILTERS)
"""The methods ``wbjax.reference.closed_loop`` (and so ``wbjax crossval``) can run."""

VEHICLE_METHODS = PAPER_METHODS
"""The methods the vehicle path's controller (``wbjax.rt.controller``) implements."""
