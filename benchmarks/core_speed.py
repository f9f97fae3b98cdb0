"""Timings of the numerical core on the paper's arms: prints figures, asserts nothing.

    python benchmarks/core_speed.py [--repeat N] [--skip-sim]

Median and best wall time of many calls (``time.perf_counter``), single-threaded; on a
virtual machine whose host load varies, the best time shows what the code costs and the
median what the machine allowed. Figures:
- 2-segment extensible arm (6 coordinates, paper simulation): B + C qd + G, F(q, qd),
  a batch of 1000 states, one observer + DOSMC step including the model terms;
- IK of 2 segments from mocap frames plus the velocity update (experiment arm);
- B + C qd + G evaluated inside a numba loop: the compiled cost without the Python call;
- the experiment's plant substep (its 4-coordinate arm's accelerations, scratch allocated
  once as the integrator does) inside a numba loop;
- the 25 s two-segment paper simulation, closed loop with DOSMC, 1 kHz plant substeps
  (the scenario's 500 Hz chain), with the fused loop (engine "kernel", what
  ``run_closed_loop`` picks) and with the Python loop of stage objects, and the floor that
  the compiled model cost puts under it (five model evaluations per tick).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from soft_dosmc_ros.core.control.common import Reference  # noqa: E402
from soft_dosmc_ros.core.model import kernels as model_kernels  # noqa: E402
from soft_dosmc_ros.core.control.factory import make_gains, make_law  # noqa: E402
from soft_dosmc_ros.core.estimation.configuration import ConfigurationEstimator  # noqa: E402
from soft_dosmc_ros.core.observer import ObserverGains, SlidingModeObserver  # noqa: E402
from soft_dosmc_ros.core.simulation.closed_loop import run_closed_loop  # noqa: E402
from soft_dosmc_ros.core.simulation.mocap import MocapEmulator  # noqa: E402
from soft_dosmc_ros.core.simulation.scenario import load_scenario  # noqa: E402


def median_us(fn, repeat: int, per: int = 1) -> tuple[float, float]:
    """(median, best) of ``repeat`` calls, in microseconds (divided by ``per``)."""
    fn()
    samples = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    samples /= per
    return float(np.median(samples) * 1e6), float(samples.min() * 1e6)


@numba.njit
def _in_kernel_loop(params, q, qd, count):
    """``count`` evaluations of B, C qd, G from inside numba: the compiled cost alone."""
    n = q.shape[0]
    B = np.empty((n, n))
    Cqd = np.empty(n)
    G = np.empty(n)
    for _ in range(count):
        model_kernels.dynamics(params, q, qd, B, Cqd, G)
    return B[0, 0]


@numba.njit
def _plant_substep_loop(params, q, qd, tau, count):
    """``count`` plant accelerations with the scratch allocated once, as the plant's
    integrator evaluates them (``plant_kernels.advance``)."""
    qdd = np.empty(q.shape[0])
    work = model_kernels.model_work(q.shape[0])
    for _ in range(count):
        model_kernels.accelerations_in(params, q, qd, tau, qdd, work)
    return qdd[0]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeat", type=int, default=3000)
    parser.add_argument("--skip-sim", action="store_true")
    args = parser.parse_args(argv)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}, "
          f"numpy {np.__version__}")
    sim2 = load_scenario(ROOT / "config" / "paper_sim_2seg.yaml")
    arm = sim2.arm
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.0, 1.0, arm.n)
    qd = rng.normal(size=arm.n)
    rows = []
    rows.append(("B, C qd, G (6 coords)", median_us(lambda: arm.dynamics_batch(q, qd), args.repeat),
                 "<= 5 us"))
    rows.append(("F(q, qd) incl. B, C qd, G", median_us(lambda: arm.terms(q, qd).F, args.repeat),
                 "<= 6 us"))
    qb = rng.uniform(-1.0, 1.0, (1000, arm.n))
    qdb = rng.normal(size=(1000, arm.n))
    rows.append(("batch of 1000: B, C qd, G",
                 median_us(lambda: arm.dynamics_batch(qb, qdb), max(args.repeat // 100, 10)),
                 "<= 3000 us"))
    n = sim2.controlled.n
    observer = SlidingModeObserver(ObserverGains.from_mapping(sim2.observer, n))
    law = make_law("dosmc", make_gains("dosmc", sim2.gains_for("dosmc"), n),
                   sim2.controlled.actuation.saturate)
    ostate, lstate = observer.initial_state(n), law.initial_state(n)
    ref = Reference(*sim2.reference.at(1.0))

    def control_step():
        terms = sim2.controlled.terms(q, qd)
        obs, _ = observer.step(ostate, dt=0.002, qd=qd, F=terms.F, u=np.zeros(n))
        law.step(lstate, dt=0.002, q=q, qd=qd, reference=ref, terms=terms, d_hat=obs.d_hat)

    rows.append(("observer + DOSMC step incl. terms", median_us(control_step, args.repeat),
                 "<= 15 us"))
    # the two steps alone, on terms evaluated once (the share of the row above that is not
    # the model's)
    terms0 = sim2.controlled.terms(q, qd)
    u0 = np.zeros(n)
    d_hat0 = observer.step(ostate, dt=0.002, qd=qd, F=terms0.F, u=u0)[0].d_hat
    rows.append(("observer step alone (6 coords)",
                 median_us(lambda: observer.step(ostate, dt=0.002, qd=qd, F=terms0.F, u=u0),
                           args.repeat), "(share of the row above)"))
    rows.append(("DOSMC step alone (6 coords, box clip)",
                 median_us(lambda: law.step(lstate, dt=0.002, q=q, qd=qd, reference=ref,
                                            terms=terms0, d_hat=d_hat0), args.repeat),
                 "(share of the row above)"))
    exp = load_scenario(ROOT / "config" / "paper_experiment.yaml")
    mocap = MocapEmulator(exp.arm, {})
    est = ConfigurationEstimator(exp.arm, exp.velocity)
    frame = mocap.capture(0.0, np.array([0.1, -0.2, 0.25, 0.05]), None)
    state0 = est.update(est.initial_state(), 0.0, frame.poses)[1]
    rows.append(("IK (2 segments) + velocity update",
                 median_us(lambda: est.update(state0, 0.01, frame.poses), args.repeat),
                 "<= 10 us"))
    rows.append(("B, C qd, G inside a kernel loop (no Python call)",
                 median_us(lambda: _in_kernel_loop(arm.kernel_params, q, qd, 200),
                           max(args.repeat // 20, 20), per=200), "(the compiled cost)"))
    q4 = rng.uniform(-0.3, 0.3, exp.arm.n)
    qd4 = rng.normal(size=exp.arm.n)
    tau4 = rng.normal(size=exp.arm.n) * 0.01
    rows.append(("experiment plant substep (4 coords): accelerations inside a kernel loop",
                 median_us(lambda: _plant_substep_loop(exp.arm.kernel_params, q4, qd4, tau4, 200),
                           max(args.repeat // 20, 20), per=200), "(the compiled cost)"))
    print()
    print("| quantity | median | best | target |")
    print("|---|---|---|---|")
    for name, (median, best), target in rows:
        print(f"| {name} | {median:.1f} us | {best:.1f} us | {target} |")
    # The least the simulation can cost: every tick evaluates the model five times (two plant
    # substeps at 1 kHz, the controlled arm's terms, and the true and nominal terms of the
    # recorded disturbance), at the compiled cost above, with no Python in between.
    ticks = int(round(sim2.duration_s * sim2.rate_hz))
    best = {name: b for name, (_, b), _ in rows}
    best_eval = best["B, C qd, G inside a kernel loop (no Python call)"]
    floor_s = 5 * ticks * best_eval * 1e-6
    print(f"\nfloor of the 25 s simulation: {5 * ticks} model evaluations x {best_eval:.2f} us "
          f"(compiled, best) = {floor_s:.2f} s, at most {sim2.duration_s / floor_s:.0f}x real "
          f"time (the target 0.5 s needs <= {0.5e6 / (5 * ticks):.1f} us an evaluation)\n")
    if not args.skip_sim:
        for engine in ("kernel", "python"):
            run_closed_loop(sim2, "dosmc", duration_s=0.05, engine=engine)
            walls = []
            for _ in range(3 if engine == "kernel" else 1):
                t0 = time.perf_counter()
                run_closed_loop(sim2, "dosmc", engine=engine)
                walls.append(time.perf_counter() - t0)
            print(f"| paper_sim_2seg 25 s, DOSMC, 1 kHz plant, engine {engine} | "
                  f"{np.median(walls):.2f} s wall median, {sim2.duration_s / np.median(walls):.1f}x "
                  f"real time | {min(walls):.2f} s best of {len(walls)} | <= 0.5 s |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
