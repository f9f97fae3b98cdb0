"""The empty chain of ``benchmarks/node_latency.py`` (``demo_echo_node --relay``) over real DDS.

Four relay nodes stand in for ik_node, observer_node, controller_node and pressure_node with
the parameters ``empty_chain_params`` writes for the benchmark. Driven like the lockstep
plant drives the real chain (one mocap frame, then wait for its pressure command), every
complete frame must give exactly one ``/soft_arm/pressure_command`` of the actuator count,
an incomplete frame none, and nothing may come out before the first reference; SIGTERM then
ends every process with status 0. Both process layouts: one process per relay, and all four
in one process (``--container``).
"""
from __future__ import annotations

import signal

import pytest

from ros_harness import wait_until

BODIES = ("seg1_tip", "seg2_tip")
MOCAP = [f"/vrpn_mocap/{body}/pose" for body in BODIES]
FULL = ["seg1_dx", "seg1_dy", "seg2_dx", "seg2_dy"]
CONTROLLED = ["seg2_dx", "seg2_dy"]
ACTUATORS = 4
FRAMES = 20
PERIOD_NS = 10_000_000
BASE_NS = 1_000 * 1_000_000_000
TIMEOUT_S = 45.0        # a bound on waiting for a condition, not a wait: CI shares 2 cores


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def relay_report(listener, name: str, predicate, timeout: float = TIMEOUT_S):
    """The first /diagnostics status of relay ``name`` satisfying ``predicate(values, status)``."""
    from diagnostic_msgs.msg import DiagnosticArray

    def match(msg):
        for status in msg.status:
            if status.name == name and predicate({kv.key: kv.value for kv in status.values},
                                                 status):
                return True
        return False

    return listener.wait_for("/diagnostics", DiagnosticArray, match, timeout=timeout)


@pytest.mark.parametrize("layout", ["separate", "container"])
def test_each_mocap_frame_gives_one_pressure_command(start_node, listener, layout):
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from soft_dosmc_ros.nodes.common import SENSOR_QOS
    from soft_dosmc_ros.nodes.conversions import joint_state, ns_to_stamp
    from soft_dosmc_ros.nodes.demo_echo_node import (EMPTY_CHAIN, EMPTY_COMMAND_VALUE,
                                                     empty_chain_params)

    params = empty_chain_params(MOCAP, FULL, CONTROLLED, ACTUATORS)
    if layout == "separate":
        nodes = [start_node("demo_echo_node", name=name, params=params,
                            ros_args=["--", "--relay", name]) for name in EMPTY_CHAIN]
    else:
        relays = [arg for name in EMPTY_CHAIN for arg in ("--relay", name)]
        nodes = [start_node("demo_echo_node", params=params, ros_args=["--", *relays],
                            log_name="empty_chain")]
        for name in EMPTY_CHAIN:
            nodes[0].wait_for_log(rf"\bREADY {name}\b", TIMEOUT_S)

    commands = "/soft_arm/pressure_command"
    listener.wait_for_publishers(commands, Float64MultiArray)
    listener.subscribe("/soft_arm/joint_states", JointState)
    listener.subscribe("/soft_arm/generalized_forces", JointState)
    for topic in MOCAP:
        listener.wait_for_subscribers(topic, PoseStamped, qos=SENSOR_QOS)
    listener.wait_for_subscribers("/soft_arm/reference", JointState)

    def send(stamp: int, bodies) -> None:
        for i in bodies:
            msg = PoseStamped()
            msg.header.stamp = ns_to_stamp(stamp)
            msg.header.frame_id = "world"
            msg.pose.orientation.w = 1.0
            listener.publish(MOCAP[i], msg, qos=SENSOR_QOS)

    # Wiring, before any reference: frames until one reaches joint_states (best effort: the
    # first ones may be lost while the readers match), then the controller must hold its
    # tick: it reports it as before_required, and no command exists.
    stamp = BASE_NS
    for _ in range(300):                   # up to 60 s for the readers to match on a loaded host
        stamp += PERIOD_NS
        send(stamp, (0, 1))
        try:
            listener.wait_for("/soft_arm/joint_states", JointState,
                              lambda m, s=stamp: stamp_ns(m) == s, timeout=0.2)
            break
        except TimeoutError:
            continue
    else:
        pytest.fail("no joint_states from the empty ik node after 300 frames")
    # Frames keep coming until the controller has held one: the ik -> observer and
    # observer -> controller links may still be matching when joint_states first arrives here
    # (a held tick needs joint_states and disturbance_estimate of one stamp).
    for _ in range(300):
        try:
            relay_report(listener, "empty_controller_node",
                         lambda values, _: int(values["before_required"]) >= 1, timeout=0.2)
            break
        except TimeoutError:
            stamp += PERIOD_NS
            send(stamp, (0, 1))
    else:
        pytest.fail("the empty controller held no tick before the reference after 300 frames")
    assert listener.count(commands) == 0

    listener.publish("/soft_arm/reference", joint_state(CONTROLLED, 0, position=[0.0, 0.0]))
    relay_report(listener, "empty_controller_node", lambda _, status: status.message == "ok")
    # the ticks held before the reference are gone, not queued: still no command
    assert listener.count(commands) == 0

    for k in range(FRAMES):
        if k % 5 == 0:                      # an incomplete frame: one body only, no command
            send(stamp + PERIOD_NS // 2, (0,))
        stamp += PERIOD_NS
        send(stamp, (1, 0) if k % 2 else (0, 1))
        forces = listener.wait_for("/soft_arm/generalized_forces", JointState,
                                   lambda m, s=stamp: stamp_ns(m) == s, timeout=TIMEOUT_S)
        wait_until(lambda k=k: listener.count(commands) >= k + 1, TIMEOUT_S,
                   message=f"the pressure command of frame {k}")
        # one command per frame: a second one (or one for the incomplete frame) would have
        # come before this frame's, on the same reliable, ordered publisher
        assert listener.count(commands) == k + 1
    command = listener.messages(commands)[-1]
    assert list(command.data) == [EMPTY_COMMAND_VALUE] * ACTUATORS
    assert list(forces.name) == CONTROLLED and len(forces.effort) == len(CONTROLLED)
    assert not forces.position and not forces.velocity
    states = listener.messages("/soft_arm/joint_states")[-1]
    assert stamp_ns(states) == stamp and list(states.name) == FULL
    assert len(states.position) == len(states.velocity) == len(FULL) and not states.effort

    relay_report(listener, "empty_ik_node",
                 lambda values, _: int(values["ticks"]) >= FRAMES
                 and int(values["dropped_incomplete"]) >= FRAMES // 5)

    for node in nodes:
        node.signal(signal.SIGTERM)
    for node in nodes:
        assert node.wait(TIMEOUT_S) == 0, node.tail()
