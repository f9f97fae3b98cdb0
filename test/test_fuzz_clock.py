"""``/clock`` fuzzed over real DDS (issue 13, section 2): the input that every node with
``use_sim_time`` reads through rclpy's time source (here: ``shape_viz_node``, the lockstep
``--viz`` node; the chain in test_fuzz_clock_chain.py), and that ``reference_node`` also follows
itself (``publish_mode: clock``, one reference per clock tick, the lockstep rule).

Hypothesis draws, with a fixed seed, a schedule of bad clock messages
(``fuzz_clock.clock_defects``): time 0, a jump back (1 ms to 100 s), the last tick repeated, a
jump ahead (1 s to 1e9 s), the int32 limit of ``builtin_interfaces/Time.sec``, a ``nanosec``
past a second and a negative ``sec`` (dropped and counted, ``rejects.clock.negative_time``:
rclpy's time source raised on it and stopped the node). They are published between
the ticks of a valid clock (10 ms apart); each valid tick is published only after the
previous one was answered. Asserted: the node stays alive, every reference it publishes is
finite, >= 99 % of the valid ticks are answered with the reference stamped at that tick (a
valid tick after a bad jump is a jump back, from which the node restarts by design), and no
callback raised (``/diagnostics``).
"""
from __future__ import annotations

import math
import signal
import time

import numpy as np

import fuzz_clock as fcl
import fuzz_engine as fe  # noqa: E402
import ros_harness

CONFIG = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"
REF = "/soft_arm/reference"
NS = 1_000_000_000
SEED = 20261217
EXAMPLES = 60
TICKS = 60


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


def until_answered(listener, send, topic: str, kind, predicate, attempts: int = 15) -> bool:
    """``send()`` again (best effort at the node: a message can be overwritten) until a
    message on ``topic`` published after it satisfies ``predicate``, at most ``attempts``
    times 0.3 s."""
    for _ in range(attempts):
        since = listener.count(topic)
        send()
        try:
            listener.wait_for(topic, kind, predicate, timeout=0.3, since=since)
            return True
        except TimeoutError:
            continue
    return False


def between_ticks(listener, schedule, answer, t0: int) -> tuple[int, dict]:
    """Valid ticks 10 ms apart after ``t0``, answered by ``answer(t_ns) -> bool``, with the
    schedule's bad clocks spread between them -> (answered ticks, bad clocks sent by class)."""
    answered, last, per_tick = 0, t0, math.ceil(EXAMPLES / TICKS)
    sent = {kind: 0 for kind in fcl.CLASSES}
    for k in range(1, TICKS + 1):
        for defect in schedule[(k - 1) * per_tick:k * per_tick]:
            listener.publish("/clock", fcl.bad_clock(defect, last))
            sent[defect[0]] += 1
            time.sleep(0.002)       # the time source's /clock reader keeps only the last one
        last = t0 + k * 10_000_000
        answered += answer(last)
    return answered, sent


def diagnostics_of(listener, node: str) -> dict:
    """The key/values of the next /diagnostics status of ``node``."""
    from diagnostic_msgs.msg import DiagnosticArray

    def diagnosed(msg):
        return any(s.name.endswith(node) for s in msg.status)

    since = listener.count("/diagnostics")
    status = listener.wait_for("/diagnostics", DiagnosticArray, diagnosed, timeout=10.0,
                               since=since)
    return {kv.key: kv.value for s in status.status if s.name.endswith(node) for kv in s.values}


