"""Reference schedules ``q_d(t)`` with analytic ``qd_d(t)`` and ``qdd_d(t)``.

Kinds (``reference.kind``):

``steps``   piecewise constant: row ``i`` of ``values`` is commanded from ``times_s[i]`` on
            (right-continuous; before ``times_s[0]`` the first row). With ``smoothing_s = T > 0``
            each change from row ``i-1`` to row ``i`` is a quintic blend on
            ``[times_s[i], times_s[i] + T]`` (continuous qd_d and qdd_d); ``T`` must not exceed
            the shortest interval between step times.
``ramps``   linear interpolation between knots ``(times_s[i], values[i])``, held constant
            outside; ``qd_d`` is piecewise constant (the slope of the segment starting at ``t``),
            ``qdd_d`` is zero (the impulses at the knots are not represented).
``circle``  two coordinates (``circle.plane``) follow ``centre + r(t) (cos th, sin th)``,
            ``th = +-2 pi (t - start_s) / period_s + phase_rad`` (``+`` counter-clockwise in the
            plane (first, second)); with ``ramp_in_s > 0`` the radius grows from 0 with a
            quintic blend over that time; before ``start_s`` the start point is held. The other
            coordinates hold ``circle.hold_values`` (in coordinate order, zeros by default).

Parameter-file form (no lists of mappings; ``values`` flattened row by row)::

    reference:
      kind: "steps"
      coordinates: ["seg2_dx", "seg2_dy"]
      times_s: [0.0, 8.0]
      values: [-0.3, -0.3, 0.2, 0.2]
      smoothing_s: 0.0
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Sequence

import numpy as np

from ..config import Section
from ..errors import ConfigError

__all__ = ["ReferenceSchedule", "StepReference", "RampReference", "CircleReference",
           "load_reference", "KINDS"]

KINDS = ("steps", "ramps", "circle")


def _quintic(s: float) -> tuple[float, float, float]:
    """Blend 10 s^3 - 15 s^4 + 6 s^5 on [0, 1] and its first two derivatives in ``s``."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    s2 = s * s
    return (s2 * s * (10.0 + s * (-15.0 + 6.0 * s)),
            30.0 * s2 * (1.0 - s) ** 2,
            60.0 * s * (1.0 - s) * (1.0 - 2.0 * s))


