"""The compiled core gives the numpy core's answers: closed loops against golden series.

``data/golden_series.npz`` holds, for every scenario and controller, 200 ticks of q, qd,
d_hat, u, tau and the pressures from commit 99af16c, the last core written in numpy
(``data/make_golden_series.py`` wrote it). The kernels evaluate the same formulas in another
order, so the series may differ by round-off, which a closed loop can amplify only where the
dynamics are unstable or chattering.

Tolerances, as measured when the kernels replaced the numpy core:

- the arm's configuration ``q`` agrees to ``Q_REL = 1e-8`` relative to its largest magnitude
  on every run (worst measured: 1.8e-9, paper_sim_2seg with DOSMC);
- every other series agrees to ``REL = 1e-8`` (worst 1.4e-9): ``d_hat`` and ``u`` are the
  observer's increments divided by the step ``h`` (1/h = 500 at 500 Hz), so a 1e-12 round-off
  in the estimated velocity shows as 1e-9 there;
- on paper_sim_2seg with DOSMC (with and without (16)) that amplification grows for a while
  around t = 3 s (d_hat differs by up to 1.9e-4 of its scale at tick 1628) and decays again
  (1e-15 by tick 12000), while ``q`` stays within 1.8e-9: there the other series get
  ``TRANSIENT_REL = 1e-3``;
- GC-PID on paper_sim_2seg chatters at its limits on 94 % of the ticks, so round-off moves
  individual switching instants (``q`` then differs by up to 4e-2): there the RMS tracking
  error must agree to ``CHATTERING_REL = 2e-2``.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.scenario import CONTROLLERS, load_scenario

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = Path(__file__).with_name("data") / "golden_series.npz"
SCENARIOS = ("paper_experiment", "circle_tracking", "paper_sim_1seg", "paper_sim_2seg")
KEYS = ("q", "qd", "d_hat", "u", "tau", "pressure_cmd", "pressure_meas")
REL = 1e-8
Q_REL = 1e-8
TRANSIENT_REL = 1e-3
TRANSIENT = {("paper_sim_2seg", "dosmc"), ("paper_sim_2seg", "dosmc_nosat")}
CHATTERING_REL = 2e-2
CHATTERING = {("paper_sim_2seg", "gc_pid")}


@lru_cache(maxsize=1)
def golden() -> dict:
    with np.load(GOLDEN) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_closed_loop_equals_the_numpy_core(scenario, controller):
    ref = golden()
    series = run_closed_loop(load_scenario(ROOT / "config" / f"{scenario}.yaml"),
                             controller).series
    rows = ref[f"{scenario}/{controller}/rows"]
    assert rows[-1] == len(series["time"]) - 1
    if (scenario, controller) in CHATTERING:
        old = ref[f"{scenario}/{controller}/q"]
        target = series["q_d"][rows]
        err_old = np.sqrt(np.mean((old - target) ** 2))
        err_new = np.sqrt(np.mean((series["q"][rows] - target) ** 2))
        assert abs(err_new - err_old) <= CHATTERING_REL * err_old, (err_new, err_old)
        assert np.isfinite(series["q"]).all()
        return
    worst = {}
    for key in KEYS:
        old = ref[f"{scenario}/{controller}/{key}"]
        new = series[key][rows]
        assert new.shape == old.shape, key
        assert np.array_equal(np.isnan(old), np.isnan(new)), f"{key}: NaN pattern differs"
        scale = max(1.0, float(np.nanmax(np.abs(old))) if old.size else 1.0)
        diff = np.where(np.isnan(old), 0.0, np.abs(new - old))
        worst[key] = float(diff.max()) / scale if diff.size else 0.0
    assert worst["q"] <= Q_REL, worst
    rel = TRANSIENT_REL if (scenario, controller) in TRANSIENT else REL
    assert max(worst.values()) <= rel, worst
