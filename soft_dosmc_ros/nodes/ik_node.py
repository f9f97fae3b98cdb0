"""Motion-capture poses -> configuration ``q`` and velocity ``qd`` (``ConfigurationEstimator``).

Inputs: one pose per segment, the segment's rigid body being ``arm.<segment>.mocap.rigid_body``.
``mocap.input`` selects the message shape the lab's mocap driver publishes (the shapes
``bags.read_mocap`` reads from bags), all subscribed best effort (``SENSOR_QOS``):

* ``pose`` (default): one ``geometry_msgs/PoseStamped`` per segment on ``topics.mocap_pattern``
  with ``{rigid_body}`` replaced by the rigid-body name (default
  ``/vrpn_mocap/{rigid_body}/pose``), as vrpn_mocap publishes;
* ``transform``: one ``geometry_msgs/TransformStamped`` per segment, topic from the same
  ``topics.mocap_pattern`` (set it, e.g. ``/mocap/{rigid_body}/transform``); the
  ``child_frame_id`` is not checked;
* ``tf``: ``tf2_msgs/TFMessage`` on ``topics.mocap_tf`` (default ``/tf``); a segment's pose is
  the transform whose ``child_frame_id`` (a leading ``/`` ignored) is its rigid-body name, with
  that transform's own header stamp; one message may carry several segments;
* ``rigid_bodies``: ``mocap4r2_msgs/RigidBodies`` on ``topics.mocap_rigid_bodies`` (default
  ``/rigid_bodies``); a segment's pose is the ``pose`` of the body whose ``rigid_body_name``
  is its rigid-body name, stamped with the message header's stamp.

Transforms and bodies of anything that is not a segment are ignored (diagnostics
``ignored_bodies``). ``tf2_msgs`` and ``mocap4r2_msgs`` are imported only when selected; when
missing the node exits 2 at start-up naming the package to install (``ros-jazzy-tf2-msgs``,
``ros-jazzy-mocap4r2-msgs``).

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

Rejects (``/diagnostics`` ``rejects.mocap.<reason>``, ``common.rejects``): a pose with a zero
or non-finite quaternion completes its frame, which is then rejected (``bad_quaternion``; a
non-unit one is normalised and used); a pose with a non-finite or out-of-range position, or a
stamp more than ``common.rejects.FUTURE_TOLERANCE_S`` ahead of the node clock, is dropped and
leaves its frame open (``non_finite``, ``out_of_range``, ``stamp_future``: such a stamp would
otherwise prune every later frame; ``wrong_frame``: with ``mocap.frame_id`` set, a pose whose
header ``frame_id`` names another frame, a leading ``/`` ignored); late poses count as
``stamp_not_advancing`` (unless the sim clock is back before the last frame too: a looping
replay or a restarted simulation, ``SoftArmNode.time_restarted``; the node then starts over:
no frame, a fresh estimator). The mocap
clock must therefore agree with the host's within that tolerance.

Parameters: ``/**`` ``scenario.rate_hz`` and ``arm.*``; own section ``velocity.*`` (the velocity
estimator, validated by the core), ``ik.iterations`` (default 1), ``mocap.input`` (pose |
transform | tf | rigid_bodies, default pose) and ``mocap.frame_id`` (the mocap world's frame,
e.g. vrpn_mocap's ``frame_id``, default ``world``; empty in this node's defaults = not checked,
the shipped scenarios set ``world``); ``topics.mocap_pattern`` (pose, transform),
``topics.mocap_tf`` (tf), ``topics.mocap_rigid_bodies`` (rigid_bodies), ``topics.joint_states``.
Nothing is live-changeable (restart to change).

Run: ``python -m soft_dosmc_ros.nodes.ik_node --ros-args --params-file config/paper_experiment.yaml``
(add ``-p mocap.input:=tf`` for a /tf-publishing mocap driver).
"""
from __future__ import annotations

import importlib
import sys
import time
from typing import Callable, Iterable, Mapping, Optional

import numpy as np
from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import JointState

from ..core.arrays import all_finite
from ..core.config import Section
from ..core.errors import ConfigError
from ..core.estimation.configuration import ConfigurationEstimator
from ..core.model import arm_from_section
from ..core.simulation.scenario import MOCAP_INPUT_TYPES, MocapInput
from .common import OUTPUT_QOS, SENSOR_QOS, Diagnostics, SoftArmNode, run_node, ewma_latency, reject_unknown_groups
from .common import InputRejected, check_stamp, check_values
from .common.faults import FAULT_GROUP, CallbackFault
from .conversions import joint_state, ns_to_stamp, pose_to_matrix, stamp_to_ns, transform_to_matrix

