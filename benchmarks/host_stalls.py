"""How long this machine takes the CPU away from a running process: prints figures, asserts
nothing.

    python benchmarks/host_stalls.py [--duration S] [--threshold-ms T]

A single thread reads ``time.perf_counter()`` in a tight loop and records every gap between
two consecutive reads longer than the threshold (default 2 ms). Nothing in the loop
allocates, sleeps or does I/O, so a gap is time the process was not running: the kernel ran
something else, or, on a virtual machine, the host did not run the virtual CPU. No real-time
figure of the node graph (``node_latency.py``) can have a tail shorter than these stalls: a
node that is not running cannot answer a mocap frame.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np


def measure(duration_s: float, threshold_s: float) -> np.ndarray:
    """Gaps (s) longer than ``threshold_s`` between consecutive clock reads, for ``duration_s``."""
    gaps = []
    clock = time.perf_counter
    last = clock()
    end = last + duration_s
    while last < end:
        now = clock()
        if now - last > threshold_s:
            gaps.append(now - last)
        last = now
    return np.array(gaps)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds to measure")
    parser.add_argument("--threshold-ms", type=float, default=2.0,
                        help="report gaps longer than this")
    args = parser.parse_args(argv)
    if args.duration <= 0.0 or args.threshold_ms <= 0.0:
        parser.error("--duration and --threshold-ms must be positive")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"busy loop for {args.duration:g} s, gaps > {args.threshold_ms:g} ms")
    gaps = measure(args.duration, args.threshold_ms * 1e-3) * 1e3
    lost = gaps.sum() if gaps.size else 0.0
    print("| figure | value |")
    print("|---|---|")
    print(f"| stalls longer than {args.threshold_ms:g} ms | {gaps.size} "
          f"({gaps.size / args.duration:.1f} per second) |")
    for bound in (10.0, 20.0, 50.0):
        print(f"| stalls longer than {bound:g} ms | {int(np.sum(gaps > bound))} |")
    print(f"| longest stall | {gaps.max() if gaps.size else 0.0:.1f} ms |")
    print(f"| time lost in stalls | {lost:.0f} ms of {args.duration * 1e3:.0f} ms "
          f"({lost / (args.duration * 1e3) * 100.0:.2f} %) |")
    # a 100 Hz loop misses a tick when a stall covers a whole period
    print(f"| stalls that would cover a whole 10 ms period | {int(np.sum(gaps >= 10.0))} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
