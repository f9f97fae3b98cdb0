"""DOSMC's reaching-gain rule ``kappa1: "auto"`` (issue 14): ``kappa1_i = 2 wn_i`` with
``wn_i = sqrt((B(0)^-1 K)_ii)`` of the law's nominal model, refused when the largest modal
frequency ``wn = sqrt(max eig(B^-1 K))`` has ``wn h >= pi`` (core.control.dosmc module doc).
That the rule computes what it says (a closed form on the 2-DoF toy arm, the finite-difference
``wn`` of the study on the experiment's model), that it is refused where it says, and that the
experiment with it settles as README "Why the experiment settles in seconds" reports
(``benchmarks/experiment_study.py --gain-rule``), with margins."""
from __future__ import annotations

import copy
import dataclasses
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import yaml

from soft_dosmc_ros.core.control.dosmc import (KAPPA1_PER_WN, DosmcGains, PAPER_EXPERIMENT,
                                               bending_frequency, coordinate_frequencies,
                                               resolve_gain_rules)
from soft_dosmc_ros.core.control.factory import make_gains
from soft_dosmc_ros.core.errors import ConfigError
from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.metrics import metrics_of_run
from soft_dosmc_ros.core.simulation.scenario import load_scenario

from toy_arm import B_TRUE, K_DIAG

CONFIG = Path(__file__).resolve().parents[1] / "config"
OVERLAY = CONFIG / "overlays" / "paper_experiment_auto.yaml"
MISMATCH = (("sim_plant_node.plant.scale.mass", 1.2),
            ("sim_plant_node.plant.scale.stiffness", 0.8))


class ToyModel:
    """The toy arm as the rule sees a model: ``n``, ``mass_matrix(q)``, stiffness ``K``."""

    def __init__(self, B=B_TRUE, K=K_DIAG):
        self.B, self.K, self.n = np.asarray(B, float), np.asarray(K, float), len(K)

    def mass_matrix(self, q):
        assert np.array_equal(q, np.zeros(self.n))         # the rule linearises at q = 0
        return self.B


def toy_wn_closed_form() -> float:
    """Largest root of det(K - lambda B) = 0 for the 2x2 toy: a quadratic in lambda."""
    (b11, b12), (_, b22) = B_TRUE
    k1, k2 = K_DIAG
    a, b, c = b11 * b22 - b12 ** 2, -(k1 * b22 + k2 * b11), k1 * k2
    return float(np.sqrt((-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)))


def toy_wn_i_closed_form() -> np.ndarray:
    """sqrt(K_ii (B^-1)_ii) with the 2x2 inverse written out: (B^-1)_11 = b22 / det."""
    (b11, b12), (_, b22) = B_TRUE
    det = b11 * b22 - b12 ** 2
    return np.sqrt(np.array([K_DIAG[0] * b22 / det, K_DIAG[1] * b11 / det]))


# ----------------------------------------------------------------------------- the rule
def test_bending_frequency_is_the_closed_form_on_the_toy_arm():
    wn = toy_wn_closed_form()
    assert bending_frequency(ToyModel()) == pytest.approx(wn, rel=1e-12)
    # not the diagonal ratio: the coupling b12 moves it (the test would catch B^-1 dropped)
    assert abs(wn - np.sqrt(np.max(K_DIAG / np.diag(B_TRUE)))) > 0.05


def test_coordinate_frequencies_are_the_closed_form_and_below_the_largest_mode():
    wn_i = coordinate_frequencies(ToyModel())
    np.testing.assert_allclose(wn_i, toy_wn_i_closed_form(), rtol=1e-12)
    # (B^-1)_ii, not 1 / B_ii: the coupling b12 moves it (catches B in place of B^-1)
    assert np.all(np.abs(wn_i - np.sqrt(K_DIAG / np.diag(B_TRUE))) > 0.04)
    assert np.all(wn_i <= toy_wn_closed_form())


