"""Simulated runs written as bags that look like ``ros2 bag record`` of the node graph (Jazzy).

:func:`write_run_bag` turns a :class:`~soft_dosmc_ros.core.simulation.closed_loop.RunResult`
recorded with ``record_frames=True`` into the topics the node graph publishes
(ARCHITECTURE.md, topics table), with the graph's message types, names and stamps:

==========================================  =================================================
topic                                       content (one message per tick unless noted)
==========================================  =================================================
``/vrpn_mocap/<rigid_body>/pose``           PoseStamped per segment, best effort, frame
                                            ``world``; a dropped body is not written
``/soft_arm/joint_states``                  IK estimate of the full arm: position ``q``,
                                            velocity ``qd`` (only ticks with a complete frame)
``/soft_arm/reference``                     ``q_d``, ``qd_d`` (velocity), ``qdd_d`` (effort)
``/soft_arm/disturbance_estimate``          effort ``d_hat`` (control ticks)
``/soft_arm/control_input``                 effort ``u``, velocity ``u_c`` (control ticks)
``/soft_arm/generalized_forces``            effort ``tau_q`` (control ticks; NaN on ticks where
                                            the pressure side vented because of a fault)
``/soft_arm/pressure_command``              Float64MultiArray, Pa (control ticks)
``/soft_arm/pressure_measured``             Float64MultiArray, Pa, regulator measurement
``/soft_arm/ground_truth/joint_states``     true ``q`` of the full arm
``/soft_arm/ground_truth/disturbance``      effort = true lumped ``d`` (controlled coords)
==========================================  =================================================

Timing (all integer nanoseconds, deterministic): the simulated time ``t`` is shifted by
:data:`EPOCH_NS` (1.7e9 s) so stamps look like wall-clock stamps. Every header stamp is the
capture time of its tick. A mocap pose is received ``latency_s`` after the capture; each node
of the chain adds :data:`HOP_NS` (0.2 ms): ``joint_states`` 1 hop after the mocap receipt,
``disturbance_estimate`` 2, ``control_input`` 3 (``generalized_forces`` 10 us later, the
controller publishes it second), ``pressure_command`` 4. Topics published on the plant's own
tick (ground truth, ``pressure_measured``) and the reference are sent at the tick time. Every
message is received :data:`TRANSPORT_NS` (50 us) after it was published (MCAP
``publish_time`` < ``log_time``, as rosbag2 records them).

:func:`sweep_bag` drives the plant open loop through a quasi-static pressure sweep (each
actuator input 0 -> max -> 0 in turn) and records mocap, commands, measurements and ground
truth. :func:`excitation_bag` records the same topics under a sine sweep per opposing chamber
pair (0.5 to 6.5 Hz and back, through the arm's slow mode), the recording ``soft-dosmc
identify`` is designed for.
"""

from __future__ import annotations

import math
from os import PathLike
from typing import TYPE_CHECKING, Any

import numpy as np

from . import message_factories as mf
from .errors import bag_error
from .writer import BagWriter

if TYPE_CHECKING:
    from ..core.simulation.closed_loop import RunResult
    from ..core.simulation.scenario import Scenario

__all__ = [
    "EPOCH_NS",
    "HOP_NS",
    "TOPICS",
    "TRANSPORT_NS",
    "matrix_to_quaternion",
    "excitation_bag",
    "open_loop_run",
    "sweep_bag",
    "sweep_profile",
    "write_run_bag",
]

EPOCH_NS = 1_700_000_000 * 1_000_000_000
"""Simulated ``t = 0`` as a wall-clock-looking stamp (2023-11-14T22:13:20Z)."""
HOP_NS = 200_000
"""Processing delay added by each node of the chain (0.2 ms)."""
TRANSPORT_NS = 50_000
"""Publish -> receive delay of every message (50 us)."""
_SECOND_PUBLISH_NS = 10_000  # controller: generalized_forces right after control_input

