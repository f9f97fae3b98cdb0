"""``soft-dosmc warmup``: compile (or load from the cache) every numba kernel of the core.

    soft-dosmc warmup [SCENARIO ...] [--duration S] [--strict] [--quiet] [--if-needed]
                      [--top N] [--jobs N]

Runs a short representative workload in this process: every scenario (default: every
``config/*.yaml`` of the package) with every controller through ``run_closed_loop`` for
``--duration`` simulated seconds (0.05 s), with each of its engines (the fused kernel, and
the Python loop of stage objects that the nodes run), the ``Arm`` API (terms, batch dynamics,
kinematics, IK, Coriolis matrix, frames, energy) on each scenario's full, true and
controlled arm, and every kind of velocity estimator. The kernels compile on first use and
land in the on-disk cache (``soft_dosmc_ros.core.jit``), so that processes started
afterwards only load them. Then it prints what every kernel in ``jit.KERNELS`` did:
compiled here, loaded from the cache, cached only through its callers (linked into their
machine code), inlined into its callers (an ``inline=True`` helper has no machine code of
its own), or never called at all, which names the kernels the workload misses; and, when it
compiled anything, the ``--top`` kernels that took longest (``jit.CompileClock``). Exit
status 1 when a workload step failed, or with ``--strict`` when a kernel was never called;
0 otherwise.

Compiling is single-threaded, so with ``--jobs 2`` (the default on a machine with two or more
cores) the workload is split in two lanes that compile at the same time: this process takes
the dynamics and plant kernels that the fused loop links, then the rest of the ``Arm`` API,
the Python loop and the batch kernels; a second process the fused loop's kinematics, the
control laws and the velocity estimators (on terms of the model's types, not evaluated), and
then, once this process has cached the dynamics, the fused loop, which links all of them and
so loads them from the cache instead of compiling them a second time. The laws get the same
array types from the nodes, the fused loop and this warm-up (writable arrays), so each law
kernel compiles once. A final pass in this process then runs the whole workload once more
(loading everything, compiling whatever a lane missed) and writes the report; so the result
does not depend on how the lanes raced, only the wall time does.

Run it after installing or changing the core, before starting many processes at once
(``scripts/test.sh`` and ``scripts/main_job.sh`` do): otherwise each process compiles the
kernels it meets for itself, at the same time as the others.

A warm-up without failures records its scenarios in a marker beside the cache, named by a
fingerprint of the core's sources, numba, Python and the host (``jit.warm_marker``).
``--if-needed`` returns at once, without importing numba, when the marker already lists
every scenario asked for: the graph scripts run it before starting their nodes.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Callable, Sequence

EXIT_OK, EXIT_ERROR = 0, 1
PACKAGE = "soft_dosmc_ros"
DEFAULT_DURATION_S = 0.05


def default_scenarios() -> list[Path]:
    """``config/*.yaml`` of this package: beside the sources (a checkout, ``pip install -e``),
    else ``share/soft_dosmc_ros/config`` of an ament prefix or of this Python's prefix."""
    here = Path(__file__).resolve().parents[2] / "config"
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    candidates = [here] + [Path(p) / "share" / PACKAGE / "config" for p in (*prefixes, sys.prefix)]
    for folder in candidates:
        files = sorted(folder.glob("*.yaml"))
        if files:
            return files
    return []


def import_core() -> list[tuple[str, str]]:
    """Import every module of ``soft_dosmc_ros.core`` (each registers its kernels); returns
    ``(module, error)`` of those that failed to import."""
    import soft_dosmc_ros.core as core
    failures = []
    for info in pkgutil.walk_packages(core.__path__, prefix=core.__name__ + ".",
                                      onerror=lambda name: None):
        failures += _run_step(f"import {info.name}", lambda: importlib.import_module(info.name))
    return failures


def _arm_steps(label: str, arm) -> list[tuple[str, Callable[[], object]]]:
    """Calls of the Arm API at a few states (whatever of it this version has)."""
    import numpy as np

    rng = np.random.default_rng(0)
    n = arm.n
    q = 0.1 * rng.standard_normal(n)
    qd = 0.2 * rng.standard_normal(n)
    qb = 0.1 * rng.standard_normal((8, n))
    qdb = 0.2 * rng.standard_normal((8, n))
    tau = 0.01 * rng.standard_normal(n)
    steps: list[tuple[str, Callable[[], object]]] = []

    def add(name: str, call: Callable[[], object]) -> None:
        if hasattr(arm, name.split("(")[0]):
            steps.append((f"{label}.{name}", call))

    add("terms", lambda: arm.terms(q, qd).solve(tau))
    add("F", lambda: arm.F(q, qd))
    add("accelerations", lambda: arm.accelerations(q, qd, tau))
    add("forward_dynamics", lambda: arm.forward_dynamics(q, qd, tau))
    add("dynamics_batch", lambda: arm.dynamics_batch(qb, qdb))
    add("mass_matrix", lambda: arm.mass_matrix(q))
    add("gravity", lambda: arm.gravity(q))
    add("coriolis_matrix", lambda: arm.coriolis_matrix(q, qd))
    add("dynamics", lambda: arm.dynamics(q, qd))
    add("node_kinematics", lambda: arm.node_kinematics(q, qd))
    add("energy", lambda: arm.energy(q, qd))
    add("gravitational_energy", lambda: arm.gravitational_energy(qb))
    add("forward_kinematics", lambda: arm.forward_kinematics(q))
    add("forward_kinematics(batch)", lambda: arm.forward_kinematics(qb))
    add("frames", lambda: arm.frames(q, np.linspace(0.0, 1.0, 5)))
    add("backbone_points", lambda: arm.backbone_points(q))

    def ik(iterations: int, with_prev: bool):
        T = arm.forward_kinematics(q)
        return arm.inverse_kinematics(T, iterations=iterations, q_prev=q if with_prev else None)

    add("inverse_kinematics", lambda: ik(1, False))
    add("inverse_kinematics(q_prev, 3 iterations)", lambda: ik(3, True))

    def mocap_round_trip():
        T = arm.forward_kinematics(q)
        return arm.tip_frames_from_mocap(arm.mocap_from_tip_frames(T))

    add("tip_frames_from_mocap", mocap_round_trip)
    if hasattr(arm, "actuation"):
        steps.append((f"{label}.actuation.saturate", lambda: arm.actuation.saturate(tau)))
    return steps


def workload(scenario_files: Sequence[Path], duration_s: float):
    """``(label, call)`` of every warm-up step, in order."""
    from ..core.simulation import closed_loop
    from ..core.simulation.closed_loop import run_closed_loop
    from ..core.simulation.scenario import CONTROLLERS, load_scenario

    # Both engines of the closed loop: the fused kernel (offline runs) and the Python loop of
    # stage objects, which is what the nodes run, one stage per process; a kernel called from
    # Python gets other signatures than inside the fused one (a bool is no literal, arrays
    # the stages hand on are read-only), which the nodes would otherwise compile themselves.
    engines = list(getattr(closed_loop, "ENGINES", ()) or [None])
    engines = [e for e in engines if e != "auto"] or [None]
    steps: list[tuple[str, Callable[[], object]]] = []
    for path in scenario_files:
        name = Path(path).stem
        holder: dict = {}

        def load(path=path, holder=holder):
            holder["scenario"] = load_scenario(path)

        steps.append((f"{name}: load", load))
        steps.append((f"{name}: {FUSED_DYNAMICS}",
                      lambda holder=holder: _fused_dynamics(holder["scenario"])))
        steps.append((f"{name}: {FUSED_KINEMATICS}",
                      lambda holder=holder: _fused_kinematics(holder["scenario"])))
        for i, controller in enumerate(CONTROLLERS):
            for engine in engines:
                def run(controller=controller, holder=holder, record=(i == 0), engine=engine):
                    extra = {"engine": engine} if engine else {}
                    return run_closed_loop(holder["scenario"], controller, duration_s=duration_s,
                                           record_frames=record, **extra)
                steps.append((f"{name}: run_closed_loop {controller}"
                              + (f" ({engine})" if engine else ""), run))

            def node_inputs(controller=controller, holder=holder):
                return _law_with_message_arrays(holder["scenario"], controller)
            steps.append((f"{name}: {controller} on message arrays", node_inputs))

        def arm_api(name=name, holder=holder):
            sc = holder["scenario"]
            arms = [("arm", sc.arm), ("controlled", sc.controlled)]
            true_arm = getattr(sc, "true_arm", None)
            if callable(true_arm):
                arms.append(("true_arm", true_arm()))
            failures = []
            for label, arm in arms:
                for step, call in _arm_steps(f"{name}: {label}", arm):
                    failures += _run_step(step, call)
            if failures:
                raise _StepFailures(failures)

        steps.append((f"{name}: Arm API", arm_api))
    steps.append(("velocity estimators", _velocity_estimators))
    if scenario_files:
        first = Path(scenario_files[0])
        steps.append(("parallel batch kernels", lambda: _parallel_batches(first)))
    return steps


#: labels of the two steps that compile the model and plant kernels the fused loop links
FUSED_DYNAMICS = "the fused loop's dynamics and plant"
FUSED_KINEMATICS = "the fused loop's kinematics"


def _fused_dynamics(scenario) -> None:
    """The dynamics kernels the fused loop (``run_ticks``) links, with the types it calls
    them with: the controlled arm's terms (the hot chain walk), the true arm's accelerations
    and a plant substep. With ``--jobs 2`` lane 0 runs this first, lane 1
    :func:`_fused_kinematics` and the laws, and then lane 1 compiles the fused loop, which
    loads all of them from the cache instead of compiling them a second time."""
    import numpy as np

    from ..core.simulation.closed_loop import make_plant

    for arm in (scenario.controlled, scenario.arm):
        q = np.full(arm.n, 0.05)
        qd = np.full(arm.n, 0.1)
        arm.terms(q, qd).solve(np.zeros(arm.n))
        arm.accelerations(q, qd, np.zeros(arm.n))
    plant = make_plant(scenario)
    state = plant.initial_state(scenario.plant.initial_q)
    plant.accelerations(0.0, state.q, state.qd, state.p_actual)
    plant.advance(state, np.zeros(plant.m), 2.0 * plant.internal_dt, np.random.default_rng(0))


def _fused_kinematics(scenario) -> None:
    """The kinematics kernels the fused loop links (see :func:`_fused_dynamics`): the true
    arm's tip frames and the motion capture's IK."""
    import numpy as np

    arm = scenario.arm
    q = np.full(arm.n, 0.05)
    T = arm.forward_kinematics(q)
    poses = arm.mocap_from_tip_frames(T)
    arm.inverse_kinematics_from_mocap(poses, iterations=1, q_prev=q)
    arm.inverse_kinematics_from_mocap(poses, iterations=1)


def _parallel_batches(scenario_file: Path) -> None:
    """``Arm.terms_batch`` and ``dynamics_batch`` from 32 states on, where they run the
    ``prange`` kernels (slow to compile; the sweeps and fits call them). The kernels' types do
    not depend on the arm, so the first scenario's arm warms them for every arm."""
    import numpy as np

    from ..core.model import load_arm

    arm = load_arm(scenario_file)
    rng = np.random.default_rng(1)
    q = 0.1 * rng.standard_normal((40, arm.n))
    qd = 0.1 * rng.standard_normal((40, arm.n))
    arm.terms_batch(q, qd)
    arm.dynamics_batch(q, qd)


#: lane of a workload step when it is split in two (``--jobs 2``): 0 = the model and the
#: Python loop (this process), 1 = the fused loop's kinematics, laws, estimators and the
#: fused loop itself (a second process).
#: A label ending in one of these goes to lane 1; loading a scenario goes to both.
_LANE_1_ENDINGS = ("on message arrays", "velocity estimators", FUSED_KINEMATICS, "(kernel)")


def lane_steps(steps, lane: int):
    """The steps of ``lane`` (0 or 1) in the order that lane runs them: its scenario loads
    where they were, then lane 0 runs the fused loop's dynamics, then every ``Arm API`` step,
    then the rest (the Python loops, the batch kernels); lane 1 the fused loop's kinematics,
    the laws and estimators before the fused loops (whose other callees lane 0 has then
    compiled)."""
    def is_load(label):
        return label.endswith(": load")

    def lane_of(label):
        return 1 if label.endswith(_LANE_1_ENDINGS) else 0

    def rank(label):
        if lane == 0:
            return 0 if label.endswith(FUSED_DYNAMICS) else (1 if label.endswith("Arm API") else 2)
        return 1 if label.endswith("(kernel)") else 0

    mine = [(i, label, call) for i, (label, call) in enumerate(steps)
            if not is_load(label) and lane_of(label) == lane]
    loads = [(label, call) for label, call in steps if is_load(label)]
    ordered = sorted(mine, key=lambda item: (rank(item[1]), item[0]))
    return loads + [(label, call) for _i, label, call in ordered]


def _law_with_message_arrays(scenario, controller: str) -> None:
    """One observer and law step on fresh, writable arrays, as controller_node and
    observer_node pass them (arrays copied out of messages). numba compiles another version
    of a kernel for read-only arrays, and the closed loop hands on the observer's read-only
    state, so without this step a node would compile on its first tick."""
    import numpy as np

    from ..core.control.common import Reference
    from ..core.simulation.closed_loop import ControlStack

    from ..core.model import ModelTerms

    stack = ControlStack(scenario, controller)
    n = stack.model.n
    q, qd = np.full(n, 0.01), np.zeros(n)
    # terms of the same types as Arm.terms returns (fresh C-contiguous float64 arrays), not
    # evaluated: this step warms the observer and the law, and leaves the model kernels to
    # the other lane (--jobs 2) instead of compiling them a second time beside it
    terms = ModelTerms(B=np.eye(n), Cqd=np.zeros(n), G=np.zeros(n), Kq=np.zeros(n),
                       Dqd=np.zeros(n), F=np.zeros(n))
    obs, _ = stack.observer.step(stack.obs_state, dt=scenario.dt, qd=qd.copy(),
                                 F=terms.F, u=np.zeros(n))
    reference = Reference(np.zeros(n), np.zeros(n), np.zeros(n))
    stack.law.step(stack.law_state, dt=scenario.dt, q=q.copy(), qd=qd.copy(),
                   reference=reference, terms=terms, d_hat=np.array(obs.d_hat))


def _velocity_estimators() -> None:
    """Every kind of velocity estimator, on regular ticks and across a gap (a lost frame)."""
    import numpy as np

    from ..core.estimation.velocity import make_velocity_estimator

    failures = []
    for kind in ("savgol", "kalman"):
        def run(kind=kind):
            est = make_velocity_estimator(kind)
            q = np.zeros(4)
            state = est.initial_state(q)
            for k, dt in enumerate((0.01, 0.01, 0.02, 0.01) * 4):
                q = q + 0.001 * (k + 1)
                _qd, state = est.update(state, q, dt)
        failures += _run_step(f"velocity {kind}", run)
    if failures:
        raise _StepFailures(failures)


class _StepFailures(Exception):
    def __init__(self, failures):
        super().__init__(f"{len(failures)} steps failed")
        self.failures = failures


def _run_step(label: str, call: Callable[[], object]) -> list[tuple[str, str]]:
    try:
        call()
    except _StepFailures as many:
        return many.failures
    except Exception as err:  # noqa: BLE001 - reported, the warm-up goes on
        where = traceback.extract_tb(err.__traceback__)[-1]
        return [(label, f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''} "
                        f"({Path(where.filename).name}:{where.lineno})")]
    return []


def scenario_key(path: Path) -> str:
    """Marker key of a scenario: its contents, wherever the file lives."""
    import hashlib
    return "scenario:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def default_jobs() -> int:
    """Lanes of a warm-up: 2 when this process may run on two or more cores, else 1."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return 2 if cores >= 2 else 1


def _start_lane(files: Sequence[Path], duration_s: float) -> subprocess.Popen:
    """Lane 1 in a second process, importing this very copy of the package (the cache key
    includes the kernels' file paths)."""
    import soft_dosmc_ros
    root = str(Path(soft_dosmc_ros.__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-m", f"{PACKAGE}.cli.warmup", "--lane", "1", "--quiet",
           "--duration", repr(duration_s), *map(str, files)]
    return subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _release(child: subprocess.Popen) -> None:
    """Tell lane 1 that lane 0's kernels are in the cache (EOF on its stdin)."""
    if child.stdin is None:
        return
    try:
        child.stdin.close()
    except OSError:                 # it ended already
        pass
    child.stdin = None              # communicate() must not flush it again


def _lane_report(child: subprocess.Popen) -> tuple[dict[str, float], str | None]:
    """Wait for lane 1; its compile seconds per kernel, or why there are none."""
    output, _ = child.communicate()
    for line in reversed(output.splitlines()):
        if line.startswith(LANE_REPORT):
            return json.loads(line[len(LANE_REPORT):]), None
    tail = output.strip().splitlines()[-1:] or ["no output"]
    return {}, f"status {child.returncode}: {tail[0]}"


#: prefix of the last line a lane process prints: JSON of its compile seconds per kernel
LANE_REPORT = "warmup lane compiled: "


def _run_lane(files: Sequence[Path], duration_s: float, lane: int) -> int:
    """Body of ``--lane K``: run that lane's steps, print :data:`LANE_REPORT`; no marker and
    no report (the process that started it runs the final pass)."""
    from ..core import jit
    clock = jit.CompileClock().__enter__()
    import_core()
    steps: list = []
    _run_step("building the workload", lambda: steps.extend(workload(files, duration_s)))
    waited = False
    for label, call in lane_steps(steps, lane):
        if label.endswith("(kernel)") and not waited:
            # the fused loop links the dynamics and plant kernels that lane 0 compiles first:
            # wait until they are cached (EOF on stdin) and load them rather than compiling
            # them a second time beside it
            waited = True
            sys.stdin.readline()
        _run_step(label, call)
    clock.__exit__(None, None, None)
    print(LANE_REPORT + json.dumps(clock.seconds), flush=True)
    return EXIT_OK


def warmup_command(scenarios: Sequence[str] | None = None, *,
                   duration_s: float = DEFAULT_DURATION_S, strict: bool = False,
                   quiet: bool = False, if_needed: bool = False, top: int = 8,
                   jobs: int | None = None, lane: int | None = None) -> int:
    t0 = time.perf_counter()
    files = [Path(s) for s in scenarios] if scenarios else default_scenarios()
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        print(f"error: no such scenario file: {', '.join(missing)}", file=sys.stderr)
        return EXIT_ERROR
    if lane is not None:
        return _run_lane(files, duration_s, lane)
    from ..core import jit              # no numba yet
    keys = [scenario_key(f) for f in files]
    if if_needed and jit.warm_marker() is not None and set(keys) <= jit.warmed_keys():
        print(f"warmup: already done for these sources ({jit.warm_marker()})")
        return EXIT_OK
    jobs = default_jobs() if jobs is None else jobs
    child = _start_lane(files, duration_s) if jobs >= 2 and files else None
    clock = jit.CompileClock().__enter__()
    import_failures = import_core()
    t_import = time.perf_counter() - t0
    if not files:
        print("warning: no scenario files found (config/*.yaml); warming the kernels that "
              "importing the core reaches only", file=sys.stderr)
    print(f"warmup: {jit.describe_cache()}")
    failures: list[tuple[str, str]] = list(import_failures)
    steps: list = []
    failures += _run_step("building the workload",
                          lambda: steps.extend(workload(files, duration_s)))
    lane_seconds: dict[str, float] = {}
    if child is not None:
        # lane 0 here while lane 1 runs beside it; their failures are the final pass's too
        try:
            mine = lane_steps(steps, 0)
            last_model = max((i for i, (label, _) in enumerate(mine)
                              if label.endswith(FUSED_DYNAMICS)), default=-1)
            for i, (label, call) in enumerate(mine):
                _run_step(label, call)
                if i == last_model:
                    _release(child)          # the model is cached: lane 1 may link it now
            _release(child)
            t_lane0 = time.perf_counter() - t0
            lane_seconds, lane_error = _lane_report(child)
        finally:
            if child.poll() is None:         # interrupted here: never leave the lane running
                child.kill()
                child.wait()
        print(f"lanes: 2 processes compiled side by side ({t_lane0:.1f} s here, "
              f"{time.perf_counter() - t0:.1f} s until both ended"
              + (f"; the second lane failed ({lane_error}), this pass compiles its part"
                 if lane_error else "") + "); final pass:")
    for label, call in steps:
        t_step = time.perf_counter()
        failed = _run_step(label, call)
        failures += failed
        if not quiet:
            print(f"  {label}: {time.perf_counter() - t_step:.2f} s"
                  + (f" ({len(failed)} failed)" if failed else ""), flush=True)
    wall = time.perf_counter() - t0
    clock.__exit__(None, None, None)

    states = jit.kernel_states()
    by_status: dict[str, list] = {"compiled": [], "loaded": [], "cached": [], "inlined": [],
                                  "unused": []}
    for state in states:
        by_status[state.status].append(state)
    not_nopython = [s.name for s in states if s.signatures != s.nopython]
    ready = len(states) - len(by_status["unused"])
    print(f"kernels: {ready} of {len(states)} ready: {len(by_status['compiled'])} compiled now, "
          f"{len(by_status['loaded'])} loaded from the cache, {len(by_status['cached'])} cached "
          f"only inside their callers, {len(by_status['inlined'])} inlined into their callers")
    if by_status["unused"]:
        print(f"never called by the warm-up ({len(by_status['unused'])}): "
              + ", ".join(s.name for s in by_status["unused"]))
    if not_nopython:
        print(f"not in nopython mode: {', '.join(not_nopython)}")
    seconds = dict(clock.seconds)
    for name, sec in lane_seconds.items():
        seconds[name] = seconds.get(name, 0.0) + sec
    if seconds:
        slow = sorted(seconds.items(), key=lambda item: -item[1])
        print(f"compiling took {sum(seconds.values()):.1f} s"
              + (" of both lanes together" if lane_seconds else "")
              + "; slowest (s, without the kernels compiled inside them): "
              + ", ".join(f"{name.removeprefix('soft_dosmc_ros.core.')} {sec:.1f}"
                          for name, sec in slow[:top]))
    for label, message in failures:
        print(f"failed: {label}: {message}", file=sys.stderr)
    print(f"warmup took {wall:.1f} s ({t_import:.1f} s importing the core; "
          f"{len(files)} scenarios x {_n_controllers()} controllers, {duration_s:g} s each; "
          f"{2 if child is not None else 1} lane{'s' if child is not None else ''}"
          f"{'; ' + str(len(failures)) + ' steps failed' if failures else ''})")
    if failures or not_nopython:
        return EXIT_ERROR
    jit.mark_warm(keys)
    if strict and by_status["unused"]:
        return EXIT_ERROR
    return EXIT_OK


def _n_controllers() -> str:
    try:
        from ..core.simulation.scenario import CONTROLLERS
    except Exception:  # noqa: BLE001 - already reported as a failed step
        return "?"
    return str(len(CONTROLLERS))


def add_parser(sub) -> None:
    wp = sub.add_parser("warmup", help="compile (or load from the cache) every numba kernel of "
                                       "the core")
    wp.add_argument("scenarios", nargs="*", help="scenario files (default: config/*.yaml)")
    wp.add_argument("--duration", type=float, default=DEFAULT_DURATION_S,
                    help=f"simulated seconds per scenario and controller ({DEFAULT_DURATION_S})")
    wp.add_argument("--strict", action="store_true",
                    help="exit 1 when a kernel was never called by the workload")
    wp.add_argument("--quiet", action="store_true", help="no line per step")
    wp.add_argument("--top", type=int, default=8,
                    help="name this many of the slowest kernels to compile (8)")
    wp.add_argument("--if-needed", action="store_true", dest="if_needed",
                    help="do nothing when a warm-up of these sources and scenarios already ran")
    wp.add_argument("--jobs", type=int, default=None, choices=(1, 2),
                    help="compile in 1 or 2 processes side by side (default: 2 on a machine "
                         "with two or more cores)")
    wp.add_argument("--lane", type=int, default=None, choices=(0, 1), help=argparse.SUPPRESS)
    wp.set_defaults(handler=lambda a: warmup_command(a.scenarios, duration_s=a.duration,
                                                     strict=a.strict, quiet=a.quiet,
                                                     if_needed=a.if_needed, top=a.top,
                                                     jobs=a.jobs, lane=a.lane))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="soft-dosmc warmup", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["warmup", *(sys.argv[1:] if argv is None else argv)])
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
