"""The arm's shape in 3D for RViz2 and Foxglove: markers and TF from the model's kinematics.

Inputs (best effort, depth 1: the node is a reader the chain's writers never wait for, so it
cannot slow the control path; it only ever draws the newest sample):

    topics.joint_states      /soft_arm/joint_states                 JointState, q of the full arm
    topics.reference         /soft_arm/reference                    JointState, q_d (controlled)
    topics.pressure_command  /soft_arm/pressure_command             Float64MultiArray, Pa
    topics.ground_truth      /soft_arm/ground_truth/joint_states    JointState (simulated plant)

Outputs:

    topics.markers    /soft_arm/markers   visualization_msgs/MarkerArray, frame viz.base_frame
    topics.tf         /tf                 tf2_msgs/TFMessage: base -> tip 1 -> tip 2 ...
    topics.tf_static  /tf_static          tf2_msgs/TFMessage, transient local: world -> base

Markers, all in the base frame and stamped with the ``joint_states`` stamp they show (so a
bag replayed in Foxglove lines them up with every other topic): namespace ``backbone`` (one
LINE_STRIP per segment, the model's backbone at ``viz.points_per_segment + 1`` arc fractions,
width the segment's diameter), ``reference`` (the same for the reference configuration, the
estimate for coordinates the controller does not see, translucent), ``truth`` (ground truth,
when it arrives and ``viz.show_truth``), ``tips`` (one LINE_LIST per tip: its x, y, z axes in
red, green, blue) and ``chambers`` (one SPHERE_LIST: each chamber at mid-segment on its
azimuth, coloured blue -> yellow -> red from 0 to its ``p_max``).

TF: ``viz.world_frame -> viz.base_frame`` is the scenario's ``arm.base`` pose (static), then
each tip in its parent. The tip frames are named by ``viz.tip_frame_format``
(``soft_arm_{segment}_tip``), never the mocap rigid-body names: a mocap driver on ``/tf``
(``ik_node`` ``mocap.input: tf``) names its bodies ``seg1_tip``..., and model tips under the
same names would be read back as measurements. A frame name equal to a rigid-body name is
refused at start-up (exit 2). ``tf2_msgs`` is imported when the node starts; when it is
missing (a plain venv: no PyPI wheel) the node draws markers only, logs one warning and
reports ``tf: unavailable`` at WARN in its diagnostics (install ``ros-jazzy-tf2-msgs``).

Rate: a steady-clock timer at ``viz.rate_hz`` (30 Hz) publishes when a new configuration
arrived since the last publication; the callbacks only store the newest message. A
non-finite, out-of-range or malformed input is dropped and counted (``<input>.rejected`` in
the diagnostics, and by reason ``rejects.<input>.<reason>``, ``common.rejects``); a rejected
configuration publishes nothing. Stamps are not checked (the newest sample is drawn).

Parameters: ``/**`` ``scenario.*``, ``arm.*``; own ``viz.*`` and ``topics.*``; start-up only.

Run: ``shape_viz_node --ros-args --params-file config/paper_experiment.yaml``.
"""
from __future__ import annotations

import sys
import time
from typing import Optional, Sequence

import numpy as np
from geometry_msgs.msg import Point, TransformStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from ..core.errors import ConfigError
from ..core.params import ParamSpec
from ..viz import ArmShapes, compose_configuration, pressure_rgba, relative_tip_transforms
from .common import Diagnostics, SoftArmNode, reject_unknown_groups, run_node
from .common import InputRejected, check_command, read_joint_state
from .conversions import stamp_to_ns, transform_stamped

NODE_NAME = "shape_viz_node"
GROUPS = {"scenario", "arm", "viz", "topics", "use_sim_time", "qos_overrides",
          "start_type_description_service"}

SPECS = (
    ParamSpec("rate_hz", "float", 30.0, "most marker/TF publications per second (steady clock)",
              positive=True, high=500.0),
    ParamSpec("points_per_segment", "int", 16, "arc samples per segment", low=1, high=200),
    ParamSpec("show_truth", "bool", True, "draw the ground truth when it arrives"),
    ParamSpec("publish_tf", "bool", True, "publish TF (needs tf2_msgs)"),
    ParamSpec("world_frame", "str", "world", "frame of the mocap world"),
    ParamSpec("base_frame", "str", "soft_arm_base", "frame of the arm base (markers)"),
    ParamSpec("tip_frame_format", "str", "soft_arm_{segment}_tip",
              "tip frame names, {segment} = segment name"),
    ParamSpec("reference_alpha", "float", 0.35, "opacity of the reference ghost", low=0.0,
              high=1.0),
)

