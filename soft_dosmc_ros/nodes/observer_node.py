"""The sliding-mode disturbance observer (4) on the controlled coordinates.

Inputs (reliable, ``CONTROL_QOS``):

* ``topics.control_input`` (``/soft_arm/control_input``, ``JointState``): effort = the applied
  virtual input ``u`` of the controlled coordinates, published by ``controller_node`` with the
  stamp of the ``joint_states`` tick that produced it;
* ``topics.joint_states`` (``/soft_arm/joint_states``): every message is one observer step.

One step per ``joint_states`` message, as ``ControlStack.step`` does offline: the controlled
coordinates are selected by name, the nominal terms of the controlled sub-arm are evaluated at
``(q, qd)``, and the observer integrates over ``dt`` = the stamp difference to the previous
step (``1 / scenario.rate_hz`` for the first) with the input applied during that interval,
``u(t_{k-1})``: the ``control_input`` stamped with the previous step's stamp (zeros for the
first step). The result goes out on ``topics.disturbance_estimate``
(``/soft_arm/disturbance_estimate``): effort = ``d_hat``, velocity = ``qd_hat``, names = the
controlled coordinates, stamp = the ``joint_states`` stamp (the controller joins on it).

Input pairing (``sync_input``, default false): the DDS chain has no flow control, so in a burst
``joint_states(t_k)`` can arrive before ``control_input(t_{k-1})``. A tick whose ``u(t_{k-1})``
has not arrived is held (pending ticks are kept and stepped in stamp order; the observer state
is never reordered) until that ``u`` arrives, or until ``sync_input_timeout_s`` (steady clock,
counted from when the tick could first be stepped: its arrival or the previous step, whichever
is later) has passed; then it is stepped with the newest ``u`` received (by stamp) and counted
(``u_not_previous``, ``u_timeout``; ``held`` counts the holds, ``hold_max_ms`` the longest
one that ended with the right ``u``). More than ``MAX_PENDING`` held ticks force the oldest out
the same way (``u_forced``). Default timeout: ``0.5 / scenario.rate_hz`` on the wall clock (the
hold delays the next command; half a period keeps the observer ahead of the measurement rate
even when the controller publishes nothing), ``0.1`` s under ``use_sim_time`` (lockstep or a
bag replay: the plant waits or nothing is actuated, so latency is cheap and a late ``u`` is
far more likely than a lost one). ``sync_input: false``: every tick is stepped at once with the
last ``u`` received (zeros before any), the steps whose ``u`` was not stamped with the previous
step's stamp are counted (``u_not_previous``).

Non-finite, out-of-range or malformed measurements and inputs, stamps that do not advance or
lead the clock, are dropped and counted by reason (``rejects.<input>.<reason>``,
``common.rejects``; the observer state is unchanged; but a measurement stamped at or before
the last step while the sim clock is back before it too, a looping replay or a restarted
simulation, ``SoftArmNode.time_restarted``, starts the observer over: initial state, no held
tick, ``u`` zero); a step whose output is not finite is
not published and does not advance the state (``bad_output``). Gains: ``observer.*``
(``core.observer.PARAMS``, vectors of
the controlled size), live-changeable; a change is applied at the next step with
``with_gains`` and the observer state kept. Everything else (``sync_input``,
``sync_input_timeout_s``, ``topics.*``) is read at start-up only.

Run: ``python -m soft_dosmc_ros.nodes.observer_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import sys
import time

import numpy as np
from sensor_msgs.msg import JointState

from ..core.arrays import all_finite
from ..core.errors import ConfigError
from ..core.observer import PARAMS as OBSERVER_PARAMS, ObserverGains, SlidingModeObserver
from .common import OUTPUT_QOS, Diagnostics, SoftArmNode, run_node, ewma_latency, reject_unknown_groups
from .common import InputRejected
from .common.faults import FAULT_GROUP, CallbackFault
from .conversions import joint_state, stamp_to_ns

NODE_NAME = "observer_node"
GROUPS = {"scenario", "arm", "observer", "sync_input", "sync_input_timeout_s", "topics",
          "use_sim_time", "qos_overrides", "start_type_description_service", FAULT_GROUP}
LIVE_PREFIXES = ("observer.",)
#: held ticks at most (beyond: the oldest is stepped with the latest u)
MAX_PENDING = 32                 # = controller_node.MAX_PENDING: its join buffer
#: inputs kept by stamp at most (only the one of the last step is ever needed)
MAX_INPUTS = 64
#: sync_input_timeout_s default under use_sim_time, s
SIM_TIME_TIMEOUT_S = 0.1


class ObserverNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        self.fault = CallbackFault(self)    # test-only hook, off unless set
        arm, self.rate_hz, controlled = self.scenario_arm()
        self.model = controlled
        self.names = list(self.model.coordinate_names)
        n = self.model.n
        values = self.declare_specs("observer", OBSERVER_PARAMS, size=n)
        self.observer = SlidingModeObserver(ObserverGains.from_mapping(values, n))
        self.state = self.observer.initial_state(n)

        use_sim_time = bool(self.get_parameter("use_sim_time").value)
        self.sync = bool(self.declare_value(
            "sync_input", False, "step tick t_k with the control_input stamped t_{k-1} (hold it)"))
        self.sync_timeout_s = float(self.declare_value(
            "sync_input_timeout_s", SIM_TIME_TIMEOUT_S if use_sim_time else 0.5 / self.rate_hz,
            "sync_input: longest hold of a tick for its input (steady s); default 0.5 / "
            f"scenario.rate_hz, {SIM_TIME_TIMEOUT_S} under use_sim_time"))
        if not self.sync_timeout_s > 0.0:
            raise ConfigError(f"sync_input_timeout_s: expected a positive value, got "
                              f"{self.sync_timeout_s!r}")

        self.u = np.zeros(n)                 # latest received
        self.u_stamp = None
        self.inputs: dict[int, np.ndarray] = {}     # stamp -> u (sync_input)
        self.pending: dict[int, tuple] = {}         # stamp -> (header stamp, q, qd, arrival ns)
        self.last_ns = None
        self.last_step_mono = 0             # steady ns of the last step (sync_input)
        self.pending_held = False           # the oldest pending tick is held (counted once)
        self.counts = {"steps": 0, "bad_measurement": 0, "bad_input": 0, "bad_output": 0,
                       "stamp_not_advancing": 0,
                       "u_not_previous": 0, "held": 0, "u_timeout": 0, "u_forced": 0,
                       "gain_updates": 0}
        self.compute_s = 0.0
        self.hold_max_s = 0.0               # longest hold that ended with the right u

        self.pub = self.create_publisher(
            JointState, self.declare_topic("disturbance_estimate", "/soft_arm/disturbance_estimate"),
            OUTPUT_QOS)
        # control_input first: when both are ready, the previous tick's u is taken first
        self.subscribe(JointState, self.declare_topic("control_input", "/soft_arm/control_input"),
                       self._on_input, watch_timeout_s=0.5, watch_name="control_input")
        self.subscribe(JointState, self.declare_topic("joint_states", "/soft_arm/joint_states"),
                       self._on_state, watch_timeout_s=0.1, watch_name="joint_states")
        if self.sync:
            self.every(max(self.sync_timeout_s / 2.0, 1e-3), self._flush, steady=True,
                       name="input wait")
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add_watch(self.watches["joint_states"])
        self.diagnostics.add_watch(self.watches["control_input"])
        self.diagnostics.add_task(self._diag)
        self.refuse_live_changes(LIVE_PREFIXES)

    # ------------------------------------------------------------------ inputs
    def _on_input(self, msg: JointState) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        arrays = self.read_stamped("control_input", msg, self.names, ("effort",), stamp)
        if arrays is None:
            self.counts["bad_input"] += 1
            return
        effort = arrays.effort
        if not self.sync:
            self.u, self.u_stamp = effort, stamp
            return
        if self.u_stamp is None or stamp >= self.u_stamp:    # the fallback: the newest u
            self.u, self.u_stamp = effort, stamp
        if self.last_ns is None or stamp >= self.last_ns:    # older ones are never needed
            self.inputs[stamp] = effort
            while len(self.inputs) > MAX_INPUTS:
                del self.inputs[min(self.inputs)]
        self._flush()

    def _on_state(self, msg: JointState) -> None:
        self.fault.check()
        stamp = stamp_to_ns(msg.header.stamp)
        now = self.now_ns()
        ewma_latency(self.watches["joint_states"], (now - stamp) * 1e-9)
        arrays = self.read_stamped("joint_states", msg, self.names, ("position", "velocity"),
                                   stamp, now)
        if arrays is None:
            self.counts["bad_measurement"] += 1
            return
        q, qd = arrays.position, arrays.velocity
        if self.time_restarted(stamp, self.last_ns):
            self._restart()
        if (self.last_ns is not None and stamp <= self.last_ns) or stamp in self.pending:
            self.counts["stamp_not_advancing"] += 1
            self.reject("joint_states", InputRejected(
                "stamp_not_advancing", f"stamp {stamp} ns, last step {self.last_ns} ns"))
            return
        if not self.sync:
            if self.last_ns is not None and self.u_stamp != self.last_ns:
                self.counts["u_not_previous"] += 1
            self._step(stamp, msg.header.stamp, q, qd, self.u)
            return
        self.pending[stamp] = (msg.header.stamp, q, qd, time.monotonic_ns())
        self._flush()

    def _restart(self) -> None:
        """Time started again (``SoftArmNode.time_restarted``): the first step again."""
        self.state = self.observer.initial_state(self.model.n)
        self.last_ns = self.u_stamp = None
        self.u = np.zeros(self.model.n)
        self.inputs.clear()
        self.pending.clear()
        self.pending_held = False

    # ------------------------------------------------------------------ ticks
    def _flush(self) -> None:
        """Step the held ticks in stamp order while each has its input (or has waited out)."""
        while self.pending:
            stamp = min(self.pending)
            header, q, qd, arrival_ns = self.pending[stamp]
            if self.last_ns is None:
                u = np.zeros(self.model.n)             # the first step: nothing applied before
            elif self.last_ns in self.inputs:
                u = self.inputs[self.last_ns]
                if self.pending_held:
                    self.hold_max_s = max(self.hold_max_s, 1e-9 * (
                        time.monotonic_ns() - max(arrival_ns, self.last_step_mono)))
            else:
                waited_ns = time.monotonic_ns() - max(arrival_ns, self.last_step_mono)
                if len(self.pending) > MAX_PENDING:
                    self.counts["u_forced"] += 1
                elif waited_ns >= self.sync_timeout_s * 1e9:
                    self.counts["u_timeout"] += 1
                else:
                    if not self.pending_held:
                        self.pending_held = True
                        self.counts["held"] += 1
                    return                            # later ticks wait behind this one
                self.counts["u_not_previous"] += 1
                u = self.u
            del self.pending[stamp]
            self.pending_held = False
            self._step(stamp, header, q, qd, u)

    def _step(self, stamp: int, header, q: np.ndarray, qd: np.ndarray, u: np.ndarray) -> None:
        start = time.perf_counter()
        pending = self.take_pending_params("observer")
        if pending is not None:
            self.observer = self.observer.with_gains(ObserverGains.from_mapping(pending, self.model.n))
            self.counts["gain_updates"] += 1
        dt = 1.0 / self.rate_hz if self.last_ns is None else (stamp - self.last_ns) * 1e-9
        terms = self.model.terms(q, qd)
        out, state = self.observer.step(self.state, dt=dt, qd=qd, F=terms.F, u=u)
        if not (all_finite(out.d_hat) and all_finite(out.qd_hat)):
            self.counts["bad_output"] += 1          # the state is not advanced
            return
        self.state = state
        self.last_ns = stamp
        self.pub.publish(joint_state(self.names, header, velocity=out.qd_hat, effort=out.d_hat))
        self.counts["steps"] += 1
        if self.sync:
            for old in [s for s in self.inputs if s < stamp]:
                del self.inputs[old]
            self.last_step_mono = time.monotonic_ns()
        self.compute_s = time.perf_counter() - start

    def _diag(self):
        values = dict(self.counts)
        values["sync_input"] = str(self.sync).lower()
        values["sync_input_timeout_ms"] = f"{self.sync_timeout_s * 1e3:.1f}"
        values["pending_ticks"] = len(self.pending)
        values["hold_max_ms"] = f"{self.hold_max_s * 1e3:.2f}"
        values["compute_ms"] = f"{self.compute_s * 1e3:.3f}"
        values["disturbance_estimate.subscribers"] = self.pub.get_subscription_count()
        values["d_hat"] = np.array2string(np.asarray(self.state.d_hat), precision=4)
        return Diagnostics.OK, "", values


def main(args=None) -> int:
    return run_node(ObserverNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
