"""``soft-dosmc identify BAG --scenario FILE --out DIR``: the arm's stiffness, damping, chamber
area and regulator lag from a recording (:mod:`soft_dosmc_ros.core.identification`).

The configuration comes from the bag's mocap through the scenario's IK (the raw
measurement; ``/soft_arm/joint_states`` when the bag has no mocap), on the grid of the mocap
stamps; the pressures from ``/soft_arm/pressure_measured`` (the regulator's measurement, at
its receive time: the bags publish the measurement at the end of a tick with the next one)
or, without it, from ``/soft_arm/pressure_command`` through the scenario's regulator lag.
Writes ``DIR/identified.yaml`` (an overlay for ``--params-file`` after the scenario),
``DIR/report.json`` and ``DIR/identify.png`` (measured against predicted configuration with
the original and the identified parameters).
"""
from __future__ import annotations

import math
import time

import numpy as np

MOCAP_SOURCE, JOINT_SOURCE = "mocap", "/soft_arm/joint_states"
COMMAND_TOPIC = "/soft_arm/pressure_command"
PREDICTION_SUBSTEPS = 4
"""Integration substeps per sample of the figure's open-loop prediction (semi-implicit Euler;
2.5 ms at 100 Hz: stable on the experiment arm's 50 Hz mode, and a 60 s bag predicts in
about a second)."""
MEASURED_TOPIC = "/soft_arm/pressure_measured"


FIT_ALL = "stiffness,damping,area,regulator"
"""``--fit`` default (core.identification.FIT_CHOICES; not imported here: building the
parser loads no scipy)."""


def add_parser(sub) -> None:
    p = sub.add_parser("identify", help="identify stiffness, damping, chamber area and "
                                        "regulator lag from a bag")
    p.add_argument("bag")
    p.add_argument("--scenario", required=True, help="the scenario the arm was run with")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--segments", default=None,
                   help="comma-separated segments to fit (default: the scenario's "
                        "controlled_segments)")
    p.add_argument("--fit", default=FIT_ALL,
                   help=f"what to fit, a comma-separated subset of {FIT_ALL} (default: all)")
    p.add_argument("--window", type=int, default=None,
                   help="Savitzky-Golay window in samples (odd; default 0.09 s)")
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(handler=lambda a: identify_command(
        a.bag, a.scenario, a.out, segments=a.segments, fit=a.fit, window=a.window,
        overwrite=a.overwrite))


