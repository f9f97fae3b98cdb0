"""The control chain as real processes over real DDS: ik_node, observer_node, controller_node,
pressure_node and reference_node started with config/paper_experiment.yaml.

* every node reaches READY and exits 0 on SIGINT and on SIGTERM (pressure_node vents last);
* ik_node turns core-made mocap frames (best effort) into joint_states equal to q, same stamp;
* observer -> controller -> pressure equals ControlStack + PressureMapper in this process for
  the same inputs, tick by tick, including irregular stamps, a dropped non-finite measurement
  and a live gain change; invalid live changes are rejected with a reason;
* observer_node pairs each joint_states(t_k) with the control_input stamped t_{k-1} even when
  the measurement arrives first (held), and falls back to the newest u after its timeout;
* a bad gain in the parameter file makes controller_node exit 2 naming the parameter;
* pressure_node vents within timeout + one period after tau stops, vents at once on NaN, never
  publishes a non-finite value;
* reference_node follows /clock under use_sim_time (one reference per clock tick).
"""
from __future__ import annotations

import copy
import math
import signal
import threading
import time

import numpy as np
import pytest
import yaml

import ros_harness

REPO = ros_harness.REPO_ROOT
CONFIG = REPO / "config" / "paper_experiment.yaml"
NODES = ("ik_node", "observer_node", "controller_node", "pressure_node", "reference_node")
JS, DHAT, REF = "/soft_arm/joint_states", "/soft_arm/disturbance_estimate", "/soft_arm/reference"
U, TAU, CMD = "/soft_arm/control_input", "/soft_arm/generalized_forces", "/soft_arm/pressure_command"
ZETA = "/soft_arm/saturation_law"
NS = 1_000_000_000


def document(**changes) -> dict:
    """The scenario file as a mapping; ``changes`` maps "section:dotted.key" to a new value."""
    doc = yaml.safe_load(CONFIG.read_text(encoding="utf-8"))
    for target, value in changes.items():
        section, key = target.split(":")
        node = doc[section]["ros__parameters"]
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        node[leaf] = value
    return doc


@pytest.fixture(scope="module")
def scenario():
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    return load_scenario(CONFIG)


def wait_matched(listener, node_name: str, minimum: dict, timeout: float = 20.0):
    """Wait for a /diagnostics status of ``node_name`` whose matched-reader counts (keys
    ``<topic>.subscribers``) reach ``minimum``: then nothing it publishes is lost to discovery."""
    from diagnostic_msgs.msg import DiagnosticArray

    def matched(msg):
        for status in msg.status:
            if status.name.endswith(node_name):
                values = {kv.key: kv.value for kv in status.values}
                return all(int(values.get(key, "0")) >= count for key, count in minimum.items())
        return False

    listener.wait_for("/diagnostics", DiagnosticArray, matched, timeout=timeout)


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


# --------------------------------------------------------------------------------------------
# process contract


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_every_node_starts_and_exits_0(start_node, listener, signum):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    listener.subscribe(CMD, Float64MultiArray)
    listener.subscribe("/diagnostics", DiagnosticArray)
    procs = {name: start_node(name, name=name, params=CONFIG, wait_ready=False) for name in NODES}
    for proc in procs.values():
        proc.wait_ready(timeout=60.0)
    # without /clock the reference node runs on its wall-clock timer at scenario.rate_hz
    first = listener.wait_for(REF, JointState, timeout=10.0)
    assert list(first.name) == ["seg2_dx", "seg2_dy"]
    assert list(first.position) == [-0.3, -0.3] and list(first.effort) == [0.0, 0.0]
    # the controller has no complete tick (nothing publishes joint_states) and says why not
    listener.wait_for("/diagnostics", DiagnosticArray, lambda m: any(
        s.name.endswith("controller_node") for s in m.status), timeout=10.0)
    listener.wait_for_publishers(CMD, Float64MultiArray)
    since = listener.count(CMD)
    assert listener.count(CMD) == 0          # pressure_node publishes nothing before any tau
    for name, proc in procs.items():
        assert proc.stop(signum, timeout=15.0) == 0, proc.tail()
        log = proc.log()
        assert f"READY {name}" in log and f"shutdown requested by {signal.Signals(signum).name}" in log
        assert "Traceback" not in log, log
    final = listener.wait_for(CMD, Float64MultiArray, timeout=5.0, since=since)
    assert list(final.data) == [0.0] * 4     # vent on shutdown


