"""The shared node layer: process main loop, parameter handling, QoS, watchdogs, diagnostics.

A node of this package looks like this::

    SPECS = (ParamSpec("gain", "float", 1.0, "output gain", positive=True),)

    class MyNode(SoftArmNode):
        def __init__(self, **kwargs):
            super().__init__("my_node", **kwargs)
            self.gains = self.declare_specs("my", SPECS, size=None)   # my.gain
            arm = self.param_tree("arm")                              # nested dict from the file
            out = self.declare_topic("output", "/soft_arm/out")       # parameter topics.output
            self.pub = self.create_publisher(JointState, out, CONTROL_QOS)
            self.subscribe(JointState, self.declare_topic("input", "/soft_arm/in"),
                           self.on_input, watch_timeout_s=0.1)
            self.every(0.01, self.tick)                               # guarded timer

        def tick(self):
            new = self.take_pending_params("my")   # live parameter changes, applied here
            if new is not None:
                self.gains = new

        def on_shutdown(self):                     # safe state, context still valid
            self.publish_final(self.pub, zero_message)

    def main(args=None):
        return run_node(MyNode, args=args)

Process contract (``run_node``):

* ``rclpy.init(signal_handler_options=NO)``; our SIGINT/SIGTERM handlers only *request* a
  shutdown, so the context stays valid while ``node.on_shutdown()`` publishes the safe state;
* after construction the node logs ``READY <node_name>`` (orchestration waits for it);
* exit codes: 0 clean shutdown (signal or ``request_shutdown()``), 1 unexpected exception,
  2 configuration error (``ValueError`` such as ``ConfigError``, or an rclpy parameter
  exception) while constructing the node - one log line, no traceback.

Clocks: message stamps use the node clock (``use_sim_time`` honoured). Watchdogs
(``InputWatch``), the diagnostics timer and ``every(..., steady=True)`` run on the steady wall
clock on purpose: a stopped simulation clock must not hide a dead input, and with
``use_sim_time`` and no ``/clock`` ROS-time timers never fire.

Executor: ``rclpy.experimental.EventsExecutor`` when importable, else
``SingleThreadedExecutor`` (env ``SOFT_DOSMC_EXECUTOR=single`` forces the latter). It is driven
with ``spin_once(timeout)`` from the main thread: a blocking ``spin()`` of the EventsExecutor
never returns to the interpreter, so Python signal handlers would not run (checked here).
"""
from __future__ import annotations

import array
import faulthandler
import functools
import math
import os
import signal
import threading
import time
import traceback
from typing import Any, Callable, Mapping, Optional, Sequence

import rclpy
import rclpy.logging
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ..core.config import nest_dotted
from ..core.errors import ConfigError
from ..core.params import ParamSpec, parse_params, parse_value
from . import NODE_MODULES, resolve_executable  # noqa: F401  (re-exported)

__all__ = [
    "SENSOR_QOS", "CONTROL_QOS", "guarded", "CallbackStats", "InputWatch", "Diagnostics",
    "SoftArmNode", "run_node", "make_executor", "resolve_executable", "NODE_MODULES",
    "matched_counts", "MatchGate",
]

# --------------------------------------------------------------------------------------------
# QoS

#: mocap and other high-rate measurements: best effort (vrpn_mocap publishes best effort; a
#: reliable subscriber would receive nothing), newest samples only.
SENSOR_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                        depth=20, durability=DurabilityPolicy.VOLATILE)

#: states, references, commands between our nodes: reliable, small queue, volatile.
CONTROL_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                         depth=10, durability=DurabilityPolicy.VOLATILE)

#: what our nodes *publish* on those topics: CONTROL_QOS with a deeper writer history. Depth
#: does not enter QoS matching, and each reader's own depth still bounds what it queues (a
#: control node keeps taking the newest 10); it only decides how far a reliable reader may
#: fall behind before the writer drops what it has not acknowledged yet: a recorder on a
#: loaded machine during a lockstep run, which goes several times faster than 100 Hz.
OUTPUT_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                        depth=200, durability=DurabilityPolicy.VOLATILE)

_STEADY = Clock(clock_type=ClockType.STEADY_TIME)


# --------------------------------------------------------------------------------------------
# exception-safe callbacks


class CallbackStats:
    """Counts exceptions caught by :func:`guarded` wrappers (shared per node)."""

    def __init__(self) -> None:
        self.exceptions = 0
        self.last_error = ""
        self.by_name: dict[str, int] = {}

    def record(self, name: str, error: BaseException) -> int:
        self.exceptions += 1
        self.by_name[name] = self.by_name.get(name, 0) + 1
        self.last_error = f"{name}: {type(error).__name__}: {error}"
        return self.by_name[name]


