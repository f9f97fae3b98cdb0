"""The vent sentinel (``python -m soft_dosmc_ros.drivers.vtem.vent --watch-pid PID --driver-log
FILE``, drivers/vtem/sentinel.py) against a real ``vtem_emulator`` process on loopback.

A child process stands in for vtem_driver_node: it connects, enables regulation on slot 0,
writes 100 mbar to valves 0 and 1, prints ``READY stand_in T`` (T: its ``time.monotonic()``)
and waits, holding the connection. The emulator runs with ``--log-writes``: every write it
applied, with its ``time.monotonic()`` (one clock for all processes of this machine), so "the
sentinel wrote nothing while the driver lived" is a check of the write log, not of a time.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import ros_harness
from test_core_jit_processes import llvm_mapped

pytest.importorskip("pymodbus")

from soft_dosmc_ros.drivers.vtem import registers as R  # noqa: E402
from soft_dosmc_ros.drivers.vtem import vent  # noqa: E402
from soft_dosmc_ros.drivers.vtem.client import VtemClient  # noqa: E402

LOOPBACK = "127.0.0.1"
#: the waits of this file (conditions, never asserted as times): a loaded 2-core host
WAIT_S = 30.0

# The stand-in driver. argv: port, mode. Modes: "kill" waits to be killed; "clean" answers
# SIGTERM with vtem_driver_node's switch-off log line and exit 0 (without writing: any write
# after its READY is then the sentinel's); "stubborn" ignores SIGTERM; "launcher" is a
# `ros2 run` in front of the driver: it runs the "kill" stand-in as its child, in its own
# process group, and waits for it.
STAND_IN = textwrap.dedent("""
    import signal, subprocess, sys, time
    from soft_dosmc_ros.drivers.vtem.client import VtemClient

    port, mode = int(sys.argv[1]), sys.argv[2]
    if mode == "launcher":
        sys.exit(subprocess.call([sys.executable, __file__, str(port), "kill"]))
    client = VtemClient("127.0.0.1", port, timeout=2.0)
    client.connect()
    client.enable_regulation([0], timeout_s=10.0)
    client.write_setpoints_mbar({0: 100, 1: 100})
    if mode == "clean":
        def switched_off(signum, frame):
            print(f"[INFO] [vtem_driver_node]: VTEM at 127.0.0.1:{port}: setpoints 0, "
                  f"exhausted 0.0 s, regulation off", flush=True)
            sys.exit(0)
        signal.signal(signal.SIGTERM, switched_off)
    elif mode == "stubborn":
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    print(f"READY stand_in {time.monotonic()!r}", flush=True)
    while True:
        time.sleep(1.0)
""")


def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1")


@pytest.fixture
def emulator(tmp_path):
    proc = ros_harness.NodeProcess(
        [sys.executable, "-m", "soft_dosmc_ros.drivers.vtem.emulator", "--port", "0",
         "--log-writes", "--enable-delay", "0.0", "--time-constant", "0.01"],
        tmp_path / "vtem_emulator.log", _env(), name="vtem_emulator")
    try:
        proc.port = int(proc.wait_for_log(r"listening on 127\.0\.0\.1:(\d+)", WAIT_S).group(1))
        yield proc
    finally:
        proc.kill()


def writes(emulator) -> list[tuple[float, int, tuple[int, ...]]]:
    """(time, PDU address, values) of every write the emulator applied."""
    return [(float(t), int(a), tuple(int(v) for v in vs.split(",")))
            for t, a, vs in re.findall(r"^write (\S+) (\d+) ([\d,]+)$", emulator.log(), re.M)]


def start_stand_in(tmp_path, emulator, mode: str):
    script = tmp_path / "stand_in.py"
    script.write_text(STAND_IN)
    proc = ros_harness.NodeProcess([sys.executable, str(script), str(emulator.port), mode],
                                   tmp_path / f"stand_in_{mode}.log", _env(), name="stand_in")
    proc.t_ready = float(proc.wait_for_log(r"READY stand_in (\S+)", WAIT_S).group(1))
    return proc


SENTINEL = (sys.executable, "-m", "soft_dosmc_ros.drivers.vtem.vent")


def start_sentinel(tmp_path, emulator, stand_in, *extra, command=SENTINEL):
    proc = ros_harness.NodeProcess(
        [*command, "--watch-pid",
         str(stand_in.proc.pid), "--driver-log", str(stand_in.log_path), "--host", LOOPBACK,
         "--port", str(emulator.port), "--exhaust-s", "0.05", *extra],
        tmp_path / "vtem_sentinel.log", _env(), name="vtem_sentinel")
    proc.wait_ready(WAIT_S)
    return proc


def tcp_peer_ports(pid: int) -> set[int]:
    """Remote ports of the TCP sockets process ``pid`` holds (/proc/PID/fd, /proc/net/tcp)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    ports = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if fields[9] in inodes:
                ports.add(int(fields[2].rsplit(":", 1)[1], 16))
    return ports


