"""Figures of merit of one run (the keys of ``metrics.json``).

All are computed on the controlled coordinates from ``time``, ``q`` (true configuration),
``q_d`` (reference) and ``tau`` (applied generalized forces), sampled at the control rate:

- ``rmse``: total (over all coordinates and ticks) and ``rmse_per_coordinate``;
- ``iae``: integral of the absolute error, summed over coordinates;
- ``settling_time_s``: per reference step, the time after the step until every coordinate
  stays inside 2 % of its step size for the rest of that step's interval (``null`` if it
  never does); the initial transient from the starting pose counts as the step at ``t = 0``.
  A step's interval ends at the next step, or where the disturbance window starts or ends
  inside it, whichever is first: what the disturbance does is ``disturbance_window_rmse``'s
  to say, not the step response's (in the paper's simulations the offsets at 14 s fall inside
  the 10 s step and made that step's settling the time to reject them);
- ``settling_time_5pct_s``: the same with a 5 % band (with mocap noise of a few 1e-3 the
  2 % band of a 0.3 step is inside the noise);
- ``overshoot_pct``: per step, the largest excursion beyond the new target in the step's
  direction, in % of the step size (0 when it never crosses), on the same interval;
- ``disturbance_window_rmse``: the RMSE on the scenario's disturbance window, if any;
- ``saturation_fraction``: share of ticks where any input was at its limit;
- ``max_abs_tau``; ``tau_total_variation``: sum of |tau_k - tau_{k-1}| (chattering).
"""
from __future__ import annotations

import math

import numpy as np

SETTLING_BAND = 0.02
SETTLING_BAND_WIDE = 0.05


def _finite(x):
    return None if x is None or not math.isfinite(x) else float(x)


def compute_metrics(time, q, q_d, tau, saturated, *, step_times=(), names=(),
                    disturbance_window=None) -> dict:
    time = np.asarray(time, dtype=float)
    q = np.asarray(q, dtype=float)
    q_d = np.asarray(q_d, dtype=float)
    tau = np.asarray(tau, dtype=float)
    e = q - q_d
    dt = np.diff(time).mean() if len(time) > 1 else 0.0
    names = list(names) or [f"q{i}" for i in range(q.shape[1])]
    out: dict = {
        "rmse": float(np.sqrt(np.mean(e ** 2))),
        "rmse_per_coordinate": {n: float(v) for n, v in zip(names, np.sqrt(np.mean(e ** 2, 0)))},
        "iae": float(np.sum(np.abs(e)) * dt),
    }
    # No steps (a trajectory to track): settling and overshoot do not apply.
    steps = sorted(set([0.0] + [float(s) for s in step_times])) if len(step_times) else []
    settling, settling5, overshoot = [], [], []
    for i, t0 in enumerate(steps):
        t1 = steps[i + 1] if i + 1 < len(steps) else time[-1] + dt
        if disturbance_window is not None:     # the response ends where d(t) switches
            t1 = min([t1] + [float(edge) for edge in disturbance_window if t0 < edge < t1])
        window = (time >= t0 - 1e-9) & (time < t1 - 1e-9)
        if not window.any():
            continue
        k0 = int(np.argmax(window))
        target = q_d[k0]
        start = q[k0] if i == 0 else q_d[k0 - 1] if k0 > 0 else q[k0]
        size = target - start
        moving = np.abs(size) > 1e-12
        if not moving.any():
            settling.append({"t_step_s": t0, "settling_time_s": 0.0})
            settling5.append({"t_step_s": t0, "settling_time_s": 0.0})
            overshoot.append({"t_step_s": t0, "overshoot_pct": 0.0})
            continue
        err = np.abs(q[window] - target)
        tw = time[window]

        def settle(fraction):
            band = fraction * np.abs(size)
            outside = np.any(err[:, moving] > band[moving], axis=1)
            if not outside.any():
                return 0.0
            if outside[-1]:
                return None
            return float(tw[np.nonzero(outside)[0][-1] + 1] - t0)

        ts = settle(SETTLING_BAND)
        settling5.append({"t_step_s": t0, "settling_time_s": settle(SETTLING_BAND_WIDE)})
        excess = (q[window][:, moving] - target[moving]) * np.sign(size[moving])
        pct = float(max(0.0, np.max(excess / np.abs(size[moving])) * 100.0))
        settling.append({"t_step_s": t0, "settling_time_s": ts})
        overshoot.append({"t_step_s": t0, "overshoot_pct": pct})
    out["settling_time_s"] = settling
    out["settling_time_5pct_s"] = settling5
    out["overshoot_pct"] = overshoot
    if disturbance_window is not None:
        w = (time >= disturbance_window[0]) & (time < disturbance_window[1])
        out["disturbance_window_rmse"] = float(np.sqrt(np.mean(e[w] ** 2))) if w.any() else None
    else:
        out["disturbance_window_rmse"] = None
    sat = np.asarray(saturated, dtype=bool)
    out["saturation_fraction"] = float(np.mean(sat.any(axis=1))) if sat.size else 0.0
    finite_tau = np.where(np.isfinite(tau), tau, np.nan)
    out["max_abs_tau"] = _finite(float(np.nanmax(np.abs(finite_tau)))) if tau.size else None
    dtau = np.diff(finite_tau, axis=0)
    out["tau_total_variation"] = float(np.nansum(np.abs(dtau)))
    return out


def metrics_of_run(result) -> dict:
    s = result.series
    metrics = compute_metrics(s["time"], s["q"], s["q_d"], s["tau"], s["saturated"],
                              step_times=result.step_times, names=result.coordinate_names,
                              disturbance_window=result.disturbance_window_s)
    metrics["controller"] = result.controller
    metrics["scenario"] = result.scenario
    metrics["skipped_ticks"] = int(result.skipped_ticks)
    return metrics


def summary_row(metrics: dict) -> dict:
    """Scalars for a comparison table: the worst settling time and overshoot over steps."""
    def worst(key):
        values = [s["settling_time_s"] for s in metrics.get(key, [])]
        return None if any(v is None for v in values) else max(values, default=None)

    return {
        "controller": metrics["controller"],
        "rmse": metrics["rmse"],
        "iae": metrics["iae"],
        "settling_time_s": worst("settling_time_s"),
        "settling_5pct_s": worst("settling_time_5pct_s"),
        "overshoot_pct": max((o["overshoot_pct"] for o in metrics["overshoot_pct"]), default=0.0),
        "disturbance_window_rmse": metrics["disturbance_window_rmse"],
        "saturation_fraction": metrics["saturation_fraction"],
        "max_abs_tau": metrics["max_abs_tau"],
        "tau_total_variation": metrics["tau_total_variation"],
    }


def markdown_table(rows: list[dict]) -> str:
    cols = ["controller", "rmse", "iae", "settling_time_s", "settling_5pct_s", "overshoot_pct",
            "disturbance_window_rmse", "saturation_fraction", "max_abs_tau",
            "tau_total_variation"]

    def fmt(v):
        if v is None:
            return "n/a"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in rows:
        lines.append("| " + " | ".join(fmt(row.get(c)) for c in cols) + " |")
    return "\n".join(lines)
