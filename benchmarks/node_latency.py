"""Latency and load of the node graph in real time, real chain against an empty chain of the
same shape: prints figures, asserts nothing.

    python benchmarks/node_latency.py [--scenario FILE] [--duration S] [--controller NAME]
                                      [--container] [--rate HZ] [--chains real,empty]
                                      [--rounds N] [--no-host-stalls]

Runs the real-time simulated graph twice in one sitting, on a private ROS_DOMAIN_ID, with the
same plant, duration and process layout:

* ``real``: sim_plant_node (real-time mode), reference_node, ik_node, observer_node,
  controller_node and pressure_node (with ``--container`` the four chain nodes in one
  ``chain_container`` process);
* ``empty``: the same plant and reference_node, with ``demo_echo_node --relay`` nodes in
  place of the four chain nodes (``demo_echo_node.empty_chain_params``): the same topics,
  message types, QoS and triggers, one message of the same size per output and no
  mathematics, as four processes or (``--container``) one. It is the floor of the graph
  (DDS, rclpy, the shared node layer, the plant), so ``real - empty`` is the chain's own cost
  measured side by side instead of an absolute time on a noisy host.

With ``--rounds N`` each chain runs N windows, alternating which one goes first (real,
empty, empty, real, ...), and the figures pool the windows. After each start the probe
compares the graph (every topic's publishers and subscriptions with type, reliability and
durability, node names aside) of the two chains and prints whether they match.

This process listens to every segment's mocap and to /soft_arm/pressure_command. A frame
(the last segment's pose) is *complete* when every segment's pose of its stamp arrived here
too; one with a body dropped by the emulated mocap gets no answer by design (ik_node skips
it) and is counted apart. A frame is *answered* by the first pressure command after it and
before the next frame; its latency is that command's arrival time minus the frame's header
stamp (both on the system clock: the plant stamps with the wall clock in real-time mode), the
chain's own share is the time from the frame's arrival here to the command. A *missed tick*
is a complete frame with no answer before the next frame; the unanswered fraction is missed /
complete frames. Commands carry no stamp, so an answer that comes after the next frame is a
missed tick and counts as the next frame's answer if it is the first command there: the
latency figures are those of the frames answered in time, the misses are the tail. "Second
commands before the next frame" counts such late answers, "frames never answered" (complete
frames - commands) the frames that got none at all. The mocap rate counts the frames seen
here (a frame whose last body was dropped is not). CPU is user+system time from /proc over
the window, per process and summed over the graph (% of one core); RSS at the window's end.
A command of all zeros is the vent command pressure_node publishes when its input goes stale
(the empty chain's commands are never all zero): it is counted apart, never as an answer.

``--host-stalls`` (default on) runs ``host_stalls.py --method wakeup`` beside the sitting
(pinned real-time threads, about 2 % of a core per CPU here) and says which missed ticks coincide
with a host stall: a stall of >= 2 ms overlapping the span from the unanswered frame's stamp
to the next frame's arrival. The host's steal time (/proc/stat) over each window is printed
too. If a node exits before its window ends (e.g. the plant stopping on a
``SimulationError``), no figures are printed for that chain and the status is 1.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soft_dosmc_ros.core.simulation.scenario import load_scenario  # noqa: E402
from soft_dosmc_ros.nodes import resolve_executable  # noqa: E402
from soft_dosmc_ros.nodes.demo_echo_node import EMPTY_CHAIN, empty_chain_params  # noqa: E402

#: real node -> role printed in the tables (the empty chain's relays take the same roles)
ROLES = {"sim_plant_node": "plant", "reference_node": "reference", "ik_node": "ik",
         "observer_node": "observer", "controller_node": "controller",
         "pressure_node": "pressure", "chain_container": "chain container"}
#: start order: downstream first, the plant last (as before)
SEPARATE = ("pressure_node", "controller_node", "observer_node", "ik_node")
CHAIN_ROLES = {"ik", "observer", "controller", "pressure", "chain container"}
PROBE = "latency_probe"
STALL_MS = 2.0
CHAINS = ("real", "empty")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a running process (nan once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except FileNotFoundError:
        pass
    return float("nan")


def steal_seconds() -> float:
    """Steal time of all CPUs (/proc/stat): time the host ran something else."""
    fields = Path("/proc/stat").read_text().splitlines()[0].split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else float("nan")


# --------------------------------------------------------------------------------------------
# the probe: this process's rclpy node


class Probe:
    """Arrivals of the last segment's mocap frames and of the pressure commands; the other
    segments' stamps tell whether a frame was complete (the emulated mocap drops bodies)."""

    def __init__(self, mocap_topics: list[str]) -> None:
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import qos_profile_sensor_data
        from std_msgs.msg import Float64MultiArray

        rclpy.init()
        self._rclpy = rclpy
        self.node = rclpy.create_node(PROBE)
        self.lock = threading.Lock()
        self.frames: list = []
        self.commands: list = []
        self.vents = 0
        self.seen: list[set] = [set() for _ in mocap_topics[:-1]]
        for i, topic in enumerate(mocap_topics[:-1]):
            self.node.create_subscription(PoseStamped, topic, self._on_other(i),
                                          qos_profile_sensor_data)
        self.node.create_subscription(PoseStamped, mocap_topics[-1], self._on_pose,
                                      qos_profile_sensor_data)
        self.node.create_subscription(Float64MultiArray, "/soft_arm/pressure_command",
                                      self._on_command, 50)
        from soft_dosmc_ros.nodes.common import make_executor

        # the nodes' own executor (EventsExecutor): a probe on 300 to 1500 messages a second
        # must cost the 2-core machine as little as it can
        self.executor = make_executor()
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True, name="probe-spin")
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_other(self, i: int):
        def callback(msg) -> None:
            with self.lock:
                self.seen[i].add(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        return callback

    def _on_pose(self, msg) -> None:
        now = time.time()
        with self.lock:
            self.frames.append((now, msg.header.stamp.sec * 1_000_000_000
                                + msg.header.stamp.nanosec))

    def _on_command(self, msg) -> None:
        now = time.time()
        with self.lock:
            if any(msg.data):
                self.commands.append(now)
            else:
                self.vents += 1

    def reset(self) -> None:
        with self.lock:
            self.frames.clear()
            self.commands.clear()
            self.vents = 0
            for stamps in self.seen:
                stamps.clear()

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """(arrival s, stamp s, complete) of the frames, the arrivals (s) of the commands and
        the number of vent commands since reset."""
        with self.lock:
            recv = np.array([f[0] for f in self.frames], dtype=float)
            ns = [f[1] for f in self.frames]
            complete = np.array([all(n in stamps for stamps in self.seen) for n in ns],
                                dtype=bool)
            return (recv, np.array(ns, dtype=float) * 1e-9, complete, np.array(self.commands),
                    self.vents)

    def count_commands(self) -> int:
        with self.lock:
            return len(self.commands)

    def others(self) -> list[str]:
        """Nodes in the graph other than this probe."""
        return sorted(n for n in self.node.get_node_names() if n != PROBE)

    def graph_signature(self) -> Counter:
        """Every endpoint of every topic but the probe's own, as (topic, pub|sub, type,
        reliability, durability): the shape of the graph without node names."""
        shape: Counter = Counter()
        for topic, _types in self.node.get_topic_names_and_types():
            for role, infos in (("pub", self.node.get_publishers_info_by_topic(topic)),
                                ("sub", self.node.get_subscriptions_info_by_topic(topic))):
                for info in infos:
                    if info.node_name == PROBE:
                        continue
                    qos = info.qos_profile
                    shape[(topic, role, info.topic_type, qos.reliability.name.lower(),
                           qos.durability.name.lower())] += 1
        return shape

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown()


# --------------------------------------------------------------------------------------------
# host stalls beside the sitting


class StallWatch:
    """``host_stalls.py --method wakeup`` in a subprocess, logging each stall's interval."""

    def __init__(self, logs: Path, duration_s: float) -> None:
        self.path = logs / "host_stalls.log"
        self.out = (logs / "host_stalls.out").open("w")
        self.proc = subprocess.Popen(
            [sys.executable, str(ROOT / "benchmarks" / "host_stalls.py"), "--method", "wakeup",
             "--duration", f"{duration_s:.0f}", "--threshold-ms", f"{STALL_MS:g}",
             "--log", str(self.path)], stdout=self.out, stderr=subprocess.STDOUT)

    def header(self) -> str:
        try:
            first = self.path.read_text().splitlines()[0]
        except (FileNotFoundError, IndexError):
            return "not started"
        return first.lstrip("# ")

    def intervals(self) -> np.ndarray:
        """(k, 2) wall-clock [start, end] of every stall logged so far."""
        rows = []
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                parts = line.split()
                if len(parts) == 3 and not line.startswith("#"):
                    rows.append((float(parts[0]), float(parts[1])))
        return np.array(rows).reshape(-1, 2)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.out.close()


# --------------------------------------------------------------------------------------------
# one window of one chain


@dataclass
class Window:
    chain: str
    t0: float = 0.0
    t1: float = 0.0
    recv: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stamps: np.ndarray = field(default_factory=lambda: np.zeros(0))
    complete: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    commands: np.ndarray = field(default_factory=lambda: np.zeros(0))
    vents: int = 0
    cpu: dict = field(default_factory=dict)          # role -> CPU seconds in the window
    rss: dict = field(default_factory=dict)          # role -> MB at the end
    probe_cpu: float = 0.0
    watcher_cpu: float = float("nan")
    steal: float = 0.0
    shape: Counter = field(default_factory=Counter)
    failure: str = ""


def processes(chain: str, container: bool, scenario_file: str, overrides: Path,
              empty_params: Path, viz: bool = False) -> list[tuple[str, list[str]]]:
    """(role, command) of every process of a chain's graph, in start order."""
    real_args = ["--ros-args", "--params-file", scenario_file, "--params-file", str(overrides)]
    relay = resolve_executable("demo_echo_node")
    relay_args = ["--ros-args", "--params-file", str(empty_params)]
    out = [("reference", resolve_executable("reference_node") + real_args)]
    if chain == "real":
        names = ("chain_container",) if container else SEPARATE
        out += [(ROLES[name], resolve_executable(name) + real_args) for name in names]
    elif container:
        relays = [arg for name in EMPTY_CHAIN for arg in ("--relay", name)]
        out.append(("chain container", relay + relays + relay_args))
    else:
        out += [(ROLES[EMPTY_CHAIN[name]], relay + ["--relay", name] + relay_args)
                for name in EMPTY_CHAIN]
    if viz:   # the marker node (issue 15) beside either chain, at its default 30 Hz
        out.append(("shape viz", resolve_executable("shape_viz_node") + real_args))
    out.append(("plant", resolve_executable("sim_plant_node") + real_args))
    return out


def log_tail(path: Path, lines: int = 3) -> str:
    """The node's fatal lines if it logged any, else the last ``lines`` lines of its log."""
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except FileNotFoundError:
        return "    (no log)"
    shown = [line for line in text if "[FATAL]" in line][:lines] or text[-lines:]
    return "\n".join("    " + line[:300] for line in shown)


def run_window(chain: str, index: int, args, probe: Probe, env: dict, logs: Path,
               overrides: Path, empty_params: Path, watcher: Optional[int]) -> Window:
    window = Window(chain)
    procs: dict[str, subprocess.Popen] = {}
    files = []

    def log_path(role: str) -> Path:
        return logs / f"{index}-{chain}.{role.replace(' ', '_')}.log"

    try:
        deadline = time.time() + 15.0
        while probe.others() and time.time() < deadline:   # the previous graph has gone
            time.sleep(0.1)
        for role, cmd in processes(chain, args.container, args.scenario, overrides,
                                   empty_params, viz=args.viz):
            log = log_path(role).open("w")
            files.append(log)
            procs[role] = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                           start_new_session=True)
        probe.reset()
        deadline = time.time() + args.start_timeout
        while time.time() < deadline and probe.count_commands() < 10:
            dead = {r: p.returncode for r, p in procs.items() if p.poll() is not None}
            if dead:
                window.failure = "exited during start-up: " + ", ".join(
                    f"{r} (status {c})\n{log_tail(log_path(r))}" for r, c in dead.items())
                return window
            time.sleep(0.1)
        if probe.count_commands() < 10:
            window.failure = (f"fewer than 10 pressure commands within {args.start_timeout:g} s "
                              f"of the start")
            return window
        time.sleep(args.warmup)
        window.shape = probe.graph_signature()
        probe.reset()
        cpu0 = {r: cpu_seconds(p.pid) for r, p in procs.items()}
        probe0 = time.process_time()
        watcher0 = cpu_seconds(watcher) if watcher else float("nan")
        steal0 = steal_seconds()
        window.t0 = time.time()
        time.sleep(args.duration)
        window.t1 = time.time()
        window.steal = steal_seconds() - steal0
        window.probe_cpu = time.process_time() - probe0
        window.watcher_cpu = (cpu_seconds(watcher) if watcher else float("nan")) - watcher0
        died = {r: p.poll() for r, p in procs.items() if p.poll() is not None}
        # a node that logged a fatal error is on its way out even if it has not exited yet
        # (tear-down takes up to a second): the window saw part of the graph stop
        died.update({r: "fatal error logged, exiting" for r in procs if r not in died
                     and "[FATAL]" in log_path(r).read_text(errors="replace")})
        window.cpu = {r: cpu_seconds(p.pid) - cpu0[r] for r, p in procs.items()}
        window.rss = {r: rss_mb(p.pid) for r, p in procs.items()}
        (window.recv, window.stamps, window.complete, window.commands,
         window.vents) = probe.take()
        if died:
            # figures over a window in which part of the graph was gone would mislead
            window.failure = "exited during the measurement: " + ", ".join(
                f"{r} ({c if isinstance(c, str) else f'status {c}'})\n{log_tail(log_path(r))}"
                for r, c in died.items())
        return window
    finally:
        for p in procs.values():
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for log in files:
            log.close()


