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
             min_damping_time_constant_s: float | None = None) -> Identification:
    """Identify the chosen ``segments`` (names) of ``arm`` from ``rec``.

    The refusal rules' thresholds: ``max_relative_se`` (standard error and the smoothing
    window's spread), ``max_vif`` (stiffness against area) and ``min_damping_time_constant_s``
    (damping refused when D/K is below it; default the sample period). ``math.inf``, ``math.inf``
    and ``0.0`` turn them off: the raw estimates, for studies of their bias (the command line
    never does)."""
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
    dyn_fit = set(fit) - {"regulator"}

    def fit_all(w: int) -> list[SegmentFit]:
        qs = smooth(q, dt, w, order)
        qd = smooth(q, dt, w, order, 1)
        qdd = smooth(q, dt, w, order, 2)
        u = smooth(p, dt, w, order) @ np.asarray(arm.A, dtype=float).T
        terms = arm.dynamics_batch(qs, qd)
        return [fit_segment(arm, arm.segment_names.index(name), qs, qd, qdd, u, usable,
                            dyn_fit, lag=w, dt=dt, max_relative_se=max_relative_se,
                            max_vif=max_vif, terms=terms,
                            min_damping_time_constant_s=min_damping_time_constant_s)
                for name in segments]

    fits = fit_all(window)
    others = [fit_all(w) for w in (window - WINDOW_SPREAD, window + WINDOW_SPREAD)
              if w > order + 1]
    for k, main in enumerate(fits):
        _window_sensitivity(main, [o[k] for o in others], window, max_relative_se)
    return Identification(fits, regulator, regulator_refused, window, order, pressure_source,
                          notes)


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
