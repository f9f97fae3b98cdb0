"""sim_plant_node as a real process over real DDS: realtime mocap (rate, best-effort QoS, poses =
FK of the initial q), regulator lag and the sign of the response to a pressure command, the
lockstep protocol against a stand-in chain in the test process (/clock tick by tick, two runs
bit-identical, equal to the offline timing rule computed here with the core), exit codes."""
from __future__ import annotations

import copy
import signal
import threading
import time
from collections import deque

import numpy as np
import pytest
import yaml

import ros_harness

REPO = ros_harness.REPO_ROOT
NODE = "sim_plant_node"
SCENARIO = REPO / "config" / "paper_experiment.yaml"
TRUTH = "/soft_arm/ground_truth/joint_states"
DIST = "/soft_arm/ground_truth/disturbance"
CMD = "/soft_arm/pressure_command"
MEAS = "/soft_arm/pressure_measured"
BODIES = ("seg1_tip", "seg2_tip")
POSE_TOPICS = [f"/vrpn_mocap/{b}/pose" for b in BODIES]
NS = 1_000_000_000

#: poses are float64 end to end; FK is evaluated the same way: only rounding differs
POSE_TOL = 1e-9


def scenario_document(**mocap):
    document = yaml.safe_load(SCENARIO.read_text())
    document = copy.deepcopy(document)
    document["sim_plant_node"]["ros__parameters"]["plant"]["mocap"].update(mocap)
    return document


def core_objects(document):
    from soft_dosmc_ros.core.simulation.closed_loop import make_plant
    from soft_dosmc_ros.core.simulation.mocap import MocapEmulator
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    sc = load_scenario(document)
    plant = make_plant(sc)
    return sc, plant, MocapEmulator(plant.arm, sc.plant.mocap)


# --------------------------------------------------------------------------------------------
# realtime


def test_realtime_mocap_rate_qos_and_initial_poses(start_node, listener, tmp_path):
    from geometry_msgs.msg import PoseStamped
    from soft_dosmc_ros.nodes.common import SENSOR_QOS
    from soft_dosmc_ros.nodes.conversions import pose_to_matrix

    document = scenario_document(position_noise_m=0.0, rotation_noise_rad=0.0,
                                 drop_probability=0.0)
    sc, plant, _ = core_objects(document)
    expected = plant.arm.mocap_from_tip_frames(plant.arm.forward_kinematics(
        plant.initial_state(sc.plant.initial_q).q))
    proc = start_node(NODE, name=NODE, params=document)
    for topic in POSE_TOPICS:
        listener.wait_for_publishers(topic, PoseStamped, qos=SENSOR_QOS)
    infos = listener.node.get_publishers_info_by_topic(POSE_TOPICS[0])
    from rclpy.qos import ReliabilityPolicy
    assert infos and all(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)

    since = listener.count(POSE_TOPICS[1])
    first = listener.wait_for(POSE_TOPICS[1], PoseStamped, since=since, qos=SENSOR_QOS)
    t0 = time.monotonic()
    ros_harness.wait_until(lambda: listener.count(POSE_TOPICS[1]) >= since + 201, 10.0,
                           message="200 more mocap frames")
    elapsed = time.monotonic() - t0
    msgs = listener.messages(POSE_TOPICS[1])[since:since + 201]
    stamps = np.array([m.header.stamp.sec * NS + m.header.stamp.nanosec for m in msgs]) * 1e-9
    # the frame period from the capture stamps (median: robust to a best-effort loss or a
    # late timer on a loaded machine), and the wall-clock arrival rate, more loosely
    assert np.median(np.diff(stamps)) == pytest.approx(0.01, rel=0.1)
    assert 200 / elapsed == pytest.approx(100.0, rel=0.25)
    assert first.header.frame_id == "world"
    for i, topic in enumerate(POSE_TOPICS):
        pose = listener.messages(topic)[-1]
        np.testing.assert_allclose(pose_to_matrix(pose), expected[i], atol=POSE_TOL)
    assert proc.stop(signal.SIGINT) == 0