# --------------------------------------------------------------------------- bag -> recording
def read_recording(bag_path: str, scenario):
    """A :class:`~soft_dosmc_ros.core.identification.Recording` of the bag, on the grid of
    its mocap (or joint-state) stamps."""
    from ..bags import mocap_from_bag, open_bag
    from ..bags.reader import (_FLOAT64_MULTI_ARRAY, _float64_multi_array_data,
                               _has_standard_definition)
    from ..core.identification import Recording
    arm = scenario.arm
    pressures = {COMMAND_TOPIC: ([], []), MEASURED_TOPIC: ([], [])}
    with open_bag(bag_path) as bag:
        wanted = [t for t in pressures if t in bag.topics]
        if COMMAND_TOPIC not in bag.topics and MEASURED_TOPIC not in bag.topics:
            raise ValueError(f"bag '{bag_path}': no {COMMAND_TOPIC} or {MEASURED_TOPIC}: "
                             "identification needs the pressures")
        # Float64MultiArray in the standard layout decoded with struct (as `replay` does);
        # the generic decoder stays the fallback
        fast = {t: bag.topics[t].msgtype == _FLOAT64_MULTI_ARRAY
                and _has_standard_definition(bag.typestore, _FLOAT64_MULTI_ARRAY) for t in wanted}

        def visit(raw):
            data = _float64_multi_array_data(raw.data) if fast[raw.topic] else None
            if data is None:
                data = np.asarray(bag.decode(raw).data, dtype=float)
            pressures[raw.topic][0].append(raw.recv_ns)
            pressures[raw.topic][1].append(data)

        sources = scenario.mocap_input.sources(arm)
        if all(src[0] in bag.topics for src in sources.values()):
            series = mocap_from_bag(bag, sources, also=wanted, visit=visit)
            stamps_ns, q, source = _mocap_configuration(series, arm)
        elif JOINT_SOURCE in bag.topics:
            for topic in wanted:
                for raw in bag.messages(topic):
                    visit(raw)
            stamps_ns, q, source = _joint_configuration(bag, arm)
        else:
            raise ValueError(f"bag '{bag_path}': neither the mocap topics "
                             f"{sorted(s[0] for s in sources.values())} nor {JOINT_SOURCE}")
    if not pressures[COMMAND_TOPIC][0] and not pressures[MEASURED_TOPIC][0]:
        raise ValueError(f"bag '{bag_path}': the pressure topics have no messages")
    t0 = int(stamps_ns[0])
    rate = float(np.median(np.diff(stamps_ns))) * 1e-9
    index = np.rint((stamps_ns - t0) * 1e-9 / rate).astype(np.int64)
    n_grid = int(index[-1]) + 1
    time_grid = np.arange(n_grid) * rate
    q_grid = np.full((n_grid, arm.n), np.nan)
    q_grid[index] = q
    q_valid = np.isfinite(q_grid).all(axis=1)
    m = arm.actuation.m

    def series_of(topic):
        recv, data = pressures[topic]
        if not recv:
            return None, None
        bad = [i for i, d in enumerate(data) if d.shape != (m,)]
        if bad:
            raise ValueError(f"bag '{bag_path}': {topic} message {bad[0]} has "
                             f"{data[bad[0]].shape[0]} values, the arm has {m} inputs")
        return (np.asarray(recv, dtype=np.int64) - t0) * 1e-9, np.vstack(data)

    t_cmd, cmd = series_of(COMMAND_TOPIC)
    t_meas, meas = series_of(MEASURED_TOPIC)
    if t_cmd is None:
        t_cmd, cmd = t_meas[:1], meas[:1]
    rec = Recording(time_grid, q_grid, q_valid, t_cmd, cmd, source=source)
    if t_meas is not None:
        rows = np.rint(t_meas / rate).astype(np.int64)
        keep = (rows >= 0) & (rows < n_grid)
        p = np.full((n_grid, m), np.nan)
        p[rows[keep]] = meas[keep]
        rec.p_meas, rec.p_valid = p, np.isfinite(p).all(axis=1)
        rec.p_time, rec.p_samples = t_meas, meas
    return rec


def _mocap_configuration(series, arm):
    complete = series.complete()
    if complete.sum() < 10:
        raise ValueError(f"only {int(complete.sum())} complete mocap frames")
    rows = np.flatnonzero(complete)
    q = np.empty((rows.shape[0], arm.n))
    prev = None
    for i, r in enumerate(rows):
        poses = np.stack([series.poses[s][r] for s in arm.segment_names])
        prev = arm.inverse_kinematics_from_mocap(poses, q_prev=prev).q
        q[i] = prev
    return series.stamp_ns[rows], q, MOCAP_SOURCE


def _joint_configuration(bag, arm):
    stamps, rows = [], []
    names = list(arm.coordinate_names)
    for raw, msg in bag.decoded(JOINT_SOURCE):
        got = list(msg.name)
        if not set(names) <= set(got):
            raise ValueError(f"{JOINT_SOURCE}: names {got} do not cover the arm's {names}")
        pos = np.asarray(msg.position, dtype=float)
        rows.append([pos[got.index(n)] for n in names])
        stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps, dtype=np.int64)[order], np.asarray(rows)[order], JOINT_SOURCE


