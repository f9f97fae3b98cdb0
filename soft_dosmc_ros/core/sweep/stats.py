"""Summary statistics of a sweep's rows: quantiles, success rates, paired win rates, and
which varied parameters matter most.

A metric of a failed run, and a settling time of a run that never settled, counts as
``+inf`` (worse than any number); a metric that no successful run reports (the disturbance
window of a scenario without one) is left out; a settling time every run lacks is ``inf``
when the scenario has steps. ``median`` is numpy's; ``p90`` is an observed
value (inverted CDF, no interpolation, so an ``inf`` stays exact); ``worst`` is the largest.
A run *succeeds* when it finished, stayed bounded and settled after every step (``settled``
empty, a trajectory without steps, counts as settled).
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np

from .outcome import METRICS

#: metrics that are empty when a run never settled (not when they do not apply)
SETTLING = ("settling_time_s", "settling_5pct_s")


def succeeded(row: dict) -> bool:
    return row["status"] == "ok" and bool(row["bounded"]) and row["settled"] is not False


def score(row: dict | None, metric: str) -> float:
    """``row[metric]`` as a number to minimise: inf for a missing row, a failed or unbounded
    run, or an empty value."""
    if row is None or row["status"] != "ok" or not row["bounded"]:
        return math.inf
    value = row.get(metric)
    return math.inf if value is None else float(value)


def _quantiles(values: Sequence[float]) -> dict:
    array = np.asarray(values, dtype=float)
    return {"median": float(np.median(array)),
            "p90": float(np.percentile(array, 90, method="inverted_cdf")),
            "worst": float(np.max(array))}


def by_sample(rows: Iterable[dict]) -> dict[int, dict[str, dict]]:
    """``{sample: {controller: row}}``."""
    out: dict[int, dict[str, dict]] = {}
    for row in rows:
        out.setdefault(int(row["sample"]), {})[row["controller"]] = row
    return out


def summarize(rows: Sequence[dict], controllers: Sequence[str], *, reference: str = "dosmc",
              win_metric: str = "rmse", metrics: Sequence[str] = METRICS) -> dict:
    """Per controller: run count, failures, bounded/settled/success rates, and median, p90 and
    worst of every metric; plus the paired win rate of ``reference`` against every other
    controller on ``win_metric`` (over samples that ran both: 1 for a lower score, 1/2 for a
    tie, e.g. both failed)."""
    out: dict = {"controllers": {}, "win_metric": win_metric, "reference": reference,
                 "win_rate": {}}
    for controller in controllers:
        mine = [r for r in rows if r["controller"] == controller]
        entry: dict = {"runs": len(mine),
                       "failed": sum(r["status"] != "ok" for r in mine),
                       "bounded_rate": _rate(bool(r["bounded"]) for r in mine),
                       "settled_rate": _rate(r["settled"] is not False and r["status"] == "ok"
                                             for r in mine),
                       "success_rate": _rate(succeeded(r) for r in mine),
                       "metrics": {}}
        for metric in metrics:
            reported = any(r["status"] == "ok" and r.get(metric) is not None for r in mine)
            has_steps = any(r["status"] == "ok" and r["settled"] is not None for r in mine)
            if not reported and not (metric in SETTLING and has_steps):
                continue
            entry["metrics"][metric] = _quantiles([score(r, metric) for r in mine])
        out["controllers"][controller] = entry
    samples = by_sample(rows)
    if reference in controllers:
        for other in controllers:
            if other == reference:
                continue
            points = []
            for runs in samples.values():
                if reference in runs and other in runs:
                    a, b = score(runs[reference], win_metric), score(runs[other], win_metric)
                    points.append(1.0 if a < b else 0.5 if a == b else 0.0)
            out["win_rate"][other] = float(np.mean(points)) if points else None
    return out


def _rate(flags: Iterable[bool]) -> float | None:
    flags = list(flags)
    return float(np.mean(flags)) if flags else None


def average_ranks(values: Sequence[float]) -> np.ndarray:
    """Ranks 1..N of ``values``, ties sharing the mean of their places (the ranks of
    Spearman's rho; ``scipy.stats.rankdata``'s default), all NaN if a value is NaN. In numpy:
    importing ``scipy.stats`` costs a sweep about a second of its summary."""
    x = np.asarray(values, dtype=float)
    if np.isnan(x).any():
        return np.full(x.shape, np.nan)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    starts = np.flatnonzero(np.r_[True, xs[1:] != xs[:-1]])      # first place of each value
    ends = np.r_[starts[1:], len(xs)]
    ranks = np.empty(len(xs))
    ranks[order] = np.repeat(0.5 * (starts + ends + 1), ends - starts)
    return ranks


def influence(rows: Sequence[dict], keys: Sequence[str], controller: str,
              metric: str = "rmse") -> list[tuple[str, float]]:
    """The varied numeric keys ordered by how strongly they move ``controller``'s score on
    ``metric``: ``|Spearman rank correlation|`` over its runs (failures rank last), most
    influential first; a key that takes one value, or whose score is constant, gets 0."""
    mine = [r for r in rows if r["controller"] == controller]
    target = average_ranks([score(r, metric) for r in mine])
    ranked = []
    for key in keys:
        values = [r.get(key) for r in mine]
        if not values or any(isinstance(v, bool) or not isinstance(v, (int, float))
                             for v in values):
            continue
        x = average_ranks(values)
        if np.ptp(x) == 0 or np.ptp(target) == 0:
            rho = 0.0
        else:
            rho = float(abs(np.corrcoef(x, target)[0, 1]))
        ranked.append((key, rho))
    return sorted(ranked, key=lambda item: -item[1])


def grid_summary(rows: Sequence[dict], grid_keys: Sequence[str], controller: str,
                 metrics: Sequence[str] = ("rmse", "settling_5pct_s", "saturation_fraction")
                 ) -> list[dict]:
    """``controller``'s median of each metric and its success rate at every point of the gain
    grid (the distinct values of ``grid_keys``), in the grid's order."""
    groups: dict[tuple, list[dict]] = {}
    for row in rows:
        if row["controller"] == controller:
            groups.setdefault(tuple(row.get(k) for k in grid_keys), []).append(row)
    out = []
    for point in sorted(groups, key=lambda p: tuple(float(v) for v in p)):
        runs = groups[point]
        entry = dict(zip(grid_keys, point))
        entry["runs"] = len(runs)
        entry["success_rate"] = _rate(succeeded(r) for r in runs)
        for metric in metrics:
            entry[metric] = float(np.median([score(r, metric) for r in runs]))
        out.append(entry)
    return out
