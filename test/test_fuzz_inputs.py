"""Every input of every node fuzzed over real DDS (issue 13, section 2).

One test per node (or input group), each node started once. Hypothesis draws, with a fixed
seed and a fixed number of examples, a schedule of bad messages (``fuzz_campaign``: NaN, inf,
|x| up to 1e308, wrong lengths, unknown / missing / duplicated names, empty fields, zero and
non-finite quaternions, stamps at 0, backward, repeated and far in the future); it is published
interleaved with a valid stream whose frames take the tolerated forms (reordered and extra
names, non-unit quaternions, any frame_id on joint states; mocap poses in the scenario's
``mocap.frame_id``, with or without a leading ``/``, and in any other frame as a defect). Each
test asserts: the node is alive and
answering, no output is non-finite or out of range, >= 99 % of the valid frames are answered,
``/diagnostics`` counts every bad message under ``rejects.<input>.<reason>`` (on the
best-effort mocap link a lost one may be missing, at most 1 %), and no callback raised.
``benchmarks/fuzz_inputs.py`` runs the same campaign with many more examples.

Nodes: observer, controller, pressure, ik_node (``pose`` and ``transform`` over DDS; ``tf``
and ``rigid_bodies`` through the node's callback in this process, their message packages not
being installed), sim_plant_node, vtem_driver_node (against the emulator), shape_viz_node
(best effort depth 1: its counts are checked from above only). Not fuzzed here:
recorder_node (it records what is on the wire, by design); ``/clock`` is fuzzed in
``test_fuzz_clock.py``.
"""
from __future__ import annotations

import pytest

import fuzz_campaign as fc
import fuzz_engine as fe  # noqa: E402
import ros_harness
import test_nodes_ik_inputs as iki

store = iki.store          # the fixture: a rosbags typestore with the mocap4r2 types

CONFIG = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"
SEED = 20260613
EXAMPLES = 60            # bad messages per test
FRAMES = 40              # valid frames per test


@pytest.fixture(scope="module")
def scenario():
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    return load_scenario(CONFIG)


def check(result: fe.Result, tolerance: float = 0.0) -> None:
    assert result.alive, f"{result.node} died"
    assert not result.violations, f"{result.node}: bad outputs {result.violations[:5]}"
    assert result.answered_ratio >= 0.99, (
        f"{result.node}: {result.answered}/{result.frames} valid frames answered")
    missing = result.missing_counts(tolerance)
    assert not missing, f"{result.node}: rejects (expected, counted) {missing}"
    assert result.diagnostics.get("callback_exceptions") == "0", result.diagnostics
    assert sum(result.expected.values()) >= 0.25 * EXAMPLES    # the schedule did reach the node


@pytest.mark.parametrize("campaign, node", [
    (fc.observer_campaign, "observer_node"),
    (fc.controller_campaign, "controller_node"),
    (fc.pressure_campaign, "pressure_node"),
], ids=["observer", "controller", "pressure"])
def test_chain_node_survives_fuzzed_inputs(start_node, listener, scenario, campaign, node):
    proc = start_node(node, name=node, params=CONFIG, ready_timeout=60.0)
    result = campaign(listener, proc, scenario, EXAMPLES, SEED, FRAMES)
    check(result)
    assert proc.stop(timeout=15.0) == 0, proc.tail()


@pytest.mark.parametrize("kind", ["pose", "transform"])
def test_ik_node_survives_fuzzed_mocap(start_node, listener, scenario, kind):
    """Mocap is best effort: published with the node's QoS, a lost bad pose may go uncounted
    (1 % tolerance); every answer must carry a stamp sent valid and its q."""
    ros_args = ["-p", f"mocap.input:={kind}"]
    if kind == "transform":
        ros_args += ["-p", "topics.mocap_pattern:=/mocap/{rigid_body}/transform"]
    proc = start_node("ik_node", name="ik_node", params=CONFIG, ros_args=ros_args,
                      ready_timeout=60.0)
    result = fc.ik_campaign(listener, proc, scenario, EXAMPLES, SEED, FRAMES, kind)
    check(result, tolerance=0.01)
    assert proc.stop(timeout=15.0) == 0, proc.tail()


def test_sim_plant_survives_fuzzed_commands(start_node, listener, scenario):
    """Real-time plant: bad commands vent and are counted, clamped ones are applied clamped,
    every output stays finite and within the regulator's range, the last valid command is
    what the measured pressure settles on."""
    proc = start_node("sim_plant_node", name="sim_plant_node", params=CONFIG, ready_timeout=60.0)
    result = fc.plant_campaign(listener, proc, scenario, EXAMPLES, SEED, FRAMES)
    check(result)
    assert proc.stop(timeout=15.0) == 0, proc.tail()


