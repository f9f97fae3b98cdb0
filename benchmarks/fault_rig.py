"""The measuring parts of benchmarks/fault_matrix.py: what it watches and how it runs a graph.

* :class:`TopicProbe` - receipt times of ``/soft_arm/pressure_command`` and of the
  generalized forces (with their stamps' age), and the stale counts pressure_node and the
  VTEM driver report on ``/diagnostics``;
* :class:`ModbusProbe` - the emulator's setpoints read over Modbus/TCP every 5 ms;
* :class:`Graph` - one ``run_sim.sh`` / ``run_hardware.sh --emulate`` run in its own session;
* the scenario's facts (valves, ceilings), the copy of a scenario that arms the test-only
  fault hook, rcutils log-line times, pid files, a polling wait.

No judgement lives here: fault_matrix.py decides what a case's figures mean.
"""
from __future__ import annotations

import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Optional

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

import ros_harness  # noqa: E402  (domain leases and the node environment)

#: a log line of rcutils' default format
LOG_LINE = re.compile(r"^\[(\w+)\] \[(\d+\.\d+)\] \[([^\]]+)\]: (.*)$")
#: main-callback calls before the test-only hook raises (100 Hz: a few seconds after the loop
#: starts)
RAISE_AFTER = 500


# ---------------------------------------------------------------- probes

class TopicProbe:
    """Subscriptions on a test-harness listener node (its own context and spin thread):
    receipt times of pressure commands and generalized forces (with the age of their
    stamps), and pressure_node's stale_tau count from /diagnostics."""

    def __init__(self, domain_id: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray

        from soft_dosmc_ros.nodes.common import CONTROL_QOS

        self.listener = ros_harness.Listener("fault_matrix_probe", domain_id=domain_id)
        self.lock = threading.Lock()
        self.commands: list[tuple[float, tuple]] = []     # (monotonic, values)
        # (monotonic receipt, stamp age s, stamp, DDS source timestamp: when the writer wrote
        # it, epoch s)
        self.taus: list[tuple[float, float, float, float]] = []
        self.stale_dropped: Optional[int] = None          # pressure_node's stale_tau count
        self.stale_dropped_t = float("-inf")               # monotonic receipt of that report
        self.driver_stale: Optional[int] = None           # the driver's stale rejects
        node = self.listener.node
        node.create_subscription(Float64MultiArray, "/soft_arm/pressure_command",
                                 self._on_command, CONTROL_QOS)
        node.create_subscription(JointState, "/soft_arm/generalized_forces", self._on_tau,
                                 CONTROL_QOS)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)

    def _on_command(self, msg) -> None:
        with self.lock:
            self.commands.append((time.monotonic(), tuple(msg.data)))

    def _on_tau(self, msg, info) -> None:
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        written = info["source_timestamp"] * 1e-9
        with self.lock:
            self.taus.append((time.monotonic(), time.time() - stamp, stamp, written))

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            if "pressure_node" in status.name:
                for kv in status.values:
                    if kv.key == "stale_tau":
                        with self.lock:
                            self.stale_dropped = int(kv.value)
                            self.stale_dropped_t = time.monotonic()
            elif "vtem_driver_node" in status.name:
                for kv in status.values:
                    if kv.key == "rejects.pressure_command.stale":
                        with self.lock:
                            self.driver_stale = int(kv.value)

    def close(self) -> None:
        self.listener.close()


class ModbusProbe:
    """Polls the emulator's setpoints (mbar) of ``valves`` over Modbus/TCP every 5 ms."""

    def __init__(self, port: int, valves) -> None:
        from soft_dosmc_ros.drivers.vtem import registers as R
        from soft_dosmc_ros.drivers.vtem.client import VtemClient

        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)   # refused while it is gone
        self.offsets = [R.setpoint_offset(v) for v in valves]
        self.client = VtemClient("127.0.0.1", port, timeout=0.2)
        self.samples: list[tuple[float, Optional[tuple]]] = []   # None: no answer
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        first, last = min(self.offsets), max(self.offsets)
        while not self.stop.is_set():
            try:
                if not self.client.connected:
                    self.client.connect()
                block = self.client.read_output_block(first, last - first + 1)
                values = tuple(block[o - first] for o in self.offsets)
            except Exception:  # noqa: BLE001 - emulator gone or busy: a missing sample
                values = None
                try:
                    self.client.close()
                except Exception:  # noqa: BLE001
                    pass
                time.sleep(0.05)
            with self.lock:
                self.samples.append((time.monotonic(), values))
            time.sleep(0.005)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2.0)
        try:
            self.client.close()
        except Exception:  # noqa: BLE001
            pass


