"""shape_viz_node over real DDS, and the pure builders behind its messages.

* the marker points are the model's forward kinematics of the published configuration
  (``Arm.frames`` at the node's arc fractions; the tip axes at ``forward_kinematics``), the
  reference ghost is the estimate with the controlled coordinates replaced, the chamber
  colours follow the published pressures;
* the TF chain built by ``tip_transforms`` composes back to the tips, and the static base
  transform is the scenario's ``arm.base``; over DDS when tf2_msgs is importable;
* a non-finite configuration publishes nothing and is counted in the diagnostics.
"""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

import ros_harness

CONFIG = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"
JS, REF, CMD, MARKERS = ("/soft_arm/joint_states", "/soft_arm/reference",
                         "/soft_arm/pressure_command", "/soft_arm/markers")
NS = 1_000_000_000
TOL = 1e-12          # the node and the test call the same kernel on the same numbers
HAS_TF2 = importlib.util.find_spec("tf2_msgs") is not None


@pytest.fixture(scope="module")
def arm():
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    return load_scenario(CONFIG).arm


def _matrix(transform) -> np.ndarray:
    from soft_dosmc_ros.nodes.conversions import transform_to_matrix
    return transform_to_matrix(transform)


def test_tip_transforms_compose_to_the_tips(arm):
    from builtin_interfaces.msg import Time
    from soft_dosmc_ros.nodes.shape_viz_node import base_transform, tip_transforms

    q = np.array([0.2, -0.1, -0.25, 0.3])
    tips = arm.forward_kinematics(q)
    chain = tip_transforms(Time(sec=3), "soft_arm_base", ["a_tip", "b_tip"], tips)
    assert [(t.header.frame_id, t.child_frame_id) for t in chain] == [
        ("soft_arm_base", "a_tip"), ("a_tip", "b_tip")]
    np.testing.assert_allclose(_matrix(chain[0]), tips[0], atol=1e-12)
    np.testing.assert_allclose(_matrix(chain[0]) @ _matrix(chain[1]), tips[1], atol=1e-12)
    static = base_transform(Time(), "world", "soft_arm_base", arm.base_in_world)
    np.testing.assert_allclose(_matrix(static), arm.base_in_world, atol=1e-12)


def _stamp(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


def _points(marker) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in marker.points])


def _by_ns(msg) -> dict:
    out: dict = {}
    for marker in msg.markers:
        out.setdefault(marker.ns, {})[marker.id] = marker
    return out


def _send_until_drawn(listener, q, stamp_ns, names, timeout=20.0):
    """Publish the configuration (best-effort reader: repeat until drawn), return the
    MarkerArray stamped ``stamp_ns``."""
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import MarkerArray
    from soft_dosmc_ros.nodes.conversions import joint_state

    msg = joint_state(names, stamp_ns, position=q)
    deadline = ros_harness.time.monotonic() + timeout
    while True:
        listener.publish(JS, msg)
        try:
            return listener.wait_for(MARKERS, MarkerArray, lambda m: _stamp(m.markers[0]) == stamp_ns,
                                     timeout=0.5)
        except TimeoutError:
            if ros_harness.time.monotonic() > deadline:
                raise


def _diagnostics(listener, predicate, timeout=15.0):
    from diagnostic_msgs.msg import DiagnosticArray

    def match(msg):
        for status in msg.status:
            if status.name.endswith("shape_viz_node"):
                return predicate({kv.key: kv.value for kv in status.values})
        return False

    return listener.wait_for("/diagnostics", DiagnosticArray, match, timeout=timeout)


