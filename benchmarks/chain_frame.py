"""CPU of one mocap frame through the chain's own Python: prints figures, asserts nothing.

    python benchmarks/chain_frame.py [--scenario FILE] [--frames N] [--rounds R]

The four nodes of ``chain_container`` (ik, observer, controller, pressure) are built in this
process exactly as the container builds them (same parameters, in-process delivery between
them), but no executor runs: each frame's reference and mocap poses are handed straight to
the nodes' own subscription callbacks, so one frame costs what the chain's Python costs, the
four callbacks in series, and nothing of DDS (the pressure command still goes out on DDS,
to no subscriber) or of the host's scheduling. ``node_latency.py`` measures the same chain in
the running graph against an empty chain; this is the part of that gap the package's code
controls, measured without the graph's noise, and split by callback (which node costs what).

The poses are the scenario's mocap emulation (no noise) of a slow sine in every coordinate,
stamped with the wall clock as a mocap driver stamps them. Every frame must yield a pressure
command; the script says so if one does not. Rounds alternate nothing: run it on two commits
(a worktree with its own ``NUMBA_CACHE_DIR``) one after the other for a side-by-side pair.
Uses the ROS domain of ``ROS_DOMAIN_ID`` (the nodes create their DDS participants).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "config" / "paper_experiment.yaml"))
    parser.add_argument("--frames", type=int, default=3000, help="timed frames per round")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    import rclpy
    from geometry_msgs.msg import PoseStamped

    from soft_dosmc_ros.core.simulation.mocap import MocapEmulator
    from soft_dosmc_ros.nodes.chain_container import CHAIN
    from soft_dosmc_ros.nodes.common import intra
    from soft_dosmc_ros.nodes.conversions import joint_state, matrix_to_pose, ns_to_stamp

    rclpy.init(args=["--ros-args", "--params-file", args.scenario])
    container = intra.Container()
    with container.building():
        nodes = [node_class() for node_class in CHAIN]
    container.finalize()
    pressure, controller, observer, ik = nodes
    inputs = container._inputs                       # noqa: SLF001 - the benchmark's handle
    mocap_inputs = [item for item in inputs if item.node is ik]
    (reference_input,) = [item for item in inputs if item.node is controller
                          and item.topic == controller.get_parameter("topics.reference").value]

    # each callback's own time: the container runs the downstream ones from the outermost
    # (mocap) delivery, so that one's time is the rest of the frame (ik_node's share)
    spent: dict[str, float] = {}
    for item in inputs:
        if item.node is ik:
            continue
        label = f"{item.node.get_name()} {item.topic}"
        spent[label] = 0.0

        def timed(msg, deliver=item.deliver, label=label):
            start = time.perf_counter()
            deliver(msg)
            spent[label] += time.perf_counter() - start
        item.deliver = timed

    arm = ik.arm
    emulator = MocapEmulator(arm, {})
    names = list(controller.names)
    zeros = np.zeros(len(names))
    last = [0]

    def frames(count: int, start: int):
        out = []
        for k in range(start, start + count):
            q = 0.05 * np.sin(0.02 * k + np.arange(arm.n))
            poses = emulator.capture(0.01 * k, q, None).poses
            msgs = []
            for pose in poses:
                msg = PoseStamped()
                msg.header.frame_id = "world"
                matrix_to_pose(pose, msg.pose)
                msgs.append(msg)
            out.append((joint_state(names, 0, position=zeros, velocity=zeros, effort=zeros),
                        msgs))
        return out

    def run(batch) -> np.ndarray:
        times = np.empty(len(batch))
        for i, (reference, poses) in enumerate(batch):
            stamp_ns = max(time.time_ns(), last[0] + 1)      # a fresh, increasing stamp
            last[0] = stamp_ns
            stamp = ns_to_stamp(stamp_ns)
            reference.header.stamp = stamp
            for msg in poses:
                msg.header.stamp = stamp
            start = time.perf_counter()
            reference_input.deliver(reference)
            for item, msg in zip(mocap_inputs, poses):
                item.deliver(msg)
            times[i] = time.perf_counter() - start
        return times

    run(frames(args.warmup, 0))
    print(f"scenario {Path(args.scenario).stem}, controller {controller.controller}, "
          f"{len(mocap_inputs)} mocap bodies, {args.frames} frames x {args.rounds} rounds "
          f"(after {args.warmup} warm-up frames)")
    print("| round | per frame, p50 | best | p90 | p99 | pressure commands |")
    print("|---|---|---|---|---|---|")
    totals = []
    for key in spent:
        spent[key] = 0.0
    for r in range(args.rounds):
        batch = frames(args.frames, args.warmup + r * args.frames)
        before = pressure.counts["commands"]
        times = run(batch) * 1e6
        totals.append(times)
        commands = pressure.counts["commands"] - before
        flag = "" if commands == len(batch) else f" (MISSING {len(batch) - commands})"
        print(f"| {r + 1} | {np.median(times):.0f} us | {times.min():.0f} us | "
              f"{np.percentile(times, 90):.0f} us | {np.percentile(times, 99):.0f} us | "
              f"{commands}{flag} |")
    every = np.concatenate(totals)
    count = every.size
    print(f"\nper callback, mean over all {count} frames (us per frame):")
    print("| callback (node, input) | us per frame |")
    print("|---|---|")
    for label, total in spent.items():
        print(f"| {label} | {total / count * 1e6:.1f} |")
    rest = every.sum() * 1e-6 - sum(spent.values())
    print(f"| ik_node mocap poses (and the frame's hand-overs) | {rest / count * 1e6:.1f} |")
    print(f"| whole frame, mean | {every.mean():.1f} |")
    rejects = {node.get_name(): node.rejects.values() for node in nodes if node.rejects.values()}
    if rejects:
        print(f"inputs dropped (should be none): {rejects}")
    for node in nodes:
        node.destroy_node()
    container.close()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
