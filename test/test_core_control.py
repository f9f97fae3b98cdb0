"""Control laws: DOSMC (12)-(16), GC-PID and ISMC, and the shared saturation handling.

Closed loops use a coupled 2-DoF mass-spring-damper with pendulum-like gravity,
``B qdd + D qd + K q + g0 sin(q) = tau + B d``, constant SPD ``B``, RK4 between 100 Hz ticks.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core.control import (Dosmc, DosmcGains, GcPid, GcPidGains, Ismc,
                                         IsmcGains, Reference, saturate_command, sgn, sig,
                                         sliding_surface)
from soft_dosmc_ros.core.control import dosmc as dosmc_module
from soft_dosmc_ros.core.control import gc_pid as gc_pid_module
from soft_dosmc_ros.core.control import ismc as ismc_module
from soft_dosmc_ros.core.errors import ConfigError, DimensionError
from toy_arm import B_INV, B_TRUE, G0, K_DIAG, RK4_SUBSTEPS, toy_terms
from soft_dosmc_ros.core.observer import ObserverGains, SlidingModeObserver

DT = 0.01
D_DIAG = np.array([0.1, 0.1])
Q_D = np.array([1.0, -0.5])
D_CONST = np.array([1.5, -2.0])        # acceleration-level lumped disturbance


def make_terms(q, qd):
    return toy_terms(q, qd, D_DIAG)


def clip_at(limit):
    return lambda tau: np.clip(tau, -limit, limit)


def plant_step(q, qd, tau, d):
    h = DT / RK4_SUBSTEPS

    def f(qq, vv):
        return vv, B_INV @ (tau - G0 * np.sin(qq) - K_DIAG * qq - D_DIAG * vv) + d

    for _ in range(RK4_SUBSTEPS):
        k1q, k1v = f(q, qd)
        k2q, k2v = f(q + h / 2 * k1q, qd + h / 2 * k1v)
        k3q, k3v = f(q + h / 2 * k2q, qd + h / 2 * k2v)
        k4q, k4v = f(q + h * k3q, qd + h * k3v)
        q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return q, qd


def closed_loop(law, T, d=np.zeros(2), observer=None, q_d=Q_D):
    """Tick order of the nodes: observer (last applied u) -> law -> apply tau for one tick."""
    q = np.zeros(2)
    qd = np.zeros(2)
    state = law.initial_state(2)
    obs_state = observer.initial_state(2, qd=qd) if observer else None
    u_prev = np.zeros(2)
    ref = Reference(q_d)
    log = {"e": [], "tau": [], "delta_u": [], "saturated": [], "zeta": [], "u_c": []}
    for _ in range(int(round(T / DT))):
        terms = make_terms(q, qd)
        d_hat = None
        if observer is not None:
            obs_out, obs_state = observer.step(obs_state, dt=DT, qd=qd, F=terms.F, u=u_prev)
            d_hat = obs_out.d_hat
        out, state = law.step(state, dt=DT, q=q, qd=qd, reference=ref, terms=terms,
                              d_hat=d_hat)
        for key in ("tau", "delta_u", "saturated", "u_c"):
            log[key].append(getattr(out, key))
        log["e"].append(q - q_d)
        log["zeta"].append(out.extras.get("zeta", np.zeros(2)))
        assert np.all(np.isfinite(out.tau)) and np.all(np.isfinite(out.u))
        u_prev = out.u
        q, qd = plant_step(q, qd, out.tau, d)
    return {key: np.array(value) for key, value in log.items()}


def paper_observer():
    return SlidingModeObserver(ObserverGains.from_mapping({}, 2))


def dosmc(limit=1e3, use_saturation_law=True, **gains):
    return Dosmc(DosmcGains.from_mapping(gains, 2), clip_at(limit),
                 use_saturation_law=use_saturation_law)


# ----------------------------------------------------------------------------- sig / sgn
finite = st.floats(-1e6, 1e6)


@settings(deadline=None)           # the first call loads or compiles a kernel
@given(finite, st.floats(0.05, 3.0))
def test_sig_identities(x, p):
    x_arr = np.array(x)
    assert float(sig(x_arr, 1.0)) == pytest.approx(x)
    assert float(sig(-x_arr, p)) == -float(sig(x_arr, p))                 # odd
    assert abs(float(sig(x_arr, p))) == pytest.approx(abs(x) ** p)
    assert float(sig(x_arr, 0.0)) == float(np.sign(x))
    if x != 0.0:
        assert float(sig(sig(x_arr, p), 1.0 / p)) == pytest.approx(x, rel=1e-9)


@settings(deadline=None)           # the first call loads or compiles a kernel
@given(finite, st.floats(1e-6, 10.0))
def test_boundary_layer_sign(x, phi):
    value = float(sgn(np.array(x), phi))
    assert -1.0 <= value <= 1.0
    assert float(sgn(np.array(-x), phi)) == -value
    if abs(x) >= phi:
        assert value == float(np.sign(x))
    else:
        assert value == pytest.approx(x / phi)
    assert float(sgn(np.array(x), 0.0)) == float(np.sign(x))
    # per-coordinate widths, zero meaning the exact sign
    both = sgn(np.array([x, x]), np.array([phi, 0.0]))
    assert both[0] == value and both[1] == float(np.sign(x))


@settings(deadline=None)           # the first call loads or compiles a kernel
@given(finite, st.floats(0.1, 1.0), st.floats(1e-6, 10.0))
def test_sig_with_boundary_layer_matches_outside_and_is_bounded_inside(x, p, phi):
    layered = float(sig(np.array(x), p, phi))
    if abs(x) >= phi:
        assert layered == float(sig(np.array(x), p))
    else:
        assert abs(layered) <= abs(x) ** p + 1e-300


# ----------------------------------------------------------------------------- s_nu
GAINS_SURF = dict(alpha=np.array([2.6]), beta=np.array([1.9]))
C1_RTOL = 1e-6


@settings(deadline=None)           # the first call loads or compiles a kernel
@given(st.floats(0.51, 0.99), st.floats(1e-4, 0.5), st.sampled_from([-1.0, 1.0]))
def test_s_nu_is_c1_across_delta(nu, delta, side):
    """Values and slopes of s_nu match from both sides of |e| = delta (ed chosen so that
    s_bar != 0, the case where the blend applies)."""
    eps = 1e-9 * delta
    e_in = np.array([side * (delta - eps)])
    e_out = np.array([side * (delta + eps)])
    ed = np.array([1.0])
    _, s_in, sd_in = sliding_surface(e_in, ed, nu=nu, delta=delta, **GAINS_SURF)
    _, s_out, sd_out = sliding_surface(e_out, ed, nu=nu, delta=delta, **GAINS_SURF)
    assert s_in[0] == pytest.approx(s_out[0], rel=C1_RTOL)
    assert sd_in[0] == pytest.approx(sd_out[0], rel=C1_RTOL)
    assert s_out[0] == pytest.approx(side * delta ** nu, rel=C1_RTOL)


@settings(deadline=None)           # the first call loads or compiles a kernel
@given(st.floats(-1.0, 1.0), st.floats(-50.0, 50.0), st.floats(0.51, 0.99),
       st.floats(1e-4, 0.5))
def test_s_nu_is_odd_finite_and_its_rate_is_bounded(e, ed, nu, delta):
    e_arr, ed_arr = np.array([e]), np.array([ed])
    s, s_nu, sdot = sliding_surface(e_arr, ed_arr, nu=nu, delta=delta, **GAINS_SURF)
    s_m, s_nu_m, sdot_m = sliding_surface(-e_arr, -ed_arr, nu=nu, delta=delta, **GAINS_SURF)
    assert np.all(np.isfinite([s, s_nu, sdot]))
    assert s_nu_m[0] == -s_nu[0] and sdot_m[0] == pytest.approx(-sdot[0]) and \
        s_m[0] == pytest.approx(-s[0])
    iota1 = (2 - nu) * delta ** (nu - 1)
    # the slope of s_nu never exceeds iota1 (its value at e = 0) unless s_bar = 0 exactly
    assert abs(sdot[0]) <= iota1 * abs(ed) * (1 + 1e-12) + 1e-300


@settings(deadline=None)           # the first call loads or compiles a kernel
@given(st.floats(-0.3, 0.3), st.floats(0.51, 0.99), st.floats(1e-3, 0.1))
def test_s_nu_rate_is_its_derivative_along_ed(e, nu, delta):
    ed = np.array([0.7])
    h = 1e-7
    _, s_plus, _ = sliding_surface(np.array([e + h]), ed, nu=nu, delta=delta, **GAINS_SURF)
    _, s_minus, _ = sliding_surface(np.array([e - h]), ed, nu=nu, delta=delta, **GAINS_SURF)
    _, _, sdot = sliding_surface(np.array([e]), ed, nu=nu, delta=delta, **GAINS_SURF)
    if abs(abs(e) - delta) > 1e-5 and abs(e) > 1e-5:
        assert sdot[0] == pytest.approx((s_plus[0] - s_minus[0]) / (2 * h) * ed[0], rel=1e-4)


def test_s_nu_at_the_origin_and_on_s_bar_zero():
    z = np.zeros(1)
    s, s_nu, sdot = sliding_surface(z, z, nu=0.55, delta=0.01, **GAINS_SURF)
    assert s[0] == 0.0 and s_nu[0] == 0.0 and sdot[0] == 0.0
    # tiny e exactly on the terminal surface s_bar = 0 keeps the sig branch, still finite
    e = np.array([1e-200])
    ed = -(2.6 * e + 1.9 * np.abs(e) ** 0.55)
    _, _, sdot = sliding_surface(e, ed, nu=0.55, delta=0.01, **GAINS_SURF)
    assert np.isfinite(sdot[0])


# ----------------------------------------------------------------------------- saturation
def test_saturate_command_round_trip():
    terms = make_terms(np.array([0.3, -0.2]), np.array([0.1, 0.0]))
    free = saturate_command(terms, clip_at(100.0), u_c=np.array([1.0, 2.0]))
    assert not free.saturated.any() and np.array_equal(free.delta_u, np.zeros(2))
    assert np.array_equal(free.u, free.u_c)
    tight = saturate_command(terms, clip_at(0.5), tau_c=np.array([5.0, 0.2]))
    assert tight.saturated.tolist() == [True, False]
    assert np.all(np.abs(tight.tau) <= 0.5)
    assert np.allclose(B_TRUE @ tight.u, tight.tau, atol=1e-12)
    assert np.allclose(tight.delta_u, tight.u - tight.u_c)
    with pytest.raises(ValueError, match="saturate"):
        saturate_command(terms, lambda t: t * np.nan, u_c=np.ones(2))
    with pytest.raises(DimensionError, match="saturate"):
        saturate_command(terms, lambda t: np.ones(3), u_c=np.ones(2))


# ----------------------------------------------------------------------------- DOSMC
DOSMC_TOL = 1e-4           # |e| after DOSMC_TIME, constant disturbance, observer in the loop
DOSMC_TIME = 4.0


def test_dosmc_with_observer_rejects_a_constant_disturbance():
    log = closed_loop(dosmc(), T=6.0, d=D_CONST, observer=paper_observer())
    after = int(DOSMC_TIME / DT)
    assert np.max(np.abs(log["e"][after:])) < DOSMC_TOL
    assert not log["saturated"].any()
    assert np.array_equal(log["zeta"], np.zeros_like(log["zeta"]))
    assert np.array_equal(log["delta_u"], np.zeros_like(log["delta_u"]))


def test_dosmc_without_observer_keeps_a_steady_error():
    """Sensitivity of the previous test: the observer is what removes the offset."""
    log = closed_loop(dosmc(), T=6.0, d=D_CONST, observer=None)
    assert np.max(np.abs(log["e"][-50:])) > 10 * DOSMC_TOL


def test_dosmc_experiment_gains_and_boundary_layer_converge():
    gains = dict(dosmc_module.PAPER_EXPERIMENT, phi=0.05)
    log = closed_loop(dosmc(**gains), T=6.0, d=D_CONST, observer=paper_observer())
    assert np.max(np.abs(log["e"][int(DOSMC_TIME / DT):])) < 1e-3


TIGHT = 3.0                # generalized-force limit; statically 1.8 is needed at Q_D + D_CONST


@pytest.mark.parametrize("use_law", [True, False])
def test_dosmc_under_tight_saturation(use_law):
    log = closed_loop(dosmc(limit=TIGHT, use_saturation_law=use_law), T=8.0, d=D_CONST,
                      observer=paper_observer())
    assert np.max(np.abs(log["tau"])) <= TIGHT
    assert log["saturated"].any()
    sat_rows = log["saturated"].any(axis=1)
    assert np.all(np.abs(log["delta_u"][~sat_rows]) == 0.0)
    assert np.all(np.linalg.norm(log["delta_u"][sat_rows], axis=1) > 0.0)
    if use_law:
        assert np.max(np.linalg.norm(log["zeta"], axis=1)) > 0.0
        # zeta decays back to exactly 0 once saturation is over
        assert np.array_equal(log["zeta"][-1], np.zeros(2))
    else:
        assert np.array_equal(log["zeta"], np.zeros_like(log["zeta"]))
    assert np.max(np.abs(log["e"][-100:])) < 1e-3


def test_dosmc_with_and_without_16_agree_when_never_saturated():
    with_law = closed_loop(dosmc(), T=2.0, d=D_CONST, observer=paper_observer())
    without = closed_loop(dosmc(use_saturation_law=False), T=2.0, d=D_CONST,
                          observer=paper_observer())
    assert np.array_equal(with_law["tau"], without["tau"])


def test_dosmc_saturation_law_changes_the_command_when_saturated():
    with_law = closed_loop(dosmc(limit=TIGHT), T=2.0, d=D_CONST, observer=paper_observer())
    without = closed_loop(dosmc(limit=TIGHT, use_saturation_law=False), T=2.0, d=D_CONST,
                          observer=paper_observer())
    assert not np.array_equal(with_law["u_c"], without["u_c"])


def test_zeta_update_grows_when_the_pull_is_outward_and_stays_finite():
    law = dosmc()
    zeta = np.array([0.0, 0.0])
    delta_u = np.array([5.0, -3.0])
    s = -delta_u                            # s.Delta_u + |Delta_u|^2/2 < 0: outward
    for _ in range(300):
        zeta = law._zeta_update(zeta, delta_u, s, DT)
        assert np.all(np.isfinite(zeta))
    assert np.linalg.norm(zeta) > 0.5
    zeta_in = np.zeros(2)
    for _ in range(300):                     # inward pull: held on the sphere |zeta| = sigma
        zeta_in = law._zeta_update(zeta_in, delta_u, delta_u, DT)
    assert np.linalg.norm(zeta_in) == pytest.approx(law.gains.sigma, rel=1e-9)


def test_dosmc_outputs_are_finite_at_the_origin_and_inputs_are_checked():
    law = dosmc()
    state = law.initial_state(2)
    terms = make_terms(Q_D, np.zeros(2))
    out, _ = law.step(state, dt=DT, q=Q_D, qd=np.zeros(2), reference=Reference(Q_D),
                      terms=terms)
    assert np.all(np.isfinite(out.tau)) and np.allclose(out.extras["s"], 0.0)
    for name, kwargs in [("q", {"q": np.array([np.nan, 0.0])}),
                         ("qd", {"qd": np.array([0.0, np.inf])}),
                         ("d_hat", {"d_hat": np.array([np.nan, 0.0])}),
                         ("reference.q_d", {"reference": Reference(np.array([np.nan, 0.0]))}),
                         ("dt", {"dt": float("nan")})]:
        args = dict(dt=DT, q=Q_D, qd=np.zeros(2), reference=Reference(Q_D), terms=terms)
        args.update(kwargs)
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            law.step(state, **args)
    with pytest.raises(DimensionError, match="q"):
        law.step(state, dt=DT, q=np.zeros(3), qd=np.zeros(2), reference=Reference(Q_D),
                 terms=terms)



def _bits(*objs) -> dict:
    """Every array of outputs and states (extras included), for a bit-exact comparison."""
    out = {}
    for i, obj in enumerate(objs):
        fields = {k: v for k, v in vars(obj).items() if k != "_packed"}
        fields.update({f"extras.{k}": v for k, v in fields.pop("extras", {}).items()})
        out.update({f"{i}.{k}": v for k, v in fields.items()})
    return out


def assert_same_bits(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key, value in a.items():
        assert np.array_equal(b[key], value), key


def test_dosmc_and_observer_steps_take_other_input_types_unchanged():
    """The steps pass float64 vectors and a float ``dt`` through without a check call each;
    any other form (lists, int arrays, ``numpy.float64`` or int ``dt``) takes the converting
    checks and must give the same bits, and a wrong length or ``dt`` still raises naming
    the input (the reference's entries and the terms included)."""
    law = dosmc(limit=0.5)                      # saturates: the solve and zeta update run
    obs = paper_observer()
    q, qd, u = np.array([1.0, -2.0]), np.array([0.5, 0.25]), np.array([0.25, -0.5])
    terms = make_terms(q, qd)
    ref = Reference(Q_D, np.array([0.125, 0.0]), np.array([0.0, 0.375]))
    _, s_obs = obs.step(obs.initial_state(2), dt=DT, qd=qd, F=terms.F, u=u)
    o_obs, s2_obs = obs.step(s_obs, dt=DT, qd=qd, F=terms.F, u=u)
    o_law, s_law = law.step(law.initial_state(2), dt=1.0, q=q, qd=qd, reference=ref,
                            terms=terms, d_hat=o_obs.d_hat)
    assert o_law.saturated.any() and s_law.zeta.any()
    o2, s2 = obs.step(s_obs, dt=np.float64(DT), qd=qd.tolist(), F=terms.F.tolist(),
                      u=u.tolist())
    assert_same_bits(_bits(o_obs, s2_obs), _bits(o2, s2))
    listed = Reference(ref.q_d.tolist(), ref.qd_d.tolist(), ref.qdd_d.tolist())
    for dt, q_other in ((1, np.array([1, -2])), (np.float64(1.0), q.tolist())):
        o3, s3 = law.step(law.initial_state(2), dt=dt, q=q_other, qd=qd.tolist(),
                          reference=listed, terms=terms, d_hat=o_obs.d_hat.tolist())
        assert_same_bits(_bits(o_law, s_law), _bits(o3, s3))
    three = np.zeros(3)
    args = dict(dt=DT, q=q, qd=qd, reference=ref, terms=terms, d_hat=o_obs.d_hat)
    for name, kwargs in [("reference.q_d", {"reference": Reference(three)}),
                         ("reference.qd_d", {"reference": Reference(Q_D, three)}),
                         ("reference.qdd_d", {"reference": Reference(Q_D, None, three)}),
                         ("terms.F", {"terms": replace(terms, F=three)}),
                         ("terms.B", {"terms": replace(terms, B=np.eye(3))}),
                         ("d_hat", {"d_hat": three}), ("qd", {"qd": [[0.0, 0.0]]})]:
        with pytest.raises(DimensionError, match=name.replace(".", r"\.")):
            law.step(law.initial_state(2), **{**args, **kwargs})
    for name, kwargs in [("F", {"F": three}), ("u", {"u": [0.0]})]:
        with pytest.raises(DimensionError, match=name):
            obs.step(s_obs, **{**dict(dt=DT, qd=qd, F=terms.F, u=u), **kwargs})
    for bad in (float("inf"), -DT, "0.01x"):
        with pytest.raises(ValueError, match="dt"):
            law.step(law.initial_state(2), **{**args, "dt": bad})
        with pytest.raises(ValueError, match="dt"):
            obs.step(s_obs, dt=bad, qd=qd, F=terms.F, u=u)


@pytest.mark.parametrize("make_law", ["dosmc", "ismc", "gc_pid"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_every_law_names_the_non_finite_input_and_never_returns_one(make_law, bad):
    """The laws check shapes on the way in and finiteness once, on the command; a non-finite
    input must still raise, naming that input, whatever the actuator clips."""
    law = {"dosmc": lambda: dosmc(limit=1.0),
           "ismc": lambda: Ismc(IsmcGains.from_mapping({}, 2), clip_at(1.0)),
           "gc_pid": lambda: GcPid(GcPidGains.from_mapping({}, 2), clip_at(1.0))}[make_law]()
    state = law.initial_state(2)
    good = make_terms(Q_D, np.zeros(2))
    vec = np.array([bad, 0.0])
    cases = [("q", {"q": vec}), ("qd", {"qd": vec}),
             ("reference.q_d", {"reference": Reference(vec)}),
             ("reference.qd_d", {"reference": Reference(Q_D, qd_d=vec)})]
    drift = ("terms.G", "G") if make_law == "gc_pid" else ("terms.F", "F")
    cases.append((drift[0], {"terms": replace(good, **{drift[1]: vec})}))
    cases.append(("terms.B", {"terms": replace(good, B=np.diag([bad, 1.0]))}))
    if make_law == "dosmc":
        cases.append(("d_hat", {"d_hat": vec}))
    for name, kwargs in cases:
        args = dict(dt=DT, q=Q_D, qd=np.zeros(2), reference=Reference(Q_D), terms=good)
        args.update(kwargs)
        with pytest.raises(ValueError, match=name.replace(".", r"\.")):
            law.step(state, **args)


def test_saturate_command_refuses_a_non_finite_inverse_image():
    """Whatever ``saturate`` returns goes back through ``B^-1``; that result is checked too."""
    terms = replace(make_terms(Q_D, np.zeros(2)), B=np.diag([1e-300, 1.0]))
    with pytest.raises(ValueError, match=r"u: B\^-1 tau is not finite"):
        saturate_command(terms, lambda tau: np.array([1e10, 0.0]), u_c=np.zeros(2))

def test_dosmc_gain_swap_keeps_state():
    law = dosmc(limit=TIGHT)
    state = law.initial_state(2)
    terms = make_terms(np.zeros(2), np.zeros(2))
    _, state = law.step(state, dt=DT, q=np.zeros(2), qd=np.zeros(2), reference=Reference(Q_D),
                        terms=terms)
    assert np.linalg.norm(state.zeta) > 0.0
    faster = law.with_gains(DosmcGains.from_mapping({"kappa1": 8.0}, 2))
    out, new = faster.step(state, dt=DT, q=np.zeros(2), qd=np.zeros(2),
                           reference=Reference(Q_D), terms=terms)
    assert np.array_equal(out.extras["zeta"], state.zeta)
    assert faster.saturate is law.saturate


# ----------------------------------------------------------------------------- baselines
PID_TOL = 0.02             # the integral pole of the paper's PID is slow (about -Ki/Kp)


@pytest.mark.parametrize("limit", [1e3, TIGHT])
def test_gc_pid_converges_and_respects_limits(limit):
    gains = GcPidGains.from_mapping({"elastic_compensation": True}, 2)
    log = closed_loop(GcPid(gains, clip_at(limit)), T=10.0)
    assert np.max(np.abs(log["tau"])) <= limit
    err = np.max(np.abs(log["e"]), axis=1)
    assert err[-1] < PID_TOL
    assert np.all(np.diff(err[-200:]) < 0.0)          # still decreasing monotonically


def test_gc_pid_paper_gains_without_elastic_compensation_integrate_the_error_away():
    log = closed_loop(GcPid(GcPidGains.from_mapping({}, 2), clip_at(1e3)), T=30.0)
    err = np.max(np.abs(log["e"]), axis=1)
    assert err[-1] < 0.01 and err[-1] < 0.5 * err[int(5.0 / DT)]


def test_gc_pid_anti_windup_limits_the_integral():
    def run(anti_windup):
        gains = GcPidGains.from_mapping({"anti_windup": anti_windup, "ki": 5.0}, 2)
        law = GcPid(gains, clip_at(0.5))
        state = law.initial_state(2)
        terms = make_terms(np.zeros(2), np.zeros(2))
        for _ in range(200):                 # held far from the target, saturated
            _, state = law.step(state, dt=DT, q=np.zeros(2), qd=np.zeros(2),
                                reference=Reference(Q_D), terms=terms)
        return state.integral
    assert np.array_equal(run(True), np.zeros(2))
    assert np.allclose(run(False), -Q_D * 200 * DT)


ISMC_TOL = 5e-3
ISMC_TIME = 18.0           # slow pole of lambda^2 + 3 lambda + 1 is -0.38 / s


@pytest.mark.parametrize("limit", [1e3, 1.8])    # 1.67 is needed statically at Q_D
def test_ismc_converges_and_respects_limits(limit):
    log = closed_loop(Ismc(IsmcGains.from_mapping({}, 2), clip_at(limit)), T=20.0)
    assert np.max(np.abs(log["tau"])) <= limit
    assert log["saturated"].any() == (limit < 10.0)
    assert np.max(np.abs(log["e"][int(ISMC_TIME / DT):])) < ISMC_TOL


def test_ismc_reaching_gain_removes_a_constant_disturbance():
    with_ks = closed_loop(Ismc(IsmcGains.from_mapping(ismc_module.PAPER_EXPERIMENT, 2),
                               clip_at(1e3)), T=15.0, d=D_CONST)
    bare = closed_loop(Ismc(IsmcGains.from_mapping(dict(ismc_module.PAPER_EXPERIMENT,
                                                        k_s=0.0), 2), clip_at(1e3)),
                       T=15.0, d=D_CONST)
    assert np.max(np.abs(with_ks["e"][-100:])) < ISMC_TOL
    assert np.max(np.abs(bare["e"][-100:])) > 0.1


# ----------------------------------------------------------------------------- gains
@pytest.mark.parametrize("cls,prefix,key", [(DosmcGains, "dosmc.", "alpha"),
                                            (GcPidGains, "gc_pid.", "kp"),
                                            (IsmcGains, "ismc.", "k1")])
def test_gains_reject_bad_mappings(cls, prefix, key):
    with pytest.raises(ConfigError, match=prefix.replace(".", r"\.") + "bogus"):
        cls.from_mapping({"bogus": 1.0}, 2)
    with pytest.raises(ConfigError, match=prefix.replace(".", r"\.") + key +
                       ": expected 2 values, got 3"):
        cls.from_mapping({key: [1.0, 2.0, 3.0]}, 2)
    with pytest.raises(ConfigError, match=prefix.replace(".", r"\.") + key):
        cls.from_mapping({key: -1.0}, 2)
    with pytest.raises(ConfigError, match=prefix.replace(".", r"\.") + key):
        cls.from_mapping({key: "fast"}, 2)


def test_dosmc_gain_ranges_from_the_paper():
    for key, value in [("nu", 0.5), ("nu", 1.0), ("rho", 0.0), ("rho", 1.0), ("hbar1", 0.5),
                       ("sigma", 0.0), ("delta", 0.0), ("zeta_substeps", 0)]:
        with pytest.raises(ConfigError, match="dosmc." + key):
            DosmcGains.from_mapping({key: value}, 2)
    g = DosmcGains.from_mapping(dosmc_module.PAPER_SIMULATION, 6)
    assert g.alpha.shape == (6,) and g.kappa1.tolist() == [5.4] * 6
    assert g.iota1 == pytest.approx(1.45 * 0.01 ** -0.45)
    GcPidGains.from_mapping(gc_pid_module.PAPER_EXPERIMENT, 2)


@settings(max_examples=30)
@given(st.integers(1, 8))
def test_every_param_has_a_description_and_defaults_parse(n):
    for module, cls in [(dosmc_module, DosmcGains), (gc_pid_module, GcPidGains),
                        (ismc_module, IsmcGains)]:
        assert all(spec.description for spec in module.PARAMS)
        assert cls.from_mapping({}, n).n == n
