"""Wall time of the offline replay of a bag (``soft-dosmc replay``): prints figures, asserts
nothing.

    python benchmarks/offline_replay.py [--bag DIR] [--scenario FILE] [--repeat N] [--profile]

Times :func:`soft_dosmc_ros.cli.bag_tools.replay_offline` end to end, reading the MCAP
included (each repeat opens the bag afresh; the OS page cache is warm after the first), and
prints the median and best wall time over the repeats and the real-time factor: the bag's
mocap span divided by the wall time. ``--profile`` prints a cProfile of one more run, sorted
by own time, to see where the time goes.
"""
from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soft_dosmc_ros.cli.bag_tools import replay_offline  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bag", default=str(ROOT / "bags" / "paper_experiment_dosmc"))
    parser.add_argument("--scenario", default=str(ROOT / "config" / "paper_experiment.yaml"))
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}, "
          f"numpy {np.__version__}")
    replay_offline(args.bag, args.scenario)          # warm-up: imports, page cache
    walls = np.empty(args.repeat)
    span = 0.0
    for i in range(args.repeat):
        t0 = time.perf_counter()
        _, _, series, _ = replay_offline(args.bag, args.scenario)
        walls[i] = time.perf_counter() - t0
        elapsed = series["elapsed"]
        span = float(elapsed[-1] - elapsed[0]) if len(elapsed) else 0.0
    median, best = float(np.median(walls)), float(walls.min())
    print(f"| offline replay of {Path(args.bag).name} ({span:.1f} s of mocap, "
          f"{len(series['elapsed'])} frames) | median {median:.3f} s wall, "
          f"{span / median:.1f}x real time (best {best:.3f} s, {span / best:.1f}x) "
          f"| >= 20x |")
    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        replay_offline(args.bag, args.scenario)
        profiler.disable()
        pstats.Stats(profiler).sort_stats("tottime").print_stats(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