# --------------------------------------------------------------------------------------------
# figures


@dataclass
class Figures:
    seconds: float = 0.0
    frames: int = 0
    commands: int = 0
    extra: int = 0                   # commands after a frame's answer, before the next frame
    vents: int = 0                   # all-zero commands: not answers
    latency: list = field(default_factory=list)
    chain: list = field(default_factory=list)
    missed: int = 0
    incomplete: int = 0              # frames with a body dropped by the emulated mocap
    missed_incomplete: int = 0
    missed_in_stall: int = 0
    stalls: int = 0
    longest_stall_ms: float = 0.0
    steal: float = 0.0
    cpu: Counter = field(default_factory=Counter)
    rss: dict = field(default_factory=dict)
    probe_cpu: float = 0.0
    watcher_cpu: float = 0.0


def add_window(fig: Figures, w: Window, stalls: Optional[np.ndarray]) -> None:
    recv, stamps, c = w.recv, w.stamps, w.commands
    fig.seconds += w.t1 - w.t0
    fig.frames += int(np.sum(w.complete))
    fig.commands += len(c)
    fig.vents += w.vents
    first = np.searchsorted(c, recv)                      # first command after each frame
    nxt = np.append(recv[1:], np.inf)
    answered = (first < len(c)) & (c[np.minimum(first, len(c) - 1)] < nxt) if len(c) else \
        np.zeros(len(recv), bool)
    timed = answered & w.complete
    answer = c[first[timed]]
    fig.latency.extend((answer - stamps[timed]) * 1e3)
    fig.chain.extend((answer - recv[timed]) * 1e3)
    fig.extra += len(c) - int(answered.sum()) - int(np.sum(c < (recv[0] if len(recv) else 0)))
    # the last frame's answer may fall after the window: it is not a missed tick. A frame
    # with a body dropped by the emulated mocap has no answer by design (ik_node skips it).
    fig.incomplete += int(np.sum(~w.complete))
    fig.missed_incomplete += int(np.sum(~answered[:-1] & ~w.complete[:-1]))
    unanswered = np.flatnonzero(~answered[:-1] & w.complete[:-1])
    fig.missed += len(unanswered)
    fig.steal += w.steal
    for role, seconds in w.cpu.items():
        fig.cpu[role] += seconds
    fig.rss = {role: max(fig.rss.get(role, 0.0), mb) for role, mb in w.rss.items()}
    fig.probe_cpu += w.probe_cpu
    fig.watcher_cpu += w.watcher_cpu
    if stalls is None:
        return
    inside = stalls[(stalls[:, 1] > w.t0) & (stalls[:, 0] < w.t1)]
    fig.stalls += len(inside)
    if len(inside):
        fig.longest_stall_ms = max(fig.longest_stall_ms,
                                   float(np.max(inside[:, 1] - inside[:, 0])) * 1e3)
    for i in unanswered:
        lo, hi = stamps[i], recv[i + 1]
        if np.any((inside[:, 0] < hi) & (inside[:, 1] > lo)):
            fig.missed_in_stall += 1


