"""The sliding-mode disturbance observer (4) on the controlled coordinates.

Inputs (reliable, ``CONTROL_QOS``):

* ``topics.control_input`` (``/soft_arm/control_input``, ``JointState``): effort = the applied
  virtual input ``u`` of the controlled coordinates, published by ``controller_node``; the
  last one received is kept (zeros before any);
* ``topics.joint_states`` (``/soft_arm/joint_states``): every message is one observer step.

One step per ``joint_states`` message, as ``ControlStack.step`` does offline: the controlled
coordinates are selected by name, the nominal terms of the controlled sub-arm are evaluated at
``(q, qd)``, and the observer integrates over ``dt`` = the stamp difference to the previous
step (``1 / scenario.rate_hz`` for the first) with the LAST received ``u`` (the input applied
during that interval). The result goes out on ``topics.disturbance_estimate``
(``/soft_arm/disturbance_estimate``): effort = ``d_hat``, velocity = ``qd_hat``, names = the
controlled coordinates, stamp = the ``joint_states`` stamp (the controller joins on it).

The ``control_input`` subscription is created first so that, when both inputs are waiting,
``u`` of the previous tick is taken before the next measurement. Diagnostics count steps where
the held ``u`` was not stamped with the previous step's stamp (``u_not_previous``).

Non-finite or malformed measurements, and stamps that do not advance, are dropped and counted
(the observer state is unchanged). Gains: ``observer.*`` (``core.observer.PARAMS``, vectors of
the controlled size), live-changeable; a change is applied at the next message with
``with_gains`` and the observer state kept. Everything else is read at start-up only.

Run: ``python -m soft_dosmc_ros.nodes.observer_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import sys
import time

import numpy as np
from sensor_msgs.msg import JointState

from ..core.config import Section
from ..core.model import arm_from_section
from ..core.observer import PARAMS as OBSERVER_PARAMS, ObserverGains, SlidingModeObserver
from .common import CONTROL_QOS, Diagnostics, SoftArmNode, run_node, ewma_latency, read_only_except, reject_unknown_groups
from .conversions import from_joint_state, joint_state, stamp_to_ns

NODE_NAME = "observer_node"
GROUPS = {"scenario", "arm", "observer", "topics", "use_sim_time", "qos_overrides",
          "start_type_description_service"}
LIVE_PREFIXES = ("observer.",)






class ObserverNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        arm = arm_from_section(Section(self.param_tree("arm"), "arm"))
        scenario = Section(self.param_tree("scenario"), "scenario")
        self.rate_hz = scenario.float("rate_hz", 100.0, min=1.0, max=2000.0)
        segments = scenario.str_list("controlled_segments", list(arm.segment_names))
        self.model = arm.subarm(segments)
        self.names = list(self.model.coordinate_names)
        n = self.model.n
        values = self.declare_specs("observer", OBSERVER_PARAMS, size=n)
        self.observer = SlidingModeObserver(ObserverGains.from_mapping(values, n))
        self.state = self.observer.initial_state(n)

        self.u = np.zeros(n)
        self.u_stamp = None
        self.last_ns = None
        self.counts = {"steps": 0, "bad_measurement": 0, "bad_input": 0, "stamp_not_advancing": 0,
                       "u_not_previous": 0, "gain_updates": 0}
        self.compute_s = 0.0

        self.pub = self.create_publisher(
            JointState, self.declare_topic("disturbance_estimate", "/soft_arm/disturbance_estimate"),
            CONTROL_QOS)
        # control_input first: when both are ready, the previous tick's u is taken first
        self.subscribe(JointState, self.declare_topic("control_input", "/soft_arm/control_input"),
                       self._on_input, watch_timeout_s=0.5, watch_name="control_input")
        self.subscribe(JointState, self.declare_topic("joint_states", "/soft_arm/joint_states"),
                       self._on_state, watch_timeout_s=0.1, watch_name="joint_states")
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add_watch(self.watches["joint_states"])
        self.diagnostics.add_watch(self.watches["control_input"])
        self.diagnostics.add_task(self._diag)
        self.add_on_set_parameters_callback(read_only_except(NODE_NAME, LIVE_PREFIXES))

    # ------------------------------------------------------------------ inputs
    def _on_input(self, msg: JointState) -> None:
        effort = from_joint_state(msg, self.names).effort
        if effort is None or not np.isfinite(effort).all():
            self.counts["bad_input"] += 1
            raise ValueError("control_input: effort (u) missing or not finite")
        self.u = effort
        self.u_stamp = stamp_to_ns(msg.header.stamp)

    def _on_state(self, msg: JointState) -> None:
        stamp = stamp_to_ns(msg.header.stamp)
        ewma_latency(self.watches["joint_states"],
                      (self.get_clock().now().nanoseconds - stamp) * 1e-9)
        pending = self.take_pending_params("observer")
        if pending is not None:
            self.observer = self.observer.with_gains(ObserverGains.from_mapping(pending, self.model.n))
            self.counts["gain_updates"] += 1
        try:
            arrays = from_joint_state(msg, self.names)
        except ValueError:
            self.counts["bad_measurement"] += 1
            raise
        q, qd = arrays.position, arrays.velocity
        if q is None or qd is None or not (np.isfinite(q).all() and np.isfinite(qd).all()):
            self.counts["bad_measurement"] += 1
            return
        if self.last_ns is not None and stamp <= self.last_ns:
            self.counts["stamp_not_advancing"] += 1
            return
        dt = 1.0 / self.rate_hz if self.last_ns is None else (stamp - self.last_ns) * 1e-9
        if self.last_ns is not None and self.u_stamp != self.last_ns:
            self.counts["u_not_previous"] += 1
        start = time.perf_counter()
        terms = self.model.terms(q, qd)
        out, self.state = self.observer.step(self.state, dt=dt, qd=qd, F=terms.F, u=self.u)
        self.last_ns = stamp
        self.pub.publish(joint_state(self.names, msg.header.stamp, velocity=out.qd_hat,
                                     effort=out.d_hat))
        self.counts["steps"] += 1
        self.compute_s = time.perf_counter() - start

    def _diag(self):
        values = dict(self.counts)
        values["compute_ms"] = f"{self.compute_s * 1e3:.3f}"
        values["disturbance_estimate.subscribers"] = self.pub.get_subscription_count()
        values["d_hat"] = np.array2string(np.asarray(self.state.d_hat), precision=4)
        return Diagnostics.OK, "", values


def main(args=None) -> int:
    return run_node(ObserverNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
