"""ik_node's mocap input shapes (``mocap.input``): pose, transform, tf, rigid_bodies.

* the extraction functions on rosbags-decoded ``tf2_msgs/TFMessage`` and
  ``mocap4r2_msgs/RigidBodies`` (several segments in one message, foreign frames and bodies,
  a leading '/', an unusable quaternion);
* the tf / rigid_bodies dispatch in-process (message type import stubbed): shared frame join,
  ignored bodies counted;
* over real DDS: ``mocap.input:=transform`` turns TransformStamped frames into joint_states
  equal to q with the mocap stamps, an incomplete frame gives nothing;
* over real DDS: tf / rigid_bodies without their message package and ``mocap.input:=bogus``
  exit 2 with one line naming the problem.
"""
from __future__ import annotations

import contextlib

import importlib.util
import re

import numpy as np
import pytest
import yaml

import ros_harness

from soft_dosmc_ros.bags import message_factories as mf

REPO = ros_harness.REPO_ROOT
CONFIG = REPO / "config" / "paper_experiment.yaml"
JS = "/soft_arm/joint_states"
NS = 1_000_000_000
Q = np.array([0.05, -0.1, -0.2, 0.15])

MOCAP4R2_DEFS = mf.MOCAP4R2_DEFINITIONS


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


@pytest.fixture(scope="module")
def scenario():
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    return load_scenario(CONFIG)


@pytest.fixture(scope="module")
def poses(scenario):
    """Mocap-world poses of every segment's rigid body at configuration Q."""
    arm = scenario.arm
    return arm.mocap_from_tip_frames(arm.forward_kinematics(Q))


# --------------------------------------------------------------------------------------------
# rosbags messages


@pytest.fixture(scope="module")
def store():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in MOCAP4R2_DEFS.items():
        types.update(get_types_from_msg(text, name))
    typestore.register(types)
    return typestore


def decoded(store, msg):
    """Serialize and decode again: what a bag reader hands out."""
    return store.deserialize_cdr(store.serialize_cdr(msg, msg.__msgtype__), msg.__msgtype__)


def _header(store, stamp: int, frame: str = "world"):
    t = store.types
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](
        sec=stamp // NS, nanosec=stamp % NS), frame_id=frame)


def _quaternion(store, matrix, quaternion=None):
    from soft_dosmc_ros.nodes.conversions import matrix_to_quaternion

    x, y, z, w = matrix_to_quaternion(matrix[:3, :3]) if quaternion is None else quaternion
    return store.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def rb_transform(store, stamp: int, child: str, matrix, quaternion=None, frame: str = "world"):
    t = store.types
    p = matrix[:3, 3]
    return t["geometry_msgs/msg/TransformStamped"](
        header=_header(store, stamp, frame), child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
            rotation=_quaternion(store, matrix, quaternion)))


def rb_tf(store, transforms):
    return decoded(store, store.types["tf2_msgs/msg/TFMessage"](transforms=transforms))


def rb_body(store, name: str, matrix, quaternion=None):
    t = store.types
    p = matrix[:3, 3]
    marker = t["mocap4r2_msgs/msg/Marker"](
        index=1, translation=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]))
    return t["mocap4r2_msgs/msg/RigidBody"](
        rigid_body_name=name, markers=[marker],
        pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                         orientation=_quaternion(store, matrix, quaternion)))


def rb_bodies(store, stamp: int, bodies, frame_number: int = 7, frame: str = "world"):
    return decoded(store, store.types["mocap4r2_msgs/msg/RigidBodies"](
        header=_header(store, stamp, frame), frame_number=frame_number, rigidbodies=bodies))


# --------------------------------------------------------------------------------------------
# extraction functions


def test_segment_index_strips_slash_and_rejects_duplicates():
    from soft_dosmc_ros.core.errors import ConfigError
    from soft_dosmc_ros.nodes.ik_node import segment_index

    assert segment_index(["seg1_tip", "/seg2_tip"]) == {"seg1_tip": 0, "seg2_tip": 1}
    with pytest.raises(ConfigError, match="seg1_tip"):
        segment_index(["seg1_tip", "/seg1_tip"])


