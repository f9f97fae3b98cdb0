"""rosbag2 MCAP writing/reading without ROS (soft_dosmc_ros.bags)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapLibWriter

from soft_dosmc_ros.bags import (
    BagError,
    BagWriter,
    MocapSource,
    bag_info,
    bag_info_command,
    format_bag_info,
    open_bag,
    read_mocap,
)
from soft_dosmc_ros.bags import message_factories as mf

T0 = 1_700_000_000_000_000_000  # ns, a realistic epoch stamp
PERIOD = 10_000_000  # 100 Hz

MOCAP4R2_DEFS = mf.MOCAP4R2_DEFINITIONS


def quiet_open(path, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return open_bag(path, **kw)


def the_mcap(bag_dir: Path) -> Path:
    (file,) = sorted(bag_dir.glob("*.mcap"))
    return file


# --------------------------------------------------------------------------- round trips

def _examples():
    stamp = T0 + 123
    tf_a = mf.transform_stamped(stamp, "world", "seg1", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    tf_b = mf.transform_stamped(stamp, "world", "seg2", (4.0, 5.0, 6.0), (1.0, 0.0, 0.0, 0.0))
    status = mf.diagnostic_status("controller: rate", "warn", "late", {"rate_hz": 99.5},
                                  hardware_id="pc1")
    return [
        ("/vrpn_mocap/seg1/pose", "geometry_msgs/msg/PoseStamped",
         mf.pose_stamped(stamp, "world", (0.1, -0.2, 0.3), (0.0, 0.0, 0.6, 0.8)),
         lambda m: (m.header.frame_id, m.pose.position.y, m.pose.orientation.z)
         == ("world", -0.2, 0.6)),
        ("/soft_arm/joint_states", "sensor_msgs/msg/JointState",
         mf.joint_state(stamp, ["seg1_dx", "seg1_dy"], [0.1, 0.2], [1.0, 2.0]),
         lambda m: list(m.name) == ["seg1_dx", "seg1_dy"]
         and np.allclose(m.position, [0.1, 0.2]) and np.allclose(m.velocity, [1.0, 2.0])
         and m.effort.size == 0),
        ("/soft_arm/pressure_command", "std_msgs/msg/Float64MultiArray",
         mf.float64_multi_array([1e5, 2e5, 3e5], label="chamber"),
         lambda m: np.allclose(m.data, [1e5, 2e5, 3e5]) and m.layout.dim[0].label == "chamber"),
        ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray",
         mf.diagnostic_array(stamp, [status]),
         lambda m: m.status[0].level == 1 and m.status[0].values[0].value == "99.5"),
        ("/mocap/transform", "geometry_msgs/msg/TransformStamped", tf_a,
         lambda m: m.child_frame_id == "seg1" and m.transform.translation.z == 3.0),
        ("/tf", "tf2_msgs/msg/TFMessage", mf.tf_message([tf_a, tf_b]),
         lambda m: [t.child_frame_id for t in m.transforms] == ["seg1", "seg2"]),
        ("/clock", "rosgraph_msgs/msg/Clock", mf.clock(stamp),
         lambda m: (m.clock.sec, m.clock.nanosec) == (stamp // 10**9, stamp % 10**9)),
    ]


def test_round_trip_every_type_with_both_timestamps(tmp_path):
    examples = _examples()
    with BagWriter(tmp_path / "bag") as bag:
        handles = [bag.add_topic(topic, msgtype) for topic, msgtype, _, _ in examples]
        for k, (handle, (_, _, msg, _)) in enumerate(zip(handles, examples, strict=True)):
            bag.write_message(handle, msg, recv_ns=T0 + 1000 * (k + 1), pub_ns=T0 + 10 * k)
    with open_bag(tmp_path / "bag") as bag:
        assert bag.clean and not bag.warnings and bag.storage == "mcap"
        assert {t: s.count for t, s in bag.topics.items()} == {e[0]: 1 for e in examples}
        seen = list(bag.decoded())
        assert [raw.topic for raw, _ in seen] == [e[0] for e in examples]  # recv order
        for k, ((raw, msg), (topic, msgtype, _, check)) in enumerate(
                zip(seen, examples, strict=True)):
            assert raw.msgtype == msgtype
            assert raw.recv_ns == T0 + 1000 * (k + 1)
            assert raw.pub_ns == T0 + 10 * k
            assert check(msg), topic


def test_pub_defaults_to_recv_and_topic_filter(tmp_path):
    with BagWriter(tmp_path / "bag") as bag:
        a = bag.add_topic("/a", "rosgraph_msgs/msg/Clock")
        b = bag.add_topic("/b", "rosgraph_msgs/msg/Clock")
        for i in range(5):
            bag.write_message(a, mf.clock(i), recv_ns=T0 + 2 * i)
            bag.write_message(b, mf.clock(i), recv_ns=T0 + 2 * i + 1)
        assert bag.message_count == 10
    with open_bag(tmp_path / "bag") as bag:
        only_b = list(bag.messages("/b"))
        assert [m.recv_ns for m in only_b] == [T0 + 2 * i + 1 for i in range(5)]
        assert all(m.pub_ns == m.recv_ns for m in only_b)
        window = list(bag.messages(start_ns=T0 + 2, end_ns=T0 + 5))
        assert [m.recv_ns for m in window] == [T0 + 2, T0 + 3, T0 + 4]


def test_rclpy_bytes_round_trip_byte_identical(tmp_path):
    serialization = pytest.importorskip("rclpy.serialization")
    geometry_msgs = pytest.importorskip("geometry_msgs.msg")
    sensor_msgs = pytest.importorskip("sensor_msgs.msg")

    pose = geometry_msgs.PoseStamped()
    pose.header.frame_id = "world"
    pose.header.stamp.sec, pose.header.stamp.nanosec = 1_700_000_000, 5
    pose.pose.position.x, pose.pose.orientation.w = 0.25, 1.0
    js = sensor_msgs.JointState()
    js.name = ["seg1_dx", "seg1_dy", "seg1_dl"]
    js.position = [0.1, -0.2, 0.03]
    js.velocity = [1.0, 2.0, 3.0]
    raw_pose = serialization.serialize_message(pose)
    raw_js = serialization.serialize_message(js)

    with BagWriter(tmp_path / "bag") as bag:
        hp = bag.add_topic("/vrpn_mocap/seg1/pose", "geometry_msgs/msg/PoseStamped",
                           qos="best_effort")
        hj = bag.add_topic("/soft_arm/joint_states", "sensor_msgs/msg/JointState")
        bag.write_serialized(hp, raw_pose, recv_ns=T0 + 20, pub_ns=T0 + 5)
        bag.write_serialized(hj, raw_js, recv_ns=T0 + 30, pub_ns=T0 + 7)
    with open_bag(tmp_path / "bag") as bag:
        got = {m.topic: m for m in bag.messages()}
        assert got["/vrpn_mocap/seg1/pose"].data == raw_pose
        assert got["/soft_arm/joint_states"].data == raw_js
        back = serialization.deserialize_message(got["/vrpn_mocap/seg1/pose"].data,
                                                 geometry_msgs.PoseStamped)
        assert back == pose
        back_js = serialization.deserialize_message(got["/soft_arm/joint_states"].data,
                                                    sensor_msgs.JointState)
        assert list(back_js.position) == [0.1, -0.2, 0.03]
        decoded = bag.decode(got["/vrpn_mocap/seg1/pose"])  # rosbags agrees with rclpy
        assert decoded.pose.position.x == 0.25 and decoded.header.stamp.nanosec == 5


def test_rosbags_serialization_deserializes_in_rclpy(tmp_path):
    serialization = pytest.importorskip("rclpy.serialization")
    std_msgs = pytest.importorskip("std_msgs.msg")
    with BagWriter(tmp_path / "bag") as bag:
        h = bag.add_topic("/soft_arm/pressure_measured", "std_msgs/msg/Float64MultiArray")
        bag.write_message(h, mf.float64_multi_array([1.5, 2.5]), recv_ns=T0)
    with open_bag(tmp_path / "bag") as bag:
        (raw,) = bag.messages()
    msg = serialization.deserialize_message(raw.data, std_msgs.Float64MultiArray)
    assert list(msg.data) == [1.5, 2.5]


# --------------------------------------------------------------------------- format checks

def _write_small(path: Path, n: int = 20, **kw) -> None:
    with BagWriter(path, **kw) as bag:
        pose = bag.add_topic("/vrpn_mocap/seg1/pose", "geometry_msgs/msg/PoseStamped",
                             qos="best_effort")
        js = bag.add_topic("/soft_arm/joint_states", "sensor_msgs/msg/JointState")
        for i in range(n):
            t = T0 + i * PERIOD
            bag.write_message(pose, mf.pose_stamped(t, "world", (0.001 * i, 0.0, 0.5)),
                              recv_ns=t + 900_000, pub_ns=t + 100_000)
            bag.write_message(js, mf.joint_state(t, ["q"], [0.01 * i]), recv_ns=t + 950_000,
                              pub_ns=t + 940_000)


def test_metadata_says_jazzy_in_yaml_and_mcap(tmp_path):
    _write_small(tmp_path / "bag")
    meta = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    assert info["ros_distro"] == "jazzy"
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == ["bag_0.mcap"]
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"][0]
           for t in info["topics_with_message_count"]}
    assert qos["/vrpn_mocap/seg1/pose"]["reliability"] == "best_effort"
    assert qos["/soft_arm/joint_states"]["reliability"] == "reliable"
    with (tmp_path / "bag" / "bag_0.mcap").open("rb") as fh:
        records = [m for m in make_reader(fh).iter_metadata() if m.name == "rosbag2"]
    assert len(records) == 1
    assert yaml.safe_load(records[0].metadata["serialized_metadata"])["ros_distro"] == "jazzy"
    with open_bag(tmp_path / "bag") as bag:
        assert bag.ros_distro == "jazzy"
        assert bag.topics["/vrpn_mocap/seg1/pose"].reliability == "best_effort"


def test_readable_by_mcap_library_with_schemas(tmp_path):
    _write_small(tmp_path / "bag", n=5)
    with (tmp_path / "bag" / "bag_0.mcap").open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {"geometry_msgs/msg/PoseStamped", "sensor_msgs/msg/JointState"}
        for schema in schemas.values():
            assert schema.encoding == "ros2msg"
            assert b"MSG: std_msgs/Header" in schema.data
        pose_schema = schemas["geometry_msgs/msg/PoseStamped"].data.decode()
        assert pose_schema.startswith("std_msgs/Header header\ngeometry_msgs/Pose pose")
        channels = {c.topic: c for c in summary.channels.values()}
        assert channels["/vrpn_mocap/seg1/pose"].message_encoding == "cdr"
        assert "best_effort" in channels["/vrpn_mocap/seg1/pose"].metadata[
            "offered_qos_profiles"]
        assert channels["/vrpn_mocap/seg1/pose"].metadata["topic_type_hash"].startswith(
            "RIHS01_")
        assert summary.statistics.message_count == 10
        msgs = list(reader.iter_messages(topics=["/vrpn_mocap/seg1/pose"]))
    assert [m.log_time - m.publish_time for _, _, m in msgs] == [800_000] * 5


def test_refuses_to_overwrite(tmp_path):
    _write_small(tmp_path / "bag", n=2)
    with pytest.raises(BagError, match=r"bag '.*bag'.*refusing to overwrite"):
        BagWriter(tmp_path / "bag")
    _write_small(tmp_path / "bag", n=3, overwrite=True)
    with open_bag(tmp_path / "bag") as bag:
        assert bag.message_count == 6
    other = tmp_path / "notes"
    other.mkdir()
    (other / "important.txt").write_text("keep me")
    with pytest.raises(BagError, match="not part of a rosbag2 bag"):
        BagWriter(other, overwrite=True)
    assert (other / "important.txt").exists()


def test_writer_misuse_is_a_bag_error(tmp_path):
    writer = BagWriter(tmp_path / "bag")
    with pytest.raises(BagError, match="not open"):
        writer.add_topic("/a", "rosgraph_msgs/msg/Clock")
    with writer as bag:
        h = bag.add_topic("/a", "rosgraph_msgs/msg/Clock")
        with pytest.raises(BagError, match="already added"):
            bag.add_topic("/a", "rosgraph_msgs/msg/Clock")
        with pytest.raises(BagError, match="unknown message type"):
            bag.add_topic("/b", "acme_msgs/msg/Nothing")
        with pytest.raises(BagError, match="qos"):
            bag.add_topic("/c", "rosgraph_msgs/msg/Clock", qos="sometimes")
        with pytest.raises(BagError, match="topic '/a'"):
            bag.write_serialized(h, b"\x00\x01\x00\x00", recv_ns=-5)
        with pytest.raises(BagError, match="cannot serialize"):
            bag.write_message(h, mf.pose_stamped(0, "w", (0, 0, 0)), recv_ns=1)
        bag.write_message(h, mf.clock(1), recv_ns=1)
    with pytest.raises(BagError, match="closed"):
        writer.write_message(h, mf.clock(1), recv_ns=2)


def test_exception_inside_with_block_still_finishes_the_bag(tmp_path):
    with pytest.raises(RuntimeError), BagWriter(tmp_path / "bag") as bag:
        h = bag.add_topic("/a", "rosgraph_msgs/msg/Clock")
        bag.write_message(h, mf.clock(1), recv_ns=T0)
        raise RuntimeError("boom")
    with open_bag(tmp_path / "bag") as bag:
        assert bag.clean and bag.message_count == 1


def test_reads_sqlite3_storage(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with Writer(tmp_path / "sq", version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/clock", "rosgraph_msgs/msg/Clock", typestore=store)
        for i in range(3):
            w.write(conn, T0 + i, bytes(store.serialize_cdr(mf.clock(i), conn.msgtype)))
    with open_bag(tmp_path / "sq") as bag:
        assert bag.storage == "sqlite3"
        got = list(bag.decoded())
    assert [(r.recv_ns, r.pub_ns, m.clock.nanosec) for r, m in got] == [
        (T0 + i, None, i) for i in range(3)]


# --------------------------------------------------------------------------- read_mocap

def _quat_z(angle):
    return (0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2))


def test_read_mocap_pose_stamped_per_segment_with_missing_and_misaligned_frames(tmp_path):
    with BagWriter(tmp_path / "bag") as bag:
        s1 = bag.add_topic("/vrpn_mocap/seg1/pose", "geometry_msgs/msg/PoseStamped",
                           qos="best_effort")
        s2 = bag.add_topic("/vrpn_mocap/seg2/pose", "geometry_msgs/msg/PoseStamped",
                           qos="best_effort")
        for i in range(10):
            t = T0 + i * PERIOD
            # unnormalised quaternion (0, 0, 2, 2): 90 degrees about z after normalisation
            bag.write_message(s1, mf.pose_stamped(t, "world", (i, 0.0, 0.0), (0, 0, 2, 2)),
                              recv_ns=t + 1_000_000)
            if i == 4:
                continue  # dropped frame of seg2
            t2 = t + (3_000 if i == 7 else 0)  # seg2's frame 7 carries a different stamp
            bag.write_message(s2, mf.pose_stamped(t2, "world", (0.0, i, 0.0)),
                              recv_ns=t + 2_000_000)
    series = read_mocap(tmp_path / "bag", {"seg1": "/vrpn_mocap/seg1/pose",
                                            "seg2": {"topic": "/vrpn_mocap/seg2/pose"}})
    assert series.segments == ("seg1", "seg2")
    assert len(series) == 11  # 10 stamps + seg2's shifted one
    assert series.poses["seg1"].shape == (11, 4, 4)
    assert np.isfinite(series.poses["seg1"]).all() and np.isfinite(series.poses["seg2"]).all()
    r = series.poses["seg1"][0, :3, :3]
    assert np.allclose(r, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.allclose(series.poses["seg1"][:, 3], [0, 0, 0, 1])
    v1, v2 = series.valid["seg1"], series.valid["seg2"]
    assert v1.sum() == 10 and v2.sum() == 9
    row4 = int(np.searchsorted(series.stamp_ns, T0 + 4 * PERIOD))
    assert not v2[row4] and v1[row4]
    assert np.allclose(series.poses["seg2"][row4], series.poses["seg2"][row4 - 1])  # held
    assert (series.complete() == (v1 & v2)).all() and series.complete().sum() == 8
    assert series.stamps[0] == pytest.approx(T0 * 1e-9)
    assert series.recv_time[0] == pytest.approx((T0 + 2_000_000) * 1e-9)
    assert series.recv["seg1"][0] == pytest.approx((T0 + 1_000_000) * 1e-9)


def test_read_mocap_transform_stamped(tmp_path):
    with BagWriter(tmp_path / "bag") as bag:
        h = bag.add_topic("/mocap/transforms", "geometry_msgs/msg/TransformStamped")
        for i in range(6):
            t = T0 + i * PERIOD
            bag.write_message(h, mf.transform_stamped(t, "world", "seg1", (0, 0, 0.1 * i),
                                                      _quat_z(0.1 * i)), recv_ns=t + 5)
            bag.write_message(h, mf.transform_stamped(t, "world", "seg2", (1, 1, 1)),
                              recv_ns=t + 6)
    series = read_mocap(tmp_path / "bag", {"seg1": ("/mocap/transforms", "seg1"),
                                            "seg2": MocapSource("/mocap/transforms", "seg2")})
    assert len(series) == 6 and series.complete().all()
    assert np.allclose(series.poses["seg1"][:, 2, 3], 0.1 * np.arange(6))
    angle = np.arctan2(series.poses["seg1"][:, 1, 0], series.poses["seg1"][:, 0, 0])
    assert np.allclose(angle, 0.1 * np.arange(6))
    assert np.allclose(series.poses["seg2"][:, :3, 3], 1.0)


def test_read_mocap_tf_with_named_child_frames(tmp_path):
    with BagWriter(tmp_path / "bag") as bag:
        h = bag.add_topic("/tf", "tf2_msgs/msg/TFMessage")
        for i in range(5):
            t = T0 + i * PERIOD
            transforms = [mf.transform_stamped(t, "world", "base_link", (9, 9, 9)),
                          mf.transform_stamped(t, "world", "seg1_tip", (0.1 * i, 0, 0))]
            if i != 2:
                transforms.append(mf.transform_stamped(t, "world", "/seg2_tip", (0, 0.2 * i, 0)))
            bag.write_message(h, mf.tf_message(transforms), recv_ns=t + 7)
    series = read_mocap(tmp_path / "bag", {"seg1": ("/tf", "seg1_tip"),
                                            "seg2": ("/tf", "seg2_tip")})
    assert len(series) == 5
    assert series.valid["seg1"].all()
    assert list(series.valid["seg2"]) == [True, True, False, True, True]
    assert np.allclose(series.poses["seg1"][:, 0, 3], 0.1 * np.arange(5))
    assert series.poses["seg2"][3, 1, 3] == pytest.approx(0.6)
    with pytest.raises(BagError, match=r"segment 'x' \(frame 'elbow'\).*names seen: "
                                       r"base_link, seg1_tip, seg2_tip"):
        read_mocap(tmp_path / "bag", {"x": ("/tf", "elbow")})
    with pytest.raises(BagError, match="child frame"):
        read_mocap(tmp_path / "bag", {"x": "/tf"})


def _write_rigid_bodies_bag(path: Path) -> None:
    writer = BagWriter(path)
    writer.register_types(MOCAP4R2_DEFS)
    store = writer.typestore
    bodies_cls = store.types["mocap4r2_msgs/msg/RigidBodies"]
    body_cls = store.types["mocap4r2_msgs/msg/RigidBody"]
    pose_cls = store.types["geometry_msgs/msg/Pose"]
    with writer as bag:
        h = bag.add_topic("/rigid_bodies", "mocap4r2_msgs/msg/RigidBodies", qos="best_effort")
        for i in range(4):
            t = T0 + i * PERIOD
            bodies = []
            for name, x in (("seg1", 0.1 * i), ("seg2", 1.0 + 0.1 * i)):
                p = mf.pose_stamped(t, "world", (x, 0.0, 0.0), _quat_z(0.5)).pose
                bodies.append(body_cls(rigid_body_name=name, markers=[],
                                       pose=pose_cls(position=p.position,
                                                     orientation=p.orientation)))
            msg = bodies_cls(header=mf.header(t, "world"), frame_number=i, rigidbodies=bodies)
            bag.write_message(h, msg, recv_ns=t + 11)


def test_read_mocap_rigid_bodies_from_definitions_stored_in_the_bag(tmp_path):
    _write_rigid_bodies_bag(tmp_path / "bag")
    with (tmp_path / "bag" / "bag_0.mcap").open("rb") as fh:
        schemas = {s.name: s for s in make_reader(fh).get_summary().schemas.values()}
    text = schemas["mocap4r2_msgs/msg/RigidBodies"].data.decode()
    assert "MSG: mocap4r2_msgs/RigidBody" in text and "MSG: mocap4r2_msgs/Marker" in text
    # the reader knows nothing about mocap4r2: the definitions come from the bag
    with open_bag(tmp_path / "bag") as bag:
        assert bag.topics["/rigid_bodies"].has_definition
        raw, msg = next(bag.decoded("/rigid_bodies"))
        assert msg.rigidbodies[1].rigid_body_name == "seg2"
    series = read_mocap(tmp_path / "bag", {"seg1": ("/rigid_bodies", "seg1"),
                                            "seg2": ("/rigid_bodies", "seg2")})
    assert len(series) == 4 and series.complete().all()
    assert np.allclose(series.poses["seg2"][:, 0, 3], 1.0 + 0.1 * np.arange(4))
    assert np.allclose(series.poses["seg1"][0, :3, :3],
                       [[math.cos(0.5), -math.sin(0.5), 0], [math.sin(0.5), math.cos(0.5), 0],
                        [0, 0, 1]])
    with pytest.raises(BagError, match="rigid body name"):
        read_mocap(tmp_path / "bag", {"seg1": "/rigid_bodies"})


# --------------------------------------------------------------------------- errors

def test_missing_path(tmp_path):
    with pytest.raises(BagError, match=r"bag '.*nowhere': does not exist"):
        open_bag(tmp_path / "nowhere")
    with pytest.raises(BagError, match="does not exist"):
        read_mocap(tmp_path / "nowhere", {"seg1": "/x"})


def test_empty_bag(tmp_path):
    with BagWriter(tmp_path / "bag") as bag:
        bag.add_topic("/a", "rosgraph_msgs/msg/Clock")
    with pytest.raises(BagError, match=r"bag '.*bag': contains no messages"):
        open_bag(tmp_path / "bag")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(BagError, match="not a rosbag2 bag"):
        open_bag(tmp_path / "empty_dir")
    (tmp_path / "zero.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="empty"):
        open_bag(tmp_path / "zero.mcap")


def test_corrupt_bytes(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(BagError, match=r"garbage\.mcap.*corrupt.*bad magic"):
        open_bag(garbage)
    # valid framing, damaged chunk contents: detected by the chunk CRC
    _write_small(tmp_path / "bag", n=50)
    mcap_file = the_mcap(tmp_path / "bag")
    data = bytearray(mcap_file.read_bytes())
    middle = len(data) // 3
    data[middle:middle + 64] = b"\xff" * 64
    mcap_file.write_bytes(bytes(data))
    with pytest.raises(BagError, match=r"bag '.*bag'"):
        with quiet_open(tmp_path / "bag") as bag:
            list(bag.messages())
    bad_yaml = tmp_path / "bag2"
    _write_small(bad_yaml, n=2)
    (bad_yaml / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    with pytest.raises(BagError, match="metadata.yaml is corrupt"):
        open_bag(bad_yaml)


def test_truncated_file_without_recoverable_messages(tmp_path):
    _write_small(tmp_path / "bag", n=5)
    mcap_file = the_mcap(tmp_path / "bag")
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[:40])  # inside the header/first chunk
    with pytest.raises(BagError, match=r"bag '.*bag': is truncated or corrupt.*no MCAP "
                                       r"footer.*no complete message"):
        open_bag(tmp_path / "bag")
    mcap_file.write_bytes(data[:5])
    with pytest.raises(BagError, match="truncated"):
        open_bag(tmp_path / "bag")


def test_missing_topic(tmp_path):
    _write_small(tmp_path / "bag", n=3)
    with open_bag(tmp_path / "bag") as bag, pytest.raises(
            BagError, match=r"bag '.*bag', topic '/nope': topic not in bag"):
        list(bag.messages(["/nope"]))
    with pytest.raises(BagError, match=r"topic '/vrpn_mocap/seg9/pose'.*segment 'seg9'"):
        read_mocap(tmp_path / "bag", {"seg9": "/vrpn_mocap/seg9/pose"})
    with pytest.raises(BagError, match=r"topic '/soft_arm/joint_states'.*unsupported pose"):
        read_mocap(tmp_path / "bag", {"seg1": "/soft_arm/joint_states"})


def test_unknown_type_without_stored_definition(tmp_path):
    path = tmp_path / "thing.mcap"
    with path.open("wb") as fh:
        writer = McapLibWriter(fh, compression=CompressionType.NONE)
        writer.start("ros2", "test")
        schema = writer.register_schema("acme_msgs/msg/Thing", "ros2msg", b"")
        channel = writer.register_channel("/thing", "cdr", schema, {})
        writer.add_message(channel, T0, b"\x00\x01\x00\x00\x01\x00\x00\x00", T0)
        writer.finish()
    with open_bag(path) as bag:
        assert not bag.topics["/thing"].has_definition
        (raw,) = bag.messages()  # raw access still works
        with pytest.raises(BagError, match=r"topic '/thing'.*unknown message type "
                                           r"'acme_msgs/msg/Thing'"):
            bag.decode(raw)
        with pytest.raises(BagError, match="unknown message type"):
            next(bag.decoded("/thing"))


# --------------------------------------------------------------------------- killed writer

def test_truncated_before_footer_and_metadata_deleted_is_recovered(tmp_path):
    _write_small(tmp_path / "bag", n=300, chunk_size=4096)
    mcap_file = the_mcap(tmp_path / "bag")
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[: int(len(data) * 0.6)])
    (tmp_path / "bag" / "metadata.yaml").unlink()
    with pytest.warns(UserWarning, match=r"was not closed cleanly .*no MCAP footer.*recovered "
                                         r"\d+ messages"):
        bag = open_bag(tmp_path / "bag")
    with bag:
        assert not bag.clean
        n = bag.message_count
        assert 0 < n < 600
        assert f"recovered {n} messages" in bag.warnings[0]
        recv = [m.recv_ns for m in bag.messages()]
        assert recv == sorted(recv)
        raw, msg = next(bag.decoded("/vrpn_mocap/seg1/pose"))
        assert raw.pub_ns == T0 + 100_000 and msg.pose.position.z == 0.5
    with pytest.raises(BagError, match="not closed cleanly.*recover=True"):
        open_bag(tmp_path / "bag", recover=False)
    series = quiet_open_series(tmp_path / "bag")
    assert series.valid["seg1"].all() and "recovered" in series.warnings[0]


def quiet_open_series(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_mocap(path, {"seg1": "/vrpn_mocap/seg1/pose"})


def test_writer_abandoned_without_close_keeps_flushed_messages(tmp_path):
    writer = BagWriter(tmp_path / "bag").open()
    h = writer.add_topic("/vrpn_mocap/seg1/pose", "geometry_msgs/msg/PoseStamped",
                         qos="best_effort")
    for i in range(30):
        t = T0 + i * PERIOD
        writer.write_message(h, mf.pose_stamped(t, "world", (i, 0, 0)), recv_ns=t)
    writer.flush()  # what a recorder does periodically
    for i in range(30, 35):  # still in the pending chunk when the process "dies"
        t = T0 + i * PERIOD
        writer.write_message(h, mf.pose_stamped(t, "world", (i, 0, 0)), recv_ns=t)
    assert not (tmp_path / "bag" / "metadata.yaml").exists()
    bag = quiet_open(tmp_path / "bag")
    with bag:
        assert bag.message_count == 30
        assert bag.warnings == (f"bag {str(tmp_path / 'bag')!r} was not closed cleanly "
                                "(metadata.yaml missing; no MCAP footer in bag_0.mcap): "
                                "recovered 30 messages",)
        assert bag.topics["/vrpn_mocap/seg1/pose"].reliability == "best_effort"


def test_metadata_deleted_but_mcap_complete(tmp_path):
    _write_small(tmp_path / "bag", n=10)
    (tmp_path / "bag" / "metadata.yaml").unlink()
    with pytest.warns(UserWarning, match=r"metadata.yaml missing\): recovered 20 messages"):
        bag = open_bag(tmp_path / "bag")
    with bag:
        assert bag.message_count == 20 and bag.ros_distro == "jazzy"
        assert all(m.pub_ns is not None for m in bag.messages())


def test_bare_mcap_file(tmp_path):
    _write_small(tmp_path / "bag", n=4)
    with open_bag(the_mcap(tmp_path / "bag")) as bag:
        assert bag.clean and bag.message_count == 8 and bag.ros_distro == "jazzy"


# --------------------------------------------------------------------------- bag_info

def _write_with_drops(path: Path, n: int, dropped: set[int]) -> None:
    with BagWriter(path) as bag:
        pose = bag.add_topic("/vrpn_mocap/seg1/pose", "geometry_msgs/msg/PoseStamped",
                             qos="best_effort")
        diag = bag.add_topic("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
        for i in range(n):
            t = T0 + i * PERIOD
            if i not in dropped:
                bag.write_message(pose, mf.pose_stamped(t, "world", (0, 0, 0)), recv_ns=t)
            if i % 100 == 0:
                bag.write_message(diag, mf.diagnostic_array(t, []), recv_ns=t + 1)


def test_bag_info_detects_dropped_frames(tmp_path):
    _write_with_drops(tmp_path / "bag", 500, dropped={100, 101, 102, 250, 400})
    info = bag_info(tmp_path / "bag")
    assert info["ros_distro"] == "jazzy" and info["clean"] and info["storage"] == "mcap"
    topics = {t["name"]: t for t in info["topics"]}
    pose = topics["/vrpn_mocap/seg1/pose"]
    assert pose["count"] == 495 and pose["type"] == "geometry_msgs/msg/PoseStamped"
    assert pose["reliability"] == "best_effort"
    assert pose["median_period_s"] == pytest.approx(0.01)
    assert pose["gap_count"] == 3
    assert pose["longest_gap_s"] == pytest.approx(0.04)
    assert pose["longest_gap_at_s"] == pytest.approx(1.03)
    assert pose["missing_estimate"] == 5
    assert pose["rate_hz"] == pytest.approx(494 / 4.99)
    assert topics["/diagnostics"]["gap_count"] == 0 and topics["/diagnostics"]["count"] == 5
    assert info["message_count"] == 500
    assert info["duration_s"] == pytest.approx(4.99)
    text = format_bag_info(info)
    assert "/vrpn_mocap/seg1/pose" in text and "best_effort" in text and "0.0400" in text


def test_bag_info_command(tmp_path, capsys):
    _write_with_drops(tmp_path / "bag", 50, dropped=set())
    assert bag_info_command(tmp_path / "bag") == 0
    out, err = capsys.readouterr()
    assert "/diagnostics" in out and err == ""
    assert bag_info_command(tmp_path / "missing") == 1
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and err.startswith("error: bag '") and "does not exist" in err
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert bag_info_command(tmp_path / "junk.mcap") == 1
    assert capsys.readouterr().err.startswith("error: ")


def test_writer_process_killed_with_sigkill(tmp_path):
    import signal
    import subprocess
    import sys
    import textwrap

    script = textwrap.dedent(f"""
        import os, signal
        from soft_dosmc_ros.bags import BagWriter
        from soft_dosmc_ros.bags import message_factories as mf
        w = BagWriter({str(tmp_path / 'bag')!r}).open()
        h = w.add_topic("/vrpn_mocap/seg1/pose", "geometry_msgs/msg/PoseStamped",
                        qos="best_effort")
        for i in range(43):
            t = {T0} + i * {PERIOD}
            w.write_message(h, mf.pose_stamped(t, "world", (i, 0, 0)), recv_ns=t)
            if i == 39:
                w.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1],
                          capture_output=True, timeout=60, check=False)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    with pytest.warns(UserWarning, match=r"not closed cleanly.*recovered 40 messages"):
        bag = open_bag(tmp_path / "bag")
    with bag:
        xs = [msg.pose.position.x for _, msg in bag.decoded()]
    assert xs == [float(i) for i in range(40)]


