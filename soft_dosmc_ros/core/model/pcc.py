"""Kinematics of one piecewise-constant-curvature segment in the Delta parameterization.

A segment with coordinates ``(Dx, Dy[, dL])``, rest length ``L0`` and reference radius ``d``
bends by ``theta = D / d`` (``D = sqrt(Dx^2 + Dy^2)``) in the plane of azimuth
``atan2(Dy, Dx)``. The point at arc fraction ``sigma`` is the tip of the sub-arc with
``a = sigma Dx``, ``b = sigma Dy`` and length ``l = sigma (L0 + dL)``:

    R = I + F(u) [[a^2, ab, 0], [ab, b^2, 0], [0, 0, u]] + G(u) [[0, 0, a], [0, 0, b], [-a, -b, 0]]
    t = d l [-a F(u), -b F(u), G(u)],        u = a^2 + b^2,

with ``F(u) = (cos(sqrt(u)/d) - 1) / u`` and ``G(u) = sin(sqrt(u)/d) / sqrt(u)``. Both are even,
entire functions of ``sqrt(u)``, i.e. analytic in ``u``: there is no singularity at the
straight pose, only a numerical 0/0, which is avoided by a Taylor series below
``x = u/d^2 < 9`` (bending under 3 rad, where 15 terms reach round-off) and exact recurrences
above.

The kernels here work on one point of one segment and return the transform with its analytic
first and second partial derivatives in the segment's coordinates; the chain kernels
(:mod:`.kernels`) compose them along the arm. Matrices are the top three rows of the 4x4
homogeneous transform, ``(3, 4)``: the bottom row is ``[0 0 0 1]`` for a transform and zero for
a derivative. :func:`bend_functions` and :func:`local_transform` are the vectorised Python
entry points (for tests, drawing and tools).
"""
from __future__ import annotations

from math import factorial

import numpy as np

from ..jit import kernel

_N_TAYLOR = 15
_X_SERIES = 9.0    # below: Taylor series (exact to round-off for x < 9); above: closed forms


def _taylor_table() -> np.ndarray:
    """Rows f1, f1', f1'', g1, g1', g1'' of x = theta^2: coefficient of x^j in column j."""
    table = np.zeros((6, _N_TAYLOR))
    for k in range(_N_TAYLOR + 2):
        cf = (-1.0) ** k / factorial(2 * k + 2)
        cg = (-1.0) ** k / factorial(2 * k + 1)
        for order in range(3):
            j = k - order  # power of x after differentiating `order` times
            if 0 <= j < _N_TAYLOR:
                falling = 1.0
                for m in range(order):
                    falling *= k - m
                table[order, j] = cf * falling
                table[3 + order, j] = cg * falling
    return table


_TAYLOR = _taylor_table()


@kernel(allocates=False)
def bend6(x):
    """``(f1, f1', f1'', g1, g1', g1'')`` at ``x = theta^2 >= 0``, where
    ``f1 = (1 - cos r) / x`` and ``g1 = sin r / r`` (``r = sqrt x``), derivatives in ``x``.
    A tuple, not an output array: no array passes between this and :func:`local_jets`."""
    if x < _X_SERIES:
        # six Horner recurrences side by side, not one after the other: each is a chain of
        # 15 dependent multiply-adds, so interleaved they overlap in the pipeline (the same
        # operations in the same order per row, the same digits)
        f0 = f1 = f2 = g0 = g1 = g2 = 0.0
        for j in range(_N_TAYLOR - 1, -1, -1):
            f0 = f0 * x + _TAYLOR[0, j]
            f1 = f1 * x + _TAYLOR[1, j]
            f2 = f2 * x + _TAYLOR[2, j]
            g0 = g0 * x + _TAYLOR[3, j]
            g1 = g1 * x + _TAYLOR[4, j]
            g2 = g2 * x + _TAYLOR[5, j]
        return f0, f1, f2, g0, g1, g2
    r = np.sqrt(x)
    s = np.sin(r)
    c = np.cos(r)
    inv2x = 0.5 / x
    g1 = s / r
    f1 = (1.0 - c) / x
    g1p = (c - g1) * inv2x
    f1p = (g1 - 2.0 * f1) * inv2x
    return f1, f1p, (g1p - 4.0 * f1p) * inv2x, g1, g1p, (-0.5 * g1 - 3.0 * g1p) * inv2x


