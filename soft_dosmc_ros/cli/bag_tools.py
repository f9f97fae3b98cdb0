"""Bag subcommands of ``soft-dosmc``: ``analyze``, ``replay``, ``compare-runs``, ``record-sim``.

``record-sim`` writes a simulated run (or an open-loop pressure sweep) as a bag of the node
graph's topics (:mod:`soft_dosmc_ros.bags.simulated`); ``replay`` runs the control core over a
bag's mocap offline (:func:`replay_offline`).

``soft-dosmc analyze``: metrics and figures of any recorded run, from the bag alone.

The bag needs the topics of the node graph (ARCHITECTURE.md): configuration
(``/soft_arm/ground_truth/joint_states`` from the simulated plant when present, otherwise the
estimate on ``/soft_arm/joint_states``: on hardware there is no ground truth), reference,
generalized forces, and optionally pressure commands, disturbance estimate and truth. The
time base is the header stamps (the mocap capture time, carried through the chain), so a
lockstep run on sim time and a hardware run on wall time are analysed alike. Latency is the
receive time of each pressure command minus the mocap stamp of the generalized forces that
caused it.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

TOPICS_CLOCK = "/clock"          # present: the run was on simulated time (lockstep, replay)
TOPICS = {
    "truth": "/soft_arm/ground_truth/joint_states",
    "estimate": "/soft_arm/joint_states",
    "reference": "/soft_arm/reference",
    "tau": "/soft_arm/generalized_forces",
    "u": "/soft_arm/control_input",
    "d_hat": "/soft_arm/disturbance_estimate",
    "d": "/soft_arm/ground_truth/disturbance",
    "pressure": "/soft_arm/pressure_command",
}


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _print_warnings(caught) -> None:
    """Warnings of the bag reader (e.g. a recovered, not cleanly closed bag) as one line each."""
    import sys
    seen = set()
    for w in caught:
        text = str(w.message).splitlines()[0] if str(w.message) else type(w.message).__name__
        if text not in seen:
            seen.add(text)
            print(f"warning: {text}", file=sys.stderr)


def _joint_series(bag, topic, field):
    stamps, names, values, recv = [], None, [], []
    for raw, msg in bag.decoded(topic):
        stamps.append(_stamp(msg))
        names = list(msg.name)
        values.append(np.asarray(getattr(msg, field), dtype=float))
        recv.append(raw.recv_ns * 1e-9)
    return np.asarray(stamps), names, values, np.asarray(recv)


def _at(stamps, values, t, *, exact=False):
    """Value with the latest stamp <= t (or exactly t within 0.1 ms when ``exact``)."""
    i = np.searchsorted(stamps, t + 1e-4, side="right") - 1
    if i < 0 or (exact and abs(stamps[i] - t) > 1e-4):
        return None
    return values[i]


def load_run_from_bag(path: str, scenario_path: str | None = None) -> dict:
    from ..bags import open_bag
    with open_bag(path) as bag:
        return _load_run(bag, path, scenario_path)


def _names_index(path, topic, have, wanted) -> list:
    from ..bags.errors import BagError
    missing = [n for n in wanted if n not in have]
    if missing:
        raise BagError(f"bag '{path}', topic '{topic}': no joint names {missing} (has {have})")
    return [have.index(n) for n in wanted]


def _load_run(bag, path: str, scenario_path: str | None) -> dict:
    from ..bags.errors import BagError
    available = set(bag.topics)
    for key in ("reference", "tau"):
        if TOPICS[key] not in available:
            raise BagError(f"bag '{path}', topic '{TOPICS[key]}': missing; analyze needs the "
                           "reference and the generalized forces")
    q_topic = TOPICS["truth"] if TOPICS["truth"] in available else TOPICS["estimate"]
    if q_topic not in available:
        raise BagError(f"bag '{path}': neither {TOPICS['truth']} nor {TOPICS['estimate']} "
                       "is recorded")
    t_tau, names, tau_v, tau_recv = _joint_series(bag, TOPICS["tau"], "effort")
    t_ref, ref_names, ref_v, _ = _joint_series(bag, TOPICS["reference"], "position")
    t_q, q_names, q_v, _ = _joint_series(bag, q_topic, "position")
    if not len(t_tau) or not len(t_ref) or not len(t_q):
        raise BagError(f"bag '{path}': {TOPICS['tau']}, {TOPICS['reference']} and {q_topic} "
                       "must each hold at least one message")
    idx_q = _names_index(path, q_topic, q_names, names)
    idx_r = _names_index(path, TOPICS["reference"], ref_names, names)
    optional = {}
    for key in ("d_hat", "d"):
        if TOPICS[key] in available:
            ts, nm, vals, _ = _joint_series(bag, TOPICS[key], "effort")
            if len(ts):
                optional[key] = (ts, _names_index(path, TOPICS[key], nm, names), vals)
    rows = {k: [] for k in ("time", "q", "q_d", "tau", "d", "d_hat")}
    for k, t in enumerate(t_tau):
        q = _at(t_q, q_v, t, exact=True)
        r = _at(t_ref, ref_v, t)
        if q is None or r is None:
            continue
        rows["time"].append(t)
        rows["q"].append(q[idx_q])
        rows["q_d"].append(r[idx_r])
        rows["tau"].append(tau_v[k])
        for key in ("d", "d_hat"):
            if key in optional:
                ts, ix, vals = optional[key]
                v = _at(ts, vals, t, exact=True)
                rows[key].append(v[ix] if v is not None else np.full(len(names), np.nan))
    if not rows["time"]:
        raise BagError(f"bag '{path}': no generalized-force message has a matching "
                       f"configuration on {q_topic} and a reference")
    series = {k: np.asarray(v) for k, v in rows.items() if len(v)}
    series["zeta"] = np.zeros_like(series["q"])
    # Latency: each pressure command against the latest generalized forces received before it.
    latency = []
    if TOPICS["pressure"] in available:
        p_recv, p_vals = [], []
        for raw, msg in bag.decoded(TOPICS["pressure"]):
            p_recv.append(raw.recv_ns * 1e-9)
            p_vals.append(np.asarray(msg.data, dtype=float))
        p_recv = np.asarray(p_recv)
        order = np.argsort(tau_recv)
        for tr, pv in zip(p_recv, p_vals):
            i = np.searchsorted(tau_recv[order], tr, side="right") - 1
            if i >= 0:
                latency.append(tr - t_tau[order][i])
        series["pressure_cmd"] = np.asarray(p_vals)
        series["pressure_time"] = p_recv
    saturated = np.zeros(series["tau"].shape, dtype=bool)
    if scenario_path is not None:
        from ..core.simulation.scenario import load_scenario
        act = load_scenario(scenario_path).controlled.actuation
        if not act.is_box:
            saturated = np.array([np.abs(act.saturate(t) - t) > 1e-9 for t in series["tau"]])
        else:
            tol = 1e-6 * np.maximum(np.abs(act.tau_upper), 1e-12)
            saturated = ((series["tau"] >= act.tau_upper - tol)
                         | (series["tau"] <= act.tau_lower + tol))
    series["saturated"] = saturated
    ref_arr = series["q_d"]
    change = np.nonzero(np.any(np.abs(np.diff(ref_arr, axis=0)) > 1e-9, axis=1))[0]
    # Steps are isolated jumps; a continuously moving reference (circle) has no steps.
    steps = [] if len(change) > 0.2 * len(ref_arr) else [float(series["time"][i + 1]) for i in change]
    return {"series": series, "names": names, "q_topic": q_topic, "latency": np.asarray(latency),
            "steps": steps, "sim_time": TOPICS_CLOCK in available}


def analyze_command(bag: str, out: str, *, scenario: str | None = None,
                    overwrite: bool = False) -> int:
    from ..core.simulation.metrics import compute_metrics, markdown_table, summary_row
    import warnings
    from .report import plot_run, prepare_out_dir, write_json, write_timeseries_csv
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = load_run_from_bag(bag, scenario)
    _print_warnings(caught)
    out_dir = prepare_out_dir(out, overwrite)
    s = run["series"]
    t0 = s["time"][0]
    steps = [t - t0 for t in run["steps"]]
    s = dict(s)
    s["time"] = s["time"] - t0
    metrics = compute_metrics(s["time"], s["q"], s["q_d"], s["tau"], s["saturated"],
                              step_times=steps, names=run["names"])
    bag_path = Path(bag).resolve()
    metrics["controller"] = bag_path.parent.name if bag_path.name == "bag" else bag_path.name
    metrics["configuration_topic"] = run["q_topic"]
    if scenario is None:
        metrics["saturation_fraction"] = None
    lat = run["latency"]
    # Receive times and stamps share a clock only on a wall-clock run; on simulated time (a
    # lockstep run answers in zero simulated time) the figure would mean nothing.
    plausible = lat[(lat >= 0.0) & (lat < 10.0)]
    if (lat.size and not run["sim_time"] and plausible.size >= 0.9 * lat.size
            and np.median(plausible) > 0.0):
        lat = plausible
        metrics["latency_ms"] = {"p50": float(np.percentile(lat, 50) * 1e3),
                                 "p99": float(np.percentile(lat, 99) * 1e3),
                                 "max": float(lat.max() * 1e3), "count": int(lat.size)}
    else:
        metrics["latency_ms"] = None
        lat = np.empty(0)
    write_json(out_dir / "metrics.json", metrics)
    write_timeseries_csv(out_dir / "timeseries.csv",
                         {k: v for k, v in s.items() if k in ("time", "q", "q_d", "tau", "d",
                                                             "d_hat")}, run["names"], 0)
    # Title: what ran and where the figure comes from (not the bag directory's name, "bag").
    plot_series, limits, is_pressure, scenario_name = dict(s), None, False, "scenario not given"
    if scenario is not None:
        from ..core.simulation.scenario import load_scenario
        loaded = load_scenario(scenario)
        scenario_name = loaded.name
        is_pressure = any(seg.actuation == "chambers" for seg in loaded.arm.segments)
        limits = (loaded.arm.actuation.input_lower, loaded.arm.actuation.input_upper)
    if "pressure_time" in plot_series:
        plot_series["pressure_time"] = plot_series["pressure_time"] - t0
    q_source = "ground truth" if run["q_topic"] == TOPICS["truth"] else "estimate"
    plot_run(out_dir / "run.png", plot_series, run["names"],
             f"{scenario_name}: {metrics['controller']} (bag {bag}, q from the {q_source})",
             is_pressure=is_pressure, pressure_limits=limits, steps=steps)
    print(markdown_table([summary_row(metrics)]))
    if lat.size:
        print(f"latency mocap stamp -> pressure command: p50 {metrics['latency_ms']['p50']:.2f} ms, "
              f"p99 {metrics['latency_ms']['p99']:.2f} ms over {lat.size} commands")
    print(f"wrote {out_dir}/metrics.json, timeseries.csv, run.png")
    return 0


def _validate_controller(controller: str | None, bag: str) -> None:
    from ..core.errors import ConfigError
    from ..core.simulation.scenario import CONTROLLERS
    if controller is not None and controller not in CONTROLLERS:
        raise ConfigError(f"bag '{bag}': controller: expected one of {list(CONTROLLERS)}, got "
                          f"{controller!r}")


def replay_offline(bag: str, scenario_path: str, controller: str | None = None, *,
                   mocap_topic: str | None = None):
    """Run the nodes' core (IK + velocity, observer, law, pressure mapping) over a bag's
    mocap, as fast as it computes. Returns ``(scenario, controller, series, recorded)``.
    The mocap is read where the scenario's ik_node subscribes it (``mocap.input`` and
    ``topics.mocap_*``: PoseStamped per body by default, TransformStamped, /tf or
    RigidBodies); ``mocap_topic`` (a pattern with ``{rigid_body}``) overrides that.

    ``series`` has one row per replayed (complete) mocap frame: ``time`` (header stamp, s
    since the Unix epoch), ``elapsed`` (s since the bag's first mocap frame), ``stamp_ns``,
    ``recv_time`` (latest receive time of the frame's poses, s), ``q``, ``q_d``, ``qd``,
    ``d_hat``, ``u``, ``tau``, ``zeta``, ``pressure_cmd``, ``saturated``. ``recorded`` is
    ``None`` or ``(recv_time (N,), commands (N, m))`` of the bag's
    ``/soft_arm/pressure_command``.

    The core computes in seconds since the first mocap frame, from the integer-nanosecond
    stamps (as the nodes take ``dt`` from stamp differences): absolute epoch seconds as
    floats carry only ~2.4e-7 s resolution, which would perturb every ``dt`` by ~1e-5
    relative. The reference is the recorded ``/soft_arm/reference`` when the bag has it (the
    newest stamped at or before each frame, as the controller node picks it), else the
    scenario's schedule on the time since the first frame.
    """
    from ..bags import BagError, mocap_from_bag, open_bag
    from ..bags.reader import (_FLOAT64_MULTI_ARRAY, _JOINT_STATE, _float64_multi_array_data,
                               _has_standard_definition, _joint_state_values)
    from ..core.control.common import Reference
    from ..core.estimation.configuration import ConfigurationEstimator
    from ..core.simulation.closed_loop import ControlStack
    from ..core.simulation.scenario import load_scenario
    _validate_controller(controller, bag)
    scenario = load_scenario(scenario_path)
    controller = controller or scenario.controller
    arm = scenario.arm
    # the topics (and child frames / body names) the scenario's ik_node subscribes
    mapping = (scenario.mocap_input.sources(arm) if mocap_topic is None else
               {seg.name: mocap_topic.format(rigid_body=seg.rigid_body) for seg in arm.segments})
    wanted = list(scenario.controlled.coordinate_names)
    ref_ns, ref_vals, rec_t, rec_p = [], [], [], []
    order_of: dict = {}

    def reference_message(raw, stamp, names, position) -> None:
        index = order_of.get(names)
        if index is None:
            missing = [n for n in wanted if n not in names]
            if missing:
                raise BagError(f"bag '{bag}', topic '{TOPICS['reference']}': reference "
                               f"lacks coordinates {missing} (has {list(names)})")
            index = order_of[names] = [names.index(n) for n in wanted]
        if position.shape != (len(names),):
            raise BagError(f"bag '{bag}', topic '{TOPICS['reference']}': {position.size} "
                           f"positions for {len(names)} names at recv_ns={raw.recv_ns}")
        ref_ns.append(stamp)
        ref_vals.append(position[index])

    with open_bag(bag) as handle:                      # opened once: ~70 ms per open
        topics = [TOPICS[k] for k in ("reference", "pressure") if TOPICS[k] in handle.topics]
        # JointState / Float64MultiArray in the standard Jazzy layout are decoded with struct
        # (same numbers as the generic decoder, which stays the fallback for anything else)
        def struct_decodable(key, msgtype) -> bool:
            info = handle.topics.get(TOPICS[key])
            return (info is not None and info.msgtype == msgtype
                    and _has_standard_definition(handle.typestore, msgtype))

        pressure_fast = struct_decodable("pressure", _FLOAT64_MULTI_ARRAY)
        reference_fast = struct_decodable("reference", _JOINT_STATE)

        def visit(raw) -> None:
            if raw.topic == TOPICS["pressure"]:
                data = _float64_multi_array_data(raw.data) if pressure_fast else None
                if data is None:
                    data = np.asarray(handle.decode(raw).data, dtype=float)
                rec_t.append(raw.recv_ns * 1e-9)
                rec_p.append(data)
                return
            values = _joint_state_values(raw.data) if reference_fast else None
            if values is None:
                msg = handle.decode(raw)
                values = (_stamp_ns(msg), tuple(msg.name),
                          np.asarray(msg.position, dtype=float))
            reference_message(raw, values[0], values[1], values[2])

        # one pass over the bag for the mocap, the reference and the recorded commands
        mocap = mocap_from_bag(handle, mapping, also=topics, visit=visit)
        has_ref = TOPICS["reference"] in topics
        has_pressure = TOPICS["pressure"] in topics
    ref = None
    if has_ref:
        ref_order = np.argsort(np.asarray(ref_ns, dtype=np.int64), kind="stable")
        ref = (np.asarray(ref_ns, dtype=np.int64)[ref_order], [ref_vals[i] for i in ref_order])
    recorded = (np.asarray(rec_t), rec_p) if has_pressure else None
    estimator = ConfigurationEstimator(arm, scenario.velocity, scenario.ik_iterations)
    stack = ControlStack(scenario, controller)
    idx = scenario.controlled_index
    est_state = estimator.initial_state()
    complete = mocap.complete()
    poses = np.stack([mocap.poses[s.name] for s in arm.segments], axis=1)
    stamp_ns = np.asarray(mocap.stamp_ns, dtype=np.int64)
    origin = int(stamp_ns[0])
    keys = ("time", "elapsed", "stamp_ns", "recv_time", "q", "q_d", "qd", "d_hat", "u", "tau",
            "zeta", "pressure_cmd", "saturated")
    rows = {k: [] for k in keys}
    (row_time, row_elapsed, row_stamp, row_recv, row_q, row_qd_ref, row_qd, row_d_hat, row_u,
     row_tau, row_zeta, row_p, row_sat) = (rows[k] for k in keys)
    last_t = None
    n_seg = len(arm.segments)
    validity = {flag: np.full(n_seg, flag) for flag in (False, True)}   # not rebuilt per frame
    no_zeta = np.zeros(len(idx))
    # per-frame lookups done once, vectorised (same numbers): stamps, completeness, receive
    # times, and for a recorded reference the index of the newest one at or before each frame
    # (one Reference object per recorded reference, not one per frame)
    ns_list = stamp_ns.tolist()
    complete_list = complete.tolist()
    recv_list = np.asarray(mocap.recv_time, dtype=float).tolist()
    if ref is not None:
        ref_index = (np.searchsorted(ref[0], stamp_ns, side="right") - 1).tolist()
        references: dict = {}
    step, inputs, update = stack.step, stack.mapper.inputs, estimator.update
    for k, ns in enumerate(ns_list):
        t = (ns - origin) / 1e9          # exact from integers, like the nodes' stamp arithmetic
        est, est_state = update(est_state, t, poses[k], validity[complete_list[k]])
        if est is None:
            continue
        if ref is not None:
            i = ref_index[k]
            if i < 0:
                continue                   # the controller node publishes nothing before it
            reference = references.get(i)
            if reference is None:
                reference = references[i] = Reference(ref[1][i])
        else:
            reference = Reference(*scenario.reference.at(t))
        dt = scenario.dt if last_t is None else t - last_t
        last_t = t
        q_c, qd_c = est.q[idx], est.qd[idx]
        _, obs, out = step(dt, q_c, qd_c, reference)
        p, _ = inputs(out.tau)
        row_time.append(ns * 1e-9)
        row_elapsed.append(t)
        row_stamp.append(ns)
        row_recv.append(recv_list[k])
        row_q.append(q_c)
        row_qd_ref.append(reference.q_d)
        row_qd.append(qd_c)
        row_d_hat.append(obs.d_hat)
        row_u.append(out.u)
        row_tau.append(out.tau)
        row_zeta.append(np.asarray(out.extras.get("zeta", no_zeta)))
        row_p.append(p)
        row_sat.append(out.saturated)
    series = {k: np.asarray(v) for k, v in rows.items()}
    if recorded is not None:
        recorded = (recorded[0], np.asarray(recorded[1]) if recorded[1] else np.empty((0, 0)))
    return scenario, controller, series, recorded


def match_commands(frame_recv: np.ndarray, command_recv: np.ndarray) -> np.ndarray:
    """For each replayed frame, the index of the recorded command that answers it, or -1.

    Float64MultiArray carries no stamp, so the rule is arrival order (as ``sim_plant_node``
    matches answers): the first command received after the frame's poses and before the
    next replayed frame's poses. Robust to dropped frames and to commands recorded before
    the first frame or after the last one (unlike matching by index).
    """
    frame_recv = np.asarray(frame_recv, dtype=float)
    command_recv = np.asarray(command_recv, dtype=float)
    out = np.full(frame_recv.shape[0], -1, dtype=np.int64)
    if not command_recv.size:
        return out
    first = np.searchsorted(command_recv, frame_recv, side="right")
    nxt = np.append(frame_recv[1:], np.inf)
    ok = (first < command_recv.size)
    ok[ok] &= command_recv[first[ok]] < nxt[ok]
    out[ok] = first[ok]
    return out


def replay_command(bag: str, scenario: str, out: str, *, controller: str | None = None,
                   overwrite: bool = False) -> int:
    import time as _time
    import warnings
    from ..bags.errors import BagError
    from ..core.simulation.metrics import compute_metrics, markdown_table, summary_row
    from .report import plot_run, prepare_out_dir, write_json, write_timeseries_csv
    from ..bags import read_mocap  # noqa: F401 - imported before the clock starts:
    from ..core.simulation import closed_loop  # noqa: F401 - the speed is the replay's
    _validate_controller(controller, bag)
    out_dir = prepare_out_dir(out, overwrite)
    t0 = _time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sc, controller, s, recorded = replay_offline(bag, scenario, controller)
    _print_warnings(caught)
    wall = _time.perf_counter() - t0
    if not len(s["time"]):
        raise BagError(f"bag '{bag}': no complete mocap frame to replay")
    names = sc.controlled.coordinate_names
    rel = s["elapsed"]
    steps = [t for t in sc.reference.step_times() if t > 0]
    metrics = compute_metrics(rel, s["q"], s["q_d"], s["tau"], s["saturated"], step_times=steps,
                              names=names)
    metrics.update(controller=controller, scenario=sc.name, configuration_source="ik of the mocap",
                   frames=int(len(rel)), wall_time_s=wall,
                   real_time_factor=float(rel[-1] / wall) if wall > 0 else None)
    if recorded is not None and len(recorded[0]):
        match = match_commands(s["recv_time"], recorded[0])
        ok = match >= 0
        if ok.any():
            diff = np.abs(recorded[1][match[ok]] - s["pressure_cmd"][ok])
            metrics["recorded_command_difference_pa"] = {
                "max": float(diff.max()), "compared": int(ok.sum()),
                "recorded": int(len(recorded[0])), "recomputed": int(len(s["pressure_cmd"])),
                "unmatched_frames": int((~ok).sum())}
    write_json(out_dir / "metrics.json", metrics)
    s = {k: v for k, v in s.items() if k not in ("elapsed", "stamp_ns", "recv_time")}
    s["time"] = rel
    write_timeseries_csv(out_dir / "timeseries.csv", s, names, 0)
    plot_run(out_dir / "run.png", s, names, f"replay of {Path(bag).name}: {controller}",
             is_pressure=any(seg.actuation == "chambers" for seg in sc.arm.segments))
    print(markdown_table([summary_row(metrics)]))
    if "recorded_command_difference_pa" in metrics:
        d = metrics["recorded_command_difference_pa"]
        print(f"recomputed vs recorded pressure commands: max |difference| {d['max']:.3g} Pa "
              f"over {d['compared']} commands")
    rtf = metrics["real_time_factor"]
    print(f"replayed {len(rel)} frames in {wall:.2f} s "
          f"({'-' if rtf is None else format(rtf, '.1f')}x real time); wrote "
          f"{out_dir}/metrics.json, timeseries.csv, run.png")
    return 0


def record_sim_command(scenario: str, out: str, *, controller: str | None = None,
                       duration: float | None = None, fault_at: float | None = None,
                       kind: str = "run", overwrite: bool = False) -> int:
    """``soft-dosmc record-sim``: a simulated run (or a pressure sweep) written as a bag.

    ``run``: :func:`~soft_dosmc_ros.core.simulation.closed_loop.run_closed_loop` with
    ``record_frames=True`` (``--fault-at S``: from ``S`` on the controller output is NaN, so
    the pressure side vents), written by :func:`soft_dosmc_ros.bags.simulated.write_run_bag`.
    ``sweep``: :func:`soft_dosmc_ros.bags.simulated.sweep_bag` (default 8 s).
    ``excitation``: :func:`soft_dosmc_ros.bags.simulated.excitation_bag` (default 60 s), the
    recording ``soft-dosmc identify`` is designed for.
    """
    import time as _time
    from ..bags.simulated import excitation_bag, sweep_bag, write_run_bag
    from ..core.errors import ConfigError
    from ..core.simulation.closed_loop import run_closed_loop
    from ..core.simulation.scenario import load_scenario
    if kind not in ("run", "sweep", "excitation"):
        raise ConfigError(f"--kind: expected 'run', 'sweep' or 'excitation', got {kind!r}")
    _validate_controller(controller, out)
    if duration is not None and not duration > 0.0:
        raise ConfigError(f"--duration: expected a positive number of seconds, got {duration!r}")
    if kind != "run" and (controller is not None or fault_at is not None):
        raise ConfigError(f"--kind {kind} is open loop: --controller and --fault-at do not "
                          "apply")
    if fault_at is not None and not fault_at >= 0.0:
        raise ConfigError(f"--fault-at: expected a non-negative time in s, got {fault_at!r}")
    sc = load_scenario(scenario)
    t0 = _time.perf_counter()
    if kind == "sweep":
        counts = sweep_bag(sc, out, duration_s=8.0 if duration is None else duration,
                           overwrite=overwrite)
        what = f"pressure sweep of {sc.name}"
    elif kind == "excitation":
        counts = excitation_bag(sc, out, duration_s=60.0 if duration is None else duration,
                                overwrite=overwrite)
        what = f"identification excitation of {sc.name}"
    else:
        from ..bags.writer import BagWriter
        BagWriter(out, overwrite=overwrite)       # refuse an existing target before the run
        fault = None
        if fault_at is not None:
            t_fault = float(fault_at)

            def fault(t, tau):
                return np.full_like(tau, np.nan) if t >= t_fault - 1e-9 else tau

        result = run_closed_loop(sc, controller, duration_s=duration, record_frames=True,
                                 fault=fault)
        counts = write_run_bag(result, sc, out, overwrite=overwrite)
        what = (f"{sc.name} with {result.controller}"
                + (f", controller fault from {fault_at:g} s" if fault_at is not None else ""))
    wall = _time.perf_counter() - t0
    print(f"wrote {out}: {what}, {sum(counts.values())} messages on {len(counts)} topics "
          f"({wall:.1f} s)")
    return 0


def compare_runs_command(metrics_files) -> int:
    """A table of several runs' metrics.json (one row each, named by the run directory)."""
    from ..core.simulation.metrics import markdown_table, summary_row
    rows = []
    for path in metrics_files:
        path = Path(path)
        data = json.loads(path.read_text(encoding="utf-8"))
        data["controller"] = path.parent.parent.name if path.parent.name == "analysis" \
            else path.parent.name
        rows.append(summary_row(data))
    print(markdown_table(rows))
    return 0


def _guarded(handler, what):
    """Wrap a subcommand: failures that ``cli.main`` does not translate (``OSError`` such as
    permission denied, or a library error on a damaged bag) become one ``error: ...`` line and
    exit status 1 instead of a traceback. ``SOFT_DOSMC_DEBUG=1`` re-raises them."""
    import os
    import sys

    from ..core.errors import ConfigError

    def run(args):
        try:
            return handler(args)
        except (ConfigError, FileExistsError, FileNotFoundError, ValueError):
            raise                                   # cli.main prints these as "error: ..."
        except Exception as err:  # noqa: BLE001 - the CLI contract: no traceback
            if os.environ.get("SOFT_DOSMC_DEBUG"):
                raise
            target = getattr(args, what, None)
            where = f"bag '{target}': " if target else ""
            text = str(err).splitlines()[0] if str(err) else ""
            print(f"error: {where}{type(err).__name__}: {text}".rstrip(": "), file=sys.stderr)
            return 1
    return run


def add_parsers(sub) -> None:
    rp = sub.add_parser("replay", help="run the control core over a bag's mocap, offline")
    rp.add_argument("bag")
    rp.add_argument("--scenario", required=True)
    rp.add_argument("--controller", default=None)
    rp.add_argument("--out", required=True)
    rp.add_argument("--overwrite", action="store_true")
    rp.set_defaults(handler=_guarded(lambda a: replay_command(
        a.bag, a.scenario, a.out, controller=a.controller, overwrite=a.overwrite), "bag"))
    cr = sub.add_parser("compare-runs", help="table of several runs' metrics.json files")
    cr.add_argument("metrics", nargs="+")
    cr.set_defaults(handler=lambda a: compare_runs_command(a.metrics))
    analyze = sub.add_parser("analyze", help="metrics and plots of a recorded run (a bag)")
    analyze.add_argument("bag")
    analyze.add_argument("--out", required=True)
    analyze.add_argument("--scenario", default=None,
                         help="scenario file, for the input limits (saturation fraction)")
    analyze.add_argument("--overwrite", action="store_true")
    analyze.set_defaults(handler=_guarded(lambda a: analyze_command(
        a.bag, a.out, scenario=a.scenario, overwrite=a.overwrite), "bag"))
    rs = sub.add_parser("record-sim", help="write a simulated run (or pressure sweep) as a bag "
                                           "that looks like ros2 bag record of the node graph")
    rs.add_argument("--scenario", required=True, help="scenario parameter file (config/*.yaml)")
    rs.add_argument("--controller", default=None,
                    help="law to run (default: the scenario's controller_node.controller)")
    rs.add_argument("--duration", type=float, default=None,
                    help="seconds (default: scenario.duration_s; sweep: 8; excitation: 60)")
    rs.add_argument("--fault-at", type=float, default=None, dest="fault_at",
                    help="from this time (s) on the controller output is NaN (pressure side vents)")
    rs.add_argument("--kind", default="run", choices=("run", "sweep", "excitation"),
                    help="run: closed loop; sweep: quasi-static pressure ramps; excitation: "
                         "pseudo-random pressure steps per chamber pair (for identify)")
    rs.add_argument("--out", required=True, help="bag directory to write")
    rs.add_argument("--overwrite", action="store_true", help="replace an existing bag")
    rs.set_defaults(handler=_guarded(lambda a: record_sim_command(
        a.scenario, a.out, controller=a.controller, duration=a.duration, fault_at=a.fault_at,
        kind=a.kind, overwrite=a.overwrite), "out"))
