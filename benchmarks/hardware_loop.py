"""The emulated hardware loop in real time, chain as four processes and as one: prints
figures, asserts nothing.

    python benchmarks/hardware_loop.py [--scenario FILE] [--duration S] [--modes separate,container]

Runs ``scripts/run_hardware.sh SCENARIO --emulate --record DIR`` (VTEM emulator on loopback,
the driver, the simulated arm driven by the emulator's pressures, the recorder, the chain)
once per mode, sequentially, each on its own ROS_DOMAIN_ID, and reads the bag as the
emulated-hardware test does: the rate of ``/soft_arm/joint_states`` (control ticks per
second; mocap is 100 Hz) and the mean |q - q_d| 6 to 9 s after the last reference step.
The machine's load matters: compare the modes within one run of this script.
"""
from __future__ import annotations

import argparse
import os
import random
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soft_dosmc_ros.cli.bag_tools import load_run_from_bag  # noqa: E402


def run_mode(mode: str, scenario: Path, duration: float, workdir: Path) -> dict:
    bag, logs = workdir / f"{mode}_bag", workdir / f"{mode}_logs"
    env = dict(os.environ, ROS_DOMAIN_ID=str(random.randint(150, 200)),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    cmd = ["bash", str(ROOT / "scripts" / "run_hardware.sh"), str(scenario), "--emulate",
           "--duration", str(duration), "--record", str(bag), "--log-dir", str(logs)]
    if mode == "container":
        cmd.append("--container")
    done = subprocess.run(cmd, env=env, cwd=str(ROOT), capture_output=True, text=True,
                          timeout=duration + 180)
    if done.returncode != 0:
        return {"error": f"exit {done.returncode}: {done.stderr.strip().splitlines()[-1:]}"}
    run = load_run_from_bag(str(bag), str(scenario))
    t, q, q_d = run["series"]["time"], run["series"]["q"], run["series"]["q_d"]
    out = {"rate_hz": len(t) / (t[-1] - t[0]) if len(t) > 1 else 0.0}
    if run["steps"]:
        window = (t > run["steps"][-1] + 6.0) & (t < run["steps"][-1] + 9.0)
        out["ticks"] = int(window.sum())
        out["mean_error"] = float(np.abs(q[window] - q_d[window]).mean()) if window.any() else None
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", type=Path, default=ROOT / "config" / "paper_experiment.yaml")
    parser.add_argument("--duration", type=float, default=22.0)
    parser.add_argument("--modes", default="separate,container")
    args = parser.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    print()
    print("| chain | control ticks per second | ticks 6-9 s after the step | mean abs(q - q_d) |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="hardware_loop.") as tmp:
        for mode in args.modes.split(","):
            r = run_mode(mode, args.scenario.resolve(), args.duration, Path(tmp))
            if "error" in r:
                print(f"| {mode} | failed: {r['error']} | | |")
                continue
            err = "n/a" if r.get("mean_error") is None else f"{r['mean_error']:.3f}"
            print(f"| {mode} | {r['rate_hz']:.1f} | {r.get('ticks', 'n/a')} | {err} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
