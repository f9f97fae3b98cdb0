"""Kernel of the emulated motion capture (``mocap.py``): the noise of one frame composed onto
its poses in one call. The random numbers are drawn by the caller, in the order the frame
always drew them."""
from __future__ import annotations

import math

from ..jit import kernel


@kernel(allocates=False)
def rotation_from_vector(w, R):
    """Rodrigues' formula: the rotation (3, 3) of rotation vector ``w`` (3,) into ``R``,
    ``I + sin(theta) K + (1 - cos(theta)) K^2`` with ``K`` the cross-product matrix of the
    unit axis ``w / theta`` (of ``w`` itself below ``theta = 1e-12`` rad, which gives the
    identity to within the angle)."""
    theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    safe = theta if theta > 1e-12 else 1.0
    x = w[0] / safe
    y = w[1] / safe
    z = w[2] / safe
    s = math.sin(theta)
    c1 = 1.0 - math.cos(theta)
    # K = [[0, -z, y], [z, 0, -x], [-y, x, 0]]; K^2 = k k^T - |k|^2 I, entry by entry
    R[0, 0] = 1.0 + c1 * (-z * z - y * y)
    R[0, 1] = -s * z + c1 * (x * y)
    R[0, 2] = s * y + c1 * (x * z)
    R[1, 0] = s * z + c1 * (y * x)
    R[1, 1] = 1.0 + c1 * (-z * z - x * x)
    R[1, 2] = -s * x + c1 * (y * z)
    R[2, 0] = -s * y + c1 * (z * x)
    R[2, 1] = s * x + c1 * (z * y)
    R[2, 2] = 1.0 + c1 * (-y * y - x * x)


@kernel
def perturb_poses(poses, dp, w):
    """Add the position noise ``dp`` (nseg, 3) to the poses (nseg, 4, 4) and turn each by the
    rotation of ``w`` (nseg, 3) on the right (body frame), in place; an empty ``dp`` or
    ``w`` (0 rows) leaves that part alone."""
    nseg = poses.shape[0]
    if dp.shape[0] > 0:
        for i in range(nseg):
            for r in range(3):
                poses[i, r, 3] += dp[i, r]
    if w.shape[0] > 0:
        R = poses[0, :3, :3].copy()
        for i in range(nseg):
            rotation_from_vector(w[i], R)
            for r in range(3):
                a0 = poses[i, r, 0]
                a1 = poses[i, r, 1]
                a2 = poses[i, r, 2]
                for c in range(3):
                    poses[i, r, c] = a0 * R[0, c] + a1 * R[1, c] + a2 * R[2, c]
