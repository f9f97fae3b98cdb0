"""Input watchdog (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

import math
import time
from typing import Callable, Optional

from ...core.errors import ConfigError


class InputWatch:
    """Arrival bookkeeping for one input on the steady clock (``time.monotonic_ns``).

    ``tick()`` at every arrival; ``age_s()``, ``stale()``, ``rate_hz`` (EWMA of the arrival
    interval, inverted) and ``latency_s`` (EWMA of what the caller passes) are read by
    watchdogs and diagnostics. ``timeout_s=None`` means "never stale once seen".
    Not thread-safe by itself; all our callbacks run on one executor thread.
    """

    __slots__ = ("name", "timeout_s", "alpha", "count", "last_ns", "_interval_s", "latency_s",
                 "_clock")

    def __init__(self, name: str, timeout_s: Optional[float] = None, *, alpha: float = 0.1,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if timeout_s is not None and not timeout_s > 0.0:
            raise ConfigError(f"{name}: watchdog timeout must be positive, got {timeout_s!r}")
        self.name = name
        self.timeout_s = timeout_s
        self.alpha = alpha
        self.count = 0
        self.last_ns: Optional[int] = None
        self._interval_s: Optional[float] = None
        self.latency_s: Optional[float] = None
        self._clock = clock_ns

    def tick(self, now_ns: Optional[int] = None, latency_s: Optional[float] = None) -> None:
        now = self._clock() if now_ns is None else now_ns
        if self.last_ns is not None:
            dt = (now - self.last_ns) * 1e-9
            if self._interval_s is None:
                self._interval_s = dt
            else:
                self._interval_s += self.alpha * (dt - self._interval_s)
        self.last_ns = now
        self.count += 1
        if latency_s is not None and math.isfinite(latency_s):
            if self.latency_s is None:
                self.latency_s = latency_s
            else:
                self.latency_s += self.alpha * (latency_s - self.latency_s)

    def age_s(self, now_ns: Optional[int] = None) -> float:
        if self.last_ns is None:
            return math.inf
        now = self._clock() if now_ns is None else now_ns
        return (now - self.last_ns) * 1e-9

    def stale(self, now_ns: Optional[int] = None) -> bool:
        """True before the first arrival and when older than ``timeout_s``."""
        if self.last_ns is None:
            return True
        return self.timeout_s is not None and self.age_s(now_ns) > self.timeout_s

    @property
    def rate_hz(self) -> float:
        if not self._interval_s:
            return 0.0
        return 1.0 / self._interval_s

    def summary(self) -> dict[str, str]:
        age = self.age_s()
        out = {f"{self.name}.rate_hz": f"{self.rate_hz:.1f}",
               f"{self.name}.age_s": "never" if math.isinf(age) else f"{age:.3f}",
               f"{self.name}.count": str(self.count),
               f"{self.name}.stale": str(self.stale()).lower()}
        if self.latency_s is not None:
            out[f"{self.name}.latency_ms"] = f"{self.latency_s * 1e3:.2f}"
        return out


def ewma_latency(watch, value: float) -> None:
    """Fold one latency sample (s) into ``watch.latency_s`` (EWMA with ``watch.alpha``)."""
    if math.isfinite(value):
        watch.latency_s = value if watch.latency_s is None else \
            watch.latency_s + watch.alpha * (value - watch.latency_s)
