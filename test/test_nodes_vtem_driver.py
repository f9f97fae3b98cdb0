"""vtem_driver_node as a real process over real DDS, driving the VTEM emulator over real Modbus
TCP on 127.0.0.1 (the emulator runs in this process, so its registers and its time-stamped
write log can be inspected).

Covered: start-up enables exactly the used slots; commands land in the mapped valves in mbar
and measured pressures come back in Pa; clamping to the per-chamber limit; watchdog on
silence (vent + latch, diagnostics ERROR, commands not written until ~/rearm succeeds);
NaN / inf / wrong length / too-fast jumps; SIGINT and SIGTERM (zero setpoints, exhaust wait,
regulation off, exit 0); unreachable or non-running terminal at start (exit 3, one line
naming host:port); configuration errors (exit 2); link loss and restart (disconnected,
reconnect, vented until rearm); ``use_sim_time`` without /clock does not stop the node; a
SIGSTOPped driver never writes the commands queued while it was stopped.

Every wait is on a condition with a timeout. The only periodic sleep is the 100 Hz command
stream of :class:`CommandStream` (a publisher, not a wait).
"""
from __future__ import annotations

import math
import re
import signal
import socket
import threading
import time

import pytest

pytest.importorskip("pymodbus")

from ros_harness import wait_until  # noqa: E402

from soft_dosmc_ros.drivers.vtem import registers as R  # noqa: E402
from soft_dosmc_ros.drivers.vtem.emulator import EmulatorServer  # noqa: E402

NODE = "vtem_driver_node"
COMMAND, MEASURED = "/soft_arm/pressure_command", "/soft_arm/pressure_measured"
LOOPBACK = "127.0.0.1"
VALVES = [0, 1, 4, 5]          # chambers 0..3 -> slots 0 and 2
USED_SLOTS = (0, 2)
EXHAUST_S = 0.3
WATCHDOG_S = 0.5               # > default 0.1 so a loaded test machine does not trip it by accident


# --------------------------------------------------------------------------------------------
# helpers


@pytest.fixture
def emu():
    with EmulatorServer(LOOPBACK, 0, time_constant_s=0.02, enable_delay_s=0.05, max_mbar=2000,
                        rate_hz=200.0) as server:
        yield server


def params(port, **vtem):
    section = {"host": LOOPBACK, "port": port, "valves": VALVES, "timeout_s": 0.5,
               "watchdog_timeout_s": WATCHDOG_S, "exhaust_s": EXHAUST_S,
               # one stage (vent and latch together), as before the silence stage: these
               # tests time the latch; test_silence_vent_... times the silence stage
               "silence_vent_s": WATCHDOG_S,
               "reconnect_backoff_initial_s": 0.05, "reconnect_backoff_max_s": 0.2}
    section.update(vtem)
    return {NODE: {"ros__parameters": {"vtem": section}}}


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def setpoints(emu):
    return [emu.model.setpoint_raw(v) for v in VALVES]


def setpoint_addresses(emu):
    return {R.setpoint_address(v, emu.convention) for v in VALVES}


def control_addresses(emu):
    return {R.control_word_address(s, emu.convention): s for s in range(R.N_SLOTS)}


def setpoint_writes(emu, since=0.0):
    addrs = setpoint_addresses(emu)
    return [w for w in emu.model.writes() if w.address in addrs and w.t > since]


def float_msg(values):
    from std_msgs.msg import Float64MultiArray

    msg = Float64MultiArray()
    msg.data = [float(v) for v in values]
    return msg


