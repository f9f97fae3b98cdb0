"""Least-squares identification of an arm's stiffness, damping and chamber area, and of the
pressure regulator's lag, from recorded configurations and pressures.

The dynamics (1) of the model the controllers use,

    B(q) qdd + C(q, qd) qd + G(q) + K q + D qd = A p,

are linear in the stiffness ``K_i``, the damping ``D_i`` (one each per coordinate) and in the
chamber-area scale ``s`` of a segment (``A = s A_nominal`` on the segment's rows: pressure
times area is force). Mass and geometry (``B``, ``C``, ``G``) are taken as known (weighed and
measured); they are what fixes the absolute scale. So, for segment ``j`` with coordinates
``i``, the regression

    K_i q_i + D_i qd_i - s_j (A_nominal p)_i = -(B qdd + C qd + G)_i

is stacked over every sample and the segment's coordinates and solved by linear least
squares (fixed parameters move to the right-hand side). What the data identify:

- a *static* hold (qd = qdd = 0) gives ``K_i q_i - s u_i = -G_i``; with ``G`` nearly linear
  in ``q`` the columns ``q_i`` and ``u_i`` are collinear and only ``K_i / s`` (more exactly
  ``(K_i + dG_i/dq_i) / s``) is fixed: a quasi-static bag cannot separate stiffness from area;
- transients add the inertia ``B qdd`` (known) and ``D qd``, which fix the scale and damping.

Parameters whose relative standard error exceeds ``max_relative_se`` are refused (with the
reason) and the fit is repeated with them at their nominal values.

Derivatives come from a Savitzky-Golay filter (non-causal, offline); the same filter smooths
the pressures, so the regression compares consistently filtered signals. Standard errors are
heteroscedasticity and autocorrelation consistent (Newey-West, lag = the filter window): the
residuals of smoothed signals are correlated over a window.

The regulator's first-order lag ``T`` is fitted from commanded against measured pressure
(:func:`fit_regulator`), with the exact response of a lag to a command that switches inside
a sample interval.

Offline code: numpy and scipy, not per tick.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_solve
from scipy.optimize import least_squares
from scipy.signal import savgol_filter
from scipy.stats import t as student_t

FIT_CHOICES = ("stiffness", "damping", "area", "regulator")
MAX_RELATIVE_SE = 0.02
"""Default refusal threshold: a parameter whose standard error exceeds 2 % of its value is
not identified by the data."""
AREA_PRIOR = 0.3
"""When the area is refused, the stiffness is fitted at the nominal area, and the inertia
and gravity terms, which the true area would divide, are off by the unknown area ratio: the
interval of such a stiffness is widened by the shift a ratio within +-30 % would cause."""
MAX_VIF = 200.0
"""Stiffness and chamber area are fitted separately only when neither column's variance
inflation factor exceeds this: beyond it the two columns are so nearly collinear (static
data) that the small dynamic part which separates them is at the mercy of the smoothing's
noise and bias, whatever the standard error says. Measured on the experiment arm: the sine
sweep through the slow mode about 80 (separates them to 1.3 % at the default mocap noise),
the smoothed pseudo-random steps it replaced about 1700 (36 % off), the quasi-static
``bags/pressure_sweep`` 8089. Below the limit the mocap noise still biases both together,
with the square of its level (3x the default noise: 6-7 % low), which this rule cannot see."""


@dataclass
class Estimate:
    """One identified (or refused) value: ``value``, standard error ``se``, 95 % interval
    ``ci``, the ``nominal`` value, and ``refused`` (the reason) when the data do not fix it."""

    name: str
    nominal: float
    value: float = math.nan
    se: float = math.nan
    ci: tuple[float, float] = (math.nan, math.nan)
    refused: str | None = None
    note: str | None = None
    systematic: float = 0.0
    correction: float = 0.0

    def as_dict(self) -> dict:
        return {"name": self.name, "nominal": self.nominal, "note": self.note,
                "value": None if self.refused else self.value,
                "standard_error": None if self.refused else self.se,
                "ci95": None if self.refused else list(self.ci),
                "systematic": None if self.refused else self.systematic,
                "sampling_correction": None if self.refused else self.correction,
                "relative_change": None if self.refused else self.value / self.nominal - 1.0,
                "refused": self.refused}


@dataclass
class SegmentFit:
    """The fit of one segment: the estimates (``stiffness``/``damping`` per coordinate,
    ``area_scale``), residual statistics and what the data excite."""

    segment: str
    coordinates: tuple[str, ...]
    estimates: list[Estimate]
    residual_rms: list[float]
    samples: int
    excitation: dict

    def value(self, name: str) -> float | None:
        for e in self.estimates:
            if e.name == name:
                return None if e.refused else e.value
        return None


@dataclass
class RegulatorFit:
    estimate: Estimate
    residual_rms_pa: float
    samples: int


# ----------------------------------------------------------------------------- signals
def fill_gaps(values: np.ndarray, valid: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Linearly interpolate the rows of ``values (N, c)`` where ``valid`` is false; return the
    filled array and the rows usable for a fit (no invalid sample within half a window)."""
    valid = np.asarray(valid, dtype=bool)
    if valid.sum() < 2:
        raise ValueError(f"identification: only {int(valid.sum())} usable samples")
    idx = np.arange(values.shape[0])
    filled = np.empty_like(values, dtype=float)
    for c in range(values.shape[1]):
        filled[:, c] = np.interp(idx, idx[valid], values[valid, c])
    half = window // 2
    bad = np.convolve((~valid).astype(float), np.ones(2 * half + 1), mode="same") > 0.0
    bad[:half] = bad[-half:] = True if half else False
    return filled, ~bad


