"""The kernels of the observer, the control laws and the actuator map: compiled in nopython
mode, against closed forms (the quartic root, the dead band, the sliding surface, the
saturation law), signs (an error is pushed back), the one-call box path equal to the path
around a Python ``saturate``, and the packed observer state equal to an unpacked one."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core import jit
from soft_dosmc_ros.core.actuation import ActuatorMap, ChamberLayout, Chambers, Direct, Passive
from soft_dosmc_ros.core.actuation import chambers as chambers_module
from soft_dosmc_ros.core.control import (Dosmc, DosmcGains, GcPid, GcPidGains, Ismc, IsmcGains,
                                         Reference, saturate_command)
from soft_dosmc_ros.core.control import kernels as K
from soft_dosmc_ros.core.control.common import pack_parameters, saturation_box
from soft_dosmc_ros.core.errors import DimensionError
from soft_dosmc_ros.core.model.terms import ModelTerms
from soft_dosmc_ros.core import observer as observer_module
from soft_dosmc_ros.core.observer import ObserverGains, ObserverState, SlidingModeObserver

N = 3
DT = 0.01
LIMIT = np.array([2.0, 3.0, 1.5])
SPD = np.array([[0.5, 0.1, 0.0], [0.1, 0.3, 0.05], [0.0, 0.05, 0.4]])
SETTINGS = settings(max_examples=80, deadline=None, derandomize=True)
finite = st.floats(-1e3, 1e3, allow_nan=False)
vec = st.lists(st.floats(-5.0, 5.0), min_size=N, max_size=N).map(np.array)


def terms_of(F=None, G=None, Kq=None, B=SPD):
    z = np.zeros(N)
    return ModelTerms(B=np.array(B, dtype=float), Cqd=z, G=z if G is None else G,
                      Kq=z if Kq is None else Kq, Dqd=z, F=z if F is None else F)


def box_map():
    return ActuatorMap.from_segments([Direct(LIMIT)])


def clip(tau):
    return np.clip(tau, -LIMIT, LIMIT)


LAWS = {
    "dosmc": lambda sat, **g: Dosmc(DosmcGains.from_mapping(g, N), sat),
    "dosmc_nosat": lambda sat, **g: Dosmc(DosmcGains.from_mapping(g, N), sat,
                                          use_saturation_law=False),
    "gc_pid": lambda sat, **g: GcPid(GcPidGains.from_mapping(g, N), sat),
    "ismc": lambda sat, **g: Ismc(IsmcGains.from_mapping(g, N), sat),
}


# ------------------------------------------------------------------------------ compiled
OWN_MODULES = ("soft_dosmc_ros.core.observer.", "soft_dosmc_ros.core.control.kernels.",
               "soft_dosmc_ros.core.actuation.chambers.")


def direct_calls():
    """One direct call of every kernel of these modules (a kernel called only from other
    kernels has no signature of its own in a process that loaded its callers from the
    cache), with representative arguments; returns the names called."""
    z = np.zeros(N)
    one = np.ones(N)
    B = SPD.copy()
    out = np.zeros((K.OUT_ROWS, N))
    out[K.OUT_U_C] = one
    out[K.OUT_TAU_C] = one
    out[K.OUT_TAU] = one
    sat = np.zeros(N, dtype=bool)
    law = Dosmc(DosmcGains.from_mapping({}, N), box_map().saturate)
    P = law._P
    Pg = GcPid(GcPidGains.from_mapping({}, N), clip)._P
    Pi = Ismc(IsmcGains.from_mapping({}, N), clip)._P
    obs = SlidingModeObserver(ObserverGains.from_mapping({}, N))
    packed = np.zeros((4, N))
    amap = ActuatorMap.from_segments([Passive(2), Chambers(ChamberLayout.four(
        0.0135, 210e-6, 0.5e5), 1.0)])
    t4, p4 = np.zeros(4), np.zeros(4)
    calls = {
        "observer.quartic_root": lambda: observer_module.quartic_root(1.0, 1.0, 1.0, 1.0, 2.0),
        "observer.quartic_roots_into": lambda: observer_module.quartic_roots_into(
            one, one, one, one, one, np.empty(N)),
        "observer.observer_step": lambda: observer_module.observer_step(
            obs._gains, 0.0, 1, DT, one, z, z, packed, True, np.empty((4, N))),
        "control.kernels.sign": lambda: K.sign(-2.0),
        "control.kernels.layer_sign": lambda: K.layer_sign(0.5, 1.0),
        "control.kernels.surface_point": lambda: K.surface_point(0.1, 0.2, 2.6, 1.9, 0.55,
                                                                 0.01, 1.0, -1.0),
        "control.kernels.all_finite": lambda: K.all_finite(B),
        "control.kernels.scalars": lambda: K.scalars(P),
        "control.kernels.clip_to_box": lambda: K.clip_to_box(P, out.copy()),
        "control.kernels.sgn_into": lambda: K.sgn_into(one, z, np.empty(N)),
        "control.kernels.sig_into": lambda: K.sig_into(one, one, z, np.empty(N)),
        "control.kernels.sliding_surface_into": lambda: K.sliding_surface_into(
            one, one, one, one, 0.55, 0.01, np.empty((3, N))),
        "control.kernels.mat_vec": lambda: K.mat_vec(B, one, np.empty(N)),
        "control.kernels.solve_finite": lambda: K.solve_finite(B, one, np.empty(N)),
        "control.kernels.command_from_u": lambda: K.command_from_u(B, out.copy()),
        "control.kernels.command_from_tau": lambda: K.command_from_tau(B, out.copy()),
        "control.kernels.round_trip": lambda: K.round_trip(B, out.copy(), sat),
        "control.kernels.integral_update": lambda: K.integral_update(z, DT, True, out.copy(),
                                                                     sat, False),
        "control.kernels.zeta_update": lambda: K.zeta_update(P, DT, z, one, one, np.empty(N)),
        "control.kernels.dosmc_command": lambda: K.dosmc_command(P, one, z, z, z, z, z, z, z,
                                                                 B, out.copy()),
        "control.kernels.dosmc_finish": lambda: K.dosmc_finish(P, DT, z, B, out.copy(), sat),
        "control.kernels.dosmc_step_box": lambda: K.dosmc_step_box(
            P, DT, one, z, z, z, z, z, z, z, B, out.copy(), sat),
        "control.kernels.gc_pid_command": lambda: K.gc_pid_command(Pg, one, z, z, z, z, z, z,
                                                                   B, out.copy()),
        "control.kernels.pid_finish": lambda: K.pid_finish(True, DT, z, B, out.copy(), sat),
        "control.kernels.gc_pid_step_box": lambda: K.gc_pid_step_box(
            Pg, DT, one, z, z, z, z, z, z, B, out.copy(), sat),
        "control.kernels.ismc_command": lambda: K.ismc_command(Pi, one, z, z, z, z, z, z, B,
                                                               out.copy()),
        "control.kernels.ismc_step_box": lambda: K.ismc_step_box(
            Pi, DT, one, z, z, z, z, z, z, B, out.copy(), sat),
        "actuation.chambers.clip_box": lambda: chambers_module.clip_box(one, -one, one,
                                                                        np.empty(N)),
        "actuation.chambers.all_finite_1d": lambda: chambers_module.all_finite_1d(one),
        "actuation.chambers.structured_inputs": lambda: amap._inputs(t4, p4),
    }
    for call in calls.values():
        call()
    return {f"soft_dosmc_ros.core.{name}" for name in calls}


def test_every_kernel_of_the_observer_laws_and_actuator_map_compiled_in_nopython_mode():
    called = direct_calls()
    own = {name for name in jit.KERNELS if name.startswith(OWN_MODULES)}
    assert own == called, f"kernels without a direct call here: {sorted(own - called)}"
    for name in own:
        dispatcher = jit.KERNELS[name]
        assert dispatcher.signatures, name
        assert dispatcher.nopython_signatures, f"{name} compiled outside nopython mode"


# ------------------------------------------------------------------------------ observer
@SETTINGS
@given(a1=st.floats(0.0, 1e2), a2=st.floats(1.0, 10.0), a3=st.floats(0.0, 1e2),
       a4=st.floats(0.0, 1e2), log_r=st.floats(-10.0, 6.0))
def test_quartic_root_solves_the_quartic_and_is_monotone(a1, a2, a3, a4, log_r):
    R = 10.0 ** log_r
    r = observer_module.quartic_root(a1, a2, a3, a4, R)
    assert r >= 0.0
    residual = r * (a1 + r * (a2 + r * (a3 + r * a4))) - R
    assert abs(residual) <= 1e-12 * R
    assert observer_module.quartic_root(a1, a2, a3, a4, 2.0 * R) > r
    assert observer_module.quartic_root(a1, a2, a3, a4, 0.0) == 0.0
    assert math.isnan(observer_module.quartic_root(a1, a2, a3, a4, math.nan))


@SETTINGS
@given(frac=st.floats(-1.0, 1.0), d0=finite, F=st.floats(-10, 10), u=st.floats(-10, 10))
def test_dead_band_gives_e_plus_exactly_zero(frac, d0, F, u):
    """|c| <= h^2 k2 / 2 (phi = 0): the velocity error after the step is exactly 0 and
    d_hat absorbs c / h."""
    obs = SlidingModeObserver(ObserverGains.from_mapping({}, 1))
    k2 = obs.gains.k2[0]
    c = frac * 0.5 * DT * DT * k2
    qd = 0.3
    # choose x2_hat so that c = qd - x2_hat - h (a + d_hat), a = F + u (F_prev = F)
    x2_hat = qd - c - DT * (F + u + d0)
    state = obs.initial_state(1, qd=[x2_hat], d_hat=[d0])
    c_actual = qd - x2_hat - DT * ((0.5 * (F + F) + u) + d0)
    out, new = obs.step(state, dt=DT, qd=[qd], F=[F], u=[u])
    if abs(c_actual) <= 0.5 * DT * DT * k2 * (1.0 - 1e-9):     # inside, not on, the band
        assert out.qd_hat[0] == qd
        assert out.d_hat[0] == d0 + c_actual / DT
    assert new.qd_prev[0] == qd and new.F_prev[0] == F


def test_observer_pushes_d_hat_toward_an_unexplained_acceleration():
    """Sign: a measured velocity above the model's prediction (positive unexplained
    acceleration) makes d_hat grow positive; the opposite sign, negative."""
    obs = SlidingModeObserver(ObserverGains.from_mapping({}, 2))
    for sign in (1.0, -1.0):
        state = obs.initial_state(2)
        qd = np.zeros(2)
        for k in range(400):
            qd = qd + DT * sign * np.array([1.0, 2.0])     # d = +-(1, 2), F = u = 0
            out, state = obs.step(state, dt=DT, qd=qd, F=np.zeros(2), u=np.zeros(2))
            if k == 20:
                assert np.all(np.sign(out.d_hat) == sign)
        np.testing.assert_allclose(out.d_hat, sign * np.array([1.0, 2.0]), rtol=1e-4)


@SETTINGS
@given(x2=vec, d=vec, qd_prev=vec, F_prev=vec, qd=vec, F=vec, u=vec,
       phi=st.sampled_from([0.0, 0.02]), substeps=st.sampled_from([1, 3]))
def test_packed_and_unpacked_states_step_identically(x2, d, qd_prev, F_prev, qd, F, u, phi,
                                                     substeps):
    """A state made by step (packed rows) and the same state built by hand, or by
    dataclasses.replace, give the same step; replace really replaces (no stale rows)."""
    obs = SlidingModeObserver(ObserverGains.from_mapping({"phi": phi, "substeps": substeps},
                                                         N))
    start = obs.initial_state(N, qd=x2, d_hat=d)
    _, packed = obs.step(start, dt=DT, qd=qd_prev, F=F_prev, u=u)
    by_hand = ObserverState(packed.x2_hat.copy(), packed.d_hat.copy(), packed.qd_prev.copy(),
                            packed.F_prev.copy())
    a, sa = obs.step(packed, dt=DT, qd=qd, F=F, u=u)
    b, sb = obs.step(by_hand, dt=DT, qd=qd, F=F, u=u)
    assert np.array_equal(a.d_hat, b.d_hat) and np.array_equal(a.qd_hat, b.qd_hat)
    assert np.array_equal(sa.qd_prev, sb.qd_prev) and np.array_equal(sa.F_prev, sb.F_prev)
    other = replace(packed, d_hat=packed.d_hat + 1.0)
    c, _ = obs.step(other, dt=DT, qd=qd, F=F, u=u)
    expected, _ = obs.step(ObserverState(other.x2_hat, other.d_hat, other.qd_prev,
                                         other.F_prev), dt=DT, qd=qd, F=F, u=u)
    assert np.array_equal(c.d_hat, expected.d_hat)
    assert not np.array_equal(c.d_hat, a.d_hat)


def test_observer_state_arrays_are_read_only_and_checked():
    obs = SlidingModeObserver(ObserverGains.from_mapping({}, N))
    out, state = obs.step(obs.initial_state(N), dt=DT, qd=np.ones(N), F=np.zeros(N),
                          u=np.zeros(N))
    for arr in (out.d_hat, out.qd_hat, state.qd_prev, state.F_prev):
        with pytest.raises(ValueError):
            arr[0] = 1.0
    with pytest.raises(DimensionError, match="observer state"):
        obs.step(ObserverState(np.zeros(2), np.zeros(N), np.zeros(N)), dt=DT, qd=np.ones(N),
                 F=np.zeros(N), u=np.zeros(N))


# ------------------------------------------------------------------------------ surface
@SETTINGS
@given(e=st.floats(-2.0, 2.0), ed=st.floats(-5.0, 5.0), nu=st.floats(0.51, 0.99),
       delta=st.floats(1e-3, 0.2))
def test_surface_point_closed_forms(e, ed, nu, delta):
    alpha, beta = 2.6, 1.9
    iota1 = (2 - nu) * delta ** (nu - 1)
    iota2 = (nu - 1) * delta ** (nu - 2)
    s, s_nu, sdot = K.surface_point(e, ed, alpha, beta, nu, delta, iota1, iota2)
    sig = math.copysign(abs(e) ** nu, e) if e else 0.0
    if abs(e) >= delta:
        assert s_nu == pytest.approx(sig, rel=1e-14)
        assert sdot == pytest.approx(nu * abs(e) ** (nu - 1) * ed, rel=1e-13, abs=1e-300)
    elif ed + alpha * e + beta * sig != 0.0:
        assert s_nu == pytest.approx((iota1 + iota2 * abs(e)) * e, rel=1e-14, abs=1e-300)
        assert sdot == pytest.approx((iota1 + 2 * iota2 * abs(e)) * ed, rel=1e-13,
                                     abs=1e-300)
    assert s == pytest.approx(ed + alpha * e + beta * s_nu, rel=1e-14, abs=1e-14)
    # odd
    assert K.surface_point(-e, -ed, alpha, beta, nu, delta, iota1, iota2)[1] == -s_nu


@SETTINGS
@given(e=st.floats(-0.5, 0.5), nu=st.floats(0.51, 0.99), delta=st.floats(1e-3, 0.1))
def test_surface_rate_is_the_finite_difference_along_ed(e, nu, delta):
    assume_ok = abs(abs(e) - delta) > 1e-5 and abs(e) > 1e-5
    iota1 = (2 - nu) * delta ** (nu - 1)
    iota2 = (nu - 1) * delta ** (nu - 2)
    ed, h = 0.7, 1e-7
    plus = K.surface_point(e + h, ed, 2.6, 1.9, nu, delta, iota1, iota2)[1]
    minus = K.surface_point(e - h, ed, 2.6, 1.9, nu, delta, iota1, iota2)[1]
    sdot = K.surface_point(e, ed, 2.6, 1.9, nu, delta, iota1, iota2)[2]
    if assume_ok:
        assert sdot == pytest.approx((plus - minus) / (2 * h) * ed, rel=1e-4)


# ------------------------------------------------------------------------------ saturation law
def test_zeta_stays_exactly_zero_without_saturation():
    law = LAWS["dosmc"](box_map().saturate)
    state = law.initial_state(N)
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.normal(size=N) * 0.003
        out, state = law.step(state, dt=DT, q=q, qd=rng.normal(size=N) * 0.003,
                              reference=Reference(np.zeros(N)), terms=terms_of(),
                              d_hat=rng.normal(size=N) * 0.1)
        assert not out.saturated.any()
        assert np.array_equal(state.zeta, np.zeros(N))
        assert np.array_equal(out.delta_u, np.zeros(N))
        assert out.u is out.u_c


@SETTINGS
@given(z0=st.floats(-2.0, 2.0).filter(lambda z: abs(z) > 1e-3), hbar1=st.floats(0.6, 10.0),
       hbar2=st.floats(0.0, 5.0), rho=st.floats(0.1, 0.9), steps=st.integers(1, 4))
def test_zeta_update_without_input_is_the_exact_decay(z0, hbar1, hbar2, rho, steps):
    """Delta_u = 0: per substep, the exponential decay then |zeta|^(1-rho) shrinking by
    (1-rho) hbar2 h, clamped at 0, and no radial term."""
    P = pack_parameters(1, [[0.0], [0.0], [0.0], [0.0], [0.0], [hbar1], [hbar2]],
                        [0.55, 0.01, 1.0, -1.0, rho, 1e-3, 0.0, 1.0, steps], None)
    z = np.empty(1)
    K.zeta_update(P, DT, np.array([z0]), np.zeros(1), np.array([1.0]), z)
    h = DT / steps
    expected = z0
    for _ in range(steps):
        expected *= math.exp(-hbar1 * h)
        m = abs(expected) ** (1 - rho) - (1 - rho) * hbar2 * h
        expected = math.copysign(max(m, 0.0) ** (1 / (1 - rho)), expected)
    assert z[0] == pytest.approx(expected, rel=1e-12, abs=1e-300)


def test_zeta_pull_holds_the_sphere_and_an_outward_pull_grows_it():
    law = LAWS["dosmc"](box_map().saturate)
    du = np.array([5.0, -3.0, 1.0])
    zeta = np.zeros(N)
    for _ in range(200):
        zeta = law._zeta_update(zeta, du, du, DT)          # s.du > 0: inward, held at sigma
    assert np.linalg.norm(zeta) == pytest.approx(law.gains.sigma, rel=1e-12)
    assert np.all(np.sign(zeta) == np.sign(du))
    grown = np.zeros(N)
    for _ in range(200):
        grown = law._zeta_update(grown, du, -du, DT)       # s.du + |du|^2/2 < 0: outward
    assert np.linalg.norm(grown) > 10 * law.gains.sigma


# ------------------------------------------------------------------------------ signs
@pytest.mark.parametrize("name", sorted(LAWS))
@pytest.mark.parametrize("i", range(N))
def test_a_positive_error_gives_a_command_that_pushes_it_back(name, i):
    """B = I, no drift: e_i > 0 (q above the reference) gives tau_i < 0 on that coordinate
    and leaves the others at 0; e_i < 0 the opposite."""
    law = LAWS[name](lambda t: t)
    for sign in (1.0, -1.0):
        q = np.zeros(N)
        q[i] = sign * 0.2
        out, _ = law.step(law.initial_state(N), dt=DT, q=q, qd=np.zeros(N),
                          reference=Reference(np.zeros(N)), terms=terms_of(B=np.eye(N)))
        assert np.sign(out.tau[i]) == -sign
        assert np.all(out.tau[np.arange(N) != i] == 0.0)


def test_a_velocity_error_is_damped_and_d_hat_is_cancelled():
    law = LAWS["dosmc"](lambda t: t)
    state = law.initial_state(N)
    common = dict(dt=DT, q=np.zeros(N), reference=Reference(np.zeros(N)),
                  terms=terms_of(B=np.eye(N)))
    moving, _ = law.step(state, qd=np.array([0.5, 0.0, 0.0]), **common)
    assert moving.tau[0] < 0.0
    pushed, _ = law.step(state, qd=np.zeros(N), d_hat=np.array([0.0, 2.0, 0.0]), **common)
    np.testing.assert_allclose(pushed.tau, [0.0, -2.0, 0.0])


# ------------------------------------------------------------------------------ box path
def test_saturation_box_recognises_only_box_maps():
    box = box_map()
    lo, hi = saturation_box(box.saturate)
    np.testing.assert_array_equal(hi, LIMIT)
    np.testing.assert_array_equal(lo, -LIMIT)
    three = ChamberLayout.three(0.0135, 210e-6, 0.5e5, start_azimuth_rad=0.3)
    assert saturation_box(ActuatorMap.from_segments([Chambers(three, 1.0)]).saturate) is None
    assert saturation_box(clip) is None
    assert LAWS["dosmc"](box.saturate)._clips and not LAWS["dosmc"](clip)._clips


@SETTINGS
@given(name=st.sampled_from(sorted(LAWS)), q=vec, qd=vec, q_d=vec, d_hat=vec, F=vec, G=vec,
       scale=st.floats(0.01, 20.0), steps=st.integers(1, 3))
def test_one_call_box_path_equals_the_path_around_python_saturate(name, q, qd, q_d, d_hat, F,
                                                                 G, scale, steps):
    """The same law with the box map's saturate (one kernel) and with the same clip as a
    plain callable (two kernels around it): identical outputs and states, tick after tick."""
    laws = [LAWS[name](s) for s in (box_map().saturate, clip)]
    states = [law.initial_state(N) for law in laws]
    terms = terms_of(F=F * scale, G=G * scale, Kq=0.1 * q)
    ref = Reference(q_d * 0.1, qd_d=0.1 * qd)
    for k in range(steps):
        outs = []
        for j, law in enumerate(laws):
            out, states[j] = law.step(states[j], dt=DT, q=q * scale, qd=qd, reference=ref,
                                      terms=terms, d_hat=d_hat)
            outs.append(out)
        a, b = outs
        for key in ("tau", "u", "u_c", "delta_u", "saturated"):
            assert np.array_equal(getattr(a, key), getattr(b, key)), key
        for key in a.extras:
            assert np.array_equal(a.extras[key], b.extras[key]), key
        assert np.all(np.abs(a.tau) <= LIMIT)
        np.testing.assert_allclose(SPD @ a.u, a.tau, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(a.delta_u, a.u - a.u_c)
        assert np.array_equal(np.abs(a.tau[a.saturated]), LIMIT[a.saturated])
        if not a.saturated.any():
            assert a.u is a.u_c and np.array_equal(a.delta_u, np.zeros(N))
        q = q + DT * qd


def test_round_trip_kernel_solves_only_when_something_saturated():
    B = SPD.copy()
    out = np.zeros((K.OUT_ROWS, N))
    out[K.OUT_U_C] = [1.0, -2.0, 0.5]
    assert K.command_from_u(B, out) == 0
    np.testing.assert_allclose(out[K.OUT_TAU_C], B @ out[K.OUT_U_C], rtol=1e-15)
    out[K.OUT_TAU] = out[K.OUT_TAU_C]
    sat = np.empty(N, dtype=bool)
    assert K.round_trip(B, out, sat) == 0 and not sat.any()
    assert np.array_equal(out[K.OUT_U], out[K.OUT_U_C])
    assert np.array_equal(out[K.OUT_DELTA_U], np.zeros(N))
    out[K.OUT_TAU, 1] = 0.0
    assert K.round_trip(B, out, sat) == K.SATURATED and sat.tolist() == [False, True, False]
    np.testing.assert_allclose(B @ out[K.OUT_U], out[K.OUT_TAU], atol=1e-14)
    assert K.round_trip(np.zeros((N, N)), out, sat) == K.U_SINGULAR


def test_kernel_status_codes_become_the_named_errors():
    law = LAWS["dosmc"](box_map().saturate)
    args = dict(dt=DT, q=np.zeros(N), qd=np.zeros(N), reference=Reference(np.zeros(N)))
    with pytest.raises(ValueError, match=r"terms\.B"):
        law.step(law.initial_state(N), terms=terms_of(B=np.diag([np.nan, 1.0, 1.0])), **args)
    with pytest.raises(ValueError, match="tau_q"):            # B u_c overflows
        law.step(law.initial_state(N), terms=terms_of(F=np.array([-1e308, 0, 0]),
                                                      B=np.diag([1e10, 1.0, 1.0])), **args)
    singular = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"u: B\^-1 tau"):       # saturates, then B^-1
        law.step(law.initial_state(N), terms=terms_of(F=np.array([-10.0, 0, 0]), B=singular),
                 **args)
    with pytest.raises(DimensionError, match="dosmc"):
        law.step(type(law.initial_state(N))(np.zeros(2)), terms=terms_of(), **args)
    pid = LAWS["gc_pid"](clip)
    with pytest.raises(ValueError, match=r"u_c: B\^-1 tau_c"):
        pid.step(pid.initial_state(N), terms=terms_of(B=np.zeros((N, N))), **args)
    with pytest.raises(DimensionError, match="gc_pid"):
        pid.step(type(pid.initial_state(N))(np.zeros(4)), terms=terms_of(), **args)
    with pytest.raises(ValueError, match=r"u_c: the law produced a non-finite command"):
        saturate_command(terms_of(), clip, u_c=np.array([np.nan, 0.0, 0.0]))


# ------------------------------------------------------------------------------ actuator map
def test_structured_inputs_kernel_against_the_pair_closed_form():
    c = 0.0135 * 210e-6
    amap = ActuatorMap.from_segments([Chambers(ChamberLayout.four(0.0135, 210e-6, 0.5e5), 1.0)])
    tau = np.array([0.3 * 0.5e5 * c, -0.2 * 0.5e5 * c])
    for base in (0.0, 1e4, 4e4, 1e6):
        p = amap.inputs_for(tau, base)
        d = tau / c          # the chamber at 180 deg minus the one at 0 deg (90/270 for Dy)
        np.testing.assert_allclose([p[2] - p[0], p[3] - p[1]], d, rtol=1e-12)
        # the common mode is the base clipped to what the limits allow
        np.testing.assert_allclose([(p[0] + p[2]) / 2, (p[1] + p[3]) / 2],
                                   np.clip(base, np.abs(d) / 2, 0.5e5 - np.abs(d) / 2),
                                   rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(amap.A @ p, tau, rtol=1e-12)
    with pytest.raises(ValueError, match="tau_q"):
        amap.inputs_for([np.nan, 0.0], 0.0)
    with pytest.raises(ValueError, match="base_pressure_pa"):
        amap.inputs_for([0.0, 0.0], [0.0, np.inf, 0.0, 0.0])
