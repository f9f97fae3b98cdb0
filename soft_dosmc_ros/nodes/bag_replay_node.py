"""Replay a rosbag2 bag onto the ROS graph with its recorded timing (a small ``ros2 bag play``).

The recorded CDR bytes are published as they are (``Publisher.publish(bytes)``, which rclpy
7.1 turns into ``publish_raw``): no decoding, no re-encoding, so a replayed message is byte for
byte the recorded one. Each topic keeps its recorded QoS: best effort when the bag says the
topic was offered best effort (mocap), reliable otherwise; always volatile.

Timing: a dedicated thread walks the bag in receive-time order and publishes message ``k`` at
``t0 + (recv_ns[k] - start_ns) / rate`` on the steady clock (``time.monotonic_ns``). It waits
with ``threading.Event.wait(timeout)``, which the shutdown path sets, so SIGINT/SIGTERM stop a
replay within a few milliseconds; the executor thread is never blocked. A message that is
already late is published at once (the replay catches up, nothing is skipped); the lateness is
reported as the lag. The next message is read from the bag before the wait, so reading costs no
timing.

``replay.publish_clock`` publishes ``rosgraph_msgs/Clock`` (reliable, which a best-effort
``/clock`` subscription such as rclpy's time source also accepts): every
``1 / replay.clock_rate_hz`` of wall time with the bag time interpolated between messages
(never ahead of the next message), or, with ``replay.clock_rate_hz: 0.0``, one Clock carrying
each message's receive time right before that message. A last Clock with the final message's
time is published when a pass ends.

Flow control (``replay.answer_topic`` set, e.g. ``/soft_arm/pressure_command``): the replay
becomes a lockstep driver, like the lockstep plant. Messages of ``replay.frame_topics`` (default:
every replayed topic) are grouped into frames by their header stamp, read from the CDR bytes
(those types must start with a ``std_msgs/Header``). Once every frame topic has been published
with the same stamp, the frame is complete and the replay publishes nothing more until a message
arrives on the answer topic (the first one after the frame answers it, as in the lockstep plant:
the pressure command has no header) or ``replay.answer_timeout_s`` (steady clock) has passed,
which is logged and counted (``unanswered``). An incomplete frame (a body dropped by the mocap)
expects no answer: the chain skips it. The time spent waiting for answers pauses the schedule,
so ``replay.rate`` still caps the speed (1000 = as fast as the chain answers) and the lag counts
only real lateness; ``/clock`` (when published) carries each message's receive time right
before it (``clock_rate_hz`` is not used) and so does not advance while the replay waits. Each
frame then reaches the chain alone: no catch-up bursts, no best-effort losses, no reordering of
one tick's messages with the next tick's, so a replay is deterministic and equals the offline
replay (``soft-dosmc replay``) to rounding.

Start: the publishers are created at construction; with ``replay.min_subscribers > 0`` the
replay waits until every replayed topic (and ``/clock`` when published) has that many matched
subscriptions, at most ``replay.wait_for_subscribers_s`` (then it warns and starts), and then
``replay.start_delay_s`` more. With ``replay.confirm_matched`` it also waits (within the same
``wait_for_subscribers_s``) until every link on the replayed topics, ``/clock``, the answer
topic and ``replay.confirm_topics`` (``/topic`` or ``/topic:N``, at least N subscriptions) is
matched at both ends, as the nodes of the graph report in their diagnostics
(``common.MatchGate``): a publisher's own subscription count says only that the writer has
matched, and a first frame written before the reader has matched too is lost.

End: when the last message of the selection has been published and ``replay.loop`` is false,
the node waits (at most 2 s) until reliable subscribers acknowledged everything, logs
``REPLAY DONE ...`` with the message count and lag statistics, and exits 0. With loop, the
selection starts again (the bag time, and /clock, jump back).

Errors: a missing, corrupt or empty bag, a requested topic that is not in the bag, a message
type that is not importable here, a bad remap: one line naming the bag and topic, exit 2 (the
bag layer's ``BagError`` is a ``ValueError``). Corrupt data found in the middle of a replay is
logged the same way and the process exits 2 too.

Parameters (``bag_replay_node`` section or ``/**``):

    replay.bag                     rosbag2 directory, .mcap or .db3 file (required)
    replay.topics                  topics to replay; empty or unset = all
    replay.remap                   ["from:=to", ...] publish a recorded topic under another name
    replay.rate                    1.0    time scale (2.0 = twice as fast)
    replay.start_offset_s          0.0    skip this much bag time from the first message
    replay.duration_s              0.0    replay this much bag time (0.0 = to the end)
    replay.loop                    false
    replay.publish_clock           false
    replay.clock_rate_hz           100.0  (0.0 = one Clock per message)
    replay.min_subscribers         0      wait for this many subscribers per topic
    replay.wait_for_subscribers_s  5.0    ... but at most this long
    replay.start_delay_s           0.0    then wait this long
    replay.confirm_matched         false  wait until every link is matched at both ends
    replay.confirm_topics          []     ... on these topics too (/topic or /topic:N)
    replay.qos_depth               100    KEEP_LAST depth of the publishers
    replay.answer_topic            ""     flow control: wait for a message here after each frame
    replay.answer_type             std_msgs/msg/Float64MultiArray   type of the answer topic
    replay.frame_topics            []     topics that make up a frame; empty = all replayed
    replay.answer_timeout_s        1.0    longest wait for one answer (steady clock) [s]

Diagnostics (``/diagnostics``): ``state`` (waiting/playing/done), ``bag_time_s`` (from the
selection start), ``progress`` (fraction of the selection's bag time), ``sent`` and
``<topic>.sent``, ``lag_ms``/``max_lag_ms``/``mean_lag_ms`` (behind schedule), ``loops``; with flow control
``frames`` (complete frames sent), ``answers``, ``unanswered`` and ``mean_answer_ms``.

Run: ``python -m soft_dosmc_ros.nodes.bag_replay_node --ros-args -p replay.bag:=/tmp/run1``.
"""
from __future__ import annotations

