"""From a recording (configurations and pressures on a uniform time grid) to the identified
parameters: smoothing, delivered pressures, the per-segment fits and the regulator fit.

:class:`Recording` is what a bag (or an in-process simulation) provides; :func:`identify`
returns an :class:`Identification`, which :mod:`.overlay` turns into a parameter file.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .fit import (FIT_CHOICES, MAX_RELATIVE_SE, MAX_VIF, RegulatorFit, SegmentFit, command_switches,
                  fill_gaps, fit_regulator, fit_segment, lag_response, smooth)

DEFAULT_WINDOW_S = 0.09
"""Savitzky-Golay window (s): 9 samples at 100 Hz."""
DEFAULT_ORDER = 4
WINDOW_SPREAD = 4
"""Every fit is repeated with the window this many samples shorter and longer: an estimate
that moves with the smoothing more than the refusal threshold is refused (the smoothing
distorts the dynamics it rests on), a smaller move widens its interval."""


@dataclass
class Recording:
    """Samples on a uniform grid ``time (N,)`` (s, spacing ``dt``): configuration ``q (N, n)``
    of the full arm where ``q_valid`` (a frame with every rigid body, or a joint state);
    measured delivered inputs ``p_meas (N, m)`` where ``p_valid`` (None when the bag has no
    measurement); the commands ``cmd (M, m)`` with their receive times ``t_cmd (M,)``;
    optionally the measurements at their own receive times, ``p_time``, ``p_samples`` (the
    regulator fit then uses them rather than their grid rows)."""

    time: np.ndarray
    q: np.ndarray
    q_valid: np.ndarray
    t_cmd: np.ndarray
    cmd: np.ndarray
    p_meas: np.ndarray | None = None
    p_valid: np.ndarray | None = None
    source: str = ""
    p_time: np.ndarray | None = None
    p_samples: np.ndarray | None = None

    @property
    def dt(self) -> float:
        return float(np.median(np.diff(self.time)))


@dataclass
class Identification:
    segments: list[SegmentFit]
    regulator: RegulatorFit | None
    regulator_refused: str | None
    window: int
    order: int
    pressure_source: str
    notes: list[str] = field(default_factory=list)


def parse_fit(text: str) -> set[str]:
    """``--fit`` value -> set of names (comma-separated, from :data:`FIT_CHOICES`)."""
    names = {p.strip() for p in text.split(",") if p.strip()}
    bad = sorted(names - set(FIT_CHOICES))
    if bad or not names:
        raise ValueError(f"--fit: expected a comma-separated subset of {list(FIT_CHOICES)}, "
                         f"got {text!r}")
    return names


def delivered_inputs(rec: Recording, tau: float) -> np.ndarray:
    """The inputs delivered at the grid times from the commands through a first-order lag of
    time constant ``tau`` (starting at the first command), for a bag without measurements."""
    c_old, c_new, delta, ok, dt = command_switches(rec.time, rec.t_cmd, rec.cmd)
    p = np.empty((rec.time.shape[0], rec.cmd.shape[1]))
    p[0] = c_old[0] if ok[0] else rec.cmd[0]
    for j in range(rec.time.shape[0] - 1):
        p[j + 1] = lag_response(p[j][None], c_old[j][None], c_new[j][None], delta[j:j + 1],
                                dt, tau)[0]
    return p


def identify(arm, rec: Recording, segments, fit: set[str], *, nominal_tau: float,
             window: int | None = None, order: int = DEFAULT_ORDER,
             max_relative_se: float = MAX_RELATIVE_SE, max_vif: float = MAX_VIF,
             min_damping_time_constant_s: float | None = None,
             sampling_correction: bool = True) -> Identification:
    """Identify the chosen ``segments`` (names) of ``arm`` from ``rec``.

    The refusal rules' thresholds: ``max_relative_se`` (standard error and the smoothing
    window's spread), ``max_vif`` (stiffness against area) and ``min_damping_time_constant_s``
    (damping refused when D/K is below it; default the sample period). ``math.inf``, ``math.inf``
    and ``0.0`` turn them off: the raw estimates, for studies of their bias (the command line
    never does). ``sampling_correction``: see :func:`_correct_sampling_bias`."""
    dt = rec.dt
    if window is None:
        window = max(int(round(DEFAULT_WINDOW_S / dt)) | 1, order + 2 | 1)
    if window % 2 == 0 or window <= order:
        raise ValueError(f"smoothing window: expected an odd number of samples > order {order}, "
                         f"got {window}")
    unknown = sorted(set(segments) - set(arm.segment_names))
    if unknown:
        raise ValueError(f"--segments: unknown {unknown}; the arm has {list(arm.segment_names)}")
    notes: list[str] = []
    regulator = None
    regulator_refused = None
    tau = float(nominal_tau)
    if "regulator" in fit:
        if rec.p_meas is None:
            regulator_refused = ("the bag has no /soft_arm/pressure_measured: the regulator lag "
                                 "needs measured against commanded pressure")
        else:
            if rec.p_time is not None:
                grid, meas = rec.p_time, rec.p_samples
                ok = np.ones(grid.shape[0], dtype=bool)
            else:
                grid, meas, ok = rec.time, rec.p_meas, rec.p_valid
            regulator = fit_regulator(grid, meas, ok, rec.t_cmd, rec.cmd, nominal_tau)
            if regulator.estimate.refused is None:
                tau = regulator.estimate.value
    thresholds = {"max_relative_se": max_relative_se, "max_vif": max_vif,
                  "min_damping_time_constant_s": min_damping_time_constant_s}
    fits, pressure_source, more = _fit_recording(arm, rec, segments, set(fit) - {"regulator"},
                                                 tau, window, order, thresholds)
    notes.extend(more)
    if sampling_correction:
        notes.extend(_correct_sampling_bias(arm, rec, segments, set(fit) - {"regulator"}, tau,
                                            window, order, thresholds, fits))
    return Identification(fits, regulator, regulator_refused, window, order, pressure_source,
                          notes)


SAMPLING_SUBSTEPS = 4
"""RK4 substeps per sample of the simulation behind the sampling-bias correction."""
SAMPLING_ALLOWANCE = 1.0
"""The interval of a corrected value is widened by this share of its correction: computed at
the nominal parameters, the correction misses the truth's by up to 0.72 of itself on the
experiment arm 30 % mismatched (test/test_core_identification.py)."""


def _fit_recording(arm, rec: Recording, segments, dyn_fit: set[str], tau: float, window: int,
                   order: int, thresholds: dict):
    """The segment fits of ``rec`` (smoothing at ``window`` and ``window`` +- the spread), the
    pressure source and notes."""
    dt = rec.dt
    notes: list[str] = []
    if rec.p_meas is not None:
        p, p_usable = fill_gaps(rec.p_meas, rec.p_valid, window)
        pressure_source = "measured"
    else:
        p = delivered_inputs(rec, tau)
        p_usable = np.ones(p.shape[0], dtype=bool)
        pressure_source = f"commanded, through a {tau * 1e3:.1f} ms first-order lag"
        notes.append("no measured pressure in the bag: the delivered pressure is modelled from "
                     "the commands")
    q, q_usable = fill_gaps(rec.q, rec.q_valid, window + 2 * WINDOW_SPREAD)
    usable = q_usable & p_usable

    def fit_all(w: int) -> list[SegmentFit]:
        qs = smooth(q, dt, w, order)
        qd = smooth(q, dt, w, order, 1)
        qdd = smooth(q, dt, w, order, 2)
        u = smooth(p, dt, w, order) @ np.asarray(arm.A, dtype=float).T
        terms = arm.dynamics_batch(qs, qd)
        return [fit_segment(arm, arm.segment_names.index(name), qs, qd, qdd, u, usable,
                            dyn_fit, lag=w, dt=dt, terms=terms, **thresholds)
                for name in segments]

    fits = fit_all(window)
    others = [fit_all(w) for w in (window - WINDOW_SPREAD, window + WINDOW_SPREAD)
              if w > order + 1]
    for k, main in enumerate(fits):
        _window_sensitivity(main, [o[k] for o in others], window,
                            thresholds["max_relative_se"])
    return fits, pressure_source, notes


def _simulated_recording(arm, rec: Recording, tau: float) -> Recording | None:
    """``rec`` as the nominal ``arm`` would have produced it without noise: driven from the
    recording's first configuration at rest by its commands (each held from its receipt, as
    a regulator does), through a first-order lag ``tau``, configuration and delivered
    pressure sampled on the recording's grid. None when the bag has no commands to drive
    it or the simulated arm leaves its range."""
    from ..actuation import RegulatorParams
    from ..errors import SimulationError
    from ..simulation.plant import SimulatedPlant
    if rec.t_cmd.shape[0] < 2 or not rec.q_valid.any():
        return None
    lower, upper = arm.actuation.input_lower, arm.actuation.input_upper
    plant = SimulatedPlant(arm, regulator=RegulatorParams(time_constant_s=tau, p_min_pa=lower,
                                                          p_max_pa=upper),
                           internal_dt=rec.dt / SAMPLING_SUBSTEPS, integrator="rk4")
    n_grid = rec.time.shape[0]
    q0 = np.asarray(rec.q[int(np.argmax(rec.q_valid))], dtype=float)
    state = plant.initial_state(q0, np.zeros_like(q0), p0=0.0)
    q = np.empty((n_grid, arm.n))
    p = np.empty((n_grid, rec.cmd.shape[1]))
    q[0], p[0] = q0, state.p_actual
    # every command at its receive time: split the grid intervals there
    order = np.argsort(rec.t_cmd, kind="stable")
    t_cmd, cmd = rec.t_cmd[order], rec.cmd[order]
    j = 0
    current = np.clip(0.0, lower, upper)
    try:
        for k in range(n_grid - 1):
            t_end = float(rec.time[k + 1])
            while j < t_cmd.shape[0] and t_cmd[j] < t_end:
                if t_cmd[j] > state.t:
                    _, state = plant.advance(state, current, float(t_cmd[j]))
                current = cmd[j]
                j += 1
            p_k, state = plant.advance(state, current, t_end)
            q[k + 1], p[k + 1] = state.q, p_k
    except SimulationError:
        return None
    every = np.ones(n_grid, dtype=bool)
    measured = rec.p_meas is not None
    return Recording(rec.time, q, every, rec.t_cmd, rec.cmd, p if measured else None,
                     every if measured else None, source="simulated")


def _correct_sampling_bias(arm, rec: Recording, segments, dyn_fit: set[str], tau: float,
                           window: int, order: int, thresholds: dict,
                           fits: list[SegmentFit]) -> list[str]:
    """Remove from the accepted stiffness and area estimates of ``fits`` the bias of fitting
    100 Hz samples (a parametric bootstrap): the same fit on a noise-free simulation of the
    nominal arm driven by the bag's own commands finds the nominal values off by that bias
    (about -1 to -2 % for the shipped sweep: the command held for a sample puts images of the
    sweep near the sampling rate into the pressure, which the arm turns into inertia that
    the samples alias, and the smoothing's derivatives lose a little at the sweep's top).
    The correction is subtracted and the interval widened by
    :data:`SAMPLING_ALLOWANCE` of it. Returns notes."""
    if not any(e.refused is None and (".stiffness[" in e.name or e.name.endswith(".area_scale"))
               for f in fits for e in f.estimates):
        return []
    sim = _simulated_recording(arm, rec, tau)
    if sim is None:
        return ["no sampling-bias correction: the bag has no commands to simulate the nominal "
                "arm with, or the simulation left the model's range"]
    sim_fits, _, _ = _fit_recording(arm, sim, segments, dyn_fit, tau, window, order,
                                    thresholds)
    corrected = []
    for fit, sim_fit in zip(fits, sim_fits):
        reference = {e.name: e for e in sim_fit.estimates}
        for est in fit.estimates:
            ref = reference.get(est.name)
            if est.refused is not None or ref is None or ref.refused is not None or \
                    ref.note != est.note or not (".stiffness[" in est.name
                                                 or est.name.endswith(".area_scale")):
                continue
            # the nominal value the simulation was run with (K/area: the same, the area
            # being the nominal one in both)
            bias = ref.value - ref.nominal
            est.value -= bias
            est.systematic += SAMPLING_ALLOWANCE * abs(bias)
            half = SAMPLING_ALLOWANCE * abs(bias)
            est.ci = (est.ci[0] - bias - half, est.ci[1] - bias + half)
            est.correction = -bias
            corrected.append(f"{est.name} {-bias / ref.nominal:+.2%}")
    return [f"sampling-bias correction (nominal arm simulated from the commands, fitted the "
            f"same way): {', '.join(corrected)}"] if corrected else []


def _window_sensitivity(main: SegmentFit, others: list[SegmentFit], window: int,
                        max_relative_se: float) -> None:
    """Widen or refuse the estimates of ``main`` by their spread over ``others`` (the same
    fit with other smoothing windows)."""
    for est in main.estimates:
        if est.refused:
            continue
        alt = [e for o in others for e in o.estimates if e.name == est.name and not e.refused]
        if not alt:
            continue
        spread = max(abs(e.value - est.value) for e in alt)
        if spread > max_relative_se * abs(est.value):
            est.refused = (f"moves by {spread / abs(est.value):.1%} when the smoothing window "
                           f"changes by {WINDOW_SPREAD} samples (window {window}): the fit rests "
                           "on dynamics the samples resolve poorly")
            continue
        est.systematic += spread
        est.ci = (est.ci[0] - spread, est.ci[1] + spread)


def smoothed_state(rec: Recording, window: int, order: int):
    """``(q, qd)`` smoothed as :func:`identify` smooths them (the prediction's start)."""
    q, _ = fill_gaps(rec.q, rec.q_valid, window)
    return smooth(q, rec.dt, window, order), smooth(q, rec.dt, window, order, 1)


def is_finite_number(x) -> bool:
    return isinstance(x, float) and math.isfinite(x)
