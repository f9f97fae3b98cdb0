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

    def inputs(self, tau_sub) -> tuple[np.ndarray, bool]:
        tau_sub = np.asarray(tau_sub, dtype=float)
        out = self.idle.copy()
        if tau_sub.shape != (len(self.index),) or not np.isfinite(tau_sub).all():
            return np.zeros(self.m), True
        out[self.parent] = self.sub.inputs_for(tau_sub, base_pressure_pa=self.base)
        return out, False

    def vent(self) -> np.ndarray:
        return np.zeros(self.m)
