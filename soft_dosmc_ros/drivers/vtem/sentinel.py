"""Waiting for ``vtem_driver_node`` to exit, for the vent sentinel of ``scripts/run_hardware.sh``
(``python -m soft_dosmc_ros.drivers.vtem.vent --watch-pid PID --driver-log FILE ...``).

A VTEM keeps the setpoints it last received and the driver is its only client, so a driver
that dies without its own switch-off (SIGKILL, a crash) leaves the chambers pressurised. The
sentinel is a process started beside the driver, its imports done and its settings read,
that blocks here until the driver is gone and then vents at once (``vent.vent``) unless the
driver's log shows its switch-off (``vent.switched_off``). It never connects while the driver
lives: a terminal has one client at a time.

* The wait is a pidfd (``os.pidfd_open``, Linux >= 5.3) in ``select.poll``: the kernel wakes
  it at the exit. Where pidfd is not available the process is polled every ``POLL_S``
  instead; :attr:`DriverWatch.method` says which (the sentinel's READY line shows it).
* When the driver leads its own process group (``scripts/lib.sh::sdr_start`` starts it so),
  every live member of that group counts as the driver: under ``ros2 run`` the watched pid is
  the launcher and the node its child, and the terminal is free only when both are gone.
* SIGINT, SIGTERM and SIGHUP (the script stopping, or dying: ``SDR_PARENT_PID``,
  ``processes.end_with_parent``) do not end the wait, since the driver got its own stop and
  vents itself: it gets ``grace_s`` from the first signal, then its group is SIGKILLed (so
  that it cannot write after the vent) and the wait goes on as after a death. The handlers
  stay installed until :meth:`DriverWatch.close`: call it after the vent, which a signal
  must not cut short. A stop signal while the script (``parent_pid``) is alive and the driver
  runs is the sentinel itself being stopped, not the graph: :class:`StoppedWhileDriverRuns`
  is raised at once (the script sees the sentinel gone, stops the graph, and the driver
  switches off itself; before, the sentinel waited ``grace_s``, then SIGKILLed the running
  driver and vented, and the script named the driver, not the sentinel).

Linux only (``/proc`` for the group's members and the fallback's zombie check).
"""
from __future__ import annotations

import math
import os
import select
import signal
import time
from typing import Optional

__all__ = ["DriverWatch", "POLL_S"]

