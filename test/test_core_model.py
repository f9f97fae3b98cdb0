"""The arm model against closed forms, finite differences and invariants.

Tolerances are named where they are used; finite differences use central steps ``H``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

from soft_dosmc_ros.core.errors import ConfigError, DimensionError
from soft_dosmc_ros.core.model import Arm, SegmentSpec, load_arm
from soft_dosmc_ros.core.model.pcc import bend_functions, local_transform

H = 1e-6                 # finite-difference step
FD_TOL = 2e-7            # central differences on O(1) quantities with H = 1e-6
SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def make_arm(n_segments: int, extensible: bool, *, lengths=None, radii=None, d=None,
             masses=None, cross=None, gravity=(0.0, 0.0, 9.81)) -> Arm:
    segments = []
    for i in range(n_segments):
        k = 3 if extensible else 2
        segments.append(SegmentSpec(
            name=f"seg{i + 1}",
            length_m=1.0 if lengths is None else lengths[i],
            reference_radius_m=1.0 if d is None else d[i],
            mass_kg=0.3 if masses is None else masses[i],
            cross_section_radius_m=0.0 if cross is None else cross[i],
            extensible=extensible,
            stiffness=np.ones(k), damping=0.1 * np.ones(k)))
    return Arm(segments, gravity_base=np.asarray(gravity), quadrature_points=8)


@st.composite
def arms_and_states(draw, max_segments=3, bend_scale=None):
    n_seg = draw(st.integers(1, max_segments))
    ext = draw(st.booleans())
    lengths = [draw(st.floats(0.05, 1.5)) for _ in range(n_seg)]
    d = [draw(st.sampled_from([1.0, 0.5, 0.0135, 2.0])) for _ in range(n_seg)]
    masses = [draw(st.floats(0.05, 1.0)) for _ in range(n_seg)]
    cross = [draw(st.sampled_from([0.0, 0.02, 0.1])) for _ in range(n_seg)]
    arm = make_arm(n_seg, ext, lengths=lengths, radii=None, d=d, masses=masses, cross=cross)
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    scale = bend_scale or draw(st.sampled_from([1e-9, 1e-5, 0.3, 1.0, 2.5]))
    q = np.zeros(arm.n)
    for seg, sl in zip(arm.segments, arm.slices):
        # Bending angle below pi: beyond it a pose is also reached bending the other way.
        phi = rng.uniform(-np.pi, np.pi)
        magnitude = rng.uniform(0.0, 1.0) * scale
        theta = magnitude * np.array([np.cos(phi), np.sin(phi)])
        q[sl.start:sl.start + 2] = theta * seg.reference_radius_m
        if seg.extensible:
            q[sl.start + 2] = rng.uniform(-0.2, 0.3) * seg.length_m
    qd = rng.normal(size=arm.n)
    for seg, sl in zip(arm.segments, arm.slices):
        qd[sl.start:sl.start + 2] *= seg.reference_radius_m   # bending rates ~ 1 rad/s
    return arm, q, qd


def webster_jones_tips(arm: Arm, q: np.ndarray) -> np.ndarray:
    """Independent forward kinematics: arc with R = Rz(phi) Ry(theta) Rz(-phi)."""
    def rz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])

    def ry(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])

    X = np.eye(4)
    tips = []
    for seg, sl in zip(arm.segments, arm.slices):
        dx, dy = q[sl.start], q[sl.start + 1]
        ell = seg.length_m + (q[sl.start + 2] if seg.extensible else 0.0)
        D = np.hypot(dx, dy)
        theta = D / seg.reference_radius_m
        phi = np.arctan2(dy, dx)
        T = np.eye(4)
        T[:3, :3] = rz(phi) @ ry(theta) @ rz(-phi)
        if theta > 0:
            in_plane = np.array([ell * 2.0 * np.sin(theta / 2) ** 2 / theta, 0.0,
                                 ell * np.sin(theta) / theta])
        else:
            in_plane = np.array([0.0, 0.0, ell])
        T[:3, 3] = rz(phi) @ in_plane
        X = X @ T
        tips.append(X.copy())
    return np.array(tips)


# ------------------------------------------------------------------------------ kinematics
@SETTINGS
@given(arms_and_states())
def test_forward_kinematics_matches_webster_jones(case):
    arm, q, _ = case
    tips = arm.forward_kinematics(q)
    ref = webster_jones_tips(arm, q)
    assert np.abs(tips - ref).max() < 1e-12 * max(1.0, sum(s.length_m for s in arm.segments))
    R = tips[:, :3, :3]
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-13)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-13)


@SETTINGS
@given(arms_and_states())
def test_inverse_kinematics_round_trip(case):
    arm, q, _ = case
    result = arm.inverse_kinematics(arm.forward_kinematics(q))
    assert np.abs(result.q - q).max() < 1e-9
    assert np.all(result.residual < 1e-9)


def test_inverse_kinematics_is_least_squares_off_manifold():
    """With mocap noise the pose leaves the PCC manifold: the IK result must be the
    least-squares fit (same objective solved by scipy) and the residual must be reported."""
    rng = np.random.default_rng(7)
    for extensible in (False, True):
        arm = make_arm(2, extensible, lengths=[0.11, 0.11])
        q = rng.uniform(-0.6, 0.6, arm.n) * np.tile([1, 1, 0.1][: 3 if extensible else 2], 2)
        tips = arm.forward_kinematics(q)
        noisy = tips.copy()
        noisy[:, :3, 3] += rng.normal(scale=1e-3, size=(2, 3))
        small = rng.normal(scale=5e-3, size=(2, 3))
        for i in range(2):
            w = small[i]
            K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
            noisy[i, :3, :3] = noisy[i, :3, :3] @ (np.eye(3) + K + 0.5 * K @ K)
            u, _, vt = np.linalg.svd(noisy[i, :3, :3])
            noisy[i, :3, :3] = u @ vt
        result = arm.inverse_kinematics(noisy, iterations=6)
        assert np.all(result.residual > 1e-4)            # the misfit is reported
        # Reference: the same weighted objective segment by segment, solved by scipy.
        prev = np.eye(4)
        for i, (seg, sl) in enumerate(zip(arm.segments, arm.slices)):
            rel = np.linalg.solve(prev, noisy[i])

            def misfit(qi, seg=seg, rel=rel):
                T = local_transform(qi[0], qi[1], qi[2] if seg.extensible else 0.0, 1.0,
                                    seg.length_m, seg.reference_radius_m)
                return np.concatenate([(T[:3, 3] - rel[:3, 3]) / seg.length_m,
                                       (T[:3, :3] - rel[:3, :3]).ravel() / np.sqrt(2.0)])

            ref = least_squares(misfit, q[sl], xtol=1e-15, ftol=1e-15, gtol=1e-15)
            assert np.abs(result.q[sl] - ref.x).max() < 1e-8
            assert abs(result.residual[i] - np.linalg.norm(ref.fun)) < 1e-10
            prev = noisy[i]


def test_inverse_kinematics_tracks_through_half_a_turn():
    """Past theta = pi the closed form alone returns the mirror branch; with the previous
    estimate as hint the solver stays on the branch being tracked."""
    for extensible in (False, True):
        arm = make_arm(1, extensible)
        direction = np.array([np.cos(0.7), np.sin(0.7)])
        previous = None
        for theta in np.linspace(2.9, 3.5, 13):
            q = np.zeros(arm.n)
            q[:2] = theta * direction
            if extensible:
                q[2] = 0.1
            result = arm.inverse_kinematics(arm.forward_kinematics(q), q_prev=previous,
                                            iterations=3)
            if previous is not None:
                assert np.abs(result.q - q).max() < 1e-8
            previous = q
        plain = arm.inverse_kinematics(arm.forward_kinematics(q)).q
        assert np.hypot(plain[0], plain[1]) < np.pi     # the other branch without a hint


def test_inverse_kinematics_rejects_wrong_shape():
    arm = make_arm(2, True)
    with pytest.raises(DimensionError, match=r"tip_frames: expected shape \(2, 4, 4\)"):
        arm.inverse_kinematics(np.zeros((3, 4, 4)))


@SETTINGS
@given(arms_and_states())
def test_node_jacobians_and_accelerations_match_finite_differences(case):
    arm, q, qd = case
    kin = arm.node_kinematics(q, qd)
    for j in range(arm.n):
        e = np.zeros(arm.n)
        e[j] = H
        fd = (arm.node_kinematics(q + e, qd).V - arm.node_kinematics(q - e, qd).V) / (2 * H)
        assert np.abs(fd - kin.J[:, j]).max() < FD_TOL * 10
    # Second time derivative at zero acceleration: d2/dt2 V(q + t qd) at t = 0.
    fd2 = (arm.node_kinematics(q + 1e-4 * qd, qd).V - 2 * kin.V
           + arm.node_kinematics(q - 1e-4 * qd, qd).V) / 1e-8
    assert np.abs(fd2 - kin.acc).max() < 1e-5 * max(1.0, np.abs(kin.acc).max())


# ------------------------------------------------------------------------------ dynamics
@SETTINGS
@given(arms_and_states())
def test_inertia_symmetric_positive_definite(case):
    arm, q, qd = case
    B = arm.terms(q, qd).B
    assert np.allclose(B, B.T, atol=1e-15 * np.abs(B).max())
    assert np.linalg.eigvalsh(B).min() > 0.0


@SETTINGS
@given(arms_and_states(bend_scale=1.0))
def test_bdot_minus_2c_is_skew_symmetric(case):
    arm, q, qd = case
    Bdot = (arm.mass_matrix(q + H * qd) - arm.mass_matrix(q - H * qd)) / (2 * H)
    C = arm.coriolis_matrix(q, qd)
    S = Bdot - 2.0 * C
    scale = max(1.0, np.abs(Bdot).max())
    assert np.abs(S + S.T).max() < FD_TOL * 10 * scale
    # C qd from the fast path equals the Christoffel matrix times qd,
    assert np.allclose(C @ qd, arm.terms(q, qd).Cqd, atol=1e-12 * scale)
    # and the Lagrangian form Bdot qd - 1/2 d/dq (qd' B qd).
    grad = np.array([(qd @ arm.mass_matrix(q + H * e) @ qd - qd @ arm.mass_matrix(q - H * e) @ qd)
                     / (2 * H) for e in np.eye(arm.n)])
    assert np.abs(Bdot @ qd - 0.5 * grad - arm.terms(q, qd).Cqd).max() < FD_TOL * 20 * scale


@SETTINGS
@given(arms_and_states())
def test_gravity_is_gradient_of_potential(case):
    arm, q, _ = case
    G = arm.gravity(q)
    grad = np.array([(arm.gravitational_energy(q + H * e) - arm.gravitational_energy(q - H * e))
                     / (2 * H) for e in np.eye(arm.n)])
    assert np.abs(G - grad).max() < FD_TOL * max(1.0, np.abs(G).max())


def test_gravity_sign_hanging_arm_is_pulled_back_to_straight():
    """Hanging down (gravity along +z of the base), a bent arm feels a restoring force."""
    arm = make_arm(1, False)
    G = arm.gravity(np.array([0.3, 0.0]))
    assert G[0] > 0.0        # G enters (1) on the left: qdd ~ -G pushes Dx back to 0
    upright = make_arm(1, False, gravity=(0.0, 0.0, -9.81))
    assert upright.gravity(np.array([0.3, 0.0]))[0] < 0.0


def test_energy_is_conserved_without_damping_or_input():
    arm = make_arm(2, True, cross=[0.05, 0.05])
    arm.D[:] = 0.0
    q0 = np.array([0.4, -0.2, 0.05, -0.5, 0.3, 0.0])
    qd0 = np.array([0.5, 0.2, -0.1, 0.0, 0.3, 0.2])

    def rhs(_t, x):
        q, qd = x[:arm.n], x[arm.n:]
        return np.concatenate([qd, arm.forward_dynamics(q, qd, np.zeros(arm.n))])

    sol = solve_ivp(rhs, (0.0, 2.0), np.concatenate([q0, qd0]), method="DOP853",
                    rtol=1e-11, atol=1e-12, t_eval=np.linspace(0.0, 2.0, 21))
    energies = [arm.energy(x[:arm.n], x[arm.n:]) for x in sol.y.T]
    e0 = energies[0]
    assert max(abs(e - e0) for e in energies) < 1e-8 * max(1.0, abs(e0))
    assert np.ptp(sol.y[0]) > 0.1          # it did move


def test_straight_pose_is_smooth():
    """Values and first derivatives are continuous across D = 0 (no coordinate singularity)."""
    arm = make_arm(2, True, cross=[0.05, 0.05])
    base = np.array([0.0, 0.0, 0.02, 0.2, -0.1, 0.0])
    qd = np.array([0.3, -0.2, 0.1, 0.2, 0.1, -0.1])
    for eps in (1e-12, 1e-8, 1e-6):
        for direction in np.eye(2):
            q_plus = base.copy()
            q_minus = base.copy()
            q_plus[:2] += eps * direction
            q_minus[:2] -= eps * direction
            tp, tm, t0 = arm.terms(q_plus, qd), arm.terms(q_minus, qd), arm.terms(base, qd)
            for name in ("B", "Cqd", "G"):
                a, b, c = getattr(tp, name), getattr(tm, name), getattr(t0, name)
                assert np.abs(a - c).max() < 10 * eps + 1e-14
                assert np.abs(b - c).max() < 10 * eps + 1e-14
            Jp = arm.node_kinematics(q_plus, qd).J
            Jm = arm.node_kinematics(q_minus, qd).J
            assert np.abs(Jp - Jm).max() < 10 * eps + 1e-14
    # The switch between Taylor series and closed forms inside bend_functions is seamless.
    x = np.array([1.0 - 1e-12, 1.0, 1.0 + 1e-12])
    f = bend_functions(x)
    assert np.abs(f[:, 0] - f[:, 2]).max() < 1e-12


def test_batch_equals_single_state():
    arm = make_arm(2, True, cross=[0.05, 0.0])
    rng = np.random.default_rng(3)
    q = rng.normal(size=(5, arm.n)) * 0.5
    qd = rng.normal(size=(5, arm.n))
    B, Cqd, G = arm.dynamics_batch(q, qd)
    for i in range(5):
        t = arm.terms(q[i], qd[i])
        assert np.allclose(B[i], t.B, atol=1e-14)
        assert np.allclose(Cqd[i], t.Cqd, atol=1e-14)
        assert np.allclose(G[i], t.G, atol=1e-14)


def test_terms_F_is_state_form_drift():
    arm = make_arm(2, False)
    q = np.array([0.2, -0.1, 0.4, 0.3])
    qd = np.array([0.1, 0.2, -0.3, 0.0])
    t = arm.terms(q, qd)
    assert np.allclose(t.B @ t.F, -(t.Cqd + t.G + arm.K * q + arm.D * qd), atol=1e-12)
    with pytest.raises(DimensionError, match=r"q: expected shape \(4,\), got \(3,\)"):
        arm.terms(q[:3], qd)


def test_terms_are_six_separate_writable_arrays_whatever_the_input_form():
    """``Arm.terms`` fills rows of one block: each term is its own C-contiguous, writable
    array, overlapping no other, and a list or int input gives the bits of float64 vectors."""
    arm = make_arm(2, True)
    q = np.array([0.25, -0.5, 0.0, 0.125, 0.5, -0.125])
    qd = np.array([1.0, 0.0, -2.0, 0.5, 0.25, 1.0])
    t = arm.terms(q, qd)
    arrays = [t.B, t.Cqd, t.G, t.Kq, t.Dqd, t.F]
    assert [a.shape for a in arrays] == [(arm.n, arm.n)] + [(arm.n,)] * 5
    for i, a in enumerate(arrays):
        assert a.flags.c_contiguous and a.flags.writeable and a.dtype == np.float64
        assert not any(np.shares_memory(a, b) for b in arrays[i + 1:])
    assert np.array_equal(t.Kq, arm.K * q) and np.array_equal(t.Dqd, arm.D * qd)
    for q_other, qd_other in ((q.tolist(), qd.tolist()), (np.repeat(q, 2)[::2], qd)):
        other = arm.terms(q_other, qd_other)
        for name in ("B", "Cqd", "G", "Kq", "Dqd", "F"):
            assert np.array_equal(getattr(other, name), getattr(t, name)), name
    ints = arm.terms(np.ones(arm.n, dtype=int), np.zeros(arm.n, dtype=int))
    assert np.array_equal(ints.F, arm.terms(np.ones(arm.n), np.zeros(arm.n)).F)
    with pytest.raises(DimensionError, match=r"qd: expected shape"):
        arm.terms(q, np.zeros((1, arm.n)))


# ------------------------------------------------------------------------------ loading
ARM_YAML = {
    "segments": ["seg1"],
    "base": {"rotation_rpy_rad": [np.pi, 0.0, 0.0]},
    "seg1": {"length_m": 1.0, "mass_kg": 0.3, "extensible": True, "stiffness": [1.0, 1.0, 1.0],
             "damping": [0.1, 0.1, 0.1], "actuation": "direct", "tau_max": [10.0, 10.0, 15.0]},
}


def test_load_arm_from_ros_parameter_file_shape():
    arm = load_arm({"/**": {"ros__parameters": {"arm": ARM_YAML}}})
    assert arm.coordinate_names == ("seg1_dx", "seg1_dy", "seg1_dl")
    # Base rotated by pi about x: world gravity (0, 0, -g) points along +z of the base.
    assert np.allclose(arm.gravity_base, [0.0, 0.0, 9.81])


@pytest.mark.parametrize("mutate, message", [
    (lambda a: a["seg1"].update(masss_kg=1.0), r"unknown key\(s\): arm\.seg1\.masss_kg"),
    (lambda a: a["seg1"].update(mass_kg=-0.3), r"arm\.seg1\.mass_kg: expected a positive value, got -0\.3"),
    (lambda a: a["seg1"].update(stiffness=[1.0, 1.0]), r"arm\.seg1\.stiffness: expected 3 values, got 2"),
    (lambda a: a["seg1"].update(extensible="yes"), r"arm\.seg1\.extensible: expected true or false"),
    (lambda a: a.update(segments=["seg1", "seg2"]), r"arm\.seg2: required key is missing"),
    (lambda a: a["seg1"].update(actuation="magic"), r"arm\.seg1\.actuation: expected one of"),
])
def test_load_arm_errors_name_the_key(mutate, message):
    import copy
    cfg = copy.deepcopy(ARM_YAML)
    mutate(cfg)
    with pytest.raises(ConfigError, match=message):
        load_arm({"arm": cfg})


def test_solve_square_matches_numpy_and_refuses_a_singular_matrix():
    """The per-tick LAPACK solve gives numpy's LU result for one and several right-hand
    sides, and raises LinAlgError, as numpy does, for a singular matrix."""
    from soft_dosmc_ros.core.model.terms import solve_square
    rng = np.random.default_rng(3)
    M = rng.normal(size=(6, 6))
    A = M @ M.T + np.eye(6)
    for b in (rng.normal(size=6), rng.normal(size=(6, 3))):
        x = solve_square(A, b)
        assert x.shape == b.shape
        np.testing.assert_allclose(A @ x, b, atol=1e-12)
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-13, atol=1e-15)
    with pytest.raises(np.linalg.LinAlgError):
        solve_square(np.ones((3, 3)), np.ones(3))


def test_arm_spec_names_the_coordinates_as_the_built_arm_does():
    """ArmSpec.coordinate_names (what reference_node reads, without numba) equals the names
    of Arm.subarm for every shipped scenario and every choice of segments, and an unknown
    segment is refused by both."""
    import itertools

    from soft_dosmc_ros.core.config import Section, read_yaml, ros_parameters
    from soft_dosmc_ros.core.model import arm_from_section, arm_spec_from_section

    for path in sorted((Path(__file__).resolve().parents[1] / "config").glob("*.yaml")):
        arm_params = ros_parameters(read_yaml(path))["arm"]
        spec = arm_spec_from_section(Section(arm_params, "arm"))
        arm = arm_from_section(Section(arm_params, "arm"))
        assert spec.coordinate_names() == arm.coordinate_names, path.name
        names = arm.segment_names
        for r in range(1, len(names) + 1):
            for subset in itertools.combinations(names, r):
                assert spec.coordinate_names(subset) == arm.subarm(subset).coordinate_names
        with pytest.raises(ValueError, match="no_such"):
            spec.coordinate_names(["no_such"])
        with pytest.raises(ValueError, match="no_such"):
            arm.subarm(["no_such"])