# --------------------------------------------------------------------------- fast paths
# The reader splits MCAP chunks itself and decodes PoseStamped with struct (speed); both
# must give exactly what the mcap library and the rosbags deserializer give.

SHIPPED = Path(__file__).resolve().parents[1] / "bags"


def _library_messages(bag_dir: Path, topics=None, start_ns=None, end_ns=None):
    out = []
    with the_mcap(bag_dir).open("rb") as fh:
        for _schema, channel, message in make_reader(fh, validate_crcs=True).iter_messages(
                topics=topics, starting_at=start_ns, ending_before=end_ns,
                log_time_order=True):
            out.append((channel.topic, message.log_time, message.publish_time, message.data))
    return out


def _write_interleaved(path: Path) -> None:
    """Small chunks whose receive-time ranges overlap, with equal receive times across
    topics and messages written out of receive-time order."""
    rng = np.random.default_rng(3)
    with BagWriter(path, chunk_size=600) as bag:
        a = bag.add_topic("/a", "geometry_msgs/msg/PoseStamped")
        b = bag.add_topic("/b", "sensor_msgs/msg/JointState")
        for i in range(300):
            t = T0 + int(rng.integers(0, 40)) * PERIOD           # many equal receive times
            bag.write_message(a, mf.pose_stamped(t, "world", (i, 0.0, 0.0)), recv_ns=t)
            bag.write_message(b, mf.joint_state(t, ["q"], [float(i)]), recv_ns=t)


