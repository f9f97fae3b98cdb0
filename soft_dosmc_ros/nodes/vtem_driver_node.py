"""ROS 2 node around the Festo VTEM driver: chamber pressure commands in, measured pressures out.

This is the real-hardware replacement of the simulated pressure plant. All the protocol and
safety logic lives in :mod:`soft_dosmc_ros.drivers.vtem` (``VtemDriver`` + ``CommandGuard``);
this node only wires it to ROS:

* ``topics.pressure_command`` (``std_msgs/Float64MultiArray``, Pa per chamber, reliable):
  every message goes through ``driver.command(t, p)``. The guard clamps to
  ``[0, vtem.max_pressure_mbar]`` and latches (vents: all used setpoints 0) on a non-finite
  value, a wrong length or a jump faster than ``vtem.max_rate_bar_per_s``;
* stale commands are never applied: a command received more than ``vtem.watchdog_timeout_s``
  (steady clock) after the previous one latches the watchdog itself and is not written,
  whether or not the poll timer got to run during the silence. This is the queue of a
  driver that was stopped or starved (a 300 ms SIGSTOP of this node applied its backlog
  after SIGCONT when the commands ran before the poll timer, benchmarks/fault_matrix.py).
  The message has no header stamp, and the DDS source timestamp is not delivered by the
  EventsExecutor the nodes use (a subscription callback taking message info makes its
  ``spin_once`` raise ``SystemError``), so the driver's receipts are the clock. Counted as
  ``rejects.pressure_command.stale`` (once per silence: the rest of the queue finds the
  driver latched; a silence the poll timer caught is a plain watchdog latch, not counted);
* a steady-clock timer at ``vtem.poll_rate_hz`` calls ``driver.poll(t)`` (watchdog on command
  silence, reconnect with backoff, read-back of the actual pressures and slot states) and
  publishes ``topics.pressure_measured`` (Pa, reliable). The watchdog has two stages: a
  silence longer than ``vtem.silence_vent_s`` (0.08 s, pressure_node's stale-input timeout)
  vents every chamber without latching, and the next command is written again (WARN on
  ``/diagnostics``, ``silence_vents`` counted); longer than ``vtem.watchdog_timeout_s``
  (0.1 s) latches. While pressure_node runs it keeps the stream going (its own safe command
  when its input is stale), so the first stage acts only when the command source itself is
  dead or stopped: it then vents within the silence plus one poll period instead of the
  latching timeout;
* ``~/rearm`` (``std_srvs/Trigger``) clears a latched fault when it is safe (link up, every
  used slot running, command stream fresh); pressure then resumes with the next command,
  never by itself - also after a reconnect or a slot recovery;
* ``/diagnostics``: state (running / latched / disconnected), latched reason, connection,
  last write age, clamped count, latching commands by reason
  (``rejects.pressure_command.wrong_length`` / ``non_finite`` / ``stale``,
  ``common.rejects``); ERROR while latched or disconnected. A state change is published at
  once, not only at the 1 Hz period.

Every time that matters for safety is ``time.monotonic()``: ``use_sim_time`` changes message
stamps only, never the watchdog or the poll timer.

Start-up (in the constructor): connect, zero the setpoints, acknowledge errors, enable
regulation on the slots of ``vtem.valves`` and wait until they run. Shut-down (SIGINT,
SIGTERM or a fatal error): all setpoints 0, wait ``vtem.exhaust_s``, regulation off.

Exit codes:

* 0 - clean shut-down after SIGINT/SIGTERM, the switch-off sequence written;
* 1 - unexpected exception (bug), or a fatal error inside a callback (the node vented and
  switched off first, as far as the link allowed);
* 2 - configuration error (one log line naming the parameter);
* 3 - hardware failure: the VTEM at ``host:port`` could not be reached or its slots did not
  reach the running state at start-up (one log line naming host:port and the step that
  failed), or the switch-off sequence could not be written at shut-down.

Parameters are read once at start; changing a ``vtem.*`` parameter at run time is rejected
(restart the node to change the hardware set-up). A parameter file looks like::

    vtem_driver_node:
      ros__parameters:
        vtem:
          host: "192.168.1.10"
          valves: [0, 1, 2, 3]
          max_pressure_mbar: 300.0
        topics:
          pressure_command: /soft_arm/pressure_command

Run: ``python -m soft_dosmc_ros.nodes.vtem_driver_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import logging
import math
import sys
import time
from typing import Optional

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from ..core.errors import ConfigError
from ..core.params import ParamSpec
from .common import OUTPUT_QOS, Diagnostics, SoftArmNode, run_node
from .common import InputRejected, check_command
from .conversions import float_array

NODE_NAME = "vtem_driver_node"

EXIT_HARDWARE = 3
EXIT_FATAL = 1

MBAR_TO_PA = 100.0

#: the ``vtem.*`` parameters besides ``vtem.valves`` (an integer list, declared on its own).
SPECS = (
    ParamSpec("host", "str", "127.0.0.1", "IP address or host name of the VTEM (Modbus TCP)"),
    ParamSpec("port", "int", 502, "Modbus TCP port of the VTEM", low=1, high=65535),
    ParamSpec("device_id", "int", 1, "Modbus unit (device) id", low=0, high=255),
    ParamSpec("timeout_s", "float", 0.2,
              "bound of the TCP connect and of each Modbus response, s (the node blocks that "
              "long at most per request on a dead link)", positive=True, high=10.0),
    ParamSpec("address_convention", "str", "offset",
              "PDU addressing: 'offset' (40001 -> 0, input block by FC4) or 'literal' (40001 -> "
              "40001, input block by FC3)", choices=("offset", "literal")),
    ParamSpec("max_pressure_mbar", "vector", 300.0,
              "upper limit of every setpoint, mbar, per chamber (one float applies to all); "
              "rounded down to whole mbar, never written above", positive=True, high=10000.0),
    ParamSpec("watchdog_timeout_s", "float", 0.1,
              "command silence (steady clock) after which all chambers are vented and the "
              "driver latches", positive=True, high=10.0),
    ParamSpec("silence_vent_s", "float", 0.08,
              "command silence (steady clock) after which all chambers are vented without "
              "latching: the next command is written again; <= vtem.watchdog_timeout_s (equal: "
              "no separate stage)", positive=True, high=10.0),
    ParamSpec("max_rate_bar_per_s", "float", 0.0,
              "largest allowed change of a chamber command between two messages, bar/s; a "
              "faster jump vents and latches; 0 disables the check", low=0.0, high=1e6),
    ParamSpec("enable_timeout_s", "float", 2.0,
              "start-up and reconnect: time for the used slots to reach the running state, s",
              positive=True, high=60.0),
    ParamSpec("exhaust_s", "float", 1.0,
              "shut-down: wait between zero setpoints and regulation off, s", low=0.0, high=30.0),
    ParamSpec("poll_rate_hz", "float", 100.0,
              "read-back, watchdog and pressure_measured rate (steady clock), Hz",
              positive=True, high=1000.0),
    ParamSpec("reconnect_backoff_initial_s", "float", 0.1,
              "first retry delay after a link loss, s (doubles per failure)", positive=True,
              high=60.0),
    ParamSpec("reconnect_backoff_max_s", "float", 2.0, "largest retry delay, s", positive=True,
              high=600.0),
)

VALVES_DEFAULT = [0, 1, 2, 3]
VALVES_KEY = "vtem.valves"


class HardwareStartError(BaseException):
    """The VTEM could not be brought up in the constructor.

    Deliberately not an ``Exception``: ``run_node`` maps ``ValueError`` to 2 and any other
    ``Exception`` to 1 with a traceback; this one passes through it (after its clean-up) to
    :func:`main`, which returns :data:`EXIT_HARDWARE`. The message was already logged.
    """


class VtemDriverNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        # pymodbus logs connection failures on its own (Python logging, to stderr); our
        # VtemError messages carry the same information, once.
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

        self.valves = self._declare_valves()
        n = len(self.valves)
        self.cfg = self.declare_specs("vtem", SPECS, size=n, strict=False)
        self._check_unknown_keys()
        self.add_on_set_parameters_callback(self._reject_live_changes)

        cfg = self.cfg
        if cfg["reconnect_backoff_initial_s"] > cfg["reconnect_backoff_max_s"]:
            raise ConfigError("vtem.reconnect_backoff_initial_s: expected <= "
                              f"vtem.reconnect_backoff_max_s ({cfg['reconnect_backoff_max_s']!r}), "
                              f"got {cfg['reconnect_backoff_initial_s']!r}")
        if cfg["silence_vent_s"] > cfg["watchdog_timeout_s"]:
            raise ConfigError("vtem.silence_vent_s: expected <= vtem.watchdog_timeout_s "
                              f"({cfg['watchdog_timeout_s']!r}), got {cfg['silence_vent_s']!r}")
        self.endpoint = f"{cfg['host']}:{cfg['port']}"
        # whole mbar: the driver rounds Pa to mbar, so a fractional limit could round up past it
        self.max_pressure_pa = np.floor(cfg["max_pressure_mbar"]) * MBAR_TO_PA
        if np.any(self.max_pressure_pa <= 0.0):
            raise ConfigError(f"vtem.max_pressure_mbar: expected at least 1 mbar per chamber, got "
                              f"{cfg['max_pressure_mbar'].tolist()}")
        rate = cfg["max_rate_bar_per_s"]
        self.max_rate_pa_per_s = math.inf if rate == 0.0 else rate * 1e5

        command_topic = self.declare_topic("pressure_command", "/soft_arm/pressure_command")
        measured_topic = self.declare_topic("pressure_measured", "/soft_arm/pressure_measured")

        self.driver = self._make_driver()  # ConfigError/ValueError -> exit 2

        # bookkeeping for diagnostics and transition logs
        self.commands = 0
        self.clamped_count = 0
        self.polls = 0
        self._fatal: Optional[str] = None
        self.shutdown_failed: Optional[str] = None
        self._last_state: Optional[tuple] = None

        self.pub_measured = self.create_publisher(Float64MultiArray, measured_topic, OUTPUT_QOS)
        self.subscribe(Float64MultiArray, command_topic, self._on_command,
                       watch_timeout_s=cfg["watchdog_timeout_s"], watch_name="pressure_command")
        self.every(1.0 / cfg["poll_rate_hz"], self._on_poll, steady=True, name="poll")
        self.create_service(Trigger, "~/rearm", self._on_rearm)
        self.diagnostics = Diagnostics(self, hardware_id=f"vtem@{self.endpoint}")
        self.diagnostics.add_watch(self.watches["pressure_command"])
        self.diagnostics.add_task(self._diagnostic_task)
        # last: nothing after this can fail, and no callback runs before run_node spins
        self._start_hardware()
        self._note_state()
        self.get_logger().info(
            f"VTEM at {self.endpoint} running: chambers -> valves {self.valves} (slots "
            f"{list(self.driver.channel_map.slots)}), max {self.max_pressure_pa.tolist()} Pa, "
            f"silence vent {cfg['silence_vent_s']} s, watchdog {cfg['watchdog_timeout_s']} s; "
            f"{command_topic} -> {measured_topic}")

    # ----------------------------------------------------------------- configuration

    def _declare_valves(self) -> list[int]:
        if self.has_parameter(VALVES_KEY):
            value = self.get_parameter(VALVES_KEY).value
            plain = list(value) if isinstance(value, (list, tuple)) or hasattr(value, "tolist") else value
            if not isinstance(plain, list) or not plain or \
                    not all(isinstance(v, int) and not isinstance(v, bool) for v in plain):
                raise ConfigError(f"{VALVES_KEY}: expected a non-empty list of integers 0..15 (one "
                                  f"valve per chamber), got {plain!r}")
        valves = self.declare_value(VALVES_KEY, VALVES_DEFAULT,
                                    "valve (0..15) that drives chamber i, one entry per chamber")
        valves = [int(v) for v in valves]
        if not valves or len(set(valves)) != len(valves) or not all(0 <= v < 16 for v in valves):
            raise ConfigError(f"{VALVES_KEY}: expected distinct valve indices 0..15, one per "
                              f"chamber, got {valves}")
        return valves

    def _check_unknown_keys(self) -> None:
        known = {spec.name for spec in SPECS} | {"valves"}
        extra = sorted(k for k in self.get_parameters_by_prefix("vtem") if k not in known)
        if extra:
            raise ConfigError("unknown key(s): " + ", ".join(f"vtem.{k}" for k in extra))

    def _reject_live_changes(self, parameters) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name.startswith("vtem."):
                return SetParametersResult(
                    successful=False,
                    reason=f"{parameter.name}: the VTEM set-up is read at start only; restart "
                           f"{NODE_NAME} to change it")
        return SetParametersResult(successful=True)

    def _make_driver(self):
        from ..drivers.vtem import registers as R
        from ..drivers.vtem.client import VtemClient
        from ..drivers.vtem.driver import ChannelMap, VtemDriver
        from ..drivers.vtem.safety import CommandGuard

        cfg = self.cfg
        client = VtemClient(cfg["host"], cfg["port"], device_id=cfg["device_id"],
                            timeout=cfg["timeout_s"],
                            convention=R.CONVENTIONS[cfg["address_convention"]])
        guard = CommandGuard(len(self.valves), self.max_pressure_pa,
                             watchdog_timeout_s=cfg["watchdog_timeout_s"],
                             silence_vent_s=cfg["silence_vent_s"],
                             max_rate_pa_per_s=self.max_rate_pa_per_s)
        return VtemDriver(client, ChannelMap(tuple(self.valves)), guard,
                          enable_timeout_s=cfg["enable_timeout_s"], exhaust_s=cfg["exhaust_s"],
                          backoff_initial_s=cfg["reconnect_backoff_initial_s"],
                          backoff_max_s=cfg["reconnect_backoff_max_s"])

    def _start_hardware(self) -> None:
        from ..drivers.vtem.errors import VtemError

        try:
            self.driver.start(time.monotonic())
        except VtemError as error:
            self.get_logger().error(
                f"VTEM at {self.endpoint}: start-up failed (connect, acknowledge errors, enable "
                f"regulation on slots {list(self.driver.channel_map.slots)}): {error}")
            self._abandon_start()
            raise HardwareStartError(str(error)) from None

    def _abandon_start(self) -> None:
        """Best effort after a failed start: setpoints are already 0 if we got that far; switch
        regulation off again on the slots we may have enabled, then close."""
        client = self.driver.client
        try:
            if client.connected:
                client.switch_off(0.0, self.driver.channel_map.slots)
        except Exception:  # noqa: BLE001 - the link is the problem; nothing more to do
            pass
        finally:
            client.close()
        try:
            self.destroy_node()
        except Exception:  # noqa: BLE001
            pass

    # ----------------------------------------------------------------- callbacks

    def _on_command(self, msg: Float64MultiArray) -> None:
        if self._fatal is not None:
            return
        try:                        # counted by reason here; the guard latches on the same
            check_command(msg.data, self.driver.channel_map.n)
        except InputRejected as error:
            self.reject("pressure_command", error)
        try:
            decision = self.driver.command(time.monotonic(), msg.data)
        except Exception as error:  # noqa: BLE001 - a bug below us: vent, stop, non-zero exit
            self._die(f"command failed: {type(error).__name__}: {error}")
            raise
        self.commands += 1
        if decision.clamped:
            self.clamped_count += 1
        if decision.stale:
            self.reject("pressure_command", InputRejected(
                "stale", f"received after a silence longer than the watchdog "
                         f"({self.cfg['watchdog_timeout_s']} s) that no poll had acted on: "
                         f"not applied, latched"))
        self._note_state()

    def _on_poll(self) -> None:
        if self._fatal is not None:
            return
        try:
            result = self.driver.poll(time.monotonic())
        except Exception as error:  # noqa: BLE001 - a bug below us: vent, stop, non-zero exit
            self._die(f"poll failed: {type(error).__name__}: {error}")
            raise
        self.polls += 1
        if result.actual_pa is not None:
            self.pub_measured.publish(float_array(result.actual_pa))
        self._note_state()

    def _die(self, what: str) -> None:
        """Fatal error in a callback (not a link problem, those are handled by the driver):
        stop taking commands and shut down; ``on_shutdown`` vents and switches off."""
        self._fatal = what
        self.get_logger().fatal(f"{what}; venting and shutting down")
        self.request_shutdown()

    def _on_rearm(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:
            result = self.driver.rearm(time.monotonic())
            response.success = bool(result.ok)
            response.message = result.reason
        except Exception as error:  # noqa: BLE001 - a service callback must answer
            response.success = False
            response.message = f"rearm failed: {type(error).__name__}: {error}"
        try:
            # (rclpy forbids one logging call site with two severities: two call sites)
            if response.success:
                self.get_logger().info(f"~/rearm: ok: {response.message}")
            else:
                self.get_logger().warning(f"~/rearm: refused: {response.message}")
            self._note_state()
        except Exception:  # noqa: BLE001 - never let a service callback escape the executor
            pass
        return response

    # ----------------------------------------------------------------- state and diagnostics

    def state(self, info: Optional[dict] = None) -> str:
        """``running`` | ``latched`` | ``disconnected`` | ``stopped``."""
        state = (self.driver.diagnostics() if info is None else info)["state"]
        return "running" if state == "armed" else state

    def _note_state(self) -> None:
        """Log a transition of (state, latched reason, slot fault) once and publish diagnostics
        at once."""
        info = self.driver.diagnostics()
        current = (self.state(info), info["latched_reason"], info["connection"]["slot_fault"])
        if current == self._last_state:
            return
        previous, self._last_state = self._last_state, current
        if previous is None:
            return
        state, reason, slot_fault = current
        log = self.get_logger()
        if previous[2] and not slot_fault and state == "latched":
            log.warning(f"VTEM at {self.endpoint}: {previous[2]}: errors acknowledged, "
                        f"regulation re-enabled; still latched ({reason}): call ~/rearm")
        elif state == "disconnected":
            log.error(f"VTEM at {self.endpoint}: link down ({info['connection']['last_error']}); "
                      f"reconnecting with backoff; pressure resumes only after ~/rearm")
        elif state == "latched" and previous[:2] != current[:2]:
            if previous[0] == "disconnected":
                log.warning(f"VTEM at {self.endpoint}: link restored, regulation re-enabled; "
                            f"still latched ({reason}): call ~/rearm")
            else:
                log.error(f"LATCHED, all chambers vented: {reason}; call ~/rearm")
        elif state == "running":
            log.info("armed: commands are written to the valves again")
        if getattr(self, "diagnostics", None) is not None:
            self.diagnostics.publish()

    def _diagnostic_task(self):
        info = self.driver.diagnostics()
        connection = info["connection"]
        state = self.state(info)
        now = time.monotonic()
        last_write = info["last_write"]
        age = "never" if not last_write or last_write.get("t") is None else \
            f"{now - last_write['t']:.3f}"
        values = {
            "state": state,
            "latched_reason": info["latched_reason"] or "",
            "connected": str(connection["connected"]).lower(),
            "endpoint": connection["endpoint"],
            "connection_failures": connection["failures"],
            "reconnects": connection["reconnects"],
            "slot_fault": connection["slot_fault"] or "",
            "slot_recoveries": connection["slot_recoveries"],
            "last_error": connection["last_error"] or "",
            "last_write_age_s": age,
            "last_write_mbar": "" if not last_write else str(last_write["mbar"]),
            "clamped_count": self.clamped_count,
            "commands": self.commands,
            "polls": self.polls,
            "faults": info["guard"]["faults"],
            "silence_vented": str(info["guard"]["silenced"]).lower(),
            "silence_vents": info["guard"]["silence_vents"],
            "actual_pa": "" if info["last_actual_pa"] is None else
            "[" + ", ".join(f"{p:.0f}" for p in info["last_actual_pa"]) + "]",
            "valves": str(self.valves),
            "slot_status": "; ".join(f"{s}: {v}" for s, v in info["slot_status"].items()),
        }
        if state == "disconnected":
            return (Diagnostics.ERROR, f"VTEM {self.endpoint} disconnected: "
                                       f"{connection['last_error']}", values)
        if state == "latched":
            return Diagnostics.ERROR, f"latched: {info['latched_reason']}", values
        if state == "stopped":
            return Diagnostics.WARN, "stopped", values
        if info["guard"]["silenced"]:
            return (Diagnostics.WARN, f"vented: no pressure command for more than "
                                      f"{self.cfg['silence_vent_s']} s", values)
        return Diagnostics.OK, "", values

    # ----------------------------------------------------------------- shutdown

    def on_shutdown(self) -> None:
        """Vent, wait ``exhaust_s``, regulation off (context still valid)."""
        from ..drivers.vtem.errors import VtemError

        log = self.get_logger()
        connected = self.driver.connected
        try:
            self.driver.shutdown(time.monotonic())
        except VtemError as error:
            self.shutdown_failed = f"switch-off failed: {error}"
        else:
            if not connected:
                self.shutdown_failed = ("switch-off not written: the link was down; the "
                                        "terminal keeps what it last received")
        if self.shutdown_failed:
            log.error(f"VTEM at {self.endpoint}: {self.shutdown_failed}")
        else:
            log.info(f"VTEM at {self.endpoint}: setpoints 0, exhausted "
                     f"{self.cfg['exhaust_s']} s, regulation off")
        try:
            self.diagnostics.publish()
        except Exception:  # noqa: BLE001 - last words only
            pass

    @property
    def fatal(self) -> Optional[str]:
        return self._fatal


def main(args=None) -> int:
    """Process entry point; exit codes in the module docstring."""
    made: list[VtemDriverNode] = []

    def factory(**kwargs) -> VtemDriverNode:
        node = VtemDriverNode(**kwargs)
        made.append(node)
        return node

    factory.NODE_NAME = NODE_NAME
    try:
        code = run_node(factory, args=args)
    except HardwareStartError:
        return EXIT_HARDWARE
    if code == 0 and made:
        node = made[0]
        if node.fatal is not None:
            return EXIT_FATAL
        if node.shutdown_failed is not None:
            return EXIT_HARDWARE
    return code


if __name__ == "__main__":
    sys.exit(main())
