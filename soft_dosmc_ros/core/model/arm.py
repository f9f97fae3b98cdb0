"""A chain of Delta-parameterized PCC segments: kinematics, inverse kinematics, dynamics.

Dynamics from the distributed mass. Each segment's mass ``m`` is spread uniformly along the
arc fraction ``sigma`` (so an extensible segment keeps its mass as it stretches), and each
cross-section is a uniform disc of radius ``r`` perpendicular to the backbone. The kinetic
energy of a rigid disc depends only on its mass, centre and second moment, so

    T = 1/2 sum_k w_k |d/dt p_k|^2,

summed over Gauss-Legendre nodes ``sigma_k`` of every segment and over three *tracked vectors*
per node: the backbone point ``t`` (weight ``m w_k``) and the first two columns of the
cross-section rotation ``R e_x``, ``R e_y`` (weight ``m r^2/4 w_k``, the disc's in-plane
second moment). With ``J_k`` the Jacobian of a tracked vector,

    B = sum w J^T J,    C(q, qd) = sum w J^T dJ/dt,    C qd = sum w J^T (d2p/dt2 at qdd = 0),
    G = -sum m_k J_t^T g,

which is exactly the Christoffel-symbol ``C`` (so ``dB/dt - 2C`` is skew-symmetric). The
Jacobians and second derivatives are analytic (see :mod:`.pcc`) and propagated along the chain
by the product rule (:mod:`.kernels`); nothing is differentiated numerically.

This class is the validated API; the mathematics runs in numba kernels (:mod:`.pcc`,
:mod:`.kernels`, :mod:`.ik`), which it calls with :attr:`Arm.kernel_params`, the constant
arrays that describe the arm.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.polynomial.legendre import leggauss

from ..arrays import is_f64_vector
from ..errors import DimensionError
from . import ik as _ik
from . import kernels as _k
from .spec import (ChamberSpec, SegmentSpec, rigid_inverse, rotation_rpy,  # noqa: F401 (API)
                   select_segments)
from .terms import ModelTerms

_new_object = object.__new__

_TRACKED_ALL = [0, 1, 3]   # columns of the 4x4 transform: R e_x, R e_y, position


class NodeKinematics(NamedTuple):
    """Tracked vectors at the quadrature nodes of all segments, for one state.

    ``V (N, 3, c)`` the vectors (columns: ``R e_x``, ``R e_y``, position, or only the position
    when no segment has rotational inertia), ``J (N, n, 3, c)`` their Jacobians and
    ``acc (N, 3, c)`` their second time derivative at zero acceleration (``dJ/dt qd``).
    """

    V: np.ndarray
    J: np.ndarray
    acc: np.ndarray


class IKResult(NamedTuple):
    """``q`` (n,) and per-segment ``residual`` (n_segments,): the weighted pose misfit
    (position error relative to the segment length plus rotation error in rad, combined
    in quadrature). Zero on the PCC manifold."""

    q: np.ndarray
    residual: np.ndarray


class Arm:
    """A serial chain of PCC segments in the Delta parameterization.

    Parameters
    ----------
    segments : the segments from base to tip.
    gravity_base : (3,) gravitational acceleration in the arm base frame, m/s^2. The base
        frame has ``z`` along the straight backbone; ``[0, 0, 9.81]`` hangs the arm down.
    base_in_world : (4, 4) pose of the base frame in the motion-capture world frame.
    quadrature_points : Gauss-Legendre nodes per segment for the mass integrals.
    """

    def __init__(self, segments: list[SegmentSpec], *, gravity_base, base_in_world=None,
                 quadrature_points: int = 8) -> None:
        if not segments:
            raise ValueError("arm.segments: expected at least one segment, got none")
        self.segments = tuple(segments)
        self.gravity_base = np.asarray(gravity_base, dtype=float).reshape(3)
        self.base_in_world = np.eye(4) if base_in_world is None else np.asarray(base_in_world, float)
        self.segment_names = tuple(s.name for s in segments)
        names: list[str] = []
        slices = []
        for seg in segments:
            slices.append(slice(len(names), len(names) + seg.k))
            names.extend(seg.coordinate_names)
        self.coordinate_names = tuple(names)
        self.slices = tuple(slices)
        self.n = len(names)
        self.K = np.concatenate([s.stiffness for s in segments])
        self.D = np.concatenate([s.damping for s in segments])
        self._setup_quadrature(quadrature_points)
        self._actuation = None
        self._mocap_const = None

    # ------------------------------------------------------------------ setup
    def _setup_quadrature(self, n_points: int) -> None:
        x, w = leggauss(n_points)
        self._sigma = (x + 1.0) / 2.0
        self._nq = n_points
        gw = w / 2.0
        rot = any(s.cross_section_radius_m > 0 for s in self.segments)
        self._cols = _TRACKED_ALL if rot else [3]
        weights = np.zeros((len(self.segments), n_points, 3))
        for i, seg in enumerate(self.segments):
            inertia = seg.mass_kg * seg.cross_section_radius_m ** 2 / 4.0  # disc, in-plane
            weights[i, :, 0] = weights[i, :, 1] = gw * inertia
            weights[i, :, 2] = gw * seg.mass_kg
        seg_int = np.array([[sl.start, seg.k, 0] for sl, seg in zip(self.slices, self.segments)],
                           dtype=np.int64)
        seg_f = np.array([[seg.length_m, seg.reference_radius_m] for seg in self.segments])
        self._seg_int, self._seg_f = seg_int, seg_f
        # K and D are shared, not copied: a change of arm.K / arm.D in place reaches the kernels
        self.kernel_params = (seg_int, seg_f, np.ascontiguousarray(self._sigma), weights,
                              np.ascontiguousarray(self.gravity_base), self.K, self.D,
                              1 if rot else 0)
        """The arrays that describe this arm to the kernels (:mod:`.kernels`)."""

    @property
    def actuation(self):
        """The :class:`~soft_dosmc_ros.core.actuation.ActuatorMap` of this arm."""
        if self._actuation is None:
            from ..actuation import actuator_map_for_arm
            self._actuation = actuator_map_for_arm(self)
        return self._actuation

    @property
    def A(self) -> np.ndarray:
        """(n, m) constant actuation matrix: actuator inputs -> generalized forces."""
        return self.actuation.A

    def subarm(self, segment_names) -> "Arm":
        """A standalone arm of some segments (e.g. the actuated one of the experiment), with
        the same base frame and gravity. Coordinate names are kept."""
        chosen = list(select_segments(self.segments, segment_names))
        return Arm(chosen, gravity_base=self.gravity_base, base_in_world=self.base_in_world,
                   quadrature_points=self._nq)

    def _check(self, name: str, value, batch: bool = False) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape[-1:] != (self.n,) or (not batch and arr.ndim != 1):
            raise DimensionError(f"{name}: expected shape ({'M, ' if batch else ''}{self.n},), "
                                 f"got {arr.shape}")
        return arr

    # ------------------------------------------------------------------ kinematics
    def frames(self, q, sigma) -> np.ndarray:
        """Backbone frames at arc fractions ``sigma`` (m,) of every segment, in the base frame:
        shape ``(..., n_segments, m, 4, 4)``. Use it to draw the arm."""
        q = self._check("q", q, batch=True)
        sigma = np.ascontiguousarray(np.atleast_1d(np.asarray(sigma, dtype=float)).reshape(-1))
        flat = np.ascontiguousarray(q.reshape(-1, self.n))
        out = np.empty((flat.shape[0], len(self.segments), sigma.size, 4, 4))
        _k.frames(self.kernel_params, flat, sigma, out)
        return out.reshape(q.shape[:-1] + out.shape[1:])

    def forward_kinematics(self, q) -> np.ndarray:
        """Tip frame of every segment in the base frame: ``(..., n_segments, 4, 4)``."""
        return self.frames(q, _TIP)[..., 0, :, :]

    def backbone_points(self, q, points_per_segment: int = 20) -> np.ndarray:
        """Backbone positions from base to tip, shape ``(n_segments * m + 1, 3)``."""
        sigma = np.linspace(0.0, 1.0, points_per_segment + 1)[1:]
        F = self.frames(self._check("q", q), sigma)
        return np.concatenate([np.zeros((1, 3)), F[..., :3, 3].reshape(-1, 3)])

    def inverse_kinematics(self, tip_frames, *, iterations: int = 1, q_prev=None) -> IKResult:
        """Configuration from measured tip frames ``(n_segments, 4, 4)`` in the base frame.

        Each segment is solved in the *measured* frame of the previous tip
        (``T_{i-1}^-1 T_i``), which keeps model errors of one segment out of the next. A
        closed-form start (bending from the rotation, length by least squares on the
        position) is refined by ``iterations`` Gauss-Newton steps on the weighted pose misfit,
        so a pose off the PCC manifold yields the least-squares consistent ``q``.
        Past half a turn (bending angle pi) the same pose is also reached by bending the
        other way by ``2 pi - theta``; without ``q_prev`` the solver returns the branch with
        ``theta <= pi``, with ``q_prev`` (the last estimate, for tracking through pi) the branch
        closer to it (considered for a segment whose previous estimate bent past a quarter
        turn). See :mod:`.ik`.
        """
        T = np.asarray(tip_frames, dtype=float)
        nseg = len(self.segments)
        if T.shape != (nseg, 4, 4):
            raise DimensionError(f"tip_frames: expected shape ({nseg}, 4, 4), got {T.shape}")
        q = np.empty(self.n)
        residual = np.empty(nseg)
        if q_prev is None:
            _ik.inverse_kinematics(self._seg_int, self._seg_f, np.ascontiguousarray(T),
                                   int(iterations), q, False, q, residual)
        else:
            prev = np.ascontiguousarray(self._check("q_prev", q_prev))
            _ik.inverse_kinematics(self._seg_int, self._seg_f, np.ascontiguousarray(T),
                                   int(iterations), prev, True, q, residual)
        return IKResult(q, residual)

    def inverse_kinematics_from_mocap(self, poses_world, *, iterations: int = 1,
                                      q_prev=None) -> IKResult:
        """:meth:`tip_frames_from_mocap` then :meth:`inverse_kinematics` in one kernel call
        (the per-frame path of the motion capture)."""
        P = np.asarray(poses_world, dtype=float)
        nseg = len(self.segments)
        if P.shape != (nseg, 4, 4):
            raise DimensionError(f"poses_world: expected shape ({nseg}, 4, 4), got {P.shape}")
        world_to_base, _, marker_inv = self._mocap_constants()
        q = np.empty(self.n)
        residual = np.empty(nseg)
        has_prev = q_prev is not None
        prev = np.ascontiguousarray(self._check("q_prev", q_prev)) if has_prev else q
        _ik.mocap_inverse_kinematics(self._seg_int, self._seg_f, world_to_base, marker_inv,
                                     np.ascontiguousarray(P), int(iterations), prev, has_prev,
                                     q, residual)
        return IKResult(q, residual)

    # --------------------------------------------------------------- mocap frames
    def _mocap_constants(self) -> tuple:
        """``(world_to_base, markers, markers^-1)``, computed on first use: the base pose and
        the marker offsets are fixed, and these conversions run on every mocap frame."""
        if self._mocap_const is None:
            marker = np.stack([s.marker_in_tip for s in self.segments])
            self._mocap_const = (np.ascontiguousarray(rigid_inverse(self.base_in_world)),
                                 marker, np.ascontiguousarray(rigid_inverse(marker)))
        return self._mocap_const

    def tip_frames_from_mocap(self, poses_world) -> np.ndarray:
        """Rigid-body poses in the mocap world ``(n_segments, 4, 4)`` -> tip frames in the base."""
        P = np.asarray(poses_world, dtype=float)
        world_to_base, _, marker_inv = self._mocap_constants()
        return world_to_base @ P @ marker_inv

    def mocap_from_tip_frames(self, tip_frames) -> np.ndarray:
        """Inverse of :meth:`tip_frames_from_mocap` (used by the emulated motion capture)."""
        _, marker, _ = self._mocap_constants()
        return self.base_in_world @ np.asarray(tip_frames, dtype=float) @ marker

    # ------------------------------------------------------------------ dynamics
    def node_kinematics(self, q, qd) -> NodeKinematics:
        """Tracked vectors, Jacobians and velocity-product accelerations at the nodes."""
        q = np.ascontiguousarray(self._check("q", q))
        qd = np.ascontiguousarray(self._check("qd", qd))
        N = len(self.segments) * self._nq
        T = np.empty((N, 3, 4))
        dT = np.empty((self.n, N, 3, 4))
        Tdd = np.empty((N, 3, 4))
        _k.node_kinematics(self.kernel_params, q, qd, T, dT, Tdd)
        cols = self._cols
        return NodeKinematics(T[..., cols], dT[..., cols].swapaxes(0, 1), Tdd[..., cols])

    def dynamics_batch(self, q, qd):
        """``B (M, n, n)``, ``Cqd (M, n)``, ``G (M, n)`` for a batch of states ``(M, n)``
        (one kernel call, parallel over the states)."""
        q = np.ascontiguousarray(self._check("q", q, batch=True).reshape(-1, self.n))
        qd = np.ascontiguousarray(self._check("qd", qd, batch=True).reshape(-1, self.n))
        if q.shape != qd.shape:
            raise DimensionError(f"qd: expected shape {q.shape} like q, got {qd.shape}")
        M = q.shape[0]
        B = np.empty((M, self.n, self.n))
        Cqd = np.empty((M, self.n))
        G = np.empty((M, self.n))
        batch = _k.dynamics_batch if M >= _PARALLEL_FROM else _k.dynamics_serial
        batch(self.kernel_params, q, qd, B, Cqd, G)
        return B, Cqd, G

    def terms_batch(self, q, qd) -> tuple:
        """``B, Cqd, G, Kq, Dqd, F`` for a batch of states ``(M, n)`` in one parallel kernel
        call. Raises ``numpy.linalg.LinAlgError`` naming the first state whose inertia is not
        positive definite."""
        q = np.ascontiguousarray(self._check("q", q, batch=True).reshape(-1, self.n))
        qd = np.ascontiguousarray(self._check("qd", qd, batch=True).reshape(-1, self.n))
        if q.shape != qd.shape:
            raise DimensionError(f"qd: expected shape {q.shape} like q, got {qd.shape}")
        M, n = q.shape
        out = (np.empty((M, n, n)),) + tuple(np.empty((M, n)) for _ in range(5))
        ok = np.empty(M, dtype=np.bool_)
        if M >= _PARALLEL_FROM:
            _k.terms_batch(self.kernel_params, q, qd, *out, ok)
        else:
            for i in range(M):
                ok[i] = _k.terms(self.kernel_params, q[i], qd[i], *(a[i] for a in out))
        if not ok.all():
            bad = int(np.flatnonzero(~ok)[0])
            raise np.linalg.LinAlgError(f"terms_batch: inertia not positive definite at state "
                                        f"{bad} (q={q[bad].tolist()})")
        return out

    def terms(self, q, qd) -> ModelTerms:
        """All terms of (1) and the drift ``F`` of (3) at one state (one kernel call, one
        Cholesky solve, no inverse). Raises ``numpy.linalg.LinAlgError`` when the inertia is
        not positive definite (e.g. a non-finite state)."""
        n = self.n
        # a float64 vector of length n passes without _check's asarray and shape tuple (the
        # per-tick path of the controller and observer nodes); anything else goes through it
        if not is_f64_vector(q, n):
            q = self._check("q", q)
        if not is_f64_vector(qd, n):
            qd = self._check("qd", qd)
        q = np.ascontiguousarray(q)
        qd = np.ascontiguousarray(qd)
        # one allocation for all six results (rows of one block, each C-contiguous)
        block = np.empty((n + 5, n))
        B = block[:n]
        Cqd = block[n]
        G = block[n + 1]
        Kq = block[n + 2]
        Dqd = block[n + 3]
        F = block[n + 4]
        if not _k.terms(self.kernel_params, q, qd, B, Cqd, G, Kq, Dqd, F):
            raise np.linalg.LinAlgError(f"inertia not positive definite at q={q.tolist()}")
        # ModelTerms(B=..., ...) without the frozen __init__'s object.__setattr__ per field
        terms = _new_object(ModelTerms)
        terms.__dict__.update(B=B, Cqd=Cqd, G=G, Kq=Kq, Dqd=Dqd, F=F)
        return terms

    def accelerations(self, q, qd, tau_q) -> np.ndarray:
        """``qdd = B^-1 (tau_q - C qd - G - K q - D qd)`` with one solve (one kernel call).
        Raises ``numpy.linalg.LinAlgError`` when the inertia is not positive definite."""
        q = np.ascontiguousarray(q, dtype=float)
        qd = np.ascontiguousarray(qd, dtype=float)
        tau_q = np.ascontiguousarray(tau_q, dtype=float)
        n = self.n
        if q.shape != (n,) or qd.shape != (n,) or tau_q.shape != (n,):
            for name, v in (("q", q), ("qd", qd), ("tau_q", tau_q)):
                self._check(name, v)
        qdd = np.empty(n)
        if not _k.accelerations(self.kernel_params, q, qd, tau_q, qdd):
            raise np.linalg.LinAlgError(f"inertia not positive definite at q={q.tolist()}")
        return qdd

    def F(self, q, qd) -> np.ndarray:
        """Drift of the state form (3): ``-B^-1 (C qd + G + K q + D qd)``."""
        return self.terms(q, qd).F

    def forward_dynamics(self, q, qd, tau_q) -> np.ndarray:
        """``qdd`` under generalized forces ``tau_q`` (n,)."""
        return self.accelerations(self._check("q", q), self._check("qd", qd),
                                  self._check("tau_q", tau_q))

    def mass_matrix(self, q) -> np.ndarray:
        q = self._check("q", q)
        return self.dynamics_batch(q[None], np.zeros((1, self.n)))[0][0]

    def gravity(self, q) -> np.ndarray:
        q = self._check("q", q)
        return self.dynamics_batch(q[None], np.zeros((1, self.n)))[2][0]

    def coriolis_matrix(self, q, qd) -> np.ndarray:
        """The Christoffel-symbol ``C(q, qd)`` (n, n); ``C qd`` equals ``terms().Cqd``."""
        q = np.ascontiguousarray(self._check("q", q))
        qd = np.ascontiguousarray(self._check("qd", qd))
        C = np.empty((self.n, self.n))
        _k.coriolis(self.kernel_params, q, qd, C)
        return C

    def dynamics(self, q, qd) -> dict:
        """``B, C, G, K, D, A`` of equation (1) as a dict (``K``, ``D`` diagonal matrices)."""
        terms = self.terms(q, qd)
        return {"B": terms.B, "C": self.coriolis_matrix(q, qd), "G": terms.G,
                "K": np.diag(self.K), "D": np.diag(self.D), "A": self.A}

    def gravitational_energy(self, q) -> np.ndarray:
        """Potential of gravity ``-sum m g . p`` (J); batched over leading axes of ``q``."""
        q = np.asarray(q, dtype=float)
        flat = np.ascontiguousarray(q.reshape(-1, self.n))
        U = np.empty(flat.shape[0])
        _k.gravitational_energy(self.kernel_params, flat, U)
        return U.reshape(q.shape[:-1])

    def energy(self, q, qd) -> float:
        """Total mechanical energy: kinetic + gravitational + elastic (J)."""
        q = self._check("q", q)
        qd = self._check("qd", qd)
        B = self.mass_matrix(q)
        return float(0.5 * qd @ B @ qd + self.gravitational_energy(q) + 0.5 * q @ (self.K * q))


_TIP = np.ones(1)
#: Batches at least this large run on numba's worker threads; smaller ones on the caller's
#: thread (waking the workers costs tens of microseconds, more than a few states).
_PARALLEL_FROM = 32