import struct
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Optional

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from ..bags import BagError, open_bag
from ..bags.errors import bag_error
from ..core.errors import ConfigError
from ..core.params import ParamSpec
from .common import CONTROL_QOS, Diagnostics, MatchGate, SoftArmNode, run_node
from .conversions import ns_to_stamp
from .recorder_node import check_unknown_keys, declare_string_list, message_class

SPECS = (
    ParamSpec("bag", "str", "", "bag to replay (directory, .mcap or .db3)"),
    ParamSpec("rate", "float", 1.0, "time scale", positive=True, high=1000.0),
    ParamSpec("start_offset_s", "float", 0.0, "bag time skipped at the start [s]", low=0.0),
    ParamSpec("duration_s", "float", 0.0, "bag time replayed, 0 = to the end [s]", low=0.0),
    ParamSpec("loop", "bool", False, "start again at the end"),
    ParamSpec("publish_clock", "bool", False, "publish rosgraph_msgs/Clock at the bag times"),
    ParamSpec("clock_rate_hz", "float", 100.0, "Clock rate, 0 = one per message [Hz]",
              low=0.0, high=10000.0),
    ParamSpec("min_subscribers", "int", 0, "subscribers to wait for on every topic", low=0,
              high=1000),
    ParamSpec("wait_for_subscribers_s", "float", 5.0, "longest wait for subscribers [s]",
              low=0.0),
    ParamSpec("start_delay_s", "float", 0.0, "extra wait before the first message [s]",
              low=0.0),
    ParamSpec("confirm_matched", "bool", False,
              "also wait until every link on the replayed and confirm topics is matched at "
              "both ends, as the nodes' diagnostics report it"),
    ParamSpec("qos_depth", "int", 100, "KEEP_LAST depth of the publishers", low=1,
              high=100000),
    ParamSpec("answer_topic", "str", "", "flow control: topic whose message answers a frame"),
    ParamSpec("answer_type", "str", "std_msgs/msg/Float64MultiArray",
              "message type of replay.answer_topic"),
    ParamSpec("answer_timeout_s", "float", 1.0, "flow control: longest wait for an answer [s]",
              positive=True, high=3600.0),
)
LISTS = ("topics", "remap", "frame_topics", "confirm_topics")
ACK_TIMEOUT_S = 2.0

#: exit code of the last replay of this process (corrupt data found mid-replay -> 2)
_RESULT = {"code": 0}


