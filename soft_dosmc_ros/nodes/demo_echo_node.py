"""A tiny node proving the shared node layer, and the relay nodes of the *empty chain*.

Echo (the default): subscribes to a ``JointState`` (``topics.input``), reorders it to
``joint_names``, publishes ``gain * position + offset`` on ``topics.output`` stamped with the
node clock, and on shutdown publishes one final message with zero positions (the pattern of
the pressure side's "vent to zero").

Parameters (``demo_echo_node`` section or ``/**``):

    demo.gain          float > 0, <= 1000   live-changeable
    demo.offset        vector (one float broadcasts), live-changeable
    joint_names        list of strings (fixed at start)
    topics.input / topics.output

Run: ``python -m soft_dosmc_ros.nodes.demo_echo_node --ros-args --params-file FILE``.

Relay (``--relay NAME``, repeatable): instead of the echo, one :class:`RelayNode` per name,
all in this process on one executor (``common.run_nodes``, the layout of ``chain_container``;
give the names downstream first, as ``chain_container`` orders its nodes). A relay subscribes
and publishes the topics its section names, with their message types and QoS, and does no
mathematics: when a *tick* is complete it publishes a prebuilt message of fixed size on every
output, stamped with the tick's header stamp. ``benchmarks/node_latency.py`` runs four of
them in place of ik_node, observer_node, controller_node and pressure_node
(:func:`empty_chain_params` writes their sections) to measure the floor of the graph: DDS,
rclpy and the shared node layer without the chain's own work. Parameters of relay ``NAME``
(its own section; nothing is live-changeable)::

    relay.inputs     [labels]  each label is one subscription:
    relay.<label>.topic / .type (pose | joint_state | float_array) / .qos (sensor | control)
    relay.join       [labels]  a tick = one message of each with the same header stamp (exact
                               ns); default: every input. Only pose / joint_state inputs.
    relay.require    [labels]  inputs that must have arrived once before any tick is published
                               (controller_node publishes nothing before the first reference)
    relay.outputs    [labels]  published in this order at every tick:
    relay.<label>.topic / .type (joint_state | float_array) / .qos
    relay.<label>.names / .fields   joint_state: names, and which of position, velocity,
                                    effort carry len(names) zeros
    relay.<label>.size / .value     float_array: number of values, and their value (0.0)

Stamps of a join input at or before the last tick are dropped as late; at most
``MAX_PENDING`` incomplete ticks are buffered (the oldest goes first), and a tick removes every
older incomplete one, as ik_node and controller_node do. Counts are in ``/diagnostics``.

Run: ``python -m soft_dosmc_ros.nodes.demo_echo_node --relay empty_ik_node --ros-args
--params-file FILE`` (``--relay`` may also follow the ROS arguments after ``--``).
"""
from __future__ import annotations

import json
import sys
from typing import Mapping, Optional, Sequence

import numpy as np
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ..core.errors import ConfigError
from ..core.params import ParamSpec
from .common import CONTROL_QOS, SENSOR_QOS, Diagnostics, SoftArmNode, run_node, run_nodes
from .conversions import from_joint_state, joint_state

SPECS = (
    ParamSpec("gain", "float", 1.0, "factor applied to the positions", high=1000.0, positive=True),
    ParamSpec("offset", "vector", 0.0, "added to the scaled positions", low=-1e3, high=1e3),
)


class DemoEchoNode(SoftArmNode):
    NODE_NAME = "demo_echo_node"

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", self.NODE_NAME), **kwargs)
        self._names = list(self.declare_value("joint_names", ["j1", "j2", "j3"],
                                              "joint order of the output"))
        self._params = self.declare_specs("demo", SPECS, size=len(self._names))
        self._pub = self.create_publisher(JointState, self.declare_topic("output", "/demo/output"),
                                          CONTROL_QOS)
        input_topic = self.declare_topic("input", "/demo/input")
        self.subscribe(JointState, input_topic, self._on_input, watch_timeout_s=1.0,
                       watch_name="input")
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add_watch(self.watches["input"])

    def _on_input(self, msg: JointState) -> None:
        pending = self.take_pending_params("demo")
        if pending is not None:
            self._params = pending
        position = from_joint_state(msg, self._names).position
        if position is None or not np.all(np.isfinite(position)):
            raise ValueError("input: positions missing or not finite")
        out = self._params["gain"] * position + self._params["offset"]
        self._pub.publish(joint_state(self._names, self.get_clock().now().to_msg(), position=out))

    def on_shutdown(self) -> None:
        final = joint_state(self._names, self.get_clock().now().to_msg(),
                            position=np.zeros(len(self._names)))
        self.publish_final(self._pub, final)


