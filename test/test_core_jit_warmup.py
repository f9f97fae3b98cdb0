"""``soft-dosmc warmup`` in a fresh process: every kernel it reaches compiles in nopython mode
(no object-mode or pure-Python fallback), a second process loads all of them from the cache
and compiles nothing, its report names the kernels the workload never called, and a third
with ``--if-needed`` finds the marker the others left and does nothing.

Cold (an empty cache) the first run compiles the whole core; ``scripts/test.sh`` runs the
warm-up before the suite, so here both runs are normally warm.
"""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REPORT = re.compile(r"^kernels: (\d+) of (\d+) ready: (\d+) compiled now, (\d+) loaded from the "
                    r"cache, (\d+) cached only inside their callers, (\d+) inlined into their callers$", re.M)


def warmup(*args: str, timeout: float = 900.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "soft_dosmc_ros.cli.main", "warmup", *args],
                          capture_output=True, text=True, cwd=str(REPO), timeout=timeout)


def test_warmup_compiles_in_nopython_mode_and_a_second_process_only_loads():
    first = warmup("--quiet")
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    assert "not in nopython mode" not in first.stdout
    ready, total, _compiled, _loaded, _cached, _inlined = map(int, REPORT.search(first.stdout).groups())
    assert total > 0 and ready > 0
    unused = total - ready
    if unused:
        assert f"never called by the warm-up ({unused}): soft_dosmc_ros.core." in first.stdout

    second = warmup("--quiet")
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    ready2, total2, compiled2, loaded2, _, _ = map(int, REPORT.search(second.stdout).groups())
    assert (ready2, total2) == (ready, total)
    assert compiled2 == 0, second.stdout        # everything came from the cache
    assert loaded2 > 0
    assert re.search(r"^warmup took [\d.]+ s", second.stdout, re.M)

    # the marker it left: --if-needed returns without running (or importing) anything
    skipped = warmup("--quiet", "--if-needed")
    assert skipped.returncode == 0 and "already done for these sources" in skipped.stdout
    assert "kernels:" not in skipped.stdout


def test_warmup_of_one_scenario_and_a_missing_file():
    one = warmup(str(REPO / "config" / "paper_experiment.yaml"), "--duration", "0.02")
    assert one.returncode == 0, one.stdout[-3000:] + one.stderr[-3000:]
    assert "paper_experiment: run_closed_loop dosmc (kernel):" in one.stdout
    assert "paper_experiment: run_closed_loop dosmc (python):" in one.stdout
    assert "circle_tracking" not in one.stdout
    missing = warmup(str(REPO / "config" / "no_such.yaml"))
    assert missing.returncode == 1 and "no such scenario file" in missing.stderr


def test_two_lanes_split_the_workload_without_losing_or_repeating_a_step():
    """--jobs 2: every step but the scenario loads runs in exactly one lane (loads in both,
    first, since the other steps read what they loaded), lane 0 runs the fused loop's
    dynamics, then the model steps, then the Python loops; lane 1 the fused loop's
    kinematics, the laws and estimators before the fused loops."""
    from soft_dosmc_ros.cli.warmup import FUSED_DYNAMICS, FUSED_KINEMATICS, lane_steps

    labels = []
    for name in ("a", "b"):
        labels.append(f"{name}: load")
        labels += [f"{name}: {FUSED_DYNAMICS}", f"{name}: {FUSED_KINEMATICS}"]
        for controller in ("dosmc", "gc_pid"):
            labels += [f"{name}: run_closed_loop {controller} (kernel)",
                       f"{name}: run_closed_loop {controller} (python)",
                       f"{name}: {controller} on message arrays"]
        labels.append(f"{name}: Arm API")
    labels.append("velocity estimators")
    steps = [(label, object()) for label in labels]
    lanes = [[label for label, _ in lane_steps(steps, lane)] for lane in (0, 1)]
    loads = ["a: load", "b: load"]
    for lane in lanes:
        assert lane[:2] == loads
    rest = [sorted(lane[2:]) for lane in lanes]
    assert sorted(rest[0] + rest[1]) == sorted(set(labels) - set(loads))
    assert not set(rest[0]) & set(rest[1])
    zero, one = lanes[0][2:], lanes[1][2:]
    assert zero[:4] == [f"a: {FUSED_DYNAMICS}", f"b: {FUSED_DYNAMICS}", "a: Arm API",
                        "b: Arm API"]
    assert all(label.endswith("(python)") for label in zero[4:])
    assert all(label.endswith("(kernel)") for label in one[-4:])
    assert "velocity estimators" in one and "a: dosmc on message arrays" in one
    assert one[0] == f"a: {FUSED_KINEMATICS}"
    # the calls travel with their labels
    calls = dict(steps)
    assert all(call is calls[label] for lane in (0, 1) for label, call in lane_steps(steps, lane))


ONE_VERSION = r'''
import importlib
from soft_dosmc_ros.cli import warmup
from soft_dosmc_ros.core import jit
from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.scenario import load_scenario

warmup.import_core()
scenario = load_scenario("config/paper_experiment.yaml")
warmup._fused_dynamics(scenario)
warmup._fused_kinematics(scenario)
for law in ("dosmc", "gc_pid", "ismc"):
    warmup._law_with_message_arrays(scenario, law)       # what the nodes pass
for law in ("dosmc", "gc_pid", "ismc"):
    run_closed_loop(scenario, law, duration_s=0.05, engine="kernel")
for state in jit.kernel_states():
    module, _, name = state.name.rpartition(".")
    dispatcher = getattr(importlib.import_module(module), name)
    if len(dispatcher.signatures) > 1:
        print("SEVERAL", state.name, [str(s) for s in dispatcher.signatures])
print("CHECKED")
'''


def test_the_nodes_path_and_the_fused_loop_share_one_version_of_every_kernel():
    """The warm-up's steps for the fused loop and the laws on message arrays (what the nodes
    pass), then the fused loop itself: every kernel they reach ends with one compiled
    version. A literal argument between kernels (``True``, ``0``) or a read-only array where
    the other caller passes a writable one would add a version (compiled again, cold), and
    the fused loop's lane would no longer load what the other lane compiled for it."""
    done = subprocess.run([sys.executable, "-c", ONE_VERSION], capture_output=True, text=True,
                          cwd=str(REPO), timeout=900)
    assert done.returncode == 0 and "CHECKED" in done.stdout, done.stdout[-3000:] + done.stderr[-3000:]
    assert "SEVERAL" not in done.stdout, done.stdout
