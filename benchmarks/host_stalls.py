"""How long this machine takes the CPU away from a running process: prints figures, asserts
nothing.

    python benchmarks/host_stalls.py [--duration S] [--threshold-ms T]
                                     [--method busy|wakeup] [--log FILE]

``busy`` (default): a single thread reads ``time.perf_counter()`` in a tight loop and
records every gap between two consecutive reads longer than the threshold (default 2 ms).
Nothing in the loop allocates, sleeps or does I/O, so a gap is time the process was not
running: the kernel ran something else, or, on a virtual machine, the host did not run the
virtual CPU. No real-time figure of the node graph (``node_latency.py``) can have a tail
shorter than these stalls: a node that is not running cannot answer a mocap frame. It keeps
one core busy, so run it on a quiet machine, never beside the graph.

``wakeup``: for running *beside* a measurement (``node_latency.py --host-stalls``). One
thread per CPU, pinned to it and, where allowed, in ``SCHED_FIFO`` (priority 1: above every
ordinary process, so the graph cannot delay it), sleeps ``PERIOD_S`` (1 ms) and records every
wake-up later than the threshold. It costs about 2 % of a core per CPU (measured on this
2-core VM). An ordinary process cannot hold up a real-time thread, so a late wake-up is time
that CPU did not run at all (the host took the virtual CPU, or the kernel ran with
preemption off); without ``SCHED_FIFO`` (not permitted) it also counts waits behind local
processes, and the header says so. A stall is known to lie between two wake-ups, so its interval is that span, 1 ms
wider than the stall at most. ``--log`` writes one line ``start end cpu`` per stall (wall
clock, ``time.time()`` seconds) as it is found, after a ``#`` header line; SIGTERM or SIGINT
end the measurement early and still print the figures.
"""
from __future__ import annotations

import argparse
import os
import signal
import threading
import time
from typing import Callable, Optional

import numpy as np

#: sleep of the wakeup threads, s
PERIOD_S = 1e-3
#: SCHED_FIFO priority of the wakeup threads (the lowest: enough to preempt ordinary tasks)
FIFO_PRIORITY = 1


def measure(duration_s: float, threshold_s: float) -> np.ndarray:
    """Gaps (s) longer than ``threshold_s`` between consecutive clock reads, for ``duration_s``."""
    gaps = []
    clock = time.perf_counter
    last = clock()
    end = last + duration_s
    while last < end:
        now = clock()
        if now - last > threshold_s:
            gaps.append(now - last)
        last = now
    return np.array(gaps)


def _wake_loop(cpu: int, end: float, threshold_s: float, stop: threading.Event,
               found: Callable[[float, float, int, float], None], policy: list,
               go: threading.Event) -> None:
    try:
        os.sched_setaffinity(0, {cpu})         # 0 = this thread (Linux)
    except OSError:
        pass
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        policy.append((cpu, "SCHED_FIFO"))
    except (OSError, AttributeError):
        policy.append((cpu, "SCHED_OTHER (not permitted)"))
    go.wait()
    clock, sleep = time.monotonic, time.sleep
    offset = time.time() - clock()             # wall = monotonic + offset (no clock steps)
    limit = PERIOD_S + threshold_s
    last = clock()
    while last < end and not stop.is_set():
        sleep(PERIOD_S)
        now = clock()
        if now - last > limit:
            found(last + offset, now + offset, cpu, now - last - PERIOD_S)
        last = now