def test_markers_are_the_model_shape_and_nan_publishes_nothing(start_node, listener, arm):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from visualization_msgs.msg import MarkerArray
    from soft_dosmc_ros.nodes.conversions import float_array, joint_state
    from soft_dosmc_ros.viz import ArmShapes, compose_configuration, pressure_rgba

    names = list(arm.coordinate_names)
    listener.subscribe(MARKERS, MarkerArray)
    start_node("shape_viz_node", name="shape_viz_node", params=CONFIG, ready_timeout=60.0)
    for topic, kind in ((JS, JointState), (REF, JointState), (CMD, Float64MultiArray)):
        listener.wait_for_subscribers(topic, kind, timeout=20.0)
    listener.wait_for_publishers(MARKERS, MarkerArray, timeout=20.0)

    # reference and pressures first (stored), then the configuration that triggers a drawing
    q_ref = np.array([-0.3, 0.2])
    pressures = np.array([0.0, 2.0e4, 4.5e4, 9.0e4])        # the last above its 0.45 bar limit
    q = np.array([0.05, -0.1, -0.2, 0.15])
    shapes = ArmShapes(arm, 16)                             # the node's default arc samples
    ref_msg = joint_state(["seg2_dx", "seg2_dy"], 1 * NS, position=q_ref)
    stamp = 2 * NS

    def complete(m):
        spaces = _by_ns(m)
        return "reference" in spaces and spaces["chambers"][0].colors[3].b < 0.5   # red, not grey

    deadline = ros_harness.time.monotonic() + 20.0
    drawn = None
    while drawn is None:
        listener.publish(REF, ref_msg)
        listener.publish(CMD, float_array(pressures))
        got = _send_until_drawn(listener, q, stamp, names)
        if complete(got):
            drawn = got
        elif ros_harness.time.monotonic() > deadline:
            raise AssertionError("markers never showed the reference and the pressures")
        stamp += NS // 100

    spaces = _by_ns(drawn)
    expected = arm.frames(q, shapes.sigma)[..., :3, 3]                 # (S, 17, 3)
    for i in range(len(arm.segments)):
        backbone = spaces["backbone"][i]
        assert backbone.header.frame_id == "soft_arm_base"
        np.testing.assert_allclose(_points(backbone), expected[i], atol=TOL)
    tips = arm.forward_kinematics(q)
    for i, T in enumerate(tips):
        axes = _points(spaces["tips"][i])                               # origin, end per axis
        np.testing.assert_allclose(axes[0::2], np.repeat(T[None, :3, 3], 3, axis=0), atol=TOL)
        directions = axes[1::2] - axes[0::2]
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        np.testing.assert_allclose(directions, T[:3, :3].T, atol=1e-9)
    ghost = arm.frames(compose_configuration(q, names, ["seg2_dx", "seg2_dy"], q_ref),
                       shapes.sigma)[..., :3, 3]
    for i in range(len(arm.segments)):
        np.testing.assert_allclose(_points(spaces["reference"][i]), ghost[i], atol=TOL)
        assert spaces["reference"][i].color.a < 1.0
    chambers = spaces["chambers"][0]
    np.testing.assert_allclose(_points(chambers), shapes.sample(q).chambers, atol=TOL)
    colors = np.array([[c.r, c.g, c.b, c.a] for c in chambers.colors])
    np.testing.assert_allclose(colors, pressure_rgba(pressures, shapes.chamber_limits), atol=1e-6)

    # a non-finite configuration: counted, nothing drawn for it
    before = listener.count(MARKERS)
    bad = q.copy()
    bad[1] = np.nan
    listener.publish(JS, joint_state(names, stamp + NS, position=bad))
    _diagnostics(listener, lambda v: int(v.get("joint_states.rejected", "0")) >= 1)
    q2 = q + 0.05
    _send_until_drawn(listener, q2, stamp + 2 * NS, names)
    later = listener.messages(MARKERS)[before:]
    assert later and all(_stamp(m.markers[0]) == stamp + 2 * NS for m in later)
    assert all(np.isfinite(_points(mk)).all() for m in later for mk in m.markers)


@pytest.mark.skipif(not HAS_TF2, reason="tf2_msgs is not importable here (no PyPI wheel); "
                                        "the TF content is tested by test_tip_transforms_*")
def test_tf_over_dds_matches_the_tips(start_node, listener, arm):
    from tf2_msgs.msg import TFMessage
    from soft_dosmc_ros.nodes.shape_viz_node import TF_STATIC_QOS

    names = list(arm.coordinate_names)
    listener.subscribe("/tf", TFMessage)
    listener.subscribe("/tf_static", TFMessage, qos=TF_STATIC_QOS)
    start_node("shape_viz_node", name="shape_viz_node", params=CONFIG, ready_timeout=60.0)
    from sensor_msgs.msg import JointState
    listener.wait_for_subscribers(JS, JointState, timeout=20.0)
    q = np.array([0.1, 0.05, -0.2, -0.1])
    _send_until_drawn(listener, q, 5 * NS, names)
    tf = listener.wait_for("/tf", TFMessage, lambda m: _stamp(m.transforms[0]) == 5 * NS)
    static = listener.wait_for("/tf_static", TFMessage)
    tips = arm.forward_kinematics(q)
    chain = {t.child_frame_id: (t.header.frame_id, _matrix(t)) for t in tf.transforms}
    assert chain["soft_arm_seg1_tip"][0] == "soft_arm_base"
    assert chain["soft_arm_seg2_tip"][0] == "soft_arm_seg1_tip"
    np.testing.assert_allclose(chain["soft_arm_seg1_tip"][1], tips[0], atol=1e-9)
    np.testing.assert_allclose(chain["soft_arm_seg1_tip"][1] @ chain["soft_arm_seg2_tip"][1],
                               tips[1], atol=1e-9)
    (base,) = static.transforms
    assert (base.header.frame_id, base.child_frame_id) == ("world", "soft_arm_base")
    np.testing.assert_allclose(_matrix(base), arm.base_in_world, atol=1e-9)


def test_frame_named_like_a_rigid_body_is_refused(start_node):
    import yaml

    doc = yaml.safe_load(CONFIG.read_text(encoding="utf-8"))
    doc["shape_viz_node"] = {"ros__parameters": {"viz": {"tip_frame_format": "{segment}_tip"}}}
    proc = start_node("shape_viz_node", name="shape_viz_node", params=doc, wait_ready=False)
    assert proc.wait(timeout=60.0) == 2
    assert "equal mocap rigid-body names" in proc.log()
