"""The velocity estimators' kernels: compiled in nopython mode, exact where the model is,
the Kalman gain equal to the converged Riccati recursion, and the same answers through every
path (steady gain / gap gain, uniform / exact Savitzky-Golay weights)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core.estimation import KalmanVelocity, SavitzkyGolayVelocity, savgol_weights
from soft_dosmc_ros.core.estimation import velocity_kernels as vk
from soft_dosmc_ros.core.estimation.velocity import KalmanState

DT = 0.01


def _parabola(c0, c1, c2):
    return (lambda t: c0 + c1 * t + c2 * t * t), (lambda t: c1 + 2.0 * c2 * t)


def test_every_velocity_kernel_compiled_in_nopython_mode():
    kv = KalmanVelocity(nominal_dt=DT)
    state = kv.initial_state(np.zeros(3))
    for dt in (DT, 3 * DT):
        _, state = kv.update(state, np.ones(3), dt)
    kv.update(state, np.array([0.0, np.nan, 0.0]), DT)
    kv.gap_gain(2 * DT)
    sg = SavitzkyGolayVelocity(window=7, degree=2, nominal_dt=DT)
    s2 = sg.initial_state(np.zeros(3))
    for dt in (DT, 2 * DT, DT):
        _, s2 = sg.update(s2, np.ones(3), dt)
    for fn in (vk.kalman_update, vk.kalman_gap_gain, vk.savgol_update, vk.savgol_weights_into):
        assert fn.signatures, fn
        assert fn.nopython_signatures, fn


@pytest.mark.parametrize("noise_std, process_noise, h", [(1e-3, 100.0, 0.01), (2e-4, 10.0, 0.002),
                                                         (5e-3, 1e3, 0.02)])
def test_kalman_steady_gain_is_the_converged_riccati_recursion(noise_std, process_noise, h):
    """Iterating the Kalman covariance recursion in physical units (no scipy, no scaling)
    converges to the gain the estimator uses; the gap gain at the nominal dt is that gain."""
    est = KalmanVelocity(noise_std=noise_std, process_noise=process_noise, nominal_dt=h)
    F = np.array([[1.0, h, h * h / 2], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    Q = process_noise * np.array([[h**5 / 20, h**4 / 8, h**3 / 6],
                                  [h**4 / 8, h**3 / 3, h**2 / 2],
                                  [h**3 / 6, h**2 / 2, h]])
    R = noise_std ** 2
    P = np.eye(3)
    for _ in range(5000):
        prior = F @ P @ F.T + Q
        K = prior[:, 0] / (prior[0, 0] + R)
        P = prior - np.outer(K, prior[0])
    assert np.allclose(est.gain[:, 0], K, rtol=1e-8, atol=0.0)
    assert np.allclose(est.gap_gain(h), est.gain, rtol=1e-12, atol=0.0)


def test_kalman_update_matches_the_closed_form_of_one_step():
    est = KalmanVelocity(nominal_dt=DT)
    x = np.array([[0.1, -0.2], [0.5, 1.0], [-2.0, 3.0]])
    q = np.array([0.13, -0.18])
    for dt in (DT, 1.1 * DT, 2.5 * DT):                 # steady gain, band edge, gap gain
        qd, new = est.update(KalmanState(x.copy(), 0.0, True, 0), q, dt)
        F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        predicted = F @ x
        gain = est.gain if abs(dt / DT - 1.0) <= est.dt_tolerance else est.gap_gain(dt)
        expected = predicted + gain * (q - predicted[0])
        assert np.allclose(new.x, expected, rtol=1e-13, atol=1e-15)
        assert qd is not None and np.array_equal(qd, new.x[1])


def test_kalman_gap_gain_closed_form():
    """The gap gain from the steady posterior equals the explicit matrix products."""
    est = KalmanVelocity(noise_std=[1e-3, 3e-3], process_noise=[100.0, 20.0], nominal_dt=DT)
    for ratio in (0.3, 1.0, 2.0, 4.7):
        r = ratio
        f = np.array([[1.0, r, 0.5 * r * r], [0.0, 1.0, r], [0.0, 0.0, 1.0]])
        jerk = np.array([[r**5 / 20, r**4 / 8, r**3 / 6], [r**4 / 8, r**3 / 3, r**2 / 2],
                         [r**3 / 6, r**2 / 2, r]])
        gains = []
        for c in range(2):
            prior = f @ est._scaled_posterior[c] @ f.T + est._lambda2[c] * jerk
            gains.append(prior[:, 0] / (prior[0, 0] + 1.0) * est._unscale)
        assert np.allclose(est.gap_gain(ratio * DT), np.array(gains).T, rtol=1e-13, atol=0.0)


coefficient = st.floats(-3.0, 3.0)


@settings(max_examples=40, deadline=None)
@given(c=st.tuples(coefficient, coefficient, coefficient),
       ratios=st.lists(st.floats(0.3, 4.0), min_size=5, max_size=40),
       t0=st.floats(-2.0, 2.0))
def test_kalman_differentiates_a_parabola_exactly_at_any_dt(c, ratios, t0):
    """Started on a parabola's exact state, the constant-acceleration filter stays exact for
    any sequence of intervals, regular or not (steady gain and gap gain alike)."""
    q_of, qd_of = _parabola(*c)
    est = KalmanVelocity(nominal_dt=DT)
    x = np.array([[q_of(t0)], [qd_of(t0)], [2.0 * c[2]]])
    state = KalmanState(x, 0.0, True, 0)
    t = t0
    for ratio in ratios:
        t += ratio * DT
        qd, state = est.update(state, np.array([q_of(t)]), ratio * DT)
        assert qd[0] == pytest.approx(qd_of(t), abs=1e-9 * (1.0 + abs(qd_of(t))))
        assert state.x[2, 0] == pytest.approx(2.0 * c[2], abs=1e-6 * (1.0 + abs(c[2])))


@settings(max_examples=40, deadline=None)
@given(c=st.tuples(coefficient, coefficient, coefficient),
       drops=st.lists(st.integers(1, 3), min_size=30, max_size=60),
       window=st.integers(3, 15), base=st.sampled_from([0.002, 0.01, 0.02]))
def test_savgol_differentiates_a_parabola_exactly_with_regular_and_dropped_frames(
        c, drops, window, base):
    """Degree 2: exact once the window holds parabola samples, on a regular grid (uniform
    weights scaled by the spacing) and across dropped frames (exact weights)."""
    q_of, qd_of = _parabola(*c)
    est = SavitzkyGolayVelocity(window=window, degree=2, nominal_dt=base)
    state = est.initial_state(np.array([q_of(0.0)]))
    t = 0.0
    for k, skip in enumerate(drops):
        dt = base * skip
        t += dt
        qd, state = est.update(state, np.array([q_of(t)]), dt)
        if k >= window:
            assert qd[0] == pytest.approx(qd_of(t), abs=1e-7 * (1.0 + sum(map(abs, c))))


def test_savgol_weights_match_numpy_least_squares():
    rng = np.random.default_rng(4)
    for degree in (1, 2, 3, 5):
        ages = np.sort(rng.uniform(0.0, 0.2, degree + 6))[::-1].copy()
        ages[-1] = 0.0
        V = (-ages[:, None]) ** np.arange(degree + 1)
        # derivative at 0 of the fitted polynomial = coefficient 1 = row 1 of pinv(V)
        expected = np.linalg.lstsq(V, np.eye(len(ages)), rcond=None)[0][1]
        # the weights come from the normal equations: error ~ eps cond(V)^2
        tol = 1e-14 * np.linalg.cond(V) ** 2 * np.abs(expected).max()
        assert np.abs(savgol_weights(ages, degree) - expected).max() < tol
    with pytest.raises(np.linalg.LinAlgError):
        savgol_weights(np.array([0.0, 0.0, 0.0]), 2)          # one distinct time only


def test_nan_sample_is_rejected_before_anything_is_written():
    est = KalmanVelocity(nominal_dt=DT)
    x = np.arange(6.0).reshape(3, 2)
    out = np.full((3, 2), -7.0)
    ok = vk.kalman_update(x, np.array([0.0, np.inf]), DT, est._tuning, out)
    assert not ok and np.all(out == -7.0)
    sg = SavitzkyGolayVelocity(window=5, degree=2, nominal_dt=DT)
    s = sg.initial_state(np.zeros(2))
    samples, times, qd = (np.full_like(s.samples, -7.0), np.full_like(s.times, -7.0),
                          np.full(2, -7.0))
    left = vk.savgol_update(s.samples, s.times, np.array([np.nan, 0.0]), DT, DT, 0,
                            sg.dt_tolerance, sg._unit_weights, 2, samples, times, qd)
    assert left == -1 and np.all(samples == -7.0) and np.all(times == -7.0)
    assert np.all(qd == -7.0)


def test_rejected_samples_accumulate_into_one_gap():
    """Two NaN samples then a valid one: the same estimate as one sample after 3 dt."""
    for est in (KalmanVelocity(nominal_dt=DT), SavitzkyGolayVelocity(nominal_dt=DT)):
        q_of, _ = _parabola(0.1, 0.4, -0.7)
        a = est.initial_state(np.array([q_of(0.0)]))
        for k in range(1, 30):
            _, a = est.update(a, np.array([q_of(k * DT)]), DT)
        b = a
        for _ in range(2):
            _, b = est.update(b, np.array([math.nan]), DT)
        assert b.rejected == 2 and b.pending == pytest.approx(2 * DT)
        qd_b, b = est.update(b, np.array([q_of(32 * DT)]), DT)
        qd_a, a = est.update(a, np.array([q_of(32 * DT)]), 3 * DT)
        assert np.allclose(qd_a, qd_b, rtol=1e-12, atol=1e-12)
