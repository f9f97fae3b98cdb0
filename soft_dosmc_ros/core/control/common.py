"""Pieces shared by every control law: signed powers, the boundary-layer sign, the reference,
the output record, input checks and the saturation round trip ``u -> tau_q -> sat -> u``.

Conventions (see ARCHITECTURE.md): the laws compute a virtual input ``u = B^-1 tau_q`` in
configuration space; the actuators can only produce a feasible set of generalized forces
``tau_q``, so a law maps its unsaturated command ``u_c`` to ``tau_c = B u_c``, asks the injected
``saturate`` callable for the nearest feasible ``tau``, and maps back ``u = B^-1 tau`` (a
Cholesky solve, never an inverse). The paper's saturation error is ``Delta_u = sat(u_c) - u_c
= u - u_c``; it is exactly zero whenever ``saturate`` left the command unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, NoReturn

import numpy as np

from ..errors import DimensionError

Saturator = Callable[[np.ndarray], np.ndarray]

#: A coordinate counts as saturated when ``saturate`` moved it by more than
#: ``SAT_ATOL + SAT_RTOL * |tau_c|`` (a projection may perturb feasible values at round-off).
SAT_ATOL = 1e-12
SAT_RTOL = 1e-9

#: Boundary layers narrower than this are treated as the exact sign (avoids overflow in x/phi).
PHI_MIN = 1e-12


# --------------------------------------------------------------------------- elementary maps
def sgn(x: np.ndarray, phi: float | np.ndarray = 0.0) -> np.ndarray:
    """Sign function, or its boundary-layer version ``clip(x / phi, -1, 1)`` when ``phi > 0``.

    ``sgn(0) = 0`` as in the paper. ``phi`` may be a scalar or per-coordinate; elements with
    ``phi <= PHI_MIN`` use the exact sign.
    """
    x = np.asarray(x, dtype=float)
    phi_arr = np.asarray(phi, dtype=float)
    if phi_arr.ndim == 0:
        if phi_arr <= PHI_MIN:
            return np.sign(x)
        return np.clip(x / phi_arr, -1.0, 1.0)
    layer = phi_arr > PHI_MIN
    safe = np.where(layer, phi_arr, 1.0)
    return np.where(layer, np.clip(x / safe, -1.0, 1.0), np.sign(x))


def sig(x: np.ndarray, power: float | np.ndarray, phi: float | np.ndarray = 0.0) -> np.ndarray:
    """The paper's ``sig(x)^p = |x|^p sgn(x)``, elementwise; ``power`` scalar or per element.

    With ``phi > 0`` the sign factor is the boundary-layer sign, ``|x|^p clip(x/phi, -1, 1)``:
    equal to ``sig`` for ``|x| >= phi`` and of finite slope at 0 (``|x|^(p+1)/phi`` inside).
    """
    x = np.asarray(x, dtype=float)
    return np.abs(x) ** power * sgn(x, phi)


# --------------------------------------------------------------------------- input checks
_ALL = np.logical_and.reduce
_ANY = np.logical_or.reduce


def any_true(x: np.ndarray) -> bool:
    """``x.any()`` (any non-zero entry) without the ``ndarray.any`` Python wrapper."""
    return bool(_ANY(x, axis=None))


def all_finite(x: np.ndarray) -> bool:
    """``np.isfinite(x).all()`` without the ``ndarray.all`` Python wrapper (a dozen of these
    run per control tick)."""
    return bool(_ALL(np.isfinite(x), axis=None))


def check_vector(name: str, value, n: int) -> np.ndarray:
    """A finite float vector of shape (n,), else DimensionError / ValueError naming ``name``."""
    arr = as_vector(name, value, n)
    if not all_finite(arr):
        raise ValueError(f"{name}: expected finite values, got {arr}")
    return arr


def as_vector(name: str, value, n: int) -> np.ndarray:
    """A float vector of shape (n,), else DimensionError naming ``name``.

    The per-tick steps check only shapes on the way in: every input flows into the command,
    so one finiteness check of the result catches a non-finite input, and only then
    :func:`blame_nonfinite` looks for the input to name (a dozen checks fewer per tick).
    """
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise DimensionError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr


def blame_nonfinite(inputs, fallback: str) -> NoReturn:
    """Raise ValueError naming the first non-finite ``(name, array)`` of ``inputs`` (``None``
    arrays skipped), or with ``fallback`` when every input is finite."""
    for name, arr in inputs:
        if arr is not None and not all_finite(arr):
            raise ValueError(f"{name}: expected finite values, got {arr}")
    raise ValueError(fallback)


def check_dt(dt) -> float:
    """A positive finite sample time in seconds."""
    try:
        value = float(dt)
    except (TypeError, ValueError) as err:
        raise ValueError(f"dt: expected a positive float, got {dt!r}") from err
    if not (math.isfinite(value) and value > 0.0):     # math: ~20x cheaper than np on a float
        raise ValueError(f"dt: expected a positive finite float, got {dt!r}")
    return value


def check_terms(terms, n: int, *, need_B: bool = True) -> None:
    """Check the parts of ``ModelTerms`` a law reads: the shape of ``F``, and shape and
    finiteness of ``B`` when ``need_B``. ``F`` enters the command additively, so its
    finiteness is checked through the command (name it in ``saturate_command``'s ``inputs``);
    ``B`` only multiplies, and a saturating actuator could clip what it does to ``tau_c``."""
    F = terms.F
    if F.shape != (n,):
        raise DimensionError(f"terms.F: expected shape ({n},), got {F.shape}")
    if need_B:
        B = terms.B
        if B.shape != (n, n):
            raise DimensionError(f"terms.B: expected shape ({n}, {n}), got {B.shape}")
        if not all_finite(B):
            raise ValueError("terms.B: expected finite values")


def frozen(arr: np.ndarray) -> np.ndarray:
    """Mark an array read-only (state arrays are shared, never updated in place)."""
    arr.flags.writeable = False
    return arr


# --------------------------------------------------------------------------- reference
@dataclass(frozen=True)
class Reference:
    """Desired configuration ``q_d`` and optionally its first two derivatives (None = zeros)."""

    q_d: np.ndarray
    qd_d: np.ndarray | None = None
    qdd_d: np.ndarray | None = None

    def resolve(self, n: int, *, finite: bool = True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_d, qd_d, qdd_d)`` arrays of shape (n,), zeros for missing entries; checked
        finite unless ``finite=False`` (a law that guards its command instead, see
        :func:`as_vector`)."""
        conv = check_vector if finite else as_vector
        q_d = conv("reference.q_d", self.q_d, n)
        qd_d = np.zeros(n) if self.qd_d is None else conv("reference.qd_d", self.qd_d, n)
        qdd_d = np.zeros(n) if self.qdd_d is None else conv("reference.qdd_d", self.qdd_d, n)
        return q_d, qd_d, qdd_d

    @staticmethod
    def named(q_d, qd_d, qdd_d) -> tuple:
        """``(name, array)`` pairs of resolved arrays, for :func:`blame_nonfinite`."""
        return (("reference.q_d", q_d), ("reference.qd_d", qd_d), ("reference.qdd_d", qdd_d))


# --------------------------------------------------------------------------- output
@dataclass(frozen=True)
class ControlOutput:
    """One tick of a control law.

    ``tau``: generalized forces to apply (already feasible); ``u = B^-1 tau`` the applied virtual
    input (feed it to the observer on the next tick); ``u_c`` the unsaturated virtual command;
    ``delta_u = u - u_c``; ``saturated`` (n,) bool, True where ``saturate`` changed ``tau_c``;
    ``extras`` law-specific diagnostics (e.g. ``s``, ``e``, ``zeta``).
    """

    tau: np.ndarray
    u: np.ndarray
    u_c: np.ndarray
    delta_u: np.ndarray
    saturated: np.ndarray
    extras: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SaturationResult:
    """Intermediate of :func:`saturate_command` (all (n,) arrays)."""

    tau_c: np.ndarray
    tau: np.ndarray
    u_c: np.ndarray
    u: np.ndarray
    delta_u: np.ndarray
    saturated: np.ndarray


def saturate_command(terms, saturate: Saturator, *, u_c: np.ndarray | None = None,
                     tau_c: np.ndarray | None = None,
                     inputs: Callable[[], tuple] | None = None) -> SaturationResult:
    """Round trip of a command through the actuator limits.

    Give exactly one of ``u_c`` (virtual input; ``tau_c = B u_c``) or ``tau_c`` (generalized
    forces; ``u_c = B^-1 tau_c``). ``saturate(tau_c)`` must return a finite (n,) vector. When it
    changes nothing (within ``SAT_ATOL``/``SAT_RTOL``) ``u = u_c`` and ``delta_u = 0`` exactly;
    otherwise ``u = B^-1 tau`` by a linear solve. Non-finite commands raise ValueError so
    that nothing non-finite ever leaves a law; the message names the first non-finite of
    ``inputs()`` (``(name, array)`` pairs: what the law computed the command from), if any.
    ``inputs`` is called only then, so a law builds no list of its inputs on a normal tick.
    """
    if (u_c is None) == (tau_c is None):
        raise ValueError("saturate_command: give exactly one of u_c or tau_c")
    if u_c is not None:
        if not all_finite(u_c):
            blame_nonfinite(inputs() if inputs else (),
                            f"u_c: the law produced a non-finite command {u_c}")
        tau_c = terms.B @ u_c
    else:
        if not all_finite(tau_c):
            blame_nonfinite(inputs() if inputs else (),
                            f"tau_c: the law produced a non-finite command {tau_c}")
        u_c = terms.solve(tau_c)
        if not all_finite(u_c):
            raise ValueError(f"u_c: B^-1 tau_c is not finite ({u_c}); terms.B is singular")
    n = tau_c.shape[0]
    tau = np.asarray(saturate(tau_c), dtype=float)
    if tau.shape != (n,):
        raise DimensionError(f"saturate: expected a result of shape ({n},), got {tau.shape}")
    if not all_finite(tau):
        raise ValueError(f"saturate: returned non-finite generalized forces {tau}")
    saturated = np.abs(tau - tau_c) > SAT_ATOL + SAT_RTOL * np.abs(tau_c)
    if any_true(saturated):
        u = terms.solve(tau)
        if not all_finite(u):
            raise ValueError(f"u: B^-1 tau is not finite ({u}); terms.B is singular")
        delta_u = u - u_c
    else:
        u = u_c
        delta_u = np.zeros(n)
    return SaturationResult(tau_c=tau_c, tau=tau, u_c=u_c, u=u, delta_u=delta_u,
                            saturated=saturated)


def output_from(result: SaturationResult, extras: dict | None = None) -> ControlOutput:
    """Pack a :class:`SaturationResult` into the public :class:`ControlOutput`."""
    return ControlOutput(tau=result.tau, u=result.u, u_c=result.u_c, delta_u=result.delta_u,
                         saturated=result.saturated, extras=extras or {})


def check_state_dim(name: str, n_requested: int, n_gains: int) -> None:
    """``initial_state(n)`` must match the dimension the gains were parsed for."""
    if int(n_requested) != n_gains:
        raise DimensionError(f"{name}: gains are for n={n_gains}, got n={n_requested}")
