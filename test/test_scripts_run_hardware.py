"""scripts/run_hardware.sh --emulate: the hardware path end to end on loopback.

vtem_driver_node talks Modbus TCP to vtem_emulator on 127.0.0.1; the mocap stand-in is the
simulated arm driven by the emulator's *actual* pressures. The closed loop must converge, and
on stop the driver must vent, wait for the exhaust and switch regulation off before exiting,
and every stop path (Ctrl-C, SIGTERM, the script SIGKILLed) leaves no process behind, the vent
sentinel included.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import ros_harness

REPO = ros_harness.REPO_ROOT
SCRIPT = REPO / "scripts" / "run_hardware.sh"
SCENARIO = REPO / "config" / "paper_experiment.yaml"


def _run(args, env, timeout):
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], env=env, cwd=str(REPO),
                          capture_output=True, text=True, timeout=timeout)


def test_emulated_hardware_loop_converges_and_vents_on_stop(ros_env, tmp_path):
    from soft_dosmc_ros.cli.bag_tools import load_run_from_bag

    env = dict(ros_env, SDR_PYTHON=sys.executable)
    bag = tmp_path / "bag"
    logs = tmp_path / "logs"
    result = _run([SCENARIO, "--emulate", "--duration", "22", "--record", bag,
                   "--log-dir", logs], env, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    # --emulate relaxes pressure_node's stale-input vent: a loaded CI machine once ran this
    # loop at 28 Hz with 80-170 ms stalls, and the 80 ms vent fired 50 times
    override = yaml.safe_load((logs / "pressure_node.params.yaml").read_text())
    assert override["pressure_node"]["ros__parameters"]["pressure"]["watchdog_timeout_s"] == 0.5
    driver = yaml.safe_load((logs / "vtem_override.yaml").read_text())
    vtem = driver["vtem_driver_node"]["ros__parameters"]["vtem"]
    assert vtem["watchdog_timeout_s"] == 0.5 and vtem["silence_vent_s"] == 0.5, vtem
    driver_log = (logs / "vtem_driver_node.log").read_text()
    assert "switch-off not written" not in driver_log
    # the driver switched off itself: its vent sentinel wrote nothing, nor did the script
    assert "vent not needed: " in (logs / "vtem_sentinel.log").read_text()
    assert not (logs / "vtem_vent.log").exists()
    run = load_run_from_bag(str(bag), str(SCENARIO))
    s = run["series"]
    # The estimate (no ground truth on hardware) follows the reference 6 to 9 s after the
    # step from -0.3 to 0.2 (well before the stop, which vents). This loop runs in real time
    # with nine processes on two cores, so its rate and stalls depend on the machine's load:
    # the bound is 40 % of the step (a sign or mapping error leaves the arm at -0.3, an
    # error of 0.5); a quiet machine ends within 0.05 (tracking precision is checked in
    # lockstep, test_scripts_run_sim.py).
    t = s["time"]
    assert run["steps"], "the reference step was not recorded"
    t_step = run["steps"][-1]
    window = (t > t_step + 6.0) & (t < t_step + 9.0)
    err = np.abs(s["q"][window] - s["q_d"][window])
    # 300 ticks at 100 Hz; a loaded 2-core machine running the 9 processes of this graph in
    # real time (emulator and simulated arm included) has been seen to drop to 18 Hz (the
    # simulated arm itself then publishes fewer frames); 20 samples still make a mean
    print(f"{window.sum()} control ticks in the 3 s window")
    assert window.sum() > 20
    print(f"mean |e| {err.mean():.3f} 6-9 s after the step")
    assert err.mean() < 0.2, (f"mean |e| {err.mean():.3f} 6-9 s after the step; driver log:\n"
                               + driver_log[-2000:])
    # Every command that went to the valves stayed within the scenario's pressure limits.
    p = s["pressure_cmd"]
    assert np.isfinite(p).all() and (p >= 0).all() and (p <= 0.55e5 + 1e-6).all()


def test_emulated_hardware_path_with_the_chain_in_one_process(ros_env, tmp_path):
    """--container: the four chain nodes in chain_container. Commands reach the valves
    through the driver and the emulator (measured pressures rise), stay within the limits,
    and the stop vents (convergence is judged above, with the same nodes as processes)."""
    from rosbags.highlevel import AnyReader

    env = dict(ros_env, SDR_PYTHON=sys.executable)
    bag = tmp_path / "bag"
    logs = tmp_path / "logs"
    result = _run([SCENARIO, "--emulate", "--container", "--duration", "8", "--record", bag,
                   "--log-dir", logs], env, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    container_log = (logs / "chain_container.log").read_text()
    for node in ("pressure_node", "observer_node", "ik_node", "controller_node"):
        assert f"READY {node}" in container_log
        assert not (logs / f"{node}.log").exists()
    measured, commanded = [], []
    with AnyReader([bag]) as reader:
        wanted = {"/soft_arm/pressure_measured": measured, "/soft_arm/pressure_command": commanded}
        connections = [c for c in reader.connections if c.topic in wanted]
        for connection, _t, raw in reader.messages(connections=connections):
            wanted[connection.topic].append(reader.deserialize(raw, connection.msgtype).data)
    commanded, measured = np.array(commanded), np.array(measured)
    assert len(commanded) > 50 and len(measured) > 50
    assert np.isfinite(commanded).all() and (commanded >= 0).all()
    assert (commanded <= 0.55e5 + 1e-6).all()
    assert measured.max() > 1e3, "no chamber pressure rose: commands did not reach the valves"
    assert "setpoints 0, exhausted" in (logs / "vtem_driver_node.log").read_text()


def test_refuses_to_start_without_mocap(ros_env, tmp_path):
    env = dict(ros_env, SDR_PYTHON=sys.executable)
    result = _run([SCENARIO, "--vtem", "127.0.0.1:1", "--mocap-timeout", "1",
                   "--log-dir", tmp_path / "logs"], env, timeout=60)
    assert result.returncode == 3, result.stderr[-2000:]
    assert "no mocap" in result.stderr


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL],
                         ids=["SIGINT", "SIGTERM", "SIGKILL"])
def test_every_stop_path_leaves_no_process_and_the_sentinel_writes_nothing(ros_env, tmp_path,
                                                                           signum):
    """Ctrl-C (the script in a session of its own, as at a terminal: SIGINT is not ignored),
    SIGTERM, and SIGKILL of the script (no trap: the kernel's SIGTERM to every process,
    SDR_PARENT_PID): the driver switches off itself, the vent sentinel waits for it and writes
    nothing, and no process is left running."""
    env = dict(ros_env, SDR_PYTHON=sys.executable)
    logs = tmp_path / "logs"
    err_path = tmp_path / "script.err"
    with open(err_path, "w") as err:
        proc = subprocess.Popen(["bash", str(SCRIPT), str(SCENARIO), "--emulate", "--duration",
                                 "120", "--log-dir", str(logs)], env=env, cwd=str(REPO),
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    started: dict[str, int] = {}
    try:
        ros_harness.wait_until(lambda: "running on VTEM" in err_path.read_text()
                               or proc.poll() is not None, 180.0, interval=0.2,
                               message="the graph running")
        assert proc.poll() is None, err_path.read_text()[-3000:]
        started = {m[0]: int(m[1]) for m in
                   re.findall(r"started (\w+) \(pid (\d+)", err_path.read_text())}
        assert {"vtem_driver_node", "vtem_sentinel"} <= set(started), started
        os.kill(proc.pid, signum)
        rc = proc.wait(60)
        if signum != signal.SIGKILL:
            assert rc == 128 + signum, err_path.read_text()[-3000:]
        # with SIGKILL nothing reaps the orphans at once: a zombie has ended. vtem_emulator
        # follows the script too, and after its death serves until its link is idle (the
        # driver's switch-off, asserted below, goes through it)
        expected = list(started)
        assert "vtem_emulator" in expected, started
        ros_harness.wait_until(
            lambda: all(_state(started[name]) in ("gone", "Z") for name in expected), 60.0,
            interval=0.1, message=f"every process of {expected} ended")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        for pid in started.values():
            try:
                os.killpg(pid, signal.SIGKILL)
            except OSError:
                pass
    assert "setpoints 0, exhausted" in (logs / "vtem_driver_node.log").read_text()
    sentinel = (logs / "vtem_sentinel.log").read_text()
    assert "vent not needed: " in sentinel and "vent written" not in sentinel, sentinel
    if signum == signal.SIGKILL:   # the kernel's SIGTERM reached the sentinel too
        assert "SIGTERM: vtem_driver_node" in sentinel, sentinel
    assert not (logs / "vtem_vent.log").exists()