MOCAP_TOPIC = "/vrpn_mocap/{rigid_body}/pose"
TOPICS = {
    "joint_states": "/soft_arm/joint_states",
    "reference": "/soft_arm/reference",
    "disturbance_estimate": "/soft_arm/disturbance_estimate",
    "control_input": "/soft_arm/control_input",
    "generalized_forces": "/soft_arm/generalized_forces",
    "pressure_command": "/soft_arm/pressure_command",
    "pressure_measured": "/soft_arm/pressure_measured",
    "truth": "/soft_arm/ground_truth/joint_states",
    "disturbance": "/soft_arm/ground_truth/disturbance",
}

_POSE = "geometry_msgs/msg/PoseStamped"
_JOINTS = "sensor_msgs/msg/JointState"
_ARRAY = "std_msgs/msg/Float64MultiArray"
_RUN_KEYS = ("time", "mocap_poses", "mocap_valid", "latency_s", "q_full_meas", "qd_full_est",
             "q_full", "q_d", "qd_d", "d", "d_hat", "u", "tau", "pressure_cmd",
             "pressure_meas")


def matrix_to_quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a 3x3 rotation matrix, ``w >= 0``; the largest of the four
    candidates decides the branch, so the result is accurate near every rotation."""
    m = np.asarray(rotation, dtype=float)
    diag = (m[0, 0], m[1, 1], m[2, 2])
    trace = diag[0] + diag[1] + diag[2]
    best = max(range(3), key=lambda i: diag[i])
    if trace > diag[best]:
        s = 2.0 * math.sqrt(max(trace + 1.0, 0.0))
        w, x = 0.25 * s, (m[2, 1] - m[1, 2]) / s
        y, z = (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif best == 0:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        w, x = (m[2, 1] - m[1, 2]) / s, 0.25 * s
        y, z = (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif best == 1:
        s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        w, x = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s
        y, z = 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        w, x = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s
        y, z = (m[1, 2] + m[2, 1]) / s, 0.25 * s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    sign = -1.0 if w < 0.0 else 1.0
    return sign * x / norm, sign * y / norm, sign * z / norm, sign * w / norm


def _ns(t: float) -> int:
    """Simulated time (s) -> stamp (ns since the Unix epoch)."""
    return EPOCH_NS + int(round(float(t) * 1e9))


class _Recorder:
    """The topics of one bag, the (recv, pub) convention of :mod:`simulated` and the message
    count per topic. Topics are added in a fixed order (mocap, the JointState ``joint_keys``,
    then the two pressure arrays), which the shipped reference bags depend on."""

    def __init__(self, bag: BagWriter, mocap_topics: list[str], joint_keys: tuple[str, ...],
                 count_order: list[str]) -> None:
        self.bag = bag
        self.handles: dict[str, Any] = {}
        self.counts = dict.fromkeys(count_order, 0)
        for topic in mocap_topics:
            self._topic(topic, _POSE, "best_effort")
        for key in joint_keys:
            self._topic(TOPICS[key], _JOINTS)
        self._topic(TOPICS["pressure_command"], _ARRAY)
        self._topic(TOPICS["pressure_measured"], _ARRAY)

    def _topic(self, name: str, msgtype: str, qos: str = "reliable") -> None:
        self.handles[name] = self.bag.add_topic(name, msgtype, qos=qos)

    def put(self, key: str, msg: Any, pub_ns: int) -> None:
        """A message on ``TOPICS[key]``, published at ``pub_ns``."""
        name = TOPICS[key]
        self.bag.write_message(self.handles[name], msg, recv_ns=pub_ns + TRANSPORT_NS,
                               pub_ns=pub_ns)
        self.counts[name] += 1

    def pose(self, topic: str, stamp_ns: int, recv_ns: int, pose: np.ndarray) -> None:
        msg = mf.pose_stamped(stamp_ns, "world", pose[:3, 3], matrix_to_quaternion(pose[:3, :3]))
        self.bag.write_message(self.handles[topic], msg, recv_ns=recv_ns,
                               pub_ns=recv_ns - TRANSPORT_NS)
        self.counts[topic] += 1


def _mocap_topics(scenario: Scenario) -> list[str]:
    return [MOCAP_TOPIC.format(rigid_body=seg.rigid_body or seg.name)
            for seg in scenario.arm.segments]


def _check_series(result: RunResult, path: str | PathLike[str]) -> dict:
    series = result.series
    missing = [key for key in _RUN_KEYS if key not in series]
    if missing:
        raise bag_error(path, f"run result lacks {missing}: run it with "
                              "run_closed_loop(..., record_frames=True)")
    return series


def _command_row(k: int, latency_s: float, dt: float, n_ticks: int) -> int | None:
    """Row of ``pressure_cmd`` that shows the command computed at tick ``k``.

    ``run_closed_loop`` records the command in force at the end of each tick; the command of
    tick ``k`` is applied at ``t_k + latency``, i.e. during tick ``k + floor(latency / dt)``.
    """
    j = k + int(math.floor(latency_s / dt + 1e-9))
    return j if j < n_ticks else None


def write_run_bag(result: RunResult, scenario: Scenario, path: str | PathLike[str], *,
                  overwrite: bool = False) -> dict[str, int]:
    """Write a closed-loop run (``record_frames=True``) as the node graph's bag.

    Returns the message count per topic. See the module doc for topics and timing.
    """
    s = _check_series(result, path)
    arm = scenario.arm
    full = list(arm.coordinate_names)
    ctl_names = list(scenario.controlled.coordinate_names)
    mocap_topics = _mocap_topics(scenario)
    n_ticks = int(s["time"].shape[0])
    dt = scenario.dt
    # ticks where the chain produced an estimate (and so a control step and a command)
    estimated = np.isfinite(s["q_full_meas"]).all(axis=1)
    vented = s["vented"] if "vented" in s else np.zeros(n_ticks, dtype=bool)
    with BagWriter(path, overwrite=overwrite) as bag:
        rec = _Recorder(bag, mocap_topics,
                        ("joint_states", "reference", "disturbance_estimate", "control_input",
                         "generalized_forces", "truth", "disturbance"),
                        mocap_topics + list(TOPICS.values()))
        put = rec.put
        for k in range(n_ticks):
            t = float(s["time"][k])
            stamp = _ns(t)
            # plant tick: ground truth, then the reference node on the same tick
            put("truth", mf.joint_state(stamp, full, position=s["q_full"][k]), stamp)
            put("disturbance", mf.joint_state(stamp, ctl_names, effort=s["d"][k]), stamp)
            _, _, qdd_d = scenario.reference.at(t)
            put("reference", mf.joint_state(stamp, ctl_names, position=s["q_d"][k],
                                            velocity=s["qd_d"][k], effort=qdd_d), stamp)
            # the mocap frame of this tick
            latency_s = float(s["latency_s"][k])
            arrive = stamp + int(round(latency_s * 1e9))
            for i, topic in enumerate(mocap_topics):
                if bool(s["mocap_valid"][k, i]):
                    rec.pose(topic, stamp, arrive, s["mocap_poses"][k, i])
            # the chain: IK -> observer -> controller -> pressure node
            if estimated[k]:
                put("joint_states", mf.joint_state(stamp, full, position=s["q_full_meas"][k],
                                                   velocity=s["qd_full_est"][k]),
                    arrive + HOP_NS)
                put("disturbance_estimate",
                    mf.joint_state(stamp, ctl_names, effort=s["d_hat"][k]), arrive + 2 * HOP_NS)
                u_c = s["u_c"][k] if "u_c" in s else None
                put("control_input", mf.joint_state(stamp, ctl_names, velocity=u_c,
                                                    effort=s["u"][k]), arrive + 3 * HOP_NS)
                tau = np.full(len(ctl_names), np.nan) if bool(vented[k]) else s["tau"][k]
                put("generalized_forces", mf.joint_state(stamp, ctl_names, effort=tau),
                    arrive + 3 * HOP_NS + _SECOND_PUBLISH_NS)
                j = _command_row(k, latency_s, dt, n_ticks)
                if j is not None:
                    put("pressure_command", mf.float64_multi_array(s["pressure_cmd"][j]),
                        arrive + 4 * HOP_NS)
            # the regulator measurement at the end of the tick (published with tick k + 1)
            put("pressure_measured", mf.float64_multi_array(s["pressure_meas"][k]),
                _ns(t + dt))
    return rec.counts


def sweep_profile(upper: np.ndarray, lower: np.ndarray, duration_s: float,
                  t: float) -> np.ndarray:
    """Actuator command of the quasi-static sweep at time ``t``.

    The duration is split into one equal slot per input; in its slot an input ramps linearly
    from its rest value (0, clipped into its limits) to its upper limit in the first half and
    back in the second; the other inputs rest.
    """
    upper = np.asarray(upper, dtype=float)
    lower = np.asarray(lower, dtype=float)
    rest = np.clip(0.0, lower, upper)
    command = rest.copy()
    m = upper.shape[0]
    if m == 0 or not 0.0 <= t < duration_s:
        return command
    slot = duration_s / m
    i = min(int(t // slot), m - 1)
    phase = (t - i * slot) / slot                      # 0 .. 1 within the slot
    ramp = 1.0 - abs(2.0 * phase - 1.0)                # 0 -> 1 -> 0
    command[i] = rest[i] + ramp * (upper[i] - rest[i])
    return command


def sweep_bag(scenario: Scenario, path: str | PathLike[str], *, duration_s: float = 8.0,
              overwrite: bool = False) -> dict[str, int]:
    """Record a quasi-static open-loop pressure sweep of the scenario's plant.

    The true plant (``make_plant``) is driven by :func:`sweep_profile` (each actuator input
    0 -> max -> 0 in turn over ``duration_s``), the command being applied at each tick; the
    mocap is emulated with the scenario's noise, latency and drops, the mocap noise and the
    regulator noise drawn from one ``default_rng(scenario.seed)`` as in ``run_closed_loop``.
    Topics: mocap, ``pressure_command``, ``pressure_measured``, ground-truth joint states
    (``q`` and ``qd`` of the full arm) and disturbance. Returns the counts per topic.
    """
    if not duration_s > 0.0:
        raise bag_error(path, f"sweep duration_s: expected a positive float, got {duration_s!r}")
    act = scenario.true_arm().actuation
    upper, lower = act.input_upper, act.input_lower
    run = open_loop_run(scenario, lambda t: sweep_profile(upper, lower, duration_s, t),
                        duration_s)
    return _write_open_loop(run, scenario, path, overwrite)


def excitation_bag(scenario: Scenario, path: str | PathLike[str], *, duration_s: float = 60.0,
                   overwrite: bool = False) -> dict[str, int]:
    """Record an open-loop identification excitation of the scenario's plant: a sine sweep
    per opposing chamber pair (one pair up while the other goes down), within the limits
    (:class:`~soft_dosmc_ros.core.identification.ExcitationSchedule`, deterministic from
    ``scenario.seed``), otherwise exactly as :func:`sweep_bag` (same topics, timing, noise)."""
    from ..core.identification.excitation import ExcitationSchedule

    if not duration_s > 0.0:
        raise bag_error(path, f"excitation duration_s: expected a positive float, got "
                              f"{duration_s!r}")
    schedule = ExcitationSchedule.for_actuation(scenario.arm.actuation, duration_s,
                                                scenario.seed)
    run = open_loop_run(scenario, schedule.command_at, duration_s)
    return _write_open_loop(run, scenario, path, overwrite)


def open_loop_run(scenario: Scenario, command_at, duration_s: float) -> dict[str, np.ndarray]:
    """Drive the scenario's true plant open loop with ``command_at(t) -> (m,)`` applied at each
    tick, with the emulated mocap; one ``default_rng(scenario.seed)`` draws the mocap noise
    (per tick, first) and the regulator noise (then). Returns per tick ``k`` (time ``k dt``):
    ``time``, true ``q``, ``qd``, the lumped disturbance ``d`` of the controlled coordinates,
    ``mocap_poses``, ``mocap_valid``, ``command`` (applied from ``t_k``) and ``p_meas``
    (the regulator measurement at ``t_{k+1}``), and ``latency_s`` (a float)."""
    from ..core.simulation.closed_loop import make_plant
    from ..core.simulation.mocap import MocapEmulator

    rng = np.random.default_rng(scenario.seed)
    plant = make_plant(scenario)
    mocap = MocapEmulator(plant.arm, scenario.plant.mocap)
    dt = 1.0 / mocap.rate_hz
    n_ticks = int(round(duration_s * mocap.rate_hz))
    idx = scenario.controlled_index
    state = plant.initial_state(scenario.plant.initial_q)
    n, m, nseg = plant.arm.n, plant.m, len(plant.arm.segments)
    out = {"time": np.arange(n_ticks) * dt, "q": np.empty((n_ticks, n)),
           "qd": np.empty((n_ticks, n)), "d": np.empty((n_ticks, idx.shape[0])),
           "mocap_poses": np.empty((n_ticks, nseg, 4, 4)),
           "mocap_valid": np.empty((n_ticks, nseg), dtype=bool),
           "command": np.empty((n_ticks, m)), "p_meas": np.empty((n_ticks, m)),
           "latency_s": mocap.latency, "dt": dt}
    for k in range(n_ticks):
        t = k * dt
        out["q"][k], out["qd"][k] = state.q, state.qd
        qdd = plant.accelerations(t, state.q, state.qd, state.p_actual)
        nominal = scenario.controlled.terms(state.q[idx], state.qd[idx])
        out["d"][k] = qdd[idx] - nominal.F - nominal.solve((plant.arm.A @ state.p_actual)[idx])
        frame = mocap.capture(t, state.q, rng)
        out["mocap_poses"][k], out["mocap_valid"][k] = frame.poses, frame.valid
        command = command_at(t)
        out["command"][k] = command
        out["p_meas"][k], state = plant.advance(state, command, (k + 1) * dt, rng)
    return out


def _write_open_loop(run: dict, scenario: Scenario, path: str | PathLike[str],
                     overwrite: bool) -> dict[str, int]:
    """The bag of :func:`open_loop_run`: per tick ground truth, disturbance, mocap, the
    command (published at the tick) and the measurement (published with the next tick)."""
    full = list(scenario.arm.coordinate_names)
    ctl_names = list(scenario.controlled.coordinate_names)
    mocap_topics = _mocap_topics(scenario)
    dt = run["dt"]
    latency_ns = int(round(run["latency_s"] * 1e9))
    with BagWriter(path, overwrite=overwrite) as bag:
        rec = _Recorder(bag, mocap_topics, ("truth", "disturbance"),
                        mocap_topics + [TOPICS[k] for k in (
                            "pressure_command", "pressure_measured", "truth", "disturbance")])
        put = rec.put
        for k in range(run["time"].shape[0]):
            stamp = _ns(k * dt)
            put("truth", mf.joint_state(stamp, full, position=run["q"][k],
                                        velocity=run["qd"][k]), stamp)
            put("disturbance", mf.joint_state(stamp, ctl_names, effort=run["d"][k]), stamp)
            arrive = stamp + latency_ns
            for i, topic in enumerate(mocap_topics):
                if bool(run["mocap_valid"][k, i]):
                    rec.pose(topic, stamp, arrive, run["mocap_poses"][k, i])
            put("pressure_command", mf.float64_multi_array(run["command"][k]), stamp)
            put("pressure_measured", mf.float64_multi_array(run["p_meas"][k]), _ns((k + 1) * dt))
    return rec.counts
