"""Kernels of the simulated plant (``plant.py``): a whole :meth:`SimulatedPlant.advance` in
one call, and the disturbances it can evaluate inside that call.

Disturbances as data. The plant integrates ``qdd = B^-1 (A p - C qd - G - K q - D qd) + d(t)``;
``d`` is described by a kind code and a float array of parameters, so the kernel evaluates it
at every stage time without calling back into Python:

=================  =========================================================================
``DIST_NONE``      ``d = 0``
``DIST_PAPER``     params ``[t_on, t_off, a, o_0 .. o_{n-1}]``: ``d_i = a ((sin t, cos t,
                   sin t/2)[i mod 3] + (o_i if t_on <= t < t_off else 0))``
``DIST_CONSTANT``  params ``d`` (n,)
``DIST_TABLE``     values tabulated by the caller, ``table[s, stage]`` (n,) for substep ``s``
                   and stage ``0: t, 1: t + h/2, 2: t + h`` (an arbitrary Python callable:
                   evaluated before the call at exactly the times the kernel uses)
=================  =========================================================================

Integration (per substep of length ``h = min(internal_dt, until - t)``, while more than
1e-12 s remains): the regulator (command sanitised once per call, the delay line read in
place, lag, rate limit, clamp, plus the measurement noise drawn by the caller, one row per
substep), then semi-implicit Euler (``qd += h qdd; q += h qd``) or classical RK4 with the
delivered pressures held over the substep.
"""
from __future__ import annotations

import math

import numpy as np

from ..actuation.regulator_kernels import lag_gain, regulator_substep, sanitize_command
from ..jit import kernel
from ..model.kernels import accelerations as model_accelerations
from ..model.kernels import accelerations_in, model_work

DIST_NONE = 0
DIST_PAPER = 1
DIST_CONSTANT = 2
DIST_TABLE = 3

#: status codes of :func:`advance`
OK = 0
SINGULAR = 1        #: the inertia was singular at a finite state: ``info`` says where
OUT_OF_RANGE = 2    #: the state reached is non-finite or a segment length is <= 0

#: numba compiles a kernel once per *literal* integer argument, and once more for a counter
#: that starts as a literal ``0`` (type inference tries the literal before the loop widens it
#: to int64). The disturbance table's indices are therefore numpy integers (typed int64, as a
#: module global too): the row when there is no table, and the column of each RK4 stage (the
#: substep's start, middle and end). With literals, ``_qdd`` compiled six times, cold.
NO_ROW = np.int64(0)
AT_START, AT_MID, AT_END = np.int64(0), np.int64(1), np.int64(2)

#: layout of :func:`advance`'s ``info`` output: time and substeps reached
INFO_T = 0
INFO_SUBSTEPS = 1


@kernel(allocates=False)
def add_disturbance(kind, params, table, s, stage, t, out):
    """``out += d(t)`` for the disturbance ``(kind, params)`` (or ``table[s, stage]``)."""
    n = out.shape[0]
    if kind == DIST_PAPER:
        inside = params[0] <= t < params[1]
        gain = params[2]
        st = math.sin(t)
        ct = math.cos(t)
        sh = math.sin(0.5 * t)
        for i in range(n):
            r = i % 3
            base = st if r == 0 else (ct if r == 1 else sh)
            if inside:
                base = base + params[3 + i]
            out[i] += gain * base
    elif kind == DIST_CONSTANT:
        for i in range(n):
            out[i] += params[i]
    elif kind == DIST_TABLE:
        for i in range(n):
            out[i] += table[s, stage, i]


@kernel
def disturbance_value(kind, params, t, out):
    """``d(t)`` into ``out`` (n,) for a closed-form kind (the Python callables' body)."""
    for i in range(out.shape[0]):
        out[i] = 0.0
    add_disturbance(kind, params, np.empty((0, 1, out.shape[0])), NO_ROW, NO_ROW, t, out)


@kernel
def true_accelerations(model, q, qd, tau, t, dist_kind, dist_params, out):
    """``B^-1 (tau - C qd - G - K q - D qd) + d(t)`` into ``out`` for a closed-form
    disturbance; ``False`` when the inertia is not positive definite."""
    if not model_accelerations(model, q, qd, tau, out):
        return False
    add_disturbance(dist_kind, dist_params, np.empty((0, 1, out.shape[0])), NO_ROW, NO_ROW, t,
                    out)
    return True


@kernel(allocates=False)
def in_range(q, qd, dl_index, rest_length):
    """Finite ``q``, ``qd`` and every extensible segment longer than zero."""
    for i in range(q.shape[0]):
        if not (math.isfinite(q[i]) and math.isfinite(qd[i])):
            return False
    for j in range(dl_index.shape[0]):
        if not rest_length[j] + q[dl_index[j]] > 0.0:
            return False
    return True


@kernel(allocates=False)
def _qdd(model, q, qd, tau, t, dist_kind, dist_params, dist_table, s, stage, dl_index,
         rest_length, out, work):
    """True acceleration plus disturbance at ``(q, qd)`` into ``out``: ``OK``; ``SINGULAR``
    when the model finds the inertia not positive definite at a state inside the model's
    range, ``OUT_OF_RANGE`` when it does so outside it (non-finite, a length <= 0).
    ``work``: the model's scratch (``model.kernels.model_work``)."""
    if not accelerations_in(model, q, qd, tau, out, work):
        return SINGULAR if in_range(q, qd, dl_index, rest_length) else OUT_OF_RANGE
    add_disturbance(dist_kind, dist_params, dist_table, s, stage, t, out)
    return OK