def verdict(sentinel) -> str:
    lines = [line for line in sentinel.log().splitlines()
             if re.match(r"vent (written|not needed|FAILED): ", line)]
    assert lines, sentinel.tail()
    return lines[-1]


def assert_vented(emulator, after: float) -> None:
    """Every one of the 16 setpoints written 0 after ``after`` and read back 0 over Modbus,
    every slot off."""
    conv = R.OFFSET_CONVENTION
    zeroed = {a for t, address, values in writes(emulator) if t > after
              for a, v in zip(range(address, address + len(values)), values) if v == 0}
    assert {R.setpoint_address(v, conv) for v in range(16)} <= zeroed
    with VtemClient(LOOPBACK, emulator.port, convention=conv) as client:
        offsets = [R.setpoint_offset(v) for v in range(16)]
        block = client.read_output_block(min(offsets), max(offsets) - min(offsets) + 1)
        assert all(block[o - min(offsets)] == 0 for o in offsets), block
        assert all(s.valve_state == R.STATE_OFF for s in client.read_status().values())


def assert_untouched(emulator, stand_in) -> None:
    """No write since the stand-in's READY, and its 100 mbar still set."""
    late = [w for w in writes(emulator) if w[0] > stand_in.t_ready]
    assert not late, late
    with VtemClient(LOOPBACK, emulator.port) as client:
        assert client.read_output_block(R.setpoint_offset(0), 2) == [100, 100]


def kill_and_check_the_vent(emulator, stand_in, sentinel) -> None:
    """SIGKILL the stand-in's process group (left unreaped: a zombie has ended too); the
    sentinel vents: nothing written between the stand-in's READY and the kill, every setpoint
    0 after it."""
    t_kill = time.monotonic()
    os.killpg(stand_in.pgid, signal.SIGKILL)
    assert sentinel.wait(WAIT_S) == 0, sentinel.tail()
    assert verdict(sentinel).startswith("vent written: VTEM at "), sentinel.tail()
    assert all(t > t_kill for t, _a, _v in writes(emulator) if t > stand_in.t_ready)
    assert_vented(emulator, t_kill)


def test_sentinel_vents_a_sigkilled_driver_and_never_connects_before(emulator, tmp_path):
    stand_in = start_stand_in(tmp_path, emulator, "kill")
    sentinel = start_sentinel(tmp_path, emulator, stand_in)
    try:
        ready = sentinel.log()
        assert "(pidfd, its process group)" in ready, ready
        # its imports are done, without numba, and it holds no connection to the terminal
        assert not llvm_mapped(sentinel.proc.pid)
        assert emulator.port not in tcp_peer_ports(sentinel.proc.pid)
        assert_untouched(emulator, stand_in)
        kill_and_check_the_vent(emulator, stand_in, sentinel)
        assert f"vtem_driver_node (pid {stand_in.proc.pid}) exited" in sentinel.log()
        assert stand_in.wait() == -signal.SIGKILL
    finally:
        sentinel.kill()
        stand_in.kill()


