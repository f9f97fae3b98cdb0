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

Clocks: message stamps use the node clock (``use_sim_time`` honoured; ``SoftArmNode.now_ns``
reads it in integer ns without an rclpy ``Time`` on the per-tick paths). Watchdogs
(``InputWatch``), the diagnostics timer and ``every(..., steady=True)`` run on the steady wall
clock on purpose: a stopped simulation clock must not hide a dead input, and with
``use_sim_time`` and no ``/clock`` ROS-time timers never fire.

Executor: ``rclpy.experimental.EventsExecutor`` when importable, else
``SingleThreadedExecutor`` (env ``SOFT_DOSMC_EXECUTOR=single`` forces the latter). It is driven
with ``spin_once(timeout)`` from the main thread: a blocking ``spin()`` of the EventsExecutor
never returns to the interpreter, so Python signal handlers would not run (checked here).

Layout of this package (each part imports only what it needs; everything is re-exported
here, so ``from .common import X`` is the one import the nodes use):

* ``qos.py`` - the QoS profiles (``SENSOR_QOS``, ``CONTROL_QOS``, ``OUTPUT_QOS``);
* ``callbacks.py`` - ``guarded`` callbacks and their ``CallbackStats``;
* ``watch.py`` - ``InputWatch``, the per-input watchdog;
* ``diagnostics.py`` - ``Diagnostics``, the node's ``/diagnostics`` status;
* ``graph.py`` - ``matched_counts`` and ``MatchGate`` (links confirmed from both ends);
* ``parameters.py`` - declared parameter groups and the set-parameters callbacks;
* ``node.py`` - ``SoftArmNode``, the base class;
* ``process.py`` - the executor, signal handling and ``run_node`` / ``run_nodes``;
* ``intra.py`` - in-process delivery between the nodes of one ``run_nodes`` container;
* ``rejects.py`` - input checks and their counts by reason (``rejects.<input>.<reason>``).
"""
from __future__ import annotations

from .. import NODE_MODULES, resolve_executable  # noqa: F401  (re-exported)
from .callbacks import CallbackStats, guarded
from .diagnostics import Diagnostics
from .graph import MATCHED_PUBLISHERS, MATCHED_SUBSCRIBERS, MatchGate, matched_counts
from .node import SoftArmNode
from .parameters import _ParamGroup, read_only_except, reject_unknown_groups  # noqa: F401
from .process import TEARDOWN_TIMEOUT_S, make_executor, run_node, run_nodes
from .qos import CONTROL_QOS, OUTPUT_QOS, SENSOR_QOS
from .rejects import (InputRejected, Rejects, check_command, check_stamp, check_values,
                      read_joint_state)
from .watch import InputWatch, ewma_latency

__all__ = [
    "SENSOR_QOS", "CONTROL_QOS", "OUTPUT_QOS", "guarded", "CallbackStats", "InputWatch",
    "Diagnostics", "SoftArmNode", "run_node", "run_nodes", "make_executor",
    "resolve_executable", "NODE_MODULES", "matched_counts", "MatchGate", "MATCHED_PUBLISHERS",
    "MATCHED_SUBSCRIBERS", "ewma_latency", "read_only_except", "reject_unknown_groups",
    "TEARDOWN_TIMEOUT_S", "InputRejected", "Rejects", "check_command", "check_stamp",
    "check_values", "read_joint_state",
]
