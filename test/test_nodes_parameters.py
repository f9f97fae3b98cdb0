"""Parameters at run time, on every node of the simulated graph (issue 13, section 6).

Over real DDS, with the ``rcl_interfaces`` services a user's ``ros2 param set`` calls: a
value of the wrong type, out of range, a parameter that does not exist, a start-up-only
parameter, and a whole set of which one value is invalid are each refused with a reason
that names the parameter; afterwards the node still runs and reports its old values.
A refusal must never be a silent acceptance (a node that takes a value and ignores it).
"""
from __future__ import annotations

import pytest

import ros_harness

SCENARIO = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"

#: nodes started with the scenario file alone; each has the shared ``scenario.rate_hz``
WITH_SCENARIO = ("ik_node", "observer_node", "controller_node", "pressure_node",
                 "reference_node", "sim_plant_node", "shape_viz_node")


def _refused(results, name: str) -> str:
    (result,) = results
    assert not result.successful, f"{name}: accepted"
    assert name in result.reason, result.reason
    return result.reason


@pytest.fixture(scope="module")
def graph(ros_domain, tmp_path_factory):
    """Every node once (realtime, no inputs needed to stay up), for the whole module."""
    ros_env = ros_harness.ros_environment(ros_domain)
    tmp = tmp_path_factory.mktemp("params")
    processes = {}
    try:
        for name in WITH_SCENARIO:
            cmd = ros_harness.node_command(name, SCENARIO, (), env=ros_env)
            processes[name] = ros_harness.NodeProcess(cmd, tmp / f"{name}.log", ros_env,
                                                      name=name)
        rec_params = ros_harness.write_params(tmp / "recorder.yaml", {"recorder_node": {
            "ros__parameters": {"recorder": {"output": str(tmp / "bag"),
                                             "topics": ["/soft_arm/joint_states"]}}}})
        cmd = ros_harness.node_command("recorder_node", rec_params, (), env=ros_env)
        processes["recorder_node"] = ros_harness.NodeProcess(cmd, tmp / "recorder_node.log",
                                                             ros_env, name="recorder_node")
        for process in processes.values():
            process.wait_ready(90.0)
        yield processes
    finally:
        for process in processes.values():
            process.kill()


@pytest.mark.parametrize("node", WITH_SCENARIO)
def test_start_up_parameters_unknown_names_and_wrong_types_are_refused(graph, listener, node):
    assert listener.get_parameters(node, ["scenario.rate_hz"]) == [100.0]
    _refused(listener.set_parameters(node, {"scenario.rate_hz": 50.0}), "scenario.rate_hz")
    # a parameter the file set is statically typed by rclpy, whose reason names the types
    # (the result is the one for this parameter; the reason does not repeat its name)
    (wrong,) = listener.set_parameters(node, {"scenario.rate_hz": "fast"})
    assert not wrong.successful and ("scenario.rate_hz" in wrong.reason
                                     or "Wrong parameter type" in wrong.reason), wrong.reason
    (unknown,) = listener.set_parameters(node, {"no_such.parameter": 1.0})
    assert not unknown.successful and unknown.reason
    assert listener.get_parameters(node, ["scenario.rate_hz"]) == [100.0]
    assert graph[node].alive(), graph[node].tail()


def test_recorder_refuses_live_changes(graph, listener):
    node = "recorder_node"
    (before,) = listener.get_parameters(node, ["recorder.flush_period_s"])
    _refused(listener.set_parameters(node, {"recorder.flush_period_s": 2.0}),
             "recorder.flush_period_s")
    assert listener.get_parameters(node, ["recorder.flush_period_s"]) == [before]
    assert graph[node].alive(), graph[node].tail()


def test_live_gains_out_of_range_wrong_type_and_invalid_sets(graph, listener):
    """controller_node and observer_node take their gains live: an invalid value, a wrong
    type or a set with one invalid member changes nothing (all or nothing)."""
    ctl = "controller_node"
    nu, delta = listener.get_parameters(ctl, ["dosmc.nu", "dosmc.delta"])
    reason = _refused(listener.set_parameters(ctl, {"dosmc.nu": 0.3}), "dosmc.nu")
    assert "0.3" in reason
    _refused(listener.set_parameters(ctl, {"dosmc.nu": "abc"}), "dosmc.nu")
    whole = listener.set_parameters_atomically(ctl, {"dosmc.delta": 2 * delta, "dosmc.nu": 0.3})
    assert not whole.successful and "dosmc.nu" in whole.reason
    assert listener.get_parameters(ctl, ["dosmc.nu", "dosmc.delta"]) == [nu, delta]

    obs = "observer_node"
    (k1,) = listener.get_parameters(obs, ["observer.k1"])
    _refused(listener.set_parameters(obs, {"observer.k1": -1.0}), "observer.k1")
    _refused(listener.set_parameters(obs, {"observer.k1": [1.0, 2.0, 3.0]}), "observer.k1")
    whole = listener.set_parameters_atomically(obs, {"observer.k2": 1.0, "observer.k1": -1.0})
    assert not whole.successful and "observer.k1" in whole.reason
    assert listener.get_parameters(obs, ["observer.k1"]) == [k1]
    for node in (ctl, obs):
        assert graph[node].alive(), graph[node].tail()

