"""What the issue-14 study (benchmarks/experiment_study.py, README "Why the experiment
settles in seconds") found, asserted so that a change to the core that alters the mechanism
shows up: on the experiment's model the 100 Hz hold, not the sensing, the actuation or the
observer, limits DOSMC; a fast loop settles within 1 s; the saturation law (16) stays on its
dead-zone sphere; the one-segment simulation's observer is too slow with the paper's gains."""
from __future__ import annotations

import copy
from functools import lru_cache
from pathlib import Path

import numpy as np
import yaml

from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.metrics import metrics_of_run
from soft_dosmc_ros.core.simulation.scenario import load_scenario

CONFIG = Path(__file__).resolve().parents[1] / "config"
PLANT = "sim_plant_node.plant."
IDEAL = {PLANT + "regulator.time_constant_s": 0.0, PLANT + "regulator.noise_std_pa": 0.0,
         PLANT + "mocap.position_noise_m": 0.0, PLANT + "mocap.rotation_noise_rad": 0.0,
         PLANT + "mocap.latency_s": 0.0, PLANT + "mocap.drop_probability": 0.0}
FAST = {"scenario.rate_hz": 1000.0, PLANT + "mocap.rate_hz": 1000.0,
        "ik_node.velocity.nominal_dt": 0.001, PLANT + "internal_rate_hz": 10000.0}


def scenario_with(name: str, overrides: tuple):
    doc = copy.deepcopy(yaml.safe_load((CONFIG / f"{name}.yaml").read_text()))
    for key, value in overrides:
        head, *rest = key.split(".")
        if head in doc:
            section = doc[head]["ros__parameters"]
        else:
            section, rest = doc["/**"]["ros__parameters"], [head, *rest]
        for part in rest[:-1]:
            section = section[part]
        section[rest[-1]] = value
    return load_scenario(doc)


@lru_cache(maxsize=None)
def run(name: str, overrides: tuple, controller: str, use_observer: bool = True):
    result = run_closed_loop(scenario_with(name, overrides), controller,
                             use_observer=use_observer)
    return result, metrics_of_run(result)


def settling_5pct(metrics) -> list:
    return [step["settling_time_s"] for step in metrics["settling_time_5pct_s"]]


def wn_h(scenario) -> float:
    model = scenario.controlled
    zero = np.zeros(model.n)
    B = model.terms(zero, zero).B
    K = np.column_stack([model.terms(1e-6 * np.eye(model.n)[i], zero).Kq / 1e-6
                         for i in range(model.n)])
    return float(np.sqrt(np.linalg.eigvals(np.linalg.solve(B, K)).real.max()) * scenario.dt)


def test_the_arms_mode_is_beyond_the_100_hz_hold():
    """sqrt(K/B) of the 2-DoF model is ~135 rad/s: 1.35 rad per 10 ms tick, 0.13 at 1 kHz."""
    assert 1.3 < wn_h(scenario_with("paper_experiment", ())) < 1.4
    assert 0.13 < wn_h(scenario_with("paper_experiment", tuple(FAST.items()))) < 0.14


def test_at_100_hz_ideal_sensing_and_actuation_do_not_bring_dosmc_under_1_s():
    """Ideal regulator and mocap, with or without the observer: still > 2 s per step."""
    ideal = tuple(IDEAL.items())
    for use_observer in (True, False):
        _, metrics = run("paper_experiment", ideal, "dosmc", use_observer)
        settling = settling_5pct(metrics)
        assert all(s is not None and s > 2.0 for s in settling), (use_observer, settling)


def test_a_1_khz_loop_with_ideal_sensing_settles_within_1_s_and_gc_pid_does_not():
    fast = tuple({**FAST, **IDEAL}.items())
    _, dosmc = run("paper_experiment", fast, "dosmc")
    assert all(s is not None and s < 1.0 for s in settling_5pct(dosmc)), settling_5pct(dosmc)
    assert dosmc["saturation_fraction"] == 0.0        # ... and never reaches the limits
    _, gc_pid = run("paper_experiment", fast, "gc_pid")
    assert all(s is None for s in settling_5pct(gc_pid))


def test_the_saturation_law_stays_on_its_dead_zone_sphere():
    """With the CAD chamber area the command saturates most of the time, yet (16) keeps
    |zeta| at sigma (0.001): k_zeta zeta is invisible and DOSMC equals DOSMC without (16)
    to 1e-3 of its RMSE."""
    cad = (("arm.seg2.chambers.area_m2", 210e-6),)
    result, dosmc = run("paper_experiment", cad, "dosmc")
    _, nosat = run("paper_experiment", cad, "dosmc_nosat")
    assert dosmc["saturation_fraction"] > 0.5
    zeta = np.linalg.norm(result.series["zeta"], axis=1)
    assert zeta.max() > 0.0 and zeta.max() <= 0.001 * (1.0 + 1e-9)
    assert abs(dosmc["rmse"] - nosat["rmse"]) < 1e-3 * nosat["rmse"]


def test_one_segment_simulation_observer_is_too_slow_with_the_paper_gains():
    """GC-PID beats DOSMC in the disturbance window with k1 = 9.4, k2 = 5.6; the same
    observer scaled by c = 10 (k1 sqrt(c), k2 c) makes DOSMC's window RMSE lower than
    GC-PID's; ten implicit substeps instead of one change nothing (not a discretisation)."""
    window = lambda m: m["disturbance_window_rmse"]             # noqa: E731
    _, paper = run("paper_sim_1seg", (), "dosmc")
    _, gc_pid = run("paper_sim_1seg", (), "gc_pid")
    _, scaled = run("paper_sim_1seg", (("observer_node.observer.k1", 9.4 * np.sqrt(10.0)),
                                       ("observer_node.observer.k2", 56.0)), "dosmc")
    _, fine = run("paper_sim_1seg", (("observer_node.observer.substeps", 10),), "dosmc")
    assert window(gc_pid) < window(paper)
    assert window(scaled) < 0.5 * window(gc_pid)
    assert abs(window(fine) - window(paper)) < 0.01 * window(paper)
