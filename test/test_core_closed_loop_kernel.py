"""The fused closed loop (``engine="kernel"``) against the Python loop (``engine="python"``):
the same series, the same rng draws, and the Python loop wherever the kernel cannot run."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from soft_dosmc_ros.core.simulation import closed_loop
from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.plant import SimulatedPlant
from soft_dosmc_ros.core.simulation.scenario import CONTROLLERS, load_scenario

CONFIG = Path(__file__).resolve().parents[1] / "config"
SCENARIOS = sorted(p.name for p in CONFIG.glob("*.yaml"))
DURATION_S = 2.0           # 200-1000 ticks: drops, latency splits, the reference's first steps


@pytest.fixture(scope="module")
def scenarios():
    return {name: load_scenario(CONFIG / name) for name in SCENARIOS}


def assert_same_runs(kernel, python):
    """Every recorded series equal (bit-identical expected; 1e-12 relative accepted), with
    the same keys, order, shapes, dtypes and NaN positions, and the same metadata."""
    assert list(kernel.series) == list(python.series)
    for key, b in python.series.items():
        a = kernel.series[key]
        assert a.shape == b.shape and a.dtype == b.dtype, (key, a.shape, b.shape, a.dtype,
                                                           b.dtype)
        if np.array_equal(a, b, equal_nan=a.dtype.kind == "f"):
            continue
        assert a.dtype.kind == "f", key
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=key)
        scale = float(np.nanmax(np.abs(b))) if np.isfinite(b).any() else 1.0
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * (scale or 1.0), err_msg=key)
    assert kernel.skipped_ticks == python.skipped_ticks
    assert kernel.coordinate_names == python.coordinate_names
    assert kernel.full_names == python.full_names
    assert kernel.step_times == python.step_times
    assert kernel.disturbance_window_s == python.disturbance_window_s
    assert (kernel.scenario, kernel.controller) == (python.scenario, python.controller)


def _capture_rngs(monkeypatch) -> list:
    """Record every generator run_closed_loop makes (to compare the state it leaves)."""
    made = []
    real = np.random.default_rng

    def default_rng(seed=None):
        made.append(real(seed))
        return made[-1]

    monkeypatch.setattr(closed_loop.np.random, "default_rng", default_rng)
    return made


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("name", SCENARIOS)
def test_kernel_equals_python_loop(scenarios, name, controller, monkeypatch):
    scenario = scenarios[name]
    rngs = _capture_rngs(monkeypatch)
    kernel = run_closed_loop(scenario, controller, duration_s=DURATION_S, record_frames=True,
                             engine="kernel")
    python = run_closed_loop(scenario, controller, duration_s=DURATION_S, record_frames=True,
                             engine="python")
    assert len(rngs) == 2
    assert rngs[0].random() == rngs[1].random()       # the same draws, in the same number
    assert_same_runs(kernel, python)
    assert {"mocap_poses", "mocap_valid", "q_full_meas", "qd_full_est",
            "vented"} <= set(kernel.series)
    assert kernel.series["time"].shape[0] == int(round(DURATION_S * scenario.rate_hz))


def test_auto_takes_the_kernel_and_frames_are_optional(scenarios, monkeypatch):
    scenario = scenarios["paper_experiment.yaml"]
    calls = []
    monkeypatch.setattr(closed_loop, "_run_python",
                        lambda *a, **k: calls.append(a) or pytest.fail("python loop taken"))
    result = run_closed_loop(scenario, "dosmc", duration_s=0.5)
    assert not calls
    assert "mocap_poses" not in result.series and "vented" not in result.series
    monkeypatch.undo()
    assert_same_runs(result, run_closed_loop(scenario, "dosmc", duration_s=0.5,
                                             engine="python"))


@pytest.mark.parametrize("name", SCENARIOS)
def test_without_ground_truth_only_d_goes(scenarios, name):
    """ground_truth=False (what soft-dosmc sweep runs): no ``d`` series, every other series
    the same to the bit, in both engines, and a second run of the same scenario (its sampled
    reference kept) the same again."""
    scenario = scenarios[name]
    full = run_closed_loop(scenario, "dosmc", duration_s=DURATION_S, engine="kernel")
    for engine in ("kernel", "python", "kernel"):
        lean = run_closed_loop(scenario, "dosmc", duration_s=DURATION_S, engine=engine,
                               ground_truth=False)
        assert list(lean.series) == [key for key in full.series if key != "d"]
        for key, series in lean.series.items():
            assert np.array_equal(series, full.series[key], equal_nan=True), (engine, key)
    assert np.isfinite(full.series["d"]).any()


def test_savgol_velocity_estimator(scenarios):
    """The Savitzky-Golay estimator, with dropped frames (its exact-weights path)."""
    base = scenarios["circle_tracking.yaml"]
    scenario = dataclasses.replace(base, velocity={"kind": "savgol", "nominal_dt": 0.01,
                                                   "window": 7, "degree": 2})
    kernel = run_closed_loop(scenario, "dosmc", duration_s=3.0, record_frames=True,
                             engine="kernel")
    python = run_closed_loop(scenario, "dosmc", duration_s=3.0, record_frames=True,
                             engine="python")
    assert kernel.skipped_ticks > 0
    assert_same_runs(kernel, python)


def test_progress_is_called_once_at_the_end(scenarios):
    calls = []
    run_closed_loop(scenarios["paper_experiment.yaml"], "gc_pid", duration_s=0.2,
                    progress=lambda k, n: calls.append((k, n)))
    assert calls == [(20, 20)]


def test_no_ticks(scenarios):
    for engine in ("kernel", "python"):
        result = run_closed_loop(scenarios["paper_experiment.yaml"], "dosmc", duration_s=0.0,
                                 engine=engine)
        assert result.series == {} and result.skipped_ticks == 0


def test_unknown_engine(scenarios):
    with pytest.raises(ValueError, match="engine"):
        run_closed_loop(scenarios["paper_experiment.yaml"], "dosmc", duration_s=0.1,
                        engine="numba")


def _spy_python(monkeypatch) -> list:
    calls = []
    real = closed_loop._run_python

    def spy(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(closed_loop, "_run_python", spy)
    return calls


def test_fault_falls_back_to_the_python_loop(scenarios, monkeypatch):
    scenario = scenarios["paper_experiment.yaml"]

    def fault(t, tau):
        return np.full_like(tau, np.nan) if t >= 0.3 else tau

    with pytest.raises(ValueError, match="fault"):
        run_closed_loop(scenario, "dosmc", duration_s=0.5, fault=fault, engine="kernel")
    calls = _spy_python(monkeypatch)
    result = run_closed_loop(scenario, "dosmc", duration_s=0.5, fault=fault,
                             record_frames=True)
    assert len(calls) == 1
    assert result.series["vented"][-1]


def test_python_disturbance_falls_back_to_the_python_loop(scenarios, monkeypatch):
    scenario = scenarios["paper_sim_1seg.yaml"]
    real_make_plant = closed_loop.make_plant

    def make_plant(sc):
        plant = real_make_plant(sc)
        return SimulatedPlant(plant.arm, regulator=plant.regulator.params,
                              disturbance=lambda t: np.full(plant.arm.n, 0.5 * np.sin(t)),
                              internal_dt=plant.internal_dt, integrator=plant.integrator)

    monkeypatch.setattr(closed_loop, "make_plant", make_plant)
    with pytest.raises(ValueError, match="disturbance"):
        run_closed_loop(scenario, "dosmc", duration_s=0.2, engine="kernel")
    calls = _spy_python(monkeypatch)
    auto = run_closed_loop(scenario, "dosmc", duration_s=0.2)
    assert len(calls) == 1
    monkeypatch.undo()
    # and the run differs from the one with the scenario's own disturbance (it was used)
    own = run_closed_loop(scenario, "dosmc", duration_s=0.2, engine="python")
    assert not np.array_equal(auto.series["d"], own.series["d"])


def test_a_failing_stage_raises_the_python_loops_error(scenarios, monkeypatch):
    """A plant driven out of the model's range: the kernel stops, the Python loop reruns and
    raises its own error (same type, same message)."""
    base = scenarios["paper_sim_1seg.yaml"]
    q0 = np.zeros(base.arm.n)
    q0[2] = -0.999 * base.arm.segments[0].length_m        # nearly zero length, compressing
    scenario = dataclasses.replace(base, plant=dataclasses.replace(base.plant, initial_q=q0))
    kernel_results = []
    real = closed_loop._run_kernel

    def spy(*args, **kwargs):
        kernel_results.append(real(*args, **kwargs))
        return kernel_results[-1]

    monkeypatch.setattr(closed_loop, "_run_kernel", spy)
    errors = []
    for engine in ("kernel", "python"):
        with pytest.raises(Exception) as info:
            run_closed_loop(scenario, "dosmc_nosat", duration_s=2.0, engine=engine)
        errors.append((type(info.value), str(info.value)))
    assert kernel_results == [None]                # the kernel ran and stopped at the failure
    assert errors[0] == errors[1]
    assert "simulated arm" in errors[0][1]


def _with_plant(name: str, **plant) -> object:
    """Scenario ``name`` with ``sim_plant_node.plant`` keys changed."""
    from soft_dosmc_ros.core.config import read_yaml

    document = read_yaml(CONFIG / name)
    document["sim_plant_node"]["ros__parameters"]["plant"].update(plant)
    return load_scenario(document)


def test_disturbance_scale_multiplies_the_paper_disturbance_in_both_engines():
    """plant.disturbance_scale (a sweep's disturbance amplitude): 2 doubles the true d(t)
    exactly, 0 runs as without a disturbance, and both engines agree at every scale."""
    name = "paper_sim_1seg.yaml"
    base = _with_plant(name)
    assert base.plant.disturbance == "paper" and base.plant.disturbance_scale == 1.0
    runs = {}
    for scale in (0.0, 2.0):
        sc = _with_plant(name, disturbance_scale=scale)
        kernel = run_closed_loop(sc, "dosmc", duration_s=0.5, engine="kernel")
        python = run_closed_loop(sc, "dosmc", duration_s=0.5, engine="python")
        assert_same_runs(kernel, python)
        runs[scale] = kernel
    one = run_closed_loop(base, "dosmc", duration_s=0.5, engine="kernel")
    plant_one = closed_loop.make_plant(base)
    plant_two = closed_loop.make_plant(_with_plant(name, disturbance_scale=2.0))
    for t in (0.3, 15.0):                           # outside and inside the offsets' window
        np.testing.assert_array_equal(plant_two.disturbance_at(t), 2.0 * plant_one.disturbance_at(t))
    none = run_closed_loop(_with_plant(name, disturbance="none"), "dosmc", duration_s=0.5,
                           engine="kernel")
    np.testing.assert_array_equal(runs[0.0].series["q"], none.series["q"])
    assert not np.array_equal(one.series["q"], runs[2.0].series["q"])


def test_disturbance_scale_is_refused_without_a_disturbance_and_below_zero():
    from soft_dosmc_ros.core.errors import ConfigError

    with pytest.raises(ConfigError, match="plant.disturbance_scale.*'none'"):
        _with_plant("paper_experiment.yaml", disturbance_scale=2.0)
    with pytest.raises(ConfigError, match="disturbance_scale"):
        _with_plant("paper_sim_1seg.yaml", disturbance_scale=-1.0)
