"""Fault matrix rows of the real-time simulated graph (issue 13, section 1), checked as pass
conditions with wide margins: the figures are printed by ``benchmarks/fault_matrix.py``.

Each case is ``scripts/run_sim.sh config/paper_experiment.yaml`` (real time) on this test's
ROS_DOMAIN_ID, real processes and DDS, one fault into one node's process group
(``benchmarks/fault_matrix.py::run_case``, which reads ``LOG_DIR/<node>.pid`` from
scripts/lib.sh). Rows tested here (the rest of the matrix is the benchmark's):

* SIGKILL of controller_node and of pressure_node (the node the consumer listens to): safe
  (a vented command, the plant's own vent or the plant stopped by the script) within 1 s,
  nothing non-finite or above the ceiling, the script exits non-zero naming the node;
* the test-only fault hook raising in controller_node's callback: vented within 1 s;
* SIGSTOP 300 ms of controller_node: vented during the stop, commands resume, and no stale
  generalized force from the stop's backlog is applied after the SIGCONT.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import yaml

import ros_harness

REPO = ros_harness.REPO_ROOT
SCENARIO = REPO / "config" / "paper_experiment.yaml"
sys.path.insert(0, str(REPO / "benchmarks"))

import fault_matrix  # noqa: E402

#: far above the 100 ms target: a loaded 2-core CI host stalls processes for 100-200 ms
SAFE_WITHIN_S = 1.0


def _case(node, fault, ros_domain, ros_env, tmp_path):
    case = fault_matrix.run_case("sim", node, fault, SCENARIO, tmp_path, base_env=ros_env,
                                 domain_id=ros_domain)
    print(case)
    return case


def test_no_parameter_file_of_the_package_sets_the_fault_hook():
    files = sorted((REPO / "config").rglob("*.yaml"))
    assert files
    for path in files:
        for doc in yaml.safe_load_all(path.read_text()):
            sections = doc.values() if isinstance(doc, dict) else ()
            for section in sections:
                params = (section or {}).get("ros__parameters") if isinstance(section, dict) else None
                assert not (params and "fault" in params), \
                    f"{path}: sets the test-only fault hook ({params.get('fault')})"
        assert "raise_after_n_callbacks" not in path.read_text(), path


def test_fault_hook_refuses_a_negative_count(start_node):
    """The hook's parameter is validated like any other: exit 2 naming it."""
    from soft_dosmc_ros.nodes.common.faults import RAISE_AFTER

    params = yaml.safe_load(SCENARIO.read_text())
    params = {"/**": params["/**"],
              "pressure_node": {"ros__parameters": {"fault": {"raise_after_n_callbacks": -1}}}}
    proc = start_node("pressure_node", name="pressure_node", params=params, wait_ready=False)
    assert proc.wait(timeout=60.0) == 2, proc.tail()
    assert RAISE_AFTER in proc.log()


@pytest.mark.parametrize("node", ["controller_node", "pressure_node"])
def test_sigkill_vents_and_the_script_names_the_node(node, ros_domain, ros_env, tmp_path):
    case = _case(node, "kill", ros_domain, ros_env, tmp_path)
    assert case.t_safe_s is not None and case.t_safe_s < SAFE_WITHIN_S, case
    assert case.commands > 50 and case.bad_values == 0, case
    assert case.script_rc not in (None, 0) and case.script_named, case


def test_exception_in_the_controller_callback_vents(ros_domain, ros_env, tmp_path):
    case = _case("controller_node", "raise", ros_domain, ros_env, tmp_path)
    assert "InjectedFault" in Path(case.logs, "controller_node.log").read_text()
    assert case.t_safe_s is not None and case.t_safe_s < SAFE_WITHIN_S, case
    assert case.bad_values == 0, case


def test_stopped_controller_vents_and_resumes_without_stale_commands(ros_domain, ros_env,
                                                                    tmp_path):
    case = _case("controller_node", "stop", ros_domain, ros_env, tmp_path)
    assert case.vented_during_stop and case.resumed, case
    assert case.stale_after_resume == 0, case
    assert case.bad_values == 0, case
