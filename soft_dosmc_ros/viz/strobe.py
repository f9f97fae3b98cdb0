"""Stroboscopic views of a run: which instants to draw, in which panel (no plotting here).

A run is ``time (K,)`` s, ``q (K, n)`` the full arm's configuration and ``q_ref (K, n)`` the
reference shape (the reference on the controlled coordinates, the configuration elsewhere).
A panel is a time window ``[start, end)`` (the last one closed); inside it the snapshots are
evenly spaced instants, drawn fading from early to late.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ShapeRun:
    """One run to draw: ``label`` (controller or run name), ``time (K,)``, ``q (K, n)``,
    ``q_ref (K, n)``, and ``q_d (K, k)`` the reference of the controlled coordinates alone
    (where its steps are found; ``None``: none)."""

    label: str
    time: np.ndarray
    q: np.ndarray
    q_ref: np.ndarray
    q_d: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.time, dtype=float)
        if t.ndim != 1 or not len(t):
            raise ValueError(f"{self.label}: expected a non-empty time vector, got shape {t.shape}")
        for name in ("q", "q_ref"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.ndim != 2 or value.shape[0] != t.shape[0]:
                raise ValueError(f"{self.label}: {name} has shape {value.shape}, expected "
                                 f"({t.shape[0]}, n)")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "time", t)


def reference_steps(time, q_ref, *, max_steps: int = 8) -> list[float]:
    """Instants where the reference jumps (isolated changes); none for a moving reference."""
    q_ref = np.asarray(q_ref, dtype=float)
    if len(q_ref) < 2:
        return []
    change = np.nonzero(np.any(np.abs(np.diff(q_ref, axis=0)) > 1e-9, axis=1))[0]
    if not len(change) or len(change) > max_steps:
        return []
    return [float(time[i + 1]) for i in change]


def windows(time, q_ref=None, *, times=None, every=None, default_panels: int = 4) -> list[tuple]:
    """Panel windows ``[(start, end), ...]`` over ``time``.

    ``times`` (boundaries, s) or ``every`` (s) when given; otherwise one window between
    successive reference steps, or ``default_panels`` equal windows when the reference has
    no steps.
    """
    t0, t1 = float(time[0]), float(time[-1])
    if times is not None and every is not None:
        raise ValueError("--times and --every: give one of them")
    if every is not None:
        if not every > 0:
            raise ValueError(f"--every: expected a positive number of seconds, got {every!r}")
        bounds = list(np.arange(t0, t1, float(every)))
    elif times is not None:
        bounds = sorted(float(v) for v in times)
        if not bounds:
            raise ValueError("--times: expected at least one time")
        outside = [b for b in bounds if not t0 - 1e-9 <= b < t1]
        if outside:
            raise ValueError(f"--times: {outside} outside the run's time [{t0:g}, {t1:g})")
    else:
        steps = [] if q_ref is None else reference_steps(time, q_ref)
        bounds = [t0, *[s for s in steps if t0 < s < t1]] if steps else \
            list(np.linspace(t0, t1, default_panels + 1)[:-1])
    bounds = [b for i, b in enumerate(bounds) if i == 0 or b > bounds[i - 1] + 1e-9]
    ends = bounds[1:] + [t1]
    return list(zip(bounds, ends))


def snapshot_indices(time, window: tuple, count: int, *, include_end: bool = False) -> np.ndarray:
    """Indices of ``count`` instants evenly spread over ``window``, each the last sample at or
    before its instant (at least the first sample of the window); the window's end counts
    only with ``include_end`` (the last panel), else the last snapshot is the sample before
    it (the shape just before the next reference step). Duplicates removed."""
    time = np.asarray(time, dtype=float)
    start, end = window
    inside = np.nonzero((time >= start - 1e-9) & ((time <= end + 1e-9) if include_end
                                                  else (time < end - 1e-9)))[0]
    if not len(inside):
        return inside
    first, last = inside[0], inside[-1]
    instants = np.linspace(time[first], time[last], int(count)) if count > 1 else \
        np.array([time[last]])
    idx = np.searchsorted(time, instants + 1e-9, side="right") - 1
    return np.unique(np.clip(idx, first, last))


def fading_alphas(count: int, low: float = 0.15, high: float = 1.0) -> np.ndarray:
    """Opacity of each snapshot, early (faint) to late (solid)."""
    return np.linspace(low, high, count) if count > 1 else np.array([high])
