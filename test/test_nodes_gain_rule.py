"""controller_node resolves DOSMC's reaching-gain rule (issue 14) at start-up, over real DDS.

A module of its own: its own ROS domain, so that no other ``controller_node`` (the parameter
tests run one for their whole module) answers the parameter requests.
"""
from __future__ import annotations

import pytest

import ros_harness

SCENARIO = ros_harness.REPO_ROOT / "config" / "paper_experiment.yaml"


def _refused(results, name: str) -> str:
    (result,) = results
    assert not result.successful, f"{name}: accepted"
    assert name in result.reason, result.reason
    return result.reason


def test_controller_resolves_the_reaching_gain_rule_at_start_up(start_node, listener):
    """``dosmc.kappa1: "auto"`` (the overlay of issue 14) becomes 2 wn_i of the node's own
    model at start-up; the node then shows, and changes live from, the resolved numbers."""
    overlay = ros_harness.REPO_ROOT / "config" / "overlays" / "paper_experiment_auto.yaml"
    start_node("controller_node", name="controller_node", params=SCENARIO,
               ros_args=["--params-file", str(overlay)], ready_timeout=60.0)
    (kappa1,) = listener.get_parameters("controller_node", ["dosmc.kappa1"])
    assert len(kappa1) == 2 and kappa1 == pytest.approx([269.8, 269.8], rel=2e-3)
    (ok,) = listener.set_parameters("controller_node", {"dosmc.kappa1": [100.0, 120.0]})
    assert ok.successful, ok.reason
    assert listener.get_parameters("controller_node", ["dosmc.kappa1"]) == [[100.0, 120.0]]
    _refused(listener.set_parameters("controller_node", {"dosmc.kappa1": "auto"}),
             "dosmc.kappa1")
