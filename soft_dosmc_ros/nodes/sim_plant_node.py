"""The simulated hardware: pressure regulator + true PCC arm + emulated motion capture.

It stands in for the VTEM terminal and the mocap system. The true arm, the plant and the
emulated mocap are built exactly as :func:`core.simulation.closed_loop.run_closed_loop`
builds them (``make_plant``, ``MocapEmulator``, one ``numpy.random.default_rng(seed)`` shared
by the mocap noise and the regulator noise), so a lockstep run reproduces the offline loop.

Topics (all names are parameters ``topics.*``):

    in   /soft_arm/pressure_command            Float64MultiArray, Pa, one per actuator (reliable)
    in   /soft_arm/reference                    JointState (lockstep only: tick handshake, below)
    out  /vrpn_mocap/<rigid_body>/pose          PoseStamped per segment, best effort, stamp = capture
                                                time; a dropped body is not published in that frame
    out  /soft_arm/pressure_measured            Float64MultiArray, Pa (regulator measurement)
    out  /soft_arm/ground_truth/joint_states    JointState q, qd of the full true arm
    out  /soft_arm/ground_truth/disturbance     JointState effort = true lumped d (3) of the
                                                controlled coordinates, as run_closed_loop computes it
    out  /clock                                 rosgraph_msgs/Clock (lockstep only)
    out  /diagnostics

Parameters: the shared ``/**`` section (``scenario``, ``arm``) and ``sim_plant_node: plant``
(integrator, scale, regulator, mocap, ...: read by ``load_scenario`` unchanged) plus these
node-only keys, which ``load_scenario`` does not know and therefore never come from a scenario
file's ``plant`` mapping but from ``-p`` overrides (or a node-only parameter file):

    lockstep                   bool   false   shorthand for plant.mode:=lockstep
    plant.mode                 str    realtime | lockstep
    plant.duration_s           float  0.0     0 = scenario.duration_s
    plant.exit_at_end          bool   false   request shutdown (exit 0) after SIM DONE
    plant.command_timeout_s    float  0.08    realtime: vent when no command for this long
    plant.lockstep_timeout_s   float  1.0     lockstep: wait for the answer of a frame
    plant.reference_timeout_s  float  0.5     lockstep: wait for the reference of a tick
    plant.wait_for_reference   bool   true    lockstep: do the reference handshake
    plant.skip_incomplete      bool   true    lockstep: expect no answer to an incomplete frame
    plant.start_delay_s        float  0.5     lockstep: settle time once the chain is matched
    plant.confirm_matched      bool   false   lockstep: wait for both ends of every link
    plant.confirm_timeout_s    float  30.0    ... at most this long, then start with a warning
    plant.frame_id             str    "world"

Real-time mode: a steady-clock timer at ``plant.mocap.rate_hz`` (at most 500 Hz) integrates the
plant to the elapsed wall time with the command held, captures and publishes a frame. A command
is applied when it arrives (the plant is first integrated to the arrival time with the previous
one). A command of the wrong length or with a non-finite value is replaced by the vent
command (all zero; counted: ``rejects.pressure_command.<reason>``); values below zero or
above the ceiling are the regulator model's to clamp, as the VTEM guard does; with no command
for ``command_timeout_s`` the plant vents until the next one. The emulated ``mocap.latency_s``
is not added in this mode: the real
graph's latency takes its place. Stamps are ROS (system) time.

In both modes, a simulated arm that leaves its model's range (``SimulationError``: a segment
shortened to zero length, a non-finite state) stops the node with a fatal log line saying
when and how, and exit status 1, so that ``run_sim.sh`` reports the failure instead of a
graph whose plant silently stopped publishing.

Lockstep protocol (``plant.mode: lockstep``), with ``t_k = k / rate`` and stamps = ``t_k``:

1. start: wait until ``pressure_command`` has a publisher and every mocap topic a subscriber,
   with ``confirm_matched`` until every link on those topics, ``/clock``, the reference and
   ``wait_for_graph``'s topics is matched at both ends as each node reports it in its
   diagnostics (``common.MatchGate``; a reader that has not matched yet drops tick 0), then
   ``start_delay_s`` more (the other links of the chain match meanwhile);
2. tick k: publish ``/clock = t_k``; if a reference publisher exists and
   ``wait_for_reference``, wait (<= ``reference_timeout_s``) for a ``/soft_arm/reference``
   with stamp >= t_k, so the controller holds the reference of this tick before the frame
   arrives (after 3 consecutive misses the handshake is dropped with a warning).
   ``scripts/run_sim.sh`` turns it off: ``controller_node`` with ``sync_reference`` waits
   for the reference stamped ``t_k`` itself, so the handshake only adds two hops per tick;
3. publish the mocap frame of t_k (noise and drops from the shared rng, exactly as
   offline), then ground truth and the disturbance at t_k and ``pressure_measured``;
4. the answer: the first ``pressure_command`` arriving after the frame answers it
   (Float64MultiArray has no header, so arrival order is the matching rule). An incomplete
   frame (a body dropped) gets no answer offline (the estimator skips it), so with
   ``skip_incomplete`` the plant does not wait for one. A complete frame not answered within
   ``lockstep_timeout_s`` is logged and treated like a skipped tick. In both cases the
   previous command stays applied: the offline rule. Commands arriving while no answer is
   expected are counted as stray and ignored;
5. the answer is applied at ``t_k + mocap.latency_s`` (the plant integrates the interval
   piecewise, through the same pending queue as the offline loop; ``[t_k, t_k + latency)``
   is integrated right after the frame is sent, while the chain computes), the plant advances to
   ``t_{k+1}``; repeat until ``duration_s``, then log ``SIM DONE`` (and exit 0 with
   ``exit_at_end``).

The other nodes run with ``use_sim_time:=true``; this node never does (it owns the clock).

Run: ``python -m soft_dosmc_ros.nodes.sim_plant_node --ros-args --params-file
config/paper_experiment.yaml -p lockstep:=true``.
"""
from __future__ import annotations

