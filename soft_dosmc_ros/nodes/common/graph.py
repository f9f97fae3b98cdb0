"""Link matching, seen from both ends (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import QoSProfile


#: topics whose endpoints every node has; their matching says nothing about a data path
_GRAPH_NOISE = frozenset({"/rosout", "/parameter_events", "/diagnostics"})
MATCHED_PUBLISHERS = ".matched_publishers"
MATCHED_SUBSCRIBERS = ".matched_subscribers"


def matched_counts(node: Node) -> dict[str, str]:
    """``{"<topic>.matched_publishers": n, "<topic>.matched_subscribers": m}`` for the node's
    own subscriptions and publishers (the smallest count when it has several on one topic),
    the subscriptions a container serves in process included (``parked_subscriptions``:
    they are in the graph like any other).

    Only the node itself can see this side of a link; :class:`MatchGate` reads it from the
    node's diagnostics."""
    counts: dict[str, int] = {}
    subscriptions = [*node.subscriptions, *getattr(node, "parked_subscriptions", ())]
    for endpoints, suffix, count in ((subscriptions, MATCHED_PUBLISHERS,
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
