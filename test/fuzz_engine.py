"""The engine of the input-fuzzing campaign (issue 13, section 2): Hypothesis schedules of
bad messages, the messages themselves, and the loop that drives one node over real DDS and
checks its outputs and reject counts. The campaign of each node is in ``fuzz_campaign.py``,
which describes how a campaign runs. Not a test module.
"""
from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

NS = 1_000_000_000
PERIOD_NS = 10_000_000
#: stamps of the valid stream start here (well before the wall clock: never "future")
T0_NS = 50 * NS
#: builtin_interfaces/Time.sec is int32: the farthest future a stamp can say
MAX_SEC = 2**31 - 1
ANSWER_TIMEOUT_S = 3.0
STAMP_CLASSES = ("stamp_zero", "stamp_backward", "stamp_duplicate", "stamp_future")


# --------------------------------------------------------------------------------------------
# schedules


def draw(strategy, examples: int, seed: int) -> list:
    """``examples`` values of ``strategy``, the same ones for the same seed (Hypothesis
    ``@seed``, generation phase only, no example database). Each value is drawn beside a
    salt that is thrown away: Hypothesis does not repeat an example, so without it the classes
    with few distinct values (a repeated name: one per coordinate) would be drawn once each
    and the large ones (floats) would fill the schedule."""
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis import strategies as st

    out: list = []

    @settings(max_examples=examples, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @hseed(seed)
    @given(st.tuples(strategy, st.integers(0, 2**62)))
    def collect(value):
        out.append(value[0])

    collect()
    return out


def joint_defects(n: int, need: Sequence[str], optional: Sequence[str] = (),
                  stamps: bool = True):
    """Strategy of one bad ``JointState``: ``(kind, *params)``."""
    from hypothesis import strategies as st

    fields = st.sampled_from(tuple(need) + tuple(optional))
    index = st.integers(0, n - 1)
    huge = st.floats(min_value=1.0001e6, max_value=1e308) | st.floats(
        min_value=-1e308, max_value=-1.0001e6)
    kinds = [
        st.tuples(st.just("non_finite"), fields, index, st.sampled_from((math.nan, math.inf,
                                                                         -math.inf))),
        st.tuples(st.just("out_of_range"), fields, index, huge),
        st.tuples(st.just("wrong_length"), fields,
                  st.integers(1, n + 3).filter(lambda k: k != n)),
        st.tuples(st.just("missing_name"), index, st.text("abcxyz_", min_size=1, max_size=6)),
        st.tuples(st.just("duplicate_name"), index),
        st.tuples(st.just("missing_field"), st.sampled_from(tuple(need))),
    ]
    if stamps:
        kinds += stamp_defects()
    return st.one_of(*kinds)


def stamp_defects():
    from hypothesis import strategies as st

    return [st.tuples(st.just("stamp_zero")),
            st.tuples(st.just("stamp_backward"), st.integers(1, 10**12)),
            st.tuples(st.just("stamp_duplicate")),
            st.tuples(st.just("stamp_future"), st.floats(min_value=2.0, max_value=3e8))]


#: the frame of the mocap world the campaigns give ik_node (``mocap.frame_id``)
MOCAP_FRAME = "world"


def pose_defects():
    """Strategy of one bad mocap pose: ``(kind, *params)``; ``wrong_frame`` names a frame
    other than :data:`MOCAP_FRAME` (empty included)."""
    from hypothesis import strategies as st

    axis = st.integers(0, 2)
    huge = st.floats(min_value=1.0001e6, max_value=1e308) | st.floats(
        min_value=-1e308, max_value=-1.0001e6)
    return st.one_of(
        st.tuples(st.just("non_finite"), axis, st.sampled_from((math.nan, math.inf, -math.inf))),
        st.tuples(st.just("out_of_range"), axis, huge),
        st.tuples(st.just("bad_quaternion"), st.sampled_from(("zero", "nan", "inf")),
                  st.integers(0, 3)),
        st.tuples(st.just("wrong_frame"), st.sampled_from(("", "map", "/map", "odom",
                                                           "world_", "bogus frame"))),
        *stamp_defects())


def valid_forms(names_shuffle: bool = True,
                frames: Sequence[str] = ("", "world", "map", "bogus frame")):
    """Strategy of the form of one valid frame: (permutation seed, extra name, frame_id,
    quaternion scale). ``frames``: the frame_ids the input accepts (joint states: any; mocap
    poses: the mocap world's, with or without a leading ``/``)."""
    from hypothesis import strategies as st

    return st.tuples(st.integers(0, 2**16) if names_shuffle else st.just(0), st.booleans(),
                     st.sampled_from(tuple(frames)),
                     st.floats(min_value=1e-3, max_value=1e3))


def stamp_for(defect, last_ns: int, next_ns: int) -> int:
    """The stamp of a bad message: the defect's own for the stamp classes, else between the
    last and the next valid stamp (so the content check alone decides)."""
    kind = defect[0]
    if kind == "stamp_zero":
        return 0
    if kind == "stamp_backward":
        return max(0, last_ns - defect[1])
    if kind == "stamp_duplicate":
        return last_ns
    if kind == "stamp_future":
        return min(time.time_ns() + int(defect[1] * NS), MAX_SEC * NS)
    return (last_ns + next_ns) // 2


def expected_reason(defect, stamp_rule: str) -> Optional[str]:
    """The reason a node must count ``defect`` under; None when the input tolerates it.
    ``stamp_rule``: ``ordered`` (stamps must advance and not lead the clock), ``future``
    (only leading the clock is rejected), ``none`` (stamps unchecked), ``command`` (a
    pressure command: no stamp; out of range is clamped by the consumer, not rejected)."""
    kind = defect[0]
    if stamp_rule == "command" and kind == "out_of_range":
        return None
    if kind == "stamp_future":
        return "stamp_future" if stamp_rule in ("ordered", "future") else None
    if kind in STAMP_CLASSES:
        return "stamp_not_advancing" if stamp_rule == "ordered" else None
    return kind


# --------------------------------------------------------------------------------------------
# messages


def joint_message(names: Sequence[str], stamp_ns: int, fields: dict, form=None, defect=None):
    """A ``JointState`` of ``fields`` (name -> (n,) array) in ``names`` order, shaped by a
    valid ``form`` or broken by ``defect``."""
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes.conversions import ns_to_stamp

    names = list(names)
    values = {k: [float(x) for x in v] for k, v in fields.items()}
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    if form is not None:
        perm_seed, extra, frame_id, _scale = form
        order = list(np.random.default_rng(perm_seed).permutation(len(names)))
        names = [names[i] for i in order]
        values = {k: [v[i] for i in order] for k, v in values.items()}
        if extra:
            names.append("unknown_joint")
            values = {k: v + [0.0] for k, v in values.items()}
        msg.header.frame_id = frame_id
    if defect is not None:
        kind = defect[0]
        if kind in ("non_finite", "out_of_range"):
            _, f, i, x = defect
            values[f][i] = x
        elif kind == "wrong_length":
            _, f, k = defect
            values[f] = (values[f] * 4)[:k]
        elif kind == "missing_name":
            names[defect[1]] = "unknown_" + defect[2]
        elif kind == "duplicate_name":
            names.append(names[defect[1]])
            values = {k: v + [v[defect[1]]] for k, v in values.items()}
        elif kind == "missing_field":
            values[defect[1]] = []
    msg.name = names
    for k, v in values.items():
        setattr(msg, k, v)
    return msg


def pose_message(matrix: np.ndarray, stamp_ns: int, form=None, defect=None):
    from geometry_msgs.msg import PoseStamped
    from soft_dosmc_ros.nodes.conversions import matrix_to_pose, ns_to_stamp

    msg = PoseStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = MOCAP_FRAME
    matrix_to_pose(matrix, out=msg.pose)
    q, p = msg.pose.orientation, msg.pose.position
    if form is not None:
        msg.header.frame_id = form[2]
        scale = form[3]
        q.x, q.y, q.z, q.w = q.x * scale, q.y * scale, q.z * scale, q.w * scale
    if defect is not None:
        kind = defect[0]
        if kind in ("non_finite", "out_of_range"):
            setattr(p, "xyz"[defect[1]], defect[2])
        elif kind == "bad_quaternion":
            how, i = defect[1], defect[2]
            if how == "zero":
                q.x = q.y = q.z = q.w = 0.0
            else:
                setattr(q, "xyzw"[i], math.nan if how == "nan" else math.inf)
        elif kind == "wrong_frame":
            msg.header.frame_id = defect[1]
    return msg


def transform_message(pose_msg):
    """The same pose as a ``TransformStamped`` (``mocap.input: transform``)."""
    from geometry_msgs.msg import TransformStamped

    msg = TransformStamped()
    msg.header = pose_msg.header
    msg.child_frame_id = "body"
    p, q = pose_msg.pose.position, pose_msg.pose.orientation
    t = msg.transform
    t.translation.x, t.translation.y, t.translation.z = p.x, p.y, p.z
    t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = q.x, q.y, q.z, q.w
    return msg


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


# --------------------------------------------------------------------------------------------
# running


@dataclass
class Result:
    node: str
    sent: Counter = field(default_factory=Counter)          # "input:class" -> messages
    expected: Counter = field(default_factory=Counter)      # "rejects.input.reason" -> count
    counted: dict = field(default_factory=dict)             # the node's rejects.* at the end
    diagnostics: dict = field(default_factory=dict)         # its whole last status
    frames: int = 0
    answered: int = 0
    violations: list = field(default_factory=list)          # bad outputs (text)
    alive: bool = True
    #: messages the node's reader never handed over (its KEEP_LAST queue overflowed while it
    #: was busy: the plant's 100 Hz tick), known from the node's own count of arrivals
    undelivered: int = 0

    @property
    def answered_ratio(self) -> float:
        return self.answered / self.frames if self.frames else 0.0

    def missing_counts(self, tolerance: float = 0.0) -> dict:
        """``key -> (expected, counted)`` where the node counted fewer than expected minus
        ``tolerance`` (a fraction), or more than expected; the shortfalls together may not
        exceed ``undelivered`` either."""
        out = {}
        short = 0
        for key, n in self.expected.items():
            got = int(self.counted.get(key, 0))
            if got > n or got < n - math.floor(tolerance * n) - self.undelivered:
                out[key] = (n, got)
            short += max(0, n - got)
        if self.undelivered and short > self.undelivered:
            out["undelivered"] = (self.undelivered, short)
        for key, got in self.counted.items():
            if key not in self.expected and int(got):
                out[key] = (0, int(got))
        return out


def rounds(schedule: list, frames: int) -> list[list]:
    """The schedule split over ``frames`` rounds, as evenly as it goes."""
    out: list[list] = [[] for _ in range(frames)]
    for i, item in enumerate(schedule):
        out[i * frames // max(len(schedule), 1)].append(item)
    return out


def node_status(listener, node_name: str, predicate: Callable[[dict], bool],
                timeout: float = 10.0) -> dict:
    """Values of the first ``/diagnostics`` status of ``node_name`` satisfying ``predicate``
    (the last one seen if none does before ``timeout``)."""
    from diagnostic_msgs.msg import DiagnosticArray

    last: dict = {}

    def match(msg):
        for status in msg.status:
            if status.name.endswith(node_name):
                last.clear()
                last.update({kv.key: kv.value for kv in status.values})
                return predicate(last)
        return False

    try:
        listener.wait_for("/diagnostics", DiagnosticArray, match, timeout=timeout,
                          since=max(0, listener.count("/diagnostics") - 1))
    except TimeoutError:
        pass
    return dict(last)


def finish(result: Result, listener, proc, tolerance: float = 0.0) -> Result:
    """Wait (up to 10 s) until the node's diagnostics count what was sent, then record."""
    expected = dict(result.expected)

    def counted(values):
        rejects = {k: v for k, v in values.items() if k.startswith("rejects.")}
        result.counted = rejects
        return not result.missing_counts(tolerance)

    listener.subscribe("/diagnostics", diagnostics_type())
    values = node_status(listener, result.node, counted)
    result.diagnostics = values
    result.counted = {k: int(v) for k, v in values.items() if k.startswith("rejects.")}
    result.expected = Counter(expected)
    result.alive = proc.alive()
    return result


def diagnostics_type():
    from diagnostic_msgs.msg import DiagnosticArray
    return DiagnosticArray


def check_finite(result: Result, what: str, values, low: float = -math.inf,
                 high: float = math.inf) -> None:
    array = np.asarray(values, dtype=float)
    if not np.isfinite(array).all() or (array.size and (array.min() < low or array.max() > high)):
        result.violations.append(f"{what}: {array.tolist()}")


def drive(result: Result, schedule: list, frames: int, publish_bad: Callable,
          publish_valid: Callable[[int, int], Callable[[], bool]], warmup_tries: int = 50) -> None:
    """The round loop. ``publish_valid(k, stamp)`` sends valid frame k and returns a
    function telling whether it was answered; ``publish_bad(item, last_ns, next_ns)`` sends
    one bad message."""
    stamp = T0_NS
    for _ in range(warmup_tries):                 # discovery: the first answer, not counted
        answered = publish_valid(-1, stamp)
        if wait_for(answered, 1.0):
            break
        stamp += PERIOD_NS
    else:
        raise AssertionError(f"{result.node}: no answer to a valid frame in {warmup_tries} tries")
    last = stamp
    for k, bad in enumerate(rounds(schedule, frames)):
        nxt = last + PERIOD_NS
        for item in bad:
            publish_bad(item, last, nxt)
        answered = publish_valid(k, nxt)
        result.frames += 1
        if wait_for(answered, ANSWER_TIMEOUT_S):
            result.answered += 1
        last = nxt


def wait_for(condition: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.002)
    return True


class QosPublisher:
    """``publish(topic, msg)`` of a listener with a fixed QoS."""

    def __init__(self, listener, qos) -> None:
        self._listener, self._qos = listener, qos

    def publish(self, topic, msg) -> None:
        self._listener.publish(topic, msg, qos=self._qos)
