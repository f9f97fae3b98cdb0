"""/diagnostics publisher (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from .graph import matched_counts
from .watch import InputWatch

if TYPE_CHECKING:
    from .node import SoftArmNode


class Diagnostics:
    """Publishes one ``DiagnosticStatus`` for the node on ``/diagnostics`` (about 1 Hz).

    The status aggregates: every registered :class:`InputWatch` (stale -> WARN), the callback
    exception count (> 0 -> WARN), the node's input rejects by reason (``rejects.*``), the
    matched counts of the node's endpoints
    (:func:`matched_counts`, read by :class:`MatchGate`), in a container the in-process
    delivery (``in_process.*``, :meth:`.intra.Container.report`), and any ``add_task(fn)`` where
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
        values["time_restarts"] = str(self._node.time_restarts)
        values.update({k: str(v) for k, v in self._node.rejects.values().items()})
        values.update(matched_counts(self._node))
        container = getattr(self._node, "in_process", None)
        if container is not None:
            values.update(container.report(self._node))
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