def test_tf_samples_two_segments_foreign_frame_and_slash(store, poses):
    from soft_dosmc_ros.nodes.ik_node import segment_index, tf_samples

    index = segment_index(["seg1_tip", "seg2_tip"])
    t1, t2 = 5 * NS + 123, 5 * NS + 456
    msg = rb_tf(store, [rb_transform(store, t1, "base_link", np.eye(4)),     # not a segment
                        rb_transform(store, t2, "seg2_tip", poses[1]),
                        rb_transform(store, t1, "/seg1_tip", poses[0])])      # leading '/'
    assert type(msg).__module__.startswith("rosbags")
    samples = tf_samples(msg, index)
    assert [(i, s, f) for i, s, _, f in samples] == [(1, t2, "world"), (0, t1, "world")]
    np.testing.assert_allclose(samples[0][2], poses[1], atol=1e-12)
    np.testing.assert_allclose(samples[1][2], poses[0], atol=1e-12)
    assert tf_samples(rb_tf(store, []), index) == []
    assert tf_samples(rb_tf(store, [rb_transform(store, t1, "seg3_tip", poses[0])]), index) == []


def test_tf_samples_unusable_quaternion_is_none(store, poses):
    from soft_dosmc_ros.nodes.ik_node import segment_index, tf_samples

    msg = rb_tf(store, [rb_transform(store, NS, "seg1_tip", poses[0], (0.0, 0.0, 0.0, 0.0))])
    assert tf_samples(msg, segment_index(["seg1_tip", "seg2_tip"])) == [(0, NS, None, "world")]


def test_rigid_bodies_samples_extra_body_and_header_stamp(store, poses):
    from soft_dosmc_ros.nodes.ik_node import rigid_bodies_samples, segment_index

    index = segment_index(["seg1_tip", "seg2_tip"])
    stamp = 9 * NS + 10_000_000
    msg = rb_bodies(store, stamp, [rb_body(store, "seg1_tip", poses[0]),
                                   rb_body(store, "wand", np.eye(4)),           # not a segment
                                   rb_body(store, "seg2_tip", poses[1])])
    assert type(msg).__module__.startswith("rosbags") and len(msg.rigidbodies) == 3
    samples = rigid_bodies_samples(msg, index)
    assert [(i, s, f) for i, s, _, f in samples] == [(0, stamp, "world"), (1, stamp, "world")]
    np.testing.assert_allclose(samples[0][2], poses[0], atol=1e-12)
    np.testing.assert_allclose(samples[1][2], poses[1], atol=1e-12)
    bad = rb_bodies(store, stamp, [rb_body(store, "seg2_tip", poses[1], (0.0, 0.0, 0.0, 0.0))])
    assert rigid_bodies_samples(bad, index) == [(1, stamp, None, "world")]


def test_stamped_matrices_on_rosbags_and_rclpy_messages(store, poses):
    from geometry_msgs.msg import TransformStamped
    from soft_dosmc_ros.nodes.ik_node import pose_stamped_matrix, transform_stamped_matrix

    rb = decoded(store, rb_transform(store, NS, "seg1_tip", poses[0]))
    np.testing.assert_allclose(transform_stamped_matrix(rb), poses[0], atol=1e-12)
    msg = TransformStamped()
    p = poses[1][:3, 3]
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = p
    q = rb_transform(store, 0, "", poses[1]).transform.rotation
    msg.transform.rotation.x, msg.transform.rotation.y = q.x, q.y
    msg.transform.rotation.z, msg.transform.rotation.w = q.z, q.w
    np.testing.assert_allclose(transform_stamped_matrix(msg), poses[1], atol=1e-12)
    body = rb_body(store, "seg1_tip", poses[0])
    np.testing.assert_allclose(pose_stamped_matrix(body), poses[0], atol=1e-12)  # has .pose
    msg.transform.rotation.w = msg.transform.rotation.x = msg.transform.rotation.y = 0.0
    msg.transform.rotation.z = 0.0
    assert transform_stamped_matrix(msg) is None


# --------------------------------------------------------------------------------------------
# dispatch of the shared-topic shapes, in-process


def _overrides(**extra):
    from rclpy.parameter import Parameter
    from soft_dosmc_ros.core.config import flatten_dotted

    doc = yaml.safe_load(CONFIG.read_text(encoding="utf-8"))
    flat = flatten_dotted(doc["/**"]["ros__parameters"])
    flat.update(flatten_dotted(doc["ik_node"]["ros__parameters"]))
    flat.update(extra)
    return [Parameter(name, value=value) for name, value in flat.items()]