def smooth(values: np.ndarray, dt: float, window: int, order: int, deriv: int = 0):
    """Savitzky-Golay smoothing (``deriv`` = 0) or derivative of ``values`` along time."""
    return savgol_filter(values, window, order, deriv=deriv, delta=dt, axis=0, mode="interp")


def _hac_covariance(X: np.ndarray, e: np.ndarray, groups: int, lag: int) -> np.ndarray:
    """Newey-West covariance of the least-squares estimate: rows ``X (groups * N, p)`` are
    ``groups`` stacked time series of equal length ``N`` (coordinates of one segment); the
    score of a time is summed over the groups."""
    p = X.shape[1]
    N = X.shape[0] // groups
    g = (X * e[:, None]).reshape(groups, N, p).sum(axis=0)          # (N, p) scores per time
    S = g.T @ g
    for l in range(1, min(lag, N - 1) + 1):
        w = 1.0 - l / (lag + 1.0)
        Gl = g[l:].T @ g[:-l]
        S += w * (Gl + Gl.T)
    R = np.linalg.qr(X, mode="r")
    # (X^T X)^-1 S (X^T X)^-1 with X^T X = R^T R: two pairs of triangular solves, no inverse
    P = cho_solve((R, False), S)
    cov = cho_solve((R, False), P.T)
    return 0.5 * (cov + cov.T)


def _ls(X: np.ndarray, y: np.ndarray, groups: int, lag: int):
    """Column-scaled least squares: estimate, HAC covariance, residuals."""
    norms = np.linalg.norm(X, axis=0)
    norms[norms == 0.0] = 1.0
    Xs = X / norms
    theta_s, *_ = np.linalg.lstsq(Xs, y, rcond=None)
    e = y - Xs @ theta_s
    cov_s = _hac_covariance(Xs, e, groups, lag)
    theta = theta_s / norms
    cov = cov_s / np.outer(norms, norms)
    return theta, cov, e