def pct(values, q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def shape_difference(a: Counter, b: Counter) -> list[str]:
    lines = []
    for key in sorted(set(a) | set(b)):
        if a[key] != b[key]:
            topic, role, kind, rel, dur = key
            lines.append(f"{topic} {role} {kind} {rel}/{dur}: real {a[key]}, empty {b[key]}")
    return lines


def print_tables(args, scenario, nominal_hz: float, figures: dict, stall_header: str,
                 shapes: dict, loads: tuple) -> None:
    chains = list(figures)
    both = chains == ["real", "empty"] or chains == ["empty", "real"]
    if both:
        chains = ["real", "empty"]
    layout = "one chain process (--container)" if args.container else "separate processes"
    print(f"scenario {scenario.name}, controller {args.controller}, {layout}, "
          f"{args.duration:g} s per chain x {args.rounds} round(s), mocap nominal "
          f"{nominal_hz:g} Hz")
    print(f"host: {os.cpu_count()} cores, load average {loads[0]:.2f} at the start, "
          f"{loads[1]:.2f} at the end; host stalls: {stall_header}")
    head = " | ".join(f"{c} chain" for c in chains) + (" | real - empty" if both else "")
    print(f"| figure | {head} |")
    print("|---" * (len(chains) + 1 + both) + "|")

    def row(label: str, values: dict, fmt, diff: bool = True) -> None:
        cells = [fmt(values[c]) for c in chains]
        if both:
            d = values["real"] - values["empty"] if diff else None
            cells.append("" if d is None or not np.isfinite(d) else fmt(d))
        print(f"| {label} | " + " | ".join(cells) + " |")

    f = figures
    ms = lambda v: f"{v:.2f} ms"          # noqa: E731
    hz = lambda v: f"{v:.1f} Hz"          # noqa: E731
    core = lambda v: f"{v:.1f} % of one core"   # noqa: E731
    row("mocap rate reached", {c: (f[c].frames + f[c].incomplete) / f[c].seconds
                                for c in chains}, hz)
    row("frames (last segment; complete)", {c: f[c].frames for c in chains}, str)
    if any(f[c].incomplete for c in chains):
        row("incomplete frames (a body dropped by the emulated mocap): unanswered",
            {c: f[c].missed_incomplete for c in chains}, str, diff=False)
        row("incomplete frames", {c: f[c].incomplete for c in chains}, str, diff=False)
    row("pressure commands", {c: f[c].commands for c in chains}, str)
    if any(f[c].vents for c in chains):
        row("vent commands (all zeros: pressure_node's watchdog; not answers)",
            {c: f[c].vents for c in chains}, str)
    row("latency mocap stamp -> pressure command, p50",
        {c: pct(f[c].latency, 50) for c in chains}, ms)
    row("latency p99", {c: pct(f[c].latency, 99) for c in chains}, ms)
    row("latency max", {c: max(f[c].latency, default=float("nan")) for c in chains}, ms)
    # The simulated plant stamps a frame with the state's time and publishes it after
    # integrating up to it, so the stamp latency includes the plant's own computation; the
    # time from the frame's arrival here to the command is the chain alone.
    row("chain only: mocap arrival -> pressure command, p50",
        {c: pct(f[c].chain, 50) for c in chains}, ms)
    row("chain only, p99", {c: pct(f[c].chain, 99) for c in chains}, ms)
    row("missed ticks (complete frames with no command)", {c: f[c].missed for c in chains},
        str)
    row("complete frames never answered (frames - commands, net)",
        {c: max(f[c].frames - f[c].commands, 0) for c in chains}, str)
    row("unanswered complete frames",
        {c: f[c].missed / max(f[c].frames, 1) * 100.0 for c in chains},
        lambda v: f"{v:.2f} %")
    if args.host_stalls:
        row(f"missed ticks coinciding with a host stall >= {STALL_MS:g} ms",
            {c: f[c].missed_in_stall for c in chains}, str)
        row("missed ticks outside host stalls",
            {c: f[c].missed - f[c].missed_in_stall for c in chains}, str)
        row(f"host stalls >= {STALL_MS:g} ms in the windows",
            {c: f[c].stalls for c in chains}, str)
        row("longest host stall", {c: f[c].longest_stall_ms for c in chains},
            lambda v: f"{v:.1f} ms", diff=False)
    row("host steal time (/proc/stat, all CPUs)",
        {c: f[c].steal / f[c].seconds * 100.0 for c in chains},
        lambda v: f"{v:.2f} % of one core")
    row("second commands before the next frame (late answers)",
        {c: f[c].extra for c in chains}, str)
    roles = ["plant", "reference"] + [r for r in ("ik", "observer", "controller", "pressure",
                                                  "chain container", "shape viz")
                                      if r in f[chains[0]].cpu]
    for role in roles:
        row(f"CPU {role}", {c: f[c].cpu[role] / f[c].seconds * 100.0 for c in chains}, core)
    row("CPU chain nodes", {c: sum(v for r, v in f[c].cpu.items() if r in CHAIN_ROLES)
                            / f[c].seconds * 100.0 for c in chains}, core)
    row("CPU whole graph", {c: sum(f[c].cpu.values()) / f[c].seconds * 100.0
                            for c in chains}, core)
    row("CPU of this probe", {c: f[c].probe_cpu / f[c].seconds * 100.0 for c in chains}, core)
    if args.host_stalls:
        row("CPU of the stall watcher", {c: f[c].watcher_cpu / f[c].seconds * 100.0
                                         for c in chains}, core)
    row("RSS chain nodes", {c: sum(v for r, v in f[c].rss.items() if r in CHAIN_ROLES)
                            for c in chains}, lambda v: f"{v:.0f} MB")
    row("RSS whole graph", {c: sum(f[c].rss.values()) for c in chains},
        lambda v: f"{v:.0f} MB")
    if both:
        diff = shape_difference(shapes["real"], shapes["empty"])
        if diff:
            print("graph shape: the empty chain differs from the real one:")
            for line in diff:
                print("    " + line)
        else:
            print(f"graph shape: the same {sum(shapes['real'].values())} endpoints (topic, "
                  f"direction, type, reliability, durability) in both chains")


# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default=str(ROOT / "config" / "paper_experiment.yaml"))
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per window")
    parser.add_argument("--controller", default="dosmc")
    parser.add_argument("--warmup", type=float, default=3.0)
    parser.add_argument("--container", action="store_true",
                        help="run ik/observer/controller/pressure in one process (chain_container; "
                             "the empty chain's four relays likewise)")
    parser.add_argument("--rate", type=float, default=None,
                        help="mocap and chain rate, Hz (default: the scenario's; at most 500)")
    parser.add_argument("--chains", default="real,empty",
                        help="comma-separated, of real and empty (default both)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="windows per chain, alternating which chain goes first")
    parser.add_argument("--host-stalls", action=argparse.BooleanOptionalAction, default=True,
                        help="run host_stalls.py --method wakeup alongside (default on)")
    parser.add_argument("--viz", action="store_true",
                        help="also run shape_viz_node (30 Hz markers) and print its CPU")
    parser.add_argument("--start-timeout", type=float, default=120.0,
                        help="longest wait for a graph's first commands, s")
    args = parser.parse_args(argv)
    chains = [c.strip() for c in args.chains.split(",") if c.strip()]
    if not chains or any(c not in CHAINS for c in chains) or len(set(chains)) != len(chains):
        parser.error(f"--chains: expected a comma-separated subset of {','.join(CHAINS)}")
    if args.rounds < 1 or args.duration <= 0.0:
        parser.error("--rounds and --duration must be positive")
    if args.rate is not None and not 1.0 <= args.rate <= 500.0:
        parser.error("--rate: expected 1 to 500 Hz (the real-time plant's limit)")
    scenario = load_scenario(args.scenario)
    args.scenario = str(Path(args.scenario).resolve())
    if scenario.mocap_input.kind != "pose":
        print(f"the empty chain needs PoseStamped mocap; the scenario uses "
              f"{scenario.mocap_input.kind!r}")
        return 1
    mocap_topics = [scenario.mocap_input.topic_for(seg.rigid_body)
                    for seg in scenario.arm.segments]
    nominal_hz = args.rate or float(scenario.plant.mocap.get("rate_hz", scenario.rate_hz))

    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", str(random.randint(150, 200)))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.update(PYTHONUNBUFFERED="1", RCUTILS_LOGGING_BUFFERED_STREAM="0")  # logs read live
    os.environ.update(ROS_DOMAIN_ID=env["ROS_DOMAIN_ID"],
                      ROS_AUTOMATIC_DISCOVERY_RANGE=env["ROS_AUTOMATIC_DISCOVERY_RANGE"])
    logs = Path(tempfile.mkdtemp(prefix="node_latency."))
    # per-node overrides as node-specific params files (a global -p loses to the scenario);
    # the plant outlives the slowest start, so its simulation never ends inside a window
    plant_s = args.start_timeout + args.warmup + args.duration + 10.0
    sections = {"controller_node": {"controller": args.controller},
                "sim_plant_node": {"plant": {"duration_s": float(plant_s)}}}
    if args.rate is not None:
        sections["sim_plant_node"]["plant"]["mocap"] = {"rate_hz": float(args.rate)}
        for name in ("sim_plant_node", "reference_node", *SEPARATE):
            sections.setdefault(name, {})["scenario"] = {"rate_hz": float(args.rate)}
    overrides = logs / "overrides.params.yaml"
    overrides.write_text(yaml.safe_dump({name: {"ros__parameters": params}
                                         for name, params in sections.items()}))
    empty_params = logs / "empty_chain.params.yaml"
    empty_params.write_text(yaml.safe_dump(empty_chain_params(
        mocap_topics, scenario.arm.coordinate_names, scenario.controlled.coordinate_names,
        scenario.arm.A.shape[1]), sort_keys=False))

    order = []
    for r in range(args.rounds):
        order += chains if r % 2 == 0 else chains[::-1]
    stall_watch = None
    if args.host_stalls:
        budget = len(order) * (args.start_timeout + args.warmup + args.duration + 30.0)
        stall_watch = StallWatch(logs, budget)
    loads = [os.getloadavg()[0]]
    probe = Probe(mocap_topics)
    windows: list[Window] = []
    try:
        for i, chain in enumerate(order):
            windows.append(run_window(chain, i, args, probe, env, logs, overrides,
                                      empty_params, stall_watch and stall_watch.proc.pid))
    finally:
        probe.close()
        stalls = stall_watch.intervals() if stall_watch is not None else None
        stall_header = stall_watch.header() if stall_watch is not None else "not measured"
        if stall_watch is not None:
            if not stall_watch.alive():
                stall_header += (f" (the watcher ended before the sitting did, status "
                                 f"{stall_watch.proc.returncode}: stalls after that are "
                                 f"missing; see {stall_watch.out.name})")
            stall_watch.stop()
    loads.append(os.getloadavg()[0])

    failed = {w.chain for w in windows if w.failure}
    for w in windows:
        if w.failure:
            print(f"{w.chain} chain: {w.failure}")
    if failed:
        print(f"no figures for the {' and '.join(sorted(failed))} chain: the graph did not "
              f"survive the run (node logs in {logs})")
    figures, shapes = {}, {}
    for chain in chains:
        if chain in failed:
            continue
        fig = figures[chain] = Figures()
        for w in windows:
            if w.chain == chain:
                add_window(fig, w, stalls)
                shapes.setdefault(chain, w.shape)
    if figures:
        print_tables(args, scenario, nominal_hz, figures, stall_header, shapes, tuple(loads))
    print(f"(node logs in {logs})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
