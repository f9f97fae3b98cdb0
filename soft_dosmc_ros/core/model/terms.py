"""The dynamic terms of equation (1) for one state, evaluated once per tick and shared."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve


@dataclass(frozen=True)
class ModelTerms:
    """Terms of ``B qdd + C qd + G + K q + D qd = A tau`` at one ``(q, qd)``.

    Attributes (``n`` coordinates): ``B`` (n, n) inertia; ``Cqd`` (n,) Coriolis/centrifugal
    vector ``C(q, qd) qd``; ``G`` (n,) gravity; ``Kq`` (n,) and ``Dqd`` (n,) elastic and damping
    forces; ``chol`` the Cholesky factor of ``B`` (``scipy.linalg.cho_factor`` form);
    ``F`` (n,) ``-B^-1 (Cqd + G + Kq + Dqd)``, the drift of the state form (3).
    """

    B: np.ndarray
    Cqd: np.ndarray
    G: np.ndarray
    Kq: np.ndarray
    Dqd: np.ndarray
    chol: tuple
    F: np.ndarray

    @property
    def n(self) -> int:
        return self.B.shape[0]

    @property
    def h(self) -> np.ndarray:
        """All non-inertial forces ``Cqd + G + Kq + Dqd``, shape (n,)."""
        return self.Cqd + self.G + self.Kq + self.Dqd

    def solve(self, v: np.ndarray) -> np.ndarray:
        """``B^-1 v`` by the Cholesky factor; ``v`` of shape (n,) or (n, k)."""
        return cho_solve(self.chol, v, check_finite=False)