@kernel
def _jmul(p0, p1, p2, p3, p4, p5, q0, q1, q2, q3, q4, q5):
    """Product of two second-order jets ``[v, d/da, d/db, d2/da2, d2/dadb, d2/db2]``."""
    return (p0 * q0,
            p1 * q0 + p0 * q1,
            p2 * q0 + p0 * q2,
            p3 * q0 + 2.0 * p1 * q1 + p0 * q3,
            p4 * q0 + p1 * q2 + p2 * q1 + p0 * q4,
            p5 * q0 + 2.0 * p2 * q2 + p0 * q5)


#: layout of the stack of (3, 4) matrices that :func:`local_jets` writes from its row ``j0``:
#: the transform ``L``, the first partials ``dL_j`` and the second partials ``H_jm``
JET_L = 0
JET_DL = 1           #: ``dL_j`` at row ``j0 + JET_DL + j``, ``j < 3``
JET_H = 4            #: ``H_jm`` at row ``j0 + JET_H + 3 j + m``
JET_ROWS = 13


@kernel(allocates=False)
def local_jets(dx, dy, dl, sigma, length, d, k, J, j0, c0):
    """Transform of the point at arc fraction ``sigma`` and its partials in the coordinates.

    ``k`` is 2 (inextensible: ``dl`` ignored) or 3. Writes, into the stack ``J (>= j0 + 13,
    3, 4)`` from row ``j0`` (layout ``JET_*``), ``L`` the transform, ``dL_j`` its first
    partials in ``(Dx, Dy[, dL])`` and ``H_jm`` the second partials (only ``j, m < k``), in
    columns ``c0..3``: ``c0 = 0`` for the whole transform, ``3`` for the position alone. The
    chain walk (``kernels._chain``) keeps all its matrices in one such stack and addresses
    them by row.
    """
    a = sigma * dx
    b = sigma * dy
    ell = sigma * (length + (dl if k == 3 else 0.0))
    u = a * a + b * b
    d2 = d * d
    fx0, fx1, fx2, fx3, fx4, fx5 = bend6(u / d2)
    # F(u), G(u) and their u-derivatives from the functions of x = u / d^2
    F0, F1, F2 = -fx0 / d2, -fx1 / (d2 * d2), -fx2 / (d2 * d2 * d2)
    G0, G1, G2 = fx3 / d, fx4 / (d2 * d), fx5 / (d2 * d2 * d)
    # jets in (a, b) of F(u(a, b)), G(u(a, b)): d/da Phi(u) = 2 a Phi'(u)
    jF = (F0, 2.0 * a * F1, 2.0 * b * F1, 2.0 * F1 + 4.0 * a * a * F2, 4.0 * a * b * F2,
          2.0 * F1 + 4.0 * b * b * F2)
    jG = (G0, 2.0 * a * G1, 2.0 * b * G1, 2.0 * G1 + 4.0 * a * a * G2, 4.0 * a * b * G2,
          2.0 * G1 + 4.0 * b * b * G2)
    # monomial jets
    ma = (a, 1.0, 0.0, 0.0, 0.0, 0.0)
    mb = (b, 0.0, 1.0, 0.0, 0.0, 0.0)
    aF = _jmul(*ma, *jF)
    bF = _jmul(*mb, *jF)
    aG = _jmul(*ma, *jG)
    bG = _jmul(*mb, *jG)
    aaF = _jmul(*ma, *aF)
    abF = _jmul(*mb, *aF)
    bbF = _jmul(*mb, *bF)
    iL = j0 + JET_L
    iD = j0 + JET_DL
    iH = j0 + JET_H
    # rotation entries: (row, col, jet, sign, constant); the l-derivatives vanish
    s2 = sigma * sigma
    for e in range(9 if c0 == 0 else 0):
        r = e // 3
        c = e % 3
        sign = 1.0
        const = 0.0
        if e == 0:
            jet = aaF
            const = 1.0
        elif e == 1 or e == 3:
            jet = abF
        elif e == 2:
            jet = aG
        elif e == 4:
            jet = bbF
            const = 1.0
        elif e == 5:
            jet = bG
        elif e == 6:
            jet = aG
            sign = -1.0
        elif e == 7:
            jet = bG
            sign = -1.0
        else:                                   # R22 = 1 + u F
            jet = (aaF[0] + bbF[0], aaF[1] + bbF[1], aaF[2] + bbF[2], aaF[3] + bbF[3],
                   aaF[4] + bbF[4], aaF[5] + bbF[5])
            const = 1.0
        J[iL, r, c] = const + sign * jet[0]
        J[iD, r, c] = sigma * sign * jet[1]
        J[iD + 1, r, c] = sigma * sign * jet[2]
        J[iH, r, c] = s2 * sign * jet[3]
        J[iH + 1, r, c] = J[iH + 3, r, c] = s2 * sign * jet[4]
        J[iH + 4, r, c] = s2 * sign * jet[5]
        if k == 3:
            J[iD + 2, r, c] = 0.0
            J[iH + 2, r, c] = J[iH + 6, r, c] = 0.0
            J[iH + 5, r, c] = J[iH + 7, r, c] = 0.0
            J[iH + 8, r, c] = 0.0
    # translation t = d l [-a F, -b F, G]: linear in l
    dell = d * ell
    for r in range(3):
        if r == 0:
            jet = aF
            sign = -1.0
        elif r == 1:
            jet = bF
            sign = -1.0
        else:
            jet = jG
            sign = 1.0
        J[iL, r, 3] = dell * sign * jet[0]
        J[iD, r, 3] = sigma * dell * sign * jet[1]
        J[iD + 1, r, 3] = sigma * dell * sign * jet[2]
        J[iH, r, 3] = s2 * dell * sign * jet[3]
        J[iH + 1, r, 3] = J[iH + 3, r, 3] = s2 * dell * sign * jet[4]
        J[iH + 4, r, 3] = s2 * dell * sign * jet[5]
        if k == 3:
            # d/d(dL) = sigma d/dl, and d/dl (d l P) = d P
            J[iD + 2, r, 3] = sigma * d * sign * jet[0]
            J[iH + 2, r, 3] = J[iH + 6, r, 3] = s2 * d * sign * jet[1]
            J[iH + 5, r, 3] = J[iH + 7, r, 3] = s2 * d * sign * jet[2]
            J[iH + 8, r, 3] = 0.0


