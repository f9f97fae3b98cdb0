"""Process main: run_node / run_nodes (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

import contextlib
import faulthandler
import os
import signal
import traceback
from typing import Any, Callable, Optional, Sequence

import rclpy
import rclpy.logging
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from ...processes import end_with_parent
from . import intra


#: environment variable naming the process whose death must stop this one (scripts/lib.sh)
PARENT_ENV = "SDR_PARENT_PID"


def follow_parent() -> bool:
    """Stop (SIGTERM, handled like any other) when the process named by ``SDR_PARENT_PID``
    dies, even by SIGKILL: the orchestration scripts start every node in a session of its own
    (so that no signal meant for the script reaches it unasked), and without this a killed
    script would leave its nodes, and the valves they drive, running. Linux only
    (:func:`soft_dosmc_ros.processes.end_with_parent`). Returns whether the process follows a
    parent."""
    parent = os.environ.get(PARENT_ENV, "")
    if not parent.isdigit():
        return False
    return end_with_parent(int(parent))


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
    """Our SIGINT/SIGTERM/SIGHUP handlers: the first signal requests shutdown; a second
    SIGINT raises KeyboardInterrupt (a second Ctrl-C escapes a shutdown hung in Python code).
    A repeated SIGTERM or SIGHUP (a supervisor stopping again, the parent's death signal, a
    hangup) changes nothing: it must not cut the safe-state publication short."""

    def __init__(self) -> None:
        self.signum: Optional[int] = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            self._previous[signum] = signal.signal(signum, self._handle)

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.signum = signum


def _node_label(node_class, kwargs) -> str:
    return kwargs.get("node_name") or getattr(node_class, "NODE_NAME", None) or node_class.__name__


#: longest tear-down (executor, nodes, context) after the shutdown hooks ran, s
TEARDOWN_TIMEOUT_S = 5.0


def run_node(node_class: Callable[..., Node], args: Optional[Sequence[str]] = None,
             spin_timeout_s: float = 0.1, **kwargs) -> int:
    """The ``main()`` body of every node; returns the process exit code (see module docstring)."""
    return run_nodes([node_class], args=args, spin_timeout_s=spin_timeout_s, in_process=False,
                     **kwargs)


def run_nodes(node_classes: Sequence[Callable[..., Node]], args: Optional[Sequence[str]] = None,
              spin_timeout_s: float = 0.1, in_process: Optional[bool] = None, **kwargs) -> int:
    """Several nodes in one process and one executor (a launch-free node container).

    Each node keeps its name, its parameters (from the same ``--ros-args``: every node reads
    its own section of a params file) and its topics; other processes see the same graph, and
    one hop costs no process switch. With ``in_process`` (default: when there is more than one
    node; ``SOFT_DOSMC_IN_PROCESS=0`` turns it off) a message from one of these nodes to
    another is handed over in process (:mod:`.intra`): no serialization, DDS take or executor
    wake-up, while DDS still carries it to every listener outside. A configuration error in
    any node is exit 2 before anything spins; a shutdown requested by any node (or a signal)
    stops all of them, and each one's ``on_shutdown`` runs while the context is valid."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    latch = _SignalLatch()
    latch.install()
    follow_parent()
    nodes: list = []
    executor = None
    container = intra.Container() if intra.wanted(in_process, len(node_classes)) else None
    code = 0
    try:
        with container.building() if container is not None else contextlib.nullcontext():
            for node_class in node_classes:
                try:
                    nodes.append(node_class(**kwargs))
                except (ValueError, ParameterException) as error:
                    logger = rclpy.logging.get_logger(_node_label(node_class, kwargs))
                    logger.error(f"invalid configuration: {error}")
                    return 2
        if container is not None:
            served = container.finalize()
            nodes[0].get_logger().info("in-process delivery: " + ("; ".join(served) or "none"))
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
            if container is not None:
                container.after_spin()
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
            if container is not None:
                container.close()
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
