"""What a SIGKILLed recorder loses: prints figures, asserts nothing.

    python benchmarks/recorder_kill.py [--kills N] [--rate HZ] [--flush-period S] [--seed S]

Starts a real ``recorder_node`` (the installed executable, as ``ros2 run`` finds it) on a
private ROS_DOMAIN_ID, publishes a reliable numbered stream at ``--rate`` (default 100 Hz)
from this process, SIGKILLs the recorder at a random moment 1.5 to 4 s into the stream, and
opens the bag it left (``open_bag`` recovers an unclosed bag up to its last complete chunk).
The loss of one kill is (messages published before the kill - messages recovered) / rate;
the recovered ones must be a gap-free prefix of the stream. Repeated ``--kills`` times
(default 10), it prints each kill's loss and the best, median and worst. The recorder's
default flush period (0.25 s) bounds the loss, plus the executor's lag on a loaded host.
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "test"))

import ros_harness  # noqa: E402
from soft_dosmc_ros.bags import open_bag  # noqa: E402

TOPIC = "/recorder_kill/stream"


def recording(diagnostics) -> bool:
    """Whether one of these diagnostics of recorder_node counts messages on the stream."""
    for array in diagnostics:
        for status in array.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name.endswith("recorder_node") and int(values.get(f"{TOPIC}.messages",
                                                                        0)) > 0:
                return True
    return False


def one_kill(listener, env, logs: Path, index: int, args, rng: random.Random) -> dict:
    from std_msgs.msg import Float64MultiArray

    output = logs / f"bag_{index}"
    section = {"output": str(output), "topics": [TOPIC], "discover_period_s": 0.1}
    if args.flush_period is not None:
        section["flush_period_s"] = args.flush_period
    params = ros_harness.write_params(logs / f"rec_{index}.yaml",
                                      {"recorder_node": {"ros__parameters": {"recorder": section}}})
    cmd = ros_harness.node_command("recorder_node", params, (), env=env)
    with ros_harness.NodeProcess(cmd, logs / f"rec_{index}.log", env,
                                 name="recorder_node") as recorder:
        recorder.wait_ready(60.0)
        pub = listener.publisher(TOPIC, Float64MultiArray)   # reliable (CONTROL_QOS), reused
        # The killed recorder of the previous round still counts as a matched reader for a
        # while, so a subscription count proves nothing: publish fillers (-1) until this
        # recorder's own diagnostics say it records them, then start the numbered stream.
        since, deadline = listener.count("/diagnostics"), time.monotonic() + 30.0
        while not recording(listener.messages("/diagnostics")[since:]):
            if time.monotonic() > deadline:
                raise TimeoutError(f"recorder_node records nothing after 30 s: {recorder.tail()}")
            pub.publish(Float64MultiArray(data=[-1.0]))
            time.sleep(0.01)
        kill_at = rng.uniform(1.5, 4.0)
        start, i = time.monotonic(), 0
        while time.monotonic() - start < kill_at:
            pub.publish(Float64MultiArray(data=[float(i)] + [0.5] * 15))
            i += 1
            time.sleep(max(0.0, start + i / args.rate - time.monotonic()))
        recorder.signal(signal.SIGKILL)
        recorder.wait(10.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        bag = open_bag(output)
    with bag:
        got = [int(msg.data[0]) for _raw, msg in bag.decoded(TOPIC)
               if msg.data[0] >= 0] if TOPIC in bag.topics else []
    return {"kill_at_s": kill_at, "published": i, "recovered": len(got),
            "gap_free": got == list(range(len(got))),
            "lost_s": (i - len(got)) / args.rate}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--kills", type=int, default=10)
    parser.add_argument("--rate", type=float, default=100.0)
    parser.add_argument("--flush-period", type=float, default=None,
                        help="recorder.flush_period_s (default: the node's default)")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    if args.kills < 1 or args.rate <= 0:
        parser.error("--kills and --rate must be positive")
    domain = int(os.environ.get("ROS_DOMAIN_ID", random.randint(201, 230)))
    env = ros_harness.ros_environment(domain)
    os.environ.update({k: v for k, v in env.items() if k.startswith("ROS_")})
    logs = Path(tempfile.mkdtemp(prefix="recorder_kill."))
    rng = random.Random(args.seed)
    rows = []
    from diagnostic_msgs.msg import DiagnosticArray

    with ros_harness.Listener("recorder_kill_probe", domain_id=domain) as listener:
        listener.subscribe("/diagnostics", DiagnosticArray)
        for k in range(args.kills):
            rows.append(one_kill(listener, env, logs, k, args, rng))
            r = rows[-1]
            print(f"kill {k + 1}: at {r['kill_at_s']:.2f} s, {r['published']} published, "
                  f"{r['recovered']} recovered ({'gap-free' if r['gap_free'] else 'WITH GAPS'}), "
                  f"lost {r['lost_s']:.3f} s", flush=True)
    lost = np.array([r["lost_s"] for r in rows])
    flush = "default (0.25 s)" if args.flush_period is None else f"{args.flush_period:g} s"
    print(f"\n{args.kills} kills of recorder_node at {args.rate:g} Hz, flush period {flush}: "
          f"lost best {lost.min():.3f} s, median {np.median(lost):.3f} s, "
          f"worst {lost.max():.3f} s; every recovered bag gap-free: "
          f"{all(r['gap_free'] for r in rows)}  (bags and logs in {logs})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
