"""The node base class (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

import functools
import threading
import time
from typing import Any, Callable, Mapping, Optional, Sequence

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile

from ...core.config import nest_dotted
from ...core.errors import ConfigError
from ...core.params import ParamSpec, parse_params
from . import intra
from .callbacks import CallbackStats, guarded
from .parameters import (_STRICT_HINT, _ParamGroup, _descriptor, _plain, _ros_default,
                         read_only_except)
from .qos import _STEADY, CONTROL_QOS
from .rejects import InputRejected, JointArrays, Rejects, check_stamp, read_joint_state
from .watch import InputWatch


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
      is shut down; ``publish_final`` publishes and waits for reliable delivery;
    * built inside a container (``run_nodes``, :mod:`.intra`), its publishers deliver to the
      container's subscriptions in process and every guarded callback is an entry point of
      that delivery; built alone, none of this exists (``in_process`` is None).
    """

    def __init__(self, node_name: str, **kwargs) -> None:
        kwargs.setdefault("automatically_declare_parameters_from_overrides", True)
        super().__init__(node_name, **kwargs)
        #: the in-process container this node belongs to (:mod:`.intra`), or None
        self.in_process: Optional[intra.Container] = intra.building()
        #: DDS subscriptions served in process instead (in the graph, never taken from)
        self.parked_subscriptions: list = []
        self.callback_stats = CallbackStats()
        self.rejects = Rejects()            # on /diagnostics as rejects.<input>.<reason>
        self._groups: dict[str, _ParamGroup] = {}
        self._watches: dict[str, InputWatch] = {}
        self._shutdown_requested = threading.Event()
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._store_parameters)
        self._guard_time_source()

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
                      *, strict: bool = True,
                      rules: Optional[Callable[[dict], dict]] = None) -> dict:
        """Declare ``<prefix>.<spec.name>`` for every spec, validate, enable live updates.

        Returns the validated dict (vectors as float arrays of length ``size``). Raises
        ``ConfigError`` naming the parameter and value. With ``strict``, any other parameter
        under ``<prefix>.`` in the file is an error (a typo must not pass silently).

        The parameters use ``dynamic_typing`` so a vector gain may be given as one float
        (broadcast to ``size``) or as a list; the strict rclpy typing is re-applied by our
        validator (an integer where a float is expected is rejected, with a hint), which also
        lets every rejection reason name the parameter.

        ``rules`` resolves start-up rules among the file's values (e.g. ``dosmc.kappa1:
        "auto"``): it gets ``{name: file value}`` of the group and returns it with resolved
        values in place; a parameter whose value it replaced is declared with the resolved
        value (what ``ros2 param get`` then shows and a live change starts from).
        """
        if prefix in self._groups:
            raise ConfigError(f"{prefix}: parameter group declared twice")
        group = _ParamGroup(prefix, specs, size, {})
        if strict:
            known = set(group.specs)
            extra = sorted(k for k in self.get_parameters_by_prefix(prefix) if k not in known)
            if extra and prefix:
                raise ConfigError("unknown key(s): " + ", ".join(group.full_name(k) for k in extra))
        resolved = {}
        if rules is not None:
            given = {spec.name: self.get_parameter(group.full_name(spec.name)).value
                     for spec in specs if self.has_parameter(group.full_name(spec.name))}
            resolved = {k: v for k, v in rules(dict(given)).items() if v is not given.get(k)}
        raw = {}
        for spec in specs:
            name = group.full_name(spec.name)
            if spec.name in resolved:
                value = group.parse(spec.name, resolved[spec.name])
                if self.has_parameter(name):
                    self.undeclare_parameter(name)
                value = value.tolist() if hasattr(value, "tolist") else value
                raw[spec.name] = _plain(self.declare_parameter(
                    name, value, _descriptor(spec), ignore_override=True).value)
                self.get_logger().info(f"{name}: {given.get(spec.name)!r} resolved to "
                                       f"{raw[spec.name]}")
                continue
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

    def _scenario_rate_and_segments(self, segment_names) -> tuple[float, list[str]]:
        """``scenario.rate_hz`` and ``scenario.controlled_segments`` (default: all of
        ``segment_names``) from the shared ``/**`` section."""
        from ...core.config import Section
        scenario = Section(self.param_tree("scenario"), "scenario")
        rate_hz = scenario.float("rate_hz", 100.0, min=1.0, max=2000.0)
        return rate_hz, scenario.str_list("controlled_segments", list(segment_names))

    def scenario_arm(self):
        """``(arm, rate_hz, controlled)`` from the shared ``/**`` section: the nominal arm,
        the scenario rate and the sub-arm of ``scenario.controlled_segments``."""
        from ...core.config import Section
        from ...core.model import arm_from_section
        arm = arm_from_section(Section(self.param_tree("arm"), "arm"))
        rate_hz, segments = self._scenario_rate_and_segments(arm.segment_names)
        return arm, rate_hz, arm.subarm(segments)

    def scenario_coordinates(self) -> tuple[float, tuple[str, ...]]:
        """``(rate_hz, controlled coordinate names)`` from the shared ``/**`` section, as
        :meth:`scenario_arm` gives them, without building the model (no numba in a node
        that needs only the names)."""
        from ...core.config import Section
        from ...core.model import arm_spec_from_section
        spec = arm_spec_from_section(Section(self.param_tree("arm"), "arm"))
        rate_hz, segments = self._scenario_rate_and_segments(spec.segment_names)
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

    def _guard_time_source(self) -> None:
        """Keep a bad ``/clock`` message from ending the node. Under ``use_sim_time`` rclpy's
        time source turns every ``/clock`` message into an rclpy ``Time``, which refuses a
        negative ``sec`` (``builtin_interfaces/Time.sec`` is an int32) with a ``ValueError``
        raised into the executor: one such message from any publisher stopped every
        sim-time node with status 1 (test/test_fuzz_clock_chain.py). It is dropped here and
        counted (``rejects.clock.negative_time``); any other failure of the time source is
        caught and counted like a callback's. Every other clock is applied as rclpy applies
        it, jumps back included (a replay restarting, a second clock publisher): the nodes
        order their inputs by the stamps they carry, not by the clock."""
        source = self._time_source
        apply = source.clock_callback

        def clock_callback(msg) -> None:
            if not self.negative_clock(msg):
                apply(msg)

        guarded_callback = self.guard(clock_callback, name="time source /clock")
        source.clock_callback = guarded_callback    # a subscription made later (use_sim_time set)
        if source._clock_sub is not None:            # noqa: SLF001 - made in Node.__init__
            source._clock_sub.callback = guarded_callback

    def now_ns(self) -> int:
        """The node's clock in integer ns: ``get_clock().now().nanoseconds`` (ROS time: the
        simulated clock under ``use_sim_time``, the system clock otherwise) for a tenth of its
        cost. With simulated time off, ROS time is the system clock (rcl reads
        ``CLOCK_REALTIME``, as ``time.time_ns`` does), read here without building an rclpy
        ``Time``; the chain's nodes read their clock several times per tick (input latency,
        stamps ahead of the clock)."""
        if self._time_source.ros_time_is_active:
            return self.get_clock().now().nanoseconds
        return time.time_ns()

    def negative_clock(self, msg, count: bool = True) -> bool:
        """Whether a ``rosgraph_msgs/Clock`` is before the epoch (``sec < 0``, not a time);
        counted as ``rejects.clock.negative_time`` when ``count``."""
        if msg.clock.sec >= 0:
            return False
        if count:
            self.reject("clock", InputRejected(
                "negative_time", f"/clock at {msg.clock.sec} s {msg.clock.nanosec} ns"))
        return True

    #: exception types that end the node (:meth:`fail`, exit status 1) instead of being
    #: logged and counted by the guard: conditions that every later callback would hit again
    FATAL_ERRORS: tuple = ()

    def guard(self, callback: Callable, name: Optional[str] = None) -> Callable:
        """``callback`` wrapped by :func:`guarded`; one of :attr:`FATAL_ERRORS` makes the node
        :meth:`fail` (with :meth:`fatal_message`), and once it has failed no callback runs."""
        if self.FATAL_ERRORS:
            callback = self._ends_on_fatal(callback)
        wrapped = guarded(callback, logger=self.get_logger(), stats=self.callback_stats, name=name)
        if self.in_process is not None:
            return self.in_process.entry(wrapped)
        return wrapped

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

    def reject(self, input_name: str, error: InputRejected) -> None:
        """Count a dropped input by reason; log the first of each input, then every 100th."""
        self.rejects.count(input_name, error.reason)
        total = self.rejects.total(input_name)
        if total == 1 or total % 100 == 0:
            self.get_logger().warn(f"{input_name}: dropped ({error}) (x{total})")

    def read_stamped(self, input_name: str, msg, names: Sequence[str], need: Sequence[str],
                     stamp_ns: int, now_ns: Optional[int] = None) -> Optional[JointArrays]:
        """The checked fields of a stamped ``JointState`` input (:func:`read_joint_state`,
        and a stamp not ahead of the node's clock: :func:`check_stamp`), or None when it is
        dropped; a drop is counted by reason (:meth:`reject`). ``now_ns`` is the node clock
        (:meth:`now_ns`) the caller already read in this callback, read here when None."""
        try:
            arrays = read_joint_state(msg, names, need=need)
            check_stamp(stamp_ns, self.now_ns() if now_ns is None else now_ns)
        except InputRejected as error:
            self.reject(input_name, error)
            return None
        return arrays

    #: times the node started over because its time did (:meth:`time_restarted`)
    time_restarts = 0

    def time_restarted(self, stamp_ns: int, last_ns: Optional[int]) -> bool:
        """Whether a stamp at or before ``last_ns`` (the last one the node used) belongs to a
        time that started again: under ``use_sim_time`` the clock too is back before
        ``last_ns`` (a looping bag replay, a restarted simulation: ``/clock`` and the stamps
        jump back together). The caller then starts over (its stamp order and its state)
        instead of refusing every later input as ``stamp_not_advancing`` until the new time
        passes the old one, which a loop never does. On the wall clock, or with the clock
        still at or past ``last_ns`` (a duplicate, a reordered or a bad stamp, a clock jump
        back that the next valid tick undid), False: the stamp is refused as before. Counted
        (``time_restarts`` on ``/diagnostics``) and logged."""
        if last_ns is None or stamp_ns > last_ns:
            return False
        clock = self.get_clock()
        if not clock.ros_time_is_active or clock.now().nanoseconds >= last_ns:
            return False
        self.time_restarts += 1
        self.get_logger().info(f"time restarted (stamp {stamp_ns * 1e-9:.3f} s, clock "
                               f"{clock.now().nanoseconds * 1e-9:.3f} s, last "
                               f"{last_ns * 1e-9:.3f} s): starting over")
        return True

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

        subscription = self.create_subscription(msg_type, topic, on_message, qos)
        if self.in_process is not None:
            self.in_process.add_input(self, subscription, on_message)
        return subscription

    def create_publisher(self, msg_type, topic, qos_profile, **kwargs):
        """rclpy's publisher; in a container its in-process form (:class:`.intra.LocalPublisher`)."""
        publisher = super().create_publisher(msg_type, topic, qos_profile, **kwargs)
        container = getattr(self, "in_process", None)    # None while Node.__init__ runs
        return publisher if container is None else container.publisher(self, publisher)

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

    def refuse_live_changes(self, live_prefixes: tuple = ()) -> None:
        """Refuse, with the reason, every run-time change of a parameter except
        ``use_sim_time`` and names under ``live_prefixes`` (which the node validates and
        applies itself). Declarations made after this call still pass (rclpy runs the
        callback for them too), so a node may install it before its last declaration."""
        self.add_on_set_parameters_callback(read_only_except(
            self.get_name(), live_prefixes, declared=self.has_parameter))

    def fail(self, message: str, code: int = 1) -> None:
        """A fatal condition: log ``message`` once, stop spinning, exit with ``code``."""
        if not self.exit_code:
            self.exit_code = code
            self.get_logger().fatal(message)
        self.request_shutdown()

    @property
    def shutdown_requested(self) -> bool:
        return self._shutdown_requested.is_set()
