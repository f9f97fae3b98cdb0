"""The control law (DOSMC, DOSMC without (16), GC-PID or ISMC) on the controlled coordinates.

Inputs (reliable, ``CONTROL_QOS``), names = the controlled coordinates (extra names ignored):

* ``topics.joint_states`` (``/soft_arm/joint_states``): ``q`` (position), ``qd`` (velocity);
* ``topics.disturbance_estimate`` (``/soft_arm/disturbance_estimate``): ``d_hat`` (effort);
* ``topics.reference`` (``/soft_arm/reference``): ``q_d`` (position), ``qd_d`` (velocity,
  zeros if empty), ``qdd_d`` (effort, zeros if empty).

Event-driven join: a tick is computed for stamp ``t_k`` once ``joint_states`` AND
``disturbance_estimate`` with exactly that stamp have arrived (whichever comes second
triggers; a few stamps are buffered). Ticks are computed in stamp order; a tick older than the
last computed one is dropped as late. ``dt`` = stamp difference to the previous computed tick
(``1 / scenario.rate_hz`` for the first), as ``ControlStack`` does offline.

Reference rule (``sync_reference``, default = ``use_sim_time``):

* ``false`` (wall clock): the latest reference received is used;
* ``true`` (lockstep with a simulated clock, the reference node publishing at every ``/clock``
  tick): a complete tick waits until a reference stamped at or after ``t_k`` has arrived and
  then uses the newest reference stamped at or before ``t_k`` (so the law sees ``q_d(t_k)``
  whichever message wins the race). If none arrives within ``reference_timeout_s`` (steady
  clock) the latest one is used and ``reference_late`` is counted.

Before the first reference nothing is published (diagnostics say so; the tick is dropped and
the law state does not advance). Non-finite, out-of-range or malformed inputs, and stamps
that lead the clock or do not advance: the input is dropped (a measurement with its tick;
but with the sim clock back before the last tick too, a looping replay or a restarted
simulation, ``SoftArmNode.time_restarted``, the law starts over from its initial state),
nothing published, counted by reason (``rejects.<input>.<reason>``, ``common.rejects``); a
non-finite law output likewise (the state is not advanced).

Outputs, all stamped ``t_k``: ``topics.control_input`` (``/soft_arm/control_input``, effort =
applied ``u``, velocity = unsaturated ``u_c``; published first, the observer needs it before the
next measurement), ``topics.generalized_forces`` (``/soft_arm/generalized_forces``, effort =
``tau``), ``topics.saturation_law`` (``/soft_arm/saturation_law``, position = ``zeta`` used this
tick, velocity = ``zeta`` after the update, effort = ``Delta_u``; zeros for laws without (16);
built and published only while somebody subscribes: nothing of the loop reads it).

Parameters: ``controller`` (dosmc | dosmc_nosat | gc_pid | ismc, start-up only); gains of every
law, ``dosmc.*``, ``gc_pid.*``, ``ismc.*`` (the laws' ``PARAMS``, vectors of the controlled size;
``dosmc_nosat`` uses ``dosmc.*``), all validated at start-up (exit 2 naming the parameter) and
live-changeable: a change is validated as a whole set by the law's own parser (for example
``dosmc.nu`` must lie in (0.5, 1)), rejected with the reason otherwise, and applied at the next
tick with ``with_gains`` (the law state is kept). ``sync_reference``, ``reference_timeout_s``
(0.1 s), ``topics.*``: start-up only.

Run: ``python -m soft_dosmc_ros.nodes.controller_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import bisect
import sys
import time
from collections import deque

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import JointState

from ..core.arrays import all_finite
from ..core.control.common import Reference
from ..core.control.dosmc import resolve_gain_rules
from ..core.control.factory import GAIN_SECTIONS, LAWS, make_gains, make_law
from ..core.errors import ConfigError
from .common import OUTPUT_QOS, Diagnostics, SoftArmNode, run_node, ewma_latency, reject_unknown_groups
from .common import InputRejected, read_joint_state
from .common.faults import FAULT_GROUP, CallbackFault
from .conversions import joint_state, ns_to_stamp, stamp_to_ns

NODE_NAME = "controller_node"
#: gains section -> law name used to validate it
SECTIONS = {"dosmc": "dosmc", "gc_pid": "gc_pid", "ismc": "ismc"}
GROUPS = {"scenario", "arm", "controller", "sync_reference", "reference_timeout_s", "topics",
          "use_sim_time", "qos_overrides", "start_type_description_service", *SECTIONS, FAULT_GROUP}
MAX_PENDING = 32
MAX_REFERENCES = 256


class ControllerNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        self.fault = CallbackFault(self)    # test-only hook, off unless set
        arm, self.rate_hz, controlled = self.scenario_arm()
        self.model = controlled
        self.names = list(self.model.coordinate_names)
        n = self.n = self.model.n

        self.controller = self.declare_value("controller", "dosmc", "control law (start-up only)")
        if self.controller not in LAWS:
            raise ConfigError(f"controller: expected one of {list(LAWS)}, got {self.controller!r}")
        dt = 1.0 / self.rate_hz
        for section in SECTIONS:        # dosmc.kappa1: "auto" is resolved here, once
            rules = ((lambda values: resolve_gain_rules(values, controlled, dt, prefix="dosmc."))
                     if section == "dosmc" else None)
            self.declare_specs(section, GAIN_SECTIONS[section][1], size=n, rules=rules)
        for section, law in SECTIONS.items():     # the laws' own cross-checks (e.g. 0.5 < nu < 1)
            make_gains(law, self.params(section), n)
        self.section = GAIN_SECTIONS[self.controller][0]
        self.law = make_law(self.controller, make_gains(self.controller, self.params(self.section), n),
                            self.model.actuation.saturate)
        self.law_state = self.law.initial_state(n)
        self.get_logger().info(f"running {self.controller} on {self.names}")

        use_sim_time = bool(self.get_parameter("use_sim_time").value)
        self.sync = bool(self.declare_value(
            "sync_reference", use_sim_time,
            "wait for the reference of each tick's stamp (lockstep); default use_sim_time"))
        # On simulated time (lockstep) the plant waits up to 1 s for each answer, so a late
        # reference on a loaded machine is worth waiting for; on wall time 0.1 s.
        self.reference_timeout_s = float(self.declare_value(
            "reference_timeout_s", 0.8 if use_sim_time else 0.1,
            "sync_reference: longest wait for a reference (steady s)"))
        if not self.reference_timeout_s > 0.0:
            raise ConfigError(f"reference_timeout_s: expected a positive value, got "
                              f"{self.reference_timeout_s!r}")

        self.pub_u = self.create_publisher(
            JointState, self.declare_topic("control_input", "/soft_arm/control_input"), OUTPUT_QOS)
        self.pub_tau = self.create_publisher(
            JointState, self.declare_topic("generalized_forces", "/soft_arm/generalized_forces"),
            OUTPUT_QOS)
        self.pub_zeta = self.create_publisher(
            JointState, self.declare_topic("saturation_law", "/soft_arm/saturation_law"), OUTPUT_QOS)
        self.subscribe(JointState, self.declare_topic("reference", "/soft_arm/reference"),
                       self._on_reference, watch_timeout_s=1.0, watch_name="reference")
        self.subscribe(JointState, self.declare_topic("disturbance_estimate",
                                                      "/soft_arm/disturbance_estimate"),
                       self._on_d_hat, watch_timeout_s=0.1, watch_name="disturbance_estimate")
        self.subscribe(JointState, self.declare_topic("joint_states", "/soft_arm/joint_states"),
                       self._on_state, watch_timeout_s=0.1, watch_name="joint_states")

        self.ticks: dict[int, dict] = {}
        self.ref_stamps: deque = deque(maxlen=MAX_REFERENCES)
        self.refs: deque = deque(maxlen=MAX_REFERENCES)
        self.last_ns = None
        self.counts = {"ticks": 0, "bad_state": 0, "bad_d_hat": 0, "bad_reference": 0,
                       "bad_output": 0, "late": 0, "dropped_incomplete": 0, "no_reference": 0,
                       "reference_late": 0, "saturated_ticks": 0, "gain_updates": 0}
        self.extras: dict = {}               # the last tick's law extras (zeta on /diagnostics)
        self.compute_s = 0.0
        self.tick_latency_s = None
        if self.sync:
            self.every(min(1.0 / self.rate_hz, self.reference_timeout_s) / 2.0, self._flush,
                       steady=True, name="reference wait")
        self.diagnostics = Diagnostics(self)
        for name in ("joint_states", "disturbance_estimate", "reference"):
            self.diagnostics.add_watch(self.watches[name])
        self.diagnostics.add_task(self._diag)
        self.add_on_set_parameters_callback(self._validate_live)

    # ------------------------------------------------------------------ live parameters
    def _validate_live(self, parameters) -> SetParametersResult:
        changes: dict[str, list] = {}
        for p in parameters:
            if p.name == "use_sim_time":
                continue
            section = p.name.split(".", 1)[0]
            if section not in SECTIONS or "." not in p.name:
                return SetParametersResult(successful=False, reason=(
                    f"{p.name}: read at start-up only; restart {NODE_NAME} to change it"))
            changes.setdefault(section, []).append(p)
        for section, params in changes.items():
            group = self._groups[section]
            with group.lock:
                merged = dict(group.values if group.pending is None else group.pending)
            try:
                for p in params:
                    local = group.local_name(p.name)
                    if local is None:
                        raise ConfigError(f"{p.name}: not a parameter of {section}")
                    merged[local] = group.parse(local, p.value)
                make_gains(SECTIONS[section], merged, self.n)
            except ValueError as error:
                return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    def _apply_pending_gains(self) -> None:
        for section in SECTIONS:
            pending = self.take_pending_params(section)
            if pending is not None and section == self.section:
                self.law = self.law.with_gains(make_gains(self.controller, pending, self.n))
                self.counts["gain_updates"] += 1

    # ------------------------------------------------------------------ inputs
    def _entry(self, stamp: int, input_name: str):
        if self.time_restarted(stamp, self.last_ns):     # the first tick again
            self.law_state = self.law.initial_state(self.n)
            self.last_ns = None
            self.ticks.clear()
        if self.last_ns is not None and stamp <= self.last_ns:
            self.counts["late"] += 1
            self.reject(input_name, InputRejected(
                "stamp_not_advancing", f"stamp {stamp} ns, last tick {self.last_ns} ns"))
            return None
        entry = self.ticks.get(stamp)
        if entry is None:
            entry = self.ticks[stamp] = {}
            while len(self.ticks) > MAX_PENDING:
                del self.ticks[min(self.ticks)]
                self.counts["dropped_incomplete"] += 1
        return entry

    def _latency(self, watch_name: str, stamp: int) -> int:
        """Fold the input's latency into its watch; returns the node clock it read (ns)."""
        now = self.now_ns()
        ewma_latency(self.watches[watch_name], (now - stamp) * 1e-9)
        return now

    def _on_state(self, msg: JointState) -> None:
        self.fault.check()
        stamp = stamp_to_ns(msg.header.stamp)
        now = self._latency("joint_states", stamp)
        arrays = self.read_stamped("joint_states", msg, self.names, ("position", "velocity"),
                                   stamp, now)
        if arrays is None:
            self.counts["bad_state"] += 1
            self.ticks.pop(stamp, None)
            return
        q, qd = arrays.position, arrays.velocity
        entry = self._entry(stamp, "joint_states")
        if entry is not None:
            entry["q"], entry["qd"] = q, qd
            self._check_ready(entry)

    def _on_d_hat(self, msg: JointState) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        now = self._latency("disturbance_estimate", stamp)
        arrays = self.read_stamped("disturbance_estimate", msg, self.names, ("effort",), stamp,
                                   now)
        if arrays is None:
            self.counts["bad_d_hat"] += 1
            self.ticks.pop(stamp, None)
            return
        d_hat = arrays.effort
        entry = self._entry(stamp, "disturbance_estimate")
        if entry is not None:
            entry["d_hat"] = d_hat
            self._check_ready(entry)

    def _on_reference(self, msg: JointState) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        try:
            arrays = read_joint_state(msg, self.names, need=("position",),
                                      optional=("velocity", "effort"))
        except InputRejected as error:
            self.counts["bad_reference"] += 1
            self.reject("reference", error)
            return
        q_d = arrays.position
        qd_d = np.zeros(self.n) if arrays.velocity is None else arrays.velocity
        qdd_d = np.zeros(self.n) if arrays.effort is None else arrays.effort
        if self.ref_stamps and stamp < self.ref_stamps[-1]:   # time jumped back: start over
            self.ref_stamps.clear()
            self.refs.clear()
        self.ref_stamps.append(stamp)
        self.refs.append(Reference(q_d, qd_d, qdd_d))
        self._flush()

    def _check_ready(self, entry: dict) -> None:
        if "q" in entry and "d_hat" in entry and "ready_ns" not in entry:
            entry["ready_ns"] = time.monotonic_ns()
            self._flush()

    # ------------------------------------------------------------------ ticks
    def _reference_for(self, stamp: int, waited_ns: int):
        """(reference or None, wait): the reference the tick at ``stamp`` uses (module doc)."""
        if not self.refs:
            if self.sync and waited_ns < self.reference_timeout_s * 1e9:
                return None, True
            return None, False
        if not self.sync:
            return self.refs[-1], False
        if self.ref_stamps[-1] < stamp:
            if waited_ns < self.reference_timeout_s * 1e9:
                return None, True
            self.counts["reference_late"] += 1
            return self.refs[-1], False
        i = bisect.bisect_right(self.ref_stamps, stamp) - 1
        return self.refs[max(i, 0)], False

    def _flush(self) -> None:
        now = time.monotonic_ns()
        for stamp in sorted(self.ticks):
            entry = self.ticks[stamp]
            if "ready_ns" not in entry:
                continue
            reference, wait = self._reference_for(stamp, now - entry["ready_ns"])
            if wait:
                return                       # keep stamp order: later ticks wait behind it
            del self.ticks[stamp]
            if reference is None:
                self.counts["no_reference"] += 1
                continue
            self._compute(stamp, entry, reference)

    def _compute(self, stamp: int, entry: dict, reference: Reference) -> None:
        start = time.perf_counter()
        self._apply_pending_gains()
        dt = 1.0 / self.rate_hz if self.last_ns is None else (stamp - self.last_ns) * 1e-9
        q, qd = entry["q"], entry["qd"]
        terms = self.model.terms(q, qd)
        out, new_state = self.law.step(self.law_state, dt=dt, q=q, qd=qd, reference=reference,
                                       terms=terms, d_hat=entry["d_hat"])
        if not (all_finite(out.tau) and all_finite(out.u) and all_finite(out.u_c)):
            self.counts["bad_output"] += 1
            return
        self.law_state = new_state
        self.last_ns = stamp
        for older in [s for s in self.ticks if s <= stamp]:
            del self.ticks[older]
            self.counts["dropped_incomplete"] += 1
        header = ns_to_stamp(stamp)
        self.pub_u.publish(joint_state(self.names, header, velocity=out.u_c, effort=out.u))
        self.pub_tau.publish(joint_state(self.names, header, effort=out.tau))
        if self.pub_zeta.get_subscription_count():     # a diagnostic topic: built when heard
            zeta, zeta_next = self._zeta(out.extras)
            self.pub_zeta.publish(joint_state(self.names, header, position=zeta,
                                              velocity=zeta_next, effort=out.delta_u))
        self.extras = out.extras
        self.counts["ticks"] += 1
        if any(out.saturated.tolist()):
            self.counts["saturated_ticks"] += 1
        self.compute_s = time.perf_counter() - start
        self.tick_latency_s = (self.now_ns() - stamp) * 1e-9

    def _zeta(self, extras: dict) -> tuple[np.ndarray, np.ndarray]:
        """``(zeta used this tick, zeta after the update)`` of a law's extras; zeros for a law
        without the saturation law."""
        zeta = np.asarray(extras.get("zeta", np.zeros(self.n)), dtype=float)
        return zeta, np.asarray(extras.get("zeta_next", zeta), dtype=float)

    def _diag(self):
        values = dict(self.counts)
        values.update({"controller": self.controller, "sync_reference": str(self.sync).lower(),
                       "pending_ticks": len(self.ticks), "compute_ms": f"{self.compute_s * 1e3:.3f}",
                       "zeta": np.array2string(self._zeta(self.extras)[1], precision=4)})
        values["control_input.subscribers"] = self.pub_u.get_subscription_count()
        values["generalized_forces.subscribers"] = self.pub_tau.get_subscription_count()
        if self.tick_latency_s is not None:
            values["tick_latency_ms"] = f"{self.tick_latency_s * 1e3:.2f}"
        if not self.refs:
            return Diagnostics.WARN, "no reference received yet: publishing nothing", values
        return Diagnostics.OK, "", values


def main(args=None) -> int:
    return run_node(ControllerNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
