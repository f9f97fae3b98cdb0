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


def actuator_map_for_arm(arm) -> ActuatorMap:
    """The :class:`ActuatorMap` of an :class:`~soft_dosmc_ros.core.model.Arm`, block by
    segment: ``direct`` (box on tau), ``chambers`` (pressures in Pa) or ``passive``."""
    blocks = []
    for seg in arm.segments:
        if seg.actuation == "direct":
            blocks.append(Direct(seg.tau_max))
        elif seg.actuation == "chambers":
            spec = seg.chambers
            layout = ChamberLayout(radius_m=spec.radius_m, azimuths_rad=spec.azimuths_rad,
                                   area_m2=spec.area_m2, p_max_pa=spec.p_max_pa,
                                   p_min_pa=spec.p_min_pa)
            blocks.append(Chambers(layout, reference_radius_m=seg.reference_radius_m,
                                   extensible=seg.extensible))
        else:
            blocks.append(Passive(seg.k))
    return ActuatorMap.from_segments(blocks)


__all__.append("actuator_map_for_arm")