@kernel
def _bend_many(x, out):
    for i in range(x.shape[0]):
        f = bend6(x[i])
        for r in range(6):
            out[r, i] = f[r]


@kernel
def _transforms_many(dx, dy, dl, sigma, length, d, out):
    J = np.empty((JET_ROWS, 3, 4))
    for i in range(dx.shape[0]):
        local_jets(dx[i], dy[i], dl[i], sigma[i], length[i], d[i], 3, J, 0, 0)
        for r in range(3):
            for c in range(4):
                out[i, r, c] = J[JET_L, r, c]
        out[i, 3, :3] = 0.0
        out[i, 3, 3] = 1.0


def bend_functions(x) -> np.ndarray:
    """``[f1, f1', f1'', g1, g1', g1'']`` at ``x = theta^2 >= 0``; shape ``(6,) + x.shape``."""
    x = np.asarray(x, dtype=float)
    flat = np.ascontiguousarray(x.reshape(-1))
    out = np.empty((6, flat.size))
    _bend_many(flat, out)
    return out.reshape((6,) + x.shape)


def local_transform(dx, dy, dl, sigma, length, d) -> np.ndarray:
    """Transform of the point at arc fraction ``sigma`` relative to the segment base.

    All arguments broadcast together; returns shape ``(..., 4, 4)``. ``dl`` is 0 for an
    inextensible segment.
    """
    args = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (dx, dy, dl, sigma,
                                                                         length, d)))
    shape = args[0].shape
    flat = [np.ascontiguousarray(a.reshape(-1)) for a in args]
    out = np.empty((flat[0].size, 4, 4))
    _transforms_many(*flat, out)
    return out.reshape(shape + (4, 4))