class _Capture:
    def __init__(self):
        self.messages = []

    def publish(self, msg):
        self.messages.append(msg)

    def get_subscription_count(self):
        return 0


@contextlib.contextmanager
def in_process_ik_node(ros_domain: int, **overrides):
    """An ``IkNode`` of the scenario in this process (its own context on ``ros_domain``),
    ``overrides`` on top of the file's ik_node section; yields ``(node, capture)`` with the
    joint-state publisher replaced by a :class:`_Capture`."""
    import rclpy
    from rclpy.context import Context
    from soft_dosmc_ros.nodes import ik_node

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain)
    node = None
    try:
        node = ik_node.IkNode(context=context, parameter_overrides=_overrides(**overrides))
        capture = node.pub = _Capture()
        yield node, capture
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)


@pytest.mark.parametrize("kind", ["tf", "rigid_bodies"])
def test_shared_topic_dispatch_joins_frames(ros_domain, monkeypatch, store, poses, kind):
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes import ik_node

    # the real message package is not needed to test the dispatch: any subscribable type
    monkeypatch.setattr(ik_node, "_import_message", lambda k: JointState)
    with in_process_ik_node(ros_domain, **{"mocap.input": kind}) as (node, capture):
        assert node.pose_topics == ["/tf" if kind == "tf" else "/rigid_bodies"]
        if kind == "tf":
            callback = node._shared_topic_callback(ik_node.tf_samples, "transforms")

            def frame(stamp, segments):
                return rb_tf(store, [rb_transform(store, stamp, "odom", np.eye(4))]
                             + [rb_transform(store, stamp, f"/seg{i + 1}_tip", poses[i])
                                for i in segments])
        else:
            callback = node._shared_topic_callback(ik_node.rigid_bodies_samples, "rigidbodies")

            def frame(stamp, segments):
                return rb_bodies(store, stamp, [rb_body(store, "wand", np.eye(4))]
                                 + [rb_body(store, f"seg{i + 1}_tip", poses[i]) for i in segments])

        t0 = 20 * NS
        callback(frame(t0, [0]))                         # incomplete: seg2 missing
        callback(frame(t0 + 10_000_000, [1, 0]))         # both segments in one message
        callback(frame(t0 + 20_000_000, [1]))            # split over two messages
        callback(frame(t0 + 20_000_000, [0]))
        assert [stamp_ns(m) for m in capture.messages] == [t0 + 10_000_000, t0 + 20_000_000]
        for msg in capture.messages:
            np.testing.assert_allclose(msg.position, Q, atol=1e-9)
        assert node.counts["frames"] == 2 and node.counts["dropped_incomplete"] == 1
        assert node.counts["ignored_bodies"] == 4
        assert [w.count for w in node.segment_watches] == [3, 2]



@pytest.mark.parametrize(("required", "frames", "answered", "wrong"), [
    # the shipped scenario: world, a leading / ignored; anything else is dropped
    ("world", ["world", "/world", "map", "", "world_"], [0, 1], 3),
    # mocap.frame_id empty: not checked
    ("", ["world", "map", "", "bogus frame", "/x"], [0, 1, 2, 3, 4], 0),
])
def test_poses_in_another_frame_are_dropped(ros_domain, store, poses, required, frames,
                                            answered, wrong):
    """A pose whose header names a frame other than mocap.frame_id is dropped as
    wrong_frame and leaves its frame open (the other segment's pose does not complete it)."""
    from geometry_msgs.msg import PoseStamped
    from soft_dosmc_ros.nodes import ik_node
    from soft_dosmc_ros.nodes.conversions import matrix_to_pose, ns_to_stamp

    with in_process_ik_node(ros_domain, **{"mocap.frame_id": required}) as (node, capture):
        callbacks = [node._single_body_callback(i, ik_node.pose_stamped_matrix)
                     for i in range(2)]
        t0 = 30 * NS
        for k, frame in enumerate(frames):
            stamp = t0 + k * 10_000_000
            for i in (1, 0):     # seg2 in the world frame, seg1 in the frame under test
                msg = PoseStamped()
                msg.header.stamp = ns_to_stamp(stamp)
                msg.header.frame_id = "world" if i == 1 else frame
                matrix_to_pose(poses[i], out=msg.pose)
                callbacks[i](msg)
        stamps = [stamp_ns(m) for m in capture.messages]
        assert stamps == [t0 + k * 10_000_000 for k in answered]
        rejects = node.rejects.values()
        assert rejects.get("rejects.mocap.wrong_frame", 0) == wrong, rejects
        assert sum(rejects.values()) == wrong



