"""Motion-capture poses -> configuration ``q`` and velocity ``qd`` (``ConfigurationEstimator``).

Inputs: one ``geometry_msgs/PoseStamped`` per segment on ``topics.mocap_pattern`` with
``{rigid_body}`` replaced by ``arm.<segment>.mocap.rigid_body`` (default
``/vrpn_mocap/{rigid_body}/pose``), subscribed best effort (``SENSOR_QOS``) as vrpn_mocap
publishes.

Frames are assembled by header stamp: a frame is complete when every segment has a pose with
the same stamp (integer nanoseconds, exact match). A complete frame runs
``ConfigurationEstimator.update(stamp_s, poses)`` and publishes ``sensor_msgs/JointState`` on
``topics.joint_states`` (``/soft_arm/joint_states``): names = ``arm.coordinate_names``,
position = ``q``, velocity = ``qd``, header.stamp = the mocap stamp. Incomplete frames are
dropped once they are more than one period (``1 / scenario.rate_hz``) older than the newest
stamp seen, or as soon as a newer frame completes; poses older than the last published frame
are dropped as late. The estimator needs strictly increasing stamps, so frames are used in
stamp order only. (vrpn_mocap must stamp with the tracker time, ``use_vrpn_timestamps: true``,
so that all bodies of one frame carry the same stamp.)

Parameters: ``/**`` ``scenario.rate_hz`` and ``arm.*``; own section ``velocity.*`` (the velocity
estimator, validated by the core) and ``ik.iterations`` (default 1); ``topics.mocap_pattern``,
``topics.joint_states``. Nothing is live-changeable (restart to change).

Run: ``python -m soft_dosmc_ros.nodes.ik_node --ros-args --params-file config/paper_experiment.yaml``.
"""
from __future__ import annotations

import sys
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState

from ..core.config import Section
from ..core.errors import ConfigError
from ..core.estimation.configuration import ConfigurationEstimator
from ..core.model import arm_from_section
from .common import CONTROL_QOS, SENSOR_QOS, Diagnostics, SoftArmNode, run_node, ewma_latency, read_only_except, reject_unknown_groups
from .conversions import joint_state, ns_to_stamp, pose_to_matrix, stamp_to_ns

NODE_NAME = "ik_node"
#: top-level parameter groups this node accepts (anything else in its parameters is a typo)
GROUPS = {"scenario", "arm", "velocity", "ik", "topics", "use_sim_time", "qos_overrides",
          "start_type_description_service"}
MAX_PENDING = 16






class _Frame:
    __slots__ = ("poses", "have")

    def __init__(self, nseg: int) -> None:
        self.poses = np.full((nseg, 4, 4), np.nan)
        self.have = np.zeros(nseg, dtype=bool)


class IkNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        self.arm = arm_from_section(Section(self.param_tree("arm"), "arm"))
        scenario = Section(self.param_tree("scenario"), "scenario")
        self.rate_hz = scenario.float("rate_hz", 100.0, min=1.0, max=2000.0)
        self.period_ns = int(round(1e9 / self.rate_hz))
        self.origin_ns = None
        ik = Section(self.param_tree("ik"), "ik")
        iterations = ik.int("iterations", 1, min=0, max=20)
        ik.finish()
        self.estimator = ConfigurationEstimator(self.arm, self.param_tree("velocity"), iterations)
        self.est_state = self.estimator.initial_state()
        self.names = list(self.arm.coordinate_names)

        pattern = self.declare_topic("mocap_pattern", "/vrpn_mocap/{rigid_body}/pose")
        if "{rigid_body}" not in pattern:
            raise ConfigError(f"topics.mocap_pattern: expected a pattern containing "
                              f"'{{rigid_body}}', got {pattern!r}")
        self.pub = self.create_publisher(
            JointState, self.declare_topic("joint_states", "/soft_arm/joint_states"), CONTROL_QOS)
        self.diagnostics = Diagnostics(self)
        self.pose_topics = []
        for i, segment in enumerate(self.arm.segments):
            topic = pattern.format(rigid_body=segment.rigid_body)
            self.pose_topics.append(topic)
            self.subscribe(PoseStamped, topic, lambda msg, i=i: self._on_pose(i, msg), SENSOR_QOS,
                           watch_timeout_s=max(0.1, 5.0 / self.rate_hz), watch_name=segment.name)
            self.diagnostics.add_watch(self.watches[segment.name])
        self.frames: dict[int, _Frame] = {}
        self.newest_ns = None
        self.last_ns = None
        self.counts = {"frames": 0, "dropped_incomplete": 0, "late": 0, "rejected": 0,
                       "bad_pose": 0}
        self.residual = 0.0
        self.compute_s = 0.0
        self.diagnostics.add_task(self._diag)
        self.add_on_set_parameters_callback(read_only_except(NODE_NAME))

    # ------------------------------------------------------------------ parameters
    # ------------------------------------------------------------------ frames
    def _on_pose(self, index: int, msg: PoseStamped) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        ewma_latency(self.watches[self.arm.segments[index].name],
                      (self.get_clock().now().nanoseconds - stamp) * 1e-9)
        if self.last_ns is not None and stamp <= self.last_ns:
            self.counts["late"] += 1
            return
        frame = self.frames.get(stamp)
        if frame is None:
            frame = self.frames[stamp] = _Frame(len(self.arm.segments))
        try:
            pose_to_matrix(msg, out=frame.poses[index])
        except ValueError:                      # zero / non-finite quaternion
            frame.poses[index] = np.nan
            self.counts["bad_pose"] += 1
        frame.have[index] = True
        if self.newest_ns is None or stamp > self.newest_ns:
            self.newest_ns = stamp
        if frame.have.all():
            self._complete(stamp, frame)
        self._prune()

    def _prune(self) -> None:
        horizon = self.newest_ns - self.period_ns
        for stamp in [s for s in self.frames if s < horizon]:
            del self.frames[stamp]
            self.counts["dropped_incomplete"] += 1
        while len(self.frames) > MAX_PENDING:
            del self.frames[min(self.frames)]
            self.counts["dropped_incomplete"] += 1

    def _complete(self, stamp: int, frame: _Frame) -> None:
        # this frame and every older (incomplete) one leave the buffer: stamps must increase
        for older in [s for s in self.frames if s <= stamp]:
            if older != stamp:
                self.counts["dropped_incomplete"] += 1
            del self.frames[older]
        start = time.perf_counter()
        # Seconds since the first frame, from integer nanoseconds: absolute epoch seconds as a
        # float resolve only ~2.4e-7 s, which would put a 1e-5 relative error on every dt.
        if self.origin_ns is None:
            self.origin_ns = stamp
        estimate, self.est_state = self.estimator.update(
            self.est_state, (stamp - self.origin_ns) * 1e-9, frame.poses)
        if estimate is None:
            self.counts["rejected"] += 1
            return
        if not (np.isfinite(estimate.q).all() and np.isfinite(estimate.qd).all()):
            self.counts["rejected"] += 1
            return
        self.last_ns = stamp
        self.pub.publish(joint_state(self.names, ns_to_stamp(stamp), position=estimate.q,
                                     velocity=estimate.qd))
        self.counts["frames"] += 1
        self.residual = float(np.max(estimate.residual)) if estimate.residual.size else 0.0
        self.compute_s = time.perf_counter() - start

    def _diag(self):
        values = dict(self.counts)
        values.update({"pending_frames": len(self.frames), "ik_residual_max": f"{self.residual:.3g}",
                       "compute_ms": f"{self.compute_s * 1e3:.3f}",
                       "rate_hz_expected": self.rate_hz,
                       "joint_states.subscribers": self.pub.get_subscription_count()})
        level, message = Diagnostics.OK, ""
        if self.counts["frames"] == 0:
            level, message = Diagnostics.WARN, "no complete mocap frame yet"
        return level, message, values


def main(args=None) -> int:
    return run_node(IkNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
