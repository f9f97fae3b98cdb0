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
that arrives with a latency splits a control interval exactly).

The PCC model only holds while every segment has a positive length. Inputs within the
limits can still leave that range (the paper's simulation: stiffness 1 N/m against
``|tau_dL| <= 15 N`` compresses an uncontrolled extensible segment through zero length in
a fraction of a second), after which the state turns non-finite. :meth:`advance` therefore
checks the state it returns and raises :class:`~soft_dosmc_ros.core.errors.SimulationError`
saying when and how the arm left the range, instead of integrating NaN.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..actuation import PressureRegulator, RegulatorParams, RegulatorState
from ..control.common import all_finite
from ..errors import SimulationError
from ..model import Arm

Disturbance = Callable[[float], np.ndarray]


@dataclass(frozen=True)
class PlantState:
    """Time ``t`` (s), configuration ``q`` and rate ``qd`` (n,), regulator state, and the
    actuator inputs currently delivered ``p_actual`` (m,)."""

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
        self._A = self.actuation.A
        # coordinate index and rest length of every extensible segment's dL
        ext = [(arm.slices[i].start + 2, seg.length_m, seg.name)
               for i, seg in enumerate(arm.segments) if seg.extensible]
        self._dl_index = np.array([e[0] for e in ext], dtype=int)
        self._rest_length = np.array([e[1] for e in ext])
        self._dl_names = [e[2] for e in ext]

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
        """``qdd`` of the true arm under delivered inputs ``p`` plus the disturbance."""
        qdd = self.arm.accelerations(q, qd, self._A @ p)
        if self.disturbance is not None:
            qdd = qdd + self.disturbance(t)
        return qdd

    def advance(self, state: PlantState, command: np.ndarray, until: float,
                rng: np.random.Generator | None = None):
        """Integrate from ``state.t`` to ``until`` with the actuator command held.

        Returns ``(p_measured, new_state)``: the regulator's measured inputs at ``until``.
        A non-finite command vents (the regulator model replaces it by zeros).
        """
        t, q, qd = state.t, state.q, state.qd
        reg, p = state.regulator, state.p_actual
        command = np.asarray(command, dtype=float)
        remaining = until - t
        p_measured = p
        try:
            while remaining > 1e-12:
                h = min(self.internal_dt, remaining)
                out, reg = self.regulator.step(reg, command, h, rng=rng)
                p_next, p_measured = out.p_actual, out.p_measured
                if self.integrator == "rk4":
                    q, qd = self._rk4(t, q, qd, p_next, h)
                else:
                    qdd = self.accelerations(t, q, qd, p_next)
                    qd = qd + h * qdd
                    q = q + h * qd
                p = p_next
                t += h
                remaining = until - t
        except np.linalg.LinAlgError as err:
            raise SimulationError(f"simulated arm: singular inertia at t={t:.4f} s "
                                  f"(q={np.array2string(q, precision=4)})") from err
        self._check_range(until, q, qd)
        return p_measured, PlantState(until, q, qd, reg, p)

    def _check_range(self, t: float, q: np.ndarray, qd: np.ndarray) -> None:
        """Raise SimulationError unless the state is finite and every segment is longer than
        zero (checked once per :meth:`advance`: a state that left the range turns non-finite
        within a few substeps, so nothing is lost by not checking each one)."""
        lengths = self._rest_length + q[self._dl_index]
        if all_finite(q) and all_finite(qd) and not (lengths <= 0.0).any():
            return
        short = [f"{name} length {length:.3g} m" for name, length
                 in zip(self._dl_names, lengths.tolist()) if not length > 0.0]
        what = ("; ".join(short) + " (the model needs a positive length)") if short \
            else "non-finite state"
        raise SimulationError(f"simulated arm left the model's range by t={t:.4f} s: {what}; "
                              f"q={np.array2string(q, precision=4)}")

    def _rk4(self, t, q, qd, p, h):
        f = self.accelerations
        k1q, k1v = qd, f(t, q, qd, p)
        k2q, k2v = qd + 0.5 * h * k1v, f(t + 0.5 * h, q + 0.5 * h * k1q, qd + 0.5 * h * k1v, p)
        k3q, k3v = qd + 0.5 * h * k2v, f(t + 0.5 * h, q + 0.5 * h * k2q, qd + 0.5 * h * k2v, p)
        k4q, k4v = qd + h * k3v, f(t + h, q + h * k3q, qd + h * k3v, p)
        q = q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return q, qd


# ----------------------------------------------------------------------------- disturbances
def paper_disturbance(n_segments: int) -> Disturbance:
    """The lumped uncertainty ``d(t)`` of the paper's simulation (section IV), for one or two
    extensible segments: ``[sin t, cos t, sin t/2]`` per segment, plus the offsets
    ``[4, 4, 3 | 3, 5, 3]`` on ``t in [14, 20)`` s."""
    if n_segments not in (1, 2):
        raise ValueError(f"paper disturbance: defined for 1 or 2 segments, got {n_segments}")
    offsets = np.array([4.0, 4.0, 3.0, 3.0, 5.0, 3.0])[: 3 * n_segments]

    def d(t: float) -> np.ndarray:
        base = np.array([np.sin(t), np.cos(t), np.sin(0.5 * t)])
        out = np.tile(base, n_segments)
        if 14.0 <= t < 20.0:
            out = out + offsets
        return out

    return d


def constant_disturbance(value) -> Disturbance:
    value = np.asarray(value, dtype=float)
    return lambda t: value