import sys
import time
from collections import deque
from typing import Optional

import numpy as np
from geometry_msgs.msg import PoseStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..core.config import Section
from ..core.errors import ConfigError, SimulationError
from ..core.model import arm_from_section
from ..core.params import ParamSpec
from ..core.simulation.closed_loop import make_plant
from ..core.simulation.mocap import MocapEmulator
from ..core.simulation.scenario import load_scenario
from .common import CONTROL_QOS, OUTPUT_QOS, SENSOR_QOS, Diagnostics, MatchGate, SoftArmNode, run_node
from .common import InputRejected, check_command
from .conversions import float_array, joint_state, matrix_to_pose, ns_to_stamp, stamp_to_ns

NODE_SPECS = (
    ParamSpec("mode", "str", "realtime", "realtime: wall-clock timer; lockstep: owns /clock",
              choices=("realtime", "lockstep")),
    ParamSpec("duration_s", "float", 0.0, "simulated duration, s (0 = scenario.duration_s)",
              low=0.0, high=1e6),
    ParamSpec("exit_at_end", "bool", False, "exit (status 0) after SIM DONE"),
    # 0.08 s like pressure_node's watchdog (the driver's is 0.1 s on the arm): a dead or
    # stopped pressure_node vents the simulated chambers within 100 ms of its last command
    # (it was 0.5 s, benchmarks/fault_matrix.py measured the pressure_node rows so)
    ParamSpec("command_timeout_s", "float", 0.08, "realtime: vent after this long without a "
              "command, s", positive=True, high=60.0),
    ParamSpec("lockstep_timeout_s", "float", 1.0, "lockstep: wait for a frame's answer, s",
              positive=True, high=600.0),
    ParamSpec("reference_timeout_s", "float", 0.5, "lockstep: wait for a tick's reference, s",
              positive=True, high=600.0),
    ParamSpec("wait_for_reference", "bool", True, "lockstep: reference handshake per tick"),
    ParamSpec("skip_incomplete", "bool", True, "lockstep: expect no answer to incomplete frames"),
    ParamSpec("start_delay_s", "float", 0.5, "lockstep: settle time after matching, s",
              low=0.0, high=60.0),
    ParamSpec("confirm_matched", "bool", False, "lockstep: before tick 0, wait until every "
              "link is matched at both ends, as the nodes' diagnostics report it"),
    ParamSpec("confirm_timeout_s", "float", 30.0, "lockstep: longest wait for confirm_matched, s",
              positive=True, high=600.0),
    ParamSpec("frame_id", "str", "world", "frame_id of the mocap poses"),
)
NODE_KEYS = frozenset(spec.name for spec in NODE_SPECS)
MAX_REALTIME_RATE_HZ = 500.0
_NS = 1_000_000_000
_REFERENCE_MISSES_TOLERATED = 3


