"""Kernels of the pressure-regulator model (``regulator.py``), shared with the plant's
integrator (``simulation/plant_kernels.py``), which runs them once per substep.

``bounds`` is the (2, m) array ``[p_min; p_max]`` (``p_max`` may be ``inf``); ``rate`` the
slew-rate limit in Pa/s (``inf``: unlimited); ``T`` the lag time constant (0: none).
"""
from __future__ import annotations

import math

import numpy as np

from ..jit import kernel


@kernel(allocates=False)
def sanitize_command(cmd, bounds, out):
    """Clamp ``cmd`` (m,) to ``bounds`` into ``out``; a command with any non-finite entry is
    replaced by 0 Pa in every channel (vent) first. Returns whether it vented."""
    m = cmd.shape[0]
    vented = False
    for i in range(m):
        if not math.isfinite(cmd[i]):
            vented = True
    for i in range(m):
        c = 0.0 if vented else cmd[i]
        out[i] = min(max(c, bounds[0, i]), bounds[1, i])
    return vented


@kernel(allocates=False)
def lag_gain(dt, T):
    """Fraction of the distance to a held command covered in ``dt`` by a first-order lag of
    time constant ``T``: ``1 - exp(-dt / T)`` (by ``expm1``, accurate for small ``dt``), or
    1 for ``T = 0``."""
    if T > 0.0:
        return -math.expm1(-dt / T)
    return 1.0


@kernel(allocates=False)
def regulator_substep(p, applied, gain, rate, dt, bounds, p_out):
    """Lag toward ``applied`` by ``gain``, rate limit ``rate * dt`` per step, clamp: the
    delivered pressure after ``dt`` into ``p_out`` (which may be ``p``)."""
    limited = math.isfinite(rate)
    step_max = rate * dt
    for i in range(p.shape[0]):
        change = (applied[i] - p[i]) * gain
        if limited:
            if change > step_max:
                change = step_max
            elif change < -step_max:
                change = -step_max
        p_out[i] = min(max(p[i] + change, bounds[0, i]), bounds[1, i])


@kernel
def regulator_step(p, pending, cmd, bounds, dt, T, rate, noise, p_out, measured_out,
                   pending_out):
    """One regulator step of ``dt`` with ``cmd`` held: sanitise and clamp the command, pass
    it through the delay line ``pending`` (d, m; oldest first; the shifted line goes into
    ``pending_out``), lag, rate limit, clamp into ``p_out`` and add ``noise`` (m,) (or none
    when ``noise`` is empty) into ``measured_out``. Returns whether the command vented."""
    m = p.shape[0]
    d = pending.shape[0]
    clean = np.empty(m)
    vented = sanitize_command(cmd, bounds, clean)
    if d > 0:
        applied = pending[0].copy()
        for k in range(d - 1):
            for i in range(m):
                pending_out[k, i] = pending[k + 1, i]
        for i in range(m):
            pending_out[d - 1, i] = clean[i]
    else:
        applied = clean
    regulator_substep(p, applied, lag_gain(dt, T), rate, dt, bounds, p_out)
    if noise.shape[0] > 0:
        for i in range(m):
            measured_out[i] = p_out[i] + noise[i]
    else:
        for i in range(m):
            measured_out[i] = p_out[i]
    return vented
