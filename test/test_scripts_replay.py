"""scripts/replay.sh end to end: the chain (IK, observer, controller, pressure mapping) on the
reference bag's mocap over DDS, compared with the run that was recorded and with the offline
replay (``bag_tools.replay_offline``); error exits for a missing bag and a bag without the
scenario's mocap topics.

One DDS replay (module fixture, ``--rate 2.0``: 8 s of wall time for the 16 s bag) serves the
comparisons. What a DDS replay can and cannot reproduce:

* IK is a function of the poses (plus the previous ``q`` for the branch): the replayed
  ``/soft_arm/joint_states`` positions equal the recorded ones per stamp to 1e-9.
* The velocity estimator takes ``dt`` from stamps, so identical stamps and frame sequences
  give identical ``qd`` (checked to 1e-9 against the core estimator run over exactly the frames
  the replayed ik_node used). The mocap is best effort: a frame lost on DDS (the replay
  catches up in bursts after a stall; ik_node's mocap queue is 5 deep) widens one ``dt`` and
  the Kalman state differs from there on. So ``qd`` equals the recording to 1e-9 up to the
  first frame lost in the replay (all of it when none was lost), and the rest is reported.
* The pressure side maps each ``tau`` without state: exact. The controller is deterministic
  given its inputs: exact when fed the replay's own inputs.
* With the recorded timing, offline and DDS pressures can differ: a frame lost in a burst, or a
  joint_states message overtaking the previous tick's control_input at the observer
  (``u_not_previous``), changes the estimator or observer state from there on.
* ``--lockstep`` (second fixture) removes both causes: the replay sends a frame only after the
  chain answered the previous one, and the observer pairs tick k with u(k-1) by stamp. Then
  every frame is used, every frame is answered, and the DDS pressures equal the offline replay
  (``bag_tools.replay_offline``, the same core code without DDS) to rounding, for DOSMC and
  GC-PID.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

import ros_harness

REPO = ros_harness.REPO_ROOT
SCRIPT = REPO / "scripts" / "replay.sh"
SCENARIO = REPO / "config" / "paper_experiment.yaml"
BAG = REPO / "bags" / "paper_experiment_dosmc"
MOCAP = ("/vrpn_mocap/seg1_tip/pose", "/vrpn_mocap/seg2_tip/pose")
CHAIN = ("ik_node", "observer_node", "controller_node", "pressure_node", "recorder_node")
RATE = "2.0"

#: IK on identical poses: the measured difference is ~2e-16 rad.
POSITION_TOL = 1e-9
#: Same frames, same stamps -> same float operations in the Kalman filter (measured ~1e-15).
VELOCITY_TOL = 1e-9
#: Stateless mapping tau -> p on identical bytes (Pa, values up to 5.5e4).
PRESSURE_TOL = 1e-6
#: share of the frames a replay with the recorded timing must carry through the chain
MIN_TIMED_FRACTION = 0.5
#: how many older references a controller tick may have used (lost in a burst; 10 ms each)
REFERENCE_WINDOW = 20


def _env(ros_env):
    env = dict(ros_env)
    env["SDR_PYTHON"] = sys.executable
    env.pop("VIRTUAL_ENV", None)
    return env


def run_script(args, env, timeout):
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], env=env, cwd=str(REPO),
                          capture_output=True, text=True, timeout=timeout)


def _read(bag, topic, field):
    """stamp_ns -> (names, values) of a JointState topic, and the stamps in bag order."""
    from soft_dosmc_ros.bags import open_bag

    rows, order = {}, []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open_bag(bag) as handle:
            if topic not in handle.topics:
                return rows, order
            for _raw, msg in handle.decoded(topic):
                ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                rows[ns] = (list(msg.name), np.asarray(getattr(msg, field), dtype=float))
                order.append(ns)
    return rows, order


def _pressures(bag):
    from soft_dosmc_ros.bags import open_bag

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open_bag(bag) as handle:
            return np.array([np.asarray(m.data, dtype=float)
                             for _r, m in handle.decoded("/soft_arm/pressure_command")])


def _last_diagnostics(bag):
    from soft_dosmc_ros.bags import open_bag

    last = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open_bag(bag) as handle:
            if "/diagnostics" in handle.topics:
                for _r, msg in handle.decoded("/diagnostics"):
                    for status in msg.status:
                        last[status.name] = {kv.key: kv.value for kv in status.values}
    return last


def _align_pressures(out, sc):
    """Pair each recorded pressure command with the generalized forces that caused it.

    Float64MultiArray has no stamp, so commands are paired in order with the tau messages
    whose mapping they equal (pressure_node maps each tau it receives, statelessly); a tau the
    pressure_node never received (lost in its 10-deep queue in a burst) is skipped, and the
    vent pressure_node publishes at shutdown may end the list. Returns ``([(tau_stamp,
    command)], skipped, max |command - mapper(tau)|)``; AssertionError if a command matches
    no tau.
    """
    from soft_dosmc_ros.core.actuation.mapper import PressureMapper

    names = list(sc.controlled.coordinate_names)
    mapper = PressureMapper(sc.arm, sc.controlled_index, sc.base_pressure_pa)
    tau, order = _read(out, "/soft_arm/generalized_forces", "effort")
    expected = [mapper.inputs(tau[k][1][[tau[k][0].index(n) for n in names]])[0] for k in order]
    pressures = list(_pressures(out))
    if pressures and np.all(pressures[-1] == 0.0):
        pressures.pop()                                    # the vent at shutdown
    matched, j, skipped, worst = [], 0, 0, 0.0
    for command in pressures:
        start = j
        while j < len(order) and np.abs(expected[j] - command).max() >= PRESSURE_TOL:
            j += 1
        assert j < len(order), f"pressure command {len(matched)} answers no tau after {start}"
        skipped += j - start
        worst = max(worst, float(np.abs(expected[j] - command).max()))
        matched.append((order[j], command))
        j += 1
    return matched, skipped + len(order) - j, worst


@pytest.fixture(scope="module", params=["dosmc", "gc_pid"])
def lockstep_run(request, ros_env, tmp_path_factory):
    tmp = tmp_path_factory.mktemp(f"lockstep_{request.param}")
    logs, out = tmp / "logs", tmp / "bag"
    start = time.monotonic()
    result = run_script([BAG, SCENARIO, "--controller", request.param, "--lockstep", "--record",
                         out, "--log-dir", logs], _env(ros_env), timeout=200)
    print(f"replay.sh --lockstep ({request.param}): {time.monotonic() - start:.1f} s wall")
    return request.param, result, logs, out


@pytest.fixture(scope="module")
def replay_run(ros_env, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    logs, out = tmp / "logs", tmp / "bag"
    start = time.monotonic()
    result = run_script([BAG, SCENARIO, "--controller", "dosmc", "--rate", RATE, "--record", out,
                         "--log-dir", logs], _env(ros_env), timeout=100)
    wall = time.monotonic() - start
    print(f"replay.sh at rate {RATE}: {wall:.1f} s wall")
    return result, logs, out


def test_replay_runs_the_chain_on_the_bag_mocap(replay_run):
    result, logs, out = replay_run
    assert result.returncode == 0, result.stderr[-4000:]
    for node in CHAIN + ("bag_replay_node",):
        assert f"READY {node}" in (logs / f"{node}.log").read_text(), node
    assert not (logs / "reference_node.log").exists()       # the bag has the reference
    assert not (logs / "sim_plant_node.log").exists()
    replay_log = (logs / "bag_replay_node.log").read_text()
    replayed = set(re.findall(r"replaying (\S+) \(", replay_log))
    assert replayed == set(MOCAP) | {"/soft_arm/reference"}, replayed
    assert "REPLAY DONE" in replay_log
    assert "replay.publish_clock:=true" in result.stderr
    for node in CHAIN:    # every chain node on the bag's clock, by its own params file
        assert "use_sim_time: true" in (logs / f"{node}.params.yaml").read_text(), node
    assert f"logs: {logs}" in result.stderr and f"bag: {out}" in result.stderr
    diag = _last_diagnostics(out)
    assert diag["pressure_node"]["stale_events"] == "0"     # the watchdog never vented


def test_replayed_joint_states_equal_the_recorded_ones(replay_run):
    from soft_dosmc_ros.bags import read_mocap
    from soft_dosmc_ros.core.estimation.configuration import ConfigurationEstimator
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    result, _logs, out = replay_run
    assert result.returncode == 0, result.stderr[-4000:]
    recorded, rec_order = _read(BAG, "/soft_arm/joint_states", "position")
    recorded_v, _ = _read(BAG, "/soft_arm/joint_states", "velocity")
    replayed, order = _read(out, "/soft_arm/joint_states", "position")
    replayed_v, _ = _read(out, "/soft_arm/joint_states", "velocity")
    assert order == sorted(order)
    assert set(replayed) <= set(recorded), "a replayed stamp the recorded run never had"
    lost = [ns for ns in rec_order if ns not in replayed]
    print(f"joint_states: {len(replayed)} of {len(recorded)} frames replayed, {len(lost)} lost "
          f"on DDS")
    # With the recorded timing a stalled process loses best-effort frames in the catch-up
    # burst (a slow or shared machine loses more); --lockstep below must lose none.
    assert len(replayed) >= MIN_TIMED_FRACTION * len(recorded)

    dq = max(np.abs(replayed[k][1] - recorded[k][1]).max() for k in replayed)
    print(f"position: max |dq| = {dq:.3g} rad")
    assert dq < POSITION_TOL

    # the velocity the core computes over exactly the frames this ik_node used
    sc = load_scenario(SCENARIO)
    arm = sc.arm
    mocap = read_mocap(BAG, {s.name: f"/vrpn_mocap/{s.rigid_body}/pose" for s in arm.segments})
    row = {int(ns): i for i, ns in enumerate(mocap.stamp_ns)}
    estimator = ConfigurationEstimator(arm, sc.velocity, sc.ik_iterations)
    state = estimator.initial_state()
    origin = order[0]
    dv_core = 0.0
    for ns in order:
        poses = np.stack([mocap.poses[s.name][row[ns]] for s in arm.segments])
        est, state = estimator.update(state, (ns - origin) * 1e-9, poses)
        assert est is not None
        dv_core = max(dv_core, float(np.abs(est.qd - replayed_v[ns][1]).max()))
    print(f"velocity vs the core estimator on the replayed frames: max |dqd| = {dv_core:.3g}")
    assert dv_core < VELOCITY_TOL

    first_lost = lost[0] if lost else None
    same = [k for k in order if first_lost is None or k < first_lost]
    after = [k for k in order if first_lost is not None and k > first_lost]
    dv_same = max((np.abs(replayed_v[k][1] - recorded_v[k][1]).max() for k in same), default=0.0)
    dv_after = max((np.abs(replayed_v[k][1] - recorded_v[k][1]).max() for k in after),
                   default=0.0)
    print(f"velocity vs recorded: max |dqd| = {dv_same:.3g} over the {len(same)} frames before "
          f"the first lost one, {dv_after:.3g} rad/s over the {len(after)} after it")
    assert dv_same < VELOCITY_TOL


def test_pressure_and_controller_stages_are_exact(replay_run):
    """Each stage of the DDS chain equals the core on the inputs it received."""
    from soft_dosmc_ros.core.control.common import Reference
    from soft_dosmc_ros.core.control.factory import make_gains, make_law
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    result, _logs, out = replay_run
    assert result.returncode == 0, result.stderr[-4000:]
    sc = load_scenario(SCENARIO)
    model, names = sc.controlled, list(sc.controlled.coordinate_names)
    tau, tau_order = _read(out, "/soft_arm/generalized_forces", "effort")

    def pick(entry):
        have, values = entry
        return values[[have.index(n) for n in names]]

    matched, skipped, dp = _align_pressures(out, sc)
    print(f"pressure_node vs mapper on the replayed tau: max |dp| = {dp:.3g} Pa over "
          f"{len(matched)} commands; {skipped} tau never answered (lost before pressure_node)")
    assert dp < PRESSURE_TOL
    assert len(matched) >= MIN_TIMED_FRACTION * len(tau_order)

    q, _ = _read(out, "/soft_arm/joint_states", "position")
    qd, _ = _read(out, "/soft_arm/joint_states", "velocity")
    d_hat, _ = _read(out, "/soft_arm/disturbance_estimate", "effort")
    ref_q, ref_order = _read(BAG, "/soft_arm/reference", "position")
    ref_v, _ = _read(BAG, "/soft_arm/reference", "velocity")
    ref_a, _ = _read(BAG, "/soft_arm/reference", "effort")
    ref_sorted = np.asarray(sorted(ref_order), dtype=np.int64)
    law = make_law("dosmc", make_gains("dosmc", sc.gains_for("dosmc"), model.n),
                   model.actuation.saturate)
    state = law.initial_state(model.n)
    last, dtau = None, 0.0
    older_reference = 0
    for k in tau_order:
        # The controller uses the newest reference it RECEIVED stamped <= k; in a catch-up burst
        # its 10-deep reliable queue can lose some, so the candidates are the newest recorded
        # one and, failing that, those of the previous REFERENCE_WINDOW stamps.
        i = int(np.searchsorted(ref_sorted, k, side="right")) - 1
        qk, qdk = pick(q[k]), pick(qd[k])
        dt = sc.dt if last is None else (k - last) * 1e-9
        terms = model.terms(qk, qdk)
        best = None
        for j in range(i, max(i - REFERENCE_WINDOW, -1), -1):
            r = int(ref_sorted[j])
            reference = Reference(pick(ref_q[r]), pick(ref_v[r]) if ref_v[r][1].size else None,
                                  pick(ref_a[r]) if ref_a[r][1].size else None)
            o, new_state = law.step(state, dt=dt, q=qk, qd=qdk, reference=reference,
                                    terms=terms, d_hat=pick(d_hat[k]))
            err = float(np.abs(o.tau - pick(tau[k])).max())
            if best is None or err < best[0]:
                best = (err, new_state, j)
            if err < 1e-9:
                break
        dtau = max(dtau, best[0])
        older_reference += best[2] != i
        state = best[1]
        last = k
    print(f"{older_reference} ticks used an older reference than the newest recorded one")
    print(f"controller_node vs the law on the replayed inputs: max |dtau| = {dtau:.3g} N m")
    assert dtau < 1e-9


def test_lockstep_replay_equals_offline_replay(lockstep_run):
    from soft_dosmc_ros.cli.bag_tools import replay_offline

    controller, result, logs, out = lockstep_run
    assert result.returncode == 0, result.stderr[-4000:]
    replay_log = (logs / "bag_replay_node.log").read_text()
    done = re.search(r"flow control: (\d+) frames, (\d+) answered, (\d+) unanswered", replay_log)
    assert done, replay_log[-2000:]
    frames, answered, unanswered = map(int, done.groups())
    assert unanswered == 0 and answered == frames

    recorded, _ = _read(BAG, "/soft_arm/joint_states", "position")
    replayed, order = _read(out, "/soft_arm/joint_states", "position")
    assert order == sorted(recorded), "lockstep lost or added a frame"
    assert frames == len(order)

    sc, _ctl, series, _recorded = replay_offline(str(BAG), str(SCENARIO), controller)
    offline = {int(ns): p for ns, p in zip(series["stamp_ns"], series["pressure_cmd"])}
    matched, skipped, _dp = _align_pressures(out, sc)
    assert skipped == 0 and len(matched) == len(offline) == frames
    assert [k for k, _ in matched] == sorted(offline)
    diff = np.array([np.abs(command - offline[k]).max() for k, command in matched])
    diag = _last_diagnostics(out).get("observer_node", {})
    print(f"lockstep {controller}: offline vs DDS pressure max |dp| = {diff.max():.3g} Pa over "
          f"{len(diff)} commands; observer u_not_previous = {diag.get('u_not_previous')}, "
          f"u_timeout = {diag.get('u_timeout')}")
    assert diag.get("u_not_previous") == "0"
    assert diff.max() < PRESSURE_TOL


def test_missing_bag_is_an_error_naming_it(ros_env, tmp_path):
    missing = tmp_path / "no_such_bag"
    result = run_script([missing, SCENARIO], _env(ros_env), timeout=30)
    assert result.returncode != 0
    assert str(missing) in result.stderr, result.stderr
    assert "started" not in result.stderr                  # nothing was launched


def test_bag_without_mocap_is_an_error_naming_the_topic(ros_env, tmp_path):
    from soft_dosmc_ros.bags import BagWriter, open_bag

    # the reference bag minus the seg2 mocap
    bag = tmp_path / "no_seg2"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open_bag(BAG) as source:
            writer = BagWriter(bag)
            writer.open()
            handles = {}
            for name, info in source.topics.items():
                if name != MOCAP[1]:
                    handles[name] = writer.add_topic(name, info.msgtype, qos=info.reliability)
            for msg in source.messages(sorted(handles), end_ns=source.start_ns + 200_000_000):
                writer.write_serialized(handles[msg.topic], msg.data, recv_ns=msg.recv_ns)
            writer.close()
    result = run_script([bag, SCENARIO], _env(ros_env), timeout=30)
    assert result.returncode != 0
    assert MOCAP[1] in result.stderr, result.stderr
    assert "started" not in result.stderr
    shutil.rmtree(bag)


def _as_transform_bag(path):
    """The reference bag with its PoseStamped mocap re-recorded as TransformStamped on
    /mocap/<rigid body>/transform (same stamps, receive times and poses), plus its reference."""
    from soft_dosmc_ros.bags import BagWriter, open_bag
    from soft_dosmc_ros.bags import message_factories as mf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open_bag(BAG) as source, BagWriter(path) as writer:
            handles = {}
            for topic in MOCAP:
                body = topic.split("/")[2]
                handles[topic] = (writer.add_topic(f"/mocap/{body}/transform",
                                                   "geometry_msgs/msg/TransformStamped",
                                                   qos="best_effort"), body)
            reference = writer.add_topic("/soft_arm/reference", "sensor_msgs/msg/JointState")
            for raw, msg in source.decoded(list(MOCAP) + ["/soft_arm/reference"]):
                if raw.topic == "/soft_arm/reference":
                    writer.write_serialized(reference, raw.data, recv_ns=raw.recv_ns)
                    continue
                handle, body = handles[raw.topic]
                p, q = msg.pose.position, msg.pose.orientation
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                writer.write_message(handle, mf.transform_stamped(
                    stamp, msg.header.frame_id, body, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w)),
                    recv_ns=raw.recv_ns)
    return path


def test_lockstep_replay_of_transform_mocap_equals_the_pose_replay(ros_env, tmp_path,
                                                                   lockstep_run):
    """Mocap recorded as TransformStamped, read by ik_node (mocap.input: transform) over DDS
    and by the offline replay through the scenario's same mapping: the same pressures."""
    import yaml

    from soft_dosmc_ros.cli.bag_tools import replay_offline

    controller, result, _logs, pose_out = lockstep_run
    if controller != "dosmc":
        pytest.skip("one controller is enough: the mocap shape only changes ik_node's input")
    assert result.returncode == 0, result.stderr[-4000:]
    bag = _as_transform_bag(tmp_path / "transform_bag")
    doc = yaml.safe_load(SCENARIO.read_text(encoding="utf-8"))
    ik = doc["ik_node"]["ros__parameters"]
    ik["mocap"] = {"input": "transform"}
    ik["topics"] = {"mocap_pattern": "/mocap/{rigid_body}/transform"}
    scenario = tmp_path / "transform_scenario.yaml"
    scenario.write_text(yaml.safe_dump(doc), encoding="utf-8")
    out = tmp_path / "out"
    run = run_script([bag, scenario, "--controller", controller, "--lockstep", "--record", out,
                      "--log-dir", tmp_path / "logs"], _env(ros_env), timeout=200)
    assert run.returncode == 0, run.stderr[-4000:]
    assert "mocap input transform on /mocap/seg1_tip/transform" in (
        tmp_path / "logs" / "ik_node.log").read_text()

    sc, _ctl, series, _ = replay_offline(str(bag), str(scenario), controller)
    offline = {int(ns): p for ns, p in zip(series["stamp_ns"], series["pressure_cmd"])}
    matched, skipped, _dp = _align_pressures(out, sc)
    pose_matched, _, _ = _align_pressures(pose_out, sc)
    assert skipped == 0 and len(matched) == len(offline) == len(pose_matched)
    to_offline = max(float(np.abs(c - offline[k]).max()) for k, c in matched)
    to_pose = max(float(np.abs(c - p).max()) for (k, c), (kp, p) in zip(matched, pose_matched))
    assert [k for k, _ in matched] == [k for k, _ in pose_matched]
    print(f"transform mocap, lockstep {controller}: vs offline {to_offline:.3g} Pa, vs the "
          f"PoseStamped replay {to_pose:.3g} Pa")
    assert to_offline < PRESSURE_TOL and to_pose < PRESSURE_TOL
