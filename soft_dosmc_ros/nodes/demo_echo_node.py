"""A tiny node proving the shared node layer (may be removed once the real nodes exist).

Subscribes to a ``JointState`` (``topics.input``), reorders it to ``joint_names``,
publishes ``gain * position + offset`` on ``topics.output`` stamped with the node clock, and on
shutdown publishes one final message with zero positions (the pattern of the pressure side's
"vent to zero").

Parameters (``demo_echo_node`` section or ``/**``):

    demo.gain          float > 0, <= 1000   live-changeable
    demo.offset        vector (one float broadcasts), live-changeable
    joint_names        list of strings (fixed at start)
    topics.input / topics.output

Run: ``python -m soft_dosmc_ros.nodes.demo_echo_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import sys

import numpy as np
from sensor_msgs.msg import JointState

from ..core.params import ParamSpec
from .common import CONTROL_QOS, Diagnostics, SoftArmNode, run_node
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


def main(args=None) -> int:
    return run_node(DemoEchoNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
