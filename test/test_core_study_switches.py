"""The study switches of run_closed_loop (velocity_source, use_observer): defaults are the
chain as it is, the switches do what they say, and the fused kernel refuses them."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from soft_dosmc_ros.core.control.common import Reference
from soft_dosmc_ros.core.control.factory import make_gains, make_law
from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop
from soft_dosmc_ros.core.simulation.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 0.3


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(ROOT / "config" / "paper_experiment.yaml")


def test_defaults_are_the_chain(scenario):
    plain = run_closed_loop(scenario, "dosmc", duration_s=DURATION_S, engine="python")
    explicit = run_closed_loop(scenario, "dosmc", duration_s=DURATION_S, engine="python",
                               velocity_source="estimator", use_observer=True)
    for key, value in plain.series.items():
        np.testing.assert_array_equal(explicit.series[key], value, err_msg=key)


def test_switches_need_the_python_loop(scenario):
    with pytest.raises(ValueError, match="velocity_source='true'"):
        run_closed_loop(scenario, "dosmc", duration_s=0.05, engine="kernel",
                        velocity_source="true")
    with pytest.raises(ValueError, match="use_observer=False"):
        run_closed_loop(scenario, "dosmc", duration_s=0.05, engine="kernel", use_observer=False)
    with pytest.raises(ValueError, match="velocity_source: expected one of"):
        run_closed_loop(scenario, "dosmc", duration_s=0.05, velocity_source="oracle")


def test_true_velocity_and_no_observer_reach_the_law(scenario):
    """DOSMC without (16) is memoryless: with the observer off and the true velocity, every
    command equals the law evaluated at (q measured, qd true, d_hat = 0)."""
    result = run_closed_loop(scenario, "dosmc_nosat", duration_s=DURATION_S,
                             velocity_source="true", use_observer=False)
    s = result.series
    assert np.all(s["d_hat"] == 0.0)
    assert not np.allclose(s["qd_est"][5:], s["qd"][5:], atol=1e-3)   # the estimator differs
    model = scenario.controlled
    law = make_law("dosmc_nosat", make_gains("dosmc_nosat", scenario.gains_for("dosmc_nosat"),
                                             model.n), model.actuation.saturate)
    state = law.initial_state(model.n)
    checked = 0
    for k in range(len(s["time"])):
        if not np.isfinite(s["q_meas"][k]).all():
            continue                                   # a dropped frame: no command
        q, qd = s["q_meas"][k], s["qd"][k]
        out, _ = law.step(state, dt=scenario.dt, q=q, qd=qd,
                          reference=Reference(s["q_d"][k], s["qd_d"][k], np.zeros(model.n)),
                          terms=model.terms(q, qd))
        np.testing.assert_allclose(s["u_c"][k], out.u_c, rtol=1e-12, atol=1e-9)
        checked += 1
    assert checked > 0.9 * len(s["time"])
