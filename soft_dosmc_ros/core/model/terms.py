"""The dynamic terms of equation (1) for one state, evaluated once per tick and shared."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..linalg import lu_solve, lu_solve_vector


def solve_square(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^-1 b`` for one square ``A`` (n, n) and ``b`` (n,) or (n, k), by LU with partial
    pivoting in a kernel (:func:`~soft_dosmc_ros.core.linalg.lu_solve`), never an inverse.
    Raises ``numpy.linalg.LinAlgError`` for an exactly singular ``A``, as numpy does."""
    A = np.ascontiguousarray(A, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    x = np.empty_like(b)
    ok = lu_solve_vector(A, b, x) if b.ndim == 1 else lu_solve(A, b, x)
    if not ok:
        raise np.linalg.LinAlgError("Singular matrix")
    return x


@dataclass(frozen=True)
class ModelTerms:
    """Terms of ``B qdd + C qd + G + K q + D qd = A tau`` at one ``(q, qd)``.

    Attributes (``n`` coordinates): ``B`` (n, n) inertia; ``Cqd`` (n,) Coriolis/centrifugal
    vector ``C(q, qd) qd``; ``G`` (n,) gravity; ``Kq`` (n,) and ``Dqd`` (n,) elastic and damping
    forces; ``F`` (n,) ``-B^-1 (Cqd + G + Kq + Dqd)``, the drift of (3). :attr:`chol`, the
    lower Cholesky factor of ``B``, is computed on request only: no law needs it per tick
    (``B = sum w J^T J`` with positive weights is positive semi-definite by construction, and
    a singular one already fails the solve for ``F``).

    Solves run in a kernel (:func:`solve_square`); no inverse is ever formed.
    """

    B: np.ndarray
    Cqd: np.ndarray
    G: np.ndarray
    Kq: np.ndarray
    Dqd: np.ndarray
    F: np.ndarray

    @property
    def chol(self) -> np.ndarray:
        """Lower Cholesky factor of ``B`` (``numpy.linalg.LinAlgError`` if not positive
        definite)."""
        return np.linalg.cholesky(self.B)

    @property
    def n(self) -> int:
        return self.B.shape[0]

    @property
    def h(self) -> np.ndarray:
        """All non-inertial forces ``Cqd + G + Kq + Dqd``, shape (n,)."""
        return self.Cqd + self.G + self.Kq + self.Dqd

    def solve(self, v: np.ndarray) -> np.ndarray:
        """``B^-1 v`` (a linear solve, no inverse); ``v`` of shape (n,) or (n, k)."""
        return solve_square(self.B, v)
