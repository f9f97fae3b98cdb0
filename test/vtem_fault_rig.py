"""Link and device faults of the VTEM against a running ``vtem_driver_node`` (issue 13, section 3).

Not a test module: ``test_vtem_link_faults.py`` asserts on what :func:`run_fault` returns and
``benchmarks/vtem_link_faults.py`` prints it. Everything is real: the node is its own process on
real DDS, it talks Modbus/TCP on 127.0.0.1 to the emulator, which is

* its own process (:class:`EmulatorProcess`, ``vtem_emulator --log-writes``) for the faults that
  need one: SIGKILL then a restart on the same port, SIGSTOP for ``PAUSE_S`` then SIGCONT;
* in this process (:class:`EmulatorServer`) for exception replies on read or write
  (``VtemModel.fail_next``), a slot in error state (``VtemModel.inject_error``) and a half-open
  link, where the node talks to it through :class:`LinkProxy`, a TCP proxy that can stop
  forwarding while keeping every connection open.

Both emulators stamp each applied write with ``time.monotonic()`` (one clock for all processes
of the machine), so the rig knows when the device was vented and whether any pressure reached it
between the latch and ``~/rearm``. Times of the node's state changes are the header stamps of its
``/diagnostics`` (published at once on a transition), against ``time.time()`` at the fault.
"""
from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from typing import Optional

from ros_harness import wait_until
from test_nodes_vtem_driver import (COMMAND, LOOPBACK, NODE, VALVES, CommandStream, connect,
                                    diag_values, params, rearm)

from soft_dosmc_ros.drivers.vtem import registers as R
from soft_dosmc_ros.drivers.vtem.emulator import EmulatorServer, parse_write
from soft_dosmc_ros.nodes import resolve_executable

FAULTS = ("emulator_sigkill", "emulator_sigstop", "exception_read", "exception_write",
          "slot_error", "half_open")
PAUSE_S = 1.0            # SIGSTOP length and the half-open outage
COMMAND_PA = [10000.0] * len(VALVES)
COMMAND_MBAR = [100] * len(VALVES)
FAULTY_SLOT = 2          # VALVES [0, 1, 4, 5] use slots 0 and 2
EMULATOR_KW = dict(time_constant_s=0.02, enable_delay_s=0.05, max_mbar=2000)


# --------------------------------------------------------------------------------------------
# devices


class _Device:
    """What the rig needs of an emulator: a port for the node, the write log, fault hooks."""

    convention = R.DEFAULT_CONVENTION
    node_port: int

    def writes(self) -> list:
        raise NotImplementedError

    def start_writes(self) -> float:
        """``time.monotonic()`` of the current power-on (registers all 0 then)."""
        return 0.0

    def setpoints(self) -> list[int]:
        image = setpoint_image([w for w in self.writes() if w.t >= self.start_writes()],
                               self.convention)
        return [image.get(R.setpoint_address(v, self.convention), 0) for v in VALVES]

    def close(self) -> None:
        pass


