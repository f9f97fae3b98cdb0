"""Generalized forces of the controlled coordinates -> chamber pressures (``PressureMapper``).

Input: ``topics.generalized_forces`` (``/soft_arm/generalized_forces``, ``JointState``, effort =
``tau`` of the controlled coordinates, by name). Output: ``topics.pressure_command``
(``/soft_arm/pressure_command``, ``std_msgs/Float64MultiArray``, Pa, one value per actuator of
the FULL arm; actuators the controller does not see get the base pressure).

Every valid ``tau`` is mapped and published at once (event-driven, no added delay). Safety:

* a non-finite, out-of-range or malformed ``tau`` publishes the vent command (all zeros) at
  once, is counted by reason (``rejects.generalized_forces.<reason>``, ``common.rejects``) and
  does not count as a valid input for the watchdog; stamps are not checked (each ``tau`` is
  mapped as it comes: the controller orders its ticks);
* watchdog on the steady clock (``time.monotonic``, independent of ``use_sim_time``): once a
  valid ``tau`` has been seen, if none arrives for ``pressure.watchdog_timeout_s`` (0.08 s)
  the node publishes the safe command (``pressure.on_stale``: ``vent`` = zeros, default, or
  ``hold`` = the last valid command) immediately and then every ``1 / scenario.rate_hz``
  until valid ``tau`` returns. The watchdog wakes only when it has something to do: a
  deadline timer of period ``timeout``, restarted by every valid ``tau`` (``Timer.reset``,
  2 us), fires ``timeout`` after the last one, and while stale a second timer repeats the
  safe command at the control rate. So the safe command follows the last valid ``tau`` after
  ``timeout`` (plus the executor's timer latency), and in normal operation the watchdog
  costs no wake-up at all: a periodic check every ``min(1 / rate, timeout / 16)``, as this
  node did before, woke it 200 times a second at 100 Hz (``benchmarks/timer_wakeup.py``: a
  bare 5 ms timer costs 94 us of CPU per wake-up here, 1.9 % of a core), and a frame that
  arrived meanwhile waited for it.
  Before the first valid ``tau`` nothing is
  published (the pressure driver starts vented and has its own watchdog; unsolicited commands
  would also confuse a lockstep simulation);
* the one stamp check: after a silence longer than the timeout, a ``tau`` whose stamp advanced
  less than the steady clock did (by more than the timeout) was queued during the silence
  and is dropped (``stale_tau``): a stopped and resumed upstream node (or this one) must not
  replay its backlog of stale commands; the safe command stands until fresh ``tau`` comes;
* no non-finite value is ever published (each outgoing command is checked; vent otherwise);
* on shutdown (SIGINT/SIGTERM) the vent command is published and its delivery awaited.

Parameters: ``/**`` ``scenario.rate_hz``, ``scenario.controlled_segments``, ``arm.*``; own
``pressure.base_pressure_bar`` (0.0), ``pressure.watchdog_timeout_s`` (0.08),
``pressure.on_stale`` (vent | hold); ``topics.*``. All start-up only.

Run: ``python -m soft_dosmc_ros.nodes.pressure_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..core.actuation.mapper import PressureMapper
from ..core.arrays import all_finite
from ..core.params import ParamSpec
from .common import OUTPUT_QOS, Diagnostics, SoftArmNode, run_node, reject_unknown_groups
from .common import InputRejected, read_joint_state
from .common.faults import FAULT_GROUP, CallbackFault
from .conversions import float_array, stamp_to_ns

NODE_NAME = "pressure_node"
BAR = 1.0e5
#: a tau stamp older than this is not on this node's clock: not judged as a backlog
BACKLOG_AGE_MAX_S = 10.0
GROUPS = {"scenario", "arm", "pressure", "topics", "use_sim_time", "qos_overrides",
          "start_type_description_service", FAULT_GROUP}

SPECS = (
    ParamSpec("base_pressure_bar", "float", 0.0, "pressure of chambers at zero torque and of "
              "chambers outside the controlled segments, bar", low=0.0, high=100.0),
    ParamSpec("watchdog_timeout_s", "float", 0.08, "no valid generalized forces for this long "
              "(steady clock) -> safe command", low=0.0, high=60.0, positive=True),
    ParamSpec("on_stale", "str", "vent", "safe command when stale: vent (zeros) or hold (last "
              "valid command)", choices=("vent", "hold")),
)


class PressureNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        self.fault = CallbackFault(self)    # test-only hook, off unless set
        arm, self.rate_hz, controlled = self.scenario_arm()
        self.names = list(controlled.coordinate_names)
        index = [arm.coordinate_names.index(c) for c in controlled.coordinate_names]
        cfg = self.declare_specs("pressure", SPECS)
        self.mapper = PressureMapper(arm, index, cfg["base_pressure_bar"] * BAR)
        self.timeout_ns = int(cfg["watchdog_timeout_s"] * 1e9)
        self.hold = cfg["on_stale"] == "hold"
        self.period_ns = int(round(1e9 / self.rate_hz))
        self.vent = self.mapper.vent()

        self.pub = self.create_publisher(
            Float64MultiArray, self.declare_topic("pressure_command", "/soft_arm/pressure_command"),
            OUTPUT_QOS)
        self.subscribe(JointState, self.declare_topic("generalized_forces",
                                                      "/soft_arm/generalized_forces"),
                       self._on_tau, watch_timeout_s=cfg["watchdog_timeout_s"],
                       watch_name="generalized_forces")
        self.last_valid_ns = None          # steady clock of the last valid tau
        self.last_valid_stamp = 0          # its header stamp (ns)
        self.last_command = None           # last command computed from a valid tau
        self.stale = False
        self.last_safe_ns = 0
        self.published = None
        self.counts = {"commands": 0, "invalid_tau": 0, "vented_invalid": 0, "stale_events": 0,
                       "safe_commands": 0, "non_finite_blocked": 0, "stale_tau": 0}
        # the watchdog's two timers (module doc): armed by the first valid tau
        self.deadline = self.every(self.timeout_ns * 1e-9, self._watchdog, steady=True,
                                   name="watchdog deadline")
        self.deadline.cancel()
        self.repeat = self.every(self.period_ns * 1e-9, self._watchdog, steady=True,
                                 name="watchdog repeat")
        self.repeat.cancel()
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add_watch(self.watches["generalized_forces"])
        self.diagnostics.add_task(self._diag)
        self.refuse_live_changes()

    # ------------------------------------------------------------------ output
    def _publish(self, command: np.ndarray) -> None:
        if command.shape != (self.mapper.m,) or not all_finite(command):
            self.counts["non_finite_blocked"] += 1
            command = self.vent
        self.pub.publish(float_array(command))
        self.published = command

    def _safe_command(self) -> np.ndarray:
        if self.hold and self.last_command is not None:
            return self.last_command
        return self.vent

    # ------------------------------------------------------------------ input
    def _on_tau(self, msg: JointState) -> None:
        self.fault.check()
        now = time.monotonic_ns()
        watch = self.watches["generalized_forces"]
        latency = (self.now_ns() - stamp_to_ns(msg.header.stamp)) * 1e-9
        if math.isfinite(latency):
            watch.latency_s = latency if watch.latency_s is None else \
                watch.latency_s + watch.alpha * (latency - watch.latency_s)
        try:
            tau = read_joint_state(msg, self.names, need=("effort",)).effort
        except InputRejected as error:
            self.reject("generalized_forces", error)
            tau = None
        if tau is None:
            self.counts["invalid_tau"] += 1
            self.counts["vented_invalid"] += 1
            self.last_command = None          # "hold" must not re-apply a pre-fault command
            self._publish(self.vent)          # never let a bad request reach a valve
            return
        command, vented = self.mapper.inputs(tau)
        if vented or not all_finite(command):
            self.counts["invalid_tau"] += 1
            self.counts["vented_invalid"] += 1
            self.last_command = None
            self._publish(self.vent)
            return
        stamp = stamp_to_ns(msg.header.stamp)
        if self._from_backlog(now, stamp):
            return
        self.last_valid_ns = now
        self.last_valid_stamp = stamp
        self.last_command = command
        self.deadline.reset()                 # the watchdog fires timeout after this tau
        if self.stale:
            self.get_logger().info("generalized forces back: resuming commands")
            self.stale = False
            self.repeat.cancel()
        self._publish(command)
        self.counts["commands"] += 1

    def _from_backlog(self, now: int, stamp: int) -> bool:
        """True for a tau queued during a silence longer than the watchdog timeout (an
        upstream node or this one stopped): its stamp advanced less than the steady clock did,
        by more than the timeout, and it is older than the timeout on this node's clock.
        Applying the queue would replay stale commands after the resume (a 300 ms SIGSTOP of
        controller_node did, benchmarks/fault_matrix.py). It is dropped (``stale_tau``) and
        the safe command stands. Not judged: a stamp at or before the last valid one (time
        restarted), and a stamp not on this clock (older than ``BACKLOG_AGE_MAX_S``: a
        stream paced by something else, e.g. a test's hand-made ticks); a small offset between
        the stamps' clock and this one does not keep fresh ``tau`` out (the first test)."""
        if self.last_valid_ns is None or now - self.last_valid_ns <= self.timeout_ns:
            return False
        if stamp <= self.last_valid_stamp:
            return False
        if (now - self.last_valid_ns) - (stamp - self.last_valid_stamp) <= self.timeout_ns:
            return False
        age = self.now_ns() - stamp
        if not self.timeout_ns < age < BACKLOG_AGE_MAX_S * 1e9:
            return False
        self.counts["stale_tau"] += 1
        if not self.stale:
            self._watchdog()                  # this node was the one stopped: vent now
        return True

    def _watchdog(self) -> None:
        if self.last_valid_ns is None:
            return                                # not armed before the first valid tau
        now = time.monotonic_ns()
        if now - self.last_valid_ns <= self.timeout_ns:
            return
        if not self.stale:
            self.stale = True
            self.counts["stale_events"] += 1
            self.get_logger().warn(f"no valid generalized forces for "
                                   f"{(now - self.last_valid_ns) * 1e-9:.3f} s: "
                                   f"{'holding' if self.hold else 'venting'}")
            self.repeat.reset()               # then at the control rate until tau returns
        elif now - self.last_safe_ns < self.period_ns * 3 // 4:
            return                  # the deadline timer too, less than a period after a repeat
        self.last_safe_ns = now
        self._publish(self._safe_command())
        self.counts["safe_commands"] += 1

    def on_shutdown(self) -> None:
        self.publish_final(self.pub, float_array(self.vent))

    def _diag(self):
        values = dict(self.counts)
        values["stale"] = str(self.stale).lower()
        values["on_stale"] = "hold" if self.hold else "vent"
        values["pressure_command.subscribers"] = self.pub.get_subscription_count()
        if self.published is not None:
            values["last_command_pa"] = np.array2string(self.published, precision=1)
        if self.last_valid_ns is None:
            return Diagnostics.WARN, "waiting for the first generalized forces", values
        if self.stale:
            return Diagnostics.ERROR, ("stale generalized forces: "
                                       + ("holding the last command" if self.hold else "vented")), values
        return Diagnostics.OK, "", values


def main(args=None) -> int:
    return run_node(PressureNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
