"""Issue 14: why DOSMC on ``config/paper_experiment.yaml`` settles in seconds, not in 0.5 s.

    .venv/bin/python benchmarks/experiment_study.py [--figures DIR] [--no-figures]

Reruns the simulated experiment with ONE factor changed at a time (everything else as the
shipped file) and prints, per run: the settling time after the 0 s and the 8 s step in the
5 % and the 2 % band (``n/a``: never settled within the step's interval), the overshoot of
each step, the RMSE, the saturation fraction, max |tau|, max |d_hat| and ``wn*h``, the
largest natural frequency of the controlled model's linear part ``sqrt(eig(B^-1 K))`` at
``q = 0`` times the control period (how far the loop's zero-order hold is from continuous
time for this arm). Groups:

- sensing and actuation: ideal regulator, noise-free mocap, no latency, no drops, all four;
- the passive first segment removed (absent from model and plant: segment 2 alone);
- the observer: the paper's gains, today's scale ``c = 1000`` and other scales
  (``k1 = 9.4 sqrt(c)``, ``k2 = 5.6 c``), and no observer (``d_hat = 0``);
- the velocity estimator (Kalman tunings, Savitzky-Golay) and the true velocity as a bound;
- the controller's boundary layer ``phi`` and the exact sign;
- the chamber area (1x, 2x, 4x, 8x the CAD 210 mm^2), in the model and the plant;
- the loop rate (mocap, estimator and chain at 200 / 500 / 1000 Hz), alone and with ideal
  sensing and actuation; and a diagnostic (not a fix): the law's drift ``F`` cancelled at
  the middle of the interval over which the command is held (``q + qd (latency + h/2)``)
  instead of at the sample;
- the two readings of the saturation law (16) where the command saturates;
- the one-segment simulation (``paper_sim_1seg.yaml``) with the observer scaled.

``--gain-rule`` prints only the study of DOSMC's reaching-gain rule ``kappa1: "auto"``
(``kappa1_i = 2 wn_i``, ``core.control.dosmc.resolve_gain_rules``; the overlay
``config/overlays/paper_experiment_auto.yaml``): the experiment with the file's gains and
with the rule (and the rule's constant halved and doubled), DOSMC with and without (16) and
both baselines, per step in both bands, the saturation fraction within 1 s of the 8 s switch
and max |zeta| there; the same on a mismatched true arm (mass x1.2, stiffness x0.8) and on
the one- and two-segment simulations, nominal and mismatched (other arms: ``wn`` 8.2 and 17
rad/s at 500 Hz, with the variant not taken, the largest ``wn`` on every coordinate), at 200
and 1000 Hz, and on ``circle_tracking.yaml``.

Figures (written by this script): ``experiment_study_paper_style.png`` (configuration and
the four pressures per controller as in the paper's Figs. 7-10, DOSMC's observer output
and ``zeta``), ``experiment_study_mechanism.png`` (the response with the loop rate and the
hold) and ``experiment_study_factors.png`` (settling after the 8 s step, every run).

Every run is seeded (the scenario's seed) and deterministic.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soft_dosmc_ros.core.control.dosmc import (KAPPA1_PER_WN, bending_frequency,  # noqa: E402
                                               coordinate_frequencies, resolve_gain_rules)
from soft_dosmc_ros.core.simulation import closed_loop  # noqa: E402
from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop  # noqa: E402
from soft_dosmc_ros.core.simulation.metrics import metrics_of_run  # noqa: E402
from soft_dosmc_ros.core.simulation.scenario import load_scenario  # noqa: E402

EXPERIMENT = ROOT / "config" / "paper_experiment.yaml"
AUTO_OVERLAY = ROOT / "config" / "overlays" / "paper_experiment_auto.yaml"
ONE_SEGMENT = ROOT / "config" / "paper_sim_1seg.yaml"
TWO_SEGMENT = ROOT / "config" / "paper_sim_2seg.yaml"
CIRCLE = ROOT / "config" / "circle_tracking.yaml"
CAD_AREA_M2 = 210e-6
PAPER_K1, PAPER_K2 = 9.4, 5.6
BAR = 1e5

PLANT = "sim_plant_node.plant."
IDEAL_REGULATOR = {PLANT + "regulator.time_constant_s": 0.0,
                   PLANT + "regulator.noise_std_pa": 0.0}
IDEAL_MOCAP = {PLANT + "mocap.position_noise_m": 0.0, PLANT + "mocap.rotation_noise_rad": 0.0,
               PLANT + "mocap.latency_s": 0.0, PLANT + "mocap.drop_probability": 0.0}
IDEAL = {**IDEAL_REGULATOR, **IDEAL_MOCAP}


def rate(hz: float) -> dict:
    """The whole chain at ``hz``: scenario, mocap, the estimator's nominal period and a
    plant integration step ten times finer than the loop's (at least the shipped 1 kHz)."""
    return {"scenario.rate_hz": hz, PLANT + "mocap.rate_hz": hz,
            "ik_node.velocity.nominal_dt": 1.0 / hz,
            PLANT + "internal_rate_hz": max(1000.0, 10.0 * hz)}


