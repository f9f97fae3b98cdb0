"""Pieces shared by every control law: signed powers, the boundary-layer sign, the reference,
the output record, input checks and the saturation round trip ``u -> tau_q -> sat -> u``.

Conventions (see ARCHITECTURE.md): the laws compute a virtual input ``u = B^-1 tau_q`` in
configuration space; the actuators can only produce a feasible set of generalized forces
``tau_q``, so a law maps its unsaturated command ``u_c`` to ``tau_c = B u_c``, asks the injected
``saturate`` callable for the nearest feasible ``tau``, and maps back ``u = B^-1 tau`` (an LU
solve in the kernel, never an inverse). The paper's saturation error is ``Delta_u = sat(u_c) - u_c
= u - u_c``; it is exactly zero whenever ``saturate`` left the command unchanged.

The arithmetic is in the kernels of :mod:`.kernels`; this module holds the Python side every
law shares: input checks, the error a kernel's status code stands for
(:func:`raise_status`), the call of an arbitrary ``saturate`` between two kernels
(:func:`apply_saturate`), and whether a ``saturate`` is the clip of a box actuator map that
the law's kernel can do itself (:func:`saturation_box`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, NoReturn

import numpy as np

from ..actuation.chambers import saturation_box  # noqa: F401  (the laws import it from here)
from ..arrays import all_finite, as_vector, is_f64_vector  # noqa: F401  (the laws use them)
from ..errors import DimensionError
from . import kernels as K
from .kernels import PHI_MIN, SAT_ATOL, SAT_RTOL  # noqa: F401  (defined beside the kernels)

Saturator = Callable[[np.ndarray], np.ndarray]


# --------------------------------------------------------------------------- elementary maps
def _flat(*arrays):
    """Broadcast ``arrays`` to one shape: (contiguous flat float copies, shape)."""
    parts = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in arrays))
    return [np.ascontiguousarray(a).ravel() for a in parts], parts[0].shape


def sgn(x: np.ndarray, phi: float | np.ndarray = 0.0) -> np.ndarray:
    """Sign function, or its boundary-layer version ``clip(x / phi, -1, 1)`` when ``phi > 0``.

    ``sgn(0) = 0`` as in the paper. ``phi`` may be a scalar or per-coordinate; elements with
    ``phi <= PHI_MIN`` use the exact sign. (:func:`.kernels.layer_sign` element-wise.)
    """
    (xf, pf), shape = _flat(x, phi)
    out = np.empty(xf.shape[0])
    K.sgn_into(xf, pf, out)
    return out.reshape(shape)


def sig(x: np.ndarray, power: float | np.ndarray, phi: float | np.ndarray = 0.0) -> np.ndarray:
    """The paper's ``sig(x)^p = |x|^p sgn(x)``, elementwise; ``power`` scalar or per element.

    With ``phi > 0`` the sign factor is the boundary-layer sign, ``|x|^p clip(x/phi, -1, 1)``:
    equal to ``sig`` for ``|x| >= phi`` and of finite slope at 0 (``|x|^(p+1)/phi`` inside).
    """
    (xf, pw, pf), shape = _flat(x, power, phi)
    out = np.empty(xf.shape[0])
    K.sig_into(xf, pw, pf, out)
    return out.reshape(shape)


# --------------------------------------------------------------------------- input checks
def check_vector(name: str, value, n: int) -> np.ndarray:
    """A finite float vector of shape (n,), else DimensionError / ValueError naming ``name``."""
    arr = as_vector(name, value, n)
    if not all_finite(arr):
        raise ValueError(f"{name}: expected finite values, got {arr}")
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


def check_terms(terms, n: int, *, need_B: bool = True, finite_B: bool = True):
    """Check the parts of ``ModelTerms`` a law reads and return ``(F, B)``: the shape of
    ``F``, and shape and (``finite_B``) finiteness of ``B`` when ``need_B``. ``F`` enters the
    command additively, so its finiteness is checked through the command (name it in
    ``saturate_command``'s ``inputs``); ``B`` only multiplies, and a saturating actuator could
    clip what it does to ``tau_c``. The laws' kernels check ``B`` first themselves
    (``finite_B=False`` here, :data:`.kernels.B_NONFINITE`)."""
    F = terms.F
    if F.ndim != 1 or len(F) != n:
        raise DimensionError(f"terms.F: expected shape ({n},), got {F.shape}")
    B = None
    if need_B:
        B = terms.B
        if B.shape != (n, n):
            raise DimensionError(f"terms.B: expected shape ({n}, {n}), got {B.shape}")
        if finite_B and not all_finite(B):
            raise ValueError("terms.B: expected finite values")
    return F, B


def frozen(arr: np.ndarray) -> np.ndarray:
    """Mark an array read-only: a law's parameter array ``P``, shared by every step.

    The laws' *state* arrays (``DosmcState.zeta``, the integrals) are not marked: they are
    fresh rows of each step's output and never updated in place by the laws, but they go
    back into the kernels, and numba compiles a kernel once more for a read-only argument.
    Writable, they have the types the fused loop and the nodes pass, so one compiled version
    of each law serves all three (the warm-up's lanes compile it once)."""
    arr.setflags(write=False)          # half the cost of ``arr.flags.writeable = False``
    return arr


_new_object = object.__new__


def record(cls, **fields):
    """An instance of the frozen dataclass ``cls`` with ``fields`` (all of them), built
    without the generated ``__init__``'s ``object.__setattr__`` per field: the same object
    (equal, same repr) for a third of the cost, on the per-tick paths. Only for dataclasses
    without ``__post_init__`` or slots, and with every field given."""
    obj = _new_object(cls)
    obj.__dict__.update(fields)
    return obj


# --------------------------------------------------------------------------- reference
def _derivative(name: str, value, n: int, zeros: np.ndarray) -> np.ndarray:
    """A reference derivative for :meth:`Reference.vectors`: ``zeros`` for ``None``, a float64
    vector of length ``n`` as it is, anything else through :func:`as_vector`."""
    if value is None:
        return zeros
    if is_f64_vector(value, n):
        return value
    return as_vector(name, value, n)


@dataclass(frozen=True)
class Reference:
    """Desired configuration ``q_d`` and optionally its first two derivatives (None = zeros)."""

    q_d: np.ndarray
    qd_d: np.ndarray | None = None
    qdd_d: np.ndarray | None = None

    def resolve(self, n: int, *, finite: bool = True, zeros: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_d, qd_d, qdd_d)`` arrays of shape (n,), zeros for missing entries (the array
        ``zeros`` when given, shared: a law passes a read-only one); checked finite unless
        ``finite=False`` (a law that guards its command instead, see :func:`as_vector`)."""
        if not finite and zeros is not None:
            return self.vectors(n, zeros)
        conv = check_vector if finite else as_vector
        q_d = conv("reference.q_d", self.q_d, n)
        qd_d = self.qd_d
        if qd_d is None:
            qd_d = np.zeros(n) if zeros is None else zeros
        else:
            qd_d = conv("reference.qd_d", qd_d, n)
        qdd_d = self.qdd_d
        if qdd_d is None:
            qdd_d = np.zeros(n) if zeros is None else zeros
        else:
            qdd_d = conv("reference.qdd_d", qdd_d, n)
        return q_d, qd_d, qdd_d

    def vectors(self, n: int, zeros: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``resolve(n, finite=False, zeros=zeros)``, the laws' per-tick form: float64 vectors
        of length ``n`` pass without a call each; anything else goes through
        :func:`as_vector` (converted, or a DimensionError naming the entry)."""
        q_d = self.q_d
        if not is_f64_vector(q_d, n):
            q_d = as_vector("reference.q_d", q_d, n)
        return (q_d, _derivative("reference.qd_d", self.qd_d, n, zeros),
                _derivative("reference.qdd_d", self.qdd_d, n, zeros))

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

    The laws run the same kernels inside their own step (:mod:`.kernels`: ``command_from_u``
    / ``command_from_tau``, then ``round_trip``); this function is their stand-alone form.
    """
    if (u_c is None) == (tau_c is None):
        raise ValueError("saturate_command: give exactly one of u_c or tau_c")
    B = np.asarray(terms.B, dtype=float)
    n = B.shape[0]
    out = np.empty((K.OUT_ROWS, n))
    if u_c is not None:
        out[K.OUT_U_C] = u_c
        code = K.command_from_u(B, out)
        command = "u_c"
    else:
        out[K.OUT_TAU_C] = tau_c
        code = K.command_from_tau(B, out)
        command = "tau_c"
    if code < 0:
        raise_status(code, out, inputs, command=command)
    out[K.OUT_TAU] = apply_saturate(saturate, out[K.OUT_TAU_C])
    saturated = np.empty(n, dtype=bool)
    code = K.round_trip(B, out, saturated)
    if code < 0:
        raise_status(code, out, inputs, command=command)
    u_c = out[K.OUT_U_C]
    return SaturationResult(tau_c=out[K.OUT_TAU_C], tau=out[K.OUT_TAU], u_c=u_c,
                            u=out[K.OUT_U] if code & K.SATURATED else u_c,
                            delta_u=out[K.OUT_DELTA_U], saturated=saturated)


def apply_saturate(saturate: Saturator, tau_c: np.ndarray) -> np.ndarray:
    """``saturate(tau_c)`` checked: a finite float vector of the shape of ``tau_c``."""
    n = tau_c.shape[0]
    tau = np.asarray(saturate(tau_c), dtype=float)
    if tau.shape != (n,):
        raise DimensionError(f"saturate: expected a result of shape ({n},), got {tau.shape}")
    if not all_finite(tau):
        raise ValueError(f"saturate: returned non-finite generalized forces {tau}")
    return tau


def raise_status(code: int, out: np.ndarray, inputs: Callable[[], tuple] | None, *,
                 command: str = "u_c", law: str = "") -> NoReturn:
    """Raise the error that the negative status ``code`` of a law kernel stands for (see
    :mod:`.kernels`); ``out`` is the kernel's output array, ``inputs`` as in
    :func:`saturate_command`, ``command`` the name of the law's command (``u_c`` or
    ``tau_c``), ``law`` the law's name for the messages about its own state."""
    if code == K.B_NONFINITE:
        raise ValueError("terms.B: expected finite values")
    if code == K.COMMAND_NONFINITE:
        value = out[K.OUT_U_C if command == "u_c" else K.OUT_TAU_C]
        blame_nonfinite(inputs() if inputs else (),
                        f"{command}: the law produced a non-finite command {value}")
    if code == K.TAU_Q_NONFINITE:           # what ActuatorMap.saturate says of B u_c = inf
        raise ValueError(f"tau_q: expected finite values, got {out[K.OUT_TAU_C].tolist()}")
    if code == K.U_C_SINGULAR:
        raise ValueError(f"u_c: B^-1 tau_c is not finite ({out[K.OUT_U_C]}); terms.B is "
                         f"singular")
    if code == K.U_SINGULAR:
        raise ValueError(f"u: B^-1 tau is not finite ({out[K.OUT_U]}); terms.B is singular")
    if code == K.ZETA_NONFINITE:
        raise ValueError(f"{law}: non-finite saturation-law state")
    if code == K.STATE_SHAPE:
        raise DimensionError(f"{law}: the state does not have shape ({out.shape[1]},)")
    raise AssertionError(f"unknown kernel status {code}")


def control_output(tau, u, u_c, delta_u, saturated, extras) -> ControlOutput:
    """``ControlOutput(tau, u, u_c, delta_u, saturated, extras)``, built as by :func:`record`
    (item by item: the cheapest way, on every law's tick)."""
    out = _new_object(ControlOutput)
    d = out.__dict__
    d["tau"] = tau
    d["u"] = u
    d["u_c"] = u_c
    d["delta_u"] = delta_u
    d["saturated"] = saturated
    d["extras"] = extras
    return out


def output_from(result: SaturationResult, extras: dict | None = None) -> ControlOutput:
    """Pack a :class:`SaturationResult` into the public :class:`ControlOutput`."""
    return ControlOutput(tau=result.tau, u=result.u, u_c=result.u_c, delta_u=result.delta_u,
                         saturated=result.saturated, extras=extras or {})


def pack_parameters(n: int, vectors, scalars, box) -> np.ndarray:
    """The read-only parameter array ``P`` of a law's kernels (layout: :mod:`.kernels`):
    ``vectors`` (each of shape (n,)) as rows, then the box bounds ``box = (lower, upper)``
    (from :func:`saturation_box`; ``None``: infinite, unused), then ``scalars`` in the last
    row; width ``max(n, len(scalars))``."""
    width = max(n, len(scalars))
    P = np.zeros((len(vectors) + 3, width))
    for row, value in enumerate(vectors):
        P[row, :n] = value
    lower, upper = box if box is not None else (-np.inf, np.inf)
    P[-3, :n] = lower
    P[-2, :n] = upper
    P[-1, :len(scalars)] = scalars
    return frozen(P)


def check_state_dim(name: str, n_requested: int, n_gains: int) -> None:
    """``initial_state(n)`` must match the dimension the gains were parsed for."""
    if int(n_requested) != n_gains:
        raise DimensionError(f"{name}: gains are for n={n_gains}, got n={n_requested}")