#: best effort, newest only: a reader the chain's reliable writers never wait for
INPUT_QOS = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT, history=HistoryPolicy.KEEP_LAST,
                       depth=1, durability=DurabilityPolicy.VOLATILE)
MARKER_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                        depth=5, durability=DurabilityPolicy.VOLATILE)
TF_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                    depth=100, durability=DurabilityPolicy.VOLATILE)
TF_STATIC_QOS = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                           history=HistoryPolicy.KEEP_LAST, depth=1,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)

_COLORS = {"backbone": (0.85, 0.55, 0.20), "reference": (0.30, 0.75, 0.95),
           "truth": (0.35, 0.85, 0.35)}
_AXES = np.array([[0.9, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.3, 0.95]])


def tip_frame_names(segment_names: Sequence[str], fmt: str) -> list[str]:
    return [fmt.format(segment=name) for name in segment_names]


def _point(p) -> Point:
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _rgba(rgb, alpha: float) -> ColorRGBA:
    return ColorRGBA(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(alpha))


def tip_transforms(stamp, base_frame: str, tip_frames: Sequence[str],
                   tips: np.ndarray) -> list[TransformStamped]:
    """The TF chain ``base -> tip 1 -> tip 2 ...`` of tip frames ``(S, 4, 4)`` in the base."""
    relative = relative_tip_transforms(tips)
    parents = [base_frame, *tip_frames[:-1]]
    return [transform_stamped(stamp, parent, child, T)
            for parent, child, T in zip(parents, tip_frames, relative)]


def base_transform(stamp, world_frame: str, base_frame: str,
                   base_in_world: np.ndarray) -> TransformStamped:
    """The static ``world -> base`` transform (the scenario's ``arm.base``)."""
    return transform_stamped(stamp, world_frame, base_frame, np.asarray(base_in_world, float))


class MarkerBuilder:
    """MarkerArrays of one arm; ``build(...)`` takes the sampled shapes (base frame)."""

    def __init__(self, shapes: ArmShapes, frame_id: str, reference_alpha: float) -> None:
        self.shapes = shapes
        self.frame_id = frame_id
        self.reference_alpha = reference_alpha
        self.widths = [max(2.0 * s.cross_section_radius_m, 0.004) for s in shapes.arm.segments]
        self.axis_length = 0.4 * min(s.length_m for s in shapes.arm.segments)
        self.chamber_size = max(0.5 * min(self.widths), 0.006)

    def _marker(self, stamp, ns: str, marker_id: int, kind: int) -> Marker:
        m = Marker()
        m.header.stamp = stamp
        m.header.frame_id = self.frame_id
        m.ns = ns
        m.id = marker_id
        m.type = kind
        m.action = Marker.ADD
        m.pose.orientation.w = 1.0
        return m

    def backbones(self, stamp, ns: str, backbone: np.ndarray, alpha: float) -> list[Marker]:
        out = []
        for i, points in enumerate(backbone):
            m = self._marker(stamp, ns, i, Marker.LINE_STRIP)
            m.scale.x = self.widths[i]
            m.color = _rgba(_COLORS[ns], alpha)
            m.points = [_point(p) for p in points]
            out.append(m)
        return out

    def tips(self, stamp, tips: np.ndarray) -> list[Marker]:
        out = []
        for i, T in enumerate(tips):
            m = self._marker(stamp, "tips", i, Marker.LINE_LIST)
            m.scale.x = 0.1 * self.axis_length
            origin = _point(T[:3, 3])
            for axis in range(3):
                m.points += [origin, _point(T[:3, 3] + self.axis_length * T[:3, axis])]
                color = _rgba(_AXES[axis], 1.0)
                m.colors += [color, color]
            out.append(m)
        return out

    def chambers(self, stamp, positions: np.ndarray, pressures: Optional[np.ndarray]) -> list[Marker]:
        if not len(positions):
            return []
        m = self._marker(stamp, "chambers", 0, Marker.SPHERE_LIST)
        m.scale.x = m.scale.y = m.scale.z = self.chamber_size
        m.points = [_point(p) for p in positions]
        if pressures is None:   # no command yet: grey
            m.colors = [_rgba((0.6, 0.6, 0.6), 0.8) for _ in m.points]
        else:
            rgba = pressure_rgba(pressures, self.shapes.chamber_limits)
            m.colors = [_rgba(c[:3], c[3]) for c in rgba]
        return [m]

    def build(self, stamp, estimate, reference=None, truth=None, pressures=None) -> MarkerArray:
        msg = MarkerArray()
        msg.markers = self.backbones(stamp, "backbone", estimate.backbone, 1.0)
        msg.markers += self.tips(stamp, estimate.tips)
        msg.markers += self.chambers(stamp, estimate.chambers, pressures)
        if reference is not None:
            msg.markers += self.backbones(stamp, "reference", reference.backbone,
                                          self.reference_alpha)
        if truth is not None:
            msg.markers += self.backbones(stamp, "truth", truth.backbone, 0.6)
        return msg


class ShapeVizNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        self.arm, _, _ = self.scenario_arm()
        cfg = self.declare_specs("viz", SPECS)
        self.cfg = cfg
        self.names = list(self.arm.coordinate_names)
        self.shapes = ArmShapes(self.arm, cfg["points_per_segment"])
        self.tip_frames = tip_frame_names(self.arm.segment_names, cfg["tip_frame_format"])
        frames = [cfg["world_frame"], cfg["base_frame"], *self.tip_frames]
        bodies = {seg.rigid_body for seg in self.arm.segments if seg.rigid_body}
        clash = sorted(set(frames) & bodies)
        if clash:
            raise ConfigError(f"viz: frame name(s) {clash} equal mocap rigid-body names; a mocap "
                              f"driver on /tf would read the model's frames as measurements "
                              f"(change viz.tip_frame_format / viz.base_frame)")
        if len(set(frames)) != len(frames):
            raise ConfigError(f"viz: frame names must differ, got {frames}")
        self.builder = MarkerBuilder(self.shapes, cfg["base_frame"], cfg["reference_alpha"])

        self.marker_pub = self.create_publisher(
            MarkerArray, self.declare_topic("markers", "/soft_arm/markers"), MARKER_QOS)
        tf_topic = self.declare_topic("tf", "/tf")
        tf_static_topic = self.declare_topic("tf_static", "/tf_static")
        self.tf_state = "off"
        self.tf_pub = None
        if cfg["publish_tf"]:
            try:
                from tf2_msgs.msg import TFMessage
            except ImportError:
                self.tf_state = "unavailable (tf2_msgs missing; install ros-jazzy-tf2-msgs)"
                self.get_logger().warn("tf2_msgs is not importable: publishing markers only, "
                                       "no TF (install ros-jazzy-tf2-msgs)")
            else:
                self._tf_type = TFMessage
                self.tf_pub = self.create_publisher(TFMessage, tf_topic, TF_QOS)
                static = self.create_publisher(TFMessage, tf_static_topic, TF_STATIC_QOS)
                static.publish(TFMessage(transforms=[base_transform(
                    self.get_clock().now().to_msg(), cfg["world_frame"], cfg["base_frame"],
                    self.arm.base_in_world)]))
                self._tf_static_pub = static
                self.tf_state = "publishing"

        self.latest: dict[str, object] = {"joint_states": None, "reference": None,
                                          "ground_truth": None, "pressure_command": None}
        self.rejected = {key: 0 for key in self.latest}
        self.fresh = False
        self.published = 0
        self.build_s: Optional[float] = None
        inputs = (("joint_states", "/soft_arm/joint_states", JointState),
                  ("reference", "/soft_arm/reference", JointState),
                  ("pressure_command", "/soft_arm/pressure_command", Float64MultiArray),
                  ("ground_truth", "/soft_arm/ground_truth/joint_states", JointState))
        for key, default, msg_type in inputs:
            if key == "ground_truth" and not cfg["show_truth"]:
                continue
            topic = self.declare_topic(key, default)
            self.subscribe(msg_type, topic, getattr(self, f"_on_{key}"), INPUT_QOS,
                           watch_name=key)
        self.every(1.0 / cfg["rate_hz"], self._publish, steady=True, name="viz timer")
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add_watch(self.watches["joint_states"])
        self.diagnostics.add_task(self._diag)
        self.refuse_live_changes()

    # ------------------------------------------------------------------ inputs
    def _full_q(self, key: str, msg: JointState) -> Optional[np.ndarray]:
        try:
            return read_joint_state(msg, self.names, need=("position",)).position
        except InputRejected as error:
            self.rejected[key] += 1
            self.reject(key, error)
            return None

    def _on_joint_states(self, msg: JointState) -> None:
        q = self._full_q("joint_states", msg)
        if q is not None:
            self.latest["joint_states"] = (msg.header.stamp, q)
            self.fresh = True

    def _on_ground_truth(self, msg: JointState) -> None:
        q = self._full_q("ground_truth", msg)
        if q is not None:
            self.latest["ground_truth"] = q

    def _on_reference(self, msg: JointState) -> None:
        names = list(dict.fromkeys(msg.name))   # any subset of the arm's coordinates
        try:
            if not names or any(n not in self.names for n in names):
                raise InputRejected("missing_name", f"expected names of {self.names}, got {names}")
            values = read_joint_state(msg, names, need=("position",)).position
        except InputRejected as error:
            self.rejected["reference"] += 1
            self.reject("reference", error)
            return
        self.latest["reference"] = (names, values)

    def _on_pressure_command(self, msg: Float64MultiArray) -> None:
        try:
            p = check_command(msg.data, self.shapes.n_actuators)
        except InputRejected as error:
            self.rejected["pressure_command"] += 1
            self.reject("pressure_command", error)
            return
        self.latest["pressure_command"] = p

    # ------------------------------------------------------------------ output
    def _publish(self) -> None:
        if not self.fresh:
            return
        self.fresh = False
        started = time.perf_counter()
        stamp, q = self.latest["joint_states"]
        configurations = [q]
        reference = self.latest["reference"]
        if reference is not None:
            configurations.append(compose_configuration(q, self.names, *reference))
        truth = self.latest["ground_truth"]
        if truth is not None:
            configurations.append(truth)
        sample = self.shapes.sample(np.stack(configurations))     # one kernel call
        parts = [type(sample)(sample.backbone[k], sample.tips[k], sample.chambers[k])
                 for k in range(len(configurations))]
        pressures = self.latest["pressure_command"]
        chamber_p = None if pressures is None else self.shapes.chamber_pressures(pressures)
        msg = self.builder.build(stamp, parts[0],
                                 reference=parts[1] if reference is not None else None,
                                 truth=parts[-1] if truth is not None else None,
                                 pressures=chamber_p)
        self.marker_pub.publish(msg)
        if self.tf_pub is not None:
            self.tf_pub.publish(self._tf_type(transforms=tip_transforms(
                stamp, self.cfg["base_frame"], self.tip_frames, parts[0].tips)))
        self.published += 1
        elapsed = time.perf_counter() - started
        self.build_s = elapsed if self.build_s is None else self.build_s + 0.1 * (elapsed - self.build_s)

    def _diag(self):
        values = {"published": self.published, "tf": self.tf_state,
                  "rate_hz_limit": f"{self.cfg['rate_hz']:.1f}"}
        values.update({f"{key}.rejected": n for key, n in self.rejected.items()})
        if self.build_s is not None:
            values["build_ms"] = f"{self.build_s * 1e3:.3f}"
        if self.latest["joint_states"] is not None:
            values["last_stamp_ns"] = stamp_to_ns(self.latest["joint_states"][0])
        messages = []
        level = Diagnostics.OK
        if self.tf_state.startswith("unavailable"):
            level = Diagnostics.WARN
            messages.append("no TF: tf2_msgs missing")
        if sum(self.rejected.values()):
            messages.append(f"{sum(self.rejected.values())} non-finite or malformed input(s) "
                            f"dropped")
        if self.published == 0:
            messages.append("waiting for joint states")
        return level, "; ".join(messages), values


def main(args=None) -> int:
    return run_node(ShapeVizNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
