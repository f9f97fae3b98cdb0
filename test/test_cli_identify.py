"""``soft-dosmc identify``: from real MCAP bags (the shipped excitation, a mismatched one
recorded here, the quasi-static sweep) to the overlay, the report and the figure."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from soft_dosmc_ros.cli.main import main
from soft_dosmc_ros.core.config import read_yaml
from soft_dosmc_ros.core.identification.overlay import apply_overlay
from soft_dosmc_ros.core.simulation.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = str(ROOT / "config" / "paper_experiment.yaml")


@pytest.fixture(scope="module")
def mismatched_bag(tmp_path_factory):
    """A 12 s excitation (the shipped sweep) of a plant with 20 % more stiffness and 10 %
    less area."""
    tmp = tmp_path_factory.mktemp("mismatch")
    doc = read_yaml(SCENARIO)
    doc["sim_plant_node"]["ros__parameters"]["plant"]["scale"].update(
        {"stiffness": 1.2, "chamber_area": 0.9})
    scenario = tmp / "mismatched.yaml"
    scenario.write_text(yaml.safe_dump(doc), encoding="utf-8")
    bag = tmp / "bag"
    assert main(["record-sim", "--scenario", str(scenario), "--kind", "excitation",
                 "--duration", "12", "--out", str(bag)]) == 0
    return bag


def test_identify_writes_an_overlay_a_report_and_a_figure(mismatched_bag, tmp_path, capsys):
    out = tmp_path / "id"
    assert main(["identify", str(mismatched_bag), "--scenario", SCENARIO, "--out",
                 str(out)]) == 0
    printed = capsys.readouterr().out
    assert "seg2.stiffness[0]" in printed and "refused" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["configuration_source"] == "mocap"
    assert report["pressure_source"] == "measured"
    values = {v["name"]: v for v in report["values"]}
    truth = {"seg2.stiffness[0]": 1.2544 * 1.2, "seg2.stiffness[1]": 1.2544 * 1.2,
             "seg2.area_scale": 0.9}           # the sweep separates stiffness and area
    for name, value in truth.items():
        est = values[name]
        assert est["refused"] is None and est["note"] is None
        assert abs(est["value"] / value - 1.0) < 0.03
        assert est["ci95"][0] <= value <= est["ci95"][1]
    assert values["regulator.time_constant_s"]["value"] == pytest.approx(0.03, rel=0.03)
    refused = {r["name"] for r in report["refused"]}
    assert refused == {"seg2.damping[0]", "seg2.damping[1]"}
    # the overlay is a ROS parameter file that the scenario takes after itself
    overlay = yaml.safe_load((out / "identified.yaml").read_text())
    assert set(overlay) == {"/**", "sim_plant_node"}
    seg2 = overlay["/**"]["ros__parameters"]["arm"]["seg2"]
    assert seg2["stiffness"] == [values["seg2.stiffness[0]"]["value"],
                                 values["seg2.stiffness[1]"]["value"]]
    assert seg2["chambers"]["area_m2"] == pytest.approx(
        0.00084 * values["seg2.area_scale"]["value"])
    arm = load_scenario(apply_overlay(read_yaml(SCENARIO), overlay)).arm
    assert arm.K[2] == pytest.approx(values["seg2.stiffness[0]"]["value"])
    assert arm.A[3, 0] == pytest.approx(-1.134e-05 * values["seg2.area_scale"]["value"])
    assert arm.D[2] == pytest.approx(0.0043)                  # refused: the scenario's value
    # the identified model predicts the mismatched arm better than the nominal one
    pred = report["prediction_rms_rad"]
    assert pred["identified"]["seg2_dx"] < 0.8 * pred["original"]["seg2_dx"]
    assert (out / "identify.png").stat().st_size > 10_000


def test_shipped_excitation_of_the_nominal_arm_gives_the_nominal_values(tmp_path):
    out = tmp_path / "id"
    assert main(["identify", str(ROOT / "bags" / "excitation"), "--scenario", SCENARIO,
                 "--out", str(out), "--fit", "stiffness,regulator"]) == 0
    values = {v["name"]: v for v in json.loads((out / "report.json").read_text())["values"]}
    for i in (0, 1):
        k = values[f"seg2.stiffness[{i}]"]
        assert k["note"] is None                       # area not requested: K itself
        assert k["ci95"][0] <= 1.2544 <= k["ci95"][1]
    assert values["seg2.damping[0]"]["refused"] == "not requested (--fit)"


def test_quasi_static_sweep_refuses_area_and_stiffness_separately(tmp_path, capsys):
    out = tmp_path / "id"
    assert main(["identify", str(ROOT / "bags" / "pressure_sweep"), "--scenario", SCENARIO,
                 "--out", str(out), "--fit", "stiffness,area"]) == 0
    report = json.loads((out / "report.json").read_text())
    reasons = {r["name"]: r["reason"] for r in report["refused"]}
    assert "not separable from the stiffness" in reasons["seg2.area_scale"]
    assert "K/area" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--fit", "stiffness,mass"], "--fit: expected a comma-separated subset"),
    (["--segments", "seg9"], "--segments: unknown ['seg9']"),
])
def test_bad_options_are_one_line_errors(argv, message, tmp_path, capsys):
    code = main(["identify", str(ROOT / "bags" / "excitation"), "--scenario", SCENARIO,
                 "--out", str(tmp_path / "id")] + argv)
    assert code == 1
    assert message in capsys.readouterr().err


def test_a_bag_without_pressures_is_refused(tmp_path, capsys):
    from soft_dosmc_ros.bags import BagWriter, open_bag
    src = ROOT / "bags" / "excitation"
    bag = tmp_path / "nopressure"
    with open_bag(src) as old, BagWriter(bag) as new:
        handles = {t: new.add_topic(t, s.msgtype, qos=s.reliability or "reliable")
                   for t, s in old.topics.items() if "pressure" not in t}
        for raw in old.messages(list(handles)):
            new.write_serialized(handles[raw.topic], raw.data, recv_ns=raw.recv_ns,
                                 pub_ns=raw.pub_ns)
    code = main(["identify", str(bag), "--scenario", SCENARIO, "--out", str(tmp_path / "id")])
    assert code == 1
    assert "identification needs the pressures" in capsys.readouterr().err


def test_a_passive_segment_rests_on_its_dynamics_and_what_moves_with_the_smoothing_is_refused(
        tmp_path):
    """seg1 is passive: its stiffness comes from its own swinging alone (inertia and gravity
    against K q). The shipped sweep swings it through its mode, so both coordinates are
    identified (the smoothed steps before it left one refused for moving 2.6 % with the
    smoothing window); a value the window moves is refused, an accepted one has the truth in
    its interval."""
    out = tmp_path / "id"
    assert main(["identify", str(ROOT / "bags" / "excitation"), "--scenario", SCENARIO,
                 "--out", str(out), "--segments", "seg1,seg2", "--fit", "stiffness"]) == 0
    values = {v["name"]: v for v in json.loads((out / "report.json").read_text())["values"]}
    seg1 = [values[f"seg1.stiffness[{i}]"] for i in (0, 1)]
    assert any(v["refused"] is None for v in seg1)
    for v in seg1:
        if v["refused"] is None:
            assert abs(v["value"] / 1.4496 - 1.0) < 0.03
            assert v["ci95"][0] <= 1.4496 <= v["ci95"][1] and v["systematic"] > 0.0
        else:
            assert "smoothing window" in v["refused"]
    assert values["seg1.area_scale"]["refused"].startswith("segment seg1 has no chambers") or \
        values["seg1.area_scale"]["refused"] == "not requested (--fit)"


def test_a_closed_loop_bag_from_mocap_or_from_joint_states_alone(tmp_path):
    """bags/paper_experiment_dosmc (DOSMC, two steps; nominal arm): through its mocap, and,
    with the mocap topics stripped, through /soft_arm/joint_states."""
    from soft_dosmc_ros.bags import BagWriter, open_bag
    src = ROOT / "bags" / "paper_experiment_dosmc"
    stripped = tmp_path / "joint_states_only"
    with open_bag(src) as old, BagWriter(stripped) as new:
        handles = {t: new.add_topic(t, s.msgtype, qos=s.reliability or "reliable")
                   for t, s in old.topics.items() if not t.startswith("/vrpn_mocap/")}
        for raw in old.messages(list(handles)):
            new.write_serialized(handles[raw.topic], raw.data, recv_ns=raw.recv_ns,
                                 pub_ns=raw.pub_ns)
    for bag, source in ((src, "mocap"), (stripped, "/soft_arm/joint_states")):
        out = tmp_path / f"id_{bag.name}"
        assert main(["identify", str(bag), "--scenario", SCENARIO, "--out", str(out)]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["configuration_source"] == source
        values = {v["name"]: v for v in report["values"]}
        for i in (0, 1):
            k = values[f"seg2.stiffness[{i}]"]
            assert k["refused"] is None and k["ci95"][0] <= 1.2544 <= k["ci95"][1], k
