"""The shared node layer: conversions, parameter validation, watchdogs (in-process), and the
demo node as real processes over real DDS (readiness, echo, live parameters through the
SetParameters service, exit codes, signals with a final safe-state message, sim time), plus
scripts/lib.sh driving the same node."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

import ros_harness

REPO = ros_harness.REPO_ROOT
NODE = "demo_echo_node"
IN, OUT = "/demo/input", "/demo/output"
NAMES = ["j1", "j2", "j3"]


def demo_params(**demo):
    section = {"gain": 2.0, "offset": 0.5}
    section.update(demo)
    return {"/**": {"ros__parameters": {"arm": {"segments": ["seg1", "seg2"],
                                                "seg1": {"mass_kg": 0.3}}}},
            NODE: {"ros__parameters": {"demo": section}}}


def input_msg(positions, names=NAMES):
    from soft_dosmc_ros.nodes.conversions import joint_state

    return joint_state(list(names), 0, position=positions)


def close(a, b, tol=1e-9):
    return len(a) == len(b) and all(abs(x - y) <= tol for x, y in zip(a, b))


# --------------------------------------------------------------------------------------------
# in-process units (no DDS)


def test_joint_state_round_trip_and_reorder():
    from soft_dosmc_ros.nodes.conversions import from_joint_state, joint_state, ns_to_stamp, stamp_to_ns

    msg = joint_state(["b", "a", "c"], 1_500_000_123, position=[2.0, 1.0, 3.0],
                      effort=np.array([20.0, 10.0, 30.0]))
    assert stamp_to_ns(msg.header.stamp) == 1_500_000_123
    assert ns_to_stamp(1_500_000_123).nanosec == 500_000_123
    out = from_joint_state(msg, ["a", "b", "c"])
    np.testing.assert_array_equal(out.position, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(out.effort, [10.0, 20.0, 30.0])
    assert out.velocity is None
    same = from_joint_state(msg, ["b", "a", "c"])
    np.testing.assert_array_equal(same.position, [2.0, 1.0, 3.0])
    with pytest.raises(ValueError, match="missing joint name.*x, y"):
        from_joint_state(msg, ["a", "x", "y"])
    with pytest.raises(ValueError, match="position"):
        joint_state(["a"], 0, position=[1.0, 2.0])


def test_from_joint_state_converts_only_the_fields_asked_for():
    from soft_dosmc_ros.nodes.conversions import JointStateError, from_joint_state, joint_state

    msg = joint_state(["a", "b"], 0, position=[1.0, 2.0], velocity=[3.0, 4.0], effort=[5.0, 6.0])
    out = from_joint_state(msg, ["b", "a"], ("effort",))
    assert out.position is None and out.velocity is None
    np.testing.assert_array_equal(out.effort, [6.0, 5.0])
    msg.velocity = [3.0]          # malformed, though not asked for: the message is refused
    with pytest.raises(JointStateError, match="velocity has 1 values") as error:
        from_joint_state(msg, ["a", "b"], ("effort",))
    assert error.value.reason == "wrong_length"


FLOATS = [0.0, -0.0, 1.0, -2.5, 1e6, -1e6, 1e6 * (1 + 1e-15), 1e7, 1e200, -1e308, 1.7e308,
          math.nan, math.inf, -math.inf, 5e-324]


@pytest.mark.parametrize("size", [0, 1, 2, 3, 6, 100])
def test_check_values_and_all_finite_agree_with_numpy_on_every_mix(size):
    """The Python-float fast paths of the boundary checks against numpy's definition, on every
    combination of ordinary, boundary, huge (squares and sums overflow) and non-finite values."""
    import itertools

    from soft_dosmc_ros.core.arrays import all_finite
    from soft_dosmc_ros.nodes.common import InputRejected, check_values
    from soft_dosmc_ros.nodes.common.rejects import MAX_ABS

    rng = np.random.default_rng(size)
    combos = itertools.product(FLOATS, repeat=size) if size <= 3 else \
        (rng.choice(FLOATS, size) for _ in range(3000))
    for combo in combos:
        values = np.array(combo, dtype=float)
        assert all_finite(values) == bool(np.isfinite(values).all()), values
        assert all_finite(values.reshape(-1, 1)) == all_finite(values)
        if not np.isfinite(values).all():
            expected = "non_finite"
        elif values.size and np.max(np.abs(values)) > MAX_ABS:
            expected = "out_of_range"
        else:
            expected = None
        try:
            check_values("x", values)
            got = None
        except InputRejected as error:
            got = error.reason
            assert str(error).startswith(f"{got}: x: ")
        assert got == expected, values
    view = np.arange(16.0).reshape(4, 4)[:3, 3]       # a strided view, as ik_node passes
    check_values("position", view)


def test_pose_matrix_round_trip_and_normalisation():
    from geometry_msgs.msg import Pose, PoseStamped, TransformStamped
    from soft_dosmc_ros.nodes.conversions import (float_array, from_float_array, matrix_to_pose,
                                                  pose_to_matrix, transform_to_matrix)

    pose = PoseStamped()
    pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = 0.1, -0.2, 0.3
    q = pose.pose.orientation
    q.x, q.y, q.z, q.w = 0.2, 0.4, -0.4, 0.8  # norm 1.0954: normalised inside
    t = pose_to_matrix(pose)
    np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], [0.1, -0.2, 0.3])
    back = pose_to_matrix(matrix_to_pose(t))
    np.testing.assert_allclose(back, t, atol=1e-12)
    for axis in range(3):  # the non-trace branches of matrix_to_quaternion
        r = -np.eye(3)
        r[axis, axis] = 1.0
        m = np.eye(4)
        m[:3, :3] = r
        np.testing.assert_allclose(pose_to_matrix(matrix_to_pose(m)), m, atol=1e-12)
    tf = TransformStamped()
    tf.transform.translation.z = 2.0
    expected = np.eye(4)
    expected[2, 3] = 2.0
    np.testing.assert_allclose(transform_to_matrix(tf), expected)
    with pytest.raises(ValueError, match="quaternion"):
        bad = Pose()
        bad.orientation.w = 0.0
        pose_to_matrix(bad)
    np.testing.assert_array_equal(from_float_array(float_array([1.0, 2.5])), [1.0, 2.5])


def test_input_watch_rate_age_and_stale():
    from soft_dosmc_ros.nodes.common import InputWatch

    now = [0]
    watch = InputWatch("q", timeout_s=0.05, clock_ns=lambda: now[0])
    assert watch.stale() and math.isinf(watch.age_s())
    for _ in range(20):
        now[0] += 10_000_000
        watch.tick(latency_s=0.002)
    assert watch.rate_hz == pytest.approx(100.0)
    assert watch.latency_s == pytest.approx(0.002)
    assert not watch.stale()
    now[0] += 60_000_000
    assert watch.stale() and watch.age_s() == pytest.approx(0.06)


def test_guarded_counts_and_swallows():
    from soft_dosmc_ros.nodes.common import CallbackStats, guarded

    class Quiet:
        def __init__(self):
            self.lines = []

        def error(self, text):
            self.lines.append(text)

    stats, log = CallbackStats(), Quiet()
    wrapped = guarded(lambda x: 1 / x, logger=log, stats=stats, name="div")
    assert wrapped(2) == 0.5
    assert wrapped(0) is None and wrapped(0) is None
    assert wrapped.exceptions == 2 and stats.exceptions == 2 and stats.by_name["div"] == 2
    assert len(log.lines) == 1 and "ZeroDivisionError" in log.lines[0]


def test_strict_typing_messages():
    from soft_dosmc_ros.core.errors import ConfigError
    from soft_dosmc_ros.core.params import ParamSpec
    from soft_dosmc_ros.nodes.common import _ParamGroup

    group = _ParamGroup("ctl", [ParamSpec("k", "float", 1.0, "k", positive=True),
                                ParamSpec("lam", "vector", 1.0, "lam", positive=True)], 3, {})
    assert group.parse("k", 2.0) == 2.0
    np.testing.assert_array_equal(group.parse("lam", 4.0), [4.0, 4.0, 4.0])
    np.testing.assert_array_equal(group.parse("lam", [1.0, 2.0, 3.0]), [1.0, 2.0, 3.0])
    with pytest.raises(ConfigError, match=r"ctl\.k: .*integer 5.*strictly typed.*5\.0"):
        group.parse("k", 5)
    with pytest.raises(ConfigError, match=r"ctl\.lam: .*integers.*\[1\.0, 2\.0, 3\.0\]"):
        group.parse("lam", [1, 2, 3])
    with pytest.raises(ConfigError, match=r"ctl\.lam: expected 3 values, got 2"):
        group.parse("lam", [1.0, 2.0])
    with pytest.raises(ConfigError, match=r"ctl\.k: expected a positive value, got -1\.0"):
        group.parse("k", -1.0)


def test_resolve_executable_order(tmp_path):
    from soft_dosmc_ros.nodes import resolve_executable

    env = {"AMENT_PREFIX_PATH": str(tmp_path / "install"), "PATH": "/nonexistent",
           "VIRTUAL_ENV": str(tmp_path / "venv")}
    assert resolve_executable(NODE, env=env)[1:] == ["-m", "soft_dosmc_ros.nodes.demo_echo_node"]
    venv_exe = tmp_path / "venv" / "bin" / NODE
    venv_exe.parent.mkdir(parents=True)
    venv_exe.write_text("#!/bin/sh\n")
    venv_exe.chmod(0o755)
    assert resolve_executable(NODE, env=env) == [str(venv_exe)]
    lib_exe = tmp_path / "install" / "lib" / "soft_dosmc_ros" / NODE
    lib_exe.parent.mkdir(parents=True)
    lib_exe.write_text("#!/bin/sh\n")
    lib_exe.chmod(0o755)
    assert resolve_executable(NODE, env=env) == [str(lib_exe)]
    with pytest.raises(FileNotFoundError, match="no_such_node"):
        resolve_executable("no_such_node", env=env)


# --------------------------------------------------------------------------------------------
# the base class in this process (own context, no executor needed)


def test_soft_arm_node_parameters_in_process(ros_domain):
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
    from soft_dosmc_ros.nodes.demo_echo_node import DemoEchoNode

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = DemoEchoNode(context=context, parameter_overrides=[
            Parameter("arm.segments", value=["seg1", "seg2"]),
            Parameter("arm.seg1.mass_kg", value=0.3),
            Parameter("demo.gain", value=2.0),
            Parameter("demo.offset", value=[1.0, 2.0, 3.0])])
        try:
            assert node.param_tree("arm") == {"segments": ["seg1", "seg2"], "seg1": {"mass_kg": 0.3}}
            assert node.param_tree("demo")["gain"] == 2.0
            applied = node.params("demo")
            assert applied["gain"] == 2.0 and list(applied["offset"]) == [1.0, 2.0, 3.0]
            descriptor = node.describe_parameter("demo.gain")
            assert "factor applied" in descriptor.description
            assert descriptor.floating_point_range[0].to_value == 1000.0
            assert node.take_pending_params("demo") is None
            result = node.set_parameters([Parameter("demo.offset", value=0.25)])[0]
            assert result.successful, result.reason
            pending = node.take_pending_params("demo")
            assert list(pending["offset"]) == [0.25] * 3 and pending["gain"] == 2.0
            assert node.take_pending_params("demo") is None  # taken once
            bad = node.set_parameters([Parameter("demo.gain", value=0.0)])[0]
            assert not bad.successful and "demo.gain" in bad.reason
            assert node.take_pending_params("demo") is None
            assert node.get_parameter("demo.gain").value == 2.0
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_now_ns_is_the_node_clock_on_wall_and_on_simulated_time(ros_domain):
    """``SoftArmNode.now_ns`` skips rclpy's ``Time``: on the system clock it must still read
    what ``get_clock().now()`` reads, and the simulated clock once ``use_sim_time`` is on."""
    import rclpy
    from builtin_interfaces.msg import Time
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
    from rosgraph_msgs.msg import Clock
    from soft_dosmc_ros.nodes.demo_echo_node import DemoEchoNode

    context = Context()
    rclpy.init(context=context, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = DemoEchoNode(context=context, parameter_overrides=[
            Parameter("arm.segments", value=["seg1"])])
        try:
            before = node.get_clock().now().nanoseconds
            now = node.now_ns()
            after = node.get_clock().now().nanoseconds
            assert before <= now <= after
            assert node.set_parameters([Parameter("use_sim_time", value=True)])[0].successful
            node._time_source.clock_callback(Clock(clock=Time(sec=42, nanosec=7)))
            assert node.now_ns() == node.get_clock().now().nanoseconds == 42_000_000_007
            assert node.set_parameters([Parameter("use_sim_time", value=False)])[0].successful
            assert abs(node.now_ns() - node.get_clock().now().nanoseconds) < 1e9
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


# --------------------------------------------------------------------------------------------
# real processes over DDS


def test_echo_live_parameters_and_sigint(start_node, listener):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rcl_interfaces.msg import ParameterType
    from rcl_interfaces.srv import GetParameters
    from sensor_msgs.msg import JointState

    node = start_node(NODE, name=NODE, params=demo_params())
    listener.wait_for_publishers(OUT, JointState)
    listener.wait_for_subscribers(IN, JointState)

    def echo(positions, expected):
        since = listener.count(OUT)
        listener.publish(IN, input_msg(positions, names=["j3", "j1", "j2"]))
        return listener.wait_for(OUT, JointState, lambda m: close(m.position, expected),
                                 timeout=5.0, since=since)

    # reordered by name, gain 2.0 from the file, scalar offset broadcast to the 3 joints
    out = echo([3.0, 1.0, 2.0], [2.5, 4.5, 6.5])
    assert list(out.name) == NAMES

    # a bad input (missing joint names) raises inside the callback: guarded, counted, reported
    # on /diagnostics, and the node keeps echoing
    listener.publish(IN, input_msg([1.0], names=["x"]))
    diag = listener.wait_for("/diagnostics", DiagnosticArray, lambda m: any(
        kv.key == "callback_exceptions" and kv.value == "1" for s in m.status for kv in s.values),
        timeout=5.0)
    assert diag.status[0].level == DiagnosticStatus.WARN and NODE in diag.status[0].name
    assert "missing joint name" in diag.status[0].message
    echo([3.0, 1.0, 2.0], [2.5, 4.5, 6.5])

    # param_tree / auto-declared groups from /** are visible as parameters
    request = GetParameters.Request(names=["arm.seg1.mass_kg", "demo.gain"])
    values = listener.call(GetParameters, f"/{NODE}/get_parameters", request).values
    assert values[0].type == ParameterType.PARAMETER_DOUBLE and values[0].double_value == 0.3
    assert values[1].double_value == 2.0

    # live change through a real SetParameters call, effective at the next message
    results = listener.set_parameters(NODE, {"demo.gain": 3.0, "demo.offset": [0.0, 1.0, 2.0]})
    assert all(r.successful for r in results), [r.reason for r in results]
    echo([1.0, 1.0, 1.0], [3.0, 4.0, 5.0])

    # rejected: negative gain, integer for a float, wrong vector length, unknown type
    (neg,) = listener.set_parameters(NODE, {"demo.gain": -1.0})
    assert not neg.successful and "demo.gain" in neg.reason and "-1.0" in neg.reason
    (integer,) = listener.set_parameters(NODE, {"demo.gain": 4})
    assert not integer.successful and "demo.gain" in integer.reason
    assert "strictly typed" in integer.reason and "4.0" in integer.reason
    (short,) = listener.set_parameters(NODE, {"demo.offset": [1.0, 2.0]})
    assert not short.successful and "demo.offset" in short.reason and "3 values" in short.reason
    (high,) = listener.set_parameters(NODE, {"demo.gain": 2000.0})  # FloatingPointRange
    assert not high.successful and "demo.gain" in high.reason and "2000.0" in high.reason
    (text,) = listener.set_parameters(NODE, {"demo.gain": "fast"})
    assert not text.successful and "demo.gain" in text.reason and "'fast'" in text.reason
    echo([1.0, 1.0, 1.0], [3.0, 4.0, 5.0])  # nothing of the rejected values leaked in

    # SIGINT: exit code 0 and the final safe-state message (zeros) reaches this process
    since = listener.count(OUT)
    assert node.stop(signal.SIGINT, timeout=10) == 0, node.tail()
    listener.wait_for(OUT, JointState, lambda m: close(m.position, [0.0] * 3), timeout=5.0,
                      since=since)
    log = node.log()
    assert log.count(f"READY {NODE}") == 1
    assert "parameter update accepted: demo.gain=3.0" in log
    assert log.count("Traceback") == 1  # only the guarded bad-input callback, logged once


def test_match_gate_confirms_links_from_both_ends(start_node, listener):
    """MatchGate: a link counts only when the node at the other end reports, in its
    diagnostics, that it has matched too; a subscriber that reports nothing stays unconfirmed
    however long one waits; a missing subscription is named."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes.common import CONTROL_QOS, MatchGate

    start_node(NODE, name=NODE, params=demo_params())
    listener.node.create_publisher(JointState, IN, CONTROL_QOS)
    listener.subscribe(OUT, JointState)
    gate = MatchGate(listener.node, {IN: 1, OUT: 1})
    ros_harness.wait_until(lambda: not gate.missing(), 20.0,
                           message=f"both ends of {IN} and {OUT} confirmed: {gate.missing()}")
    report = listener.wait_for("/diagnostics", DiagnosticArray, lambda m: any(
        kv.key == f"{IN}.matched_publishers" for s in m.status for kv in s.values), timeout=5.0)
    values = {kv.key: kv.value for kv in report.status[0].values}
    assert values[f"{IN}.matched_publishers"] == "1"
    assert values[f"{OUT}.matched_subscribers"] == "1"

    assert f"{IN}: 1 of 3 subscriptions" in MatchGate(listener.node, {IN: 3}).missing()

    silent = rclpy.create_node("silent_subscriber", context=listener.context)
    try:
        silent.create_subscription(JointState, IN, lambda _m: None, CONTROL_QOS)
        expected = f"silent_subscriber on {IN}: no report of 1 publishers"
        ros_harness.wait_until(lambda: expected in gate.missing(), 10.0,
                               message=f"the silent subscriber named: {gate.missing()}")
        since = listener.count("/diagnostics")
        ros_harness.wait_until(lambda: listener.count("/diagnostics") >= since + 2, 10.0,
                               message="two more diagnostics rounds")
        assert gate.missing() == [expected]
    finally:
        silent.destroy_node()