# --------------------------------------------------------------------------- prediction
def predict(arm, rec, q0, qd0, start: int, tau: float, p_grid=None) -> np.ndarray:
    """Configuration of ``arm`` driven open loop from ``(q0, qd0)`` at grid row ``start``:
    by the recorded commands through a first-order lag ``tau`` (the regulator), or, when
    ``p_grid`` is given, by those delivered inputs held over each sample. No noise."""
    from ..core.actuation import RegulatorParams
    from ..core.errors import SimulationError
    from ..core.simulation.plant import SimulatedPlant
    lower, upper = arm.actuation.input_lower, arm.actuation.input_upper
    regulator = None
    if p_grid is None:
        regulator = RegulatorParams(time_constant_s=tau, p_min_pa=lower, p_max_pa=upper)
        # the command of the interval [t_k, t_k+1): the last one received before t_k+1
        index = np.searchsorted(rec.t_cmd, rec.time[1:], side="left") - 1
        p_grid = rec.cmd[np.maximum(np.append(index, index[-1]), 0)]
        p0 = rec.p_meas[start] if rec.p_meas is not None and rec.p_valid[start] \
            else p_grid[start]
    else:
        p0 = p_grid[start]
    plant = SimulatedPlant(arm, regulator=regulator, internal_dt=rec.dt / PREDICTION_SUBSTEPS)
    state = plant.initial_state(q0, qd0, p0=0.0)
    state = state._replace(t=float(rec.time[start]), p_actual=np.array(p0, dtype=float),
                           regulator=state.regulator._replace(p=np.array(p0, dtype=float)))
    out = np.full((rec.time.shape[0], arm.n), np.nan)
    out[start] = q0
    for k in range(start, rec.time.shape[0] - 1):
        try:
            _, state = plant.advance(state, p_grid[k], float(rec.time[k + 1]))
        except SimulationError:
            break
        out[k + 1] = state.q
    return out


def _prediction_error(pred, q, valid):
    ok = valid & np.isfinite(pred).all(axis=1)
    return [float(v) for v in np.sqrt(np.mean((pred[ok] - q[ok]) ** 2, axis=0))]


# --------------------------------------------------------------------------- command
def identify_command(bag: str, scenario_path: str, out: str, *, segments=None,
                     fit: str = FIT_ALL, window=None,
                     overwrite: bool = False) -> int:
    import yaml

    from ..core.identification import identify, parse_fit
    from ..core.identification.fit import fill_gaps
    from ..core.identification.overlay import apply_overlay, overlay_document
    from ..core.simulation.scenario import load_scenario
    from .report import prepare_out_dir, write_json
    started = time.perf_counter()
    scenario = load_scenario(scenario_path)
    chosen = [s.strip() for s in segments.split(",") if s.strip()] if segments \
        else list(scenario.controlled_segments)
    wanted = parse_fit(fit)
    unknown = sorted(set(chosen) - set(scenario.arm.segment_names))
    if unknown:
        raise ValueError(f"--segments: unknown {unknown}; the arm has "
                         f"{list(scenario.arm.segment_names)}")
    out_dir = prepare_out_dir(out, overwrite)
    rec = read_recording(bag, scenario)
    nominal_tau = float(scenario.plant.regulator.get("time_constant_s", 0.0)) \
        if scenario.plant.regulator else 0.0
    result = identify(scenario.arm, rec, chosen, wanted, nominal_tau=nominal_tau,
                      window=window)
    overlay = overlay_document(result, scenario.arm)
    text = ("# soft-dosmc identify: identified values only (refused ones keep the scenario's);\n"
            f"# run with --params-file {scenario_path} --params-file <this file>\n")
    (out_dir / "identified.yaml").write_text(
        text + (yaml.safe_dump(overlay, sort_keys=False) if overlay else "{}\n"),
        encoding="utf-8")
    fitted_arm = load_scenario(apply_overlay(scenario.document, overlay)).arm
    # prediction: both parameter sets driven by the same commands (or delivered pressures)
    from ..core.identification.pipeline import smoothed_state
    tau = result.regulator.estimate.value if result.regulator and \
        result.regulator.estimate.refused is None else nominal_tau
    p_grid = None
    if rec.t_cmd.shape[0] < 2 and rec.p_meas is not None:      # no commands: measurements
        p_grid, _ = fill_gaps(rec.p_meas, rec.p_valid, 1)
    qs, qds = smoothed_state(rec, result.window, result.order)
    start = int(np.argmax(rec.q_valid & (np.arange(rec.q_valid.shape[0]) >= result.window)))
    pred_nominal = predict(scenario.arm, rec, qs[start], qds[start], start, nominal_tau, p_grid)
    pred_fitted = predict(fitted_arm, rec, qs[start], qds[start], start, tau, p_grid)
    q_meas, _ = fill_gaps(rec.q, rec.q_valid, 1)
    err_nom = _prediction_error(pred_nominal, q_meas, rec.q_valid)
    err_fit = _prediction_error(pred_fitted, q_meas, rec.q_valid)
    wall = time.perf_counter() - started
    report = _report(bag, scenario_path, rec, result, chosen, wanted, err_nom, err_fit,
                     scenario.arm.coordinate_names, wall)
    write_json(out_dir / "report.json", report)
    _plot(out_dir / "identify.png", rec, q_meas, pred_nominal, pred_fitted,
          scenario.arm.coordinate_names, f"{scenario.name}: identification from {bag}")
    _print_summary(result, err_nom, err_fit, scenario.arm.coordinate_names)
    print(f"wrote {out_dir}/identified.yaml, report.json, identify.png ({wall:.2f} s)")
    return 0