class CommandStream:
    """Publishes ``value`` on the command topic at about 100 Hz from a thread (a controller)."""

    def __init__(self, listener, value):
        self._listener = listener
        self.value = list(value)
        self._run = threading.Event()
        self._stop = threading.Event()
        self.sent = 0                  # messages published so far
        self._thread = threading.Thread(target=self._loop, daemon=True, name="command-stream")
        self._thread.start()

    def _loop(self):
        while not self._stop.is_set():
            if self._run.is_set():
                self._listener.publish(COMMAND, float_msg(self.value))
                self.sent += 1
            time.sleep(0.01)

    def resume(self, value=None):
        if value is not None:
            self.value = list(value)
        self._run.set()

    def pause(self):
        self._run.clear()

    def close(self):
        self._stop.set()
        self._thread.join(5)


@pytest.fixture
def stream(listener):
    from std_msgs.msg import Float64MultiArray

    listener.publisher(COMMAND, Float64MultiArray)   # created here, used from the thread
    streams = []

    def make(value):
        s = CommandStream(listener, value)
        streams.append(s)
        return s

    yield make
    for s in streams:
        s.close()


def diag_values(status):
    return {kv.key: kv.value for kv in status.values}


def wait_diag(listener, predicate, since, timeout=5.0):
    """First /diagnostics status of the node (published after index ``since``) for which
    ``predicate(status, values)`` holds -> (status, values)."""
    from diagnostic_msgs.msg import DiagnosticArray

    def ours(msg):
        return [s for s in msg.status if s.name.endswith(NODE)]

    msg = listener.wait_for("/diagnostics", DiagnosticArray,
                            lambda m: any(predicate(s, diag_values(s)) for s in ours(m)),
                            timeout=timeout, since=since)
    status = next(s for s in ours(msg) if predicate(s, diag_values(s)))
    return status, diag_values(status)


def diag_count(listener):
    from diagnostic_msgs.msg import DiagnosticArray

    listener.subscribe("/diagnostics", DiagnosticArray)
    return listener.count("/diagnostics")


def rearm(listener):
    from std_srvs.srv import Trigger

    return listener.call(Trigger, f"/{NODE}/rearm", Trigger.Request(), timeout=10.0)


def connect(listener):
    from std_msgs.msg import Float64MultiArray

    listener.wait_for_subscribers(COMMAND, Float64MultiArray)
    listener.wait_for_publishers(MEASURED, Float64MultiArray)


def wait_setpoints(emu, expected, timeout=5.0):
    wait_until(lambda: setpoints(emu) == list(expected), timeout,
               message=f"emulator setpoints {list(expected)} (have {setpoints(emu)})")


def assert_latched_writes_are_zero(emu, since, count=10):
    """While latched and the command stream runs, every command is still written (a link
    check) but as zeros: wait for ``count`` such writes and check all of them."""
    wait_until(lambda: len(setpoint_writes(emu, since)) >= count, 5.0,
               message=f"{count} setpoint writes while latched")
    writes = setpoint_writes(emu, since)
    assert all(v == 0 for w in writes for v in w.values), writes
    assert setpoints(emu) == [0, 0, 0, 0]


def assert_switch_off_sequence(emu, since):
    """After ``since``: zero setpoints, >= exhaust_s later app 61 on the used slots, nothing
    written to the setpoints after that."""
    ctl = control_addresses(emu)
    log = [w for w in emu.model.writes() if w.t > since]
    offs = [w for w in log if w.address in ctl and w.values == (R.pack_control_word(
        R.APP_SWITCH_OFF, R.APP_CONTROL_SWITCH_OFF),)]
    assert sorted(ctl[w.address] for w in offs) == list(USED_SLOTS), log
    first_off = min(w.t for w in offs)
    sp_before = [w for w in log if w.address in setpoint_addresses(emu) and w.t < first_off]
    assert sp_before, "no zero setpoints before the switch-off"
    # the last value written to every used valve before the switch-off is 0 (the shut-down's
    # vent), written at least exhaust_s before it
    last = {}
    for w in sp_before:
        for k, value in enumerate(w.values):
            last[w.address + k] = (w.t, value)
    assert set(last) == setpoint_addresses(emu), sp_before
    assert all(value == 0 for _, value in last.values()), last
    vent_t = max(t for t, _ in last.values())
    assert first_off - vent_t >= EXHAUST_S - 0.01, (first_off - vent_t)
    assert first_off - vent_t <= EXHAUST_S + 0.5, (first_off - vent_t)
    assert not [w for w in log if w.address in setpoint_addresses(emu) and w.t > first_off]
    for s in USED_SLOTS:
        assert emu.model.status(s).valve_state == R.STATE_OFF
    for s in set(range(R.N_SLOTS)) - set(USED_SLOTS):   # never touched
        assert not [w for w in log if ctl.get(w.address) == s]


