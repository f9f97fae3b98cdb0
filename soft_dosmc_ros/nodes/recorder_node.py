"""Record topics into a rosbag2 MCAP bag without decoding them (a small ``ros2 bag record``).

Topics and their types come from the ROS graph: every ``recorder.discover_period_s`` the node
looks at ``get_topic_names_and_types()`` and subscribes to each wanted topic as soon as it has
a publisher. The subscription QoS follows the publishers (``get_publishers_info_by_topic``):
best effort as soon as one publisher is best effort (mocap drivers are; a reliable
subscription would receive nothing from them), reliable otherwise; transient local when every
publisher is. That reliability is also what the bag records as the offered QoS, so the replay
node publishes the topic the same way.

Subscriptions are ``raw=True``: the serialized CDR bytes go straight into
:meth:`BagWriter.write_serialized`, never decoded. Times:

* receive time (MCAP ``log_time``): the node clock. Without ``use_sim_time`` the node clock is
  the system clock, and the reception time DDS puts into the message info
  (``received_timestamp``, the same clock) is used: it is not delayed by the executor, so a
  burst arriving on several topics keeps its cross-topic order. With ``use_sim_time`` the
  simulated time when the callback runs is recorded (like ``ros2 bag record --use-sim-time``);
* publish time: ``MessageInfo["source_timestamp"]`` (the writer's DDS timestamp, system time).
  rclpy 7.1 only passes the message info to a two-argument callback with the classic
  executors; its ``EventsExecutor`` cannot call such a callback (``SystemError: null argument
  to internal routine`` in ``spin_once``, checked here). ``main()`` therefore selects the
  ``SingleThreadedExecutor`` unless ``SOFT_DOSMC_EXECUTOR`` is set; with
  ``SOFT_DOSMC_EXECUTOR=events`` the recorder uses one-argument callbacks and records
  ``pub_ns = recv_ns`` (said once in the log).

The bag is flushed every ``recorder.flush_period_s`` (a killed recorder loses at most that
much; ``open_bag`` then reports the bag "not closed cleanly" and recovers the rest) and closed
cleanly on SIGINT/SIGTERM (``on_shutdown``), after recording what DDS already delivered to its
subscriptions (``drain``: until nothing new arrived for 0.1 s, at most 3 s), so a recorder
that fell behind a fast lockstep graph loses nothing at the stop. A bag that cannot be
written any more (a full disk, a device gone: any ``OSError`` from a write or a flush) stops
the recorder: it closes the bag as far as the disk allows and exits 1 with one fatal line
naming the path and the cause; the part flushed before the error stays readable.

Parameters (``recorder_node`` section or ``/**``):

    recorder.output              bag directory to create (required)
    recorder.overwrite           false: an existing output is refused (exit 2)
    recorder.topics              list of topic names; empty or unset = every topic except
                                 /rosout and /parameter_events
    recorder.discover_period_s   0.2   graph polling period
    recorder.flush_period_s      0.25  bound on what a killed recorder loses (plus the
                                       executor's lag: benchmarks/recorder_kill.py)
    recorder.queue_depth         1000  KEEP_LAST depth of each subscription: how far (in
                                       messages per topic) the recorder may fall behind
                                       before DDS drops the oldest (10 s at 100 Hz)
    recorder.chunk_size_kib      256   MCAP chunk size (a chunk is also closed at each flush)
    recorder.max_bag_duration_s  60    split: a new MCAP file (``<bag>_1.mcap``, ...) after
                                       this much receive time, as ``ros2 bag record
                                       --max-bag-duration``; 0 = one file. Splitting bounds
                                       the recorder's memory: the MCAP writer keeps ~1.3 kB
                                       of index per flushed chunk of the open file (0.37 MB a
                                       minute at the default flush period)
    recorder.max_bag_size_mib    0     split after this much message data as well; 0 = off

Diagnostics (``/diagnostics``, 1 Hz): ``<topic>.messages``, ``<topic>.bytes``, totals,
``flush_age_s``, ``flushed_messages``, ``files``, the topics still waiting for a publisher.

Run: ``python -m soft_dosmc_ros.nodes.recorder_node --ros-args -p recorder.output:=/tmp/run1
-p "recorder.topics:=[/vrpn_mocap/seg1/pose, /soft_arm/joint_states]"``.
"""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Any, Optional

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..bags import BagError, BagWriter
from ..core.errors import ConfigError
from ..core.params import ParamSpec
from .common import Diagnostics, SoftArmNode, run_node

