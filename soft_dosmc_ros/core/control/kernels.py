"""Kernels of the control laws: one call per ``step`` (box actuators), two around a Python
``saturate`` otherwise.

Every function here is a numba kernel (:func:`~soft_dosmc_ros.core.jit.kernel`): float64
arrays and scalars in, preallocated arrays out, an ``int`` status back. The formulas and their
corner cases are those of the law modules' docstrings (:mod:`.dosmc`, :mod:`.gc_pid`,
:mod:`.ismc`) and of :mod:`.common` (the saturation round trip); those modules validate
shapes, call the kernels and turn a negative status into the named error.

Shapes: ``n`` coordinates. Every constant of a law is in one read-only array ``P`` built
once by the law (:func:`.common.pack_parameters`): its vector gains in the first ``n``
columns of the first rows (indices ``D_*``, ``G_*``, ``I_*`` below), then the box bounds of
its actuator map (rows ``P[-3]``, ``P[-2]``: lower, upper; infinite when ``saturate`` is not
a box clip) and its scalar parameters in the last row ``P[-1]`` (indices ``DC_*``, ``GC_*``,
``IC_*``), so a call carries few arguments (a numba call costs 0.1-0.2 us per array
argument, more than the arithmetic of a tick). Every per-tick result is a row of one
``(OUT_ROWS, n)`` output array ``out``.

Status codes (negative: the Python caller raises; see ``common.STATUS_MESSAGES``):
``B_NONFINITE`` (``terms.B`` has a non-finite entry: checked first, since ``B`` only
multiplies and a clipping actuator could hide it), ``COMMAND_NONFINITE`` (the law's command,
``u_c`` or ``tau_c``, is not finite: one of its inputs is), ``TAU_Q_NONFINITE`` (``B u_c``
overflowed: what :meth:`ActuatorMap.saturate` refuses), ``U_C_SINGULAR`` / ``U_SINGULAR``
(``B^-1 tau_c`` / ``B^-1 tau`` not finite or ``B`` exactly singular), ``ZETA_NONFINITE``,
``STATE_SHAPE`` (the law's state vector is not of length ``n``: checked here, where it is
free, since numba does not check bounds).
Non-negative: bit flags ``SATURATED`` (some coordinate saturated) and ``STATE_UPDATED``
(DOSMC: ``zeta`` changed this tick).
"""
from __future__ import annotations

import math

import numpy as np

from ..actuation.chambers import clip_box
from ..jit import kernel
from ..linalg import lu_solve_vector

#: A coordinate counts as saturated when ``saturate`` moved it by more than
#: ``SAT_ATOL + SAT_RTOL * |tau_c|`` (a projection may perturb feasible values at round-off).
SAT_ATOL = 1e-12
SAT_RTOL = 1e-9

#: Boundary layers narrower than this are treated as the exact sign (avoids overflow in x/phi).
PHI_MIN = 1e-12

#: Floor on |e| in ``|e|^(nu-1)`` (only reached on the s_bar = 0 branch, where ed ~ 0 too).
E_FLOOR = 1e-300

# status codes (see the module docstring)
B_NONFINITE = -1
COMMAND_NONFINITE = -2
TAU_Q_NONFINITE = -3
U_C_SINGULAR = -4
U_SINGULAR = -5
ZETA_NONFINITE = -6
STATE_SHAPE = -7
SATURATED = 1
STATE_UPDATED = 2

# rows of the output array ``out`` of every law kernel
OUT_E, OUT_TAU_C, OUT_U_C, OUT_TAU, OUT_U, OUT_DELTA_U, OUT_S, OUT_STATE = range(8)
OUT_ROWS = 8

# DOSMC: rows of P, entries of its last row
D_ALPHA, D_BETA, D_KAPPA1, D_KAPPA2, D_KZETA, D_HBAR1, D_HBAR2 = range(7)
DC_NU, DC_DELTA, DC_IOTA1, DC_IOTA2, DC_RHO, DC_SIGMA, DC_PHI, DC_USE_LAW, DC_SUBSTEPS = range(9)
# GC-PID
G_KP, G_KD, G_KI = range(3)
GC_ELASTIC, GC_ANTI_WINDUP = range(2)
# ISMC
I_K1, I_K2, I_ETA, I_KS = range(4)
IC_PHI, IC_ANTI_WINDUP = range(2)


