"""A 2-DoF toy arm with closed-form terms, shared by the law and observer tests: constant
inertia, pendulum-like gravity ``G0 sin q``, diagonal stiffness, no Coriolis term. Only the
damping differs between the tests (passed in)."""
from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from soft_dosmc_ros.core.model.terms import ModelTerms

RK4_SUBSTEPS = 4
B_TRUE = np.array([[0.5, 0.1], [0.1, 0.3]])
K_DIAG = np.array([1.0, 1.2])
G0 = np.array([0.8, 0.5])
CHOL = cho_factor(B_TRUE)
B_INV = np.linalg.inv(B_TRUE)          # the test plants only; the laws never invert


def toy_terms(q, qd, damping) -> ModelTerms:
    """``ModelTerms`` of the toy arm at ``(q, qd)`` with diagonal ``damping``."""
    G = G0 * np.sin(q)
    Kq = K_DIAG * q
    Dqd = damping * qd
    Cqd = np.zeros(2)
    F = -cho_solve(CHOL, Cqd + G + Kq + Dqd)
    return ModelTerms(B=B_TRUE, Cqd=Cqd, G=G, Kq=Kq, Dqd=Dqd, F=F)