def test_realtime_pressure_lag_and_response_sign(start_node, listener):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from soft_dosmc_ros.nodes.conversions import float_array

    document = scenario_document()
    sc, plant, _ = core_objects(document)
    proc = start_node(NODE, name=NODE, params=document,
                      ros_args=["-p", "plant.command_timeout_s:=5.0"])
    listener.wait_for_publishers(TRUTH, JointState)
    listener.wait_for_publishers(MEAS, Float64MultiArray)
    listener.wait_for_subscribers(CMD, Float64MultiArray)
    q0 = np.array(listener.wait_for(TRUTH, JointState).position)

    command = np.array([0.3e5, 0.0, 0.0, 0.0])               # chamber p1 of segment 2
    tau_q = plant.arm.A @ command
    names = list(plant.arm.coordinate_names)
    since = listener.count(MEAS)
    listener.publish(CMD, float_array(command))
    tau_const = float(document["sim_plant_node"]["ros__parameters"]["plant"]["regulator"]
                      ["time_constant_s"])
    noise = float(document["sim_plant_node"]["ros__parameters"]["plant"]["regulator"]
                  ["noise_std_pa"])
    # measured pressure: intermediate values first (first-order lag), then the command
    settled = listener.wait_for(MEAS, Float64MultiArray,
                                lambda m: abs(m.data[0] - command[0]) < 6 * noise,
                                timeout=5.0, since=since)
    series = [m.data[0] for m in listener.messages(MEAS)[since:]]
    assert any(0.1 * command[0] < p < 0.9 * command[0] for p in series), series[:20]
    time.sleep(10 * tau_const)
    listener.publish(CMD, float_array(command))               # keep the command fresh
    ros_harness.wait_until(lambda: len(listener.messages(TRUTH)) > 50, 5.0)
    q = np.array(listener.messages(TRUTH)[-1].position)
    moved = q - q0
    for i, name in enumerate(names):
        if abs(tau_q[i]) > 1e-9:
            assert np.sign(moved[i]) == np.sign(tau_q[i]), (name, moved, tau_q)
            assert abs(moved[i]) > 0.02, (name, moved)
    assert settled is not None
    assert proc.stop(signal.SIGTERM) == 0


# --------------------------------------------------------------------------------------------
# lockstep


class StandInChain:
    """Answers every complete mocap frame (all bodies with one stamp) with a constant command,
    like the real chain does (an incomplete frame is skipped by the estimator).

    It also reports its side of every link on ``/diagnostics`` (``matched_counts``), as the
    package's nodes do, so the plant's ``confirm_matched`` gate can wait for it."""

    def __init__(self, listener, command):
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        from geometry_msgs.msg import PoseStamped
        from std_msgs.msg import Float64MultiArray
        from soft_dosmc_ros.nodes.common import CONTROL_QOS, SENSOR_QOS, matched_counts
        from soft_dosmc_ros.nodes.conversions import float_array

        self._msg = float_array(command)
        self._pub = listener.node.create_publisher(Float64MultiArray, CMD, CONTROL_QOS)
        self._seen: dict[int, set] = {}
        self._lock = threading.Lock()
        self.answered = 0
        self._subs = [listener.node.create_subscription(
            PoseStamped, topic, lambda m, b=body: self._on_pose(b, m), SENSOR_QOS)
            for topic, body in zip(POSE_TOPICS, BODIES)]
        node = listener.node
        self._diag_pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)

        def report():
            status = DiagnosticStatus(name=node.get_name(), values=[
                KeyValue(key=k, value=v) for k, v in matched_counts(node).items()])
            self._diag_pub.publish(DiagnosticArray(status=[status]))

        self._timer = node.create_timer(0.1, report)

    def _on_pose(self, body, msg):
        stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
        with self._lock:
            bodies = self._seen.setdefault(stamp, set())
            bodies.add(body)
            if len(bodies) == len(BODIES):
                del self._seen[stamp]
                self.answered += 1
                self._pub.publish(self._msg)

    def close(self, listener):
        listener.node.destroy_timer(self._timer)
        for sub in self._subs:
            listener.node.destroy_subscription(sub)
        listener.node.destroy_publisher(self._pub)
        listener.node.destroy_publisher(self._diag_pub)


def expected_lockstep(document, command, n_ticks):
    """The offline timing rule (run_closed_loop) with the stand-in chain: (n, n_q) true q."""
    sc, plant, mocap = core_objects(document)
    rng = np.random.default_rng(sc.seed)
    dt = sc.dt
    state = plant.initial_state(sc.plant.initial_q)
    applied = np.zeros(plant.m)
    pending = deque()
    rows = []
    for k in range(n_ticks):
        t = k * dt
        rows.append(state.q.copy())
        frame = mocap.capture(t, state.q, rng)
        if frame.valid.all():
            pending.append((t + mocap.latency, command))
        t_next = (k + 1) * dt
        while pending and pending[0][0] < t_next - 1e-12:
            t_apply, cmd = pending.popleft()
            _, state = plant.advance(state, applied, max(t_apply, state.t), rng)
            applied = cmd
        _, state = plant.advance(state, applied, t_next, rng)
    return np.array(rows)


