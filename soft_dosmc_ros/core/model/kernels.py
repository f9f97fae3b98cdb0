"""Kernels of the whole chain: node kinematics, the dynamic terms, forward kinematics.

The arm is described to the kernels by ``params``, a tuple built once by
:attr:`~soft_dosmc_ros.core.model.arm.Arm.kernel_params`::

    (seg_int (S, 3) int64   [first coordinate, k (2 or 3), 0],
     seg_f   (S, 2) float   [rest length L0, reference radius d],
     sigma   (Q,)   float   Gauss-Legendre nodes on [0, 1],
     w       (S, Q, 3) float weights of the tracked vectors R e_x, R e_y, t at each node,
     gravity (3,)   float   in the base frame,
     K, D    (n,)   float   diagonal stiffness and damping,
     rot     int            1 if any segment has rotational inertia (else only t is tracked))

Dynamics from the distributed mass (see :mod:`.arm`): with ``J`` the Jacobian of a tracked
vector at a node and ``acc`` its second time derivative at zero acceleration,

    B = sum w J^T J,    C qd = sum w J^T acc,    G = -sum w_t J_t^T g.

Along the chain the prefix ``X`` (tip of the previous segment), its partials ``dX_j``, its
rates ``Xd = sum dX_j qd_j`` and ``Xdd`` are composed with a segment's local jets by the
product rule: ``T = X L``, ``dT_j = dX_j L`` (earlier coordinates) or ``X dL_j`` (own),
``Tdd = Xdd L + 2 Xd Ld + X Ldd``. Matrices are the top three rows of homogeneous transforms
(see :mod:`.pcc`). Everything is exact and analytic; nothing is differentiated numerically.
"""
from __future__ import annotations

import numpy as np

from ..jit import kernel, prange
from ..linalg import cholesky_solve
from .pcc import JET_DL, JET_H, JET_L, JET_ROWS, local_jets


#: the stack's layout (see :func:`_chain`): seven single matrices first (the prefix, its
#: rates, the local rates, the node's transform and acceleration), then 4 n partials, the
#: local partials' rates (3 rows) and the local jets (``pcc.JET_ROWS``)
_SINGLE_ROWS = 7
_HQ_ROWS = 3

# The chain's matrices are rows of one stack ``M (rows, 3, 4)`` (see :func:`_chain`) and the
# helpers below take row indices. Each reads a row's inputs into registers before it writes
# the row: written through a possibly aliasing output, the compiled product reloaded its
# inputs for every entry (the model evaluation was about 8 % slower, the same digits).

@kernel(inline=True)
def _row_product(M, a, b, hom, r, c0):
    """Row ``r`` of ``M[a] M[b]`` for (3, 4) tops of 4x4 matrices, ``(v0, v1, v2, v3)``,
    columns ``c0..3`` only (the others 0); ``hom`` is ``M[b]``'s bottom-right entry (1 for a
    transform, 0 for a derivative)."""
    a0 = M[a, r, 0]
    a1 = M[a, r, 1]
    a2 = M[a, r, 2]
    v3 = a0 * M[b, 0, 3] + a1 * M[b, 1, 3] + a2 * M[b, 2, 3]
    if hom != 0.0:
        v3 += M[a, r, 3] * hom
    v0 = v1 = v2 = 0.0
    if c0 == 0:
        v0 = a0 * M[b, 0, 0] + a1 * M[b, 1, 0] + a2 * M[b, 2, 0]
        v1 = a0 * M[b, 0, 1] + a1 * M[b, 1, 1] + a2 * M[b, 2, 1]
        v2 = a0 * M[b, 0, 2] + a1 * M[b, 1, 2] + a2 * M[b, 2, 2]
    return v0, v1, v2, v3


