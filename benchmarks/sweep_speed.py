"""Samples per second of ``soft-dosmc sweep`` on the paper's experiment (16 s, all four
controllers per sample): a local pool of 1 and of 2 workers, and a 2-worker Dask
LocalCluster on loopback. Each figure is the wall time of a whole ``soft-dosmc sweep``
process, worker start-up (spawn, imports, loading the numba cache) included, and of the
cluster's connection for Dask (the cluster itself is started before the clock starts).

    python benchmarks/sweep_speed.py [--samples N]

Issue 12's targets on a 2-core machine: 200 samples x 4 controllers in <= 60 s with the
local pool; 2 workers >= 1.8x one worker; Dask within 15 % of the local pool.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STUDY = """sweep:
  scenario: {scenario}
  samples: {samples}
  seed: 1
  controllers: ["dosmc", "dosmc_nosat", "gc_pid", "ismc"]
  vary:
    sim_plant_node.plant.scale.mass: "rel(0.2)"
    sim_plant_node.plant.scale.stiffness: "rel(0.2)"
    sim_plant_node.plant.regulator.time_constant_s: "uniform(0.03, 0.06)"
"""


def timed(study: Path, out: Path, *engine: str) -> float:
    """Wall time of ``soft-dosmc sweep`` as a user runs it: a process of its own (the pool's
    workers, spawned, inherit a fresh environment; timed in-process, a parent that already ran
    a pool measured its 2 workers no faster than 1)."""
    cmd = [sys.executable, "-m", "soft_dosmc_ros.cli.main", "sweep", "--scenario", str(study),
           "--out", str(out), "--no-progress", *engine]
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=str(ROOT), capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"sweep failed with exit status {done.returncode}: {done.stderr[-2000:]}")
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=12)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        study = tmp / "study.yaml"
        study.write_text(STUDY.format(scenario=ROOT / "config" / "paper_experiment.yaml",
                                      samples=args.samples))
        results = {}
        results["local pool, 1 worker"] = timed(study, tmp / "w1", "--workers", "1")
        results["local pool, 2 workers"] = timed(study, tmp / "w2", "--workers", "2")
        from distributed import LocalCluster
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as cluster:
            results["Dask LocalCluster, 2 workers"] = timed(
                study, tmp / "dask", "--scheduler", cluster.scheduler_address)
    n = args.samples
    print(f"{n} samples x 4 controllers of the 16 s experiment, wall time incl. start-up")
    print("| engine | wall time | samples/s | runs/s | 200 samples at this rate |")
    print("|---|---|---|---|---|")
    for name, wall in results.items():
        print(f"| {name} | {wall:.1f} s | {n / wall:.3f} | {4 * n / wall:.2f} | "
              f"{200 * wall / n:.0f} s |")
    one, two = results["local pool, 1 worker"], results["local pool, 2 workers"]
    dask = results["Dask LocalCluster, 2 workers"]
    print(f"2 workers / 1 worker: {one / two:.2f}x (target >= 1.8x)")
    print(f"Dask / local pool (2 workers): {dask / two:.2f} of the pool's wall time "
          f"(target <= 1.15)")
    print(f"200 samples with the 2-worker pool: {200 * two / n:.0f} s projected (target <= 60 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
