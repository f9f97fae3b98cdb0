"""``/clock`` fuzzing (issue 13, section 2): the bad clocks, and the campaign that drives the
estimation/control chain (ik_node, observer_node, controller_node, pressure_node: every node
the lockstep graph runs with ``use_sim_time`` besides reference_node, whose own test is
``test_fuzz_clock.py``) the way the lockstep plant does. Shared by ``test_fuzz_clock_chain.py``
(CI) and ``benchmarks/fuzz_inputs.py --clock`` (many examples). Not a test module.

One round of the campaign, for valid tick ``k`` (stamps 10 ms apart from ``T0_NS``):

1. the round's bad clocks (Hypothesis schedule, fixed seed), each ~2 ms after the last: the
   time source's ``/clock`` subscription is best effort with depth 1, so a burst would leave
   only its last message to the node;
2. the valid ``/clock`` tick ``t_k``, the reference stamped ``t_k`` (what reference_node
   publishes at that tick), and one mocap pose per segment stamped ``t_k`` (what the plant
   publishes);
3. answered = ``generalized_forces`` stamped ``t_k`` and a pressure command after it.

Checked: every output finite and within range (``MAX_ABS``, pressures in ``[0, p_max]``) and
stamped with a valid tick, each node alive with no callback exception, its ``/diagnostics``
counting the negative clocks it took (``rejects.clock.negative_time``; best effort: at most
as many as sent) and no other reject but the ones the campaign can explain (none).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

import fuzz_engine as fe

NS = fe.NS
INT32_MAX = 2**31 - 1
CLASSES = ("zero", "backward", "repeat", "future", "int32_limit", "nanosec_overflow",
           "negative")
#: the chain's nodes, with the outputs each publishes (answer topics of the campaign)
CHAIN = ("ik_node", "observer_node", "controller_node", "pressure_node")
JS, DHAT = "/soft_arm/joint_states", "/soft_arm/disturbance_estimate"
U, TAU = "/soft_arm/control_input", "/soft_arm/generalized_forces"
CMD, REF = "/soft_arm/pressure_command", "/soft_arm/reference"
#: what scripts/run_sim.sh --lockstep gives the chain on top of the scenario
LOCKSTEP_PARAMS = {"/**": {"ros__parameters": {"use_sim_time": True}},
                   "pressure_node": {"ros__parameters": {
                       "pressure": {"watchdog_timeout_s": 60.0}}}}


def clock_defects():
    """Strategy of one bad ``/clock``: ``(class, parameter)``. ``backward``: 1 ms to 100 s
    before the last valid tick; ``future``: 1 s to 1e9 s after it; ``int32_limit``: the
    largest ``sec`` with any ``nanosec``; ``nanosec_overflow``: ``nanosec`` >= 1e9 (not
    normalised: rclpy adds it up); ``negative``: ``sec`` < 0 (int32 allows it)."""
    from hypothesis import strategies as st

    return st.one_of(
        st.tuples(st.just("zero"), st.just(0)),
        st.tuples(st.just("backward"), st.integers(1_000_000, 100 * NS)),
        st.tuples(st.just("repeat"), st.just(0)),
        st.tuples(st.just("future"), st.integers(NS, 10**9 * NS)),
        st.tuples(st.just("int32_limit"), st.integers(0, NS - 1)),
        st.tuples(st.just("nanosec_overflow"), st.integers(NS, 2**32 - 1)),
        st.tuples(st.just("negative"), st.integers(-2**31, -1)))


def bad_clock(defect, last_ns: int):
    """The ``rosgraph_msgs/Clock`` of ``defect`` relative to the last valid tick."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    kind, value = defect
    if kind == "zero":
        t = Time(sec=0, nanosec=0)
    elif kind == "backward":
        back = max(last_ns - value, 0)
        t = Time(sec=back // NS, nanosec=back % NS)
    elif kind == "repeat":
        t = Time(sec=last_ns // NS, nanosec=last_ns % NS)
    elif kind == "future":
        ahead = min(last_ns + value, INT32_MAX * NS)
        t = Time(sec=ahead // NS, nanosec=ahead % NS)
    elif kind == "int32_limit":
        t = Time(sec=INT32_MAX, nanosec=value)
    elif kind == "nanosec_overflow":
        t = Time(sec=last_ns // NS, nanosec=value)
    else:
        t = Time(sec=value, nanosec=0)
    return Clock(clock=t)


def valid_clock(t_ns: int):
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    return Clock(clock=Time(sec=t_ns // NS, nanosec=t_ns % NS))


@dataclass
class ClockResult:
    node: str = "chain"
    sent: Counter = field(default_factory=Counter)          # bad clocks by class
    frames: int = 0
    answered: int = 0
    violations: list = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)         # node -> its last status values
    alive: bool = True
    elapsed_s: float = 0.0
    last_ns: int = 0                                        # the last valid tick sent

    @property
    def answered_ratio(self) -> float:
        return self.answered / self.frames if self.frames else 0.0

    def problems(self) -> list[str]:
        """What misses a target (empty: all met)."""
        out = list(self.violations)
        if not self.alive:
            out.append("a chain process died")
        if self.answered_ratio < 0.99:
            out.append(f"{self.answered}/{self.frames} valid ticks answered")
        for node in CHAIN:
            values = self.diagnostics.get(node, {})
            if values.get("callback_exceptions") != "0":
                out.append(f"{node}: callback_exceptions {values.get('callback_exceptions')}")
            for key, value in values.items():
                if not key.startswith("rejects."):
                    continue
                if key != "rejects.clock.negative_time":
                    out.append(f"{node}: {key} = {value}")
                elif int(value) > self.sent["negative"]:
                    out.append(f"{node}: {key} = {value} > {self.sent['negative']} sent")
            if self.sent["negative"] and "rejects.clock.negative_time" not in values:
                out.append(f"{node}: no negative clock counted ({self.sent['negative']} sent)")
        return out


class Chain:
    """The test's side of the lockstep graph: publishes clock, reference and mocap, collects
    the chain's outputs."""

    def __init__(self, listener, scenario) -> None:
        from geometry_msgs.msg import PoseStamped
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from soft_dosmc_ros.nodes.common import SENSOR_QOS

        self.listener, self.scenario = listener, scenario
        arm = scenario.arm
        self.arm = arm
        self.ctl = list(scenario.controlled.coordinate_names)
        self.pose_topics = [f"/vrpn_mocap/{seg.rigid_body}/pose" for seg in arm.segments]
        self.mocap = fe.QosPublisher(listener, SENSOR_QOS)
        listener.wait_for_subscribers("/clock", Clock, count=len(CHAIN), timeout=30.0)
        listener.wait_for_subscribers(REF, JointState, timeout=30.0)
        for topic in self.pose_topics:
            listener.wait_for_subscribers(topic, PoseStamped, qos=SENSOR_QOS, timeout=30.0)
        for topic in (JS, DHAT, U, TAU):
            listener.wait_for_publishers(topic, JointState, timeout=30.0)
        listener.wait_for_publishers(CMD, Float64MultiArray, timeout=30.0)
        self.valid: set[int] = set()

    def pose_q(self, k: int) -> np.ndarray:
        return np.array([0.05, -0.1, -0.2, 0.15]) + 0.02 * np.sin(0.3 * k + np.arange(4))

    def publish_frame(self, k: int, stamp: int, clock: bool = True):
        """The clock tick (``clock``), reference and poses of tick ``k`` at ``stamp``;
        returns whether it was answered."""
        listener = self.listener
        self.valid.add(stamp)
        since = listener.count(CMD)
        if clock:
            listener.publish("/clock", valid_clock(stamp))
        ref = {"position": np.array([-0.3, -0.3]) + 0.01 * (k % 20),
               "velocity": np.zeros(2), "effort": np.zeros(2)}
        listener.publish(REF, fe.joint_message(self.ctl, stamp, ref))
        poses = self.arm.mocap_from_tip_frames(self.arm.forward_kinematics(self.pose_q(k)))
        for i in reversed(range(len(self.pose_topics))):
            self.mocap.publish(self.pose_topics[i], fe.pose_message(poses[i], stamp))

        def answered() -> bool:
            return (any(fe.stamp_ns(m) == stamp for m in listener.messages(TAU)[-5:])
                    and listener.count(CMD) > since)
        return answered

    def check_outputs(self, result: ClockResult, p_max: np.ndarray) -> None:
        from soft_dosmc_ros.nodes.common.rejects import MAX_ABS

        listener = self.listener
        for topic, fields in ((JS, ("position", "velocity")), (DHAT, ("velocity", "effort")),
                              (U, ("velocity", "effort")), (TAU, ("effort",))):
            for msg in listener.messages(topic):
                if fe.stamp_ns(msg) not in self.valid:
                    result.violations.append(f"{topic}: stamp {fe.stamp_ns(msg)} never sent")
                values = np.concatenate([np.asarray(getattr(msg, f), dtype=float)
                                         for f in fields])
                fe.check_finite(result, topic, values, -MAX_ABS, MAX_ABS)
        for msg in listener.messages(CMD):
            data = np.asarray(msg.data, dtype=float)
            if data.shape != p_max.shape or not np.isfinite(data).all() \
                    or (data < 0.0).any() or (data > p_max + 1e-6).any():
                result.violations.append(f"{CMD}: {data.tolist()}")


def p_max_of(arm) -> np.ndarray:
    return np.concatenate([np.asarray(seg.chambers.p_max_pa, dtype=float) for seg in arm.segments
                           if getattr(seg, "chambers", None) is not None])


def chain_status(listener, nodes=CHAIN, timeout: float = 10.0) -> dict:
    """node -> its next ``/diagnostics`` values (each waited for up to ``timeout``)."""
    from diagnostic_msgs.msg import DiagnosticArray

    listener.subscribe("/diagnostics", DiagnosticArray)
    return {node: fe.node_status(listener, node, lambda values: True, timeout=timeout)
            for node in nodes}


def chain_campaign(listener, alive, scenario, examples: int, seed: int,
                   frames: int) -> ClockResult:
    """The campaign (module docstring); ``alive()`` tells whether the chain's processes are
    all still running."""
    schedule = fe.draw(clock_defects(), examples, seed)
    chain = Chain(listener, scenario)
    result = ClockResult()
    start = time.monotonic()

    def publish_bad(defect, last, _next):
        listener.publish("/clock", bad_clock(defect, last))
        result.sent[defect[0]] += 1
        time.sleep(0.002)

    # the round loop of every input campaign (warm-up, then bad messages before each tick)
    fe.drive(result, schedule, frames, publish_bad, chain.publish_frame)
    result.elapsed_s = time.monotonic() - start
    result.last_ns = max(chain.valid)
    chain.check_outputs(result, p_max_of(scenario.arm))
    result.diagnostics = chain_status(listener)
    result.alive = alive()
    return result

