"""Build an :class:`~.arm.Arm` from YAML or a mapping (a ROS 2 parameter file works unchanged).

Layout (nested mappings become dotted ROS parameter names; no lists of mappings)::

    arm:
      segments: ["seg1", "seg2"]
      gravity_world_m_s2: [0.0, 0.0, -9.81]
      base:                                  # base frame in the motion-capture world frame
        translation_m: [0.0, 0.0, 1.5]
        rotation_rpy_rad: [3.141592653589793, 0.0, 0.0]   # z down: hangs at q = 0
      quadrature_points: 8
      seg1:
        length_m: 1.0
        reference_radius_m: 1.0              # d of the Delta parameterization
        mass_kg: 0.3
        cross_section_radius_m: 0.0          # 0: line mass, no rotational inertia
        extensible: true
        stiffness: [1.0, 1.0, 1.0]           # per coordinate (Dx, Dy[, dL])
        damping: [0.1, 0.1, 0.1]
        actuation: "direct"                  # direct | chambers | passive
        tau_max: [10.0, 10.0, 15.0]          # direct: |tau| <= tau_max per coordinate
        chambers:                            # chambers: pressure-driven
          count: 4
          radius_m: 0.0135
          first_azimuth_rad: 0.0             # evenly spaced from here, or list them:
          # azimuths_rad: [1.5707963267948966, -1.5707963267948966, 3.141592653589793, 0.0]
          area_m2: 0.00021
          p_max_bar: [0.55, 0.55, 0.45, 0.45]
        mocap:
          rigid_body: "seg1_tip"
          offset_m: [0.0, 0.0, 0.0]          # rigid-body origin in the segment tip frame
          rotation_rpy_rad: [0.0, 0.0, 0.0]
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..config import Section, read_yaml, ros_parameters
from ..errors import ConfigError
from .spec import ArmSpec, ChamberSpec, SegmentSpec, rotation_rpy

BAR = 1.0e5


def _transform(section: Section) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = section.vector("translation_m", [0.0, 0.0, 0.0], size=3, broadcast=False)
    T[:3, :3] = rotation_rpy(section.vector("rotation_rpy_rad", [0.0, 0.0, 0.0], size=3,
                                            broadcast=False))
    section.finish()
    return T


def _chambers(section: Section) -> ChamberSpec:
    count = section.int("count", min=3, max=16)
    if section.has("azimuths_rad") and section.has("first_azimuth_rad"):
        raise ConfigError(f"{section.key('azimuths_rad')}: give either azimuths_rad or "
                          "first_azimuth_rad, not both")
    if section.has("azimuths_rad"):
        azimuths = section.vector("azimuths_rad", size=count, broadcast=False)
    else:
        first = section.float("first_azimuth_rad", 0.0)
        azimuths = first + 2.0 * np.pi * np.arange(count) / count
    spec = ChamberSpec(
        count=count,
        radius_m=section.float("radius_m", positive=True),
        azimuths_rad=azimuths,
        area_m2=section.float("area_m2", positive=True),
        p_max_pa=section.vector("p_max_bar", size=count, positive=True) * BAR,
        p_min_pa=section.vector("p_min_bar", 0.0, size=count, min=0.0) * BAR,
    )
    if np.any(spec.p_min_pa >= spec.p_max_pa):
        raise ConfigError(f"{section.key('p_min_bar')}: expected values below p_max_bar, got "
                          f"{(spec.p_min_pa / BAR).tolist()}")
    section.finish()
    return spec


def _segment(name: str, section: Section) -> SegmentSpec:
    extensible = section.bool("extensible")
    k = 3 if extensible else 2
    actuation = section.str("actuation", "passive", choices=("direct", "chambers", "passive"))
    tau_max = None
    chambers = None
    if actuation == "direct":
        tau_max = section.vector("tau_max", size=k, positive=True)
    elif section.has("tau_max"):
        raise ConfigError(f"{section.key('tau_max')}: only used with actuation 'direct', "
                          f"got actuation {actuation!r}")
    if actuation == "chambers":
        chambers = _chambers(section.section("chambers"))
    elif section.has("chambers"):
        raise ConfigError(f"{section.key('chambers')}: only used with actuation 'chambers', "
                          f"got actuation {actuation!r}")
    mocap = section.section("mocap", optional=True)
    rigid_body = mocap.str("rigid_body", name)
    marker = np.eye(4)
    marker[:3, 3] = mocap.vector("offset_m", [0.0, 0.0, 0.0], size=3, broadcast=False)
    marker[:3, :3] = rotation_rpy(mocap.vector("rotation_rpy_rad", [0.0, 0.0, 0.0], size=3,
                                               broadcast=False))
    mocap.finish()
    spec = SegmentSpec(
        name=name,
        length_m=section.float("length_m", positive=True),
        reference_radius_m=section.float("reference_radius_m", 1.0, positive=True),
        mass_kg=section.float("mass_kg", positive=True),
        cross_section_radius_m=section.float("cross_section_radius_m", 0.0, min=0.0),
        extensible=extensible,
        stiffness=section.vector("stiffness", size=k, min=0.0),
        damping=section.vector("damping", size=k, min=0.0),
        actuation=actuation,
        tau_max=tau_max,
        chambers=chambers,
        rigid_body=rigid_body,
        marker_in_tip=marker,
    )
    section.finish()
    return spec


def arm_from_section(section: Section, *, scale: Mapping[str, float] | None = None) -> "Arm":
    """Build an arm from the ``arm`` section. ``scale`` multiplies physical parameters
    (keys ``mass``, ``stiffness``, ``damping``, ``length``) to make a perturbed "true" plant."""
    from .arm import Arm

    spec = arm_spec_from_section(section, scale=scale)
    return Arm(list(spec.segments), gravity_base=spec.gravity_base,
               base_in_world=spec.base_in_world, quadrature_points=spec.quadrature_points)


def arm_spec_from_section(section: Section, *,
                          scale: Mapping[str, float] | None = None) -> ArmSpec:
    """The validated ``arm`` section as an :class:`~.spec.ArmSpec`, without building the
    model (no kernel, no numba): what :func:`arm_from_section` builds the arm from."""
    names = section.str_list("segments")
    if not names:
        raise ConfigError(f"{section.key('segments')}: expected at least one segment name, got []")
    if len(set(names)) != len(names):
        raise ConfigError(f"{section.key('segments')}: segment names must be unique, got {names}")
    g_world = section.vector("gravity_world_m_s2", [0.0, 0.0, -9.81], size=3, broadcast=False)
    base = _transform(section.section("base", optional=True))
    n_quad = section.int("quadrature_points", 8, min=2, max=32)
    segments = [_segment(name, section.section(name)) for name in names]
    section.finish()
    if scale:
        segments = [_scaled(s, scale) for s in segments]
    gravity_base = base[:3, :3].T @ g_world
    return ArmSpec(tuple(segments), gravity_base=gravity_base, base_in_world=base,
                   quadrature_points=n_quad)


def _scaled(seg: SegmentSpec, scale: Mapping[str, float]) -> SegmentSpec:
    from dataclasses import replace
    return replace(seg,
                   mass_kg=seg.mass_kg * scale.get("mass", 1.0),
                   stiffness=seg.stiffness * scale.get("stiffness", 1.0),
                   damping=seg.damping * scale.get("damping", 1.0),
                   length_m=seg.length_m * scale.get("length", 1.0))


def load_arm(source, *, key: str = "arm", node_name: str | None = None) -> "Arm":
    """An :class:`Arm` from a YAML path or a mapping.

    ``source`` may be a full ROS 2 parameter file (``/**: ros__parameters: arm: ...``), a
    mapping holding an ``arm`` key, or the arm mapping itself (it has ``segments``).
    """
    if isinstance(source, (str, Path)):
        document = read_yaml(source)
    elif isinstance(source, Mapping):
        document = dict(source)
    else:
        raise ConfigError(f"load_arm: expected a path or a mapping, got {type(source).__name__}")
    params = ros_parameters(document, node_name)
    if "segments" in params:
        return arm_from_section(Section(params, key))
    if key not in params:
        raise ConfigError(f"{key}: required key is missing (got keys {sorted(params)})")
    return arm_from_section(Section(params[key], key))