@kernel(inline=True)
def _compose(M, a, b, hom, o, c0):
    """``M[o] = M[a] M[b]``, columns ``c0..3`` (see :func:`_row_product`); ``o`` is neither
    ``a`` nor ``b``."""
    for r in range(3):
        v0, v1, v2, v3 = _row_product(M, a, b, hom, r, c0)
        if c0 == 0:
            M[o, r, 0] = v0
            M[o, r, 1] = v1
            M[o, r, 2] = v2
        M[o, r, 3] = v3


@kernel(inline=True)
def _compose_add(M, a, b, hom, scale, o, c0):
    """``M[o] += scale * M[a] M[b]`` (see :func:`_compose`)."""
    for r in range(3):
        v0, v1, v2, v3 = _row_product(M, a, b, hom, r, c0)
        if c0 == 0:
            M[o, r, 0] += scale * v0
            M[o, r, 1] += scale * v1
            M[o, r, 2] += scale * v2
        M[o, r, 3] += scale * v3


@kernel(inline=True)
def _zero(M, o, c0):
    """``M[o] = 0``, columns ``c0..3``."""
    for r in range(3):
        for c in range(c0, 4):
            M[o, r, c] = 0.0


@kernel(inline=True)
def _copy(M, x, o, c0):
    """``M[o] = M[x]``, columns ``c0..3``."""
    for r in range(3):
        for c in range(c0, 4):
            M[o, r, c] = M[x, r, c]


@kernel(inline=True)
def _local_rates(M, qd, start, k, dL, H, Hq, Ld, Ldd, c0):
    """Rates of the local transform along ``qd`` (its own coordinates ``start .. start+k-1``),
    columns ``c0..3``: ``M[Hq + j] = sum_m qd_m M[H + 3 j + m]`` (the rate of ``dL_j``),
    ``M[Ld] = sum_j qd_j M[dL + j]``, ``M[Ldd] = sum_j qd_j M[Hq + j]``. Summed entry by
    entry from zero in registers, in the order of a zeroed matrix summed into (which
    compiled to a ``memset`` call per matrix)."""
    for r in range(3):
        for c in range(c0, 4):
            ld = 0.0
            ldd = 0.0
            for j in range(k):
                hq = 0.0
                for m in range(k):
                    hq += qd[start + m] * M[H + 3 * j + m, r, c]
                M[Hq + j, r, c] = hq
                v = qd[start + j]
                ld += v * M[dL + j, r, c]
                ldd += v * hq
            M[Ld, r, c] = ld
            M[Ldd, r, c] = ldd


@kernel(inline=True)
def _add_node_terms(w, i, node, rot, gravity, M, dT0, tdd, top, B, Cqd, G):
    """``B += sum w J^T J``, ``C qd += sum w J^T acc``, ``G -= w_t J_t^T g`` of one node, from
    its partials ``M[dT0 + j]`` (``j < top``) and acceleration ``M[tdd]``; ``w[i, node]`` the
    node's weights (``R e_x, R e_y, t``). Only the upper triangle of ``B`` is written."""
    for ci in range(3):
        if ci < 2 and rot == 0:
            continue
        c = 3 if ci == 2 else ci
        wt = w[i, node, ci]
        if wt == 0.0:
            continue
        for j in range(top):
            Jj0 = M[dT0 + j, 0, c]
            Jj1 = M[dT0 + j, 1, c]
            Jj2 = M[dT0 + j, 2, c]
            Cqd[j] += wt * (Jj0 * M[tdd, 0, c] + Jj1 * M[tdd, 1, c] + Jj2 * M[tdd, 2, c])
            if ci == 2:
                G[j] -= wt * (Jj0 * gravity[0] + Jj1 * gravity[1] + Jj2 * gravity[2])
            for m in range(j, top):
                B[j, m] += wt * (Jj0 * M[dT0 + m, 0, c] + Jj1 * M[dT0 + m, 1, c]
                                 + Jj2 * M[dT0 + m, 2, c])


