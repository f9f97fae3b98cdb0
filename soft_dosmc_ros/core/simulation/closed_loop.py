"""The whole loop in one process: plant -> mocap -> IK/velocity -> observer -> law -> pressures.

This runs the *same* stage objects as the node graph, in the same order and with the same
timing convention, so an offline run and a lockstep run of the nodes agree:

tick k at ``t_k = k / rate``:
  1. the plant is at ``t_k``; a mocap frame is captured (noise, drops from the seeded rng);
  2. the frame reaches IK + velocity (``ik_node``); an incomplete frame skips the tick and the
     previous command stays applied;
  3. the observer (``observer_node``) integrates over the interval since its last update with
     the input applied then, and the law (``controller_node``) computes ``tau`` for the
     controlled coordinates with this tick's ``d_hat``;
  4. ``pressure_node`` maps ``tau`` to actuator inputs; they reach the plant ``latency_s``
     after the capture (the plant integrates the interval piecewise);
  5. the plant advances to ``t_{k+1}`` through its regulator.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..actuation import RegulatorParams
from ..actuation.mapper import PressureMapper
from ..control.common import Reference
from ..control.factory import make_gains, make_law
from ..estimation.configuration import ConfigurationEstimator
from ..observer import ObserverGains, SlidingModeObserver
from .mocap import MocapEmulator
from .plant import SimulatedPlant, paper_disturbance
from .scenario import Scenario


@dataclass
class RunResult:
    """Time series of one run (arrays with one row per control tick) and its metadata."""

    scenario: str
    controller: str
    coordinate_names: tuple[str, ...]          # controlled coordinates
    full_names: tuple[str, ...]                # all plant coordinates
    series: dict = field(default_factory=dict)
    step_times: list = field(default_factory=list)
    disturbance_window_s: tuple | None = None
    skipped_ticks: int = 0


class ControlStack:
    """Observer + law + pressure mapping for the controlled coordinates of a scenario."""

    def __init__(self, scenario: Scenario, controller: str) -> None:
        self.model = scenario.controlled
        n = self.model.n
        self.observer = SlidingModeObserver(ObserverGains.from_mapping(scenario.observer, n))
        gains = make_gains(controller, scenario.gains_for(controller), n)
        self.law = make_law(controller, gains, self.model.actuation.saturate)
        self.mapper = PressureMapper(scenario.arm, scenario.controlled_index,
                                     scenario.base_pressure_pa)
        self.obs_state = self.observer.initial_state(n)
        self.law_state = self.law.initial_state(n)
        self.u_applied = np.zeros(n)

    def step(self, dt: float, q: np.ndarray, qd: np.ndarray, reference: Reference):
        terms = self.model.terms(q, qd)
        obs, self.obs_state = self.observer.step(self.obs_state, dt=dt, qd=qd, F=terms.F,
                                                 u=self.u_applied)
        out, self.law_state = self.law.step(self.law_state, dt=dt, q=q, qd=qd,
                                            reference=reference, terms=terms, d_hat=obs.d_hat)
        self.u_applied = out.u
        return terms, obs, out


def make_plant(scenario: Scenario) -> SimulatedPlant:
    arm = scenario.true_arm()
    cfg = scenario.plant
    lower, upper = arm.actuation.input_lower, arm.actuation.input_upper
    regulator = RegulatorParams.from_config(cfg.regulator, p_min_pa=lower, p_max_pa=upper,
                                            prefix="plant.regulator.") if cfg.regulator else None
    disturbance = paper_disturbance(len(arm.segments)) if cfg.disturbance == "paper" else None
    return SimulatedPlant(arm, regulator=regulator, disturbance=disturbance,
                          internal_dt=cfg.internal_dt, integrator=cfg.integrator)


def run_closed_loop(scenario: Scenario, controller: str | None = None, *,
                    duration_s: float | None = None,
                    progress: Callable[[int, int], None] | None = None,
                    record_frames: bool = False,
                    fault: Callable[[float, np.ndarray], np.ndarray] | None = None) -> RunResult:
    """Run a scenario offline with one controller; returns the recorded time series.

    ``record_frames`` also keeps every mocap frame (``mocap_poses (K, n_seg, 4, 4)``,
    ``mocap_valid (K, n_seg)``) and the full-arm estimate (``q_full_meas``, ``qd_full_est``),
    enough to write the run as a bag. ``fault(t, tau) -> tau`` replaces the controller output
    (e.g. NaN from some time on, to exercise the pressure side's venting).
    """
    controller = controller or scenario.controller
    rng = np.random.default_rng(scenario.seed)
    plant = make_plant(scenario)
    mocap = MocapEmulator(plant.arm, scenario.plant.mocap)
    if abs(mocap.rate_hz - scenario.rate_hz) > 1e-9:
        raise ValueError(f"plant.mocap.rate_hz ({mocap.rate_hz}) must equal scenario.rate_hz "
                         f"({scenario.rate_hz}) offline: the chain is event-driven by mocap")
    estimator = ConfigurationEstimator(scenario.arm, scenario.velocity, scenario.ik_iterations)
    stack = ControlStack(scenario, controller)
    idx = scenario.controlled_index
    dt = scenario.dt
    duration = scenario.duration_s if duration_s is None else duration_s
    n_ticks = int(round(duration * scenario.rate_hz))
    latency = mocap.latency

    state = plant.initial_state(scenario.plant.initial_q)
    est_state = estimator.initial_state()
    command = stack.mapper.vent()
    pending: deque = deque()            # (apply_time, command) in time order
    last_control_t = None
    names = scenario.controlled.coordinate_names
    rec = {key: [] for key in ("time", "q", "q_full", "q_meas", "qd", "qd_est", "q_d", "qd_d",
                               "d", "d_hat", "u", "u_c", "tau", "tau_c", "pressure_cmd",
                               "pressure_meas", "zeta", "saturated", "latency_s",
                               "mocap_poses", "mocap_valid", "q_full_meas", "qd_full_est",
                               "vented")}
    skipped = 0
    p_meas = state.p_actual
    for k in range(n_ticks):
        t = k * dt
        q_k, qd_k = state.q.copy(), state.qd.copy()
        frame = mocap.capture(t, state.q, rng)
        est, est_state = estimator.update(est_state, frame.stamp, frame.poses, frame.valid)
        q_d, qd_d, qdd_d = scenario.reference.at(t)
        zeta = np.zeros(len(idx))
        vented = False
        if est is None:
            skipped += 1
            out = None
        else:
            q_c, qd_c = est.q[idx], est.qd[idx]
            ctl_dt = dt if last_control_t is None else t - last_control_t
            last_control_t = t
            terms, obs, out = stack.step(ctl_dt, q_c, qd_c, Reference(q_d, qd_d, qdd_d))
            tau_out = out.tau if fault is None else fault(t, out.tau)
            new_command, vented = stack.mapper.inputs(tau_out)
            pending.append((t + latency, new_command))
            zeta = out.extras.get("zeta", zeta)
        # True lumped disturbance of (3) on the controlled coordinates at t_k: the true
        # acceleration minus the nominal drift and the applied virtual input.
        qdd_true = plant.accelerations(t, state.q, state.qd, state.p_actual)
        nominal = stack.model.terms(state.q[idx], state.qd[idx])
        tau_applied = (plant.arm.A @ state.p_actual)[idx]
        d_true = qdd_true[idx] - nominal.F - nominal.solve(tau_applied)
        # Advance the plant to t_{k+1}, switching commands when they arrive.
        t_next = (k + 1) * dt
        while pending and pending[0][0] < t_next - 1e-12:
            t_apply, cmd = pending.popleft()
            p_meas, state = plant.advance(state, command, max(t_apply, state.t), rng)
            command = cmd
        p_meas, state_next = plant.advance(state, command, t_next, rng)
        rec["time"].append(t)
        rec["q"].append(q_k[idx])
        rec["q_full"].append(q_k)
        rec["q_meas"].append(est.q[idx] if est is not None else np.full(len(idx), np.nan))
        rec["qd"].append(qd_k[idx])
        rec["qd_est"].append(est.qd[idx] if est is not None else np.full(len(idx), np.nan))
        rec["q_d"].append(q_d)
        rec["qd_d"].append(qd_d)
        rec["d"].append(d_true)
        rec["d_hat"].append(stack.obs_state.d_hat.copy())
        rec["u"].append(stack.u_applied.copy())
        rec["u_c"].append(out.u_c if out is not None else np.full(len(idx), np.nan))
        rec["tau"].append(out.tau if out is not None else np.full(len(idx), np.nan))
        rec["tau_c"].append(out.extras.get("tau_c", out.tau) if out is not None
                            else np.full(len(idx), np.nan))
        rec["pressure_cmd"].append(command.copy())
        rec["pressure_meas"].append(p_meas.copy())
        rec["zeta"].append(np.asarray(zeta, dtype=float))
        rec["saturated"].append(out.saturated.copy() if out is not None
                                else np.zeros(len(idx), dtype=bool))
        rec["latency_s"].append(latency)
        if record_frames:
            n_full = scenario.arm.n
            rec["mocap_poses"].append(frame.poses)
            rec["mocap_valid"].append(frame.valid)
            rec["q_full_meas"].append(est.q if est is not None else np.full(n_full, np.nan))
            rec["qd_full_est"].append(est.qd if est is not None else np.full(n_full, np.nan))
            rec["vented"].append(bool(est is not None and vented))
        state = state_next
        if progress is not None:
            progress(k + 1, n_ticks)
    series = {key: np.asarray(value) for key, value in rec.items() if len(value)}
    return RunResult(scenario=scenario.name, controller=controller, coordinate_names=names,
                     full_names=scenario.arm.coordinate_names, series=series,
                     step_times=list(scenario.reference.step_times()),
                     disturbance_window_s=scenario.disturbance_window_s, skipped_ticks=skipped)

