"""The regulator, plant and mocap kernels: compiled in nopython mode, the regulator's lag, rate
limit and delay against closed forms, the noise drawn as the per-step calls draw it, the
plant's integrator against energy conservation, disturbance offsets and its own step-by-step
path, and the mocap noise against scipy's rotations."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core.actuation import PressureRegulator, RegulatorParams
from soft_dosmc_ros.core.actuation import regulator_kernels as rk
from soft_dosmc_ros.core.errors import SimulationError
from soft_dosmc_ros.core.model import load_arm
from soft_dosmc_ros.core.simulation import mocap_kernels as mk
from soft_dosmc_ros.core.simulation import plant_kernels as pk
from soft_dosmc_ros.core.simulation.closed_loop import make_plant
from soft_dosmc_ros.core.simulation.mocap import MocapEmulator
from soft_dosmc_ros.core.simulation.plant import (SimulatedPlant, constant_disturbance,
                                                  paper_disturbance)
from soft_dosmc_ros.core.simulation.scenario import load_scenario

CONFIG = Path(__file__).resolve().parents[1] / "config"
H = 2.0 ** -10            # a dyadic substep: sums of substeps are exact


@pytest.fixture(scope="module")
def sim2():
    return load_scenario(CONFIG / "paper_sim_2seg.yaml")


@pytest.fixture(scope="module")
def undamped_arm():
    doc = yaml.safe_load((CONFIG / "paper_sim_2seg.yaml").read_text())
    arm = copy.deepcopy(doc["/**"]["ros__parameters"]["arm"])
    for name in arm["segments"]:
        arm[name]["damping"] = [0.0, 0.0, 0.0]
    return load_arm(arm)


Q0 = np.array([0.3, -0.2, 0.1, 0.2, 0.25, -0.1])
QD0 = np.array([0.5, 0.2, -0.3, -0.4, 0.1, 0.2])


# ------------------------------------------------------------------------------ compiled
def test_every_plant_and_regulator_kernel_compiled_in_nopython_mode(sim2):
    reg = PressureRegulator(RegulatorParams(time_constant_s=0.01, delay_steps=2,
                                            noise_std_pa=1.0))
    reg.step(reg.initial_state(2), np.ones(2), 1e-3, np.random.default_rng(0))
    plant = make_plant(sim2)
    state = plant.initial_state()
    _, state = plant.advance(state, np.zeros(plant.m), 0.002)
    plant.advance(state, np.zeros(plant.m), 0.002)            # zero length: range check only
    plant.disturbance(1.0)
    for fn in (rk.regulator_step, pk.advance, pk.in_range, pk.disturbance_value):
        assert fn.signatures, fn
        assert fn.nopython_signatures, fn


# ----------------------------------------------------------------------------- regulator
@settings(max_examples=30, deadline=None)
@given(T=st.floats(1e-3, 0.5), dt=st.floats(1e-4, 0.05), p0=st.floats(0.0, 5e4),
       c=st.floats(0.0, 5e4))
def test_regulator_lag_is_the_exact_first_order_response(T, dt, p0, c):
    reg = PressureRegulator(RegulatorParams(time_constant_s=T, p_min_pa=0.0, p_max_pa=1e5))
    state = reg.initial_state(1, p0)
    for k in range(1, 6):
        out, state = reg.step(state, np.array([c]), dt)
        expected = c + (p0 - c) * math.exp(-k * dt / T)
        assert out.p_actual[0] == pytest.approx(expected, rel=1e-12, abs=1e-9)
    # one step covers exactly the fraction 1 - exp(-dt/T) of the distance
    out, _ = reg.step(reg.initial_state(1, p0), np.array([c]), dt)
    assert out.p_actual[0] - p0 == pytest.approx((c - p0) * -math.expm1(-dt / T),
                                                 rel=1e-12, abs=1e-9)


@settings(max_examples=30, deadline=None)
@given(rate=st.floats(1e3, 1e6), T=st.sampled_from([0.0, 0.02]),
       seed=st.integers(0, 2**31 - 1))
def test_regulator_rate_limit_is_never_exceeded_and_limits_hold(rate, T, seed):
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.0, 1e3, 0.0]), np.array([5e4, 4e4, np.inf])
    reg = PressureRegulator(RegulatorParams(time_constant_s=T, rate_limit_pa_per_s=rate,
                                            p_min_pa=lo, p_max_pa=hi))
    state = reg.initial_state(3, 2e4)
    for _ in range(200):
        dt = rng.uniform(1e-4, 2e-2)
        cmd = rng.uniform(-1e4, 8e4, 3)
        out, new = reg.step(state, cmd, dt)
        step = np.abs(out.p_actual - state.p)
        rounding = 4.0 * np.spacing(np.maximum(np.abs(state.p), np.abs(out.p_actual)))
        assert np.all(step <= rate * dt + rounding)      # (p + change) - p rounds
        assert np.all(out.p_actual >= lo) and np.all(out.p_actual <= hi)
        # the limit binds exactly when the unconstrained move would exceed it
        target = np.minimum(np.maximum(cmd, lo), hi)
        free = np.abs(target - state.p) * (1.0 if T == 0.0 else -math.expm1(-dt / T))
        binding = free > rate * dt * (1 + 1e-9)
        assert np.allclose(step[binding], rate * dt, rtol=1e-9, atol=1e-10)
        state = new


def test_regulator_delay_line_delays_by_exactly_delay_steps():
    d = 3
    reg = PressureRegulator(RegulatorParams(time_constant_s=0.0, delay_steps=d,
                                            p_min_pa=0.0, p_max_pa=10.0))
    state = reg.initial_state(2, 1.0)
    commands = [np.array([k, 10.0 - k], dtype=float) for k in range(10)]
    outputs = []
    for cmd in commands:
        out, state = reg.step(state, cmd, 1e-3)
        outputs.append(out.p_actual)
    for k in range(10):
        expected = commands[k - d] if k >= d else np.array([1.0, 1.0])
        assert np.array_equal(outputs[k], expected)
    assert np.array_equal(state.pending, np.array(commands[-d:]))


def test_regulator_vents_on_any_non_finite_command():
    reg = PressureRegulator(RegulatorParams(time_constant_s=0.0, p_min_pa=[0.0, 500.0],
                                            p_max_pa=1e5))
    state = reg.initial_state(2, 3e4)
    for bad in (np.nan, np.inf, -np.inf):
        out, _ = reg.step(state, np.array([2e4, bad]), 1e-3)
        assert out.vented and np.array_equal(out.p_actual, [0.0, 500.0])
    out, _ = reg.step(state, np.array([2e4, 1e4]), 1e-3)
    assert not out.vented and np.array_equal(out.p_actual, [2e4, 1e4])


def test_a_block_of_normal_draws_is_the_sequence_of_per_step_draws():
    """What the plant relies on to draw a whole advance's noise in one call."""
    for seed in range(5):
        for m in (1, 4, 6):
            a, b = np.random.default_rng(seed), np.random.default_rng(seed)
            steps = [a.normal(0.0, 50.0, size=m) for _ in range(17)]
            block = b.normal(0.0, 50.0, size=(17, m))
            assert np.array_equal(np.array(steps), block)
            assert a.random() == b.random()             # and the generator is left alike


