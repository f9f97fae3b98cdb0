"""The sliding-mode disturbance observer (4) and its implicit discretisation.

Test systems are closed-form: a coupled 2-DoF mass-spring-damper with pendulum-like gravity,
``B qdd + D qd + K q + g0 sin(q) = tau + B d(t)``, with constant SPD ``B`` (so ``d`` is the
lumped acceleration-level disturbance of (3)), integrated with RK4 between 100 Hz ticks.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import cho_solve

from soft_dosmc_ros.core.errors import ConfigError, DimensionError
from toy_arm import B_INV, CHOL, G0, K_DIAG, RK4_SUBSTEPS, toy_terms
from soft_dosmc_ros.core.observer import (PARAMS, ObserverGains, SlidingModeObserver,
                                          _quartic_root, phi1, phi2)

DT = 0.01                      # the 100 Hz loop
D_DIAG = np.array([0.8, 0.6])


def make_terms(q, qd):
    return toy_terms(q, qd, D_DIAG)


def plant_step(t, q, qd, tau, d_of_t):
    """Exact-enough RK4 of the true plant over one tick with ``tau`` held."""
    h = DT / RK4_SUBSTEPS

    def f(tt, qq, vv):
        acc = B_INV @ (tau - G0 * np.sin(qq) - K_DIAG * qq - D_DIAG * vv) + d_of_t(tt)
        return vv, acc

    for _ in range(RK4_SUBSTEPS):
        k1q, k1v = f(t, q, qd)
        k2q, k2v = f(t + h / 2, q + h / 2 * k1q, qd + h / 2 * k1v)
        k3q, k3v = f(t + h / 2, q + h / 2 * k2q, qd + h / 2 * k2v)
        k4q, k4v = f(t + h, q + h * k3q, qd + h * k3v)
        q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        t += h
    return q, qd


def run_open_loop(observer, d_of_t, tau_of_t, T, x2_hat0=None, d_hat0=None):
    """Observer alone on the plant driven by a known input; returns times, d_hat, d, qd_hat, qd."""
    q = np.zeros(2)
    qd = np.zeros(2)
    state = observer.initial_state(2, qd=x2_hat0 if x2_hat0 is not None else qd, d_hat=d_hat0)
    u_prev = np.zeros(2)
    t = 0.0
    log = []
    for _ in range(int(round(T / DT))):
        terms = make_terms(q, qd)
        out, state = observer.step(state, dt=DT, qd=qd, F=terms.F, u=u_prev)
        log.append((t, out.d_hat.copy(), d_of_t(t - DT / 2), out.qd_hat.copy(), qd.copy()))
        tau = tau_of_t(t)
        u_prev = cho_solve(CHOL, tau)
        q, qd = plant_step(t, q, qd, tau, d_of_t)
        t += DT
    times = np.array([row[0] for row in log])
    return (times, np.array([row[1] for row in log]), np.array([row[2] for row in log]),
            np.array([row[3] for row in log]), np.array([row[4] for row in log]))


def paper_observer(**overrides):
    return SlidingModeObserver(ObserverGains.from_mapping(overrides, 2))


# ----------------------------------------------------------------------------- Phi1, Phi2
@given(st.floats(1e-6, 1e3), st.floats(0.0, 10.0), st.sampled_from([-1.0, 1.0]))
def test_phi2_is_phi1_times_its_derivative(mag, mu, sign):
    e = sign * mag
    step = 1e-7 * mag
    derivative = (phi1(np.array(e + step), mu) - phi1(np.array(e - step), mu)) / (2 * step)
    expected = derivative * phi1(np.array(e), mu)
    assert float(phi2(np.array(e), mu)) == pytest.approx(float(expected), rel=1e-5)


@given(st.floats(-1e3, 1e3), st.floats(0.0, 10.0))
def test_phi_functions_are_odd_and_vanish_at_zero(e, mu):
    assert float(phi1(np.array(-e), mu)) == -float(phi1(np.array(e), mu))
    assert float(phi2(np.array(-e), mu)) == -float(phi2(np.array(e), mu))
    assert float(phi1(np.array(0.0), mu)) == 0.0 and float(phi2(np.array(0.0), mu)) == 0.0


# ----------------------------------------------------------------------------- implicit step
ROOT_RTOL = 1e-12


def test_quartic_root_accuracy_over_a_wide_sweep():
    rng = np.random.default_rng(7)
    for trial in range(2000):
        h = 10 ** rng.uniform(-4, -1.5)
        k1, k2 = 10 ** rng.uniform(-1, 2, size=2)
        mu = 0.0 if trial % 5 == 0 else 10 ** rng.uniform(-3, 1)
        R = 10 ** rng.uniform(-8, 4, size=6)
        a1 = np.full(6, h * k1)
        a2 = np.full(6, 1 + 2 * h * h * k2 * mu)
        a3 = np.full(6, h * k1 * mu)
        a4 = np.full(6, 1.5 * h * h * k2 * mu * mu)
        r = _quartic_root(a1, a2, a3, a4, R)
        residual = r * (a1 + r * (a2 + r * (a3 + r * a4))) - R
        assert np.all(r >= 0.0)
        assert np.all(np.abs(residual) <= ROOT_RTOL * R)



def test_quartic_root_keeps_the_dead_band_at_zero_and_propagates_nan():
    """R = 0 (dead band) gives r = 0 exactly; a NaN is passed on, never turned into a root
    (the observer's output guard must see it)."""
    one = np.ones(3)
    r = _quartic_root(one, one, one, one, np.array([0.0, np.nan, 2.0]))
    assert r[0] == 0.0 and np.isnan(r[1])
    assert r[2] * (1 + r[2] * (1 + r[2] * (1 + r[2]))) == pytest.approx(2.0, rel=1e-12)

@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=2, max_size=2),
       st.lists(st.floats(-30, 30), min_size=2, max_size=2),
       st.floats(0.0, 0.2))
