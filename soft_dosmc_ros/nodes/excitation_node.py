"""Open-loop identification excitation for the real arm: the pressure commands of
``soft-dosmc record-sim --kind excitation``, published directly, no controller.

Output: ``topics.pressure_command`` (``/soft_arm/pressure_command``,
``std_msgs/Float64MultiArray``, Pa, one value per actuator of the full arm, as
``pressure_node`` publishes it) at ``scenario.rate_hz``. The schedule is
:class:`~soft_dosmc_ros.core.identification.ExcitationSchedule` of the arm's actuation map
(a 0.5-6.5 Hz sine sweep per opposing chamber pair, through the slow mode, within every chamber's
``p_max_bar``), seeded by ``scenario.seed`` - the same commands as the simulated excitation
of the same scenario and duration. Before ``excitation.start_delay_s`` and after
``excitation.duration_s`` it publishes the rest command (every chamber at 0 Pa, i.e.
vented); on shutdown it publishes the rest command once more. The VTEM driver's watchdog and
pressure ceiling (``vtem.max_pressure_mbar``) stay in force: this node only replaces the
chain upstream of ``/soft_arm/pressure_command``.

Parameters: ``/**`` ``scenario.rate_hz``, ``scenario.seed``, ``arm.*``; own
``excitation.duration_s`` (60), ``excitation.start_delay_s`` (1), ``topics.pressure_command``.
All start-up only.

Run (with ``scripts/run_hardware.sh`` graph's driver and recorder; see the README section
"Identifying your arm"): ``excitation_node --ros-args --params-file FILE``.
"""
from __future__ import annotations

import sys

import numpy as np
from std_msgs.msg import Float64MultiArray

from ..core.config import Section
from ..core.params import ParamSpec
from .common import (OUTPUT_QOS, Diagnostics, SoftArmNode,
                     reject_unknown_groups, run_node)
from .conversions import float_array

NODE_NAME = "excitation_node"
GROUPS = {"scenario", "arm", "excitation", "topics", "use_sim_time", "qos_overrides",
          "start_type_description_service"}
SPECS = (
    ParamSpec("duration_s", "float", 60.0, "length of the excitation, s", positive=True),
    ParamSpec("start_delay_s", "float", 1.0, "rest before the excitation starts, s", low=0.0),
)


class ExcitationNode(SoftArmNode):
    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs) -> None:
        super().__init__(kwargs.pop("node_name", NODE_NAME), **kwargs)
        reject_unknown_groups(self, GROUPS)
        from ..core.actuation import actuator_map_for_arm
        from ..core.identification.excitation import ExcitationSchedule
        from ..core.model import arm_spec_from_section
        cfg = self.declare_specs("excitation", SPECS)
        spec = arm_spec_from_section(Section(self.param_tree("arm"), "arm"))
        scenario = Section(self.param_tree("scenario"), "scenario")
        self.rate_hz = scenario.float("rate_hz", 100.0, min=1.0, max=2000.0)
        seed = scenario.int("seed", 0, min=0)
        actuation = actuator_map_for_arm(spec)      # the spec's segments, no model (no numba)
        if actuation.m == 0:
            raise ValueError("arm: no actuated segment: nothing to excite")
        self.schedule = ExcitationSchedule.for_actuation(actuation, cfg["duration_s"], seed)
        self.start_delay = cfg["start_delay_s"]
        self.rest = self.schedule.command_at(-1.0)
        self.pub = self.create_publisher(
            Float64MultiArray, self.declare_topic("pressure_command", "/soft_arm/pressure_command"),
            OUTPUT_QOS)
        self.origin_ns = None
        self.count = 0
        self.t = 0.0
        self.every(1.0 / self.rate_hz, self._tick, name="excitation timer")
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add_task(self._diag)
        self.refuse_live_changes()

    def _tick(self) -> None:
        now = self.get_clock().now().nanoseconds
        if self.origin_ns is None:
            self.origin_ns = now
        self.t = (now - self.origin_ns) * 1e-9 - self.start_delay
        command = self.schedule.command_at(self.t)
        if not np.isfinite(command).all():            # never a non-finite value to a valve
            command = self.rest
        self.pub.publish(float_array(command))
        self.count += 1

    def on_shutdown(self) -> None:
        self.publish_final(self.pub, float_array(self.rest))

    def _diag(self):
        phase = ("waiting" if self.t < 0.0 else
                 "exciting" if self.t < self.schedule.duration_s else "done")
        values = {"phase": phase, "t_s": f"{self.t:.2f}", "published": self.count,
                  "pressure_command.subscribers": self.pub.get_subscription_count()}
        return Diagnostics.OK, "", values


def main(args=None) -> int:
    return run_node(ExcitationNode, args=args)


if __name__ == "__main__":
    sys.exit(main())