# --------------------------------------------------------------------------------------------
# ik_node


def test_ik_node_mocap_to_joint_states(start_node, listener, scenario):
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes.common import SENSOR_QOS
    from soft_dosmc_ros.nodes.conversions import matrix_to_pose, ns_to_stamp

    arm = scenario.arm
    q = np.array([0.05, -0.1, -0.2, 0.15])
    poses = arm.mocap_from_tip_frames(arm.forward_kinematics(q))
    topics = [f"/vrpn_mocap/{seg.rigid_body}/pose" for seg in arm.segments]
    assert topics == ["/vrpn_mocap/seg1_tip/pose", "/vrpn_mocap/seg2_tip/pose"]

    start_node("ik_node", name="ik_node", params=CONFIG)
    listener.wait_for_publishers(JS, JointState)
    for topic in topics:
        listener.wait_for_subscribers(topic, PoseStamped, qos=SENSOR_QOS)

    def publish(stamp: int, segments) -> None:
        for i in segments:
            msg = PoseStamped()
            msg.header.stamp = ns_to_stamp(stamp)
            msg.header.frame_id = "world"
            matrix_to_pose(poses[i], out=msg.pose)
            listener.publish(topics[i], msg, qos=SENSOR_QOS)

    incomplete = 100 * NS                    # seg2 never comes for this stamp
    got, sent, more, last = ros_harness.drive_ik_frames(listener, publish, incomplete, JS)
    assert stamp_ns(got) in sent
    assert list(got.name) == list(arm.coordinate_names)
    np.testing.assert_allclose(got.position, q, atol=1e-6)
    np.testing.assert_allclose(got.velocity, 0.0, atol=1e-6)
    # each further complete frame gives one message with its own stamp
    np.testing.assert_allclose(last.position, q, atol=1e-6)
    stamps = [stamp_ns(m) for m in listener.messages(JS)]
    assert incomplete not in stamps and stamps == sorted(stamps) and len(set(stamps)) == len(stamps)


# --------------------------------------------------------------------------------------------
# observer -> controller -> pressure == ControlStack


