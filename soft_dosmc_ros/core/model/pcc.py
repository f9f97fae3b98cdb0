"""Kinematics of one piecewise-constant-curvature segment in the Delta parameterization.

A segment with coordinates ``(Dx, Dy[, dL])``, rest length ``L0`` and reference radius ``d``
bends by ``theta = D / d`` (``D = sqrt(Dx^2 + Dy^2)``) in the plane of azimuth
``atan2(Dy, Dx)``. The point at arc fraction ``sigma`` is the tip of the sub-arc with
``a = sigma Dx``, ``b = sigma Dy`` and length ``l = sigma (L0 + dL)``:

    R = I + F(u) [[a^2, ab, 0], [ab, b^2, 0], [0, 0, u]] + G(u) [[0, 0, a], [0, 0, b], [-a, -b, 0]]
    t = d l [-a F(u), -b F(u), G(u)],        u = a^2 + b^2,

with ``F(u) = (cos(sqrt(u)/d) - 1) / u`` and ``G(u) = sin(sqrt(u)/d) / sqrt(u)``. Both are even,
entire functions of ``sqrt(u)``, i.e. analytic in ``u``: there is no singularity at the
straight pose, only a numerical 0/0, which is avoided by Taylor series below ``x = u/d^2 < 1``
and exact recurrences above.

Everything here is vectorised over leading axes and returns analytic first and second
derivatives, which the dynamics use for Jacobians and for ``C(q, qd) qd``.
"""
from __future__ import annotations

from math import factorial

import numpy as np

# --- scalar functions of x = theta^2 -------------------------------------------------------
# f1(x) = (1 - cos r) / x,   g1(x) = sin r / r,   r = sqrt(x);  with first and second
# derivatives in x. Rows of the coefficient table: f1, f1', f1'', g1, g1', g1''.
_N_TAYLOR = 15
_X_SWITCH = 1.0      # below: Taylor series; above: closed forms
_X_SERIES_ONLY = 9.0  # all x below this (bending < 3 rad): the series alone is exact


def _taylor_table() -> np.ndarray:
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


_POWERS = np.arange(float(_N_TAYLOR))
_TAYLOR_T = np.ascontiguousarray(_TAYLOR.T)


def _series_last(x: np.ndarray) -> np.ndarray:
    """Taylor series of the six functions, on a *last* axis: shape ``x.shape + (6,)``.

    One power table and one matrix product instead of a Horner loop: far fewer numpy calls,
    and the terms stay accurate (``x**k`` is correctly rounded, the sum alternates gently
    for ``x < 9``)."""
    return (x[..., None] ** _POWERS) @ _TAYLOR_T


def _series(x: np.ndarray) -> np.ndarray:
    return np.moveaxis(_series_last(x), -1, 0)


def _closed(x: np.ndarray) -> np.ndarray:
    r = np.sqrt(x)
    s, c = np.sin(r), np.cos(r)
    inv2x = 0.5 / x
    g1 = s / r
    f1 = (1.0 - c) / x
    g1p = (c - g1) * inv2x
    f1p = (g1 - 2.0 * f1) * inv2x
    f1pp = (g1p - 4.0 * f1p) * inv2x
    g1pp = (-0.5 * g1 - 3.0 * g1p) * inv2x
    return np.stack((f1, f1p, f1pp, g1, g1p, g1pp))


