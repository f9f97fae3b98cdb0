"""Emulated motion capture: noisy SE(3) poses of each segment's rigid body in the world frame.

A frame is captured at time ``t`` from the true configuration; it reaches the estimator
``latency_s`` later, each rigid body may be dropped independently with
``drop_probability``, positions get isotropic Gaussian noise (m) and orientations a small
random rotation (rotation vector with Gaussian components, rad), applied on the right (in the
body frame). All randomness comes from the generator passed in, so a seeded run is
reproducible: per frame, position noise ``(n_segments, 3)``, then rotation vectors
``(n_segments, 3)``, then one uniform per body for the drops, each only when enabled. The
noise is composed onto the poses by one kernel call (``mocap_kernels.perturb_poses``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import Arm
from ..params import ParamSpec, parse_params
from .mocap_kernels import perturb_poses

_NONE = np.empty((0, 3))

PARAMS = (
    ParamSpec("rate_hz", "float", 100.0, "mocap frame rate, Hz", low=1.0, high=2000.0),
    ParamSpec("position_noise_m", "float", 0.0, "std of the position noise per axis, m",
              low=0.0, high=0.1),
    ParamSpec("rotation_noise_rad", "float", 0.0, "std of the rotation noise per axis, rad",
              low=0.0, high=0.5),
    ParamSpec("latency_s", "float", 0.0, "capture-to-delivery latency, s", low=0.0, high=1.0),
    ParamSpec("drop_probability", "float", 0.0, "probability that a rigid body is missing "
              "from a frame", low=0.0, high=0.9),
)


@dataclass(frozen=True)
class MocapFrame:
    """``stamp`` (capture time, s), ``poses (n_segments, 4, 4)`` in the mocap world frame,
    ``valid (n_segments,)`` false where the body was dropped (its pose is then meaningless)."""

    stamp: float
    poses: np.ndarray
    valid: np.ndarray


class MocapEmulator:
    """Noisy, lossy motion capture of an :class:`Arm` (the true one)."""

    def __init__(self, arm: Arm, params: dict | None = None) -> None:
        self.arm = arm
        p = parse_params(PARAMS, params or {}, prefix="plant.mocap.")
        self.rate_hz = p["rate_hz"]
        self.position_noise = p["position_noise_m"]
        self.rotation_noise = p["rotation_noise_rad"]
        self.latency = p["latency_s"]
        self.drop_probability = p["drop_probability"]
        self._all_valid = np.ones(len(arm.segments), dtype=bool)   # copied: np.ones costs 5x

    def capture(self, t: float, q: np.ndarray, rng: np.random.Generator | None) -> MocapFrame:
        arm = self.arm
        poses = arm.mocap_from_tip_frames(arm.forward_kinematics(q))
        nseg = poses.shape[0]
        if rng is None:
            return MocapFrame(float(t), poses, self._all_valid.copy())
        dp = w = _NONE
        if self.position_noise > 0.0:
            dp = rng.normal(scale=self.position_noise, size=(nseg, 3))
        if self.rotation_noise > 0.0:
            w = rng.normal(scale=self.rotation_noise, size=(nseg, 3))
        if dp is not w:                          # some noise to compose
            perturb_poses(poses, dp, w)
        if self.drop_probability > 0.0:
            valid = rng.random(nseg) >= self.drop_probability
        else:
            valid = self._all_valid.copy()
        return MocapFrame(float(t), poses, valid)