@pytest.mark.parametrize("name", ["paper_experiment_dosmc", "pressure_sweep", "interleaved"])
def test_chunk_reader_matches_the_mcap_library(tmp_path, name):
    if name == "interleaved":
        bag_dir = tmp_path / name
        _write_interleaved(bag_dir)
    else:
        bag_dir = SHIPPED / name
    with quiet_open(bag_dir) as bag:
        topics = sorted(bag.topics)
        mid = (bag.start_ns + bag.end_ns) // 2
        cases = [(None, None, None), (topics[:2], None, None), (topics[-1:], mid, None),
                 (None, bag.start_ns + 1, mid)]
        for wanted, lo, hi in cases:
            ours = [(m.topic, m.recv_ns, m.pub_ns, m.data)
                    for m in bag.messages(wanted, start_ns=lo, end_ns=hi)]
            assert ours == _library_messages(bag_dir, wanted, lo, hi), (wanted, lo, hi)


def test_pose_stamped_struct_decoder_matches_rosbags(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    from soft_dosmc_ros.bags.reader import _pose_stamped_values, _stamp_ns

    store = get_typestore(Stores.ROS2_JAZZY)
    kind = "geometry_msgs/msg/PoseStamped"
    checked = 0
    with quiet_open(SHIPPED / "paper_experiment_dosmc") as bag:
        for raw, msg in bag.decoded([t for t, s in bag.topics.items() if s.msgtype == kind]):
            stamp, values = _pose_stamped_values(raw.data)
            assert stamp == _stamp_ns(msg.header)
            p, q = msg.pose.position, msg.pose.orientation
            assert values == (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
            checked += 1
    assert checked > 1000
    for frame in ("", "w", "world", "frame_of_length_17"):     # every padding length
        msg = mf.pose_stamped(T0 + 7, frame, (0.1, -0.2, 1e300), (0.0, 0.5, -0.5, 0.7))
        for little in (True, False):
            data = bytes(store.serialize_cdr(msg, kind, little_endian=little))
            stamp, values = _pose_stamped_values(data)
            back = store.deserialize_cdr(data, kind)
            assert stamp == T0 + 7
            assert values == (back.pose.position.x, back.pose.position.y,
                              back.pose.position.z, back.pose.orientation.x,
                              back.pose.orientation.y, back.pose.orientation.z,
                              back.pose.orientation.w)
            assert _pose_stamped_values(data[:-1]) is None              # truncated
            assert _pose_stamped_values(data + b"\0" * 8) is None       # not this layout


def _stored(store, msg, kind, little):
    return bytes(store.serialize_cdr(msg, kind, little_endian=little))


def test_joint_state_struct_decoder_matches_rosbags():
    from rosbags.typesys import Stores, get_typestore

    from soft_dosmc_ros.bags.reader import _joint_state_values, _stamp_ns

    def same(fast, generic):                 # same float64 bits, same shape
        generic = np.asarray(generic, dtype=np.float64)
        return (fast.dtype == np.float64 and fast.shape == generic.shape
                and np.array_equal(fast.view(np.uint64), generic.view(np.uint64)))

    store = get_typestore(Stores.ROS2_JAZZY)
    kind = "sensor_msgs/msg/JointState"
    checked = 0
    with quiet_open(SHIPPED / "paper_experiment_dosmc") as bag:
        for raw, msg in bag.decoded([t for t, s in bag.topics.items() if s.msgtype == kind]):
            stamp, names, position, velocity, effort = _joint_state_values(raw.data)
            assert stamp == _stamp_ns(msg.header) and names == tuple(msg.name)
            assert same(position, msg.position) and same(velocity, msg.velocity)
            assert same(effort, msg.effort)
            checked += 1
    assert checked > 5000
    rng = np.random.default_rng(5)
    for frame in ("", "w", "wo", "wor", "world"):                  # every padding length
        for names in ([], ["a"], ["seg2_dx", "seg2_dy"], ["abc", "", "defgh"]):
            n = len(names)
            for fields in ((1, 1, 1), (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)):
                pos, vel, eff = (rng.normal(size=n) * 1e3 if f else None for f in fields)
                msg = mf.joint_state(T0 + 7, names, pos, vel, eff)
                msg.header.frame_id = frame
                for little in (True, False):
                    data = _stored(store, msg, kind, little)
                    back = store.deserialize_cdr(data, kind)
                    stamp, got_names, *arrays = _joint_state_values(data)
                    assert stamp == T0 + 7 and got_names == tuple(back.name)
                    for got, want in zip(arrays, (back.position, back.velocity, back.effort)):
                        assert same(got, want)
                    assert _joint_state_values(data[:-4]) is None          # truncated
                    assert _joint_state_values(data + b"\0" * 8) is None   # not this layout
    bad = bytearray(_stored(store, mf.joint_state(T0, ["q"], [1.0]), kind, True))
    bad[bad.index(b"q\0") + 1] = ord("x")                          # string without its NUL
    assert _joint_state_values(bytes(bad)) is None
    assert _joint_state_values(b"\0\2\0\0" + bytes(40)) is None    # not plain CDR


def test_float64_multi_array_struct_decoder_matches_rosbags():
    from rosbags.typesys import Stores, get_typestore

    from soft_dosmc_ros.bags.reader import _float64_multi_array_data

    store = get_typestore(Stores.ROS2_JAZZY)
    kind = "std_msgs/msg/Float64MultiArray"
    types = store.types
    dim, layout = types["std_msgs/msg/MultiArrayDimension"], types["std_msgs/msg/MultiArrayLayout"]
    checked = 0
    with quiet_open(SHIPPED / "paper_experiment_dosmc") as bag:
        for raw, msg in bag.decoded([t for t, s in bag.topics.items() if s.msgtype == kind]):
            data = _float64_multi_array_data(raw.data)
            assert data.dtype == np.float64 and np.array_equal(data, msg.data)
            checked += 1
    assert checked > 1000
    for labels in ([], [""], ["c"], ["chamber"], ["ab", "cdefg", ""]):
        for n in (0, 1, 4):
            msg = types[kind](layout=layout(dim=[dim(label=lb, size=n, stride=1) for lb in labels],
                                            data_offset=3),
                              data=np.linspace(-2e5, 3e5, n))
            for little in (True, False):
                data = _stored(store, msg, kind, little)
                back = store.deserialize_cdr(data, kind)
                got = _float64_multi_array_data(data)
                assert got.dtype == np.float64 and got.shape == back.data.shape
                assert np.array_equal(got.view(np.uint64),
                                      np.asarray(back.data, dtype=np.float64).view(np.uint64))
                assert _float64_multi_array_data(data[:-4]) is None          # truncated
                assert _float64_multi_array_data(data + b"\0" * 8) is None   # not this layout


def test_struct_decoders_only_for_the_standard_definitions():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from soft_dosmc_ros.bags.reader import _has_standard_definition

    with quiet_open(SHIPPED / "paper_experiment_dosmc") as bag:
        for kind in ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray",
                     "geometry_msgs/msg/PoseStamped"):
            assert _has_standard_definition(bag.typestore, kind)
        assert not _has_standard_definition(bag.typestore, "tf2_msgs/msg/TFMessage")
    store = get_typestore(Stores.EMPTY)                     # a bag's own JointState
    store.register(get_types_from_msg("std_msgs/Header header\nstring[] name\nfloat32[] position",
                                      "sensor_msgs/msg/JointState"))
    store.register({k: v for k, v in get_typestore(Stores.ROS2_JAZZY).fielddefs.items()
                    if k not in store.fielddefs})
    assert not _has_standard_definition(store, "sensor_msgs/msg/JointState")
    assert _has_standard_definition(store, "std_msgs/msg/Float64MultiArray")


def test_mocap_from_bag_hands_other_topics_to_visit_in_the_same_pass():
    from soft_dosmc_ros.bags import mocap_from_bag

    mapping = {"seg1": "/vrpn_mocap/seg1_tip/pose", "seg2": "/vrpn_mocap/seg2_tip/pose"}
    others = ["/soft_arm/reference", "/soft_arm/pressure_command"]
    with quiet_open(SHIPPED / "controller_fault") as bag:
        alone = mocap_from_bag(bag, mapping)
        expected = list(bag.messages(others))
        seen = []
        together = mocap_from_bag(bag, mapping, also=others, visit=seen.append)
        assert seen == expected and len(seen) > 1000
        assert np.array_equal(together.stamp_ns, alone.stamp_ns)
        for seg in mapping:
            assert np.array_equal(together.poses[seg], alone.poses[seg])
            assert np.array_equal(together.valid[seg], alone.valid[seg])
            assert np.array_equal(together.recv[seg], alone.recv[seg])
        with pytest.raises(BagError, match="/not/there"):
            mocap_from_bag(bag, mapping, also=["/not/there"], visit=seen.append)
        with pytest.raises(BagError, match="visit"):
            mocap_from_bag(bag, mapping, also=others)


# --------------------------------------------------------------------------- split bags

def test_split_bag_lists_every_file_and_reads_back_in_order(tmp_path):
    # 300 frames of 10 ms split every 1 s of receive time: files of 100 frames (200 messages)
    _write_small(tmp_path / "bag", n=300, max_file_duration_s=1.0)
    bag_dir = tmp_path / "bag"
    info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    names = [f"bag_{k}.mcap" for k in range(3)]
    assert info["relative_file_paths"] == names
    assert sorted(p.name for p in bag_dir.glob("*.mcap")) == names
    assert [f["path"] for f in info["files"]] == names
    assert [f["message_count"] for f in info["files"]] == [200, 200, 200]
    assert info["message_count"] == 600
    starts = [f["starting_time"]["nanoseconds_since_epoch"] for f in info["files"]]
    assert starts == [T0 + 900_000 + k * 100 * PERIOD for k in range(3)]
    for name in names:  # each file is a complete MCAP with its own schemas and channels
        with (bag_dir / name).open("rb") as fh:
            reader = make_reader(fh)
            summary = reader.get_summary()
            assert {c.topic for c in summary.channels.values()} == {
                "/vrpn_mocap/seg1/pose", "/soft_arm/joint_states"}
            assert sum(summary.statistics.channel_message_counts.values()) == 200
            meta = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
            assert yaml.safe_load(meta[0].metadata["serialized_metadata"])["ros_distro"] == \
                "jazzy"
    with open_bag(bag_dir) as bag:
        assert bag.clean and bag.message_count == 600
        assert bag.topics["/vrpn_mocap/seg1/pose"].count == 300
        messages = list(bag.messages())
        assert [m.recv_ns for m in messages] == sorted(m.recv_ns for m in messages)
        q = [msg.position[0] for _raw, msg in bag.decoded("/soft_arm/joint_states")]
        assert q == pytest.approx([0.01 * i for i in range(300)])
        assert {m.pub_ns - m.recv_ns for m in messages} == {-800_000, -10_000}


def test_split_by_size_and_file_count(tmp_path):
    with BagWriter(tmp_path / "bag", max_file_size=10_000) as bag:
        h = bag.add_topic("/x", "std_msgs/msg/Float64MultiArray")
        sizes = []
        for i in range(100):
            msg = mf.float64_multi_array(np.full(100, float(i)))
            sizes.append(len(bag.typestore.serialize_cdr(msg, h.msgtype)))
            bag.write_message(h, msg, recv_ns=T0 + i * PERIOD)
    # a file takes messages until its data reaches the limit; the next message opens a file
    per_file = math.ceil(10_000 / sizes[0])
    assert len(set(sizes)) == 1 and 10 <= per_file <= 15
    assert bag.file_count == math.ceil(100 / per_file) and bag.message_count == 100
    info = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())
    counts = [f["message_count"] for f in info["rosbag2_bagfile_information"]["files"]]
    assert counts[:-1] == [per_file] * (len(counts) - 1) and sum(counts) == 100
    with open_bag(tmp_path / "bag") as read:
        values = [msg.data[0] for _raw, msg in read.decoded("/x")]
    assert values == [float(i) for i in range(100)]