def guarded(callback: Callable, *, logger=None, stats: Optional[CallbackStats] = None,
            name: Optional[str] = None, log_every: int = 100) -> Callable:
    """Wrap ``callback`` so an exception is logged and counted instead of escaping.

    An exception escaping an EventsExecutor callback hangs the process (it then ignores
    SIGTERM), so every subscription and timer of this package goes through this wrapper. The
    first failure is logged with its traceback, later ones every ``log_every`` occurrences.
    The wrapper exposes ``.exceptions`` (its own count) and ``.__wrapped__``.
    """
    label = name or getattr(callback, "__qualname__", repr(callback))
    log = logger if logger is not None else rclpy.logging.get_logger("guarded")

    def wrapper(*args, **kwargs):
        try:
            return callback(*args, **kwargs)
        except Exception as error:  # noqa: BLE001 - that is the point
            wrapper.exceptions += 1
            count = stats.record(label, error) if stats is not None else wrapper.exceptions
            if count == 1:
                log.error(f"exception in callback {label}: {type(error).__name__}: {error}\n"
                          + traceback.format_exc())
            elif count % log_every == 0:
                log.error(f"exception in callback {label} (x{count}): "
                          f"{type(error).__name__}: {error}")
            return None

    wrapper.exceptions = 0
    wrapper.__wrapped__ = callback
    wrapper.__name__ = getattr(callback, "__name__", "guarded")
    return wrapper


# --------------------------------------------------------------------------------------------
# input watchdog