class ReferenceSchedule:
    """Interface: ``at(t) -> (q_d, qd_d, qdd_d)`` each (n,), ``step_times()``,
    ``coordinates`` (names) and ``n``."""

    coordinates: tuple[str, ...]

    @property
    def n(self) -> int:
        return len(self.coordinates)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover
        raise NotImplementedError

    def step_times(self) -> tuple[float, ...]:
        """Instants at which a step (a new set point) starts; empty for smooth kinds."""
        return ()

    def sampled(self, n_ticks: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``at(k dt)`` for ``k = 0 .. n_ticks - 1``: three read-only ``(n_ticks, n)`` arrays
        ``(q_d, qd_d, qdd_d)``, the same digits as the calls one by one. Kept per
        ``(n_ticks, dt)``: the runs of one scenario (a sweep sample's controllers) sample it
        once."""
        cache = self.__dict__.setdefault("_sampled", {})
        key = (int(n_ticks), float(dt))
        if key not in cache:
            table = np.array([np.concatenate(self.at(k * key[1])) for k in range(key[0])],
                             dtype=float).reshape(key[0], 3, self.n)
            parts = tuple(np.ascontiguousarray(table[:, j]) for j in range(3))
            for part in parts:
                part.flags.writeable = False
            cache[key] = parts
        return cache[key]


def _check_names(coordinates: Sequence[str]) -> tuple[str, ...]:
    names = tuple(coordinates)
    if not names or len(set(names)) != len(names):
        raise ConfigError(f"coordinates: expected distinct names, got {list(names)!r}")
    return names


def _check_knots(times, values, n: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    if times.ndim != 1 or times.size == 0:
        raise ConfigError(f"times_s: expected a non-empty list of floats, got {times.shape}")
    if not np.isfinite(times).all() or np.any(np.diff(times) <= 0.0):
        raise ConfigError(f"times_s: expected strictly increasing finite times, got "
                          f"{times.tolist()}")
    if values.shape != (times.size, n):
        raise ConfigError(f"values: expected {times.size} x {n} = {times.size * n} values "
                          f"(len(times_s) * len(coordinates)), got {values.size}")
    if not np.isfinite(values).all():
        raise ConfigError("values: expected finite values")
    return times, values


class StepReference(ReferenceSchedule):
    """Piecewise-constant set points, optionally quintic-smoothed (see the module docstring)."""

    def __init__(self, coordinates: Sequence[str], times, values, smoothing: float = 0.0):
        self.coordinates = _check_names(coordinates)
        self.times, self.values = _check_knots(times, values, self.n, "steps")
        smoothing = float(smoothing)
        if not (math.isfinite(smoothing) and smoothing >= 0.0):
            raise ConfigError(f"smoothing_s: expected a float >= 0, got {smoothing!r}")
        if self.times.size > 1 and smoothing > float(np.min(np.diff(self.times))):
            raise ConfigError(f"smoothing_s: expected at most the shortest interval between "
                              f"steps ({float(np.min(np.diff(self.times)))} s), got {smoothing}")
        self.smoothing = smoothing
        self._zero = np.zeros(self.n)

    def at(self, t: float):
        t = float(t)
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        if i <= 0:
            return self.values[0].copy(), self._zero.copy(), self._zero.copy()
        target = self.values[i]
        if self.smoothing > 0.0 and t < self.times[i] + self.smoothing:
            previous = self.values[i - 1]
            s, ds, dds = _quintic((t - self.times[i]) / self.smoothing)
            delta = target - previous
            return (previous + s * delta, (ds / self.smoothing) * delta,
                    (dds / self.smoothing ** 2) * delta)
        return target.copy(), self._zero.copy(), self._zero.copy()

    def step_times(self) -> tuple[float, ...]:
        """All ``times_s``, including the first (the plant's initial state is generally not
        the first set point)."""
        return tuple(float(t) for t in self.times)


class RampReference(ReferenceSchedule):
    """Linear interpolation between knots (see the module docstring)."""

    def __init__(self, coordinates: Sequence[str], times, values):
        self.coordinates = _check_names(coordinates)
        self.times, self.values = _check_knots(times, values, self.n, "ramps")
        self._slopes = np.diff(self.values, axis=0) / np.diff(self.times)[:, None]
        self._zero = np.zeros(self.n)

    def at(self, t: float):
        t = float(t)
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        if i < 0:
            return self.values[0].copy(), self._zero.copy(), self._zero.copy()
        if i >= self.times.size - 1:
            return self.values[-1].copy(), self._zero.copy(), self._zero.copy()
        slope = self._slopes[i]
        return self.values[i] + (t - self.times[i]) * slope, slope.copy(), self._zero.copy()


class CircleReference(ReferenceSchedule):
    """A circle in the plane of two coordinates (see the module docstring)."""

    def __init__(self, coordinates: Sequence[str], plane: Sequence[str], centre, radius: float,
                 period: float, phase: float = 0.0, ramp_in: float = 0.0, start: float = 0.0,
                 clockwise: bool = False, hold_values=None):
        self.coordinates = _check_names(coordinates)
        plane = tuple(plane)
        if len(plane) != 2 or len(set(plane)) != 2 or not set(plane) <= set(self.coordinates):
            raise ConfigError(f"circle.plane: expected two distinct names of coordinates "
                              f"{list(self.coordinates)}, got {list(plane)!r}")
        self.plane = plane
        self._ix = self.coordinates.index(plane[0])
        self._iy = self.coordinates.index(plane[1])
        centre = np.asarray(centre, dtype=float)
        if centre.shape != (2,) or not np.isfinite(centre).all():
            raise ConfigError(f"circle.centre: expected 2 finite floats, got {centre.tolist()}")
        self.centre = centre
        for name, value, positive in (("radius", radius, True), ("period_s", period, True),
                                      ("ramp_in_s", ramp_in, False)):
            value = float(value)
            if not math.isfinite(value) or value < 0.0 or (positive and value == 0.0):
                raise ConfigError(f"circle.{name}: expected a {'positive' if positive else '>= 0'}"
                                  f" float, got {value!r}")
        self.radius, self.period, self.ramp_in = float(radius), float(period), float(ramp_in)
        self.phase, self.start = float(phase), float(start)
        self.omega = (-1.0 if clockwise else 1.0) * 2.0 * math.pi / self.period
        others = [i for i in range(self.n) if i not in (self._ix, self._iy)]
        hold = np.zeros(len(others)) if hold_values is None else np.asarray(hold_values, float)
        if hold.shape != (len(others),) or not np.isfinite(hold).all():
            raise ConfigError(f"circle.hold_values: expected {len(others)} values (one per "
                              f"coordinate outside the plane), got {hold.size}")
        self._base = np.zeros(self.n)
        self._base[others] = hold

    def at(self, t: float):
        tau = max(float(t) - self.start, 0.0)
        if self.ramp_in > 0.0:
            s, ds, dds = _quintic(tau / self.ramp_in)
            r = self.radius * s
            dr = self.radius * ds / self.ramp_in
            ddr = self.radius * dds / self.ramp_in ** 2
        else:
            r, dr, ddr = self.radius, 0.0, 0.0
        w = self.omega if float(t) > self.start else 0.0
        theta = self.omega * tau + self.phase
        c, s_ = math.cos(theta), math.sin(theta)
        q = self._base.copy()
        qd = np.zeros(self.n)
        qdd = np.zeros(self.n)
        q[self._ix] = self.centre[0] + r * c
        q[self._iy] = self.centre[1] + r * s_
        qd[self._ix] = dr * c - r * w * s_
        qd[self._iy] = dr * s_ + r * w * c
        qdd[self._ix] = ddr * c - 2.0 * dr * w * s_ - r * w * w * c
        qdd[self._iy] = ddr * s_ + 2.0 * dr * w * c - r * w * w * s_
        return q, qd, qdd


_KEYS = {
    "steps": {"times_s", "values", "smoothing_s"},
    "ramps": {"times_s", "values"},
    "circle": {"circle"},
}


def _prefix(sec: Section) -> str:
    """``"reference."`` for a section at path ``reference`` (``""`` at the root)."""
    return sec.key("")


def load_reference(source: Mapping | Section) -> ReferenceSchedule:
    """Build a schedule from the ``reference`` mapping (or a mapping containing it, or a
    :class:`Section`). Unknown keys, keys of another kind and wrong lengths are
    ``ConfigError``s naming the dotted key (``reference.times_s``)."""
    if isinstance(source, Section):
        sec = source
    elif isinstance(source, Mapping):
        if "reference" in source and "kind" not in source:
            source = source["reference"]
        sec = Section(source, "reference")
    else:
        raise ConfigError(f"reference: expected a mapping, got {type(source).__name__}")
    kind = sec.str("kind", choices=KINDS)
    coordinates = sec.str_list("coordinates")
    if not coordinates or len(set(coordinates)) != len(coordinates):
        raise ConfigError(f"{sec.key('coordinates')}: expected distinct names, got {coordinates!r}")
    n = len(coordinates)
    for other in sorted(set().union(*_KEYS.values()) - _KEYS[kind]):
        if sec.has(other):
            raise ConfigError(f"{sec.key(other)}: not used by kind {kind!r}")
    if kind in ("steps", "ramps"):
        times = sec.vector("times_s", broadcast=False)
        if times.size == 0 or not np.all(np.diff(times) > 0.0):
            raise ConfigError(f"{sec.key('times_s')}: expected strictly increasing times, got "
                              f"{times.tolist()}")
        values = sec.vector("values", broadcast=False)
        if values.size != times.size * n:
            raise ConfigError(f"{sec.key('values')}: expected len(times_s) * len(coordinates) = "
                              f"{times.size} * {n} = {times.size * n} values, got {values.size}")
        values = values.reshape(times.size, n)
        if kind == "steps":
            smoothing = sec.float("smoothing_s", 0.0, min=0.0)
            sec.finish()
            try:
                return StepReference(coordinates, times, values, smoothing)
            except ConfigError as err:
                raise ConfigError(f"{_prefix(sec)}{err}") from None
        sec.finish()
        return RampReference(coordinates, times, values)
    circ = sec.section("circle")
    plane = circ.str_list("plane")
    centre = circ.vector("centre", [0.0, 0.0], size=2, broadcast=False)
    radius = circ.float("radius", positive=True)
    period = circ.float("period_s", positive=True)
    phase = circ.float("phase_rad", 0.0)
    ramp_in = circ.float("ramp_in_s", 0.0, min=0.0)
    start = circ.float("start_s", 0.0)
    clockwise = circ.bool("clockwise", False)
    hold = circ.vector("hold_values", [0.0] * max(n - 2, 0), broadcast=False)
    circ.finish()
    sec.finish()
    try:
        return CircleReference(coordinates, plane, centre, radius, period, phase, ramp_in,
                               start, clockwise, hold)
    except ConfigError as err:
        raise ConfigError(f"{_prefix(sec)}{err}") from None
