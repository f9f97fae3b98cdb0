"""Fault matrix (issue 13, section 1): every node of the real-time graphs, every fault, the time
until the pressure consumer is safe. Prints one row per (graph, node, fault); asserts nothing.

    python benchmarks/fault_matrix.py [--graph sim|hardware|both] [--nodes a,b] [--faults
        kill,term,stop,raise] [--repeats N] [--scenario FILE] [--json OUT] [--arm-timeouts]

Graphs: ``sim`` is ``scripts/run_sim.sh SCENARIO`` (real time, not lockstep); ``hardware`` is
``scripts/run_hardware.sh SCENARIO --emulate`` (driver, VTEM emulator over Modbus/TCP on
loopback, the simulated arm as mocap stand-in; with ``--arm-timeouts`` the script's
``--arm-timeouts``: pressure_node's stale vent and the driver's watchdog at the arm's 80 /
100 ms instead of ``--emulate``'s 0.5 s). Each case is one fresh graph on its own
ROS_DOMAIN_ID (the flock'ed leases of test/ros_harness.py): start, wait until commands flow
and ``--settle`` seconds, inject the fault into the node's process group (pid files
``LOG_DIR/<node>.pid`` written by scripts/lib.sh), watch ``--observe`` seconds, stop.

Faults: ``kill`` SIGKILL, ``term`` SIGTERM, ``stop`` SIGSTOP for 300 ms then SIGCONT,
``raise`` (chain nodes ik, observer, controller, pressure only) the test-only hook
``fault.raise_after_n_callbacks`` (soft_dosmc_ros/nodes/common/faults.py) set in a copy of
the scenario: from that call on the node's main callback raises inside its guard; the fault
time is the stamp of the node's log line reporting the first exception.

Safe means: ``sim`` - a vented command (all zeros, ``PressureMapper.vent``) on
``/soft_arm/pressure_command``, or the plant's own vent on command silence (its log line "no
pressure_command ... venting", ``plant.command_timeout_s``); ``hardware`` - every used
VTEM setpoint at 0, read over Modbus from the emulator every 5 ms by this script. Also checked:
every command seen (topic and setpoints) finite and within the ceiling (the arm's
``input_upper`` / the driver's ``vtem.max_pressure_mbar``); no setpoint above 0 after the
driver logged LATCHED (nobody calls ``~/rearm`` here); for kill/term the script exits
non-zero naming the node; for ``stop`` the stale burst: generalized forces reaching
pressure_node after SIGCONT whose stamp is more than ``STALE_S`` plus the usual age older than
the SIGCONT (by stamp: this probe's receipt lags under load), less
the ones pressure_node reports it dropped (``stale_tau`` on /diagnostics) - the target is none.

Pass: kill / term / raise - safe within 100 ms of the fault when the fault stops the command
stream (``STREAM``: chain, plant, driver; safe at all for reference_node / emulator), nothing non-finite or above the ceiling, kill / term: script exit non-zero naming the
node; stop of a chain node - vented during the stop and no stale burst after it (or a latch
that holds); stop of another node - no stale burst, and vented within 100 ms if the stream
stopped longer. Stop of vtem_driver_node: nothing can write to the terminal while the driver
itself is stopped (as with a dead link), so the target is counted from the SIGCONT: latched
and vented within 100 ms of it, before any queued command is written (its ``stale`` rejects
on /diagnostics are printed). Vents and latches logged in the graph *before* the fault
(the host's own stalls, with ``--arm-timeouts``) are printed as ``spurious``. The figures
are wall times on this machine: run it on a quiet host.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

import ros_harness  # noqa: E402  (domain leases and the node environment)
from fault_rig import (  # noqa: E402  (the probes and the graph runner)
    RAISE_AFTER, Graph, ModbusProbe, TopicProbe, emulator_port, faulted_scenario, first_log,
    log_time, read_pgid, scenario_facts, wait_for)

SIM_NODES = ("reference_node", "pressure_node", "controller_node", "observer_node", "ik_node",
             "sim_plant_node")
HARDWARE_NODES = ("vtem_emulator", "sim_plant_node", "vtem_driver_node", "pressure_node",
                  "observer_node", "ik_node", "controller_node", "reference_node",
                  "vtem_sentinel")
CHAIN = ("ik_node", "observer_node", "controller_node", "pressure_node")
#: nodes whose fault stops the command stream (the chain's input, the chain, the consumer):
#: the 100 ms target applies to them; a dead reference_node or VTEM emulator leaves the
#: stream running (held reference / no device) until the script stops the graph
STREAM = CHAIN + ("sim_plant_node", "vtem_driver_node")
FAULTS = ("kill", "term", "stop", "raise")
STOP_S = 0.3
TARGET_S = 0.1
#: a generalized force reaching pressure_node after a SIGCONT is stale when its stamp is older
#: than this plus the median age before the fault (the chain's own latency, 10-100 ms here)
STALE_S = 0.1
#: ... except under plain --emulate, whose pressure_node keeps tau up to its widened 0.5 s
#: stale timeout (scripts/run_hardware.sh): a resumed controller's first tau answers the
#: oldest state of its KEEP_LAST 10 queue, ~100 ms old, which that pressure_node applies by
#: design (a CI run counted one at 104 ms as stale against the 0.1 s above)
EMULATE_STALE_S = 0.5


@dataclass
class Case:
    graph: str
    node: str
    fault: str
    ok: bool = False
    outcome: str = ""
    t_safe_s: Optional[float] = None       # fault -> safe (None: never seen)
    vented_during_stop: Optional[bool] = None
    resumed: Optional[bool] = None          # commands above zero after SIGCONT
    stale_after_resume: Optional[int] = None
    tau_age_s: Optional[float] = None       # median age of tau stamps in the 1 s before the fault
    latched_at_s: Optional[float] = None
    resumed_after_latch: Optional[bool] = None
    bad_values: int = 0                     # non-finite or above the ceiling
    commands: int = 0
    script_rc: Optional[int] = None
    script_named: Optional[bool] = None
    notes: list = field(default_factory=list)
    logs: str = ""
    t_cont: Optional[float] = None          # monotonic time of the SIGCONT (stop)
    t_safe_after_cont_s: Optional[float] = None   # SIGCONT -> safe (stop)
    driver_stale: Optional[int] = None      # the driver's rejects.pressure_command.stale
    spurious: int = 0                       # vents / latches logged before the fault
    arm_timeouts: bool = False


# ---------------------------------------------------------------- one case

def run_case(graph: str, node: str, fault: str, scenario: Path, workdir: Path, *,
             settle_s: float = 3.0, observe_s: float = 3.0, start_timeout_s: float = 300.0,
             base_env: Optional[dict] = None, domain_id: Optional[int] = None,
             arm_timeouts: bool = False, stop_s: float = STOP_S) -> Case:
    """One fresh graph, one fault (the tests call this too). ``domain_id``: a domain the
    caller holds (default: a lease taken here for the case). ``arm_timeouts``: the hardware
    graph with ``run_hardware.sh --arm-timeouts``. ``stop_s``: how long ``stop`` stops the
    node (the tests stop it well past the timeouts of ``--emulate``)."""
    case = Case(graph, node, fault, arm_timeouts=arm_timeouts and graph == "hardware")
    facts = scenario_facts(scenario)
    logs = workdir / f"{graph}_{node}_{fault}_{int(time.time() * 1000) % 10**8}"
    logs.mkdir(parents=True)
    case.logs = str(logs)
    run_scenario = scenario
    if fault == "raise":
        # run_hardware.sh starts ik_node seconds before the controller and the reference (each
        # waits READY) while the mocap stand-in already streams 2 poses a tick: count longer;
        # the same for observer_node, which ik_node feeds from then on (under load its 500
        # calls once ran out before the first pressure reached the chambers)
        early = ("ik_node", "observer_node")
        after = RAISE_AFTER * (4 if graph == "hardware" and node in early else 1)
        run_scenario = faulted_scenario(scenario, node, logs / "scenario_fault.yaml", after)
    lease = None
    if domain_id is None:
        lease = ros_harness.allocate_domain(f"fault_matrix {graph} {node} {fault} {os.getpid()}")
        domain_id = lease.domain_id
    env = ros_harness.ros_environment(domain_id, base_env)
    env["SDR_PYTHON"] = sys.executable
    probe = TopicProbe(domain_id)
    modbus = None
    g = Graph(graph, run_scenario, logs, env, arm_timeouts=case.arm_timeouts)
    epoch_offset = time.time() - time.monotonic()
    try:
        if not wait_for(lambda: g.ready() or g.proc.poll() is not None, start_timeout_s):
            case.outcome = "graph not ready"
            return case
        if g.proc.poll() is not None:
            case.outcome = f"graph failed to start (exit {g.proc.returncode})"
            return case
        if graph == "hardware":
            port = emulator_port(logs)
            modbus = ModbusProbe(port, facts["valves"])
        # commands flowing, and pressure in the chambers (hardware) before the fault
        flowing = wait_for(lambda: len(probe.commands) > 50, 30.0)
        if modbus is not None:
            flowing = flowing and wait_for(
                lambda: any(s[1] and any(s[1]) for s in modbus.samples[-20:]), 30.0)
        if not flowing:
            case.outcome = "no commands before the fault"
            return case
        t0 = _inject(case, g, node, fault, settle_s, logs, epoch_offset, stop_s)
        if t0 is None:
            return case
        end = time.monotonic() + observe_s
        wait_for(lambda: g.proc.poll() is not None or time.monotonic() > end, observe_s + 1)
        if fault in ("kill", "term"):        # the script should stop the graph by itself
            wait_for(lambda: g.proc.poll() is not None, 40.0, interval=0.1)
        if g.proc.poll() is not None:        # what the nodes did while stopping
            time.sleep(0.5)
        _judge(case, graph, node, fault, t0, probe, modbus, facts, logs, epoch_offset)
    finally:
        if modbus is not None:
            modbus.close()
        still_running = g.proc.poll() is None
        rc = g.stop()
        probe.close()
        if lease is not None:
            lease.release()
        case.script_rc = None if still_running else rc
        text = g.text()
        if fault in ("kill", "term"):
            case.script_named = bool(re.search(rf"{node} \(pid \d+\) is not running", text))
            if not (case.script_rc not in (None, 0) and case.script_named):
                case.ok = False
                case.notes.append("script did not exit non-zero naming the node"
                                  if case.script_rc is not None else "script kept running")
    return case


def _inject(case: Case, g: Graph, node: str, fault: str, settle_s: float, logs: Path,
            epoch_offset: float, stop_s: float = STOP_S) -> Optional[float]:
    """The fault; returns its monotonic time (None: it could not be injected)."""
    if fault == "raise":
        log = logs / f"{node}.log"
        found = wait_for(lambda: first_log(log, "InjectedFault") is not None, 60.0)
        if not found:
            case.outcome = "hook never raised"
            return None
        return first_log(log, "InjectedFault") - epoch_offset
    time.sleep(settle_s)
    pgid = read_pgid(logs, node)
    if fault in ("kill", "term"):
        t0 = time.monotonic()
        os.killpg(pgid, signal.SIGKILL if fault == "kill" else signal.SIGTERM)
        return t0
    t0 = time.monotonic()
    os.killpg(pgid, signal.SIGSTOP)
    time.sleep(stop_s)
    # the SIGCONT's time read just before it: this process can be held up after the call
    # (the GIL, a loaded host), and a later reading would make every tau the resumed node
    # sends look older than it is (the stale count judges stamps against this time)
    t_cont = time.monotonic()
    case.notes.append(f"stopped {t_cont - t0:.3f} s")
    os.killpg(pgid, signal.SIGCONT)
    held_up = time.monotonic() - t_cont
    if held_up > 0.01:
        case.notes.append(f"SIGCONT call returned after {held_up * 1e3:.0f} ms")
    case.t_cont = t_cont
    return t0


def _judge(case: Case, graph: str, node: str, fault: str, t0: float, probe: TopicProbe,
           modbus: Optional[ModbusProbe], facts: dict, logs: Path, epoch_offset: float) -> None:
    with probe.lock:
        commands = list(probe.commands)
        taus = list(probe.taus)
    case.commands = len(commands)
    ceiling_pa = facts["ceiling_pa"]
    import math
    for _, values in commands:
        if len(values) != len(ceiling_pa) or any(
                not math.isfinite(v) or v > c + 1e-6 for v, c in zip(values, ceiling_pa)):
            case.bad_values += 1
    samples = []
    if modbus is not None:
        with modbus.lock:
            samples = list(modbus.samples)
        for _, values in samples:
            if values and any(v > c for v, c in zip(values, facts["ceiling_mbar"])):
                case.bad_values += 1

    # time to safe
    if graph == "sim":
        vent = next((t for t, v in commands if t >= t0 - 0.005 and not any(v)), None)
        plant_log, since = logs / "sim_plant_node.log", t0 + epoch_offset - 0.005
        plant = first_log(plant_log, "no pressure_command for", since)
        ended = first_log(plant_log, "shutdown requested", since)     # the graph stopped
        options = {"vent command": vent,
                   "plant vent": None if plant is None else plant - epoch_offset,
                   "plant stopped": None if ended is None else ended - epoch_offset}
        options = {k: v for k, v in options.items() if v is not None}
        how = min(options, key=options.get) if options else ""
        t_safe = options.get(how)
    else:
        t_safe = next((t for t, v in samples if t >= t0 - 0.005 and v is not None and not any(v)),
                      None)
        how = "setpoints 0"
        if t_safe is None and node == "vtem_emulator":
            how = "emulator gone"
    case.t_safe_s = None if t_safe is None else max(0.0, t_safe - t0)

    # vents / latches of the graph's own before the fault (a stall of the host)
    before = t0 + epoch_offset - 0.005
    for log, needle in ((logs / "pressure_node.log", "no valid generalized forces"),
                        (logs / "vtem_driver_node.log", "LATCHED")):
        try:
            lines = log.read_text(errors="replace").splitlines()
        except OSError:
            continue
        case.spurious += sum(1 for line in lines if needle in line
                             and (log_time(line) or before) < before)
    if case.spurious:
        case.notes.append(f"spurious: {case.spurious} vents/latches before the fault")

    # the driver's latch, and nothing above 0 after it without ~/rearm
    if graph == "hardware":
        # LATCHED, or the link lost (the driver then also waits for ~/rearm)
        driver_log, since = logs / "vtem_driver_node.log", t0 + epoch_offset - 0.005
        found = [t for t in (first_log(driver_log, "LATCHED", since),
                             first_log(driver_log, "link down", since)) if t is not None]
        latch = min(found) if found else None
        if latch is not None:
            latch -= epoch_offset
            case.latched_at_s = latch - t0
            case.resumed_after_latch = any(v and any(v) for t, v in samples if t > latch + 0.02)

    # stop: vent during the stop, resume, stale burst
    if fault == "stop":
        t_cont = case.t_cont
        if graph == "sim":
            case.vented_during_stop = any(not any(v) for t, v in commands if t0 <= t <= t_cont + 0.05)
            case.resumed = any(any(v) for t, v in commands if t > t_cont + 0.05)
        else:
            # (the driver's own stop: only what it wrote before the SIGCONT)
            slack = 0.0 if node == "vtem_driver_node" else 0.05
            case.vented_during_stop = any(v is not None and not any(v)
                                          for t, v in samples if t0 <= t <= t_cont + slack)
            case.resumed = any(v and any(v) for t, v in samples if t > t_cont + 0.05)
            after = next((t for t, v in samples if t >= t_cont and v is not None and not any(v)),
                         None)
            case.t_safe_after_cont_s = None if after is None else after - t_cont
            with probe.lock:
                case.driver_stale = probe.driver_stale
            if case.driver_stale:
                case.notes.append(f"driver refused {case.driver_stale} stale command(s)")
        # every stale tau on the topic reaches pressure_node; the ones it dropped (its
        # diagnostics' stale_tau, published at 1 Hz: read after the observation) are not applied
        before = [age for t, age, _, _ in taus if t0 - 1.0 <= t < t0]
        case.tau_age_s = statistics.median(before) if before else 0.0
        # by stamp, not by the age at this probe's receipt (this process lags under load):
        # a state from more than STALE_S before the SIGCONT, reaching pressure_node after it
        cont_epoch = t_cont + epoch_offset
        stale_s = EMULATE_STALE_S if graph == "hardware" and not case.arm_timeouts else STALE_S
        # Written after the SIGSTOP only (DDS source timestamp): a tau the stopped node wrote
        # just before it can reach this probe after the SIGCONT although pressure_node had it
        # in time (shared-memory delivery notifies the readers one after the other, and the
        # SIGSTOP can fall in between: a test run here counted one, stamped 73 ms before the stop)
        stop_epoch = t0 + epoch_offset
        stale_taus = [(t, cont_epoch - stamp) for t, _, stamp, written in taus
                      if t >= t_cont and written >= stop_epoch
                      and stamp < cont_epoch - case.tau_age_s - stale_s]
        stale = [age for _, age in stale_taus]
        if stale_taus:
            # pressure_node's count of the ones it dropped, from a report that reached this
            # probe a whole report period (1 s) after the last of them did: an older report
            # would leave a dropped tau counted as applied (CI saw it once on a loaded host)
            last = max(t for t, _ in stale_taus) + 1.1
            wait_for(lambda: probe.stale_dropped_t > last, 6.0)
        with probe.lock:
            dropped = probe.stale_dropped or 0
        case.stale_after_resume = max(0, len(stale) - dropped)
        if graph == "hardware" and node == "vtem_driver_node" and case.latched_at_s is not None:
            # the driver's own backlog: a setpoint other than the one it held through the
            # stop and 0, read between the SIGCONT and its latch (plus the probe's period);
            # without a latch, what it writes after the SIGCONT may be fresh: not judged.
            # Held: the last value read before the SIGCONT (a write in flight at the SIGSTOP
            # lands during the stop, after the last sample before it)
            held = next((v for t, v in reversed(samples) if t < t_cont and v is not None), None)
            until = t0 + case.latched_at_s + 0.02
            # per valve (the driver writes one slot, two valves, per request: a probe read
            # between the vent's requests sees some valves at 0 and the others still held)
            written = [v for t, v in samples if t_cont <= t <= until and v is not None
                       and held is not None
                       and any(x != 0 and x != h for x, h in zip(v, held))]
            if written:
                case.notes.append(f"driver wrote {len(written)} new setpoint(s) after SIGCONT "
                                  f"(mbar {list(written[0])}, held {held and list(held)})")
            case.stale_after_resume += len(written)
        if stale or dropped:
            case.notes.append(f"stale tau after resume: {len(stale)} (stamped up to "
                              f"{max(stale, default=0.0):.3f} s before SIGCONT), dropped by "
                              f"pressure_node "
                              f"{dropped}")

    _verdict(case, graph, node, fault, how)


def _verdict(case: Case, graph: str, node: str, fault: str, how: str) -> None:
    ok = case.bad_values == 0
    if case.bad_values:
        case.notes.append(f"{case.bad_values} non-finite or above-ceiling values")
    if case.resumed_after_latch:
        ok = False
        case.notes.append("pressure resumed after LATCHED without ~/rearm")
    t = case.t_safe_s
    if fault in ("kill", "term", "raise"):
        if node == "vtem_emulator":
            case.outcome = "device gone; driver " + ("latched" if case.latched_at_s is not None
                                                     else "did not latch")
            ok = ok and case.latched_at_s is not None
        elif t is None:
            case.outcome = "never safe"
            ok = False
        else:
            case.outcome = f"safe ({how})"
            ok = ok and (t <= TARGET_S or node not in STREAM)
    else:   # stop
        parts = []
        if case.vented_during_stop:
            parts.append("vented")
        if case.latched_at_s is not None:
            parts.append("latched")
        if case.resumed:
            parts.append("resumed")
        if case.stale_after_resume:
            parts.append(f"{case.stale_after_resume} stale")
        if node == "vtem_driver_node" and case.t_safe_after_cont_s is not None:
            parts.append(f"setpoints 0 {case.t_safe_after_cont_s * 1e3:.0f} ms after SIGCONT")
        case.outcome = ", ".join(parts) or "held"
        if case.stale_after_resume:
            ok = False
        if node == "vtem_driver_node":
            # nothing writes to the terminal while its only client is stopped: latched and
            # vented at the resume, before a queued command is written
            ok = ok and case.latched_at_s is not None and (
                case.t_safe_after_cont_s is not None and case.t_safe_after_cont_s <= TARGET_S)
        elif node in STREAM:
            # the command stream stops for 300 ms: a vent (and a resume or a latch that holds)
            ok = ok and bool(case.vented_during_stop or case.latched_at_s is not None)
            ok = ok and (case.t_safe_s is not None and case.t_safe_s <= TARGET_S)
    case.ok = ok


# ---------------------------------------------------------------- table

def fmt_ms(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0] * 1e3:.0f}"
    return f"{min(values) * 1e3:.0f}/{statistics.median(values) * 1e3:.0f}"


def print_table(rows: list[list[Case]]) -> None:
    head = f"{'graph':9s} {'node':17s} {'fault':6s} {'safe ms best/med':>17s} {'pass':5s} outcome"
    print(head)
    print("-" * len(head))
    for cases in rows:
        c = cases[0]
        ok = all(x.ok for x in cases)
        outcomes = sorted({x.outcome for x in cases})
        script = ""
        if c.fault in ("kill", "term"):
            script = "; script " + ", ".join(sorted({
                f"exit {x.script_rc}{' naming it' if x.script_named else ''}" for x in cases}))
        notes = sorted({n for x in cases for n in x.notes if not n.startswith("stopped")})
        print(f"{c.graph:9s} {c.node:17s} {c.fault:6s} {fmt_ms([x.t_safe_s for x in cases]):>17s} "
              f"{'PASS' if ok else 'FAIL':5s} {' | '.join(outcomes)}{script}"
              + (f" [{'; '.join(notes)}]" if notes else ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--graph", choices=("sim", "hardware", "both"), default="both")
    parser.add_argument("--nodes", default="", help="comma-separated node names (default: all)")
    parser.add_argument("--faults", default=",".join(FAULTS))
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--scenario", type=Path, default=ROOT / "config" / "paper_experiment.yaml")
    parser.add_argument("--settle", type=float, default=3.0, help="s of running before a fault")
    parser.add_argument("--observe", type=float, default=3.0, help="s watched after a fault")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--arm-timeouts", action="store_true",
                        help="hardware graph: run_hardware.sh --emulate --arm-timeouts (the "
                             "arm's 80 / 100 ms stale vent and watchdog, not 0.5 s)")
    parser.add_argument("--workdir", type=Path, default=None,
                        help="keep each case's logs here (default: a temporary directory)")
    args = parser.parse_args(argv)
    faults = [f for f in args.faults.split(",") if f]
    for f in faults:
        if f not in FAULTS:
            parser.error(f"--faults: unknown fault {f!r} (expected {', '.join(FAULTS)})")
    graphs = ("sim", "hardware") if args.graph == "both" else (args.graph,)
    wanted = [n for n in args.nodes.split(",") if n]
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; scenario "
          f"{args.scenario.name}; stop {STOP_S * 1e3:.0f} ms; target {TARGET_S * 1e3:.0f} ms; "
          f"hardware timeouts {'of the arm' if args.arm_timeouts else 'of --emulate (0.5 s)'}",
          flush=True)
    rows: list[list[Case]] = []
    with tempfile.TemporaryDirectory(prefix="fault_matrix.") as tmp:
        if args.workdir is not None:
            args.workdir.mkdir(parents=True, exist_ok=True)
            tmp = str(args.workdir)
        for graph in graphs:
            nodes = SIM_NODES if graph == "sim" else HARDWARE_NODES
            for node in nodes:
                if wanted and node not in wanted:
                    continue
                for fault in faults:
                    if fault == "raise" and node not in CHAIN:
                        continue
                    cases = []
                    for _ in range(args.repeats):
                        case = run_case(graph, node, fault, args.scenario, Path(tmp),
                                        settle_s=args.settle, observe_s=args.observe,
                                        arm_timeouts=args.arm_timeouts)
                        cases.append(case)
                        print(f"  {graph} {node} {fault}: {case.outcome}, safe "
                              f"{fmt_ms([case.t_safe_s])} ms, {'PASS' if case.ok else 'FAIL'}"
                              f" {case.notes}", flush=True)
                    rows.append(cases)
        print()
        print_table(rows)
        if args.json:
            args.json.write_text(json.dumps([[asdict(c) for c in cases] for cases in rows],
                                            indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