def test_sentinel_writes_nothing_when_the_driver_switched_off_itself(emulator, tmp_path):
    stand_in = start_stand_in(tmp_path, emulator, "clean")
    sentinel = start_sentinel(tmp_path, emulator, stand_in)
    try:
        assert stand_in.stop(signal.SIGTERM, WAIT_S) == 0
        assert vent.switched_off(str(stand_in.log_path))
        assert sentinel.wait(WAIT_S) == 0, sentinel.tail()
        assert verdict(sentinel).startswith("vent not needed: "), sentinel.tail()
        assert_untouched(emulator, stand_in)
    finally:
        sentinel.kill()
        stand_in.kill()


def test_sentinel_waits_for_every_process_of_the_drivers_group(emulator, tmp_path):
    """Under ``ros2 run`` the script's pid is the launcher and the node its child, in the
    launcher's process group: the launcher's death does not free the terminal."""
    launcher = start_stand_in(tmp_path, emulator, "launcher")
    sentinel = start_sentinel(tmp_path, emulator, launcher)
    try:
        os.kill(launcher.proc.pid, signal.SIGKILL)        # the launcher alone
        sentinel.wait_for_log(r"exited; waiting for the rest of its process group", WAIT_S)
        assert emulator.port not in tcp_peer_ports(sentinel.proc.pid)
        assert_untouched(emulator, launcher)
        kill_and_check_the_vent(emulator, launcher, sentinel)     # now the node too
    finally:
        sentinel.kill()
        launcher.kill()


def test_stopped_sentinel_gives_the_driver_grace_then_kills_and_vents(emulator, tmp_path):
    """SIGTERM (the script's stop, or its death through PR_SET_PDEATHSIG) does not end the
    sentinel while the driver lives: a driver that ignores its own SIGTERM past ``--grace-s``
    is SIGKILLed, and only then vented."""
    stand_in = start_stand_in(tmp_path, emulator, "stubborn")
    sentinel = start_sentinel(tmp_path, emulator, stand_in, "--grace-s", "1.0")
    try:
        os.killpg(stand_in.pgid, signal.SIGTERM)          # ignored
        sentinel.signal(signal.SIGTERM)
        sentinel.wait_for_log(r"SIGTERM: vtem_driver_node \(pid \d+\) gets 1 s", WAIT_S)
        assert sentinel.wait(WAIT_S) == 0, sentinel.tail()
        assert "still running 1 s after SIGTERM: SIGKILLed" in sentinel.log()
        assert verdict(sentinel).startswith("vent written: "), sentinel.tail()
        assert stand_in.wait() == -signal.SIGKILL
        assert_vented(emulator, stand_in.t_ready)
    finally:
        sentinel.kill()
        stand_in.kill()


def test_sentinel_stopped_alone_writes_nothing_and_leaves_the_driver_running(emulator,
                                                                             tmp_path):
    """A stop signal to the sentinel alone, its script (here: this test, SDR_PARENT_PID)
    alive and the driver running, is the sentinel being stopped, not the graph: it ends at
    once with 128 + the signal and no verdict, writes nothing and leaves the driver alone
    (the script then names it and stops the graph). Before, it gave the running driver
    ``--grace-s``, SIGKILLed it and vented, and the script named the driver."""
    stand_in = start_stand_in(tmp_path, emulator, "clean")
    env = dict(_env(), SDR_PARENT_PID=str(os.getpid()))
    sentinel = ros_harness.NodeProcess(
        [*SENTINEL, "--watch-pid", str(stand_in.proc.pid), "--driver-log",
         str(stand_in.log_path), "--host", LOOPBACK, "--port", str(emulator.port),
         "--exhaust-s", "0.05", "--grace-s", "1.0"],
        tmp_path / "vtem_sentinel.log", env, name="vtem_sentinel")
    try:
        sentinel.wait_ready(WAIT_S)
        assert "ends with the script" in sentinel.log(), sentinel.tail()
        sentinel.signal(signal.SIGTERM)
        assert sentinel.wait(WAIT_S) == 128 + signal.SIGTERM, sentinel.tail()
        log = sentinel.log()
        assert "SIGTERM: stopped while vtem_driver_node" in log, log
        assert not re.search(r"^vent (written|not needed|FAILED): ", log, re.M), log
        assert stand_in.proc.poll() is None          # the driver runs on
        assert_untouched(emulator, stand_in)
    finally:
        sentinel.kill()
        stand_in.kill()