@kernel
def node_jets(params, q, qd, T, dT, Tdd, dTd):
    """Kinematics at every quadrature node of every segment for one state.

    Writes ``T (N, 3, 4)`` the node frames, ``dT (n, N, 3, 4)`` their partials, ``Tdd (N, 3, 4)``
    their second time derivative at zero acceleration and, unless ``dTd`` is empty
    (``(0, ...)``), ``dTd (n, N, 3, 4)`` the time derivative of the partials (for the
    Christoffel matrix ``C``). ``N = S Q``. Partials with respect to coordinates of later
    segments are zero. Without rotational inertia (``rot == 0``) and without ``dTd`` only the
    position column of the node arrays is written.

    Whether ``dTd`` is wanted is read from its shape, not passed as a constant: numba
    compiles a kernel once per literal argument, so ``True`` from one caller and ``False``
    from another would compile this kernel and the whole chain walk twice more (about 8 s
    each, cold)."""
    _chain(params, q, qd, True, dTd.shape[0] > 0, T, dT, Tdd, dTd, np.empty((0, 0)),
           np.empty(0), np.empty(0), chain_work(q.shape[0]))


@kernel(allocates=False)
def _chain(params, q, qd, store, want_jd, T, dT, Tdd, dTd, B, Cqd, G, M):
    """The chain walk of :func:`node_jets` (``store``: write the node arrays) or of
    :func:`dynamics` (not ``store``: add each node's terms to ``B`` (upper triangle),
    ``C qd``, ``G``, which the caller zeroed, and keep no node arrays). ``M``: the stack of
    :func:`chain_work`, whose contents on entry do not matter."""
    seg_int, seg_f, sigma, w, gravity, K, D, rot = params
    S = seg_int.shape[0]
    Q = sigma.shape[0]
    n = q.shape[0]
    # rows of the stack: the prefix X (the previous tip), its rates, the local transform's
    # rates, the node's transform and acceleration, then n rows each of the prefix's
    # partials and their rates and of the node's partials and their rates, the local
    # partials' rates Hq_j, and the local jets (pcc.JET_*: L, dL_j, H_jm)
    X, Xd, Xdd, Ld, Ldd, Tn, Tddn = 0, 1, 2, 3, 4, 5, 6
    dX = _SINGLE_ROWS
    dXd = dX + n
    dTn = dXd + n
    dTdn = dTn + n
    Hq = dTdn + n
    jets = Hq + _HQ_ROWS
    L = jets + JET_L
    dL = jets + JET_DL
    H = jets + JET_H
    _zero(M, X, 0)
    M[X, 0, 0] = M[X, 1, 1] = M[X, 2, 2] = 1.0
    if store:
        dT[:] = 0.0
        if want_jd:
            dTd[:] = 0.0
    for i in range(S):
        start = seg_int[i, 0]
        k = seg_int[i, 1]
        L0 = seg_f[i, 0]
        d = seg_f[i, 1]
        dx = q[start]
        dy = q[start + 1]
        dl = q[start + 2] if k == 3 else 0.0
        p = start                     # coordinates of the earlier segments: 0 .. p-1
        top = p + k
        last = i == S - 1
        for node in range(Q if last else Q + 1):   # the extra pass: the tip (sigma = 1)
            tip = node == Q
            s = 1.0 if tip else sigma[node]
            # a node needs only its tracked columns (the position alone for line masses); the
            # tip, which becomes the next prefix, needs the whole transform
            c0 = 0 if (tip or rot != 0 or want_jd) else 3
            local_jets(dx, dy, dl, s, L0, d, k, M, jets, c0)
            _local_rates(M, qd, start, k, dL, H, Hq, Ld, Ldd, c0)
            if i == 0:                 # the prefix is the base: X = I, Xd = Xdd = 0, no dX
                _copy(M, L, Tn, c0)
                for j in range(k):
                    _copy(M, dL + j, dTn + j, c0)
                _copy(M, Ldd, Tddn, c0)
                if want_jd:
                    for j in range(k):
                        _copy(M, Hq + j, dTdn + j, c0)
            else:
                _compose(M, X, L, 1.0, Tn, c0)
                for j in range(p):
                    _compose(M, dX + j, L, 1.0, dTn + j, c0)
                for j in range(k):
                    _compose(M, X, dL + j, 0.0, dTn + start + j, c0)
                _compose(M, Xdd, L, 1.0, Tddn, c0)
                _compose_add(M, Xd, Ld, 0.0, 2.0, Tddn, c0)
                _compose_add(M, X, Ldd, 0.0, 1.0, Tddn, c0)
            if want_jd and i > 0:      # rates of the partials: only for C itself
                for j in range(p):
                    _compose(M, dXd + j, L, 1.0, dTdn + j, c0)
                    _compose_add(M, dX + j, Ld, 0.0, 1.0, dTdn + j, c0)
                for j in range(k):
                    _compose(M, Xd, dL + j, 0.0, dTdn + start + j, c0)
                    _compose_add(M, X, Hq + j, 0.0, 1.0, dTdn + start + j, c0)
            if not tip and not store:
                _add_node_terms(w, i, node, rot, gravity, M, dTn, Tddn, top, B, Cqd, G)
            elif not tip:
                g = i * Q + node
                for r in range(3):
                    for c in range(c0, 4):
                        T[g, r, c] = M[Tn, r, c]
                        Tdd[g, r, c] = M[Tddn, r, c]
                        for j in range(top):
                            dT[j, g, r, c] = M[dTn + j, r, c]
                        if want_jd:
                            for j in range(top):
                                dTd[j, g, r, c] = M[dTdn + j, r, c]
        if not last:                  # the tip becomes the next segment's prefix
            # Xd = d/dt (X L) = Xd L + X Ld, from the old prefix before it changes; Ldd is
            # free now and takes the new Xd
            if i == 0:
                _copy(M, Ld, Ldd, 0)
            else:
                _compose(M, Xd, L, 1.0, Ldd, 0)
                _compose_add(M, X, Ld, 0.0, 1.0, Ldd, 0)
            for r in range(3):
                for c in range(4):
                    M[Xd, r, c] = M[Ldd, r, c]
                    M[X, r, c] = M[Tn, r, c]
                    M[Xdd, r, c] = M[Tddn, r, c]
                    for j in range(top):
                        M[dX + j, r, c] = M[dTn + j, r, c]
                        if want_jd:
                            M[dXd + j, r, c] = M[dTdn + j, r, c]


