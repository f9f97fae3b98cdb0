"""Kernels of the velocity estimators (``velocity.py``): one call per update.

Every function is a numba kernel (:func:`~soft_dosmc_ros.core.jit.kernel`): pure, float64
arrays and scalars in, preallocated arrays out. A sample with any non-finite entry is
rejected *inside* the kernel before anything is written (the caller then keeps its state and
counts the rejection), so the finiteness test costs no extra call.

Kalman filter (white-jerk model, state ``x = (position, velocity, acceleration)`` per
coordinate, ``x`` of shape (3, n)): the prediction always uses the actual ``dt``; inside the
band ``[lo, hi]`` the steady gain (3, m) is used, outside it the one-step gain from the
steady posterior covariance propagated over ``dt`` (:func:`kalman_gap_gain`). ``m`` is 1 for
one tuning shared by every coordinate, else ``n``.

Savitzky-Golay: the window of samples (oldest first) is shifted by one, and the derivative at
the newest sample is ``w @ samples`` with the uniform weights scaled by the mean spacing, or
the exact least-squares weights on the actual sample times (:func:`savgol_weights_into`)
while an irregular interval is inside the window.
"""
from __future__ import annotations

import math

import numpy as np

from ..jit import kernel
from ..linalg import cholesky_solve


# --------------------------------------------------------------------------------- Kalman
# Columns of the Kalman tuning table (m, TUNING_COLUMNS), one row per distinct tuning (m = 1:
# one tuning shared by every coordinate; else m = n): one array argument instead of seven,
# since every argument costs dispatch time on the per-sample path.
GAIN = 0            # 0, 1, 2: steady gain, physical units
LAMBDA2 = 3         # jerk intensity in scaled units (unit noise, unit step)
POSTERIOR = 4       # 4 .. 12: steady posterior covariance (scaled), row-major 3 x 3
UNSCALE = 13        # 13, 14, 15: scaled -> physical units (1, 1/h, 1/h^2)
NOMINAL_DT = 16     # nominal period h, s
DT_LO = 17          # band of dt values that use the steady gain: [lo, hi]
DT_HI = 18
TUNING_COLUMNS = 19


@kernel(allocates=False)
def kalman_gap_gain(ratio, tuning, out):
    """One-step gain (3, m) into ``out`` after a step of ``ratio`` nominal periods.

    From the steady posterior covariance ``P`` and the jerk intensity ``lambda2`` of each row
    of ``tuning`` (both in scaled units: unit measurement noise, unit time step) the prior is
    ``F P F^T + lambda2 Q(ratio)``, with ``F`` the constant-acceleration transition over
    ``ratio`` and ``Q`` the white-jerk process noise, whose first column is
    ``(r^5 / 20, r^4 / 8, r^3 / 6)``; the gain ``prior[:, 0] / (prior[0, 0] + 1)`` is
    written in physical units."""
    r = ratio
    f01 = r
    f02 = 0.5 * r * r
    f12 = r
    q0 = (1.0 / 20.0) * r ** 5.0
    q1 = (1.0 / 8.0) * r ** 4.0
    q2 = (1.0 / 6.0) * r ** 3.0
    for c in range(tuning.shape[0]):
        row = tuning[c]
        P00 = row[POSTERIOR]
        P01 = row[POSTERIOR + 1]
        P02 = row[POSTERIOR + 2]
        P10 = row[POSTERIOR + 3]
        P11 = row[POSTERIOR + 4]
        P12 = row[POSTERIOR + 5]
        P20 = row[POSTERIOR + 6]
        P21 = row[POSTERIOR + 7]
        P22 = row[POSTERIOR + 8]
        # rows of F P, then their products with row 0 of F: the first column of F P F^T
        fp00 = P00 + f01 * P10 + f02 * P20
        fp01 = P01 + f01 * P11 + f02 * P21
        fp02 = P02 + f01 * P12 + f02 * P22
        fp10 = P10 + f12 * P20
        fp11 = P11 + f12 * P21
        fp12 = P12 + f12 * P22
        lam = row[LAMBDA2]
        prior0 = fp00 + fp01 * f01 + fp02 * f02 + lam * q0
        prior1 = fp10 + fp11 * f01 + fp12 * f02 + lam * q1
        prior2 = P20 + P21 * f01 + P22 * f02 + lam * q2
        s = prior0 + 1.0
        out[0, c] = prior0 / s * row[UNSCALE]
        out[1, c] = prior1 / s * row[UNSCALE + 1]
        out[2, c] = prior2 / s * row[UNSCALE + 2]