class EmulatorProcess(_Device):
    """``vtem_emulator --log-writes`` as its own process (own session); the write log of every
    run of it is kept, restarts reuse the port."""

    def __init__(self, env: Optional[dict] = None) -> None:
        self.env = dict(os.environ if env is None else env)
        self.cmd = resolve_executable("vtem_emulator", modules={
            "vtem_emulator": "soft_dosmc_ros.drivers.vtem.emulator"}, env=self.env)
        self.port = 0
        self.proc: Optional[subprocess.Popen] = None
        self._writes: list = []
        self._started_at = 0.0
        self._lock = threading.Lock()

    @property
    def node_port(self) -> int:
        return self.port

    def start(self, timeout: float = 30.0) -> "EmulatorProcess":
        args = [*self.cmd, "--port", str(self.port), "--log-writes", "--rate", "200",
                "--time-constant", str(EMULATOR_KW["time_constant_s"]),
                "--enable-delay", str(EMULATOR_KW["enable_delay_s"])]
        self._started_at = time.monotonic()
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, text=True, env=self.env,
                                     start_new_session=True)
        listening = threading.Event()
        threading.Thread(target=self._read, args=(self.proc, listening), daemon=True).start()
        if not listening.wait(timeout):
            raise AssertionError(f"vtem_emulator did not listen within {timeout} s")
        return self

    def _read(self, proc: subprocess.Popen, listening: threading.Event) -> None:
        for line in proc.stdout:
            record = parse_write(line)
            if record is not None:
                with self._lock:
                    self._writes.append(record)
            elif line.startswith("vtem_emulator listening on "):
                self.port = int(line.strip().rsplit(":", 1)[1])
                listening.set()

    def writes(self) -> list:
        with self._lock:
            return list(self._writes)

    def start_writes(self) -> float:
        return self._started_at

    def signal(self, signum: int) -> None:
        os.kill(self.proc.pid, signum)

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        self.proc.wait(10)

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.kill()
            self.proc.wait(10)


class InProcessEmulator(_Device):
    """:class:`EmulatorServer` in this process, optionally behind a :class:`LinkProxy`."""

    def __init__(self, proxied: bool = False) -> None:
        self.server = EmulatorServer(LOOPBACK, 0, rate_hz=200.0, **EMULATOR_KW).start()
        self.model = self.server.model
        self.proxy = LinkProxy(self.server.port) if proxied else None

    @property
    def node_port(self) -> int:
        return self.proxy.port if self.proxy else self.server.port

    def writes(self) -> list:
        return self.model.writes()

    def close(self) -> None:
        if self.proxy:
            self.proxy.close()
        self.server.stop()


class LinkProxy:
    """TCP proxy on 127.0.0.1 to ``upstream_port``, one upstream connection per client.

    :meth:`cut` turns it into a half-open link: every connection stays open, what arrives from
    either side is read and dropped, new connections are accepted and treated alike. After
    :meth:`heal`, new connections are forwarded again; the cut ones stay dead until their
    client closes them (a request lost in a dead link is never delivered late).
    """

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self._listen = socket.create_server((LOOPBACK, 0))
        self.port = self._listen.getsockname()[1]
        self._cut = threading.Event()
        self._closed = threading.Event()
        self._pairs: list[dict] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True, name="proxy-accept").start()

    def cut(self) -> None:
        with self._lock:
            self._cut.set()
            for pair in self._pairs:
                pair["dead"] = True

    def heal(self) -> None:
        self._cut.clear()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._listen.accept()
            except OSError:
                return
            with self._lock:
                dead = self._cut.is_set()
                upstream = None if dead else socket.create_connection((LOOPBACK, self.upstream_port))
                pair = {"client": client, "upstream": upstream, "dead": dead}
                self._pairs.append(pair)
            threading.Thread(target=self._pump, args=(pair,), daemon=True, name="proxy-pump").start()

    def _pump(self, pair: dict) -> None:
        ends = [s for s in (pair["client"], pair["upstream"]) if s is not None]
        try:
            while not self._closed.is_set():
                readable, _, _ = select.select(ends, [], [], 0.05)
                for sock in readable:
                    data = sock.recv(65536)
                    if not data:
                        return
                    other = pair["upstream"] if sock is pair["client"] else pair["client"]
                    if not pair["dead"] and other is not None:
                        other.sendall(data)
        except OSError:
            return
        finally:
            for sock in ends:
                sock.close()

    def close(self) -> None:
        self._closed.set()
        self._listen.close()


def setpoint_image(writes, convention, image: Optional[dict] = None) -> dict:
    """Register image ``{address: value}`` after applying ``writes`` in order to ``image``."""
    image = dict(image or {})
    for w in writes:
        for k, value in enumerate(w.values):
            image[w.address + k] = value
    return image


def _used_addresses(convention) -> set:
    return {R.setpoint_address(v, convention) for v in VALVES}