def test_implicit_step_satisfies_the_backward_euler_equations(x2_err, d_hat0, phi):
    """x2_hat+ = x2_hat + h (k1 Phi1(e+) + a + d_hat+), d_hat+ = d_hat + h k2 Phi2(e+)."""
    obs = paper_observer(phi=phi)
    g = obs.gains
    qd = np.array([0.3, -0.2])
    x2_hat = qd - np.array(x2_err)
    state = obs.initial_state(2, qd=x2_hat, d_hat=np.array(d_hat0))
    F = np.array([0.5, -1.0])
    u = np.array([0.2, 0.1])
    out, new = obs.step(state, dt=DT, qd=qd, F=F, u=u)
    e_new = qd - out.qd_hat
    lhs = out.qd_hat - x2_hat
    rhs = DT * (g.k1 * phi1(e_new, g.mu, phi) + F + u + out.d_hat)
    scale = 1.0 + np.abs(np.array(x2_err)) + DT * np.abs(np.array(d_hat0))
    assert np.allclose(lhs, rhs, atol=1e-10 * scale.max())
    nonzero = e_new != 0.0
    d_step = (out.d_hat - np.array(d_hat0)) / (DT * g.k2)
    assert np.allclose(d_step[nonzero], phi2(e_new, g.mu, phi)[nonzero], atol=1e-7)
    # where e+ = 0 exactly (sign set-valued) the step lies in [-1/2, 1/2]
    assert np.all(np.abs(d_step[~nonzero]) <= 0.5 + 1e-9)
    assert np.array_equal(new.d_hat, out.d_hat)


# ----------------------------------------------------------------------------- convergence
D_CONST = np.array([1.5, -2.0])
CONST_TOL = 1e-4            # |d_hat - d| after CONST_TIME with a constant d and input
#                             (measured 4.5e-6: the trapezoidal drift makes the error O(dt^2))
CONST_TIME = 3.0
SINE_TOL = 0.03             # |d_hat - d(t - dt/2)| for |d'| <= 1 (below k2/2 = 2.8)
SINE_TIME = 1.0