# --------------------------------------------------------------------------------------------
# tests


def test_startup_command_clamp_watchdog_rearm_and_sigint(start_node, listener, emu, stream):
    from std_msgs.msg import Float64MultiArray

    limits = [300.0, 300.0, 250.0, 300.0]
    node = start_node(NODE, name=NODE, params=params(emu.port, max_pressure_mbar=limits),
                      ros_args=["-p", "use_sim_time:=true"])  # no /clock: must not matter
    # READY comes after start-up: exactly the used slots were acknowledged, enabled, running
    ctl = control_addresses(emu)
    words = [(ctl[w.address], w.values[0]) for w in emu.model.writes() if w.address in ctl]
    for s in USED_SLOTS:
        mine = [word for slot, word in words if slot == s]
        assert mine == [R.pack_control_word(R.APP_ACKNOWLEDGE_ERRORS, R.APP_CONTROL_ACKNOWLEDGE),
                        R.pack_control_word(R.APP_PROPORTIONAL_PRESSURE,
                                            R.APP_CONTROL_BOTH_VALVES)], words
        assert emu.model.status(s).running
    assert {slot for slot, _ in words} == set(USED_SLOTS)
    assert not emu.model.status(1).running and not emu.model.status(3).running

    since = diag_count(listener)
    connect(listener)
    # steady-clock poll publishes measured pressures although sim time stands still
    listener.wait_for(MEASURED, Float64MultiArray, lambda m: list(m.data) == [0.0] * 4,
                      timeout=5.0)
    _, values = wait_diag(listener, lambda s, v: v.get("state") == "running", since)
    assert values["connected"] == "true" and values["endpoint"] == f"{LOOPBACK}:{emu.port}"

    # a command lands in the mapped valves in mbar; measured pressures come back in Pa
    command = [10000.0, 20000.0, 5000.0, 25000.0]
    cmd = stream(command)
    cmd.resume()
    wait_setpoints(emu, [100, 200, 50, 250])
    for v in (2, 3, 6, 7):
        assert emu.model.setpoint_raw(v) == 0
    n = listener.count(MEASURED)
    got = listener.wait_for(MEASURED, Float64MultiArray, lambda m: len(m.data) == 4 and all(
        abs(a - b) <= 100.0 for a, b in zip(m.data, command)), timeout=5.0, since=n)
    assert len(got.data) == 4

    # above the per-chamber limit (and below zero): clamped in the registers, counted
    cmd.value = [50000.0, 10000.0, 40000.0, -100.0]
    wait_setpoints(emu, [300, 100, 250, 0])
    since = diag_count(listener)
    _, values = wait_diag(listener, lambda s, v: int(v.get("clamped_count", "0")) > 0, since)
    assert values["state"] == "running"
    per_valve_max = dict(zip(VALVES, limits))
    for w in setpoint_writes(emu):
        first = next(v for v in VALVES if R.setpoint_address(v, emu.convention) == w.address)
        for k, value in enumerate(w.values):
            assert value <= per_valve_max[VALVES[VALVES.index(first) + k]], w

    # the VTEM set-up is not live-changeable
    (result,) = listener.set_parameters(NODE, {"vtem.max_pressure_mbar": 500.0})
    assert not result.successful and "vtem.max_pressure_mbar" in result.reason

    # silence > watchdog: vented and latched, diagnostics ERROR
    from diagnostic_msgs.msg import DiagnosticStatus

    cmd.value = [10000.0] * 4
    wait_setpoints(emu, [100] * 4)
    since = diag_count(listener)
    cmd.pause()
    wait_setpoints(emu, [0] * 4, timeout=5.0)
    status, values = wait_diag(listener, lambda s, v: v.get("state") == "latched", since)
    assert status.level == DiagnosticStatus.ERROR
    assert values["latched_reason"].startswith("watchdog"), values
    assert "latched: watchdog" in status.message
    writes = setpoint_writes(emu)
    last_cmd = max(w.t for w in writes if any(w.values))
    vent = min(w.t for w in writes if w.t > last_cmd)
    assert WATCHDOG_S - 0.05 <= vent - last_cmd <= WATCHDOG_S + 1.0, vent - last_cmd

    # a rearm is refused while the stream is stale
    answer = rearm(listener)
    assert not answer.success and "stale" in answer.message, answer.message
    # commands after the latch are not written (only zeros) until the rearm succeeds
    t_resume = time.monotonic()
    cmd.resume()
    assert_latched_writes_are_zero(emu, t_resume)
    answer = rearm(listener)
    assert answer.success and "watchdog" in answer.message, answer.message
    wait_setpoints(emu, [100] * 4)
    since = diag_count(listener)
    status, values = wait_diag(listener, lambda s, v: v.get("state") == "running", since)
    assert values["latched_reason"] == ""

    # SIGINT while pressurised: zero setpoints, exhaust wait, regulation off, exit 0
    t_signal = time.monotonic()
    assert node.stop(signal.SIGINT, timeout=10) == 0, node.tail()
    cmd.pause()
    assert_switch_off_sequence(emu, t_signal)
    log = node.log()
    assert "shutdown requested by SIGINT" in log and "regulation off" in log
    assert "LATCHED, all chambers vented: watchdog" in log
    assert "Traceback" not in log


