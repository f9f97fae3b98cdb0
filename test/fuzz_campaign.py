"""The input-fuzzing campaign (issue 13, section 2), shared by ``test_fuzz_inputs.py`` (CI: a
fixed seed, few examples) and ``benchmarks/fuzz_inputs.py`` (many). Not a test module; the
schedules, messages and the driving loop are in ``fuzz_engine.py``.

How one campaign runs, against one node process over real DDS:

1. Hypothesis draws a *schedule* of bad messages (:func:`draw`: a fixed ``@seed``, a fixed
   number of examples, generation only, no database), each ``(input, defect)``;
2. a first valid frame is sent until it is answered (discovery; not counted);
3. ``frames`` valid frames follow, each after the previous one was answered (or its wait
   timed out); the schedule's bad messages are spread over the rounds, published before the
   round's valid frame. Valid frames take the tolerated forms too (reordered or extra
   joint names, a non-unit quaternion, any ``frame_id``) and must be answered like the plain
   ones;
4. every output is checked (finite, within range) as it arrives, and at the end the node's
   ``/diagnostics`` must count ``rejects.<input>.<reason>`` as many times as the schedule
   sent that reason (exactly on reliable links; on the best-effort mocap link, a lost bad
   message may be missing: at most 1 % of them), with no callback exception.

``Result`` carries what the benchmark prints. Defect classes and the reason each must be
counted under: ``non_finite`` (NaN, +-inf), ``out_of_range`` (|x| in (MAX_ABS, 1e308]),
``wrong_length``, ``missing_name`` (one name replaced by an unknown one), ``duplicate_name``,
``missing_field``, ``bad_quaternion`` (zero, NaN, inf), ``stamp_zero`` / ``stamp_backward``
/ ``stamp_duplicate`` (-> ``stamp_not_advancing`` where the node orders by stamp),
``stamp_future`` (-> ``stamp_future``); on inputs whose stamps the node does not check,
the stamp classes are tolerated (valid content, acted on: not a reject).
"""
from __future__ import annotations

import math
import time
from typing import Callable, Sequence

import numpy as np

from fuzz_engine import (  # noqa: E402 - test/ is on sys.path, as for the tests
    ANSWER_TIMEOUT_S,
    MOCAP_FRAME,
    QosPublisher,
    Result,
    check_finite,
    draw,
    drive,
    expected_reason,
    finish,
    joint_defects,
    joint_message,
    node_status,
    pose_defects,
    pose_message,
    stamp_for,
    stamp_ns,
    transform_message,
    valid_forms,
    wait_for,
)


# --------------------------------------------------------------------------------------------
# the nodes


def _joint_schedule(inputs: dict, examples: int, seed: int) -> list:
    """Schedule over several JointState inputs: ``inputs`` maps input key -> (n, need,
    optional, stamps checked?)."""
    from hypothesis import strategies as st

    parts = [st.tuples(st.just(key), joint_defects(n, need, optional, stamps=True))
             for key, (n, need, optional, _) in inputs.items()]
    return draw(st.one_of(*parts), examples, seed)


def _count_bad(result: Result, key: str, defect, rule: str) -> None:
    result.sent[f"{key}:{defect[0]}"] += 1
    reason = expected_reason(defect, rule)
    if reason is not None:
        result.expected[f"rejects.{key}.{reason}"] += 1


def _retarget(defect, full: Sequence[str], names: Sequence[str]):
    """A defect drawn on the node's coordinates ``names``, moved to their positions in a
    message carrying ``full`` (a length that happens to be right for ``full`` is made one
    longer)."""
    targets = [list(full).index(name) for name in names]
    kind = defect[0]
    if kind in ("non_finite", "out_of_range"):
        return (kind, defect[1], targets[defect[2]], defect[3])
    if kind in ("missing_name", "duplicate_name"):
        return (kind, targets[defect[1]], *defect[2:])
    if kind == "wrong_length" and defect[2] == len(full):
        return (kind, defect[1], len(full) + 1)
    return defect


