"""How long `soft-dosmc render` takes for the stroboscopic PNG of a 16 s run (issue 15).

Prints, for the reference bag of the 16 s experiment (bags/paper_experiment_dosmc, 1600
ground-truth samples): the wall and CPU time of the whole command in a fresh process (what a
user waits for: interpreter, imports, bag, figure), best and median of --runs, and in this
process the split into loading the bag and drawing the figure. Target: <= 5 s wall.

    python benchmarks/render_speed.py [--runs 3]
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "paper_experiment_dosmc"
SCENARIO = REPO / "config" / "paper_experiment.yaml"


def fresh_process(out: Path) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "soft_dosmc_ros.cli.main", "render", str(BAG),
                    "--scenario", str(SCENARIO), "--out", str(out)], check=True,
                   stdout=subprocess.DEVNULL, cwd=REPO)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    print(f"host: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp:
        walls, cpus = [], []
        for k in range(args.runs):
            wall, cpu = fresh_process(Path(tmp) / f"run{k}")
            walls.append(wall)
            cpus.append(cpu)
        print(f"soft-dosmc render (fresh process, strobe.png of the 16 s run): wall best "
              f"{min(walls):.2f} s, median {statistics.median(walls):.2f} s; CPU best "
              f"{min(cpus):.2f} s, median {statistics.median(cpus):.2f} s; target <= 5 s wall: "
              f"{'met' if min(walls) <= 5.0 else 'not met'} (best)")

        from soft_dosmc_ros.cli.render import load_shape_run, plot_strobe
        from soft_dosmc_ros.core.simulation.scenario import load_scenario
        from soft_dosmc_ros.viz.strobe import windows
        arm = load_scenario(SCENARIO).arm
        plot_strobe(Path(tmp) / "warm.png", [load_shape_run(BAG, arm)], arm, [(0.0, 16.0)])
        t0 = time.perf_counter()
        run = load_shape_run(BAG, arm)
        t1 = time.perf_counter()
        plot_strobe(Path(tmp) / "split.png", [run], arm, windows(run.time, run.q_d))
        t2 = time.perf_counter()
        print(f"in one warm process: bag -> shapes {t1 - t0:.2f} s ({len(run.time)} samples), "
              f"figure {t2 - t1:.2f} s")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