def parse_remap(entries, topics, bag_path) -> dict[str, str]:
    """``["/a:=/b", ...]`` -> ``{"/a": "/b"}``; every source must be a replayed topic."""
    out: dict[str, str] = {}
    for entry in entries:
        source, sep, target = entry.partition(":=")
        source, target = source.strip(), target.strip()
        if not sep or not source or not target:
            raise ConfigError(f"replay.remap: expected 'from:=to', got {entry!r}")
        if source not in topics:
            raise bag_error(bag_path, "replay.remap names a topic that is not replayed "
                                      f"(replayed: {', '.join(sorted(topics))})", topic=source)
        out[source] = target
    targets = [out.get(t, t) for t in topics]
    twice = sorted({t for t in targets if targets.count(t) > 1})
    if twice:
        raise ConfigError(f"replay.remap: several topics would be published on {twice}")
    return out


def header_stamp_ns(data: bytes) -> int:
    """Header stamp (ns) of a serialized message whose first field is a ``std_msgs/Header``.

    CDR starts with a 4-byte encapsulation (representation id, big endian, odd for little
    endian data, then options); the header's ``builtin_interfaces/Time`` follows at offset 4 as
    int32 sec, uint32 nanosec. Reading 8 bytes here costs far less than deserializing."""
    if len(data) < 12:
        raise ValueError(f"{len(data)} bytes: too short for a header stamp")
    sec, nanosec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nanosec


class _FlowControl:
    """Frame bookkeeping and the answer handshake of a flow-controlled replay.

    The replay thread calls :meth:`published` after each message and :meth:`wait_for_answer`
    before the next one; the executor thread calls :meth:`on_answer`."""

    #: incomplete stamps remembered at most (older ones can no longer complete)
    MAX_OPEN_FRAMES = 64

    def __init__(self, frame_topics: list[str], timeout_s: float) -> None:
        self.frame_topics = frozenset(frame_topics)
        self.timeout_ns = int(timeout_s * 1e9)
        self._cond = threading.Condition()
        self.answers = 0                         # answer messages received
        self._open: dict[int, set] = {}          # stamp -> frame topics published with it
        self._baseline: Optional[int] = None     # answers seen before the awaited frame
        self.frames = self.answered = self.unanswered = 0
        self.wait_ns = 0
        self.last_stamp_ns: Optional[int] = None

    def on_answer(self, _msg) -> None:
        with self._cond:
            self.answers += 1
            self._cond.notify_all()

    def published(self, topic: str, data: bytes, answers_before: int) -> None:
        """Account a published message; ``answers_before``: :attr:`answers` read before it was
        published (an answer can only follow the frame's last message)."""
        if topic not in self.frame_topics:
            return
        stamp = header_stamp_ns(data)
        seen = self._open.setdefault(stamp, set())
        seen.add(topic)
        if len(seen) < len(self.frame_topics):
            if len(self._open) > self.MAX_OPEN_FRAMES:
                del self._open[min(self._open)]
            return
        for older in [s for s in self._open if s <= stamp]:
            del self._open[older]
        self.frames += 1
        self.last_stamp_ns = stamp
        self._baseline = answers_before

    @property
    def awaiting(self) -> bool:
        return self._baseline is not None

    def wait_for_answer(self, stop: threading.Event) -> Optional[bool]:
        """Block until the awaited frame is answered: True; timed out: False; nothing awaited:
        None. Returns early (False) when ``stop`` is set."""
        if self._baseline is None:
            return None
        start = time.monotonic_ns()
        deadline = start + self.timeout_ns
        with self._cond:
            while self.answers <= self._baseline and not stop.is_set():
                remaining = deadline - time.monotonic_ns()
                if remaining <= 0:
                    break
                self._cond.wait(min(remaining * 1e-9, 0.05))
            answered = self.answers > self._baseline
        self._baseline = None
        self.wait_ns += time.monotonic_ns() - start
        if answered:
            self.answered += 1
        elif not stop.is_set():
            self.unanswered += 1
        return answered


