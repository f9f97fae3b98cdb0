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

Two engines run this loop (``run_closed_loop(..., engine=)``): the Python loop below, one
stage call at a time, and :func:`.closed_loop_kernels.run_ticks`, every tick inside one
numba call, which calls the same stage kernels in the same order with the same draws from
the rng and so records the same series (bit-identical in the tests). ``"auto"`` takes the
kernel whenever the stages have kernel forms (:func:`kernel_unsupported`).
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
    """Observer + law + pressure mapping for the controlled coordinates of a scenario.

    ``use_observer=False`` (a study switch, see :func:`run_closed_loop`) skips the observer:
    the law gets no ``d_hat`` (zeros), ``step`` returns ``obs = None`` and the state's
    ``d_hat`` stays 0."""

    def __init__(self, scenario: Scenario, controller: str, *, use_observer: bool = True) -> None:
        self.model = scenario.controlled
        self.use_observer = bool(use_observer)
        n = self.model.n
        self.observer = SlidingModeObserver(ObserverGains.from_mapping(scenario.observer, n))
        gains = make_gains(controller, scenario.gains_for(controller), n, model=self.model,
                           dt=scenario.dt)
        self.law = make_law(controller, gains, self.model.actuation.saturate)
        self.mapper = PressureMapper(scenario.arm, scenario.controlled_index,
                                     scenario.base_pressure_pa)
        self.obs_state = self.observer.initial_state(n)
        self.law_state = self.law.initial_state(n)
        self.u_applied = np.zeros(n)

    def step(self, dt: float, q: np.ndarray, qd: np.ndarray, reference: Reference):
        terms = self.model.terms(q, qd)
        obs = None
        if self.use_observer:
            obs, self.obs_state = self.observer.step(self.obs_state, dt=dt, qd=qd, F=terms.F,
                                                     u=self.u_applied)
        out, self.law_state = self.law.step(self.law_state, dt=dt, q=q, qd=qd,
                                            reference=reference, terms=terms,
                                            d_hat=None if obs is None else obs.d_hat)
        self.u_applied = out.u
        return terms, obs, out


def make_plant(scenario: Scenario) -> SimulatedPlant:
    arm = scenario.true_arm()
    cfg = scenario.plant
    lower, upper = arm.actuation.input_lower, arm.actuation.input_upper
    regulator = RegulatorParams.from_config(cfg.regulator, p_min_pa=lower, p_max_pa=upper,
                                            prefix="plant.regulator.") if cfg.regulator else None
    disturbance = (paper_disturbance(len(arm.segments), cfg.disturbance_scale)
                   if cfg.disturbance == "paper" else None)
    return SimulatedPlant(arm, regulator=regulator, disturbance=disturbance,
                          internal_dt=cfg.internal_dt, integrator=cfg.integrator)


ENGINES = ("auto", "kernel", "python")
#: where the chain's velocity comes from (``run_closed_loop(..., velocity_source=)``)
VELOCITY_SOURCES = ("estimator", "true")


def run_closed_loop(scenario: Scenario, controller: str | None = None, *,
                    duration_s: float | None = None,
                    progress: Callable[[int, int], None] | None = None,
                    record_frames: bool = False,
                    fault: Callable[[float, np.ndarray], np.ndarray] | None = None,
                    engine: str = "auto", velocity_source: str = "estimator",
                    use_observer: bool = True, ground_truth: bool = True) -> RunResult:
    """Run a scenario offline with one controller; returns the recorded time series.

    ``record_frames`` also keeps every mocap frame (``mocap_poses (K, n_seg, 4, 4)``,
    ``mocap_valid (K, n_seg)``) and the full-arm estimate (``q_full_meas``, ``qd_full_est``),
    enough to write the run as a bag. ``fault(t, tau) -> tau`` replaces the controller output
    (e.g. NaN from some time on, to exercise the pressure side's venting).

    ``engine``: ``"kernel"`` runs every tick inside one numba call
    (:func:`.closed_loop_kernels.run_ticks`: the same stage kernels in the same order, the
    same draws from the rng, the same series); ``"python"`` the loop below, one stage call
    at a time; ``"auto"`` (default) the kernel whenever the configuration allows it
    (:func:`kernel_unsupported`), else the Python loop. With the kernel, ``progress`` is
    called once, at the end. A stage that fails in the kernel makes the Python loop run the
    scenario again, so the error raised is the Python loop's own.

    Two study switches (``benchmarks/experiment_study.py``; the defaults are the chain the
    nodes run, and no scenario file can set them): ``velocity_source="true"`` feeds the
    observer and the law the plant's true velocity at the capture instant instead of the
    estimator's (the estimator still runs and ``qd_est`` records it): a bound on what a better
    estimator could give; ``use_observer=False`` runs the law with ``d_hat = 0``. Both run the
    Python loop (``engine="kernel"`` refuses them).

    ``ground_truth=False`` skips the true lumped disturbance ``d`` of every tick (the plant's
    true acceleration and the nominal terms at the true state: two model evaluations a tick,
    an eighth of a run of the experiment) and leaves ``d`` out of the series; every other
    series is the same to the bit. For callers that only need the metrics (``soft-dosmc
    sweep``); a failure of the true model then shows at the plant's next substep instead.
    """
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {list(ENGINES)}, got {engine!r}")
    if velocity_source not in VELOCITY_SOURCES:
        raise ValueError(f"velocity_source: expected one of {list(VELOCITY_SOURCES)}, got "
                         f"{velocity_source!r}")
    controller = controller or scenario.controller
    options = {"velocity_source": velocity_source, "use_observer": bool(use_observer),
               "ground_truth": bool(ground_truth)}
    setup = _Setup(scenario, controller, duration_s, **options)
    if engine != "python":
        reason = kernel_unsupported(setup, fault=fault)
        if reason is None:
            result = _run_kernel(setup, record_frames)
            if result is not None:
                if progress is not None:
                    progress(setup.n_ticks, setup.n_ticks)
                return result
            # a stage failed inside the kernel: the Python loop raises its own error
            setup = _Setup(scenario, controller, duration_s, **options)
        elif engine == "kernel":
            raise ValueError(f"engine='kernel': this run cannot use the fused kernel: {reason}")
    return _run_python(setup, progress, record_frames, fault)


