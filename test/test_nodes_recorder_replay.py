"""recorder_node and bag_replay_node as real processes over real DDS (own domain).

A bag written with BagWriter is replayed by bag_replay_node and recorded by recorder_node:
same bytes per topic, same order, recorded timing within a tolerance, QoS kept (mocap best
effort, JointState reliable); a 500 Hz reliable replay loses nothing; /clock follows the
recorded times; a SIGKILLed recorder leaves a bag that open_bag recovers up to the last flush;
configuration errors exit 2 with one line naming the bag/topic/path. Flow control: a frame is
published only after the previous complete one was answered, an incomplete frame expects no
answer, an unanswered one costs ``answer_timeout_s``.
"""
from __future__ import annotations

import re
import signal
import time
import warnings

import numpy as np
import pytest
import yaml

import ros_harness

from soft_dosmc_ros.bags import BagWriter, open_bag
from soft_dosmc_ros.bags import message_factories as mf

REC, PLAY = "recorder_node", "bag_replay_node"
MOCAP, JOINTS = "/vrpn_mocap/seg1/pose", "/soft_arm/joint_states"
T0 = 1_700_000_000_000_000_000  # ns
MS = 1_000_000


def reliable(depth=2000):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE)


def best_effort(depth=50):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT)


def quiet_open(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return open_bag(path)


def rec_params(output, topics, **extra):
    section = {"output": str(output), "topics": list(topics), "discover_period_s": 0.1,
               "flush_period_s": 0.5}
    section.update(extra)
    return {REC: {"ros__parameters": {"recorder": section}}}


def play_params(bag, **extra):
    section = {"bag": str(bag), "min_subscribers": 1, "wait_for_subscribers_s": 15.0,
               "start_delay_s": 0.3}
    section.update(extra)
    return {PLAY: {"ros__parameters": {"replay": section}}}


def mocap_and_joints_bag(path, n_pose=200):
    """n_pose PoseStamped at 100 Hz (best effort) and a JointState every 20 ms, 5 ms after a
    pose (reliable)."""
    with BagWriter(path) as bag:
        pose = bag.add_topic(MOCAP, "geometry_msgs/msg/PoseStamped", qos="best_effort")
        joints = bag.add_topic(JOINTS, "sensor_msgs/msg/JointState", qos="reliable")
        for i in range(n_pose):
            t = T0 + i * 10 * MS
            bag.write_message(pose, mf.pose_stamped(t, "world", (0.001 * i, 0.2, 0.3),
                                                    (0.0, 0.0, 0.0, 1.0)), recv_ns=t)
            if i % 2 == 0:
                bag.write_message(joints, mf.joint_state(t + 5 * MS, ["seg1_dx"], [float(i)]),
                                  recv_ns=t + 5 * MS)
    return path


def replay_done(node, timeout=30.0):
    match = node.wait_for_log(r"REPLAY DONE .*: (\d+) messages in ([\d.]+) s .*lag mean "
                              r"([\d.]+) ms, max ([\d.]+) ms", timeout)
    assert node.wait(timeout=10) == 0, node.tail()
    return int(match[1]), float(match[2]), float(match[3]), float(match[4])


# --------------------------------------------------------------------------------------------


def test_replay_then_record_round_trip(tmp_path, start_node, listener):
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import ReliabilityPolicy
    from sensor_msgs.msg import JointState

    source = mocap_and_joints_bag(tmp_path / "source")
    recorded = tmp_path / "recorded"
    # split into MCAP files of 0.3 s of receive time: the 1 s replay spans at least 3 of them
    recorder = start_node(REC, name=REC, params=rec_params(recorded, [MOCAP, JOINTS],
                                                           max_bag_duration_s=0.3))

    listener.subscribe(MOCAP, PoseStamped, best_effort())
    listener.subscribe(JOINTS, JointState, reliable())
    strict = []  # a reliable subscription matches no best-effort publisher: must stay empty
    listener.node.create_subscription(PoseStamped, MOCAP, strict.append, reliable())

    # 2 subscribers per topic: the recorder and the listener (the reliable one does not match)
    replay = start_node(PLAY, name=PLAY, params=play_params(
        source, rate=2.0, min_subscribers=2, start_delay_s=0.5))

    def offered(topic):
        infos = listener.node.get_publishers_info_by_topic(topic)
        return infos[0].qos_profile.reliability if infos else None

    assert ros_harness.wait_until(lambda: offered(MOCAP), 10.0) == ReliabilityPolicy.BEST_EFFORT
    assert ros_harness.wait_until(lambda: offered(JOINTS), 10.0) == ReliabilityPolicy.RELIABLE

    total, elapsed, lag_mean, lag_max = replay_done(replay)
    assert total == 300
    assert elapsed == pytest.approx(0.995, abs=0.4)  # 1.99 s of bag time at rate 2
    ros_harness.wait_until(lambda: listener.count(JOINTS) == 100, 10.0, message="100 joints")
    assert listener.count(MOCAP) > 0 and not strict
    assert [m.position[0] for m in listener.messages(JOINTS)] == [float(2 * i) for i in range(100)]

    assert recorder.stop(signal.SIGINT, timeout=10) == 0, recorder.tail()
    assert "RECORDER CLOSED" in recorder.log()

    files = yaml.safe_load((recorded / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"]["relative_file_paths"]
    assert len(files) >= 3 and files == [f"recorded_{k}.mcap" for k in range(len(files))]
    with quiet_open(source) as original, open_bag(recorded) as copy:
        assert copy.clean and not copy.warnings
        assert copy.topics[MOCAP].reliability == "best_effort"
        assert copy.topics[JOINTS].reliability == "reliable"
        assert copy.topics[MOCAP].msgtype == "geometry_msgs/msg/PoseStamped"
        a, b = list(original.messages()), list(copy.messages())
    for topic in (MOCAP, JOINTS):  # byte-identical payloads, per topic in order
        assert [m.data for m in a if m.topic == topic] == [m.data for m in b if m.topic == topic]
    assert [m.topic for m in a] == [m.topic for m in b]  # merged order too (5 ms apart at rate 1)

    recv_a = np.array([m.recv_ns for m in a], dtype=np.int64)
    recv_b = np.array([m.recv_ns for m in b], dtype=np.int64)
    # Offset of each message from the bag's schedule at rate 2. A stall of the replay process
    # (a CI run saw 205 ms, a quarter of this 1 s replay; local runs on the same loaded host
    # saw several 100-200 ms stalls in one replay, with either executor) makes the messages
    # due during it late, and the replay then catches up: messages
    # can be late, never early. The on-schedule baseline is therefore the low end of the
    # offsets, not their median.
    offset = (recv_b - recv_b[0]) - (recv_a - recv_a[0]) / 2.0
    signed = (offset - np.percentile(offset, 5)) / MS
    on_time = float(np.mean(signed < 5.0))
    sent_to_received = (recv_b - np.array([m.pub_ns for m in b], dtype=np.int64)) / MS
    print(f"\nreplay timing at rate 2 (recorded vs scheduled): {100 * on_time:.0f} % within "
          f"5 ms, median {np.median(signed):.3f} ms, max {signed.max():.3f} ms late; replay lag "
          f"mean {lag_mean:.3f} ms max {lag_max:.3f} ms; publish->receive median "
          f"{np.median(sent_to_received):.3f} ms")
    assert signed.min() > -2.0, f"a message came {-signed.min():.3f} ms before its schedule"
    assert on_time >= 0.25 and signed.max() < 1000.0
    # the rate: 1.99 s of bag time in 0.995 s (at rate 1, or unpaced, this is off by ~1 s)
    span_error = abs((recv_b[-1] - recv_b[0]) - (recv_a[-1] - recv_a[0]) / 2.0) / MS
    assert span_error < 250.0, span_error
    assert np.all(sent_to_received >= 0.0) and np.median(sent_to_received) < 20.0


def test_replay_500hz_reliable_loses_nothing_and_remaps(tmp_path, start_node, listener):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    n = 1000
    with BagWriter(tmp_path / "fast") as bag:
        topic = bag.add_topic("/bench/state", "sensor_msgs/msg/JointState")
        for i in range(n):
            t = T0 + i * 2 * MS  # 500 Hz
            bag.write_message(topic, mf.joint_state(t, ["j"], [float(i)]), recv_ns=t)

    listener.subscribe("/bench/remapped", JointState, reliable())
    listener.subscribe("/diagnostics", DiagnosticArray)
    replay = start_node(PLAY, name=PLAY, params=play_params(
        tmp_path / "fast", remap=["/bench/state:=/bench/remapped"]))
    total, elapsed, lag_mean, lag_max = replay_done(replay)
    assert total == n and elapsed == pytest.approx(1.998, abs=0.5)
    ros_harness.wait_until(lambda: listener.count("/bench/remapped") == n, 10.0,
                           message=f"{n} messages")
    values = [m.position[0] for m in listener.messages("/bench/remapped")]
    assert values == [float(i) for i in range(n)]  # all of them, in order, nothing twice
    print(f"\n500 Hz replay: {n} messages in {elapsed:.3f} s, lag mean {lag_mean:.3f} ms, "
          f"max {lag_max:.3f} ms")
    statuses = [s for m in listener.messages("/diagnostics") for s in m.status
                if s.name.endswith(PLAY)]
    assert statuses, "no diagnostics from the replay node"
    keys = {kv.key for kv in statuses[-1].values}
    assert {"progress", "bag_time_s", "lag_ms", "max_lag_ms", "/bench/state.sent"} <= keys


@pytest.mark.parametrize("clock_rate_hz", [100.0, 0.0])
def test_publish_clock_follows_recorded_times(tmp_path, start_node, listener, clock_rate_hz):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    times = [T0 + i * 10 * MS for i in range(50)]
    with BagWriter(tmp_path / "clocked") as bag:
        joints = bag.add_topic(JOINTS, "sensor_msgs/msg/JointState")
        other = bag.add_topic("/not/replayed", "sensor_msgs/msg/JointState")
        for i, t in enumerate(times):
            bag.write_message(joints, mf.joint_state(t, ["j"], [float(i)]), recv_ns=t)
            bag.write_message(other, mf.joint_state(t + MS, ["k"], [0.0]), recv_ns=t + MS)

    listener.subscribe("/clock", Clock, reliable())
    listener.subscribe(JOINTS, JointState, reliable())
    replay = start_node(PLAY, name=PLAY, params=play_params(
        tmp_path / "clocked", topics=[JOINTS], publish_clock=True, clock_rate_hz=clock_rate_hz))
    total, _, _, _ = replay_done(replay)
    assert total == 50 and f"{JOINTS}=50" in replay.log() and "/not/replayed" not in replay.log()
    ros_harness.wait_until(lambda: listener.count(JOINTS) == 50, 10.0)
    ros_harness.wait_until(lambda: listener.messages("/clock") and
                           clock_ns(listener.messages("/clock")[-1]) == times[-1], 10.0,
                           message="the final /clock")
    clocks = [clock_ns(m) for m in listener.messages("/clock")]
    assert all(b >= a for a, b in zip(clocks, clocks[1:])), "clock went backwards"
    assert clocks[0] >= T0 and clocks[-1] == times[-1]
    if clock_rate_hz:
        assert len(clocks) >= 25  # ~50 ticks in 0.49 s at 100 Hz, plus the final one
        assert all(T0 <= c <= times[-1] for c in clocks)
    else:
        assert clocks == times + [times[-1]]  # one per message, then the final one


def clock_ns(clock_msg) -> int:
    return clock_msg.clock.sec * 1_000_000_000 + clock_msg.clock.nanosec


def test_killed_recorder_keeps_what_was_flushed(tmp_path, start_node, listener):
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray

    output = tmp_path / "killed"
    recorder = start_node(REC, name=REC, params=rec_params(output, ["/kill/data"],
                                                           flush_period_s=0.2))
    listener.subscribe("/diagnostics", DiagnosticArray)
    listener.wait_for_subscribers("/kill/data", Float64MultiArray, timeout=15.0)
    for i in range(50):
        listener.publish("/kill/data", Float64MultiArray(data=[float(i)]))
        time.sleep(0.002)

    def flushed(msg):
        values = {kv.key: kv.value for s in msg.status if s.name.endswith(REC) for kv in s.values}
        return values.get("flushed_messages") == "50" and values.get("/kill/data.messages") == "50"

    listener.wait_for("/diagnostics", DiagnosticArray, flushed, timeout=15.0)
    recorder.signal(signal.SIGKILL)
    assert recorder.wait(timeout=10) == -signal.SIGKILL
    assert not (output / "metadata.yaml").exists()

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bag = open_bag(output)
    with bag:
        assert not bag.clean
        assert any("not closed cleanly" in w for w in bag.warnings)
        assert any("not closed cleanly" in str(w.message) for w in caught)
        assert bag.message_count == 50 and bag.topics["/kill/data"].reliability == "reliable"
        values = [float(msg.data[0]) for _raw, msg in bag.decoded("/kill/data")]
    assert values == [float(i) for i in range(50)]


def test_configuration_errors_exit_2(tmp_path, start_node):
    good = mocap_and_joints_bag(tmp_path / "good", n_pose=4)
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(b"this is not an mcap file at all")
    existing = tmp_path / "existing_output"
    existing.mkdir()
    (existing / "keep.txt").write_text("precious")
    missing = tmp_path / "no_such_bag"
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory")
    unwritable = a_file / "bag"               # its parent is a file: cannot be created

    cases = {
        "missing": (PLAY, play_params(missing), [re.escape(str(missing)), "does not exist"]),
        "corrupt": (PLAY, play_params(corrupt), [re.escape(str(corrupt)), "corrupt"]),
        "topic": (PLAY, play_params(good, topics=["/no/such/topic"]),
                  [re.escape(str(good)), "'/no/such/topic'", "not in the bag"]),
        "remap": (PLAY, play_params(good, remap=["/x:=/y"]), [re.escape(str(good)), "'/x'"]),
        "exists": (REC, rec_params(existing, [MOCAP]),
                   [re.escape(str(existing)), "exists already", "recorder.overwrite"]),
        "no_output": (REC, rec_params("", [MOCAP]), ["recorder.output: a bag directory path"]),
        "unwritable": (REC, rec_params(unwritable, [MOCAP]),
                       [re.escape(str(unwritable)), "cannot create bag"]),
    }
    assert_exit_2(start_node, cases)
    assert (existing / "keep.txt").read_text() == "precious"


def assert_exit_2(start_node, cases):
    """Start every case ``key: (executable, params, [patterns])`` at once; each must exit 2 with
    one ERROR line matching all patterns, no traceback, never READY."""
    nodes = {key: start_node(exe, name=exe, params=params, wait_ready=False, log_name=key)
             for key, (exe, params, _) in cases.items()}
    for key, node in nodes.items():
        assert node.wait(timeout=30) == 2, f"{key}: {node.tail()}"
        log = node.log()
        for pattern in cases[key][2]:
            assert re.search(pattern, log), f"{key}: /{pattern}/ not in\n{log}"
        assert "Traceback" not in log and "READY" not in log, f"{key}: {log}"
        errors = [line for line in log.splitlines() if "[ERROR]" in line]
        assert len(errors) == 1, f"{key}: {log}"


def test_loop_and_sigint_stops_promptly(tmp_path, start_node, listener):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    with BagWriter(tmp_path / "short") as bag:  # 0.1 s of bag, replayed in a loop
        topic = bag.add_topic(JOINTS, "sensor_msgs/msg/JointState")
        for i in range(11):
            bag.write_message(topic, mf.joint_state(T0 + i * 10 * MS, ["j"], [float(i)]),
                              recv_ns=T0 + i * 10 * MS)
    listener.subscribe(JOINTS, JointState, reliable())
    listener.subscribe("/diagnostics", DiagnosticArray)
    replay = start_node(PLAY, name=PLAY, params=play_params(tmp_path / "short", loop=True))

    def looped(msg):
        values = {kv.key: kv.value for s in msg.status if s.name.endswith(PLAY) for kv in s.values}
        return int(values.get("loops", "0")) >= 3 and values.get("state") == "playing"

    listener.wait_for("/diagnostics", DiagnosticArray, looped, timeout=15.0)
    assert listener.count(JOINTS) >= 33
    began = time.monotonic()
    assert replay.stop(signal.SIGINT, timeout=10) == 0, replay.tail()
    assert time.monotonic() - began < 2.0
    assert "REPLAY DONE" not in replay.log() and "shutdown requested by SIGINT" in replay.log()


# ------------------------------------------------------------------------------ flow control

BODIES = ("/vrpn_mocap/a/pose", "/vrpn_mocap/b/pose")
ANSWER = "/chain/answer"
ANSWER_DELAY_S = 0.02


def flow_bag(path, n_frames=30, incomplete=10):
    """n_frames mocap frames of two bodies at 100 Hz (frame ``incomplete`` lacks body b), each
    preceded by a reliable JointState 'reference' with the frame's stamp."""
    with BagWriter(path) as bag:
        poses = [bag.add_topic(t, "geometry_msgs/msg/PoseStamped", qos="best_effort")
                 for t in BODIES]
        ref = bag.add_topic(JOINTS, "sensor_msgs/msg/JointState", qos="reliable")
        for i in range(n_frames):
            t = T0 + i * 10 * MS
            bag.write_message(ref, mf.joint_state(t, ["j"], [float(i)]), recv_ns=t)
            for k, handle in enumerate(poses):
                if k == 1 and i == incomplete:
                    continue
                bag.write_message(handle, mf.pose_stamped(t, "world", (0.01 * i, k, 0.0),
                                                          (0.0, 0.0, 0.0, 1.0)),
                                  recv_ns=t + (k + 1) * MS)
    return path


class _Chain:
    """Stands in for the estimation/control chain: answers a complete frame on ANSWER after
    ANSWER_DELAY_S (from a timer thread, so the listener keeps receiving meanwhile), except
    the frames in ``silent``. Logs (monotonic time, event, stamp) in arrival order."""

    def __init__(self, listener, silent=()):
        import threading

        from geometry_msgs.msg import PoseStamped
        from std_msgs.msg import Float64MultiArray

        self.events, self.silent = [], set(silent)
        self._lock = threading.Lock()
        self._have: dict[int, set] = {}
        self._pub = listener.publisher(ANSWER, Float64MultiArray)
        self._msg_type = Float64MultiArray
        for topic in BODIES:
            listener.node.create_subscription(
                PoseStamped, topic, lambda m, topic=topic: self._on_pose(topic, m), best_effort())

    def _on_pose(self, topic, msg):
        import threading

        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self._lock:
            self.events.append((time.monotonic(), "pose", stamp))
            seen = self._have.setdefault(stamp, set())
            seen.add(topic)
            complete = len(seen) == len(BODIES)
        index = (stamp - T0) // (10 * MS)
        if complete and index not in self.silent:
            threading.Timer(ANSWER_DELAY_S, self._answer, (stamp,)).start()

    def _answer(self, stamp):
        with self._lock:
            self.events.append((time.monotonic(), "answer", stamp))
        self._pub.publish(self._msg_type(data=[float(stamp)]))


def flow_params(bag, **extra):
    return play_params(bag, rate=1000.0, answer_topic=ANSWER, frame_topics=list(BODIES),
                       answer_timeout_s=0.3, **extra)


def test_flow_control_sends_a_frame_only_after_the_previous_one_was_answered(
        tmp_path, start_node, listener):
    from sensor_msgs.msg import JointState

    n = 30
    chain = _Chain(listener, silent={20})
    listener.subscribe(JOINTS, JointState, reliable())
    replay = start_node(PLAY, name=PLAY, params=flow_params(flow_bag(tmp_path / "flow", n)))
    log = replay.wait_for_log(r"REPLAY DONE .*flow control: (\d+) frames, (\d+) answered, "
                              r"(\d+) unanswered", 60.0)
    assert replay.wait(timeout=10) == 0, replay.tail()
    # 29 complete frames (frame 10 lacks body b and expects no answer); frame 20 is not answered
    assert (int(log[1]), int(log[2]), int(log[3])) == (n - 1, n - 2, 1), log[0]
    assert "not answered" in replay.log()
    ros_harness.wait_until(lambda: listener.count(JOINTS) == n, 10.0, message="all references")

    events = sorted(chain.events)
    poses = [e for e in events if e[1] == "pose"]
    assert len(poses) == 2 * n - 1, "a best-effort pose was lost although nothing was hurried"
    answered_at = {stamp: t for t, kind, stamp in events if kind == "answer"}
    first_seen: dict[int, float] = {}
    for t, _kind, stamp in poses:
        first_seen.setdefault(stamp, t)
    stamps = sorted(first_seen)
    for prev, nxt in zip(stamps, stamps[1:]):
        i = (prev - T0) // (10 * MS)
        if i == 10:
            continue                     # incomplete: the next frame follows at once
        if i == 20:                      # unanswered: the replay waited answer_timeout_s
            assert first_seen[nxt] - first_seen[prev] >= 0.3 - 0.01
            continue
        assert first_seen[nxt] >= answered_at[prev], f"frame {i + 1} sent before {i} answered"
    wall = first_seen[stamps[-1]] - first_seen[stamps[0]]
    print(f"\nflow control: {n} frames in {wall:.3f} s with a {ANSWER_DELAY_S * 1e3:.0f} ms chain")
    assert wall >= (n - 3) * ANSWER_DELAY_S + 0.3 - 0.05   # gated, not the 0.3 s bag pace


def test_flow_control_configuration_errors_exit_2(tmp_path, start_node):
    good = flow_bag(tmp_path / "good", n_frames=3)
    cases = {
        "frames_without_flow": (PLAY, play_params(good, frame_topics=list(BODIES)),
                                ["replay.frame_topics", "flow control is off"]),
        "frame_not_replayed": (PLAY, play_params(good, answer_topic=ANSWER, topics=list(BODIES),
                                                 frame_topics=[BODIES[0], JOINTS]),
                               [re.escape(str(good)), re.escape(f"'{JOINTS}'"), "not replayed"]),
        "answer_type": (PLAY, play_params(good, answer_topic=ANSWER,
                                          answer_type="no_pkg/msg/Nope"),
                        ["replay.answer_type", "no_pkg/msg/Nope"]),
        "confirm_without_gate": (PLAY, play_params(good, confirm_topics=["/x"]),
                                 ["replay.confirm_topics", "confirm_matched is false"]),
        "confirm_entry": (PLAY, play_params(good, confirm_matched=True,
                                            confirm_topics=["/x:many"]),
                          ["replay.confirm_topics", re.escape("'/x:many'")]),
    }
    assert_exit_2(start_node, cases)


def test_stop_records_what_dds_delivered_but_the_executor_had_not_run(tmp_path, ros_domain):
    """A recorder that fell behind (here: never spun while 300 messages arrived) records
    them all when it stops: on_shutdown drains the subscriptions before closing the bag.
    In-process over real DDS, so the recorder's executor is held still deterministically."""
    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import JointState

    from soft_dosmc_ros.nodes.common import OUTPUT_QOS
    from soft_dosmc_ros.nodes.recorder_node import RecorderNode

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        out = tmp_path / "bag"
        recorder = RecorderNode(context=context, parameter_overrides=[
            Parameter("recorder.output", value=str(out)),
            Parameter("recorder.topics", value=[JOINTS]),
            Parameter("recorder.discover_period_s", value=0.05)])
        source = rclpy.create_node("drain_source", context=context)
        pub = source.create_publisher(JointState, JOINTS, OUTPUT_QOS)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(recorder)
        deadline = time.monotonic() + 20.0
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)             # discovery, then the subscription
        assert pub.get_subscription_count() == 1, "the recorder never subscribed"
        n = 150                                              # below both queue depths (200)
        for i in range(n):
            msg = JointState(name=["seg1_dx"], position=[float(i)])
            msg.header.stamp.sec, msg.header.stamp.nanosec = 1_700_000_000, i * MS
            pub.publish(msg)
        assert pub.wait_for_all_acked(Duration(seconds=10)), "DDS did not deliver the burst"
        recorder.on_shutdown()                               # no spin in between
        source.destroy_node()
        recorder.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    with quiet_open(out) as bag:
        values = [m for m in bag.messages() if m.topic == JOINTS]
    assert len(values) == n
