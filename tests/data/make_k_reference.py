"""Clarabel's answers on the K-constraint corpus (``qp_corpus.make_k_corpus(0, 1200)``), stored
so that the suite compares the filters with an independent solver on every instance without
paying for 2,400 interior-point solves each run (``tests/k_reference.py`` has the formulation;
the tests re-solve a subsample live and check the corpus fingerprint, so a stale file fails).

Made with::

    cd tests && ../.venv/bin/python data/make_k_reference.py

It writes ``tests/data/k_reference.npz``: ``u`` (1200, 2), ``m_star`` (1200,) the largest
smallest CVaR over the box, ``feasible`` (1200,), ``status`` (Clarabel's LP/QP statuses) and
``fingerprint`` (``k_reference.fingerprint`` of the corpus).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from k_reference import clarabel_filter, fingerprint  # noqa: E402
from qp_corpus import make_k_corpus  # noqa: E402


def main() -> None:
    corpus = make_k_corpus(0, 1200)
    refs = [clarabel_filter(i.A, i.b, i.u_nom, i.eps, i.u_min, i.u_max) for i, _ in corpus]
    path = HERE / "k_reference.npz"
    np.savez_compressed(
        path,
        u=np.stack([r.u for r in refs]),
        m_star=np.array([r.m_star for r in refs]),
        feasible=np.array([r.feasible for r in refs]),
        status=np.array([r.status for r in refs]),
        fingerprint=np.array(fingerprint(corpus)),
    )
    print(f"wrote {path}: {len(refs)} instances, {sum(r.feasible for r in refs)} feasible")


if __name__ == "__main__":
    main()