# --------------------------------------------------------------------------------------------
# real DDS


def _transform_msg(stamp: int, child: str, matrix):
    from soft_dosmc_ros.nodes.conversions import ns_to_stamp, transform_stamped

    return transform_stamped(ns_to_stamp(stamp), "world", child, matrix)


def test_transform_input_over_dds(start_node, listener, scenario, poses):

    from geometry_msgs.msg import TransformStamped
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes.common import SENSOR_QOS

    arm = scenario.arm
    pattern = "/mocap/{rigid_body}/transform"
    topics = [pattern.format(rigid_body=seg.rigid_body) for seg in arm.segments]
    doc = yaml.safe_load(CONFIG.read_text(encoding="utf-8"))
    doc["ik_node"]["ros__parameters"]["topics"] = {"mocap_pattern": pattern}
    proc = start_node("ik_node", name="ik_node", params=doc,
                      ros_args=["-p", "mocap.input:=transform"])
    listener.wait_for_publishers(JS, JointState)
    for topic in topics:
        listener.wait_for_subscribers(topic, TransformStamped, qos=SENSOR_QOS)

    def publish(stamp: int, segments) -> None:
        for i in segments:
            listener.publish(topics[i], _transform_msg(stamp, arm.segments[i].rigid_body, poses[i]),
                             qos=SENSOR_QOS)

    incomplete = 200 * NS                    # seg2 never comes for this stamp
    got, sent, more, last = ros_harness.drive_ik_frames(listener, publish, incomplete, JS)
    assert stamp_ns(got) in sent, proc.tail()
    assert list(got.name) == list(arm.coordinate_names)
    np.testing.assert_allclose(got.position, Q, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(last.position, Q, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(last.velocity, 0.0, atol=1e-9)
    stamps = [stamp_ns(m) for m in listener.messages(JS)]
    assert incomplete not in stamps
    assert set(stamps) <= set(sent) | set(more)
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert proc.stop(timeout=15.0) == 0, proc.tail()
    log = proc.log()
    assert "mocap input transform on /mocap/seg1_tip/transform" in log and "Traceback" not in log


def _error_lines(log: str) -> list[str]:
    return [line for line in log.splitlines() if "[ERROR]" in line or "[FATAL]" in line]


@pytest.mark.parametrize("kind, module, ros_type, package", [
    ("tf", "tf2_msgs", "tf2_msgs/msg/TFMessage", "ros-jazzy-tf2-msgs"),
    ("rigid_bodies", "mocap4r2_msgs", "mocap4r2_msgs/msg/RigidBodies", "ros-jazzy-mocap4r2-msgs"),
])
def test_missing_message_package_exits_2(start_node, ros_env, kind, module, ros_type, package):
    if importlib.util.find_spec(module) is not None:
        pytest.skip(f"{module} is importable here")
    proc = start_node("ik_node", name="ik_node", params=CONFIG, wait_ready=False,
                      ros_args=["-p", f"mocap.input:={kind}"])
    assert proc.wait(timeout=30.0) == 2, proc.tail()
    log = proc.log()
    errors = _error_lines(log)
    assert len(errors) == 1, log
    assert ros_type in errors[0] and package in errors[0] and "mocap.input" in errors[0], log
    assert "Traceback" not in log and "READY" not in log


def test_bogus_input_exits_2(start_node):
    proc = start_node("ik_node", name="ik_node", params=CONFIG, wait_ready=False,
                      ros_args=["-p", "mocap.input:=bogus"])
    assert proc.wait(timeout=30.0) == 2, proc.tail()
    log = proc.log()
    errors = _error_lines(log)
    assert len(errors) == 1, log
    assert re.search(r"mocap\.input: expected one of .*'rigid_bodies'.*, got 'bogus'", errors[0]), log
    assert "Traceback" not in log and "READY" not in log