def _report(bag, scenario_path, rec, result, chosen, wanted, err_nom, err_fit, names, wall):
    values, refused = [], []
    for fit in result.segments:
        for est in fit.estimates:
            values.append(est.as_dict())
            if est.refused and est.refused != "not requested (--fit)":
                refused.append({"name": est.name, "reason": est.refused})
    if result.regulator is not None:
        values.append(result.regulator.estimate.as_dict())
        if result.regulator.estimate.refused:
            refused.append({"name": "regulator.time_constant_s",
                            "reason": result.regulator.estimate.refused})
    if result.regulator_refused:
        refused.append({"name": "regulator.time_constant_s", "reason": result.regulator_refused})
    return {
        "bag": str(bag), "scenario": str(scenario_path), "segments": chosen,
        "fit": sorted(wanted), "configuration_source": rec.source,
        "pressure_source": result.pressure_source, "samples": int(rec.time.shape[0]),
        "sample_period_s": rec.dt, "smoothing": {"kind": "savitzky-golay",
                                                 "window": result.window,
                                                 "order": result.order},
        "values": values, "refused": refused,
        "residuals": {f.segment: {"rms_equation_error_Nm": dict(zip(f.coordinates,
                                                                    f.residual_rms)),
                                  "samples": f.samples, "excitation": f.excitation}
                      for f in result.segments},
        "regulator_residual_rms_pa": (result.regulator.residual_rms_pa
                                      if result.regulator else None),
        "prediction_rms_rad": {"original": dict(zip(names, err_nom)),
                               "identified": dict(zip(names, err_fit))},
        "notes": result.notes, "wall_time_s": wall,
    }


def _print_summary(result, err_nom, err_fit, names) -> None:
    rows = [est for f in result.segments for est in f.estimates]
    if result.regulator is not None:
        rows.append(result.regulator.estimate)
    print("| parameter | nominal | identified | 95 % interval | |")
    print("|---|---|---|---|---|")
    for est in rows:
        if est.refused == "not requested (--fit)":
            continue
        if est.refused:
            print(f"| {est.name} | {est.nominal:.5g} | refused | | {est.refused} |")
        else:
            print(f"| {est.name} | {est.nominal:.5g} | {est.value:.5g} | "
                  f"[{est.ci[0]:.5g}, {est.ci[1]:.5g}] | {est.note or ''} |")
    if result.regulator_refused:
        print(f"| regulator.time_constant_s | | refused | | {result.regulator_refused} |")
    pairs = ", ".join(f"{n} {a * 1e3:.2f} -> {b * 1e3:.2f}"
                      for n, a, b in zip(names, err_nom, err_fit) if math.isfinite(a))
    print(f"open-loop prediction rms error (mrad), original -> identified: {pairs}")


def _plot(path, rec, q_meas, pred_nominal, pred_fitted, names, title) -> None:
    from .report import _pyplot
    plt = _pyplot()
    n = len(names)
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.8 * n + 1), sharex=True, squeeze=False)
    t = rec.time
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(t, q_meas[:, i], color="k", lw=1.0, label="measured")
        ax.plot(t, pred_nominal[:, i], color="tab:red", lw=0.8, label="original parameters")
        ax.plot(t, pred_fitted[:, i], color="tab:blue", lw=0.8, ls="--",
                label="identified parameters")
        ax.set_ylabel(f"{names[i]} (rad)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title + "\n(open loop, driven by the recorded pressures)", fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, bottom=0.06, top=0.9, hspace=0.15)
    fig.savefig(path, dpi=110)
    plt.close(fig)