NODE_NAME = "ik_node"
#: top-level parameter groups this node accepts (anything else in its parameters is a typo)
GROUPS = {"scenario", "arm", "velocity", "ik", "mocap", "topics", "use_sim_time",
          "qos_overrides", "start_type_description_service", FAULT_GROUP}
MAX_PENDING = 16

#: values of ``mocap.input`` (the scenario loader reads the same parameters: ``MocapInput``)
MOCAP_INPUTS = tuple(MOCAP_INPUT_TYPES)
_DEFAULT = MocapInput()
#: single-topic inputs: (module, class, ROS type name, package to install, topic parameter, default)
_SHARED_TOPIC_INPUTS = {
    "tf": ("tf2_msgs.msg", "TFMessage", MOCAP_INPUT_TYPES["tf"], "ros-jazzy-tf2-msgs",
           "mocap_tf", _DEFAULT.tf_topic),
    "rigid_bodies": ("mocap4r2_msgs.msg", "RigidBodies", MOCAP_INPUT_TYPES["rigid_bodies"],
                     "ros-jazzy-mocap4r2-msgs", "mocap_rigid_bodies", _DEFAULT.rigid_bodies_topic),
}

#: one extracted pose: (segment index, header stamp in ns, (4, 4) matrix or None if unusable,
#: the header's frame_id)
Sample = tuple[int, int, Optional[np.ndarray], str]


# --------------------------------------------------------------------------------------------
# extraction: message -> samples. Pure functions on anything with the ROS field names (rclpy
# messages, rosbags-decoded messages).


def _strip(name: str) -> str:
    return name[1:] if name.startswith("/") else name


def segment_index(rigid_bodies: Iterable[str]) -> dict[str, int]:
    """Rigid-body name -> segment index, built once (a leading ``/`` is not part of a name).
    Raises ``ConfigError`` when two segments share a rigid body."""
    index: dict[str, int] = {}
    for i, name in enumerate(rigid_bodies):
        key = _strip(str(name))
        if key in index:
            raise ConfigError(f"arm: segments {index[key]} and {i} use the same mocap rigid body "
                              f"{key!r}")
        index[key] = i
    return index


def _matrix(convert: Callable, geometry) -> Optional[np.ndarray]:
    try:
        return convert(geometry)
    except ValueError:                          # zero / non-finite quaternion
        return None


def pose_stamped_matrix(msg) -> Optional[np.ndarray]:
    """``geometry_msgs/PoseStamped`` -> (4, 4) matrix, None for an unusable quaternion."""
    return _matrix(pose_to_matrix, msg.pose)


def transform_stamped_matrix(msg) -> Optional[np.ndarray]:
    """``geometry_msgs/TransformStamped`` -> (4, 4) matrix, None for an unusable quaternion."""
    return _matrix(transform_to_matrix, msg.transform)


def tf_samples(msg, index: Mapping[str, int]) -> list[Sample]:
    """``tf2_msgs/TFMessage`` -> one sample per transform whose ``child_frame_id`` (leading
    ``/`` ignored) is in ``index``, each with its own header stamp and frame; others are
    skipped."""
    out = []
    for tf in msg.transforms:
        child = tf.child_frame_id
        i = index.get(child)
        if i is None and child.startswith("/"):
            i = index.get(child[1:])
        if i is not None:
            out.append((i, stamp_to_ns(tf.header.stamp), _matrix(transform_to_matrix, tf.transform),
                        tf.header.frame_id))
    return out


def rigid_bodies_samples(msg, index: Mapping[str, int]) -> list[Sample]:
    """``mocap4r2_msgs/RigidBodies`` -> one sample per body whose ``rigid_body_name`` is in
    ``index``, all with the message header's stamp and frame; other bodies are skipped."""
    stamp = stamp_to_ns(msg.header.stamp)
    frame = msg.header.frame_id
    out = []
    for body in msg.rigidbodies:
        i = index.get(body.rigid_body_name)
        if i is not None:
            out.append((i, stamp, _matrix(pose_to_matrix, body.pose), frame))
    return out