# --------------------------------------------------------------------------------------------
# relay nodes: the empty chain

#: message types a relay knows, by the name its parameters use
MESSAGE_TYPES = {"pose": PoseStamped, "joint_state": JointState, "float_array": Float64MultiArray}
QOS = {"sensor": SENSOR_QOS, "control": CONTROL_QOS}
FIELDS = ("position", "velocity", "effort")
#: incomplete ticks kept at most (ik_node keeps 16 frames, controller_node 32 ticks)
MAX_PENDING = 16
_NS = 1_000_000_000


def _labels(relay: Mapping, key: str, default: Optional[list] = None) -> list[str]:
    value = relay.get(key, default)
    if value is None:
        raise ConfigError(f"relay.{key}: expected a list of labels, got nothing")
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(f"relay.{key}: expected a list of labels, got {value!r}")
    if len(set(value)) != len(value):
        raise ConfigError(f"relay.{key}: labels must be unique, got {value!r}")
    return list(value)


def _endpoint(relay: Mapping, label: str, kinds: Sequence[str]) -> tuple[str, str, str, dict]:
    """``(topic, type, qos, section)`` of ``relay.<label>``, checked."""
    section = relay.get(label)
    if not isinstance(section, dict):
        raise ConfigError(f"relay.{label}: expected a mapping with topic and type, got {section!r}")
    topic, kind, qos = section.get("topic"), section.get("type"), section.get("qos", "control")
    if not isinstance(topic, str) or not topic:
        raise ConfigError(f"relay.{label}.topic: expected a topic name, got {topic!r}")
    if kind not in kinds:
        raise ConfigError(f"relay.{label}.type: expected one of {list(kinds)}, got {kind!r}")
    if qos not in QOS:
        raise ConfigError(f"relay.{label}.qos: expected one of {list(QOS)}, got {qos!r}")
    return topic, kind, qos, section


def _payload(label: str, kind: str, section: Mapping):
    """The fixed message an output publishes (only its stamp changes)."""
    if kind == "float_array":
        size = section.get("size")
        if not isinstance(size, int) or isinstance(size, bool) or not 1 <= size <= 10_000:
            raise ConfigError(f"relay.{label}.size: expected an integer in [1, 10000], "
                              f"got {size!r}")
        value = section.get("value", 0.0)
        if not isinstance(value, float):
            raise ConfigError(f"relay.{label}.value: expected a float, got {value!r}")
        msg = Float64MultiArray()
        msg.data = [value] * size
        return msg
    names = section.get("names")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ConfigError(f"relay.{label}.names: expected a list of joint names, got {names!r}")
    fields = section.get("fields")
    if isinstance(fields, str):
        fields = [fields]
    if not isinstance(fields, list) or not fields or not set(fields) <= set(FIELDS):
        raise ConfigError(f"relay.{label}.fields: expected a list of {list(FIELDS)}, "
                          f"got {fields!r}")
    zeros = np.zeros(len(names))
    return joint_state(names, 0, **{field: zeros for field in fields})