def test_silence_vent_zeroes_without_latching_and_the_next_command_is_written(
        start_node, listener, emu, stream):
    """The first stage of the watchdog: a command source gone quiet for longer than
    ``vtem.silence_vent_s`` (pressure_node killed or stopped) gets every chamber vented
    within the silence and one poll period, without the latch; the next command is written
    again, no rearm needed. (Widened to 0.15 s / 6 s for a loaded test machine: the latch must
    not come before the command resumes, and the resume waits for a /diagnostics report.)"""
    from diagnostic_msgs.msg import DiagnosticStatus

    node = start_node(NODE, name=NODE, params=params(emu.port, silence_vent_s=0.15,
                                                     watchdog_timeout_s=6.0))
    connect(listener)
    cmd = stream([10000.0] * 4)
    cmd.resume()
    wait_setpoints(emu, [100] * 4)
    since = diag_count(listener)
    cmd.pause()
    wait_setpoints(emu, [0] * 4, timeout=5.0)
    t_vented = time.monotonic()
    writes = setpoint_writes(emu)
    last_cmd = max(w.t for w in writes if any(w.values))
    vent = min(w.t for w in writes if w.t > last_cmd)
    assert 0.15 - 0.05 <= vent - last_cmd < 2.0, vent - last_cmd
    status, values = wait_diag(listener, lambda s, v: v.get("silence_vented") == "true", since)
    assert status.level == DiagnosticStatus.WARN and values["state"] == "running", values
    assert "vented: no pressure command for more than 0.15 s" in status.message
    assert values["latched_reason"] == "" and int(values["silence_vents"]) >= 1
    cmd.resume([12000.0] * 4)
    assert time.monotonic() - t_vented < 4.5, "resumed too late to test the silence stage"
    wait_setpoints(emu, [120] * 4)             # written again without a rearm
    since = diag_count(listener)
    _, values = wait_diag(listener, lambda s, v: v.get("silence_vented") == "false", since)
    assert values["state"] == "running" and values["latched_reason"] == ""
    assert node.stop(signal.SIGTERM, timeout=10) == 0, node.tail()
    assert "LATCHED" not in node.log() and "Traceback" not in node.log()


