"""Tests of core/actuation: chamber geometry, ActuatorMap, pressure regulator."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from scipy.optimize import lsq_linear

from soft_dosmc_ros.core.actuation import (PARAMS, ActuatorMap, ChamberLayout, Chambers, Direct,
                                           Passive, PressureRegulator, RegulatorParams,
                                           bounded_inputs, chamber_lengths,
                                           segment_pressure_matrix)
from soft_dosmc_ros.core.errors import ConfigError, DimensionError
from soft_dosmc_ros.core.params import parse_params

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])

R = 0.0135
AREA = 210e-6
PMAX = np.array([0.55e5, 0.55e5, 0.45e5, 0.45e5])


def paper_layout():
    return ChamberLayout.four(R, AREA, PMAX)


def paper_arm():
    """The experiment: segment 1 passive, segment 2 with 4 chambers, inextensible, d = 1."""
    return ActuatorMap.from_segments([Passive(2), Chambers(paper_layout(), 1.0)])


def maps():
    """A zoo of maps: (name, map)."""
    three = ChamberLayout.three(R, AREA, 0.5e5, p_min_pa=0.02e5, start_azimuth_rad=0.3)
    four_rot = ChamberLayout.four(R, [AREA, 1.2 * AREA, AREA, 0.8 * AREA], PMAX,
                                  start_azimuth_rad=math.pi / 4)
    return {
        "paper": paper_arm(),
        "four_ext": ActuatorMap.from_segments([Chambers(paper_layout(), 0.05, True)]),
        "three": ActuatorMap.from_segments([Chambers(three, 1.0)]),
        "three_ext": ActuatorMap.from_segments([Chambers(three, 0.02, True)]),
        "four_rot": ActuatorMap.from_segments([Chambers(four_rot, 1.0)]),
        "direct": ActuatorMap.from_segments([Direct([10.0, 10.0, 15.0]),
                                             Direct([10.0, 10.0, 15.0])]),
        "mixed": ActuatorMap(7, [((5, 6), Chambers(paper_layout(), 1.0)),
                                 ((0,), Passive()),
                                 ((1, 2, 3), Chambers(three, 0.05, True)),
                                 ((4,), Direct([2.0]))]),
    }


MAPS = maps()
BOX = [k for k, v in MAPS.items() if v.is_box]


def tau_scale(amap):
    """Per-coordinate magnitude of reachable forces (for test tolerances and sampling)."""
    s = np.abs(amap.A) @ np.maximum(np.abs(amap.input_lower), np.abs(amap.input_upper))
    return np.where(s > 0.0, s, 1.0)


def p_scale(amap):
    return max(1.0, float(np.max(np.abs(np.concatenate([amap.input_lower,
                                                          amap.input_upper])))))


unit = st.floats(-1.0, 1.0, allow_nan=False)


# ---- geometry ---------------------------------------------------------------------------

def test_sign_chamber_at_zero_pushes_dx_negative():
    lay = ChamberLayout(R, [0.0], AREA, [1e5])
    A = segment_pressure_matrix(lay, 1.0, extensible=True)
    assert A.shape == (3, 1)
    assert A[0, 0] < 0.0 and A[1, 0] == 0.0 and A[2, 0] > 0.0
    np.testing.assert_allclose(A[:, 0], [-R * AREA, 0.0, AREA])
    # and the chamber at 90 deg pushes Dy negative, exactly zero on Dx
    A4 = segment_pressure_matrix(paper_layout(), 1.0, extensible=False)
    assert A4[1, 1] < 0.0 and A4[0, 1] == 0.0 and A4[1, 0] == 0.0


@SETTINGS
@given(az=st.lists(st.floats(-math.pi, math.pi), min_size=1, max_size=6),
       radius=st.floats(1e-3, 0.05), d=st.floats(1e-2, 2.0), ext=st.booleans(),
       q=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3), data=st.data())
def test_matrix_is_gradient_of_virtual_work(az, radius, d, ext, q, data):
    m = len(az)
    areas = np.array(data.draw(st.lists(st.floats(1e-5, 1e-3), min_size=m, max_size=m)))
    p = np.array(data.draw(st.lists(st.floats(0.0, 1e5), min_size=m, max_size=m)))
    lay = ChamberLayout(radius, az, areas, np.full(m, 1e5))
    q = np.array(q[:3 if ext else 2])
    L0 = 0.11
    psi = np.asarray(az)

    def lengths(qq):  # written independently of the module
        dl = qq[2] if ext else 0.0
        return L0 + dl - (radius / d) * (qq[0] * np.cos(psi) + qq[1] * np.sin(psi))

    np.testing.assert_allclose(chamber_lengths(lay, q, d, L0), lengths(q), atol=1e-12)

    def work(qq):
        return float(np.sum(areas * p * lengths(qq)))

    h = 1e-4
    grad = np.array([(work(q + h * e) - work(q - h * e)) / (2 * h) for e in np.eye(q.size)])
    A = segment_pressure_matrix(lay, d, ext)
    np.testing.assert_allclose(A @ p, grad, rtol=1e-7, atol=1e-9 * (1 + np.abs(grad).max()))


def test_layout_helpers_and_validation():
    lay = ChamberLayout.three(R, AREA, 1e5, start_azimuth_rad=0.5)
    np.testing.assert_allclose(lay.azimuths_rad, 0.5 + np.array([0, 2, 4]) * math.pi / 3)
    assert lay.area_m2.shape == (3,) and np.all(lay.p_min_pa == 0.0)
    np.testing.assert_allclose(ChamberLayout.four(R, AREA, 1e5).azimuths_rad,
                               np.deg2rad([0, 90, 180, 270]))
    with pytest.raises(ConfigError, match="p_min_pa"):
        ChamberLayout(R, [0.0, 1.0], AREA, [1e5, 1e5], p_min_pa=[0.0, 2e5])
    with pytest.raises(DimensionError, match="p_max_pa"):
        ChamberLayout(R, [0.0, 1.0], AREA, [1e5, 1e5, 1e5])
    with pytest.raises(ConfigError, match="radius_m"):
        ChamberLayout(-1.0, [0.0], AREA, [1e5])
    with pytest.raises(ConfigError, match="area_m2"):
        ChamberLayout(R, [0.0], 0.0, [1e5])
    with pytest.raises(ConfigError, match="azimuths_rad"):
        ChamberLayout(R, [np.nan], AREA, [1e5])
    with pytest.raises(ConfigError, match="reference_radius_m"):
        segment_pressure_matrix(lay, 0.0, False)


# ---- ActuatorMap: structure -------------------------------------------------------------

def test_paper_arm_structure():
    am = paper_arm()
    assert (am.n, am.m) == (4, 4) and am.is_box
    assert am.actuated.tolist() == [False, False, True, True]
    c = R * AREA
    np.testing.assert_allclose(am.tau_lower, [0, 0, -0.55e5 * c, -0.55e5 * c])
    np.testing.assert_allclose(am.tau_upper, [0, 0, 0.45e5 * c, 0.45e5 * c])
    np.testing.assert_array_equal(am.input_upper, PMAX)
    sub = am.subset([2, 3])
    assert (sub.n, sub.m) == (2, 4) and sub.is_box
    np.testing.assert_array_equal(sub.A, am.A[2:, :])
    np.testing.assert_array_equal(sub.parent_coordinates, [2, 3])
    np.testing.assert_array_equal(sub.parent_actuators, [0, 1, 2, 3])
    # reordered sub-arm: rows follow the requested order
    rev = am.subset([3, 2])
    np.testing.assert_array_equal(rev.A, am.A[[3, 2], :])
    tau = np.array([0.01, -0.02])
    np.testing.assert_allclose(rev.inputs_for(tau[::-1]), sub.inputs_for(tau))


def test_polytope_flags():
    assert not MAPS["four_ext"].is_box and not MAPS["three"].is_box
    assert not MAPS["four_rot"].is_box and not MAPS["mixed"].is_box
    with pytest.raises(ValueError, match="tau_lower"):
        MAPS["three"].tau_lower


def test_direct_and_passive_blocks():
    am = MAPS["mixed"]
    assert am.m == 4 + 3 + 1
    assert am.actuated.tolist() == [False, True, True, True, True, True, True]
    tau = np.array([5.0, 0.0, 0.0, 0.0, 7.0, 0.01, -0.01])
    sat = am.saturate(tau)
    assert sat[0] == 0.0 and sat[4] == 2.0
    p = am.inputs_for(tau)
    assert p[7] == 2.0  # the direct input is the clipped force itself
    direct = MAPS["direct"]
    assert direct.is_box
    t = np.array([12.0, -3.0, -20.0, 0.5, 11.0, 14.0])
    lim = np.array([10, 10, 15, 10, 10, 15.0])
    np.testing.assert_array_equal(direct.saturate(t), np.clip(t, -lim, lim))
    np.testing.assert_array_equal(direct.inputs_for(t, 123.0), np.clip(t, -lim, lim))
    # splitting direct and passive blocks in a subset; chambers must be whole
    sub = am.subset([4, 0])
    assert (sub.n, sub.m) == (2, 1)
    np.testing.assert_array_equal(sub.saturate([9.0, 9.0]), [2.0, 0.0])
    np.testing.assert_array_equal(sub.parent_actuators, [7])
    with pytest.raises(ConfigError, match="whole"):
        am.subset([5])
    with pytest.raises(ConfigError, match="no block"):
        ActuatorMap(3, [((0, 1), Chambers(paper_layout(), 1.0))])
    with pytest.raises(ConfigError, match="already"):
        ActuatorMap(2, [((0, 1), Chambers(paper_layout(), 1.0)), ((1,), Passive())])
    with pytest.raises(ConfigError, match="coordinate indices"):
        ActuatorMap(3, [((0, 1, 2), Chambers(paper_layout(), 1.0))])
    only_passive = ActuatorMap.from_segments([Passive(2)])
    assert only_passive.m == 0 and only_passive.inputs_for([1.0, 2.0]).shape == (0,)
    np.testing.assert_array_equal(only_passive.saturate([1.0, 2.0]), [0.0, 0.0])


def test_non_finite_and_shape_errors():
    am = paper_arm()
    with pytest.raises(ValueError, match="tau_q"):
        am.saturate([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="tau_q"):
        am.inputs_for([0.0, 0.0, np.inf, 0.0])
    with pytest.raises(ValueError, match="base_pressure_pa"):
        am.inputs_for(np.zeros(4), np.nan)
    with pytest.raises(ValueError, match="base_pressure_pa"):
        am.inputs_for(np.zeros(4), [0.0, 0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="p"):
        am.generalized_forces([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(DimensionError, match="tau_q"):
        am.saturate(np.zeros(3))
    with pytest.raises(ValueError, match="tau_q"):
        MAPS["three"].saturate([np.nan, 0.0])


# ---- ActuatorMap: solutions -------------------------------------------------------------

@SETTINGS
@given(name=st.sampled_from(sorted(MAPS)), data=st.data(),
       log_mag=st.floats(-3.0, 12.0), base=st.floats(-1e5, 2e5))
def test_inputs_within_limits_and_finite(name, data, log_mag, base):
    am = MAPS[name]
    u = np.array(data.draw(st.lists(unit, min_size=am.n, max_size=am.n)))
    tau = u * tau_scale(am) * 10.0 ** log_mag
    p = am.inputs_for(tau, base)
    assert p.shape == (am.m,) and np.isfinite(p).all()
    assert np.all(p >= am.input_lower) and np.all(p <= am.input_upper)
    sat = am.saturate(tau)
    assert np.isfinite(sat).all()
    np.testing.assert_allclose(sat, am.A @ p, rtol=1e-6, atol=1e-7 * tau_scale(am).max())


@SETTINGS
@given(name=st.sampled_from(sorted(MAPS)), data=st.data(), base_u=st.floats(0.0, 1.0))
def test_exact_when_feasible(name, data, base_u):
    am = MAPS[name]
    w = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=am.m, max_size=am.m)))
    p_true = am.input_lower + w * (am.input_upper - am.input_lower)
    tau = am.A @ p_true
    base = am.input_lower + base_u * (am.input_upper - am.input_lower)
    p = am.inputs_for(tau, base)
    tol = 1e-8 * tau_scale(am)
    np.testing.assert_allclose(am.A @ p, tau, rtol=0, atol=tol.max())
    np.testing.assert_allclose(am.saturate(tau), tau, rtol=0, atol=tol.max())


@SETTINGS
@given(name=st.sampled_from(sorted(MAPS)), data=st.data(), mag=st.floats(1.0, 50.0))
def test_infeasible_matches_lsq_linear(name, data, mag):
    am = MAPS[name]
    u = np.array(data.draw(st.lists(unit, min_size=am.n, max_size=am.n)))
    tau = u * tau_scale(am) * mag
    sat = am.saturate(tau)
    if am.m:
        ref = lsq_linear(am.A, tau, bounds=(am.input_lower, am.input_upper), method="bvls",
                         tol=1e-14)
        tau_ref = am.A @ ref.x
    else:
        tau_ref = np.zeros(am.n)
    # same objective value, and (strict convexity in tau) the same point
    tol = 1e-6 * tau_scale(am).max()
    assert np.linalg.norm(sat - tau) <= np.linalg.norm(tau_ref - tau) + tol
    np.testing.assert_allclose(sat, tau_ref, rtol=0, atol=1e-5 * tau_scale(am).max())
    p = am.inputs_for(tau)
    np.testing.assert_allclose(am.A @ p, sat, rtol=0, atol=tol)


@SETTINGS
@given(name=st.sampled_from(BOX), data=st.data(), mag=st.floats(0.0, 3.0),
       base_u=st.floats(-0.5, 1.5))
def test_box_fast_path_equals_general_solver(name, data, mag, base_u):
    am = MAPS[name]
    u = np.array(data.draw(st.lists(unit, min_size=am.n, max_size=am.n)))
    tau = u * tau_scale(am) * mag
    base = am.input_lower + base_u * (am.input_upper - am.input_lower)
    p_fast = am.inputs_for(tau, base)
    p_gen = bounded_inputs(am.A, am.input_lower, am.input_upper, tau, base)
    np.testing.assert_allclose(p_fast, p_gen, rtol=0, atol=1e-4 * p_scale(am))
    np.testing.assert_allclose(am.saturate(tau), am.A @ p_gen, rtol=0,
                               atol=1e-8 * tau_scale(am).max())
    np.testing.assert_array_equal(am.saturate(tau), np.clip(tau, am.tau_lower, am.tau_upper))


def test_base_pressure_in_null_space_pairs():
    am = paper_arm().subset([2, 3])
    c = R * AREA
    tau = np.array([0.01, -0.02])
    p = am.inputs_for(tau, 2.0e4)
    np.testing.assert_allclose(am.A @ p, tau, atol=1e-15)
    # each pair's mean sits at the base pressure, the difference makes the force
    np.testing.assert_allclose([(p[0] + p[2]) / 2, (p[1] + p[3]) / 2], [2.0e4, 2.0e4])
    np.testing.assert_allclose([p[2] - p[0], p[3] - p[1]], tau / c)
    # base 0: one chamber of each pair vents (the minimum-pressure solution)
    p0 = am.inputs_for(tau)
    assert p0[0] == 0.0 and p0[3] == 0.0
    # a base above the limits: the common mode goes as high as the limits allow
    ph = am.inputs_for(tau, 1e6)
    np.testing.assert_allclose(am.A @ ph, tau, atol=1e-15)
    assert ph[2] == pytest.approx(0.45e5) and ph[3] == pytest.approx(0.45e5)
    # per-chamber base
    pb = am.inputs_for(tau, [1e4, 2e4, 3e4, 4e4])
    np.testing.assert_allclose([(pb[0] + pb[2]) / 2, (pb[1] + pb[3]) / 2], [2e4, 3e4])
    # brute force: no exact solution is closer to the base
    base = np.array([1e4, 2e4, 3e4, 4e4])
    for mode0 in np.linspace(0, 0.55e5, 57):
        for mode1 in np.linspace(0, 0.55e5, 57):
            d0, d1 = tau / c
            q = np.array([mode0 - d0 / 2, mode1 - d1 / 2, mode0 + d0 / 2, mode1 + d1 / 2])
            if np.all(q >= 0) and np.all(q <= PMAX):
                assert np.linalg.norm(q - base) >= np.linalg.norm(pb - base) - 1e-6


def test_base_pressure_in_null_space_three_chambers():
    am = MAPS["three"]
    tau = np.array([0.02, -0.01])
    for base in (0.1e5, 0.25e5, 0.4e5):
        p = am.inputs_for(tau, base)
        np.testing.assert_allclose(am.A @ p, tau, atol=1e-10)
        # the null space of three evenly spaced equal chambers is the common mode
        assert p.mean() == pytest.approx(base, rel=1e-6)
    # base below the limits: the lowest common mode that stays feasible
    p = am.inputs_for(tau, 0.0)
    assert p.min() == pytest.approx(0.02e5, abs=1e-3)


# ---- regulator --------------------------------------------------------------------------

def test_regulator_params_spec():
    names = [s.name for s in PARAMS]
    assert names == ["time_constant_s", "rate_limit_bar_per_s", "noise_std_pa", "delay_steps"]
    prm = RegulatorParams.from_config({"time_constant_s": 0.1, "rate_limit_bar_per_s": 2.0},
                                      p_max_pa=PMAX)
    assert prm.rate_limit_pa_per_s == 2.0e5 and prm.time_constant_s == 0.1
    assert RegulatorParams.from_config({}).rate_limit_pa_per_s == math.inf
    with pytest.raises(ConfigError, match="regulator.bogus"):
        RegulatorParams.from_config({"bogus": 1.0}, prefix="regulator.")
    with pytest.raises(ConfigError, match="time_constant_s"):
        RegulatorParams.from_config({"time_constant_s": -1.0})
    assert parse_params(PARAMS, {})["delay_steps"] == 0


@pytest.mark.parametrize("dt", [0.001, 0.01, 0.3, 5.0])
def test_regulator_step_response(dt):
    T = 0.05
    reg = PressureRegulator(RegulatorParams(time_constant_s=T, p_max_pa=1e6))
    state = reg.initial_state(3)
    target = np.array([1e4, 2e4, 3e4])
    for k in range(1, 40):
        out, state = reg.step(state, target, dt)
        np.testing.assert_allclose(out.p_actual, target * (1 - np.exp(-k * dt / T)),
                                   rtol=1e-12)
        np.testing.assert_array_equal(out.p_measured, out.p_actual)
        assert np.all(out.p_actual <= target)  # no overshoot for any dt


def test_regulator_rate_limit_and_clamp():
    reg = PressureRegulator(RegulatorParams(time_constant_s=0.0, rate_limit_pa_per_s=1e5,
                                            p_min_pa=0.0, p_max_pa=PMAX))
    state = reg.initial_state(4)
    dt = 0.01
    prev = state.p
    for _ in range(100):
        out, state = reg.step(state, [1e6, 0.3e5, -5e4, 0.2e5], dt)
        assert np.all(np.abs(out.p_actual - prev) <= 1e5 * dt * (1 + 1e-12))
        assert np.all(out.p_actual >= 0.0) and np.all(out.p_actual <= PMAX)
        prev = out.p_actual
    np.testing.assert_allclose(out.p_actual, [0.55e5, 0.3e5, 0.0, 0.2e5])
    out1, _ = reg.step(reg.initial_state(4), [1e6, 0, 0, 0], dt)
    assert out1.p_actual[0] == pytest.approx(1e3)


def test_regulator_delay():
    reg = PressureRegulator(RegulatorParams(time_constant_s=0.0, delay_steps=3))
    state = reg.initial_state(2, p0=[1e3, 2e3])
    seen = []
    for k in range(6):
        out, state = reg.step(state, [1e4 * (k + 1), 0.0], 0.01)
        seen.append(out.p_actual.copy())
    np.testing.assert_allclose([s[0] for s in seen], [1e3, 1e3, 1e3, 1e4, 2e4, 3e4])
    np.testing.assert_allclose([s[1] for s in seen], [2e3, 2e3, 2e3, 0, 0, 0])


def test_regulator_nan_vents():
    reg = PressureRegulator(RegulatorParams(time_constant_s=0.0, p_max_pa=PMAX))
    state = reg.initial_state(4, p0=3e4)
    out, state = reg.step(state, [2e4, np.nan, 2e4, 2e4], 0.01)
    assert out.vented and np.all(out.p_actual == 0.0)
    out, state = reg.step(state, [2e4, 2e4, 2e4, np.inf], 0.01)
    assert out.vented and np.all(out.p_actual == 0.0)
    out, _ = reg.step(state, [2e4] * 4, 0.01)
    assert not out.vented and np.all(out.p_actual == 2e4)


def test_regulator_noise_seeded():
    reg = PressureRegulator(RegulatorParams(time_constant_s=0.02, noise_std_pa=50.0))

    def run(seed):
        rng = np.random.default_rng(seed)
        state = reg.initial_state(4)
        meas, act = [], []
        for _ in range(200):
            out, state = reg.step(state, [1e4] * 4, 0.01, rng)
            meas.append(out.p_measured)
            act.append(out.p_actual)
        return np.array(meas), np.array(act)

    m1, a1 = run(7)
    m2, a2 = run(7)
    m3, a3 = run(8)
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(a1, a3)  # noise only on the measurement
    assert not np.array_equal(m1, m3)
    noise = (m1 - a1)[20:].ravel()
    assert abs(noise.std() - 50.0) < 5.0 and abs(noise.mean()) < 5.0
    with pytest.raises(ValueError, match="rng"):
        reg.step(reg.initial_state(4), [0.0] * 4, 0.01)


def test_regulator_argument_errors():
    reg = PressureRegulator(RegulatorParams())
    state = reg.initial_state(2)
    with pytest.raises(ValueError, match="dt"):
        reg.step(state, [0.0, 0.0], 0.0)
    with pytest.raises(DimensionError, match="p_cmd"):
        reg.step(state, [0.0, 0.0, 0.0], 0.01)
    with pytest.raises(DimensionError, match="p_max_pa"):
        PressureRegulator(RegulatorParams(p_max_pa=PMAX)).initial_state(3)
    with pytest.raises(ConfigError, match="rate_limit_pa_per_s"):
        RegulatorParams(rate_limit_pa_per_s=0.0)
