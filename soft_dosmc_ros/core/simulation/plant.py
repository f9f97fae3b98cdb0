"""The simulated soft arm: true PCC dynamics driven through the pressure regulator.

The plant is the *true* arm (its own parameters, possibly different from the controllers'
nominal model), actuated by the actuator inputs of its :class:`ActuatorMap` (chamber
pressures in Pa, or generalized forces for directly actuated coordinates), through a
:class:`PressureRegulator`, with an optional acceleration-level disturbance ``d(t)`` added to
``qdd`` exactly as in the state form (3) of the paper. Passive segments simply have no inputs.

Integration is fixed-step with ``internal_dt`` substeps: semi-implicit (symplectic) Euler by
default, one model evaluation per substep, which keeps the energy error bounded for the
lightly damped arm; classical RK4 is available for accuracy checks. The command is held
between calls of :meth:`SimulatedPlant.advance`, which may end at any time (so a command
that arrives with a latency splits a control interval exactly). One call of
:meth:`~SimulatedPlant.advance` is one kernel call (``plant_kernels.advance``): regulator,
true accelerations (the arm's model kernel) and integrator for every substep. The
disturbances of this module (:func:`paper_disturbance`, :func:`constant_disturbance`) are
:class:`KernelDisturbance` objects that the kernel evaluates itself; any other callable
``d(t)`` works too, evaluated in Python at the substep times before the kernel call. The
regulator's measurement noise of all substeps is drawn before the call as one block
``rng.normal(0, std, (substeps, m))``: the same numbers, in the same order, as one
``rng.normal(0, std, m)`` per substep.

The PCC model only holds while every segment has a positive length. Inputs within the
limits can still leave that range (the paper's simulation: stiffness 1 N/m against
``|tau_dL| <= 15 N`` compresses an uncontrolled extensible segment through zero length in
a fraction of a second), after which the state turns non-finite. :meth:`advance` therefore
checks the state it returns and raises :class:`~soft_dosmc_ros.core.errors.SimulationError`
saying when and how the arm left the range, instead of integrating NaN.
"""
from __future__ import annotations

import math

from typing import Callable, NamedTuple

import numpy as np

from ..actuation import PressureRegulator, RegulatorParams, RegulatorState
from ..arrays import all_finite
from ..errors import DimensionError, SimulationError
from ..model import Arm
from . import plant_kernels as _pk

Disturbance = Callable[[float], np.ndarray]

_NO_NOISE = np.empty((0, 0))


class PlantState(NamedTuple):
    """Time ``t`` (s), configuration ``q`` and rate ``qd`` (n,), regulator state, and the
    actuator inputs currently delivered ``p_actual`` (m,). (A NamedTuple: one is made per
    :meth:`SimulatedPlant.advance`, and it costs a third of a frozen dataclass.)"""

    t: float
    q: np.ndarray
    qd: np.ndarray
    regulator: RegulatorState
    p_actual: np.ndarray


