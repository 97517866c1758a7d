"""Reference solvers: the paper's way (IPOPT through CasADi), to test the fast paths against.

Slow by design and never on the vehicle path; ``wbjax.reference.cvar_qp.solve_ipopt`` solves the
CVaR filter's epigraph NLP.
"""