@kernel
def kalman_update(x, q, dt, tuning, x_out):
    """One Kalman update of ``x`` (3, n) with measurement ``q`` (n,) after ``dt`` into
    ``x_out``; ``False`` (nothing written) when ``q`` has a non-finite entry.

    Prediction over the actual ``dt``; the steady gain of ``tuning`` applies for
    ``lo <= dt <= hi``, else the gap gain (:func:`kalman_gap_gain`)."""
    n = q.shape[0]
    for i in range(n):
        if not math.isfinite(q[i]):
            return False
    m = tuning.shape[0]
    k = np.empty((3, m))
    if tuning[0, DT_LO] <= dt <= tuning[0, DT_HI]:
        for c in range(m):
            k[0, c] = tuning[c, GAIN]
            k[1, c] = tuning[c, GAIN + 1]
            k[2, c] = tuning[c, GAIN + 2]
    else:
        kalman_gap_gain(dt / tuning[0, NOMINAL_DT], tuning, k)
    shared = m == 1
    half = 0.5 * dt * dt
    for i in range(n):
        j = 0 if shared else i
        a = x[2, i]
        v = x[1, i]
        p0 = x[0, i] + dt * v + half * a
        p1 = v + dt * a
        r = q[i] - p0
        x_out[0, i] = p0 + k[0, j] * r
        x_out[1, i] = p1 + k[1, j] * r
        x_out[2, i] = a + k[2, j] * r
    return True


# ------------------------------------------------------------------------ Savitzky-Golay
@kernel
def savgol_weights_into(ages, degree, w):
    """Weights ``w`` (N,) of the derivative at age 0 of the least-squares polynomial of
    ``degree`` through samples at times ``-ages``; ``False`` if the fit is singular (fewer
    than ``degree + 1`` distinct times).

    In the scaled time ``tau = -ages / max(ages)`` (in [-1, 0], well conditioned) the
    coefficients are ``c = G^-1 V^T y`` with the Vandermonde ``V`` and ``G = V^T V``; the
    derivative at 0 is ``c_1``, so ``w = V G^-1 e_1 / max(ages)``: one solve of the
    (degree + 1)-square Gram system instead of ``N`` right-hand sides."""
    N = ages.shape[0]
    d1 = degree + 1
    scale = 0.0
    for k in range(N):
        if ages[k] > scale:
            scale = ages[k]
    if scale == 0.0:
        scale = 1.0
    V = np.empty((N, d1))
    for k in range(N):
        tau = -ages[k] / scale
        p = 1.0
        for j in range(d1):
            V[k, j] = p
            p *= tau
    G = np.zeros((d1, d1))
    for a in range(d1):
        for b in range(a + 1):
            s = 0.0
            for k in range(N):
                s += V[k, a] * V[k, b]
            G[a, b] = s
            G[b, a] = s
    e1 = np.zeros(d1)
    e1[1] = 1.0
    y = np.empty(d1)
    L = np.empty((d1, d1))
    if not cholesky_solve(G, e1, y, L):
        return False
    for k in range(N):
        s = 0.0
        for j in range(d1):
            s += V[k, j] * y[j]
        w[k] = s / scale
    return True


@kernel
def savgol_update(samples, times, q, dt, last_dt, exact_left, tolerance, unit_weights, degree,
                  samples_out, times_out, qd_out):
    """Shift ``q`` (n,) into the window ``samples`` (W, n) / ``times`` (W,) taken ``dt`` after
    the newest sample and write the derivative at it into ``qd_out``.

    Returns the new count of updates that still need exact weights, ``-1`` when ``q`` has a
    non-finite entry (nothing written) and ``-2`` if the exact fit was singular. The sample
    is irregular when ``|dt - last_dt| > tolerance * last_dt``: then, and for the
    ``W - 2`` updates after it (``exact_left``), the weights are the exact least squares on
    the sample times; otherwise ``unit_weights`` divided by the mean spacing."""
    W = samples.shape[0]
    n = q.shape[0]
    for i in range(n):
        if not math.isfinite(q[i]):
            return -1
    for k in range(W - 1):
        times_out[k] = times[k + 1]
        for i in range(n):
            samples_out[k, i] = samples[k + 1, i]
    newest = times[W - 1] + dt
    times_out[W - 1] = newest
    for i in range(n):
        samples_out[W - 1, i] = q[i]
    w = np.empty(W)
    irregular = abs(dt - last_dt) > tolerance * last_dt
    if irregular or exact_left > 0:
        ages = np.empty(W)
        for k in range(W):
            ages[k] = newest - times_out[k]
        if not savgol_weights_into(ages, degree, w):
            return -2
        left = W - 2 if irregular else exact_left - 1
    else:
        spacing = (newest - times_out[0]) / (W - 1)
        for k in range(W):
            w[k] = unit_weights[k] / spacing
        left = 0
    for i in range(n):
        s = 0.0
        for k in range(W):
            s += w[k] * samples_out[k, i]
        qd_out[i] = s
    return left