def setpoint_writes(device: _Device, after: float, before: float = float("inf")) -> list:
    used = _used_addresses(device.convention)
    return [w for w in device.writes() if after < w.t < before and any(
        w.address + k in used for k in range(len(w.values)))]


def pressurising(writes, convention) -> list:
    """The writes that put a value > 0 into a used setpoint register."""
    used = _used_addresses(convention)
    return [w for w in writes if any(v > 0 and w.address + k in used for k, v in enumerate(w.values))]


def vent_time(device: _Device, t_fault: float) -> Optional[float]:
    """``time.monotonic()`` of the first write after ``t_fault`` that leaves every used setpoint
    of the device that took the fault at 0 (None if it never did)."""
    used = _used_addresses(device.convention)
    image = {a: 1 for a in used}
    for w in device.writes():
        if w.t <= t_fault:
            continue
        if isinstance(device, EmulatorProcess) and w.t > device.start_writes() > t_fault:
            return None   # a new power-on after the fault: the device that took it is gone
        image = setpoint_image([w], device.convention, image)
        if all(image[a] == 0 for a in used):
            return w.t
    return None


# --------------------------------------------------------------------------------------------
# one fault


@dataclass
class FaultRun:
    fault: str
    state: str = ""                    # first state after the fault on /diagnostics
    reason: str = ""                   # its latched reason
    latch_s: float = float("nan")      # fault -> that diagnostics transition (node stamp)
    vent_s: Optional[float] = None     # fault -> device setpoints all 0 (None: never, device gone)
    refused_while_down: Optional[str] = None   # ~/rearm answer while the fault lasted
    reconnect_s: float = float("nan")  # end of the fault -> link up and regulation re-enabled
    after_reconnect: dict = field(default_factory=dict)   # diagnostics values then
    stale: list = field(default_factory=list)        # pressurising writes fault -> vented
    early: list = field(default_factory=list)        # pressurising writes vented -> rearm
    zero_writes: int = 0               # setpoint writes between reconnect and rearm (all 0)
    rearm_ok: bool = False
    rearm_message: str = ""
    resumed: bool = False              # setpoints back at the command after the rearm
    resume_s: float = float("nan")     # rearm reply -> setpoints back
    log: str = ""

    @property
    def only_after_rearm(self) -> bool:
        return not self.early and self.rearm_ok and self.resumed


def _diag_wait(listener, predicate, since: int, timeout: float):
    """First /diagnostics array from index ``since`` with a status of the node for which
    ``predicate(values)`` holds -> (stamp in s, values)."""
    from diagnostic_msgs.msg import DiagnosticArray

    def match(msg):
        return next((diag_values(s) for s in msg.status
                     if s.name.endswith(NODE) and predicate(diag_values(s))), None)

    msg = listener.wait_for("/diagnostics", DiagnosticArray, lambda m: match(m) is not None,
                            timeout=timeout, since=since)
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, match(msg)


def _diag_count(listener) -> int:
    from diagnostic_msgs.msg import DiagnosticArray

    listener.subscribe("/diagnostics", DiagnosticArray)
    return listener.count("/diagnostics")


def make_device(fault: str, env: Optional[dict] = None) -> _Device:
    if fault in ("emulator_sigkill", "emulator_sigstop"):
        return EmulatorProcess(env).start()
    return InProcessEmulator(proxied=fault == "half_open")


def _inject(fault: str, device) -> None:
    if fault == "emulator_sigkill":
        device.kill()
    elif fault == "emulator_sigstop":
        device.signal(signal.SIGSTOP)
    elif fault == "exception_read":
        device.model.fail_next("read", 1)
    elif fault == "exception_write":
        device.model.fail_next("write", 1)
    elif fault == "slot_error":
        device.model.inject_error(FAULTY_SLOT)
    elif fault == "half_open":
        device.proxy.cut()
    else:
        raise ValueError(f"fault: expected one of {FAULTS}, got {fault!r}")


