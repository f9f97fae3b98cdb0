"""The estimation/control chain in one process: ik_node, observer_node, controller_node and
pressure_node on one executor (``common.run_nodes``).

The same four nodes with the same names, parameters, topics, QoS, diagnostics and shutdown
behaviour as when they run as separate executables; only the process boundary goes. A mocap
frame then crosses one process (plant or mocap driver -> container) instead of four, so the
chain's latency is its computation plus one DDS hop, and a 2-core machine does not switch
between four Python processes per tick. The messages between the four are handed over in
process (``common.intra``: the publisher's message object goes to the subscriber's callback,
queued until the running callback has returned, without serialization, DDS take or executor
wake-up), and still go out on DDS whenever something outside listens (recorders, probes,
``ros2 topic echo``); the graph keeps every endpoint of separate nodes. A fault in one node's
callback is caught and counted by that node as before. ``SOFT_DOSMC_IN_PROCESS=0`` sends
every message over DDS instead.

Run: ``ros2 run soft_dosmc_ros chain_container --ros-args --params-file FILE`` (add
``-p use_sim_time:=true`` in lockstep). ``scripts/run_sim.sh --container`` uses it.
"""
from __future__ import annotations

import sys

from .common import run_nodes
from .controller_node import ControllerNode
from .ik_node import IkNode
from .observer_node import ObserverNode
from .pressure_node import PressureNode

#: downstream first, so that each node's subscriber exists before its upstream publishes
CHAIN = (PressureNode, ControllerNode, ObserverNode, IkNode)


def main(args=None) -> int:
    return run_nodes(CHAIN, args=args, in_process=True)


if __name__ == "__main__":
    sys.exit(main())
