"""``/clock`` fuzzed over real DDS (issue 13, section 2): the input that every node with
``use_sim_time`` reads through rclpy's time source, and that ``reference_node`` also follows
itself (``publish_mode: clock``, one reference per clock tick, the lockstep rule).

Hypothesis draws, with a fixed seed, a schedule of bad clock messages: time 0, a jump back
(1 ms to 100 s), the last tick repeated, a jump far into the future (up to the int32 limit of
``builtin_interfaces/Time.sec``) and a ``nanosec`` past a second. They are published between
the ticks of a valid clock (10 ms apart); each valid tick is published only after the
previous one was answered. Asserted: the node stays alive, every reference it publishes is
finite, >= 99 % of the valid ticks are answered with the reference stamped at that tick (a
valid tick after a bad jump is a jump back, from which the node restarts by design), and no
callback raised (``/diagnostics``).
"""
from __future__ import annotations

import math
import signal

import numpy as np

import fuzz_engine as fe  # noqa: E402
import ros_harness

CONFIG = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"
REF = "/soft_arm/reference"
NS = 1_000_000_000
SEED = 20261217
EXAMPLES = 60
TICKS = 60


def clock_defects():
    from hypothesis import strategies as st

    return st.one_of(
        st.just(("zero",)),
        st.tuples(st.just("backward"), st.integers(1_000_000, 100 * NS)),
        st.just(("repeat",)),
        st.tuples(st.just("future"), st.integers(10, 2**31 - 1)),
        st.tuples(st.just("nanosec_overflow"), st.integers(NS, 2**32 - 1)))


def bad_clock(defect, last_ns: int):
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    kind = defect[0]
    if kind == "zero":
        t = Time(sec=0, nanosec=0)
    elif kind == "backward":
        back = max(last_ns - defect[1], 0)
        t = Time(sec=back // NS, nanosec=back % NS)
    elif kind == "repeat":
        t = Time(sec=last_ns // NS, nanosec=last_ns % NS)
    elif kind == "future":
        t = Time(sec=defect[1], nanosec=0)
    else:                                   # nanosec >= 1e9: not a normalised Time
        t = Time(sec=last_ns // NS, nanosec=defect[1])
    return Clock(clock=t)


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


def test_reference_node_survives_a_fuzzed_clock(start_node, listener):
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    schedule = fe.draw(clock_defects(), EXAMPLES, SEED)
    proc = start_node("reference_node", name="reference_node", params=CONFIG,
                      ros_args=["-p", "use_sim_time:=true"])
    listener.subscribe("/diagnostics", DiagnosticArray)
    listener.wait_for_publishers(REF, JointState)
    listener.wait_for_subscribers("/clock", Clock, count=2)   # rclpy's time source + the node's

    def tick(t_ns: int, attempts: int = 15) -> bool:
        """Publish a valid tick (again while unanswered: /clock is best effort at the node)."""
        for _ in range(attempts):
            since = listener.count(REF)
            listener.publish("/clock", Clock(clock=Time(sec=t_ns // NS, nanosec=t_ns % NS)))
            try:
                listener.wait_for(REF, JointState, lambda m: stamp_ns(m) == t_ns, timeout=0.3,
                                  since=since)
                return True
            except TimeoutError:
                continue
        return False

    t0 = 1 * NS
    assert tick(t0), f"no reference for the first tick\n{proc.tail()}"
    answered, last, per_tick = 0, t0, math.ceil(EXAMPLES / TICKS)
    sent = {kind: 0 for kind in ("zero", "backward", "repeat", "future", "nanosec_overflow")}
    for k in range(1, TICKS + 1):
        for defect in schedule[(k - 1) * per_tick:k * per_tick]:
            listener.publish("/clock", bad_clock(defect, last))
            sent[defect[0]] += 1
        last = t0 + k * 10_000_000
        answered += tick(last)
    assert proc.alive(), proc.tail()
    assert answered >= 0.99 * TICKS, f"{answered}/{TICKS} valid ticks answered\n{proc.tail()}"
    assert all(sent.values()), sent                  # every defect class reached the node
    for msg in listener.messages(REF):
        values = np.concatenate([msg.position, msg.velocity, msg.effort])
        assert np.isfinite(values).all(), msg

    def diagnosed(msg):
        return any(s.name.endswith("reference_node") for s in msg.status)

    since = listener.count("/diagnostics")
    status = listener.wait_for("/diagnostics", DiagnosticArray, diagnosed, timeout=10.0,
                               since=since)
    values = {kv.key: kv.value for s in status.status if s.name.endswith("reference_node")
              for kv in s.values}
    assert values.get("callback_exceptions") == "0", values
    assert proc.stop(signal.SIGINT, timeout=15.0) == 0, proc.tail()
