"""Inverse kinematics kernels: measured tip frames to the configuration of every segment.

Each segment is solved in the *measured* frame of the previous tip (``T_{i-1}^-1 T_i``), which
keeps the model error of one segment out of the next. Per segment, a closed-form start
(bending direction and angle from the rotation, length from the chord) is refined by
Gauss-Newton steps on the weighted pose misfit

    r = [(t(q) - t_meas) / L0,  (R(q) - R_meas) / sqrt(2)]        (12 entries),

so a pose off the PCC manifold yields the least-squares consistent ``q``. Past half a turn
the same pose is also reached by bending the other way by ``2 pi - theta``; with a previous
estimate bent more than a quarter turn, the branch closer to it is kept (continuity through
``theta = pi``), otherwise the branch with ``theta <= pi``.
"""
from __future__ import annotations

import numpy as np

from ..jit import kernel
from ..linalg import cholesky_solve
from .pcc import JET_DL, JET_L, JET_ROWS, local_jets

#: Weight of the rotation entries in the misfit (each off-manifold rotation error counts twice
#: among the nine entries of R).
ROTATION_WEIGHT = 1.0 / np.sqrt(2.0)


@kernel
def _rigid_inverse(T, out):
    """``out = T^-1`` for a homogeneous transform (4, 4): the rotation transposed."""
    for r in range(3):
        for c in range(3):
            out[r, c] = T[c, r]
        out[r, 3] = -(T[0, r] * T[0, 3] + T[1, r] * T[1, 3] + T[2, r] * T[2, 3])
        out[3, r] = 0.0
    out[3, 3] = 1.0


@kernel
def _matmul4(A, B, out):
    for r in range(4):
        for c in range(4):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c] \
                + A[r, 3] * B[3, c]


@kernel
def segment_ik(rel, L0, d, k, iterations, hint, has_hint, q):
    """Configuration ``q[:k]`` of one segment from its tip frame ``rel (4, 4)`` relative to its
    base; returns the residual (the norm of the linearised misfit after the last step)."""
    v0 = 0.5 * (rel[0, 2] - rel[2, 0])       # (Dx, Dy)/D sin(theta), averaged antisymmetric pairs
    v1 = 0.5 * (rel[1, 2] - rel[2, 1])
    s = np.hypot(v0, v1)
    c = 0.5 * (rel[0, 0] + rel[1, 1] + rel[2, 2] - 1.0)
    theta = np.arctan2(s, c)
    ratio = theta / s if s > 1e-9 else 1.0 + theta * theta / 6.0
    q[0] = d * ratio * v0
    q[1] = d * ratio * v1
    if has_hint and hint[0] * hint[0] + hint[1] * hint[1] > (0.5 * np.pi * d) ** 2:
        D = np.hypot(q[0], q[1])
        if D > 1e-12:
            m0 = -q[0] / D * (2.0 * np.pi * d - D)
            m1 = -q[1] / D * (2.0 * np.pi * d - D)
            if (m0 - hint[0]) ** 2 + (m1 - hint[1]) ** 2 < (q[0] - hint[0]) ** 2 \
                    + (q[1] - hint[1]) ** 2:
                q[0] = m0
                q[1] = m1
                theta = 2.0 * np.pi - theta
    if k == 3:
        # arc length from the chord: |t| = 2 (l / theta) |sin(theta / 2)|
        half = 0.5 * theta
        chord = np.sqrt(rel[0, 3] ** 2 + rel[1, 3] ** 2 + rel[2, 3] ** 2)
        chord_ratio = half / abs(np.sin(half)) if half > 1e-8 else 1.0 + half * half / 6.0
        q[2] = chord * chord_ratio - L0
    J = np.empty((JET_ROWS, 3, 4))             # the tip's jets (pcc.JET_*)
    r = np.empty(12)
    Jr = np.empty((k, 12))
    JJ = np.empty((k, k))
    Jtr = np.empty(k)
    delta = np.empty(k)
    chol = np.empty((k, k))
    wp = 1.0 / L0
    wr = ROTATION_WEIGHT
    steps = max(iterations, 0)
    for step in range(steps + 1):
        local_jets(q[0], q[1], q[2] if k == 3 else 0.0, 1.0, L0, d, k, J, 0, 0)
        for e in range(3):
            r[e] = (J[JET_L, e, 3] - rel[e, 3]) * wp
        for e in range(9):
            r[3 + e] = (J[JET_L, e // 3, e % 3] - rel[e // 3, e % 3]) * wr
        if step == steps:
            break
        for j in range(k):
            for e in range(3):
                Jr[j, e] = J[JET_DL + j, e, 3] * wp
            for e in range(9):
                Jr[j, 3 + e] = J[JET_DL + j, e // 3, e % 3] * wr
        for j in range(k):
            acc = 0.0
            for e in range(12):
                acc += Jr[j, e] * r[e]
            Jtr[j] = acc
            for m in range(k):
                acc = 0.0
                for e in range(12):
                    acc += Jr[j, e] * Jr[m, e]
                JJ[j, m] = acc
        if not cholesky_solve(JJ, Jtr, delta, chol):
            break                        # degenerate Jacobian: keep the closed-form start
        for j in range(k):
            q[j] -= delta[j]
        if step == steps - 1:
            # the residual of the last linearisation: equal to the true misfit to second
            # order in the step (exactly at convergence)
            for e in range(12):
                acc = 0.0
                for j in range(k):
                    acc += Jr[j, e] * delta[j]
                r[e] -= acc
            break
    total = 0.0
    for e in range(12):
        total += r[e] * r[e]
    return np.sqrt(total)


@kernel
def inverse_kinematics(seg_int, seg_f, tips, iterations, q_prev, has_prev, q, residual):
    """Configuration ``q (n,)`` and per-segment ``residual (S,)`` from tip frames
    ``tips (S, 4, 4)`` in the base frame (see the module doc). ``q_prev (n,)`` is the last
    estimate when ``has_prev``."""
    S = seg_int.shape[0]
    inv = np.empty((4, 4))
    rel = np.empty((4, 4))
    for i in range(S):
        start = seg_int[i, 0]
        k = seg_int[i, 1]
        if i == 0:
            rel[:] = tips[0]
        else:
            _rigid_inverse(tips[i - 1], inv)
            _matmul4(inv, tips[i], rel)
        residual[i] = segment_ik(rel, seg_f[i, 0], seg_f[i, 1], k, iterations,
                                 q_prev[start:start + k], has_prev, q[start:start + k])


@kernel
def mocap_to_tips(world_to_base, poses, marker_inv, tips):
    """Tip frames in the base ``world_to_base @ P_i @ marker_inv_i`` for rigid-body poses
    ``poses (S, 4, 4)`` in the mocap world."""
    tmp = np.empty((4, 4))
    for i in range(poses.shape[0]):
        _matmul4(world_to_base, poses[i], tmp)
        _matmul4(tmp, marker_inv[i], tips[i])


@kernel
def mocap_inverse_kinematics(seg_int, seg_f, world_to_base, marker_inv, poses, iterations,
                             q_prev, has_prev, q, residual):
    """:func:`mocap_to_tips` then :func:`inverse_kinematics`: one call per mocap frame."""
    tips = np.empty(poses.shape)
    mocap_to_tips(world_to_base, poses, marker_inv, tips)
    inverse_kinematics(seg_int, seg_f, tips, iterations, q_prev, has_prev, q, residual)
