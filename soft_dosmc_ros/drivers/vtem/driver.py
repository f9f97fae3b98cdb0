"""VtemDriver: client + CommandGuard + channel map + bounded reconnect. No ROS.

Chamber pressures are Pa (SI) on this side and integer mbar on the wire (1 mbar = 100 Pa).
Every public method takes an optional steady-clock time ``t`` (s); without it the injected
``clock`` is read. Blocking steps (waiting for "running", the exhaust wait of the switch-off)
use the injected ``sleep``.

Connection handling: any :class:`VtemError` while writing or reading marks the link down and
latches the guard (``connection lost``). ``command``/``poll`` then retry at most once per
backoff interval (``backoff_initial_s`` doubling up to ``backoff_max_s``); a successful
reconnect writes zero setpoints, acknowledges errors and re-enables regulation, and the guard
stays latched - pressure resumes only after :meth:`VtemDriver.rearm` and a fresh command.
An exception reply (:class:`VtemDeviceError`: the link works) first writes zero setpoints on
the same link, then takes the same path.

A used slot that stops running (error state, regulation off) latches and vents; the driver
then acknowledges errors and re-enables regulation on the used slots, retried on the same
backoff, and :meth:`VtemDriver.rearm` is refused until every used slot runs again.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from . import registers as R
from .client import VtemClient
from .errors import VtemDeviceError, VtemError
from .safety import CommandGuard, GuardDecision, RearmResult

PA_PER_MBAR = 100.0


def pa_to_mbar(pa) -> np.ndarray:
    """Pa -> integer mbar (rounded, never negative)."""
    return np.maximum(np.rint(np.asarray(pa, dtype=float) / PA_PER_MBAR), 0).astype(int)


def mbar_to_pa(mbar) -> np.ndarray:
    return np.asarray(mbar, dtype=float) * PA_PER_MBAR


@dataclass(frozen=True)
class ChannelMap:
    """Chamber ``i`` is driven by valve ``valves[i]`` (0..15, distinct)."""

    valves: tuple[int, ...]

    def __post_init__(self):
        valves = tuple(int(v) for v in self.valves)
        object.__setattr__(self, "valves", valves)
        if not valves:
            raise ValueError("channel map: expected at least one valve, got none")
        for v in valves:
            if not 0 <= v < R.N_VALVES:
                raise ValueError(f"channel map: valve index expected 0..{R.N_VALVES - 1}, got {v}")
        if len(set(valves)) != len(valves):
            raise ValueError(f"channel map: valves must be distinct, got {list(valves)}")

    @property
    def n(self) -> int:
        return len(self.valves)

    @property
    def slots(self) -> tuple[int, ...]:
        return R.slots_of_valves(self.valves)


@dataclass(frozen=True)
class PollResult:
    actual_pa: np.ndarray | None     # (n,) Pa per chamber; None when the read failed / link down
    status: dict                     # {slot: SlotStatus}
    decision: GuardDecision


class VtemDriver:
    """Drive chamber pressures through a VTEM safely.

    ``client``: a :class:`VtemClient` (or anything with its methods; tests may fake it).
    ``guard``: a :class:`CommandGuard` with ``guard.n == channel_map.n``.
    """

    def __init__(self, client: VtemClient, channel_map: ChannelMap | Sequence[int], guard: CommandGuard,
                 *, clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 enable_timeout_s: float = 2.0, exhaust_s: float = 1.0,
                 backoff_initial_s: float = 0.1, backoff_max_s: float = 2.0):
        self.channel_map = channel_map if isinstance(channel_map, ChannelMap) else ChannelMap(tuple(channel_map))
        if guard.n != self.channel_map.n:
            raise ValueError(f"guard: expected {self.channel_map.n} channels (channel map), got {guard.n}")
        if not 0 < backoff_initial_s <= backoff_max_s:
            raise ValueError(f"backoff: expected 0 < initial <= max, got {backoff_initial_s}, {backoff_max_s}")
        self.client, self.guard = client, guard
        self._clock, self._sleep = clock, sleep
        self.enable_timeout_s, self.exhaust_s = enable_timeout_s, exhaust_s
        self.backoff_initial_s, self.backoff_max_s = backoff_initial_s, backoff_max_s
        self._started = False
        self._connected = False
        self._backoff = backoff_initial_s
        self._next_retry_t: float | None = None
        self._reconnects = 0
        self._failures = 0
        self._slot_fault: str | None = None   # a used slot not running; recovery retried
        self._recoveries = 0
        self._last_error: str | None = None
        self._last_write: dict | None = None
        self._last_written_mbar: np.ndarray | None = None
        self._last_actual_pa: np.ndarray | None = None
        self._last_status: dict = {}
        self._call_start = (0.0, 0.0)

    def _now(self, t):
        now = self._clock() if t is None else float(t)
        self._call_start = (now, self._clock())
        return now

    def _retry_at(self) -> float:
        """When the next attempt is due: the backoff counts from the end of the failed request
        (a request that timed out must not use up the backoff and be retried at once)."""
        now, clock_then = self._call_start
        return now + max(0.0, self._clock() - clock_then) + self._backoff

    # --- lifecycle -----------------------------------------------------------------------

    def _bring_up(self) -> None:
        self.client.connect()
        self._write_mbar(np.zeros(self.channel_map.n, dtype=int), None, force=True)
        self.client.acknowledge_errors(self.channel_map.slots)
        self.client.enable_regulation(self.channel_map.slots, timeout_s=self.enable_timeout_s)

    def start(self, t: float | None = None) -> None:
        """Connect, zero the setpoints, acknowledge errors, enable regulation on the used slots.

        Raises :class:`VtemError` if the terminal is unreachable or a slot does not run.
        """
        self._bring_up()
        self._connected = True
        self._started = True
        self._slot_fault = None
        self._backoff = self.backoff_initial_s
        self.guard.connection_restored(self._now(t))

    def shutdown(self, t: float | None = None) -> None:
        """Vent (zero setpoints), wait ``exhaust_s``, switch regulation off, close."""
        now = self._now(t)
        self.guard.latch(now, "shutdown")
        try:
            if self._connected:
                self._last_written_mbar = None
                self.client.switch_off(self.exhaust_s, self.channel_map.slots)
                self._last_write = {"t": now, "mbar": {v: 0 for v in self.channel_map.valves}}
        except VtemError as err:
            self._last_error = str(err)
            raise
        finally:
            self.client.close()
            self._connected = False
            self._started = False

    # --- per tick ------------------------------------------------------------------------

    def command(self, t: float | None, pressures_pa: Sequence[float]) -> GuardDecision:
        """Validate and send one chamber-pressure command (Pa)."""
        now = self._now(t)
        decision = self.guard.accept(now, pressures_pa)
        self._maybe_reconnect(now)
        if self._connected:
            # Written on every command, changed or not: a steady stream doubles as a link check.
            self._send(decision, now, only_if_changed=False)
        return decision

    def poll(self, t: float | None = None) -> PollResult:
        """Watchdog tick, vent if it latched, reconnect if due, read actual pressures and status."""
        now = self._now(t)
        decision = self.guard.tick(now)
        self._maybe_reconnect(now)
        actual = None
        status: dict = {}
        if self._connected:
            self._send(decision, now)
        if self._connected:
            try:
                status, by_valve = self.client.read_image(self.channel_map.slots)
                actual = mbar_to_pa([by_valve[v] for v in self.channel_map.valves])
                self._last_actual_pa, self._last_status = actual, status
            except VtemError as err:
                self._lost(now, err)
        if status and self._started:
            bad = [s for s in self.channel_map.slots if not status[s].running]
            if bad and self._slot_fault is None:
                s = bad[0]
                self._slot_fault = f"slot {s} not running ({status[s]})"
                self._failures += 1
                self._last_error = self._slot_fault
                self._backoff = self.backoff_initial_s
                self._next_retry_t = self._retry_at()
                self.guard.latch(now, self._slot_fault)
                if self._connected:
                    self._send(self.guard.tick(now), now)
        return PollResult(actual, status, self.guard.tick(now))

    def rearm(self, t: float | None = None) -> RearmResult:
        if self._slot_fault is not None:
            return RearmResult(False, f"{self._slot_fault}: acknowledge and enable are retried "
                                      f"with backoff")
        return self.guard.rearm(self._now(t))

    # --- internals -----------------------------------------------------------------------

    def _send(self, decision: GuardDecision, now: float, only_if_changed: bool = True) -> None:
        self._write_mbar(pa_to_mbar(decision.output_pa), now, only_if_changed=only_if_changed)

    def _write_mbar(self, mbar: np.ndarray, now, force: bool = False, only_if_changed: bool = True) -> None:
        # force: part of bring-up, errors propagate to the caller.
        if only_if_changed and not force and self._last_written_mbar is not None and np.array_equal(mbar, self._last_written_mbar):
            return
        setpoints = {v: int(m) for v, m in zip(self.channel_map.valves, mbar)}
        # A command takes one request per slot. Stopped between two of them for longer than
        # the watchdog (the process SIGSTOPped or starved), the rest of the command would land
        # stale after the resume: stop there and vent instead.
        proceed = None if force or not np.any(mbar) else self._in_time
        try:
            done = self.client.write_setpoints_mbar(setpoints, proceed=proceed)
        except VtemError as err:
            if force:
                raise
            self._lost(now, err)
            return
        if done is False:
            self._vent_stalled_write(now)
            return
        self._last_written_mbar = np.array(mbar, dtype=int)
        self._last_write = {"t": now, "mbar": setpoints}

    def _in_time(self) -> bool:
        """Within the watchdog timeout of the start of the current call (steady clock)."""
        return self._clock() - self._call_start[1] <= self.guard.watchdog_timeout_s

    def _vent_stalled_write(self, now: float) -> None:
        stalled = self._clock() - self._call_start[1]
        self.guard.latch(now, f"watchdog: stalled {stalled:.3f} s inside a setpoint write "
                              f"(> {self.guard.watchdog_timeout_s:.3f} s): rest not written")
        self._write_mbar(np.zeros(self.channel_map.n, dtype=int), now, only_if_changed=False)

    def _lost(self, now: float, err: Exception) -> None:
        self._failures += 1
        self._last_error = str(err)
        if self._connected and isinstance(err, VtemDeviceError):
            # The terminal answered: the link can still carry the vent.
            self.guard.latch(now, f"device error: {err}")
            zeros = {v: 0 for v in self.channel_map.valves}
            try:
                self.client.write_setpoints_mbar(zeros)
                self._last_write = {"t": now, "mbar": zeros}
            except VtemError:
                pass
        if self._connected:
            self._backoff = self.backoff_initial_s
        self._connected = False
        self._last_written_mbar = None
        self._next_retry_t = self._retry_at()
        self.client.close()
        self.guard.connection_lost(now, str(err))

    def _maybe_reconnect(self, now: float) -> None:
        if not self._started or (self._connected and self._slot_fault is None):
            return
        if self._next_retry_t is not None and now < self._next_retry_t:
            return
        if self._connected:
            self._recover_slots(now)
            return
        try:
            self._bring_up()
        except VtemError as err:
            self._failures += 1
            self._last_error = str(err)
            self.client.close()
            self._backoff = min(2.0 * self._backoff, self.backoff_max_s)
            self._next_retry_t = self._retry_at()
            return
        self._connected = True
        self._reconnects += 1
        self._slot_fault = None
        self._backoff = self.backoff_initial_s
        self._next_retry_t = None
        self.guard.connection_restored(now)   # stays latched until rearm

    def _recover_slots(self, now: float) -> None:
        """A used slot stopped running on a live link: acknowledge, re-enable, wait running."""
        slots = self.channel_map.slots
        try:
            self.client.acknowledge_errors(slots)
            self.client.enable_regulation(slots, timeout_s=self.enable_timeout_s)
        except VtemError as err:
            if not self.client.connected or isinstance(err, VtemDeviceError):
                self._lost(now, err)
                return
            self._failures += 1
            self._last_error = str(err)
            self._backoff = min(2.0 * self._backoff, self.backoff_max_s)
            self._next_retry_t = self._retry_at()
            return
        self._slot_fault = None
        self._recoveries += 1
        self._backoff = self.backoff_initial_s
        self._next_retry_t = None

    # --- diagnostics ---------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._connected

    def diagnostics(self) -> dict:
        g = self.guard.status()
        if not self._started:
            state = "stopped"
        elif not self._connected:
            state = "disconnected"
        else:
            state = g["state"]
        return {
            "state": state,
            "latched_reason": g["latched_reason"],
            "guard": g,
            "last_write": self._last_write,
            "last_actual_pa": None if self._last_actual_pa is None else self._last_actual_pa.tolist(),
            "slot_status": {s: str(st) for s, st in self._last_status.items()},
            "connection": {
                "connected": self._connected,
                "endpoint": f"{getattr(self.client, 'host', '?')}:{getattr(self.client, 'port', '?')}",
                "failures": self._failures,
                "reconnects": self._reconnects,
                "slot_fault": self._slot_fault,
                "slot_recoveries": self._recoveries,
                "backoff_s": self._backoff,
                "next_retry_t": self._next_retry_t,
                "last_error": self._last_error,
            },
        }
