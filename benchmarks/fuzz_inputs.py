"""The input-fuzzing campaign of ``test/test_fuzz_inputs.py`` with many more examples.

For each node (started once, its own ``ROS_DOMAIN_ID``, real DDS), Hypothesis draws
``--examples`` bad messages with ``--seed`` and the campaign (``test/fuzz_campaign.py``)
publishes them interleaved with ``--frames`` valid frames, each sent after the previous one
was answered. Printed per node: the bad messages sent by input and class, the rejects the
node counted on ``/diagnostics`` by reason (against the expected count), the valid frames
answered (%), output violations (non-finite or out of range), callback exceptions and
crashes (the node not alive at the end). Exit status 1 when any node misses a target.

``clock_chain`` (one process, as ``--container``) and ``clock_separate`` (four processes)
fuzz ``/clock`` on the lockstep chain instead (``test/fuzz_clock.py``:
bad clocks by class, each node's counts, ticks answered), ``recorder`` / ``recorder_sim`` the
recorder (``test/fuzz_recorder.py``: per topic what was published, what a raw reader got, what
the recorder counted and what the bag holds).

Run: ``python benchmarks/fuzz_inputs.py --examples 2000 --frames 400 --seed 1``
(``--nodes ik_pose,observer`` for a subset; ``--nodes
clock_chain,clock_separate,recorder,recorder_sim`` for the clock and the recorder).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))
sys.path.insert(0, str(ROOT))

import fuzz_campaign as fc  # noqa: E402
import ros_harness  # noqa: E402

CONFIG = ROOT / "config" / "paper_experiment.yaml"
#: campaign name -> (executable, extra ros args, campaign function, best-effort tolerance)
CAMPAIGNS = {
    "ik_pose": ("ik_node", ["-p", "mocap.input:=pose"],
                lambda *a: fc.ik_campaign(*a, kind="pose"), 0.01),
    "ik_transform": ("ik_node", ["-p", "mocap.input:=transform",
                                 "-p", "topics.mocap_pattern:=/mocap/{rigid_body}/transform"],
                     lambda *a: fc.ik_campaign(*a, kind="transform"), 0.01),
    "observer": ("observer_node", [], fc.observer_campaign, 0.0),
    "controller": ("controller_node", [], fc.controller_campaign, 0.0),
    "pressure": ("pressure_node", [], fc.pressure_campaign, 0.0),
    "sim_plant": ("sim_plant_node", [], fc.plant_campaign, 0.0),
    "shape_viz": ("shape_viz_node", [], fc.shape_viz_campaign, 1.0),   # depth 1: may miss
    "vtem": ("vtem_driver_node", None, None, 0.0),       # needs the emulator: run_vtem
    # /clock on the lockstep chain (ik, observer, controller, pressure in one process)
    "clock_chain": ("chain_container", None, None, 0.0),
    # the same with the four nodes as separate processes (run_sim.sh --lockstep)
    "clock_separate": ("ik_node", None, None, 0.0),
    # recorder_node: wall clock, and use_sim_time with bad clocks between the ticks
    "recorder": ("recorder_node", None, None, 0.0),
    "recorder_sim": ("recorder_node", None, None, 0.0),
}
VTEM_VALVES, VTEM_CEILING_MBAR = [0, 1, 4, 5], 300.0


def run_one(name: str, examples: int, seed: int, frames: int, scenario, workdir: Path):
    import os

    executable, ros_args, campaign, tolerance = CAMPAIGNS[name]
    lease = ros_harness.allocate_domain(f"benchmark_fuzz_{name}_{os.getpid()}")
    env = ros_harness.ros_environment(lease.domain_id)
    os.environ.update({k: v for k, v in env.items() if k.startswith("ROS_")})
    emulator = None
    extra: list = []                            # more processes of the campaign's graph
    if name == "vtem":
        from soft_dosmc_ros.drivers.vtem.emulator import EmulatorServer

        emulator = EmulatorServer("127.0.0.1", 0, time_constant_s=0.02, enable_delay_s=0.05,
                                  max_mbar=2000, rate_hz=200.0).start()
        params = ros_harness.write_params(workdir / "vtem.yaml", {executable: {"ros__parameters": {
            "vtem": {"host": "127.0.0.1", "port": emulator.port, "valves": VTEM_VALVES,
                     "timeout_s": 0.5, "watchdog_timeout_s": 2.0,
                     "max_pressure_mbar": VTEM_CEILING_MBAR,
                     "reconnect_backoff_initial_s": 0.05, "reconnect_backoff_max_s": 0.2}}}})
        cmd = ros_harness.node_command(executable, params, env=env)

        def campaign(listener, proc, _scenario, examples, seed, frames):
            return fc.vtem_campaign(listener, proc, emulator, VTEM_VALVES, VTEM_CEILING_MBAR,
                                    examples, seed, frames)
    elif name in ("clock_chain", "clock_separate"):
        import fuzz_clock

        overlay = ros_harness.write_params(workdir / "lockstep.yaml", fuzz_clock.LOCKSTEP_PARAMS)
        lockstep = ["--params-file", str(overlay)]
        cmd = ros_harness.node_command(executable, CONFIG, lockstep, env=env)
        executable = "ik_node"                  # the container's last READY line
        if name == "clock_separate":
            for node in ("pressure_node", "controller_node", "observer_node"):
                extra.append(ros_harness.NodeProcess(
                    ros_harness.node_command(node, CONFIG, lockstep, env=env),
                    workdir / f"{name}_{node}.log", env, name=node))

        def campaign(listener, proc, scenario, examples, seed, frames):
            return fuzz_clock.chain_campaign(
                listener, lambda: all(p.alive() for p in [proc, *extra]), scenario, examples,
                seed, frames)
    elif name in ("recorder", "recorder_sim"):
        import fuzz_recorder

        sim_time = name == "recorder_sim"
        output = workdir / f"{name}_bag"
        params = ros_harness.write_params(workdir / f"{name}.yaml",
                                          fuzz_recorder.recorder_params(output, sim_time))
        cmd = ros_harness.node_command(executable, params, env=env)

        def campaign(listener, proc, _scenario, examples, seed, frames):
            return fuzz_recorder.recorder_campaign(listener, proc, output, examples, seed,
                                                   frames, sim_time)
    else:
        cmd = ros_harness.node_command(executable, CONFIG, ros_args, env=env)
    proc = ros_harness.NodeProcess(cmd, workdir / f"{name}.log", env, name=executable)
    listener = None
    try:
        for process in [*extra, proc]:
            process.wait_ready(60.0)
        listener = ros_harness.Listener(f"fuzz_bench_{name}", domain_id=lease.domain_id)
        start = time.monotonic()
        result = campaign(listener, proc, scenario, examples, seed, frames)
        result.elapsed_s = time.monotonic() - start
        result.tolerance = tolerance
        if proc.alive():                        # the recorder campaign stops its node itself
            result.exit_code = proc.stop(timeout=15.0)
        elif getattr(result, "exit_code", None) is None:
            result.exit_code = proc.proc.poll()
        for process in extra:                   # the worst exit status of the graph
            code = process.stop(timeout=15.0) if process.alive() else process.proc.poll()
            result.exit_code = result.exit_code or code
        return result
    finally:
        if listener is not None:
            listener.close()
        for process in [proc, *extra]:
            process.kill()
        if emulator is not None:
            emulator.stop()
        lease.release()


def _head(title: str, result, bad: str, valid: str, by: str, width: int = 40) -> None:
    """The heading of a campaign's report and its table of what was sent by class."""
    print(f"\n== {title}: {sum(result.sent.values())} {bad}, {result.frames} {valid}, "
          f"{result.elapsed_s:.1f} s")
    print(f"  sent by {by}")
    for key, n in sorted(result.sent.items()):
        print(f"    {key:<{width}} {n:6d}")


