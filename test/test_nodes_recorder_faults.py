"""Bags under faults (issue 13, section 5), over real DDS with a real recorder_node process:

* SIGKILL in the middle of a 100 Hz stream: the bag that is left is read (recovered) by
  ``open_bag``, holds a gap-free prefix of the stream, and loses at most 0.5 s of it;
* the disk fills up while recording (a 1 MiB tmpfs mounted for the test: a real full disk,
  ENOSPC from the kernel): the recorder stops with exit 1 naming the bag and the cause, never
  hangs or keeps running, and what it flushed before stays readable.

``benchmarks/recorder_kill.py`` prints the loss over many kills.
"""
from __future__ import annotations

import shutil
import signal
import subprocess
import time
import warnings

import pytest

from soft_dosmc_ros.bags import open_bag

REC = "recorder_node"
RATE_HZ = 100.0


def reliable(depth=1000):
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE)


def rec_params(output, topics, **extra):
    section = {"output": str(output), "topics": list(topics), "discover_period_s": 0.1}
    section.update(extra)
    return {REC: {"ros__parameters": {"recorder": section}}}


def recovered_indices(output, topic):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bag = open_bag(output)
    with bag:
        assert not bag.clean, "a killed recorder cannot have closed its bag"
        return [int(msg.data[0]) for _raw, msg in bag.decoded(topic)]


def test_sigkill_mid_stream_loses_at_most_half_a_second(tmp_path, start_node, listener):
    from std_msgs.msg import Float64MultiArray

    topic, output = "/soak/stream", tmp_path / "killed"
    recorder = start_node(REC, name=REC, params=rec_params(output, [topic]))
    listener.wait_for_subscribers(topic, Float64MultiArray, timeout=15.0)
    pub = listener.publisher(topic, Float64MultiArray, qos=reliable())
    start, i = time.monotonic(), 0
    while time.monotonic() - start < 3.0:          # a 100 Hz stream for 3 s (pacing only)
        pub.publish(Float64MultiArray(data=[float(i)] + [0.5] * 15))
        i += 1
        time.sleep(max(0.0, start + i / RATE_HZ - time.monotonic()))
    recorder.signal(signal.SIGKILL)
    published = i
    assert recorder.wait(timeout=10) == -signal.SIGKILL

    indices = recovered_indices(output, topic)
    assert indices == list(range(len(indices))), "the recovered bag has a gap"
    lost_s = (published - len(indices)) / RATE_HZ
    assert len(indices) > 0 and lost_s <= 0.5, (
        f"{published} published, {len(indices)} recovered: {lost_s:.2f} s lost")


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs: needs root (CI and this machine run as root); skipped otherwise."""
    mount = tmp_path / "small_disk"
    mount.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command: the full-disk case cannot be made here")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs (needs root): {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def test_full_disk_stops_the_recorder_with_exit_1_and_a_readable_bag(small_disk, start_node,
                                                                    listener):
    from std_msgs.msg import Float64MultiArray

    topic, output = "/full/stream", small_disk / "bag"
    recorder = start_node(REC, name=REC, params=rec_params(
        output, [topic], flush_period_s=0.05, chunk_size_kib=16))
    listener.wait_for_subscribers(topic, Float64MultiArray, timeout=15.0)
    pub = listener.publisher(topic, Float64MultiArray, qos=reliable())
    payload = [0.25] * 1000                        # 8 kB a message: 1 MiB in ~130 messages
    i, deadline = 0, time.monotonic() + 60.0
    while recorder.alive() and time.monotonic() < deadline:
        pub.publish(Float64MultiArray(data=[float(i)] + payload))
        i += 1
        time.sleep(0.01)                           # pacing; the stop is waited on below
    assert not recorder.alive(), (
        f"the recorder still runs after {i} messages of 8 kB on a 1 MiB disk\n{recorder.tail()}")
    assert recorder.wait(timeout=10) == 1
    log = recorder.log()
    assert "cannot write the bag" in log and str(output) in log, log[-2000:]
    assert "No space left on device" in log, log[-2000:]
    assert log.count("[FATAL]") == 1, log[-2000:]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bag = open_bag(output)
    with bag:
        indices = [int(msg.data[0]) for _raw, msg in bag.decoded(topic)]
    assert indices and indices == list(range(len(indices))), indices[:5]
    assert len(indices) < i