class SimulatedPlant:
    """True arm + regulator + disturbance, integrated with fixed substeps.

    Parameters
    ----------
    arm : the true arm (its :attr:`Arm.actuation` gives the inputs and their limits).
    regulator : regulator parameters; ``None`` delivers the command at once (clamped).
    disturbance : ``d(t) -> (n,)`` acceleration added to ``qdd``; ``None`` for none.
    internal_dt : integration substep, s.
    integrator : ``"semi_implicit_euler"`` or ``"rk4"``.
    """

    def __init__(self, arm: Arm, *, regulator: RegulatorParams | None = None,
                 disturbance: Disturbance | None = None, internal_dt: float = 1e-3,
                 integrator: str = "semi_implicit_euler") -> None:
        if not internal_dt > 0.0:
            raise ValueError(f"plant.internal_dt: expected a positive float, got {internal_dt!r}")
        if integrator not in ("semi_implicit_euler", "rk4"):
            raise ValueError("plant.integrator: expected 'semi_implicit_euler' or 'rk4', "
                             f"got {integrator!r}")
        self.arm = arm
        self.actuation = arm.actuation
        lower, upper = self.actuation.input_lower, self.actuation.input_upper
        if regulator is None:
            regulator = RegulatorParams(time_constant_s=0.0, p_min_pa=lower, p_max_pa=upper)
        self.regulator = PressureRegulator(regulator)
        self.disturbance = disturbance
        self.internal_dt = float(internal_dt)
        self.integrator = integrator
        self._A = np.array(self.actuation.A, dtype=float, order="C")   # writable: faster to pass
        # coordinate index and rest length of every extensible segment's dL
        ext = [(arm.slices[i].start + 2, seg.length_m, seg.name)
               for i, seg in enumerate(arm.segments) if seg.extensible]
        self._dl_index = np.array([e[0] for e in ext], dtype=np.int64)
        self._rest_length = np.array([e[1] for e in ext], dtype=float)
        self._dl_names = [e[2] for e in ext]
        # what the kernel needs, built once
        self._model = arm.kernel_params
        self._rk4 = 1 if integrator == "rk4" else 0      # an int: numba types a bool slowly
        self._bounds = self.regulator.bounds(self.m)
        self._lag = self.regulator.params.time_constant_s
        self._rate = self.regulator.params.rate_limit_pa_per_s
        self._noise_std = self.regulator.params.noise_std_pa
        # the disturbance: evaluated by the kernel from (kind, params), else tabulated
        form = (_pk.DIST_NONE, np.zeros(0)) if disturbance is None else None
        if isinstance(disturbance, KernelDisturbance):
            form = disturbance.kernel_form(arm.n)
        self._dist_kind, self._dist_params = form or (_pk.DIST_TABLE, np.zeros(0))
        self._no_table = np.zeros((0, 1, arm.n))

    @property
    def m(self) -> int:
        return self._A.shape[1]

    def initial_state(self, q0=None, qd0=None, p0=0.0) -> PlantState:
        n = self.arm.n
        q = np.zeros(n) if q0 is None else np.array(q0, dtype=float).reshape(n)
        qd = np.zeros(n) if qd0 is None else np.array(qd0, dtype=float).reshape(n)
        reg = self.regulator.initial_state(self.m, p0)
        return PlantState(0.0, q, qd, reg, np.asarray(reg.p, dtype=float).copy())

    def disturbance_at(self, t: float) -> np.ndarray:
        return np.zeros(self.arm.n) if self.disturbance is None else self.disturbance(t)

    def accelerations(self, t: float, q: np.ndarray, qd: np.ndarray, p: np.ndarray) -> np.ndarray:
        """``qdd`` of the true arm under delivered inputs ``p`` plus the disturbance: exactly
        ``arm.accelerations(q, qd, A @ p) + disturbance(t)``, in one kernel call when the
        disturbance has a kernel form. Raises ``numpy.linalg.LinAlgError`` when the inertia
        is not positive definite, as ``Arm.accelerations`` does."""
        tau = self._A @ p
        n = tau.shape[0]
        if self._dist_kind != _pk.DIST_TABLE:
            q = np.ascontiguousarray(q, dtype=float)
            qd = np.ascontiguousarray(qd, dtype=float)
            if q.shape == qd.shape == (n,):
                qdd = np.empty(n)
                if not _pk.true_accelerations(self._model, q, qd, tau, float(t),
                                              self._dist_kind, self._dist_params, qdd):
                    raise np.linalg.LinAlgError(f"inertia not positive definite at "
                                                f"q={q.tolist()}")
                return qdd
        qdd = self.arm.accelerations(q, qd, tau)       # checks and names a bad argument
        if self.disturbance is not None:
            qdd = qdd + self.disturbance(t)
        return qdd

    def substep_times(self, t: float, until: float) -> list[tuple[float, float]]:
        """``(t_s, h_s)`` of every substep from ``t`` to ``until``, with exactly the floating
        point arithmetic of the kernel's loop (so its count and times are the kernel's)."""
        steps = []
        h_max = self.internal_dt
        remaining = until - t
        while remaining > 1e-12:
            h = min(h_max, remaining)
            steps.append((t, h))
            t += h
            remaining = until - t
        return steps

    def advance(self, state: PlantState, command: np.ndarray, until: float,
                rng: np.random.Generator | None = None):
        """Integrate from ``state.t`` to ``until`` with the actuator command held.

        Returns ``(p_measured, new_state)``: the regulator's measured inputs at ``until``.
        A non-finite command vents (the regulator model replaces it by zeros).
        """
        t0 = state.t
        if not until - t0 > 1e-12:                  # nothing to integrate: the same arrays
            if not _pk.in_range(state.q, state.qd, self._dl_index, self._rest_length):
                self._check_range(until, state.q, state.qd)
            return state.p_actual, PlantState(until, state.q, state.qd, state.regulator,
                                              state.p_actual)
        m = self._A.shape[1]
        command = np.asarray(command, dtype=float)
        if command.shape != (m,):
            raise DimensionError(f"p_cmd: expected shape ({m},), got shape {command.shape}")
        std = self._noise_std
        kind = self._dist_kind
        table = self._no_table
        noise = _NO_NOISE
        if std > 0.0 or kind == _pk.DIST_TABLE:
            steps = self.substep_times(t0, until)
            if steps:
                if std > 0.0:
                    if rng is None:
                        raise ValueError("rng: expected a numpy.random.Generator because "
                                         f"noise_std_pa is {std}, got None")
                    noise = rng.normal(0.0, std, size=(len(steps), m))
                if kind == _pk.DIST_TABLE:
                    table = self._tabulate(steps)
        reg = state.regulator
        q = state.q.copy()
        qd = state.qd.copy()
        p = reg.p.copy()
        pending = reg.pending.copy() if reg.pending.shape[0] else reg.pending
        p_measured = np.empty(m)
        info = np.empty(2)
        status = _pk.advance(self._model, self._A, float(t0), float(until), self.internal_dt,
                             self._rk4, q, qd, p, pending, command, self._bounds, self._lag,
                             self._rate, noise, kind, self._dist_params, table,
                             self._dl_index, self._rest_length, p_measured, info)
        if status == _pk.SINGULAR:
            raise SimulationError(f"simulated arm: singular inertia at t={info[_pk.INFO_T]:.4f} "
                                  f"s (q={np.array2string(q, precision=4)})")
        if status == _pk.OUT_OF_RANGE:
            self._check_range(until, q, qd)       # raises: q, qd are outside the range
        return p_measured, PlantState(until, q, qd, RegulatorState(p=p, pending=pending), p)

    def _tabulate(self, steps) -> np.ndarray:
        """A Python disturbance at every time the kernel evaluates it: ``(substeps, stages,
        n)`` with stages ``t`` (Euler), or ``t, t + h/2, t + h`` (RK4)."""
        d, n = self.disturbance, self.arm.n
        if self._rk4:
            rows = [(d(t), d(t + 0.5 * h), d(t + h)) for t, h in steps]
        else:
            rows = [(d(t),) for t, _ in steps]
        return np.ascontiguousarray(np.broadcast_to(np.asarray(rows, dtype=float),
                                                    (len(steps), len(rows[0]), n)))

    def _check_range(self, t: float, q: np.ndarray, qd: np.ndarray) -> None:
        """Raise SimulationError unless the state is finite and every segment is longer than
        zero (the advance kernel checks it after every substep and stops at the first state
        outside the range, which this then names)."""
        lengths = self._rest_length + q[self._dl_index]
        if all_finite(q) and all_finite(qd) and not (lengths <= 0.0).any():
            return
        short = [f"{name} length {length:.3g} m" for name, length
                 in zip(self._dl_names, lengths.tolist()) if not length > 0.0]
        what = ("; ".join(short) + " (the model needs a positive length)") if short \
            else "non-finite state"
        raise SimulationError(f"simulated arm left the model's range by t={t:.4f} s: {what}; "
                              f"q={np.array2string(q, precision=4)}")

