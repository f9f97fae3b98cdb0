"""The pure parts of ``soft-dosmc sweep`` (core/sweep): spec grammar, key resolution, draws,
overrides, checks before any run, row text form and summary statistics; and the plant's
``scale.chamber_area`` knob the robustness study varies."""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from soft_dosmc_ros.core.config import read_yaml
from soft_dosmc_ros.core.errors import ConfigError
from soft_dosmc_ros.core.sweep import outcome, stats
from soft_dosmc_ros.core.sweep.plan import build_plan, check_plan
from soft_dosmc_ros.core.sweep.spec import parse_spec

EXPERIMENT = Path(__file__).resolve().parents[1] / "config" / "paper_experiment.yaml"
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@pytest.fixture(scope="module")
def document():
    return read_yaml(EXPERIMENT)


# ----------------------------------------------------------------------------- specs
@settings(max_examples=60, deadline=None)
@given(lo=finite, width=st.floats(min_value=1e-3, max_value=1e6), seed=st.integers(0, 2**32))
def test_uniform_parses_its_numbers_and_draws_inside(lo, width, seed):
    hi = lo + width
    spec = parse_spec(f"uniform({lo!r}, {hi!r})")
    assert spec.args == (lo, hi) and not spec.is_grid
    value = spec.draw(np.random.default_rng(seed))
    assert lo <= value <= hi
    assert spec.probes() == [lo, hi]


@settings(max_examples=60, deadline=None)
@given(lo=st.floats(min_value=1e-6, max_value=1e3), factor=st.floats(min_value=1.001, max_value=1e3),
       seed=st.integers(0, 2**32))
def test_loguniform_draws_inside_its_range(lo, factor, seed):
    hi = lo * factor
    value = parse_spec(f"loguniform({lo!r},{hi!r})").draw(np.random.default_rng(seed))
    assert lo * (1 - 1e-12) <= value <= hi * (1 + 1e-12)


@settings(max_examples=40, deadline=None)
@given(f=st.floats(min_value=1e-3, max_value=0.999), seed=st.integers(0, 2**32))
def test_rel_draws_a_factor_around_one(f, seed):
    spec = parse_spec(f"rel({f!r})")
    assert spec.relative
    assert 1 - f <= spec.draw(np.random.default_rng(seed)) <= 1 + f


@settings(max_examples=40, deadline=None)
@given(lo=finite, width=st.floats(min_value=1e-3, max_value=1e3), n=st.integers(2, 40))
def test_grid_has_n_points_with_exact_ends(lo, width, n):
    hi = lo + width
    points = parse_spec(f"grid({lo!r},{hi!r},{n})").grid_points()
    assert len(points) == n and points[0] == lo and points[-1] == hi
    assert all(a < b for a, b in zip(points, points[1:]))


@settings(max_examples=40, deadline=None)
@given(lo=st.floats(min_value=1e-6, max_value=1e3), decades=st.floats(min_value=0.01, max_value=6),
       n=st.integers(2, 40))
def test_loggrid_has_constant_ratio_and_exact_ends(lo, decades, n):
    hi = lo * 10.0 ** decades
    spec = parse_spec(f"loggrid({lo!r},{hi!r},{n})")
    points = spec.grid_points()
    assert spec.is_grid and spec.probes() == points
    assert len(points) == n and points[0] == lo and points[-1] == hi
    ratios = np.array(points[1:]) / np.array(points[:-1])
    np.testing.assert_allclose(ratios, (hi / lo) ** (1.0 / (n - 1)), rtol=1e-9)


def test_loggrid_of_the_gain_study():
    assert parse_spec("loggrid(4, 4096, 6)").grid_points() == pytest.approx(
        [4, 16, 64, 256, 1024, 4096], rel=1e-12)


def test_choice_keeps_types_and_normal_its_arguments():
    assert parse_spec("choice(0, 1, 2)").args == (0, 1, 2)
    assert parse_spec("choice(rk4, 'semi_implicit_euler', true, 0.5)").args == \
        ("rk4", "semi_implicit_euler", True, 0.5)
    assert parse_spec("normal(1.0, 0.1)").args == (1.0, 0.1)