def observer_scale(c: float) -> dict:
    return {"observer_node.observer.k1": PAPER_K1 * float(np.sqrt(c)),
            "observer_node.observer.k2": PAPER_K2 * c}


def area(factor: float) -> dict:
    return {"arm.seg2.chambers.area_m2": CAD_AREA_M2 * factor}


#: the passive segment absent: segment 2 alone, at the same base (gravity is uniform)
NO_SEGMENT_1 = {"arm.segments": ["seg2"], "arm.seg1": None}

# (group, label, overrides, controllers, options); options: run_closed_loop switches and
# "hold_midpoint" (the diagnostic of the module doc)
ALL = ("dosmc", "dosmc_nosat", "gc_pid", "ismc")
STUDY = [
    ("shipped", "paper_experiment.yaml as shipped", {}, ALL, {}),
    ("sensing/actuation", "ideal regulator (no lag, no noise)", IDEAL_REGULATOR, ("dosmc",), {}),
    ("sensing/actuation", "noise-free mocap", {PLANT + "mocap.position_noise_m": 0.0,
                                               PLANT + "mocap.rotation_noise_rad": 0.0},
     ("dosmc",), {}),
    ("sensing/actuation", "no mocap latency", {PLANT + "mocap.latency_s": 0.0}, ("dosmc",), {}),
    ("sensing/actuation", "no dropped frames", {PLANT + "mocap.drop_probability": 0.0},
     ("dosmc",), {}),
    ("sensing/actuation", "all four ideal", IDEAL, ALL, {}),
    ("passive segment", "segment 1 absent (model and plant)", NO_SEGMENT_1, ("dosmc", "gc_pid"),
     {}),
    ("passive segment", "segment 1 absent, all four ideal", {**NO_SEGMENT_1, **IDEAL},
     ("dosmc",), {}),
    ("observer", "paper gains k1 9.4, k2 5.6 (c = 1)", observer_scale(1.0), ("dosmc",), {}),
    ("observer", "c = 10", observer_scale(10.0), ("dosmc",), {}),
    ("observer", "c = 100", observer_scale(100.0), ("dosmc",), {}),
    ("observer", "c = 300", observer_scale(300.0), ("dosmc",), {}),
    ("observer", "c = 1000 (shipped: 297.3, 5600)", observer_scale(1000.0), ("dosmc",), {}),
    ("observer", "c = 1780 (k2 near its 1e4 cap)", observer_scale(1780.0), ("dosmc",), {}),
    ("observer", "10 backward-Euler substeps per tick", {"observer_node.observer.substeps": 10},
     ("dosmc",), {}),
    ("observer", "paper gains, 10 substeps", {**observer_scale(1.0),
                                              "observer_node.observer.substeps": 10},
     ("dosmc",), {}),
    ("observer", "observer off (d_hat = 0)", {}, ("dosmc",), {"use_observer": False}),
    ("observer", "observer off, all four ideal", IDEAL, ("dosmc",), {"use_observer": False}),
    ("velocity", "kalman process_noise 10", {"ik_node.velocity.process_noise": 10.0},
     ("dosmc",), {}),
    ("velocity", "kalman process_noise 1000", {"ik_node.velocity.process_noise": 1000.0},
     ("dosmc",), {}),
    ("velocity", "kalman process_noise 10000", {"ik_node.velocity.process_noise": 10000.0},
     ("dosmc",), {}),
    ("velocity", "savgol window 11, degree 2",
     {"ik_node.velocity": {"kind": "savgol", "nominal_dt": 0.01, "window": 11, "degree": 2}},
     ("dosmc",), {}),
    ("velocity", "savgol window 5, degree 2",
     {"ik_node.velocity": {"kind": "savgol", "nominal_dt": 0.01, "window": 5, "degree": 2}},
     ("dosmc",), {}),
    ("velocity", "true velocity fed to the chain", {}, ("dosmc",),
     {"velocity_source": "true"}),
    ("velocity", "true velocity, all four ideal", IDEAL, ("dosmc",),
     {"velocity_source": "true"}),
    ("boundary layer", "dosmc.phi 0 (exact sign)", {"controller_node.dosmc.phi": 0.0},
     ("dosmc",), {}),
    ("boundary layer", "dosmc.phi 0.01", {"controller_node.dosmc.phi": 0.01}, ("dosmc",), {}),
    ("boundary layer", "dosmc.phi 0.05 (shipped)", {}, ("dosmc",), {}),
    ("boundary layer", "dosmc.phi 0.2", {"controller_node.dosmc.phi": 0.2}, ("dosmc",), {}),
    ("chamber area", "1x CAD (210 mm^2)", area(1.0), ("dosmc", "dosmc_nosat"), {}),
    ("chamber area", "2x CAD", area(2.0), ("dosmc",), {}),
    ("chamber area", "4x CAD (shipped)", area(4.0), ("dosmc",), {}),
    ("chamber area", "8x CAD", area(8.0), ("dosmc", "gc_pid"), {}),
    ("loop rate", "200 Hz", rate(200.0), ("dosmc",), {}),
    ("loop rate", "500 Hz", rate(500.0), ("dosmc",), {}),
    ("loop rate", "1000 Hz", rate(1000.0), ALL, {}),
    ("loop rate", "1000 Hz, ideal regulator", {**rate(1000.0), **IDEAL_REGULATOR}, ("dosmc",),
     {}),
    ("loop rate", "1000 Hz, observer c = 1", {**rate(1000.0), **observer_scale(1.0)},
     ("dosmc",), {}),
    ("loop rate", "1000 Hz, observer off", rate(1000.0), ("dosmc",), {"use_observer": False}),
    ("loop rate", "100 Hz, all four ideal", IDEAL, ("dosmc",), {}),
    ("loop rate", "200 Hz, all four ideal", {**rate(200.0), **IDEAL}, ("dosmc",), {}),
    ("loop rate", "1000 Hz, all four ideal", {**rate(1000.0), **IDEAL}, ("dosmc", "gc_pid"),
     {}),
    ("hold (diagnostic)", "F at mid-hold, all four ideal", IDEAL, ("dosmc",),
     {"hold_midpoint": True}),
    ("hold (diagnostic)", "F at mid-hold, shipped", {}, ("dosmc",), {"hold_midpoint": True}),
    ("hold (diagnostic)", "F at mid-hold, ideal mocap, shipped regulator",
     IDEAL_MOCAP, ("dosmc",), {"hold_midpoint": True}),
    ("(16) readings", "1x CAD, sigma 1 (sigma x c)", {**area(1.0),
                                                      "controller_node.dosmc.sigma": 1.0},
     ("dosmc",), {}),
    ("(16) readings", "2x CAD", area(2.0), ("dosmc", "dosmc_nosat"), {}),
    ("(16) readings", "shipped, sigma 1 (sigma x c)", {"controller_node.dosmc.sigma": 1.0},
     ("dosmc",), {}),
]

