"""Fault matrix rows of the emulated hardware graph (issue 13, section 1), checked as pass
conditions with wide margins: the figures are printed by ``benchmarks/fault_matrix.py``.

Each case is ``scripts/run_hardware.sh config/paper_experiment.yaml --emulate`` on this
test's ROS_DOMAIN_ID: the driver talks Modbus/TCP to the VTEM emulator on loopback, and
``benchmarks/fault_matrix.py::run_case`` reads the emulator's setpoints over Modbus every 5 ms
while it injects one fault. Rows tested here:

* SIGKILL of controller_node: every used setpoint at 0 within 1 s (the driver's watchdog or
  the script's stop, whichever comes first), none ever above ``vtem.max_pressure_mbar``, the
  script exits non-zero naming the node;
* SIGTERM of vtem_driver_node: its own shutdown writes the setpoints 0 at once; the script
  exits non-zero naming it;
* SIGKILL of vtem_driver_node: the vent sentinel the script started beside the driver
  (``python -m soft_dosmc_ros.drivers.vtem.vent --watch-pid``, waiting on the driver's pidfd)
  writes the vent at the death (every setpoint 0 within 5 s here; the benchmark measures it);
  the script reads its verdict and vents no second time;
* SIGKILL of the vent sentinel: the script stops the graph naming it, the driver switches
  off itself, and the script's fallback (a fresh ``vent`` process) writes nothing;
* the test-only fault hook raising in ik_node's callback: the command stream stops and the
  setpoints reach 0 within 1.5 s (``--emulate`` gives pressure_node's stale vent 0.5 s);
* SIGSTOP of controller_node, 1.5 s (three times ``--emulate``'s 0.5 s timeouts, so a loaded
  host cannot blur the row; the benchmark measures the 300 ms stop with the arm's timeouts):
  the setpoints reach 0 during the stop, and after the SIGCONT no generalized force older
  than pressure_node's stale timeout is applied (it drops them, ``stale_tau``; under
  ``--emulate`` that timeout is 0.5 s, so the resumed controller's first answers, to states
  up to ~100 ms old from its KEEP_LAST 10 queue, are applied by design); pressure resumes;
* SIGSTOP of vtem_driver_node, 1.5 s: nothing can write to the terminal while its only client
  is stopped; at the SIGCONT the driver latches its watchdog and writes zeros (within 1 s),
  writes no other setpoint than the one it held and 0 (not its queue of commands), and
  nothing above 0 after the latch (nobody calls ``~/rearm`` here).
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

import ros_harness

REPO = ros_harness.REPO_ROOT
SCENARIO = REPO / "config" / "paper_experiment.yaml"
sys.path.insert(0, str(REPO / "benchmarks"))

import fault_matrix  # noqa: E402


#: the tests' SIGSTOP: 3x the --emulate timeouts (0.5 s)
STOP_S = 1.5


def _case(node, fault, ros_domain, ros_env, tmp_path, **kwargs):
    case = fault_matrix.run_case("hardware", node, fault, SCENARIO, tmp_path, base_env=ros_env,
                                 domain_id=ros_domain, **kwargs)
    print(case)
    return case


@pytest.mark.parametrize("node,fault", [("controller_node", "kill"),
                                        ("vtem_driver_node", "term")])
def test_dead_node_zeroes_the_setpoints_and_the_script_names_it(node, fault, ros_domain,
                                                                ros_env, tmp_path):
    case = _case(node, fault, ros_domain, ros_env, tmp_path)
    assert case.t_safe_s is not None and case.t_safe_s < 1.0, case
    assert case.commands > 50 and case.bad_values == 0, case
    assert not case.resumed_after_latch, case
    assert case.script_rc not in (None, 0) and case.script_named, case


def test_sigkilled_driver_is_vented_by_the_sentinel(ros_domain, ros_env, tmp_path):
    """A SIGKILLed vtem_driver_node cannot switch the terminal off, and a VTEM keeps its last
    setpoints: the sentinel, waiting on the driver's pidfd, writes the vent at the death
    (drivers/vtem/vent.py); the script takes its verdict and vents no second time. Before
    the script noticed the death in its 0.1 s loop and started a fresh Python process."""
    case = _case("vtem_driver_node", "kill", ros_domain, ros_env, tmp_path)
    assert case.t_safe_s is not None and case.t_safe_s < 5.0, case
    assert case.bad_values == 0 and not case.resumed_after_latch, case
    assert case.script_rc not in (None, 0) and case.script_named, case
    logs = Path(case.logs)
    sentinel = (logs / "vtem_sentinel.log").read_text()
    assert "vtem_driver_node (pid" in sentinel and ") exited" in sentinel, sentinel
    assert "vent written: VTEM at 127.0.0.1:" in sentinel and "all setpoints 0" in sentinel
    assert not (logs / "vtem_vent.log").exists(), "the script vented a second time"
    assert "did not switch the VTEM off; vent written: " in (logs / "script.stderr").read_text()


def test_sigkilled_sentinel_stops_the_graph_and_the_driver_switches_off(ros_domain, ros_env,
                                                                         tmp_path):
    """Without its sentinel the graph stops (the script names it, exits 1); the driver
    switches off itself, so the script's fallback vent, given the driver's log, writes
    nothing."""
    case = _case("vtem_sentinel", "kill", ros_domain, ros_env, tmp_path)
    assert case.t_safe_s is not None and case.t_safe_s < 5.0, case
    assert case.bad_values == 0 and not case.resumed_after_latch, case
    assert case.script_rc not in (None, 0) and case.script_named, case
    logs = Path(case.logs)
    assert "setpoints 0, exhausted" in (logs / "vtem_driver_node.log").read_text()
    fallback = (logs / "vtem_vent.log").read_text()
    assert fallback.startswith("vent not needed: vtem_driver_node switched the VTEM off"), fallback
    assert "the vent sentinel gave no verdict" in (logs / "script.stderr").read_text()


def test_exception_in_the_ik_callback_zeroes_the_setpoints(ros_domain, ros_env, tmp_path):
    case = _case("ik_node", "raise", ros_domain, ros_env, tmp_path)
    assert case.t_safe_s is not None and case.t_safe_s < 1.5, case
    assert case.bad_values == 0 and not case.resumed_after_latch, case


def test_stopped_controller_vents_and_resumes_without_stale_commands(ros_domain, ros_env,
                                                                     tmp_path):
    case = _case("controller_node", "stop", ros_domain, ros_env, tmp_path, stop_s=STOP_S)
    assert case.commands > 50 and case.bad_values == 0, case
    assert case.vented_during_stop, case
    assert case.t_safe_s is not None and case.t_safe_s < STOP_S, case
    assert case.stale_after_resume == 0, case
    assert case.resumed or case.latched_at_s is not None, case
    assert not case.resumed_after_latch, case


def test_stopped_driver_latches_at_the_resume_and_writes_no_queued_command(ros_domain, ros_env,
                                                                           tmp_path):
    case = _case("vtem_driver_node", "stop", ros_domain, ros_env, tmp_path, stop_s=STOP_S)
    assert case.commands > 50 and case.bad_values == 0, case
    assert case.latched_at_s is not None and case.latched_at_s >= STOP_S - 0.1, case
    assert case.t_safe_after_cont_s is not None and case.t_safe_after_cont_s < 1.0, case
    assert case.stale_after_resume == 0, case
    assert not case.resumed_after_latch, case
