"""Motion-capture frames to configuration and velocity: the work of ``ik_node``.

Each frame holds one rigid-body pose per segment in the mocap world frame. They are moved to
the arm base, stripped of the marker offsets, turned into ``q`` by the arm's inverse
kinematics (each segment in the measured frame of the previous tip) and differentiated by the
velocity estimator with the true time between frames, so dropped frames widen ``dt`` instead
of corrupting ``qd``.
"""
from __future__ import annotations

from typing import Any, NamedTuple, Optional

import numpy as np

from ..arrays import all_finite
from ..model import Arm
from .velocity import make_velocity_estimator


class ConfigurationEstimate(NamedTuple):
    """``stamp`` (s), ``q`` and ``qd`` (n,), and the IK ``residual`` per segment."""

    stamp: float
    q: np.ndarray
    qd: np.ndarray
    residual: np.ndarray


class EstimatorState(NamedTuple):
    """What :meth:`ConfigurationEstimator.update` carries from frame to frame (a new one per
    frame: a tuple, the cheapest immutable record on the per-frame path)."""

    velocity: Any = None
    stamp: Optional[float] = None
    rejected: int = 0
    q: Optional[np.ndarray] = None         # last estimate: keeps IK on its branch past pi


class ConfigurationEstimator:
    """IK plus velocity estimation, with explicit state.

    ``update(state, stamp, poses_world, valid)`` returns ``(estimate or None, state)``; None
    when the frame is incomplete (a body missing, a non-finite pose, time not advancing), in
    which case the state is unchanged apart from a rejection count.
    """

    def __init__(self, arm: Arm, velocity: dict | None = None, ik_iterations: int = 1) -> None:
        self.arm = arm
        params = dict(velocity or {})
        kind = params.pop("kind", "kalman")
        self.velocity = make_velocity_estimator(kind, **params)
        self.ik_iterations = int(ik_iterations)

    def initial_state(self) -> EstimatorState:
        return EstimatorState()

    def update(self, state: EstimatorState, stamp: float, poses_world: np.ndarray,
               valid: np.ndarray | None = None):
        poses_world = np.asarray(poses_world, dtype=float)
        complete = (valid is None or bool(np.all(valid))) and all_finite(poses_world)
        if not complete or (state.stamp is not None and not stamp > state.stamp):
            return None, EstimatorState(state.velocity, state.stamp, state.rejected + 1, state.q)
        ik = self.arm.inverse_kinematics_from_mocap(poses_world, iterations=self.ik_iterations,
                                                    q_prev=state.q)
        if state.velocity is None:
            vstate = self.velocity.initial_state(ik.q)
            qd = np.zeros(self.arm.n)
        else:
            qd, vstate = self.velocity.update(state.velocity, ik.q, stamp - state.stamp)
        estimate = ConfigurationEstimate(float(stamp), ik.q, np.asarray(qd, dtype=float),
                                         ik.residual)
        return estimate, EstimatorState(vstate, float(stamp), state.rejected, ik.q)