@pytest.mark.parametrize("text, words", [
    ("uniform(2, 1)", "lo < hi"),
    ("uniform(1)", "2 argument"),
    ("loguniform(0, 1)", "0 < lo"),
    ("normal(1, 0)", "std > 0"),
    ("rel(1.5)", "0 < f < 1"),
    ("grid(0, 1, 1)", "at least 2"),
    ("grid(0, 1, 2.5)", "not an integer"),
    ("loggrid(0, 1, 3)", "0 < lo"),
    ("loggrid(2, 1, 3)", "lo < hi"),
    ("loggrid(1, 10, 1)", "at least 2"),
    ("choice()", "at least one"),
    ("uniform(a, 1)", "not a number"),
    ("uniform(nan, 1)", "finite"),
    ("gauss(0, 1)", "unknown spec kind"),
    ("0.5", "KIND(ARGS)"),
])
def test_a_bad_spec_is_refused_naming_the_key_and_the_spec(text, words):
    with pytest.raises(ConfigError) as err:
        parse_spec(text, where="--vary a.b")
    assert "--vary a.b" in str(err.value) and text in str(err.value) and words in str(err.value)


# ----------------------------------------------------------------------------- plans
MASS = "sim_plant_node.plant.scale.mass"
AREA = "sim_plant_node.plant.scale.chamber_area"


def test_draws_depend_only_on_seed_index_and_key(document):
    plan = build_plan(document, {MASS: "rel(0.2)", "sim_plant_node.plant.regulator."
                                 "time_constant_s": "uniform(0.03, 0.06)"},
                      samples=20, seed=5, controllers=["dosmc"])
    forward = [plan.draws(i) for i in range(plan.total)]
    backward = [plan.draws(i) for i in reversed(range(plan.total))][::-1]
    assert forward == backward
    again = build_plan(copy.deepcopy(document), {MASS: "rel(0.2)"}, samples=20, seed=5,
                       controllers=["gc_pid"])
    # another key set, order and controller list: the mass draws are the same
    assert [d[0] for d in forward] == [again.draws(i)[0] for i in range(20)]
    other_seed = build_plan(document, {MASS: "rel(0.2)"}, samples=20, seed=6,
                            controllers=["dosmc"])
    assert [d[0] for d in forward] != [other_seed.draws(i)[0] for i in range(20)]
    assert len({plan.noise_seed(i) for i in range(20)}) == 20


def test_grids_combine_as_a_product_and_share_the_random_draws(document):
    plan = build_plan(document, {"controller_node.dosmc.kappa1": "grid(1, 3, 3)",
                                 MASS: "rel(0.1)", "observer_node.observer.scale":
                                 "grid(0.5, 1.0, 2)"}, samples=4, seed=1,
                      controllers=["dosmc"])
    assert plan.total == 3 * 2 * 4
    draws = [plan.draws(i) for i in range(plan.total)]
    points = [(d[0], d[2]) for d in draws]
    assert sorted(set(points)) == [(k, c) for k in (1.0, 2.0, 3.0) for c in (0.5, 1.0)]
    assert all(points.count(p) == 4 for p in set(points))
    for i, d in enumerate(draws):            # replicate r: the same plant at every grid point
        assert d[1] == draws[plan.replicate(i)][1]


def test_grid_only_plan_runs_each_point_once_by_default(document):
    plan = build_plan(document, {"controller_node.dosmc.kappa1": "grid(1, 3, 3)"},
                      samples=None, seed=0, controllers=["dosmc"])
    assert plan.total == 3
    with pytest.raises(ConfigError, match="sample count"):
        build_plan(document, {MASS: "rel(0.1)"}, samples=None, seed=0, controllers=["dosmc"])


def test_overrides_reach_the_scenario_and_leave_the_base_alone(document):
    base = copy.deepcopy(document)
    plan = build_plan(document, {MASS: "choice(1.3)", AREA: "choice(0.9)",
                                 "controller_node.dosmc.kappa1": "rel(0.5)",
                                 "controller_node.dosmc.kappa2[1]": "choice(9.0)",
                                 "scenario.duration_s": "choice(2.0)",
                                 "observer_node.observer.scale": "choice(4.0)"},
                      samples=3, seed=0, controllers=["dosmc"])
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    scenario = load_scenario(plan.document(document, 1))
    factor = plan.draws(1)[2]
    assert scenario.plant.scale["mass"] == 1.3 and scenario.plant.scale["chamber_area"] == 0.9
    assert scenario.duration_s == 2.0
    assert scenario.gains["dosmc"]["kappa1"] == [5.1 * factor, 4.7 * factor]
    assert scenario.gains["dosmc"]["kappa2"] == [2.3, 9.0]
    assert scenario.observer["k1"] == 297.3 * 2.0 and scenario.observer["k2"] == 5600.0 * 4.0
    assert scenario.seed == plan.noise_seed(1)
    assert document == base
    assert plan.recorded(1)[2] == factor            # a whole list: the rel factor