def test_sentinel_ends_after_its_killed_parent_once_the_driver_switched_off(emulator,
                                                                             tmp_path):
    """The script SIGKILLed: the kernel's SIGTERM (SDR_PARENT_PID) reaches the sentinel, which
    waits for the driver (stopping on its own SIGTERM) and ends without writing."""
    stand_in = start_stand_in(tmp_path, emulator, "clean")
    log = tmp_path / "vtem_sentinel.log"
    script = (f'SDR_PARENT_PID=$$ "$0" -m soft_dosmc_ros.drivers.vtem.vent --watch-pid '
              f'{stand_in.proc.pid} --driver-log "{stand_in.log_path}" --host {LOOPBACK} '
              f'--port {emulator.port} >"{log}" 2>&1 & echo $!; wait')
    parent = subprocess.Popen(["bash", "-c", script, sys.executable], stdout=subprocess.PIPE,
                              text=True, env=_env(), cwd=str(ros_harness.REPO_ROOT),
                              start_new_session=True)
    pid = int(parent.stdout.readline())

    def text() -> str:
        return log.read_text() if log.exists() else ""

    try:
        ros_harness.wait_until(lambda: "READY vtem_sentinel" in text(), WAIT_S,
                               message="the sentinel READY")
        assert "ends with the script" in log.read_text()
        parent.kill()
        parent.wait(WAIT_S)
        ros_harness.wait_until(lambda: "SIGTERM: vtem_driver_node" in text(), WAIT_S,
                               message="the parent's death signal")
        assert stand_in.stop(signal.SIGTERM, WAIT_S) == 0
        ros_harness.wait_until(lambda: not os.path.exists(f"/proc/{pid}"), WAIT_S,
                               message="the sentinel gone")
        assert "vent not needed: " in log.read_text()
        assert_untouched(emulator, stand_in)
    finally:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        stand_in.kill()


def test_sentinel_without_pidfd_polls_and_says_so(emulator, tmp_path):
    stand_in = start_stand_in(tmp_path, emulator, "kill")
    no_pidfd = (sys.executable, "-c", "import os, runpy; del os.pidfd_open; runpy.run_module("
                "'soft_dosmc_ros.drivers.vtem.vent', run_name='__main__')")
    sentinel = start_sentinel(tmp_path, emulator, stand_in, command=no_pidfd)
    try:
        assert "(poll every 5 ms (no pidfd here), its process group)" in sentinel.log()
        kill_and_check_the_vent(emulator, stand_in, sentinel)    # the zombie's /proc state
    finally:
        sentinel.kill()
        stand_in.kill()


def test_sentinel_refuses_bad_settings_before_it_waits(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        vent.main(["--host", LOOPBACK, "--watch-pid", "1"])
    assert exit_.value.code == 2 and "--watch-pid needs --driver-log" in capsys.readouterr().err
    assert vent.main(["--host", LOOPBACK, "--watch-pid", "1", "--driver-log", "x",
                      "--exhaust-s", "-1"]) == 2
    assert "exhaust_s: expected a non-negative float, got -1.0" in capsys.readouterr().err
    assert vent.main(["--host", LOOPBACK, "--watch-pid", "1", "--driver-log", "x",
                      "--grace-s", "nan"]) == 2
    assert "--grace-s: expected a non-negative float, got nan" in capsys.readouterr().err