def report(name: str, result) -> bool:
    _head(f"{name} ({result.node})", result, "bad messages", "valid frames", "input:class")
    print("  rejects counted on /diagnostics (expected)")
    keys = sorted(set(result.expected) | set(result.counted))
    for key in keys:
        print(f"    {key:<52} {int(result.counted.get(key, 0)):6d} ({result.expected.get(key, 0)})")
    tolerated = sum(result.sent.values()) - sum(result.expected.values())
    print(f"  tolerated by design (acted on, not a reject): {tolerated}")
    missing = result.missing_counts(result.tolerance)
    exceptions = result.diagnostics.get("callback_exceptions", "?")
    crashed = 0 if result.alive and result.exit_code == 0 else 1
    print(f"  valid frames answered: {result.answered}/{result.frames} "
          f"({100.0 * result.answered_ratio:.2f} %)")
    print(f"  output violations: {len(result.violations)}"
          + (f" e.g. {result.violations[0]}" if result.violations else ""))
    if result.node == "sim_plant_node":
        print(f"  commands the plant's reader never took (KEEP_LAST 10 overflow, from its own "
              f"count): {result.undelivered}")
    print(f"  count mismatches: {len(missing)}" + (f" {missing}" if missing else ""))
    print(f"  callback exceptions: {exceptions}; crashes: {crashed} (exit {result.exit_code})")
    return (not missing and not result.violations and result.answered_ratio >= 0.99
            and exceptions == "0" and not crashed)


