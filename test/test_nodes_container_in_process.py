"""In-process delivery inside a container (``common.intra``), over real DDS.

``chain_container`` (and any ``run_nodes`` of several nodes) hands a message from one of its
nodes to another in process, queued until the running callback has returned, while DDS still
carries it to every listener outside and the ROS graph keeps the endpoints of separate nodes.
Checked here:

* the mechanism on two nodes in this process: a ping-pong cycle runs each callback to its end
  before the next starts (no re-entrancy), in publication order; the DDS copies the parked
  subscriptions get are never processed; a fault in one node's callback is counted by that
  node while the cycle goes on; an outside listener gets every message;
* the chain driven as the lockstep plant drives it: every intermediate topic reaches an
  outside listener once per frame, each node processed each frame once (its counters on
  ``/diagnostics`` equal the frames), the graph and the match reports are those of separate
  nodes, and the pressure commands and generalized forces equal those of the four separate
  nodes on the same inputs, to the bit;
* a fault injected in one container node is counted by that node, and the others go on;
* a publisher outside the container on a topic served in process is heard: that topic goes
  back to DDS (no copy processed twice) and the chain keeps answering.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

import fuzz_clock as fcl
import fuzz_engine as fe
import ros_harness
from ros_harness import wait_until

CONFIG = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"
CHAIN = ("pressure_node", "controller_node", "observer_node", "ik_node")   # start order
FRAMES = 30
TIMEOUT_S = 45.0        # a bound on waiting for a condition, not a wait: CI shares 2 cores
#: lockstep as run_sim.sh gives it, and the observer pairing u(k-1) by stamp, so that the
#: separate nodes' DDS order cannot change what the observer steps with
PARAMS = {**fcl.LOCKSTEP_PARAMS,
          "observer_node": {"ros__parameters": {"sync_input": True}}}
SERVED = {"observer_node": "/soft_arm/control_input,/soft_arm/joint_states",
          "controller_node": "/soft_arm/disturbance_estimate,/soft_arm/joint_states",
          "pressure_node": "/soft_arm/generalized_forces", "ik_node": "-"}


@pytest.fixture(scope="module")
def scenario():
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    return load_scenario(CONFIG)


def start_container(start_node, tmp_path, extra=None):
    document = {key: dict(value) for key, value in PARAMS.items()}
    for node, params in (extra or {}).items():
        document.setdefault(node, {"ros__parameters": {}})["ros__parameters"].update(params)
    overlay = ros_harness.write_params(tmp_path / "overlay.yaml", document)
    proc = start_node("chain_container", name="ik_node", params=CONFIG,
                      ros_args=["--params-file", str(overlay)], ready_timeout=60.0)
    for node in CHAIN:
        proc.wait_for_log(rf"\bREADY {node}\b", TIMEOUT_S)
    return proc


def drive(chain, frames: int, first_stamp: int, answered_by=None) -> list[int]:
    """Frame 0 again until it is answered (discovery), then ``frames`` frames, each waited
    for (``answered_by(stamp)`` or the chain's answer); returns their stamps."""
    stamp = first_stamp
    for _ in range(50):
        if fe.wait_for(chain.publish_frame(-1, stamp), 1.0):
            break
        stamp += fe.PERIOD_NS
    else:
        raise AssertionError("no answer to a valid frame in 50 tries")
    return send(chain, frames, stamp + fe.PERIOD_NS, answered_by)


def send(chain, frames: int, first_stamp: int, answered_by=None) -> list[int]:
    """``frames`` frames from ``first_stamp``, each answered before the next."""
    stamps = []
    for k in range(frames):
        stamp = first_stamp + k * fe.PERIOD_NS
        answered = chain.publish_frame(k, stamp)
        done = answered if answered_by is None else answered_by(stamp)
        assert fe.wait_for(done, TIMEOUT_S), f"frame {k} (stamp {stamp})"
        stamps.append(stamp)
    return stamps


def wait_matched(listener, scenario) -> None:
    """Every link of the chain matched at both ends, as the nodes report it (what the
    lockstep plant waits for before tick 0): frame 0 is then not lost on the way."""
    from soft_dosmc_ros.nodes.common import MatchGate

    topics = [fcl.JS, fcl.DHAT, fcl.U, fcl.TAU, fcl.CMD, fcl.REF, "/clock"]
    topics += [f"/vrpn_mocap/{seg.rigid_body}/pose" for seg in scenario.arm.segments]
    gate = MatchGate(listener.node, {topic: 0 for topic in topics})
    try:
        wait_until(lambda: not gate.missing(), TIMEOUT_S,
                   message="every link matched at both ends")
    finally:
        gate.close()


def status(listener, node: str, predicate=lambda values: True) -> dict:
    return fe.node_status(listener, node, predicate, timeout=TIMEOUT_S)


def by_stamp(listener, topic: str, field: str) -> dict[int, list]:
    out: dict[int, list] = {}
    for msg in listener.messages(topic):
        out.setdefault(fe.stamp_ns(msg), []).append(list(getattr(msg, field)))
    return out


# --------------------------------------------------------------------------------------------
# the mechanism, in this process


def test_delivery_is_queued_in_order_and_dds_copies_are_not_processed(ros_domain, listener):
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState

    from soft_dosmc_ros.nodes.common import CONTROL_QOS, OUTPUT_QOS, SoftArmNode, intra, make_executor
    from soft_dosmc_ros.nodes.conversions import joint_state

    ROUNDS, FAULT_AT = 20, 7
    events: list[tuple] = []
    running: list[str] = []           # the callback now running: at most one at a time

    class Ping(SoftArmNode):
        def __init__(self, **kwargs):
            super().__init__("intra_ping", **kwargs)
            self.pub = self.create_publisher(JointState, "/intra_test/ping", OUTPUT_QOS)
            self.subscribe(JointState, "/intra_test/pong", self.on_pong)

        def on_pong(self, msg):
            running.append("ping")
            assert len(running) == 1, running
            k = int(msg.position[0])
            events.append(("ping", k))
            if k < ROUNDS:
                self.pub.publish(joint_state(["k"], 0, position=[k + 1.0]))
                events.append(("ping sent", k + 1))    # the subscriber has not run yet
            running.pop()

    class Pong(SoftArmNode):
        def __init__(self, **kwargs):
            super().__init__("intra_pong", **kwargs)
            self.pub = self.create_publisher(JointState, "/intra_test/pong", OUTPUT_QOS)
            self.subscribe(JointState, "/intra_test/ping", self.on_ping)

        def on_ping(self, msg):
            running.append("pong")
            assert len(running) == 1, running
            k = int(msg.position[0])
            events.append(("pong", k))
            self.pub.publish(joint_state(["k"], 0, position=[float(k)]))
            running.pop()
            if k == FAULT_AT:
                raise RuntimeError("fault after the reply")

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain)
    container = intra.Container()
    nodes, executor = [], None
    try:
        with container.building():
            nodes = [Pong(context=context), Ping(context=context)]
        pong, ping = nodes
        served = container.finalize()
        assert served == ["/intra_test/ping (intra_ping -> intra_pong)",
                          "/intra_test/pong (intra_pong -> intra_ping)"]
        # the graph has both subscriptions; the executor will never take from them
        assert not list(ping.subscriptions) and len(ping.parked_subscriptions) == 1
        executor = make_executor(context)
        for node in nodes:
            executor.add_node(node)
        listener.subscribe("/intra_test/ping", JointState, qos=OUTPUT_QOS)   # a burst
        wait_until(lambda: ping.pub.get_subscription_count() >= 2, TIMEOUT_S,
                   message="the listener and the parked reader on /intra_test/ping")

        kick = ping.guard(lambda: ping.pub.publish(joint_state(["k"], 0, position=[1.0])))
        kick()          # an entry point: the whole cycle runs when it has returned
        expected = []
        for k in range(1, ROUNDS + 1):
            expected += [("pong", k), ("ping", k)] + ([("ping sent", k + 1)] if k < ROUNDS else [])
        assert events == expected

        # the DDS copies (the listener made the ping writes go out) are never taken
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            container.after_spin()
        assert events == expected
        wait_until(lambda: listener.count("/intra_test/ping") >= ROUNDS, TIMEOUT_S,
                   message="every ping on DDS")
        assert [int(m.position[0]) for m in listener.messages("/intra_test/ping")] == \
            list(range(1, ROUNDS + 1))
        assert pong.callback_stats.exceptions == 1 and ping.callback_stats.exceptions == 0
        assert container.report(ping) == {"in_process.inputs": "/intra_test/pong",
                                          "in_process.delivered": str(ROUNDS)}
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        container.close()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