def arm_state(k: int) -> dict:
    """A valid measurement of the 4-coordinate paper arm, frame ``k``."""
    q = np.array([0.02, -0.01, -0.25, -0.2]) + 0.03 * np.sin(0.3 * k + np.arange(4))
    return {"position": q, "velocity": 0.2 * np.cos(0.2 * k + np.arange(4))}


def _bad_joint_publisher(result: Result, listener, topics: dict, rules: dict, full, ctl,
                         content: dict, full_keys=("joint_states",)) -> Callable:
    """``publish_bad`` for JointState inputs: those of ``full_keys`` carry the ``full`` arm
    (the defect moved onto the node's coordinates ``ctl``), the others ``ctl``;
    ``content[key]()`` gives the fields the defect breaks."""
    def publish_bad(item, last, nxt):
        key, defect = item
        _count_bad(result, key, defect, rules[key])
        stamp = stamp_for(defect, last, nxt)
        if key in full_keys:
            msg = joint_message(full, stamp, content[key](), defect=_retarget(defect, full, ctl))
        else:
            msg = joint_message(ctl, stamp, content[key](), defect=defect)
        listener.publish(topics[key], msg)
    return publish_bad


def observer_campaign(listener, proc, scenario, examples: int, seed: int, frames: int) -> Result:
    """observer_node: joint_states (full arm, position + velocity, stamps ordered) and
    control_input (controlled, effort; only a future stamp is refused)."""
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes.common.rejects import MAX_ABS

    JS, U, DHAT = "/soft_arm/joint_states", "/soft_arm/control_input", "/soft_arm/disturbance_estimate"
    full = list(scenario.arm.coordinate_names)
    ctl = list(scenario.controlled.coordinate_names)
    n = len(ctl)
    rules = {"joint_states": "ordered", "control_input": "future"}
    topics = {"joint_states": JS, "control_input": U}
    schedule = _joint_schedule({"joint_states": (n, ("position", "velocity"), (), True),
                                "control_input": (n, ("effort",), (), True)}, examples, seed)
    forms = draw(valid_forms(), frames + 1, seed + 1)
    listener.wait_for_publishers(DHAT, JointState)
    listener.wait_for_subscribers(JS, JointState)
    listener.wait_for_subscribers(U, JointState)
    result = Result("observer_node")
    rng = np.random.default_rng(seed)

    publish_bad = _bad_joint_publisher(result, listener, topics, rules, full, ctl, {
        "joint_states": lambda: arm_state(0),
        "control_input": lambda: {"effort": rng.normal(0, 5, n)}})
    previous = [None]

    def publish_valid(k, stamp):
        if previous[0] is not None:
            listener.publish(U, joint_message(ctl, previous[0], {"effort": rng.normal(0, 5, n)},
                                              form=forms[k + 1]))
        listener.publish(JS, joint_message(full, stamp, arm_state(k), form=forms[k + 1]))
        previous[0] = stamp
        return lambda: any(stamp_ns(m) == stamp for m in listener.messages(DHAT)[-5:])

    listener.subscribe(DHAT, JointState)
    drive(result, schedule, frames, publish_bad, publish_valid)
    for msg in listener.messages(DHAT):
        check_finite(result, "disturbance_estimate", list(msg.effort) + list(msg.velocity),
                     -MAX_ABS, MAX_ABS)
    return finish(result, listener, proc)


