"""VTEM link and device faults against a running vtem_driver_node: prints a table, asserts nothing.

    python benchmarks/vtem_link_faults.py [--repeats N] [--faults a,b] [--timeout-s S]
        [--backoff-initial-s S] [--backoff-max-s S]

Each fault of ``test/vtem_fault_rig.py`` (SIGKILL of the emulator process then a restart on the
same port, SIGSTOP for 1 s, one Modbus exception reply on a read / on a write, slot 2 in error
state, a half-open link for 1 s through a TCP proxy) runs ``--repeats`` times, each on a fresh
node process (real DDS, its own ROS_DOMAIN_ID) fed a 100 Hz command stream of 100 mbar per
chamber. Columns:

* latch: fault -> the node's /diagnostics reports ``disconnected`` or ``latched`` (its stamp);
* vent: fault -> every used setpoint 0 on the emulator that took the fault (from its write log;
  ``gone`` when that emulator was killed - the restarted one powers up at 0);
* reconnect: end of the fault (restarted emulator listening, SIGCONT, link healed; the fault
  itself for the momentary ones) -> link up, regulation re-enabled, still latched;
* only after rearm: no setpoint > 0 reached the emulator between the vent and ``~/rearm``, the
  rearm succeeded and the 100 mbar came back (yes only if so in every repeat);
* p>0 before vent: setpoint writes > 0 the emulator applied after the fault but before the
  vent, summed over the repeats: commands written before a momentary fault took effect (the
  next read or write), or requests a paused emulator had queued and applied after SIGCONT.

Times are best / median over the repeats, in ms. The node runs with its default link settings
(``timeout_s`` 0.2, backoff 0.1 -> 2.0 s) unless given, and ``watchdog_timeout_s`` 0.5.
"""
from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

import ros_harness  # noqa: E402
from vtem_fault_rig import FAULTS, NODE, run_fault  # noqa: E402


def best_median(values) -> str:
    values = [v * 1000.0 for v in values if v is not None]
    if not values:
        return "-"
    return f"{min(values):.0f} / {statistics.median(values):.0f}"


def run_all(faults, repeats: int, node_params: dict, workdir: Path) -> dict:
    results: dict[str, list] = {fault: [] for fault in faults}
    for fault in faults:
        for k in range(repeats):
            lease = ros_harness.allocate_domain(f"vtem_link_faults_{fault}_{k}_{os.getpid()}")
            env = ros_harness.ros_environment(lease.domain_id)
            os.environ.update({key: value for key, value in env.items() if key.startswith("ROS_")})
            os.environ.pop("ROS_LOCALHOST_ONLY", None)
            processes = []

            def start(params, fault=fault, k=k, env=env):
                path = ros_harness.write_params(workdir / f"{fault}_{k}.yaml", params)
                process = ros_harness.NodeProcess(ros_harness.node_command(NODE, path, env=env),
                                                  workdir / f"{fault}_{k}.log", env, name=NODE)
                processes.append(process)
                process.wait_ready(30.0)
                return process

            listener = ros_harness.Listener(f"vtem_link_faults_{os.getpid()}", domain_id=lease.domain_id)
            try:
                run = run_fault(fault, listener, start, node_params=node_params, env=env, timeout=30.0)
                results[fault].append(run)
                print(f"  {fault} #{k + 1}: latch {run.latch_s * 1000:.0f} ms ({run.state}), "
                      f"reconnect {run.reconnect_s * 1000:.0f} ms, rearm {run.rearm_ok}, "
                      f"early {len(run.early)}, p>0 before vent {len(run.stale)}", flush=True)
            except Exception as error:  # noqa: BLE001 - a failed repeat is a row, not a crash
                print(f"  {fault} #{k + 1}: FAILED: {type(error).__name__}: {error}", flush=True)
                results[fault].append(None)
            finally:
                listener.close()
                for process in processes:
                    process.kill()
                lease.release()
    return results


def print_table(results: dict, repeats: int) -> None:
    header = ("fault", "state, reason", "latch ms", "vent ms", "reconnect ms", "only after rearm",
              "p>0 before vent", "ok runs")
    rows = []
    for fault, runs in results.items():
        ok = [r for r in runs if r is not None]
        if not ok:
            rows.append((fault, "-", "-", "-", "-", "no", "-", f"0/{repeats}"))
            continue
        reason = ok[0].reason.split(" at address")[0].split(" (app")[0]
        vents = [r.vent_s for r in ok]
        vent = "gone" if all(v is None for v in vents) else best_median(vents)
        rows.append((fault, f"{ok[0].state}, {reason}", best_median([r.latch_s for r in ok]), vent,
                     best_median([r.reconnect_s for r in ok]),
                     "yes" if all(r.only_after_rearm for r in ok) and len(ok) == len(runs) else "no",
                     str(sum(len(r.stale) for r in ok)), f"{len(ok)}/{repeats}"))
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = " | ".join(h.ljust(w) for h, w in zip(header, widths))
    print(line)
    print("-+-".join("-" * w for w in widths))
    for row in rows:
        print(" | ".join(c.ljust(w) for c, w in zip(row, widths)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--faults", default=",".join(FAULTS))
    parser.add_argument("--timeout-s", type=float, default=0.2, help="vtem.timeout_s of the node")
    parser.add_argument("--backoff-initial-s", type=float, default=0.1)
    parser.add_argument("--backoff-max-s", type=float, default=2.0)
    args = parser.parse_args(argv)
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)   # the in-process emulator's
    faults = [f for f in args.faults.split(",") if f]
    unknown = sorted(set(faults) - set(FAULTS))
    if unknown:
        parser.error(f"--faults: unknown {unknown}; expected some of {list(FAULTS)}")
    node_params = {"timeout_s": args.timeout_s, "reconnect_backoff_initial_s": args.backoff_initial_s,
                   "reconnect_backoff_max_s": args.backoff_max_s}
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; node: "
          f"timeout_s {args.timeout_s}, backoff {args.backoff_initial_s} -> {args.backoff_max_s} s, "
          f"watchdog 0.5 s; {args.repeats} repeat(s)")
    with tempfile.TemporaryDirectory(prefix="vtem_link_faults_") as tmp:
        results = run_all(faults, args.repeats, node_params, Path(tmp))
    print()
    print_table(results, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
