"""GC-PID ("PID+", paper ref. [6]): PID on the configuration error plus gravity compensation.

The gains act on generalized forces directly (N m, or N, per unit of ``q``)::

    tau_c = G(q) [+ K q] - Kp e - Kd ed - Ki xi,      e = q - q_d,  ed = qd - qd_d,  xi = int e dt

* Gravity compensation uses the nominal ``terms.G``. Compensating the elastic force ``terms.Kq``
  as well is optional (``elastic_compensation``, default off): the paper names the baseline
  gravity-compensated, and the integral removes the static error due to ``K`` (slowly, which
  matches the long settling reported for it). The derivative acts on the measured velocity
  error, never on a differentiated ``e``.
* Integral: ``xi_{k+1} = xi_k + dt e_k`` (forward Euler; ``tau_c`` at tick ``k`` uses ``xi_k``).
* Anti-windup (``anti_windup``, default on) by conditional integration: a coordinate whose
  generalized force was changed by the saturation integrates only when doing so unwinds the
  excess, i.e. when ``(tau_c - tau)_i e_i > 0`` (the integral term ``-Ki xi`` then moves
  ``tau_c`` back toward the feasible set). ``anti_windup: false`` integrates always, the plain
  baseline that does not take saturation into account.

The law does not use the observer; ``d_hat`` is accepted only for a uniform interface and
ignored. ``u = B^-1 tau`` and ``u_c = B^-1 tau_c`` are reported like for the other laws.

Computation: :mod:`.kernels` (``gc_pid_command``, ``pid_finish``; one call,
``gc_pid_step_box``, for a box actuator map's ``saturate``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..errors import ConfigError, DimensionError
from ..params import ParamSpec, parse_params
from . import kernels as K
from .common import (ControlOutput, Reference, Saturator, apply_saturate, as_vector, check_dt,
                     check_state_dim, check_terms, control_output, pack_parameters,
                     raise_status, record, saturation_box)

PREFIX = "gc_pid."

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("kp", "vector", 20.0, "Proportional gain Kp, generalized force per unit q (per "
              "coordinate); paper sim 20, exp diag(0.88, 0.55)", low=0.0, high=1e5),
    ParamSpec("kd", "vector", 7.5, "Derivative gain Kd, generalized force per unit qd (per "
              "coordinate); paper sim 7.5, exp diag(0.15, 0.12)", low=0.0, high=1e5),
    ParamSpec("ki", "vector", 1.2, "Integral gain Ki, generalized force per unit q s (per "
              "coordinate); paper sim 1.2, exp diag(0.9, 0.7)", low=0.0, high=1e5),
    ParamSpec("anti_windup", "bool", True, "Conditional integration while saturated"),
    ParamSpec("elastic_compensation", "bool", False, "Also compensate the nominal elastic "
              "force K q"),
)

PAPER_SIMULATION = {"kp": 20.0, "kd": 7.5, "ki": 1.2}
PAPER_EXPERIMENT = {"kp": [0.88, 0.55], "kd": [0.15, 0.12], "ki": [0.9, 0.7]}


@dataclass(frozen=True)
class GcPidGains:
    """Validated GC-PID gains; vectors have shape (n,)."""

    kp: np.ndarray
    kd: np.ndarray
    ki: np.ndarray
    anti_windup: bool
    elastic_compensation: bool

    @property
    def n(self) -> int:
        return self.kp.shape[0]

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any] | None, n: int, *,
                     prefix: str = PREFIX) -> "GcPidGains":
        if int(n) < 1:
            raise ConfigError(f"{prefix}n: expected at least one coordinate, got {n}")
        return cls(**parse_params(PARAMS, mapping, size=int(n), prefix=prefix))


@dataclass(frozen=True)
class GcPidState:
    """``integral`` (n,): the integral of ``e`` (units of q s)."""

    integral: np.ndarray


class GcPid:
    """Gravity-compensated PID. ``step(...) -> (ControlOutput, GcPidState)``; extras ``e``,
    ``integral`` (value used this tick)."""

    def __init__(self, gains: GcPidGains, saturate: Saturator):
        if not callable(saturate):
            raise ConfigError(f"{PREFIX}saturate: expected a callable, got {saturate!r}")
        self.gains = gains
        self.saturate = saturate
        self.n = gains.n
        g = gains
        box = saturation_box(saturate)
        self._clips = box is not None      # the kernel clips itself: one call per tick
        self._P = pack_parameters(self.n, (g.kp, g.kd, g.ki),            # kernels.G_*, GC_*
                                  (float(g.elastic_compensation), float(g.anti_windup)), box)
        # missing reference derivatives and K q when not compensated: writable like the
        # arrays callers pass, so the kernel sees the same argument types either way (numba
        # specializes on them)
        self._zeros = np.zeros(self.n)

    def with_gains(self, gains: GcPidGains) -> "GcPid":
        if gains.n != self.n:
            raise ConfigError(f"{PREFIX}gains: expected n={self.n}, got n={gains.n}")
        return GcPid(gains, self.saturate)

    def initial_state(self, n: int) -> GcPidState:
        check_state_dim("gc_pid.initial_state", n, self.n)
        return GcPidState(np.zeros(self.n))

    def step(self, state: GcPidState, *, dt: float, q, qd, reference: Reference, terms,
             d_hat=None) -> tuple[ControlOutput, GcPidState]:
        n = self.n
        g = self.gains
        dt = check_dt(dt)
        q = as_vector("q", q, n)
        qd = as_vector("qd", qd, n)
        q_d, qd_d, _ = reference.resolve(n, finite=False, zeros=self._zeros)
        _, B = check_terms(terms, n, finite_B=False)
        G = terms.G
        if G.shape != (n,):
            raise DimensionError(f"terms.G: expected shape ({n},), got {G.shape}")
        Kq = terms.Kq if g.elastic_compensation else self._zeros
        if Kq.shape != (n,):
            raise DimensionError(f"terms.Kq: expected shape ({n},), got {Kq.shape}")
        xi = state.integral
        out = np.empty((K.OUT_ROWS, n))
        saturated = np.empty(n, dtype=bool)
        if self._clips:
            code = K.gc_pid_step_box(self._P, dt, q, qd, q_d, qd_d, G, Kq, xi, B, out,
                                     saturated)
        else:
            code = K.gc_pid_command(self._P, q, qd, q_d, qd_d, G, Kq, xi, B, out)
            if code >= 0:
                out[K.OUT_TAU] = apply_saturate(self.saturate, out[K.OUT_TAU_C])
                code = K.pid_finish(g.anti_windup, dt, xi, B, out, saturated)
        if code < 0:
            raise_status(code, out, lambda: (
                ("q", q), ("qd", qd), *Reference.named(q_d, qd_d, None), ("terms.G", G),
                ("terms.Kq", terms.Kq if g.elastic_compensation else None)),
                command="tau_c", law="gc_pid")
        u_c = out[K.OUT_U_C]
        new_state = record(GcPidState, integral=out[K.OUT_STATE])
        return control_output(out[K.OUT_TAU], out[K.OUT_U] if code & K.SATURATED else u_c, u_c,
                              out[K.OUT_DELTA_U], saturated,
                              {"e": out[K.OUT_E], "integral": xi}), new_state
