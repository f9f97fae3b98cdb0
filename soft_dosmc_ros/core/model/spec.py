"""What an arm is made of, as plain data: segment and chamber specifications, the arm's frame
and gravity, and the coordinate names they imply (:func:`.loader.arm_spec_from_section`).

Nothing here imports a kernel (hence numba): a process that only needs the names of an
arm's coordinates (``reference_node``) or its layout reads this module and stays without
LLVM's 100 MB. :class:`~.arm.Arm` builds the model from an :class:`ArmSpec`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ChamberSpec:
    """Chamber layout of a pneumatically actuated segment (SI units)."""

    count: int
    radius_m: float
    azimuths_rad: np.ndarray
    area_m2: float
    p_max_pa: np.ndarray
    p_min_pa: np.ndarray


@dataclass(frozen=True)
class SegmentSpec:
    """One PCC segment. ``stiffness``/``damping`` are per coordinate, shape (k,)."""

    name: str
    length_m: float
    reference_radius_m: float
    mass_kg: float
    cross_section_radius_m: float
    extensible: bool
    stiffness: np.ndarray
    damping: np.ndarray
    actuation: str = "passive"                   # "direct" | "chambers" | "passive"
    tau_max: np.ndarray | None = None            # direct actuation limits, (k,)
    chambers: ChamberSpec | None = None
    rigid_body: str = ""
    marker_in_tip: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def k(self) -> int:
        return 3 if self.extensible else 2

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        suffix = ("dx", "dy", "dl")[: self.k]
        return tuple(f"{self.name}_{s}" for s in suffix)


@dataclass(frozen=True)
class ArmSpec:
    """The arguments of :class:`~.arm.Arm`: segments from base to tip, gravity in the base
    frame (m/s^2), the base pose in the mocap world and the quadrature order."""

    segments: tuple
    gravity_base: np.ndarray
    base_in_world: np.ndarray
    quadrature_points: int = 8

    @property
    def segment_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)

    def coordinate_names(self, segment_names=None) -> tuple[str, ...]:
        """Coordinates of the chosen segments (default all), in chain order, as
        ``Arm.subarm(segment_names).coordinate_names`` names them."""
        chosen = self.segments if segment_names is None else select_segments(self.segments,
                                                                               segment_names)
        return tuple(name for s in chosen for name in s.coordinate_names)


def select_segments(segments, names) -> tuple:
    """The segments named in ``names``, in chain order; ValueError naming the unknown ones
    (the one check behind ``Arm.subarm`` and ``ArmSpec.coordinate_names``)."""
    wanted = set(names)
    chosen = tuple(s for s in segments if s.name in wanted)
    missing = sorted(wanted - {s.name for s in chosen})
    if missing:
        raise ValueError(f"subarm: unknown segment(s) {missing}; the arm has "
                         f"{[s.name for s in segments]}")
    return chosen


def rotation_rpy(rpy) -> np.ndarray:
    """Rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` from roll, pitch, yaw in rad."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of homogeneous transforms ``(..., 4, 4)`` (rotation transposed)."""
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out
