"""excitation_node over real DDS: started with the experiment's scenario, it publishes the
excitation schedule's pressure commands (Pa, within every chamber's limit) on
/soft_arm/pressure_command at the scenario rate, the rest command outside the excitation,
and the rest command again when stopped."""
from __future__ import annotations

import math
import signal
from pathlib import Path

import numpy as np
import pytest

from ros_harness import wait_until

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "paper_experiment.yaml"
TOPIC = "/soft_arm/pressure_command"
TIMEOUT_S = 60.0


@pytest.fixture
def overrides(tmp_path):
    from ros_harness import write_params
    return write_params(tmp_path / "excitation.yaml", {"excitation_node": {"ros__parameters": {
        "excitation": {"duration_s": 1.5, "start_delay_s": 0.3}}}})


def test_publishes_the_schedule_within_the_limits_then_rests(start_node, listener, overrides):
    from std_msgs.msg import Float64MultiArray

    from soft_dosmc_ros.core.identification import ExcitationSchedule
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    listener.subscribe(TOPIC, Float64MultiArray)
    node = start_node("excitation_node", name="excitation_node", params=CONFIG,
                      ros_args=["--params-file", str(overrides)])
    listener.wait_for_publishers(TOPIC, Float64MultiArray, timeout=TIMEOUT_S)
    # the excitation (0.3 s rest, 1.5 s of steps) and some rest after it: 2.5 s at 100 Hz
    wait_until(lambda: listener.count(TOPIC) >= 250, TIMEOUT_S, message="250 commands")
    got = np.array([m.data for m in listener.messages(TOPIC)])
    scenario = load_scenario(CONFIG)
    act = scenario.arm.actuation
    assert got.shape[1] == act.m
    assert np.isfinite(got).all()
    assert (got >= act.input_lower).all() and (got <= act.input_upper + 1e-6).all()
    schedule = ExcitationSchedule.for_actuation(act, 1.5, scenario.seed)
    rest = schedule.command_at(-1.0)
    moving = got[np.abs(got - rest).max(axis=1) > 1.0]
    assert len(moving) > 50                      # the excitation ran
    # every published excitation command is the schedule's at some time of [0, 1.5) s
    table = np.array([schedule.command_at(t) for t in np.arange(0.0, 1.5, 0.0005)])
    for row in moving[:: max(1, len(moving) // 20)]:
        assert np.abs(table - row).max(axis=1).min() < 0.02 * act.input_upper.max()
    assert np.allclose(got[-1], rest)            # done: at rest
    count = listener.count(TOPIC)
    assert node.stop(signal.SIGINT, timeout=TIMEOUT_S) == 0
    wait_until(lambda: listener.count(TOPIC) > count, TIMEOUT_S, message="the final rest")
    assert np.allclose(listener.messages(TOPIC)[-1].data, rest)


def test_run_hardware_excitation_records_an_open_loop_bag_that_identify_reads(ros_env,
                                                                             tmp_path):
    """run_hardware.sh --emulate --excitation: the driver (real Modbus/TCP to the emulator)
    receives the excitation's commands, no controller runs, and the recorded bag goes through
    soft-dosmc identify: the nominal stiffness and the emulator's own lag come back."""
    import json
    import subprocess

    from soft_dosmc_ros.bags import open_bag
    from soft_dosmc_ros.cli.main import main
    bag, logs = tmp_path / "bag", tmp_path / "logs"
    result = subprocess.run(
        [str(REPO / "scripts" / "run_hardware.sh"), str(CONFIG), "--emulate", "--excitation",
         "--duration", "8", "--record", str(bag), "--log-dir", str(logs)],
        env=ros_env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (logs / "excitation_node.log").exists()
    assert not (logs / "controller_node.log").exists()
    assert not (logs / "pressure_node.log").exists()
    with open_bag(bag) as handle:
        assert handle.topics[TOPIC].count > 300
        assert "/soft_arm/control_input" not in handle.topics or \
            handle.topics["/soft_arm/control_input"].count == 0
    out = tmp_path / "id"
    assert main(["identify", str(bag), "--scenario", str(CONFIG), "--out", str(out),
                 "--fit", "stiffness,regulator"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["configuration_source"] == "mocap"
    assert report["pressure_source"] == "measured"
    values = {v["name"]: v for v in report["values"]}
    # The emulated arm is the nominal one and the emulator lags 50 ms (vtem_emulator default),
    # but its arm and its lag run in Python threads of a real-time graph beside the driver and
    # the recorder: on a loaded host their timing jitters, the estimates drift (stiffness 0.1 %
    # off on a quiet host, 5 % with six CPU hogs beside the graph) and their standard errors
    # grow (one CI run: 4.0 % for a stiffness, 2.1 % for the lag, all three refused). The
    # precision of the fit itself is asserted on simulated bags (test_core_identification.py, test_cli_identify.py); here:
    # 1. the command's contract: a value it accepts is right, a refusal is for the error;
    for name, truth in (("seg2.stiffness[0]", 1.2544), ("seg2.stiffness[1]", 1.2544),
                        ("regulator.time_constant_s", 0.05)):
        if values[name]["refused"] is None:
            assert abs(values[name]["value"] / truth - 1.0) < 0.10, values[name]
        else:
            assert values[name]["refused"].startswith("relative standard error"), values[name]
    # 2. the path is the real one, whatever the load: with the refusal turned off, the raw
    # estimates from this bag are near the truth (a wrong unit, area, topic or sign is off
    # by far more than 20 %)
    from soft_dosmc_ros.cli.identify import read_recording
    from soft_dosmc_ros.core.identification import identify
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    scenario = load_scenario(CONFIG)
    raw = identify(scenario.arm, read_recording(str(bag), scenario), ["seg2"],
                   {"stiffness", "regulator"}, nominal_tau=0.03, max_relative_se=math.inf)
    stiffness = [e for e in raw.segments[0].estimates if e.name.startswith("seg2.stiffness")]
    assert len(stiffness) == 2
    for est in stiffness:
        assert est.refused is None and abs(est.value / 1.2544 - 1.0) < 0.20, est
    assert abs(raw.regulator.estimate.value / 0.05 - 1.0) < 0.20, raw.regulator.estimate
