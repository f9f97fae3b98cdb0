"""What a periodic timer costs a node that has nothing else to do: prints figures, asserts
nothing.

    python benchmarks/timer_wakeup.py [--periods 0,0.005,0.001] [--seconds 10]

One rclpy node per period on the executor the package's nodes use (``make_executor``: the
EventsExecutor), a steady-clock timer whose callback does nothing, spun for ``--seconds``;
period 0 is the node without a timer (the executor's own idle cost). Prints the process CPU
(user + system, ``getrusage``) as % of one core and per callback. A wake-up after an idle
sleep costs far more than the callback's Python: this is why pressure_node's watchdog is a
deadline restarted by each input instead of a periodic check (``pressure_node`` module doc).
Uses the ROS domain of ``ROS_DOMAIN_ID``.
"""
from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--periods", default="0,0.005,0.001",
                        help="comma-separated timer periods, s (0: no timer)")
    parser.add_argument("--seconds", type=float, default=10.0)
    args = parser.parse_args()
    periods = [float(p) for p in args.periods.split(",")]

    import rclpy
    from rclpy.node import Node

    from soft_dosmc_ros.nodes.common import make_executor
    from soft_dosmc_ros.nodes.common.qos import _STEADY

    rclpy.init()
    print(f"| timer period | callbacks in {args.seconds:g} s | CPU, % of one core | "
          f"CPU per callback |")
    print("|---|---|---|---|")
    for period in periods:
        node = Node("timer_wakeup")
        calls = [0]

        def callback() -> None:
            calls[0] += 1

        if period > 0.0:
            node.create_timer(period, callback, clock=_STEADY)
        executor = make_executor()
        executor.add_node(node)
        start, used = time.monotonic(), cpu_s()
        while time.monotonic() - start < args.seconds:
            executor.spin_once(timeout_sec=0.1)
        used = cpu_s() - used
        elapsed = time.monotonic() - start
        per = f"{used / calls[0] * 1e6:.0f} us" if calls[0] else "-"
        label = f"{period * 1e3:g} ms" if period > 0.0 else "none"
        print(f"| {label} | {calls[0]} | {used / elapsed * 100:.2f} % | {per} |")
        executor.remove_node(node)
        executor.shutdown()
        node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
