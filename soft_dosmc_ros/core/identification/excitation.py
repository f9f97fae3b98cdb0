"""Open-loop excitation for identification: pseudo-random smoothed pressure steps per
chamber pair.

Every chambered segment's chambers are grouped into *opposing pairs* (azimuths pi apart,
e.g. p1/p2 and p3/p4 of the four-chamber layout); a chamber without an opposite is excited
alone. Each pair holds a level ``x`` in [-1, 1] for a random time, then moves to a new one
along a raised-cosine ramp of :data:`RAMP_S`: the pair's chambers get ``(1 + x) / 2`` and
``(1 - x) / 2`` of their range (so ``x`` is the differential, linear and without kinks); a
single chamber gets ``(1 + x) / 2``, a direct input ``x`` times its limit. Levels and hold
times come from one ``numpy.random.default_rng([seed, SEED_TAG])``, so a schedule is a
function of the scenario seed alone (and never draws from the generator of the mocap and
regulator noise).

Why smoothed steps: the holds fix stiffness against chamber area, the transitions excite
the slow modes (the arm swinging on its passive segment, about 6 Hz on the experiment's
arm), whose known inertia fixes the absolute scale and shows the damping. Sharp steps would
also ring the fast mode of the actuated segment against the passive one (about 50 Hz),
which a 100 Hz motion capture cannot resolve: its products in the inertia and Coriolis terms
then leave a slow residual that biases the damping by tens of percent (measured on a
simulated arm). The 0.1 s ramps keep the command's content below about 15 Hz.

Offline code (not per tick): numpy only.
"""
from __future__ import annotations

import math

import numpy as np

SEED_TAG = 16
"""Second word of the schedule's seed (issue 16): keeps it apart from the noise stream."""
HOLD_S = (0.2, 0.8)
"""Range of the hold time of one level (ramp included), s (uniform)."""
RAMP_S = 0.1
"""Duration of the raised-cosine transition between two levels, s."""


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
    """A pseudo-random step schedule for the actuator inputs of an arm's actuation map.

    ``lower``/``upper`` are the inputs' limits (Pa for chambers, N m / N for direct inputs),
    ``groups`` the input index groups (pairs or singles) stepped together, ``duration_s``
    the length and ``seed`` the scenario seed. :meth:`command_at` gives the command at ``t``
    (rest before 0 and from ``duration_s`` on: every input at its lower limit clipped to 0).
    """

    def __init__(self, lower, upper, groups, duration_s: float, seed: int,
                 hold_s: tuple[float, float] = HOLD_S, ramp_s: float = RAMP_S) -> None:
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise ValueError(f"excitation duration_s: expected a positive float, got "
                             f"{duration_s!r}")
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        if not np.isfinite(self.upper).all():
            bad = np.flatnonzero(~np.isfinite(self.upper)).tolist()
            raise ValueError(f"excitation: inputs {bad} have no finite upper limit")
        self.rest = np.clip(0.0, self.lower, self.upper)
        self.groups = [tuple(int(i) for i in g) for g in groups]
        self.duration_s = float(duration_s)
        self.ramp_s = float(ramp_s)
        rng = np.random.default_rng([int(seed), SEED_TAG])
        self.switch_times: list[np.ndarray] = []
        self.levels: list[np.ndarray] = []
        for _ in self.groups:
            times, t = [0.0], 0.0
            while t < self.duration_s:
                t += float(rng.uniform(*hold_s))
                times.append(t)
            self.switch_times.append(np.array(times[:-1]))
            self.levels.append(rng.uniform(-1.0, 1.0, size=len(times) - 1))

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

    def level(self, group: int, t: float) -> float:
        """The level ``x`` of input group ``group`` at ``t`` (0 before the first ramp ends)."""
        times, levels = self.switch_times[group], self.levels[group]
        j = int(np.searchsorted(times, t, side="right")) - 1
        start = float(levels[j - 1]) if j > 0 else 0.0
        phase = min(1.0, (t - float(times[j])) / self.ramp_s) if self.ramp_s > 0.0 else 1.0
        return start + (float(levels[j]) - start) * 0.5 * (1.0 - math.cos(math.pi * phase))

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