def controller_campaign(listener, proc, scenario, examples: int, seed: int, frames: int) -> Result:
    """controller_node: joint_states (full arm, ordered), disturbance_estimate (controlled,
    effort, ordered), reference (controlled, position [+ velocity, effort]; stamps not
    checked: the latest reference is used)."""
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes.common.rejects import MAX_ABS

    JS, DHAT, REF = "/soft_arm/joint_states", "/soft_arm/disturbance_estimate", "/soft_arm/reference"
    U, TAU = "/soft_arm/control_input", "/soft_arm/generalized_forces"
    full = list(scenario.arm.coordinate_names)
    ctl = list(scenario.controlled.coordinate_names)
    n = len(ctl)
    rules = {"joint_states": "ordered", "disturbance_estimate": "ordered", "reference": "none"}
    topics = {"joint_states": JS, "disturbance_estimate": DHAT, "reference": REF}
    schedule = _joint_schedule({
        "joint_states": (n, ("position", "velocity"), (), True),
        "disturbance_estimate": (n, ("effort",), (), True),
        "reference": (n, ("position",), ("velocity", "effort"), True)}, examples, seed)
    forms = draw(valid_forms(), frames + 1, seed + 1)
    for topic in (JS, DHAT, REF):
        listener.wait_for_subscribers(topic, JointState)
    listener.wait_for_publishers(U, JointState)
    listener.wait_for_publishers(TAU, JointState)
    listener.subscribe(TAU, JointState)
    result = Result("controller_node")
    rng = np.random.default_rng(seed)

    def reference(k):
        return {"position": np.array([-0.3, -0.3]) + 0.01 * k % 0.2,
                "velocity": np.array([0.1, -0.05]), "effort": np.array([0.5, 0.25])}

    publish_bad = _bad_joint_publisher(result, listener, topics, rules, full, ctl, {
        "joint_states": lambda: arm_state(0),
        "disturbance_estimate": lambda: {"effort": rng.normal(0, 50, n)},
        "reference": lambda: reference(0)})

    def publish_valid(k, stamp):
        form = forms[k + 1]
        if k < 0 or k % 10 == 0:            # a valid reference now and then: the latest is used
            listener.publish(REF, joint_message(ctl, stamp, reference(k), form=form))
        listener.publish(JS, joint_message(full, stamp, arm_state(k), form=form))
        listener.publish(DHAT, joint_message(ctl, stamp, {"effort": rng.normal(0, 50, n)},
                                             form=form))
        return lambda: any(stamp_ns(m) == stamp for m in listener.messages(U)[-5:])

    listener.subscribe(U, JointState)
    drive(result, schedule, frames, publish_bad, publish_valid)
    for msg in listener.messages(U):
        check_finite(result, "control_input", list(msg.effort) + list(msg.velocity),
                     -MAX_ABS, MAX_ABS)
    for msg in listener.messages(TAU):
        check_finite(result, "generalized_forces", msg.effort, -MAX_ABS, MAX_ABS)
    return finish(result, listener, proc)


def pressure_campaign(listener, proc, scenario, examples: int, seed: int, frames: int) -> Result:
    """pressure_node: generalized_forces (controlled, effort; stamps not checked, each tau is
    mapped as it comes). Answered = the command PressureMapper gives for that tau."""
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from soft_dosmc_ros.core.actuation.mapper import PressureMapper

    TAU, CMD = "/soft_arm/generalized_forces", "/soft_arm/pressure_command"
    arm = scenario.arm
    ctl = list(scenario.controlled.coordinate_names)
    n = len(ctl)
    mapper = PressureMapper(arm, [list(arm.coordinate_names).index(c) for c in ctl], 0.0)
    p_max = _p_max(arm)
    schedule = draw(joint_defects(n, ("effort",), (), stamps=True), examples, seed)
    forms = draw(valid_forms(), frames + 1, seed + 1)
    listener.wait_for_subscribers(TAU, JointState)
    listener.wait_for_publishers(CMD, Float64MultiArray)
    listener.subscribe(CMD, Float64MultiArray)
    result = Result("pressure_node")
    rng = np.random.default_rng(seed)

    def publish_bad(defect, last, nxt):
        _count_bad(result, "generalized_forces", defect, "none")
        msg = joint_message(ctl, stamp_for(defect, last, nxt), {"effort": rng.normal(0, 0.2, n)},
                            defect=defect)
        listener.publish(TAU, msg)

    def publish_valid(k, _stamp):
        tau = rng.uniform(0.05, 0.3, n) * rng.choice((-1.0, 1.0), n)
        expected, _ = mapper.inputs(tau)
        since = listener.count(CMD)
        # stamped with the wall clock, as the chain does: after a pause of this process longer
        # than the watchdog, pressure_node drops a tau whose stamp advanced less than its
        # clock did (a replayed backlog); stamps 10 ms apart would never catch up
        listener.publish(TAU, joint_message(ctl, time.time_ns(), {"effort": tau},
                                            form=forms[k + 1]))
        return lambda: any(np.allclose(m.data, expected, rtol=1e-9, atol=1e-6)
                           for m in listener.messages(CMD)[since:])

    drive(result, schedule, frames, publish_bad, publish_valid)
    for msg in listener.messages(CMD):
        data = np.asarray(msg.data, dtype=float)
        if data.shape != p_max.shape:
            result.violations.append(f"pressure_command length {data.size}")
        else:
            check_finite(result, "pressure_command", data, 0.0, float(np.max(p_max)))
            if (data > p_max + 1e-6).any():
                result.violations.append(f"pressure_command above p_max: {data.tolist()}")
    return finish(result, listener, proc)