class RelayNode(SoftArmNode):
    """One node of the empty chain (module docstring): ticks by header stamp, no mathematics."""

    NODE_NAME = "relay_node"

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", self.NODE_NAME), **kwargs)
        relay = self.param_tree("relay")
        inputs = _labels(relay, "inputs")
        outputs = _labels(relay, "outputs")
        join = _labels(relay, "join", inputs)
        require = _labels(relay, "require", [])
        for key, labels in (("join", join), ("require", require)):
            unknown = sorted(set(labels) - set(inputs))
            if unknown:
                raise ConfigError(f"relay.{key}: {unknown} are not in relay.inputs {inputs}")
        if not join:
            raise ConfigError("relay.join: expected at least one input")
        both = sorted(set(inputs) & set(outputs))
        if both:
            raise ConfigError(f"relay: labels {both} are both inputs and outputs")
        reserved = {"inputs", "outputs", "join", "require"}
        unknown = sorted(set(relay) - reserved - set(inputs) - set(outputs))
        if unknown:
            raise ConfigError("unknown key(s): " + ", ".join(f"relay.{k}" for k in unknown))

        self.outputs = []
        for label in outputs:
            topic, kind, qos, section = _endpoint(relay, label, ("joint_state", "float_array"))
            msg = _payload(label, kind, section)
            self.outputs.append((self.create_publisher(MESSAGE_TYPES[kind], topic, QOS[qos]),
                                 msg.header.stamp if kind == "joint_state" else None, msg))
        self.join = frozenset(join)
        self.missing_required = set(require)
        self.pending: dict[int, set] = {}
        self.last_ns: Optional[int] = None
        self.counts = {"ticks": 0, "late": 0, "dropped_incomplete": 0, "before_required": 0}
        for label in inputs:
            topic, kind, qos, _ = _endpoint(relay, label, tuple(MESSAGE_TYPES))
            if label in self.join and kind == "float_array":
                raise ConfigError(f"relay.{label}: a join input needs a header stamp "
                                  f"(pose or joint_state), got {kind}")
            self.subscribe(MESSAGE_TYPES[kind], topic, self._callback(label), QOS[qos],
                           watch_name=label)
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add_task(self._diag)

    def _callback(self, label: str):
        if label not in self.join:
            def seen(msg) -> None:
                self.missing_required.discard(label)
            return seen
        if len(self.join) == 1:
            def single(msg) -> None:
                self.missing_required.discard(label)
                stamp = msg.header.stamp
                ns = stamp.sec * _NS + stamp.nanosec
                if self.last_ns is not None and ns <= self.last_ns:
                    self.counts["late"] += 1
                    return
                self._tick(ns, stamp)
            return single

        def joined(msg) -> None:
            self.missing_required.discard(label)
            stamp = msg.header.stamp
            ns = stamp.sec * _NS + stamp.nanosec
            if self.last_ns is not None and ns <= self.last_ns:
                self.counts["late"] += 1
                return
            have = self.pending.get(ns)
            if have is None:
                have = self.pending[ns] = set()
                while len(self.pending) > MAX_PENDING:
                    del self.pending[min(self.pending)]
                    self.counts["dropped_incomplete"] += 1
            have.add(label)
            if have >= self.join:
                for older in [s for s in self.pending if s <= ns]:
                    if older != ns:
                        self.counts["dropped_incomplete"] += 1
                    del self.pending[older]
                self._tick(ns, stamp)
        return joined

    def _tick(self, ns: int, stamp) -> None:
        if self.missing_required:
            self.counts["before_required"] += 1
            return
        self.last_ns = ns
        for publisher, out_stamp, msg in self.outputs:
            if not publisher.get_subscription_count():
                continue                # nobody hears it (volatile): as controller_node does
            if out_stamp is not None:
                out_stamp.sec, out_stamp.nanosec = stamp.sec, stamp.nanosec
            publisher.publish(msg)
        self.counts["ticks"] += 1

    def _diag(self):
        values = dict(self.counts)
        values["pending_ticks"] = len(self.pending)
        if self.missing_required:
            return (Diagnostics.WARN, "waiting for " + ", ".join(sorted(self.missing_required)),
                    values)
        return Diagnostics.OK, "", values


def relay_class(name: str) -> type:
    """A :class:`RelayNode` subclass whose node name is ``name`` (``run_nodes`` builds each
    node from its class with the same keyword arguments)."""
    return type(f"Relay_{name}", (RelayNode,), {"NODE_NAME": name})


#: the empty chain's pressure commands: not all zero, so that a reader can tell them from
#: the vent command (all zeros) a real pressure_node publishes when its input goes stale, and
#: too small to move a simulated arm (Pa, or N m for direct actuation)
EMPTY_COMMAND_VALUE = 1e-6

#: the empty chain, downstream first like ``chain_container.CHAIN``: relay name -> the node
#: it stands in for
EMPTY_CHAIN = {"empty_pressure_node": "pressure_node",
               "empty_controller_node": "controller_node",
               "empty_observer_node": "observer_node",
               "empty_ik_node": "ik_node"}