def test_splitting_goes_on_after_a_receive_time_far_ahead(tmp_path):
    """Under use_sim_time a fuzzed /clock once stamped a file's first message 1e9 s ahead:
    the next split point followed it and the file then grew for the rest of the run. The
    span now counts from the file's earliest message."""
    writer = BagWriter(tmp_path / "bag", max_file_duration_s=1.0).open()
    h = writer.add_topic("/x", "std_msgs/msg/Float64MultiArray")
    writer.write_message(h, mf.float64_multi_array([-1.0]), recv_ns=T0 + 10**18)
    for i in range(500):
        writer.write_message(h, mf.float64_multi_array([float(i)]), recv_ns=T0 + i * PERIOD)
    writer.close()
    assert writer.file_count == 5
    with open_bag(tmp_path / "bag") as bag:
        assert bag.clean and bag.message_count == 501
        values = sorted(msg.data[0] for _raw, msg in bag.decoded("/x"))
    assert values == [-1.0] + [float(i) for i in range(500)]


def test_killed_split_bag_recovers_every_file_in_numeric_order(tmp_path):
    # 12 files: a name sort would read bag_10 and bag_11 before bag_2
    writer = BagWriter(tmp_path / "bag", max_file_duration_s=0.1).open()
    h = writer.add_topic("/x", "std_msgs/msg/Float64MultiArray")
    for i in range(115):
        writer.write_message(h, mf.float64_multi_array([float(i)]), recv_ns=T0 + i * PERIOD)
    writer.flush()
    for i in range(115, 118):  # pending in the last file's chunk when the writer "dies"
        writer.write_message(h, mf.float64_multi_array([float(i)]), recv_ns=T0 + i * PERIOD)
    assert writer.file_count == 12
    bag = quiet_open(tmp_path / "bag")
    with bag:
        assert not bag.clean and "no MCAP footer in bag_11.mcap" in bag.warnings[0]
        values = [msg.data[0] for _raw, msg in bag.decoded("/x")]
    assert values == [float(i) for i in range(115)]


