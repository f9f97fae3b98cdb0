"""Identification of an arm from a recording: stiffness, damping, chamber area (least
squares on the model's own equations, :mod:`.fit`), the regulator's lag, the excitation that
makes them identifiable (:mod:`.excitation`) and the parameter-file overlay (:mod:`.overlay`).
Offline code: numpy and scipy."""
from .excitation import ExcitationSchedule
from .fit import FIT_CHOICES, Estimate, RegulatorFit, SegmentFit
from .pipeline import Identification, Recording, identify, parse_fit

__all__ = ["FIT_CHOICES", "Estimate", "ExcitationSchedule", "Identification", "Recording",
           "RegulatorFit", "SegmentFit", "identify", "parse_fit"]
