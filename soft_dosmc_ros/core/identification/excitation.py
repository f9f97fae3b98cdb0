"""Open-loop excitation for identification: a sine sweep per chamber pair through the arm's
slow mode.

Every chambered segment's chambers are grouped into *opposing pairs* (azimuths pi apart,
e.g. p1/p2 and p3/p4 of the four-chamber layout); a chamber without an opposite is excited
alone. Each pair follows a differential level ``x(t) = e(t) sin(phi(t))`` in [-1, 1]: the
pair's chambers get ``(1 + x) / 2`` and ``(1 - x) / 2`` of their range, a single chamber
``(1 + x) / 2``, a direct input ``x`` times its limit. The instantaneous frequency sweeps
linearly from :data:`BAND_HZ` [0] to [1] in :data:`SWEEP_S` and back (a triangle), each group
shifted by an equal share of the triangle's period (two pairs: one sweeps up while the other
sweeps down, so they stay uncorrelated); ``e(t)`` fades in and out over :data:`FADE_S`. The
start phase of every group comes from ``numpy.random.default_rng([seed, SEED_TAG])``, so a
schedule is a function of the scenario seed alone (and never draws from the generator of
the mocap and regulator noise).

Why this band (issue 16, measured on the simulated experiment arm, 30 % mismatched, default
mocap noise; ``pytest -s test/test_core_identification.py``): stiffness and chamber area are
told apart only by the inertia torque, which the static part of any excitation lacks.
Smoothed pseudo-random steps (the schedule before this one) left the inertia at 3 % of the
elastic torque, and through those nearly collinear columns the mocap noise biased stiffness
and area low together by about a third (an errors-in-variables bias that the standard error
does not show; the true states gave both to 0.02 %). Sweeping through the slow mode (the
arm swinging on its passive segment, 5.0 Hz; its coupling inertia enters the actuated
segment's equation) raises the inertia to about a fifth of the elastic torque. The upper
end stays where the 9-sample Savitzky-Golay derivatives of 100 Hz data are accurate: their
second derivative is 0.3 % low at 5 Hz, 2 % at 8 Hz and 4 % at 10 Hz, and an inertia a few
percent low biases stiffness and area by as much (a sweep to 10 Hz gave both 4-5 % low). The
fast mode (seg2 against seg1, 44 Hz) stays unexcited, as with the smoothed steps.

Offline code (not per tick): numpy only.
"""
from __future__ import annotations

import math

import numpy as np

SEED_TAG = 16
"""Second word of the schedule's seed (issue 16): keeps it apart from the noise stream."""
BAND_HZ = (0.5, 6.5)
"""Start and end of every sweep, Hz: from quasi-static through the experiment arm's 5.0 Hz
slow mode, below where the 100 Hz derivatives lose 1 %."""
SWEEP_S = 10.0
"""Duration of one sweep from ``BAND_HZ[0]`` to ``BAND_HZ[1]`` (and of the way back), s."""
FADE_S = 0.5
"""Raised-cosine fade of the sweep's amplitude at the start and the end, s."""


def _opposing_pairs(azimuths: np.ndarray) -> list[tuple[int, ...]]:
    """Chamber indices grouped in opposing pairs (azimuth difference pi), singles after."""
    left = list(range(azimuths.shape[0]))
    groups: list[tuple[int, ...]] = []
    while left:
        i = left.pop(0)
        partner = None
        for j in left:
            diff = math.remainder(float(azimuths[j] - azimuths[i]), 2.0 * math.pi)
            if abs(abs(diff) - math.pi) < 1e-6:
                partner = j
                break
        if partner is None:
            groups.append((i,))
        else:
            left.remove(partner)
            groups.append((i, partner))
    return groups