@pytest.mark.parametrize(("kw", "match"), [
    ({"max_file_duration_s": -1.0}, "max_file_duration_s: expected seconds >= 0"),
    ({"max_file_duration_s": math.nan}, "max_file_duration_s: expected seconds >= 0"),
    ({"max_file_duration_s": math.inf}, "max_file_duration_s: expected seconds >= 0"),
    ({"max_file_size": -5}, "max_file_size: expected bytes >= 0"),
])
def test_split_limits_are_checked(tmp_path, kw, match):
    with pytest.raises(BagError, match=match):
        BagWriter(tmp_path / "bag", **kw)


def test_splitting_bounds_the_writers_memory(tmp_path):
    """The MCAP writer keeps an index entry per chunk of its open file, and every flush
    closes a chunk: a long recording flushed often grows without bound unless it is split
    (the recorder's soak found 3.3 MB in 10 minutes)."""
    import gc
    import tracemalloc

    def growth(name: str, split_s: float) -> float:
        writer = BagWriter(tmp_path / name, max_file_duration_s=split_s).open()
        h = writer.add_topic("/x", "std_msgs/msg/Float64MultiArray")
        data = bytes(writer.typestore.serialize_cdr(mf.float64_multi_array([1.0]),
                                                    "std_msgs/msg/Float64MultiArray"))
        tracemalloc.start()
        try:
            t = T0
            for k in range(1500):  # 1500 flushes of 2 messages 10 ms apart
                for _ in range(2):
                    t += PERIOD
                    writer.write_serialized(h, data, recv_ns=t)
                writer.flush()
                if k == 100:
                    gc.collect()
                    start = tracemalloc.get_traced_memory()[0]
            gc.collect()
            return tracemalloc.get_traced_memory()[0] - start
        finally:
            tracemalloc.stop()
            writer.close()

    unsplit = growth("one", 0.0)
    split = growth("split", 1.0)  # a file per 50 chunks
    assert unsplit > 500_000, unsplit  # ~0.5 kB a chunk of one channel
    # what stays with splitting: at most one file's index (50 chunks) and a line per file
    assert split < 0.2 * unsplit, (split, unsplit)