@pytest.mark.parametrize("key, spec, words", [
    ("sim_plant_node.plant.scale.mas", "rel(0.2)", "neither in the scenario file"),
    ("controller_node.dosmc.kappa9", "rel(0.2)", "neither in the scenario file"),
    ("sim_plant_node.plant", "rel(0.2)", "group of parameters"),
    ("controller_node.dosmc.kappa1[5]", "rel(0.2)", "[5]"),
    ("controller_node.controller", "rel(0.2)", "rel() needs a number"),
    ("sim_plant_node.plant.scale.mass", "uniform(2, 1)", "lo < hi"),
])
def test_a_bad_key_is_refused_naming_key_and_spec(document, key, spec, words):
    with pytest.raises(ConfigError) as err:
        build_plan(document, {key: spec}, samples=2, seed=0, controllers=["dosmc"])
    message = str(err.value)
    assert key in message and spec in message and words in message


@pytest.mark.parametrize("key, spec", [
    ("sim_plant_node.plant.scale.mass", "uniform(-1.0, 1.0)"),
    ("controller_node.dosmc.nu", "choice(0.55, 2.0)"),
    ("sim_plant_node.plant.integrator", "choice(rk4, leapfrog)"),
    ("sim_plant_node.plant.mocap.drop_probability", "grid(0.0, 2.0, 3)"),
])
def test_values_the_loaders_refuse_are_found_before_any_run(document, key, spec):
    plan = build_plan(document, {key: spec}, samples=2, seed=0,
                      controllers=["dosmc", "gc_pid"])
    with pytest.raises(ConfigError) as err:
        check_plan(plan, document)
    assert key in str(err.value) and spec in str(err.value)


def test_the_shipped_studies_pass_their_checks(document):
    from soft_dosmc_ros.cli.sweep import read_study
    for name in ("experiment_robustness.yaml", "dosmc_gain_study.yaml"):
        base, section, _ = read_study(EXPERIMENT.parent / "sweeps" / name)
        assert base == document
        plan = build_plan(base, section["vary"], samples=section["samples"],
                          seed=section["seed"], controllers=section["controllers"],
                          sources={k: "sweep.vary" for k in section["vary"]})
        check_plan(plan, base)


# ----------------------------------------------------------------------------- the chamber knob
def test_chamber_area_scales_the_true_actuation_only(document):
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    nominal = load_scenario(document)
    doc = copy.deepcopy(document)
    doc["sim_plant_node"]["ros__parameters"]["plant"]["scale"]["chamber_area"] = 1.25
    scaled = load_scenario(doc)
    np.testing.assert_allclose(scaled.true_arm().A, 1.25 * nominal.true_arm().A, rtol=1e-12)
    np.testing.assert_array_equal(scaled.arm.A, nominal.arm.A)     # the model keeps its area
    assert nominal.plant.scale["chamber_area"] == 1.0


def test_chamber_area_runs_bit_identical_in_both_engines(document):
    from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
    from soft_dosmc_ros.core.simulation.scenario import load_scenario
    doc = copy.deepcopy(document)
    doc["sim_plant_node"]["ros__parameters"]["plant"]["scale"]["chamber_area"] = 0.85
    doc["/**"]["ros__parameters"]["scenario"]["duration_s"] = 0.3
    scenario = load_scenario(doc)
    fused = run_closed_loop(scenario, "dosmc", engine="kernel")
    python = run_closed_loop(scenario, "dosmc", engine="python")
    for key in ("q", "tau", "pressure_cmd", "pressure_meas"):
        np.testing.assert_array_equal(fused.series[key], python.series[key])
    plain = run_closed_loop(load_scenario(document), "dosmc", duration_s=0.3, engine="kernel")
    assert not np.array_equal(plain.series["q"], fused.series["q"])


