"""Fuzzing recorder_node (issue 13, section 2): the messages it records, wrong in every way a
graph can make them, and the check that the bag holds exactly what was on the wire. Shared by
``test_fuzz_recorder.py`` (CI) and ``benchmarks/fuzz_inputs.py --recorder``. Not a test module.

The recorder does not decode what it records (``raw=True``), so nothing a message says can be
"bad" to it; what the campaign sends is what a faulty graph publishes on the recorded topics:
NaN (several payloads, signalling and negative ones too), +-inf, 1e300, empty arrays, arrays
of 10^4 to 10^5 values, odd header stamps (0, backward, negative, the int32 limit), odd names
and frame ids (empty, long, non-ASCII), a zero quaternion, and bursts of up to 200 messages
back to back, all interleaved with a valid stream (one joint state and one pressure command
per round). Everything goes out reliable with a writer history deep enough for the longest
burst, so the recorder receives every message and the count is exact. With ``sim_time`` the
recorder runs with ``use_sim_time`` (as ``run_sim.sh --lockstep --record`` runs it), records
``/clock`` too, and bad clocks (``fuzz_clock.clock_defects``) are published between the valid
ticks: its receive times then follow that clock, so the bag's receive-time order is not the
arrival order, and the per-topic comparison is of the multiset of messages.

Checked: the recorder stays up, exits 0 on SIGINT, ``soft-dosmc bag-info`` reads the bag and
counts every topic as sent, and for every topic our reader returns the bytes serialized at
the wire (a raw reader of the test's own), bit for bit, in publication order (wall clock),
and decodes them to the published floats, bit for bit (NaN payloads included).
"""
from __future__ import annotations

import math
import struct
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

import fuzz_clock as fcl
import fuzz_engine as fe

NS = fe.NS
JS, CMD, POSE = "/soft_arm/joint_states", "/soft_arm/pressure_command", "/vrpn_mocap/seg2_tip/pose"
TOPICS = (JS, CMD, POSE)
#: NaN bit patterns: quiet, negative quiet, signalling, a payload
NANS = (0x7FF8000000000000, 0xFFF8000000000000, 0x7FF0000000000001, 0x7FF80000DEADBEEF)
BURST_MAX = 200
WRITER_DEPTH = 5000
#: messages the recorder may be behind on a topic before the campaign waits for it
BACKLOG_MAX = 500


def _bits(x: int) -> float:
    return struct.unpack("<d", struct.pack("<Q", x))[0]


def recorder_defects():
    """Strategy of one bad message (or burst): ``(topic key, class, params)``."""
    from hypothesis import strategies as st

    value = st.one_of(st.sampled_from(NANS).map(_bits), st.sampled_from((math.inf, -math.inf)),
                      st.sampled_from((1e300, -1e300, 5e-324, -0.0)),
                      st.floats(allow_nan=False, allow_infinity=False))
    values = st.lists(value, min_size=0, max_size=12)
    text = st.text(max_size=40)
    stamp = st.one_of(st.just(0), st.integers(0, 50 * NS), st.integers(-2**31, -1).map(
        lambda s: s * NS), st.just(fcl.INT32_MAX * NS + NS - 1))
    return st.one_of(
        st.tuples(st.just("joint_states"), st.just("values"),
                  st.tuples(values, values, values, st.lists(text, max_size=12), stamp, text)),
        st.tuples(st.just("joint_states"), st.just("huge"),
                  st.tuples(st.integers(10_000, 100_000), st.integers(0, 2**32))),
        st.tuples(st.just("pressure_command"), st.just("values"), st.tuples(values, text)),
        st.tuples(st.just("pressure_command"), st.just("empty"), st.just(())),
        st.tuples(st.just("pressure_command"), st.just("huge"),
                  st.tuples(st.integers(10_000, 100_000), st.integers(0, 2**32))),
        st.tuples(st.just("pose"), st.just("values"),
                  st.tuples(st.lists(value, min_size=7, max_size=7), stamp, text)),
        st.tuples(st.just("pose"), st.just("zero_quaternion"), st.tuples(stamp)),
        st.tuples(st.sampled_from(("joint_states", "pressure_command")), st.just("burst"),
                  st.tuples(st.integers(10, BURST_MAX))))


