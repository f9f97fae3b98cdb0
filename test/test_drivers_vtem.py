"""Festo VTEM protocol layer, command guard, driver and emulator.

Real Modbus TCP on 127.0.0.1 only. Waits are on conditions with timeouts, never fixed sleeps
(the only sleeps are inside the code under test: the exhaust wait of the switch-off).
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("pymodbus")

from soft_dosmc_ros.core.errors import ConfigError  # noqa: E402
from soft_dosmc_ros.drivers.vtem import registers as R  # noqa: E402
from soft_dosmc_ros.drivers.vtem.client import VtemClient  # noqa: E402
from soft_dosmc_ros.drivers.vtem.driver import ChannelMap, VtemDriver, mbar_to_pa, pa_to_mbar  # noqa: E402
from soft_dosmc_ros.drivers.vtem.emulator import EmulatorServer  # noqa: E402
from soft_dosmc_ros.drivers.vtem.errors import VtemError  # noqa: E402
from soft_dosmc_ros.drivers.vtem.safety import CommandGuard  # noqa: E402

LOOPBACK = "127.0.0.1"
WAIT_S = 5.0


def wait_until(cond, timeout_s=WAIT_S, what="condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.002)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


# --- register map ------------------------------------------------------------------------

def test_reference_numbers_match_the_register_facts():
    # Hand-computed from "40001 + 2 + 3*slot", "40001 + 2 + 3*(v//2) + 1 + v%2", and the 45392 block.
    assert [R.control_word_ref(s) for s in (0, 1, 7)] == [40003, 40006, 40024]
    assert [R.setpoint_ref(v) for v in (0, 1, 2, 5, 14, 15)] == [40004, 40005, 40007, 40011, 40025, 40026]
    assert [R.status_word_ref(s) for s in (0, 1, 7)] == [45395, 45398, 45416]
    assert [R.actual_pressure_ref(v) for v in (0, 1, 2, 5, 15)] == [45396, 45397, 45399, 45403, 45418]


def test_pdu_addresses_in_both_conventions():
    off, lit = R.OFFSET_CONVENTION, R.LITERAL_CONVENTION
    assert R.DEFAULT_CONVENTION is off
    assert (off.output_base, off.input_base, off.input_function) == (0, 5391, "input")
    assert (lit.output_base, lit.input_base, lit.input_function) == (40001, 45392, "holding")
    # 40001 -> 0, so reference 40011 (valve 5) -> 10; 45392 -> 5391, so 45396 -> 5395.
    assert R.setpoint_address(5, off) == 10
    assert R.control_word_address(0, off) == 2
    assert R.status_word_address(0, off) == 5394
    assert R.actual_pressure_address(0, off) == 5395
    assert R.setpoint_address(5, lit) == 40011
    assert R.actual_pressure_address(15, lit) == 45418
    for v in range(R.N_VALVES):
        assert R.setpoint_address(v, off) == R.setpoint_ref(v) - 40001
        assert R.actual_pressure_address(v, off) == R.actual_pressure_ref(v) - 40001
        assert R.setpoint_address(v, lit) == R.setpoint_ref(v)
    # The blocks hold exactly the slot words, none overlapping.
    outs = [R.control_word_offset(s) for s in range(8)] + [R.setpoint_offset(v) for v in range(16)]
    assert sorted(outs) == list(range(2, R.OUTPUT_BLOCK_SIZE))
    ins = [R.status_word_offset(s) for s in range(8)] + [R.actual_pressure_offset(v) for v in range(16)]
    assert sorted(ins) == list(range(3, R.INPUT_BLOCK_SIZE))


def test_control_and_status_words():
    assert R.pack_control_word(3, 3) == (3 << 6) | 3 == 195
    assert R.pack_control_word(62, 1) == 64 + 62
    assert R.pack_control_word(61, 0) == 61
    assert R.unpack_control_word(195) == (3, 3)
    st_ = R.unpack_status_word((2 << 6) | 3)
    assert (st_.motion_app_id, st_.valve_state, st_.running) == (3, 2, True)
    assert R.unpack_status_word(0xFF00 | (1 << 6) | 61)[:2] == (61, 1)  # high bits ignored
    for bad in (-1, 64):
        with pytest.raises(ValueError, match="motion_app_id"):
            R.pack_control_word(bad, 0)
    with pytest.raises(ValueError, match="slot"):
        R.control_word_offset(8)
    with pytest.raises(ValueError, match="valve"):
        R.setpoint_offset(16)


@given(app=st.integers(0, 63), state=st.integers(0, 3))
def test_status_word_round_trip(app, state):
    s = R.unpack_status_word(R.pack_status_word(app, state))
    assert (s.motion_app_id, s.valve_state) == (app, state)


def test_contiguous_runs():
    assert R.contiguous_runs([(4, 1), (3, 0), (6, 2), (7, 3), (10, 4)]) == [(3, [0, 1]), (6, [2, 3]), (10, [4])]
    with pytest.raises(ValueError, match="address 3"):
        R.contiguous_runs([(3, 0), (3, 1)])


# --- guard -------------------------------------------------------------------------------

def make_guard(**kw):
    kw.setdefault("watchdog_timeout_s", 0.1)
    kw.setdefault("max_rate_pa_per_s", 1e6)
    return CommandGuard(4, 30000.0, **kw)


def test_guard_passes_valid_commands_and_clamps():
    g = make_guard(max_rate_pa_per_s=math.inf)
    d = g.accept(0.0, [1000.0, 2000.0, 3000.0, 4000.0])
    assert d.accepted and not d.latched and not d.clamped
    np.testing.assert_array_equal(d.output_pa, [1000, 2000, 3000, 4000])
    d = g.accept(0.01, [1e9, -5.0, 29999.0, 30001.0])
    assert d.accepted and d.clamped and not d.latched
    np.testing.assert_array_equal(d.output_pa, [30000, 0, 29999, 30000])


def test_guard_per_channel_limits():
    g = CommandGuard(2, [10000.0, 20000.0])
    np.testing.assert_array_equal(g.accept(0.0, [5e4, 5e4]).output_pa, [10000, 20000])
    with pytest.raises(ConfigError, match="max_pressure_pa"):
        CommandGuard(3, [1.0, 2.0])
    with pytest.raises(ConfigError, match="watchdog_timeout_s"):
        CommandGuard(3, 1.0, watchdog_timeout_s=0.0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=6),
                min_size=1, max_size=20))
def test_guard_output_always_inside_limits(commands):
    g = CommandGuard(4, [1000.0, 2000.0, 3000.0, 4000.0], max_rate_pa_per_s=1e5)
    t = 0.0
    for cmd in commands:
        t += 0.01
        for d in (g.accept(t, cmd), g.tick(t)):
            assert d.output_pa.shape == (4,)
            assert np.all(np.isfinite(d.output_pa))
            assert np.all(d.output_pa >= 0) and np.all(d.output_pa <= g.max_pressure_pa)
            if d.latched:
                assert np.all(d.output_pa == 0)


def test_guard_watchdog_latches_and_vents():
    g = make_guard()
    g.accept(0.0, [1000.0] * 4)
    assert not g.tick(0.1).latched                 # exactly the timeout is still fine
    d = g.tick(0.1001)
    assert d.latched and "watchdog" in d.reason
    np.testing.assert_array_equal(d.output_pa, 0)
    # Commands while latched are validated but not output.
    d = g.accept(0.2, [1000.0] * 4)
    assert d.accepted and d.latched and np.all(d.output_pa == 0)


def test_guard_command_after_an_unticked_silence_latches_and_is_not_output():
    """A command that comes after a silence longer than the timeout, with no tick in between
    (the driver was stopped or starved: its poll timer never ran), is a backlog: the guard
    latches at that command and outputs zeros, never the command. Before, it was output as
    fresh and the late tick found the watchdog satisfied."""
    g = make_guard(max_rate_pa_per_s=math.inf)
    assert not g.accept(0.0, [1000.0] * 4).latched
    d = g.accept(0.1, [1500.0] * 4)                # exactly the timeout: still fresh
    np.testing.assert_array_equal(d.output_pa, 1500.0)
    assert not d.latched
    d = g.accept(0.4, [2000.0] * 4)                # 0.3 s of silence, never ticked
    np.testing.assert_array_equal(d.output_pa, 0)
    np.testing.assert_array_equal(g.output_pa, 0)
    assert d.latched and "watchdog" in d.reason and "0.300 s" in d.reason and d.stale
    # the rest of the queue: latched, not counted again, never output
    d = g.accept(0.41, [2000.0] * 4)
    assert d.latched and not d.stale
    np.testing.assert_array_equal(d.output_pa, 0)
    np.testing.assert_array_equal(g.tick(0.42).output_pa, 0)
    # a latch like any other: pressure only after a rearm and the next command
    assert g.rearm(0.43).ok
    np.testing.assert_array_equal(g.accept(0.44, [2000.0] * 4).output_pa, 2000.0)
    # a silence the tick already acted on is not counted as stale at the next command
    g.tick(0.7)
    d = g.accept(0.71, [2000.0] * 4)
    assert d.latched and not d.stale and np.all(d.output_pa == 0)


def test_guard_silence_stage_vents_without_latching_and_resumes_with_the_next_command():
    """Two stages: a silence past ``silence_vent_s`` outputs zeros but does not latch, so the
    next command (still within the watchdog of the last one) is output again without a rearm;
    a silence past ``watchdog_timeout_s`` latches as before."""
    g = make_guard(silence_vent_s=0.05, max_rate_pa_per_s=math.inf)
    g.accept(0.0, [1000.0] * 4)
    d = g.tick(0.05)                               # exactly the silence stage: still output
    assert not d.latched and not g.silenced
    np.testing.assert_array_equal(d.output_pa, 1000.0)
    d = g.tick(0.0501)
    assert not d.latched and d.reason is None and g.silenced
    np.testing.assert_array_equal(d.output_pa, 0)
    assert g.tick(0.06).output_pa.sum() == 0 and g.status()["silence_vents"] == 1
    d = g.accept(0.08, [1200.0] * 4)               # the source is back within the watchdog
    assert d.accepted and not d.latched and not d.stale and not g.silenced
    np.testing.assert_array_equal(d.output_pa, 1200.0)
    # a second silence is counted again; past the watchdog it latches
    g.tick(0.14)
    assert g.silenced and not g.latched and g.status()["silence_vents"] == 2
    d = g.tick(0.1801)
    assert d.latched and "watchdog" in d.reason and not g.silenced
    np.testing.assert_array_equal(d.output_pa, 0)
    assert g.accept(0.19, [1200.0] * 4).output_pa.sum() == 0    # latched: needs a rearm


def test_guard_silence_stage_defaults_to_the_watchdog_and_is_checked():
    g = make_guard()
    assert g.silence_vent_s == g.watchdog_timeout_s
    g.accept(0.0, [1000.0] * 4)
    assert not g.tick(0.1).latched and not g.silenced
    np.testing.assert_array_equal(g.tick(0.1).output_pa, 1000.0)
    for bad in (0.0, -0.01, 0.1001, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match=r"silence_vent_s: .*<= watchdog_timeout_s \(0.1\)"):
            make_guard(silence_vent_s=bad)


def test_guard_no_watchdog_before_first_command():
    g = make_guard()
    assert not g.tick(100.0).latched
    assert np.all(g.tick(100.0).output_pa == 0)


@pytest.mark.parametrize("cmd, word", [
    ([1.0, float("nan"), 1.0, 1.0], "non-finite"),
    ([1.0, float("inf"), 1.0, 1.0], "non-finite"),
    ([1.0, 1.0, 1.0], "expected 4 values"),
    ([[1.0] * 4], "expected 4 values"),
    ("abcd", "expected 4"),
])
def test_guard_invalid_commands_latch(cmd, word):
    g = make_guard()
    g.accept(0.0, [100.0] * 4)
    d = g.accept(0.01, cmd)
    assert d.latched and not d.accepted and word in d.reason
    np.testing.assert_array_equal(d.output_pa, 0)


def test_guard_rate_limit():
    g = make_guard(max_rate_pa_per_s=1e5)          # 1000 Pa allowed per 10 ms
    g.accept(0.00, [0.0] * 4)
    assert not g.accept(0.01, [1000.0, 0, 0, 0]).latched
    d = g.accept(0.02, [2000.0, 0, 0, 1100.0 + 1000.0])
    assert d.latched and "channel 3" in d.reason and "Pa/s" in d.reason
    g2 = make_guard(max_rate_pa_per_s=1e5)
    g2.accept(0.0, [0.0] * 4)
    assert g2.accept(0.0, [1.0, 0, 0, 0]).latched  # any change in zero time
    g3 = make_guard()
    g3.accept(1.0, [0.0] * 4)
    assert "backwards" in g3.accept(0.5, [0.0] * 4).reason


def test_guard_rearm_only_when_fresh():
    g = make_guard()
    assert g.rearm(0.0).ok                         # no command at all: fine
    g.accept(0.0, [1000.0] * 4)
    g.tick(0.5)
    assert g.latched
    r = g.rearm(0.5)
    assert not r.ok and "stale" in r.reason and g.latched
    g.accept(0.55, [1000.0] * 4)                   # the stream is back
    r = g.rearm(0.6)
    assert r.ok and "watchdog" in r.reason and not g.latched
    # No pressure until the next command arrives.
    np.testing.assert_array_equal(g.tick(0.6).output_pa, 0)
    np.testing.assert_array_equal(g.accept(0.61, [1000.0] * 4).output_pa, 1000.0)


def test_guard_connection_loss_needs_rearm():
    g = make_guard()
    g.accept(0.0, [1000.0] * 4)
    d = g.connection_lost(0.01, "socket closed")
    assert d.latched and "connection lost" in d.reason
    g.accept(0.02, [1000.0] * 4)
    assert not g.rearm(0.02).ok and "connection is down" in g.rearm(0.02).reason
    g.connection_restored(0.03)
    assert g.latched                               # never resumes by itself
    assert np.all(g.accept(0.04, [1000.0] * 4).output_pa == 0)
    assert g.rearm(0.05).ok


def test_pa_mbar_conversion():
    np.testing.assert_array_equal(pa_to_mbar([0.0, 149.0, 151.0, 30000.0, -10.0]), [0, 1, 2, 300, 0])
    np.testing.assert_array_equal(mbar_to_pa([3, 300]), [300.0, 30000.0])


# --- emulator + client + driver over real TCP on 127.0.0.1 ---------------------------------

@pytest.fixture
def emu():
    with EmulatorServer(LOOPBACK, 0, time_constant_s=0.01, enable_delay_s=0.03, max_mbar=2000) as server:
        yield server


VALVES = (0, 1, 4, 5)          # chambers 0..3 -> slots 0 and 2


def make_driver(emu, **kw):
    client = VtemClient(LOOPBACK, emu.port, timeout=0.5)
    guard = CommandGuard(len(VALVES), 30000.0, watchdog_timeout_s=kw.pop("watchdog_timeout_s", 0.5))
    kw.setdefault("exhaust_s", 0.2)
    kw.setdefault("backoff_initial_s", 0.01)
    kw.setdefault("backoff_max_s", 0.05)
    return VtemDriver(client, ChannelMap(VALVES), guard, **kw)


def test_startup_enables_used_slots_and_waits_for_running(emu):
    drv = make_driver(emu)
    drv.start()
    conv = emu.convention
    ctl_writes = {w.address: w.values for w in emu.model.writes() if len(w.values) == 1
                  and w.address in [R.control_word_address(s, conv) for s in range(8)]}
    assert ctl_writes[R.control_word_address(0, conv)] == (R.pack_control_word(3, 3),)
    assert ctl_writes[R.control_word_address(2, conv)] == (R.pack_control_word(3, 3),)
    for s in (1, 3, 4, 5, 6, 7):
        assert R.control_word_address(s, conv) not in ctl_writes
    # start() returned only once the slots were running.
    assert emu.model.status(0).running and emu.model.status(2).running
    assert not emu.model.status(1).running
    assert drv.diagnostics()["state"] == "armed"
    drv.shutdown()


def test_setpoints_land_in_mbar_and_actuals_read_back(emu):
    drv = make_driver(emu)
    drv.start()
    emu.model.clear_log()
    cmd = [10000.0, 20000.0, 5000.0, 25000.0]      # Pa -> 100, 200, 50, 250 mbar
    d = drv.command(None, cmd)
    assert d.accepted and not d.latched
    expect = dict(zip(VALVES, (100, 200, 50, 250)))
    for v, mbar in expect.items():
        assert emu.model.setpoint_raw(v) == mbar
    # Both valves of a slot are adjacent registers: one write per slot.
    writes = emu.model.writes()
    assert [(w.address, w.values) for w in writes] == [
        (R.setpoint_address(0, emu.convention), (100, 200)),
        (R.setpoint_address(4, emu.convention), (50, 250))]
    # Actual pressures come back from the actual-pressure registers of the mapped valves.
    res = wait_until(lambda: (lambda r: r if r.actual_pa is not None and
                              np.allclose(r.actual_pa, cmd, atol=100.0) else None)(drv.command(None, cmd) and drv.poll()),
                     what="actual pressures to follow the setpoints")
    assert res.status[0].running and res.status[2].running
    for v in (2, 3, 6, 7):                         # unmapped valves stay at 0
        assert emu.model.actual_mbar(v) == 0
    drv.shutdown()


def test_driver_clamps_to_max_whatever_arrives(emu):
    drv = make_driver(emu)
    drv.start()
    d = drv.command(None, [1e7, -3e4, 29999.0, 30050.0])
    assert d.clamped and not d.latched
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [300, 0, 300, 300]
    drv.shutdown()


def test_emulator_clamps_to_device_max(emu):
    with VtemClient(LOOPBACK, emu.port) as c:
        c.enable_regulation([0], timeout_s=2.0)
        c.write_setpoints_mbar({0: 5000})
        assert emu.model.setpoint_raw(0) == 5000
        assert emu.model.target_mbar(0) == emu.model.max_mbar == 2000
        wait_until(lambda: abs(c.read_actual_mbar([0])[0] - 2000) <= 2, what="actual at device max")


def test_watchdog_silence_vents_over_the_wire(emu):
    drv = make_driver(emu, watchdog_timeout_s=0.1)
    drv.start()
    t0 = time.monotonic()
    drv.command(t0, [10000.0] * 4)
    assert emu.model.setpoint_raw(0) == 100
    res = drv.poll(t0 + 0.2)                       # injected time: silence > timeout
    assert res.decision.latched and "watchdog" in res.decision.reason
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [0, 0, 0, 0]
    assert drv.diagnostics()["latched_reason"].startswith("watchdog")
    # NaN latches and vents too, after a rearm.
    drv.command(t0 + 0.21, [10000.0] * 4)
    assert drv.rearm(t0 + 0.22).ok
    drv.command(t0 + 0.23, [10000.0] * 4)
    assert emu.model.setpoint_raw(5) == 100
    d = drv.command(t0 + 0.24, [10000.0, float("nan"), 0.0, 0.0])
    assert d.latched and [emu.model.setpoint_raw(v) for v in VALVES] == [0, 0, 0, 0]
    drv.shutdown()


def test_silence_stage_vents_over_the_wire_and_the_next_command_is_written(emu):
    client = VtemClient(LOOPBACK, emu.port, timeout=0.5)
    guard = CommandGuard(len(VALVES), 30000.0, watchdog_timeout_s=0.5, silence_vent_s=0.08)
    drv = VtemDriver(client, ChannelMap(VALVES), guard, exhaust_s=0.2)
    drv.start()
    t0 = time.monotonic()
    drv.command(t0, [10000.0] * 4)
    assert setpoints_of(emu) == [100] * 4
    res = drv.poll(t0 + 0.05)
    assert not res.decision.latched and setpoints_of(emu) == [100] * 4
    res = drv.poll(t0 + 0.1)                       # silence 0.1 s > 0.08 s: vented
    assert not res.decision.latched and setpoints_of(emu) == [0] * 4
    assert drv.diagnostics()["guard"]["silenced"]
    d = drv.command(t0 + 0.2, [15000.0] * 4)       # within the 0.5 s watchdog: written again
    assert d.accepted and not d.latched and setpoints_of(emu) == [150] * 4
    assert drv.diagnostics()["state"] == "armed" and not drv.diagnostics()["guard"]["silenced"]
    drv.shutdown()


def setpoints_of(emu):
    return [emu.model.setpoint_raw(v) for v in VALVES]


def test_backlog_after_a_silence_without_poll_is_never_written(emu):
    """The driver stopped between two commands (no poll ran): the first command after the
    silence vents and latches over the wire instead of being written."""
    drv = make_driver(emu, watchdog_timeout_s=0.1)
    drv.start()
    t0 = time.monotonic()
    drv.command(t0, [10000.0] * 4)
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [100] * 4
    emu.model.clear_log()
    d = drv.command(t0 + 0.3, [20000.0] * 4)       # injected time: 0.3 s later, no poll
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [0] * 4
    assert d.latched and "watchdog" in d.reason and d.stale
    drv.command(t0 + 0.31, [20000.0] * 4)
    drv.poll(t0 + 0.32)
    written = [value for w in emu.model.writes() for value in w.values
               if w.address in {R.setpoint_address(v, emu.convention) for v in VALVES}]
    assert written and 200 not in written and set(written) == {0}, written
    assert drv.diagnostics()["latched_reason"].startswith("watchdog")
    drv.shutdown()


def test_a_command_stalled_between_its_slot_writes_is_vented_not_finished(emu):
    """A command takes one Modbus request per slot. A driver stopped between two of them for
    longer than the watchdog (a SIGSTOP landing mid-write) must not finish the command after
    the resume: the rest is not written, all setpoints go to 0 and the guard latches. Before,
    the second slot got the old command on SIGCONT (seen in the fault matrix)."""
    now = [100.0]
    drv = make_driver(emu, watchdog_timeout_s=0.1, clock=lambda: now[0])
    drv.start()
    drv.command(None, [10000.0] * 4)
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [100] * 4
    real = drv.client.write_registers

    def stalled_after_each_request(address, values):
        real(address, values)
        now[0] += 0.3                              # the process stopped after this request

    drv.client.write_registers = stalled_after_each_request
    try:
        emu.model.clear_log()
        drv.command(None, [20000.0] * 4)
    finally:
        drv.client.write_registers = real
    second_slot = R.setpoint_address(VALVES[2], emu.convention)
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [0] * 4
    assert not [w for w in emu.model.writes() if w.address == second_slot and any(w.values)]
    assert drv.guard.latched and "inside a setpoint write" in drv.guard.reason
    drv.shutdown()


def test_enable_regulation_timeout_names_slot_and_status(emu):
    emu.model.inject_error(2)
    with VtemClient(LOOPBACK, emu.port) as c:
        with pytest.raises(VtemError, match=r"slot 2 not running.*app 3 state 3"):
            c.enable_regulation([0, 2], timeout_s=0.2)
        c.acknowledge_errors([2])
        status = c.enable_regulation([0, 2], timeout_s=2.0)
        assert status[2].running


def test_slot_error_while_running_latches(emu):
    drv = make_driver(emu)
    drv.start()
    drv.command(None, [10000.0] * 4)
    emu.model.inject_error(2)
    res = drv.poll()
    assert res.decision.latched and "slot 2" in res.decision.reason
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [0, 0, 0, 0]
    drv.shutdown()


def test_modbus_errors_become_vtem_errors(emu):
    wrong = VtemClient(LOOPBACK, emu.port, convention=R.LITERAL_CONVENTION)
    with pytest.raises(VtemError, match=r"read_holding_registers at address 45395"):
        wrong.read_status([0])
    wrong.close()
    # Nothing listens on a port we just freed.
    emu.stop()
    dead = VtemClient(LOOPBACK, emu.port, timeout=0.2)
    with pytest.raises(VtemError, match="connect"):
        dead.connect()
    with pytest.raises(VtemError, match=r"write_registers at address \d+") as info:
        dead.write_setpoints_mbar({0: 1})
    assert info.value.__cause__ is not None


def test_connection_loss_reconnect_does_not_resume_pressure(emu):
    drv = make_driver(emu, watchdog_timeout_s=0.5)
    drv.start()
    drv.command(None, [10000.0] * 4)
    assert emu.model.setpoint_raw(0) == 100
    emu.stop()
    d = drv.command(None, [10000.0] * 4)
    wait_until(lambda: (drv.command(None, [10000.0] * 4), not drv.connected)[1], what="loss detected")
    diag = drv.diagnostics()
    assert diag["state"] == "disconnected"
    assert diag["latched_reason"].startswith("connection lost")
    assert diag["connection"]["failures"] >= 1
    emu.start()                                    # same port, same model
    wait_until(lambda: (drv.command(None, [10000.0] * 4), drv.poll(), drv.connected)[2],
               what="reconnect")
    # Reconnected, the commands keep coming, but the guard is still latched: zero setpoints.
    for _ in range(5):
        d = drv.command(None, [10000.0] * 4)
        drv.poll()
        assert d.latched
        assert [emu.model.setpoint_raw(v) for v in VALVES] == [0, 0, 0, 0]
    diag = drv.diagnostics()
    assert diag["state"] == "latched" and diag["connection"]["reconnects"] == 1
    assert emu.model.status(0).running and emu.model.status(2).running
    assert drv.rearm().ok
    drv.command(None, [10000.0] * 4)
    assert [emu.model.setpoint_raw(v) for v in VALVES] == [100, 100, 100, 100]
    drv.shutdown()


def test_reconnect_backoff_is_exponential_and_bounded():
    class LinkClient:
        """Stand-in for VtemClient whose link is up or down; counts connect attempts."""
        host, port = LOOPBACK, 1

        def __init__(self):
            self.up, self.connects = True, []

        def _io(self, *args, **kwargs):
            if not self.up:
                raise VtemError("link down")

        def connect(self):
            self.connects.append(clock[0])
            self._io()

        write_setpoints_mbar = acknowledge_errors = enable_regulation = _io

        def read_image(self, slots):
            self._io()
            return {s: R.unpack_status_word(R.pack_status_word(3, 2)) for s in slots}, {0: 0, 1: 0}

        def close(self):
            pass

    clock = [0.0]
    client = LinkClient()
    drv = VtemDriver(client, ChannelMap((0,)), CommandGuard(1, 1000.0), clock=lambda: clock[0],
                     backoff_initial_s=0.1, backoff_max_s=0.4)
    drv.start()
    client.up, client.connects = False, []
    drv.command(None, [0.0])                       # loss detected at t = 0
    assert not drv.connected
    for k in range(1, 200):                        # poll at 100 Hz on the injected clock
        clock[0] = k / 100.0
        drv.poll()
    gaps = np.diff([0.0] + client.connects)
    # 0.1, 0.2, 0.4, 0.4, ... each rounded up to the next 10 ms poll.
    expected = [0.1, 0.2, 0.4, 0.4, 0.4]
    assert np.all(np.abs(gaps[:5] - expected) <= 0.0101), gaps
    assert gaps.max() <= 0.4 + 0.0101
    client.up = True
    clock[0] += 0.5
    drv.poll()
    assert drv.connected and drv.diagnostics()["state"] == "latched"


def test_shutdown_zeros_waits_then_switches_off(emu):
    drv = make_driver(emu, exhaust_s=0.3)
    drv.start()
    drv.command(None, [10000.0] * 4)
    emu.model.clear_log()
    drv.shutdown()
    conv = emu.convention
    log = emu.model.writes()
    zero_writes = [w for w in log if w.address in {R.setpoint_address(v, conv) for v in VALVES}]
    off_writes = [w for w in log if w.address in {R.control_word_address(s, conv) for s in (0, 2)}]
    assert zero_writes and all(all(v == 0 for v in w.values) for w in zero_writes)
    assert {w.values for w in off_writes} == {(R.pack_control_word(61, 0),)}
    assert len(off_writes) == 2
    assert max(w.t for w in zero_writes) < min(w.t for w in off_writes)
    assert min(w.t for w in off_writes) - max(w.t for w in zero_writes) >= 0.3 - 0.01
    assert emu.model.status(0).valve_state == R.STATE_OFF
    wait_until(lambda: emu.model.actual_mbar(0) < 1.0, what="chambers exhausted")
    assert drv.diagnostics()["state"] == "stopped"


def test_emulator_literal_convention_round_trip():
    with EmulatorServer(LOOPBACK, 0, convention=R.LITERAL_CONVENTION, enable_delay_s=0.0) as emu:
        with VtemClient(LOOPBACK, emu.port, convention=R.LITERAL_CONVENTION) as c:
            c.enable_regulation([7], timeout_s=2.0)
            c.write_setpoints_mbar({15: 123})
            assert emu.model.writes()[-1].address == 40026
            wait_until(lambda: abs(c.read_actual_mbar([15])[15] - 123) <= 1, what="valve 15 follows")


def test_emulator_executable_runs_and_exits_on_sigterm():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "soft_dosmc_ros.drivers.vtem.emulator", "--port", "0",
                             "--inject-error", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = []
        reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(20.0)
        assert line and line[0].startswith("vtem_emulator listening on 127.0.0.1:"), line
        port = int(line[0].strip().rsplit(":", 1)[1])
        assert port > 0
        with VtemClient(LOOPBACK, port) as c:
            assert c.read_status([1])[1].valve_state == R.STATE_ERROR
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_one_shot_vent_zeros_every_valve_and_switches_off(emu, tmp_path):
    """drivers/vtem/vent.py, what run_hardware.sh runs when the driver died without its own
    switch-off: every setpoint 0, all slots off, settings read from the scenario file."""
    from soft_dosmc_ros.drivers.vtem import vent

    drv = make_driver(emu, exhaust_s=0.0)
    drv.start()
    drv.command(None, [10000.0] * 4)
    wait_until(lambda: emu.model.actual_mbar(0) > 50.0, what="pressure in chamber 0")
    params = tmp_path / "scenario.yaml"
    params.write_text("vtem_driver_node:\n  ros__parameters:\n    vtem:\n"
                      "      exhaust_s: 0.05\n      address_convention: offset\n")
    assert vent.driver_settings(str(params)) == {"exhaust_s": 0.05,
                                                 "address_convention": "offset"}
    emu.model.clear_log()
    assert vent.main(["--host", LOOPBACK, "--port", str(emu.port),
                      "--params-file", str(params)]) == 0
    conv = emu.convention
    log = emu.model.writes()
    zeroed = {a for w in log for a in range(w.address, w.address + len(w.values))
              if all(v == 0 for v in w.values)}
    assert {R.setpoint_address(v, conv) for v in range(16)} <= zeroed
    assert all(emu.model.status(s).valve_state == R.STATE_OFF for s in range(8))
    wait_until(lambda: emu.model.actual_mbar(0) < 1.0, what="chambers exhausted")


def test_one_shot_vent_that_cannot_connect_says_so_and_exits_1(capsys):
    from soft_dosmc_ros.drivers.vtem import vent

    with socket_on_loopback() as port:      # a port nobody listens on
        pass
    assert vent.main(["--host", LOOPBACK, "--port", str(port), "--attempts", "2",
                      "--timeout", "0.2"]) == 1
    assert "vent FAILED" in capsys.readouterr().err


def socket_on_loopback():
    import socket

    class _Free:
        def __enter__(self):
            self.sock = socket.socket()
            self.sock.bind((LOOPBACK, 0))
            return self.sock.getsockname()[1]

        def __exit__(self, *exc):
            self.sock.close()

    return _Free()