@pytest.mark.parametrize("bad, reason", [
    ([10000.0, math.nan, 10000.0, 10000.0], "non-finite value in channel(s) [1]"),
    ([math.inf, 10000.0, 10000.0, 10000.0], "non-finite value in channel(s) [0]"),
    ([10000.0] * 3, "expected 4 values, got shape (3,)"),
    ([10000.0] * 5, "expected 4 values, got shape (5,)"),
])
def test_bad_command_vents_and_latches(start_node, listener, emu, stream, bad, reason):
    from diagnostic_msgs.msg import DiagnosticStatus

    start_node(NODE, name=NODE, params=params(emu.port))
    connect(listener)
    cmd = stream([10000.0] * 4)
    cmd.resume()
    wait_setpoints(emu, [100] * 4)
    since = diag_count(listener)
    # the stream itself turns bad (a single message could be dropped by a KEEP_LAST queue on
    # a loaded machine; a stream of them cannot), then good again
    cmd.value = bad
    wait_setpoints(emu, [0] * 4)
    cmd.value = [10000.0] * 4
    status, values = wait_diag(listener, lambda s, v: v.get("state") == "latched", since)
    assert status.level == DiagnosticStatus.ERROR and reason in values["latched_reason"], values
    assert_latched_writes_are_zero(emu, time.monotonic())
    answer = rearm(listener)
    assert answer.success, answer.message
    wait_setpoints(emu, [100] * 4)


def test_rate_limit_and_sigterm(start_node, listener, emu, stream):
    node = start_node(NODE, name=NODE, params=params(emu.port, max_rate_bar_per_s=1.0))
    connect(listener)
    cmd = stream([10000.0] * 4)
    cmd.resume()
    wait_setpoints(emu, [100] * 4)
    # 200 mbar within one 10 ms step >> 1 bar/s
    since = diag_count(listener)
    cmd.value = [30000.0] * 4
    wait_setpoints(emu, [0] * 4)
    _, values = wait_diag(listener, lambda s, v: v.get("state") == "latched", since)
    assert "Pa/s" in values["latched_reason"] and "100000.0 Pa/s" in values["latched_reason"]
    assert not [w for w in setpoint_writes(emu) if any(v > 100 for v in w.values)]
    # the stream continues at the new level (no further jump): rearm, then it is written
    answer = rearm(listener)
    assert answer.success, answer.message
    wait_setpoints(emu, [300] * 4)

    t_signal = time.monotonic()
    assert node.stop(signal.SIGTERM, timeout=10) == 0, node.tail()
    cmd.pause()
    assert_switch_off_sequence(emu, t_signal)
    assert "shutdown requested by SIGTERM" in node.log()


def test_link_loss_reconnects_and_stays_vented_until_rearm(start_node, listener, emu, stream):
    from diagnostic_msgs.msg import DiagnosticStatus

    node = start_node(NODE, name=NODE, params=params(emu.port))
    connect(listener)
    cmd = stream([10000.0] * 4)
    cmd.resume()
    wait_setpoints(emu, [100] * 4)

    since = diag_count(listener)
    emu.stop()                          # network outage: the model (registers) survives
    status, values = wait_diag(listener, lambda s, v: v.get("state") == "disconnected", since)
    assert status.level == DiagnosticStatus.ERROR and values["connected"] == "false"
    assert values["latched_reason"].startswith("connection lost"), values
    answer = rearm(listener)
    assert not answer.success and "connection is down" in answer.message

    since = diag_count(listener)
    t_restart = time.monotonic()
    emu.start()                         # same port
    status, values = wait_diag(listener, lambda s, v: v.get("state") == "latched"
                               and v.get("connected") == "true", since)
    assert status.level == DiagnosticStatus.ERROR and values["reconnects"] == "1", values
    for s in USED_SLOTS:                # re-enabled by the reconnect
        wait_until(lambda s=s: emu.model.status(s).running, 5.0, message=f"slot {s} running")
    # the commands keep coming: written as zeros, no pressure until the rearm
    assert_latched_writes_are_zero(emu, t_restart, count=20)
    answer = rearm(listener)
    assert answer.success and "connection lost" in answer.message, answer.message
    wait_setpoints(emu, [100] * 4)
    log = node.log()
    assert "link down" in log and "link restored" in log

    t_signal = time.monotonic()
    assert node.stop(signal.SIGINT, timeout=10) == 0, node.tail()
    cmd.pause()
    assert_switch_off_sequence(emu, t_signal)