ONE_SEGMENT_STUDY = [
    ("1-segment sim", "paper observer gains (shipped)", {}, ("dosmc", "gc_pid"), {}),
    ("1-segment sim", "paper gains, 10 substeps", {"observer_node.observer.substeps": 10},
     ("dosmc",), {}),
    ("1-segment sim", "observer c = 10", observer_scale(10.0), ("dosmc",), {}),
    ("1-segment sim", "observer c = 100", observer_scale(100.0), ("dosmc",), {}),
    ("1-segment sim", "observer c = 1000", observer_scale(1000.0), ("dosmc",), {}),
    ("1-segment sim", "observer off (d_hat = 0)", {}, ("dosmc",), {"use_observer": False}),
]


# ----------------------------------------------------------------------------- running
def with_overrides(document: dict, overrides: dict) -> dict:
    """A copy of a parameter file with dotted keys set (a first part naming a node section
    addresses it, anything else the shared ``/**`` section; ``None`` deletes the key)."""
    doc = copy.deepcopy(document)
    for key, value in overrides.items():
        head, *rest = key.split(".")
        if head in doc and head != "/**":
            section = doc[head]["ros__parameters"]
        else:
            section, rest = doc["/**"]["ros__parameters"], [head, *rest]
        for part in rest[:-1]:
            section = section.setdefault(part, {})
        if value is None:
            section.pop(rest[-1], None)
        else:
            section[rest[-1]] = copy.deepcopy(value)
    return doc


