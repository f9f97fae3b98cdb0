"""numba (LLVM, about 100 MB resident per process) stays out of the processes that need no
kernel: the recorder, the bag replay, the reference (it reads the arm's coordinate names from
its specification, not from a model), the VTEM driver and its emulator, started for real,
and the bag-reading commands of ``soft-dosmc`` (bag-info, analyze without a scenario,
compare-runs).

A process that imported numba has llvmlite's shared library mapped (``/proc/PID/maps``); a
chain node, which does need kernels, is the positive control of that check. Each
process's resident memory (VmRSS) is printed, not asserted.
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

import ros_harness

REPO = ros_harness.REPO_ROOT
SCENARIO = REPO / "config" / "paper_experiment.yaml"
BAG = REPO / "bags" / "paper_experiment_dosmc"


def llvm_mapped(pid: int) -> bool:
    """True when the process has llvmlite's LLVM library mapped (numba was imported)."""
    maps = Path(f"/proc/{pid}/maps").read_text()
    return "libllvmlite" in maps


def vm_rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"^VmRSS:\s+(\d+) kB", status, re.M).group(1)) / 1024.0


def test_nodes_without_kernels_never_map_llvm(start_node, ros_env, tmp_path):
    pytest.importorskip("pymodbus")
    emulator_log = tmp_path / "vtem_emulator.log"
    emulator = ros_harness.NodeProcess(
        [sys.executable, "-m", "soft_dosmc_ros.drivers.vtem.emulator", "--port", "0",
         "--time-constant", "0.02"], emulator_log, ros_env, name="vtem_emulator")
    try:
        port = int(emulator.wait_for_log(r"listening on 127\.0\.0\.1:(\d+)", 20.0).group(1))
        driver = start_node("vtem_driver_node", name="vtem_driver_node", params={
            "vtem_driver_node": {"ros__parameters": {"vtem": {
                "host": "127.0.0.1", "port": port, "valves": [0, 1, 4, 5],
                "watchdog_timeout_s": 5.0, "exhaust_s": 0.1}}}})
        recorder = start_node("recorder_node", name="recorder_node", params={
            "recorder_node": {"ros__parameters": {"recorder": {
                "output": str(tmp_path / "bag"), "topics": ["/soft_arm/pressure_command"]}}}})
        replay = start_node("bag_replay_node", name="bag_replay_node", params={
            "bag_replay_node": {"ros__parameters": {"replay": {
                "bag": str(BAG), "min_subscribers": 1, "wait_for_subscribers_s": 60.0}}}})
        reference = start_node("reference_node", name="reference_node", params=SCENARIO)
        controller = start_node("controller_node", name="controller_node", params=SCENARIO)
        without = {"vtem_emulator": emulator, "vtem_driver_node": driver,
                   "recorder_node": recorder, "bag_replay_node": replay,
                   "reference_node": reference}
        for name, process in {**without, "controller_node": controller}.items():
            assert process.alive(), f"{name} died:\n{process.tail()}"
            print(f"{name}: VmRSS {vm_rss_mb(process.proc.pid):.1f} MB, LLVM "
                  f"{'mapped' if llvm_mapped(process.proc.pid) else 'not mapped'}")
        assert llvm_mapped(controller.proc.pid), "positive control: the controller uses kernels"
        loaded = [name for name, process in without.items() if llvm_mapped(process.proc.pid)]
        assert not loaded, f"numba was imported by {loaded}"
    finally:
        emulator.kill()


def test_bag_reading_cli_never_imports_numba(tmp_path):
    """``soft-dosmc bag-info``, ``analyze`` (without a scenario: it only reads the bag) and
    ``compare-runs`` in one process: numba is never imported."""
    import subprocess

    out_dir = tmp_path / "analysis"
    calls = [["bag-info", str(BAG)], ["analyze", str(BAG), "--out", str(out_dir)],
             ["compare-runs", str(out_dir / "metrics.json")]]
    code = ("import sys\n"
            "from soft_dosmc_ros.cli.main import main\n"
            f"codes = [main(argv) for argv in {calls!r}]\n"
            "print('NUMBA', 'numba' in sys.modules, 'EXIT', codes)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(REPO), timeout=300)
    assert "NUMBA False EXIT [0, 0, 0]" in out.stdout, out.stdout[-2000:] + out.stderr[-2000:]