@kernel
def _scratch(params, n):
    N = params[0].shape[0] * params[2].shape[0]
    return (np.empty((N, 3, 4)), np.empty((n, N, 3, 4)), np.empty((N, 3, 4)),
            np.empty((n, N, 3, 4)))


@kernel
def chain_work(n):
    """The stack of one chain walk of ``n`` coordinates (rows of (3, 4) matrices, see
    :func:`_chain`): allocated once by a caller that evaluates the model many times
    (:func:`model_work`), else per call."""
    return np.zeros((_SINGLE_ROWS + 4 * n + _HQ_ROWS + JET_ROWS, 3, 4))


@kernel
def model_work(n):
    """Scratch of :func:`dynamics_in`, :func:`terms_in` and :func:`accelerations_in` for
    ``n`` coordinates: ``(stack, B, Cqd, G, rhs, L, no nodes, no partials)``; reusable from
    call to call."""
    return (chain_work(n), np.empty((n, n)), np.empty(n), np.empty(n), np.empty(n),
            np.empty((n, n)), np.empty((0, 3, 4)), np.empty((0, 0, 3, 4)))


@kernel
def dynamics(params, q, qd, B, Cqd, G):
    """``B (n, n)``, ``C qd (n,)`` and ``G (n,)`` at one state."""
    dynamics_in(params, q, qd, B, Cqd, G, model_work(q.shape[0]))


