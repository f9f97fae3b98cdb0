"""A scenario: one ROS 2 parameter file read by the offline tools and by every node.

The file has a shared ``/**`` section (``scenario``, ``arm``) and one section per node::

    ik_node:          velocity (estimator), ik (iterations), mocap (input shape, frame_id),
                      topics
    observer_node:    observer gains
    controller_node:  controller (which law), dosmc / gc_pid / ismc gains
    pressure_node:    pressure (base pressure)
    reference_node:   reference schedule
    sim_plant_node:   plant (true-arm scale factors: mass, stiffness, damping, length,
                      chamber_area; integrator, disturbance and disturbance_scale (its amplitude),
                      regulator, mocap, initial_q)

Nodes read their own section plus ``/**`` with ``--params-file``; :func:`load_scenario` reads
all of them, so the offline run and the node graph can never disagree. Sections of other
nodes (drivers, recorder) are ignored here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Section, read_yaml, ros_parameters
from ..errors import ConfigError
from ..model import Arm, arm_from_section
from .reference import ReferenceSchedule, load_reference

CONTROLLERS = ("dosmc", "dosmc_nosat", "gc_pid", "ismc")
# Keys a node reads itself (timing, safety, topics): allowed in the file, not used offline.
# "fault": the chain nodes' test-only fault hook (nodes/common/faults.py), never in config/.
_NODE_ONLY = {
    "ik_node": ("topics", "use_sim_time", "fault"),
    "observer_node": ("topics", "use_sim_time", "sync_input", "sync_input_timeout_s", "fault"),
    "controller_node": ("topics", "use_sim_time", "sync_reference", "reference_timeout_s",
                        "fault"),
    "pressure_node": ("topics", "use_sim_time", "fault"),
    "reference_node": ("topics", "use_sim_time", "publish_mode", "time_origin"),
    "sim_plant_node": ("topics", "use_sim_time", "lockstep", "wait_for_graph"),
}
_PRESSURE_NODE_ONLY = ("watchdog_timeout_s", "on_stale")
_PLANT_NODE_ONLY = ("mode", "duration_s", "exit_at_end", "command_timeout_s",
                    "lockstep_timeout_s", "reference_timeout_s", "wait_for_reference",
                    "skip_incomplete", "start_delay_s", "frame_id")


def _node_section(document: dict, node: str) -> Section:
    section = Section(_section(document, node), "")
    for key in _NODE_ONLY.get(node, ()):
        section.raw(key, None)
    return section
NODE_SECTIONS = ("ik_node", "observer_node", "controller_node", "pressure_node",
                 "reference_node", "sim_plant_node")
BAR = 1.0e5


#: the mocap message shapes ik_node subscribes (``mocap.input``) and their ROS types
MOCAP_INPUT_TYPES = {
    "pose": "geometry_msgs/msg/PoseStamped",
    "transform": "geometry_msgs/msg/TransformStamped",
    "tf": "tf2_msgs/msg/TFMessage",
    "rigid_bodies": "mocap4r2_msgs/msg/RigidBodies",
}


@dataclass(frozen=True)
class MocapInput:
    """Where the mocap reaches ``ik_node``: its ``mocap.input`` and ``topics.mocap_*`` (the
    defaults here are the node's). ``pose``/``transform``: one topic per rigid body from
    ``pattern``; ``tf``/``rigid_bodies``: one shared topic, bodies told apart by child frame /
    rigid-body name. The offline replay and the scripts read a bag through the same mapping."""

    kind: str = "pose"
    pattern: str = "/vrpn_mocap/{rigid_body}/pose"
    tf_topic: str = "/tf"
    rigid_bodies_topic: str = "/rigid_bodies"

    def __post_init__(self) -> None:
        """The checks of the parameters, shared by the scenario loader and ik_node."""
        if self.kind not in MOCAP_INPUT_TYPES:
            raise ConfigError(f"mocap.input: expected one of {list(MOCAP_INPUT_TYPES)}, got "
                              f"{self.kind!r}")
        if "{rigid_body}" not in self.pattern:
            raise ConfigError(f"topics.mocap_pattern: expected a pattern containing "
                              f"'{{rigid_body}}', got {self.pattern!r}")

    @property
    def msgtype(self) -> str:
        return MOCAP_INPUT_TYPES[self.kind]

    @property
    def per_body(self) -> bool:
        return self.kind in ("pose", "transform")

    def topic_for(self, rigid_body: str) -> str:
        if self.per_body:
            return self.pattern.format(rigid_body=rigid_body)
        return self.tf_topic if self.kind == "tf" else self.rigid_bodies_topic

    def sources(self, arm: Arm) -> dict[str, tuple[str, str | None]]:
        """Segment name -> ``(topic, frame)`` as :func:`soft_dosmc_ros.bags.read_mocap` takes
        it: frame = the rigid-body name on a shared topic, None on a per-body topic."""
        return {seg.name: (self.topic_for(seg.rigid_body),
                           None if self.per_body else seg.rigid_body) for seg in arm.segments}


def _mocap_input(section: Section) -> MocapInput:
    """``mocap.input`` and ``topics.mocap_*`` of the ik_node section (other topics: the
    node's business)."""
    default = MocapInput()
    mocap = section.section("mocap", optional=True)
    kind = mocap.str("input", default.kind)
    mocap.str("frame_id", "")    # the frame ik_node requires of live poses; offline: not used
    mocap.finish()
    topics = dict(section.raw("topics", {}) or {})
    return MocapInput(kind, str(topics.get("mocap_pattern", default.pattern)),
                      str(topics.get("mocap_tf", default.tf_topic)),
                      str(topics.get("mocap_rigid_bodies", default.rigid_bodies_topic)))


#: ``plant.scale`` factors, true arm / nominal model (1.0 when absent)
PLANT_SCALE_KEYS = ("mass", "stiffness", "damping", "length", "chamber_area")


@dataclass
class PlantConfig:
    """The simulated plant of a scenario (section ``sim_plant_node: plant``); ``scale`` holds
    every key of :data:`PLANT_SCALE_KEYS`."""

    integrator: str = "semi_implicit_euler"
    internal_dt: float = 1e-3
    disturbance: str = "none"
    disturbance_scale: float = 1.0
    scale: dict = field(default_factory=dict)
    initial_q: np.ndarray | None = None
    regulator: dict = field(default_factory=dict)
    mocap: dict = field(default_factory=dict)


@dataclass
class Scenario:
    """Everything one run needs. ``arm`` is the nominal model (IK, observer, controller,
    pressure mapping); ``controlled`` the sub-arm the laws work on and ``controlled_index``
    its coordinates inside ``arm``."""

    name: str
    path: Path | None
    duration_s: float
    rate_hz: float
    seed: int
    arm: Arm
    controlled_segments: list[str]
    controlled: Arm
    controlled_index: np.ndarray
    velocity: dict
    ik_iterations: int
    mocap_input: MocapInput
    observer: dict
    controller: str
    gains: dict                        # law name -> gains mapping (dosmc_nosat uses dosmc)
    base_pressure_pa: float
    reference: ReferenceSchedule
    plant: PlantConfig
    disturbance_window_s: tuple[float, float] | None
    document: dict = field(repr=False, default_factory=dict)

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    def true_arm(self) -> Arm:
        """The plant's arm: the nominal one with the scenario's scale factors applied
        (``chamber_area`` multiplies the ``area_m2`` of every chambered segment: the true
        chambers make more or less force than the model's pressure map assumes)."""
        params = ros_parameters(self.document)
        arm = params["arm"]
        area = self.plant.scale.get("chamber_area", 1.0)
        if area != 1.0:
            arm = _with_chamber_area_scaled(arm, area)
        return arm_from_section(Section(arm, "arm"), scale=self.plant.scale)

    def gains_for(self, controller: str) -> dict:
        if controller not in CONTROLLERS:
            raise ConfigError(f"controller: expected one of {list(CONTROLLERS)}, got {controller!r}")
        return dict(self.gains.get("dosmc" if controller == "dosmc_nosat" else controller, {}))


def _with_chamber_area_scaled(arm: dict, factor: float) -> dict:
    """A copy of the ``arm`` mapping with every ``<segment>.chambers.area_m2`` times
    ``factor`` (anything malformed is left for the arm loader to name)."""
    arm = dict(arm)
    for name in arm.get("segments") or ():
        segment = arm.get(name)
        chambers = segment.get("chambers") if isinstance(segment, dict) else None
        area = chambers.get("area_m2") if isinstance(chambers, dict) else None
        if isinstance(area, (int, float)) and not isinstance(area, bool):
            arm[name] = {**segment, "chambers": {**chambers, "area_m2": area * factor}}
    return arm


def _section(document: dict, node: str) -> dict:
    entry = document.get(node) or document.get("/" + node)
    if entry is None:
        return {}
    if not isinstance(entry, dict) or "ros__parameters" not in entry:
        raise ConfigError(f"{node}: expected a 'ros__parameters' mapping")
    return dict(entry["ros__parameters"] or {})


def load_scenario(source: Any) -> Scenario:
    """Read a scenario parameter file (path or already-loaded mapping)."""
    path = None
    if isinstance(source, (str, Path)):
        path = Path(source)
        document = read_yaml(path)
    else:
        document = dict(source)
    shared = Section(_section(document, "/**") if "/**" in document else {}, "")
    sc = shared.section("scenario")
    name = sc.str("name", path.stem if path else "scenario")
    duration = sc.float("duration_s", positive=True)
    rate = sc.float("rate_hz", 100.0, min=1.0, max=2000.0)
    seed = sc.int("seed", 0, min=0)
    window = None
    if sc.has("disturbance_window_s"):
        w = sc.vector("disturbance_window_s", size=2, broadcast=False)
        if not w[1] > w[0]:
            raise ConfigError(f"scenario.disturbance_window_s: expected [start, end] with end > "
                              f"start, got {w.tolist()}")
        window = (float(w[0]), float(w[1]))
    arm = arm_from_section(shared.section("arm"))
    controlled_segments = sc.str_list("controlled_segments", list(arm.segment_names))
    sc.finish()
    shared.finish()
    controlled = arm.subarm(controlled_segments)
    index = np.array([arm.coordinate_names.index(c) for c in controlled.coordinate_names])

    ik = _node_section(document, "ik_node")
    velocity = dict(ik.raw("velocity", {}) or {})
    ik_section = ik.section("ik", optional=True)
    ik_iterations = ik_section.int("iterations", 1, min=0, max=20)
    ik_section.finish()
    mocap_input = _mocap_input(ik)
    ik.finish()

    obs = _node_section(document, "observer_node")
    observer = dict(obs.raw("observer", {}) or {})
    obs.finish()

    ctl = _node_section(document, "controller_node")
    controller = ctl.str("controller", "dosmc", choices=CONTROLLERS)
    gains = {law: dict(ctl.raw(law, {}) or {}) for law in ("dosmc", "gc_pid", "ismc")}
    ctl.finish()

    pr = _node_section(document, "pressure_node")
    pressure = pr.section("pressure", optional=True)
    base = pressure.float("base_pressure_bar", 0.0, min=0.0) * BAR
    for key in _PRESSURE_NODE_ONLY:
        pressure.raw(key, None)
    pressure.finish()
    pr.finish()

    ref = _node_section(document, "reference_node")
    reference = load_reference(ref.section("reference"))
    ref.finish()
    unknown = set(reference.coordinates) - set(controlled.coordinate_names)
    if unknown:
        raise ConfigError(f"reference.coordinates: {sorted(unknown)} are not controlled "
                          f"coordinates {list(controlled.coordinate_names)}")
    if list(reference.coordinates) != list(controlled.coordinate_names):
        raise ConfigError(f"reference.coordinates: expected {list(controlled.coordinate_names)} "
                          f"(the controlled coordinates, in order), got {list(reference.coordinates)}")

    pl = _node_section(document, "sim_plant_node")
    plant = _plant(pl.section("plant", optional=True), arm)
    pl.finish()

    return Scenario(name=name, path=path, duration_s=duration, rate_hz=rate, seed=seed, arm=arm,
                    controlled_segments=controlled_segments, controlled=controlled,
                    controlled_index=index, velocity=velocity, ik_iterations=ik_iterations,
                    mocap_input=mocap_input,
                    observer=observer, controller=controller, gains=gains,
                    base_pressure_pa=base, reference=reference, plant=plant,
                    disturbance_window_s=window, document=document)


def _plant(section: Section, arm: Arm) -> PlantConfig:
    integrator = section.str("integrator", "semi_implicit_euler",
                             choices=("semi_implicit_euler", "rk4"))
    rate = section.float("internal_rate_hz", 1000.0, min=10.0, max=100000.0)
    disturbance = section.str("disturbance", "none", choices=("none", "paper"))
    disturbance_scale = section.float("disturbance_scale", 1.0, min=0.0)
    scale_section = section.section("scale", optional=True)
    scale = {key: scale_section.float(key, 1.0, positive=True) for key in PLANT_SCALE_KEYS}
    scale_section.finish()
    initial = None
    if section.has("initial_q"):
        initial = section.vector("initial_q", size=arm.n, broadcast=False)
    regulator = dict(section.raw("regulator", {}) or {})
    mocap = dict(section.raw("mocap", {}) or {})
    for key in _PLANT_NODE_ONLY:
        section.raw(key, None)
    section.finish()
    if disturbance == "paper" and not all(s.extensible for s in arm.segments):
        raise ConfigError("plant.disturbance: 'paper' is defined for the paper's extensible "
                          "1- or 2-segment simulation")
    if disturbance == "none" and disturbance_scale != 1.0:
        raise ConfigError(f"plant.disturbance_scale: scales the plant's disturbance, but "
                          f"plant.disturbance is 'none'; got {disturbance_scale!r}")
    return PlantConfig(integrator=integrator, internal_dt=1.0 / rate, disturbance=disturbance,
                       disturbance_scale=disturbance_scale, scale=scale, initial_q=initial, regulator=regulator, mocap=mocap)