SPECS = (
    ParamSpec("output", "str", "", "bag directory to create"),
    ParamSpec("overwrite", "bool", False, "replace an existing bag directory"),
    ParamSpec("discover_period_s", "float", 0.2, "graph polling period [s]", positive=True,
              high=60.0),
    ParamSpec("flush_period_s", "float", 0.25, "flush period [s]", positive=True, high=60.0),
    ParamSpec("queue_depth", "int", 1000, "KEEP_LAST depth of each subscription", low=1,
              high=100000),
    ParamSpec("chunk_size_kib", "int", 256, "MCAP chunk size [KiB]", low=1, high=1 << 20),
    ParamSpec("max_bag_duration_s", "float", 60.0,
              "start a new MCAP file after this much receive time [s]; 0: one file",
              low=0.0, high=1e6),
    ParamSpec("max_bag_size_mib", "float", 0.0,
              "start a new MCAP file after this much message data [MiB]; 0: no limit",
              low=0.0, high=1e6),
)
LISTS = ("topics",)

#: topics left out when ``recorder.topics`` is empty (record them by listing them)
#: shutdown drain (:meth:`RecorderNode.drain`): longest wait, and the silence that ends it, s
DRAIN_MAX_S, DRAIN_QUIET_S = 3.0, 0.1
INFRASTRUCTURE_TOPICS = frozenset({"/rosout", "/parameter_events"})


# --------------------------------------------------------------------------------------------
# helpers shared with bag_replay_node


def declare_string_list(node: SoftArmNode, name: str, description: str) -> list[str]:
    """Declare ``name`` as a string-list parameter; the file value (if any) wins.

    An empty list is allowed (rclpy cannot infer a type from ``[]``, so the parameter is then
    declared as an unset STRING_ARRAY). Anything but a list of strings is a ``ConfigError``.
    """
    value: Any = None
    if node.has_parameter(name):
        current = node.get_parameter(name)
        value = current.value
        if current.type_ not in (Parameter.Type.NOT_SET, Parameter.Type.STRING_ARRAY):
            if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
                value = list(value)
                if value:
                    raise ConfigError(f"{name}: expected a list of strings, got {value!r}")
            else:
                raise ConfigError(f"{name}: expected a list of strings, got {value!r}")
        node.undeclare_parameter(name)
    items = [str(v) for v in (value or [])]
    descriptor = ParameterDescriptor(description=description)
    node.declare_parameter(name, items if items else Parameter.Type.STRING_ARRAY, descriptor)
    return items


def check_unknown_keys(node: SoftArmNode, prefix: str, known) -> None:
    extra = sorted(k for k in node.get_parameters_by_prefix(prefix) if k not in set(known))
    if extra:
        raise ConfigError("unknown key(s): " + ", ".join(f"{prefix}.{k}" for k in extra))


def executor_passes_message_info() -> bool:
    """Whether :func:`common.make_executor` will build an executor that can call two-argument
    subscription callbacks (rclpy 7.1's EventsExecutor cannot)."""
    if os.environ.get("SOFT_DOSMC_EXECUTOR", "events").lower() == "single":
        return True
    try:
        from rclpy.experimental import EventsExecutor  # noqa: F401
    except ImportError:
        return True
    return False


class _TopicStats:
    __slots__ = ("messages", "bytes", "reliability", "msgtype")

    def __init__(self, msgtype: str, reliability: str) -> None:
        self.messages = 0
        self.bytes = 0
        self.msgtype = msgtype
        self.reliability = reliability


