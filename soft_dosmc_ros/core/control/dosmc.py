"""The saturated disturbance-observer-based sliding mode controller (DOSMC), (12)-(16).

Per coordinate, with ``e = q - q_d`` and ``ed = qd - qd_d``:

* sliding surface (12): ``s = ed + alpha e + beta s_nu(e)`` with
  ``s_nu = sig(e)^nu`` except where ``s_bar != 0`` and ``|e| < delta``, where the C1 blend
  ``iota1 e + iota2 e |e|`` is used (``iota1 = (2-nu) delta^(nu-1)``,
  ``iota2 = (nu-1) delta^(nu-2)``; ``s_bar = ed + alpha e + beta sig(e)^nu``);
  ``sdot_nu`` is the derivative of ``s_nu`` along ``ed``: ``nu |e|^(nu-1) ed`` or
  ``(iota1 + 2 iota2 |e|) ed``. The blend keeps it bounded by ``iota1 |ed|`` near ``e = 0``;
  on the measure-zero set ``s_bar = 0`` the paper's ``sig`` branch is kept, where
  ``|e|^(nu-1) ed = -|e|^(nu-1) (alpha e + beta sig(e)^nu)`` is bounded, and is defined as 0 at
  ``e = 0`` (its limit, since ``nu > 1/2``).
* control (15): ``u_c = -F + qdd_d - (beta sdot_nu + alpha ed + kappa1 s + kappa2 sig(s)^rho)
  - d_hat + k_zeta zeta``. With ``phi > 0`` the sign inside ``sig(s)^rho`` is the boundary-layer
  sign ``clip(s/phi, -1, 1)`` (the experiment's anti-chattering measure). ``d_hat`` comes from
  the observer of the same tick (zeros when not given). The reference derivatives enter as in
  the paper's derivation (``qdd_d`` feed-forward, ``ed`` relative to ``qd_d``).
* saturation law (16) for ``zeta``, with ``Delta_u = sat(u_c) - u_c`` computed in the
  generalized-force space (see ``common.saturate_command``)::

      zeta' = Delta_u - hbar1 zeta - hbar2 sig(zeta)^rho - (s.Delta_u + |Delta_u|^2/2) zeta/|zeta|^2
                                                                          if |zeta| > sigma
      zeta' = 0                                                           if |zeta| <= sigma

What the paper leaves open, and what is done here
-------------------------------------------------
(16) read literally never leaves ``zeta = 0`` (the dead zone holds it), so the law would be
inert; the paper gives no initial value. Chosen rule: ``zeta(0) = 0`` and, inside the dead
zone ``|zeta| <= sigma``, the law integrates ``Delta_u - hbar1 zeta - hbar2 sig(zeta)^rho``, i.e.
(16) without its singular last term (the only part that needs the dead zone, since it divides
by ``|zeta|^2``). Consequences: without saturation ``Delta_u = 0`` and ``zeta`` stays exactly 0
(so the law is then identical to "DOSMC without (16)"); saturation excites ``zeta``; after
saturation ends ``zeta`` decays back to exactly 0 in finite time. When ``s.Delta_u > 0`` (the
usual case: a too-large command against a large ``s``) the singular term pulls ``zeta`` back to
the sphere ``|zeta| = sigma``; it is not allowed to push it inside (the paper's flow stops at
the dead zone).

Integration over one tick (``zeta_substeps`` equal substeps, ``s`` and ``Delta_u`` held): a
splitting in which every piece is solved exactly, so it is stable for any ``dt`` even though
the singular term has a rate ``~ |Delta_u|/sigma^2`` (about 1e6 / s with the paper's
``sigma``): (a) ``zeta' = Delta_u - hbar1 zeta`` (exponential); (b) ``zeta' = -hbar2
sig(zeta)^rho`` per element (``|zeta|^(1-rho)`` decreases linearly to 0); (c) the singular
radial term ``(|zeta|^2)' = -2 (s.Delta_u + |Delta_u|^2/2)``, applied when ``|zeta| > sigma``
after (a)-(b) and, when it pulls inward, clamped at ``|zeta| = sigma``. So under a persistent
saturation with ``s.Delta_u > 0`` the outward push of (a) and the inward pull of (c) balance on
the sphere ``|zeta| = sigma`` (a sliding motion, without tick-to-tick chattering), and ``zeta``
grows beyond it only when ``s.Delta_u + |Delta_u|^2/2 < 0``. The ``zeta`` used in ``u_c`` is the
value at the start of the tick; the update uses this tick's ``s`` and ``Delta_u``.

``use_saturation_law=False`` gives the paper's "DOSMC without (16)": ``zeta`` stays 0 and the
``k_zeta zeta`` term is absent.

Computation: :mod:`.kernels` (``dosmc_command``, ``dosmc_finish``, ``zeta_update``; the whole
tick in one call, ``dosmc_step_box``, when ``saturate`` is the clip of a box
:class:`~soft_dosmc_ros.core.actuation.ActuatorMap`).

Stability conditions from the paper checked on parsing: ``0.5 < nu < 1``, ``0 < rho < 1``,
``hbar1 > 1/2`` (``hbar1_bar = 2 hbar1 - 1 > 0`` in (19)), all other gains positive.

The reaching-gain rule ``kappa1: "auto"`` (issue 14)
----------------------------------------------------
``kappa1_i = KAPPA1_PER_WN * wn_i = 2 wn_i`` per coordinate, ``wn_i = sqrt((B(0)^-1 K)_ii)``
the natural frequency of coordinate ``i``'s own elastic term in the controlled model at
``q = 0`` (:func:`coordinate_frequencies`; every ``wn_i`` is at most the largest modal
frequency ``wn = sqrt(max eig(B^-1 K))``, :func:`bending_frequency`, since ``(B^-1 K)_ii`` is a
diagonal entry of the symmetric ``K^1/2 B^-1 K^1/2``). Why: law (15) cancels the drift ``F``
(the elastic force among it) at the sample and holds its command for the control period
``h``; within the hold the elastic acceleration ``B^-1 K (q - q_k)`` is not cancelled. With
``wn h`` of order one (1.35 on the experiment's model at 100 Hz) it is as large as the law's
whole reaching demand: on average it acts as an extra damping ``(h/2) B^-1 K`` against the
motion, which the file's ``kappa1`` (5.1) is far below, so the arm crawls. On coordinate
``i`` the linear reaching term ``kappa1 s = kappa1 ed + kappa1 alpha e`` is the damping of its
elastic term; ``kappa1_i = 2 wn_i`` damps ``e'' + (kappa1 + alpha) e' + (wn_i^2 + kappa1 alpha) e``
critically even when none of that term is cancelled (``alpha`` only adds damping), and is
``4 / (wn_i h)`` times the hold's extra damping ``wn_i^2 h / 2``. Per coordinate, not the largest
``wn`` on every coordinate: on an arm with slow and fast segments (the two-segment
simulation, ``wn_i`` 2.4-17 rad/s) the fast segment's gain on the slow one asks for torques
beyond its limits. The paper's own simulation gain sits at this scale (5.4 against
``wn_i = 8.2`` rad/s of its one-segment arm's bending); its experiment reused it on an arm
with ``wn_i = 135`` rad/s. The rule needs the loop to resolve the modes: it is refused when
``wn h >= pi`` (a mode aliases), and on a model without stiffness. The gains are resolved
once, from the nominal model and the control period, by :func:`resolve_gain_rules`
(``DosmcGains.from_mapping(..., model=, dt=)``); ``"auto"`` without a model is refused,
naming the parameter.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import scipy.linalg

from ..errors import ConfigError
from ..model.terms import solve_square
from ..params import ParamSpec, parse_params
from . import kernels as K
from .kernels import (OUT_DELTA_U, OUT_E, OUT_ROWS, OUT_S, OUT_STATE, OUT_TAU, OUT_TAU_C, OUT_U,
                      OUT_U_C, SATURATED, STATE_UPDATED, dosmc_command, dosmc_finish,
                      dosmc_step_box)
from ..arrays import as_vector, is_f64_vector
from .common import (ControlOutput, Reference, Saturator, apply_saturate, check_dt,
                     check_state_dim, check_terms, control_output, pack_parameters,
                     raise_status, saturation_box)

PREFIX = "dosmc."

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("alpha", "vector", 2.6, "Linear surface gain alpha of (12), 1/s (per "
              "coordinate); paper sim diag(2.6, 2.5, 2.3, 3.1, 3.3, 2.7), exp diag(8.9, 6.7)",
              low=0.0, high=1e4, positive=True),
    ParamSpec("beta", "vector", 1.9, "Terminal surface gain beta of (12) (per coordinate); "
              "paper sim diag(1.9, 1.5, 1.5, 2.6, 2.8, 2.2), exp diag(4.5, 4.8)",
              low=0.0, high=1e4, positive=True),
    ParamSpec("nu", "float", 0.55, "Terminal exponent nu of (12), 0.5 < nu < 1; paper 0.55",
              low=0.5, high=1.0),
    ParamSpec("delta", "float", 0.01, "Half-width delta of the C1 blend of s_nu near e = 0, "
              "in units of q; paper 0.01", low=0.0, high=1e3, positive=True),
    ParamSpec("kappa1", "vector", 5.4, "Linear reaching gain kappa1 of (15), 1/s (per "
              "coordinate); paper sim 5.4, exp diag(5.1, 4.7); offline also \"auto\": 2 wn_i, "
              "wn_i = sqrt((B^-1 K)_ii) of the model at q = 0", low=0.0, high=1e4,
              positive=True),
    ParamSpec("kappa2", "vector", 1.7, "Power reaching gain kappa2 of (15) (per coordinate); "
              "paper sim diag(1.7, 1.3, 1.1, 2.3, 2.5, 2.0), exp diag(2.3, 3.0)",
              low=0.0, high=1e4, positive=True),
    ParamSpec("rho", "float", 0.7, "Reaching-law exponent rho of (15) and (16), 0 < rho < 1; "
              "paper 0.7", low=0.0, high=1.0),
    ParamSpec("k_zeta", "vector", 0.7, "Gain k_zeta of the saturation compensator in (15) "
              "(per coordinate); paper 0.7", low=0.0, high=1e4, positive=True),
    ParamSpec("hbar1", "vector", 3.0, "Linear decay hbar1 of the saturation law (16), "
              "> 0.5 (per coordinate); paper 3.0", low=0.5, high=1e4),
    ParamSpec("hbar2", "vector", 2.0, "Power decay hbar2 of the saturation law (16) "
              "(per coordinate); paper 2.0", low=0.0, high=1e4, positive=True),
    ParamSpec("sigma", "float", 0.001, "Dead-zone radius sigma of the saturation law (16), on "
              "|zeta|; paper 0.001", low=0.0, high=1e3, positive=True),
    ParamSpec("phi", "float", 0.0, "Boundary-layer width of sgn in kappa2 sig(s)^rho, units of "
              "s (0 = exact sign)", low=0.0, high=1e3),
    ParamSpec("zeta_substeps", "int", 1, "Substeps of the exact-splitting integration of "
              "zeta per tick", low=1, high=1000),
)

#: The paper's DOSMC gains (section IV simulation, 6 coordinates; section V experiment, 2).
PAPER_SIMULATION = {
    "alpha": [2.6, 2.5, 2.3, 3.1, 3.3, 2.7], "beta": [1.9, 1.5, 1.5, 2.6, 2.8, 2.2],
    "nu": 0.55, "delta": 0.01, "kappa1": 5.4, "kappa2": [1.7, 1.3, 1.1, 2.3, 2.5, 2.0],
    "rho": 0.7, "k_zeta": 0.7, "hbar1": 3.0, "hbar2": 2.0, "sigma": 0.001,
}
PAPER_EXPERIMENT = {
    "alpha": [8.9, 6.7], "beta": [4.5, 4.8], "nu": 0.55, "delta": 0.01,
    "kappa1": [5.1, 4.7], "kappa2": [2.3, 3.0], "rho": 0.7,
    "k_zeta": 0.7, "hbar1": 3.0, "hbar2": 2.0, "sigma": 0.001,
}

#: Floor on |e| in ``|e|^(nu-1)`` (only reached on the s_bar = 0 branch, where ed ~ 0 too).
_E_FLOOR = K.E_FLOOR

#: ``kappa1: "auto"``: kappa1_i = KAPPA1_PER_WN * wn_i (module doc: critical damping of each
#: coordinate's elastic term, which the hold leaves uncancelled)
KAPPA1_AUTO = "auto"
KAPPA1_PER_WN = 2.0


def _inertia_and_stiffness(model) -> tuple[np.ndarray, np.ndarray]:
    n = int(model.n)
    B = np.asarray(model.mass_matrix(np.zeros(n)), dtype=float)
    stiffness = np.asarray(model.K, dtype=float)
    if not (np.all(np.isfinite(stiffness)) and np.any(stiffness > 0.0)):
        raise ConfigError(f"{PREFIX}kappa1: \"{KAPPA1_AUTO}\" needs a model with stiffness, got "
                          f"K = {stiffness.tolist()}")
    return B, stiffness


def bending_frequency(model) -> float:
    """``wn = sqrt(max eig(B(0)^-1 K))`` of ``model`` (an ``Arm``: ``mass_matrix(q)`` and the
    stiffness diagonal ``K``) at ``q = 0``, in rad/s: the largest modal frequency, from the
    generalized symmetric eigenproblem ``K v = lambda B v`` (no inverse of ``B``)."""
    B, stiffness = _inertia_and_stiffness(model)
    return float(np.sqrt(np.max(scipy.linalg.eigh(np.diag(stiffness), B, eigvals_only=True))))


def coordinate_frequencies(model) -> np.ndarray:
    """``wn_i = sqrt((B(0)^-1 K)_ii)`` per coordinate of ``model`` at ``q = 0`` (rad/s; ``B^-1 K``
    by a linear solve); 0 for a coordinate without stiffness."""
    B, stiffness = _inertia_and_stiffness(model)
    return np.sqrt(np.maximum(np.diag(solve_square(B, np.diag(stiffness))), 0.0))


def resolve_gain_rules(mapping: Mapping[str, Any] | None, model=None, dt: float | None = None,
                       *, prefix: str = PREFIX) -> dict:
    """A copy of the gains ``mapping`` with ``kappa1: "auto"`` replaced by its value
    ``KAPPA1_PER_WN * coordinate_frequencies(model)`` (module doc); numbers pass unchanged.
    ``dt`` is the control period: the rule is refused when ``bending_frequency(model) dt >=
    pi``."""
    out = dict(mapping or {})
    value = out.get("kappa1")
    if not isinstance(value, str):
        return out
    key = prefix + "kappa1"
    if value != KAPPA1_AUTO:
        raise ConfigError(f"{key}: expected a list of floats or \"{KAPPA1_AUTO}\", got {value!r}")
    if model is None or dt is None:
        raise ConfigError(f"{key}: \"{KAPPA1_AUTO}\" is derived from the model and the control "
                          f"period; the gains were built without them (make_gains(..., model=, "
                          f"dt=))")
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0.0):
        raise ConfigError(f"{key}: \"{KAPPA1_AUTO}\" needs a positive control period, got {dt!r}")
    wn = bending_frequency(model)
    if wn * dt >= np.pi:
        raise ConfigError(f"{key}: \"{KAPPA1_AUTO}\" needs a loop that resolves the model's "
                          f"bending modes (wn h < pi); got wn = {wn:.4g} rad/s, h = {dt:.4g} s, "
                          f"wn h = {wn * dt:.3g}")
    kappa1 = KAPPA1_PER_WN * coordinate_frequencies(model)
    if not np.all(kappa1 > 0.0):
        raise ConfigError(f"{key}: \"{KAPPA1_AUTO}\" needs stiffness on every coordinate; "
                          f"got 2 wn_i = {kappa1.tolist()}")
    out["kappa1"] = kappa1.tolist()
    return out


@dataclass(frozen=True)
class DosmcGains:
    """Validated DOSMC gains; vectors have shape (n,). ``iota1``/``iota2`` are derived."""

    alpha: np.ndarray
    beta: np.ndarray
    nu: float
    delta: float
    kappa1: np.ndarray
    kappa2: np.ndarray
    rho: float
    k_zeta: np.ndarray
    hbar1: np.ndarray
    hbar2: np.ndarray
    sigma: float
    phi: float
    zeta_substeps: int

    @property
    def n(self) -> int:
        return self.alpha.shape[0]

    @property
    def iota1(self) -> float:
        return (2.0 - self.nu) * self.delta ** (self.nu - 1.0)

    @property
    def iota2(self) -> float:
        return (self.nu - 1.0) * self.delta ** (self.nu - 2.0)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any] | None, n: int, *,
                     prefix: str = PREFIX, model=None, dt: float | None = None) -> "DosmcGains":
        """Parse and check a gains mapping (missing keys take defaults, unknown keys fail).
        ``kappa1: "auto"`` is resolved from ``model`` (the law's nominal ``Arm``) and the
        control period ``dt`` (:func:`resolve_gain_rules`)."""
        if int(n) < 1:
            raise ConfigError(f"{prefix}n: expected at least one coordinate, got {n}")
        if model is not None and int(model.n) != int(n):
            raise ConfigError(f"{prefix}model: expected a model with n={int(n)} coordinates, "
                              f"got n={int(model.n)}")
        mapping = resolve_gain_rules(mapping, model, dt, prefix=prefix)
        v = parse_params(PARAMS, mapping, size=int(n), prefix=prefix)
        if not 0.5 < v["nu"] < 1.0:
            raise ConfigError(f"{prefix}nu: expected a value in (0.5, 1), got {v['nu']!r}")
        if not 0.0 < v["rho"] < 1.0:
            raise ConfigError(f"{prefix}rho: expected a value in (0, 1), got {v['rho']!r}")
        if not np.all(v["hbar1"] > 0.5):
            raise ConfigError(f"{prefix}hbar1: expected values > 0.5, got {v['hbar1'].tolist()}")
        return cls(**v)


@dataclass(frozen=True)
class DosmcState:
    """``zeta`` (n,): state of the saturation compensator (16)."""

    zeta: np.ndarray


def sliding_surface(e: np.ndarray, ed: np.ndarray, alpha, beta, nu: float, delta: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(s, s_nu, sdot_nu)`` of (12)-(13) for error ``e`` and error rate ``ed`` (module doc;
    :func:`.kernels.surface_point` per coordinate)."""
    e = np.ascontiguousarray(e, dtype=float)
    n = e.shape[0]
    ed, alpha, beta = (np.ascontiguousarray(np.broadcast_to(np.asarray(v, dtype=float), (n,)))
                       for v in (ed, alpha, beta))
    out = np.empty((3, n))
    K.sliding_surface_into(e, ed, alpha, beta, float(nu), float(delta), out)
    return out[0], out[1], out[2]


class Dosmc:
    """DOSMC (15) with optional saturation law (16).

    ``step(state, *, dt, q, qd, reference, terms, d_hat=None) -> (ControlOutput, DosmcState)``;
    extras: ``e``, ``s``, ``zeta`` (the value used this tick), ``zeta_next``.
    """

    def __init__(self, gains: DosmcGains, saturate: Saturator, use_saturation_law: bool = True):
        if not callable(saturate):
            raise ConfigError(f"{PREFIX}saturate: expected a callable, got {saturate!r}")
        self.gains = gains
        self.saturate = saturate
        self.use_saturation_law = bool(use_saturation_law)
        self.n = gains.n
        g = gains
        box = saturation_box(saturate)
        self._clips = box is not None      # the kernel clips itself: one call per tick
        # the kernels' parameters (layout: kernels.D_*, kernels.DC_*)
        self._P = pack_parameters(
            self.n, (g.alpha, g.beta, g.kappa1, g.kappa2, g.k_zeta, g.hbar1, g.hbar2),
            (g.nu, g.delta, g.iota1, g.iota2, g.rho, g.sigma, g.phi,
             float(self.use_saturation_law), g.zeta_substeps), box)
        # missing reference derivatives and d_hat; writable like the arrays callers pass, so
        # the kernel sees the same argument types either way (numba specializes on them)
        self._zeros = np.zeros(self.n)
        self._out_shape = (OUT_ROWS, self.n)
        self._B_shape = (self.n, self.n)

    def with_gains(self, gains: DosmcGains) -> "Dosmc":
        """Same law and saturation with other gains; states stay valid."""
        if gains.n != self.n:
            raise ConfigError(f"{PREFIX}gains: expected n={self.n}, got n={gains.n}")
        return Dosmc(gains, self.saturate, self.use_saturation_law)

    def initial_state(self, n: int) -> DosmcState:
        check_state_dim("dosmc.initial_state", n, self.n)
        return DosmcState(np.zeros(self.n))

    # ----------------------------------------------------------------- saturation law (16)
    def _zeta_update(self, zeta: np.ndarray, delta_u: np.ndarray, s: np.ndarray,
                     dt: float) -> np.ndarray:
        """One tick of (16) from ``zeta`` with ``Delta_u`` and ``s`` held (kernel
        ``zeta_update``; the step calls it inside its own kernel)."""
        z = np.empty(self.n)
        K.zeta_update(self._P, float(dt), np.asarray(zeta, dtype=float),
                      np.asarray(delta_u, dtype=float), np.asarray(s, dtype=float), z)
        return z

    # ----------------------------------------------------------------- one tick
    def step(self, state: DosmcState, *, dt: float, q, qd, reference: Reference, terms,
             d_hat=None) -> tuple[ControlOutput, DosmcState]:
        n = self.n
        # the common case inline (a positive finite float, float64 vectors of length n, the
        # model's own terms); anything else goes through the checks that convert or name it
        if type(dt) is not float or not 0.0 < dt < _INF:
            dt = check_dt(dt)
        if not is_f64_vector(q, n):
            q = as_vector("q", q, n)
        if not is_f64_vector(qd, n):
            qd = as_vector("qd", qd, n)
        zeros = self._zeros
        q_d, qd_d, qdd_d = reference.vectors(n, zeros)
        F = terms.F
        B = terms.B
        if F.ndim != 1 or len(F) != n or B.shape != self._B_shape:
            F, B = check_terms(terms, n, finite_B=False)
        if d_hat is None:
            d = zeros
        elif not is_f64_vector(d_hat, n):
            d = as_vector("d_hat", d_hat, n)
        else:
            d = d_hat
        zeta = state.zeta
        P = self._P
        out = np.empty(self._out_shape)
        saturated = np.empty(n, _BOOL)
        if self._clips:
            code = dosmc_step_box(P, dt, q, qd, q_d, qd_d, qdd_d, F, d, zeta, B, out, saturated)
        else:
            code = dosmc_command(P, q, qd, q_d, qd_d, qdd_d, F, d, zeta, B, out)
            if code >= 0:
                out[OUT_TAU] = apply_saturate(self.saturate, out[OUT_TAU_C])
                code = dosmc_finish(P, dt, zeta, B, out, saturated)
        if code < 0:
            raise_status(code, out, lambda: (
                ("q", q), ("qd", qd), *Reference.named(q_d, qd_d, qdd_d), ("terms.F", F),
                ("d_hat", d_hat if d_hat is None else d)), law="dosmc")
        u_c = out[OUT_U_C]
        if code & STATE_UPDATED:
            zeta_next = out[OUT_STATE]
            new_state = _new_object(DosmcState)        # as common.record, without its kwargs
            new_state.__dict__["zeta"] = zeta_next
        else:
            zeta_next = zeta
            new_state = state
        extras = {"e": out[OUT_E], "s": out[OUT_S], "zeta": zeta, "zeta_next": zeta_next}
        return control_output(out[OUT_TAU], out[OUT_U] if code & SATURATED else u_c, u_c,
                              out[OUT_DELTA_U], saturated, extras), new_state


_BOOL = np.dtype(np.bool_)
_INF = math.inf
_new_object = object.__new__
