"""ISMC: integral sliding mode control on the nominal model (paper ref. [19], baseline).

The paper gives only three gains (``k1, k2, eta``: 3, 1, 0.01 in simulation; 3, 4.5, 0.01 in
the experiment) and no formula. Chosen here, per coordinate, with ``e = q - q_d``,
``ed = qd - qd_d`` and ``xi = int e dt``:

    s   = ed + k1 e + k2 xi                                   (PID-type integral surface)
    u_c = -F + qdd_d - k1 ed - k2 e  - k_s s - eta sgn_phi(s)
          '------ equivalent control ------'  '-- reaching --'

so that on the nominal model ``s' = -k_s s - eta sgn_phi(s) + d``. ``sgn_phi`` is the
boundary-layer sign ``clip(s / phi, -1, 1)`` (``phi = 0``: exact sign). No observer: ``d_hat``
is accepted for a uniform interface and ignored.

Extra gain ``k_s`` (linear reaching gain, default 1.0 / s), and why. With the paper's three
gains alone (``k_s = 0``) the only reaching action is ``eta = 0.01``, far below any realistic
disturbance ``d``: then ``s' ~ d`` grows without bound (so does ``xi``) and ``e`` settles at
``(d - eta sgn s) / k2`` instead of 0. With ``k_s > 0`` a constant ``d`` gives a constant
``s = d / k_s`` and, through the integral in ``s``, ``e -> 0`` with the characteristic polynomial
``lambda^2 + k1 lambda + k2`` (Hurwitz for ``k1, k2 > 0``). ``k_s = 0`` recovers the bare
three-gain law.

Integral: ``xi_{k+1} = xi_k + dt e_k``. Anti-windup (``anti_windup``, default on): conditional
integration as in GC-PID (integrate a saturated coordinate only when that unwinds its
excess, ``(tau_c - tau)_i e_i > 0``); ``false`` is the baseline without saturation handling.

Computation: :mod:`.kernels` (``ismc_command``, ``pid_finish``; one call, ``ismc_step_box``,
for a box actuator map's ``saturate``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError
from ..params import ParamSpec, parse_params
from . import kernels as K
from .common import (ControlOutput, Reference, Saturator, apply_saturate, as_vector, check_dt,
                     check_state_dim, check_terms, control_output, pack_parameters,
                     raise_status, record, saturation_box)

PREFIX = "ismc."

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("k1", "vector", 3.0, "Proportional coefficient k1 of the integral surface, 1/s "
              "(per coordinate); paper 3", low=0.0, high=1e4, positive=True),
    ParamSpec("k2", "vector", 1.0, "Integral coefficient k2 of the surface, 1/s^2 (per "
              "coordinate); paper sim 1, exp 4.5", low=0.0, high=1e4, positive=True),
    ParamSpec("eta", "vector", 0.01, "Switching gain eta (per coordinate, acceleration "
              "units); paper 0.01", low=0.0, high=1e4),
    ParamSpec("k_s", "vector", 1.0, "Linear reaching gain k_s, 1/s (per coordinate; not in "
              "the paper, 0 = the paper's three-gain law)", low=0.0, high=1e4),
    ParamSpec("phi", "float", 0.01, "Boundary-layer width of the switching term, units of s "
              "(0 = exact sign)", low=0.0, high=1e3),
    ParamSpec("anti_windup", "bool", True, "Conditional integration while saturated"),
)

PAPER_SIMULATION = {"k1": 3.0, "k2": 1.0, "eta": 0.01}
PAPER_EXPERIMENT = {"k1": 3.0, "k2": 4.5, "eta": 0.01}


@dataclass(frozen=True)
class IsmcGains:
    """Validated ISMC gains; vectors have shape (n,)."""

    k1: np.ndarray
    k2: np.ndarray
    eta: np.ndarray
    k_s: np.ndarray
    phi: float
    anti_windup: bool

    @property
    def n(self) -> int:
        return self.k1.shape[0]

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any] | None, n: int, *,
                     prefix: str = PREFIX) -> "IsmcGains":
        if int(n) < 1:
            raise ConfigError(f"{prefix}n: expected at least one coordinate, got {n}")
        return cls(**parse_params(PARAMS, mapping, size=int(n), prefix=prefix))


@dataclass(frozen=True)
class IsmcState:
    """``integral`` (n,): the integral of ``e`` inside the surface."""

    integral: np.ndarray


class Ismc:
    """Integral SMC. ``step(...) -> (ControlOutput, IsmcState)``; extras ``e``, ``s``,
    ``integral`` (value used this tick)."""

    def __init__(self, gains: IsmcGains, saturate: Saturator):
        if not callable(saturate):
            raise ConfigError(f"{PREFIX}saturate: expected a callable, got {saturate!r}")
        self.gains = gains
        self.saturate = saturate
        self.n = gains.n
        g = gains
        box = saturation_box(saturate)
        self._clips = box is not None      # the kernel clips itself: one call per tick
        self._P = pack_parameters(self.n, (g.k1, g.k2, g.eta, g.k_s),   # kernels.I_*, IC_*
                                  (g.phi, float(g.anti_windup)), box)
        # missing reference derivatives: writable like the arrays callers pass,
        # so the kernel sees the same argument types either way (numba specializes on them)
        self._zeros = np.zeros(self.n)

    def with_gains(self, gains: IsmcGains) -> "Ismc":
        if gains.n != self.n:
            raise ConfigError(f"{PREFIX}gains: expected n={self.n}, got n={gains.n}")
        return Ismc(gains, self.saturate)

    def initial_state(self, n: int) -> IsmcState:
        check_state_dim("ismc.initial_state", n, self.n)
        return IsmcState(np.zeros(self.n))

    def step(self, state: IsmcState, *, dt: float, q, qd, reference: Reference, terms,
             d_hat=None) -> tuple[ControlOutput, IsmcState]:
        n = self.n
        dt = check_dt(dt)
        q = as_vector("q", q, n)
        qd = as_vector("qd", qd, n)
        q_d, qd_d, qdd_d = reference.resolve(n, finite=False, zeros=self._zeros)
        F, B = check_terms(terms, n, finite_B=False)
        xi = state.integral
        out = np.empty((K.OUT_ROWS, n))
        saturated = np.empty(n, dtype=bool)
        if self._clips:
            code = K.ismc_step_box(self._P, dt, q, qd, q_d, qd_d, qdd_d, F, xi, B, out,
                                   saturated)
        else:
            code = K.ismc_command(self._P, q, qd, q_d, qd_d, qdd_d, F, xi, B, out)
            if code >= 0:
                out[K.OUT_TAU] = apply_saturate(self.saturate, out[K.OUT_TAU_C])
                code = K.pid_finish(self.gains.anti_windup, dt, xi, B, out, saturated)
        if code < 0:
            raise_status(code, out, lambda: (
                ("q", q), ("qd", qd), *Reference.named(q_d, qd_d, qdd_d), ("terms.F", F)),
                law="ismc")
        u_c = out[K.OUT_U_C]
        new_state = record(IsmcState, integral=out[K.OUT_STATE])
        return control_output(out[K.OUT_TAU], out[K.OUT_U] if code & K.SATURATED else u_c, u_c,
                              out[K.OUT_DELTA_U], saturated,
                              {"e": out[K.OUT_E], "s": out[K.OUT_S], "integral": xi}), new_state
