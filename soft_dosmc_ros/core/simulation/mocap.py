"""Emulated motion capture: noisy SE(3) poses of each segment's rigid body in the world frame.

A frame is captured at time ``t`` from the true configuration; it reaches the estimator
``latency_s`` later, each rigid body may be dropped independently with
``drop_probability``, positions get isotropic Gaussian noise (m) and orientations a small
random rotation (rotation vector with Gaussian components, rad). All randomness comes from
the generator passed in, so a seeded run is reproducible.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import Arm
from ..params import ParamSpec, parse_params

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


def _rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for rotation vectors ``(..., 3)``."""
    theta = np.linalg.norm(w, axis=-1, keepdims=True)
    safe = np.where(theta > 1e-12, theta, 1.0)
    k = w / safe
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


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

    def capture(self, t: float, q: np.ndarray, rng: np.random.Generator | None) -> MocapFrame:
        poses = self.arm.mocap_from_tip_frames(self.arm.forward_kinematics(q))
        nseg = poses.shape[0]
        valid = np.ones(nseg, dtype=bool)
        if rng is not None:
            if self.position_noise > 0.0:
                poses[:, :3, 3] += rng.normal(scale=self.position_noise, size=(nseg, 3))
            if self.rotation_noise > 0.0:
                w = rng.normal(scale=self.rotation_noise, size=(nseg, 3))
                poses[:, :3, :3] = poses[:, :3, :3] @ _rotation_from_vector(w)
            if self.drop_probability > 0.0:
                valid = rng.random(nseg) >= self.drop_probability
        return MocapFrame(float(t), poses, valid)