def report_clock(name: str, result) -> bool:
    where = "one process" if name == "clock_chain" else "four processes"
    _head(f"{name} (ik, observer, controller, pressure in {where}, use_sim_time)", result,
          "bad clocks", "valid ticks", "class")
    print("  per node: negative clocks counted (rejects.clock.negative_time), other rejects, "
          "callback exceptions, time restarts")
    for node, values in result.diagnostics.items():
        other = {k: v for k, v in values.items()
                 if k.startswith("rejects.") and k != "rejects.clock.negative_time"}
        print(f"    {node:<16} {values.get('rejects.clock.negative_time', '0'):>6} "
              f"{other or 'none'!s:>8} {values.get('callback_exceptions', '?'):>4} "
              f"{values.get('time_restarts', '?'):>4}")
    print(f"  valid ticks answered: {result.answered}/{result.frames} "
          f"({100.0 * result.answered_ratio:.2f} %)")
    print(f"  output violations: {len(result.violations)}"
          + (f" e.g. {result.violations[0]}" if result.violations else ""))
    crashed = 0 if result.alive and result.exit_code == 0 else 1
    print(f"  crashes: {crashed} (exit {result.exit_code})")
    problems = result.problems()
    print(f"  problems: {problems or 'none'}")
    return not problems and not crashed


def report_recorder(name: str, result) -> bool:
    _head(f"{name} (recorder_node)", result, "bad messages", "valid rounds", "topic:class", 46)
    print("  per topic: published, received by the test's raw reader, counted by the recorder, "
          "in the bag (bag-info)")
    for topic, sent in sorted(result.published.items()):
        print(f"    {topic:<30} {len(sent):6d} {len(result.wire.get(topic, [])):6d} "
              f"{result.counted.get(topic, -1):6d} {result.bag_counts.get(topic, -1):6d}")
    print(f"  valid joint states in the bag: {result.answered}/{result.frames}; bag files: "
          f"{result.files}; waits for the recorder's queue: {result.paced}; recorder exit "
          f"{result.exit_code}")
    same = "none (bytes equal to the wire's, floats to the published bits)"
    print(f"  problems: {result.problems or same}")
    return not result.problems and result.answered == result.frames


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=1000, help="bad messages per node")
    parser.add_argument("--frames", type=int, default=200, help="valid frames per node")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--nodes", default=",".join(CAMPAIGNS),
                        help="comma-separated subset of " + ", ".join(CAMPAIGNS))
    args = parser.parse_args(argv)
    names = [n for n in args.nodes.split(",") if n]
    unknown = [n for n in names if n not in CAMPAIGNS]
    if unknown:
        parser.error(f"--nodes: unknown {unknown}; expected some of {list(CAMPAIGNS)}")
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    scenario = load_scenario(CONFIG)
    print(f"fuzz_inputs: --examples {args.examples} --frames {args.frames} --seed {args.seed}")
    ok = True
    with tempfile.TemporaryDirectory(prefix="fuzz_inputs_") as tmp:
        for name in names:
            result = run_one(name, args.examples, args.seed, args.frames, scenario, Path(tmp))
            if name in ("clock_chain", "clock_separate"):
                ok = report_clock(name, result) and ok
            elif name in ("recorder", "recorder_sim"):
                ok = report_recorder(name, result) and ok
            else:
                ok = report(name, result) and ok
    print("\nall targets met" if ok else "\nTARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