def watch_wakeups(duration_s: float, threshold_s: float, *,
                  on_stall: Optional[Callable[[float, float, int, float], None]] = None,
                  stop: Optional[threading.Event] = None,
                  on_start: Optional[Callable[[str], None]] = None) -> np.ndarray:
    """Stall lengths (s, wake-up lateness beyond ``PERIOD_S``) seen by one pinned thread per
    CPU for ``duration_s`` or until ``stop`` is set; ``on_stall(start, end, cpu, length)``
    is called for each (wall clock), ``on_start(policies)`` once every thread is set up."""
    stop = stop or threading.Event()
    lock = threading.Lock()
    lengths: list[float] = []

    def found(start: float, end: float, cpu: int, length: float) -> None:
        with lock:
            lengths.append(length)
            if on_stall is not None:
                on_stall(start, end, cpu, length)

    cpus = sorted(os.sched_getaffinity(0))
    policies: list[tuple[int, str]] = []
    go = threading.Event()
    end = time.monotonic() + duration_s
    threads = [threading.Thread(target=_wake_loop, daemon=True, name=f"wakeup-cpu{cpu}",
                                args=(cpu, end, threshold_s, stop, found, policies, go))
               for cpu in cpus]
    for thread in threads:
        thread.start()
    while len(policies) < len(threads) and any(t.is_alive() for t in threads):
        time.sleep(0.001)
    if on_start is not None:
        on_start(", ".join(f"cpu{c} {p}" for c, p in sorted(policies)))
    go.set()                                   # every thread set up: measure from here
    while any(t.is_alive() for t in threads):
        if stop.wait(0.1):
            break
    for thread in threads:
        thread.join()
    return np.array(lengths)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds to measure")
    parser.add_argument("--threshold-ms", type=float, default=2.0,
                        help="report gaps longer than this")
    parser.add_argument("--method", choices=("busy", "wakeup"), default="busy",
                        help="busy loop (quiet machine) or pinned real-time wake-ups (beside a "
                             "measurement)")
    parser.add_argument("--log", help="wakeup: write each stall as 'start end cpu' to this file")
    args = parser.parse_args(argv)
    if args.duration <= 0.0 or args.threshold_ms <= 0.0:
        parser.error("--duration and --threshold-ms must be positive")
    if args.log and args.method != "wakeup":
        parser.error("--log needs --method wakeup")
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          + (f"busy loop for {args.duration:g} s" if args.method == "busy" else
             f"{PERIOD_S * 1e3:g} ms wake-ups on every CPU for up to {args.duration:g} s")
          + f", gaps > {args.threshold_ms:g} ms", flush=True)
    started = time.monotonic()
    if args.method == "busy":
        gaps = measure(args.duration, args.threshold_ms * 1e-3) * 1e3
    else:
        stop = threading.Event()
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, lambda *_: stop.set())
        log = open(args.log, "w", buffering=1) if args.log else None

        def on_start(policies: str) -> None:
            line = (f"# wakeup {PERIOD_S * 1e3:g} ms, threshold {args.threshold_ms:g} ms, "
                    f"{policies}")
            print(line.lstrip("# "), flush=True)
            if log is not None:
                log.write(line + "\n")

        def on_stall(start: float, end: float, cpu: int, _length: float) -> None:
            if log is not None:
                log.write(f"{start:.6f} {end:.6f} {cpu}\n")

        try:
            gaps = watch_wakeups(args.duration, args.threshold_ms * 1e-3, on_stall=on_stall,
                                 stop=stop, on_start=on_start) * 1e3
        finally:
            if log is not None:
                log.close()
    measured_ms = (time.monotonic() - started) * 1e3
    lost = gaps.sum() if gaps.size else 0.0
    print("| figure | value |")
    print("|---|---|")
    print(f"| stalls longer than {args.threshold_ms:g} ms | {gaps.size} "
          f"({gaps.size / (measured_ms * 1e-3):.1f} per second) |")
    for bound in (10.0, 20.0, 50.0):
        print(f"| stalls longer than {bound:g} ms | {int(np.sum(gaps > bound))} |")
    print(f"| longest stall | {gaps.max() if gaps.size else 0.0:.1f} ms |")
    cpus = "" if args.method == "busy" else ", summed over the CPUs"
    print(f"| time lost in stalls{cpus} | {lost:.0f} ms of {measured_ms:.0f} ms "
          f"({lost / measured_ms * 100.0:.2f} %) |")
    # a 100 Hz loop misses a tick when a stall covers a whole period
    print(f"| stalls that would cover a whole 10 ms period | {int(np.sum(gaps >= 10.0))} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
