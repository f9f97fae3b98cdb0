"""VTEM link and device faults (issue 13, section 3).

Node level, one test per fault through :func:`vtem_fault_rig.run_fault`: vtem_driver_node is a
real process on real DDS driving the emulator over real Modbus/TCP on 127.0.0.1 with a 100 Hz
command stream; the emulator is its own process for SIGKILL (restarted on the same port) and
SIGSTOP (1 s), in this process for one exception reply on a read or a write, a slot in error
state, and a half-open link (1 s, through a TCP proxy that stops forwarding). Each asserts: the
driver latches (diagnostics state and reason), vents as far as the link allows, refuses
``~/rearm`` while the fault lasts, reconnects (or recovers the slot), writes only zeros until
``~/rearm`` and the commanded pressure after it.

Driver level (no ROS, injected time): ``~/rearm`` is refused while a used slot is not running
and the slot is recovered on the backoff; an exception reply vents on the same link; the
reconnect backoff counts from the end of a request that timed out.

Times are measured by ``benchmarks/vtem_link_faults.py``, never asserted here.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

pytest.importorskip("pymodbus")

from test_nodes_vtem_driver import LOOPBACK, NODE, VALVES  # noqa: E402
from vtem_fault_rig import COMMAND_MBAR, COMMAND_PA, FAULTY_SLOT, InProcessEmulator, run_fault  # noqa: E402

from soft_dosmc_ros.drivers.vtem import registers as R  # noqa: E402
from soft_dosmc_ros.drivers.vtem.client import VtemClient  # noqa: E402
from soft_dosmc_ros.drivers.vtem.driver import ChannelMap, VtemDriver  # noqa: E402
from soft_dosmc_ros.drivers.vtem.errors import VtemError  # noqa: E402
from soft_dosmc_ros.drivers.vtem.safety import CommandGuard  # noqa: E402

LINK = (r"connection lost: (write_registers|read_input_registers) at address"
        r" \d+ on 127\.0\.0\.1:\d+ failed: ")
CASES = {
    # fault: (first state, reason, log line of the recovery)
    "emulator_sigkill": ("disconnected", LINK + r".*(reset|closed|refused|Broken pipe)", "link restored"),
    "emulator_sigstop": ("disconnected", LINK + r".*No response", "link restored"),
    "exception_read": ("disconnected", r"device error: read_input_registers .*exception_code=4",
                       "link restored"),
    "exception_write": ("disconnected", r"device error: write_registers .*exception_code=4",
                        "link restored"),
    "slot_error": ("latched", rf"slot {FAULTY_SLOT} not running \(app 3 state 3",
                   "errors acknowledged, regulation re-enabled"),
    "half_open": ("disconnected", LINK + r".*No response", "link restored"),
}


@pytest.fixture
def start_vtem(start_node):
    return lambda params: start_node(NODE, name=NODE, params=params, ready_timeout=30.0)


@pytest.mark.parametrize("fault", list(CASES))
def test_fault_latches_vents_reconnects_and_resumes_only_after_rearm(fault, listener, start_vtem,
                                                                     ros_env):
    state, reason, recovered = CASES[fault]
    run = run_fault(fault, listener, start_vtem, env=ros_env, timeout=30.0)
    # latched, with the reason on /diagnostics
    assert run.state == state and re.search(reason, run.reason), (run.state, run.reason)
    # vented as far as the link allows: a killed emulator is gone (its successor powers up at
    # 0); every other one got all used setpoints 0 after the fault
    assert (run.vent_s is None) == (fault == "emulator_sigkill"), run.vent_s
    # before the vent the device took nothing but the command of before the fault (commands
    # written before a momentary fault took effect, requests a paused emulator had queued)
    assert all(v in (0, COMMAND_MBAR[0]) for w in run.stale for v in w.values), run.stale
    if fault in ("emulator_sigkill", "emulator_sigstop", "half_open"):
        assert run.refused_while_down == "connection is down", run.refused_while_down
    # reconnected (the slot recovered on a link that stayed up), still latched
    after = run.after_reconnect
    assert after["state"] == "latched" and after["connected"] == "true", after
    if fault == "slot_error":
        assert after["reconnects"] == "0" and int(after["slot_recoveries"]) >= 1, after
    else:
        assert int(after["reconnects"]) >= 1, after
    assert recovered in run.log, run.log[-3000:]
    # the commands kept coming: written as zeros only, until the rearm; then the pressure
    assert run.early == [] and run.zero_writes >= 20, (run.early, run.zero_writes)
    assert run.rearm_ok and run.rearm_message.startswith("rearmed (was: "), run.rearm_message
    assert run.resumed


# --------------------------------------------------------------------------------------------
# driver level


def _setpoints(model):
    return [model.setpoint_raw(v) for v in VALVES]


@pytest.fixture
def pressurised():
    """(emulator in this process, driver started at t = 0 with the command written); the
    backoff is 5 s so that injected times decide when a retry is due (it counts from the end of
    the failed request, in real time: the injected times leave 2 s for that on a loaded host)."""
    emu = InProcessEmulator()
    try:
        guard = CommandGuard(len(VALVES), 30000.0, watchdog_timeout_s=10.0)
        drv = VtemDriver(VtemClient(LOOPBACK, emu.server.port, timeout=0.5), ChannelMap(VALVES),
                         guard, exhaust_s=0.0, backoff_initial_s=5.0, backoff_max_s=5.0)
        drv.start(0.0)
        drv.command(0.0, COMMAND_PA)
        assert _setpoints(emu.model) == COMMAND_MBAR
        yield emu, drv
        drv.shutdown(30.0)
    finally:
        emu.close()


def test_slot_error_refuses_rearm_until_the_slot_is_recovered_on_the_backoff(pressurised):
    emu, drv = pressurised
    emu.model.inject_error(FAULTY_SLOT)
    result = drv.poll(0.01)
    assert result.decision.latched and _setpoints(emu.model) == [0] * 4
    assert drv.diagnostics()["connection"]["slot_fault"].startswith(f"slot {FAULTY_SLOT} not running")
    emu.model.clear_log()
    drv.command(1.0, COMMAND_PA)               # fresh stream, link up, slot in error
    answer = drv.rearm(1.0)
    assert not answer.ok and f"slot {FAULTY_SLOT} not running" in answer.reason
    drv.poll(1.0)                              # backoff (5 s) not over: nothing acknowledged
    control = {R.control_word_address(s, emu.convention) for s in range(R.N_SLOTS)}
    assert not [w for w in emu.model.writes() if w.address in control]
    assert emu.model.status(FAULTY_SLOT).valve_state == R.STATE_ERROR
    drv.command(7.0, COMMAND_PA)               # due: acknowledge, re-enable, wait running
    assert emu.model.status(FAULTY_SLOT).running
    diag = drv.diagnostics()
    assert diag["connection"]["slot_fault"] is None and diag["connection"]["slot_recoveries"] == 1
    assert diag["state"] == "latched" and diag["connection"]["reconnects"] == 0
    assert _setpoints(emu.model) == [0] * 4    # still vented
    assert drv.rearm(7.01).ok
    drv.command(7.02, COMMAND_PA)
    assert _setpoints(emu.model) == COMMAND_MBAR


@pytest.mark.parametrize("kind", ["read", "write"])
def test_exception_reply_vents_on_the_same_link(pressurised, kind):
    emu, drv = pressurised
    emu.model.fail_next(kind, 1)
    drv.poll(0.01) if kind == "read" else drv.command(0.01, COMMAND_PA)
    # vented at once on the link that answered, not only at the reconnect 5 s later
    assert _setpoints(emu.model) == [0] * 4
    diag = drv.diagnostics()
    assert diag["state"] == "disconnected" and diag["latched_reason"].startswith("device error")
    drv.poll(7.0)                              # the reconnect: still latched
    assert drv.connected and drv.diagnostics()["state"] == "latched"
    # a device that refuses every write cannot be vented: the link is dropped and retried
    drv.rearm(7.01)
    drv.command(7.01, COMMAND_PA)
    assert _setpoints(emu.model) == COMMAND_MBAR
    emu.model.fail_next("write", 1000)
    drv.command(7.02, COMMAND_PA)
    assert _setpoints(emu.model) == COMMAND_MBAR and not drv.connected
    assert "device error: write_registers" in drv.diagnostics()["latched_reason"]
    emu.model.fail_next("write", 0)
    drv.poll(14.0)
    assert drv.connected and _setpoints(emu.model) == [0] * 4


def test_reconnect_backoff_counts_from_the_end_of_a_timed_out_request():
    clock = [0.0]

    class TimingOut:
        """Stand-in for VtemClient on a half-open link: every request takes the 0.5 s timeout."""
        host, port, connected = LOOPBACK, 1, True

        def __init__(self):
            self.up, self.connects = True, []

        def connect(self):
            self.connects.append(clock[0])

        def _request(self, *args, **kwargs):
            if not self.up:
                clock[0] += 0.5
                raise VtemError("no response")

        write_setpoints_mbar = acknowledge_errors = enable_regulation = _request

        def close(self):
            pass

    client = TimingOut()
    drv = VtemDriver(client, ChannelMap((0,)), CommandGuard(1, 1000.0, watchdog_timeout_s=100.0),
                     clock=lambda: clock[0], backoff_initial_s=0.1, backoff_max_s=0.2)
    drv.start()
    client.up, client.connects = False, []
    drv.command(None, [10.0])                     # times out: lost at t = 0.5
    while clock[0] < 10.0:                        # a 100 Hz poll on the injected clock
        clock[0] += 0.01
        drv.command(None, [10.0])
    gaps = np.diff(client.connects)
    # each attempt: 0.5 s timeout, then the backoff (0.2, 0.2, ...) from its end
    assert len(gaps) >= 5 and np.all(gaps >= 0.5 + 0.2 - 1e-9), gaps
    assert np.all(gaps <= 0.5 + 0.2 + 0.0101), gaps
