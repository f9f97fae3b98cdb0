"""scripts/run_sim.sh end to end: the whole graph in lockstep against the simulated plant
(exit 0, one log per node, a bag, the ground truth converging to the reference, agreement with
run_closed_loop), Ctrl-C in realtime mode (every node stopped, status 130), usage errors."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import ros_harness

REPO = ros_harness.REPO_ROOT
SCRIPT = REPO / "scripts" / "run_sim.sh"
SCENARIO = REPO / "config" / "paper_experiment.yaml"
GRAPH = ("sim_plant_node", "ik_node", "observer_node", "controller_node", "pressure_node",
         "reference_node")
NS = 1_000_000_000

#: lockstep vs offline, max |q| difference over all ticks (rad). Measured: 1.7e-15 (same
#: float operations; stamps quantised to ns are the only difference), so 1e-9 is loose.
OFFLINE_TOL = 1e-9


@pytest.fixture
def script_env(ros_env):
    env = dict(ros_env)
    env["SDR_PYTHON"] = sys.executable
    env.pop("VIRTUAL_ENV", None)   # resolve from the source tree (nothing is installed here)
    return env


def run_script(args, env, timeout):
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], env=env, cwd=str(REPO),
                          capture_output=True, text=True, timeout=timeout)


def ground_truth(bag_dir):
    from soft_dosmc_ros.bags import open_bag

    rows = {}
    with open_bag(bag_dir) as bag:
        for _raw, msg in bag.decoded("/soft_arm/ground_truth/joint_states"):
            k = round((msg.header.stamp.sec * NS + msg.header.stamp.nanosec) / (NS / 100))
            rows[k] = np.array(msg.position)
    return rows


def test_lockstep_run_converges_and_matches_offline(script_env, tmp_path):
    from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    logs, bag = tmp_path / "logs", tmp_path / "bag"
    result = run_script([SCENARIO, "--lockstep", "--duration", "3", "--log-dir", logs,
                         "--record", bag], script_env, timeout=100)
    assert result.returncode == 0, result.stderr[-4000:]
    for node in GRAPH + ("recorder_node",):
        assert (logs / f"{node}.log").is_file(), node
        assert f"READY {node}" in (logs / f"{node}.log").read_text()
    plant_log = (logs / "sim_plant_node.log").read_text()
    done = re.search(r"SIM DONE t=([\d.]+) s ticks=(\d+).*wall=([\d.]+) s", plant_log)
    assert done and int(done.group(2)) == 300, plant_log[-2000:]
    assert "unanswered" not in plant_log
    print(f"lockstep: 3.0 sim s in {done.group(3)} wall s")
    assert f"logs: {logs}" in result.stderr and f"bag: {bag}" in result.stderr

    sc = load_scenario(SCENARIO)
    offline = run_closed_loop(sc, duration_s=3.0)
    q_off = offline.series["q_full"]
    rows = ground_truth(bag)
    assert len(rows) > 250                    # the recorder may miss the very first samples
    diff = max(np.abs(rows[k] - q_off[k]).max() for k in rows)
    print(f"lockstep vs run_closed_loop: max |dq| = {diff:.3g} rad over {len(rows)} ticks")
    assert diff < OFFLINE_TOL

    # converging toward the reference: seg2 error at the end well below the initial one
    idx = sc.controlled_index
    q_d = sc.reference.at(0.0)[0]
    first, last = min(rows), max(rows)
    e0 = np.linalg.norm(rows[first][idx] - q_d)
    e1 = np.linalg.norm(rows[last][idx] - q_d)
    assert e1 < 0.1 * e0, (e0, e1)


def test_realtime_ctrl_c_stops_every_node(script_env, tmp_path):
    logs = tmp_path / "logs"
    proc = subprocess.Popen(["bash", str(SCRIPT), str(SCENARIO), "--duration", "60",
                             "--log-dir", str(logs)], env=script_env, cwd=str(REPO),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        ros_harness.wait_until(lambda: (logs / "sim_plant_node.log").is_file()
                               and "READY sim_plant_node" in (logs / "sim_plant_node.log").read_text(),
                               60.0, interval=0.1, message="the plant READY")
        time.sleep(1.0)   # let it run a little in realtime
        os.kill(proc.pid, signal.SIGINT)
        _out, err = proc.communicate(timeout=40)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 130, err[-3000:]
    pids = [int(p) for p in re.findall(r"started \w+ \(pid (\d+)", err)]
    assert len(pids) == len(GRAPH)
    for pid in pids:
        assert not os.path.exists(f"/proc/{pid}"), f"pid {pid} still running"
    for node in GRAPH:       # the script stops its nodes with SIGTERM (lib.sh: sdr_stop_all)
        assert "shutdown requested by SIGTERM" in (logs / f"{node}.log").read_text(), node


def _start_realtime(script_env, logs):
    """run_sim.sh in realtime for 60 s, its stderr in a file read while it runs; returns the
    process and name -> pid of every node once the plant is READY."""
    logs.mkdir(parents=True, exist_ok=True)
    err_path = logs.parent / "script.err"
    err = open(err_path, "w")
    # SIGHUP at its default, as in a terminal: a shell started with it ignored (under nohup,
    # by some CI runners) cannot trap it (POSIX), and the hangup test would hang. The child
    # inherits the disposition (no preexec_fn: not safe beside threads)
    hangup = signal.signal(signal.SIGHUP, signal.SIG_DFL)
    try:
        proc = subprocess.Popen(["bash", str(SCRIPT), str(SCENARIO), "--duration", "60",
                                 "--log-dir", str(logs)], env=script_env, cwd=str(REPO),
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    finally:
        signal.signal(signal.SIGHUP, hangup)
    err.close()

    def started():
        return {m[0]: int(m[1]) for m in
                re.findall(r"started (\w+) \(pid (\d+)", err_path.read_text())}

    ros_harness.wait_until(lambda: (logs / "sim_plant_node.log").is_file()
                           and "READY sim_plant_node" in (logs / "sim_plant_node.log").read_text(),
                           60.0, interval=0.1, message="the plant READY")
    pids = started()
    assert set(pids) == set(GRAPH), err_path.read_text()[-2000:]
    return proc, pids, err_path


def test_killed_script_leaves_no_node_running(script_env, tmp_path):
    """SIGKILL of the script (no trap runs): every node still gets SIGTERM, from the kernel
    when its parent dies (SDR_PARENT_PID, prctl PR_SET_PDEATHSIG), and stops cleanly."""
    logs = tmp_path / "logs"
    proc, started, _err = _start_realtime(script_env, logs)
    try:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        gone = ros_harness.wait_until(
            lambda: not [p for p in started.values() if os.path.exists(f"/proc/{p}")
                         and _state(p) != "Z"], 30.0, interval=0.1, message="nodes stopped")
        assert gone
    finally:
        for pid in started.values():
            try:
                os.killpg(pid, signal.SIGKILL)
            except OSError:
                pass
    for node in GRAPH:
        assert "shutdown requested by SIGTERM" in (logs / f"{node}.log").read_text(), node


def _state(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"


def test_hangup_stops_the_graph_with_status_129(script_env, tmp_path):
    logs = tmp_path / "logs"
    proc, started, err_path = _start_realtime(script_env, logs)
    try:
        os.kill(proc.pid, signal.SIGHUP)
        proc.wait(40)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 129, err_path.read_text()[-3000:]
    for pid in started.values():
        assert not os.path.exists(f"/proc/{pid}"), f"pid {pid} still running"


def test_usage_errors(script_env, tmp_path):
    missing = run_script([tmp_path / "nope.yaml"], script_env, timeout=30)
    assert missing.returncode == 2 and "no such file" in missing.stderr
    existing = tmp_path / "bag"
    existing.mkdir()
    refused = run_script([SCENARIO, "--record", existing], script_env, timeout=30)
    assert refused.returncode == 2 and "refuses to overwrite" in refused.stderr
    bad = run_script([SCENARIO, "--duration", "-1"], script_env, timeout=30)
    assert bad.returncode == 2 and "--duration" in bad.stderr
    unknown = run_script([SCENARIO, "--bogus"], script_env, timeout=30)
    assert unknown.returncode == 2 and "unknown option" in unknown.stderr


@pytest.mark.parametrize("controller, container", [("dosmc_nosat", False), ("gc_pid", False),
                                                   ("ismc", False), ("dosmc", True)])
def test_lockstep_graph_equals_offline_for_every_controller(script_env, tmp_path, controller,
                                                            container):
    """The DDS graph runs exactly the core for each law: a lockstep run through every node
    gives the offline trajectory of the same controller (DOSMC is covered above). The same
    with the four chain nodes in one process (--container)."""
    from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    logs, bag = tmp_path / "logs", tmp_path / "bag"
    result = run_script([SCENARIO, "--lockstep", "--duration", "1.5", "--controller",
                         controller, "--log-dir", logs, "--record", bag]
                        + (["--container"] if container else []), script_env, timeout=100)
    assert result.returncode == 0, result.stderr[-4000:]
    log = logs / ("chain_container.log" if container else "controller_node.log")
    assert f"running {controller} on" in log.read_text()
    if container:
        assert not (logs / "ik_node.log").exists()
        assert all(f"READY {n}" in log.read_text() for n in
                   ("pressure_node", "controller_node", "observer_node", "ik_node"))
    assert "unanswered" not in (logs / "sim_plant_node.log").read_text()
    offline = run_closed_loop(load_scenario(SCENARIO), controller, duration_s=1.5)
    rows = ground_truth(bag)
    assert len(rows) > 120
    diff = max(np.abs(rows[k] - offline.series["q_full"][k]).max() for k in rows)
    moved = max(np.abs(r).max() for r in rows.values())
    print(f"{controller}: lockstep vs offline max |dq| = {diff:.3g} rad")
    assert moved > 0.005 and diff < OFFLINE_TOL     # the arm moved: not a trivial match