def _p_max(arm) -> np.ndarray:
    """Per-actuator ceiling (Pa) of the arm, in actuator order."""
    return np.concatenate([np.asarray(seg.chambers.p_max_pa, dtype=float) for seg in arm.segments
                           if getattr(seg, "chambers", None) is not None])


def ik_campaign(listener, proc, scenario, examples: int, seed: int, frames: int,
                kind: str = "pose") -> Result:
    """ik_node, ``mocap.input`` ``pose`` (PoseStamped per segment) or ``transform``
    (TransformStamped on ``/mocap/{rigid_body}/transform``), best effort (``SENSOR_QOS``, as
    the node subscribes), with ``mocap.frame_id`` :data:`MOCAP_FRAME` (the scenario's).
    Answered = joint_states with the frame's stamp and its q."""
    from hypothesis import strategies as st
    from sensor_msgs.msg import JointState
    from soft_dosmc_ros.nodes.common import SENSOR_QOS
    from soft_dosmc_ros.nodes.common.rejects import MAX_ABS

    JS = "/soft_arm/joint_states"
    arm = scenario.arm
    nseg = len(arm.segments)
    if kind == "pose":
        topics = [f"/vrpn_mocap/{seg.rigid_body}/pose" for seg in arm.segments]
        build = pose_message
        from geometry_msgs.msg import PoseStamped as msg_type
    else:
        topics = [f"/mocap/{seg.rigid_body}/transform" for seg in arm.segments]
        from geometry_msgs.msg import TransformStamped as msg_type

        def build(matrix, stamp, form=None, defect=None):
            return transform_message(pose_message(matrix, stamp, form, defect))
    schedule = draw(st.tuples(st.integers(0, nseg - 1), pose_defects()), examples, seed)
    forms = draw(valid_forms(names_shuffle=False, frames=(MOCAP_FRAME, "/" + MOCAP_FRAME)),
                 frames + 1, seed + 1)
    base_q = np.array([0.05, -0.1, -0.2, 0.15])
    qs = {k: base_q + 0.02 * np.sin(0.3 * k + np.arange(4)) for k in range(-1, frames)}
    poses = {k: arm.mocap_from_tip_frames(arm.forward_kinematics(q)) for k, q in qs.items()}
    listener.wait_for_publishers(JS, JointState)
    for topic in topics:
        listener.wait_for_subscribers(topic, msg_type, qos=SENSOR_QOS)
    listener.subscribe(JS, JointState)
    result = Result("ik_node")
    answers: dict = {}

    def publish_bad(item, last, nxt):
        segment, defect = item
        _count_bad(result, "mocap", defect, "ordered")
        msg = build(poses[-1][segment], stamp_for(defect, last, nxt), defect=defect)
        listener.publish(topics[segment], msg, qos=SENSOR_QOS)

    def publish_valid(k, stamp):
        for i in reversed(range(nseg)):
            listener.publish(topics[i], build(poses[k][i], stamp, form=forms[k + 1]),
                             qos=SENSOR_QOS)
        answers[stamp] = qs[k]
        return lambda: any(stamp_ns(m) == stamp for m in listener.messages(JS)[-5:])

    drive(result, schedule, frames, publish_bad, publish_valid)
    for msg in listener.messages(JS):
        check_finite(result, "joint_states", list(msg.position) + list(msg.velocity),
                     -MAX_ABS, MAX_ABS)
        q = answers.get(stamp_ns(msg))
        if q is None:
            result.violations.append(f"joint_states for a stamp never sent valid: {stamp_ns(msg)}")
        elif not np.allclose(msg.position, q, atol=1e-6):
            result.violations.append(f"joint_states q {list(msg.position)} for {q.tolist()}")
    return finish(result, listener, proc, tolerance=0.01)


