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
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import math

import numpy as np

from .control.common import (PHI_MIN, all_finite, any_true, as_vector, blame_nonfinite, check_dt,
                             check_state_dim, check_vector, frozen)
from .errors import ConfigError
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
    (trapezoidal average of ``F`` over the interval; ``None`` before the first step)."""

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


def _quartic_root(a1, a2, a3, a4, R):
    """The root ``r >= 0`` of ``a4 r^4 + a3 r^3 + a2 r^2 + a1 r = R`` (``R >= 0``, ``a2 > 0``,
    ``a1 >= 0``, ``a3, a4 >= 0``), per coordinate, by Newton's method.

    Start: the smallest of three upper bounds, the root of the quadratic part
    ``a2 r^2 + a1 r = R`` and ``(R / a3)^(1/3)``, ``(R / a4)^(1/4)`` (the last two only where
    ``R > 1``, where the cubic/quartic terms may dominate). The polynomial is increasing
    and convex on ``r >= 0``, so from an upper bound the iterates decrease monotonically to the
    root (no overshoot, no divergence). A coordinate stops once the residual of its previous
    iterate is at ``NEWTON_RTOL`` of its own ``R``.

    The iteration runs on Python floats, one coordinate at a time: an arm has at most a few
    dozen coordinates, and a scalar Newton step costs less than one of the ~20 numpy calls
    of a vectorised step on such short arrays (29 -> 6 us for six coordinates, measured).
    The observer caches the rows (:func:`_root_rows`) per step size and calls
    :func:`_quartic_root_rows` directly."""
    return _quartic_root_rows(_root_rows(a1, a2, a3, a4), np.asarray(R, float).tolist())


def _root_rows(a1, a2, a3, a4) -> list[tuple[float, ...]]:
    """Per coordinate, the floats :func:`_quartic_root_rows` reads: the coefficients, the
    floored ``a3, a4`` of the starting bounds, and ``4 a2, 2 a2, 3 a3, 4 a4``."""
    n = max(np.size(c) for c in (a1, a2, a3, a4))
    a1, a2, a3, a4 = (np.broadcast_to(np.asarray(c, float), (n,)) for c in (a1, a2, a3, a4))
    cols = (a1, a2, a3, a4, np.maximum(a3, _COEFF_FLOOR), np.maximum(a4, _COEFF_FLOOR),
            4.0 * a2, 2.0 * a2, 3.0 * a3, 4.0 * a4)
    return list(zip(*(c.tolist() for c in cols)))


def _quartic_root_rows(rows, R) -> np.ndarray:
    """:func:`_quartic_root` on ``rows`` from :func:`_root_rows` and ``R`` a list of floats."""
    out = []
    for Ri, (c1, c2, c3, c4, f3, f4, c2x4, b2, b3, b4) in zip(R, rows):
        if not Ri > 0.0:            # R = 0 (dead band) gives r = 0; NaN propagates
            out.append(0.0 if Ri == 0.0 else Ri)
            continue
        r = 2.0 * Ri / (c1 + math.sqrt(c1 * c1 + c2x4 * Ri))
        if Ri > 1.0:
            r = min(r, (Ri / f3) ** (1.0 / 3.0), math.sqrt(math.sqrt(Ri / f4)))
        tol = NEWTON_RTOL * Ri
        for k in range(NEWTON_MAX_ITERATIONS):
            p = r * (c1 + r * (c2 + r * (c3 + r * c4))) - Ri
            r -= p / (c1 + r * (b2 + r * (b3 + r * b4)))
            if k and abs(p) <= tol:
                break
        out.append(0.0 if r < 0.0 else r)        # NaN propagates
    return np.array(out)


class SlidingModeObserver:
    """Observer (4) with an implicit Euler discretisation (see the module docstring).

    ``step(state, *, dt, qd, F, u) -> (ObserverOutput, new_state)``.
    """

    def __init__(self, gains: ObserverGains):
        self.gains = gains
        self.n = gains.n
        self._cache_h = None
        self._cache = None

    def with_gains(self, gains: ObserverGains) -> "SlidingModeObserver":
        """A new observer with other gains; existing states stay valid (same n)."""
        if gains.n != self.n:
            raise ConfigError(f"{PREFIX}gains: expected n={self.n}, got n={gains.n}")
        return SlidingModeObserver(gains)

    def initial_state(self, n: int, qd=None, d_hat=None) -> ObserverState:
        """Zero disturbance estimate and ``x2_hat = qd`` (zeros when not given)."""
        check_state_dim("observer.initial_state", n, self.n)
        x2 = np.zeros(self.n) if qd is None else check_vector("qd", qd, self.n).copy()
        d = np.zeros(self.n) if d_hat is None else check_vector("d_hat", d_hat, self.n).copy()
        return ObserverState(frozen(x2), frozen(d), frozen(x2.copy()))

    def _coefficients(self, h: float):
        """Polynomial coefficients of the implicit equation for a step ``h`` (cached)."""
        if self._cache_h == h:
            return self._cache
        g = self.gains
        k1, k2, mu, phi = g.k1, g.k2, g.mu, g.phi
        hk1 = h * k1
        h2k2 = h * h * k2
        a1 = hk1
        a2 = 1.0 + 2.0 * h2k2 * mu
        a3 = hk1 * mu
        a4 = 1.5 * h2k2 * mu * mu
        jump = 0.5 * h2k2                       # contribution of 1/2 sgn outside the layer
        if phi > PHI_MIN:
            # value of the left side at e = phi: inner/outer branch threshold
            rp = np.sqrt(phi)
            threshold = phi + hk1 * rp * (1.0 + mu * phi) + h2k2 * (
                0.5 + 2.0 * mu * phi + 1.5 * mu * mu * phi * phi)
            # inside the layer the two low-order terms are linear in e = r^2
            a2_inner = a2 + hk1 / rp + h2k2 / (2.0 * phi)
        else:
            threshold = jump
            a2_inner = None
        outer_rows = _root_rows(a1, a2, a3, a4)
        # inside the layer: no sig^(1/2) term (a1 = 0), the secants join a2
        inner_rows = None if a2_inner is None else _root_rows(0.0, a2_inner, a3, a4)
        self._cache = (hk1, jump, threshold, outer_rows, inner_rows)
        self._cache_h = h
        return self._cache

    def _implicit_step(self, h, x2_target, x2_hat, d_hat, accel):
        hk1, jump, threshold, outer_rows, inner_rows = self._coefficients(h)
        mu = self.gains.mu
        c = x2_target - x2_hat - h * (accel + d_hat)
        ac = np.abs(c)
        outer = ac > threshold
        sc = np.sign(c)
        if inner_rows is None:
            if not any_true(outer):
                # every coordinate in the dead band: e+ = 0, d_hat absorbs the whole residual
                return x2_target, d_hat + c / h
            R = np.where(outer, ac - jump, 0.0)
            r = _quartic_root_rows(outer_rows, R.tolist())
            phi1_y = sc * (r * (1.0 + mu * (r * r)))               # Phi1(e+)
        else:
            R = np.where(outer, ac - jump, ac)
            rows = [o if is_outer else i
                    for o, i, is_outer in zip(outer_rows, inner_rows, outer.tolist())]
            r = _quartic_root_rows(rows, R.tolist())
            r_lin = np.where(outer, 1.0, r / np.sqrt(self.gains.phi))
            phi1_y = sc * (r * (r_lin + mu * (r * r)))
        y = sc * (r * r)                                           # e+ = x2 - x2_hat+
        d_new = d_hat + (c - y - hk1 * phi1_y) / h
        return x2_target - y, d_new

    def step(self, state: ObserverState, *, dt: float, qd, F, u
             ) -> tuple[ObserverOutput, ObserverState]:
        """Advance over the sample interval that just ended (see module docstring)."""
        n = self.n
        dt = check_dt(dt)
        qd = as_vector("qd", qd, n)       # finiteness: checked on the result (as_vector)
        F = as_vector("F", F, n)
        u = as_vector("u", u, n)
        F_prev = F if state.F_prev is None else state.F_prev
        x2_hat, d_hat = state.x2_hat, state.d_hat
        steps = self.gains.substeps
        if steps == 1:
            accel = 0.5 * (F_prev + F) + u
            x2_hat, d_hat = self._implicit_step(dt, qd, x2_hat, d_hat, accel)
        else:
            h = dt / steps
            start = state.qd_prev
            delta = qd - start
            dF = F - F_prev
            for j in range(1, steps + 1):
                lam = j / steps
                # velocity consistent with F linear over the interval: the measured increment
                # plus the curvature that the varying drift adds between the samples
                target = qd if j == steps else (
                    start + lam * delta + (0.5 * dt * (lam * lam - lam)) * dF)
                accel = F_prev + ((j - 0.5) / steps) * dF + u
                x2_hat, d_hat = self._implicit_step(h, target, x2_hat, d_hat, accel)
        if not (all_finite(x2_hat) and all_finite(d_hat)):
            blame_nonfinite((("qd", qd), ("F", F), ("u", u)),
                            "observer: non-finite estimate (inputs out of numeric range)")
        new_state = ObserverState(frozen(x2_hat), frozen(d_hat), frozen(qd.copy()),
                                  frozen(F.copy()))
        return ObserverOutput(d_hat=d_hat, qd_hat=x2_hat), new_state
