"""The scenario's reference schedule ``q_d(t)``, ``qd_d(t)``, ``qdd_d(t)`` (``load_reference``).

Output: ``topics.reference`` (``/soft_arm/reference``, ``JointState``, reliable): names =
``reference.coordinates`` (must be the controlled coordinates, in order, as offline), position
= ``q_d``, velocity = ``qd_d``, effort = ``qdd_d``, header.stamp = the node-clock time ``t`` the
values belong to.

When it publishes (``publish_mode``, default ``auto``):

* ``timer``: a timer on the node clock at ``scenario.rate_hz`` (with ``use_sim_time`` it follows
  ``/clock``; without ``/clock`` it never fires), stamp = ``now``;
* ``clock``: at every ``/clock`` message that advances the time (best effort subscription, as
  rclpy's own), stamp = that clock value. This is the lockstep rule: whatever rate the
  simulator publishes ``/clock`` at, a reference stamped ``t_k`` exists for every control
  instant ``t_k`` the clock passes through, and ``controller_node`` (``sync_reference``) picks
  the newest reference stamped at or before its tick.
* ``auto``: ``clock`` when ``use_sim_time`` is true, else ``timer``.

Schedule time (``time_origin``, default ``auto``): ``absolute`` evaluates the schedule at the
clock time itself (a simulation starting at t = 0), ``first_tick`` at the time since the first
publication (wall clock); ``auto`` = ``absolute`` with ``use_sim_time``, else ``first_tick``.
If the clock jumps back (a restarted simulation or bag), publication restarts from there.
A ``/clock`` before the epoch (``sec < 0``) is dropped (``rejects.clock.negative_time``).

Parameters: ``/**`` ``scenario.rate_hz``, ``scenario.controlled_segments``, ``arm.*``; own
``reference.*`` (kinds steps / ramps / circle, validated by the core), ``publish_mode``,
``time_origin``, ``topics.reference``. All start-up only.

Run: ``python -m soft_dosmc_ros.nodes.reference_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import sys

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from ..core.config import Section
from ..core.errors import ConfigError
from ..core.simulation.reference import load_reference
from .common import OUTPUT_QOS, Diagnostics, SoftArmNode, run_node, reject_unknown_groups
from .conversions import joint_state, ns_to_stamp, stamp_to_ns

NODE_NAME = "reference_node"
GROUPS = {"scenario", "arm", "reference", "publish_mode", "time_origin", "topics",
          "use_sim_time", "qos_overrides", "start_type_description_service"}
CLOCK_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                       depth=10, durability=DurabilityPolicy.VOLATILE)


def _choice(node: SoftArmNode, name: str, choices: tuple, description: str) -> str:
    value = node.declare_value(name, choices[0], description)
    if value not in choices:
        raise ConfigError(f"{name}: expected one of {list(choices)}, got {value!r}")
    return value


class ReferenceNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        self.rate_hz, controlled = self.scenario_coordinates()      # no model, no numba
        controlled = list(controlled)
        self.schedule = load_reference(Section(self.param_tree("reference"), "reference"))
        if list(self.schedule.coordinates) != controlled:
            raise ConfigError(f"reference.coordinates: expected {controlled} (the controlled "
                              f"coordinates, in order), got {list(self.schedule.coordinates)}")
        self.names = list(self.schedule.coordinates)

        sim = bool(self.get_parameter("use_sim_time").value)
        mode = _choice(self, "publish_mode", ("auto", "timer", "clock"),
                       "timer (node-clock timer at scenario.rate_hz) or clock (every /clock tick)")
        origin = _choice(self, "time_origin", ("auto", "absolute", "first_tick"),
                         "schedule time: the clock time itself, or the time since the first tick")
        self.mode = ("clock" if sim else "timer") if mode == "auto" else mode
        self.absolute = sim if origin == "auto" else origin == "absolute"
        self.pub = self.create_publisher(
            JointState, self.declare_topic("reference", "/soft_arm/reference"), OUTPUT_QOS)
        self.origin_ns = None
        self.last_ns = None
        self.count = 0
        self.t = None
        if self.mode == "timer":
            self.every(1.0 / self.rate_hz, self._on_timer, name="reference timer")
        else:
            self.subscribe(Clock, "/clock", self._on_clock, CLOCK_QOS, watch_name="clock",
                           watch_timeout_s=1.0)
        self.diagnostics = Diagnostics(self)
        if "clock" in self.watches:
            self.diagnostics.add_watch(self.watches["clock"])
        self.diagnostics.add_task(self._diag)
        self.refuse_live_changes()

    def _publish_at(self, now_ns: int) -> None:
        if self.last_ns is not None and now_ns < self.last_ns:
            self.get_logger().info("clock jumped back: restarting the reference")
            self.origin_ns = None
        if self.origin_ns is None:
            self.origin_ns = 0 if self.absolute else now_ns
        self.last_ns = now_ns
        self.t = (now_ns - self.origin_ns) * 1e-9
        q_d, qd_d, qdd_d = self.schedule.at(self.t)
        self.pub.publish(joint_state(self.names, ns_to_stamp(now_ns), position=q_d,
                                     velocity=qd_d, effort=qdd_d))
        self.count += 1

    def _on_timer(self) -> None:
        self._publish_at(self.get_clock().now().nanoseconds)

    def _on_clock(self, msg: Clock) -> None:
        # not a time: dropped (under use_sim_time the time source already counted it)
        if self.negative_clock(msg, count=not self.get_clock().ros_time_is_active):
            return
        now_ns = stamp_to_ns(msg.clock)
        if self.last_ns is not None and now_ns == self.last_ns:
            return                             # not advancing: already published
        self._publish_at(now_ns)

    def _diag(self):
        values = {"mode": self.mode, "time_origin": "absolute" if self.absolute else "first_tick",
                  "published": self.count, "reference.subscribers": self.pub.get_subscription_count(),
                  "t_s": "none" if self.t is None else f"{self.t:.3f}"}
        if self.count == 0:
            return Diagnostics.WARN, ("waiting for /clock" if self.mode == "clock" or
                                      self.get_parameter("use_sim_time").value
                                      else "not published yet"), values
        return Diagnostics.OK, "", values


def main(args=None) -> int:
    return run_node(ReferenceNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
