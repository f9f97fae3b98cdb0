"""``soft-dosmc bag-info``, ``analyze``, ``replay`` and ``record-sim`` on the reference bags.

Everything runs in-process through ``soft_dosmc_ros.cli.main.main([...])``; errors must be
exit status 1 with one ``error: ...`` line naming the bag (and topic), never a traceback.
"""
from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import pytest

from soft_dosmc_ros.bags import BagWriter, bag_info
from soft_dosmc_ros.bags import message_factories as mf
from soft_dosmc_ros.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
EXPERIMENT = BAGS / "paper_experiment_dosmc"
SCENARIO = str(ROOT / "config" / "paper_experiment.yaml")
MOCAP = ("/vrpn_mocap/seg1_tip/pose", "/vrpn_mocap/seg2_tip/pose")
METRIC_KEYS = {"rmse", "rmse_per_coordinate", "iae", "settling_time_s", "overshoot_pct",
               "disturbance_window_rmse", "saturation_fraction", "max_abs_tau",
               "tau_total_variation", "controller", "configuration_topic", "latency_ms"}


def run(argv, capsys):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code, err, *needles):
    assert code == 1, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1, err
    for needle in needles:
        assert str(needle) in errors[0], (needle, errors[0])


# ------------------------------------------------------------------------------- bag-info
@pytest.mark.parametrize("name", ["paper_experiment_dosmc", "pressure_sweep",
                                  "controller_fault"])
def test_bag_info_shows_the_dropped_mocap_frames_as_gaps(name, capsys):
    code, out, err = run(["bag-info", BAGS / name], capsys)
    assert code == 0, err
    assert "ros_distro: jazzy" in out and "closed cleanly: yes" in out
    info = bag_info(BAGS / name)
    topics = {t["name"]: t for t in info["topics"]}
    ticks = topics["/soft_arm/ground_truth/joint_states"]["count"]
    for topic in MOCAP:
        entry = topics[topic]
        assert entry["reliability"] == "best_effort"
        assert entry["gap_count"] > 0 and entry["count"] < ticks
        assert entry["missing_estimate"] == ticks - entry["count"]
        row = next(line for line in out.splitlines() if line.startswith(topic))
        assert row.split()[5] == str(entry["gap_count"])      # the "gaps" column


# -------------------------------------------------------------------------------- analyze
def test_analyze_experiment_bag(tmp_path, capsys):
    out_dir = tmp_path / "analysis"
    code, out, err = run(["analyze", EXPERIMENT, "--out", out_dir, "--scenario", SCENARIO],
                         capsys)
    assert code == 0, err
    metrics = json.loads((out_dir / "metrics.json").read_text(encoding="utf-8"))
    assert METRIC_KEYS <= set(metrics), sorted(METRIC_KEYS - set(metrics))
    assert metrics["configuration_topic"] == "/soft_arm/ground_truth/joint_states"
    latency = metrics["latency_ms"]
    assert latency["count"] == 1576
    # 4 ms mocap latency + 4 hops of 0.2 ms + 50 us transport
    assert latency["p50"] == pytest.approx(4.85, abs=1e-3)
    assert [s["t_step_s"] for s in metrics["settling_time_s"]] == pytest.approx([0.0, 8.0])
    assert 0.0 < metrics["rmse"] < 0.2
    assert (out_dir / "run.png").stat().st_size > 10_000
    assert (out_dir / "timeseries.csv").is_file()
    assert "latency mocap stamp -> pressure command" in out


def test_analyze_fault_bag_handles_nan_forces(tmp_path, capsys):
    code, _out, err = run(["analyze", BAGS / "controller_fault", "--out", tmp_path / "a"],
                          capsys)
    assert code == 0, err
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text(encoding="utf-8"))
    assert metrics["max_abs_tau"] is not None


# --------------------------------------------------------------------------------- replay
def test_replay_reproduces_the_recorded_pressure_commands(tmp_path, capsys):
    out_dir = tmp_path / "replay"
    code, out, err = run(["replay", EXPERIMENT, "--scenario", SCENARIO, "--controller", "dosmc",
                          "--out", out_dir], capsys)
    assert code == 0, err
    metrics = json.loads((out_dir / "metrics.json").read_text(encoding="utf-8"))
    diff = metrics["recorded_command_difference_pa"]
    with capsys.disabled():
        print(f"\nreplay vs recorded pressure commands: max |difference| {diff['max']:.3g} Pa "
              f"over {diff['compared']} commands; real-time factor "
              f"{metrics['real_time_factor']:.1f}x ({metrics['wall_time_s']:.2f} s wall)")
    assert diff["compared"] == diff["recorded"] == diff["recomputed"] == 1576
    assert diff["unmatched_frames"] == 0
    assert diff["max"] < 1e-6          # same core on the same frames: numerical noise only
    assert metrics["frames"] == 1576
    assert [s["t_step_s"] for s in metrics["settling_time_s"]] == pytest.approx([0.0, 8.0])
    assert (out_dir / "run.png").is_file()
    assert "max |difference|" in out


def test_replay_of_the_fault_bag_departs_after_the_fault(tmp_path, capsys):
    code, _out, err = run(["replay", BAGS / "controller_fault", "--scenario", SCENARIO,
                           "--out", tmp_path / "r"], capsys)
    assert code == 0, err
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text(encoding="utf-8"))
    # the replayed law has no fault: it keeps commanding where the recording vented
    assert metrics["recorded_command_difference_pa"]["max"] > 1e3


