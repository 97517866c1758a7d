"""wbjax: risk-aware safe control with multi-modal sensing.

Two paths share one model:

* the batch evaluator (JAX): ``wbjax.fusion``, ``wbjax.sensors``, ``wbjax.dynamics``,
  ``wbjax.cbf``, ``wbjax.cvar_qp`` -- pure, jit- and vmap-compatible functions;
* the vehicle path (numpy + OSQP, no JAX): ``wbjax.rt``.

Importing ``wbjax`` itself imports no JAX, so ``import wbjax.rt`` works without it.
"""

__version__ = "0.1.0"