def test_stopped_driver_never_writes_the_commands_queued_during_the_stop(start_node, listener,
                                                                        emu, stream):
    """SIGSTOP of the driver while the stream runs, the stream changes to a new value during
    the stop (so anything written from the queue is recognisable), SIGCONT: the driver vents
    and latches the watchdog (the silence it could not see), and the new value reaches the
    valves only after ~/rearm. Before, a resumed driver could apply its queue as fresh
    commands when they ran before the poll timer."""
    node = start_node(NODE, name=NODE, params=params(emu.port))
    connect(listener)
    cmd = stream([10000.0] * 4)
    cmd.resume()
    wait_setpoints(emu, [100] * 4)
    since = diag_count(listener)
    t_stop = time.monotonic()
    node.signal(signal.SIGSTOP)
    try:
        cmd.value = [20000.0] * 4           # 200 mbar: queued during the stop and after it
        sent = cmd.sent
        # >= 1 s of stop at most 100 messages a second: twice the 0.5 s watchdog
        wait_until(lambda: cmd.sent >= sent + 100 and time.monotonic() - t_stop >= 2 * WATCHDOG_S,
                   30.0, message="100 commands published while the driver is stopped")
        assert setpoints(emu) == [100] * 4  # nothing wrote during the stop
    finally:
        node.signal(signal.SIGCONT)
    t_cont = time.monotonic()
    wait_setpoints(emu, [0] * 4)
    _, values = wait_diag(listener, lambda s, v: v.get("state") == "latched", since)
    assert values["latched_reason"].startswith("watchdog"), values
    assert_latched_writes_are_zero(emu, t_cont, count=20)
    assert not [w for w in setpoint_writes(emu, t_stop) if any(v == 200 for v in w.values)]
    answer = rearm(listener)
    assert answer.success, answer.message
    wait_setpoints(emu, [200] * 4)


def test_shutdown_with_link_down_exits_3(start_node, listener, emu):
    node = start_node(NODE, name=NODE, params=params(emu.port))
    since = diag_count(listener)
    emu.stop()
    wait_diag(listener, lambda s, v: v.get("state") == "disconnected", since)
    assert node.stop(signal.SIGINT, timeout=10) == 3, node.tail()
    assert "switch-off not written: the link was down" in node.log()


def _error_lines(log):
    return [line for line in log.splitlines() if "[ERROR]" in line or "[FATAL]" in line]


def test_unreachable_terminal_exits_3_naming_host_port(start_node):
    port = free_port()                  # nothing listens there
    node = start_node(NODE, name=NODE, params=params(port), wait_ready=False)
    assert node.wait(timeout=20) == 3, node.tail()
    log = node.log()
    errors = _error_lines(log)
    assert len(errors) == 1, log
    assert f"{LOOPBACK}:{port}" in errors[0] and "start-up failed" in errors[0]
    assert "connect" in errors[0]
    assert "Traceback" not in log and "READY" not in log


