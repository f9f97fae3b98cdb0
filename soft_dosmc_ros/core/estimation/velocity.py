"""Velocity estimation from sampled configuration measurements.

The configuration ``q`` (shape ``(n,)``) arrives from motion capture + inverse kinematics at a
nominal period ``nominal_dt`` (100 Hz, sometimes up to 500 Hz) with white noise of a few 1e-3
and occasional dropped frames. Two estimators share one interface (explicit state, the time
step as an argument, vectorised over coordinates)::

    est = make_velocity_estimator("kalman", nominal_dt=0.01, noise_std=1e-3)
    state = est.initial_state(q0)
    qd, state = est.update(state, q, dt)     # dt: time since the previous call, s

``SavitzkyGolayVelocity`` (``kind: "savgol"``)
    Causal Savitzky-Golay derivative: least-squares polynomial of degree ``degree`` over the
    last ``window`` samples, differentiated at the newest one. The weights are precomputed for
    a uniform spacing; the spacing used is the mean interval of the samples in the window, so a
    steady rate other than the nominal one is exact too. **Dropped frame:** when an interval
    differs from the previous one by more than ``dt_tolerance`` (relative), the weights are
    recomputed by least squares on the actual sample times for as long as the irregular
    interval is inside the window (``window - 1`` updates, a few tenths of a us more each),
    so the estimate stays exact on polynomials of degree <= ``degree`` across gaps.

``KalmanVelocity`` (``kind: "kalman"``, the recommended default)
    Steady-state Kalman filter per coordinate with a white-jerk (constant-acceleration) model,
    state ``(position, velocity, acceleration)``, measurement noise std ``noise_std`` and jerk
    power spectral density ``process_noise`` (units of q^2/s^5). The gain is the solution of
    the discrete Riccati equation (``scipy.linalg.solve_discrete_are``) for ``nominal_dt``.
    The prediction always uses the actual ``dt``. **dt changes:** when ``dt`` differs from
    ``nominal_dt`` by more than ``dt_tolerance`` (relative; a dropped frame gives ``2 dt``), the
    gain of that update is the exact one-step Kalman gain obtained by propagating the
    steady-state posterior covariance over ``dt`` (exact for the first sample after a gap when
    the filter was in steady state; afterwards the steady gain is used again, a documented
    approximation that remains stable and only under-weights the next few samples). Within the
    tolerance the steady gain is used with the exact prediction. Run the filter with
    ``nominal_dt`` equal to the real mocap period (0.002 s at 500 Hz): a permanent rate
    mismatch takes the slower gap path on every sample and a gain tuned for another rate.

Why the Kalman filter is the default: at equal noise gain its frequency response is practically
that of the degree-2 Savitzky-Golay filter (both are exact on parabolas, so both have zero lag
at low frequency), but it (i) bridges dropped frames by prediction with a gain that accounts for
the gap, at no extra cost on regular samples, (ii) costs the same whatever the smoothing, while
the Savitzky-Golay window must grow to smooth more, (iii) is tuned by physical quantities (the
measured noise std and the expected jerk), and (iv) also yields an acceleration estimate
(``state.x[2]``). A degree-1 Savitzky-Golay filter is the alternative when a flat amplitude
response matters more than delay: it is a pure delay of ``(window - 1) dt / 2``.

Non-finite measurement: if any element of ``q`` is NaN or infinite the sample is rejected as a
whole; the estimate is **not** changed and the last estimate is returned; the returned state
has ``valid = False`` and ``rejected`` incremented, and it accumulates ``dt`` so the next valid
sample is processed with the full elapsed time (exactly like a dropped frame). The caller never
receives NaN. A non-finite or non-positive ``dt`` raises ``ValueError`` naming ``dt``; a ``q``
of the wrong shape raises ``DimensionError`` naming ``q``.

Measured figures (``benchmarks/velocity_estimator.py``; 100 Hz, noise std 1e-3, defaults;
"lag" is the time shift ``-arg(G)/omega`` of ``G = H / (j omega)``, the estimator's response
relative to an ideal differentiator; the low-frequency lag equals the group delay at 0 and is
verified on a velocity ramp (a parabola in ``q``), as ``(qd_true - qd_est) / qdd``; the noise
gain is ``std(qd) / std(q noise)`` for white noise, analytic from the filter and checked with
a seeded simulation; lags in ms at 0 / 1 / 2 / 5 Hz; update time for ``n = 6``, best of 5,
one numba kernel call per update, on the shared 2-core development host under load):

=============================  ======  ======  ======  ======  ==========  =======  =======
estimator (100 Hz)             0 Hz    1 Hz    2 Hz    5 Hz    noise gain  update   gap
=============================  ======  ======  ======  ======  ==========  =======  =======
kalman, defaults (qc = 100)    0.0     0.9     3.2     14.9    35.0 /s     3.5 us   3.6 us
kalman, process_noise 10       0.0     2.9     10.0    35.7    20.3 /s     3.5 us   3.6 us
savgol, window 11, degree 2    0.0     1.4     4.9     16.7    35.4 /s     5.3 us   6.0 us
savgol, window 15, degree 2    0.0     3.7     11.6    31.4    22.6 /s     5.5 us   6.0 us
savgol, window 9, degree 1     40      40      40      40      12.9 /s     5.4 us   5.9 us
=============================  ======  ======  ======  ======  ==========  =======  =======

The ramp check reproduces the low-frequency lag to < 1e-3 ms (0 and 40 ms); the simulated noise
gain (20 000 samples, seed 7) is within 0.5 % of the analytic one; a rejected (NaN) sample
costs about as much as an accepted one (the finiteness test is inside the kernel; host
shared with other jobs: +-30 %). The degree-2 filters pay for their zero low-frequency lag with amplitude peaking:
|G| = 1.03 at 1 Hz, 1.11 at 2 Hz and 1.5 at 5 Hz for the default Kalman filter. At 500 Hz the
Kalman filter with the same physical tuning (``nominal_dt = 0.002``) has noise gain 25 /s and
0.5 ms lag at 1 Hz, whereas the Savitzky-Golay window, counted in samples, must be retuned
(window 11 at 500 Hz: 177 /s).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ..errors import ConfigError, DimensionError
from ..params import ParamSpec, parse_params
from . import velocity_kernels as _vk
from .velocity_kernels import kalman_gap_gain, kalman_update, savgol_update, savgol_weights_into

__all__ = [
    "PARAMS",
    "KIND_CHOICES",
    "SavGolState",
    "KalmanState",
    "VelocityEstimator",
    "SavitzkyGolayVelocity",
    "KalmanVelocity",
    "make_velocity_estimator",
    "savgol_weights",
]

KIND_CHOICES = ("kalman", "savgol")

PARAMS = (
    ParamSpec("kind", "str", "kalman", "velocity estimator: 'kalman' (steady-state Kalman filter, "
              "white-jerk model; recommended) or 'savgol' (causal Savitzky-Golay derivative)",
              choices=KIND_CHOICES),
    ParamSpec("nominal_dt", "float", 0.01, "nominal sample period of q, s (mocap period)",
              positive=True, high=1.0),
    ParamSpec("dt_tolerance", "float", 0.2, "relative change of dt above which a sample is "
              "treated as irregular (dropped frame): exact weights / gap gain",
              positive=True, high=1.0),
    ParamSpec("window", "int", 11, "savgol: number of samples in the fit", low=2, high=201),
    ParamSpec("degree", "int", 2, "savgol: polynomial degree (>= 1, < window)", low=1, high=6),
    ParamSpec("noise_std", "float", 1e-3, "kalman: measurement noise std of q (units of q)",
              positive=True),
    ParamSpec("process_noise", "float", 100.0, "kalman: power spectral density of the white "
              "jerk, units of q^2/s^5 (larger: faster, noisier)", positive=True),
)

_PER_KIND = {
    "savgol": ("window", "degree"),
    "kalman": ("noise_std", "process_noise"),
}


def savgol_weights(ages: np.ndarray, degree: int) -> np.ndarray:
    """Weights ``w`` such that ``sum(w * y)`` is the derivative at age 0 of the least-squares
    polynomial of ``degree`` through samples ``y`` taken at times ``-ages`` (ages >= 0, any
    order, in any unit of time; the derivative is per that unit). The kernel
    :func:`~.velocity_kernels.savgol_weights_into` does the fit."""
    ages = np.ascontiguousarray(ages, dtype=float)
    if ages.ndim != 1:
        raise DimensionError(f"ages: expected shape (N,), got {ages.shape}")
    w = np.empty(ages.shape[0])
    if not savgol_weights_into(ages, int(degree), w):
        raise np.linalg.LinAlgError(f"savgol_weights: fewer than degree + 1 = {degree + 1} "
                                    f"distinct sample times in {ages.tolist()}")
    return w


def _check_dt(dt) -> float:
    try:
        dt = float(dt)
    except (TypeError, ValueError):
        raise ValueError(f"dt: expected a positive finite time step in s, got {dt!r}") from None
    if not (0.0 < dt < math.inf):
        raise ValueError(f"dt: expected a positive finite time step in s, got {dt!r}")
    return dt


_FLOAT = np.dtype(float)


def _as_q(q, shape: tuple) -> np.ndarray:
    if type(q) is not np.ndarray or q.dtype is not _FLOAT:   # the float-array fast path
        q = np.asarray(q, dtype=float)
    if q.shape != shape:
        raise DimensionError(f"q: expected shape {shape}, got {q.shape}")
    return q


class VelocityEstimator:
    """Common interface and frequency-domain analysis (uniform sampling at ``nominal_dt``).

    Subclasses implement ``initial_state(q0)``, ``update(state, q, dt)`` and
    ``_response(z_inv)`` (the complex transfer function q -> qd at ``z^-1``).
    """

    kind: str = ""
    nominal_dt: float

    def initial_state(self, q0):  # pragma: no cover - interface
        raise NotImplementedError

    def update(self, state, q, dt):  # pragma: no cover - interface
        raise NotImplementedError

    def _response(self, z_inv: complex) -> complex:  # pragma: no cover - interface
        raise NotImplementedError

    def relative_response(self, freq_hz: float) -> complex:
        """``G = H / (j omega)``: the estimate relative to the true velocity of a sinusoid."""
        omega = 2.0 * math.pi * float(freq_hz)
        return self._response(complex(math.cos(omega * self.nominal_dt),
                                      -math.sin(omega * self.nominal_dt))) / (1j * omega)

    def lag(self, freq_hz: float = 0.0) -> float:
        """Time shift (s) of the velocity estimate of a sinusoid, ``-arg(G) / omega``; at 0 Hz
        the low-frequency limit (the group delay at 0, evaluated at 1e-4 of the sample rate)."""
        freq = float(freq_hz) if freq_hz > 0.0 else 1e-4 / self.nominal_dt
        g = self.relative_response(freq)
        return -math.atan2(g.imag, g.real) / (2.0 * math.pi * freq)

    def noise_gain(self) -> float:  # pragma: no cover - interface
        """``std(qd) / std(noise)`` for white measurement noise at ``nominal_dt``, 1/s."""
        raise NotImplementedError


# --------------------------------------------------------------------------------------------
# Savitzky-Golay
# --------------------------------------------------------------------------------------------


class SavGolState(NamedTuple):
    """``samples`` (window, n), oldest first; ``times`` (window,) their times (s, relative to
    the first sample); ``qd`` (n,) last estimate; ``exact_left`` updates still needing exact
    weights; ``last_dt`` last accepted interval; ``pending`` time accumulated over rejected
    samples; ``valid`` whether the last update was accepted; ``rejected`` rejection count."""

    samples: np.ndarray
    times: np.ndarray
    qd: np.ndarray
    exact_left: int
    last_dt: float
    pending: float
    valid: bool
    rejected: int


class SavitzkyGolayVelocity(VelocityEstimator):
    """Causal Savitzky-Golay derivative at the newest sample (see the module docstring)."""

    kind = "savgol"

    def __init__(self, *, window: int = 11, degree: int = 2, nominal_dt: float = 0.01,
                 dt_tolerance: float = 0.2) -> None:
        if not isinstance(window, (int, np.integer)) or not isinstance(degree, (int, np.integer)):
            raise ConfigError(f"window, degree: expected integers, got {window!r}, {degree!r}")
        if degree < 1:
            raise ConfigError(f"degree: expected an integer >= 1, got {degree!r}")
        if window < degree + 1:
            raise ConfigError(f"window: expected at least degree + 1 = {degree + 1} samples, "
                              f"got {window!r}")
        self.window = int(window)
        self.degree = int(degree)
        self.nominal_dt = _positive("nominal_dt", nominal_dt)
        self.dt_tolerance = _positive("dt_tolerance", dt_tolerance)
        # weights for unit spacing, oldest sample first
        self._unit_weights = savgol_weights(np.arange(self.window - 1, -1, -1.0), self.degree)
        self._unit_ages = np.arange(self.window - 1, -1, -1.0)

    def initial_state(self, q0) -> SavGolState:
        """The arm is assumed at rest at ``q0`` for the whole window (qd = 0)."""
        q0 = np.asarray(q0, dtype=float)
        if q0.ndim != 1:
            raise DimensionError(f"q0: expected shape (n,), got {q0.shape}")
        if not np.isfinite(q0).all():
            raise ValueError(f"q0: expected finite values, got {q0}")
        samples = np.repeat(q0[None, :], self.window, axis=0)
        times = (self.window - 1 - self._unit_ages) * self.nominal_dt
        return SavGolState(samples, times, np.zeros_like(q0), 0, self.nominal_dt, 0.0, True, 0)

    def update(self, state: SavGolState, q, dt) -> tuple[np.ndarray, SavGolState]:
        q = _as_q(q, state.qd.shape)
        dt = _check_dt(dt)
        total = dt + state.pending
        samples = np.empty_like(state.samples)
        times = np.empty_like(state.times)
        qd = np.empty_like(state.qd)
        left = savgol_update(state.samples, state.times, q, total, state.last_dt,
                             state.exact_left, self.dt_tolerance, self._unit_weights,
                             self.degree, samples, times, qd)
        if left < 0:
            if left == -1:                     # a non-finite sample: rejected as a whole
                return state.qd, SavGolState(state.samples, state.times, state.qd,
                                             state.exact_left, state.last_dt,
                                             state.pending + dt, False, state.rejected + 1)
            raise np.linalg.LinAlgError(f"savgol: singular fit on the sample times "
                                        f"{times.tolist()}")
        return qd, SavGolState(samples, times, qd, left, total, 0.0, True, state.rejected)

    def _response(self, z_inv: complex) -> complex:
        powers = z_inv ** self._unit_ages
        return complex(np.sum(self._unit_weights * powers)) / self.nominal_dt

    def noise_gain(self) -> float:
        return float(np.sqrt(np.sum(self._unit_weights ** 2))) / self.nominal_dt


# --------------------------------------------------------------------------------------------
# Steady-state Kalman filter, white-jerk model
# --------------------------------------------------------------------------------------------

# process-noise pattern of the white-jerk model for unit time step and unit intensity
_JERK_Q = np.array([[1 / 20, 1 / 8, 1 / 6],
                    [1 / 8, 1 / 3, 1 / 2],
                    [1 / 6, 1 / 2, 1.0]])


def _transition(ratio: float) -> np.ndarray:
    return np.array([[1.0, ratio, 0.5 * ratio * ratio], [0.0, 1.0, ratio], [0.0, 0.0, 1.0]])


class KalmanState(NamedTuple):
    """``x`` (3, n): estimated position, velocity and acceleration per coordinate; ``pending``
    time accumulated over rejected samples; ``valid`` whether the last update was accepted;
    ``rejected`` rejection count."""

    x: np.ndarray
    pending: float
    valid: bool
    rejected: int


class KalmanVelocity(VelocityEstimator):
    """Steady-state Kalman filter with a white-jerk model (see the module docstring).

    ``noise_std`` and ``process_noise`` are scalars or per-coordinate sequences (then the
    estimator only accepts that many coordinates).
    """

    kind = "kalman"

    def __init__(self, *, noise_std=1e-3, process_noise=100.0, nominal_dt: float = 0.01,
                 dt_tolerance: float = 0.2) -> None:
        self.nominal_dt = h = _positive("nominal_dt", nominal_dt)
        self.dt_tolerance = _positive("dt_tolerance", dt_tolerance)
        sigma = _positive_array("noise_std", noise_std)
        qc = _positive_array("process_noise", process_noise)
        if sigma.size > 1 and qc.size > 1 and sigma.size != qc.size:
            raise DimensionError(f"noise_std, process_noise: expected equal lengths, got "
                                 f"{sigma.size} and {qc.size}")
        sigma, qc = np.broadcast_arrays(sigma, qc)
        self.noise_std = sigma.copy()
        self.process_noise = qc.copy()
        self._size = sigma.size if sigma.size > 1 else None
        # Work in scaled coordinates (position / sigma, velocity * h / sigma, acc * h^2 / sigma)
        # where the model has unit measurement noise and a single intensity lambda^2.
        self._lambda2 = qc * h ** 5 / sigma ** 2                     # (m,)
        f_unit = _transition(1.0)
        m = sigma.size
        gains = np.empty((m, 3))
        posterior = np.empty((m, 3, 3))
        closed_loop = np.empty((m, 3, 3))
        b = np.array([[1.0], [0.0], [0.0]])
        from scipy.linalg import solve_discrete_are   # construction only: not at import

        for i in range(m):  # construction only: one Riccati solution per distinct tuning
            prior = solve_discrete_are(f_unit.T, b, self._lambda2[i] * _JERK_Q, np.eye(1))
            k = prior[:, 0] / (prior[0, 0] + 1.0)
            gains[i] = k
            posterior[i] = prior - np.outer(k, prior[0])
            closed_loop[i] = (np.eye(3) - np.outer(k, [1.0, 0.0, 0.0])) @ f_unit
        self._unscale = np.array([1.0, 1.0 / h, 1.0 / (h * h)])
        self._scaled_gain = gains
        self._scaled_posterior = posterior
        self._closed_loop = closed_loop
        self.gain = np.ascontiguousarray((gains * self._unscale).T)     # (3, m) physical units
        # band of dt values that use the steady gain
        self._lo = h * (1.0 - self.dt_tolerance)
        self._hi = h * (1.0 + self.dt_tolerance)
        # everything the update kernel needs, one row per tuning (velocity_kernels columns)
        tuning = np.empty((m, _vk.TUNING_COLUMNS))
        tuning[:, _vk.GAIN:_vk.GAIN + 3] = self.gain.T
        tuning[:, _vk.LAMBDA2] = self._lambda2
        tuning[:, _vk.POSTERIOR:_vk.POSTERIOR + 9] = posterior.reshape(m, 9)
        tuning[:, _vk.UNSCALE:_vk.UNSCALE + 3] = self._unscale
        tuning[:, _vk.NOMINAL_DT] = h
        tuning[:, _vk.DT_LO] = self._lo
        tuning[:, _vk.DT_HI] = self._hi
        self._tuning = tuning

    def initial_state(self, q0, qd0=None) -> KalmanState:
        """Start at ``q0`` with velocity ``qd0`` (default 0) and zero acceleration."""
        q0 = np.asarray(q0, dtype=float)
        if q0.ndim != 1:
            raise DimensionError(f"q0: expected shape (n,), got {q0.shape}")
        if self._size is not None and q0.size != self._size:
            raise DimensionError(f"q0: expected shape ({self._size},) to match the "
                                 f"per-coordinate tuning, got {q0.shape}")
        if not np.isfinite(q0).all():
            raise ValueError(f"q0: expected finite values, got {q0}")
        x = np.zeros((3, q0.size))
        x[0] = q0
        if qd0 is not None:
            qd0 = np.asarray(qd0, dtype=float)
            if qd0.shape != q0.shape:
                raise DimensionError(f"qd0: expected shape {q0.shape}, got {qd0.shape}")
            if not np.isfinite(qd0).all():
                raise ValueError(f"qd0: expected finite values, got {qd0}")
            x[1] = qd0
        return KalmanState(x, 0.0, True, 0)

    def gap_gain(self, dt: float) -> np.ndarray:
        """One-step gain (3, m) after ``dt`` from the steady-state posterior covariance."""
        out = np.empty(self.gain.shape)
        kalman_gap_gain(float(dt) / self.nominal_dt, self._tuning, out)
        return out

    def update(self, state: KalmanState, q, dt) -> tuple[np.ndarray, KalmanState]:
        x = state.x
        shape = x.shape
        q = _as_q(q, shape[1:])
        dt = _check_dt(dt)
        x_new = np.empty(shape)
        if not kalman_update(x, q, dt + state.pending, self._tuning, x_new):
            return x[1], KalmanState(x, state.pending + dt, False, state.rejected + 1)
        return x_new[1], KalmanState(x_new, 0.0, True, state.rejected)

    def _response(self, z_inv: complex, index: int = 0) -> complex:
        # posterior recursion x_k = A x_{k-1} + K y_k in scaled units; velocity = x[1] / h
        a = self._closed_loop[index]
        k = self._scaled_gain[index]
        x = np.linalg.solve(np.eye(3) - a * z_inv, k.astype(complex))
        return complex(x[1]) / self.nominal_dt

    def noise_gain(self, index: int = 0) -> float:
        a = self._closed_loop[index]
        k = self._scaled_gain[index]
        from scipy.linalg import solve_discrete_lyapunov

        covariance = solve_discrete_lyapunov(a, np.outer(k, k))
        return float(np.sqrt(covariance[1, 1])) / self.nominal_dt


# --------------------------------------------------------------------------------------------
# factory
# --------------------------------------------------------------------------------------------


def _positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f"{name}: expected a positive float, got {value!r}")
    value = float(value)
    if not (0.0 < value < math.inf):
        raise ConfigError(f"{name}: expected a positive float, got {value!r}")
    return value


def _positive_array(name: str, value) -> np.ndarray:
    array = np.atleast_1d(np.asarray(value, dtype=float))
    if array.ndim != 1 or array.size == 0:
        raise DimensionError(f"{name}: expected a scalar or a list of floats, got shape "
                             f"{np.shape(value)}")
    if not (np.isfinite(array).all() and (array > 0.0).all()):
        raise ConfigError(f"{name}: expected positive finite values, got {value!r}")
    return array


def make_velocity_estimator(kind: str = "kalman", *, prefix: str = "velocity.",
                            **params) -> VelocityEstimator:
    """Build an estimator from ``PARAMS`` values (YAML / ROS parameters).

    Unknown keys and keys of the other kind are ``ConfigError``s naming ``prefix + key``.
    """
    values = dict(params)
    values["kind"] = kind
    parsed = parse_params(PARAMS, values, prefix=prefix)
    kind = parsed["kind"]
    foreign = sorted(k for other, keys in _PER_KIND.items() if other != kind
                     for k in keys if k in params)
    if foreign:
        raise ConfigError(", ".join(prefix + k for k in foreign)
                          + f": not a parameter of kind {kind!r}")
    common = {"nominal_dt": parsed["nominal_dt"], "dt_tolerance": parsed["dt_tolerance"]}
    if kind == "savgol":
        if parsed["window"] < parsed["degree"] + 1:
            raise ConfigError(f"{prefix}window: expected at least degree + 1 = "
                              f"{parsed['degree'] + 1}, got {parsed['window']}")
        return SavitzkyGolayVelocity(window=parsed["window"], degree=parsed["degree"], **common)
    return KalmanVelocity(noise_std=parsed["noise_std"], process_noise=parsed["process_noise"],
                          **common)