def command_defects(m: int):
    """Strategy of one bad pressure command (``Float64MultiArray``, Pa): ``(kind, *params)``."""
    from hypothesis import strategies as st

    huge = st.floats(min_value=1.0001e6, max_value=1e308) | st.floats(
        min_value=-1e308, max_value=-1.0001e6)
    index = st.integers(0, m - 1)
    return st.one_of(
        st.tuples(st.just("non_finite"), index, st.sampled_from((math.nan, math.inf, -math.inf))),
        st.tuples(st.just("out_of_range"), index, huge),
        st.tuples(st.just("wrong_length"), st.integers(0, m + 4).filter(lambda k: k != m)))


def command_message(values, defect=None):
    from std_msgs.msg import Float64MultiArray

    data = [float(v) for v in values]
    if defect is not None:
        if defect[0] in ("non_finite", "out_of_range"):
            data[defect[1]] = defect[2]
        else:
            data = (data * 4)[:defect[1]]
    msg = Float64MultiArray()
    msg.data = data
    return msg


def plant_campaign(listener, proc, scenario, examples: int, seed: int, frames: int) -> Result:
    """sim_plant_node (real time): pressure_command (reliable, but a KEEP_LAST queue of 10
    that overflows while the plant ticks: a command it never took is ``undelivered``, known
    from its ``commands`` count, and may be missing from the rejects). Valid commands include
    values below 0
    and above the ceiling, and the bad ones values up to 1e308 (the regulator model clamps
    them: tolerated, as the VTEM guard does). The plant answers
    nothing per command, so "answered" = it went on publishing (a new pressure_measured after
    the command); at the end the measured pressure must settle on the last valid command
    (clamped), within 6 noise standard deviations."""
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from soft_dosmc_ros.nodes.common import SENSOR_QOS

    CMD, MEASURED = "/soft_arm/pressure_command", "/soft_arm/pressure_measured"
    TRUTH = "/soft_arm/ground_truth/joint_states"
    arm = scenario.arm
    p_max = _p_max(arm)
    m = p_max.size
    noise = 6.0 * float(scenario.plant.regulator["noise_std_pa"]) + 1.0
    poses = [f"/vrpn_mocap/{seg.rigid_body}/pose" for seg in arm.segments]
    schedule = draw(command_defects(m), examples, seed)
    listener.wait_for_subscribers(CMD, Float64MultiArray)
    listener.wait_for_publishers(MEASURED, Float64MultiArray)
    listener.subscribe(TRUTH, JointState)
    for topic in poses:
        listener.subscribe(topic, PoseStamped, qos=SENSOR_QOS)
    result = Result("sim_plant_node")
    rng = np.random.default_rng(seed)
    last = [np.zeros(m)]
    published = [0]

    def publish(msg):
        published[0] += 1
        listener.publish(CMD, msg)

    def publish_bad(defect, _last, _next):
        _count_bad(result, "pressure_command", defect, "command")
        publish(command_message(rng.uniform(0.0, 1.0, m) * p_max, defect))

    def publish_valid(k, _stamp):
        values = rng.uniform(0.0, 0.8, m) * p_max
        if k % 4 == 1:                     # clamped by the regulator model, not a reject
            values[k % m] = -2e4 if k % 8 == 1 else 3.0 * p_max[k % m]
        last[0] = values
        since = listener.count(MEASURED)
        publish(command_message(values))
        return lambda: listener.count(MEASURED) > since

    listener.subscribe(MEASURED, Float64MultiArray)
    drive(result, schedule, frames, publish_bad, publish_valid)
    target = np.clip(last[0], 0.0, p_max)

    def settled():
        publish(command_message(last[0]))      # keep the command fresh
        recent = listener.messages(MEASURED)[-1:]
        return recent and np.all(np.abs(np.asarray(recent[0].data) - target) <= noise)

    if not wait_for(settled, 5.0):
        result.violations.append(f"pressure_measured did not settle on {target.tolist()}")
    for msg in listener.messages(MEASURED):
        check_finite(result, "pressure_measured", msg.data, -noise, float(np.max(p_max)) + noise)
    for msg in listener.messages(TRUTH):
        check_finite(result, "ground_truth", list(msg.position) + list(msg.velocity))
    for topic in poses:
        for msg in listener.messages(topic):
            p, q = msg.pose.position, msg.pose.orientation
            check_finite(result, topic, [p.x, p.y, p.z, q.x, q.y, q.z, q.w])

    def arrived(values):           # the plant counts every command it took from its queue
        return int(values.get("commands", -1)) >= published[0] or None

    values = node_status(listener, result.node, arrived, timeout=3.0)
    result.undelivered = max(0, published[0] - int(values.get("commands", 0)))
    return finish(result, listener, proc)