# --------------------------------------------------------------------------- scalar pieces
@kernel(inline=True)
def sign(x):
    """``numpy.sign`` of a float: -1, 0 or 1 (``sgn(0) = 0``), NaN for NaN."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    if x == 0.0:
        return 0.0
    return x


@kernel(inline=True)
def layer_sign(x, phi):
    """The boundary-layer sign ``clip(x / phi, -1, 1)``, or :func:`sign` when
    ``phi <= PHI_MIN``; NaN stays NaN."""
    if phi <= PHI_MIN:
        return sign(x)
    v = x / phi
    if v < -1.0:
        return -1.0
    if v > 1.0:
        return 1.0
    return v


@kernel(inline=True)
def surface_point(e, ed, alpha, beta, nu, delta, iota1, iota2):
    """``(s, s_nu, sdot_nu)`` of (12)-(13) for one coordinate (see :mod:`.dosmc`).

    The C1 blend ``(iota1 + iota2 |e|) e`` applies where ``|e| < delta`` and
    ``s_bar = ed + alpha e + beta sig(e)^nu != 0``; elsewhere ``sig(e)^nu`` with the slope
    ``nu max(|e|, E_FLOOR)^(nu-1)`` (finite at ``e = 0``, where ``ed`` multiplies it).
    (``|e|^(nu-1)`` as ``|e|^nu / |e|`` would save a ``pow`` but not give numpy's digits.)"""
    ae = abs(e)
    lin = alpha * e
    sig_nu = sign(e) * ae ** nu
    if ae < delta and ed + lin + beta * sig_nu != 0.0:
        s_nu = (iota1 + iota2 * ae) * e
        slope = iota1 + (2.0 * iota2) * ae
    else:
        s_nu = sig_nu
        slope = nu * (E_FLOOR if ae < E_FLOOR else ae) ** (nu - 1.0)
    return ed + lin + beta * s_nu, s_nu, slope * ed


@kernel(inline=True)
def all_finite(x):
    """Every entry of the 1-D or 2-D array ``x`` finite."""
    for v in x.ravel():
        if not math.isfinite(v):
            return False
    return True


@kernel(inline=True)
def scalars(P):
    """The scalar parameters of a law: the last row of ``P``."""
    return P[P.shape[0] - 1]


@kernel(inline=True)
def clip_to_box(P, out):
    """``tau = clip(tau_c, P[-3], P[-2])`` (rows of ``out``); ``False`` if ``tau_c`` is not
    finite (what :meth:`ActuatorMap.saturate` refuses)."""
    rows = P.shape[0]
    return clip_box(out[OUT_TAU_C], P[rows - 3], P[rows - 2], out[OUT_TAU])


# --------------------------------------------------------------------------- vector maps
@kernel
def sgn_into(x, phi, out):
    """:func:`layer_sign` element-wise (``phi`` per element) into ``out``."""
    for i in range(x.shape[0]):
        out[i] = layer_sign(x[i], phi[i])


@kernel
def sig_into(x, power, phi, out):
    """``|x|^p layer_sign(x, phi)`` element-wise (``power``, ``phi`` per element)."""
    for i in range(x.shape[0]):
        out[i] = abs(x[i]) ** power[i] * layer_sign(x[i], phi[i])


@kernel
def sliding_surface_into(e, ed, alpha, beta, nu, delta, out):
    """:func:`surface_point` per coordinate; ``out`` (3, n) gets ``s``, ``s_nu``,
    ``sdot_nu``."""
    iota1 = (2.0 - nu) * delta ** (nu - 1.0)
    iota2 = (nu - 1.0) * delta ** (nu - 2.0)
    for i in range(e.shape[0]):
        out[0, i], out[1, i], out[2, i] = surface_point(e[i], ed[i], alpha[i], beta[i], nu,
                                                        delta, iota1, iota2)


# --------------------------------------------------------------------------- round trip
@kernel(inline=True)
def mat_vec(B, x, out):
    """``out = B x`` for a square ``B``, by BLAS ``dgemv`` (``np.dot``): the digits of
    numpy's ``B @ x``, which a plain loop (0.2 us faster) does not reproduce; closed loops
    amplify such round-off (the golden series of the numpy core)."""
    np.dot(B, x, out)


@kernel(inline=True)
def solve_finite(B, b, x):
    """``x = B^-1 b`` by LU; ``False`` (``x`` set to NaN) when ``B`` is exactly singular or
    the result is not finite."""
    if lu_solve_vector(B, b, x) and all_finite(x):
        return True
    for i in range(x.shape[0]):
        x[i] = np.nan
    return False


@kernel(inline=True)
def command_from_u(B, out):
    """``tau_c = B u_c`` (rows of ``out``) after checking ``u_c``; a status code."""
    if not all_finite(out[OUT_U_C]):
        return COMMAND_NONFINITE
    mat_vec(B, out[OUT_U_C], out[OUT_TAU_C])
    return 0


@kernel(inline=True)
def command_from_tau(B, out):
    """``u_c = B^-1 tau_c`` (rows of ``out``) after checking ``tau_c``; a status code."""
    if not all_finite(out[OUT_TAU_C]):
        return COMMAND_NONFINITE
    if not solve_finite(B, out[OUT_TAU_C], out[OUT_U_C]):
        return U_C_SINGULAR
    return 0


@kernel(inline=True)
def round_trip(B, out, saturated):
    """Given ``tau_c``, ``u_c`` and the feasible ``tau`` (rows of ``out``): the ``saturated``
    flags, ``u = B^-1 tau`` (a solve only when something saturated, else ``u = u_c``) and
    ``delta_u = u - u_c`` (exactly 0 when nothing saturated). ``SATURATED``, 0 or
    ``U_SINGULAR``."""
    tau_c = out[OUT_TAU_C]
    tau = out[OUT_TAU]
    n = tau.shape[0]
    any_sat = False
    for i in range(n):
        saturated[i] = abs(tau[i] - tau_c[i]) > SAT_ATOL + SAT_RTOL * abs(tau_c[i])
        any_sat = any_sat or saturated[i]
    u_c = out[OUT_U_C]
    u = out[OUT_U]
    delta_u = out[OUT_DELTA_U]
    if not any_sat:
        for i in range(n):
            u[i] = u_c[i]
            delta_u[i] = 0.0
        return 0
    if not solve_finite(B, tau, u):
        return U_SINGULAR
    for i in range(n):
        delta_u[i] = u[i] - u_c[i]
    return SATURATED


@kernel(inline=True)
def integral_update(xi, dt, anti_windup, out, saturated, any_sat):
    """``xi + dt e`` into row ``OUT_STATE``; with ``anti_windup`` a saturated coordinate
    integrates only where that unwinds its excess, ``(tau_c - tau)_i e_i > 0``."""
    e = out[OUT_E]
    tau_c = out[OUT_TAU_C]
    tau = out[OUT_TAU]
    nxt = out[OUT_STATE]
    gate = anti_windup and any_sat
    for i in range(xi.shape[0]):
        inc = e[i]
        if gate and saturated[i] and not (tau_c[i] - tau[i]) * e[i] > 0.0:
            inc = 0.0
        nxt[i] = xi[i] + dt * inc


# --------------------------------------------------------------------------- DOSMC
@kernel
def zeta_update(P, dt, zeta, delta_u, s, z):
    """The saturation law (16) over one tick into ``z`` (may not alias ``zeta``): exact
    splitting (a) exponential decay with input ``Delta_u``, (b) ``|zeta|^(1-rho)`` shrinking
    linearly, (c) the radial pull ``(|zeta|^2)' = -2 (s.Delta_u + |Delta_u|^2/2)`` outside the
    dead zone, clamped at ``|zeta| = sigma`` when inward (see :mod:`.dosmc`)."""
    n = zeta.shape[0]
    c = scalars(P)
    steps = int(c[DC_SUBSTEPS])
    h = dt / steps
    one_m_rho = 1.0 - c[DC_RHO]
    inv = 1.0 / one_m_rho
    sigma2 = c[DC_SIGMA] * c[DC_SIGMA]
    sdu = 0.0
    dudu = 0.0
    for i in range(n):
        sdu += s[i] * delta_u[i]
        dudu += delta_u[i] * delta_u[i]
    pull = sdu + 0.5 * dudu
    for i in range(n):
        z[i] = zeta[i]
    for _ in range(steps):
        r2 = 0.0
        for i in range(n):
            hbar1 = P[D_HBAR1, i]
            decay = np.exp(-hbar1 * h)
            gain = (1.0 - decay) / hbar1
            shrink = one_m_rho * P[D_HBAR2, i] * h
            zi = z[i] * decay + gain * delta_u[i]                        # (a)
            m = abs(zi) ** one_m_rho - shrink                            # (b)
            zi = sign(zi) * (0.0 if m < 0.0 else m) ** inv
            z[i] = zi
            r2 += zi * zi
        if pull != 0.0 and r2 > sigma2:                                  # (c)
            r2_new = r2 - 2.0 * pull * h
            if pull > 0.0 and r2_new < sigma2:
                r2_new = sigma2
            f = np.sqrt(r2_new / r2)
            for i in range(n):
                z[i] = z[i] * f


@kernel
def dosmc_command(P, q, qd, q_d, qd_d, qdd_d, F, d_hat, zeta, B, out):
    """Rows ``e``, ``s``, ``u_c`` (15) and ``tau_c = B u_c`` of ``out``; a status code."""
    if zeta.shape[0] != q.shape[0]:
        return STATE_SHAPE
    if not all_finite(B):
        return B_NONFINITE
    c = scalars(P)
    nu = c[DC_NU]
    delta = c[DC_DELTA]
    iota1 = c[DC_IOTA1]
    iota2 = c[DC_IOTA2]
    rho = c[DC_RHO]
    phi = c[DC_PHI]
    use_law = c[DC_USE_LAW] != 0.0
    for i in range(q.shape[0]):
        e = q[i] - q_d[i]
        ed = qd[i] - qd_d[i]
        s, _, sdot_nu = surface_point(e, ed, P[D_ALPHA, i], P[D_BETA, i], nu, delta,
                                      iota1, iota2)
        power = abs(s) ** rho * layer_sign(s, phi)
        u_c = qdd_d[i] - F[i] - (P[D_BETA, i] * sdot_nu + P[D_ALPHA, i] * ed
                                 + P[D_KAPPA1, i] * s + P[D_KAPPA2, i] * power)
        u_c = u_c - d_hat[i]
        if use_law:
            u_c = u_c + P[D_KZETA, i] * zeta[i]
        out[OUT_E, i] = e
        out[OUT_S, i] = s
        out[OUT_U_C, i] = u_c
    return command_from_u(B, out)


@kernel
def dosmc_finish(P, dt, zeta, B, out, saturated):
    """After ``tau`` (row ``OUT_TAU``) is known: :func:`round_trip` and, when the law is on
    and something saturated or ``zeta != 0``, :func:`zeta_update` into row ``OUT_STATE``;
    status or flags ``SATURATED | STATE_UPDATED``."""
    flags = round_trip(B, out, saturated)
    if flags < 0:
        return flags
    if scalars(P)[DC_USE_LAW] == 0.0:
        return flags
    active = flags == SATURATED
    if not active:
        for i in range(zeta.shape[0]):
            if zeta[i] != 0.0:
                active = True
                break
    if not active:
        return flags
    zeta_update(P, dt, zeta, out[OUT_DELTA_U], out[OUT_S], out[OUT_STATE])
    if not all_finite(out[OUT_STATE]):
        return ZETA_NONFINITE
    return flags | STATE_UPDATED


@kernel
def dosmc_step_box(P, dt, q, qd, q_d, qd_d, qdd_d, F, d_hat, zeta, B, out, saturated):
    """The whole DOSMC tick for a box actuator (``tau = clip(tau_c, P[-3], P[-2])``)."""
    status = dosmc_command(P, q, qd, q_d, qd_d, qdd_d, F, d_hat, zeta, B, out)
    if status < 0:
        return status
    if not clip_to_box(P, out):
        return TAU_Q_NONFINITE
    return dosmc_finish(P, dt, zeta, B, out, saturated)


# --------------------------------------------------------------------------- GC-PID
@kernel
def gc_pid_command(P, q, qd, q_d, qd_d, G, Kq, xi, B, out):
    """Rows ``e``, ``tau_c = G [+ K q] - Kp e - Kd ed - Ki xi`` and ``u_c = B^-1 tau_c``."""
    if xi.shape[0] != q.shape[0]:
        return STATE_SHAPE
    if not all_finite(B):
        return B_NONFINITE
    elastic = scalars(P)[GC_ELASTIC] != 0.0
    for i in range(q.shape[0]):
        e = q[i] - q_d[i]
        ed = qd[i] - qd_d[i]
        tau_c = G[i] - P[G_KP, i] * e - P[G_KD, i] * ed - P[G_KI, i] * xi[i]
        if elastic:
            tau_c = tau_c + Kq[i]
        out[OUT_E, i] = e
        out[OUT_TAU_C, i] = tau_c
    return command_from_tau(B, out)


@kernel
def pid_finish(anti_windup, dt, xi, B, out, saturated):
    """:func:`round_trip` and :func:`integral_update` (GC-PID and ISMC)."""
    flags = round_trip(B, out, saturated)
    if flags < 0:
        return flags
    integral_update(xi, dt, anti_windup, out, saturated, flags == SATURATED)
    return flags


@kernel
def gc_pid_step_box(P, dt, q, qd, q_d, qd_d, G, Kq, xi, B, out, saturated):
    """The whole GC-PID tick for a box actuator."""
    status = gc_pid_command(P, q, qd, q_d, qd_d, G, Kq, xi, B, out)
    if status < 0:
        return status
    if not clip_to_box(P, out):
        return TAU_Q_NONFINITE
    return pid_finish(scalars(P)[GC_ANTI_WINDUP] != 0.0, dt, xi, B, out, saturated)


# --------------------------------------------------------------------------- ISMC
@kernel
def ismc_command(P, q, qd, q_d, qd_d, qdd_d, F, xi, B, out):
    """Rows ``e``, ``s = ed + k1 e + k2 xi``,
    ``u_c = -F + qdd_d - k1 ed - k2 e - k_s s - eta sgn_phi(s)`` and ``tau_c = B u_c``."""
    if xi.shape[0] != q.shape[0]:
        return STATE_SHAPE
    if not all_finite(B):
        return B_NONFINITE
    phi = scalars(P)[IC_PHI]
    for i in range(q.shape[0]):
        e = q[i] - q_d[i]
        ed = qd[i] - qd_d[i]
        k1 = P[I_K1, i]
        k2 = P[I_K2, i]
        s = ed + k1 * e + k2 * xi[i]
        out[OUT_E, i] = e
        out[OUT_S, i] = s
        out[OUT_U_C, i] = (qdd_d[i] - F[i] - k1 * ed - k2 * e - P[I_KS, i] * s
                           - P[I_ETA, i] * layer_sign(s, phi))
    return command_from_u(B, out)


@kernel
def ismc_step_box(P, dt, q, qd, q_d, qd_d, qdd_d, F, xi, B, out, saturated):
    """The whole ISMC tick for a box actuator."""
    status = ismc_command(P, q, qd, q_d, qd_d, qdd_d, F, xi, B, out)
    if status < 0:
        return status
    if not clip_to_box(P, out):
        return TAU_Q_NONFINITE
    return pid_finish(scalars(P)[IC_ANTI_WINDUP] != 0.0, dt, xi, B, out, saturated)
