"""In-process delivery between the nodes of one container (part of
:mod:`soft_dosmc_ros.nodes.common`).

``run_nodes`` runs several nodes in one process on one executor (``chain_container``, the
empty chain's relays). Without this module a message from one of them to another still went
through DDS: serialized, written, taken, deserialized, and an executor wake-up per hop. With
it, as in ROS 2 C++ intra-process communication:

* a publisher of a container node hands its message object to the callbacks of the
  container's subscriptions on the same (resolved) topic, with the same message type and a
  QoS DDS would match (a reliable reader needs a reliable writer, a transient-local reader a
  transient-local writer): no serialization, no take, no executor wake-up;
* the message still goes out on DDS whenever someone outside the container listens (a
  recorder, the lockstep plant, a probe, ``ros2 topic echo``): the DDS write is skipped only
  while the publisher has no reader but the container's own parked ones (below), which
  changes nothing for anybody (volatile durability: nobody could get it later either;
  a transient-local publisher always writes);
* the subscriber does not also process the DDS copy. Its DDS subscription is *parked*: it
  exists, so the ROS graph is the one of separate nodes (``ros2 topic info``, the scripts'
  ``wait_for_graph`` counts, ``MatchGate`` through ``matched_counts``, which reports parked
  readers too), but no executor ever takes from it (it is not in the node's subscription
  list, which is what rclpy's executors walk). Dropping copies by their publisher instead,
  as rclcpp does, needs the publisher's GID of every message: rclpy's message info is
  unusable with the EventsExecutor here (a two-argument callback fails with ``SystemError``)
  and would still pay a take, a deserialization and a wake-up per copy, the cost this
  removes. Not creating the DDS subscription at all would change the graph that the
  scripts and the match gate count;
* a publisher *outside* the container on a topic served in process: its messages would
  reach only the parked reader. Every :data:`POLL_S` seconds the container compares each
  parked reader's matched writers with its own; a topic with more goes back
  to DDS for good (its parked subscriptions are emptied of the copies they hold and handed
  to the executor, the container's publishers stop delivering it in process), so the
  subscribers hear every publisher as separate nodes do. Logged once, and named in
  ``/diagnostics`` (``in_process.dds_fallback``).

Re-entrancy: delivery is queued, not a nested call. Every callback the executor runs for a
container node goes through :meth:`Container.entry` (``SoftArmNode.guard`` applies it);
messages published while a callback runs wait in one FIFO, and when the outermost callback
has returned, :meth:`Container.drain` runs their subscribers' callbacks one after the other,
each to its end, their own publications joining the back of the queue. So a node's callback
never starts while another callback (of any node) is half done, as under the executor alone;
one mocap frame flows ik -> observer -> controller -> pressure in one drain, in publication
order, with no stack growing per hop. Each delivered callback is the subscription's own
guarded callback: a fault in it is caught and counted by its node (``callback_exceptions``),
the publisher and the other subscribers go on. A publication outside any callback (an
``on_shutdown`` hook) is drained at once.

A published message must not be changed afterwards: its subscribers read it later in the
same drain (the package's nodes build a new message per publication; the empty chain's
relays refill one message per output, at most once per drain).

Switch: ``run_nodes(..., in_process=)`` (default: on when it runs more than one node);
``SOFT_DOSMC_IN_PROCESS=0`` turns it off (every message over DDS, as before). Separate
executables (``run_node``) never use it.
"""
from __future__ import annotations

import contextlib
import os
import time
from collections import deque
from typing import Callable, Iterator, Optional

from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

#: environment switch: 0 / off / false / no = every message over DDS, as before this module
ENV = "SOFT_DOSMC_IN_PROCESS"
#: how often the graph is checked for publishers outside the container, s
POLL_S = 0.5

_building: Optional["Container"] = None


def wanted(in_process: Optional[bool], node_count: int) -> bool:
    """Whether ``run_nodes`` uses in-process delivery: the environment can only turn it off."""
    if os.environ.get(ENV, "").strip().lower() in ("0", "off", "false", "no"):
        return False
    return node_count > 1 if in_process is None else bool(in_process)


def building() -> Optional["Container"]:
    """The container whose nodes are being constructed (read by ``SoftArmNode.__init__``)."""
    return _building