def test_plant_noise_is_the_regulators_per_substep_draws():
    sc = load_scenario(CONFIG / "paper_experiment.yaml")
    plant = make_plant(sc)
    std = plant.regulator.params.noise_std_pa
    assert std > 0.0
    state = plant.initial_state(p0=2e4)
    p_meas, new = plant.advance(state, np.full(plant.m, 3e4), 0.01, np.random.default_rng(8))
    by_hand = np.random.default_rng(8)
    draws = [by_hand.normal(0.0, std, size=plant.m) for _ in range(10)]
    assert np.allclose(p_meas - new.p_actual, draws[-1], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="^rng: expected a numpy.random.Generator"):
        plant.advance(state, np.full(plant.m, 3e4), 0.01, None)


def test_plant_regulator_path_equals_the_regulator_stepped_by_hand(sim2):
    """Delay line, lag and rate limit inside the plant kernel, one call for several
    substeps, against PressureRegulator.step per substep, bit for bit."""
    arm = sim2.true_arm()
    lo, hi = arm.actuation.input_lower, arm.actuation.input_upper
    params = RegulatorParams(time_constant_s=0.004, rate_limit_pa_per_s=800.0, p_min_pa=lo,
                             p_max_pa=hi, delay_steps=5)
    plant = SimulatedPlant(arm, regulator=params, internal_dt=H)
    reg = PressureRegulator(params)
    cmd = np.array([3.0, -2.0, 5.0, 1.0, -9.0, 12.0])
    state = plant.initial_state(Q0, QD0, p0=0.5)
    rs = reg.initial_state(plant.m, 0.5)
    for substeps in (3, 2, 12, 1, 7, 4):          # fewer and more than the delay
        _, state = plant.advance(state, cmd, state.t + substeps * H)
        for _ in range(substeps):
            out, rs = reg.step(rs, cmd, H)
        assert np.array_equal(state.p_actual, out.p_actual)
        assert np.array_equal(state.regulator.pending, rs.pending)
        cmd = -0.5 * cmd