@contextlib.contextmanager
def drift_at_mid_hold(lead_s: float):
    """Diagnostic only: the law sees the model's terms at ``q + qd lead_s`` (the middle of
    the interval over which its command will act) instead of at the sample; the observer is
    unchanged. Patches ``ControlStack.step`` for the duration (Python loop only)."""
    original = closed_loop.ControlStack.step

    def step(self, dt, q, qd, reference):
        terms = self.model.terms(q, qd)
        obs, self.obs_state = self.observer.step(self.obs_state, dt=dt, qd=qd, F=terms.F,
                                                 u=self.u_applied)
        ahead = self.model.terms(q + lead_s * qd, qd)
        out, self.law_state = self.law.step(self.law_state, dt=dt, q=q, qd=qd,
                                            reference=reference, terms=ahead,
                                            d_hat=obs.d_hat)
        self.u_applied = out.u
        return terms, obs, out

    closed_loop.ControlStack.step = step
    try:
        yield
    finally:
        closed_loop.ControlStack.step = original


def wn_h(scenario) -> float:
    """``h * max sqrt(eig(B^-1 K))`` of the controlled model at ``q = 0``."""
    model = scenario.controlled
    n = model.n
    zero = np.zeros(n)
    B = model.terms(zero, zero).B
    K = np.column_stack([model.terms(np.eye(n)[i] * 1e-6, zero).Kq / 1e-6 for i in range(n)])
    return float(np.sqrt(np.max(np.linalg.eigvals(np.linalg.solve(B, K)).real)) * scenario.dt)


def run_row(document: dict, group: str, label: str, overrides: dict, controllers, options):
    doc = with_overrides(document, overrides)
    scenario = load_scenario(doc)
    options = dict(options)
    midpoint = options.pop("hold_midpoint", False)
    rows = []
    for controller in controllers:
        if midpoint:
            latency = float(scenario.plant.mocap.get("latency_s", 0.0))
            with drift_at_mid_hold(latency + 0.5 * scenario.dt):
                result = run_closed_loop(scenario, controller, engine="python")
        else:
            result = run_closed_loop(scenario, controller, **options)
        metrics = metrics_of_run(result)
        rows.append({"group": group, "label": label, "controller": controller,
                     "metrics": metrics, "result": result, "wn_h": wn_h(scenario)})
    return rows


# ----------------------------------------------------------------------------- gain rule
MISMATCH = {PLANT + "scale.mass": 1.2, PLANT + "scale.stiffness": 0.8}
RULE = {"controller_node.dosmc.kappa1": "auto"}
BOTH_DOSMC = ("dosmc", "dosmc_nosat")

