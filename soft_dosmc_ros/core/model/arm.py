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
by the product rule; nothing is differentiated numerically.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.polynomial.legendre import leggauss

from ..errors import DimensionError
from .pcc import _scale13, local_jets_first, local_jets_rates, local_transform
from .terms import ModelTerms, solve_square

_TRACKED_ALL = [0, 1, 3]   # columns of the 4x4 transform: R e_x, R e_y, position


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
        self._accel_memo = (None, None)      # see accelerations()

    # ------------------------------------------------------------------ setup
    def _setup_quadrature(self, n_points: int) -> None:
        x, w = leggauss(n_points)
        self._sigma = np.concatenate([(x + 1.0) / 2.0, [1.0]])   # last node = segment tip
        self._nq = n_points
        gw = w / 2.0
        tracked = _TRACKED_ALL if any(s.cross_section_radius_m > 0 for s in self.segments) else [3]
        self._cols = tracked
        # the position column alone (line masses) is a slice: views instead of gathered copies
        self._col_index = slice(3, 4) if tracked == [3] else tracked
        weights = []
        for seg in self.segments:
            rot = seg.mass_kg * seg.cross_section_radius_m ** 2 / 4.0
            per_col = {0: rot, 1: rot, 3: seg.mass_kg}
            weights.append(np.outer(gw, [per_col[c] for c in tracked]))
        self._w = np.concatenate(weights)                           # (N_total, n_cols)
        self._sqrt_w = np.sqrt(self._w)[:, None, :]                # for (..., N, 3, cols)
        pos = tracked.index(3)
        self._pos_col = pos
        mass_w = self._w[:, pos]
        self._grav_w = mass_w[:, None] * self.gravity_base[None, :]  # (N_total, 3)
        # -sqrt(w) g on the position column, zero on the rotation columns: (N*3*c,)
        grav = np.zeros((len(mass_w), 3, len(tracked)))
        grav[:, :, pos] = -np.sqrt(mass_w)[:, None] * self.gravity_base[None, :]
        self._grav_rhs = grav.reshape(-1)
        # Segments sharing extensibility are evaluated in one vectorised call.
        self._groups = []
        self._group_index = {}
        self._scale13 = {}
        self._tip_scale13 = {}
        for ext in (False, True):
            idx = [i for i, s in enumerate(self.segments) if s.extensible == ext]
            if idx:
                d_nodes = np.array([self.segments[i].reference_radius_m for i in idx])
                self._scale13[ext] = _scale13(np.broadcast_to(d_nodes[:, None],
                                                              (len(idx), n_points + 1)))
                self._group_index[ext] = np.concatenate(
                    [np.arange(self.slices[i].start, self.slices[i].stop) for i in idx])
                self._groups.append((ext, idx,
                                     np.array([self.segments[i].length_m for i in idx]),
                                     np.array([self.segments[i].reference_radius_m for i in idx])))
                # the same factors for the tips only (sigma = 1), for the inverse kinematics
                self._tip_scale13[ext] = _scale13(d_nodes)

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
        chosen = [s for s in self.segments if s.name in set(segment_names)]
        missing = set(segment_names) - {s.name for s in chosen}
        if missing:
            raise ValueError(f"subarm: unknown segment(s) {sorted(missing)}; "
                             f"the arm has {list(self.segment_names)}")
        return Arm(chosen, gravity_base=self.gravity_base, base_in_world=self.base_in_world,
                   quadrature_points=self._nq)

    def _check(self, name: str, value, batch: bool = False) -> np.ndarray:
        arr = np.asarray(value, dtype=float)
        if arr.shape[-1:] != (self.n,) or (not batch and arr.ndim != 1):
            raise DimensionError(f"{name}: expected shape ({'M, ' if batch else ''}{self.n},), "
                                 f"got {arr.shape}")
        return arr

    # ------------------------------------------------------------------ kinematics
    def _local_q(self, q: np.ndarray, i: int) -> tuple:
        seg = self.segments[i]
        sl = self.slices[i]
        dx, dy = q[..., sl.start], q[..., sl.start + 1]
        dl = q[..., sl.start + 2] if seg.extensible else np.zeros_like(dx)
        return dx, dy, dl, seg.length_m, seg.reference_radius_m

    def frames(self, q, sigma) -> np.ndarray:
        """Backbone frames at arc fractions ``sigma`` (m,) of every segment, in the base frame:
        shape ``(..., n_segments, m, 4, 4)``. Use it to draw the arm."""
        q = np.asarray(q, dtype=float)
        sigma = np.atleast_1d(np.asarray(sigma, dtype=float))
        X = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))
        out = []
        for i in range(len(self.segments)):
            dx, dy, dl, L0, d = self._local_q(q, i)
            Lloc = local_transform(dx[..., None], dy[..., None], dl[..., None], sigma, L0, d)
            out.append(X[..., None, :, :] @ Lloc)
            Ltip = local_transform(dx, dy, dl, 1.0, L0, d)
            X = X @ Ltip
        return np.stack(out, axis=-4)

    def forward_kinematics(self, q) -> np.ndarray:
        """Tip frame of every segment in the base frame: ``(..., n_segments, 4, 4)``.

        ``frames(q, [1.0])`` evaluates each segment's tip transform twice (once on the
        sigma axis for the output, once for the next segment's base); this evaluates it once,
        as the emulated mocap needs every frame. For one configuration the numbers are the
        same; for a batch they can differ from ``frames`` in the last bit (numpy sums the
        Taylor series by another kernel for the extra axis)."""
        q = self._check("q", q, batch=True)
        X = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4))
        out = []
        for i in range(len(self.segments)):
            dx, dy, dl, L0, d = self._local_q(q, i)
            Ltip = local_transform(dx, dy, dl, 1.0, L0, d)
            out.append((X[..., None, :, :] @ Ltip[..., None, :, :])[..., 0, :, :])
            X = X @ Ltip
        return np.stack(out, axis=-3)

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
        closer to it.
        """
        T = np.asarray(tip_frames, dtype=float)
        nseg = len(self.segments)
        if T.shape != (nseg, 4, 4):
            raise DimensionError(f"tip_frames: expected shape ({nseg}, 4, 4), got {T.shape}")
        prev = np.concatenate([np.eye(4)[None], T[:-1]])
        rel = rigid_inverse(prev) @ T
        q = np.zeros(self.n)
        residual = np.zeros(nseg)
        prev_q = None if q_prev is None else self._check("q_prev", q_prev)
        for ext, idx, L0, d in self._groups:
            hint = None if prev_q is None else prev_q[self._group_index[ext]].reshape(len(idx), -1)
            qi, ri = _local_ik(rel[idx], L0, d, ext, iterations, hint, self._tip_scale13[ext])
            for j, i in enumerate(idx):
                q[self.slices[i]] = qi[j]
                residual[i] = ri[j]
        return IKResult(q, residual)

    # --------------------------------------------------------------- mocap frames
    def _mocap_constants(self) -> tuple:
        """``(world_to_base, markers, markers^-1)``, computed on first use: the base pose and
        the marker offsets are fixed, and these conversions run on every mocap frame."""
        if self._mocap_const is None:
            marker = np.stack([s.marker_in_tip for s in self.segments])
            self._mocap_const = (rigid_inverse(self.base_in_world), marker,
                                 rigid_inverse(marker))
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
    def _chain(self, q: np.ndarray, qd: np.ndarray, jdot: bool = False):
        """Tracked vectors at the quadrature nodes for a batch ``q, qd`` of shape (M, n).

        Returns ``V (M, N, 3, c)``, ``J (M, N, n, 3, c)``, ``Acc (M, N, 3, c)`` (second time
        derivative at zero acceleration) and, if ``jdot``, ``Jd (M, N, n, 3, c)``.

        Along the chain the prefix ``X`` (tip of the previous segment), its partials ``dX``,
        and its first and second time derivatives ``Xd``, ``Xdd`` are composed with the local
        jets by the product rule. The left factors are stacked so that a segment costs three
        batched matrix products, and the tracked columns are picked once at the end.
        """
        M = q.shape[0]
        n, nq = self.n, self._nq
        n_nodes = nq * len(self.segments)
        T_all = np.empty((M, n_nodes, 4, 4))
        # Partials are stored coordinate-major, (M, n, N, 4, 4), so that the flattened
        # Jacobian used for B is a contiguous reshape.
        dT_all = np.zeros((M, n, n_nodes, 4, 4))
        Tdd_all = np.empty((M, n_nodes, 4, 4))
        Jd_all = np.zeros((M, n, n_nodes, 4, 4)) if jdot else None
        local = [None] * len(self.segments)
        last = len(self.segments) - 1
        for ext, idx, L0, d in self._groups:
            ql = q[:, self._group_index[ext]].reshape(M, len(idx), -1)
            qdl = qd[:, self._group_index[ext]].reshape(M, len(idx), -1)
            L, dL, dLd, Ld, Ldd = local_jets_rates(ql, qdl, self._sigma, L0, d, ext,
                                                   self._scale13[ext])
            for j, i in enumerate(idx):
                local[i] = (L[:, j], dL[:, j], dLd[:, j], Ld[:, j], Ldd[:, j])
        left = None        # stacked [X, dX_0 .. dX_{p-1}, Xdd, Xd] of the previous tip
        dXd = None         # time derivative of dX (only with jdot)
        p = 0
        for i, (L, dL, dLd, Ld, Ldd) in enumerate(local):
            k = dL.shape[2]
            nodes = slice(i * nq, (i + 1) * nq)
            sl = self.slices[i]
            if left is None:
                XL, own, Tdd, Td = L, dL, Ldd, Ld[:, nq]
                prior = None
            else:
                T = left[:, None] @ L[:, :, None]                 # (M, N+1, p+3, 4, 4)
                XL = T[:, :, 0]
                prior = T[:, :, 1:p + 1]
                X, Xd = left[:, 0], left[:, p + 2]
                right = np.concatenate([dL, Ldd[:, :, None], Ld[:, :, None]], axis=2)
                XR = X[:, None, None] @ right                     # (M, N+1, k+2, 4, 4)
                own = XR[:, :, :k]
                Tdd = T[:, :, p + 1] + XR[:, :, k] + 2.0 * (Xd[:, None] @ Ld)
                Td = None if i == last else T[:, nq, p + 2] + XR[:, nq, k + 1]
                dT_all[:, :p, nodes] = prior[:, :nq].swapaxes(1, 2)
            T_all[:, nodes] = XL[:, :nq]
            Tdd_all[:, nodes] = Tdd[:, :nq]
            dT_all[:, sl, nodes] = own[:, :nq].swapaxes(1, 2)
            if jdot:
                dXd = self._jdot_segment(Jd_all, i, nodes, left, p, L, dL, dLd, Ld, dXd)
            if i < last:                        # the tip is the prefix of the next segment
                tip = [XL[:, nq, None]]
                if prior is not None:
                    tip.append(prior[:, nq])
                tip += [own[:, nq], Tdd[:, nq, None], Td[:, None]]
                left = np.concatenate(tip, axis=1)
            p += k
        cols = self._col_index
        V = T_all[..., :3, cols]
        J = dT_all[..., :3, cols]                          # (M, n, N, 3, c)
        Acc = Tdd_all[..., :3, cols]
        Jd = Jd_all[..., :3, cols] if jdot else None
        return V, J, Acc, Jd

    def _jdot_segment(self, Jd, i, nodes, left, p, L, dL, dLd, Ld, dXd_prev):
        """Fill the time derivative of the node partials of segment ``i`` into ``Jd`` (only
        for :meth:`coriolis_matrix`); returns that of the tip partials for the next segment."""
        nq = self._nq
        if left is None:
            own = dLd
            Jd[:, self.slices[i], nodes] = own[:, :nq].swapaxes(1, 2)
            return own[:, nq]
        X, Xd = left[:, 0], left[:, p + 2]
        dX_prev = left[:, 1:p + 1]
        prior = dXd_prev[:, None] @ L[:, :, None] + dX_prev[:, None] @ Ld[:, :, None]
        own = Xd[:, None, None] @ dL + X[:, None, None] @ dLd
        Jd[:, :p, nodes] = prior[:, :nq].swapaxes(1, 2)
        Jd[:, self.slices[i], nodes] = own[:, :nq].swapaxes(1, 2)
        return np.concatenate([prior[:, nq], own[:, nq]], axis=1)

    def node_kinematics(self, q, qd) -> NodeKinematics:
        """Tracked vectors, Jacobians and velocity-product accelerations at the nodes."""
        q = self._check("q", q)
        qd = self._check("qd", qd)
        V, J, A, _ = self._chain(q[None], qd[None])
        return NodeKinematics(V[0], J[0].swapaxes(0, 1), A[0])

    def _terms_batch(self, q: np.ndarray, qd: np.ndarray):
        _, J, Acc, _ = self._chain(q, qd)
        M = q.shape[0]
        Jf = (J * self._sqrt_w).reshape(M, self.n, -1)              # (M, n, N*3*c)
        B = Jf @ np.swapaxes(Jf, 1, 2)
        # C qd = sum w J^T acc and G = -sum m J_t^T g share one product with sqrt(w) J.
        rhs = np.empty((M, Jf.shape[2], 2))
        rhs[..., 0] = (Acc * self._sqrt_w).reshape(M, -1)
        rhs[..., 1] = self._grav_rhs
        out = Jf @ rhs
        return B, out[..., 0], out[..., 1]

    def dynamics_batch(self, q, qd):
        """``B (M, n, n)``, ``Cqd (M, n)``, ``G (M, n)`` for a batch of states ``(M, n)``."""
        q = self._check("q", q, batch=True).reshape(-1, self.n)
        qd = self._check("qd", qd, batch=True).reshape(-1, self.n)
        return self._terms_batch(q, qd)

    def terms(self, q, qd) -> ModelTerms:
        """All terms of (1) and the drift ``F`` of (3) at one state (one solve, no inverse)."""
        q = self._check("q", q)
        qd = self._check("qd", qd)
        B, Cqd, G = self._terms_batch(q[None], qd[None])
        B, Cqd, G = B[0], Cqd[0], G[0]
        Kq = self.K * q
        Dqd = self.D * qd
        F = -solve_square(B, Cqd + G + Kq + Dqd)
        return ModelTerms(B=B, Cqd=Cqd, G=G, Kq=Kq, Dqd=Dqd, F=F)

    def accelerations(self, q, qd, tau_q) -> np.ndarray:
        """``qdd = B^-1 (tau_q - C qd - G - K q - D qd)`` with one solve (the plant's hot path).

        The state terms of the last call are kept, keyed by the bytes of ``q`` and ``qd`` (a
        state changed in place is evaluated afresh): the closed loops evaluate the true
        acceleration at ``t_k`` for the ground truth and then start integrating from that very
        state, so one model evaluation of every tick's few is a repeat."""
        q = np.asarray(q, float)
        qd = np.asarray(qd, float)
        key = q.tobytes() + qd.tobytes()
        memo_key, memo = self._accel_memo
        if key == memo_key:
            B, Cqd, G, Kq, Dqd = memo
        else:
            Bb, Cb, Gb = self._terms_batch(q[None], qd[None])
            B, Cqd, G, Kq, Dqd = Bb[0], Cb[0], Gb[0], self.K * q, self.D * qd
            self._accel_memo = (key, (B, Cqd, G, Kq, Dqd))
        return solve_square(B, tau_q - Cqd - G - Kq - Dqd)

    def F(self, q, qd) -> np.ndarray:
        """Drift of the state form (3): ``-B^-1 (C qd + G + K q + D qd)``."""
        return self.terms(q, qd).F

    def forward_dynamics(self, q, qd, tau_q) -> np.ndarray:
        """``qdd`` under generalized forces ``tau_q`` (n,)."""
        terms = self.terms(q, qd)
        return terms.F + terms.solve(np.asarray(tau_q, dtype=float))

    def mass_matrix(self, q) -> np.ndarray:
        q = self._check("q", q)
        return self._terms_batch(q[None], np.zeros((1, self.n)))[0][0]

    def gravity(self, q) -> np.ndarray:
        q = self._check("q", q)
        return self._terms_batch(q[None], np.zeros((1, self.n)))[2][0]

    def coriolis_matrix(self, q, qd) -> np.ndarray:
        """The Christoffel-symbol ``C(q, qd)`` (n, n); ``C qd`` equals ``terms().Cqd``."""
        q = self._check("q", q)
        qd = self._check("qd", qd)
        _, J, _, Jd = self._chain(q[None], qd[None], jdot=True)
        w = self._w[None, None, :, None, :]
        return np.einsum("miNrc,mjNrc->mij", J * w, Jd)[0]

    def dynamics(self, q, qd) -> dict:
        """``B, C, G, K, D, A`` of equation (1) as a dict (``K``, ``D`` diagonal matrices)."""
        terms = self.terms(q, qd)
        return {"B": terms.B, "C": self.coriolis_matrix(q, qd), "G": terms.G,
                "K": np.diag(self.K), "D": np.diag(self.D), "A": self.A}

    def gravitational_energy(self, q) -> np.ndarray:
        """Potential of gravity ``-sum m g . p`` (J); batched over leading axes of ``q``."""
        q = np.asarray(q, dtype=float)
        flat = q.reshape(-1, self.n)
        V, _, _, _ = self._chain(flat, np.zeros_like(flat))
        U = -np.einsum("mNr,Nr->m", V[..., self._pos_col], self._grav_w)
        return U.reshape(q.shape[:-1])

    def energy(self, q, qd) -> float:
        """Total mechanical energy: kinetic + gravitational + elastic (J)."""
        q = self._check("q", q)
        qd = self._check("qd", qd)
        B = self.mass_matrix(q)
        return float(0.5 * qd @ B @ qd + self.gravitational_energy(q) + 0.5 * q @ (self.K * q))


# ----------------------------------------------------------------------- local IK
#: Weight of the rotation entries in the IK misfit (each off-manifold rotation error counts
#: twice in the 9 entries of R).
_ROTATION_WEIGHT = 1.0 / np.sqrt(2.0)

def _solve_small_spd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a batch of 2x2 (closed form) or larger (LAPACK) SPD systems ``A x = b``."""
    if A.shape[-1] == 2:
        a, c, e = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
        det = a * e - c * c
        x = np.empty_like(b)
        x[:, 0] = (e[:, None] * b[:, 0] - c[:, None] * b[:, 1]) / det[:, None]
        x[:, 1] = (a[:, None] * b[:, 1] - c[:, None] * b[:, 0]) / det[:, None]
        return x
    return np.linalg.solve(A, b)


def _local_ik(rel: np.ndarray, L0: np.ndarray, d: np.ndarray, extensible: bool, iterations: int,
              hint: np.ndarray | None = None, scale13: np.ndarray | None = None):
    """Segment-local IK for a group ``rel (g, 4, 4)``; returns ``q (g, k)``, residual (g,).
    ``scale13``: :func:`.pcc._scale13` of ``d``, precomputed by the arm (else computed here).

    The residual after Gauss-Newton steps is that of the last linearisation, which equals the
    true misfit to second order in the step (exactly at convergence)."""
    R = rel[:, :3, :3]
    t = rel[:, :3, 3]
    # Bending direction and angle from the rotation (averaging the two antisymmetric pairs
    # keeps the estimate consistent when the measured rotation is slightly off the manifold).
    v = 0.5 * (R[:, 0:2, 2] - R[:, 2, 0:2])               # (Dx, Dy)/D sin(theta)
    s = np.hypot(v[:, 0], v[:, 1])
    c = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0)
    theta = np.arctan2(s, c)
    safe = s > 1e-9
    ratio = np.where(safe, theta / np.where(safe, s, 1.0), 1.0 + theta * theta / 6.0)
    k = 3 if extensible else 2
    q = np.empty((len(rel), k))
    q[:, :2] = (d * ratio)[:, None] * v
    if hint is not None and np.any(np.einsum("gi,gi->g", hint[:, :2], hint[:, :2])
                                   > (0.5 * np.pi * d) ** 2):
        # The mirror branch: bend the other way by 2 pi - theta. Keep whichever is closer to
        # the previous estimate (continuity through theta = pi); only relevant when the
        # previous estimate was bent more than a quarter turn.
        D = np.hypot(q[:, 0], q[:, 1])
        unit = np.where(D[:, None] > 1e-12, q[:, :2] / np.where(D > 1e-12, D, 1.0)[:, None], 0.0)
        mirror = -unit * (2.0 * np.pi * d - D)[:, None]
        closer = (np.sum((mirror - hint[:, :2]) ** 2, axis=1)
                  < np.sum((q[:, :2] - hint[:, :2]) ** 2, axis=1)) & (D > 1e-12)
        q[:, :2] = np.where(closer[:, None], mirror, q[:, :2])
        theta = np.where(closer, 2.0 * np.pi - theta, theta)
    if extensible:
        # Arc length from the chord: |t| = 2 (l / theta) |sin(theta / 2)|.
        half = 0.5 * theta
        sin_half = np.abs(np.sin(half))
        chord_ratio = np.where(half > 1e-8, half / np.where(half > 1e-8, sin_half, 1.0),
                               1.0 + half * half / 6.0)
        q[:, 2] = np.sqrt(np.einsum("gi,gi->g", t, t)) * chord_ratio - L0
    wp = (1.0 / L0)[:, None]
    wr = _ROTATION_WEIGHT
    r = None
    for step in range(max(iterations, 0) + 1):
        L, dL = local_jets_first(q, L0, d, extensible, scale13)
        r = np.concatenate([(L[:, :3, 3] - t) * wp, (L[:, :3, :3] - R).reshape(-1, 9) * wr],
                           axis=1)
        if step == iterations:
            break
        Jr = np.concatenate([dL[:, :, :3, 3] * wp[:, None], dL[:, :, :3, :3].reshape(-1, k, 9) * wr],
                            axis=2)                                 # (g, k, 12)
        JJ = Jr @ np.swapaxes(Jr, 1, 2)
        Jtr = Jr @ r[:, :, None]
        delta = _solve_small_spd(JJ, Jtr)
        q = q - delta[:, :, 0]
        if step == iterations - 1:
            r = r - (np.swapaxes(Jr, 1, 2) @ delta)[:, :, 0]
            break
    return q, np.sqrt(np.einsum("ge,ge->g", r, r))