def scenario_from_parameters(tree: dict):
    """A :class:`Scenario` from this node's parameters (``/**`` plus its own section).

    ``load_scenario`` wants every node's section; the plant needs only ``scenario``, ``arm``
    and ``plant``. The reference section is a placeholder on the controlled coordinates (the
    plant never evaluates it); the node-only ``plant.*`` keys are removed first.
    """
    if "arm" not in tree:
        raise ConfigError("arm: the plant needs the arm section (pass the scenario file)")
    shared = {"scenario": dict(tree.get("scenario", {})), "arm": tree["arm"]}
    plant = {k: v for k, v in dict(tree.get("plant", {})).items() if k not in NODE_KEYS}
    arm = arm_from_section(Section(tree["arm"], "arm"))
    segments = shared["scenario"].get("controlled_segments", list(arm.segment_names))
    names = list(arm.subarm(list(segments)).coordinate_names)
    document = {
        "/**": {"ros__parameters": shared},
        "sim_plant_node": {"ros__parameters": {"plant": plant}},
        "reference_node": {"ros__parameters": {"reference": {
            "kind": "steps", "coordinates": names, "times_s": [0.0],
            "values": [0.0] * len(names)}}},
    }
    return load_scenario(document)


class SimPlantNode(SoftArmNode):
    NODE_NAME = "sim_plant_node"

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", self.NODE_NAME), **kwargs)
        lockstep_flag = bool(self.declare_value("lockstep", False, "shorthand for plant.mode:=lockstep"))
        self._wait_for_graph = []
        for entry in self.declare_value("wait_for_graph", [""], "lockstep: topic:publishers:"
                                        "subscribers that must be in the graph before tick 0"):
            if not entry:
                continue
            try:
                topic, pubs, subs = entry.rsplit(":", 2)
                self._wait_for_graph.append((topic, int(pubs), int(subs)))
            except ValueError as err:
                raise ValueError(f"wait_for_graph: expected 'topic:publishers:subscribers', "
                                 f"got {entry!r}") from err
        self.cfg = self.declare_specs("plant", NODE_SPECS, strict=False)
        self.lockstep = lockstep_flag or self.cfg["mode"] == "lockstep"
        if self.get_parameter("use_sim_time").value:
            raise ConfigError("use_sim_time: the simulated plant owns the clock; run it with "
                              "use_sim_time:=false")

        self.scenario = scenario_from_parameters(self.param_tree(""))
        sc = self.scenario
        self.plant = make_plant(sc)
        self.mocap = MocapEmulator(self.plant.arm, sc.plant.mocap)
        self.rng = np.random.default_rng(sc.seed)
        self.rate_hz = self.mocap.rate_hz
        self.dt = 1.0 / self.rate_hz
        if self.lockstep and abs(self.rate_hz - sc.rate_hz) > 1e-9:
            raise ConfigError(f"plant.mocap.rate_hz: expected scenario.rate_hz ({sc.rate_hz}) in "
                              f"lockstep mode (the chain is driven by mocap), got {self.rate_hz}")
        if not self.lockstep and self.rate_hz > MAX_REALTIME_RATE_HZ:
            raise ConfigError(f"plant.mocap.rate_hz: expected at most {MAX_REALTIME_RATE_HZ} Hz "
                              f"in realtime mode, got {self.rate_hz}")
        self.duration_s = self.cfg["duration_s"] or sc.duration_s
        self.n_ticks = int(round(self.duration_s * sc.rate_hz))
        self.latency = self.mocap.latency
        self.idx = sc.controlled_index
        self.m = self.plant.m
        self.full_names = list(self.plant.arm.coordinate_names)
        self.controlled_names = list(sc.controlled.coordinate_names)

        self.state = self.plant.initial_state(sc.plant.initial_q)
        self.command = np.zeros(self.m)            # vent, as the offline loop starts
        self.p_measured = self.state.p_actual.copy()
        self.pending: deque = deque()              # (apply time, command), lockstep

        # publishers
        frame_id = self.cfg["frame_id"]
        prefix = self.declare_topic("mocap_prefix", "/vrpn_mocap").rstrip("/")
        self.bodies = [seg.rigid_body or seg.name for seg in self.plant.arm.segments]
        self.mocap_pubs = [self.create_publisher(PoseStamped, f"{prefix}/{body}/pose", SENSOR_QOS)
                           for body in self.bodies]
        self.pose_msgs = []
        for _ in self.bodies:
            msg = PoseStamped()
            msg.header.frame_id = frame_id
            self.pose_msgs.append(msg)
        self.pressure_pub = self.create_publisher(
            Float64MultiArray, self.declare_topic("pressure_measured", "/soft_arm/pressure_measured"),
            OUTPUT_QOS)
        self.truth_pub = self.create_publisher(
            JointState, self.declare_topic("ground_truth_joint_states",
                                           "/soft_arm/ground_truth/joint_states"), OUTPUT_QOS)
        self.disturbance_pub = self.create_publisher(
            JointState, self.declare_topic("ground_truth_disturbance",
                                           "/soft_arm/ground_truth/disturbance"), OUTPUT_QOS)
        self.command_topic = self.declare_topic("pressure_command", "/soft_arm/pressure_command")
        self.reference_topic = self.declare_topic("reference", "/soft_arm/reference")
        self.command_sub = self.subscribe(Float64MultiArray, self.command_topic,
                                          self._on_command,
                                          CONTROL_QOS, watch_name="pressure_command",
                                          watch_timeout_s=None if self.lockstep
                                          else self.cfg["command_timeout_s"])

        # bookkeeping for diagnostics
        self.commands = 0
        self.invalid_commands = 0
        self.stray_commands = 0
        self.answer_timeouts = 0
        self.reference_timeouts = 0
        self.skipped_frames = 0
        self.vented_by_timeout = False
        self.done = False
        self.k = 0
        self._wall_start: Optional[float] = None
        self.diagnostics = Diagnostics(self, hardware_id="sim_plant")
        # nothing here is applied live: a change is refused with the reason, never accepted
        # and silently ignored
        self.refuse_live_changes()
        self.diagnostics.add_watch(self.watches["pressure_command"])
        self.diagnostics.add_task(self._diagnostic_values)

        if self.lockstep:
            self.clock_pub = self.create_publisher(Clock, "/clock", CONTROL_QOS)
            self.reference_sub = self.create_subscription(
                JointState, self.reference_topic,
                self.guard(self._on_reference, "reference"),
                CONTROL_QOS)
            self.phase = "starting"
            self._matched_since: Optional[float] = None
            self._last_wait_log = time.monotonic()
            self._deadline = 0.0
            self._reference_wait = self.cfg["wait_for_reference"]
            self._reference_misses = 0
            self._gate: Optional[MatchGate] = None
            self._gate_since: Optional[float] = None
            self._gate_next = 0.0
            if self.cfg["confirm_matched"]:
                requirements = {topic: subs for topic, _pubs, subs in self._wait_for_graph}
                for topic in [pub.topic_name for pub in self.mocap_pubs]:
                    requirements[topic] = max(1, requirements.get(topic, 0))
                for topic in (self.command_sub.topic_name, "/clock",
                              self.reference_sub.topic_name):
                    requirements.setdefault(topic, 0)
                self._gate = MatchGate(self, requirements)
            self.every(0.002, self._lockstep_poll, steady=True, name="lockstep poll")
        else:
            self._steady0 = time.monotonic_ns()
            self._last_command_ns: Optional[int] = None
            self.every(self.dt, self._realtime_tick, steady=True, name="realtime tick")
        self.get_logger().info(
            f"{'lockstep' if self.lockstep else 'realtime'} plant of scenario '{sc.name}': "
            f"{self.plant.arm.n} coordinates, {self.m} actuators, mocap {self.rate_hz:g} Hz on "
            f"{', '.join(self.bodies)}, duration {self.duration_s:g} s, seed {sc.seed}")

    # ------------------------------------------------------------------ shared pieces

    #: the simulated arm left its model's range: every later tick would fail the same way,
    #: and a graph without a plant must not look alive (SoftArmNode.guard)
    FATAL_ERRORS = (SimulationError,)

    def fatal_message(self, error: BaseException) -> str:
        return f"stopping the simulation at tick {self.k}: {error}"

    def _parse_command(self, msg: Float64MultiArray) -> np.ndarray:
        self.commands += 1
        try:
            command = check_command(msg.data, self.m)
        except InputRejected as error:
            self.invalid_commands += 1      # vented, as the regulator model does on a NaN
            self.reject("pressure_command", error)
            return np.zeros(self.m)
        return command

    def _publish_tick(self, stamp_ns: int, t: float) -> bool:
        """The mocap frame at plant time ``t``, then ground truth, disturbance and measured
        pressure; returns whether the frame is complete. The frame goes first because the
        chain waits for it; the ground truth (two model evaluations) is for evaluation only."""
        state = self.state
        frame = self.mocap.capture(t, state.q, self.rng)
        for i, pub in enumerate(self.mocap_pubs):
            if not frame.valid[i]:
                continue
            msg = self.pose_msgs[i]
            ns_to_stamp(stamp_ns, out=msg.header.stamp)
            matrix_to_pose(frame.poses[i], out=msg.pose)
            pub.publish(msg)
        stamp = ns_to_stamp(stamp_ns)
        self.truth_pub.publish(joint_state(self.full_names, stamp, position=state.q,
                                           velocity=state.qd))
        qdd = self.plant.accelerations(t, state.q, state.qd, state.p_actual)
        nominal = self.scenario.controlled.terms(state.q[self.idx], state.qd[self.idx])
        tau = (self.plant.arm.A @ state.p_actual)[self.idx]
        d_true = qdd[self.idx] - nominal.F - nominal.solve(tau)
        self.disturbance_pub.publish(joint_state(self.controlled_names, stamp, effort=d_true))
        self.pressure_pub.publish(float_array(self.p_measured))
        return bool(np.all(frame.valid)) and bool(np.isfinite(frame.poses).all())

    def _diagnostic_values(self):
        values = {"mode": "lockstep" if self.lockstep else "realtime",
                  "sim_time_s": f"{self.state.t:.3f}", "tick": str(self.k),
                  "commands": str(self.commands), "invalid_commands": str(self.invalid_commands),
                  "command_max_pa": f"{float(np.max(self.command)) if self.m else 0.0:.0f}"}
        level, message = Diagnostics.OK, ""
        if self.lockstep:
            values.update(phase=self.phase, answer_timeouts=str(self.answer_timeouts),
                          reference_timeouts=str(self.reference_timeouts),
                          stray_commands=str(self.stray_commands),
                          skipped_frames=str(self.skipped_frames))
            if self._wall_start is not None and self.state.t > 0.0:
                values["realtime_factor"] = f"{self.state.t / (time.monotonic() - self._wall_start):.2f}"
            if self.answer_timeouts:
                level, message = Diagnostics.WARN, f"{self.answer_timeouts} unanswered frame(s)"
        elif self.vented_by_timeout:
            level, message = Diagnostics.WARN, "no pressure command: venting"
        return level, message, values

    def _sim_done(self) -> None:
        if self.done:
            return
        self.done = True
        self.get_logger().info(
            f"SIM DONE t={self.state.t:.3f} s ticks={self.k} commands={self.commands} "
            + (f"answer_timeouts={self.answer_timeouts} stray={self.stray_commands} "
               f"skipped_frames={self.skipped_frames} wall={time.monotonic() - self._wall_start:.2f} s"
               if self.lockstep and self._wall_start is not None else ""))
        if self.cfg["exit_at_end"]:
            self.request_shutdown()

    def _on_command(self, msg: Float64MultiArray) -> None:
        if self.lockstep:
            self._lockstep_command(msg)
        else:
            self._realtime_command(msg)

    # ------------------------------------------------------------------ realtime

    def _elapsed_s(self) -> float:
        return (time.monotonic_ns() - self._steady0) * 1e-9

    def _realtime_command(self, msg: Float64MultiArray) -> None:
        command = self._parse_command(msg)
        now = self._elapsed_s()
        if now > self.state.t:   # the previous command holds up to the arrival
            self.p_measured, self.state = self.plant.advance(self.state, self.command, now, self.rng)
        self.command = command
        self._last_command_ns = time.monotonic_ns()
        if self.vented_by_timeout:
            self.vented_by_timeout = False
            self.get_logger().info("pressure_command back: venting ends")

    def _realtime_tick(self) -> None:
        if self._wall_start is None:
            self._wall_start = time.monotonic()
        if (self._last_command_ns is not None and not self.vented_by_timeout
                and (time.monotonic_ns() - self._last_command_ns) * 1e-9 > self.cfg["command_timeout_s"]):
            self.vented_by_timeout = True
            self.command = np.zeros(self.m)
            self.get_logger().warning(
                f"no pressure_command for {self.cfg['command_timeout_s']} s: venting")
        now = self._elapsed_s()
        # the frame is the state at `now` (steady clock, which the integration follows), stamped
        # with the ROS clock read at the same instant: a stamp derived from the steady clock
        # drifts from the system time that every other node compares it with whenever the
        # system clock is slewed (0.5 % seen on this VM, 100 ms over a 30 s run)
        stamp_ns = self.get_clock().now().nanoseconds
        if now > self.state.t:
            self.p_measured, self.state = self.plant.advance(self.state, self.command, now, self.rng)
        self.k += 1
        self._publish_tick(stamp_ns, self.state.t)
        if not self.done and self.state.t >= self.duration_s:
            self._sim_done()

    # ------------------------------------------------------------------ lockstep

    def _tick_ns(self, k: int) -> int:
        return int(round(k * self.dt * _NS))

    def _graph_ready(self) -> bool:
        """Every ``topic:publishers:subscribers`` of ``wait_for_graph`` is in the graph: the
        links inside the chain (ik -> observer -> controller -> pressure, reference, /clock)
        must exist before tick 0, or its messages are lost and tick 0 goes unanswered."""
        for topic, pubs, subs in self._wait_for_graph:
            if self.count_publishers(topic) < pubs or self.count_subscribers(topic) < subs:
                return False
        return True

    def _gate_passed(self, now: float) -> bool:
        """The :class:`MatchGate` of ``confirm_matched``, asked every 50 ms (graph queries are
        not free); True once confirmed or after ``confirm_timeout_s`` (with a warning)."""
        if now < self._gate_next:
            return False
        self._gate_next = now + 0.05
        if self._gate_since is None:
            self._gate_since = now
        missing = self._gate.missing()
        waited = now - self._gate_since
        if missing and waited < self.cfg["confirm_timeout_s"]:
            return False
        self._gate.conclude(self.get_logger(), waited, missing)
        self._gate = None
        return True

    def _lockstep_poll(self) -> None:
        now = time.monotonic()
        if self.phase == "starting":
            matched = (self.command_sub.get_publisher_count() > 0
                       and all(pub.get_subscription_count() > 0 for pub in self.mocap_pubs)
                       and self._graph_ready())
            if not matched:
                self._matched_since = None
                if now - self._last_wait_log > 5.0:
                    self._last_wait_log = now
                    self.get_logger().info("lockstep: waiting for the chain (a pressure_command "
                                           "publisher and a subscriber on every mocap topic)")
                return
            if self._gate is not None and not self._gate_passed(now):
                return
            if self._matched_since is None:
                self._matched_since = now
            if now - self._matched_since >= self.cfg["start_delay_s"]:
                self._wall_start = now
                self.get_logger().info(f"lockstep: chain matched, starting {self.n_ticks} ticks")
                self._begin_tick()
        elif self.phase == "reference" and now > self._deadline:
            self.reference_timeouts += 1
            self._reference_misses += 1
            if self._reference_misses >= _REFERENCE_MISSES_TOLERATED:
                self._reference_wait = False
                self.get_logger().warning(
                    f"lockstep: no reference stamped >= t_k within "
                    f"{self.cfg['reference_timeout_s']} s for {self._reference_misses} ticks in a "
                    "row; the reference handshake is off")
            self._emit_frame()
        elif self.phase == "awaiting" and now > self._deadline:
            self.answer_timeouts += 1
            self.get_logger().warning(
                f"lockstep: tick {self.k} (t={self.k * self.dt:.3f} s) unanswered within "
                f"{self.cfg['lockstep_timeout_s']} s; the previous command stays applied")
            self._finish_tick(None)

    def _begin_tick(self) -> None:
        if self.k >= self.n_ticks:
            self.phase = "done"
            self.clock_pub.publish(Clock(clock=ns_to_stamp(self._tick_ns(self.k))))
            self._sim_done()
            return
        self.clock_pub.publish(Clock(clock=ns_to_stamp(self._tick_ns(self.k))))
        if (self._reference_wait and self.count_publishers(self.reference_topic) > 0):
            self.phase = "reference"
            self._deadline = time.monotonic() + self.cfg["reference_timeout_s"]
        else:
            self._emit_frame()

    def _on_reference(self, msg: JointState) -> None:
        if self.phase == "reference" and stamp_to_ns(msg.header.stamp) >= self._tick_ns(self.k):
            self._reference_misses = 0
            self._emit_frame()

    def _emit_frame(self) -> None:
        t = self.k * self.dt
        complete = self._publish_tick(self._tick_ns(self.k), t)
        if complete or not self.cfg["skip_incomplete"]:
            self.phase = "awaiting"
            self._deadline = time.monotonic() + self.cfg["lockstep_timeout_s"]
            if complete:                # an incomplete frame gets no answer offline
                self._pre_advance(t)
        else:
            self.skipped_frames += 1
            self._finish_tick(None)

    def _pre_advance(self, t: float) -> None:
        """While the chain works on frame k, integrate ``[t_k, t_k + latency)``: the answer
        applies only at ``t_k + latency``, so that interval runs with the previous command
        whatever the answer is. This is the very ``plant.advance`` call (same end time, same rng
        draws, same order) that :meth:`_finish_tick` and the offline loop make first, done
        while the other process computes; ``_finish_tick`` then finds the state already there.
        Only when nothing else is pending and the answer is due within the tick."""
        t_apply = t + self.latency
        if self.pending or not 0.0 < self.latency < self.dt:
            return
        _p, self.state = self.plant.advance(self.state, self.command, t_apply, self.rng)

    def _lockstep_command(self, msg: Float64MultiArray) -> None:
        command = self._parse_command(msg)
        if self.phase != "awaiting":
            self.stray_commands += 1
            if self.stray_commands == 1 or self.stray_commands % 100 == 0:
                self.get_logger().warning(
                    f"lockstep: pressure_command while no answer is expected (phase {self.phase}, "
                    f"tick {self.k}); ignored (x{self.stray_commands})")
            return
        self._finish_tick(command)

    def _finish_tick(self, answer: Optional[np.ndarray]) -> None:
        """Queue the answer of tick k at ``t_k + latency`` and advance to ``t_{k+1}`` exactly
        as ``run_closed_loop`` does (same calls of ``plant.advance``, same rng draws)."""
        t = self.k * self.dt
        if answer is not None:
            self.pending.append((t + self.latency, answer))
        t_next = (self.k + 1) * self.dt
        state, command = self.state, self.command
        while self.pending and self.pending[0][0] < t_next - 1e-12:
            t_apply, queued = self.pending.popleft()
            self.p_measured, state = self.plant.advance(state, command, max(t_apply, state.t),
                                                        self.rng)
            command = queued
        self.p_measured, state = self.plant.advance(state, command, t_next, self.rng)
        self.state, self.command = state, command
        self.k += 1
        self._begin_tick()


def main(args=None) -> int:
    return run_node(SimPlantNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