# (scenario file, run label, overrides, controllers, factor on the rule's kappa1, None for the
# file's gains, or LARGEST: 2 wn of the largest mode on every coordinate, the variant not taken)
LARGEST = "largest"
GAIN_RULE_STUDY = [
    (EXPERIMENT, "experiment, file gains (kappa1 5.1 / 4.7)", {}, ALL, None),
    (EXPERIMENT, "experiment, rule kappa1_i = 2 wn_i", RULE, BOTH_DOSMC, 1.0),
    (EXPERIMENT, "experiment, kappa1 = 1 wn (rule / 2)", RULE, ("dosmc",), 0.5),
    (EXPERIMENT, "experiment, kappa1 = 4 wn (rule x 2)", RULE, ("dosmc",), 2.0),
    (EXPERIMENT, "experiment at 200 Hz, file gains", rate(200.0), ("dosmc",), None),
    (EXPERIMENT, "experiment at 200 Hz, rule", {**rate(200.0), **RULE}, ("dosmc",), 1.0),
    (EXPERIMENT, "experiment at 1000 Hz, file gains", rate(1000.0), ("dosmc", "gc_pid"), None),
    (EXPERIMENT, "experiment at 1000 Hz, rule", {**rate(1000.0), **RULE}, ("dosmc",), 1.0),
    (EXPERIMENT, "experiment, 2x CAD area (saturates), rule", {**area(2.0), **RULE},
     BOTH_DOSMC, 1.0),
    (EXPERIMENT, "experiment, 2x CAD area, rule, sigma 1", {**area(2.0), **RULE,
                                                            "controller_node.dosmc.sigma": 1.0},
     BOTH_DOSMC, 1.0),
    (EXPERIMENT, "experiment, mismatched plant, file gains", MISMATCH, ALL, None),
    (EXPERIMENT, "experiment, mismatched plant, rule", {**MISMATCH, **RULE}, BOTH_DOSMC, 1.0),
    (CIRCLE, "circle tracking (true arm 10/5/30 % off), file gains", {}, ("dosmc", "gc_pid"),
     None),
    (CIRCLE, "circle tracking, rule", RULE, ("dosmc",), 1.0),
    (ONE_SEGMENT, "1-segment sim, file gains (kappa1 5.4)", {}, ALL, None),
    (ONE_SEGMENT, "1-segment sim, rule kappa1_i = 2 wn_i", RULE, BOTH_DOSMC, 1.0),
    (ONE_SEGMENT, "1-segment sim, largest 2 wn on every coordinate", RULE, ("dosmc",),
     LARGEST),
    (ONE_SEGMENT, "1-segment sim, mismatched plant, file gains", MISMATCH,
     ("dosmc", "gc_pid"), None),
    (ONE_SEGMENT, "1-segment sim, mismatched plant, rule", {**MISMATCH, **RULE}, ("dosmc",), 1.0),
    (TWO_SEGMENT, "2-segment sim, file gains (kappa1 5.4)", {}, ("dosmc", "gc_pid"), None),
    (TWO_SEGMENT, "2-segment sim, rule kappa1_i = 2 wn_i", RULE, ("dosmc",), 1.0),
    (TWO_SEGMENT, "2-segment sim, largest 2 wn on every coordinate", RULE, ("dosmc",),
     LARGEST),
    (TWO_SEGMENT, "2-segment sim, mismatched plant, file gains", MISMATCH, ("dosmc",), None),
    (TWO_SEGMENT, "2-segment sim, mismatched plant, rule", {**MISMATCH, **RULE}, ("dosmc",),
     1.0),
]


def merge(document: dict, overlay: dict) -> dict:
    """``document`` with the parameter file ``overlay`` laid over it (mappings merged key by
    key, anything else replaced), as a second ``--params-file`` would."""
    out = copy.deepcopy(document)
    for key, value in overlay.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def with_gain_rules(scenario, factor=1.0):
    """The scenario with its DOSMC gain rules resolved (``resolve_gain_rules``: the offline
    loop does not pass the model to ``make_gains`` yet), ``kappa1`` times ``factor``;
    ``factor=LARGEST``: ``KAPPA1_PER_WN`` times the largest modal ``wn`` on every coordinate."""
    gains = dict(scenario.gains)
    dosmc = resolve_gain_rules(gains.get("dosmc"), scenario.controlled, scenario.dt)
    if factor == LARGEST:
        dosmc["kappa1"] = KAPPA1_PER_WN * bending_frequency(scenario.controlled)
    else:
        dosmc["kappa1"] = np.asarray(dosmc["kappa1"], dtype=float) * factor
    gains["dosmc"] = dosmc
    return dataclasses.replace(scenario, gains=gains)


def window_stats(result, start: float, length: float = 1.0):
    """Saturation fraction and max |zeta| within ``[start, start + length)``."""
    s = result.series
    w = (s["time"] >= start) & (s["time"] < start + length)
    sat = float(np.mean(np.asarray(s["saturated"], dtype=bool)[w].any(axis=1)))
    return sat, float(np.nanmax(np.abs(s["zeta"][w])))


GAIN_RULE_HEADER = ("| run | controller | kappa1 | 5 % per step s | 2 % per step s | "
                    "overshoot per step % | rmse | dist. window rmse | saturated | "
                    "saturated, 1 s from the last switch | max abs zeta there |")