class _Setup:
    """The stage objects of one run, built in the order the loop always built them."""

    def __init__(self, scenario: Scenario, controller: str, duration_s: float | None, *,
                 velocity_source: str = "estimator", use_observer: bool = True,
                 ground_truth: bool = True) -> None:
        self.scenario = scenario
        self.controller = controller
        self.true_velocity = velocity_source == "true"
        self.ground_truth = ground_truth
        self.rng = np.random.default_rng(scenario.seed)
        self.plant = plant = make_plant(scenario)
        self.mocap = mocap = MocapEmulator(plant.arm, scenario.plant.mocap)
        if abs(mocap.rate_hz - scenario.rate_hz) > 1e-9:
            raise ValueError(f"plant.mocap.rate_hz ({mocap.rate_hz}) must equal scenario.rate_hz "
                             f"({scenario.rate_hz}) offline: the chain is event-driven by mocap")
        self.estimator = ConfigurationEstimator(scenario.arm, scenario.velocity,
                                                scenario.ik_iterations)
        self.stack = ControlStack(scenario, controller, use_observer=use_observer)
        duration = scenario.duration_s if duration_s is None else duration_s
        self.n_ticks = int(round(duration * scenario.rate_hz))


def _run_python(setup: _Setup, progress, record_frames: bool, fault) -> RunResult:
    """The offline loop, one stage call at a time (module doc)."""
    scenario, controller = setup.scenario, setup.controller
    rng, plant, mocap = setup.rng, setup.plant, setup.mocap
    estimator, stack = setup.estimator, setup.stack
    idx = scenario.controlled_index
    dt = scenario.dt
    n_ticks = setup.n_ticks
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
            q_c = est.q[idx]
            qd_c = qd_k[idx] if setup.true_velocity else est.qd[idx]
            ctl_dt = dt if last_control_t is None else t - last_control_t
            last_control_t = t
            terms, obs, out = stack.step(ctl_dt, q_c, qd_c, Reference(q_d, qd_d, qdd_d))
            tau_out = out.tau if fault is None else fault(t, out.tau)
            new_command, vented = stack.mapper.inputs(tau_out)
            pending.append((t + latency, new_command))
            zeta = out.extras.get("zeta", zeta)
        # True lumped disturbance of (3) on the controlled coordinates at t_k: the true
        # acceleration minus the nominal drift and the applied virtual input.
        if setup.ground_truth:
            qdd_true = plant.accelerations(t, state.q, state.qd, state.p_actual)
            nominal = stack.model.terms(state.q[idx], state.qd[idx])
            tau_applied = (plant.arm.A @ state.p_actual)[idx]
            rec["d"].append(qdd_true[idx] - nominal.F - nominal.solve(tau_applied))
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


# ----------------------------------------------------------------------------- fused kernel
#: series of :func:`.closed_loop_kernels.run_ticks` (its ``rec`` tuple), with their widths
_KERNEL_SERIES = ("q", "q_full", "q_meas", "qd", "qd_est", "d", "d_hat", "u", "u_c", "tau",
                  "pressure_cmd", "pressure_meas", "zeta", "saturated", "mocap_poses",
                  "mocap_valid", "q_full_meas", "qd_full_est", "vented")
