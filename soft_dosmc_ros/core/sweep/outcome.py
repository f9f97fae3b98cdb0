"""One row of ``samples.csv`` per (sample, controller), and its text form.

A row holds the sample's identity (``sample``, ``replicate``, ``controller``, the run's noise
``seed``), the recorded value of every varied key, ``status`` (``ok`` or ``failed``),
``bounded`` (the run finished, every recorded ``q`` is finite and ``max_abs_error``, the
largest ``|q - q_d|`` over the run, is at most the sweep's bound), ``settled`` (the 5 % band
was reached after every reference step; empty for a trajectory without steps), the scalar
metrics of ``metrics.json`` (``summary_row``: worst settling time and overshoot over the
steps; ``rmse_<coordinate>``; ``skipped_ticks``), ``error`` (the message of a run that raised)
and, last, ``wall_time_s``, the only column that differs between two runs of one sweep.

Text form: floats are written with ``repr`` (shortest round-trip digits), so a row reads back
to the same numbers and two sweeps that computed the same numbers write the same bytes.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

#: scalar metrics, in column order (lower is better for all of them)
METRICS = ("rmse", "iae", "settling_time_s", "settling_5pct_s", "overshoot_pct",
           "disturbance_window_rmse", "saturation_fraction", "max_abs_tau",
           "tau_total_variation", "max_abs_error")
WALL_TIME = "wall_time_s"
DEFAULT_BOUND = 1.0


def columns(keys: Sequence[str], coordinates: Sequence[str]) -> list[str]:
    """The header of ``samples.csv`` for these varied keys and controlled coordinates."""
    return (["sample", "replicate", "controller", "seed", *keys, "status", "bounded", "settled",
             *METRICS, *(f"rmse_{c}" for c in coordinates), "skipped_ticks", "error",
             WALL_TIME])


def outcome_of_run(result, bound: float = DEFAULT_BOUND) -> dict:
    """The metric part of a row from a :class:`RunResult` (module doc)."""
    from ..simulation.metrics import metrics_of_run, summary_row
    metrics = metrics_of_run(result)
    row = summary_row(metrics)
    del row["controller"]
    s = result.series
    q, q_d = np.asarray(s["q"], dtype=float), np.asarray(s["q_d"], dtype=float)
    finite = bool(np.isfinite(q).all())
    error = float(np.max(np.abs(q - q_d))) if q.size else 0.0
    row["max_abs_error"] = error if math.isfinite(error) else None
    steps = metrics.get("settling_time_5pct_s", [])
    out = {"status": "ok", "bounded": finite and math.isfinite(error) and error <= bound,
           "settled": all(s["settling_time_s"] is not None for s in steps) if steps else None}
    out.update({key: row.get(key) for key in METRICS})
    out.update({f"rmse_{name}": value for name, value in metrics["rmse_per_coordinate"].items()})
    out["skipped_ticks"] = int(metrics["skipped_ticks"])
    out["error"] = ""
    return out


def failed_outcome(message: str) -> dict:
    """The metric part of a row for a run that raised (every metric empty)."""
    return {"status": "failed", "bounded": False, "settled": False, "error": message}


def format_value(value: Any) -> str:
    """A cell of ``samples.csv`` (module doc): None -> empty, bools as true/false, floats by
    repr, strings on one line."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    return " ".join(str(value).split())


def parse_value(text: str) -> Any:
    """Inverse of :func:`format_value` for a cell whose type the header does not fix."""
    if text == "":
        return None
    if text in ("true", "false"):
        return text == "true"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def parse_row(cells: Mapping[str, str]) -> dict:
    """A row read from ``samples.csv`` with its types back (``error`` stays a string)."""
    row = {key: parse_value(value) for key, value in cells.items()}
    row["controller"] = cells["controller"]
    row["status"] = cells["status"]
    row["error"] = cells.get("error", "")
    for key in METRICS:
        if isinstance(row.get(key), int):
            row[key] = float(row[key])
    return row