#: period of the fallback poll where pidfd is not available, s
POLL_S = 0.005

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _proc_stat(pid: int) -> Optional[tuple[str, int]]:
    """(state letter, process group) from ``/proc/PID/stat``; None when there is no such
    process (or no ``/proc``)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], int(fields[2])


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (``kill(pid, 0)`` alone counts zombies)."""
    stat = _proc_stat(pid)
    if stat is not None:
        return stat[0] not in "ZX"
    if os.path.isdir("/proc"):
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def _group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``, this one left out."""
    members: list[int] = []
    try:
        os.killpg(pgid, 0)     # cheap: an empty group needs no scan of /proc
    except ProcessLookupError:
        return members
    except PermissionError:
        pass
    try:
        names = os.listdir("/proc")
    except OSError:
        return members
    for name in names:
        if not name.isdigit() or int(name) == os.getpid():
            continue
        stat = _proc_stat(int(name))
        if stat is not None and stat[1] == pgid and stat[0] not in "ZX":
            members.append(int(name))
    return members


def _open_pidfd(pid: int) -> tuple[Optional[int], bool]:
    """(pidfd or None, whether pidfd works here). A process already gone gives (None, True)."""
    if not hasattr(os, "pidfd_open"):
        return None, False
    try:
        return os.pidfd_open(pid), True
    except ProcessLookupError:
        return None, True
    except OSError:            # ENOSYS (kernel < 5.3), EPERM in some sandboxes
        return None, False


class StoppedWhileDriverRuns(Exception):
    """A stop signal reached the sentinel alone: its script lives and so does the driver."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class DriverWatch:
    """Watches process ``pid`` (and its group, when it leads one) from construction on.

    Construct it before the driver could die unseen (the pidfd then holds the process, even
    as a zombie); it installs the SIGINT/SIGTERM/SIGHUP handlers (main thread only).
    :meth:`wait` blocks until the driver is gone.
    """

    def __init__(self, pid: int, parent_pid: Optional[int] = None) -> None:
        if pid <= 0:
            raise ValueError(f"watch-pid: expected a positive process id, got {pid}")
        self.pid = pid
        self.parent_pid = parent_pid
        self.signalled: Optional[int] = None      # the first stop signal received
        stat = _proc_stat(pid)
        self.leads_group = stat is not None and stat[1] == pid
        self._fds: dict[int, Optional[int]] = {}
        fd, works = _open_pidfd(pid)
        self._pidfd_works = works
        self._fds[pid] = fd
        self.method = "pidfd" if works else f"poll every {POLL_S * 1e3:.0f} ms (no pidfd here)"
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._previous_wakeup = signal.set_wakeup_fd(self._wake_w)
        self._previous = {signum: signal.signal(signum, self._on_signal)
                          for signum in _STOP_SIGNALS}

    def _on_signal(self, signum, frame) -> None:
        if self.signalled is None:
            self.signalled = signum

    # ------------------------------------------------------------------ liveness

    def _alive(self, pid: int) -> bool:
        if pid not in self._fds:
            fd = _open_pidfd(pid)[0] if self._pidfd_works else None
            if self._pidfd_works and fd is None:
                return False                      # gone before it could be held
            self._fds[pid] = fd
        fd = self._fds[pid]
        if fd is not None:
            return not self._exited(fd)
        # pidfd works, yet none: the watched process was gone at construction
        return False if self._pidfd_works else _running(pid)

    @staticmethod
    def _exited(fd: int) -> bool:
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        return bool(poller.poll(0))

    def _live_member(self) -> Optional[int]:
        """A process of the driver still running, None when all are gone."""
        if self._alive(self.pid):
            return self.pid
        if self.leads_group:
            for member in _group_members(self.pid):
                if self._alive(member):
                    return member
        return None

    def _sleep(self, pid: int, timeout: Optional[float]) -> None:
        """Until ``pid`` exits, a signal arrives or ``timeout`` s passed (None: no limit)."""
        poller = select.poll()
        poller.register(self._wake_r, select.POLLIN)
        fd = self._fds.get(pid)
        if fd is not None:
            poller.register(fd, select.POLLIN)
            ms = None if timeout is None else max(0, math.ceil(timeout * 1e3))
        else:
            ms = math.ceil(POLL_S * 1e3 if timeout is None else min(POLL_S, timeout) * 1e3)
        for ready, _events in poller.poll(ms):
            if ready == self._wake_r:
                try:
                    while os.read(self._wake_r, 64):
                        pass
                except BlockingIOError:
                    pass

    # ------------------------------------------------------------------ wait

    def wait(self, grace_s: float) -> Optional[str]:
        """Block until every process of the driver is gone. A stop signal gives it
        ``grace_s`` more, then its group (or the process) is SIGKILLed. -> None when it
        exited by itself, else a note of the SIGKILL."""
        if not grace_s >= 0:
            raise ValueError(f"grace_s: expected a non-negative float, got {grace_s}")
        deadline: Optional[float] = None
        note: Optional[str] = None
        told = False
        while True:
            pid = self._live_member()
            if pid is None:
                return note
            if pid != self.pid and not told:
                told = True
                print(f"vtem_driver_node (pid {self.pid}) exited; waiting for the rest of its "
                      f"process group (pid {pid})", flush=True)
            if (self.signalled is not None and self.parent_pid is not None
                    and os.getppid() == self.parent_pid):
                raise StoppedWhileDriverRuns(self.signalled)
            now = time.monotonic()
            if self.signalled is not None and deadline is None and note is None:
                deadline = now + grace_s
                print(f"{signal.Signals(self.signalled).name}: vtem_driver_node (pid "
                      f"{self.pid}) gets {grace_s:g} s to stop by itself", flush=True)
            if deadline is not None and now >= deadline:
                self._kill()
                note = (f"still running {grace_s:g} s after "
                        f"{signal.Signals(self.signalled).name}: SIGKILLed")
                deadline = None
                continue
            self._sleep(pid, None if deadline is None else deadline - now)

    def _kill(self) -> None:
        try:
            if self.leads_group:
                os.killpg(self.pid, signal.SIGKILL)
            else:
                os.kill(self.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def close(self) -> None:
        """Close the pidfds and the wake-up pipe, and restore the signal handlers."""
        signal.set_wakeup_fd(self._previous_wakeup)
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
        for fd in [*self._fds.values(), self._wake_r, self._wake_w]:
            if fd is not None:
                os.close(fd)
        self._fds.clear()