def gain_rule_rows():
    for path, label, overrides, controllers, factor in GAIN_RULE_STUDY:
        scenario = load_scenario(with_overrides(yaml.safe_load(path.read_text()), overrides))
        if factor is not None:
            scenario = with_gain_rules(scenario, factor)
        kappa1 = np.asarray(scenario.gains["dosmc"].get("kappa1", 5.4), dtype=float).ravel()
        for controller in controllers:
            result = run_closed_loop(scenario, controller)
            m = metrics_of_run(result)
            switch = result.step_times[-1] if result.step_times else None
            sat_w, zeta_w = (None, None) if switch is None else window_stats(result, switch)
            yield {"label": label, "controller": controller, "kappa1": kappa1, "metrics": m,
                   "result": result,
                   "switch": switch, "sat_window": sat_w, "zeta_window": zeta_w,
                   "wn": bending_frequency(scenario.controlled), "dt": scenario.dt}


def gain_rule_line(row) -> str:
    m = row["metrics"]
    per = lambda key: " / ".join(fmt(s["settling_time_s"]) for s in m[key]) or "-"  # noqa: E731
    over = " / ".join(f"{o['overshoot_pct']:.1f}" for o in m["overshoot_pct"]) or "-"
    k1 = (" / ".join(f"{v:.4g}" for v in np.unique(row["kappa1"]))
          if row["controller"].startswith("dosmc") else "-")
    if len(k1) > 40:
        k1 = f"{np.min(row['kappa1']):.4g}-{np.max(row['kappa1']):.4g}"
    dwr = m["disturbance_window_rmse"]
    cells = [row["label"], row["controller"], k1, per("settling_time_5pct_s"),
             per("settling_time_s"), over, f"{m['rmse']:.4f}",
             "-" if dwr is None else f"{dwr:.3g}", f"{m['saturation_fraction']:.3f}",
             "-" if row["sat_window"] is None else f"{row['sat_window']:.3f}",
             "-" if row["zeta_window"] is None else f"{row['zeta_window']:.3g}"]
    return "| " + " | ".join(cells) + " |"


def gain_rule_figure(rows, folder: Path) -> Path:
    """``experiment_study_gain_rule.png``: the experiment with the rule (DOSMC with and
    without (16)) beside the baselines with the file's gains, in the paper's layout."""
    keep = {"experiment, file gains (kappa1 5.1 / 4.7)": ("gc_pid", "ismc"),
            "experiment, rule kappa1_i = 2 wn_i": BOTH_DOSMC}
    picked = [r for r in rows if r["controller"] in keep.get(r["label"], ())]
    path = folder / "experiment_study_gain_rule.png"
    paper_style_figure(picked, path, title="experiment: DOSMC kappa1_i = 2 wn_i, baselines "
                       "as shipped")
    return path


def gain_rule_study() -> list:
    """Print the gain-rule table (module doc, ``--gain-rule``); returns its rows."""
    overlay = yaml.safe_load(AUTO_OVERLAY.read_text())
    check = load_scenario(merge(yaml.safe_load(EXPERIMENT.read_text()), overlay))
    wn = bending_frequency(check.controlled)
    kappa1 = resolve_gain_rules(check.gains["dosmc"], check.controlled, check.dt)["kappa1"]
    print(f"rule: kappa1_i = {KAPPA1_PER_WN:g} wn_i, wn_i = sqrt((B(0)^-1 K)_ii); refused when "
          f"wn h >= pi, wn = sqrt(max eig(B(0)^-1 K)); experiment ({AUTO_OVERLAY.relative_to(ROOT)}"
          f"): wn {wn:.1f} rad/s, wn h {wn * check.dt:.2f}, kappa1 "
          f"{' / '.join(f'{k:.1f}' for k in kappa1)}")
    for path in (ONE_SEGMENT, TWO_SEGMENT):
        sc = load_scenario(path)
        print(f"{path.name}: wn {bending_frequency(sc.controlled):.2f} rad/s, wn_i "
              f"{' / '.join(f'{w:.2f}' for w in coordinate_frequencies(sc.controlled))} rad/s, "
              f"h {sc.dt:g} s")
    print()
    print(GAIN_RULE_HEADER)
    print("|" + "---|" * (GAIN_RULE_HEADER.count("|") - 1))
    rows = []
    for row in gain_rule_rows():
        rows.append(row)
        print(gain_rule_line(row), flush=True)
    return rows


# ----------------------------------------------------------------------------- printing
def fmt(value, digits=3) -> str:
    if value is None:
        return "n/a"
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def settling(metrics, key, i):
    steps = metrics[key]
    return steps[i]["settling_time_s"] if i < len(steps) else None