def test_one_advance_equals_its_substeps_one_by_one(sim2):
    arm = sim2.true_arm()
    for integrator in ("semi_implicit_euler", "rk4"):
        plant = SimulatedPlant(arm, disturbance=constant_disturbance(0.3), internal_dt=H,
                               integrator=integrator)
        cmd = np.array([1.0, -2.0, 3.0, 0.5, 0.0, -4.0])
        a = b = plant.initial_state(Q0, QD0)
        _, a = plant.advance(a, cmd, 16 * H)
        for k in range(1, 17):
            _, b = plant.advance(b, cmd, k * H)
        assert np.array_equal(a.q, b.q) and np.array_equal(a.qd, b.qd)


# --------------------------------------------------------------------------------- plant
def test_rk4_conserves_energy_without_input_and_damping(undamped_arm):
    """No input, no damping, no disturbance: the energy of (1) is constant; RK4 at 1 kHz
    keeps it to 1e-9 over 3 s of large motion, semi-implicit Euler within 0.5 %."""
    arm = undamped_arm
    assert not arm.D.any()
    for integrator, tol in (("rk4", 1e-9), ("semi_implicit_euler", 5e-3)):
        plant = SimulatedPlant(arm, integrator=integrator, internal_dt=1e-3)
        state = plant.initial_state(Q0, QD0)
        e0 = arm.energy(state.q, state.qd)
        drift = 0.0
        for k in range(1, 301):
            _, state = plant.advance(state, np.zeros(plant.m), k * 0.01)
            drift = max(drift, abs(arm.energy(state.q, state.qd) - e0))
        assert np.abs(state.q - Q0).max() > 0.5          # it really moved
        assert drift < tol * abs(e0), integrator


def test_constant_disturbance_offsets_the_acceleration(sim2):
    arm = sim2.true_arm()
    d = np.array([0.5, -1.0, 2.0, 0.0, 3.0, -0.25])
    with_d = SimulatedPlant(arm, disturbance=constant_disturbance(d), internal_dt=H)
    without = SimulatedPlant(arm, internal_dt=H)
    p = np.array([1.0, -2.0, 3.0, 0.5, 0.0, -4.0])
    assert np.allclose(with_d.accelerations(0.0, Q0, QD0, p)
                       - without.accelerations(0.0, Q0, QD0, p), d, rtol=0, atol=1e-12)
    a = with_d.initial_state(Q0, QD0, p0=p)
    b = without.initial_state(Q0, QD0, p0=p)
    _, a = with_d.advance(a, p, H)                        # one semi-implicit Euler substep
    _, b = without.advance(b, p, H)
    assert np.allclose(a.qd - b.qd, H * d, rtol=0, atol=1e-13)
    assert np.allclose(a.q - b.q, H * H * d, rtol=0, atol=1e-13)


