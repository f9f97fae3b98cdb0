"""Every scenario with every controller, offline, full length: stability, the observer, and
the paper's claims *as measured on our plant* (README "Results" lists those that do not
reproduce; they are not asserted here).

Runs are cached per module: 16 closed-loop runs of 12-25 s (a few minutes in all).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.metrics import metrics_of_run
from soft_dosmc_ros.core.simulation.scenario import CONTROLLERS, load_scenario

CONFIG = Path(__file__).resolve().parents[1] / "config"
SCENARIOS = ("paper_experiment", "paper_sim_1seg", "paper_sim_2seg", "circle_tracking")


@lru_cache(maxsize=None)
def run(scenario: str, controller: str):
    sc = load_scenario(CONFIG / f"{scenario}.yaml")
    result = run_closed_loop(sc, controller)
    return sc, result, metrics_of_run(result)


ISMC_DIVERGES = pytest.mark.xfail(strict=True, reason=(
    "measured: under the circle scenario's model mismatch ISMC (paper gains k1 = 3, "
    "k2 = 4.5, eta = 0.01, plus k_s = 1) is driven into the actuator corner and stays there; "
    "on the 7e-5 kg m^2 model the mismatch is a state-dependent uncertainty ~1e3 that "
    "these gains cannot reject (README, Results)"))


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_controller_stays_bounded(scenario, controller, request):
    if (scenario, controller) == ("circle_tracking", "ismc"):
        request.applymarker(ISMC_DIVERGES)
    """Closed-loop stability in the practical sense: everything finite, the configuration
    within twice the largest reference magnitude (plus 0.1), and the commands within their
    limits (saturation is the actuators', never a NaN)."""
    sc, result, _ = run(scenario, controller)
    s = result.series
    ran = ~np.isnan(s["q_meas"]).any(axis=1)      # ticks skipped for a dropped frame hold
    assert ran.mean() > 0.95
    for key in ("q_full", "qd", "pressure_cmd"):
        assert np.isfinite(s[key]).all(), key
    assert np.isfinite(s["tau"][ran]).all()
    bound = 2.0 * np.abs(s["q_d"]).max() + 0.1
    assert np.abs(s["q"]).max() < bound, (np.abs(s["q"]).max(), bound)
    lower, upper = sc.arm.actuation.input_lower, sc.arm.actuation.input_upper
    assert (s["pressure_cmd"] >= lower - 1e-9).all() and (s["pressure_cmd"] <= upper + 1e-9).all()


def test_observer_tracks_the_paper_disturbance():
    """Nominal case (paper simulation, exact model): away from the reference steps the
    observer's estimate follows the injected d(t), including the offsets on [14, 20) s."""
    sc, result, _ = run("paper_sim_1seg", "dosmc")
    s = result.series
    t = s["time"]
    quiet = ((t > 3.0) & (t < 9.5)) | ((t > 15.0) & (t < 19.5))
    err = s["d"][quiet] - s["d_hat"][quiet]
    rms_err = np.sqrt(np.mean(err ** 2))
    rms_d = np.sqrt(np.mean(s["d"][quiet] ** 2))
    assert rms_err < 0.1 * rms_d, (rms_err, rms_d)
    window = (t > 15.0) & (t < 19.5)
    assert np.abs(s["d_hat"][window].mean(axis=0)
                  - s["d"][window].mean(axis=0)).max() < 0.1     # the +4/+4/+3 offsets


def test_two_segment_simulation_dosmc_beats_the_baselines():
    """Paper section IV, two segments: DOSMC has the lower RMSE in the disturbance window
    t in [14, 20) s and settles after every step, GC-PID and ISMC do not (2 % band)."""
    dosmc = run("paper_sim_2seg", "dosmc")[2]
    for name in ("gc_pid", "ismc"):
        other = run("paper_sim_2seg", name)[2]
        assert dosmc["disturbance_window_rmse"] < 0.5 * other["disturbance_window_rmse"], name
        assert any(s["settling_time_s"] is None for s in other["settling_time_s"]), name
    assert all(s["settling_time_s"] is not None for s in dosmc["settling_time_s"])


def test_experiment_dosmc_settles_where_the_baselines_do_not():
    """Paper section V: DOSMC settles after both steps (5 % band: the mocap noise fills the
    2 % band), while GC-PID and ISMC settle after neither within the run."""
    dosmc = run("paper_experiment", "dosmc")[2]
    assert all(s["settling_time_s"] is not None for s in dosmc["settling_time_5pct_s"])
    for name in ("gc_pid", "ismc"):
        other = run("paper_experiment", name)[2]
        assert all(s["settling_time_s"] is None for s in other["settling_time_5pct_s"]), name
        assert dosmc["rmse"] < other["rmse"], name


def test_circle_tracking_dosmc_tracks_best_under_model_mismatch():
    dosmc = run("circle_tracking", "dosmc")[2]
    for name in ("gc_pid", "ismc"):
        assert dosmc["rmse"] < 0.75 * run("circle_tracking", name)[2]["rmse"], name