def vtem_campaign(listener, proc, emu, valves: Sequence[int], ceiling_mbar: float,
                  examples: int, seed: int, frames: int) -> Result:
    """vtem_driver_node against the emulator (real Modbus/TCP on loopback): pressure_command.
    A wrong length or a non-finite value latches the driver (all setpoints 0, counted by
    reason); before the next valid frame the campaign re-arms it (a fresh command, then
    ``~/rearm``), as an operator would. Values beyond the ceiling, up to 1e308, are clamped
    (tolerated). Answered = the emulator's setpoints equal the valid command (mbar); every
    setpoint written must be within [0, ceiling]."""
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger
    from soft_dosmc_ros.drivers.vtem import registers as R

    CMD = "/soft_arm/pressure_command"
    m = len(valves)
    node = "vtem_driver_node"
    schedule = draw(command_defects(m), examples, seed)
    listener.wait_for_subscribers(CMD, Float64MultiArray)
    result = Result(node)
    rng = np.random.default_rng(seed)
    latched = [False]
    addresses = {R.setpoint_address(v, emu.convention) for v in valves}

    def setpoints():
        return [emu.model.setpoint_raw(v) for v in valves]

    def publish_bad(defect, _last, _next):
        _count_bad(result, "pressure_command", defect, "command")
        listener.publish(CMD, command_message(rng.integers(10, 200, m) * 100.0, defect))
        if expected_reason(defect, "command") is not None:
            latched[0] = True
            if not wait_for(lambda: setpoints() == [0] * m, ANSWER_TIMEOUT_S):
                result.violations.append(f"not vented after {defect}: {setpoints()}")

    def publish_valid(k, _stamp):
        mbar = rng.integers(10, int(ceiling_mbar), m)
        if k % 4 == 1:                       # beyond the ceiling: clamped, not a reject
            mbar[k % m] = int(ceiling_mbar) * 3
        expected = [int(min(v, ceiling_mbar)) for v in mbar]
        msg = command_message(mbar * 100.0)
        if latched[0]:
            listener.publish(CMD, msg)       # rearm wants a fresh command stream
            answer = listener.call(Trigger, f"/{node}/rearm", Trigger.Request(), timeout=10.0)
            if not answer.success:
                result.violations.append(f"rearm refused: {answer.message}")
            latched[0] = False
        listener.publish(CMD, msg)
        return lambda: setpoints() == expected

    drive(result, schedule, frames, publish_bad, publish_valid)
    for write in emu.model.writes():
        if write.address in addresses:
            if any(v < 0 or v > ceiling_mbar for v in write.values):
                result.violations.append(f"setpoint write {write.values} beyond [0, {ceiling_mbar}]")
    return finish(result, listener, proc)