class InputWatch:
    """Arrival bookkeeping for one input on the steady clock (``time.monotonic_ns``).

    ``tick()`` at every arrival; ``age_s()``, ``stale()``, ``rate_hz`` (EWMA of the arrival
    interval, inverted) and ``latency_s`` (EWMA of what the caller passes) are read by
    watchdogs and diagnostics. ``timeout_s=None`` means "never stale once seen".
    Not thread-safe by itself; all our callbacks run on one executor thread.
    """

    __slots__ = ("name", "timeout_s", "alpha", "count", "last_ns", "_interval_s", "latency_s",
                 "_clock")

    def __init__(self, name: str, timeout_s: Optional[float] = None, *, alpha: float = 0.1,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        if timeout_s is not None and not timeout_s > 0.0:
            raise ConfigError(f"{name}: watchdog timeout must be positive, got {timeout_s!r}")
        self.name = name
        self.timeout_s = timeout_s
        self.alpha = alpha
        self.count = 0
        self.last_ns: Optional[int] = None
        self._interval_s: Optional[float] = None
        self.latency_s: Optional[float] = None
        self._clock = clock_ns

    def tick(self, now_ns: Optional[int] = None, latency_s: Optional[float] = None) -> None:
        now = self._clock() if now_ns is None else now_ns
        if self.last_ns is not None:
            dt = (now - self.last_ns) * 1e-9
            if self._interval_s is None:
                self._interval_s = dt
            else:
                self._interval_s += self.alpha * (dt - self._interval_s)
        self.last_ns = now
        self.count += 1
        if latency_s is not None and math.isfinite(latency_s):
            if self.latency_s is None:
                self.latency_s = latency_s
            else:
                self.latency_s += self.alpha * (latency_s - self.latency_s)

    def age_s(self, now_ns: Optional[int] = None) -> float:
        if self.last_ns is None:
            return math.inf
        now = self._clock() if now_ns is None else now_ns
        return (now - self.last_ns) * 1e-9

    def stale(self, now_ns: Optional[int] = None) -> bool:
        """True before the first arrival and when older than ``timeout_s``."""
        if self.last_ns is None:
            return True
        return self.timeout_s is not None and self.age_s(now_ns) > self.timeout_s

    @property
    def rate_hz(self) -> float:
        if not self._interval_s:
            return 0.0
        return 1.0 / self._interval_s

    def summary(self) -> dict[str, str]:
        age = self.age_s()
        out = {f"{self.name}.rate_hz": f"{self.rate_hz:.1f}",
               f"{self.name}.age_s": "never" if math.isinf(age) else f"{age:.3f}",
               f"{self.name}.count": str(self.count),
               f"{self.name}.stale": str(self.stale()).lower()}
        if self.latency_s is not None:
            out[f"{self.name}.latency_ms"] = f"{self.latency_s * 1e3:.2f}"
        return out


# --------------------------------------------------------------------------------------------
# diagnostics


class Diagnostics:
    """Publishes one ``DiagnosticStatus`` for the node on ``/diagnostics`` (about 1 Hz).

    The status aggregates: every registered :class:`InputWatch` (stale -> WARN), the callback
    exception count (> 0 -> WARN), the matched counts of the node's endpoints
    (:func:`matched_counts`, read by :class:`MatchGate`), and any ``add_task(fn)`` where
    ``fn()`` returns ``(level, message, {key: value})`` (level is ``DiagnosticStatus.OK/WARN/ERROR``, as bytes).
    Runs on a steady-clock timer, so it also reports while a simulation clock is stopped.
    """

    OK = DiagnosticStatus.OK
    WARN = DiagnosticStatus.WARN
    ERROR = DiagnosticStatus.ERROR

    def __init__(self, node: "SoftArmNode", *, period_s: float = 1.0, hardware_id: str = "",
                 topic: str = "/diagnostics") -> None:
        self._node = node
        self._name = node.get_fully_qualified_name().lstrip("/") or node.get_name()
        self._hardware_id = hardware_id
        self._tasks: list[Callable[[], tuple]] = []
        self._watches: list[InputWatch] = []
        self._pub = node.create_publisher(DiagnosticArray, topic, 10)
        self._timer = node.every(period_s, self.publish, steady=True, name="diagnostics")

    def add_watch(self, watch: InputWatch) -> InputWatch:
        self._watches.append(watch)
        return watch

    def add_task(self, task: Callable[[], tuple]) -> None:
        self._tasks.append(task)

    def status(self) -> DiagnosticStatus:
        level = self.OK
        messages: list[str] = []
        values: dict[str, str] = {}
        for watch in self._watches:
            values.update(watch.summary())
            if watch.stale():
                level = max(level, self.WARN)
                messages.append(f"{watch.name} stale")
        stats = self._node.callback_stats
        values["callback_exceptions"] = str(stats.exceptions)
        values.update(matched_counts(self._node))
        if stats.exceptions:
            level = max(level, self.WARN)
            messages.append(f"{stats.exceptions} callback exception(s), last {stats.last_error}")
        for task in self._tasks:
            try:
                task_level, task_message, task_values = task()
            except Exception as error:  # noqa: BLE001
                task_level, task_message, task_values = self.ERROR, f"diagnostic task failed: {error}", {}
            level = max(level, task_level)
            if task_message:
                messages.append(task_message)
            values.update({str(k): str(v) for k, v in task_values.items()})
        status = DiagnosticStatus()
        status.level = level
        status.name = self._name
        status.hardware_id = self._hardware_id
        status.message = "; ".join(messages) if messages else "ok"
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        return status

    def publish(self) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = [self.status()]
        self._pub.publish(msg)


# --------------------------------------------------------------------------------------------
# link matching, seen from both ends

#: topics whose endpoints every node has; their matching says nothing about a data path
_GRAPH_NOISE = frozenset({"/rosout", "/parameter_events", "/diagnostics"})
MATCHED_PUBLISHERS = ".matched_publishers"
MATCHED_SUBSCRIBERS = ".matched_subscribers"


def matched_counts(node: Node) -> dict[str, str]:
    """``{"<topic>.matched_publishers": n, "<topic>.matched_subscribers": m}`` for the node's
    own subscriptions and publishers (the smallest count when it has several on one topic).

    Only the node itself can see this side of a link; :class:`MatchGate` reads it from the
    node's diagnostics."""
    counts: dict[str, int] = {}
    for endpoints, suffix, count in ((node.subscriptions, MATCHED_PUBLISHERS,
                                      lambda e: e.get_publisher_count()),
                                     (node.publishers, MATCHED_SUBSCRIBERS,
                                      lambda e: e.get_subscription_count())):
        for endpoint in endpoints:
            topic = endpoint.topic_name
            if topic in _GRAPH_NOISE:
                continue
            try:
                n = count(endpoint)
            except Exception:  # noqa: BLE001 - an endpoint being destroyed
                continue
            key = topic + suffix
            counts[key] = min(n, counts.get(key, n))
    return {key: str(n) for key, n in counts.items()}


def _qualified(namespace: str, name: str) -> str:
    return f"{namespace.rstrip('/')}/{name}".lstrip("/")


class MatchGate:
    """Tells when every link on some topics is matched at *both* ends.

    DDS matches a link twice: the writer learns of the reader, and the reader of the writer,
    each on its own discovery traffic. A publisher's ``get_subscription_count()`` sees only the
    first; a sample written before the reader has matched too is lost (best effort) or waits
    for the next heartbeat (reliable). On a loaded machine that gap outlasts any fixed delay,
    so a driver that must not lose its first frame (the lockstep plant, the replay) asks this
    gate instead: for every endpoint on the topics (from the ROS graph), the node that owns it
    must report, in its ``/diagnostics`` (:func:`matched_counts`), at least as many matches as
    the graph has endpoints at the other end. ``requirements`` maps a topic to the number of
    subscriptions it must have at least (0: whatever the graph shows).

    Nodes that publish no such diagnostics (not of this package) are never confirmed: the
    caller waits its timeout and then goes on, naming them (:meth:`missing`).
    """

    def __init__(self, node: Node, requirements: Mapping[str, int],
                 diagnostics_topic: str = "/diagnostics") -> None:
        self._node = node
        self._requirements = dict(requirements)
        self._own = _qualified(node.get_namespace(), node.get_name())
        self._reports: dict[str, dict[str, str]] = {}
        self._closed = False
        self._sub = node.create_subscription(DiagnosticArray, diagnostics_topic, self._on_report,
                                             QoSProfile(depth=50))

    def _on_report(self, msg: DiagnosticArray) -> None:
        if self._closed:
            return
        for status in msg.status:
            self._reports[status.name] = {kv.key: kv.value for kv in status.values}

    def close(self) -> None:
        """Stop collecting reports (the gate is needed only until the start). The subscription
        stays: destroying it from a caller's thread would race the executor."""
        self._closed = True
        self._reports.clear()

    def conclude(self, logger, waited_s: float, missing: Sequence[str]) -> None:
        """Log the outcome of the wait (confirmed, or the first unconfirmed links) and
        :meth:`close` the gate; ``logger`` prefixes are the caller's."""
        if missing:
            shown = "; ".join(missing[:8]) + (f"; ... {len(missing) - 8} more"
                                              if len(missing) > 8 else "")
            logger.warning(f"starting with links not confirmed at both ends after "
                           f"{waited_s:.1f} s: {shown}")
        else:
            logger.info(f"every link matched at both ends after {waited_s:.2f} s")
        self.close()

    def _reported(self, name: str, key: str) -> Optional[int]:
        values = matched_counts(self._node) if name == self._own else self._reports.get(name)
        if values is None or key not in values:
            return None
        try:
            return int(values[key])
        except ValueError:
            return None

    def missing(self) -> list[str]:
        """The links not yet confirmed, one readable line each; empty when all are matched."""
        out: list[str] = []
        for topic, wanted in self._requirements.items():
            publishers = self._node.get_publishers_info_by_topic(topic)
            subscribers = self._node.get_subscriptions_info_by_topic(topic)
            if len(subscribers) < wanted:
                out.append(f"{topic}: {len(subscribers)} of {wanted} subscriptions")
            for infos, suffix, others, role in ((subscribers, MATCHED_PUBLISHERS, publishers,
                                                 "publishers"),
                                                (publishers, MATCHED_SUBSCRIBERS, subscribers,
                                                 "subscriptions")):
                for name in sorted({_qualified(i.node_namespace, i.node_name) for i in infos}):
                    n = self._reported(name, topic + suffix)
                    if n is None or n < len(others):
                        out.append(f"{name} on {topic}: "
                                   f"{'no report' if n is None else n} of {len(others)} {role}")
        return out


# --------------------------------------------------------------------------------------------
# parameters

_STRICT_HINT = "ROS 2 parameters are strictly typed"


def _plain(value: Any) -> Any:
    """rclpy parameter value -> plain Python (array.array -> list)."""
    if isinstance(value, array.array):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    return value


def _ros_typed(spec: ParamSpec, key: str, value: Any) -> Any:
    """Apply rclpy's strict typing to a value of ``spec`` (our parameters use dynamic typing so
    that the rejection reason can name the parameter); returns a plain value for parse_value."""
    value = _plain(value)
    if value is None:
        raise ConfigError(f"{key}: a value is required (cannot be unset)")
    if spec.kind in ("float", "vector"):
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a float, got {value!r}")
        if isinstance(value, int):
            raise ConfigError(f"{key}: expected a float, got the integer {value!r}; {_STRICT_HINT}, "
                              f"write {value}.0")
        if spec.kind == "vector" and isinstance(value, list):
            if any(isinstance(v, bool) for v in value) or not all(isinstance(v, (int, float))
                                                               for v in value):
                raise ConfigError(f"{key}: expected a list of floats, got {value!r}")
            if any(isinstance(v, int) for v in value):
                fixed = "[" + ", ".join(f"{float(v)!r}" for v in value) + "]"
                raise ConfigError(f"{key}: expected a list of floats, got the integers {value!r}; "
                                  f"{_STRICT_HINT}, write {fixed}")
            return value
        if spec.kind == "float" and isinstance(value, list):
            raise ConfigError(f"{key}: expected a float, got {value!r}")
    if spec.kind == "int" and isinstance(value, float):
        raise ConfigError(f"{key}: expected an integer, got the float {value!r}; {_STRICT_HINT}")
    return value


def _ros_default(spec: ParamSpec, size: Optional[int]) -> Any:
    """The declared default of a spec as a value rclpy can type (floats stay floats)."""
    default = spec.default
    if spec.kind == "float":
        return float(default)
    if spec.kind == "vector":
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            return [float(default)] * size if size else float(default)
        return [float(v) for v in default]
    if spec.kind == "int":
        return int(default)
    return default


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    kinds = {"float": "float", "vector": "list of floats (a single float broadcasts)",
             "bool": "bool", "int": "integer", "str": "string"}
    text = spec.description
    extra = []
    if spec.positive:
        extra.append("> 0")
    if spec.low is not None:
        extra.append(f">= {spec.low}")
    if spec.high is not None:
        extra.append(f"<= {spec.high}")
    if spec.choices:
        extra.append("one of " + ", ".join(spec.choices))
    descriptor = ParameterDescriptor(
        description=f"{text} [{kinds.get(spec.kind, spec.kind)}{'; ' + ', '.join(extra) if extra else ''}]",
        dynamic_typing=True)
    if spec.kind == "float" and (spec.low is not None or spec.high is not None):
        big = 1.7976931348623157e308
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(spec.low) if spec.low is not None else (0.0 if spec.positive else -big),
            to_value=float(spec.high) if spec.high is not None else big, step=0.0)]
    if spec.kind == "int" and (spec.low is not None or spec.high is not None):
        descriptor.integer_range = [IntegerRange(
            from_value=int(spec.low) if spec.low is not None else -(2 ** 63),
            to_value=int(spec.high) if spec.high is not None else 2 ** 63 - 1, step=0)]
    if spec.choices:
        descriptor.additional_constraints = "one of: " + ", ".join(spec.choices)
    return descriptor


