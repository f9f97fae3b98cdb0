"""The dynamic terms of equation (1) for one state, evaluated once per tick and shared."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

_GESV = lapack.dgesv


def solve_square(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^-1 b`` for one square ``A`` (n, n) and ``b`` (n,) or (n, k), by LAPACK ``dgesv``.

    The same LU with partial pivoting that ``numpy.linalg.solve`` runs, called through
    scipy's thin LAPACK wrapper: about 1 us for n = 6 against 4 us for numpy's
    general-purpose (batched, type-dispatching) entry point, on the per-tick path where three
    of these run. Raises ``numpy.linalg.LinAlgError`` for an exactly singular ``A``, as
    numpy does.
    """
    _, _, x, info = _GESV(A, b)
    if info != 0:
        if info > 0:
            raise np.linalg.LinAlgError("Singular matrix")
        raise ValueError(f"dgesv: argument {-info} is invalid")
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

    Solves go to LAPACK directly (:func:`solve_square`): for ``n <= 9`` that is several times
    faster than ``numpy.linalg.solve`` or scipy's ``cho_solve`` (measured), and no inverse is
    ever formed.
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