def compatible(writer_qos, reader_qos) -> bool:
    """Whether DDS would match a writer and a reader of these QoS (the two policies our
    profiles set that matching checks)."""
    if (reader_qos.reliability == ReliabilityPolicy.RELIABLE
            and writer_qos.reliability != ReliabilityPolicy.RELIABLE):
        return False
    if (reader_qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
            and writer_qos.durability != DurabilityPolicy.TRANSIENT_LOCAL):
        return False
    return True


class _Input:
    """A subscription of a container node (``SoftArmNode.subscribe``)."""

    __slots__ = ("node", "subscription", "deliver", "topic", "parked", "delivered")

    def __init__(self, node, subscription, deliver: Callable) -> None:
        self.node = node
        self.subscription = subscription
        self.deliver = deliver
        self.topic = subscription.topic_name
        self.parked = False
        self.delivered = 0


class LocalPublisher:
    """What ``create_publisher`` returns in a container: the rclpy publisher (every other
    attribute is its own) whose ``publish`` also queues the message for the container's
    subscribers of the topic (:mod:`module doc <soft_dosmc_ros.nodes.common.intra>`)."""

    __slots__ = ("_publisher", "_container", "node", "msg_type", "topic", "links", "_always_dds")

    def __init__(self, container: "Container", node, publisher) -> None:
        self._publisher = publisher
        self._container = container
        self.node = node
        self.msg_type = publisher.msg_type
        self.topic = publisher.topic_name
        self.links: tuple = ()          # the parked inputs it delivers to (set by link())
        self._always_dds = publisher.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL

    def publish(self, msg) -> None:
        links = self.links
        if not links or not isinstance(msg, self.msg_type):
            self._publisher.publish(msg)           # bytes, a wrong type: rclpy's own path
            return
        # every parked reader on the topic is one of links: more readers = someone outside
        if self._always_dds or self._publisher.get_subscription_count() > len(links):
            self._publisher.publish(msg)
        container = self._container
        queue = container.queue
        for link in links:
            queue.append((link, msg))
        if container.depth == 0:
            container.drain()

    def __getattr__(self, name):
        return getattr(self._publisher, name)


