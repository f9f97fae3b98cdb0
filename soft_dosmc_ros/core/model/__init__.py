"""The arm model: Delta-parameterized PCC kinematics, inverse kinematics and dynamics.

The specifications (:mod:`.spec`) and the loader import no kernel; :class:`Arm` and the
classes beside it are imported on first use (PEP 562), so that ``from ..core.model import
arm_spec_from_section`` keeps numba out of a process that needs no model.
"""
from .loader import arm_from_section, arm_spec_from_section, load_arm
from .spec import ArmSpec, ChamberSpec, SegmentSpec, rigid_inverse, rotation_rpy

_LAZY = {"Arm": ".arm", "IKResult": ".arm", "NodeKinematics": ".arm", "ModelTerms": ".terms"}

__all__ = ["Arm", "ArmSpec", "ChamberSpec", "IKResult", "NodeKinematics", "ModelTerms",
           "SegmentSpec", "arm_from_section", "arm_spec_from_section", "load_arm",
           "rigid_inverse", "rotation_rpy"]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib
        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