# ----------------------------------------------------------------------------- dynamics
def fit_segment(arm, seg_index: int, q, qd, qdd, u_nominal, usable, fit: set[str], *,
                lag: int, dt: float, max_relative_se: float = MAX_RELATIVE_SE,
                max_vif: float = MAX_VIF, terms=None,
                min_damping_time_constant_s: float | None = None) -> SegmentFit:
    """Fit one segment of ``arm`` from smoothed ``q, qd, qdd (N, n)`` and the nominal
    generalized forces of the delivered pressures ``u_nominal (N, n)``; ``usable (N,)``
    rows enter the fit. ``fit`` names the free parameters (``stiffness``, ``damping``,
    ``area``); others stay at the arm's values. ``terms``: ``(B, Cqd, G)`` of the states."""
    seg = arm.segments[seg_index]
    sl = arm.slices[seg_index]
    coords = tuple(arm.coordinate_names[sl])
    k = seg.k
    B, Cqd, G = terms if terms is not None else arm.dynamics_batch(q, qd)
    rows = np.flatnonzero(usable)
    y_model = (np.einsum("tij,tj->ti", B[rows], qdd[rows]) + Cqd[rows] + G[rows])[:, sl]
    qs, qds, us = q[rows][:, sl], qd[rows][:, sl], u_nominal[rows][:, sl]
    has_area = seg.actuation == "chambers"
    names = [f"{seg.name}.stiffness[{i}]" for i in range(k)] + \
            [f"{seg.name}.damping[{i}]" for i in range(k)] + [f"{seg.name}.area_scale"]
    nominal = np.concatenate([seg.stiffness, seg.damping, [1.0]])
    kinds = ["stiffness"] * k + ["damping"] * k + ["area"]
    refused: dict[int, str] = {}
    # a damping refused for its time constant stays a free column (not reported): it absorbs
    # a timing offset delta between pressure and configuration (D qd ~ D - K delta), which
    # the stiffness and area would take up otherwise (with D held at a wrong nominal value a
    # sweep through the slow mode gave both 14 % high)
    nuisance: set[int] = set()
    if not has_area:
        refused[2 * k] = f"segment {seg.name} has no chambers (actuation {seg.actuation!r})"
    for j, kind in enumerate(kinds):
        if kind not in fit and j not in refused:
            refused[j] = "not requested (--fit)"
    N = rows.shape[0]
    dyn = float(np.sqrt(np.mean((np.einsum("tij,tj->ti", B[rows], qdd[rows])[:, sl]) ** 2)))
    stat = float(np.sqrt(np.mean((qs * seg.stiffness) ** 2)))
    visc = float(np.sqrt(np.mean((qds * seg.damping) ** 2)))
    excitation = {"rms_inertia_Nm": dyn, "rms_stiffness_Nm": stat, "rms_damping_Nm": visc,
                  "inertia_over_stiffness": dyn / stat if stat > 0 else math.nan,
                  "damping_over_stiffness": visc / stat if stat > 0 else math.nan}

    def columns(free):
        """Stacked design matrix and right-hand side for the free parameter indices."""
        X = np.zeros((k * N, len(free)))
        y = np.empty(k * N)
        columns.model = -y_model.T.ravel()
        for i in range(k):
            r = slice(i * N, (i + 1) * N)
            rhs = -y_model[:, i].copy()
            cols = {i: qs[:, i], k + i: qds[:, i], 2 * k: -us[:, i]}
            for j, col in cols.items():
                if j in free:
                    X[r, free.index(j)] = col
                else:
                    rhs -= nominal[j] * col
            y[r] = rhs
        return X, y

    # the damping's refusal threshold on D/K: the sampling period unless given (0 turns the
    # rule off, for studies of the raw estimate)
    dt_sample = float(dt) if min_damping_time_constant_s is None \
        else float(min_damping_time_constant_s)
    notes: dict[int, str] = {}
    theta = cov = e = None
    for _ in range(4):                     # refuse, then refit without the refused ones
        free = [j for j in range(2 * k + 1) if j not in refused or j in nuisance]
        X, y = columns(free)
        if not free:
            e = y
            break
        theta, cov, e = _ls(X, y, k, lag)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        newly = {}
        vif = _vif(X)
        stiff = [j for j in free if kinds[j] == "stiffness"]
        if 2 * k in free and stiff:
            worst = max(vif[free.index(j)] for j in stiff + [2 * k])
            if worst > max_vif:
                newly[2 * k] = (f"not separable from the stiffness: variance inflation "
                                f"{worst:.0f} > {max_vif:.0f} (inertia/stiffness torque ratio "
                                f"{excitation['inertia_over_stiffness']:.2g}); the data fix "
                                f"K/area only, so the stiffness is given at the nominal area")
                for j in stiff:
                    notes[j] = ("at the nominal chamber area: only K/area is identified "
                                "(the area is refused)")
        for a, j in enumerate(free):
            if j in nuisance:
                continue
            if j in newly or (j in notes and 2 * k in newly):
                continue        # refused, or a stiffness to refit once the area is fixed
            rel = se[a] / abs(theta[a]) if theta[a] != 0.0 else math.inf
            if kinds[j] == "damping" and j not in newly:
                K_i = theta[free.index(j - k)] if (j - k) in free else nominal[j - k]
                ratio = max(theta[a] / K_i, nominal[j] / nominal[j - k])
                if ratio < dt_sample:
                    newly[j] = (f"the damping's time constant D/K = {ratio * 1e3:.2g} ms is "
                                f"below the sampling period {dt_sample * 1e3:.3g} ms: a timing "
                                "error of a fraction of a sample between pressure and "
                                "configuration (latency, sensor, integration) shifts D by "
                                "its whole value (it stays in the fit, unreported, to absorb "
                                "that offset)")
                    nuisance.add(j)
                    continue
            if not theta[a] > 0.0:
                newly[j] = f"estimate {theta[a]:.4g} is not positive: the data do not fix it"
            elif rel > max_relative_se and 2 * k not in newly:
                newly[j] = (f"relative standard error {rel:.1%} > {max_relative_se:.0%}: "
                            f"{_why(kinds[j], excitation, has_area)}")
        if not newly:
            break
        refused.update(newly)
        theta = cov = None
    shift = np.zeros(len(free))
    if theta is not None and notes and free:
        # d theta / d c for the model terms scaled by c = 1 / area ratio (see AREA_PRIOR)
        norms = np.linalg.norm(X, axis=0)
        shift = np.abs(np.linalg.lstsq(X / norms, columns.model, rcond=None)[0] / norms)
        shift *= AREA_PRIOR
    dof = max(k * N - len(free), 1)
    tq = float(student_t.ppf(0.975, dof))
    estimates = []
    for j in range(2 * k + 1):
        est = Estimate(names[j], float(nominal[j]))
        if j in refused or theta is None:
            est.refused = refused.get(j, "fit failed")
        else:
            a = free.index(j)
            est.value = float(theta[a])
            est.se = float(math.sqrt(max(cov[a, a], 0.0)))
            est.note = notes.get(j)
            est.systematic = float(shift[a]) if j in notes else 0.0
            half = tq * est.se + est.systematic
            est.ci = (est.value - half, est.value + half)
        estimates.append(est)
    residual = [float(np.sqrt(np.mean(e[i * N:(i + 1) * N] ** 2))) for i in range(k)]
    return SegmentFit(seg.name, coords, estimates, residual, int(N), excitation)


