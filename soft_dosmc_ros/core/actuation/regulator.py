"""A proportional pressure-regulator model with explicit state.

Per channel, one call of :meth:`PressureRegulator.step` advances the regulator from ``t`` to
``t + dt`` with the command held constant over the interval:

1. command sanitising: if any entry of ``p_cmd`` is not finite the whole command is replaced
   by 0 Pa (vent: a corrupt command vector is not trusted in any channel), then clamped to
   ``[p_min, p_max]``;
2. transport delay of ``delay_steps`` samples (a FIFO of past commands; 0 = none);
3. first-order lag toward the delayed command, discretised exactly for a held input:
   ``p + (c - p) (1 - exp(-dt / T))`` (``T = 0`` reaches the command at once); stable for
   every ``dt > 0``;
4. rate limit: the change in one step is at most ``rate_limit * dt`` in magnitude;
5. clamp of the delivered pressure to ``[p_min, p_max]``;
6. measurement: delivered pressure plus Gaussian noise of std ``noise_std_pa`` drawn from the
   ``numpy.random.Generator`` passed in (required when the std is positive).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

import numpy as np

from ..errors import ConfigError, DimensionError
from ..params import ParamSpec, parse_params
from .regulator_kernels import regulator_step

__all__ = ["PARAMS", "RegulatorParams", "RegulatorState", "RegulatorOutput",
           "PressureRegulator"]

_PA_PER_BAR = 1.0e5

PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("time_constant_s", "float", 0.05,
              "first-order lag time constant of each pressure channel, s (0 = no lag)",
              low=0.0, high=10.0),
    ParamSpec("rate_limit_bar_per_s", "float", 0.0,
              "largest pressure slew rate of each channel, bar/s (0 = unlimited)",
              low=0.0, high=1000.0),
    ParamSpec("noise_std_pa", "float", 0.0,
              "standard deviation of the additive Gaussian pressure-measurement noise, Pa",
              low=0.0, high=1.0e5),
    ParamSpec("delay_steps", "int", 0,
              "transport delay of the command, in control samples", low=0, high=1000),
)


def _limit_array(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim > 1:
        raise DimensionError(f"{name}: expected a scalar or shape (m,), got shape {arr.shape}")
    if np.any(np.isnan(arr)):
        raise ConfigError(f"{name}: expected numbers (inf allowed), got {arr.tolist()}")
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class RegulatorParams:
    """SI parameters: ``time_constant_s`` (>= 0), ``rate_limit_pa_per_s`` (> 0, ``inf`` =
    unlimited), ``p_min_pa``/``p_max_pa`` (scalar or (m,); ``p_max`` may be ``inf``),
    ``noise_std_pa`` (>= 0), ``delay_steps`` (>= 0)."""

    time_constant_s: float = 0.05
    rate_limit_pa_per_s: float = math.inf
    p_min_pa: Any = 0.0
    p_max_pa: Any = math.inf
    noise_std_pa: float = 0.0
    delay_steps: int = 0

    def __post_init__(self):
        set_ = object.__setattr__
        T = float(self.time_constant_s)
        if not (math.isfinite(T) and T >= 0.0):
            raise ConfigError(f"time_constant_s: expected a float >= 0, got "
                              f"{self.time_constant_s!r}")
        set_(self, "time_constant_s", T)
        rate = float(self.rate_limit_pa_per_s)
        if math.isnan(rate) or not rate > 0.0:
            raise ConfigError(f"rate_limit_pa_per_s: expected a positive float or inf, got "
                              f"{self.rate_limit_pa_per_s!r}")
        set_(self, "rate_limit_pa_per_s", rate)
        lo = _limit_array("p_min_pa", self.p_min_pa)
        hi = _limit_array("p_max_pa", self.p_max_pa)
        if not np.all(np.isfinite(lo)):
            raise ConfigError(f"p_min_pa: expected finite values, got {lo.tolist()}")
        try:
            ok = np.all(np.broadcast_to(lo, np.broadcast_shapes(lo.shape, hi.shape))
                        <= np.broadcast_to(hi, np.broadcast_shapes(lo.shape, hi.shape)))
        except ValueError:
            raise DimensionError(f"p_max_pa: shape {hi.shape} does not match p_min_pa shape "
                                 f"{lo.shape}") from None
        if not ok:
            raise ConfigError(f"p_min_pa: expected p_min_pa <= p_max_pa, got "
                              f"{lo.tolist()} and {hi.tolist()}")
        set_(self, "p_min_pa", lo)
        set_(self, "p_max_pa", hi)
        std = float(self.noise_std_pa)
        if not (math.isfinite(std) and std >= 0.0):
            raise ConfigError(f"noise_std_pa: expected a float >= 0, got {self.noise_std_pa!r}")
        set_(self, "noise_std_pa", std)
        if isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps,
                                                                (int, np.integer)) \
                or self.delay_steps < 0:
            raise ConfigError(f"delay_steps: expected an integer >= 0, got "
                              f"{self.delay_steps!r}")
        set_(self, "delay_steps", int(self.delay_steps))

    @classmethod
    def from_config(cls, values: Mapping[str, Any] | None, *, p_min_pa=0.0,
                    p_max_pa=math.inf, prefix: str = "") -> "RegulatorParams":
        """Build from a YAML/ROS mapping with the keys of :data:`PARAMS` (unknown keys are
        errors; ``prefix`` such as ``"regulator."`` names keys in messages). The pressure
        limits come from the chamber layout, not from this mapping."""
        v = parse_params(PARAMS, values, prefix=prefix)
        rate_bar = v["rate_limit_bar_per_s"]
        return cls(time_constant_s=v["time_constant_s"],
                   rate_limit_pa_per_s=rate_bar * _PA_PER_BAR if rate_bar > 0.0 else math.inf,
                   p_min_pa=p_min_pa, p_max_pa=p_max_pa,
                   noise_std_pa=v["noise_std_pa"], delay_steps=v["delay_steps"])


class RegulatorState(NamedTuple):
    """``p`` (m,) delivered pressure, Pa; ``pending`` (delay_steps, m) commands not yet
    applied, oldest first. (A NamedTuple: made at every plant step, it costs a third of a
    frozen dataclass.)"""

    p: np.ndarray
    pending: np.ndarray


class RegulatorOutput(NamedTuple):
    """``p_actual`` (m,) delivered pressure at ``t + dt``; ``p_measured`` (m,) the sensor
    reading (with noise); ``vented`` True when this step's command was not finite and was
    replaced by 0 Pa."""

    p_actual: np.ndarray
    p_measured: np.ndarray
    vented: bool = False


class PressureRegulator:
    """Per-channel lag + rate limit + clamp + delay + measurement noise (see module doc)."""

    def __init__(self, params: RegulatorParams):
        if not isinstance(params, RegulatorParams):
            raise ConfigError(f"params: expected RegulatorParams, got {type(params).__name__}")
        self.params = params
        self._limits_cache = None

    def _limits(self, m: int) -> tuple[np.ndarray, np.ndarray]:
        """``(p_min, p_max)``, each of shape (m,): the rows of :meth:`bounds`."""
        bounds = self.bounds(m)
        return bounds[0], bounds[1]

    def bounds(self, m: int) -> np.ndarray:
        """The limits of ``m`` channels as one (2, m) array ``[p_min; p_max]``, the kernels'
        form, cached per ``m`` (the plant asks every control period). Not to be written: it
        stays writable because numba types a read-only array separately, and slower."""
        cached = self._limits_cache
        if cached is not None and cached[0] == m:
            return cached[1]
        prm = self.params
        for name, arr in (("p_min_pa", prm.p_min_pa), ("p_max_pa", prm.p_max_pa)):
            if arr.ndim == 1 and arr.shape[0] != m:
                raise DimensionError(f"{name}: has shape {arr.shape}, but the regulator has "
                                     f"{m} channels")
        bounds = np.empty((2, m))
        bounds[0] = prm.p_min_pa
        bounds[1] = prm.p_max_pa
        self._limits_cache = (m, bounds)
        return bounds

    def initial_state(self, m: int, p0=0.0) -> RegulatorState:
        """``m`` channels at rest at pressure ``p0`` (scalar or (m,), clamped to the limits);
        the delay line is filled with ``p0`` as if that had been commanded for a long time."""
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise ConfigError(f"m: expected a positive integer, got {m!r}")
        m = int(m)
        p = np.asarray(p0, dtype=float)
        if p.ndim == 0:
            p = np.full(m, float(p))
        if p.shape != (m,):
            raise DimensionError(f"p0: expected a scalar or shape ({m},), got shape {p.shape}")
        if not np.isfinite(p).all():
            raise ValueError(f"p0: expected finite values, got {p.tolist()}")
        lo, hi = self._limits(m)
        p = np.minimum(np.maximum(p, lo), hi)
        pending = np.tile(p, (self.params.delay_steps, 1))
        return RegulatorState(p=p, pending=pending)

    def step(self, state: RegulatorState, p_cmd, dt: float,
             rng: np.random.Generator | None = None) -> tuple[RegulatorOutput, RegulatorState]:
        """Advance by ``dt`` (> 0, s) with command ``p_cmd`` (m,) Pa held over the step.

        Safety: a command with any non-finite entry (NaN, inf) vents every channel (commands
        0 Pa, then clamped to ``p_min``) and sets ``output.vented``. ``rng`` is required when
        ``noise_std_pa > 0``; with zero noise it is ignored and ``p_measured == p_actual``.
        """
        prm = self.params
        p = state.p
        m = p.shape[0]
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt: expected a positive finite time step, got {dt!r}")
        cmd = np.asarray(p_cmd, dtype=float)
        if cmd.shape != (m,):
            raise DimensionError(f"p_cmd: expected shape ({m},), got shape {cmd.shape}")
        bounds = self.bounds(m)
        if prm.noise_std_pa > 0.0:
            if rng is None:
                raise ValueError("rng: expected a numpy.random.Generator because noise_std_pa "
                                 f"is {prm.noise_std_pa}, got None")
            noise = rng.normal(0.0, prm.noise_std_pa, size=m)
        else:
            noise = _NO_NOISE
        pending = state.pending
        if prm.delay_steps:
            pending = np.empty(pending.shape)
        p_new = np.empty(m)
        measured = np.empty(m)
        vented = regulator_step(p, state.pending, cmd, bounds, dt, prm.time_constant_s,
                                prm.rate_limit_pa_per_s, noise, p_new, measured, pending)
        return (RegulatorOutput(p_actual=p_new, p_measured=measured, vented=vented),
                RegulatorState(p=p_new, pending=pending))


_NO_NOISE = np.empty(0)