def test_chain_equals_control_stack(start_node, listener, scenario):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from soft_dosmc_ros.core.control.common import Reference
    from soft_dosmc_ros.core.control.factory import make_gains
    from soft_dosmc_ros.core.simulation.closed_loop import ControlStack
    from soft_dosmc_ros.nodes.conversions import joint_state

    procs = [start_node("observer_node", name="observer_node", params=CONFIG, wait_ready=False),
             start_node("controller_node", name="controller_node", params=CONFIG, wait_ready=False,
                        ros_args=["-p", "sync_reference:=true"]),
             start_node("pressure_node", name="pressure_node", params=CONFIG, wait_ready=False)]
    for proc in procs:
        proc.wait_ready(timeout=60.0)
    for topic, msg_type in ((CMD, Float64MultiArray), (U, JointState), (TAU, JointState),
                            (DHAT, JointState), (ZETA, JointState)):
        listener.wait_for_publishers(topic, msg_type)
    listener.wait_for_subscribers(JS, JointState, count=2)
    listener.wait_for_subscribers(REF, JointState)
    # node-to-node matching is only visible inside the publishing node: its diagnostics
    wait_matched(listener, "observer_node", {"disturbance_estimate.subscribers": 2})
    wait_matched(listener, "controller_node", {"control_input.subscribers": 2,
                                               "generalized_forces.subscribers": 2})

    stack = ControlStack(scenario, "dosmc")
    full = list(scenario.arm.coordinate_names)
    ctl = list(scenario.controlled.coordinate_names)
    idx = scenario.controlled_index
    rng = np.random.default_rng(3)
    t0 = 50 * NS
    # irregular stamps: mostly 10 ms, one 20 ms gap (a dropped frame)
    steps = [0] + [10_000_000] * 40
    steps[12] = 20_000_000
    stamps = list(np.cumsum(steps) + t0)
    nan_tick, gain_tick = 20, 26
    new_kappa1 = [9.0, 8.0]
    last_good = None
    for k, stamp in enumerate(stamps):
        stamp = int(stamp)
        q_full = np.array([0.02, -0.01, -0.25, -0.2]) + 0.03 * np.sin(0.3 * k + np.arange(4))
        qd_full = 0.2 * np.cos(0.2 * k + np.arange(4)) + 0.01 * rng.standard_normal(4)
        q_d = np.array([-0.3, -0.3]) + 0.02 * k
        qd_d = np.array([0.1, -0.05])
        qdd_d = np.array([0.5, 0.25]) * math.sin(k)
        if k == nan_tick:
            q_full[2] = math.nan
        if k == gain_tick:
            results = listener.set_parameters("controller_node", {"dosmc.kappa1": new_kappa1})
            assert all(r.successful for r in results), [r.reason for r in results]
            gains = scenario.gains_for("dosmc")
            gains["kappa1"] = new_kappa1
            old = copy.deepcopy(stack)
            stack.law = stack.law.with_gains(make_gains("dosmc", gains, 2))
        since_cmd, since_u = listener.count(CMD), listener.count(U)
        listener.publish(REF, joint_state(ctl, stamp, position=q_d, velocity=qd_d, effort=qdd_d))
        listener.publish(JS, joint_state(full, stamp, position=q_full, velocity=qd_full))
        if k == nan_tick:
            continue                                   # dropped by observer and controller
        dt = 1.0 / scenario.rate_hz if last_good is None else (stamp - last_good) * 1e-9
        last_good = stamp
        reference = Reference(q_d, qd_d, qdd_d)
        terms, obs, out = stack.step(dt, q_full[idx], qd_full[idx], reference)
        expected, _ = stack.mapper.inputs(out.tau)
        got_u = listener.wait_for(U, JointState, lambda m: stamp_ns(m) == stamp, timeout=5.0,
                                  since=since_u)
        # (a watchdog vent - all zeros - may interleave when this test pauses > 0.1 s)
        got = listener.wait_for(CMD, Float64MultiArray, lambda m: any(m.data), timeout=5.0,
                                since=since_cmd)
        assert listener.count(U) == since_u + 1, "a control_input for the dropped tick?"
        np.testing.assert_allclose(got.data, expected, rtol=1e-9, atol=1e-6,
                                   err_msg=f"pressure_command at tick {k}")
        np.testing.assert_allclose(got_u.effort, out.u, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(got_u.velocity, out.u_c, rtol=1e-9, atol=1e-9)
        d_hat = listener.wait_for(DHAT, JointState, lambda m: stamp_ns(m) == stamp, timeout=5.0)
        np.testing.assert_allclose(d_hat.effort, obs.d_hat, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(d_hat.velocity, obs.qd_hat, rtol=1e-9, atol=1e-9)
        tau = listener.wait_for(TAU, JointState, lambda m: stamp_ns(m) == stamp, timeout=5.0)
        np.testing.assert_allclose(tau.effort, out.tau, rtol=1e-9, atol=1e-12)
        assert np.isfinite(got.data).all()
        if k == gain_tick:                             # the change really changed the output
            _, _, out_old = old.step(dt, q_full[idx], qd_full[idx], reference)
            assert not np.allclose(out_old.u, out.u, rtol=1e-6), "kappa1 change had no effect"
        if k == gain_tick + 2:                         # invalid live changes: rejected, no effect
            (neg,) = listener.set_parameters("controller_node", {"dosmc.kappa1": -1.0})
            assert not neg.successful and "dosmc.kappa1" in neg.reason and "-1.0" in neg.reason
            (nu,) = listener.set_parameters("controller_node", {"dosmc.nu": 0.5})
            assert not nu.successful and "dosmc.nu" in nu.reason and "(0.5, 1)" in nu.reason
            (short,) = listener.set_parameters("controller_node", {"gc_pid.kp": [1.0, 2.0, 3.0]})
            assert not short.successful and "gc_pid.kp" in short.reason
            (law,) = listener.set_parameters("controller_node", {"controller": "ismc"})
            assert not law.successful and "controller" in law.reason
    # the saturation law state was published with every tick
    zeta = listener.wait_for(ZETA, JointState,
                             lambda m: stamp_ns(m) == int(stamps[-1]), timeout=5.0)
    np.testing.assert_allclose(zeta.velocity, stack.law_state.zeta, rtol=1e-9, atol=1e-12)
    ctl_log = procs[1].log()
    assert "parameter update accepted: dosmc.kappa1" in ctl_log
    for proc in procs:
        assert proc.stop(signal.SIGINT, timeout=15.0) == 0, proc.tail()


def test_observer_pairs_input_by_stamp(start_node, listener, scenario):
    """joint_states(t_k) arriving BEFORE control_input(t_{k-1}) is held and stepped with
    u(t_{k-1}), as ControlStack does (not with the stale u(t_{k-2})); a tick whose u never
    comes falls back to the newest u after sync_input_timeout_s and is counted."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.core.observer import ObserverGains, SlidingModeObserver
    from soft_dosmc_ros.nodes.conversions import joint_state

    timeout_s = 1.0
    proc = start_node("observer_node", name="observer_node", params=CONFIG,
                      ros_args=["-p", "sync_input:=true",
                                "-p", f"sync_input_timeout_s:={timeout_s}"])
    listener.wait_for_publishers(DHAT, JointState)
    listener.wait_for_subscribers(JS, JointState)
    listener.wait_for_subscribers(U, JointState)
    wait_matched(listener, "observer_node", {"disturbance_estimate.subscribers": 1})

    model = scenario.controlled
    n = model.n
    observer = SlidingModeObserver(ObserverGains.from_mapping(scenario.observer, n))
    state = observer.initial_state(n)
    full = list(scenario.arm.coordinate_names)
    ctl = list(model.coordinate_names)
    idx = scenario.controlled_index
    rng = np.random.default_rng(11)
    t0 = 70 * NS
    stamps = [t0 + k * 10_000_000 for k in range(12)]
    stamps[5] += 7_000_000                       # one irregular interval
    us = {s: rng.normal(0.0, 20.0, n) for s in stamps}
    missing = 8                                  # u(t_7) is never published
    newest_u = None

    def measurement(k):
        q_full = np.array([0.02, -0.01, -0.25, -0.2]) + 0.03 * np.sin(0.4 * k + np.arange(4))
        qd_full = 0.2 * np.cos(0.3 * k + np.arange(4)) + 0.01 * rng.standard_normal(4)
        return q_full, qd_full

    last = None
    for k, stamp in enumerate(stamps):
        q_full, qd_full = measurement(k)
        dt = 1.0 / scenario.rate_hz if last is None else (stamp - last) * 1e-9
        terms = model.terms(q_full[idx], qd_full[idx])
        since = listener.count(DHAT)
        if k == 0:
            u_core = np.zeros(n)                 # the first step: nothing applied before
        elif k == missing:
            u_core = newest_u                    # the fallback after the timeout: u(t_{k-2})
        else:
            u_core = us[last]
        # deliberately out of order: the measurement of t_k first ...
        sent = time.monotonic()
        listener.publish(JS, joint_state(full, stamp, position=q_full, velocity=qd_full))
        if 0 < k != missing:
            time.sleep(0.15)                     # ... it reaches the observer, which holds it
            assert listener.count(DHAT) == since, f"tick {k} stepped before its u arrived"
            # ... then the input of t_{k-1}
            listener.publish(U, joint_state(ctl, last, effort=us[last], velocity=us[last]))
            newest_u = us[last]
        got = listener.wait_for(DHAT, JointState, lambda m: stamp_ns(m) == stamp,
                                timeout=5.0 + timeout_s, since=since)
        waited = time.monotonic() - sent
        if k == missing:
            assert waited >= 0.9 * timeout_s, f"fell back after {waited:.3f} s"
        out, new_state = observer.step(state, dt=dt, qd=qd_full[idx], F=terms.F, u=u_core)
        np.testing.assert_allclose(got.effort, out.d_hat, rtol=1e-9, atol=1e-9,
                                   err_msg=f"d_hat at tick {k}")
        np.testing.assert_allclose(got.velocity, out.qd_hat, rtol=1e-9, atol=1e-9,
                                   err_msg=f"qd_hat at tick {k}")
        if 1 < k != missing:                     # the stale input would have given another d_hat
            stale, _ = observer.step(state, dt=dt, qd=qd_full[idx], F=terms.F,
                                     u=us[stamps[k - 2]])
            assert not np.allclose(stale.d_hat, out.d_hat, rtol=1e-6, atol=1e-6), k
        state, last = new_state, stamp

    def counted(msg):
        for status in msg.status:
            if status.name.endswith("observer_node"):
                values = {kv.key: kv.value for kv in status.values}
                return values.get("steps") == str(len(stamps))
        return False

    diag = listener.wait_for("/diagnostics", DiagnosticArray, counted, timeout=10.0)
    values = {kv.key: kv.value for s in diag.status if s.name.endswith("observer_node")
              for kv in s.values}
    assert values["u_not_previous"] == "1" and values["u_timeout"] == "1", values
    assert values["u_forced"] == "0" and values["sync_input"] == "true", values
    assert int(values["held"]) >= len(stamps) - 2, values
    assert proc.stop(signal.SIGINT, timeout=15.0) == 0, proc.tail()
    assert "Traceback" not in proc.log()


@pytest.mark.parametrize("key, value, expected", [
    ("dosmc.alpha", [-1.0, 6.7], r"dosmc\.alpha: expected a positive value, got -1\.0"),
    ("dosmc.nu", 0.5, r"dosmc\.nu: expected a value in \(0\.5, 1\)"),
    ("ismc.eta", 1, r"ismc\.eta: expected a float, got the integer 1"),
])
def test_bad_gain_in_file_exits_2(start_node, key, value, expected):
    import re

    params = document(**{f"controller_node:{key}": value})
    proc = start_node("controller_node", name="controller_node", params=params, wait_ready=False)
    assert proc.wait(timeout=30.0) == 2, proc.tail()
    log = proc.log()
    assert re.search(expected, log), log
    assert "Traceback" not in log and "READY" not in log


# --------------------------------------------------------------------------------------------
# pressure_node safety


def test_pressure_watchdog_nan_and_finite(start_node, listener, scenario):
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from soft_dosmc_ros.core.actuation.mapper import PressureMapper
    from soft_dosmc_ros.nodes.common import CONTROL_QOS
    from soft_dosmc_ros.nodes.conversions import joint_state

    received: list = []                      # (monotonic time, data)
    cond = threading.Condition()

    def on_command(msg):
        with cond:
            received.append((time.monotonic(), np.array(msg.data)))
            cond.notify_all()

    listener.node.create_subscription(Float64MultiArray, CMD, on_command, CONTROL_QOS)
    proc = start_node("pressure_node", name="pressure_node", params=CONFIG)
    listener.wait_for_subscribers(TAU, JointState)
    ros_harness.wait_until(lambda: listener.node.count_publishers(CMD) >= 1, 10.0,
                           message="pressure_command publisher")
    mapper = PressureMapper(scenario.arm, scenario.controlled_index, scenario.base_pressure_pa)
    names = list(scenario.controlled.coordinate_names)
    tau = np.array([0.05, -0.03])
    expected, vented = mapper.inputs(tau)
    assert not vented and np.abs(expected).max() > 100.0
    period = 1.0 / scenario.rate_hz

    def first_after(t: float, predicate, timeout: float = 5.0):
        deadline = time.monotonic() + timeout
        with cond:
            while True:
                for when, data in received:
                    if when >= t and predicate(data):
                        return when, data
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError("no matching pressure_command")
                cond.wait(remaining)

    def stream(seconds: float) -> float:
        end = time.monotonic() + seconds
        stamp = 0
        while True:
            listener.publish(TAU, joint_state(names, stamp, effort=tau))
            sent = time.monotonic()
            if sent >= end:
                return sent
            stamp += int(period * 1e9)
            time.sleep(period)

    start = time.monotonic()
    stream(0.3)
    _, data = first_after(start, lambda d: np.abs(d).max() > 0.0)
    np.testing.assert_allclose(data, expected, rtol=1e-12)

    # The deadlines below are the node's contract, measured from outside on a shared 2-core
    # machine whose processes can stall for 100-200 ms (seen in CI): each is tried up to three
    # times and the best trial must meet it. A stall does not repeat on cue; a wrong
    # threshold or a missing check fails every trial.
    def best_of_three(trial, ok):
        results = []
        for _ in range(3):
            results.append(trial())
            if ok(results[-1]):
                break
        return results

    # NaN tau: vent at once (well before the watchdog)
    def nan_trial():
        stream(0.1)
        nan_sent = time.monotonic()
        listener.publish(TAU, joint_state(names, 0, effort=[math.nan, 0.0]))
        when, _ = first_after(nan_sent, lambda d: not d.any())
        return when - nan_sent

    nan_delays = best_of_three(nan_trial, lambda delay: delay < 0.09)
    assert min(nan_delays) < 0.09, f"NaN vented after {nan_delays} s"

    # valid again, then the source dies: the default watchdog (80 ms, checked every 5 ms)
    # vents within the required 100 ms of the last tau; one period of slack for delivery and
    # scheduling. While stale it keeps venting at about the control rate.
    def stale_trial():
        resumed = time.monotonic()
        last = stream(0.3)
        first_after(resumed, lambda d: np.allclose(d, expected))
        when, _ = first_after(last, lambda d: not d.any(), timeout=2.0)
        ros_harness.wait_until(lambda: time.monotonic() > when + 0.3, 2.0)
        with cond:
            vents = [t for t, d in received if when < t <= when + 0.3 and not d.any()]
        return when - last, len(vents)

    stale = best_of_three(stale_trial,
                          lambda r: r[0] <= 0.1 + period and 15 <= r[1] <= 45)
    print(f"pressure_node vented {stale[-1][0] * 1e3:.1f} ms after the last tau "
          f"({len(stale)} trial(s): {stale})")
    assert any(delay <= 0.1 + period and 15 <= count <= 45 for delay, count in stale), stale

    # wrong joint names are malformed too: vent, not a crash
    listener.publish(TAU, joint_state(["a", "b"], 0, effort=[1.0, 2.0]))
    assert proc.stop(signal.SIGTERM, timeout=15.0) == 0, proc.tail()
    with cond:
        assert received and all(np.isfinite(d).all() for _, d in received)
        assert not received[-1][1].any()                # the shutdown vent
    assert "Traceback" not in proc.log()


# --------------------------------------------------------------------------------------------
# reference_node under sim time


def test_reference_follows_clock_ticks(start_node, listener):
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    proc = start_node("reference_node", name="reference_node", params=CONFIG,
                      ros_args=["-p", "use_sim_time:=true"])
    listener.wait_for_publishers(REF, JointState)
    listener.wait_for_subscribers("/clock", Clock, count=2)   # rclpy's time source + ours
    # /clock is best effort on the node's side: repeat the first tick until it is seen
    for _ in range(50):
        listener.publish("/clock", Clock(clock=Time(sec=0, nanosec=500_000_000)))
        try:
            first = listener.wait_for(REF, JointState, timeout=0.2)
            break
        except TimeoutError:
            continue
    else:
        raise AssertionError("no reference after /clock")
    assert stamp_ns(first) == NS // 2 and list(first.position) == [-0.3, -0.3]
    for t_ns in (1 * NS, 8 * NS, 8 * NS + 10_000_000):
        since = listener.count(REF)
        listener.publish("/clock", Clock(clock=Time(sec=t_ns // NS, nanosec=t_ns % NS)))
        got = listener.wait_for(REF, JointState, lambda m: stamp_ns(m) == t_ns, timeout=5.0,
                                since=since)
        assert list(got.position) == ([0.2, 0.2] if t_ns >= 8 * NS else [-0.3, -0.3])
    assert proc.stop(signal.SIGINT, timeout=15.0) == 0, proc.tail()
