"""Drawing the arm: sampling its shape, chambers and frames for markers, TF and figures.

No ROS here (``nodes/shape_viz_node.py`` turns these arrays into messages, ``cli/render.py``
into matplotlib figures). The geometry is the model's own: every point comes from
:meth:`Arm.frames <soft_dosmc_ros.core.model.arm.Arm.frames>`, one kernel call per
configuration or per batch of configurations.
"""
from .shapes import (ArmShapes, ChamberSite, compose_configuration, pressure_rgba,
                     relative_tip_transforms)

__all__ = ["ArmShapes", "ChamberSite", "compose_configuration", "pressure_rgba",
           "relative_tip_transforms"]