# ----------------------------------------------------------------------------- rows, stats
@settings(max_examples=80, deadline=None)
@given(value=st.one_of(st.floats(allow_nan=False), st.integers(-10**12, 10**12), st.booleans(),
                       st.none()))
def test_a_cell_reads_back_to_the_value_it_came_from(value):
    back = outcome.parse_value(outcome.format_value(value))
    if isinstance(value, float) and value.is_integer() and math.isfinite(value):
        assert back == value and isinstance(back, float)
    else:
        assert back == value and type(back) is type(value)


def _row(sample, controller, rmse, *, status="ok", bounded=True, settled=True, settle=1.0):
    return {"sample": sample, "controller": controller, "status": status, "bounded": bounded,
            "settled": settled, "rmse": rmse, "settling_5pct_s": settle if settled else None}


def test_summary_counts_failures_as_worst_and_pairs_the_win_rate():
    rows = [_row(0, "dosmc", 0.1), _row(0, "gc_pid", 0.2),
            _row(1, "dosmc", 0.3), _row(1, "gc_pid", 0.2),
            _row(2, "dosmc", None, status="failed", bounded=False, settled=False),
            _row(2, "gc_pid", 0.5, settled=False),
            _row(3, "dosmc", None, status="failed", bounded=False, settled=False),
            _row(3, "gc_pid", None, status="failed", bounded=False, settled=False)]
    summary = stats.summarize(rows, ["dosmc", "gc_pid"], metrics=("rmse", "settling_5pct_s"))
    dosmc = summary["controllers"]["dosmc"]
    assert dosmc["runs"] == 4 and dosmc["failed"] == 2 and dosmc["success_rate"] == 0.5
    assert dosmc["metrics"]["rmse"] == {"median": math.inf, "p90": math.inf, "worst": math.inf}
    gc = summary["controllers"]["gc_pid"]
    assert gc["metrics"]["rmse"]["median"] == pytest.approx(0.35)
    assert gc["metrics"]["settling_5pct_s"]["median"] == math.inf   # 2 of 4 never settled
    # wins: sample 0 (0.1 < 0.2), loss 1, loss 2 (failed vs 0.5), tie 3 (both failed)
    assert summary["win_rate"] == {"gc_pid": pytest.approx((1 + 0 + 0 + 0.5) / 4)}


def test_influence_ranks_the_parameter_that_moves_the_metric_first():
    rng = np.random.default_rng(0)
    rows = []
    for i in range(50):
        a, b = float(rng.uniform()), float(rng.uniform())
        rows.append({**_row(i, "dosmc", 0.1 + a + 0.01 * rng.normal()), "a": a, "b": b})
    ranked = stats.influence(rows, ["b", "a"], "dosmc")
    assert [k for k, _ in ranked] == ["a", "b"] and ranked[0][1] > 0.9 > ranked[1][1]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.sampled_from([-1.5, 0.0, 0.25, 2.0, 7.0, math.inf]) | st.floats(-1e6, 1e6),
                max_size=40))
def test_average_ranks_are_the_ranks_of_spearmans_rho(values):
    """Ties (repeated values, several failed runs at inf) share the mean of their places,
    as scipy.stats.rankdata ranks them; a NaN makes every rank NaN, as it does there."""
    from scipy.stats import rankdata

    ranks = stats.average_ranks(values)
    assert ranks.shape == (len(values),)
    np.testing.assert_array_equal(ranks, rankdata(values) if values else np.empty(0))
    assert np.isnan(stats.average_ranks([1.0, math.nan, 2.0])).all()
    if values:                                   # ranks sum to N (N + 1) / 2 whatever the ties
        assert ranks.sum() == pytest.approx(len(values) * (len(values) + 1) / 2)


def test_the_disturbance_amplitude_is_a_sweep_key_on_a_scenario_with_a_disturbance():
    """sim_plant_node.plant.disturbance_scale is not in the file but has a loader default
    (1), so a sweep may vary it; the scenario refuses it where there is no disturbance."""
    from soft_dosmc_ros.core.sweep.plan import optional_default

    assert optional_default("sim_plant_node", ("plant", "disturbance_scale"), 6, 6) == 1.0