def bend_functions(x: np.ndarray) -> np.ndarray:
    """``[f1, f1', f1'', g1, g1', g1'']`` at ``x = theta^2 >= 0``; shape ``(6,) + x.shape``."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return np.zeros((6,) + x.shape)
    xmax = x.max()
    if xmax < _X_SERIES_ONLY:
        return _series(x)
    if x.min() >= _X_SWITCH:
        return _closed(x)
    small = x < _X_SWITCH
    return np.where(small, _series(np.where(small, x, 0.0)), _closed(np.where(small, _X_SWITCH, x)))


def local_transform(dx, dy, dl, sigma, length, d) -> np.ndarray:
    """Transform of the point at arc fraction ``sigma`` relative to the segment base.

    All arguments broadcast together; returns shape ``(..., 4, 4)``. ``dl`` is 0 for an
    inextensible segment.
    """
    dx, dy, dl, sigma, length, d = np.broadcast_arrays(
        *(np.asarray(v, dtype=float) for v in (dx, dy, dl, sigma, length, d)))
    a, b = sigma * dx, sigma * dy
    ell = sigma * (length + dl)
    x = (a * a + b * b) / (d * d)
    fx = bend_functions(x)
    F = -fx[0] / (d * d)
    G = fx[3] / d
    out = np.zeros(a.shape + (4, 4))
    out[..., 0, 0] = 1.0 + a * a * F
    out[..., 0, 1] = out[..., 1, 0] = a * b * F
    out[..., 1, 1] = 1.0 + b * b * F
    out[..., 2, 2] = 1.0 + (a * a + b * b) * F
    out[..., 0, 2] = a * G
    out[..., 1, 2] = b * G
    out[..., 2, 0] = -a * G
    out[..., 2, 1] = -b * G
    dell = d * ell
    out[..., 0, 3] = -dell * a * F
    out[..., 1, 3] = -dell * b * F
    out[..., 2, 3] = dell * G
    out[..., 3, 3] = 1.0
    return out


# --- local jets by a precomputed feature matrix ----------------------------------------------
# Every entry of [R | t] and each of its partial derivatives in (a, b, l) is a polynomial in
# (a, b, l) times one of F, G, dF, dG and their u-derivatives (or the constant 1). The
# differentiation is done once, symbolically, at import: at run time a node's jets are one
# matrix product of its feature vector with a constant coefficient matrix.
#
# A term is a key (i, j, l, fam, order) -> coefficient, meaning a^i b^j l^l Phi_fam^(order)
# with fam 0: constant 1, 1: F, 2: G, 3: d F, 4: d G.

_DERIVS = ("a", "b", "l", "aa", "ab", "bb", "al", "bl")


def _d_term(expr: dict, var: str) -> dict:
    out: dict = {}
    for (i, j, l, fam, order), coef in expr.items():
        if var == "l":
            if l:
                key = (i, j, l - 1, fam, order)
                out[key] = out.get(key, 0.0) + coef * l
            continue
        pw = i if var == "a" else j
        if pw:
            key = (i - 1, j, l, fam, order) if var == "a" else (i, j - 1, l, fam, order)
            out[key] = out.get(key, 0.0) + coef * pw
        if fam:            # d/da Phi(u) = 2 a Phi'(u)
            key = (i + 1, j, l, fam, order + 1) if var == "a" else (i, j + 1, l, fam, order + 1)
            out[key] = out.get(key, 0.0) + 2.0 * coef
    return {k: v for k, v in out.items() if v != 0.0}


def _entry_exprs() -> list:
    one = {(0, 0, 0, 0, 0): 1.0}

    def t(i, j, l, fam, c=1.0):
        return {(i, j, l, fam, 0): c}

    def add(*exprs):
        out: dict = {}
        for e in exprs:
            for k, v in e.items():
                out[k] = out.get(k, 0.0) + v
        return out

    return [add(one, t(2, 0, 0, 1)), t(1, 1, 0, 1), t(1, 0, 0, 2), t(1, 0, 1, 3, -1.0),
            t(1, 1, 0, 1), add(one, t(0, 2, 0, 1)), t(0, 1, 0, 2), t(0, 1, 1, 3, -1.0),
            t(1, 0, 0, 2, -1.0), t(0, 1, 0, 2, -1.0), add(one, t(2, 0, 0, 1), t(0, 2, 0, 1)),
            t(0, 0, 1, 4)]


def _build_feature_matrix():
    entries = _entry_exprs()
    blocks = [entries]
    for name in _DERIVS:
        exprs = entries
        for var in name:
            exprs = [_d_term(e, var) for e in exprs]
        blocks.append(exprs)
    keys = sorted({k for block in blocks for e in block for k in e})
    index = {k: m for m, k in enumerate(keys)}
    # Output laid out as 4x4 matrices: entry e of the 3x4 block is element e of the 4x4
    # row-major matrix; the bottom row is [0 0 0 1] for the value and zero for derivatives.
    C = np.zeros((len(keys), 16 * len(blocks)))
    for b, block in enumerate(blocks):
        for e_idx, expr in enumerate(block):
            for k, v in expr.items():
                C[index[k], 16 * b + e_idx] = v
    C[index[(0, 0, 0, 0, 0)], 15] = 1.0
    k_arr = np.array(keys)
    # A feature is (a^i b^j) * (l^l phi): indices into the 25 monomials in (a, b) and into
    # the 26 products of l^{0,1} with the 13 functions [1, F, F', F'', G, G', G'', dF, ..., dG''].
    phi_col = np.where(k_arr[:, 3] == 0, 0, 1 + 3 * (k_arr[:, 3] - 1) + k_arr[:, 4])
    ab_index = k_arr[:, 0] * 5 + k_arr[:, 1]
    lf_index = k_arr[:, 2] * 13 + phi_col
    return C, (ab_index, lf_index)


_FEATURES, _FLAT = _build_feature_matrix()
_N_FIRST = 16 * 4                       # value + (a, b, l) first derivatives
_FEATURES_FIRST = _FEATURES[:, :_N_FIRST]
_POW = np.arange(5.0)
_MAX = np.maximum.reduce          # x.max() without the ndarray method's Python wrapper


# Taylor table for the 13 function values a feature needs: [1, f1, f1', f1'', g1, g1', g1'',
# f1, f1', f1'', g1, g1', g1''] (the last six get the extra factor d, see _scale13).
_TAYLOR13 = np.zeros((_N_TAYLOR, 13))
_TAYLOR13[0, 0] = 1.0
_TAYLOR13[:, 1:7] = _TAYLOR.T
_TAYLOR13[:, 7:13] = _TAYLOR.T
_ORDER13 = np.r_[0, 1:7, 1:7]


def _powers(x: np.ndarray, count: int) -> np.ndarray:
    """``[1, x, x^2, ..., x^(count-1)]`` on a new last axis, by repeated products (one
    ``multiply.accumulate`` call instead of ``count`` float powers)."""
    out = np.empty(x.shape + (count,))
    out[..., 0] = 1.0
    out[..., 1:] = x[..., None]
    return np.multiply.accumulate(out, axis=-1)


def _scale13(d: np.ndarray) -> np.ndarray:
    """Factors turning ``[1, f1.., g1..]`` of ``x = u/d^2`` into ``[1, F, F', F'', G, G', G'']``
    of ``u`` and the same times ``d``: shape ``d.shape + (13,)``. Depends on ``d`` only."""
    d = np.asarray(d, dtype=float)[..., None]
    i1, i2 = 1.0 / d, 1.0 / (d * d)
    six = np.concatenate([-i2, -i2 * i2, -i2 * i2 * i2, i1, i2 * i1, i2 * i2 * i1], axis=-1)
    return np.concatenate([np.ones(d.shape), six, six * d], axis=-1)


def _jets(a, b, ell, d, first_only: bool = False, scale13=None) -> np.ndarray:
    """Jets of the transform ``[R t; 0 1]`` as 4x4 matrices: shape ``(..., 9, 4, 4)`` (or
    ``(..., 4, 4, 4)``) ordered value, d/da, d/db, d/dl, d2/da2, d2/dadb, d2/db2, d2/dadl,
    d2/dbdl (derivatives have a zero bottom row). ``scale13`` may be precomputed
    (:func:`_scale13` of ``d``)."""
    if scale13 is None:
        scale13 = _scale13(d)
    x = (a * a + b * b) / (d * d)
    if x.size and _MAX(x, axis=None) < _X_SERIES_ONLY:
        fx = _powers(x, _N_TAYLOR) @ _TAYLOR13
    else:
        fx = np.moveaxis(bend_functions(x), 0, -1)[..., _ORDER13 - 1]
        fx[..., 0] = 1.0
    lf1 = fx * scale13
    lf = np.concatenate([lf1, lf1 * ell[..., None]], axis=-1)
    ab = _powers(a, 5)[..., :, None] * _powers(b, 5)[..., None, :]
    f = ab.reshape(a.shape + (25,))[..., _FLAT[0]] * lf[..., _FLAT[1]]
    if first_only:
        return (f @ _FEATURES_FIRST).reshape(f.shape[:-1] + (4, 4, 4))
    return (f @ _FEATURES).reshape(f.shape[:-1] + (9, 4, 4))


# Rows: derivative in q (x, y, l); columns: the five stored second derivatives
# (aa, ab, bb, al, bl); entries: which rate (alpha, beta, gamma, or 3 = zero) multiplies them.
_HESS_RATE = np.array([[0, 1, 3, 2, 3],
                       [3, 0, 1, 3, 2],
                       [3, 3, 3, 0, 1]])


def local_jets(q_local: np.ndarray, qd_local: np.ndarray, sigma: np.ndarray, length: np.ndarray,
               d: np.ndarray, extensible: bool, scale13=None):
    """Local transforms and their derivatives for one or more segments.

    Parameters
    ----------
    q_local, qd_local : (..., k) segment coordinates ``(Dx, Dy[, dL])`` and their rates.
    sigma : (N,) arc fractions.  length, d : broadcastable to ``q_local[..., 0]``.

    Returns
    -------
    L : (..., N, 4, 4) transforms;  dL : (..., N, k, 4, 4) partials with respect to the
    coordinates;  dLd : (..., N, k, 4, 4) their time derivatives along ``qd_local``
    (``sum_m d2L/dq_j dq_m qd_m``). ``L' = sum_j dL_j qd_j`` and
    ``L'' (at zero acceleration) = sum_j dLd_j qd_j``.
    """
    k = 3 if extensible else 2
    length = np.asarray(length, dtype=float)[..., None]
    d = np.asarray(d, dtype=float)[..., None]
    a = q_local[..., 0:1] * sigma
    b = q_local[..., 1:2] * sigma
    ell = sigma * (length + (q_local[..., 2:3] if extensible else 0.0))
    E = _jets(a, b, ell, d, scale13=scale13)                    # (..., N, 9, 4, 4)
    # sigma^2 * rates, padded with a zero, gathered into the (k, 5) contraction matrix.
    s2 = sigma * sigma
    rates = np.zeros(q_local.shape[:-1] + sigma.shape + (4,))
    rates[..., :k] = qd_local[..., None, :] * s2[:, None]
    Rm = rates[..., _HESS_RATE[:k]]                             # (..., N, k, 5)
    flat = E[..., 4:, :, :].reshape(E.shape[:-3] + (5, 16))
    dLd = (Rm @ flat).reshape(Rm.shape[:-1] + (4, 4))
    dL = E[..., 1:1 + k, :, :] * sigma[:, None, None, None]
    return E[..., 0, :, :], dL, dLd


def local_jets_rates(q_local, qd_local, sigma, length, d, extensible, scale13=None):
    """:func:`local_jets` plus the contractions along ``qd_local``: returns
    ``L, dL, dLd, Ld, Ldd`` with ``Ld = sum_j dL_j qd_j`` and ``Ldd = sum_j dLd_j qd_j``
    (each ``(..., N, 4, 4)``), computed as small matrix products."""
    L, dL, dLd = local_jets(q_local, qd_local, sigma, length, d, extensible, scale13)
    k = dL.shape[-3]
    w = qd_local[..., None, None, :]               # (..., 1, 1, k): matmul broadcasts it
    Ld = (w @ dL.reshape(dL.shape[:-2] + (16,))).reshape(dL.shape[:-3] + (4, 4))
    Ldd = (w @ dLd.reshape(dLd.shape[:-2] + (16,))).reshape(dL.shape[:-3] + (4, 4))
    return L, dL, dLd, Ld, Ldd


def local_jets_first(q_local: np.ndarray, length: np.ndarray, d: np.ndarray, extensible: bool,
                     scale13=None):
    """Tip transform ``(..., 4, 4)`` and its partials ``(..., k, 4, 4)`` (sigma = 1).

    ``scale13`` may be precomputed (:func:`_scale13` of ``d`` broadcast to the segments'
    shape): the inverse kinematics calls this twice per frame with the same ``d``."""
    k = 3 if extensible else 2
    length = np.asarray(length, dtype=float)
    ell = length + (q_local[..., 2] if extensible else 0.0)
    if np.shape(d) != ell.shape:
        d = np.broadcast_to(d, ell.shape)
    E = _jets(q_local[..., 0], q_local[..., 1], ell, d, True, scale13)
    return E[..., 0, :, :], E[..., 1:1 + k, :, :]
