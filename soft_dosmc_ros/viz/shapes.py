"""Shape samples of a PCC arm for drawing: backbones, tip frames, chamber sites, colours.

All positions are in the arm's base frame (m), as :meth:`Arm.frames` returns them; the base
pose in the mocap world is ``arm.base_in_world`` and is applied by whoever draws (TF in the
node, one matrix product in the figures).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.errors import DimensionError
from ..core.model.spec import rigid_inverse   # no kernel: the bag tools stay without numba


@dataclass(frozen=True)
class ChamberSite:
    """One chamber drawn on its segment: ``segment`` index, ``actuator`` index into the
    pressure command of the full arm, ``offset`` (4,) homogeneous point in the cross-section
    frame (chamber radius at the chamber's azimuth), ``p_max_pa`` its upper limit."""

    segment: int
    actuator: int
    offset: np.ndarray
    p_max_pa: float


class ArmShapes:
    """What to draw of ``arm`` for a configuration ``q`` (n,) or a batch ``(K, n)``.

    ``points_per_segment`` arc samples per segment (plus its start point, shared with the
    previous segment's tip); chambers are drawn at arc fraction ``chamber_fraction`` of their
    segment. One :meth:`sample` is one call of the model's frame kernel.
    """

    def __init__(self, arm, points_per_segment: int = 16, chamber_fraction: float = 0.5) -> None:
        if int(points_per_segment) < 1:
            raise ValueError(f"points_per_segment: expected a positive integer, got "
                             f"{points_per_segment!r}")
        if not 0.0 <= float(chamber_fraction) <= 1.0:
            raise ValueError(f"chamber_fraction: expected a value in [0, 1], got "
                             f"{chamber_fraction!r}")
        self.arm = arm
        self.sigma = np.linspace(0.0, 1.0, int(points_per_segment) + 1)
        self._all_sigma = np.append(self.sigma, float(chamber_fraction))
        self.chambers: tuple[ChamberSite, ...] = tuple(self._chamber_sites())
        self.n_actuators = int(arm.actuation.A.shape[1])

    def _chamber_sites(self):
        placements = self.arm.actuation.placements
        for i, seg in enumerate(self.arm.segments):
            if seg.actuation != "chambers" or seg.chambers is None:
                continue
            spec = seg.chambers
            actuators = placements[i].actuators
            for k, azimuth in enumerate(np.asarray(spec.azimuths_rad, float)):
                offset = np.array([spec.radius_m * np.cos(azimuth),
                                   spec.radius_m * np.sin(azimuth), 0.0, 1.0])
                yield ChamberSite(i, int(actuators[k]), offset, float(spec.p_max_pa[k]))

    @property
    def n_segments(self) -> int:
        return len(self.arm.segments)

    def sample(self, q) -> "ShapeSample":
        """Backbones, tip frames and chamber positions of ``q`` ((n,) or (K, n))."""
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (self.arm.n,):
            raise DimensionError(f"q: expected shape (..., {self.arm.n}), got {q.shape}")
        F = self.arm.frames(q, self._all_sigma)            # (..., S, m + 2, 4, 4)
        m = self.sigma.size
        backbone = F[..., :m, :3, 3]                        # (..., S, m, 3)
        tips = F[..., m - 1, :, :]                          # (..., S, 4, 4)
        if self.chambers:
            segs = np.array([c.segment for c in self.chambers])
            offsets = np.stack([c.offset for c in self.chambers])       # (C, 4)
            frames = F[..., segs, m, :, :]                               # (..., C, 4, 4)
            chambers = np.einsum("...cij,cj->...ci", frames, offsets)[..., :3]
        else:
            chambers = np.zeros(q.shape[:-1] + (0, 3))
        return ShapeSample(backbone, tips, chambers)

    def chamber_pressures(self, pressures) -> np.ndarray:
        """The pressures (Pa) of the drawn chambers, from a command of the full arm (m,)."""
        p = np.asarray(pressures, dtype=float)
        if p.shape[-1:] != (self.n_actuators,):
            raise DimensionError(f"pressures: expected {self.n_actuators} values (one per "
                                 f"actuator of the arm), got shape {p.shape}")
        return p[..., [c.actuator for c in self.chambers]]

    @property
    def chamber_limits(self) -> np.ndarray:
        return np.array([c.p_max_pa for c in self.chambers])


@dataclass(frozen=True)
class ShapeSample:
    """``backbone (..., S, m, 3)`` arc points of each segment from its start to its tip,
    ``tips (..., S, 4, 4)`` tip frames, ``chambers (..., C, 3)`` chamber marker positions; all
    in the base frame."""

    backbone: np.ndarray
    tips: np.ndarray
    chambers: np.ndarray


def compose_configuration(q_full, names: Sequence[str], sub_names: Sequence[str],
                          sub_values) -> np.ndarray:
    """``q_full`` (..., n) with the coordinates ``sub_names`` replaced by ``sub_values``
    (..., k): the reference shape of an arm whose controller sees only some coordinates
    (the others keep the estimate)."""
    names = list(names)
    missing = [n for n in sub_names if n not in names]
    if missing:
        raise ValueError(f"coordinates {missing} are not coordinates of the arm {names}")
    out = np.array(q_full, dtype=float, copy=True)
    out[..., [names.index(n) for n in sub_names]] = np.asarray(sub_values, dtype=float)
    return out


def relative_tip_transforms(tips) -> np.ndarray:
    """Tip frames in the base ``(S, 4, 4)`` -> each tip in its parent (base, then the
    previous tip): ``T_0``, ``T_0^-1 T_1``, ... (the TF chain base -> tip1 -> tip2)."""
    tips = np.asarray(tips, dtype=float)
    out = tips.copy()
    if tips.shape[0] > 1:
        out[1:] = rigid_inverse(tips[:-1]) @ tips[1:]
    return out


# pressure colour map: 0 -> blue, half -> yellow, p_max -> red (RGB at the three stops)
_STOPS = np.array([[0.15, 0.35, 0.95], [0.98, 0.85, 0.15], [0.90, 0.10, 0.10]])


def pressure_rgba(pressures, p_max, alpha: float = 1.0) -> np.ndarray:
    """RGBA (..., 4) of pressures between 0 and their limits ``p_max`` (clipped)."""
    p_max = np.asarray(p_max, dtype=float)
    frac = np.clip(np.asarray(pressures, dtype=float) / np.where(p_max > 0, p_max, 1.0), 0.0, 1.0)
    x = frac * 2.0
    low = np.minimum(x, 1.0)[..., None]
    high = np.maximum(x - 1.0, 0.0)[..., None]
    rgb = np.where(x[..., None] <= 1.0, _STOPS[0] + low * (_STOPS[1] - _STOPS[0]),
                   _STOPS[1] + high * (_STOPS[2] - _STOPS[1]))
    return np.concatenate([rgb, np.full(rgb.shape[:-1] + (1,), float(alpha))], axis=-1)