def test_reference_node_survives_a_fuzzed_clock(start_node, listener):
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    schedule = fe.draw(fcl.clock_defects(), EXAMPLES, SEED)
    proc = start_node("reference_node", name="reference_node", params=CONFIG,
                      ros_args=["-p", "use_sim_time:=true"])
    listener.subscribe("/diagnostics", DiagnosticArray)
    listener.wait_for_publishers(REF, JointState)
    listener.wait_for_subscribers("/clock", Clock, count=2)   # rclpy's time source + the node's

    def tick(t_ns: int) -> bool:
        """A valid tick, answered by the reference stamped at it."""
        def send():
            listener.publish("/clock", Clock(clock=Time(sec=t_ns // NS, nanosec=t_ns % NS)))
        return until_answered(listener, send, REF, JointState, lambda m: stamp_ns(m) == t_ns)

    t0 = 1 * NS
    assert tick(t0), f"no reference for the first tick\n{proc.tail()}"
    answered, sent = between_ticks(listener, schedule, tick, t0)
    assert proc.alive(), proc.tail()
    assert answered >= 0.99 * TICKS, f"{answered}/{TICKS} valid ticks answered\n{proc.tail()}"
    assert all(sent.values()), sent                  # every defect class reached the node
    for msg in listener.messages(REF):
        values = np.concatenate([msg.position, msg.velocity, msg.effort])
        assert np.isfinite(values).all(), msg

    values = diagnostics_of(listener, "reference_node")
    assert values.get("callback_exceptions") == "0", values
    assert 0 < int(values.get("rejects.clock.negative_time", 0)) <= sent["negative"], values
    assert proc.stop(signal.SIGINT, timeout=15.0) == 0, proc.tail()


def test_shape_viz_node_survives_a_fuzzed_clock(start_node, listener):
    """shape_viz_node under ``use_sim_time`` (as ``run_sim.sh --lockstep --viz`` starts it):
    the same bad clocks between valid ticks, each tick followed by a joint state stamped at it.
    The node draws from a steady-clock timer and stamps its markers with the joint state's
    stamp, so the clock only reaches its time source: it must stay up, raise nothing, draw
    every valid configuration (>= 99 %) with finite markers, and count the negative clocks."""
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import MarkerArray

    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    from soft_dosmc_ros.nodes.shape_viz_node import INPUT_QOS

    names = list(load_scenario(CONFIG).arm.coordinate_names)
    schedule = fe.draw(fcl.clock_defects(), EXAMPLES, SEED + 1)
    proc = start_node("shape_viz_node", name="shape_viz_node", params=CONFIG,
                      ros_args=["-p", "use_sim_time:=true"], ready_timeout=60.0)
    listener.subscribe("/diagnostics", DiagnosticArray)
    listener.subscribe("/soft_arm/markers", MarkerArray)
    listener.wait_for_subscribers("/clock", Clock)
    listener.wait_for_subscribers("/soft_arm/joint_states", JointState, qos=INPUT_QOS)
    listener.wait_for_publishers("/soft_arm/markers", MarkerArray)

    def drawn(t_ns: int) -> bool:
        """A valid tick and a joint state stamped at it, answered by markers with that stamp."""
        def send():
            listener.publish("/clock", Clock(clock=Time(sec=t_ns // NS, nanosec=t_ns % NS)))
            msg = JointState(name=names, position=[0.01 * (t_ns // 10_000_000 % 7)] * len(names))
            msg.header.stamp = Time(sec=t_ns // NS, nanosec=t_ns % NS)
            listener.publish("/soft_arm/joint_states", msg, qos=INPUT_QOS)
        return until_answered(listener, send, "/soft_arm/markers", MarkerArray,
                              lambda m: bool(m.markers) and stamp_ns(m.markers[0]) == t_ns)

    t0 = 1 * NS
    assert drawn(t0), f"nothing drawn for the first tick\n{proc.tail()}"
    answered, sent = between_ticks(listener, schedule, drawn, t0)
    assert proc.alive(), proc.tail()
    assert answered >= 0.99 * TICKS, f"{answered}/{TICKS} drawn\n{proc.tail()}"
    for msg in listener.messages("/soft_arm/markers"):
        for marker in msg.markers:
            values = [v for p in marker.points for v in (p.x, p.y, p.z)]
            values += [v for c in marker.colors for v in (c.r, c.g, c.b, c.a)]
            assert np.isfinite(values).all(), marker.ns

    values = diagnostics_of(listener, "shape_viz_node")
    assert values.get("callback_exceptions") == "0", values
    assert all(sent.values()), sent                  # every defect class reached the node
    assert 0 < int(values.get("rejects.clock.negative_time", 0)) <= sent["negative"], values
    assert proc.stop(signal.SIGINT, timeout=15.0) == 0, proc.tail()