class ExcitationSchedule:
    """A sine sweep per group of the actuator inputs of an arm's actuation map.

    ``lower``/``upper`` are the inputs' limits (Pa for chambers, N m / N for direct inputs),
    ``groups`` the input index groups (pairs or singles) swept together, ``duration_s``
    the length and ``seed`` the scenario seed. :meth:`command_at` gives the command at ``t``
    (rest before 0 and from ``duration_s`` on: every input at its lower limit clipped to 0).
    """

    def __init__(self, lower, upper, groups, duration_s: float, seed: int,
                 band_hz: tuple[float, float] = BAND_HZ, sweep_s: float = SWEEP_S,
                 fade_s: float = FADE_S) -> None:
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise ValueError(f"excitation duration_s: expected a positive float, got "
                             f"{duration_s!r}")
        f0, f1 = (float(f) for f in band_hz)
        if not (0.0 < f0 < f1 and math.isfinite(f1)):
            raise ValueError(f"excitation band_hz: expected 0 < f0 < f1, got {band_hz!r}")
        if not (math.isfinite(sweep_s) and sweep_s > 0.0):
            raise ValueError(f"excitation sweep_s: expected a positive float, got {sweep_s!r}")
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        if not np.isfinite(self.upper).all():
            bad = np.flatnonzero(~np.isfinite(self.upper)).tolist()
            raise ValueError(f"excitation: inputs {bad} have no finite upper limit")
        self.rest = np.clip(0.0, self.lower, self.upper)
        self.groups = [tuple(int(i) for i in g) for g in groups]
        self.duration_s = float(duration_s)
        self.band_hz = (f0, f1)
        self.sweep_s = float(sweep_s)
        self.fade_s = min(float(fade_s), 0.5 * self.duration_s)
        rng = np.random.default_rng([int(seed), SEED_TAG])
        period = 2.0 * self.sweep_s
        count = max(len(self.groups), 1)
        #: each group's time shift along the frequency triangle and its start phase
        self.offsets = np.array([g * period / count for g in range(len(self.groups))])
        self.phases = rng.uniform(0.0, 2.0 * math.pi, size=len(self.groups))

    @classmethod
    def for_actuation(cls, actuation, duration_s: float, seed: int) -> "ExcitationSchedule":
        """The schedule of an :class:`~soft_dosmc_ros.core.actuation.ActuatorMap`: chambers in
        opposing pairs, each direct input alone, passive blocks none."""
        groups: list[tuple[int, ...]] = []
        for placement in actuation.placements:
            acts = tuple(placement.actuators)
            layout = getattr(placement.spec, "layout", None)
            if layout is not None:
                for g in _opposing_pairs(np.asarray(layout.azimuths_rad, dtype=float)):
                    groups.append(tuple(acts[i] for i in g))
            else:
                groups.extend((a,) for a in acts)
        return cls(actuation.input_lower, actuation.input_upper, groups, duration_s, seed)

    def _cycles(self, s: float) -> float:
        """Cycles of the frequency triangle from triangle time 0 to ``s`` (>= 0)."""
        f0, f1 = self.band_hz
        S = self.sweep_s
        periods, u = divmod(s, 2.0 * S)
        total = periods * (f0 + f1) * S
        if u <= S:
            return total + f0 * u + 0.5 * (f1 - f0) * u * u / S
        v = u - S
        return total + 0.5 * (f0 + f1) * S + f1 * v - 0.5 * (f1 - f0) * v * v / S

    def frequency(self, group: int, t: float) -> float:
        """The instantaneous frequency (Hz) of group ``group``'s sweep at ``t``."""
        f0, f1 = self.band_hz
        u = (t + float(self.offsets[group])) % (2.0 * self.sweep_s)
        share = u / self.sweep_s if u <= self.sweep_s else 2.0 - u / self.sweep_s
        return f0 + (f1 - f0) * share

    def level(self, group: int, t: float) -> float:
        """The level ``x`` of input group ``group`` at ``t`` in ``[0, duration_s)``."""
        offset = float(self.offsets[group])
        cycles = self._cycles(t + offset) - self._cycles(offset)
        fade = 1.0
        if self.fade_s > 0.0:
            edge = min(t, self.duration_s - t) / self.fade_s
            if edge < 1.0:
                fade = 0.5 * (1.0 - math.cos(math.pi * max(edge, 0.0)))
        return fade * math.sin(2.0 * math.pi * cycles + float(self.phases[group]))

    def command_at(self, t: float) -> np.ndarray:
        """The actuator command at ``t`` (rest outside ``[0, duration_s)``)."""
        command = self.rest.copy()
        if not 0.0 <= t < self.duration_s:
            return command
        for g, group in enumerate(self.groups):
            x = self.level(g, t)
            if len(group) == 1:
                i = group[0]
                if self.lower[i] < 0.0:          # a signed input (direct torque)
                    command[i] = x * (self.upper[i] if x >= 0.0 else -self.lower[i])
                else:
                    command[i] = self.rest[i] + 0.5 * (1.0 + x) * (self.upper[i] - self.rest[i])
                continue
            for i, share in zip(group, (0.5 * (1.0 + x), 0.5 * (1.0 - x))):
                command[i] = self.rest[i] + share * (self.upper[i] - self.rest[i])
        return command
