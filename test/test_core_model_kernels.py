"""The model's numba kernels: really compiled, and each fast path equal to the general one.

The kernels of :mod:`soft_dosmc_ros.core.model` skip work where they can (line-mass arms
track only the node positions; the tip pass alone computes whole transforms). These tests
check every shortcut against a path that does not take it, and that nothing fell back to
object mode or pure Python.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core.jit import KERNELS
from soft_dosmc_ros.core.model import Arm, SegmentSpec
from soft_dosmc_ros.core.model import ik as ik_kernels
from soft_dosmc_ros.core.model import kernels as chain_kernels
from test_core_model import arms_and_states, make_arm

SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
REL = 1e-12            # two evaluation orders of the same sums: round-off only


def _close(a, b, rel=REL):
    scale = max(1.0, float(np.max(np.abs(b))))
    np.testing.assert_allclose(a, b, rtol=0.0, atol=rel * scale)


def test_every_model_kernel_compiles_in_nopython_mode():
    arm = make_arm(2, True, cross=[0.02, 0.0])
    q = np.array([0.1, -0.2, 0.05, 0.3, 0.1, -0.02])
    qd = np.linspace(-1.0, 1.0, arm.n)
    arm.terms(q, qd)
    many = 40                      # past Arm's threshold for the parallel batch kernels
    arm.terms_batch(np.tile(q, (many, 1)), np.tile(qd, (many, 1)))
    arm.terms_batch(np.stack([q, q]), np.stack([qd, qd]))
    arm.dynamics_batch(np.tile(q, (many, 1)), np.tile(qd, (many, 1)))
    arm.dynamics_batch(q, qd)
    arm.accelerations(q, qd, np.zeros(arm.n))
    arm.coriolis_matrix(q, qd)
    arm.node_kinematics(q, qd)
    arm.gravitational_energy(q)
    tips = arm.forward_kinematics(q)
    arm.inverse_kinematics(tips, q_prev=q)
    arm.inverse_kinematics_from_mocap(arm.mocap_from_tip_frames(tips))
    arm.backbone_points(q)
    from soft_dosmc_ros.core.model.pcc import bend_functions, local_transform
    bend_functions(np.array([0.5, 20.0]))
    local_transform(0.1, 0.2, 0.0, 0.5, 1.0, 1.0)
    names = [n for n in KERNELS if n.startswith("soft_dosmc_ros.core.model.")]
    assert len(names) >= 15
    for name in names:
        disp = KERNELS[name]
        # a kernel called only from other kernels is compiled into them: call-time stats
        # stay empty, so check the public entry points and those that ran
        if disp.signatures:
            assert disp.nopython_signatures, f"{name} compiled outside nopython mode"
    for entry in (chain_kernels.terms, chain_kernels.accelerations, chain_kernels.terms_batch,
                  chain_kernels.dynamics_batch, chain_kernels.dynamics_serial,
                  chain_kernels.coriolis, chain_kernels.frames, ik_kernels.inverse_kinematics,
                  ik_kernels.mocap_inverse_kinematics):
        assert entry.nopython_signatures, entry


def _with_tiny_cross_section(arm: Arm) -> Arm:
    """The same arm with a 1e-9 m cross-section: it takes the whole-transform path."""
    segs = [SegmentSpec(**{**s.__dict__, "cross_section_radius_m": 1e-9}) for s in arm.segments]
    return Arm(segs, gravity_base=arm.gravity_base, quadrature_points=8)


@SETTINGS
@given(arms_and_states())
def test_line_mass_shortcut_equals_the_whole_transform_path(case):
    """A line-mass arm tracks only positions; adding a negligible disc inertia switches to
    the path that composes whole transforms at every node. B, C qd, G must agree to the
    size of that inertia (m r^2 / 4 = 2.5e-19 relative)."""
    arm, q, qd = case
    if arm._cols != [3]:
        return
    other = _with_tiny_cross_section(arm)
    a, b = arm.terms(q, qd), other.terms(q, qd)
    for name in ("B", "Cqd", "G", "F"):
        _close(getattr(a, name), getattr(b, name), 1e-10)


@SETTINGS
@given(arms_and_states())
def test_cqd_equals_christoffel_matrix_times_qd(case):
    """``terms().Cqd`` (the position-column fast path, Tdd composed directly) equals
    ``coriolis_matrix() @ qd`` (whole partial rates, another code path)."""
    arm, q, qd = case
    C = arm.coriolis_matrix(q, qd)
    _close(arm.terms(q, qd).Cqd, C @ qd, 1e-10)


@SETTINGS
@given(arms_and_states())
def test_accelerations_and_batch_agree_with_terms(case):
    arm, q, qd = case
    terms = arm.terms(q, qd)
    tau = np.linspace(-0.5, 0.7, arm.n)
    expected = np.linalg.solve(terms.B, tau - terms.Cqd - terms.G - terms.Kq - terms.Dqd)
    _close(arm.accelerations(q, qd, tau), expected, 1e-9)
    _close(terms.F, -np.linalg.solve(terms.B, terms.h), 1e-9)
    for count in (3, 40):          # the caller's thread, and the parallel kernel
        qs = np.tile(q, (count, 1))
        qs[1] *= 0.5
        qds = np.tile(qd, (count, 1))
        qds[2] *= -1.0
        batch = arm.terms_batch(qs, qds)
        for name, value in zip(("B", "Cqd", "G", "Kq", "Dqd", "F"), batch):
            np.testing.assert_array_equal(value[0], getattr(terms, name))
        np.testing.assert_array_equal(batch[5][2], arm.terms(q, -qd).F)
        np.testing.assert_array_equal(arm.dynamics_batch(qs, qds)[0][-1], terms.B)


def test_stiffness_changed_in_place_reaches_the_kernels():
    arm = make_arm(1, True)
    q = np.array([0.1, 0.0, 0.05])
    before = arm.terms(q, np.zeros(3)).Kq.copy()
    arm.K[:] *= 3.0
    np.testing.assert_allclose(arm.terms(q, np.zeros(3)).Kq, 3.0 * before)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_state_is_a_linalg_error_not_a_nan(bad):
    arm = make_arm(2, False)
    q = np.array([0.1, bad, 0.0, 0.2])
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        arm.terms(q, np.zeros(4))
    with pytest.raises(np.linalg.LinAlgError):
        arm.accelerations(q, np.zeros(4), np.zeros(4))
    with pytest.raises(np.linalg.LinAlgError, match="state 1"):
        arm.terms_batch(np.stack([np.zeros(4), q]), np.zeros((2, 4)))


@SETTINGS
@given(arms_and_states(), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_mocap_ik_equals_tip_conversion_then_ik(case, yaw, height):
    """The one-call mocap path equals converting the poses to tip frames and solving."""
    arm, q, _ = case
    base = np.eye(4)
    base[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    base[2, 3] = height
    arm = Arm(list(arm.segments), gravity_base=arm.gravity_base, base_in_world=base,
              quadrature_points=4)
    poses = arm.mocap_from_tip_frames(arm.forward_kinematics(q))
    one = arm.inverse_kinematics_from_mocap(poses, iterations=2)
    two = arm.inverse_kinematics(arm.tip_frames_from_mocap(poses), iterations=2)
    _close(one.q, two.q, 1e-12)
    _close(one.q, q, 1e-8)


def test_gravitational_energy_batch_equals_single_states():
    arm = make_arm(2, True, cross=[0.02, 0.02])
    rng = np.random.default_rng(5)
    q = rng.uniform(-0.3, 0.3, (7, arm.n))
    U = arm.gravitational_energy(q)
    assert U.shape == (7,)
    for i in range(7):
        assert U[i] == arm.gravitational_energy(q[i])
    # hanging straight down: the centre of mass is L/2 below the base, U = -m g L / 2 each
    straight = make_arm(1, False, gravity=(0.0, 0.0, 9.81))
    np.testing.assert_allclose(straight.gravitational_energy(np.zeros(2)), -0.3 * 9.81 * 0.5,
                               rtol=1e-12)