@kernel
def advance(model, A, t, until, internal_dt, rk4, q, qd, p, pending, cmd, bounds, T, rate,
            noise, dist_kind, dist_params, dist_table, dl_index, rest_length, p_measured,
            info):
    """Integrate from ``t`` to ``until`` with the command ``cmd`` (m,) held.

    In place: ``q``, ``qd`` (n,), the delivered inputs ``p`` (m,) and the delay line
    ``pending`` (d, m; oldest first). ``model`` is the arm's ``kernel_params`` and ``A``
    (n, m) its actuation matrix; ``bounds`` (2, m), ``T``, ``rate`` the regulator's limits,
    lag and slew rate; ``noise`` (substeps, m) the measurement noise of each substep (or
    (0, m): none); ``dl_index``, ``rest_length`` the coordinate and rest length of every
    extensible segment's dL. Writes the measured inputs of the last substep into
    ``p_measured`` and ``info[INFO_T]``, ``info[INFO_SUBSTEPS]``. Returns

    - ``OK``;
    - ``SINGULAR``: the inertia was not positive definite at a state inside the model's
      range; ``q``, ``qd`` and ``info[INFO_T]`` are those at the start of that substep;
    - ``OUT_OF_RANGE``: the final state is non-finite or has a segment length <= 0, or the
      model failed at such a state (a substep's start or an RK4 stage), which ``q``, ``qd``
      then hold; ``info[INFO_T]`` is the start of that substep.

    While the model still evaluates, a state outside the range is integrated on, and the
    check of the final state reports it (one check per call, as the state turns non-finite
    within a few substeps of leaving the range)."""
    n = q.shape[0]
    m = p.shape[0]
    d = pending.shape[0]
    noisy = noise.shape[0] > 0
    clean = np.empty(m)
    sanitize_command(cmd, bounds, clean)
    tau = np.empty(n)
    k1v = np.empty(n)
    r = n if rk4 else 0                        # RK4 stages: unused by Euler
    k2q = np.empty(r)
    k3q = np.empty(r)
    k4q = np.empty(r)
    k2v = np.empty(r)
    k3v = np.empty(r)
    k4v = np.empty(r)
    qs = np.empty(r)
    work = model_work(n)                       # the model's scratch, for every substep
    s = np.int64(0)                            # int64 from the start (see NO_ROW)
    remaining = until - t
    while remaining > 1e-12:
        h = min(internal_dt, remaining)
        applied = pending[s] if s < d else clean
        regulator_substep(p, applied, lag_gain(h, T), rate, h, bounds, p)
        for i in range(n):
            acc = 0.0
            for j in range(m):
                acc += A[i, j] * p[j]
            tau[i] = acc
        status = _qdd(model, q, qd, tau, t, dist_kind, dist_params, dist_table, s, AT_START,
                      dl_index, rest_length, k1v, work)
        if status == OK and rk4:
            half = 0.5 * h
            for i in range(n):
                k2q[i] = qd[i] + half * k1v[i]
                qs[i] = q[i] + half * qd[i]
            status = _qdd(model, qs, k2q, tau, t + half, dist_kind, dist_params, dist_table,
                          s, AT_MID, dl_index, rest_length, k2v, work)
            if status == OK:
                for i in range(n):
                    k3q[i] = qd[i] + half * k2v[i]
                    qs[i] = q[i] + half * k2q[i]
                status = _qdd(model, qs, k3q, tau, t + half, dist_kind, dist_params,
                              dist_table, s, AT_MID, dl_index, rest_length, k3v, work)
                stage_qd = k3q
            else:
                stage_qd = k2q
            if status == OK:
                for i in range(n):
                    k4q[i] = qd[i] + h * k3v[i]
                    qs[i] = q[i] + h * k3q[i]
                status = _qdd(model, qs, k4q, tau, t + h, dist_kind, dist_params, dist_table,
                              s, AT_END, dl_index, rest_length, k4v, work)
                stage_qd = k4q
            if status == OK:
                sixth = h / 6.0
                for i in range(n):
                    q[i] = q[i] + sixth * (qd[i] + 2.0 * k2q[i] + 2.0 * k3q[i] + k4q[i])
                    qd[i] = qd[i] + sixth * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i])
            elif status == OUT_OF_RANGE:       # report the stage state that left the range
                for i in range(n):
                    q[i] = qs[i]
                    qd[i] = stage_qd[i]
        elif status == OK:                     # semi-implicit Euler
            for i in range(n):
                qd[i] = qd[i] + h * k1v[i]
                q[i] = q[i] + h * qd[i]
        # every substep: a segment shortened through zero length keeps a positive definite
        # inertia and may run on for many substeps (a long advance after a stall) until the
        # state is huge, and the cause would be reported as a singular inertia
        if status == OK and not in_range(q, qd, dl_index, rest_length):
            status = OUT_OF_RANGE
        if status != OK:
            info[INFO_T] = t
            info[INFO_SUBSTEPS] = s
            return status
        if noisy:
            for j in range(m):
                p_measured[j] = p[j] + noise[s, j]
        else:
            for j in range(m):
                p_measured[j] = p[j]
        t += h
        s += 1
        remaining = until - t
    if s == 0:
        for j in range(m):
            p_measured[j] = p[j]
    if d > 0 and s > 0:                          # the delay line after s pushes of ``clean``
        keep = d - s if s < d else 0
        for k in range(keep):
            for j in range(m):
                pending[k, j] = pending[k + s, j]
        for k in range(keep, d):
            for j in range(m):
                pending[k, j] = clean[j]
    info[INFO_T] = t
    info[INFO_SUBSTEPS] = s
    if not in_range(q, qd, dl_index, rest_length):
        return OUT_OF_RANGE
    return OK
