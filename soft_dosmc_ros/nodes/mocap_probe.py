"""Wait until every given mocap topic delivers messages (best effort): exit 0, else exit 3.

    python -m soft_dosmc_ros.nodes.mocap_probe --topics /vrpn_mocap/a/pose,/vrpn_mocap/b/pose
                                               [--type geometry_msgs/msg/PoseStamped]
                                               [--timeout 5] [--frames 5]

``--type``: the message type of every topic (the scenario's ik_node ``mocap.input``); a type
that cannot be imported here is exit 2 with one line.

Used by ``scripts/run_hardware.sh`` so the controller never starts without motion capture.
"""
from __future__ import annotations

import argparse
import sys
import time


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--topics", required=True)
    parser.add_argument("--timeout", type=float, default=5.0)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--type", default="geometry_msgs/msg/PoseStamped")
    args = parser.parse_args(argv)
    topics = [t for t in args.topics.split(",") if t]
    import rclpy
    from rclpy.qos import qos_profile_sensor_data

    from .recorder_node import message_class
    try:
        msg_type = message_class(args.type)
    except (ImportError, AttributeError, ValueError) as error:
        print(f"mocap_probe: message type {args.type} cannot be imported here ({error})")
        return 2
    rclpy.init()
    node = rclpy.create_node("mocap_probe")
    counts = {t: 0 for t in topics}
    for topic in topics:
        node.create_subscription(msg_type, topic,
                                 lambda _m, t=topic: counts.__setitem__(t, counts[t] + 1),
                                 qos_profile_sensor_data)
    deadline = time.monotonic() + args.timeout
    try:
        while time.monotonic() < deadline and min(counts.values()) < args.frames:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    missing = [t for t, c in counts.items() if c < args.frames]
    if missing:
        print(f"mocap_probe: fewer than {args.frames} frames in {args.timeout} s on {missing}")
        return 3
    print(f"mocap_probe: all {len(topics)} topics delivering")
    return 0


if __name__ == "__main__":
    sys.exit(main())