# ---------------------------------------------------------------- graph

def scenario_facts(path: Path) -> dict:
    from soft_dosmc_ros.core.simulation.scenario import load_scenario

    doc = yaml.safe_load(path.read_text())
    vtem = ((doc.get("vtem_driver_node") or {}).get("ros__parameters") or {}).get("vtem") or {}
    valves = list(vtem.get("valves", [0, 1, 2, 3]))
    ceiling = vtem.get("max_pressure_mbar", 300.0)
    ceiling = [float(ceiling)] * len(valves) if not isinstance(ceiling, list) else ceiling
    upper = load_scenario(path).arm.actuation.input_upper
    return {"valves": valves, "ceiling_mbar": [float(c) for c in ceiling],
            "ceiling_pa": [float(u) for u in upper]}


def faulted_scenario(scenario: Path, node: str, out: Path, after: int = RAISE_AFTER) -> Path:
    """A copy of the scenario whose section of ``node`` arms the test-only hook."""
    doc = yaml.safe_load(scenario.read_text())
    section = doc.setdefault(node, {}).setdefault("ros__parameters", {})
    section.setdefault("fault", {})["raise_after_n_callbacks"] = int(after)
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def log_time(line: str) -> Optional[float]:
    """Epoch seconds of an rcutils log line (``[LEVEL] [EPOCH] [node]: text``)."""
    m = LOG_LINE.match(line.strip())
    return float(m.group(2)) if m else None


def first_log(path: Path, needle: str, after_epoch: float = 0.0) -> Optional[float]:
    """Epoch of the first line of log ``path`` containing ``needle`` (after ``after_epoch``)."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        if needle in line:
            t = log_time(line)
            if t is not None and t >= after_epoch:
                return t
    return None


def read_pgid(logs: Path, node: str) -> int:
    return int((logs / f"{node}.pid").read_text().split()[1])


def wait_for(condition, timeout: float, interval: float = 0.02) -> bool:
    limit = time.monotonic() + timeout
    while time.monotonic() < limit:
        if condition():
            return True
        time.sleep(interval)
    return bool(condition())


class Graph:
    """One run of a graph script in its own session, stderr to a file."""

    def __init__(self, graph: str, scenario: Path, logs: Path, env: dict,
                 arm_timeouts: bool = False) -> None:
        script = "run_sim.sh" if graph == "sim" else "run_hardware.sh"
        cmd = ["bash", str(ROOT / "scripts" / script), str(scenario), "--log-dir", str(logs),
               "--duration", "120"]
        if graph == "hardware":
            cmd.append("--emulate")
            if arm_timeouts:
                cmd.append("--arm-timeouts")
        self.logs = logs
        logs.mkdir(parents=True, exist_ok=True)
        self.stderr_path = logs / "script.stderr"
        self.stderr = open(self.stderr_path, "w")
        self.proc = subprocess.Popen(cmd, env=env, cwd=str(ROOT), stdout=subprocess.DEVNULL,
                                     stderr=self.stderr, start_new_session=True)
        self.ready_pattern = "nodes READY" if graph == "sim" else "running on VTEM"

    def text(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def ready(self) -> bool:
        return self.ready_pattern in self.text()

    def stop(self, timeout: float = 40.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            rc = self.proc.wait(timeout=10)
        self.stderr.close()
        return rc


def emulator_port(logs: Path) -> Optional[int]:
    try:
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", (logs / "vtem_emulator.log").read_text())
    except OSError:
        return None
    return int(m.group(1)) if m else None