#: the order in which the Python loop records its series (the kernel path's dict keeps it)
_SERIES_ORDER = ("time", "q", "q_full", "q_meas", "qd", "qd_est", "q_d", "qd_d", "d", "d_hat",
                 "u", "u_c", "tau", "tau_c", "pressure_cmd", "pressure_meas", "zeta",
                 "saturated", "latency_s", "mocap_poses", "mocap_valid", "q_full_meas",
                 "qd_full_est", "vented")
_FRAME_SERIES = ("mocap_poses", "mocap_valid", "q_full_meas", "qd_full_est", "vented")


def kernel_unsupported(setup: "_Setup", *, fault=None) -> str | None:
    """Why the run of ``setup`` cannot use the fused kernel, or ``None`` when it can: a box
    law in {dosmc, dosmc_nosat, gc_pid, ismc}, a structured (closed-form) pressure map, a
    closed-form plant disturbance, a velocity estimator with a kernel, and no ``fault``.
    (The stage objects' packed kernel arrays are read here and in :func:`_kernel_arguments`.)"""
    if fault is not None:
        return "a fault callable replaces the controller output in Python"
    if getattr(setup, "true_velocity", False):
        return "velocity_source='true' (a study switch of the Python loop)"
    if not setup.stack.use_observer:
        return "use_observer=False (a study switch of the Python loop)"
    try:
        return _unsupported_stage(setup)
    except AttributeError as err:         # a stage object without the packed arrays read here
        return f"a stage has no kernel form ({err})"


def _unsupported_stage(setup: "_Setup") -> str | None:
    from ..control.dosmc import Dosmc
    from ..control.gc_pid import GcPid
    from ..control.ismc import Ismc
    from ..estimation.velocity import KalmanVelocity, SavitzkyGolayVelocity
    from . import plant_kernels as _pk

    law = setup.stack.law
    if type(law) not in (Dosmc, GcPid, Ismc):
        return f"law {type(law).__name__} has no fused form"
    if not getattr(law, "_clips", False):
        return (f"controller {setup.controller!r}: the actuator map of the controlled "
                f"coordinates is not a box (the law calls saturate in Python)")
    if not getattr(setup.stack.mapper.sub, "_structured_only", False):
        return "the pressure map needs a least-squares solver (not closed form)"
    if setup.plant._dist_kind == _pk.DIST_TABLE:
        return "the plant disturbance is a Python callable (no kernel form)"
    velocity = setup.estimator.velocity
    if type(velocity) is KalmanVelocity:
        if velocity._size is not None and velocity._size != setup.scenario.arm.n:
            return "the Kalman tuning does not match the arm's coordinates"
    elif type(velocity) is not SavitzkyGolayVelocity:
        return f"velocity estimator {type(velocity).__name__} has no kernel"
    return None


