"""``soft-dosmc analyze``: metrics and figures of any recorded run, from the bag alone.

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
    from ..bags.errors import BagError
    bag = open_bag(path)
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
    idx_q = [q_names.index(n) for n in names]
    idx_r = [ref_names.index(n) for n in names]
    optional = {}
    for key in ("d_hat", "d"):
        if TOPICS[key] in available:
            ts, nm, vals, _ = _joint_series(bag, TOPICS[key], "effort")
            optional[key] = (ts, [nm.index(n) for n in names], vals)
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
    bag.close()
    return {"series": series, "names": names, "q_topic": q_topic, "latency": np.asarray(latency),
            "steps": steps}


def analyze_command(bag: str, out: str, *, scenario: str | None = None,
                    overwrite: bool = False) -> int:
    from ..core.simulation.metrics import compute_metrics, markdown_table, summary_row
    from .report import plot_run, prepare_out_dir, write_json, write_timeseries_csv
    run = load_run_from_bag(bag, scenario)
    out_dir = prepare_out_dir(out, overwrite)
    s = run["series"]
    t0 = s["time"][0]
    steps = [t - t0 for t in run["steps"]]
    s = dict(s)
    s["time"] = s["time"] - t0
    metrics = compute_metrics(s["time"], s["q"], s["q_d"], s["tau"], s["saturated"],
                              step_times=steps, names=run["names"])
    metrics["controller"] = Path(bag).name
    metrics["configuration_topic"] = run["q_topic"]
    if scenario is None:
        metrics["saturation_fraction"] = None
    lat = run["latency"]
    if lat.size:
        metrics["latency_ms"] = {"p50": float(np.percentile(lat, 50) * 1e3),
                                 "p99": float(np.percentile(lat, 99) * 1e3),
                                 "max": float(lat.max() * 1e3), "count": int(lat.size)}
    write_json(out_dir / "metrics.json", metrics)
    write_timeseries_csv(out_dir / "timeseries.csv",
                         {k: v for k, v in s.items() if k in ("time", "q", "q_d", "tau", "d",
                                                             "d_hat")}, run["names"], 0)
    plot_series = {k: v for k, v in s.items() if k != "pressure_cmd"}
    plot_run(out_dir / "run.png", plot_series, run["names"], f"{Path(bag).name}",
             is_pressure=False)
    print(markdown_table([summary_row(metrics)]))
    if lat.size:
        print(f"latency mocap stamp -> pressure command: p50 {metrics['latency_ms']['p50']:.2f} ms, "
              f"p99 {metrics['latency_ms']['p99']:.2f} ms over {lat.size} commands")
    print(f"wrote {out_dir}/metrics.json, timeseries.csv, run.png")
    return 0


def replay_offline(bag: str, scenario_path: str, controller: str | None = None, *,
                   mocap_topic: str = "/vrpn_mocap/{rigid_body}/pose"):
    """Run the nodes' core (IK + velocity, observer, law, pressure mapping) over a bag's
    mocap, as fast as it computes. Returns ``(series, names, recorded_commands)``.

    The reference is the recorded ``/soft_arm/reference`` when the bag has it (latest by stamp
    at each frame, as the controller node sees it), else the scenario's schedule.
    """
    from ..bags import open_bag, read_mocap
    from ..core.control.common import Reference
    from ..core.estimation.configuration import ConfigurationEstimator
    from ..core.simulation.closed_loop import ControlStack
    from ..core.simulation.scenario import load_scenario
    scenario = load_scenario(scenario_path)
    controller = controller or scenario.controller
    arm = scenario.arm
    mapping = {seg.name: mocap_topic.format(rigid_body=seg.rigid_body) for seg in arm.segments}
    mocap = read_mocap(bag, mapping)
    with open_bag(bag) as handle:
        available = set(handle.topics)
        ref = None
        if TOPICS["reference"] in available:
            stamps, names, vals, _ = _joint_series(handle, TOPICS["reference"], "position")
            order = [names.index(n) for n in scenario.controlled.coordinate_names]
            ref = (stamps, [v[order] for v in vals])
        recorded = None
        if TOPICS["pressure"] in available:
            recorded = np.array([np.asarray(m.data, dtype=float)
                                 for _, m in handle.decoded(TOPICS["pressure"])])
    estimator = ConfigurationEstimator(arm, scenario.velocity, scenario.ik_iterations)
    stack = ControlStack(scenario, controller)
    idx = scenario.controlled_index
    est_state = estimator.initial_state()
    complete = mocap.complete()
    poses = np.stack([mocap.poses[s.name] for s in arm.segments], axis=1)
    rows = {k: [] for k in ("time", "q", "q_d", "qd", "d_hat", "u", "tau", "zeta",
                            "pressure_cmd", "saturated")}
    last_t = None
    for k, t in enumerate(mocap.stamps):
        est, est_state = estimator.update(est_state, float(t), poses[k],
                                          np.array([bool(complete[k])] * len(arm.segments)))
        if est is None:
            continue
        if ref is not None:
            r = _at(ref[0], ref[1], float(t))
            if r is None:
                continue
            reference = Reference(r)
        else:
            reference = Reference(*scenario.reference.at(float(t)))
        dt = scenario.dt if last_t is None else float(t) - last_t
        last_t = float(t)
        _, obs, out = stack.step(dt, est.q[idx], est.qd[idx], reference)
        p, _ = stack.mapper.inputs(out.tau)
        rows["time"].append(float(t))
        rows["q"].append(est.q[idx])
        rows["q_d"].append(reference.q_d)
        rows["qd"].append(est.qd[idx])
        rows["d_hat"].append(obs.d_hat)
        rows["u"].append(out.u)
        rows["tau"].append(out.tau)
        rows["zeta"].append(np.asarray(out.extras.get("zeta", np.zeros(len(idx)))))
        rows["pressure_cmd"].append(p)
        rows["saturated"].append(out.saturated)
    series = {k: np.asarray(v) for k, v in rows.items()}
    return scenario, controller, series, recorded


def replay_command(bag: str, scenario: str, out: str, *, controller: str | None = None,
                   overwrite: bool = False) -> int:
    import time as _time
    from ..core.simulation.metrics import compute_metrics, markdown_table, summary_row
    from .report import plot_run, prepare_out_dir, write_json, write_timeseries_csv
    out_dir = prepare_out_dir(out, overwrite)
    t0 = _time.perf_counter()
    sc, controller, s, recorded = replay_offline(bag, scenario, controller)
    wall = _time.perf_counter() - t0
    if not len(s["time"]):
        from ..bags.errors import BagError
        raise BagError(f"bag '{bag}': no complete mocap frame to replay")
    names = sc.controlled.coordinate_names
    rel = s["time"] - s["time"][0]
    steps = [t - s["time"][0] for t in sc.reference.step_times() if t > 0]
    metrics = compute_metrics(rel, s["q"], s["q_d"], s["tau"], s["saturated"], step_times=steps,
                              names=names)
    metrics.update(controller=controller, scenario=sc.name, configuration_source="ik of the mocap",
                   frames=int(len(rel)), wall_time_s=wall,
                   real_time_factor=float(rel[-1] / wall) if wall > 0 else None)
    if recorded is not None and len(recorded):
        n = min(len(recorded), len(s["pressure_cmd"]))
        diff = np.abs(recorded[:n] - s["pressure_cmd"][:n])
        metrics["recorded_command_difference_pa"] = {"max": float(diff.max()),
                                                     "compared": int(n),
                                                     "recorded": int(len(recorded)),
                                                     "recomputed": int(len(s["pressure_cmd"]))}
    write_json(out_dir / "metrics.json", metrics)
    s = dict(s)
    s["time"] = rel
    write_timeseries_csv(out_dir / "timeseries.csv", s, names, 0)
    plot_run(out_dir / "run.png", s, names, f"replay of {Path(bag).name}: {controller}",
             is_pressure=any(seg.actuation == "chambers" for seg in sc.arm.segments))
    print(markdown_table([summary_row(metrics)]))
    if "recorded_command_difference_pa" in metrics:
        d = metrics["recorded_command_difference_pa"]
        print(f"recomputed vs recorded pressure commands: max |difference| {d['max']:.3g} Pa "
              f"over {d['compared']} commands")
    print(f"replayed {len(rel)} frames in {wall:.2f} s ({metrics['real_time_factor']:.1f}x real "
          f"time); wrote {out_dir}/metrics.json, timeseries.csv, run.png")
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


def add_parsers(sub) -> None:
    rp = sub.add_parser("replay", help="run the control core over a bag's mocap, offline")
    rp.add_argument("bag")
    rp.add_argument("--scenario", required=True)
    rp.add_argument("--controller", default=None)
    rp.add_argument("--out", required=True)
    rp.add_argument("--overwrite", action="store_true")
    rp.set_defaults(handler=lambda a: replay_command(a.bag, a.scenario, a.out,
                                                     controller=a.controller,
                                                     overwrite=a.overwrite))
    cr = sub.add_parser("compare-runs", help="table of several runs' metrics.json files")
    cr.add_argument("metrics", nargs="+")
    cr.set_defaults(handler=lambda a: compare_runs_command(a.metrics))
    analyze = sub.add_parser("analyze", help="metrics and plots of a recorded run (a bag)")
    analyze.add_argument("bag")
    analyze.add_argument("--out", required=True)
    analyze.add_argument("--scenario", default=None,
                         help="scenario file, for the input limits (saturation fraction)")
    analyze.add_argument("--overwrite", action="store_true")
    analyze.set_defaults(handler=lambda a: analyze_command(a.bag, a.out, scenario=a.scenario,
                                                           overwrite=a.overwrite))
