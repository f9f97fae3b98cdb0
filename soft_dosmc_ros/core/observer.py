"""The sliding-mode disturbance observer, equation (4) of the paper.

Continuous time, per coordinate, with ``e = x2 - x2_hat`` (``x2 = qd``)::

    x2_hat' = k1 Phi1(e) + F + u + d_hat          Phi1 = sig(e)^(1/2) + mu sig(e)^(3/2)
    d_hat'  = k2 Phi2(e)                          Phi2 = 1/2 sgn(e) + 2 mu e + 3/2 mu^2 sig(e)^2

(a generalized super-twisting observer: ``Phi2 = Phi1' Phi1``). ``u`` is the *applied*
(saturated) virtual input and ``F`` the nominal drift ``terms.F``.

Discretisation (why not explicit Euler)
--------------------------------------
Explicit Euler at the 100 Hz loop rate misbehaves in two ways. Near ``e = 0`` the slope of
``sig^(1/2)`` is infinite, so ``e`` and above all ``d_hat`` (through ``1/2 sgn``) chatter with
an amplitude of order ``k2 dt / 2`` every tick. For large errors the slope
``k1 mu 3/2 |e|^(1/2)`` and the ``3/2 mu^2 e^2`` term grow without bound, so the explicit map
loses stability once ``|e|`` is a few hundred with the paper's gains (and earlier with larger
gains), which a reference step or a glitch can produce.

This module therefore uses the **implicit (backward) Euler** step of the whole observer, the
scheme of Acary and Brogliato for set-valued sliding modes. For one (sub)step of length ``h``,
with ``x2`` the measurement at the end of the step and ``a`` the known acceleration ``F + u``
over the step (see "Sampling and timing" for how ``F`` is averaged)::

    x2_hat+ = x2_hat + h (k1 Phi1(e+) + a + d_hat+),   d_hat+ = d_hat + h k2 Phi2(e+)

Eliminating ``x2_hat+`` and ``d_hat+`` gives one scalar equation per coordinate,

    e+ + h k1 Phi1(e+) + h^2 k2 Phi2(e+) = c,      c = x2 - x2_hat - h (a + d_hat),

whose left side is odd and strictly increasing (``sgn`` taken set-valued at 0). Hence:

* ``|c| <= h^2 k2 / 2`` gives ``e+ = 0`` exactly, and ``d_hat+ = d_hat + c / h``: no chattering,
  and a disturbance change within ``k2 h / 2`` is picked up in a single tick (dead-beat);
* otherwise, with ``r = sqrt(|e+|)``, a quartic with non-negative coefficients
  ``a4 r^4 + a3 r^3 + a2 r^2 + a1 r = R`` is solved by Newton's method started from an upper
  bound (the polynomial is increasing and convex on ``r >= 0``, so the iterates decrease
  monotonically to the root; at most ``NEWTON_MAX_ITERATIONS``, 2-5 in practice, reach
  round-off over the whole range of gains, steps and errors that the tests sweep).

The step is unconditionally stable: an error of order 10 or 1000 cannot make it overshoot or
diverge, it only takes longer to converge. ``d_hat+`` then follows from the equation itself,
``d_hat+ = d_hat + (c - e+ - h k1 Phi1(e+)) / h``.

Boundary layer ``phi > 0`` (optional, default 0 = the exact law). Inside ``|e| < phi`` the two
non-smooth terms are replaced by their secants, ``sig(e)^(1/2) -> e / sqrt(phi)`` in ``Phi1``
and ``1/2 sgn(e) -> e / (2 phi)`` in ``Phi2`` (both continuous at ``|e| = phi``), so near the
origin the observer is linear with characteristic polynomial
``s^2 + (k1/sqrt(phi)) s + k2/(2 phi)``: exponential instead of finite-time convergence.
Replacing only the ``sgn`` of ``Phi2`` (keeping ``sig^(1/2)``) was rejected: ``e`` is then squeezed
to ``~(d_tilde/k1)^2`` and ``d_hat`` converges only quadratically slowly. With the implicit
step no layer is needed against chattering; it is offered for noisy velocity measurements.
The implicit equation stays monotone and polynomial in ``r`` on both sides of the layer.

Sampling and timing. :meth:`SlidingModeObserver.step` advances the observer over the sample
interval that has *just ended*: ``qd`` is the new measurement, ``u`` the virtual input that was
applied during that interval (the previous tick's ``ControlOutput.u``; zeros on the first
tick), ``F`` the nominal drift of this tick (``terms.F``). The known drift enters as the
trapezoidal mean ``(F_prev + F) / 2`` of the interval (the previous ``F`` is kept in the state),
which makes its quadrature error ``O(dt^2)``; ``u`` is held over the interval (exact). Call
``step`` before the controller and feed its ``d_hat`` to the controller of the same tick.
With ``substeps = N > 1`` the interval is split into ``N`` implicit steps; ``F`` is taken
linear over the interval and the velocity targets between the samples are interpolated
consistently with it (the measured increment spread linearly plus the curvature
``(dt/2)(lam^2 - lam)(F - F_prev)`` the varying drift adds). ``N = 1`` is the default and usually
enough since the implicit step is already stable and chattering-free.

In discrete time ``d_hat`` estimates the mean of ``d`` over the last interval, so it lags a
varying ``d`` by about ``dt / 2``. Exact tracking of a varying ``d`` needs, as for any
super-twisting scheme, ``|d'|`` below about ``k2 / 2`` (2.8 with the paper's ``k2 = 5.6``);
faster disturbances are followed with a lag error.

Computation: one numba kernel per :meth:`SlidingModeObserver.step` (:func:`observer_step`:
every coordinate, every substep, the Newton root :func:`quartic_root`, and the finiteness of
the result); the class checks shapes and packs the records.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import math

import numpy as np

from .arrays import as_vector, is_f64_vector
from .control.common import (PHI_MIN, blame_nonfinite, check_dt, check_state_dim, check_vector,
                             frozen, record)
from .control.kernels import sign
from .errors import ConfigError, DimensionError
from .jit import kernel
from .params import ParamSpec, parse_params

#: Newton iterations of the implicit step: at most ``NEWTON_MAX_ITERATIONS``, stopping once the
#: residual of the previous iterate is below ``NEWTON_RTOL`` relative to ``R`` (5 iterations
#: reach round-off over the swept range; errors below ~1 need 2-3).
NEWTON_MAX_ITERATIONS = 8
NEWTON_RTOL = 1e-12

PREFIX = "observer."

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("k1", "vector", 9.4, "Observer gain k1 on Phi1 (per coordinate, 1/s^0.5 units "
              "of sqrt(velocity)); paper: 9.4", low=0.0, high=1e4, positive=True),
    ParamSpec("k2", "vector", 5.6, "Observer gain k2 on Phi2 (per coordinate); paper: 5.6",
              low=0.0, high=1e4, positive=True),
    ParamSpec("mu", "vector", 1.0, "Observer weight mu of the higher-order terms (per "
              "coordinate, 0 = plain super-twisting); paper: 1.0", low=0.0, high=1e3),
    ParamSpec("phi", "float", 0.0, "Boundary-layer width on the velocity error, units of qd "
              "(0 = exact sliding-mode observer)", low=0.0, high=1e3),
    ParamSpec("substeps", "int", 1, "Implicit Euler substeps per sample interval",
              low=1, high=1000),
)


@dataclass(frozen=True)
class ObserverGains:
    """Validated observer gains; vectors have shape (n,)."""

    k1: np.ndarray
    k2: np.ndarray
    mu: np.ndarray
    phi: float
    substeps: int

    @property
    def n(self) -> int:
        return self.k1.shape[0]

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any] | None, n: int, *,
                     prefix: str = PREFIX) -> "ObserverGains":
        """Parse ``{"k1": ..., ...}`` (missing keys take defaults, unknown keys are errors)."""
        if int(n) < 1:
            raise ConfigError(f"{prefix}n: expected at least one coordinate, got {n}")
        values = parse_params(PARAMS, mapping, size=int(n), prefix=prefix)
        return cls(**values)


@dataclass(frozen=True)
class ObserverState:
    """``x2_hat`` (velocity estimate), ``d_hat`` (disturbance estimate), the previous velocity
    measurement ``qd_prev`` (substep interpolation) and the previous drift ``F_prev``
    (trapezoidal average of ``F`` over the interval; ``None`` before the first step).

    The states that :class:`SlidingModeObserver` makes hold their arrays as the read-only
    rows of one (4, n) array, kept beside the fields (``_packed``, not a field) and passed to
    the kernel as it is; a state built otherwise (or by ``dataclasses.replace``) has none and
    is packed on use."""

    x2_hat: np.ndarray
    d_hat: np.ndarray
    qd_prev: np.ndarray
    F_prev: np.ndarray | None = None


@dataclass(frozen=True)
class ObserverOutput:
    """``d_hat`` (n,) lumped disturbance estimate (acceleration units), ``qd_hat`` (n,) velocity
    estimate."""

    d_hat: np.ndarray
    qd_hat: np.ndarray


def phi1(e: np.ndarray, mu: np.ndarray, phi: float = 0.0) -> np.ndarray:
    """``sig(e)^(1/2) + mu sig(e)^(3/2)``; with a layer ``phi > 0`` the ``sig(e)^(1/2)`` part is
    ``e / sqrt(phi)`` for ``|e| < phi`` (continuous at ``|e| = phi``)."""
    e = np.asarray(e, dtype=float)
    root = np.sqrt(np.abs(e))
    value = np.sign(e) * root * (1.0 + mu * root * root)
    if phi > PHI_MIN:
        inside = np.abs(e) < phi
        value = np.where(inside, e / np.sqrt(phi) + mu * e * root, value)
    return value


def phi2(e: np.ndarray, mu: np.ndarray, phi: float = 0.0) -> np.ndarray:
    """``1/2 sgn(e) + 2 mu e + 3/2 mu^2 sig(e)^2``; with a layer ``phi > 0`` the ``1/2 sgn(e)`` part
    is ``e / (2 phi)`` for ``|e| < phi``."""
    e = np.asarray(e, dtype=float)
    s = np.sign(e) if phi <= PHI_MIN else np.clip(e / phi, -1.0, 1.0)
    return 0.5 * s + 2.0 * mu * e + 1.5 * mu * mu * np.abs(e) * e


#: Floor for the a3/a4 coefficients in the starting bound when mu = 0 (the bound then is huge
#: and never the minimum); the Newton iteration itself uses the true (zero) coefficients.
_COEFF_FLOOR = 1e-200


@kernel(inline=True)
def quartic_root(a1, a2, a3, a4, R):
    """The root ``r >= 0`` of ``a4 r^4 + a3 r^3 + a2 r^2 + a1 r = R`` (``R >= 0``, ``a2 > 0``,
    ``a1 >= 0``, ``a3, a4 >= 0``) by Newton's method; ``R = 0`` (the dead band) gives exactly
    0 and a NaN ``R`` is returned as it is (the observer's output check must see it).

    Start: the smallest of three upper bounds, the root of the quadratic part
    ``a2 r^2 + a1 r = R`` and ``(R / a3)^(1/3)``, ``(R / a4)^(1/4)`` (the last two only where
    ``R > 1``, where the cubic/quartic terms may dominate). The polynomial is increasing
    and convex on ``r >= 0``, so from an upper bound the iterates decrease monotonically to the
    root (no overshoot, no divergence). The iteration stops once the residual of the previous
    iterate is at ``NEWTON_RTOL`` of ``R``."""
    if not R > 0.0:
        return 0.0 if R == 0.0 else R
    r = 2.0 * R / (a1 + math.sqrt(a1 * a1 + (4.0 * a2) * R))
    if R > 1.0:
        f3 = a3 if a3 > _COEFF_FLOOR else _COEFF_FLOOR
        f4 = a4 if a4 > _COEFF_FLOOR else _COEFF_FLOOR
        cube = (R / f3) ** (1.0 / 3.0)
        if cube < r:
            r = cube
        fourth = math.sqrt(math.sqrt(R / f4))
        if fourth < r:
            r = fourth
    tol = NEWTON_RTOL * R
    b2 = 2.0 * a2
    b3 = 3.0 * a3
    b4 = 4.0 * a4
    for k in range(NEWTON_MAX_ITERATIONS):
        p = r * (a1 + r * (a2 + r * (a3 + r * a4))) - R
        r -= p / (a1 + r * (b2 + r * (b3 + r * b4)))
        if k and abs(p) <= tol:
            break
    return 0.0 if r < 0.0 else r


@kernel
def quartic_roots_into(a1, a2, a3, a4, R, out):
    """:func:`quartic_root` element-wise (all arguments of one shape (n,))."""
    for i in range(R.shape[0]):
        out[i] = quartic_root(a1[i], a2[i], a3[i], a4[i], R[i])


def _quartic_root(a1, a2, a3, a4, R) -> np.ndarray:
    """:func:`quartic_root` per coordinate; coefficients broadcast to the shape of ``R``."""
    R = np.ascontiguousarray(R, dtype=float)
    n = R.shape[0]
    cols = [np.ascontiguousarray(np.broadcast_to(np.asarray(c, dtype=float), (n,)))
            for c in (a1, a2, a3, a4)]
    out = np.empty(n)
    quartic_roots_into(*cols, R, out)
    return out


@kernel
def observer_step(gains, phi, substeps, dt, qd, F, u, prev, first, out):
    """One :meth:`SlidingModeObserver.step` over ``dt`` (module docstring) from the state
    ``prev`` (4, n) (rows ``x2_hat``, ``d_hat``, ``qd_prev``, ``F_prev``; with ``first`` the
    drift ``F_prev`` is taken as ``F``) into ``out`` (4, n), the next state in the same
    layout: ``x2_hat+``, ``d_hat+`` and copies of ``qd`` and ``F``. ``gains`` (3, n): rows
    ``k1``, ``k2``, ``mu``.

    Per coordinate and (sub)step of length ``h``: ``c = x2 - x2_hat - h (a + d_hat)``; in the
    dead band ``|c| <= threshold`` the root is ``e+ = 0`` (``d_hat`` absorbs ``c / h``),
    outside it ``r = sqrt(|e+|)`` solves the quartic with ``R = |c| - h^2 k2 / 2``; with a
    boundary layer ``phi > 0`` the band is the layer ``|e+| < phi``, where the secants make
    the low-order terms linear (``a1 = 0``, ``a2`` larger) and ``R = |c|``.

    Returns 0; 1 when an estimate is not finite (an input is not, or out of numeric range);
    2 when the state is not of shape (4, n)."""
    n = qd.shape[0]
    if prev.shape[0] != 4 or prev.shape[1] != n:
        return 2
    x2_hat = prev[0]
    d_hat = prev[1]
    qd_prev = prev[2]
    F_prev = F if first else prev[3]
    layer = phi > PHI_MIN
    rp = math.sqrt(phi) if layer else 1.0
    h = dt / substeps
    status = 0
    for i in range(n):
        k1 = gains[0, i]
        k2 = gains[1, i]
        mu = gains[2, i]
        hk1 = h * k1
        h2k2 = h * h * k2
        a2 = 1.0 + 2.0 * h2k2 * mu
        a3 = hk1 * mu
        a4 = 1.5 * h2k2 * mu * mu
        jump = 0.5 * h2k2                       # contribution of 1/2 sgn outside the layer
        if layer:
            # value of the left side at e = phi: inner/outer branch threshold
            threshold = phi + hk1 * rp * (1.0 + mu * phi) + h2k2 * (
                0.5 + 2.0 * mu * phi + 1.5 * mu * mu * phi * phi)
            # inside the layer the two low-order terms are linear in e = r^2
            a2_inner = a2 + hk1 / rp + h2k2 / (2.0 * phi)
        else:
            threshold = jump
            a2_inner = a2
        x2 = x2_hat[i]
        d = d_hat[i]
        start = qd_prev[i]
        delta = qd[i] - start
        dF = F[i] - F_prev[i]
        for j in range(1, substeps + 1):
            if substeps == 1:
                target = qd[i]
                accel = 0.5 * (F_prev[i] + F[i]) + u[i]
            else:
                lam = j / substeps
                # velocity consistent with F linear over the interval: the measured increment
                # plus the curvature that the varying drift adds between the samples
                if j == substeps:
                    target = qd[i]
                else:
                    target = start + lam * delta + (0.5 * dt * (lam * lam - lam)) * dF
                accel = F_prev[i] + ((j - 0.5) / substeps) * dF + u[i]
            c = target - x2 - h * (accel + d)
            ac = abs(c)
            sc = sign(c)
            if ac > threshold:
                r = quartic_root(hk1, a2, a3, a4, ac - jump)
                phi1_y = sc * (r * (1.0 + mu * (r * r)))               # Phi1(e+)
            elif layer:
                r = quartic_root(0.0, a2_inner, a3, a4, ac)
                phi1_y = sc * (r * (r / rp + mu * (r * r)))
            else:                                                       # dead band: e+ = 0
                r = 0.0
                phi1_y = 0.0
            y = sc * (r * r)                                            # e+ = x2 - x2_hat+
            d = d + (c - y - hk1 * phi1_y) / h
            x2 = target - y
        out[0, i] = x2
        out[1, i] = d
        out[2, i] = qd[i]
        out[3, i] = F[i]
        if not (math.isfinite(x2) and math.isfinite(d)):
            status = 1
    return status


class SlidingModeObserver:
    """Observer (4) with an implicit Euler discretisation (see the module docstring).

    ``step(state, *, dt, qd, F, u) -> (ObserverOutput, new_state)``.
    """

    def __init__(self, gains: ObserverGains):
        self.gains = gains
        self.n = gains.n
        self._gains = frozen(np.array([gains.k1, gains.k2, gains.mu], dtype=float))
        self._phi = float(gains.phi)
        self._substeps = int(gains.substeps)
        self._shape = (4, self.n)                       # of the kernel's state array

    def with_gains(self, gains: ObserverGains) -> "SlidingModeObserver":
        """A new observer with other gains; existing states stay valid (same n)."""
        if gains.n != self.n:
            raise ConfigError(f"{PREFIX}gains: expected n={self.n}, got n={gains.n}")
        return SlidingModeObserver(gains)

    def initial_state(self, n: int, qd=None, d_hat=None) -> ObserverState:
        """Zero disturbance estimate and ``x2_hat = qd`` (zeros when not given)."""
        check_state_dim("observer.initial_state", n, self.n)
        packed = np.zeros((4, self.n))
        if qd is not None:
            packed[0] = packed[2] = check_vector("qd", qd, self.n)
        if d_hat is not None:
            packed[1] = check_vector("d_hat", d_hat, self.n)
        return _state(frozen(packed), first=True)

    def _pack(self, state: ObserverState) -> np.ndarray:
        """The (4, n) kernel layout of a state that was not made by :meth:`step`."""
        n = self.n
        packed = np.zeros((4, n))
        for row, (name, arr) in enumerate((("x2_hat", state.x2_hat), ("d_hat", state.d_hat),
                                           ("qd_prev", state.qd_prev),
                                           ("F_prev", state.F_prev))):
            if arr is not None:
                packed[row] = as_vector(f"observer state {name}", arr, n)
        return packed

    def step(self, state: ObserverState, *, dt: float, qd, F, u
             ) -> tuple[ObserverOutput, ObserverState]:
        """Advance over the sample interval that just ended (see module docstring)."""
        n = self.n
        # the common case inline (a positive finite float, float64 vectors of length n);
        # anything else goes through the checks that convert it or raise naming it
        if type(dt) is not float or not 0.0 < dt < _INF:
            dt = check_dt(dt)
        if not is_f64_vector(qd, n):
            qd = as_vector("qd", qd, n)       # finiteness: checked on the result (kernel)
        if not is_f64_vector(F, n):
            F = as_vector("F", F, n)
        if not is_f64_vector(u, n):
            u = as_vector("u", u, n)
        prev = state.__dict__.get("_packed")
        if prev is None:
            prev = self._pack(state)
        out = np.empty(self._shape)
        status = observer_step(self._gains, self._phi, self._substeps, dt, qd, F, u, prev,
                               state.F_prev is None, out)
        if status:
            if status == 2:
                raise DimensionError(f"observer state: expected arrays of shape ({n},), got "
                                     f"{prev.shape[1]} coordinates")
            blame_nonfinite((("qd", qd), ("F", F), ("u", u)),
                            "observer: non-finite estimate (inputs out of numeric range)")
        out.setflags(write=False)                      # its rows: read-only views
        x2_hat = out[0]
        d_hat = out[1]
        new_state = _new_object(ObserverState)        # as common.record, item by item
        fields = new_state.__dict__
        fields["x2_hat"] = x2_hat
        fields["d_hat"] = d_hat
        fields["qd_prev"] = out[2]
        fields["F_prev"] = out[3]
        fields["_packed"] = out
        output = _new_object(ObserverOutput)
        fields = output.__dict__
        fields["d_hat"] = d_hat
        fields["qd_hat"] = x2_hat
        return output, new_state


_new_object = object.__new__
_INF = math.inf


def _state(packed: np.ndarray, *, first: bool) -> ObserverState:
    """The :class:`ObserverState` whose arrays are the rows of ``packed`` (4, n) (read-only),
    ``F_prev = None`` when ``first``."""
    return record(ObserverState, x2_hat=packed[0], d_hat=packed[1], qd_prev=packed[2],
                  F_prev=None if first else packed[3], _packed=packed)
