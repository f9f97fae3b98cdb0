"""Test-only fault hook of the chain nodes (part of :mod:`soft_dosmc_ros.nodes.common`).

``benchmarks/fault_matrix.py`` and ``test/test_faults_*_graph.py`` need a node whose main
callback raises, on cue, inside the :func:`~.callbacks.guarded` wrapper, as a bug in the
control code would. :class:`CallbackFault` is that cue, one implementation used by
``ik_node`` (``_on_pose``), ``observer_node`` and ``controller_node`` (``_on_state``) and
``pressure_node`` (``_on_tau``):

* parameter ``fault.raise_after_n_callbacks`` (int, default 0 = off, start-up only): the
  first N calls of the main callback run normally, every later one raises
  :class:`InjectedFault` before doing anything (a persistent fault: the node stays alive and
  its output stops, so what the graph downstream does about a silent node is what is
  measured). The node logs a warning at start when the hook is armed.

Production parameter files never set it (``test/test_faults_sim_graph.py`` checks every
``config/*.yaml``); a node whose file sets the group gets it, because ``fault`` is one of the
groups the four nodes accept.
"""
from __future__ import annotations

from ...core.errors import ConfigError

#: the parameter group of the hook (one of the accepted groups of the four chain nodes)
FAULT_GROUP = "fault"
RAISE_AFTER = "fault.raise_after_n_callbacks"


class InjectedFault(RuntimeError):
    """The exception :class:`CallbackFault` raises on cue."""


class CallbackFault:
    """``check()`` at the top of a node's main callback; raises once the cue has passed."""

    def __init__(self, node) -> None:
        after = node.declare_value(RAISE_AFTER, 0, "TEST ONLY: the main callback raises from "
                                   "call N+1 on (0: never)")
        if not isinstance(after, int) or after < 0:
            raise ConfigError(f"{RAISE_AFTER}: expected an integer >= 0, got {after!r}")
        self.after = after
        self.calls = 0
        if after:
            node.get_logger().warn(f"TEST FAULT HOOK ARMED: {RAISE_AFTER}={after}; the main "
                                   f"callback raises from call {after + 1} on")

    def check(self) -> None:
        if not self.after:
            return
        self.calls += 1
        if self.calls > self.after:
            raise InjectedFault(f"injected fault ({RAISE_AFTER}={self.after}, call {self.calls})")