def test_constant_disturbance_is_estimated():
    obs = paper_observer()
    times, d_hat, d, _, _ = run_open_loop(obs, lambda t: D_CONST,
                                          lambda t: np.array([0.4, -0.3]), T=6.0)
    after = times >= CONST_TIME
    assert np.max(np.abs(d_hat[after] - d[after])) < CONST_TOL


def test_sinusoidal_disturbance_is_tracked():
    def d_of_t(t):
        return np.array([math.sin(t), 0.5 * math.cos(2.0 * t)])

    obs = paper_observer()
    times, d_hat, d, _, _ = run_open_loop(
        obs, d_of_t, lambda t: np.array([0.5 * math.sin(1.3 * t), 0.3]), T=8.0)
    after = times >= SINE_TIME
    assert np.max(np.abs(d_hat[after] - d[after])) < SINE_TOL


LAYER_TOL = 1e-3            # with a boundary layer (linear, exponential convergence inside)
LAYER_TIME = 6.0


@pytest.mark.parametrize("overrides", [{"substeps": 5}, {"mu": 0.0}, {"phi": 0.05},
                                       {"substeps": 3, "phi": 0.01}])
def test_substeps_and_boundary_layer_also_converge(overrides):
    obs = paper_observer(**overrides)
    times, d_hat, d, _, _ = run_open_loop(obs, lambda t: D_CONST,
                                          lambda t: np.array([0.4, -0.3]), T=8.0)
    if "phi" in overrides:
        after, tol = times >= LAYER_TIME, LAYER_TOL
    else:
        after, tol = times >= CONST_TIME, CONST_TOL
    assert np.max(np.abs(d_hat[after] - d[after])) < tol


@given(st.floats(1e-4, 1.0), st.floats(0.0, 5.0))
def test_boundary_layer_functions_are_continuous_at_the_layer(phi, mu):
    edge = np.array([phi * (1 - 1e-12), phi * (1 + 1e-12)])
    for fun in (phi1, phi2):
        values = fun(edge, mu, phi)
        assert values[0] == pytest.approx(values[1], rel=1e-9, abs=1e-12)
        assert fun(np.array(-phi / 2), mu, phi) == -fun(np.array(phi / 2), mu, phi)


@pytest.mark.parametrize("x2_error,d_error", [(10.0, 20.0), (-1000.0, 500.0), (300.0, -1e4)])
def test_large_initial_errors_converge_without_blowing_up(x2_error, d_error):
    """Error dynamics with the exact d: from errors up to 1e4 the estimates settle, and never
    leave a band set by the initial error (no overshoot growth, no overflow)."""
    obs = paper_observer()
    x2_hat0 = np.array([x2_error, -x2_error])
    d_hat0 = D_CONST + np.array([d_error, -d_error])
    times, d_hat, d, qd_hat, qd = run_open_loop(obs, lambda t: D_CONST,
                                                lambda t: np.array([0.4, -0.3]), T=10.0,
                                                x2_hat0=x2_hat0, d_hat0=d_hat0)
    assert np.all(np.isfinite(d_hat)) and np.all(np.isfinite(qd_hat))
    bound = 10.0 * (abs(x2_error) + abs(d_error)) + 10.0
    assert np.max(np.abs(d_hat)) < bound
    assert np.max(np.abs(d_hat[-100:] - d[-100:])) < 1e-5
    assert np.max(np.abs(qd_hat[-100:] - qd[-100:])) < 1e-8


STEADY_CHATTER_TOL = 1e-9


def test_no_chattering_at_steady_state():
    """With phi = 0 the implicit step holds d_hat still once converged (explicit Euler would
    move it by about k2 dt / 2 = 0.028 every tick)."""
    obs = paper_observer()
    times, d_hat, _, _, _ = run_open_loop(obs, lambda t: D_CONST,
                                          lambda t: np.array([0.4, -0.3]), T=20.0)
    tail = d_hat[times >= 15.0]
    assert np.max(np.abs(np.diff(tail, axis=0))) < STEADY_CHATTER_TOL