class _ParamGroup:
    """Validated values of one ``declare_specs`` prefix plus the pending live update."""

    def __init__(self, prefix: str, specs: Sequence[ParamSpec], size: Optional[int],
                 values: dict) -> None:
        self.prefix = prefix
        self.specs = {spec.name: spec for spec in specs}
        self.size = size
        self.values = values
        self.pending: Optional[dict] = None
        self.lock = threading.Lock()

    def full_name(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def local_name(self, full: str) -> Optional[str]:
        if self.prefix:
            head = self.prefix + "."
            if not full.startswith(head):
                return None
            full = full[len(head):]
        return full if full in self.specs else None

    def parse(self, local: str, value: Any) -> Any:
        spec = self.specs[local]
        key = self.full_name(local)
        prefix = self.prefix + "." if self.prefix else ""
        return parse_value(spec, _ros_typed(spec, key, value), size=self.size, prefix=prefix)


# --------------------------------------------------------------------------------------------
# the node base class


def reject_unknown_groups(node: Node, allowed: set) -> None:
    """Refuse a parameter file that sets groups this node does not read (typos, wrong
    section): a ``ConfigError`` naming the groups and the allowed ones."""
    extra = sorted({name.split(".")[0] for name in node.get_parameters_by_prefix("")} - allowed)
    if extra:
        raise ConfigError(f"unknown parameter group(s) for {node.get_name()}: "
                          + ", ".join(extra) + f" (expected {sorted(allowed)})")


def ewma_latency(watch, value: float) -> None:
    """Fold one latency sample (s) into ``watch.latency_s`` (EWMA with ``watch.alpha``)."""
    if math.isfinite(value):
        watch.latency_s = value if watch.latency_s is None else \
            watch.latency_s + watch.alpha * (value - watch.latency_s)


def read_only_except(node_name: str, live_prefixes: tuple = ()) -> Callable:
    """A set-parameters callback that rejects every change except ``use_sim_time`` and
    names starting with ``live_prefixes`` (those are validated elsewhere)."""
    def callback(parameters) -> SetParametersResult:
        for p in parameters:
            if p.name != "use_sim_time" and not (live_prefixes and p.name.startswith(live_prefixes)):
                return SetParametersResult(successful=False, reason=(
                    f"{p.name}: read at start-up only; restart {node_name} to change it"))
        return SetParametersResult(successful=True)
    return callback


class SoftArmNode(Node):
    """Base class of every node of this package.

    * parameters from ``--params-file`` are declared automatically
      (``automatically_declare_parameters_from_overrides=True``), so ``param_tree("arm")``
      returns the ``arm.*`` group as nested dicts without declaring each key;
    * explicitly declared parameters (``declare_specs``, ``declare_topic``, ``declare_value``)
      re-declare an auto-declared name with a proper descriptor, keeping the file's value
      (rclpy would otherwise raise ``ParameterAlreadyDeclaredException``);
    * ``subscribe``/``every`` wrap callbacks with :func:`guarded`;
    * ``on_shutdown()`` is the safe-state hook called by :func:`run_node` before the context
      is shut down; ``publish_final`` publishes and waits for reliable delivery.
    """

    def __init__(self, node_name: str, **kwargs) -> None:
        kwargs.setdefault("automatically_declare_parameters_from_overrides", True)
        super().__init__(node_name, **kwargs)
        self.callback_stats = CallbackStats()
        self._groups: dict[str, _ParamGroup] = {}
        self._watches: dict[str, InputWatch] = {}
        self._shutdown_requested = threading.Event()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._store_parameters)

    # ----------------------------------------------------------------- parameters

    def _redeclare(self, name: str, default: Any, descriptor: ParameterDescriptor) -> Any:
        """Declare ``name`` with ``descriptor``; the override from the file (if any) wins."""
        override = None
        if self.has_parameter(name):
            override = self.get_parameter(name).value
            self.undeclare_parameter(name)
        try:
            parameter = self.declare_parameter(name, default if override is None else override,
                                               descriptor)
        except ParameterException as error:
            shown = override if override is not None else default
            raise ConfigError(f"{name}: invalid value {shown!r}: {error}") from None
        return parameter.value

    def declare_value(self, name: str, default: Any, description: str = "") -> Any:
        """Declare one plain, statically typed parameter (type from ``default``).

        A file value of another type is a ``ConfigError`` naming the parameter (for instance a
        YAML ``5`` where the default is ``5.0``: rclpy parameters are strictly typed).
        """
        if self.has_parameter(name):
            current = self.get_parameter(name)
            expected = Parameter.Type.from_parameter_value(default)
            if current.type_ != expected:
                hint = (f"; {_STRICT_HINT}, write {current.value}.0"
                        if expected == Parameter.Type.DOUBLE and current.type_ == Parameter.Type.INTEGER
                        else "")
                raise ConfigError(f"{name}: expected {expected.name.lower()}, got "
                                  f"{_plain(current.value)!r} ({current.type_.name.lower()}){hint}")
        return _plain(self._redeclare(name, default, ParameterDescriptor(description=description)))

    def declare_topic(self, name: str, default: str) -> str:
        """Topic name as the parameter ``topics.<name>``; returns the configured name."""
        value = self.declare_value(f"topics.{name}", default, f"topic name ({name})")
        if not isinstance(value, str) or not value:
            raise ConfigError(f"topics.{name}: expected a topic name, got {value!r}")
        return value

    def declare_specs(self, prefix: str, specs: Sequence[ParamSpec], size: Optional[int] = None,
                      *, strict: bool = True) -> dict:
        """Declare ``<prefix>.<spec.name>`` for every spec, validate, enable live updates.

        Returns the validated dict (vectors as float arrays of length ``size``). Raises
        ``ConfigError`` naming the parameter and value. With ``strict``, any other parameter
        under ``<prefix>.`` in the file is an error (a typo must not pass silently).

        The parameters use ``dynamic_typing`` so a vector gain may be given as one float
        (broadcast to ``size``) or as a list; the strict rclpy typing is re-applied by our
        validator (an integer where a float is expected is rejected, with a hint), which also
        lets every rejection reason name the parameter.
        """
        if prefix in self._groups:
            raise ConfigError(f"{prefix}: parameter group declared twice")
        group = _ParamGroup(prefix, specs, size, {})
        if strict:
            known = set(group.specs)
            extra = sorted(k for k in self.get_parameters_by_prefix(prefix) if k not in known)
            if extra and prefix:
                raise ConfigError("unknown key(s): " + ", ".join(group.full_name(k) for k in extra))
        raw = {}
        for spec in specs:
            name = group.full_name(spec.name)
            if self.has_parameter(name):  # validate the file value before rclpy sees a range
                group.parse(spec.name, self.get_parameter(name).value)
            raw[spec.name] = _plain(self._redeclare(name, _ros_default(spec, size), _descriptor(spec)))
        values = {}
        for spec in specs:
            values[spec.name] = group.parse(spec.name, raw[spec.name])
        # cross-check the whole set (defaults, unknown keys) the same way the offline tools do
        parse_params(specs, values, size=size, prefix=(prefix + ".") if prefix else "")
        group.values = values
        self._groups[prefix] = group
        return dict(values)

    def scenario_arm(self):
        """``(arm, rate_hz, controlled)`` from the shared ``/**`` section: the nominal arm,
        the scenario rate and the sub-arm of ``scenario.controlled_segments``."""
        from ..core.config import Section
        from ..core.model import arm_from_section
        arm = arm_from_section(Section(self.param_tree("arm"), "arm"))
        scenario = Section(self.param_tree("scenario"), "scenario")
        rate_hz = scenario.float("rate_hz", 100.0, min=1.0, max=2000.0)
        segments = scenario.str_list("controlled_segments", list(arm.segment_names))
        return arm, rate_hz, arm.subarm(segments)

    def scenario_coordinates(self) -> tuple[float, tuple[str, ...]]:
        """``(rate_hz, controlled coordinate names)`` from the shared ``/**`` section, as
        :meth:`scenario_arm` gives them, without building the model (no numba in a node
        that needs only the names)."""
        from ..core.config import Section
        from ..core.model import arm_spec_from_section
        spec = arm_spec_from_section(Section(self.param_tree("arm"), "arm"))
        scenario = Section(self.param_tree("scenario"), "scenario")
        rate_hz = scenario.float("rate_hz", 100.0, min=1.0, max=2000.0)
        segments = scenario.str_list("controlled_segments", list(spec.segment_names))
        return rate_hz, spec.coordinate_names(segments)

    def params(self, prefix: str) -> dict:
        """The currently applied values of a ``declare_specs`` group."""
        return dict(self._groups[prefix].values)

    def take_pending_params(self, prefix: str) -> Optional[dict]:
        """Validated values accepted since the last call (whole group), or ``None``.

        Call it at the start of a tick: a live change takes effect at the next tick, never in
        the middle of one.
        """
        group = self._groups[prefix]
        with group.lock:
            pending, group.pending = group.pending, None
            if pending is not None:
                group.values = pending
        return None if pending is None else dict(pending)

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:
            for group in self._groups.values():
                local = group.local_name(parameter.name)
                if local is None:
                    continue
                try:
                    group.parse(local, parameter.value)
                except ValueError as error:
                    return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _store_parameters(self, parameters: list[Parameter]) -> None:
        for group in self._groups.values():
            updates = {}
            for parameter in parameters:
                local = group.local_name(parameter.name)
                if local is not None:
                    updates[local] = group.parse(local, parameter.value)
            if updates:
                with group.lock:
                    merged = dict(group.values if group.pending is None else group.pending)
                    merged.update(updates)
                    group.pending = merged
                self.get_logger().info("parameter update accepted: " + ", ".join(
                    f"{group.full_name(k)}={_plain(v)!r}" for k, v in
                    ((group.local_name(p.name), p.value) for p in parameters) if k in updates))

    def param_tree(self, prefix: str = "") -> dict:
        """All parameters under ``prefix`` (e.g. ``"arm"``) as nested dicts (plain values)."""
        flat = {name: _plain(p.value) for name, p in self.get_parameters_by_prefix(prefix).items()}
        return nest_dotted(flat)

    # ----------------------------------------------------------------- callbacks

    #: exception types that end the node (:meth:`fail`, exit status 1) instead of being
    #: logged and counted by the guard: conditions that every later callback would hit again
    FATAL_ERRORS: tuple = ()

    def guard(self, callback: Callable, name: Optional[str] = None) -> Callable:
        """``callback`` wrapped by :func:`guarded`; one of :attr:`FATAL_ERRORS` makes the node
        :meth:`fail` (with :meth:`fatal_message`), and once it has failed no callback runs."""
        if self.FATAL_ERRORS:
            callback = self._ends_on_fatal(callback)
        return guarded(callback, logger=self.get_logger(), stats=self.callback_stats, name=name)

    def _ends_on_fatal(self, callback: Callable) -> Callable:
        fatal = self.FATAL_ERRORS

        @functools.wraps(callback)
        def run(*args, **kwargs):
            if self.exit_code:
                return None
            try:
                return callback(*args, **kwargs)
            except fatal as error:
                self.fail(self.fatal_message(error))
                return None
        return run

    def fatal_message(self, error: BaseException) -> str:
        """The log line of a fatal error (override for context)."""
        return f"stopping: {type(error).__name__}: {error}"

    def watch(self, name: str, timeout_s: Optional[float] = None) -> InputWatch:
        """Get or create the :class:`InputWatch` called ``name``."""
        if name not in self._watches:
            self._watches[name] = InputWatch(name, timeout_s)
        return self._watches[name]

    @property
    def watches(self) -> Mapping[str, InputWatch]:
        return self._watches

    def subscribe(self, msg_type, topic: str, callback: Callable, qos: QoSProfile = CONTROL_QOS,
                  *, watch_timeout_s: Optional[float] = None, watch_name: Optional[str] = None):
        """Guarded subscription; an :class:`InputWatch` (``watches[watch_name or topic]``) is
        ticked at every arrival before the callback runs."""
        watch = self.watch(watch_name or topic, watch_timeout_s)
        inner = self.guard(callback, name=f"subscription {topic}")

        def on_message(msg):
            watch.tick()
            inner(msg)

        return self.create_subscription(msg_type, topic, on_message, qos)

    def every(self, period_s: float, callback: Callable, *, steady: bool = False,
              name: Optional[str] = None):
        """Guarded timer; ``steady=True`` runs on the steady clock regardless of use_sim_time."""
        clock = _STEADY if steady else None
        return self.create_timer(period_s, self.guard(callback, name=name or f"timer {period_s}s"),
                                 clock=clock)

    # ----------------------------------------------------------------- shutdown

    def on_shutdown(self) -> None:
        """Hook: publish the safe state. The context is still valid here. Default: nothing."""

    def publish_final(self, publisher, msg, timeout_s: float = 0.5) -> bool:
        """Publish ``msg`` and wait (up to ``timeout_s``) until reliable readers acknowledged it,
        so the message is not lost when the process exits right after."""
        publisher.publish(msg)
        return publisher.wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9)))

    def request_shutdown(self) -> None:
        """Ask :func:`run_node` to stop spinning (e.g. after a fatal condition)."""
        self._shutdown_requested.set()

    #: process exit status :func:`run_node` returns for this node (set by :meth:`fail`)
    exit_code = 0

    def fail(self, message: str, code: int = 1) -> None:
        """A fatal condition: log ``message`` once, stop spinning, exit with ``code``."""
        if not self.exit_code:
            self.exit_code = code
            self.get_logger().fatal(message)
        self.request_shutdown()

    @property
    def shutdown_requested(self) -> bool:
        return self._shutdown_requested.is_set()