def _why(kind: str, excitation: dict, has_area: bool) -> str:
    if kind == "stiffness" and not has_area:
        return (f"too little motion of this segment (inertia/stiffness torque ratio "
                f"{excitation['inertia_over_stiffness']:.2g}): record a longer excitation")
    if kind in ("stiffness", "area"):
        return (f"stiffness and chamber area are not separable (inertia/stiffness torque ratio "
                f"{excitation['inertia_over_stiffness']:.2g}): quasi-static data fix only "
                "their ratio K/area; record an excitation with transients (record-sim --kind "
                "excitation, excitation_node) or fix one of them (--fit)")
    return (f"too little velocity (damping/stiffness torque ratio "
            f"{excitation['damping_over_stiffness']:.2g}): record transients")


def _vif(X: np.ndarray) -> np.ndarray:
    """Variance inflation factor of every column of ``X`` (uncentred): ``[(X^T X)^-1]_jj
    (X^T X)_jj``, by solves with the triangular factor of ``X``."""
    Xs = X / np.linalg.norm(X, axis=0)
    R = np.linalg.qr(Xs, mode="r")
    return np.diag(cho_solve((R, False), np.eye(X.shape[1])))


# ----------------------------------------------------------------------------- regulator
def lag_response(p_start: np.ndarray, c_old: np.ndarray, c_new: np.ndarray, delta: np.ndarray,
                 dt: float, tau: float) -> np.ndarray:
    """Exact first-order-lag output after ``dt`` from ``p_start``, the command ``c_old`` held
    for ``delta`` then ``c_new`` (rows: intervals; ``delta (M,)``)."""
    if tau <= 0.0:
        return c_new.copy()
    a = math.exp(-dt / tau)
    b = np.exp(-(dt - delta) / tau)[:, None]
    return c_new + (c_old - c_new) * b + (p_start - c_old) * a