def test_slots_not_running_exits_3_and_switches_off(start_node):
    with EmulatorServer(LOOPBACK, 0, enable_delay_s=30.0, rate_hz=200.0) as slow:
        node = start_node(NODE, name=NODE, params=params(slow.port, enable_timeout_s=0.3),
                          wait_ready=False)
        assert node.wait(timeout=20) == 3, node.tail()
        log = node.log()
        errors = _error_lines(log)
        assert len(errors) == 1, log
        assert re.search(rf"{LOOPBACK}:{slow.port}: start-up failed .*slot 0 not running", errors[0])
        assert "READY" not in log and "Traceback" not in log
        # nothing pressurised; what was enabled is switched off again
        for s in USED_SLOTS:
            assert R.unpack_control_word(slow.model.control_word(s)) == (
                R.APP_SWITCH_OFF, R.APP_CONTROL_SWITCH_OFF)
        assert setpoints(slow) == [0, 0, 0, 0]


@pytest.mark.parametrize("vtem, expected", [
    ({"valves": [0, 16]}, r"vtem\.valves: expected distinct valve indices 0\.\.15"),
    ({"valves": [0, 1, 1]}, r"vtem\.valves: expected distinct"),
    ({"max_pressure_mbar": [300.0, 300.0]}, r"vtem\.max_pressure_mbar: expected 4 values, got 2"),
    ({"watchdog_timeout_s": 1}, r"vtem\.watchdog_timeout_s: .*integer 1.*1\.0"),
    ({"address_convention": "weird"}, r"vtem\.address_convention: expected one of"),
    ({"silence_vent_s": 0.6}, r"vtem\.silence_vent_s: expected <= vtem\.watchdog_timeout_s "
                              r"\(0\.5\), got 0\.6"),
    ({"pressure_max": 1.0}, r"unknown key\(s\): vtem\.pressure_max"),
])
def test_configuration_errors_exit_2(start_node, vtem, expected):
    node = start_node(NODE, name=NODE, params=params(free_port(), **vtem), wait_ready=False)
    assert node.wait(timeout=20) == 2, node.tail()
    log = node.log()
    assert re.search(expected, log), log
    assert "Traceback" not in log and "READY" not in log


def test_in_process_descriptors_and_fatal_callback_error(ros_domain, emu):
    """The node class in this process (own context, no executor): parameter descriptors, and
    a bug below the node (an exception from the driver) vents, switches off and asks for
    shut-down instead of running on."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from soft_dosmc_ros.nodes.vtem_driver_node import VtemDriverNode

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = VtemDriverNode(context=context, parameter_overrides=[
            Parameter("vtem.port", value=emu.port), Parameter("vtem.valves", value=VALVES),
            Parameter("vtem.exhaust_s", value=0.05), Parameter("vtem.max_pressure_mbar", value=299.7)])
        try:
            assert node.max_pressure_pa.tolist() == [29900.0] * 4    # whole mbar, rounded down
            d = node.describe_parameter("vtem.watchdog_timeout_s")
            assert "vented" in d.description and d.floating_point_range[0].to_value == 10.0
            assert node.describe_parameter("vtem.port").integer_range[0].to_value == 65535
            assert "offset" in node.describe_parameter("vtem.address_convention").additional_constraints
            assert node.get_parameter("topics.pressure_command").value == COMMAND
            node._on_command(float_msg([40000.0] * 4))
            assert setpoints(emu) == [299] * 4 and node.clamped_count == 1

            def broken(t=None):
                raise RuntimeError("bug")

            node.driver.poll = broken
            with pytest.raises(RuntimeError):
                node._on_poll()
            assert node.shutdown_requested and "poll failed: RuntimeError: bug" in node.fatal
            node._on_command(float_msg([10000.0] * 4))               # ignored from now on
            assert setpoints(emu) == [299] * 4
            node.on_shutdown()
            assert setpoints(emu) == [0] * 4 and node.shutdown_failed is None
            for s in USED_SLOTS:
                assert emu.model.status(s).valve_state == R.STATE_OFF
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
