"""CommandGuard: what may reach the valves. Pure logic; time is always an argument.

The caller passes a steady-clock time ``t`` (s) to every method. Pressures are Pa, shape
``(n_channels,)``.

Rules
-----
* The output is always inside ``[0, max_pressure_pa]`` per channel, whatever arrives.
* A command that is not finite, has the wrong length, comes with a time earlier than the
  previous one, or changes faster than ``max_rate_pa_per_s`` from the previous command
  latches a fault.
* ``tick(t)``: more than ``silence_vent_s`` since the last command vents without latching
  (output zero; the next valid command within ``watchdog_timeout_s`` of the last one is output
  again), more than ``watchdog_timeout_s`` latches a fault. Both run from the first command
  (before any command the output is zero anyway). The two stages keep the valves' exposure to
  a dead command source short (the silence vent) while a latch, which needs an operator's
  ``rearm``, stays reserved for a silence well past what a stall of the graph causes.
* ``accept(t, p)`` runs the same watchdog check first: a command that arrives after a silence
  longer than the timeout finds the guard latched and is not output (``stale`` in its
  decision when this call, not an earlier ``tick``, latched). Such a command was queued
  while the caller could not run (its process stopped or starved, a callback blocked): the
  tick that should have vented during the silence never ran, and applying the queue would
  replay stale commands after the resume. The pressure command carries no stamp
  (``std_msgs/Float64MultiArray``), so the silence is judged on the caller's steady clock,
  between receipts.
* While latched, the output is zero (vent) until :meth:`CommandGuard.rearm` succeeds; rearm
  needs the link up and the last command fresh (or no command ever). After a rearm the output
  stays zero until the next accepted command: pressure never comes back by itself.
* :meth:`connection_lost` latches; :meth:`connection_restored` only records that the link is
  back - the guard stays latched until rearmed.
* Commands received while latched are still validated and recorded (time and value, used for
  freshness and the rate check) but never output.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from soft_dosmc_ros.core.errors import ConfigError


@dataclass(frozen=True)
class GuardDecision:
    """Result of ``accept`` / ``tick``.

    ``output_pa``: what to send, ``(n,)`` Pa, within limits (zeros when latched).
    ``accepted``: the command was valid (``accept`` only; ``tick`` reports False).
    ``latched``/``reason``: fault state after this call, reason of the latch (else None).
    ``clamped``: some channel of this command was outside ``[0, max]`` and was clamped.
    ``stale``: this command came after a silence longer than the watchdog timeout that no
    ``tick`` had acted on; this call latched (the watchdog) and the command is not output.
    """

    output_pa: np.ndarray
    accepted: bool
    latched: bool
    reason: str | None
    clamped: bool = False
    stale: bool = False


@dataclass(frozen=True)
class RearmResult:
    ok: bool
    reason: str

    def __bool__(self) -> bool:
        return self.ok


class CommandGuard:
    """Watchdog, validity, rate and range guard for ``n_channels`` pressure channels.

    ``max_pressure_pa``: scalar or ``(n_channels,)``, > 0.
    ``watchdog_timeout_s``: allowed silence between commands before the guard latches
    (default 0.1 s).
    ``silence_vent_s``: silence after which the output is zero until the next command, without
    latching; ``0 < silence_vent_s <= watchdog_timeout_s``; None (default) = the watchdog's,
    i.e. no separate stage.
    ``max_rate_pa_per_s``: allowed ``|p_k - p_{k-1}| / (t_k - t_{k-1})`` per channel (after
    clamping); ``math.inf`` disables the check.
    """

    def __init__(self, n_channels: int, max_pressure_pa, *, watchdog_timeout_s: float = 0.1,
                 max_rate_pa_per_s: float = math.inf, silence_vent_s: float | None = None):
        if isinstance(n_channels, bool) or not isinstance(n_channels, int) or n_channels < 1:
            raise ConfigError(f"n_channels: expected a positive int, got {n_channels!r}")
        pmax = np.array(max_pressure_pa, dtype=float)
        if pmax.ndim == 0:
            pmax = np.full(n_channels, float(pmax))
        if pmax.shape != (n_channels,):
            raise ConfigError(f"max_pressure_pa: expected a scalar or {n_channels} values, "
                              f"got shape {pmax.shape}")
        if not (np.all(np.isfinite(pmax)) and np.all(pmax > 0)):
            raise ConfigError(f"max_pressure_pa: expected positive finite values, got {pmax.tolist()}")
        if not (math.isfinite(watchdog_timeout_s) and watchdog_timeout_s > 0):
            raise ConfigError(f"watchdog_timeout_s: expected a positive float, got {watchdog_timeout_s}")
        if silence_vent_s is None:
            silence_vent_s = watchdog_timeout_s
        if not (math.isfinite(silence_vent_s) and 0 < silence_vent_s <= watchdog_timeout_s):
            raise ConfigError(f"silence_vent_s: expected 0 < silence_vent_s <= watchdog_timeout_s "
                              f"({watchdog_timeout_s}), got {silence_vent_s}")
        if not max_rate_pa_per_s > 0:
            raise ConfigError(f"max_rate_pa_per_s: expected a positive float, got {max_rate_pa_per_s}")
        self.n = n_channels
        self.max_pressure_pa = pmax
        self.watchdog_timeout_s = float(watchdog_timeout_s)
        self.silence_vent_s = float(silence_vent_s)
        self.max_rate_pa_per_s = float(max_rate_pa_per_s)
        self._zero = np.zeros(n_channels)
        self.reset()

    def reset(self) -> None:
        """Back to the initial state: armed, connected, no command, zero output."""
        self._latched_reason: str | None = None
        self._latched_at: float | None = None
        self._connected = True
        self._last_cmd_t: float | None = None     # time of the last valid command
        self._last_cmd: np.ndarray | None = None  # its clamped value
        self._output = self._zero.copy()
        self._faults = 0
        self._silenced = False     # vented by the silence stage, not latched
        self._silence_vents = 0

    # --- state -------------------------------------------------------------------------

    @property
    def latched(self) -> bool:
        return self._latched_reason is not None

    @property
    def reason(self) -> str | None:
        return self._latched_reason

    @property
    def silenced(self) -> bool:
        """Vented by the silence stage (not latched): the next fresh command is output."""
        return self._silenced

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def output_pa(self) -> np.ndarray:
        return self._output.copy()

    def status(self) -> dict:
        return {
            "state": "latched" if self.latched else "armed",
            "latched_reason": self._latched_reason,
            "latched_at": self._latched_at,
            "connected": self._connected,
            "last_command_t": self._last_cmd_t,
            "faults": self._faults,
            "silenced": self._silenced,
            "silence_vents": self._silence_vents,
        }

    def _decision(self, accepted: bool, clamped: bool = False, stale: bool = False) -> GuardDecision:
        out = self._output.copy()
        out.setflags(write=False)
        return GuardDecision(out, accepted, self.latched, self._latched_reason, clamped, stale)

    def latch(self, t: float, reason: str) -> GuardDecision:
        """Latch a fault (keeps the first reason if already latched); output zeros."""
        self._silenced = False
        if self._latched_reason is None:
            self._latched_reason = reason
            self._latched_at = float(t)
            self._faults += 1
        self._output = self._zero.copy()
        return self._decision(False)

    # --- inputs ------------------------------------------------------------------------

    def accept(self, t: float, pressures_pa: Sequence[float]) -> GuardDecision:
        """Validate one command at time ``t``; -> what to send now."""
        try:
            p = np.asarray(pressures_pa, dtype=float)
        except (TypeError, ValueError):
            return self.latch(t, f"command: expected {self.n} numbers, got {pressures_pa!r}")
        if p.shape != (self.n,):
            return self.latch(t, f"command: expected {self.n} values, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            bad = [i for i in range(self.n) if not math.isfinite(p[i])]
            return self.latch(t, f"command: non-finite value in channel(s) {bad}")
        if not math.isfinite(t):
            return self.latch(t, f"command: non-finite time {t}")
        clamped_p = np.clip(p, 0.0, self.max_pressure_pa)
        clamped = bool(np.any(clamped_p != p))
        # the watchdog first: after a silence no tick acted on, this command is a backlog
        stale = not self.latched and self._expired(t)
        if stale:
            self.latch(t, f"watchdog: no command for {t - self._last_cmd_t:.3f} s "
                          f"(> {self.watchdog_timeout_s:.3f} s), found at the next command")
        prev_t, prev = self._last_cmd_t, self._last_cmd
        if prev_t is not None:
            dt = t - prev_t
            if dt < 0:
                return self.latch(t, f"command: time went backwards ({t} < {prev_t})")
            step = np.abs(clamped_p - prev)
            if math.isfinite(self.max_rate_pa_per_s) and np.any(step > self.max_rate_pa_per_s * dt):
                i = int(np.argmax(step))
                rate = math.inf if dt == 0 else step[i] / dt
                self._last_cmd_t, self._last_cmd = float(t), clamped_p
                return self.latch(t, f"command: channel {i} changed {step[i]:.1f} Pa in {dt:.4f} s "
                                     f"({rate:.1f} Pa/s > max {self.max_rate_pa_per_s:.1f} Pa/s)")
        self._last_cmd_t, self._last_cmd = float(t), clamped_p
        if self.latched:
            return self._decision(True, clamped, stale)
        self._silenced = False
        self._output = clamped_p.copy()
        return self._decision(True, clamped)

    def _expired(self, t: float) -> bool:
        return self._last_cmd_t is not None and t - self._last_cmd_t > self.watchdog_timeout_s

    def tick(self, t: float) -> GuardDecision:
        """Watchdog check at time ``t``; -> what to send now."""
        if not self.latched and self._expired(t):
            return self.latch(t, f"watchdog: no command for {t - self._last_cmd_t:.3f} s "
                                 f"(> {self.watchdog_timeout_s:.3f} s)")
        if (not self.latched and not self._silenced and self._last_cmd_t is not None
                and t - self._last_cmd_t > self.silence_vent_s):
            self._silenced = True
            self._silence_vents += 1
            self._output = self._zero.copy()
        return self._decision(False)

    def connection_lost(self, t: float, detail: str = "") -> GuardDecision:
        self._connected = False
        return self.latch(t, "connection lost" + (f": {detail}" if detail else ""))

    def connection_restored(self, t: float) -> None:
        """The link is back; stay latched (the operator or supervisor must rearm)."""
        self._connected = True

    def rearm(self, t: float) -> RearmResult:
        """Clear a latched fault if it is safe to; -> ok and why (not)."""
        if not self._connected:
            return RearmResult(False, "connection is down")
        if self._last_cmd_t is not None and t - self._last_cmd_t > self.watchdog_timeout_s:
            return RearmResult(False, f"last command is stale ({t - self._last_cmd_t:.3f} s old "
                                      f"> {self.watchdog_timeout_s:.3f} s)")
        was = self._latched_reason
        self._latched_reason = None
        self._latched_at = None
        self._output = self._zero.copy()   # resume only with the next accepted command
        return RearmResult(True, f"rearmed (was: {was})" if was else "already armed")
