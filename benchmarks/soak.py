"""Soak of the real-time simulated graph with the recorder on: prints a table and writes a
plot, asserts nothing (the exit status says whether the soak's conditions held).

    python benchmarks/soak.py [--scenario FILE] [--duration S] [--layouts separate,container]
                              [--sample-every S] [--warmup S] [--out DIR] [--no-host-stalls]

For each layout (``separate``: the four chain nodes as four processes; ``container``: the same
nodes in one ``chain_container`` process), this runs what a user runs,
``scripts/run_sim.sh SCENARIO --record BAG [--container]`` in real time, on a private
ROS_DOMAIN_ID, for ``--warmup`` + ``--duration`` seconds (default 10 min), and watches it from
outside:

* every process the script started (found as its descendants in /proc) is sampled every
  ``--sample-every`` seconds (default 10): resident memory, open file descriptors, threads;
* this process listens to the mocap and to every reliable topic the recorder records, through
  the probe of ``node_latency.py`` (latency from a frame's stamp to the pressure command that
  answers it, missed ticks = complete frames without an answer) and one counter node;
* ``host_stalls.py --method wakeup`` runs beside it, so missed ticks can be set against the
  host's own stalls;
* after the run, the bag is opened with the package's reader, and for every reliable topic
  the messages the recorder received inside the measurement window are compared with what
  this listener received in the same window (receive times on the same system clock;
  stamped topics by their set of header stamps, the pressure command by count).

Conditions, printed as "held" or "FAILED": resident memory growth after the first minute
<= 2 MB per process (``--growth-mb``), file descriptors and threads the same at the end as at
the first minute, and every reliable topic's bag content equal to what
was published (stamped topics: the same set of stamps; unstamped ones: counts within
``EDGE_TOLERANCE`` messages over the window less 0.5 s at each end); the run is then stopped as a supervisor would, with SIGTERM to
the script, which must exit 143 with no node left running. Figures: ``OUT/soak_<layout>.png`` (memory per process and latency
per minute over time) and ``OUT/soak.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from node_latency import (Figures, Probe, StallWatch, Window, add_window,  # noqa: E402
                          pct)
from soft_dosmc_ros.core.simulation.scenario import load_scenario  # noqa: E402

#: reliable topics compared between the bag and this listener: (topic, stamped)
RELIABLE = (("/soft_arm/joint_states", True), ("/soft_arm/reference", True),
            ("/soft_arm/disturbance_estimate", True), ("/soft_arm/control_input", True),
            ("/soft_arm/generalized_forces", True), ("/soft_arm/pressure_command", False),
            ("/soft_arm/pressure_measured", False),
            ("/soft_arm/ground_truth/joint_states", True))
#: unstamped topics: count difference allowed at the window's two edges
EDGE_TOLERANCE = 3
NODE_NAMES = ("recorder_node", "reference_node", "pressure_node", "controller_node",
              "observer_node", "ik_node", "chain_container", "sim_plant_node")


# --------------------------------------------------------------------------------------------
# the processes of the graph, from /proc


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = defaultdict(list)
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError, IndexError):
            continue
        tree[int(fields[1])].append(int(entry.name))
    return tree


def node_processes(root_pid: int) -> dict[str, int]:
    """node name -> pid of every package node among ``root_pid``'s descendants (a node started
    through ``ros2 run`` or a wrapper is the descendant whose command line names it last)."""
    tree, found, stack = _children(), {}, [root_pid]
    while stack:
        pid = stack.pop()
        stack.extend(tree.get(pid, ()))
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except (FileNotFoundError, ProcessLookupError):
            continue
        words = [os.path.basename(a.decode(errors="replace")) for a in argv[:3]]
        for name in NODE_NAMES:
            if name in words and not any(w in ("bash", "sh") for w in words[:1]):
                found[name] = pid     # deeper descendants overwrite their wrappers
    return found


def sample(pid: int) -> tuple[float, int, int]:
    """(RSS MB, open file descriptors, threads) of a process, NaN/-1 once it is gone."""
    rss, threads = float("nan"), -1
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024.0
            elif line.startswith("Threads:"):
                threads = int(line.split()[1])
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return float("nan"), -1, -1
    return rss, fds, threads


# --------------------------------------------------------------------------------------------
# what this process receives on the reliable topics


class Counter:
    """Receive time (and header stamp) of every message of the reliable topics."""

    def __init__(self) -> None:
        import rclpy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from soft_dosmc_ros.nodes.common import make_executor

        self.node = rclpy.create_node("soak_counter")
        self.lock = threading.Lock()
        self.received: dict[str, list[tuple[float, int]]] = {t: [] for t, _ in RELIABLE}
        for topic, stamped in RELIABLE:
            kind = JointState if stamped else Float64MultiArray
            self.node.create_subscription(kind, topic, self._callback(topic, stamped), 200)
        self.executor = make_executor()
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True, name="soak-counter")
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _callback(self, topic: str, stamped: bool):
        def on_message(msg) -> None:
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec \
                if stamped else 0
            with self.lock:
                self.received[topic].append((time.time(), stamp))
        return on_message

    def reset(self) -> None:
        with self.lock:
            for values in self.received.values():
                values.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()


def compare_bag(bag_path: Path, counter: Counter, t0: float, t1: float) -> list[dict]:
    """Per reliable topic: what the recorder and this listener received inside [t0, t1]."""
    from soft_dosmc_ros.bags import open_bag
    from soft_dosmc_ros.bags.reader import _joint_state_values

    in_bag: dict[str, list[tuple[float, int]]] = {t: [] for t, _ in RELIABLE}
    stamped = dict(RELIABLE)
    with open_bag(bag_path) as bag:
        wanted = [t for t in in_bag if t in bag.topics]
        for message in bag.messages(wanted):
            topic, _type, recv_ns, _pub, data = message
            stamp = 0
            if stamped[topic]:
                values = _joint_state_values(data)
                if values is None:
                    header = bag.decode(message).header
                    stamp = header.stamp.sec * 1_000_000_000 + header.stamp.nanosec
                else:
                    stamp = values[0]
            in_bag[topic].append((recv_ns * 1e-9, stamp))
    rows = []
    with counter.lock:
        heard = {t: list(v) for t, v in counter.received.items()}
    for topic, is_stamped in RELIABLE:
        ours = [s for r, s in heard[topic] if t0 <= r <= t1]
        if is_stamped and ours:
            # the same messages by stamp: every stamp this listener received in the window,
            # against the whole bag (the recorder's receive time, taken by DDS, is earlier
            # than this listener's callback, so a receive-time window would cut differently)
            lo, hi = min(ours), max(ours)
            a = {s for _r, s in in_bag[topic] if lo <= s <= hi}
            b = set(ours)
            row = {"topic": topic, "bag": len(a), "listener": len(b),
                   "missing_in_bag": len(b - a), "extra_in_bag": len(a - b), "equal": a == b}
        else:
            # unstamped: counts inside the window trimmed by 0.5 s at both ends; a few
            # messages straddle each edge by the listener's own callback delay
            lo, hi = t0 + 0.5, t1 - 0.5
            n_bag = sum(1 for r, _s in in_bag[topic] if lo <= r <= hi)
            n_ours = sum(1 for r, _s in heard[topic] if lo <= r <= hi)
            row = {"topic": topic, "bag": n_bag, "listener": n_ours,
                   "missing_in_bag": max(n_ours - n_bag, 0),
                   "extra_in_bag": max(n_bag - n_ours, 0),
                   "equal": abs(n_ours - n_bag) <= EDGE_TOLERANCE}
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------------
# one layout


def run_layout(layout: str, args, probe: Probe, counter: Counter, stalls: StallWatch | None,
               env: dict, out: Path) -> dict:
    logs = out / f"logs_{layout}"
    bag = out / f"bag_{layout}"
    # the plant's own end lies beyond the slowest start: the soak stops the run with SIGTERM
    run_s = args.start_timeout + args.warmup + args.duration + 30.0
    cmd = ["bash", str(ROOT / "scripts" / "run_sim.sh"), args.scenario, "--duration",
           f"{run_s:.1f}", "--record", str(bag), "--log-dir", str(logs)]
    if layout == "container":
        cmd.append("--container")
    script_log = (out / f"run_sim_{layout}.out").open("w")
    script = subprocess.Popen(cmd, env=env, stdout=script_log, stderr=subprocess.STDOUT,
                              start_new_session=True)
    result: dict = {"layout": layout, "command": " ".join(cmd[1:]), "duration": args.duration}
    probe.reset()                     # the previous layout's commands must not count as this
    counter.reset()                   # graph's start
    try:
        deadline = time.time() + args.start_timeout
        while probe.count_commands() < 10 and time.time() < deadline and script.poll() is None:
            time.sleep(0.2)
        if probe.count_commands() < 10:
            result["failure"] = (f"no pressure commands within {args.start_timeout:g} s "
                                 f"(script status {script.poll()}; see {script_log.name})")
            return result
        time.sleep(args.warmup)
        probe.reset()
        counter.reset()
        t0 = time.time()
        pids = node_processes(script.pid)
        if not pids:
            result["failure"] = f"no node process found under the script (pid {script.pid})"
            return result
        samples: dict[str, list[tuple[float, float, int, int]]] = {n: [] for n in pids}
        next_sample = t0
        while time.time() < t0 + args.duration and script.poll() is None:
            if time.time() >= next_sample:
                now = time.time()
                for name, pid in pids.items():
                    samples[name].append((now - t0, *sample(pid)))
                next_sample += args.sample_every
            time.sleep(min(0.5, max(0.0, next_sample - time.time())))
        t1 = time.time()
        for name, pid in pids.items():
            samples[name].append((t1 - t0, *sample(pid)))
        recv, stamps, complete, commands, vents = probe.take()
        result.update(t0=t0, t1=t1, samples=samples)
        if script.poll() is None:
            script.send_signal(signal.SIGTERM)      # what a supervisor does
        try:
            result["script_status"] = script.wait(timeout=60.0)
        except subprocess.TimeoutExpired:
            result["script_status"] = "still running 60 s after SIGTERM"
        result["left_running"] = sorted(n for n, pid in pids.items()
                                        if Path(f"/proc/{pid}").exists())
        # latency per minute, and over the whole window
        minutes, whole = [], Figures()
        intervals = stalls.intervals() if stalls is not None else None
        edges = np.arange(t0, t1 + 1e-9, 60.0)
        if edges[-1] < t1 - 1.0:
            edges = np.append(edges, t1)
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (recv >= lo) & (recv < hi)
            w = Window("real", t0=lo, t1=hi, recv=recv[sel], stamps=stamps[sel],
                       complete=complete[sel],
                       commands=commands[(commands >= lo) & (commands < hi + 0.05)])
            fig = Figures()
            add_window(fig, w, intervals)
            add_window(whole, w, intervals)
            minutes.append({"start_s": lo - t0, "frames": fig.frames, "missed": fig.missed,
                            "missed_in_stall": fig.missed_in_stall, "stalls": fig.stalls,
                            "p50_ms": pct(fig.latency, 50), "p99_ms": pct(fig.latency, 99),
                            "max_ms": max(fig.latency, default=float("nan"))})
        result["minutes"] = minutes
        result["whole"] = {"frames": whole.frames, "missed": whole.missed,
                           "missed_in_stall": whole.missed_in_stall, "stalls": whole.stalls,
                           "vents": int(vents), "p50_ms": pct(whole.latency, 50),
                           "p99_ms": pct(whole.latency, 99),
                           "max_ms": max(whole.latency, default=float("nan"))}
        result["bag"] = compare_bag(bag, counter, t0, t1)
        return result
    finally:
        if script.poll() is None:
            os.killpg(script.pid, signal.SIGTERM)
            try:
                script.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(script.pid, signal.SIGKILL)
                script.wait()
        script_log.close()


def judge(result: dict, growth_mb: float) -> list[str]:
    """The failed conditions of one layout (empty when all held)."""
    failed = []
    if result.get("failure"):
        return [result["failure"]]
    if result.get("script_status") != 128 + signal.SIGTERM:
        failed.append(f"run_sim.sh stopped by SIGTERM exited {result.get('script_status')} "
                      f"(expected {128 + signal.SIGTERM})")
    if result.get("left_running"):
        failed.append("still running after the script's stop: "
                      + ", ".join(result["left_running"]))
    if result["t1"] - result["t0"] < result.get("duration", 0.0) - 1.0:
        failed.append(f"the run ended after {result['t1'] - result['t0']:.0f} s of "
                      f"{result['duration']:g} s")
    for name, rows in result["samples"].items():
        after = [r for r in rows if r[0] >= 60.0 - 1e-6] or rows[-1:]
        first, last = after[0], rows[-1]
        if not np.isfinite(last[1]):
            failed.append(f"{name} was gone before the end")
            continue
        if last[1] - first[1] > growth_mb:
            failed.append(f"{name} grew {last[1] - first[1]:.1f} MB after the first minute")
        if last[2] != first[2]:
            failed.append(f"{name} file descriptors {first[2]} -> {last[2]}")
        if last[3] != first[3]:
            failed.append(f"{name} threads {first[3]} -> {last[3]}")
    for row in result["bag"]:
        if not row["equal"]:
            failed.append(f"bag {row['topic']}: {row['missing_in_bag']} missing, "
                          f"{row['extra_in_bag']} extra")
    return failed


def print_layout(result: dict, growth_mb: float) -> None:
    print(f"\n## {result['layout']}: {result['command']}")
    if result.get("failure"):
        print(f"FAILED: {result['failure']}")
        return
    print(f"measured {result['t1'] - result['t0']:.0f} s; run_sim.sh stopped with SIGTERM, "
          f"exit status {result['script_status']}; nodes left running: "
          f"{', '.join(result['left_running']) or 'none'}")
    print("| process | RSS at 1 min | RSS at end | growth | fds 1 min -> end | "
          "threads 1 min -> end |")
    print("|---|---|---|---|---|---|")
    for name, rows in sorted(result["samples"].items()):
        after = [r for r in rows if r[0] >= 60.0 - 1e-6] or rows[-1:]
        a, b = after[0], rows[-1]
        print(f"| {name} | {a[1]:.1f} MB | {b[1]:.1f} MB | {b[1] - a[1]:+.2f} MB | "
              f"{a[2]} -> {b[2]} | {a[3]} -> {b[3]} |")
    print("| minute | frames | missed ticks | of them in a host stall | host stalls | "
          "p50 | p99 | max |")
    print("|---|---|---|---|---|---|---|---|")
    for i, m in enumerate(result["minutes"]):
        print(f"| {i + 1} | {m['frames']} | {m['missed']} | {m['missed_in_stall']} | "
              f"{m['stalls']} | {m['p50_ms']:.2f} ms | {m['p99_ms']:.2f} ms | "
              f"{m['max_ms']:.2f} ms |")
    w = result["whole"]
    print(f"| all | {w['frames']} | {w['missed']} | {w['missed_in_stall']} | {w['stalls']} | "
          f"{w['p50_ms']:.2f} ms | {w['p99_ms']:.2f} ms | {w['max_ms']:.2f} ms |")
    print("| topic (reliable) | in the bag | received here | missing in bag | extra | equal |")
    print("|---|---|---|---|---|---|")
    for row in result["bag"]:
        print(f"| {row['topic']} | {row['bag']} | {row['listener']} | "
              f"{row['missing_in_bag']} | {row['extra_in_bag']} | "
              f"{'yes' if row['equal'] else 'NO'} |")
    failed = judge(result, growth_mb)
    print("conditions: " + ("held" if not failed else "FAILED: " + "; ".join(failed)))


def plot_layout(result: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (mem, lat) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for name, rows in sorted(result["samples"].items()):
        t = np.array([r[0] for r in rows]) / 60.0
        mem.plot(t, [r[1] for r in rows], marker=".", label=name)
    mem.set_ylabel("resident memory, MB")
    mem.legend(fontsize=7, ncol=2)
    mem.grid(alpha=0.3)
    starts = np.array([m["start_s"] for m in result["minutes"]]) / 60.0 + 0.5
    for key, label in (("p50_ms", "p50"), ("p99_ms", "p99"), ("max_ms", "max")):
        lat.plot(starts, [m[key] for m in result["minutes"]], marker="o", label=label)
    lat.set_ylabel("mocap stamp -> pressure command, ms")
    lat.set_xlabel("minutes into the measurement")
    lat.legend()
    lat.grid(alpha=0.3)
    fig.suptitle(f"soak, {result['layout']}: {result['command']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default=str(ROOT / "config" / "paper_experiment.yaml"))
    parser.add_argument("--duration", type=float, default=600.0,
                        help="measured seconds per layout (default 600)")
    parser.add_argument("--warmup", type=float, default=5.0)
    parser.add_argument("--layouts", default="separate,container")
    parser.add_argument("--sample-every", type=float, default=10.0)
    parser.add_argument("--growth-mb", type=float, default=2.0)
    parser.add_argument("--start-timeout", type=float, default=120.0)
    parser.add_argument("--host-stalls", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--out", default=None, help="directory for bags, logs, plots, json")
    args = parser.parse_args(argv)
    layouts = [s.strip() for s in args.layouts.split(",") if s.strip()]
    if not layouts or any(s not in ("separate", "container") for s in layouts):
        parser.error("--layouts: a comma-separated subset of separate,container")
    if args.duration <= 0 or args.sample_every <= 0:
        parser.error("--duration and --sample-every must be positive")
    scenario = load_scenario(args.scenario)
    args.scenario = str(Path(args.scenario).resolve())
    out = Path(args.out or tempfile.mkdtemp(prefix="soak."))
    out.mkdir(parents=True, exist_ok=True)
    for layout in layouts:
        if (out / f"bag_{layout}").exists():
            parser.error(f"--out: {out / f'bag_{layout}'} exists; give a new directory")
    mocap_topics = [scenario.mocap_input.topic_for(seg.rigid_body)
                    for seg in scenario.arm.segments]

    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(201, 230)))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"],
                      ROS_AUTOMATIC_DISCOVERY_RANGE=env["ROS_AUTOMATIC_DISCOVERY_RANGE"])
    stalls = StallWatch(out, len(layouts) * (args.duration + args.warmup + 200.0)) \
        if args.host_stalls else None
    probe = Probe(mocap_topics)
    counter = Counter()
    results = []
    try:
        for layout in layouts:
            results.append(run_layout(layout, args, probe, counter, stalls, env, out))
    finally:
        counter.close()
        probe.close()
        header = stalls.header() if stalls is not None else "not measured"
        if stalls is not None:
            stalls.stop()
    print(f"soak of {Path(args.scenario).name}: {args.duration:g} s measured per layout after "
          f"{args.warmup:g} s, samples every {args.sample_every:g} s; host stalls: {header}")
    failed = False
    for result in results:
        print_layout(result, args.growth_mb)
        if not result.get("failure"):
            plot_layout(result, out / f"soak_{result['layout']}.png")
        failed |= bool(judge(result, args.growth_mb))
    (out / "soak.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nplots, bags, logs and soak.json in {out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
