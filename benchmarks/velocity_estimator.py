"""Print lag, noise gain and update time of the velocity estimators (never asserted).

    .venv/bin/python benchmarks/velocity_estimator.py

Lag: ``-arg(G) / omega`` of ``G = H / (j omega)`` (analytic, from the transfer function), and
the low-frequency lag verified on a velocity ramp (``q = a t^2 / 2``) as
``(qd_true - qd_est) / a`` after the transient. Noise gain: ``std(qd) / std(noise)`` for white
noise, analytic and from a seeded simulation. Update time: n = 6, regular / gap / rejected.
"""
from __future__ import annotations

import sys
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from soft_dosmc_ros.core.estimation import make_velocity_estimator  # noqa: E402

N_COORD = 6
NOISE_STD = 1e-3


def ramp_lag(est, duration: float = 4.0, accel: float = 0.5) -> tuple[float, float]:
    """Lag on a velocity ramp and steady error on a position ramp (both after ``duration``)."""
    dt = est.nominal_dt
    steps = int(round(duration / dt))
    state = est.initial_state(np.zeros(N_COORD))
    for k in range(1, steps + 1):
        t = k * dt
        qd, state = est.update(state, np.full(N_COORD, 0.5 * accel * t * t), dt)
    lag = float(np.mean(accel * steps * dt - qd)) / accel
    state = est.initial_state(np.zeros(N_COORD))
    for k in range(1, steps + 1):
        qd, state = est.update(state, np.full(N_COORD, 0.3 * k * dt), dt)
    return lag, float(np.max(np.abs(qd - 0.3)))


def simulated_noise_gain(est, samples: int = 20000, seed: int = 7) -> float:
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, NOISE_STD, size=(samples, N_COORD))
    state = est.initial_state(np.zeros(N_COORD))
    out = np.empty_like(noise)
    for k in range(samples):
        out[k], state = est.update(state, noise[k], est.nominal_dt)
    return float(np.std(out[1000:])) / NOISE_STD


def update_time(est, dt_factor: float = 1.0, q_value: float = 0.1, number: int = 20000) -> float:
    state = est.initial_state(np.zeros(N_COORD))
    q = np.full(N_COORD, q_value)
    dt = est.nominal_dt * dt_factor
    best = min(timeit.repeat(lambda: est.update(state, q, dt), number=number, repeat=5))
    return best / number * 1e6


def main() -> int:
    configs = [
        ("kalman (default)", dict(kind="kalman")),
        ("kalman, process_noise 10", dict(kind="kalman", process_noise=10.0)),
        ("savgol window 11 degree 2", dict(kind="savgol", window=11, degree=2)),
        ("savgol window 15 degree 2", dict(kind="savgol", window=15, degree=2)),
        ("savgol window 9 degree 1", dict(kind="savgol", window=9, degree=1)),
        ("kalman 500 Hz (dt 0.002)", dict(kind="kalman", nominal_dt=0.002)),
        ("savgol 500 Hz w 11 d 2", dict(kind="savgol", nominal_dt=0.002)),
    ]
    header = (f"{'estimator':28s} {'lag0':>8s} {'1Hz':>7s} {'2Hz':>7s} {'5Hz':>7s} "
              f"{'|G|2Hz':>7s} {'ramp lag':>9s} {'ramp err':>9s} {'noise':>7s} {'sim':>7s} "
              f"{'upd':>6s} {'gap':>6s} {'nan':>6s}")
    print(f"noise std {NOISE_STD}, n = {N_COORD}; lags in ms, noise gain in 1/s, times in us")
    print(header)
    for name, params in configs:
        params = dict(params)
        est = make_velocity_estimator(params.pop("kind"), **params)
        lags = [est.lag(f) * 1e3 for f in (0.0, 1.0, 2.0, 5.0)]
        g2 = abs(est.relative_response(2.0))
        lag_ramp, ramp_err = ramp_lag(est)
        print(f"{name:28s} {lags[0]:8.3f} {lags[1]:7.2f} {lags[2]:7.2f} {lags[3]:7.2f} "
              f"{g2:7.3f} {lag_ramp * 1e3:9.3f} {ramp_err:9.1e} {est.noise_gain():7.2f} "
              f"{simulated_noise_gain(est):7.2f} {update_time(est):6.2f} "
              f"{update_time(est, 2.0, number=5000):6.2f} "
              f"{update_time(est, q_value=float('nan')):6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