class _Lag:
    __slots__ = ("last_ns", "max_ns", "sum_ns", "count")

    def __init__(self) -> None:
        self.last_ns = self.max_ns = self.sum_ns = self.count = 0

    def add(self, lag_ns: int) -> None:
        self.last_ns = lag_ns
        if lag_ns > self.max_ns:
            self.max_ns = lag_ns
        self.sum_ns += lag_ns
        self.count += 1

    @property
    def mean_ns(self) -> float:
        return self.sum_ns / self.count if self.count else 0.0


class BagReplayNode(SoftArmNode):
    NODE_NAME = "bag_replay_node"

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", self.NODE_NAME), **kwargs)
        check_unknown_keys(self, "replay", [s.name for s in SPECS] + list(LISTS))
        p = self.declare_specs("replay", SPECS, strict=False)
        self._p = p
        wanted = declare_string_list(self, "replay.topics", "topics to replay; empty = all")
        remap = declare_string_list(self, "replay.remap", "from:=to topic renames")
        self._frame_topics = declare_string_list(self, "replay.frame_topics",
                                                 "flow control: topics of one frame; empty = all")
        if self._frame_topics and not p["answer_topic"]:
            raise ConfigError("replay.frame_topics: set, but flow control is off "
                              "(replay.answer_topic is empty)")
        if not p["bag"]:
            raise ConfigError("replay.bag: a bag path is required")
        self._bag_path = Path(p["bag"]).expanduser()
        self._bag = self._open(self._bag_path)
        try:
            self._setup(wanted, remap)
        except Exception:
            self._bag.close()
            raise
        self._gate: Optional[MatchGate] = None
        confirm = declare_string_list(self, "replay.confirm_topics",
                                      "confirm_matched: more topics, as topic or topic:N "
                                      "(at least N subscriptions)")
        if p["confirm_matched"]:
            self._gate = MatchGate(self, self._gate_requirements(confirm))
        elif confirm:
            raise ConfigError("replay.confirm_topics: set, but replay.confirm_matched is false")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- construction

    def _gate_requirements(self, confirm: list[str]) -> dict[str, int]:
        wanted = self._p["min_subscribers"]
        requirements = {pub.topic_name: wanted for pub in self._all_publishers().values()}
        if self._answer_sub is not None:
            requirements.setdefault(self._answer_sub.topic_name, 0)
        for entry in confirm:
            topic, _, count = entry.partition(":")
            try:
                n = int(count) if count else 0
            except ValueError:
                n = -1
            if not topic.startswith("/") or n < 0:
                raise ConfigError(f"replay.confirm_topics: {entry!r} is not '/topic' or "
                                  "'/topic:N' with N >= 0")
            requirements[topic] = max(n, requirements.get(topic, 0))
        return requirements

    def _open(self, path: Path):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            bag = open_bag(path)
        for text in bag.warnings or tuple(str(w.message) for w in caught):
            self.get_logger().warn(text)
        return bag

    def _setup(self, wanted: list[str], remap_entries: list[str]) -> None:
        bag, p = self._bag, self._p
        for topic in wanted:
            if topic not in bag.topics:
                available = ", ".join(sorted(bag.topics)) or "none"
                raise bag_error(self._bag_path, f"requested topic is not in the bag (topics: "
                                                f"{available})", topic=topic)
        self._topics = sorted(set(wanted)) if wanted else sorted(bag.topics)
        remap = parse_remap(remap_entries, self._topics, self._bag_path)

        self._start_ns = bag.start_ns + int(round(p["start_offset_s"] * 1e9))
        if self._start_ns > bag.end_ns:
            length = (bag.end_ns - bag.start_ns) * 1e-9
            raise ConfigError(f"replay.start_offset_s: {p['start_offset_s']} s is beyond the end "
                              f"of bag {str(self._bag_path)!r} ({length:.3f} s long)")
        self._end_ns: Optional[int] = None
        last = bag.end_ns
        if p["duration_s"] > 0.0:
            self._end_ns = self._start_ns + int(round(p["duration_s"] * 1e9))
            last = min(last, self._end_ns)
        self._span_ns = max(last - self._start_ns, 0)
        self._rate = p["rate"]

        self._pubs: dict[str, Any] = {}
        self._sent: dict[str, int] = {}
        for topic in self._topics:
            info = bag.topics[topic]
            try:
                msg_class = message_class(info.msgtype)
            except (ImportError, AttributeError, ValueError) as error:
                raise bag_error(self._bag_path, f"message type {info.msgtype!r} cannot be "
                                                f"imported here ({error})", topic=topic) from None
            best_effort = info.reliability == "best_effort"
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=p["qos_depth"],
                reliability=(ReliabilityPolicy.BEST_EFFORT if best_effort
                             else ReliabilityPolicy.RELIABLE),
                durability=DurabilityPolicy.VOLATILE)
            name = remap.get(topic, topic)
            self._pubs[topic] = self.create_publisher(msg_class, name, qos)
            self._sent[topic] = 0
            shown = f"{topic} -> {name}" if name != topic else topic
            self.get_logger().info(f"replaying {shown} ({info.msgtype}, "
                                   f"{'best_effort' if best_effort else 'reliable'}, "
                                   f"{info.count} messages in the bag)")
        self._clock_pub = None
        self._clock_period_ns = 0
        if p["publish_clock"]:
            self._clock_pub = self.create_publisher(Clock, "/clock", QoSProfile(
                history=HistoryPolicy.KEEP_LAST, depth=10,
                reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
            if p["clock_rate_hz"] > 0.0:
                self._clock_period_ns = int(round(1e9 / p["clock_rate_hz"]))
        self._clock_msg = Clock()

        self._flow: Optional[_FlowControl] = None
        self._answer_sub = None
        if p["answer_topic"]:
            self._setup_flow_control(p)

        self._state = "waiting"
        self._bag_ns = self._start_ns
        self._loops = 0
        self._lag = _Lag()
        self.diagnostics = Diagnostics(self)
        # nothing here is applied live: a change is refused with the reason, never accepted
        # and silently ignored
        self.refuse_live_changes()
        self.diagnostics.add_task(self._diagnose)

    def _setup_flow_control(self, p: dict) -> None:
        frame_topics = self._frame_topics
        for topic in frame_topics:
            if topic not in self._pubs:
                raise bag_error(self._bag_path, "replay.frame_topics names a topic that is not "
                                                f"replayed (replayed: {', '.join(self._topics)})",
                                topic=topic)
        frame_topics = frame_topics or list(self._topics)
        for topic in frame_topics:
            fields = list(message_class(self._bag.topics[topic].msgtype)
                          .get_fields_and_field_types())
            if not fields or fields[0] != "header":
                raise bag_error(self._bag_path, f"replay.frame_topics: type "
                                                f"{self._bag.topics[topic].msgtype} has no leading "
                                                "std_msgs/Header to group frames by stamp",
                                topic=topic)
        try:
            answer_class = message_class(p["answer_type"])
        except (ImportError, AttributeError, ValueError) as error:
            raise ConfigError(f"replay.answer_type: {p['answer_type']!r} cannot be imported "
                              f"here ({error})") from None
        self._flow = _FlowControl(frame_topics, p["answer_timeout_s"])
        self._answer_sub = self.create_subscription(
            answer_class, p["answer_topic"], self._flow.on_answer, CONTROL_QOS, raw=True)
        self.get_logger().info(
            f"flow control: after each frame of {', '.join(frame_topics)} wait for "
            f"{p['answer_topic']} (at most {p['answer_timeout_s']} s)")

    # ---------------------------------------------------------------- the replay thread

    def _run(self) -> None:
        try:
            if not self._wait_for_start():
                return
            self._state = "playing"
            t_begin = time.monotonic_ns()
            while True:
                if not self._play_once():
                    return
                self._loops += 1
                if not self._p["loop"]:
                    break
            self._state = "done"
            self._finish(time.monotonic_ns() - t_begin)
        except BagError as error:
            self._state = "failed"
            _RESULT["code"] = 2
            self.get_logger().error(f"replay failed: {error}")
            self.request_shutdown()
        except Exception as error:  # noqa: BLE001 - a thread must not die silently
            self._state = "failed"
            _RESULT["code"] = 1
            self.get_logger().error(f"replay failed: {type(error).__name__}: {error}")
            self.request_shutdown()

    def _all_publishers(self):
        pubs = dict(self._pubs)
        if self._clock_pub is not None:
            pubs["/clock"] = self._clock_pub
        return pubs

    def _wait_for_start(self) -> bool:
        wanted = self._p["min_subscribers"]
        if wanted > 0:
            pubs = self._all_publishers()
            deadline = time.monotonic() + self._p["wait_for_subscribers_s"]
            while True:
                short = {t: c for t, c in ((t, pub.get_subscription_count())
                                           for t, pub in pubs.items()) if c < wanted}
                if self._answer_sub is not None and not self._answer_sub.get_publisher_count():
                    short[f"{self._p['answer_topic']} (publishers)"] = 0
                if not short:
                    break
                if time.monotonic() >= deadline:
                    self.get_logger().warn(
                        f"starting without {wanted} subscriber(s) on every topic after "
                        f"{self._p['wait_for_subscribers_s']} s: " + ", ".join(
                            f"{t} has {c}" for t, c in sorted(short.items())))
                    break
                if self._stop.wait(0.01):
                    return False
        if self._gate is not None and not self._confirm_links():
            return False
        if self._p["start_delay_s"] > 0.0 and self._stop.wait(self._p["start_delay_s"]):
            return False
        self.get_logger().info(f"REPLAY START {self._bag_path} at rate {self._rate}")
        return True

    def _confirm_links(self) -> bool:
        """Wait for the :class:`MatchGate` (at most ``wait_for_subscribers_s``); False on
        shutdown. Unconfirmed links at the deadline are named in a warning."""
        start = time.monotonic()
        deadline = start + self._p["wait_for_subscribers_s"]
        while True:
            missing = self._gate.missing()
            if not missing or time.monotonic() >= deadline:
                break
            if self._stop.wait(0.02):
                return False
        self._gate.conclude(self.get_logger(), time.monotonic() - start, missing)
        return True

    def _sleep_until(self, target_ns: int) -> bool:
        """False when shutdown was requested."""
        remaining = target_ns - time.monotonic_ns()
        if remaining > 0:
            return not self._stop.wait(remaining * 1e-9)
        return not self._stop.is_set()

    def _publish_clock(self, bag_ns: int) -> None:
        ns_to_stamp(bag_ns, out=self._clock_msg.clock)
        self._clock_pub.publish(self._clock_msg)

    def _play_once(self) -> bool:
        """One pass over the selection; False when stopped."""
        start_ns, rate = self._start_ns, self._rate
        pubs, sent, lag = self._pubs, self._sent, self._lag
        flow = self._flow
        # under flow control wall time says nothing about bag time: one Clock per message
        clock_period = (self._clock_period_ns
                        if self._clock_pub is not None and flow is None else 0)
        per_message_clock = self._clock_pub is not None and not clock_period
        t0 = time.monotonic_ns()
        next_clock = t0
        last_recv: Optional[int] = None
        for msg in self._bag.messages(self._topics, start_ns=start_ns, end_ns=self._end_ns):
            if flow is not None and flow.awaiting:
                # the schedule pauses while the chain works on the last frame
                before = time.monotonic_ns()
                if flow.wait_for_answer(self._stop) is False:
                    if self._stop.is_set():
                        return False
                    self._warn_unanswered()
                paused = time.monotonic_ns() - before
                t0 += paused
                next_clock += paused
            due = t0 + int((msg.recv_ns - start_ns) / rate)
            while clock_period and next_clock <= due:
                if not self._sleep_until(next_clock):
                    return False
                self._publish_clock(start_ns + int((next_clock - t0) * rate))
                next_clock += clock_period
                now = time.monotonic_ns()
                if next_clock < now - clock_period:  # far behind: skip missed ticks
                    next_clock = now
            if not self._sleep_until(due):
                return False
            if per_message_clock:
                self._publish_clock(msg.recv_ns)
            lateness = time.monotonic_ns() - due
            if flow is None:
                pubs[msg.topic].publish(msg.data)
            else:
                answers_before = flow.answers
                pubs[msg.topic].publish(msg.data)
                try:
                    flow.published(msg.topic, msg.data, answers_before)
                except ValueError as error:
                    raise bag_error(self._bag_path, f"cannot read the header stamp of a "
                                                    f"message ({error})", topic=msg.topic) from None
            lag.add(lateness if lateness > 0 else 0)
            sent[msg.topic] += 1
            self._bag_ns = last_recv = msg.recv_ns
        if flow is not None and flow.wait_for_answer(self._stop) is False:
            if self._stop.is_set():
                return False
            self._warn_unanswered()
        if self._clock_pub is not None and last_recv is not None:
            self._publish_clock(last_recv)
        return True

    def _warn_unanswered(self) -> None:
        flow = self._flow
        if flow.unanswered == 1 or flow.unanswered % 100 == 0:
            self.get_logger().warn(
                f"flow control: frame stamped {flow.last_stamp_ns * 1e-9:.6f} s not answered on "
                f"{self._p['answer_topic']} within {self._p['answer_timeout_s']} s; going on "
                f"(x{flow.unanswered})")

    def _finish(self, elapsed_ns: int) -> None:
        timeout = Duration(nanoseconds=int(ACK_TIMEOUT_S * 1e9))
        for topic, pub in self._all_publishers().items():
            if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                if not pub.wait_for_all_acked(timeout):
                    self.get_logger().warn(f"{topic}: not every subscriber acknowledged the "
                                           f"last messages within {ACK_TIMEOUT_S} s")
        total = sum(self._sent.values())
        lag = self._lag
        self.get_logger().info(
            f"REPLAY DONE {self._bag_path}: {total} messages in {elapsed_ns * 1e-9:.3f} s "
            f"({', '.join(f'{t}={n}' for t, n in self._sent.items())}); lag mean "
            f"{lag.mean_ns * 1e-6:.3f} ms, max {lag.max_ns * 1e-6:.3f} ms"
            + (f"; flow control: {self._flow.frames} frames, {self._flow.answered} answered, "
               f"{self._flow.unanswered} unanswered" if self._flow is not None else ""))
        self.request_shutdown()

    # ---------------------------------------------------------------- diagnostics, shutdown

    def _diagnose(self):
        lag = self._lag
        bag_s = (self._bag_ns - self._start_ns) * 1e-9
        progress = 1.0 if self._state == "done" else (
            min(max(bag_s / (self._span_ns * 1e-9), 0.0), 1.0) if self._span_ns else 0.0)
        values: dict[str, Any] = {
            "bag": str(self._bag_path), "state": self._state,
            "bag_time_s": f"{bag_s:.3f}", "progress": f"{progress:.4f}",
            "sent": sum(self._sent.values()), "loops": self._loops,
            "lag_ms": f"{lag.last_ns * 1e-6:.3f}", "max_lag_ms": f"{lag.max_ns * 1e-6:.3f}",
            "mean_lag_ms": f"{lag.mean_ns * 1e-6:.3f}"}
        for topic, count in self._sent.items():
            values[f"{topic}.sent"] = count
        flow = self._flow
        if flow is not None:
            values.update(frames=flow.frames, answers=flow.answers, unanswered=flow.unanswered,
                          mean_answer_ms=f"{flow.wait_ns / max(flow.frames, 1) * 1e-6:.3f}")
        level, message = Diagnostics.OK, ""
        if self._state == "failed":
            level, message = Diagnostics.ERROR, "replay failed"
        elif flow is not None and flow.unanswered:
            level, message = Diagnostics.WARN, f"{flow.unanswered} frames unanswered"
        elif self._state == "playing" and lag.last_ns > 50_000_000:
            level, message = Diagnostics.WARN, f"{lag.last_ns * 1e-6:.0f} ms behind schedule"
        return level, message, values

    def stop_replay(self) -> None:
        stop = getattr(self, "_stop", None)
        if stop is None:
            return
        stop.set()
        thread = self._thread
        if thread.is_alive() and thread is not threading.current_thread():
            thread.join(ACK_TIMEOUT_S + 1.0)
        bag = getattr(self, "_bag", None)
        if bag is not None and not thread.is_alive():
            bag.close()

    def on_shutdown(self) -> None:
        self.stop_replay()

    def destroy_node(self):
        self.stop_replay()
        return super().destroy_node()


def main(args=None) -> int:
    _RESULT["code"] = 0
    code = run_node(BagReplayNode, args=args)
    return code or _RESULT["code"]


if __name__ == "__main__":
    sys.exit(main())