def test_auto_is_two_wn_i_per_coordinate():
    gains = DosmcGains.from_mapping({**PAPER_EXPERIMENT, "kappa1": "auto"}, 2,
                                    model=ToyModel(), dt=0.01)
    assert KAPPA1_PER_WN == 2.0
    np.testing.assert_allclose(gains.kappa1, 2.0 * toy_wn_i_closed_form(), rtol=1e-12)
    # the other gains are the mapping's
    np.testing.assert_array_equal(gains.alpha, PAPER_EXPERIMENT["alpha"])
    same = make_gains("dosmc_nosat", {**PAPER_EXPERIMENT, "kappa1": "auto"}, 2,
                      model=ToyModel(), dt=0.01)
    np.testing.assert_array_equal(same.kappa1, gains.kappa1)


def test_numbers_pass_unchanged_and_the_mapping_is_not_modified():
    mapping = {**PAPER_EXPERIMENT, "kappa1": "auto"}
    resolved = resolve_gain_rules(mapping, ToyModel(), 0.01)
    assert mapping["kappa1"] == "auto"
    assert resolve_gain_rules(resolved, ToyModel(), 0.01) == resolved
    gains = DosmcGains.from_mapping(PAPER_EXPERIMENT, 2, model=ToyModel(), dt=0.01)
    np.testing.assert_array_equal(gains.kappa1, PAPER_EXPERIMENT["kappa1"])


def test_wn_of_the_experiment_model_equals_the_studys_finite_difference():
    """On the experiment's symmetric 2-DoF model both coordinates have the modal wn."""
    sc = load_scenario(CONFIG / "paper_experiment.yaml")
    model, zero = sc.controlled, np.zeros(sc.controlled.n)
    B = model.terms(zero, zero).B
    K = np.column_stack([model.terms(1e-6 * np.eye(model.n)[i], zero).Kq / 1e-6
                         for i in range(model.n)])
    wn_fd = float(np.sqrt(np.linalg.eigvals(np.linalg.solve(B, K)).real.max()))
    assert bending_frequency(model) == pytest.approx(wn_fd, rel=1e-6)
    np.testing.assert_allclose(coordinate_frequencies(model), [wn_fd, wn_fd], rtol=1e-6)
    assert 130.0 < wn_fd < 140.0                           # the study's wn h = 1.35 at 100 Hz