def command_switches(t_grid: np.ndarray, t_cmd: np.ndarray, cmd: np.ndarray):
    """For each interval ``[t_j, t_j+1)`` of the grid: the command in force at ``t_j``, the
    command in force at ``t_j+1`` and the time into the interval at which it took over (0
    when it was already in force; the last command received in the interval wins)."""
    dt = float(np.median(np.diff(t_grid)))
    i_old = np.searchsorted(t_cmd, t_grid[:-1], side="right") - 1
    i_new = np.searchsorted(t_cmd, t_grid[1:], side="left") - 1
    ok = i_old >= 0
    i_old = np.maximum(i_old, 0)
    i_new = np.maximum(i_new, i_old)
    changed = i_new > i_old
    delta = np.where(changed, np.clip(t_cmd[i_new] - t_grid[:-1], 0.0, dt), 0.0)
    return cmd[i_old], cmd[i_new], delta, ok, dt


def lag_simulation(p_start: np.ndarray, c_old: np.ndarray, c_new: np.ndarray,
                   delta: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """Output of a first-order lag over consecutive intervals (:func:`lag_response` chained,
    one linear recursion per channel): ``(M + 1, m)`` from ``p_start (m,)``."""
    from scipy.signal import lfilter
    if tau <= 0.0:
        return np.vstack([p_start[None], c_new])
    a = math.exp(-dt / tau)
    b = np.exp(-(dt - delta) / tau)[:, None]
    x = (b - a) * c_old + (1.0 - b) * c_new
    out = np.empty((c_new.shape[0] + 1, p_start.shape[0]))
    out[0] = p_start
    zi = (a * p_start)[None, :]
    out[1:], _ = lfilter([1.0], [1.0, -a], x, axis=0, zi=zi)
    return out


def fit_regulator(t_grid: np.ndarray, p_meas: np.ndarray, valid: np.ndarray,
                  t_cmd: np.ndarray, cmd: np.ndarray, nominal_tau: float) -> RegulatorFit:
    """First-order lag time constant from measured pressures ``p_meas (N, m)`` at ``t_grid``
    (``valid`` rows) and the commands ``cmd (M, m)`` received at ``t_cmd``: output error
    (the lag simulated from the commands against the measurement, so the measurement noise
    stays out of the regressors). Refused when no command changed (no transient) or the fit
    does not fix it to ``MAX_RELATIVE_SE``."""
    est = Estimate("regulator.time_constant_s", float(nominal_tau))
    c_old, c_new, delta, ok, dt = command_switches(t_grid, t_cmd, cmd)
    start = int(np.argmax(ok & valid[:-1])) if (ok & valid[:-1]).any() else 0
    c_old, c_new, delta = c_old[start:], c_new[start:], delta[start:]
    meas, use = p_meas[start:], valid[start:].copy()
    use[0] = False
    if use.sum() < 10 or np.ptp(cmd, axis=0).max() <= 0.0:
        est.refused = "no command change in the bag: no transient of the regulator"
        return RegulatorFit(est, math.nan, int(use.sum()))

    def residual(x):
        sim = lag_simulation(meas[0], c_old, c_new, delta, dt, math.exp(x[0]))
        return (sim[use] - meas[use]).ravel()

    x0 = [math.log(max(nominal_tau, dt / 10.0))]
    sol = least_squares(residual, x0, method="lm", x_scale=[0.1])
    tau = math.exp(sol.x[0])
    e = sol.fun
    J = sol.jac[:, 0] / tau                 # d residual / d tau (chain rule through log)
    m = p_meas.shape[1]
    n_rows = e.size // m
    cov = _hac_covariance(J.reshape(n_rows, m).T.reshape(-1, 1),
                          e.reshape(n_rows, m).T.reshape(-1), m, 2)
    se = float(math.sqrt(max(cov[0, 0], 0.0)))
    tq = float(student_t.ppf(0.975, max(e.size - 1, 1)))
    est.value, est.se, est.ci = tau, se, (tau - tq * se, tau + tq * se)
    rms = float(np.sqrt(np.mean(e ** 2)))
    if se / tau > MAX_RELATIVE_SE:
        est.refused = (f"relative standard error {se / tau:.1%} > {MAX_RELATIVE_SE:.0%} (residual "
                       f"{rms:.0f} Pa rms): too few command changes, jittery timestamps, or a "
                       "regulator that is not a first-order lag")
    return RegulatorFit(est, rms, int(use.sum()))