def _import_message(kind: str):
    module, name, ros_type, package, _, _ = _SHARED_TOPIC_INPUTS[kind]
    try:
        msg_type = getattr(importlib.import_module(module), name)
        from rclpy.type_support import check_for_type_support
        check_for_type_support(msg_type)
    except Exception:  # noqa: BLE001 - ImportError, missing type support: same advice
        raise ConfigError(f"mocap.input {kind!r} needs the message type {ros_type}, which is not "
                          f"available here: install {package} (and source /opt/ros/jazzy)") from None
    return msg_type


class _Frame:
    """The poses of one stamp so far: a row is written when its segment's pose arrives (NaN
    for an unusable one), and the frame is used once ``missing`` is 0."""

    __slots__ = ("poses", "have", "missing")

    def __init__(self, nseg: int) -> None:
        self.poses = np.empty((nseg, 4, 4))
        self.have = [False] * nseg
        self.missing = nseg


class IkNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        self.fault = CallbackFault(self)    # test-only hook, off unless set
        self.arm = arm_from_section(Section(self.param_tree("arm"), "arm"))
        scenario = Section(self.param_tree("scenario"), "scenario")
        self.rate_hz = scenario.float("rate_hz", 100.0, min=1.0, max=2000.0)
        self.period_ns = int(round(1e9 / self.rate_hz))
        self.origin_ns = None
        ik = Section(self.param_tree("ik"), "ik")
        iterations = ik.int("iterations", 1, min=0, max=20)
        ik.finish()
        self.mocap_input = self.declare_value(
            "mocap.input", _DEFAULT.kind, "mocap message shape: " + " | ".join(MOCAP_INPUTS))
        MocapInput(self.mocap_input)            # the core's checks, before any import
        self.mocap_frame = _strip(self.declare_value(
            "mocap.frame_id", "", "the frame every pose must be in (leading / ignored); "
            "poses in another are dropped as wrong_frame; empty: any frame"))
        # the names a pose may carry, for one set look-up per pose on the 100 Hz path
        self.mocap_frames = (frozenset((self.mocap_frame, "/" + self.mocap_frame))
                             if self.mocap_frame else None)
        extra = sorted(k for k in self.get_parameters_by_prefix("mocap")
                       if k not in ("input", "frame_id"))
        if extra:
            raise ConfigError("unknown key(s): " + ", ".join(f"mocap.{k}" for k in extra))
        self.estimator = ConfigurationEstimator(self.arm, self.param_tree("velocity"), iterations)
        self.est_state = self.estimator.initial_state()
        self.names = list(self.arm.coordinate_names)
        self.index = segment_index(seg.rigid_body for seg in self.arm.segments)
        shared = _SHARED_TOPIC_INPUTS.get(self.mocap_input)
        msg_type = _import_message(self.mocap_input) if shared is not None else None

        self.pub = self.create_publisher(
            JointState, self.declare_topic("joint_states", "/soft_arm/joint_states"), OUTPUT_QOS)
        self.diagnostics = Diagnostics(self)
        self.frames: dict[int, _Frame] = {}
        self.newest_ns = None
        self.last_ns = None
        self.counts = {"frames": 0, "dropped_incomplete": 0, "late": 0, "rejected": 0,
                       "bad_pose": 0, "ignored_bodies": 0}
        self.residual = np.zeros(0)         # of the last frame (its maximum on /diagnostics)
        self.compute_s = 0.0
        # one watch per segment, in index order (a list look-up on the hot path)
        timeout_s = max(0.1, 5.0 / self.rate_hz)
        self.segment_watches = [self.watch(segment.name, timeout_s)
                                for segment in self.arm.segments]
        self.pose_topics = []
        if shared is None:
            mocap = MocapInput(self.mocap_input,
                               self.declare_topic("mocap_pattern", _DEFAULT.pattern))
            if self.mocap_input == "pose":
                msg_type, to_matrix = PoseStamped, pose_stamped_matrix
            else:
                msg_type, to_matrix = TransformStamped, transform_stamped_matrix
            for i, segment in enumerate(self.arm.segments):
                topic = mocap.topic_for(segment.rigid_body)
                self.pose_topics.append(topic)
                self.subscribe(msg_type, topic, self._single_body_callback(i, to_matrix),
                               SENSOR_QOS, watch_timeout_s=timeout_s, watch_name=segment.name)
        else:
            topic = self.declare_topic(shared[4], shared[5])
            self.pose_topics.append(topic)
            extract = tf_samples if self.mocap_input == "tf" else rigid_bodies_samples
            items = "transforms" if self.mocap_input == "tf" else "rigidbodies"
            self.subscribe(msg_type, topic, self._shared_topic_callback(extract, items),
                           SENSOR_QOS, watch_timeout_s=timeout_s, watch_name=topic)
            self.diagnostics.add_watch(self.watches[topic])
        for watch in self.segment_watches:
            self.diagnostics.add_watch(watch)
        self.diagnostics.add_task(self._diag)
        self.refuse_live_changes()
        self.get_logger().info(f"mocap input {self.mocap_input} on " + ", ".join(self.pose_topics))

    # ------------------------------------------------------------------ inputs
    def _single_body_callback(self, index: int, to_matrix: Callable) -> Callable:
        """pose / transform: one topic per segment (its watch is ticked by ``subscribe``)."""
        on_pose = self._on_pose

        def callback(msg) -> None:
            on_pose(index, stamp_to_ns(msg.header.stamp), to_matrix(msg), msg.header.frame_id)

        return callback

    def _shared_topic_callback(self, extract: Callable, items: str) -> Callable:
        """tf / rigid_bodies: one topic for every segment, dispatched by name."""
        on_pose, index, watches, counts = self._on_pose, self.index, self.segment_watches, self.counts

        def callback(msg) -> None:
            samples = extract(msg, index)
            ignored = len(getattr(msg, items)) - len(samples)
            if ignored:
                counts["ignored_bodies"] += ignored
            for i, stamp, matrix, frame in samples:
                watches[i].tick()
                on_pose(i, stamp, matrix, frame)

        return callback

    # ------------------------------------------------------------------ frames
    def _on_pose(self, index: int, stamp: int, matrix: Optional[np.ndarray],
                 frame_id: str = "") -> None:
        """The one path of every input shape: ``matrix`` is the segment's (4, 4) pose in the
        mocap world, None for an unusable one (the frame then completes and is rejected);
        ``frame_id`` the frame the message says it is in."""
        self.fault.check()
        now = self.now_ns()
        ewma_latency(self.segment_watches[index], (now - stamp) * 1e-9)
        try:
            if self.mocap_frames is not None and frame_id not in self.mocap_frames:
                raise InputRejected("wrong_frame", f"segment {index}: frame_id {frame_id!r}, "
                                    f"expected {self.mocap_frame!r} (mocap.frame_id)")
            check_stamp(stamp, now)
            if matrix is not None:
                check_values("position", matrix[:3, 3])
        except InputRejected as error:
            self.reject("mocap", error)     # the pose is not used: its frame stays open
            return
        if self.time_restarted(stamp, self.last_ns):
            self._restart()
        elif self.last_ns is not None and stamp <= self.last_ns:
            self.counts["late"] += 1
            self.reject("mocap", InputRejected(
                "stamp_not_advancing", f"stamp {stamp} ns, last frame {self.last_ns} ns"))
            return
        frame = self.frames.get(stamp)
        if frame is None:
            frame = self.frames[stamp] = _Frame(len(self.arm.segments))
        if matrix is None:
            frame.poses[index] = np.nan
            self.counts["bad_pose"] += 1
            self.reject("mocap", InputRejected("bad_quaternion", f"segment {index}, stamp {stamp}"))
        else:
            frame.poses[index] = matrix
        if not frame.have[index]:
            frame.have[index] = True
            frame.missing -= 1
        if self.newest_ns is None or stamp > self.newest_ns:
            self.newest_ns = stamp
        if not frame.missing:
            self._complete(stamp, frame)
        self._prune()

    def _restart(self) -> None:
        """Time started again (``SoftArmNode.time_restarted``): no frame, no estimate."""
        self.frames.clear()
        self.newest_ns = self.last_ns = self.origin_ns = None
        self.est_state = self.estimator.initial_state()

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
        if not (all_finite(estimate.q) and all_finite(estimate.qd)):
            self.counts["rejected"] += 1
            return
        self.last_ns = stamp
        self.pub.publish(joint_state(self.names, ns_to_stamp(stamp), position=estimate.q,
                                     velocity=estimate.qd))
        self.counts["frames"] += 1
        self.residual = estimate.residual
        self.compute_s = time.perf_counter() - start

    def _diag(self):
        values = dict(self.counts)
        values.update({"pending_frames": len(self.frames), "ik_residual_max":
                       f"{float(np.max(self.residual)) if self.residual.size else 0.0:.3g}",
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
