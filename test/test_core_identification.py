"""Identification against the truth: simulated open-loop runs of the experiment arm whose
true plant differs from the nominal model (``plant.scale``), the default mocap noise, and the
fit of :mod:`soft_dosmc_ros.core.identification` on what the mocap saw.

What the experiment arm's data can identify (and what the tool refuses) is part of the
contract: stiffness and chamber area separately from the shipped sweep through the slow mode
(its coupling inertia is a fifth of the elastic torque there), only as their ratio from
slow or quasi-static data (the inertia is a few percent of the elastic torque, and the
default mocap noise, through those nearly collinear columns, biases both low by a third: an
errors-in-variables bias that the standard error does not show, since the true states
separate them); damping not at all at 100 Hz (its time constant D/K is a fraction of a
sample; the plant's force lead and the smoothing bias it by more than 3 % even from true
states at a 0.1 ms plant step); the regulator lag to a fraction of a percent. The last two
tests measure those biases with the refusal rules off (``RAW``).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from soft_dosmc_ros.bags.simulated import open_loop_run, sweep_profile
from soft_dosmc_ros.core.config import read_yaml
from soft_dosmc_ros.core.identification import ExcitationSchedule, Recording, identify
from soft_dosmc_ros.core.identification.excitation import BAND_HZ, _opposing_pairs
from soft_dosmc_ros.core.identification.overlay import apply_overlay, overlay_document
from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.metrics import metrics_of_run
from soft_dosmc_ros.core.simulation.scenario import load_scenario

SCENARIO = "config/paper_experiment.yaml"
ALL = {"stiffness", "damping", "area", "regulator"}


def _document(**scale):
    doc = read_yaml(SCENARIO)
    doc["sim_plant_node"]["ros__parameters"]["plant"]["scale"].update(scale)
    return doc


def _recording(scenario, run) -> Recording:
    """What the bag of the run holds, as ``soft-dosmc identify`` reads it: the mocap through
    the IK (dropped frames missing), the measurement of the end of tick k at t_k+1."""
    arm = scenario.arm
    N = run["time"].shape[0]
    q = np.full((N, arm.n), np.nan)
    valid = run["mocap_valid"].all(axis=1)
    prev = None
    for k in np.flatnonzero(valid):
        prev = arm.inverse_kinematics_from_mocap(run["mocap_poses"][k], q_prev=prev).q
        q[k] = prev
    p = np.full_like(run["p_meas"], np.nan)
    p[1:] = run["p_meas"][:-1]
    p_valid = np.isfinite(p).all(axis=1)
    return Recording(run["time"], q, valid, run["time"].copy(), run["command"], p, p_valid,
                     source="mocap")


def _excitation(doc, duration=20.0, band_hz=None):
    scenario = load_scenario(doc)
    schedule = ExcitationSchedule.for_actuation(scenario.arm.actuation, duration, scenario.seed)
    if band_hz is not None:                    # the same pairs and seed, another band
        schedule = ExcitationSchedule(schedule.lower, schedule.upper, schedule.groups, duration,
                                      scenario.seed, band_hz=band_hz)
    run = open_loop_run(scenario, schedule.command_at, duration)
    return scenario, run, _recording(scenario, run)


MISMATCH = {"stiffness": 1.3, "damping": 0.75, "chamber_area": 0.8}


@pytest.fixture(scope="module")
def mismatched():
    scenario, run, rec = _excitation(_document(**MISMATCH))
    return scenario, rec, identify(scenario.arm, rec, ["seg2"], ALL, nominal_tau=0.05)


def _estimate(result, name):
    for fit in result.segments:
        for est in fit.estimates:
            if est.name == name:
                return est
    raise KeyError(name)


def test_opposing_chambers_are_paired():
    az = np.array([np.pi / 2, -np.pi / 2, np.pi, 0.0])
    assert _opposing_pairs(az) == [(0, 1), (2, 3)]
    assert _opposing_pairs(np.array([0.0, 2.0, 4.0])) == [(0,), (1,), (2,)]


def test_excitation_stays_within_the_limits_and_is_deterministic():
    scenario = load_scenario(SCENARIO)
    act = scenario.arm.actuation
    a = ExcitationSchedule.for_actuation(act, 10.0, scenario.seed)
    b = ExcitationSchedule.for_actuation(act, 10.0, scenario.seed)
    c = ExcitationSchedule.for_actuation(act, 10.0, scenario.seed + 1)
    cmds = np.array([a.command_at(t) for t in np.arange(0.0, 10.0, 0.01)])
    assert (cmds >= act.input_lower - 1e-9).all() and (cmds <= act.input_upper + 1e-9).all()
    assert np.array_equal(cmds, np.array([b.command_at(t) for t in np.arange(0.0, 10.0, 0.01)]))
    assert not np.array_equal(cmds[500], c.command_at(5.0))
    # every chamber is driven over most of its range, and the pairs move independently
    span = cmds.max(axis=0) - cmds.min(axis=0)
    assert (span > 0.8 * act.input_upper).all()
    assert abs(np.corrcoef(cmds[:, 0], cmds[:, 2])[0, 1]) < 0.5
    # a sweep to BAND_HZ[1]: at most pi f1 dt of the range in one 10 ms tick (a step would
    # move 100 %), and its power (differential, rest removed) stays below 8 Hz, away from
    # the fast mode (44 Hz) and from where the 100 Hz derivatives lose accuracy
    f1 = BAND_HZ[1]
    assert np.abs(np.diff(cmds, axis=0)).max() < np.pi * f1 * 0.01 * 1.02 * act.input_upper.max()
    x = (cmds[:, 1] - cmds[:, 0]) / act.input_upper[0]
    power = np.abs(np.fft.rfft(x - x.mean())) ** 2
    freq = np.fft.rfftfreq(x.shape[0], 0.01)
    assert power[freq > 8.0].sum() < 0.01 * power.sum()
    assert power[(freq > 4.0) & (freq < 6.5)].sum() > 0.15 * power.sum()   # the slow mode


def test_stiffness_area_and_regulator_lag_within_3_percent_with_intervals(mismatched):
    scenario, _, result = mismatched
    truth = {"seg2.stiffness[0]": 1.2544 * MISMATCH["stiffness"],
             "seg2.stiffness[1]": 1.2544 * MISMATCH["stiffness"],
             "seg2.area_scale": MISMATCH["chamber_area"]}
    for name, value in truth.items():
        est = _estimate(result, name)
        print(f"{name}: {est.value:.5f} [{est.ci[0]:.5f}, {est.ci[1]:.5f}], truth {value:.5f}")
        assert est.refused is None and est.note is None
        assert abs(est.value / value - 1.0) < 0.03
        assert est.ci[0] <= value <= est.ci[1]
    tau = result.regulator.estimate
    print(f"regulator: {tau.value * 1e3:.4f} ms [{tau.ci[0] * 1e3:.4f}, {tau.ci[1] * 1e3:.4f}]")
    assert tau.refused is None
    assert abs(tau.value / 0.03 - 1.0) < 0.03 and tau.ci[0] <= 0.03 <= tau.ci[1]


def test_the_damping_is_refused_and_the_overlay_holds_what_was_identified(mismatched):
    _, _, result = mismatched
    for i in (0, 1):
        damping = _estimate(result, f"seg2.damping[{i}]")
        assert damping.refused and "D/K" in damping.refused and "sampling period" in damping.refused
    overlay = overlay_document(result, load_scenario(SCENARIO).arm)
    arm = overlay["/**"]["ros__parameters"]["arm"]["seg2"]
    assert set(arm) == {"stiffness", "chambers"}          # refused values are not written
    assert arm["chambers"]["area_m2"] == pytest.approx(0.00084 * MISMATCH["chamber_area"],
                                                       rel=0.03)
    assert overlay["sim_plant_node"]["ros__parameters"]["plant"]["regulator"][
        "time_constant_s"] == pytest.approx(0.03, rel=0.03)


def test_with_the_area_known_the_stiffness_itself_is_within_3_percent():
    # the damping is fitted too: refused, it stays free to absorb the plant's force lead
    # (held at its nominal value the stiffness came out 0.55 % high, outside its interval)
    scenario, _, rec = _excitation(_document(stiffness=0.7), duration=12.0)
    result = identify(scenario.arm, rec, ["seg2"], {"stiffness", "damping"}, nominal_tau=0.03)
    for i in (0, 1):
        est = _estimate(result, f"seg2.stiffness[{i}]")
        truth = 1.2544 * 0.7
        print(f"{est.name}: {est.value:.5f} [{est.ci[0]:.5f}, {est.ci[1]:.5f}], truth {truth}")
        assert est.refused is None and est.note is None
        # without the sampling-bias correction +0.55 % and +1.1 %, outside a +-0.2 % interval
        assert abs(est.value / truth - 1.0) < 0.03 and est.ci[0] <= truth <= est.ci[1]
        assert est.correction != 0.0
    assert _estimate(result, "seg2.area_scale").refused == "not requested (--fit)"


def test_a_quasi_static_sweep_fixes_only_the_ratio_and_says_so():
    scenario = load_scenario(_document(stiffness=1.2, chamber_area=0.9))
    act = scenario.arm.actuation
    run = open_loop_run(scenario, lambda t: sweep_profile(act.input_upper, act.input_lower,
                                                          8.0, t), 8.0)
    result = identify(scenario.arm, _recording(scenario, run), ["seg2"], ALL, nominal_tau=0.03)
    area = _estimate(result, "seg2.area_scale")
    assert area.refused and "not separable" in area.refused
    fit = result.segments[0]
    assert fit.excitation["inertia_over_stiffness"] < 0.01


def test_identified_overlay_tracks_better_than_the_nominal_file_on_the_mismatched_plant(
        mismatched):
    """DOSMC on the mismatched plant, once with the nominal model and once with the overlay
    (the plant kept the same to 0.1 %: its scale factors are relative to the model, so they
    are compensated for the overlay's stiffness)."""
    scenario, _, result = mismatched
    nominal_doc = _document(**MISMATCH)
    overlay = overlay_document(result, scenario.arm)
    overlay.pop("sim_plant_node")                 # the plant's regulator stays the same
    fitted_doc = apply_overlay(nominal_doc, overlay)
    k_fit = np.array(fitted_doc["/**"]["ros__parameters"]["arm"]["seg2"]["stiffness"])
    scale = 1.2544 * MISMATCH["stiffness"] / k_fit     # one factor per coordinate...
    assert np.ptp(scale) < 1e-2 * scale[0]               # ...equal to 1 %: use their mean
    scale = np.full(2, scale.mean())
    plant = fitted_doc["sim_plant_node"]["ros__parameters"]["plant"]["scale"]
    plant["stiffness"] = float(scale[0])
    area_fit = fitted_doc["/**"]["ros__parameters"]["arm"]["seg2"]["chambers"]["area_m2"]
    plant["chamber_area"] = 0.00084 * MISMATCH["chamber_area"] / area_fit
    # one scale factor for every segment: seg1's model value is set so that it still yields
    # seg1's true stiffness (the controllers see seg2 only)
    seg1 = fitted_doc["/**"]["ros__parameters"]["arm"]["seg1"]
    seg1["stiffness"] = (np.array(seg1["stiffness"]) * MISMATCH["stiffness"] / scale[0]).tolist()
    true_nominal = load_scenario(nominal_doc).true_arm()
    true_fitted = load_scenario(fitted_doc).true_arm()
    assert np.allclose(true_nominal.K, true_fitted.K, rtol=1e-2)
    assert np.allclose(true_nominal.A, true_fitted.A, rtol=1e-9)
    assert np.allclose(true_nominal.D, true_fitted.D)
    assert np.allclose(true_nominal.A, true_fitted.A)
    runs = {}
    for label, doc in (("nominal", nominal_doc), ("identified", fitted_doc)):
        runs[label] = metrics_of_run(run_closed_loop(load_scenario(doc), "dosmc",
                                                     duration_s=16.0))
    for label, m in runs.items():
        print(f"{label:10s} rmse {m['rmse']} iae {m['iae']}")
    assert np.mean(runs["identified"]["rmse"]) < np.mean(runs["nominal"]["rmse"])


# ------------------------------------------------------------------ why the refusals stand
RAW = {"max_relative_se": math.inf, "max_vif": math.inf, "min_damping_time_constant_s": 0.0}
"""identify() with every refusal rule off: the raw estimates whose bias the rules guard."""


def _truth_recording(run, rec: Recording) -> Recording:
    """``rec`` with the plant's own configuration in place of the mocap's (no noise)."""
    return Recording(rec.time, run["q"], np.ones(rec.time.shape[0], dtype=bool), rec.t_cmd,
                     rec.cmd, rec.p_meas, rec.p_valid, source="truth")


def _plant_doc(rate_hz=1000.0, noise=1.0, **scale):
    doc = _document(**scale)
    plant = doc["sim_plant_node"]["ros__parameters"]["plant"]
    plant["internal_rate_hz"] = float(rate_hz)
    plant["mocap"]["position_noise_m"] *= noise
    plant["mocap"]["rotation_noise_rad"] *= noise
    return doc


def test_damping_stays_low_by_more_than_3_percent_even_with_a_finer_plant_step():
    """Damping from the plant's true states (no mocap noise), area known, on the shipped
    excitation: the plant's force lead (each substep uses the pressure at its end) makes D
    low by more than half at the default 1 ms step; a finer step shrinks the bias but at
    0.1 ms it is still well beyond 3 % (the smoothing's derivatives over a 10 ms grid bias
    it too), so the refusal of D/K below a sample stays."""
    truth_d = 0.0043 * 0.75
    bias = {}
    for rate in (1000.0, 4000.0, 10000.0):
        scenario, run, rec = _excitation(_plant_doc(rate, stiffness=1.3, damping=0.75),
                                         duration=12.0)
        for label, r in (("truth", _truth_recording(run, rec)), ("mocap", rec)):
            result = identify(scenario.arm, r, ["seg2"], {"stiffness", "damping"},
                              nominal_tau=0.03, **RAW)
            ests = [_estimate(result, f"seg2.damping[{i}]") for i in (0, 1)]
            errs = [e.value / truth_d - 1.0 for e in ests]
            print(f"plant step {1e3 / rate:.2f} ms, {label}: damping "
                  + ", ".join(f"{err:+.1%} (se {e.se / e.value:.1%})"
                              for err, e in zip(errs, ests)))
            if label == "truth":
                bias[rate] = float(np.mean(errs))
    assert bias[1000.0] < -0.4                                   # low, not high
    assert bias[1000.0] < bias[4000.0] < bias[10000.0] < -0.03   # shrinks, stays beyond 3 %


def test_area_against_stiffness_is_an_errors_in_variables_bias_of_the_mocap_noise():
    """The shipped sweep separates area and stiffness from the true states and at the default
    mocap noise; what limits it is the noise: through the nearly collinear columns (variance
    inflation ~80 here, ~1700 for the smoothed steps this sweep replaced) the noise in the
    regressors biases both low together, by a share that grows with the noise variance and
    that the standard error does not show. At 3x the default noise the joint fit is 6-7 %
    low and the tool cannot tell. K/area survives throughout."""
    errors = {}
    for noise in (1.0, 3.0):
        scenario, run, rec = _excitation(_plant_doc(noise=noise, **MISMATCH))
        for label, r in (("truth", _truth_recording(run, rec)), ("mocap", rec)):
            if label == "truth" and noise != 1.0:
                continue
            result = identify(scenario.arm, r, ["seg2"], ALL, nominal_tau=0.03, **RAW)
            area = _estimate(result, "seg2.area_scale")
            k = _estimate(result, "seg2.stiffness[0]")
            errors[label, noise] = (area.value / MISMATCH["chamber_area"] - 1.0,
                                    k.value / (1.2544 * MISMATCH["stiffness"]) - 1.0,
                                    area.se / area.value)
            print(f"mocap noise x{noise:g}, {label}: area {errors[label, noise][0]:+.2%} "
                  f"(se {errors[label, noise][2]:.1%}), stiffness {errors[label, noise][1]:+.2%}")
    for key in (("truth", 1.0), ("mocap", 1.0)):
        assert abs(errors[key][0]) < 0.03 and abs(errors[key][1]) < 0.03
    area_err, k_err, se = errors["mocap", 3.0]
    assert area_err < -0.05 and k_err < -0.05              # both low, by the same share...
    assert abs((1.0 + k_err) / (1.0 + area_err) - 1.0) < 0.03   # ...so K/area survives
    assert se < 0.25 * abs(area_err)                        # and the error hides from the se
