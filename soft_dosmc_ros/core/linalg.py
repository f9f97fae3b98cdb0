"""Small dense linear algebra inside kernels: solve, never invert.

At ``n <= 9`` a hand-written factorisation in the kernel costs a fraction of one call into
LAPACK through Python. :func:`cholesky_solve` is the solve with the (symmetric positive
definite) inertia ``B``; :func:`lu_solve` is the general square solve with partial pivoting.
Both return ``False`` instead of raising when the matrix is singular (or not positive
definite), so a kernel can report it to its Python caller, which raises a named error.
"""
from __future__ import annotations

import numpy as np

from .jit import kernel


@kernel(allocates=False)
def cholesky_factor(A, L):
    """Lower Cholesky factor of the SPD ``A`` (n, n) into ``L``; ``False`` if not SPD."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        ljj = np.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / ljj
        for i in range(j):
            L[i, j] = 0.0
    return True


@kernel(allocates=False)
def cholesky_substitute(L, b, x):
    """``x = (L L^T)^-1 b`` for a factor from :func:`cholesky_factor` (``x`` may be ``b``)."""
    n = L.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@kernel(allocates=False)
def cholesky_solve(A, b, x, L):
    """``x = A^-1 b`` for SPD ``A`` with scratch ``L`` (n, n); ``False`` if ``A`` is not SPD."""
    if not cholesky_factor(A, L):
        return False
    cholesky_substitute(L, b, x)
    return True


@kernel
def lu_solve(A, b, x):
    """``x = A^-1 b`` for ``b``, ``x`` of shape (n, k) by LU with partial pivoting on a copy
    of ``A``; ``False`` if ``A`` is exactly singular (a zero pivot)."""
    n = A.shape[0]
    k = b.shape[1]
    M = A.copy()
    for r in range(n):
        for j in range(k):
            x[r, j] = b[r, j]
    for c in range(n):
        p = c
        big = abs(M[c, c])
        for r in range(c + 1, n):
            if abs(M[r, c]) > big:
                big = abs(M[r, c])
                p = r
        if big == 0.0:
            return False
        if p != c:
            for j in range(n):
                M[c, j], M[p, j] = M[p, j], M[c, j]
            for j in range(k):
                x[c, j], x[p, j] = x[p, j], x[c, j]
        piv = M[c, c]
        for r in range(c + 1, n):
            f = M[r, c] / piv
            if f != 0.0:
                for j in range(c + 1, n):
                    M[r, j] -= f * M[c, j]
                for j in range(k):
                    x[r, j] -= f * x[c, j]
    for r in range(n - 1, -1, -1):
        for j in range(k):
            acc = x[r, j]
            for i in range(r + 1, n):
                acc -= M[r, i] * x[i, j]
            x[r, j] = acc / M[r, r]
    return True


@kernel
def lu_solve_vector(A, b, x):
    """:func:`lu_solve` for ``b``, ``x`` of shape (n,)."""
    n = b.shape[0]
    return lu_solve(A, b.reshape((n, 1)), x.reshape((n, 1)))