def lockstep_run(start_node, listener, document, command, duration_s, tag):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    for topic, msg_type in ((TRUTH, JointState), ("/clock", Clock)):
        listener.subscribe(topic, msg_type)
    truth0, clock0 = listener.count(TRUTH), listener.count("/clock")
    chain = StandInChain(listener, command)
    t0 = time.monotonic()
    proc = start_node(NODE, name=NODE, params=document, log_name=f"lockstep_{tag}",
                      ros_args=["-p", "lockstep:=true", "-p", f"plant.duration_s:={duration_s}",
                                "-p", "plant.exit_at_end:=true", "-p", "plant.confirm_matched:=true",
                                "-p", "plant.start_delay_s:=0.0"])
    try:
        proc.wait_for_log(r"SIM DONE", 60.0)
        assert proc.wait(10.0) == 0
    finally:
        chain.close(listener)
    wall = time.monotonic() - t0
    log = proc.log()
    assert "unanswered" not in log, log[-2000:]
    assert "every link matched at both ends" in log, log[-2000:]
    n = int(round(duration_s * 100.0))
    ros_harness.wait_until(lambda: listener.count(TRUTH) >= truth0 + n, 5.0,
                           message=f"{n} ground-truth samples")
    # and the final /clock tick (t_n, sent just before the plant's exit): the listener's
    # executor may still be delivering it (a CI run compared the list one tick short)
    ros_harness.wait_until(lambda: listener.count("/clock") >= clock0 + n + 1, 5.0,
                           message=f"{n + 1} clock ticks")
    truth = listener.messages(TRUTH)[truth0:]
    clocks = listener.messages("/clock")[clock0:]
    return proc, chain, truth, clocks, wall


def test_lockstep_clock_determinism_and_offline_timing(start_node, listener):
    document = scenario_document()                  # paper noise, latency and 1 % drops
    command = np.array([0.2e5, 0.0, 0.1e5, 0.0])
    duration = 1.0
    n = int(round(duration * 100.0))
    runs = [lockstep_run(start_node, listener, document, command, duration, tag)
            for tag in ("a", "b")]
    expected = expected_lockstep(document, command, n)
    trajectories = []
    for proc, chain, truth, clocks, wall in runs:
        stamps = [m.header.stamp.sec * NS + m.header.stamp.nanosec for m in truth]
        assert stamps == [int(round(k * 0.01 * NS)) for k in range(n)]
        ticks = [m.clock.sec * NS + m.clock.nanosec for m in clocks]
        # /clock tick by tick: t_0, t_1, ..., t_n (the last one marks the end), no gaps
        assert ticks == [int(round(k * 0.01 * NS)) for k in range(n + 1)]
        q = np.array([m.position for m in truth])
        trajectories.append(q)
        # bit-identical to the offline timing rule evaluated in this process
        np.testing.assert_array_equal(q, expected)
        assert chain.answered > 0.9 * n
    np.testing.assert_array_equal(trajectories[0], trajectories[1])
    assert np.abs(trajectories[0][-1] - trajectories[0][0]).max() > 1e-3   # it did move
    print(f"lockstep wall time for {duration} s: {runs[0][4]:.2f} s, {runs[1][4]:.2f} s")


# --------------------------------------------------------------------------------------------
# exit codes and configuration errors


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_signals_exit_zero(start_node, signum):
    proc = start_node(NODE, name=NODE, params=scenario_document(),
                      log_name=f"signal_{signum.name}")
    assert proc.stop(signum, timeout=10.0) == 0
    assert "shutdown requested by " + signum.name in proc.log()


def test_lockstep_rate_mismatch_is_a_config_error(start_node):
    document = scenario_document(rate_hz=200.0)
    proc = start_node(NODE, name=NODE, params=document, wait_ready=False,
                      ros_args=["-p", "lockstep:=true"])
    assert proc.wait(20.0) == 2
    assert "plant.mocap.rate_hz" in proc.log()


def test_arm_leaving_the_model_range_is_a_fatal_exit(start_node, listener):
    """The paper's 1-segment simulation allows |tau_dL| <= 15 N against a stiffness of 1 N/m:
    holding the compressive limit shortens the segment through zero length within a fraction
    of a second. The plant must then say so and exit 1, not keep ticking on NaN."""
    from std_msgs.msg import Float64MultiArray
    from soft_dosmc_ros.nodes.conversions import float_array

    document = yaml.safe_load((REPO / "config" / "paper_sim_1seg.yaml").read_text())
    proc = start_node(NODE, name=NODE, params=document,
                      ros_args=["-p", "plant.command_timeout_s:=5.0"])
    listener.wait_for_subscribers(CMD, Float64MultiArray)
    listener.publish(CMD, float_array(np.array([0.0, 0.0, -15.0])))
    assert proc.wait(20.0) == 1, proc.tail()
    log = proc.log()
    assert "seg1 length" in log and "the model needs a positive length" in log, proc.tail()
    assert log.count("stopping the simulation") == 1