@kernel(allocates=False)
def dynamics_in(params, q, qd, B, Cqd, G, work):
    """:func:`dynamics` with the scratch ``work`` of :func:`model_work`: each node's terms are
    added as the chain walk reaches it (no node arrays), in the order of the nodes."""
    B[:] = 0.0
    Cqd[:] = 0.0
    G[:] = 0.0
    nodes, partials = work[6], work[7]
    _chain(params, q, qd, False, False, nodes, partials, nodes, partials, B, Cqd, G, work[0])
    n = B.shape[0]
    for j in range(n):
        for m in range(j + 1, n):
            B[m, j] = B[j, m]


@kernel
def terms(params, q, qd, B, Cqd, G, Kq, Dqd, F):
    """All terms of (1) and the drift ``F = -B^-1 (C qd + G + K q + D qd)`` of (3) at one
    state, by a Cholesky solve. Returns ``False`` when ``B`` is not positive definite (then
    ``F`` is undefined)."""
    return terms_in(params, q, qd, B, Cqd, G, Kq, Dqd, F, model_work(q.shape[0]))


@kernel(allocates=False)
def terms_in(params, q, qd, B, Cqd, G, Kq, Dqd, F, work):
    """:func:`terms` with the scratch ``work`` of :func:`model_work`."""
    K = params[5]
    D = params[6]
    dynamics_in(params, q, qd, B, Cqd, G, work)
    n = q.shape[0]
    h = work[4]
    for j in range(n):
        Kq[j] = K[j] * q[j]
        Dqd[j] = D[j] * qd[j]
        h[j] = -(Cqd[j] + G[j] + Kq[j] + Dqd[j])
    return cholesky_solve(B, h, F, work[5])


@kernel
def accelerations(params, q, qd, tau_q, qdd):
    """``qdd = B^-1 (tau_q - C qd - G - K q - D qd)``; ``False`` if ``B`` is not positive
    definite. The plant's hot path: callable from other kernels."""
    return accelerations_in(params, q, qd, tau_q, qdd, model_work(q.shape[0]))


@kernel(allocates=False)
def accelerations_in(params, q, qd, tau_q, qdd, work):
    """:func:`accelerations` with the scratch ``work`` of :func:`model_work` (allocated once
    by the plant's integrator for all its substeps)."""
    K = params[5]
    D = params[6]
    n = q.shape[0]
    B, Cqd, G, rhs = work[1], work[2], work[3], work[4]
    dynamics_in(params, q, qd, B, Cqd, G, work)
    for j in range(n):
        rhs[j] = tau_q[j] - Cqd[j] - G[j] - K[j] * q[j] - D[j] * qd[j]
    return cholesky_solve(B, rhs, qdd, work[5])


@kernel(parallel=True)
def dynamics_batch(params, q, qd, B, Cqd, G):
    """:func:`dynamics` for states ``q, qd (M, n)``, in parallel over the states."""
    for s in prange(q.shape[0]):
        dynamics(params, q[s], qd[s], B[s], Cqd[s], G[s])


@kernel
def dynamics_serial(params, q, qd, B, Cqd, G):
    """:func:`dynamics_batch` on this thread alone: for a handful of states, starting the
    worker threads costs more than the states themselves."""
    for s in range(q.shape[0]):
        dynamics(params, q[s], qd[s], B[s], Cqd[s], G[s])


@kernel(parallel=True)
def terms_batch(params, q, qd, B, Cqd, G, Kq, Dqd, F, ok):
    """:func:`terms` for states ``(M, n)`` in parallel; ``ok (M,)`` flags a definite ``B``."""
    for s in prange(q.shape[0]):
        ok[s] = terms(params, q[s], qd[s], B[s], Cqd[s], G[s], Kq[s], Dqd[s], F[s])