@pytest.mark.parametrize("integrator", ["semi_implicit_euler", "rk4"])
def test_paper_disturbance_in_the_kernel_equals_the_python_closed_form(sim2, integrator):
    """The disturbance evaluated inside the kernel (kind code) against the same closed form
    written in numpy, passed as an arbitrary callable (tabulated at the stage times)."""
    arm = sim2.true_arm()
    offsets = np.array([4.0, 4.0, 3.0, 3.0, 5.0, 3.0])

    def closed_form(t):
        base = np.tile([np.sin(t), np.cos(t), np.sin(0.5 * t)], 2)
        return base + offsets if 14.0 <= t < 20.0 else base

    cmd = np.array([1.0, -2.0, 3.0, 0.5, 0.0, 4.0])
    states = []
    for d in (paper_disturbance(2), closed_form):
        plant = SimulatedPlant(arm, disturbance=d, integrator=integrator)
        state = plant.initial_state(0.2 * Q0)._replace(t=13.95)
        for k in range(1, 11):                     # across the window's opening at 14 s
            _, state = plant.advance(state, cmd, 13.95 + 0.01 * k)
        states.append(state)
    assert np.abs(states[0].q).max() < 1.0
    assert np.allclose(states[0].q, states[1].q, rtol=1e-13, atol=1e-13)
    assert np.allclose(states[0].qd, states[1].qd, rtol=1e-13, atol=1e-13)
    for t in (0.3, 14.0, 19.999, 20.0):
        assert np.array_equal(paper_disturbance(2)(t), closed_form(t))


def test_singular_inertia_is_a_simulation_error_naming_time_and_q(sim2):
    plant = make_plant(sim2)
    params = list(plant._model)
    params[3] = np.zeros_like(params[3])          # no mass anywhere: B = 0
    plant._model = tuple(params)
    state = plant.initial_state(Q0)._replace(t=1.5)
    with pytest.raises(SimulationError, match=r"singular inertia at t=1\.5000 s \(q=\[ ?0\.3"):
        plant.advance(state, np.zeros(plant.m), 1.502)


def test_zero_length_advance_returns_the_same_arrays_and_checks_the_range(sim2):
    plant = make_plant(sim2)
    state = plant.initial_state(Q0, QD0)
    p_meas, same = plant.advance(state, np.zeros(plant.m), 0.0)
    assert same.q is state.q and same.qd is state.qd and p_meas is state.p_actual
    bad = plant.initial_state(np.array([0.0, 0.0, -1.5, 0.0, 0.0, 0.0]))
    with pytest.raises(SimulationError, match=r"seg1 length -0\.5 m"):
        plant.advance(bad, np.zeros(plant.m), 0.0)


# --------------------------------------------------------------------------------- mocap
@settings(max_examples=50, deadline=None)
@given(w=st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
       tiny=st.booleans())
def test_rotation_from_vector_is_scipys_rotation(w, tiny):
    from scipy.spatial.transform import Rotation

    w = np.array(w) * (1e-13 if tiny else 1.0)
    R = np.empty((3, 3))
    mk.rotation_from_vector(w, R)
    # below 1e-12 rad the axis is not normalised: the identity to within the angle
    assert np.allclose(R, Rotation.from_rotvec(w).as_matrix(), rtol=0,
                       atol=1e-12 if tiny else 1e-14)
    assert np.allclose(R @ R.T, np.eye(3), rtol=0, atol=1e-14)


def test_mocap_noise_is_composed_in_the_body_frame_from_the_documented_draws():
    sc = load_scenario(CONFIG / "paper_experiment.yaml")
    arm = sc.true_arm()
    params = {"position_noise_m": 1e-3, "rotation_noise_rad": 0.05, "drop_probability": 0.3}
    mocap = MocapEmulator(arm, params)
    q = np.array([0.1, -0.2, 0.25, 0.05])
    clean = mocap.capture(0.0, q, None).poses
    frame = mocap.capture(0.0, q, np.random.default_rng(12))
    draws = np.random.default_rng(12)
    dp = draws.normal(scale=1e-3, size=(2, 3))
    w = draws.normal(scale=0.05, size=(2, 3))
    valid = draws.random(2) >= 0.3
    from scipy.spatial.transform import Rotation

    for i in range(2):
        assert np.allclose(frame.poses[i, :3, 3], clean[i, :3, 3] + dp[i], rtol=0, atol=1e-15)
        R = clean[i, :3, :3] @ Rotation.from_rotvec(w[i]).as_matrix()
        assert np.allclose(frame.poses[i, :3, :3], R, rtol=0, atol=1e-14)
    assert np.array_equal(frame.poses[:, 3], clean[:, 3])
    assert np.array_equal(frame.valid, valid)
    assert mk.perturb_poses.nopython_signatures
