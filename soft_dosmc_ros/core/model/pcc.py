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
_N_TAYLOR = 12
_X_SWITCH = 1.0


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
_TAYLOR_REV = [_TAYLOR[:, j].reshape((6,) + (1,)) for j in range(_N_TAYLOR)]


def _series(x: np.ndarray) -> np.ndarray:
    shape = (6,) + (1,) * x.ndim
    acc = np.broadcast_to(_TAYLOR[:, -1].reshape(shape), (6,) + x.shape).copy()
    for j in range(_N_TAYLOR - 2, -1, -1):
        acc *= x
        acc += _TAYLOR[:, j].reshape(shape)
    return acc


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
    if xmax < _X_SWITCH:
        return _series(x)
    if x.min() >= _X_SWITCH:
        return _closed(x)
    small = x < _X_SWITCH
    return np.where(small, _series(np.where(small, x, 0.0)), _closed(np.where(small, _X_SWITCH, x)))


# --- jets in (a, b) ---------------------------------------------------------------------------
# A jet is an array whose first axis holds [value, d/da, d/db, d2/da2, d2/dadb, d2/db2].

def _times_a(jet: np.ndarray, a: np.ndarray) -> np.ndarray:
    out = jet * a
    out[1] += jet[0]
    out[3] += 2.0 * jet[1]
    out[4] += jet[2]
    return out


