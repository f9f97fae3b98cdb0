"""The arm model: Delta-parameterized PCC kinematics, inverse kinematics and dynamics."""
from .arm import Arm, ChamberSpec, IKResult, NodeKinematics, SegmentSpec, rigid_inverse, rotation_rpy
from .loader import arm_from_section, load_arm
from .terms import ModelTerms

__all__ = ["Arm", "ChamberSpec", "IKResult", "NodeKinematics", "ModelTerms", "SegmentSpec", "arm_from_section",
           "load_arm", "rigid_inverse", "rotation_rpy"]