# --------------------------------------------------------------------------------------------
# the node


class RecorderNode(SoftArmNode):
    NODE_NAME = "recorder_node"

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", self.NODE_NAME), **kwargs)
        check_unknown_keys(self, "recorder", [s.name for s in SPECS] + list(LISTS))
        p = self.declare_specs("recorder", SPECS, strict=False)
        self._topics = declare_string_list(self, "recorder.topics",
                                           "topics to record; empty = all")
        if not p["output"]:
            raise ConfigError("recorder.output: a bag directory path is required")
        self._output = Path(p["output"]).expanduser()
        if (self._output.exists() or self._output.is_symlink()) and not p["overwrite"]:
            raise ConfigError(f"recorder.output: {str(self._output)!r} exists already; "
                              "refusing to overwrite it (set recorder.overwrite:=true to "
                              "replace an existing bag)")
        self._depth = p["queue_depth"]
        self._with_info = executor_passes_message_info()
        self._writer = BagWriter(self._output, overwrite=p["overwrite"],
                                 chunk_size=p["chunk_size_kib"] * 1024,
                                 max_file_duration_s=p["max_bag_duration_s"],
                                 max_file_size=round(p["max_bag_size_mib"] * (1 << 20)))
        self._writer.open()
        self._stats: dict[str, _TopicStats] = {}
        self._subs: dict[str, Any] = {}
        self._classes: dict[str, Any] = {}
        self._warned: set[str] = set()
        self._last_flush = time.monotonic()
        self._flushed_messages = 0
        self._closed = False
        if not self._with_info:
            self.get_logger().info("the EventsExecutor passes no message info: publish times "
                                   "are recorded equal to receive times")
        what = ", ".join(self._topics) if self._topics else "all topics"
        self.get_logger().info(f"recording {what} into {self._output}")
        self.diagnostics = Diagnostics(self)
        # nothing here is applied live: a change is refused with the reason, never accepted
        # and silently ignored
        self.refuse_live_changes()
        self.diagnostics.add_task(self._diagnose)
        self._discover()
        self.every(p["discover_period_s"], self._discover, steady=True, name="discover")
        self.every(p["flush_period_s"], self._flush, steady=True, name="flush")

    # ---------------------------------------------------------------- discovery

    def _wanted(self, names_and_types) -> list[tuple[str, list[str]]]:
        if self._topics:
            graph = dict(names_and_types)
            return [(t, graph[t]) for t in self._topics if t in graph]
        return [(t, types) for t, types in names_and_types if t not in INFRASTRUCTURE_TOPICS]

    def _discover(self) -> None:
        if self._closed:
            return
        for topic, types in self._wanted(self.get_topic_names_and_types()):
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # only subscribers so far: QoS unknown, nothing to record yet
            best_effort = any(info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                              for info in publishers)
            if topic in self._subs:
                stats = self._stats[topic]
                if best_effort and stats.reliability == "reliable" and topic not in self._warned:
                    self._warned.add(topic)
                    self.get_logger().warn(f"{topic}: a best-effort publisher appeared after "
                                           "the topic was subscribed reliably; its messages "
                                           "are not recorded")
                continue
            msgtype = self._pick_type(topic, types, publishers)
            if msgtype is not None:
                latched = all(info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                              for info in publishers)
                self._start(topic, msgtype, best_effort, latched)

    def _pick_type(self, topic: str, types: list[str], publishers) -> Optional[str]:
        offered = {info.topic_type for info in publishers} or set(types)
        if len(offered) > 1 and topic not in self._warned:
            self._warned.add(topic)
            self.get_logger().warn(f"{topic}: several types published ({sorted(offered)}); "
                                   f"recording {sorted(offered)[0]}")
        msgtype = sorted(offered)[0]
        try:
            msg_class = message_class(msgtype)
        except (ImportError, AttributeError, ValueError) as error:
            if topic not in self._warned:
                self._warned.add(topic)
                self.get_logger().error(f"{topic}: message type {msgtype} not importable "
                                        f"here ({error}); not recording it")
            return None
        self._classes[topic] = msg_class
        return msgtype

    def _start(self, topic: str, msgtype: str, best_effort: bool, latched: bool) -> None:
        reliability = "best_effort" if best_effort else "reliable"
        try:
            handle = self._writer.add_topic(topic, msgtype, qos=reliability)
        except BagError as error:
            if topic not in self._warned:
                self._warned.add(topic)
                self.get_logger().error(f"not recording: {error}")
            return
        stats = _TopicStats(msgtype, reliability)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self._depth,
            reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
        callback = self._make_callback(topic, handle, stats)
        self._subs[topic] = self.create_subscription(self._classes[topic], topic, callback, qos,
                                                     raw=True)
        self._stats[topic] = stats
        self.get_logger().info(f"recording {topic} ({msgtype}, {reliability})")

    def _make_callback(self, topic: str, handle, stats: _TopicStats):
        """The per-message hot path: one clock read, one buffered write, two additions."""
        write = self._writer.write_serialized
        clock = self.get_clock()
        record_error = self._record_error

        if self._with_info:
            def on_message(data, info):
                try:
                    if clock.ros_time_is_active:  # use_sim_time: the simulated clock
                        recv_ns = clock.now().nanoseconds
                    else:  # system time, taken by DDS at arrival: keeps cross-topic order
                        recv_ns = info.get("received_timestamp") or clock.now().nanoseconds
                    write(handle, data, recv_ns=recv_ns,
                          pub_ns=info.get("source_timestamp") or recv_ns)
                    stats.messages += 1
                    stats.bytes += len(data)
                except Exception as error:  # noqa: BLE001 - never escape into the executor
                    record_error(topic, error)
        else:
            def on_message(data):
                try:
                    recv_ns = clock.now().nanoseconds
                    write(handle, data, recv_ns=recv_ns)
                    stats.messages += 1
                    stats.bytes += len(data)
                except Exception as error:  # noqa: BLE001
                    record_error(topic, error)
        return on_message

    def _record_error(self, topic: str, error: BaseException) -> None:
        cause = storage_error(error)
        if cause is not None:               # the disk is full, gone or read-only
            self._storage_failed(cause)
            return
        count = self.callback_stats.record(f"subscription {topic}", error)
        if count == 1 or count % 100 == 0:
            self.get_logger().error(f"cannot record a message on {topic} (x{count}): "
                                    f"{type(error).__name__}: {error}")

    # ---------------------------------------------------------------- flushing, diagnostics

    def _flush(self) -> None:
        if self._closed:
            return
        try:
            self._writer.flush()
        except Exception as error:  # noqa: BLE001 - a storage error stops, others propagate
            cause = storage_error(error)
            if cause is None:
                raise
            self._storage_failed(cause)
            return
        self._last_flush = time.monotonic()
        self._flushed_messages = self._writer.message_count

    def _storage_failed(self, error: OSError) -> None:
        """The bag cannot be written (disk full, device gone): stop recording, close the bag
        as far as the disk still allows, and exit 1 naming the path and the cause. Never
        a recorder that stays up writing nothing, or one that hangs."""
        if self._closed:
            return
        flushed = self._flushed_messages
        try:
            self.close_bag()
            closed = "closed"
        except Exception as again:  # noqa: BLE001 - the disk is still full: say so, exit
            cause = storage_error(again) or again
            closed = (f"could not be closed either ({getattr(cause, 'strerror', None) or cause}):"
                      f" `soft-dosmc bag-info {self._output}` recovers its flushed part")
        self.fail(f"cannot write the bag {self._output}: {error.strerror or error} "
                  f"(errno {error.errno}); recording stopped, the bag ({flushed} messages "
                  f"flushed before the error) {closed}")

    def _diagnose(self):
        values: dict[str, Any] = {}
        total_messages = total_bytes = 0
        for topic, stats in self._stats.items():
            values[f"{topic}.messages"] = stats.messages
            values[f"{topic}.bytes"] = stats.bytes
            values[f"{topic}.qos"] = stats.reliability
            total_messages += stats.messages
            total_bytes += stats.bytes
        values["messages"] = total_messages
        values["bytes"] = total_bytes
        values["flushed_messages"] = self._flushed_messages
        values["flush_age_s"] = f"{time.monotonic() - self._last_flush:.3f}"
        values["files"] = str(self._writer.file_count)
        values["output"] = str(self._output)
        level, message = Diagnostics.OK, ""
        missing = [t for t in self._topics if t not in self._subs]
        if missing:
            values["waiting_for"] = ", ".join(missing)
            level, message = Diagnostics.WARN, f"no publisher yet on {', '.join(missing)}"
        return level, message, values

    # ---------------------------------------------------------------- shutdown

    def close_bag(self) -> None:
        if self._closed:
            return
        self._closed = True
        for sub in self._subs.values():
            self.destroy_subscription(sub)
        self._subs.clear()
        count = self._writer.message_count
        self._writer.close()
        per_topic = ", ".join(f"{t}={s.messages}" for t, s in self._stats.items()) or "none"
        self.get_logger().info(f"RECORDER CLOSED {self._output}: {count} messages ({per_topic})")

    def drain(self, max_s: float = DRAIN_MAX_S, quiet_s: float = DRAIN_QUIET_S) -> int:
        """Record what already arrived before closing: messages DDS holds for our
        subscriptions that the executor has not handed over yet (a recorder that fell behind
        a fast lockstep graph on a loaded machine). Spins until nothing new was recorded for
        ``quiet_s`` or ``max_s`` passed; returns the messages recorded meanwhile."""
        executor = self.executor
        if executor is None or self._closed:
            return 0
        start = time.monotonic()
        total = sum(s.messages for s in self._stats.values())
        before, quiet_since = total, start
        while time.monotonic() - start < max_s:
            executor.spin_once(timeout_sec=0.01)
            now_total = sum(s.messages for s in self._stats.values())
            now = time.monotonic()
            if now_total != total:
                total, quiet_since = now_total, now
            elif now - quiet_since >= quiet_s:
                break
        if total > before:
            self.get_logger().info(f"recorded {total - before} queued messages before closing")
        return total - before

    def on_shutdown(self) -> None:
        try:
            self.drain()
        except Exception as error:  # noqa: BLE001 - closing the bag matters more
            self.get_logger().error(f"draining the queues failed: {type(error).__name__}: {error}")
        self.close_bag()

    def destroy_node(self):
        try:
            self.close_bag()  # also when on_shutdown was skipped (context already invalid)
        except Exception as error:  # noqa: BLE001
            self.get_logger().error(f"closing the bag failed: {error}")
        return super().destroy_node()


def storage_error(error: BaseException) -> Optional[OSError]:
    """The ``OSError`` behind a failed write (directly, or as the cause of the ``BagError``
    the writer raises), None for any other failure."""
    while error is not None:
        if isinstance(error, OSError):
            return error
        error = error.__cause__
    return None


def message_class(msgtype: str):
    """``"geometry_msgs/msg/PoseStamped"`` (or ``"geometry_msgs/PoseStamped"``) -> the rclpy
    message class (like ``rosidl_runtime_py.utilities.get_message``, which the PyPI wheels
    lack)."""
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        get_message = None
    parts = msgtype.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"not a message type name: {msgtype!r}")
    if get_message is not None:
        return get_message("/".join(parts))
    import importlib

    module = importlib.import_module(f"{parts[0]}.{parts[1]}")
    return getattr(module, parts[2])


def main(args=None) -> int:
    # message info (publish times) needs a classic executor in rclpy 7.1 (module docstring)
    os.environ.setdefault("SOFT_DOSMC_EXECUTOR", "single")
    return run_node(RecorderNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