@kernel
def coriolis(params, q, qd, C):
    """The Christoffel-symbol matrix ``C(q, qd) = sum w J^T dJ/dt`` (n, n)."""
    seg_int, seg_f, sigma, w, gravity, K, D, rot = params
    n = q.shape[0]
    T, dT, Tdd, dTd = _scratch(params, n)
    node_jets(params, q, qd, T, dT, Tdd, dTd)
    Q = sigma.shape[0]
    C[:] = 0.0
    for i in range(seg_int.shape[0]):
        for node in range(Q):
            g = i * Q + node
            for ci in range(3):
                if ci < 2 and rot == 0:
                    continue
                c = 3 if ci == 2 else ci
                wt = w[i, node, ci]
                for j in range(n):
                    for m in range(n):
                        C[j, m] += wt * (dT[j, g, 0, c] * dTd[m, g, 0, c]
                                         + dT[j, g, 1, c] * dTd[m, g, 1, c]
                                         + dT[j, g, 2, c] * dTd[m, g, 2, c])


@kernel
def node_kinematics(params, q, qd, T, dT, Tdd):
    """Node frames, their partials and accelerations (see :func:`node_jets`)."""
    node_jets(params, q, qd, T, dT, Tdd, dT[:0])


@kernel
def gravitational_energy(params, q, U):
    """``U[s] = -sum m_k g . p_k`` over the nodes, for states ``q (M, n)``."""
    seg_int, seg_f, sigma, w, gravity, K, D, rot = params
    n = q.shape[1]
    Q = sigma.shape[0]
    for s in range(q.shape[0]):
        T, dT, Tdd, dTd = _scratch(params, n)
        node_jets(params, q[s], np.zeros(n), T, dT, Tdd, dTd[:0])
        acc = 0.0
        for i in range(seg_int.shape[0]):
            for node in range(Q):
                g = i * Q + node
                acc -= w[i, node, 2] * (gravity[0] * T[g, 0, 3] + gravity[1] * T[g, 1, 3]
                                        + gravity[2] * T[g, 2, 3])
        U[s] = acc


@kernel
def frames(params, q, sigma_out, out):
    """Backbone frames at arc fractions ``sigma_out (m,)`` of every segment for states
    ``q (M, n)``: ``out (M, S, m, 4, 4)`` in the base frame. ``sigma_out[-1] == 1`` gives the
    tip frames (forward kinematics)."""
    seg_int, seg_f = params[0], params[1]
    S = seg_int.shape[0]
    # the stack: the local jets (pcc.JET_*), then the prefix X, the next prefix and a node
    X, Xn, Tn = JET_ROWS, JET_ROWS + 1, JET_ROWS + 2
    M = np.empty((JET_ROWS + 3, 3, 4))
    for s in range(q.shape[0]):
        _zero(M, X, 0)
        M[X, 0, 0] = M[X, 1, 1] = M[X, 2, 2] = 1.0
        for i in range(S):
            start = seg_int[i, 0]
            k = seg_int[i, 1]
            dl = q[s, start + 2] if k == 3 else 0.0
            for m in range(sigma_out.shape[0]):
                local_jets(q[s, start], q[s, start + 1], dl, sigma_out[m], seg_f[i, 0],
                           seg_f[i, 1], k, M, 0, 0)
                _compose(M, X, JET_L, 1.0, Tn, 0)
                for r in range(3):
                    for c in range(4):
                        out[s, i, m, r, c] = M[Tn, r, c]
                out[s, i, m, 3, :3] = 0.0
                out[s, i, m, 3, 3] = 1.0
            if i < S - 1:
                local_jets(q[s, start], q[s, start + 1], dl, 1.0, seg_f[i, 0], seg_f[i, 1], k,
                           M, 0, 0)
                _compose(M, X, JET_L, 1.0, Xn, 0)
                _copy(M, Xn, X, 0)