def test_vtem_driver_survives_fuzzed_commands(start_node, listener):
    """The hardware consumer: every latching command is counted by reason and vents, no
    setpoint beyond the ceiling is ever written, each valid command after a re-arm lands."""
    pytest.importorskip("pymodbus")
    from soft_dosmc_ros.drivers.vtem.emulator import EmulatorServer

    valves, ceiling = [0, 1, 4, 5], 300.0
    with EmulatorServer("127.0.0.1", 0, time_constant_s=0.02, enable_delay_s=0.05,
                        max_mbar=2000, rate_hz=200.0) as emu:
        vtem = {"host": "127.0.0.1", "port": emu.port, "valves": valves, "timeout_s": 0.5,
                "watchdog_timeout_s": 2.0, "max_pressure_mbar": ceiling,
                "reconnect_backoff_initial_s": 0.05, "reconnect_backoff_max_s": 0.2}
        proc = start_node("vtem_driver_node", name="vtem_driver_node",
                          params={"vtem_driver_node": {"ros__parameters": {"vtem": vtem}}})
        result = fc.vtem_campaign(listener, proc, emu, valves, ceiling, EXAMPLES // 2, SEED,
                                  FRAMES)
        check(result)
        assert proc.stop(timeout=15.0) == 0, proc.tail()


@pytest.mark.parametrize("kind", ["tf", "rigid_bodies"])
def test_ik_node_shared_topic_forms_in_process(ros_domain, monkeypatch, store, kind):
    """tf2_msgs / mocap4r2_msgs are not installed here, so these two forms cannot go over
    DDS: the same schedule goes through ik_node's own shared-topic callback in this process
    (message type stubbed, messages decoded by rosbags as a bag reader gives them), each
    valid frame one message with every segment plus a foreign body."""
    import math

    import numpy as np
    from hypothesis import strategies as st
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    from soft_dosmc_ros.nodes import ik_node

    arm = load_scenario(CONFIG).arm
    nseg = len(arm.segments)
    names = [seg.rigid_body for seg in arm.segments]
    schedule = fe.draw(st.tuples(st.integers(0, nseg - 1), fe.pose_defects()), EXAMPLES, SEED)
    monkeypatch.setattr(ik_node, "_import_message", lambda k: JointState)
    with iki.in_process_ik_node(ros_domain, **{"mocap.input": kind}) as (node, capture):
        items = "transforms" if kind == "tf" else "rigidbodies"
        extract = ik_node.tf_samples if kind == "tf" else ik_node.rigid_bodies_samples
        callback = node.guard(node._shared_topic_callback(extract, items))

        def entry(stamp, i, matrix, quaternion=None, frame=fe.MOCAP_FRAME):
            if kind == "tf":
                return iki.rb_transform(store, stamp, names[i], matrix, quaternion, frame=frame)
            return iki.rb_body(store, names[i], matrix, quaternion)

        def message(stamp, entries, frame=fe.MOCAP_FRAME):
            if kind == "tf":
                return iki.rb_tf(store, entries + [iki.rb_transform(store, stamp, "odom",
                                                                    np.eye(4))])
            return iki.rb_bodies(store, stamp, entries + [iki.rb_body(store, "wand", np.eye(4))],
                                 frame=frame)

        expected, sent, answered = {}, 0, 0
        q = np.array([0.05, -0.1, -0.2, 0.15])
        poses = arm.mocap_from_tip_frames(arm.forward_kinematics(q))
        last = fe.T0_NS
        callback(message(last, [entry(last, i, poses[i]) for i in range(nseg)]))
        for bad in fe.rounds(schedule, FRAMES):
            nxt = last + fe.PERIOD_NS
            for segment, defect in bad:
                stamp = fe.stamp_for(defect, last, nxt)
                matrix, quaternion, frame = poses[segment].copy(), None, fe.MOCAP_FRAME
                if defect[0] == "wrong_frame":
                    frame = defect[1]
                elif defect[0] in ("non_finite", "out_of_range"):
                    matrix[defect[1], 3] = defect[2]
                elif defect[0] == "bad_quaternion":
                    quaternion = [0.0] * 4 if defect[1] == "zero" else [0.0, 0.0, 0.0, 1.0]
                    if defect[1] != "zero":
                        quaternion[defect[2]] = math.nan if defect[1] == "nan" else math.inf
                key = f"rejects.mocap.{fe.expected_reason(defect, 'ordered')}"
                expected[key] = expected.get(key, 0) + 1
                callback(message(stamp, [entry(stamp, segment, matrix, quaternion, frame)],
                                 frame))
            before = len(capture.messages)
            callback(message(nxt, [entry(nxt, i, poses[i]) for i in reversed(range(nseg))]))
            sent += 1
            got = capture.messages[before:]
            if got and fe.stamp_ns(got[-1]) == nxt and np.allclose(got[-1].position, q, atol=1e-6):
                answered += 1
            last = nxt
        assert answered == sent == FRAMES
        assert node.rejects.values() == dict(sorted(expected.items()))
        assert node.callback_stats.exceptions == 0, node.callback_stats.last_error
        for msg in capture.messages:
            assert np.isfinite(list(msg.position) + list(msg.velocity)).all()



def test_shape_viz_survives_fuzzed_inputs(start_node, listener, scenario):
    """Best effort, depth 1: a bad message may be overwritten before the node takes it, so
    its rejects may fall short of what was sent (never exceed it; about half arrive in the
    benchmark, a bad joint_states just before a valid one is mostly overwritten): at least a
    quarter must be counted."""
    proc = start_node("shape_viz_node", name="shape_viz_node", params=CONFIG, ready_timeout=60.0)
    result = fc.shape_viz_campaign(listener, proc, scenario, EXAMPLES, SEED, FRAMES)
    check(result, tolerance=1.0)
    assert sum(result.counted.values()) >= 0.25 * sum(result.expected.values()), result.counted