def empty_chain_params(mocap_topics: Sequence[str], coordinate_names: Sequence[str],
                       controlled_names: Sequence[str], actuators: int) -> dict:
    """The parameter document (one section per :data:`EMPTY_CHAIN` relay) of an empty chain
    wired like the real one on a scenario: ``mocap_topics`` one PoseStamped topic per segment
    (best effort), ``coordinate_names`` of the full arm (ik_node's joint_states),
    ``controlled_names`` (observer and controller outputs) and ``actuators`` pressures.

    Topics, types, QoS and triggers are those of the real nodes with their default topics:
    ik_node joins one pose per segment by stamp -> joint_states (q, qd); observer_node steps on
    joint_states (control_input is only stored) -> disturbance_estimate (qd_hat, d_hat);
    controller_node joins joint_states and disturbance_estimate by stamp, publishes nothing
    before the first reference -> control_input (u_c, u), generalized_forces (tau),
    saturation_law (zeta, zeta_next, delta_u); pressure_node maps every generalized_forces
    -> pressure_command (:data:`EMPTY_COMMAND_VALUE` for every actuator)."""
    full, ctl = list(coordinate_names), list(controlled_names)
    joint_states = {"topic": "/soft_arm/joint_states", "type": "joint_state"}
    d_hat = {"topic": "/soft_arm/disturbance_estimate", "type": "joint_state"}
    control_input = {"topic": "/soft_arm/control_input", "type": "joint_state"}
    forces = {"topic": "/soft_arm/generalized_forces", "type": "joint_state"}
    bodies = {f"mocap{i}": {"topic": topic, "type": "pose", "qos": "sensor"}
              for i, topic in enumerate(mocap_topics)}
    sections = {
        "empty_ik_node": {"inputs": list(bodies), **bodies, "outputs": ["joint_states"],
                          "joint_states": {**joint_states, "names": full,
                                           "fields": ["position", "velocity"]}},
        "empty_observer_node": {
            "inputs": ["control_input", "joint_states"], "join": ["joint_states"],
            "control_input": control_input, "joint_states": joint_states,
            "outputs": ["disturbance_estimate"],
            "disturbance_estimate": {**d_hat, "names": ctl, "fields": ["velocity", "effort"]}},
        "empty_controller_node": {
            "inputs": ["reference", "disturbance_estimate", "joint_states"],
            "join": ["joint_states", "disturbance_estimate"], "require": ["reference"],
            "reference": {"topic": "/soft_arm/reference", "type": "joint_state"},
            "disturbance_estimate": d_hat, "joint_states": joint_states,
            "outputs": ["control_input", "generalized_forces", "saturation_law"],
            "control_input": {**control_input, "names": ctl, "fields": ["velocity", "effort"]},
            "generalized_forces": {**forces, "names": ctl, "fields": ["effort"]},
            "saturation_law": {"topic": "/soft_arm/saturation_law", "type": "joint_state",
                               "names": ctl, "fields": list(FIELDS)}},
        "empty_pressure_node": {
            "inputs": ["generalized_forces"], "generalized_forces": forces,
            "outputs": ["pressure_command"],
            "pressure_command": {"topic": "/soft_arm/pressure_command", "type": "float_array",
                                 "size": int(actuators), "value": EMPTY_COMMAND_VALUE}},
    }
    document = {name: {"ros__parameters": {"relay": sections[name]}} for name in EMPTY_CHAIN}
    # no object twice in the tree: YAML would write it as an alias, which rcl cannot read
    return json.loads(json.dumps(document))


def relay_names(argv: Sequence[str]) -> list[str]:
    """The ``--relay NAME`` arguments outside ``--ros-args ... [--]``."""
    names, in_ros, i = [], False, 1
    argv = list(argv)
    while i < len(argv):
        arg = argv[i]
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--" and in_ros:
            in_ros = False
        elif not in_ros and arg == "--relay":
            if i + 1 >= len(argv) or argv[i + 1].startswith("-"):
                raise SystemExit("demo_echo_node: --relay needs a node name")
            names.append(argv[i + 1])
            i += 1
        elif not in_ros and arg.startswith("--relay="):
            names.append(arg.split("=", 1)[1])
        i += 1
    return names


def main(args=None) -> int:
    names = relay_names(sys.argv if args is None else args)
    if not names:
        return run_node(DemoEchoNode, args=args)
    return run_nodes([relay_class(name) for name in names], args=args)


if __name__ == "__main__":
    sys.exit(main())