def _restore(fault: str, device) -> None:
    """End a lasting fault (after ``PAUSE_S``); the momentary ones end by themselves."""
    if fault == "emulator_sigkill":
        device.start()                       # same port, power-on state
    elif fault == "emulator_sigstop":
        device.signal(signal.SIGCONT)
    elif fault == "half_open":
        device.proxy.heal()


LASTING = ("emulator_sigkill", "emulator_sigstop", "half_open")


def run_fault(fault: str, listener, start_node, *, node_params: Optional[dict] = None,
              env: Optional[dict] = None, timeout: float = 20.0) -> FaultRun:
    """Start a device and the node, stream ``COMMAND_PA`` at 100 Hz, inject ``fault``, wait for
    the latch, end the fault, wait for the reconnect, watch the setpoints until ``~/rearm``,
    rearm and wait for the pressure to return. ``start_node(params) -> NodeProcess``."""
    from std_msgs.msg import Float64MultiArray

    run = FaultRun(fault)
    device = make_device(fault, env)
    stream = None
    try:
        node = start_node(params(device.node_port, **(node_params or {})))
        listener.publisher(COMMAND, Float64MultiArray)
        connect(listener)
        stream = CommandStream(listener, COMMAND_PA)
        stream.resume()
        wait_until(lambda: device.setpoints() == COMMAND_MBAR, timeout,
                   message=f"setpoints {COMMAND_MBAR} before the fault")
        since = _diag_count(listener)
        t_mono, t_wall = time.monotonic(), time.time()
        _inject(fault, device)

        stamp, values = _diag_wait(listener, lambda v: v.get("state") in ("latched", "disconnected"),
                                   since, timeout)
        run.state, run.reason, run.latch_s = values["state"], values["latched_reason"], stamp - t_wall
        t_end_wall = t_wall
        if fault in LASTING:
            answer = rearm(listener)
            run.refused_while_down = None if answer.success else answer.message
            # the outage lasts PAUSE_S from the fault (a fixed fault length, not a wait on state)
            time.sleep(max(0.0, t_mono + PAUSE_S - time.monotonic()))
            _restore(fault, device)
            t_end_wall = time.time()     # a restarted emulator: from the moment it listens
        key = "slot_recoveries" if fault == "slot_error" else "reconnects"
        stamp, values = _diag_wait(listener, lambda v: v.get("state") == "latched" and v.get(
            "connected") == "true" and int(v.get(key, "0")) >= 1 and not v.get("slot_fault"),
            since, timeout)
        run.reconnect_s, run.after_reconnect = stamp - t_end_wall, values
        t_back = time.monotonic()
        # the commands keep coming: while latched they are written, as zeros
        wait_until(lambda: len(setpoint_writes(device, t_back)) >= 20, timeout,
                   message="20 setpoint writes after the reconnect")
        t_rearm = time.monotonic()
        answer = rearm(listener)
        run.rearm_ok, run.rearm_message = bool(answer.success), answer.message
        t_answer = time.monotonic()
        between = setpoint_writes(device, t_back, t_rearm)
        run.zero_writes = len(between) - len(pressurising(between, device.convention))
        # vented: the first all-zero image after the fault, or the restarted device's power-on
        vented = vent_time(device, t_mono)
        run.vent_s = None if vented is None else vented - t_mono
        if vented is None and isinstance(device, EmulatorProcess):
            vented = device.start_writes()
        vented = t_rearm if vented is None else vented
        run.stale = pressurising(setpoint_writes(device, t_mono, vented + 1e-9), device.convention)
        run.early = pressurising(setpoint_writes(device, vented, t_rearm), device.convention)
        try:
            wait_until(lambda: device.setpoints() == COMMAND_MBAR, timeout,
                       message="setpoints back after the rearm")
            run.resumed, run.resume_s = True, time.monotonic() - t_answer
        except TimeoutError:
            run.resumed = False
        run.log = node.log()
        return run
    finally:
        if stream is not None:
            stream.close()
        device.close()