def _stamp(msg, ns: int) -> None:
    """Header stamp from signed ns (a negative ``sec`` is a legal int32)."""
    sec, nanosec = divmod(ns, NS)
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(sec), int(nanosec)


def _huge(n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    data = rng.normal(0.0, 1e3, n)
    data[rng.integers(0, n, 8)] = [_bits(NANS[i % 4]) if i < 4 else (math.inf, -math.inf,
                                                                      1e300, -1e300)[i - 4]
                                   for i in range(8)]
    return data.tolist()


def bad_messages(item) -> list:
    """``[(topic, message), ...]`` of one schedule item."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    key, kind, p = item
    if kind == "burst":
        return [valid_message(key, 10_000 + i) for i in range(p[0])]
    if key == "joint_states":
        msg = JointState()
        if kind == "huge":
            msg.position = _huge(*p)
            msg.name = ["q"] * 3
        else:
            position, velocity, effort, names, stamp, frame = p
            msg.position, msg.velocity, msg.effort, msg.name = position, velocity, effort, names
            _stamp(msg, stamp)
            msg.header.frame_id = frame
        return [(JS, msg)]
    if key == "pressure_command":
        msg = Float64MultiArray()
        if kind == "huge":
            msg.data = _huge(*p)
        elif kind == "values":
            msg.data = p[0]
            msg.layout.dim = [MultiArrayDimension(label=p[1], size=len(p[0]), stride=1)]
        return [(CMD, msg)]
    msg = PoseStamped()
    if kind == "zero_quaternion":
        _stamp(msg, p[0])
        msg.pose.orientation.w = 0.0
    else:
        v, stamp, frame = p
        pos, q = msg.pose.position, msg.pose.orientation
        pos.x, pos.y, pos.z, q.x, q.y, q.z, q.w = v
        _stamp(msg, stamp)
        msg.header.frame_id = frame
    return [(POSE, msg)]


def valid_message(key: str, k: int):
    """The valid stream's message ``k`` of ``key`` (``joint_states`` or ``pressure_command``)."""
    from std_msgs.msg import Float64MultiArray

    if key == "joint_states":
        state = fe.joint_message(["seg2_dx", "seg2_dy"], fe.T0_NS + k * fe.PERIOD_NS,
                                 {"position": 0.1 * np.sin(0.1 * k + np.arange(2)),
                                  "velocity": 0.2 * np.cos(0.1 * k + np.arange(2))})
        return JS, state
    return CMD, Float64MultiArray(data=[1e4 * (1.0 + math.sin(0.1 * k + i)) for i in range(4)])


@dataclass
class RecorderResult:
    node: str = "recorder_node"
    sent: Counter = field(default_factory=Counter)          # "topic:class" -> messages
    published: dict = field(default_factory=dict)           # topic -> [message]
    wire: dict = field(default_factory=dict)                # topic -> [bytes the test got]
    frames: int = 0
    answered: int = 0                                       # valid frames in the bag
    counted: dict = field(default_factory=dict)             # recorder's <topic>.messages
    bag_counts: dict = field(default_factory=dict)          # bag-info's per topic
    problems: list = field(default_factory=list)
    files: int = 0
    paced: int = 0                                          # waits for the recorder
    exit_code: int | None = None
    elapsed_s: float = 0.0

    @property
    def answered_ratio(self) -> float:
        return self.answered / self.frames if self.frames else 0.0


def recorder_params(output, sim_time: bool) -> dict:
    topics = list(TOPICS) + (["/clock"] if sim_time else [])
    section = {"output": str(output), "topics": topics, "discover_period_s": 0.05}
    params = {"recorder": section}
    if sim_time:
        params["use_sim_time"] = True
    return {"recorder_node": {"ros__parameters": params}}


def recorder_campaign(listener, proc, output, examples: int, seed: int, frames: int,
                      sim_time: bool = False) -> RecorderResult:
    """Publish, stop the recorder (SIGINT) and compare its bag (module docstring)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    # Deep histories: a sample dropped from the writer's before every reader acknowledged it
    # would be lost to the recorder too (reliable volatile writers keep only unacknowledged
    # samples, so the depth costs nothing once they are); and each round waits for the test's
    # own reader below, so at most a round's messages are ever outstanding.
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=WRITER_DEPTH,
                     reliability=ReliabilityPolicy.RELIABLE)
    result = RecorderResult()
    types = {JS: JointState, CMD: Float64MultiArray, POSE: PoseStamped, "/clock": Clock}
    recorded = list(TOPICS) + (["/clock"] if sim_time else [])
    for topic in recorded:
        listener.publisher(topic, types[topic], qos=qos)
        wire_reader(listener, result, topic, types[topic], qos)
    listener.subscribe("/diagnostics", DiagnosticArray)

    def subscribed(values):
        return all(f"{topic}.messages" in values for topic in recorded)

    # the recorder subscribes once it sees a publisher (and follows its QoS)
    fe.node_status(listener, result.node, subscribed, timeout=20.0)
    for topic in recorded:          # the recorder and the test's own raw reader
        listener.wait_for_subscribers(topic, types[topic], qos=qos, count=2, timeout=20.0)
    result.published = {topic: [] for topic in recorded}

    def send(topic, msg):
        listener.publish(topic, msg, qos=qos)
        result.published[topic].append(msg)

    schedule = fe.draw(recorder_defects(), examples, seed)
    if sim_time:            # as many bad clocks again, spread over the same rounds
        clocks = fe.draw(fcl.clock_defects(), examples, seed + 2)
        schedule = [item for pair in zip(schedule, clocks) for item in
                    (pair[0], ("clock", "clock", pair[1]))]
    start = time.monotonic()
    valid_js, last_tick = [], fe.T0_NS
    for k, bad in enumerate(fe.rounds(schedule, frames)):
        if sim_time:
            last_tick = fe.T0_NS + k * fe.PERIOD_NS
            send("/clock", fcl.valid_clock(last_tick))
        for item in bad:
            if item[0] == "clock":
                result.sent[f"/clock:{item[2][0]}"] += 1
                send("/clock", fcl.bad_clock(item[2], last_tick))
                continue
            for topic, msg in bad_messages(item):
                result.sent[f"{topic}:{item[1]}"] += 1
                send(topic, msg)
        for key in ("joint_states", "pressure_command"):
            topic, msg = valid_message(key, k)
            send(topic, msg)
            if topic == JS:
                valid_js.append(float_bits(msg))
        result.frames += 1
        fe.wait_for(lambda: all(len(result.wire[t]) >= len(result.published[t])
                                for t in recorded), 10.0)
        keep_within_queue(listener, result, recorded)

    def all_recorded(values):
        result.counted = {t: int(values.get(f"{t}.messages", -1)) for t in recorded}
        return all(result.counted[t] == len(result.published[t]) for t in recorded)

    fe.node_status(listener, result.node, all_recorded, timeout=60.0)
    fe.wait_for(lambda: all(len(result.wire[t]) >= len(result.published[t]) for t in recorded),
                30.0)
    result.elapsed_s = time.monotonic() - start
    for topic in recorded:
        if result.counted.get(topic) != len(result.published[topic]):
            result.problems.append(f"{topic}: recorder counted {result.counted.get(topic)}, "
                                   f"{len(result.published[topic])} sent")
    if not proc.alive():
        result.problems.append("recorder_node died")
    import signal
    result.exit_code = proc.stop(signal.SIGINT, timeout=30.0)
    if result.exit_code != 0:
        result.problems.append(f"recorder_node exit {result.exit_code}")
    compare_bag(result, output, recorded, ordered=not sim_time, valid_js=valid_js)
    return result


def keep_within_queue(listener, result: RecorderResult, recorded) -> None:
    """Pace the campaign to the recorder: once it may be more than ``BACKLOG_MAX`` messages
    behind on a topic (by its last ``/diagnostics`` count), wait (up to 60 s) until it is
    within ``BURST_MAX``. Its subscriptions are KEEP_LAST ``recorder.queue_depth`` (1000):
    a recorder further behind than that loses the oldest by design, which no pacing-free
    burst of a test may provoke if the count is to be exact."""
    def behind(values) -> dict:
        return {t: len(result.published[t]) - int(values.get(f"{t}.messages", 0))
                for t in recorded}

    last = latest_status(listener, result.node)
    if max(behind(last).values()) <= BACKLOG_MAX:
        return
    result.paced += 1
    fe.node_status(listener, result.node, lambda v: max(behind(v).values()) <= BURST_MAX,
                   timeout=60.0)


def latest_status(listener, node: str) -> dict:
    """The values of the newest ``/diagnostics`` status of ``node`` received so far."""
    for msg in reversed(listener.messages("/diagnostics")):
        for status in msg.status:
            if status.name.endswith(node):
                return {kv.key: kv.value for kv in status.values}
    return {}


def wire_reader(listener, result: RecorderResult, topic: str, msg_type, qos) -> None:
    """A raw subscription of the test's own: the bytes on the wire (the publisher's CDR,
    its padding bytes included, which no second serialization reproduces)."""
    received = result.wire.setdefault(topic, [])
    listener.node.create_subscription(msg_type, topic, received.append, qos, raw=True)


def float_bits(msg) -> tuple:
    """The float arrays of a message, as bytes (NaN payloads kept): the comparison key."""
    if hasattr(msg, "position"):                            # JointState
        arrays = (msg.position, msg.velocity, msg.effort)
    elif hasattr(msg, "data"):                              # Float64MultiArray
        arrays = (msg.data,)
    elif hasattr(msg, "pose"):                              # PoseStamped
        p, q = msg.pose.position, msg.pose.orientation
        arrays = ((p.x, p.y, p.z, q.x, q.y, q.z, q.w),)
    else:                                                   # Clock
        return (msg.clock.sec, msg.clock.nanosec)
    return tuple(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in arrays)


def compare_bag(result: RecorderResult, output, recorded, ordered: bool, valid_js) -> None:
    """bag-info's counts, our reader's bytes against the wire's, and its decoded floats
    against the published ones, bit for bit."""
    import contextlib
    import io

    from soft_dosmc_ros.bags import bag_info, open_bag
    from soft_dosmc_ros.cli.main import main as cli

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli(["bag-info", str(output)])
    if code != 0:
        result.problems.append(f"soft-dosmc bag-info exit {code}: {out.getvalue()[-500:]}")
    info = bag_info(output)
    result.bag_counts = {t["name"]: t["count"] for t in info["topics"]}
    if not info["clean"]:
        result.problems.append(f"bag not closed cleanly: {info['warnings']}")

    def same(got, sent) -> bool:
        return got == sent if ordered else Counter(got) == Counter(sent)

    with open_bag(output) as bag:
        result.files = len(bag._mcap_files)          # noqa: SLF001 - split files, for the table
        for topic in recorded:
            sent, wire = result.published[topic], result.wire[topic]
            if result.bag_counts.get(topic) != len(sent):
                result.problems.append(f"{topic}: bag-info counts "
                                       f"{result.bag_counts.get(topic)}, {len(sent)} sent")
            if len(wire) != len(sent):
                result.problems.append(f"{topic}: the test's reader got {len(wire)} of "
                                       f"{len(sent)}")
            stored = [m.data for m in bag.messages(topic)]
            if not same(stored, wire):
                result.problems.append(f"{topic}: stored bytes differ from the wire's "
                                       f"({len(stored)} stored, {len(wire)} received)")
            decoded = [float_bits(msg) for _raw, msg in bag.decoded(topic)]
            if not same(decoded, [float_bits(m) for m in sent]):
                result.problems.append(f"{topic}: decoded values differ from the published")
            if topic == JS:
                result.answered = sum(1 for key in valid_js if key in set(decoded))