def _kernel_arguments(setup: "_Setup", record_frames: bool):
    """The argument tuples of :func:`.closed_loop_kernels.run_ticks` from the stage objects
    (their packed kernel arrays, as their own methods pass them), and the output series."""
    from ..control.dosmc import Dosmc
    from ..control.gc_pid import GcPid
    from ..estimation.velocity import KalmanVelocity
    from ..model.arm import _TIP
    from . import closed_loop_kernels as _ck

    scenario, plant, stack = setup.scenario, setup.plant, setup.stack
    arm, true_arm = scenario.arm, plant.arm
    _, markers, _ = true_arm._mocap_constants()
    mocap = (true_arm.kernel_params, _TIP, np.ascontiguousarray(true_arm.base_in_world),
             np.ascontiguousarray(markers), float(setup.mocap.position_noise),
             float(setup.mocap.rotation_noise), float(setup.mocap.drop_probability))

    world_to_base, _, marker_inv = arm._mocap_constants()
    velocity = setup.estimator.velocity
    if type(velocity) is KalmanVelocity:
        kind, tuning = _ck.VEL_KALMAN, velocity._tuning
        weights, degree, tolerance = np.zeros(1), 0, 0.0
        times0, last_dt0 = np.zeros(1), 0.0
    else:
        kind, tuning = _ck.VEL_SAVGOL, np.zeros((1, 1))
        weights, degree, tolerance = velocity._unit_weights, velocity.degree, velocity.dt_tolerance
        first = velocity.initial_state(np.zeros(arm.n))
        times0, last_dt0 = first.times, first.last_dt
    estimator = (arm._seg_int, arm._seg_f, world_to_base, marker_inv,
                 int(setup.estimator.ik_iterations), kind, tuning, weights, int(degree),
                 float(tolerance), np.ascontiguousarray(times0, dtype=float), float(last_dt0))

    law = stack.law
    law_code = (_ck.LAW_DOSMC if isinstance(law, Dosmc) else
                _ck.LAW_GC_PID if isinstance(law, GcPid) else _ck.LAW_ISMC)
    obs = stack.observer
    idx = np.ascontiguousarray(scenario.controlled_index, dtype=np.int64)
    control = (idx, stack.model.kernel_params, obs._gains, obs._phi, obs._substeps, law_code,
               law._P)

    mapper = stack.mapper
    sub = mapper.sub
    pressure = (sub._tau_bounds, sub._s_idx, sub._s_coef, sub._p_idx, sub._p_val,
                sub._zero_act, sub._in_bounds, mapper._base_sub,
                np.ascontiguousarray(mapper.parent, dtype=np.int64),
                np.ascontiguousarray(mapper.idle, dtype=float))

    plant_args = (plant._model, plant._A, plant.internal_dt, plant._rk4, plant._bounds,
                  float(plant._lag), float(plant._rate), float(plant._noise_std),
                  plant._dist_kind, plant._dist_params, plant._no_table, plant._dl_index,
                  plant._rest_length, plant.arm.A)
    start = plant.initial_state(scenario.plant.initial_q)
    reg = start.regulator
    state = (start.q.copy(), start.qd.copy(), reg.p.copy(), reg.pending.copy(),
             mapper.vent())

    K, n, nc, m = setup.n_ticks, arm.n, len(idx), plant.m
    S = len(arm.segments)
    dt = scenario.dt
    # the reference at every tick, as the loop asks for it (one Python call per tick: most
    # of what a run costs outside the kernel, so kept by the reference for the next run)
    reference = scenario.reference.sampled(K, dt)
    F = K if record_frames else 0
    # the kernel gets writable copies of the shared read-only samples (a few kB): numba
    # compiles a law's kernel once per array flag, and the nodes pass writable arrays, so
    # the fused loop links the very version of each law that the nodes use
    ref_args = tuple(part.copy() for part in reference)
    shapes = {"q": (K, nc), "q_full": (K, n), "q_meas": (K, nc), "qd": (K, nc),
              "qd_est": (K, nc), "d": (K, nc), "d_hat": (K, nc), "u": (K, nc),
              "u_c": (K, nc), "tau": (K, nc), "pressure_cmd": (K, m),
              "pressure_meas": (K, m), "zeta": (K, nc), "saturated": (K, nc),
              "mocap_poses": (F, S, 4, 4), "mocap_valid": (F, S), "q_full_meas": (F, n),
              "qd_full_est": (F, n), "vented": (F,)}
    boolean = {"saturated", "mocap_valid", "vented"}
    rec = {key: np.empty(shapes[key], dtype=bool if key in boolean else float)
           for key in _KERNEL_SERIES}
    args = (K, float(dt), float(setup.mocap.latency), setup.rng, mocap, estimator, control,
            pressure, plant_args, state, ref_args,
            tuple(rec[key] for key in _KERNEL_SERIES), bool(record_frames),
            bool(setup.ground_truth))
    return args, rec, reference


def _run_kernel(setup: "_Setup", record_frames: bool) -> RunResult | None:
    """The run in one kernel call; ``None`` when a stage failed in it (the caller reruns the
    Python loop, which raises that stage's error)."""
    from .closed_loop_kernels import STATUS_OK, run_ticks

    scenario = setup.scenario
    args, rec, reference = _kernel_arguments(setup, record_frames)
    status, _, skipped = run_ticks(*args)
    if status != STATUS_OK:
        return None
    K = setup.n_ticks
    series = {}
    if K:
        dt = scenario.dt
        rec["time"] = np.arange(K, dtype=float) * dt      # k * dt, the same digits
        rec["q_d"], rec["qd_d"] = reference[0].copy(), reference[1].copy()
        rec["tau_c"] = rec["tau"].copy()          # no law reports a tau_c of its own
        rec["latency_s"] = np.full(K, float(setup.mocap.latency))
        keys = tuple(key for key in _SERIES_ORDER
                     if (record_frames or key not in _FRAME_SERIES)
                     and (setup.ground_truth or key != "d"))
        series = {key: rec[key] for key in keys}
    return RunResult(scenario=scenario.name, controller=setup.controller,
                     coordinate_names=scenario.controlled.coordinate_names,
                     full_names=scenario.arm.coordinate_names, series=series,
                     step_times=list(scenario.reference.step_times()),
                     disturbance_window_s=scenario.disturbance_window_s,
                     skipped_ticks=int(skipped))
