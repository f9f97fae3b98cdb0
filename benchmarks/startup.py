"""Start-up of the compiled core and of the node graph: prints figures, asserts nothing.

    python benchmarks/startup.py [--runs N] [--scenario FILE] [--skip-cold] [--skip-nodes]
                                 [--skip-graph] [--script PATH ...] [--duration S]

1. Cold compile of the whole core: ``soft-dosmc warmup`` (every scenario x controller, the
   Arm API) in a fresh process with an empty ``NUMBA_CACHE_DIR``, once with ``--jobs 1`` and
   once with the default two lanes side by side; then the same warm (a
   second process on that cache), the warm import of every core module alone, and the graph
   on that cache, which says whether the nodes still had to compile a kernel the warm-up
   did not reach (a kernel called from Python has other signatures than inside another).
2. One node at a time, warm (the default cache, warmed first with ``--if-needed``): time
   from the process start to its ``READY`` line (``chain_container``: its four), and its
   VmRSS then, ``--runs`` times each.
3. The whole graph by ``scripts/run_sim.sh`` (realtime, separate nodes and ``--container``;
   lockstep, separate nodes): time from the script's start to its ``all N nodes READY``
   line, then every node's VmRSS (``/proc/PID/status``) while the graph runs. The nodes run
   with ``NUMBA_DEBUG_CACHE=1``, so the count of ``[cache] data saved`` lines in their logs
   says how many kernels a node still had to compile after the warm-up (a gap in it).
   ``--script`` times other copies of run_sim.sh as well (e.g. an older, sequential one).
   When the script had to run its own warm-up first (the core changed since the last one),
   the run says so: its READY time then includes the compilation.

Targets (issue 11): compile under 60 s, a node READY within 2 s warm, the graph within 5 s.
On a shared machine the figures move with its load; the load average is printed with them.
"""
from __future__ import annotations

import argparse
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
CHAIN = ("reference_node", "pressure_node", "controller_node", "observer_node", "ik_node",
         "sim_plant_node")