# ----------------------------------------------------------------------------- disturbances
class KernelDisturbance:
    """A disturbance ``d(t)`` in closed form that the plant's kernel evaluates itself: a kind
    code of :mod:`.plant_kernels` and its float parameters. Calling it gives ``d(t)`` (n,)
    through the same kernel code."""

    def __init__(self, kind: int, params, n: int | None) -> None:
        self.kind = int(kind)
        self.params = np.ascontiguousarray(params, dtype=float).ravel()
        self.n = n

    def kernel_form(self, n: int):
        """``(kind, params)`` for an arm of ``n`` coordinates, or None when this disturbance
        does not have ``n`` entries (the plant then calls it, and fails as numpy would)."""
        return (self.kind, self.params) if self.n == n else None

    def __call__(self, t: float) -> np.ndarray:
        out = np.empty(self.n)
        _pk.disturbance_value(self.kind, self.params, float(t), out)
        return out


class _ConstantDisturbance(KernelDisturbance):
    def __init__(self, value) -> None:
        self.value = np.asarray(value, dtype=float)
        super().__init__(_pk.DIST_CONSTANT, self.value,
                         self.value.shape[0] if self.value.ndim == 1 else None)

    def kernel_form(self, n: int):
        if self.value.ndim == 0:             # a scalar: the same value on every coordinate
            return self.kind, np.full(n, float(self.value))
        return super().kernel_form(n)

    def __call__(self, t: float) -> np.ndarray:
        return self.value


def paper_disturbance(n_segments: int, scale: float = 1.0) -> KernelDisturbance:
    """The lumped uncertainty ``d(t)`` of the paper's simulation (section IV), for one or two
    extensible segments: ``[sin t, cos t, sin t/2]`` per segment, plus the offsets
    ``[4, 4, 3 | 3, 5, 3]`` on ``t in [14, 20)`` s, all multiplied by ``scale`` (a sweep's
    disturbance amplitude; 1 is the paper's, exactly)."""
    if n_segments not in (1, 2):
        raise ValueError(f"paper disturbance: defined for 1 or 2 segments, got {n_segments}")
    if not (math.isfinite(scale) and scale >= 0.0):
        raise ValueError(f"paper disturbance: scale must be finite and >= 0, got {scale!r}")
    offsets = np.array([4.0, 4.0, 3.0, 3.0, 5.0, 3.0])[: 3 * n_segments]
    return KernelDisturbance(_pk.DIST_PAPER, np.concatenate([[14.0, 20.0, scale], offsets]),
                             3 * n_segments)


def constant_disturbance(value) -> KernelDisturbance:
    """``d(t) = value`` (a scalar or (n,))."""
    return _ConstantDisturbance(value)
