"""Latency and load of the node graph in real time: prints figures, asserts nothing.

    python benchmarks/node_latency.py [--scenario FILE] [--duration S] [--controller NAME]
                                      [--container]

Starts sim_plant_node (real-time mode), ik_node, observer_node, controller_node,
pressure_node and reference_node on the scenario (with ``--container`` the four chain nodes
in one ``chain_container`` process), on a private ROS_DOMAIN_ID, and listens in
this process to the mocap of the last segment and to /soft_arm/pressure_command. For each
pressure command, the latency is its arrival time minus the header stamp of the newest mocap
frame received before it (both on the system clock: the plant stamps with the wall clock in
real-time mode); the chain's own share is the arrival time of that frame here to the
command. A *missed tick* is a mocap frame followed by the next one with no pressure command
in between. CPU per node is user+system time from /proc over the measured window. If a node
exits before the window ends (e.g. the plant stopping on a ``SimulationError`` because the
real-time loop lost control of the arm), no figures are printed and the status is 1.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soft_dosmc_ros.core.simulation.scenario import load_scenario  # noqa: E402
from soft_dosmc_ros.nodes import resolve_executable  # noqa: E402

CONTAINER_NODES = ("reference_node", "chain_container", "sim_plant_node")
NODES = ("reference_node", "pressure_node", "controller_node", "observer_node", "ik_node",
         "sim_plant_node")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a running process (nan once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default=str(ROOT / "config" / "paper_experiment.yaml"))
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--controller", default="dosmc")
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--container", action="store_true",
                        help="run ik/observer/controller/pressure in one process (chain_container)")
    args = parser.parse_args(argv)
    scenario = load_scenario(args.scenario)
    last_body = scenario.arm.segments[-1].rigid_body
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(150, 200)))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"],
                      ROS_AUTOMATIC_DISCOVERY_RANGE=env["ROS_AUTOMATIC_DISCOVERY_RANGE"])
    logs = Path(tempfile.mkdtemp(prefix="node_latency."))
    total = args.warmup + args.duration + 5.0
    procs = {}
    nodes = CONTAINER_NODES if args.container else NODES
    # per-node overrides as node-specific params files (a global -p loses to the scenario)
    overrides = {"controller_node": {"controller": args.controller},
                 "sim_plant_node": {"plant": {"duration_s": float(total)}}}
    override_args = {}
    for name, params in overrides.items():
        path = logs / f"{name}.params.yaml"
        path.write_text(yaml.safe_dump({name: {"ros__parameters": params}}))
        override_args[name] = ["--params-file", str(path)]
    override_args["chain_container"] = override_args["controller_node"]
    for name in nodes:
        cmd = (resolve_executable(name) + ["--ros-args", "--params-file", args.scenario]
               + override_args.get(name, []))
        log = (logs / f"{name}.log").open("w")
        procs[name] = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                       start_new_session=True)

    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import qos_profile_sensor_data
    from std_msgs.msg import Float64MultiArray

    rclpy.init()
    node = rclpy.create_node("latency_probe")
    lock = threading.Lock()
    frames, commands = [], []

    def on_pose(msg):
        with lock:
            frames.append((time.time(), msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec))

    def on_command(msg):
        with lock:
            commands.append(time.time())

    node.create_subscription(PoseStamped, f"/vrpn_mocap/{last_body}/pose", on_pose,
                             qos_profile_sensor_data)
    node.create_subscription(Float64MultiArray, "/soft_arm/pressure_command", on_command, 50)
    from rclpy.executors import SingleThreadedExecutor
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        deadline = time.time() + 60.0
        while time.time() < deadline and len(commands) < 10:
            time.sleep(0.1)
        if not commands:
            print(f"no pressure command arrived; node logs in {logs}")
            return 1
        time.sleep(args.warmup)
        with lock:
            frames.clear()
            commands.clear()
        cpu0 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
        t0 = time.time()
        time.sleep(args.duration)
        t1 = time.time()
        died = {n: p.poll() for n, p in procs.items() if p.poll() is not None}
        cpu1 = {n: cpu_seconds(p.pid) for n, p in procs.items()}
        with lock:
            f = np.array(frames)
            c = np.array(commands)
    finally:
        for p in procs.values():
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    if died:
        # figures over a window in which part of the graph was gone would mislead
        for name, code in died.items():
            tail = (logs / f"{name}.log").read_text().strip().splitlines()[-3:]
            print(f"{name} exited with status {code} during the measurement:")
            print("\n".join("    " + line[:300] for line in tail))
        print(f"no figures: the graph did not survive the run (node logs in {logs})")
        return 1
    recv, stamps = f[:, 0], f[:, 1]
    lat, chain = [], []
    for tc in c:
        i = np.searchsorted(recv, tc) - 1
        if i >= 0:
            lat.append(tc - stamps[i])
            chain.append(tc - recv[i])
    lat = np.array(lat) * 1e3
    chain = np.array(chain) * 1e3
    answered = np.searchsorted(c, recv)               # index of first command after frame i
    missed = int(np.sum(answered[1:] == answered[:-1]))
    rate = len(f) / (t1 - t0)
    print(f"scenario {scenario.name}, controller {args.controller}, {args.duration:.0f} s, "
          f"mocap {rate:.1f} Hz ({len(f)} frames), {len(c)} pressure commands")
    print("| figure | value |")
    print("|---|---|")
    print(f"| latency mocap stamp -> pressure command, p50 | {np.percentile(lat, 50):.2f} ms |")
    print(f"| latency p99 | {np.percentile(lat, 99):.2f} ms |")
    print(f"| latency max | {lat.max():.2f} ms |")
    # The simulated plant stamps a frame with the state's time and publishes it after
    # integrating up to it, so the stamp latency includes the plant's own computation; the
    # time from the frame's arrival here to the command is the chain alone.
    print(f"| chain only: mocap arrival -> pressure command, p50 | "
          f"{np.percentile(chain, 50):.2f} ms |")
    print(f"| chain only, p99 | {np.percentile(chain, 99):.2f} ms |")
    print(f"| missed ticks (frames with no command) | {missed} of {len(f)} |")
    for name in nodes:
        share = (cpu1[name] - cpu0[name]) / (t1 - t0) * 100.0
        print(f"| CPU {name} | {share:.1f} % of one core |")
    print(f"(node logs in {logs})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