def shape_viz_campaign(listener, proc, scenario, examples: int, seed: int,
                       frames: int) -> Result:
    """shape_viz_node: joint_states and ground_truth (full arm, position), reference
    (any subset of the arm; here all of it), pressure_command; all best effort with depth 1 (it draws the
    newest sample, stamps unchecked), so a bad message that the next one overwrote before the
    node took it is never seen: counts may fall short (never exceed). Answered = a
    MarkerArray stamped with the valid frame's stamp; every marker finite."""
    from hypothesis import strategies as st
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from visualization_msgs.msg import MarkerArray
    from soft_dosmc_ros.nodes.shape_viz_node import INPUT_QOS

    JS, TRUTH, REF = "/soft_arm/joint_states", "/soft_arm/ground_truth/joint_states", "/soft_arm/reference"
    CMD, MARKERS = "/soft_arm/pressure_command", "/soft_arm/markers"
    full = list(scenario.arm.coordinate_names)
    m = _p_max(scenario.arm).size
    rules = {"joint_states": "none", "ground_truth": "none", "reference": "none"}
    topics = {"joint_states": JS, "ground_truth": TRUTH, "reference": REF}
    schedule = draw(st.one_of(
        st.tuples(st.just("joint_states"), joint_defects(len(full), ("position",))),
        st.tuples(st.just("ground_truth"), joint_defects(len(full), ("position",))),
        st.tuples(st.just("reference"), joint_defects(len(full), ("position",))),
        st.tuples(st.just("pressure_command"), command_defects(m))), examples, seed)
    forms = draw(valid_forms(), frames + 1, seed + 1)
    for topic, kind in ((JS, JointState), (TRUTH, JointState), (REF, JointState),
                        (CMD, Float64MultiArray)):
        listener.wait_for_subscribers(topic, kind, qos=INPUT_QOS)
    listener.wait_for_publishers(MARKERS, MarkerArray)
    result = Result("shape_viz_node")
    rng = np.random.default_rng(seed)
    joint_bad = _bad_joint_publisher(result, QosPublisher(listener, INPUT_QOS), topics, rules,
                                     full, full, {"joint_states": lambda: arm_state(0),
                                                  "ground_truth": lambda: arm_state(1),
                                                  "reference": lambda: arm_state(2)})

    def publish_bad(item, last, nxt):
        key, defect = item
        if key != "pressure_command":
            return joint_bad(item, last, nxt)
        _count_bad(result, key, defect, "command")
        listener.publish(CMD, command_message(rng.uniform(0, 1, m) * _p_max(scenario.arm), defect),
                         qos=INPUT_QOS)

    def publish_valid(k, stamp):
        listener.publish(JS, joint_message(full, stamp, arm_state(k), form=forms[k + 1]),
                         qos=INPUT_QOS)
        return lambda: any(m.markers and stamp_ns(m.markers[0]) == stamp
                           for m in listener.messages(MARKERS)[-5:])

    listener.subscribe(MARKERS, MarkerArray)
    drive(result, schedule, frames, publish_bad, publish_valid)
    for msg in listener.messages(MARKERS):
        for marker in msg.markers:
            values = [v for p in marker.points for v in (p.x, p.y, p.z)]
            values += [v for c in marker.colors for v in (c.r, c.g, c.b, c.a)]
            pose = marker.pose
            values += [pose.position.x, pose.position.y, pose.position.z]
            check_finite(result, f"marker {marker.ns}", values)
    return finish(result, listener, proc, tolerance=1.0)