@pytest.mark.parametrize("mapping, kwargs, message", [
    ({"kappa1": "auto"}, {}, r'dosmc\.kappa1: "auto" is derived from the model and the control'),
    ({"kappa1": "auto"}, {"model": ToyModel()}, r"dosmc\.kappa1: .*without them"),
    ({"kappa1": "Auto"}, {"model": ToyModel(), "dt": 0.01},
     r"dosmc\.kappa1: expected a list of floats or \"auto\", got 'Auto'"),
    ({"kappa1": "auto"}, {"model": ToyModel(), "dt": -0.01},
     r"dosmc\.kappa1: .*positive control period, got -0\.01"),
    # wn = 2.19 rad/s: h = 1.5 s puts the mode past what the loop resolves (wn h >= pi)
    ({"kappa1": "auto"}, {"model": ToyModel(), "dt": 1.5}, r"dosmc\.kappa1: .*wn h = 3\.2"),
    ({"kappa1": "auto"}, {"model": ToyModel(K=[0.0, 0.0]), "dt": 0.01},
     r"dosmc\.kappa1: \"auto\" needs a model with stiffness, got K = \[0\.0, 0\.0\]"),
    ({"kappa1": "auto"}, {"model": ToyModel(K=[1.0, 0.0]), "dt": 0.01},
     r"dosmc\.kappa1: \"auto\" needs stiffness on every coordinate"),
    ({"kappa1": 5.0}, {"model": ToyModel(B=np.eye(3), K=[1.0, 1.0, 1.0]), "dt": 0.01},
     r"dosmc\.model: expected a model with n=2 coordinates, got n=3"),
])
def test_refusals_name_the_parameter_and_the_value(mapping, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        DosmcGains.from_mapping(mapping, 2, **kwargs)


def test_make_gains_without_a_model_refuses_auto():
    with pytest.raises(ConfigError, match=r"dosmc\.kappa1"):
        make_gains("dosmc", {"kappa1": "auto"}, 2)


# ----------------------------------------------------------------------------- closed loop
def scenario(name: str, overrides=(), rule: bool = False):
    doc = copy.deepcopy(yaml.safe_load((CONFIG / f"{name}.yaml").read_text()))
    if rule:
        overlay = yaml.safe_load(OVERLAY.read_text())
        doc["controller_node"]["ros__parameters"]["dosmc"].update(
            overlay["controller_node"]["ros__parameters"]["dosmc"])
    for key, value in overrides:
        node, *rest = key.split(".")
        section = doc[node]["ros__parameters"]
        for part in rest[:-1]:
            section = section[part]
        section[rest[-1]] = value
    return load_scenario(doc)     # the offline loop resolves "auto" (ControlStack)


@lru_cache(maxsize=None)
def run(name: str, controller: str, overrides=(), rule: bool = False):
    result = run_closed_loop(scenario(name, overrides, rule), controller)
    return result, metrics_of_run(result)


def settling(metrics, band="settling_time_5pct_s") -> list:
    return [step["settling_time_s"] for step in metrics[band]]


def test_overlay_sets_only_the_rule():
    overlay = yaml.safe_load(OVERLAY.read_text())
    assert overlay == {"controller_node": {"ros__parameters": {"dosmc": {"kappa1": "auto"}}}}
    sc = scenario("paper_experiment", rule=True)
    resolved = resolve_gain_rules(sc.gains["dosmc"], sc.controlled, sc.dt)
    np.testing.assert_allclose(resolved["kappa1"], 2.0 * coordinate_frequencies(sc.controlled))


def test_experiment_with_the_rule_settles_within_1_s_of_each_step():
    """Measured 0.35 / 0.38 s (5 %) and 0.38 / 0.42 s (2 %); the file's gains 7.04 / 2.51 s;
    GC-PID and ISMC never settle."""
    _, rule = run("paper_experiment", "dosmc", rule=True)
    _, file_gains = run("paper_experiment", "dosmc")
    fast = settling(rule)
    assert len(fast) == 2 and all(t is not None and t < 0.6 for t in fast), fast
    assert all(t is not None and t < 0.7 for t in settling(rule, "settling_time_s"))
    slow = settling(file_gains)
    assert all(t is not None and t > 2.0 for t in slow), slow
    for baseline in ("gc_pid", "ismc"):
        other = settling(run("paper_experiment", baseline)[1])
        for t_rule, t_base in zip(fast, other):
            assert t_base is None or t_base >= 2.0 * t_rule, (baseline, other, fast)
    assert rule["rmse"] < 0.5 * file_gains["rmse"]
    assert max(o["overshoot_pct"] for o in rule["overshoot_pct"]) < 12.0


def test_experiment_with_the_rule_does_not_reach_the_limits_at_the_switch():
    """Issue 14 section 3, second point, does NOT hold with the rule (README): the command
    stays inside the pressure limits after the 8 s switch (max |tau| 0.41 N m), so zeta stays
    0 and DOSMC with and without (16) are the same run. Asserted so that a change that makes
    the point hold shows up here."""
    result, m = run("paper_experiment", "dosmc", rule=True)
    nosat, m_nosat = run("paper_experiment", "dosmc_nosat", rule=True)
    assert m["saturation_fraction"] == 0.0
    assert np.max(np.abs(result.series["zeta"])) == 0.0
    np.testing.assert_array_equal(result.series["q"], nosat.series["q"])


def test_rule_carries_over_to_a_mismatched_experiment_plant():
    """True arm 20 % heavier and 20 % softer than the model (the rule sees the model):
    measured 0.33 / 0.36 s; the file's gains 7.2 / 2.78 s with 38 / 69 % overshoot."""
    _, m = run("paper_experiment", "dosmc", MISMATCH, rule=True)
    _, file_gains = run("paper_experiment", "dosmc", MISMATCH)
    assert all(t is not None and t < 0.6 for t in settling(m)), settling(m)
    assert (max(o["overshoot_pct"] for o in m["overshoot_pct"])
            < 0.5 * max(o["overshoot_pct"] for o in file_gains["overshoot_pct"]))


def test_rule_carries_over_to_the_one_segment_simulation():
    """A second arm (wn_i 8.16 / 8.16 / 3.16 rad/s, 500 Hz, the paper's d(t)): kappa1 16.3 /
    16.3 / 6.3 instead of 5.4. Measured: 0.75 / 0.652 / 0.55 s (5 %) against 0.842 / 4.59 /
    0.604 s with the file's gains and GC-PID's 1.35 / 1.07 / 1.33 s; disturbance-window RMSE
    0.00445 against GC-PID's 0.00582 (the file's gains: 0.00883)."""
    _, m = run("paper_sim_1seg", "dosmc", rule=True)
    _, pid = run("paper_sim_1seg", "gc_pid")
    _, file_gains = run("paper_sim_1seg", "dosmc")
    assert all(t is not None and t < 0.9 for t in settling(m)), settling(m)
    assert max(settling(m)) < 0.8 * max(settling(pid))
    assert m["disturbance_window_rmse"] < 0.9 * pid["disturbance_window_rmse"]
    assert m["disturbance_window_rmse"] < 0.6 * file_gains["disturbance_window_rmse"]


def largest_mode_everywhere(name: str):
    """The variant not taken: 2 wn of the largest mode on every coordinate."""
    sc = scenario(name, rule=True)
    gains = dict(sc.gains)
    gains["dosmc"] = {**gains["dosmc"], "kappa1": KAPPA1_PER_WN * bending_frequency(sc.controlled)}
    return dataclasses.replace(sc, gains=gains)


def test_rule_per_coordinate_on_the_two_segment_simulation():
    """A third arm with a slow and a fast segment (wn_i 2.4-16.9 rad/s): the rule lowers the
    RMSE (measured 0.1749 against 0.2023) without overshoot (2.2 % at most); the largest wn on
    every coordinate would ask the slow segment for torques beyond its limits (measured
    overshoot 308 %, RMSE 0.4095), which is why the rule is per coordinate."""
    _, m = run("paper_sim_2seg", "dosmc", rule=True)
    _, file_gains = run("paper_sim_2seg", "dosmc")
    assert m["rmse"] < 0.93 * file_gains["rmse"]
    assert max(o["overshoot_pct"] for o in m["overshoot_pct"]) < 5.0
    largest = metrics_of_run(run_closed_loop(largest_mode_everywhere("paper_sim_2seg"), "dosmc"))
    assert largest["rmse"] > 1.5 * m["rmse"]
    assert max(o["overshoot_pct"] for o in largest["overshoot_pct"]) > 50.0


def test_the_offline_loop_resolves_the_rule():
    from soft_dosmc_ros.core.simulation.closed_loop import ControlStack

    sc = scenario("paper_experiment", rule=True)
    assert sc.gains["dosmc"]["kappa1"] == "auto"          # the file's value, unresolved
    stack = ControlStack(sc, "dosmc")
    expected = resolve_gain_rules({"kappa1": "auto"}, sc.controlled, sc.dt)["kappa1"]
    np.testing.assert_allclose(stack.law.gains.kappa1, expected, rtol=1e-12)
    np.testing.assert_allclose(expected, 2.0 * 134.9, rtol=2e-3)