# --------------------------------------------------------------------------------------------
# the chain


def test_container_serves_the_chain_in_process_like_separate_nodes(start_node, listener,
                                                                   scenario, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    listener.subscribe("/diagnostics", DiagnosticArray)
    proc = start_container(start_node, tmp_path)
    log = proc.log()
    assert ("in-process delivery: /soft_arm/control_input (controller_node -> observer_node); "
            "/soft_arm/disturbance_estimate (observer_node -> controller_node); "
            "/soft_arm/generalized_forces (controller_node -> pressure_node); "
            "/soft_arm/joint_states (ik_node -> controller_node, observer_node)") in log
    chain = fcl.Chain(listener, scenario)
    # the graph of separate nodes: both readers of joint_states are there
    wait_until(lambda: {"observer_node", "controller_node"} <= {
        i.node_name for i in listener.node.get_subscriptions_info_by_topic(fcl.JS)},
        TIMEOUT_S, message="observer_node and controller_node on joint_states in the graph")
    wait_matched(listener, scenario)         # the parked readers report their matches too
    stamps = send(chain, FRAMES, fe.T0_NS)

    for topic, field in ((fcl.JS, "position"), (fcl.DHAT, "effort"), (fcl.U, "effort"),
                         (fcl.TAU, "effort")):
        seen = by_stamp(listener, topic, field)
        assert sorted(seen) == stamps and all(len(v) == 1 for v in seen.values()), topic
    assert listener.count(fcl.CMD) == FRAMES
    # each frame processed once by each node: a second copy of an input would be refused
    # (stamp_not_advancing, late) or, at pressure_node, give a second command
    counters = {"ik_node": "frames", "observer_node": "steps", "controller_node": "ticks",
                "pressure_node": "commands"}
    for node, key in counters.items():
        values = status(listener, node, lambda v, key=key: int(v.get(key, -1)) >= FRAMES)
        assert int(values[key]) == FRAMES, (node, key, values)
        assert values["callback_exceptions"] == "0", (node, values)
        assert values["in_process.inputs"] == SERVED[node], (node, values)
        assert not [k for k in values if k.startswith("rejects.")], (node, values)
    observer = status(listener, "observer_node")
    assert observer["stamp_not_advancing"] == "0" and observer["u_not_previous"] == "0"
    assert observer["in_process.delivered"] == str(2 * FRAMES), observer   # states and u
    assert observer["/soft_arm/joint_states.matched_publishers"] == "1", observer
    assert status(listener, "controller_node")["late"] == "0"
    in_process_tau = by_stamp(listener, fcl.TAU, "effort")
    in_process_commands = [list(m.data) for m in listener.messages(fcl.CMD)]
    assert proc.stop(timeout=15.0) == 0, proc.tail()

    # the same frames through the four separate nodes
    for topic in (fcl.JS, fcl.DHAT, fcl.U, fcl.TAU, fcl.CMD):
        listener._messages[topic].clear()          # noqa: SLF001 - the harness has no reset
    overlay = ros_harness.write_params(tmp_path / "separate.yaml", PARAMS)
    separate = [start_node(node, name=node, params=CONFIG,
                           ros_args=["--params-file", str(overlay)], ready_timeout=60.0)
                for node in CHAIN]
    assert all("in-process delivery" not in p.log() for p in separate)
    chain = fcl.Chain(listener, scenario)
    wait_matched(listener, scenario)
    assert send(chain, FRAMES, fe.T0_NS) == stamps
    assert by_stamp(listener, fcl.TAU, "effort") == in_process_tau
    assert [list(m.data) for m in listener.messages(fcl.CMD)] == in_process_commands
    for p in separate:
        assert p.stop(timeout=15.0) == 0, p.tail()


def test_fault_in_one_container_node_is_counted_by_it(start_node, listener, scenario,
                                                      tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray

    listener.subscribe("/diagnostics", DiagnosticArray)
    after = 10
    proc = start_container(start_node, tmp_path,
                           {"controller_node": {"fault": {"raise_after_n_callbacks": after}}})
    chain = fcl.Chain(listener, scenario)

    def estimated(stamp):     # the observer, downstream of ik like the faulty controller
        return lambda: any(fe.stamp_ns(m) == stamp for m in listener.messages(fcl.DHAT)[-5:])

    # the warm-up frame uses one of the controller's calls (and any unanswered before it)
    drive(chain, FRAMES, fe.T0_NS, answered_by=estimated)
    ik = status(listener, "ik_node", lambda v: int(v.get("frames", 0)) >= FRAMES + 1)
    calls = int(ik["frames"])          # every joint_states reaches the controller's callback
    controller = status(listener, "controller_node",
                        lambda v: int(v["callback_exceptions"]) >= calls - after)
    assert int(controller["callback_exceptions"]) == calls - after, controller
    assert 1 <= int(controller["ticks"]) <= after, controller
    observer = status(listener, "observer_node", lambda v: int(v.get("steps", 0)) >= calls)
    assert int(observer["steps"]) == calls and observer["callback_exceptions"] == "0", observer
    pressure = status(listener, "pressure_node")
    assert pressure["commands"] == controller["ticks"], pressure
    for values in (ik, pressure):
        assert values["callback_exceptions"] == "0", values
    assert proc.alive()
    assert proc.stop(timeout=15.0) == 0, proc.tail()


def test_outside_publisher_on_a_served_topic_is_heard(start_node, listener, scenario,
                                                      tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    listener.subscribe("/diagnostics", DiagnosticArray)
    proc = start_container(start_node, tmp_path)
    chain = fcl.Chain(listener, scenario)
    drive(chain, 5, fe.T0_NS)       # the controller's tau copies wait in the parked reader
    before = listener.count(fcl.CMD)

    # our publisher on generalized_forces (matched by pressure_node's reader and our own)
    listener.wait_for_subscribers(fcl.TAU, JointState, count=2)
    proc.wait_for_log(r"in-process delivery of /soft_arm/generalized_forces off", TIMEOUT_S)
    values = status(listener, "pressure_node",
                    lambda v: v.get("in_process.dds_fallback") == fcl.TAU)
    assert values.get("in_process.dds_fallback") == fcl.TAU, values
    assert values["in_process.inputs"] == "-", values
    tau = fe.joint_message(chain.ctl, fe.T0_NS, {"effort": np.zeros(len(chain.ctl))})
    listener.publish(fcl.TAU, tau)
    wait_until(lambda: listener.count(fcl.CMD) > before, TIMEOUT_S,
               message="a command for the outside tau")
    assert listener.count(fcl.CMD) == before + 1      # the parked copies were not replayed

    send(chain, 5, max(chain.valid) + fe.PERIOD_NS)   # the chain goes on, tau over DDS
    assert listener.count(fcl.CMD) == before + 6
    values = status(listener, "pressure_node", lambda v: int(v["commands"]) >= before + 6)
    assert int(values["commands"]) == before + 6 and values["callback_exceptions"] == "0"
    assert proc.stop(timeout=15.0) == 0, proc.tail()