def test_sim_time_stamps_and_sigterm(start_node, listener):
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    node = start_node(NODE, name=NODE, params=demo_params(),
                      ros_args=["-p", "use_sim_time:=true"])
    listener.wait_for_publishers(OUT, JointState)
    listener.wait_for_subscribers("/clock", Clock)
    listener.wait_for_subscribers(IN, JointState)
    sim = Time(sec=1234, nanosec=500_000_000)
    # /clock is subscribed best effort by rclpy; keep publishing it until the node has it,
    # i.e. until an echo carries the simulated stamp
    got = None
    for attempt in range(50):
        listener.publish("/clock", Clock(clock=sim))
        since = listener.count(OUT)
        listener.publish(IN, input_msg([1.0, 2.0, 3.0]))
        msg = listener.wait_for(OUT, JointState, timeout=5.0, since=since)
        if msg.header.stamp.sec == sim.sec:
            got = msg
            break
        assert msg.header.stamp.sec == 0  # before the first /clock, ROS time is zero
    assert got is not None, "the node never stamped with the simulated clock"
    assert got.header.stamp.nanosec == sim.nanosec
    # diagnostics run on the steady clock, so they keep coming while sim time stands still
    diag = listener.wait_for("/diagnostics", DiagnosticArray, timeout=5.0)
    assert diag.header.stamp.sec == sim.sec and diag.status[0].name.endswith(NODE)
    since = listener.count(OUT)
    assert node.stop(signal.SIGTERM, timeout=10) == 0, node.tail()
    final = listener.wait_for(OUT, JointState, lambda m: close(m.position, [0.0] * 3),
                              timeout=5.0, since=since)
    assert final.header.stamp.sec == sim.sec  # the safe state is stamped in sim time too
    assert "shutdown requested by SIGTERM" in node.log()