HEADER = ("| group | run | controller | 5 % @0 s | 5 % @8 s | 2 % @0 s | 2 % @8 s | "
          "overshoot @0 / @8 % | rmse | saturated | max abs tau N m | max abs d_hat | "
          "max abs zeta | wn*h |")


def table_line(row) -> str:
    m = row["metrics"]
    over = " / ".join(f"{o['overshoot_pct']:.1f}" for o in m["overshoot_pct"])
    d_hat = float(np.nanmax(np.abs(row["result"].series["d_hat"])))
    zeta = float(np.nanmax(np.abs(row["result"].series["zeta"])))
    cells = [row["group"], row["label"], row["controller"],
             fmt(settling(m, "settling_time_5pct_s", 0)),
             fmt(settling(m, "settling_time_5pct_s", 1)),
             fmt(settling(m, "settling_time_s", 0)), fmt(settling(m, "settling_time_s", 1)),
             over, f"{m['rmse']:.4f}", f"{m['saturation_fraction']:.3f}",
             f"{m['max_abs_tau']:.3f}", f"{d_hat:.3g}", f"{zeta:.3g}", f"{row['wn_h']:.2f}"]
    return "| " + " | ".join(cells) + " |"


ONE_SEGMENT_HEADER = ("| run | controller | disturbance window rmse | worst 5 % settling s | "
                      "worst overshoot % | rmse | rms d - d_hat in the window |")


def one_segment_line(row) -> str:
    m = row["metrics"]
    s = row["result"].series
    window = (s["time"] >= 14.0) & (s["time"] < 20.0)
    err = (f"{np.sqrt(np.mean((s['d'][window] - s['d_hat'][window]) ** 2)):.3g}"
           if row["controller"] == "dosmc" else "(not used)")
    steps = [x["settling_time_s"] for x in m["settling_time_5pct_s"]]
    worst = None if any(v is None for v in steps) else max(steps)
    over = max(o["overshoot_pct"] for o in m["overshoot_pct"])
    return (f"| {row['label']} | {row['controller']} | {m['disturbance_window_rmse']:.3g} | "
            f"{fmt(worst)} | {over:.2f} | {m['rmse']:.4f} | {err} |")