READY_LINE = re.compile(r"all (\d+) nodes READY")
STARTED = re.compile(r"started (\w+) \(pid (\d+), log ([^)]+)\)")


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def base_env(**extra: str) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def vm(pid: int, key: str = "VmRSS") -> float:
    """MB of ``key`` in /proc/PID/status (nan when the process is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return float("nan")
    match = re.search(rf"^{key}:\s+(\d+) kB", text, re.M)
    return int(match.group(1)) / 1024.0 if match else float("nan")


def warmup(env: dict, *args: str) -> tuple[float, str]:
    t0 = time.perf_counter()
    out = subprocess.run([PY, "-m", "soft_dosmc_ros.cli.warmup", "--quiet", *args], env=env,
                         cwd=str(ROOT), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        print(f"  (warm-up exit status {out.returncode}: {out.stderr.strip()[-500:]})")
    return wall, out.stdout


def summary_lines(text: str) -> str:
    keep = [line for line in text.splitlines()
            if line.startswith(("lanes:", "kernels:", "never called", "compiling took",
                                "warmup took"))]
    return "\n".join("    " + line for line in keep)


def cold_and_warm() -> dict:
    figures = {}
    # one lane (one process compiles everything), then the default two lanes side by side,
    # each on an empty cache of its own, one after the other in this sitting
    with tempfile.TemporaryDirectory(prefix="sdr_startup_cache_1_") as cache:
        print(f"cold compile of the whole core, one lane (soft-dosmc warmup --jobs 1, empty "
              f"NUMBA_CACHE_DIR), {load()}")
        wall, out = warmup(base_env(NUMBA_CACHE_DIR=cache), "--jobs", "1")
        figures["cold_1"] = wall
        print(f"  {wall:.1f} s wall\n{summary_lines(out)}")
    with tempfile.TemporaryDirectory(prefix="sdr_startup_cache_") as cache:
        env = base_env(NUMBA_CACHE_DIR=cache)
        print(f"cold compile of the whole core, default lanes (soft-dosmc warmup, empty "
              f"NUMBA_CACHE_DIR), {load()}")
        wall, out = warmup(env)
        figures["cold"] = wall
        print(f"  {wall:.1f} s wall\n{summary_lines(out)}")
        wall, out = warmup(env)
        figures["warm"] = wall
        print(f"warm warm-up (second process, same cache): {wall:.1f} s wall\n{summary_lines(out)}")
        code = ("import time, pkgutil, importlib\nt = time.perf_counter()\n"
                "import soft_dosmc_ros.core as core\n"
                "for m in pkgutil.walk_packages(core.__path__, core.__name__ + '.'):\n"
                "    importlib.import_module(m.name)\n"
                "t1 = time.perf_counter()\n"
                "from soft_dosmc_ros.core.simulation.scenario import load_scenario\n"
                f"sc = load_scenario({str(ROOT / 'config' / 'paper_experiment.yaml')!r})\n"
                "import numpy as np\n"
                "sc.controlled.terms(np.zeros(sc.controlled.n), np.zeros(sc.controlled.n))\n"
                "t2 = time.perf_counter()\n"
                "print(f'{t1 - t:.3f} {t2 - t1:.3f}')\n")
        runs = []
        for _ in range(3):
            out = subprocess.run([PY, "-c", code], env=env, cwd=str(ROOT), capture_output=True,
                                 text=True)
            if out.returncode == 0:
                runs.append(tuple(map(float, out.stdout.split())))
        if runs:
            imp = statistics.median(r[0] for r in runs)
            first = statistics.median(r[1] for r in runs)
            figures["import"] = imp
            print(f"warm import of every core module: {imp:.2f} s (median of {len(runs)}); "
                  f"then the first model evaluation (loads its kernels): {first:.2f} s")
        # does the warm-up cover what the nodes run? the graph on the cache it alone filled
        for label, extra in (("separate nodes, lockstep", ["--lockstep"]),
                             ("--container, realtime", ["--container"])):
            run = graph(ROOT / "scripts" / "run_sim.sh", ROOT / "config" / "paper_experiment.yaml",
                        extra, 1.0, NUMBA_CACHE_DIR=cache)
            print(f"graph ({label}) on the cache the warm-up alone filled: kernels compiled by "
                  f"the nodes: {run['compiled'] or 'none'}, exit {run['status']}"
                  + (f"; the script ran a warm-up first: {run['warmup']}" if run["warmup"] else ""))
    return figures


def node_ready(node: str, scenario: Path, runs: int) -> list[tuple[float, float]]:
    """``[(seconds to READY, VmRSS MB)]`` of ``runs`` starts of one node, alone."""
    from soft_dosmc_ros.nodes import resolve_executable

    results = []
    for _ in range(runs):
        env = base_env(ROS_DOMAIN_ID=str(random.randint(150, 200)),
                       ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", RCUTILS_LOGGING_BUFFERED_STREAM="0")
        env.pop("ROS_LOCALHOST_ONLY", None)
        cmd = resolve_executable(node) + ["--ros-args", "--params-file", str(scenario)]
        with tempfile.TemporaryFile() as log:
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                    cwd=str(ROOT), start_new_session=True)
            ready = float("nan")
            deadline = t0 + 60.0
            while time.perf_counter() < deadline and proc.poll() is None:
                log.seek(0)
                text = log.read()
                if (text.count(b"READY ") >= 4 if node == "chain_container"
                        else f"READY {node}".encode() in text):
                    ready = time.perf_counter() - t0
                    break
                time.sleep(0.01)
            rss = vm(proc.pid)
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
        results.append((ready, rss))
    return results


def graph(script: Path, scenario: Path, args: list[str], duration: float,
          **env_extra: str) -> dict | None:
    """One run of ``script``: seconds to all READY, VmRSS of each node, kernels compiled."""
    logs = Path(tempfile.mkdtemp(prefix="sdr_startup_graph_"))
    env = base_env(NUMBA_DEBUG_CACHE="1", **env_extra)
    env.pop("ROS_DOMAIN_ID", None)          # lib.sh claims a free one
    cmd = ["bash", str(script), str(scenario), "--duration", f"{duration}", "--log-dir",
           str(logs), *args]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, cwd=str(ROOT), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    pids: dict[str, int] = {}
    ready_s = None
    warm = None
    rss: dict[str, float] = {}
    try:
        for line in proc.stderr:
            if "warmup took" in line or "warm-up failed" in line:
                warm = line.split("] ", 1)[-1].strip()
            started = STARTED.search(line)
            if started:
                pids[started.group(1)] = int(started.group(2))
            if ready_s is None and READY_LINE.search(line):
                ready_s = time.perf_counter() - t0
                time.sleep(0.5)                       # the nodes settle into their loops
                rss = {name: vm(pid) for name, pid in pids.items()}
        proc.wait(120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    compiled = {}
    for log in logs.glob("*.log"):
        if log.stem == "warmup":
            continue
        saved = log.read_text(errors="replace").count("[cache] data saved")
        if saved:
            compiled[log.stem] = saved
    return {"ready": ready_s, "rss": rss, "compiled": compiled, "status": proc.returncode,
            "logs": str(logs), "warmup": warm}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default=str(ROOT / "config" / "paper_experiment.yaml"))
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=2.0, help="graph run length, s")
    parser.add_argument("--skip-cold", action="store_true")
    parser.add_argument("--skip-nodes", action="store_true")
    parser.add_argument("--skip-graph", action="store_true")
    parser.add_argument("--script", action="append", default=[],
                        help="another run_sim.sh to time as well (repeatable)")
    args = parser.parse_args(argv)
    scenario = Path(args.scenario).resolve()
    sys.path.insert(0, str(ROOT))
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cpus, {load()}")

    if not args.skip_cold:
        cold_and_warm()

    wall, out = warmup(base_env(), "--if-needed", str(scenario))
    print(f"default cache warmed for {scenario.name} ({wall:.1f} s: "
          f"{'already done' if 'already done' in out else 'compiled'})")

    if not args.skip_nodes:
        print(f"\none node alone, warm: seconds from start to READY (VmRSS then), {load()}")
        for node in CHAIN + ("chain_container",):
            results = node_ready(node, scenario, args.runs)
            times = [r for r, _ in results]
            finite = [t for t in times if t == t]
            median = statistics.median(finite) if finite else float("nan")
            print(f"  {node:<16} median {median:5.2f} s  runs " + " ".join(f"{t:.2f}" for t in times)
                  + f"  VmRSS {statistics.median(m for _, m in results):.0f} MB")

    if not args.skip_graph:
        scripts = [ROOT / "scripts" / "run_sim.sh"] + [Path(s).resolve() for s in args.script]
        layouts = [("realtime, separate nodes", []), ("realtime, --container", ["--container"]),
                   ("lockstep, separate nodes", ["--lockstep"])]
        for script in scripts:
            for label, extra in layouts:
                print(f"\n{script} {scenario.name} {' '.join(extra)}: {label}, {load()}")
                readies = []
                for i in range(args.runs):
                    run = graph(script, scenario, extra, args.duration)
                    readies.append(run["ready"])
                    ready = f"{run['ready']:.2f} s" if run["ready"] is not None else "never"
                    print(f"  run {i + 1}: all READY after {ready}, exit {run['status']}"
                          + (f", kernels compiled by nodes: {run['compiled']}" if run["compiled"]
                             else ", no kernel compiled by the nodes")
                          + ("" if run["status"] == 0 else f" (logs {run['logs']})")
                          + (f"; the script ran a warm-up first: {run['warmup']}" if run["warmup"]
                             else ""))
                    if i == 0 and run["rss"]:
                        total = sum(v for v in run["rss"].values() if v == v)
                        print("    VmRSS " + ", ".join(f"{k} {v:.0f} MB" for k, v in run["rss"].items())
                              + f"; total {total:.0f} MB")
                finite = [r for r in readies if r is not None]
                if finite:
                    print(f"  median all-READY {statistics.median(finite):.2f} s of {len(finite)} runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