# --------------------------------------------------------------------------------------------
# process main


def make_executor(context=None):
    """EventsExecutor when available (``SOFT_DOSMC_EXECUTOR=single`` forces the classic one)."""
    if os.environ.get("SOFT_DOSMC_EXECUTOR", "events").lower() != "single":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


class _SignalLatch:
    """Our SIGINT/SIGTERM handlers: the first signal requests shutdown, a second one raises
    KeyboardInterrupt (escape hatch if shutdown itself hangs in Python code)."""

    def __init__(self) -> None:
        self.signum: Optional[int] = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous[signum] = signal.signal(signum, self._handle)

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum


def _node_label(node_class, kwargs) -> str:
    return kwargs.get("node_name") or getattr(node_class, "NODE_NAME", None) or node_class.__name__


#: longest tear-down (executor, nodes, context) after the shutdown hooks ran, s
TEARDOWN_TIMEOUT_S = 5.0


def run_node(node_class: Callable[..., Node], args: Optional[Sequence[str]] = None,
             spin_timeout_s: float = 0.1, **kwargs) -> int:
    """The ``main()`` body of every node; returns the process exit code (see module docstring)."""
    return run_nodes([node_class], args=args, spin_timeout_s=spin_timeout_s, **kwargs)


def run_nodes(node_classes: Sequence[Callable[..., Node]], args: Optional[Sequence[str]] = None,
              spin_timeout_s: float = 0.1, **kwargs) -> int:
    """Several nodes in one process and one executor (a launch-free node container).

    Each node keeps its name, its parameters (from the same ``--ros-args``: every node reads
    its own section of a params file) and its topics; messages between them stay on DDS, so
    other processes see the same graph, but one hop costs no process switch. A configuration
    error in any node is exit 2 before anything spins; a shutdown requested by any node (or a
    signal) stops all of them, and each one's ``on_shutdown`` runs while the context is valid."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    latch = _SignalLatch()
    latch.install()
    nodes: list = []
    executor = None
    code = 0
    try:
        for node_class in node_classes:
            try:
                nodes.append(node_class(**kwargs))
            except (ValueError, ParameterException) as error:
                logger = rclpy.logging.get_logger(_node_label(node_class, kwargs))
                logger.error(f"invalid configuration: {error}")
                return 2
        executor = make_executor()
        for node in nodes:
            executor.add_node(node)
            node.get_logger().info(f"READY {node.get_name()}")
        requested = [flag for flag in (getattr(n, "_shutdown_requested", None) for n in nodes)
                     if flag is not None]
        while latch.signum is None and rclpy.ok():
            if any(flag.is_set() for flag in requested):
                break
            executor.spin_once(timeout_sec=spin_timeout_s)
        if latch.signum is not None:
            for node in nodes:
                node.get_logger().info(
                    f"shutdown requested by {signal.Signals(latch.signum).name}")
        code = max((getattr(node, "exit_code", 0) for node in nodes), default=0)
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as error:  # noqa: BLE001
        label = nodes[-1].get_name() if nodes else _node_label(node_classes[0], kwargs)
        rclpy.logging.get_logger(label).fatal(
            f"unhandled exception: {type(error).__name__}: {error}\n{traceback.format_exc()}")
        code = 1
    finally:
        for node in nodes:
            hook = getattr(node, "on_shutdown", None)
            if hook is not None and rclpy.ok():
                try:
                    hook()
                except Exception as error:  # noqa: BLE001
                    node.get_logger().error(f"on_shutdown failed: {type(error).__name__}: {error}")
                    code = code or 1
        # Tear-down in rclpy's own order (executor first, then nodes, then the context): a
        # node destroyed while the EventsExecutor still holds its entities can deadlock in C++,
        # where no Python signal handler runs. A C-level watchdog (faulthandler) dumps every
        # thread's stack and exits if tear-down hangs anyway, instead of waiting for SIGKILL.
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT_S, exit=True)
        try:
            if executor is not None:
                for node in nodes:
                    try:
                        executor.remove_node(node)
                    except Exception:  # noqa: BLE001
                        pass
                try:
                    executor.shutdown(timeout_sec=1.0)
                except Exception:  # noqa: BLE001
                    pass
            for node in nodes:
                try:
                    node.destroy_node()
                except Exception:  # noqa: BLE001
                    pass
            rclpy.try_shutdown()
        finally:
            faulthandler.cancel_dump_traceback_later()
            latch.restore()
    return code

