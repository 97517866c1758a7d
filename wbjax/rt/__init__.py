"""The vehicle path: numpy (and OSQP) twins of the batch path's maths, for one control step.

Nothing under ``wbjax.rt`` imports JAX; a test checks this in a Python where ``import jax`` fails.
"""