def _times_b(jet: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = jet * b
    out[2] += jet[0]
    out[4] += jet[1]
    out[5] += 2.0 * jet[2]
    return out


# Order of the 12 entries of the upper 3x4 block [R | t], row major.
_T_ENTRIES = [3, 7, 11]


def _entry_jets(a: np.ndarray, b: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Jets of the 12 entries of ``[R | t / (d l)]`` in ``(a, b)``: shape ``(6, ..., 12)``.

    The translation entries are returned without their ``d l`` factor (see module docstring).
    """
    x = (a * a + b * b) / (d * d)
    fx = bend_functions(x)
    inv_d2 = 1.0 / (d * d)
    # Derivatives of F(u) = -f1(x)/d^2 and G(u) = g1(x)/d with respect to u = x d^2.
    F0 = -fx[0] * inv_d2
    Fu = -fx[1] * inv_d2 * inv_d2
    Fuu = -fx[2] * inv_d2 * inv_d2 * inv_d2
    G0 = fx[3] / d
    Gu = fx[4] * inv_d2 / d
    Guu = fx[5] * inv_d2 * inv_d2 / d
    # Jets of F and G as functions of (a, b), stacked on a last axis [F, G].
    phi0 = np.stack((F0, G0), axis=-1)
    phiu = np.stack((Fu, Gu), axis=-1)
    phiuu = np.stack((Fuu, Guu), axis=-1)
    a_ = a[..., None]
    b_ = b[..., None]
    two_phiu = 2.0 * phiu
    jet = np.stack((phi0, a_ * two_phiu, b_ * two_phiu,
                    two_phiu + 4.0 * a_ * a_ * phiuu,
                    4.0 * a_ * b_ * phiuu,
                    two_phiu + 4.0 * b_ * b_ * phiuu))
    ja = _times_a(jet, a_)          # [aF, aG]
    jb = _times_b(jet, b_)          # [bF, bG]
    aaF = _times_a(ja[..., :1], a_)[..., 0]
    abF = _times_b(ja[..., :1], b_)[..., 0]
    bbF = _times_b(jb[..., :1], b_)[..., 0]
    aF, aG = ja[..., 0], ja[..., 1]
    bF, bG = jb[..., 0], jb[..., 1]
    G = jet[..., 1]
    entries = np.stack((aaF, abF, aG, -aF,
                        abF, bbF, bG, -bF,
                        -aG, -bG, aaF + bbF, G), axis=-1)
    entries[0, ..., 0] += 1.0
    entries[0, ..., 5] += 1.0
    entries[0, ..., 10] += 1.0
    return entries


def _as_matrices(block: np.ndarray, homogeneous: bool) -> np.ndarray:
    """``(..., 12)`` entries -> ``(..., 4, 4)``; the bottom row is ``[0 0 0 1]`` or zeros."""
    out = np.zeros(block.shape[:-1] + (4, 4))
    out[..., :3, :] = block.reshape(block.shape[:-1] + (3, 4))
    if homogeneous:
        out[..., 3, 3] = 1.0
    return out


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
    C = np.zeros((len(keys), 12 * len(blocks)))
    for b, block in enumerate(blocks):
        for e_idx, expr in enumerate(block):
            for k, v in expr.items():
                C[index[k], 12 * b + e_idx] = v
    k_arr = np.array(keys)
    # Flat index into the outer product (a^i)(b^j)(l^l)(phi) of shapes (5, 5, 2, 13).
    phi_col = np.where(k_arr[:, 3] == 0, 0, 1 + 3 * (k_arr[:, 3] - 1) + k_arr[:, 4])
    flat = ((k_arr[:, 0] * 5 + k_arr[:, 1]) * 2 + k_arr[:, 2]) * 13 + phi_col
    return C, flat


_FEATURES, _FLAT = _build_feature_matrix()
_N_FIRST = 12 * 4                       # value + (a, b, l) first derivatives
_FEATURES_FIRST = _FEATURES[:, :_N_FIRST]
_POW = np.arange(5.0)


def _jets(a, b, ell, d, first_only: bool = False) -> np.ndarray:
    """Jets of the 12 entries of ``[R | t]``: shape ``(..., 9, 12)`` (or ``(..., 4, 12)``)
    ordered value, d/da, d/db, d/dl, d2/da2, d2/dadb, d2/db2, d2/dadl, d2/dbdl."""
    x = (a * a + b * b) / (d * d)
    fx = bend_functions(x)                                     # (6, ...)
    inv_d2 = 1.0 / (d * d)
    scale = np.stack([-inv_d2, -inv_d2 ** 2, -inv_d2 ** 3,
                      1.0 / d, inv_d2 / d, inv_d2 ** 2 / d])    # (6, ...)
    phi = np.moveaxis(fx * scale, 0, -1)                        # F, F', F'', G, G', G''
    d_ = d[..., None] if np.ndim(d) else d
    feats = np.concatenate([np.ones(phi.shape[:-1] + (1,)), phi, phi * d_], axis=-1)
    ap = a[..., None] ** _POW
    bp = b[..., None] ** _POW
    lp = np.stack([np.ones_like(ell), ell], axis=-1)
    outer = (ap[..., :, None, None, None] * bp[..., None, :, None, None]
             * lp[..., None, None, :, None] * feats[..., None, None, None, :])
    f = outer.reshape(outer.shape[:-4] + (-1,))[..., _FLAT]
    if first_only:
        return (f @ _FEATURES_FIRST).reshape(f.shape[:-1] + (4, 12))
    return (f @ _FEATURES).reshape(f.shape[:-1] + (9, 12))


def _mat(block: np.ndarray, bottom: float) -> np.ndarray:
    out = np.zeros(block.shape[:-1] + (4, 4))
    out[..., :3, :] = block.reshape(block.shape[:-1] + (3, 4))
    out[..., 3, 3] = bottom
    return out


def local_jets(q_local: np.ndarray, qd_local: np.ndarray, sigma: np.ndarray, length: np.ndarray,
               d: np.ndarray, extensible: bool):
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
    d = np.broadcast_to(np.asarray(d, dtype=float)[..., None], q_local.shape[:-1] + sigma.shape)
    a = q_local[..., 0:1] * sigma
    b = q_local[..., 1:2] * sigma
    ell = sigma * (length + (q_local[..., 2:3] if extensible else 0.0))
    E = _jets(a, b, ell, d)                                     # (..., N, 9, 12)
    rates = qd_local[..., None, :] * sigma[:, None]             # (..., N, k): rates of a, b, l
    # Hessian in (a, b, l): rows/cols a, b, l; d2/dl2 = 0.
    Hs = E[..., 4:, :]
    zero = np.zeros_like(Hs[..., 0, :])
    H = np.stack([Hs[..., 0, :], Hs[..., 1, :], Hs[..., 3, :],
                  Hs[..., 1, :], Hs[..., 2, :], Hs[..., 4, :],
                  Hs[..., 3, :], Hs[..., 4, :], zero], axis=-2)
    H = H.reshape(H.shape[:-2] + (3, 3, 12))[..., :k, :k, :]
    s_ = sigma[:, None, None]
    dd = s_ * np.einsum("...jmc,...m->...jc", H, rates)         # (..., N, k, 12)
    L = _mat(E[..., 0, :], 1.0)
    dL = _mat(s_ * E[..., 1:1 + k, :], 0.0)
    dLd = _mat(dd, 0.0)
    return L, dL, dLd


def local_jets_first(q_local: np.ndarray, length: np.ndarray, d: np.ndarray, extensible: bool):
    """Tip transform ``(..., 4, 4)`` and its partials ``(..., k, 4, 4)`` (sigma = 1)."""
    k = 3 if extensible else 2
    length = np.asarray(length, dtype=float)
    ell = length + (q_local[..., 2] if extensible else 0.0)
    E = _jets(q_local[..., 0], q_local[..., 1], ell, np.broadcast_to(d, ell.shape), True)
    return _mat(E[..., 0, :], 1.0), _mat(E[..., 1:1 + k, :], 0.0)
