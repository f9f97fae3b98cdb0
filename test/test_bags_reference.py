"""The reference bags in bags/: each regenerates from its documented command and matches.

The commands are read from bags/README.md (the ``soft-dosmc record-sim ...`` lines) and must
also be the ones scripts/make_reference_bags.sh runs. Every bag is regenerated into a
temporary directory and compared with the shipped one: topics, types, QoS, counts, receive
and publish times and header stamps exactly, decoded numbers within 1e-9 (relative for
values above 1, e.g. pressures in Pa), strings exactly. Each shipped bag must be readable by
rosbags (through ``open_bag``) and by the ``mcap`` library directly, and say ``jazzy``.
"""
from __future__ import annotations

import dataclasses
import math
import shlex
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from soft_dosmc_ros.bags import open_bag
from soft_dosmc_ros.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
README = BAGS / "README.md"
SCRIPT = ROOT / "scripts" / "make_reference_bags.sh"
EXPECTED = ("paper_experiment_dosmc", "pressure_sweep", "controller_fault", "excitation")
TOL = 1e-9


def documented_commands() -> dict[str, list[str]]:
    """bag name -> argv (after ``soft-dosmc``) from the README's command lines."""
    out = {}
    for line in README.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line.startswith("soft-dosmc record-sim "):
            continue
        argv = shlex.split(line)[1:]
        target = argv[argv.index("--out") + 1]
        out[Path(target).name] = argv
    return out


COMMANDS = documented_commands()


def test_readme_documents_every_bag_and_the_script_runs_the_same_commands():
    assert set(EXPECTED) <= set(COMMANDS), COMMANDS
    shipped = {p.name for p in BAGS.iterdir() if p.is_dir()}
    assert shipped == set(COMMANDS), "every bag directory needs its command in bags/README.md"
    script = SCRIPT.read_text(encoding="utf-8")
    for name, argv in COMMANDS.items():
        out = argv.index("--out")
        expected = " ".join(argv[:out] + ["--out", f'"$out/{name}"'] + argv[out + 2:])
        assert f"soft_dosmc {expected}" in script, f"{name}: script and README differ"


def test_total_size_stays_small():
    total = sum(f.stat().st_size for f in BAGS.rglob("*") if f.is_file())
    assert total < 6 * 1024 * 1024, f"bags/ holds {total / 1e6:.2f} MB"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("regenerated")
    made = {}
    for name, argv in COMMANDS.items():
        argv = list(argv)
        argv[argv.index("--out") + 1] = str(out / name)
        assert main(argv) == 0, argv
        made[name] = out / name
    return made


def _flatten(obj, prefix=""):
    """(path, value) leaves of a rosbags message; arrays stay arrays."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            if f.name == "__msgtype__":
                continue
            yield from _flatten(getattr(obj, f.name), f"{prefix}.{f.name}")
    elif isinstance(obj, np.ndarray) and obj.dtype != object:
        yield prefix, obj
    elif isinstance(obj, (list, tuple, np.ndarray)):
        for i, item in enumerate(obj):
            yield from _flatten(item, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def _close(a, b) -> bool:
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return False
    same_nan = np.isnan(a) == np.isnan(b)
    a = np.where(np.isnan(a), 0.0, a)
    b = np.where(np.isnan(b), 0.0, b)
    return bool(same_nan.all() and (np.abs(a - b) <= TOL * np.maximum(1.0, np.abs(b))).all())


def _compare_message(topic, k, new, old):
    for (path_a, a), (path_b, b) in zip(_flatten(new), _flatten(old), strict=True):
        assert path_a == path_b
        where = f"{topic} message {k}{path_a}"
        if isinstance(a, str) or isinstance(b, str):
            assert a == b, where
        elif isinstance(a, (int, np.integer)) and not isinstance(a, bool):
            assert int(a) == int(b), where              # stamps, sizes: exact
        else:
            assert _close(a, b), f"{where}: {a} != {b}"


@pytest.mark.parametrize("name", EXPECTED)
def test_shipped_bag_matches_its_regeneration(name, regenerated):
    with open_bag(BAGS / name) as old, open_bag(regenerated[name]) as new:
        assert {t: (s.msgtype, s.count, s.reliability) for t, s in old.topics.items()} == \
            {t: (s.msgtype, s.count, s.reliability) for t, s in new.topics.items()}
        assert (old.start_ns, old.end_ns, old.message_count) == \
            (new.start_ns, new.end_ns, new.message_count)
        count = 0
        for k, ((raw_o, msg_o), (raw_n, msg_n)) in enumerate(
                zip(old.decoded(), new.decoded(), strict=True)):
            assert (raw_n.topic, raw_n.recv_ns, raw_n.pub_ns) == \
                (raw_o.topic, raw_o.recv_ns, raw_o.pub_ns), k
            _compare_message(raw_o.topic, k, msg_n, msg_o)
            count += 1
        assert count == old.message_count


@pytest.mark.parametrize("name", EXPECTED)
def test_shipped_bag_is_a_jazzy_bag_readable_by_rosbags_and_mcap(name):
    bag_dir = BAGS / name
    meta = yaml.safe_load((bag_dir / "metadata.yaml").read_text(encoding="utf-8"))
    info = meta["rosbag2_bagfile_information"]
    assert info["ros_distro"] == "jazzy"
    assert info["storage_identifier"] == "mcap"
    assert info["relative_file_paths"] == [f"{name}_0.mcap"]
    with open_bag(bag_dir) as bag:
        assert bag.clean and not bag.warnings
        assert bag.ros_distro == "jazzy"
        assert bag.message_count == info["message_count"]
        for topic in bag.topics:
            assert topic.startswith(("/vrpn_mocap/", "/soft_arm/"))
        first = next(iter(bag.decoded()))
        assert first[1] is not None
    with (bag_dir / f"{name}_0.mcap").open("rb") as fh:
        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == info["message_count"]
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == "ros2msg" and schema.data, channel.topic
            assert channel.message_encoding == "cdr"
            assert "offered_qos_profiles" in channel.metadata
            assert "topic_type_hash" in channel.metadata
        records = [m for m in reader.iter_metadata() if m.name == "rosbag2"]
        assert records and "jazzy" in records[0].metadata["serialized_metadata"]
        n = 0
        for _schema, _channel, message in reader.iter_messages():
            assert message.publish_time <= message.log_time
            n += 1
        assert n == info["message_count"]


def test_stamps_look_like_wall_clock_and_follow_the_chain():
    """Header stamp = capture time on every chain topic; receive order follows the chain."""
    with open_bag(BAGS / "paper_experiment_dosmc") as bag:
        first = {}
        for raw, msg in bag.decoded():
            if raw.topic in first or not hasattr(msg, "header"):
                continue
            first[raw.topic] = (msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                                raw.recv_ns)
    stamp0 = first["/vrpn_mocap/seg1_tip/pose"][0]
    assert math.isclose(stamp0 * 1e-9, 1.7e9)
    chain = ["/vrpn_mocap/seg1_tip/pose", "/soft_arm/joint_states",
             "/soft_arm/disturbance_estimate", "/soft_arm/control_input",
             "/soft_arm/generalized_forces"]
    assert all(first[t][0] == stamp0 for t in chain)
    recv = [first[t][1] for t in chain]
    assert recv == sorted(recv) and recv[0] - stamp0 == 4_000_000   # mocap latency 4 ms
