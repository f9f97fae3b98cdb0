"""QoS profiles of the package's topics (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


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
