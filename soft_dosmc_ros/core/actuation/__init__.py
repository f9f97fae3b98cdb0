"""Actuation: chamber geometry, actuator inputs <-> generalized forces, pressure regulator.

Quick start (the paper's experiment: segment 1 passive, segment 2 with 4 chambers)::

    layout = ChamberLayout.four(radius_m=0.0135, area_m2=210e-6,
                                p_max_pa=[0.55e5, 0.55e5, 0.45e5, 0.45e5])
    arm_map = ActuatorMap.from_segments([Passive(2), Chambers(layout, reference_radius_m=1.0)])
    seg2 = arm_map.subset([2, 3])          # the controller's 2-DoF map
"""
from .chambers import (ActuatorMap, BlockPlacement, ChamberLayout, Chambers, Direct, Passive,
                       bounded_inputs, chamber_lengths, segment_pressure_matrix)
from .regulator import (PARAMS, PressureRegulator, RegulatorOutput, RegulatorParams,
                        RegulatorState)

__all__ = [
    "ActuatorMap", "BlockPlacement", "ChamberLayout", "Chambers", "Direct", "Passive",
    "bounded_inputs", "chamber_lengths", "segment_pressure_matrix",
    "PARAMS", "PressureRegulator", "RegulatorOutput", "RegulatorParams", "RegulatorState",
]