def test_a_wrong_model_sign_is_detected():
    """Sensitivity: an observer fed the drift with the wrong sign does not estimate d."""
    obs = paper_observer()
    q = np.zeros(2)
    qd = np.zeros(2)
    state = obs.initial_state(2)
    t = 0.0
    tau = np.array([0.4, -0.3])
    for _ in range(400):
        terms = make_terms(q, qd)
        out, state = obs.step(state, dt=DT, qd=qd, F=-terms.F, u=cho_solve(CHOL, tau))
        q, qd = plant_step(t, q, qd, tau, lambda s: D_CONST)
        t += DT
    assert np.max(np.abs(out.d_hat - D_CONST)) > 0.1


# ----------------------------------------------------------------------------- interface
def test_inputs_are_checked_and_named():
    obs = paper_observer()
    state = obs.initial_state(2)
    z = np.zeros(2)
    with pytest.raises(ValueError, match="qd"):
        obs.step(state, dt=DT, qd=np.array([np.nan, 0.0]), F=z, u=z)
    with pytest.raises(ValueError, match="F"):
        obs.step(state, dt=DT, qd=z, F=np.array([np.inf, 0.0]), u=z)
    with pytest.raises(ValueError, match="u"):
        obs.step(state, dt=DT, qd=z, F=z, u=np.array([0.0, np.nan]))
    with pytest.raises(DimensionError, match="qd"):
        obs.step(state, dt=DT, qd=np.zeros(3), F=z, u=z)
    with pytest.raises(ValueError, match="dt"):
        obs.step(state, dt=0.0, qd=z, F=z, u=z)
    with pytest.raises(DimensionError):
        obs.initial_state(3)


def test_state_is_immutable_and_step_is_pure():
    obs = paper_observer()
    state = obs.initial_state(2)
    out1, new1 = obs.step(state, dt=DT, qd=np.array([1.0, 2.0]), F=np.zeros(2), u=np.zeros(2))
    out2, new2 = obs.step(state, dt=DT, qd=np.array([1.0, 2.0]), F=np.zeros(2), u=np.zeros(2))
    assert np.array_equal(out1.d_hat, out2.d_hat)
    assert np.array_equal(state.d_hat, np.zeros(2))
    with pytest.raises(ValueError):
        new1.d_hat[0] = 1.0


def test_gains_swap_keeps_state():
    obs = paper_observer()
    _, state = obs.step(obs.initial_state(2), dt=DT, qd=np.ones(2), F=np.zeros(2),
                        u=np.zeros(2))
    faster = obs.with_gains(ObserverGains.from_mapping({"k1": 20.0, "k2": 15.0}, 2))
    out, _ = faster.step(state, dt=DT, qd=np.ones(2), F=np.zeros(2), u=np.zeros(2))
    assert np.all(np.isfinite(out.d_hat))
    with pytest.raises(ConfigError):
        obs.with_gains(ObserverGains.from_mapping({}, 3))


def test_gains_parsing_and_errors():
    g = ObserverGains.from_mapping({"k1": [9.4, 8.0], "mu": 0.5, "substeps": 2}, 2)
    assert np.array_equal(g.k1, [9.4, 8.0]) and np.array_equal(g.mu, [0.5, 0.5])
    assert g.substeps == 2 and g.phi == 0.0
    with pytest.raises(ConfigError, match="observer.k3"):
        ObserverGains.from_mapping({"k3": 1.0}, 2)
    with pytest.raises(ConfigError, match="observer.k1: expected 2 values, got 3"):
        ObserverGains.from_mapping({"k1": [1.0, 2.0, 3.0]}, 2)
    with pytest.raises(ConfigError, match="observer.k2"):
        ObserverGains.from_mapping({"k2": -1.0}, 2)
    with pytest.raises(ConfigError, match="observer.mu"):
        ObserverGains.from_mapping({"mu": -0.1}, 2)
    with pytest.raises(ConfigError, match="observer.substeps"):
        ObserverGains.from_mapping({"substeps": 0}, 2)
    assert all(spec.description for spec in PARAMS)