class Container:
    """The in-process links of one ``run_nodes`` process."""

    def __init__(self) -> None:
        self.queue: deque = deque()
        self.depth = 0
        self._publishers: list[LocalPublisher] = []
        self._inputs: list[_Input] = []
        self._fallback: dict[str, int] = {}     # topic -> outside publishers seen
        self._next_poll = 0.0

    # ------------------------------------------------------------------ construction
    @contextlib.contextmanager
    def building(self) -> Iterator["Container"]:
        """Nodes constructed inside this block belong to the container."""
        global _building
        _building = self
        try:
            yield self
        finally:
            _building = None

    def publisher(self, node, publisher) -> LocalPublisher:
        local = LocalPublisher(self, node, publisher)
        self._publishers.append(local)
        return local

    def add_input(self, node, subscription, deliver: Callable) -> None:
        self._inputs.append(_Input(node, subscription, deliver))

    def finalize(self) -> list[str]:
        """Link every input to the container's publishers of its topic and park the DDS
        subscriptions of the linked ones; call once, after the nodes are built and before
        the executor has them. Returns one line per topic served in process."""
        for item in self._inputs:
            if self._writers(item) and _park(item):
                item.parked = True
        self._link()
        lines = []
        for topic in sorted({item.topic for item in self._inputs if item.parked}):
            writers = sorted({p.node.get_name() for p in self._publishers if p.topic == topic
                              and p.links})
            readers = [item.node.get_name() for item in self._inputs
                       if item.parked and item.topic == topic]
            lines.append(f"{topic} ({', '.join(writers)} -> {', '.join(readers)})")
        return lines

    def _writers(self, item: _Input) -> list[LocalPublisher]:
        sub = item.subscription
        return [p for p in self._publishers if p.topic == item.topic and p.msg_type is sub.msg_type
                and compatible(p.qos_profile, sub.qos_profile)]

    def _link(self) -> None:
        for publisher in self._publishers:
            publisher.links = tuple(
                item for item in self._inputs if item.parked and item.topic == publisher.topic
                and publisher in self._writers(item))

    # ------------------------------------------------------------------ delivery
    def entry(self, callback: Callable) -> Callable:
        """``callback`` as an executor entry point: what it publishes is delivered when the
        outermost entry returns (:meth:`drain`)."""

        def run(*args, **kwargs):
            self.depth += 1
            try:
                return callback(*args, **kwargs)
            finally:
                self.depth -= 1
                if self.depth == 0 and self.queue:
                    self.drain()

        run.__wrapped__ = callback
        return run

    def drain(self) -> None:
        """Run the queued deliveries in order, each to its end (its publications queue)."""
        queue = self.queue
        self.depth += 1
        try:
            while queue:
                item, msg = queue.popleft()
                item.delivered += 1
                item.deliver(msg)       # the node's guarded callback: it never raises
        finally:
            self.depth -= 1

    def after_spin(self) -> None:
        """Between two executor turns (``run_nodes``): anything left, and the graph check."""
        if self.queue and self.depth == 0:
            self.drain()
        now = time.monotonic()
        if now >= self._next_poll:
            self._next_poll = now + POLL_S
            self.check_outside()

    # ------------------------------------------------------------------ outside publishers
    def check_outside(self) -> None:
        """A served topic with a publisher outside the container goes back to DDS: a parked
        reader matched by more writers than the container's own (its matched count, one rmw
        call; no graph query)."""
        for item in [item for item in self._inputs if item.parked]:
            if not item.parked:                  # gone back to DDS with an earlier one
                continue
            outside = item.subscription.get_publisher_count() - len(self._writers(item))
            if outside > 0:
                self._to_dds(item.topic, outside)

    def _to_dds(self, topic: str, outside: int) -> None:
        self._fallback[topic] = outside
        readers = [item for item in self._inputs if item.parked and item.topic == topic]
        for item in readers:
            _unpark(item)
            item.parked = False
        self._link()
        readers[0].node.get_logger().warn(
            f"in-process delivery of {topic} off: {outside} publisher(s) outside this "
            f"process; " + ", ".join(item.node.get_name() for item in readers)
            + " take it from DDS from now on, as separate nodes do")

    # ------------------------------------------------------------------ reports, teardown
    def report(self, node) -> dict[str, str]:
        """The node's ``/diagnostics`` values of in-process delivery."""
        served = [item for item in self._inputs if item.node is node and item.parked]
        values = {"in_process.inputs": ",".join(item.topic for item in served) or "-",
                  "in_process.delivered": str(sum(item.delivered for item in self._inputs
                                                  if item.node is node))}
        fallback = [t for t in self._fallback
                    if any(item.node is node and item.topic == t for item in self._inputs)]
        if fallback:
            values["in_process.dds_fallback"] = ",".join(fallback)
        return values

    def close(self) -> None:
        """Destroy the parked subscriptions (the node's ``destroy_node`` does not see them);
        after the executor has let the nodes go, before they are destroyed."""
        for item in self._inputs:
            if item.parked:
                item.parked = False
                _drop_parked(item)
                try:
                    item.subscription.destroy()
                except Exception:  # noqa: BLE001 - tear-down goes on
                    pass
        for publisher in self._publishers:
            publisher.links = ()
        self.queue.clear()


# rclpy's executors run the subscriptions a node lists (``Node.subscriptions``, from the
# node's ``_subscriptions``); a subscription taken out of that list stays in the graph,
# matched, and is never taken from. Without that list (another rclpy), nothing is parked and
# the link stays on DDS.

def _park(item: _Input) -> bool:
    listed = getattr(item.node, "_subscriptions", None)
    if not isinstance(listed, list) or item.subscription not in listed:
        return False
    listed.remove(item.subscription)
    item.node.parked_subscriptions.append(item.subscription)
    return True


def _drop_parked(item: _Input) -> None:
    parked = item.node.parked_subscriptions
    if item.subscription in parked:
        parked.remove(item.subscription)


def _unpark(item: _Input) -> None:
    """Hand a parked subscription to the executor, without the copies of messages that were
    delivered in process meanwhile (its reader holds the last few)."""
    sub = item.subscription
    with sub.handle:
        while sub.handle.take_message(sub.msg_type, sub.raw) is not None:
            pass
    _drop_parked(item)
    item.node._subscriptions.append(sub)           # noqa: SLF001 - see _park
    item.node._wake_executor()                      # noqa: SLF001 - it re-reads the list
