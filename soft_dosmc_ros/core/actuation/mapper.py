"""Generalized forces of the controlled coordinates -> every actuator input of the arm:
the work of ``pressure_node``.

Actuators of segments the controller does not see get the base pressure (or zero torque).
A non-finite request never reaches a valve: the whole command vents (all inputs zero).
"""
from __future__ import annotations

import numpy as np

from ..model import Arm


class PressureMapper:
    """``inputs(tau_sub) -> (p (m,), vented)`` for the full arm's actuator map."""

    def __init__(self, arm: Arm, controlled_index, base_pressure_pa: float = 0.0) -> None:
        self.full = arm.actuation
        self.index = np.asarray(controlled_index, dtype=int)
        self.sub = self.full.subset(list(self.index))
        self.parent = np.asarray(self.sub.parent_actuators, dtype=int)
        lower, upper = self.full.input_lower, self.full.input_upper
        pressure = np.isfinite(upper) & (lower >= 0.0)       # chamber inputs (Pa)
        self.idle = np.where(pressure, np.clip(base_pressure_pa, lower, upper), 0.0)
        self.base = float(base_pressure_pa)
        self.m = self.full.m
        self._shape = (len(self.index),)
        self._base_sub = np.full(self.sub.m, self.base)
        self._base_sub.setflags(write=False)

    def inputs(self, tau_sub) -> tuple[np.ndarray, bool]:
        tau_sub = np.asarray(tau_sub, dtype=float)
        if tau_sub.shape != self._shape:
            return np.zeros(self.m), True
        # one kernel call (ActuatorMap._inputs) checks finiteness and maps the pairs
        p = self.sub._inputs(tau_sub, self._base_sub)
        if p is None:
            return np.zeros(self.m), True
        out = self.idle.copy()
        out[self.parent] = p
        return out, False

    def vent(self) -> np.ndarray:
        return np.zeros(self.m)
