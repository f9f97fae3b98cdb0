"""Wall time of ``soft-dosmc identify`` on a 60 s, 100 Hz excitation bag (issue 16: <= 10 s).

Records the bag once (``record-sim --kind excitation --duration 60`` of
config/paper_experiment.yaml, into a temporary directory), runs the command once to load the
compiled kernels, then times ``--repeats`` runs in this process (bag reading, IK of every
frame, smoothing, fits, the open-loop predictions, the overlay, the report and the figure)
and prints the best and the median.

    python benchmarks/identify_speed.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soft_dosmc_ros.cli.main import main  # noqa: E402

SCENARIO = str(ROOT / "config" / "paper_experiment.yaml")


def run(bag: Path, out: Path) -> float:
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        code = main(["identify", str(bag), "--scenario", SCENARIO, "--out", str(out),
                     "--overwrite"])
    wall = time.perf_counter() - t0
    if code != 0:
        raise SystemExit(f"identify failed with exit status {code}")
    return wall


def main_() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--duration", type=float, default=60.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "excitation"
        with contextlib.redirect_stdout(io.StringIO()):
            main(["record-sim", "--scenario", SCENARIO, "--kind", "excitation", "--duration",
                  str(args.duration), "--out", str(bag)])
        first = run(bag, Path(tmp) / "warm")
        walls = [run(bag, Path(tmp) / f"run{i}") for i in range(args.repeats)]
    print(f"identify, {args.duration:g} s bag at 100 Hz ({int(args.duration * 100)} frames): "
          f"first run {first:.2f} s (kernels from the cache), best {min(walls):.2f} s, "
          f"median {statistics.median(walls):.2f} s over {len(walls)} runs")
    return 0


if __name__ == "__main__":
    sys.exit(main_())