def test_replay_struct_decoding_gives_what_the_generic_decoder_gives(monkeypatch):
    """replay_offline decodes the reference and the recorded commands with struct when their
    definitions are Jazzy's; forcing the generic decoder must not change a single bit."""
    import numpy as np

    import soft_dosmc_ros.bags.reader as reader
    from soft_dosmc_ros.cli.bag_tools import replay_offline

    bag = BAGS / "controller_fault"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, _, fast, fast_rec = replay_offline(str(bag), SCENARIO)
        monkeypatch.setattr(reader, "_has_standard_definition", lambda store, msgtype: False)
        _, _, slow, slow_rec = replay_offline(str(bag), SCENARIO)
    assert fast.keys() == slow.keys() and len(fast["time"]) > 700
    for key in fast:
        assert fast[key].dtype == slow[key].dtype, key
        assert np.array_equal(fast[key], slow[key], equal_nan=fast[key].dtype.kind == "f"), key
    assert np.array_equal(fast_rec[0], slow_rec[0])
    assert np.array_equal(fast_rec[1], slow_rec[1], equal_nan=True)


# --------------------------------------------------------------------------------- errors
@pytest.fixture
def no_mocap_bag(tmp_path):
    path = tmp_path / "no_mocap"
    names = ["seg2_dx", "seg2_dy"]
    with BagWriter(path) as bag:
        ref = bag.add_topic("/soft_arm/reference", "sensor_msgs/msg/JointState")
        cmd = bag.add_topic("/soft_arm/pressure_command", "std_msgs/msg/Float64MultiArray")
        for k in range(5):
            t = 1_700_000_000_000_000_000 + k * 10_000_000
            bag.write_message(ref, mf.joint_state(t, names, position=[0.1, 0.2]), recv_ns=t)
            bag.write_message(cmd, mf.float64_multi_array([0.0] * 4), recv_ns=t + 1000)
    return path


@pytest.fixture
def damaged_bags(tmp_path):
    """(truncated to 100 bytes, bad magic) copies of the experiment bag."""
    out = []
    for kind in ("truncated", "corrupt"):
        path = tmp_path / kind
        shutil.copytree(EXPERIMENT, path)
        (mcap,) = path.glob("*.mcap")
        data = mcap.read_bytes()
        mcap.write_bytes(data[:100] if kind == "truncated" else b"NOTMCAP!" + data[8:])
        out.append(path)
    return out


@pytest.mark.parametrize("command", ["bag-info", "analyze", "replay"])
def test_missing_bag_is_one_error_line(command, tmp_path, capsys):
    missing = tmp_path / "no_such_bag"
    argv = [command, missing]
    if command != "bag-info":
        argv += ["--out", tmp_path / "out"]
    if command == "replay":
        argv += ["--scenario", SCENARIO]
    code, _out, err = run(argv, capsys)
    assert_one_line_error(code, err, missing, "does not exist")


@pytest.mark.parametrize("command", ["bag-info", "analyze", "replay"])
def test_damaged_bag_is_one_error_line(command, damaged_bags, tmp_path, capsys):
    for path in damaged_bags:
        argv = [command, path]
        if command != "bag-info":
            argv += ["--out", tmp_path / f"out_{path.name}", "--overwrite"]
        if command == "replay":
            argv += ["--scenario", SCENARIO]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            code, _out, err = run(argv, capsys)
        assert_one_line_error(code, err, path)
        assert "truncated" in err or "corrupt" in err


def test_replay_of_a_bag_without_mocap_names_bag_and_topic(no_mocap_bag, tmp_path, capsys):
    code, _out, err = run(["replay", no_mocap_bag, "--scenario", SCENARIO,
                           "--out", tmp_path / "out"], capsys)
    assert_one_line_error(code, err, no_mocap_bag, MOCAP[0], "not in bag")


def test_analyze_of_a_bag_without_the_chain_names_bag_and_topic(tmp_path, capsys):
    sweep = BAGS / "pressure_sweep"
    code, _out, err = run(["analyze", sweep, "--out", tmp_path / "out"], capsys)
    assert_one_line_error(code, err, sweep, "/soft_arm/reference")


def test_unknown_controller_is_one_error_line(tmp_path, capsys):
    code, _out, err = run(["replay", EXPERIMENT, "--scenario", SCENARIO, "--controller",
                           "pid_deluxe", "--out", tmp_path / "out"], capsys)
    assert_one_line_error(code, err, EXPERIMENT, "pid_deluxe", "controller")
    assert not (tmp_path / "out").exists()
    code, _out, err = run(["record-sim", "--scenario", SCENARIO, "--controller", "pid_deluxe",
                           "--out", tmp_path / "bag"], capsys)
    assert_one_line_error(code, err, "pid_deluxe")


# ----------------------------------------------------------------------------- record-sim
def test_record_sim_refuses_an_existing_bag_and_options_that_do_not_apply(tmp_path, capsys):
    target = tmp_path / "bag"
    code, out, err = run(["record-sim", "--scenario", SCENARIO, "--duration", "0.3",
                          "--fault-at", "0.1", "--out", target], capsys)
    assert code == 0, err
    assert "controller fault from 0.1 s" in out
    code, _out, err = run(["record-sim", "--scenario", SCENARIO, "--duration", "0.3",
                           "--out", target], capsys)
    assert_one_line_error(code, err, target, "exists already")
    code, _out, err = run(["record-sim", "--scenario", SCENARIO, "--kind", "sweep",
                           "--fault-at", "1.0", "--out", tmp_path / "s"], capsys)
    assert_one_line_error(code, err, "--fault-at")
