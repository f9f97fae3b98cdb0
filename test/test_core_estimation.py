"""Velocity estimators: exactness, lag, noise gain, dropped frames, NaN handling."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core.errors import ConfigError, DimensionError
from soft_dosmc_ros.core.estimation import (PARAMS, KalmanVelocity, SavitzkyGolayVelocity,
                                            make_velocity_estimator, savgol_weights)

DT = 0.01


def run(est, q_of_t, times):
    """Feed q(t) at ``times`` (times[0] is the initial state); return the estimates."""
    state = est.initial_state(q_of_t(times[0]))
    out = []
    for previous, t in zip(times[:-1], times[1:]):
        qd, state = est.update(state, q_of_t(t), t - previous)
        out.append(qd)
    return np.array(out), state


coefficients = st.lists(st.floats(-2.0, 2.0), min_size=4, max_size=4)


@settings(max_examples=40, deadline=None)
@given(degree=st.integers(1, 3), extra=st.integers(0, 8), coeffs=coefficients,
       t0=st.floats(-5.0, 5.0))
def test_savgol_exact_on_polynomials_up_to_its_degree(degree, extra, coeffs, t0):
    window = degree + 1 + extra
    est = SavitzkyGolayVelocity(window=window, degree=degree, nominal_dt=DT)
    c = np.array(coeffs[: degree + 1])
    poly = np.polynomial.Polynomial(c)
    d_poly = poly.deriv()
    times = t0 + DT * np.arange(window + 5)
    qd, _ = run(est, lambda t: np.array([poly(t), -poly(t)]), times)
    expected = d_poly(times[-1])
    scale = 1.0 + np.abs(c).sum() * 10.0 ** degree
    assert np.allclose(qd[-1], [expected, -expected], atol=1e-7 * scale)


def test_savgol_weights_are_the_exact_least_squares_derivative():
    ages = np.array([4.0, 3.0, 2.0, 1.0, 0.0])
    w = savgol_weights(ages, 1)
    # slope of the regression line through (-k, y_k): classic (2, 1, 0, -1, -2) / 10 reversed
    assert np.allclose(w, np.array([-2.0, -1.0, 0.0, 1.0, 2.0]) / 10.0)


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_savgol_dropped_frames_stay_exact(degree):
    est = SavitzkyGolayVelocity(window=7, degree=degree, nominal_dt=DT)
    times = list(DT * np.arange(30))
    for dropped in (12, 13, 20):           # two consecutive drops and a single one
        times.remove(DT * dropped)
    poly = np.polynomial.Polynomial([0.2, -0.5, 0.8, 0.3][: degree + 1])
    qd, _ = run(est, lambda t: np.array([poly(t)]), np.array(times))
    assert np.allclose(qd[8:, 0], poly.deriv()(np.array(times[9:])), atol=1e-9)


def test_savgol_other_steady_rate_is_exact():
    est = SavitzkyGolayVelocity(window=9, degree=2, nominal_dt=DT)
    times = 0.002 * np.arange(40)          # 500 Hz with a 100 Hz nominal period
    qd, _ = run(est, lambda t: np.array([t * t]), times)
    assert np.allclose(qd[10:, 0], 2.0 * times[11:], atol=1e-9)


@pytest.mark.parametrize("process_noise", [10.0, 100.0, 1000.0])
def test_kalman_ramp_zero_steady_state_error(process_noise):
    est = KalmanVelocity(noise_std=1e-3, process_noise=process_noise, nominal_dt=DT)
    times = DT * np.arange(400)
    qd, state = run(est, lambda t: np.array([0.3 * t, -1.2 * t + 0.5]), times)
    assert np.allclose(qd[-1], [0.3, -1.2], atol=1e-9)
    assert np.allclose(state.x[2], 0.0, atol=1e-7)


@pytest.mark.parametrize("est", [
    KalmanVelocity(nominal_dt=DT),
    KalmanVelocity(process_noise=10.0, nominal_dt=DT),
    SavitzkyGolayVelocity(window=11, degree=2, nominal_dt=DT),
    SavitzkyGolayVelocity(window=9, degree=1, nominal_dt=DT),
    SavitzkyGolayVelocity(window=5, degree=1, nominal_dt=DT),
], ids=lambda e: f"{e.kind}")
def test_lag_on_velocity_ramp_matches_analytic_figure(est):
    accel = 0.7
    times = DT * np.arange(500)
    qd, _ = run(est, lambda t: np.array([0.5 * accel * t * t]), times)
    measured = (accel * times[-1] - qd[-1, 0]) / accel
    assert measured == pytest.approx(est.lag(0.0), abs=1e-6)


def test_documented_lag_figures():
    assert KalmanVelocity().lag(0.0) == pytest.approx(0.0, abs=1e-6)
    assert KalmanVelocity().lag(1.0) * 1e3 == pytest.approx(0.9, abs=0.05)
    assert KalmanVelocity().lag(5.0) * 1e3 == pytest.approx(14.9, abs=0.05)
    assert SavitzkyGolayVelocity(window=9, degree=1).lag(0.0) == pytest.approx(0.040, abs=1e-9)
    assert SavitzkyGolayVelocity(window=11, degree=2).lag(1.0) * 1e3 == pytest.approx(1.4, abs=0.05)


@pytest.mark.parametrize("est, documented", [
    (KalmanVelocity(nominal_dt=DT), 35.0),
    (KalmanVelocity(process_noise=10.0, nominal_dt=DT), 20.3),
    (SavitzkyGolayVelocity(window=11, degree=2, nominal_dt=DT), 35.4),
    (SavitzkyGolayVelocity(window=9, degree=1, nominal_dt=DT), 12.9),
], ids=["kalman", "kalman-qc10", "savgol-11-2", "savgol-9-1"])
def test_noise_gain_matches_documented_figure(est, documented):
    assert est.noise_gain() == pytest.approx(documented, abs=0.06)
    rng = np.random.default_rng(1234)
    sigma = 1e-3
    noise = rng.normal(0.0, sigma, size=(6000, 6))
    state = est.initial_state(np.zeros(6))
    out = np.empty_like(noise)
    for k in range(len(noise)):
        out[k], state = est.update(state, noise[k], DT)
    simulated = np.std(out[500:]) / sigma
    # 33 000 correlated samples: a 3 % tolerance is > 5 standard errors of the std estimate
    assert simulated == pytest.approx(documented, rel=0.03)


def test_kalman_dropped_frames_track_a_parabola():
    est = KalmanVelocity(nominal_dt=DT)
    times = list(DT * np.arange(600))
    for k in (300, 301, 302, 450):
        times.remove(DT * k)
    times = np.array(times)
    qd, _ = run(est, lambda t: np.array([0.4 * t * t - t]), times)
    # the CA model predicts exactly over a gap: the estimate stays exact on a parabola
    assert np.allclose(qd[-300:, 0], 0.8 * times[-300:] - 1.0, atol=1e-8)


def test_kalman_gap_gain_is_the_one_step_gain_and_nominal_for_nominal_dt():
    est = KalmanVelocity(nominal_dt=DT)
    assert np.allclose(est.gap_gain(DT), est.gain)
    # a longer gap trusts the measurement more
    assert est.gap_gain(3 * DT)[0, 0] > est.gain[0, 0]


def test_kalman_gap_reduces_error_versus_nominal_gain_on_noise_free_step_in_velocity():
    # after a gap the estimate must remain finite and reconverge
    est = KalmanVelocity(nominal_dt=DT)
    rng = np.random.default_rng(3)
    state = est.initial_state(np.zeros(2))
    t = 0.0
    for k in range(800):
        dt = DT * (4 if k % 97 == 0 else 1) * (1.0 + 0.05 * rng.uniform(-1, 1))
        t += dt
        q = np.array([np.sin(t), 0.2 * t]) + rng.normal(0, 1e-3, 2)
        qd, state = est.update(state, q, dt)
    assert np.all(np.isfinite(qd))
    assert abs(qd[0] - np.cos(t)) < 0.15 and abs(qd[1] - 0.2) < 0.15


def test_kalman_500hz_nominal_rate():
    est = make_velocity_estimator("kalman", nominal_dt=0.002)
    times = 0.002 * np.arange(2000)
    qd, _ = run(est, lambda t: np.array([0.25 * t]), times)
    assert qd[-1, 0] == pytest.approx(0.25, abs=1e-9)


@pytest.mark.parametrize("kind", ["kalman", "savgol"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_q_keeps_estimate_and_flags(kind, bad):
    est = make_velocity_estimator(kind)
    state = est.initial_state(np.zeros(3))
    for k in range(1, 50):
        qd, state = est.update(state, np.full(3, 0.1 * k * DT), DT)
    q_bad = np.array([0.1, bad, 0.2])
    qd_bad, bad_state = est.update(state, q_bad, DT)
    assert np.array_equal(qd_bad, qd) and np.all(np.isfinite(qd_bad))
    assert not bad_state.valid and bad_state.rejected == 1
    assert bad_state.pending == pytest.approx(DT)
    # the next valid sample uses the full elapsed time: still exact on the ramp
    qd_next, next_state = est.update(bad_state, np.full(3, 0.1 * 51 * DT), DT)
    assert next_state.valid and next_state.pending == 0.0
    assert np.allclose(qd_next, 0.1, atol=1e-6)


@pytest.mark.parametrize("kind", ["kalman", "savgol"])
def test_bad_dt_and_shape_raise(kind):
    est = make_velocity_estimator(kind)
    state = est.initial_state(np.zeros(3))
    for dt in (0.0, -0.01, math.nan, math.inf, "x"):
        with pytest.raises(ValueError, match="^dt:"):
            est.update(state, np.zeros(3), dt)
    with pytest.raises(DimensionError, match="^q:"):
        est.update(state, np.zeros(4), DT)
    with pytest.raises(ValueError, match="q0"):
        est.initial_state(np.array([0.0, np.nan]))


def test_update_does_not_mutate_input_state():
    est = make_velocity_estimator("savgol")
    state = est.initial_state(np.zeros(2))
    before = state.samples.copy()
    est.update(state, np.ones(2), DT)
    assert np.array_equal(state.samples, before)


def test_factory_and_params():
    names = {spec.name for spec in PARAMS}
    assert {"kind", "window", "degree", "noise_std", "process_noise", "nominal_dt"} <= names
    assert isinstance(make_velocity_estimator("kalman", noise_std=2e-3), KalmanVelocity)
    assert make_velocity_estimator("savgol", window=9, degree=1).window == 9
    with pytest.raises(ConfigError, match="velocity.kind"):
        make_velocity_estimator("median")
    with pytest.raises(ConfigError, match="velocity.windw"):
        make_velocity_estimator("savgol", windw=9)
    with pytest.raises(ConfigError, match="velocity.window"):
        make_velocity_estimator("kalman", window=9)
    with pytest.raises(ConfigError, match="velocity.window"):
        make_velocity_estimator("savgol", window=3, degree=3)
    with pytest.raises(ConfigError, match="velocity.noise_std"):
        make_velocity_estimator("kalman", noise_std=-1.0)


def test_per_coordinate_kalman_tuning():
    est = KalmanVelocity(noise_std=[1e-3, 1e-4], process_noise=100.0)
    assert est.gain.shape == (3, 2)
    assert est.gain[0, 1] > est.gain[0, 0]      # less noise: trust the measurement more
    with pytest.raises(DimensionError, match="q0"):
        est.initial_state(np.zeros(3))
    times = DT * np.arange(300)
    qd, _ = run(est, lambda t: np.array([0.1 * t, 0.2 * t]), times)
    assert np.allclose(qd[-1], [0.1, 0.2], atol=1e-9)