# ----------------------------------------------------------------------------- figures
def paper_style_figure(rows, path: Path,
                       title: str = "paper_experiment.yaml as shipped") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {"gc_pid": "GC-PID (cf. Fig. 7)", "ismc": "ISMC (cf. Fig. 8)",
              "dosmc_nosat": "DOSMC without (16) (cf. Fig. 9)", "dosmc": "DOSMC (cf. Fig. 10)"}
    by_ctl = {r["controller"]: r["result"] for r in rows}
    fig, axes = plt.subplots(5, 2, figsize=(12, 15), sharex=True)
    for k, ctl in enumerate(("gc_pid", "ismc", "dosmc_nosat", "dosmc")):
        s = by_ctl[ctl].series
        t = s["time"]
        ax = axes[k, 0]
        for i, name in enumerate(by_ctl[ctl].coordinate_names):
            ax.plot(t, s["q"][:, i], label=name)
            ax.plot(t, s["q_d"][:, i], "k--", lw=0.8)
        ax.set_title(f"{titles[ctl]}: configuration")
        ax.set_ylabel("q (rad, d = 1)")
        ax.legend(loc="best", fontsize=8)
        ax = axes[k, 1]
        for j in range(s["pressure_meas"].shape[1]):
            ax.plot(t, s["pressure_meas"][:, j] / BAR, lw=0.9, label=f"p{j + 1}")
        for limit in (0.45, 0.55):
            ax.axhline(limit, color="grey", lw=0.6, ls=":")
        ax.set_title(f"{titles[ctl]}: pressures (limits 0.55 / 0.45 bar dotted)")
        ax.set_ylabel("bar")
        ax.legend(loc="best", fontsize=8, ncol=4)
    s = by_ctl["dosmc"].series
    t = s["time"]
    ax = axes[4, 0]
    for i, name in enumerate(by_ctl["dosmc"].coordinate_names):
        ax.plot(t, s["d_hat"][:, i], lw=0.9, label=f"d_hat {name}")
    ax.set_title("DOSMC: observer output d_hat (cf. Fig. 10(c))")
    ax.set_ylabel("rad/s^2")
    ax.set_xlabel("t (s)")
    ax.legend(loc="best", fontsize=8)
    ax = axes[4, 1]
    for i, name in enumerate(by_ctl["dosmc"].coordinate_names):
        ax.plot(t, s["zeta"][:, i], label=f"zeta {name}")
    ax.set_title("DOSMC: saturation law zeta (cf. Fig. 10(d))")
    ax.set_xlabel("t (s)")
    ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"{title}, in the layout of the paper's Figs. 7-10")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def mechanism_figure(picked, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(11, 8), sharex=True)
    for label, row in picked:
        s = row["result"].series
        axes[0].plot(s["time"], s["q"][:, 0], lw=1.0, label=f"{label} (wn*h {row['wn_h']:.2f})")
        axes[1].plot(s["time"], s["tau"][:, 0], lw=0.8, label=label)
    axes[0].plot(s["time"], s["q_d"][:, 0], "k--", lw=0.8, label="reference")
    axes[0].set_ylabel("seg2_dx (rad)")
    axes[0].set_title("DOSMC, seg2_dx: the loop rate and the hold decide the settling")
    axes[0].legend(loc="best", fontsize=8)
    axes[1].set_ylabel("tau seg2_dx (N m)")
    axes[1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def factors_figure(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dosmc = [r for r in rows if r["controller"] == "dosmc"]
    labels = [f"{r['group']}: {r['label']}" for r in dosmc]
    values = [settling(r["metrics"], "settling_time_5pct_s", 1) for r in dosmc]
    cap = 8.0
    fig, ax = plt.subplots(figsize=(10, 0.28 * len(dosmc) + 1.5))
    y = np.arange(len(dosmc))
    ax.barh(y, [cap if v is None else v for v in values],
            color=["lightgrey" if v is None else "tab:blue" for v in values])
    ax.axvline(1.0, color="tab:red", lw=0.8, ls="--")
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("DOSMC settling after the 8 s step, 5 % band (s); grey: never (n/a)")
    ax.set_title("one factor at a time (red: the 1 s of issue 14)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--figures", type=Path, default=ROOT / "docs" / "figures")
    parser.add_argument("--no-figures", action="store_true")
    parser.add_argument("--gain-rule", action="store_true",
                        help="print only the study of the reaching-gain rule kappa1: auto")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.gain_rule:
        rows = gain_rule_study()
        if not args.no_figures:
            args.figures.mkdir(parents=True, exist_ok=True)
            print(f"\nfigure: {gain_rule_figure(rows, args.figures)}")
        print(f"wall time {time.perf_counter() - start:.0f} s")
        return 0

    document = yaml.safe_load(EXPERIMENT.read_text())
    rows = []
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    for group, label, overrides, controllers, options in STUDY:
        for row in run_row(document, group, label, overrides, controllers, options):
            rows.append(row)
            print(table_line(row), flush=True)

    print()
    print(ONE_SEGMENT_HEADER)
    print("|" + "---|" * (ONE_SEGMENT_HEADER.count("|") - 1))
    one = yaml.safe_load(ONE_SEGMENT.read_text())
    for group, label, overrides, controllers, options in ONE_SEGMENT_STUDY:
        for row in run_row(one, group, label, overrides, controllers, options):
            print(one_segment_line(row), flush=True)

    if not args.no_figures:
        args.figures.mkdir(parents=True, exist_ok=True)
        shipped = [r for r in rows if r["group"] == "shipped"]
        paper_style_figure(shipped, args.figures / "experiment_study_paper_style.png")
        find = {(r["label"], r["controller"]): r for r in rows}
        picked = [(name, find[(label, "dosmc")]) for name, label in (
            ("shipped, 100 Hz", "paper_experiment.yaml as shipped"),
            ("100 Hz, ideal sensing/actuation", "100 Hz, all four ideal"),
            ("1000 Hz, shipped otherwise", "1000 Hz"),
            ("1000 Hz, ideal", "1000 Hz, all four ideal"),
            ("100 Hz ideal, F at mid-hold", "F at mid-hold, all four ideal"))]
        mechanism_figure(picked, args.figures / "experiment_study_mechanism.png")
        factors_figure(rows, args.figures / "experiment_study_factors.png")
        print(f"\nfigures: {args.figures}/experiment_study_{{paper_style,mechanism,factors}}.png")
    print(f"wall time {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