@pytest.mark.parametrize("gain, expected", [
    (-1.0, r"demo\.gain: expected a positive value, got -1\.0"),
    (5, r"demo\.gain: expected a float, got the integer 5; ROS 2 parameters are strictly typed, write 5\.0"),
])
def test_bad_gain_in_file_exits_2(start_node, gain, expected):
    import re

    node = start_node(NODE, name=NODE, params=demo_params(gain=gain), wait_ready=False)
    assert node.wait(timeout=20) == 2, node.tail()
    log = node.log()
    assert re.search(expected, log), log
    assert "Traceback" not in log and "READY" not in log


def test_unknown_key_in_group_exits_2(start_node):
    node = start_node(NODE, name=NODE, params=demo_params(gian=1.0), wait_ready=False)
    assert node.wait(timeout=20) == 2, node.tail()
    assert "unknown key(s): demo.gian" in node.log()


def test_lib_sh_start_wait_stop(tmp_path, ros_env, listener):
    from sensor_msgs.msg import JointState

    params = ros_harness.write_params(tmp_path / "p.yaml", demo_params())
    script = f"""
set -o errexit -o nounset -o pipefail
. {REPO / 'scripts' / 'lib.sh'}
[[ "$ROS_DOMAIN_ID" == "{ros_env['ROS_DOMAIN_ID']}" ]]      # a preset domain is kept
read -r -a cmd <<< "$(sdr_resolve {NODE})"
sdr_start demo "{tmp_path / 'logs'}" "${{cmd[@]}}" --ros-args --params-file "{params}"
sdr_wait_ready demo 20
sdr_check_alive
echo "PGID ${{SDR_PGIDS[demo]}} PID ${{SDR_PIDS[demo]}}"
read -r line                      # the test says when to stop
sdr_stop_all 5
echo "STATUS ${{SDR_STATUS[demo]}}"
if sdr_check_alive 2>/dev/null; then echo "table cleared"; fi
"""
    env = dict(ros_env)
    env["VIRTUAL_ENV"] = sys.prefix
    proc = subprocess.Popen(["bash", "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
                            start_new_session=True)
    try:
        first = proc.stdout.readline()
        assert first.startswith("PGID"), first + proc.stderr.read() if proc.poll() is not None else first
        _, pgid, _, pid = first.split()
        assert pgid == pid  # the node leads its own process group
        listener.wait_for_publishers(OUT, JointState)
        listener.wait_for_subscribers(IN, JointState)
        since = listener.count(OUT)
        listener.publish(IN, input_msg([1.0, 1.0, 1.0]))
        listener.wait_for(OUT, JointState, lambda m: close(m.position, [2.5] * 3), since=since)
        since = listener.count(OUT)
        out, err = proc.communicate("stop\n", timeout=20)
        assert proc.returncode == 0, err
        assert "STATUS 0" in out and "table cleared" in out, out + err
        listener.wait_for(OUT, JointState, lambda m: close(m.position, [0.0] * 3), since=since)
        assert "READY demo_echo_node" in (tmp_path / "logs" / "demo.log").read_text()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def test_lib_sh_resolve_order_and_dead_process(tmp_path):
    install = tmp_path / "install" / "lib" / "soft_dosmc_ros"
    install.mkdir(parents=True)
    (install / "fake_node").write_text("#!/bin/sh\nexit 3\n")
    (install / "fake_node").chmod(0o755)
    script = f"""
set -o errexit -o nounset -o pipefail
unset ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE ROS_LOCALHOST_ONLY
export AMENT_PREFIX_PATH="/nonexistent:{tmp_path / 'install'}"
. {REPO / 'scripts' / 'lib.sh'}
echo "DOMAIN $ROS_DOMAIN_ID $ROS_AUTOMATIC_DISCOVERY_RANGE"
echo "RESOLVED $(sdr_resolve fake_node)"
if sdr_resolve no_such_exe 2>/dev/null; then echo "resolved the impossible"; fi
sdr_start fake "{tmp_path / 'logs'}" "$(sdr_resolve fake_node)"
if sdr_wait_ready fake 5 2>/dev/null; then echo "ready?!"; else echo "NOT READY"; fi
if sdr_check_alive 2>/dev/null; then echo "alive?!"; else echo "DEAD DETECTED"; fi
if sdr_stop_all 2 2>/dev/null; then echo "clean?!"; else echo "STATUS ${{SDR_STATUS[fake]}}"; fi
"""
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env["PATH"] = "/usr/bin:/bin"
    result = subprocess.run(["bash", "-c", script], capture_output=True, text=True, env=env,
                            timeout=30)
    assert result.returncode == 0, result.stderr
    lines = dict(line.split(" ", 1) for line in result.stdout.splitlines())
    domain, discovery = lines["DOMAIN"].split()
    assert 1 <= int(domain) <= 100 and discovery == "LOCALHOST"
    assert lines["RESOLVED"] == str(install / "fake_node")
    assert "NOT" in lines and "DEAD" in lines and lines["STATUS"] == "3", result.stdout
    assert "resolved the impossible" not in result.stdout
