"""Chamber geometry and the map between actuator inputs and generalized forces.

Geometry (Delta parameterization, one segment, coordinates ``(Dx, Dy)`` or ``(Dx, Dy, dL)``,
reference radius ``d``): a chamber at radius ``r`` and azimuth ``psi`` has length

    L_j(q) = L0 + dL - (r / d) (Dx cos psi + Dy sin psi).

A pressure ``p_j`` on a chamber of area ``A_j`` pushes it to elongate with force ``A_j p_j``;
by virtual work the generalized force is ``tau = A_j p_j dL_j/dq``, i.e. the column

    A_j * [-(r/d) cos psi, -(r/d) sin psi, 1]        (last entry only if extensible)

which does not depend on ``q``. Inflating the chamber at ``psi = 0`` pushes ``Dx`` negative:
the segment bends away from the inflated chamber.

The arm-level :class:`ActuatorMap` stacks per-segment blocks (chambers, passive or direct
generalized-force inputs) into one constant ``(n, m)`` matrix ``A`` with input limits, and
offers the two maps a controller needs at every tick: :meth:`ActuatorMap.saturate` (closest
feasible generalized force) and :meth:`ActuatorMap.inputs_for` (the inputs that produce it).

Per-tick paths are numba kernels (:func:`clip_box`, :func:`structured_inputs`): the clip of a
box map (also called from inside the control laws' kernels, see :func:`saturation_box`) and
the closed-form inputs of single inputs and antagonistic pairs. Blocks without that structure
(polytope feasible sets, box blocks that are not pairs) are solved by bounded least squares
(scipy's BVLS, ``lsq_linear``) between kernel calls: not the common path.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence, Union

import numpy as np

from ..errors import ConfigError, DimensionError
from ..jit import kernel

__all__ = [
    "ChamberLayout",
    "Chambers",
    "Passive",
    "Direct",
    "BlockPlacement",
    "ActuatorMap",
    "segment_pressure_matrix",
    "chamber_lengths",
    "bounded_inputs",
    "saturation_box",
    "clip_box",
    "structured_inputs",
]

# Trigonometric values below this magnitude are snapped to exactly zero, so that chambers on
# the coordinate axes (cos 90 deg = 6e-17) give exactly separable columns.
_SNAP = 1e-12


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------

def _finite_vector(name: str, value, size: int | None = None, *, error=ConfigError) -> np.ndarray:
    """A 1-D float array (a scalar broadcasts when ``size`` is given), finite, read-only."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name}: expected an array of floats, got {value!r}") from None
    if arr.ndim == 0 and size is not None:
        arr = np.full(size, float(arr))
    if arr.ndim != 1:
        raise DimensionError(f"{name}: expected shape ({size if size is not None else 'm'},), "
                             f"got shape {arr.shape}")
    if size is not None and arr.shape[0] != size:
        raise DimensionError(f"{name}: expected shape ({size},), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name}: expected finite values, got {arr.tolist()}")
    arr = arr.copy()
    arr.setflags(write=False)
    return arr


def _positive_float(name: str, value) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"{name}: expected a positive float, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a positive float, got {value!r}") from None
    if not (math.isfinite(out) and out > 0.0):
        raise ConfigError(f"{name}: expected a positive float, got {value!r}")
    return out


def _runtime_vector(name: str, value, size: int) -> np.ndarray:
    """Check a per-tick input: shape ``(size,)`` and finite (``ValueError`` names ``name``)."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise DimensionError(f"{name}: expected shape ({size},), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


def _frozen(arr: np.ndarray) -> np.ndarray:
    """``arr`` marked read-only (the constant tables the kernels read)."""
    arr.setflags(write=False)
    return arr


# --------------------------------------------------------------------------------------------
# chamber layout and segment geometry
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ChamberLayout:
    """The chambers of one segment: all at ``radius_m`` from the backbone.

    ``azimuths_rad`` (m,) angle of each chamber about the segment axis measured from the
    segment's local x axis; ``area_m2`` scalar or (m,) cross-sections; ``p_max_pa`` and
    ``p_min_pa`` (scalar or (m,), default 0) the input limits in Pa with ``p_min <= p_max``
    (equality pins a chamber at one pressure). After construction every array field is a
    read-only float array of shape (m,).
    """

    radius_m: float
    azimuths_rad: np.ndarray
    area_m2: Union[float, np.ndarray]
    p_max_pa: np.ndarray
    p_min_pa: np.ndarray = field(default=0.0)

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "radius_m", _positive_float("radius_m", self.radius_m))
        az = _finite_vector("azimuths_rad", self.azimuths_rad)
        m = az.shape[0]
        if m == 0:
            raise ConfigError("azimuths_rad: expected at least one chamber, got none")
        set_(self, "azimuths_rad", az)
        area = _finite_vector("area_m2", self.area_m2, m)
        if not np.all(area > 0.0):
            raise ConfigError(f"area_m2: expected positive areas, got {area.tolist()}")
        set_(self, "area_m2", area)
        p_max = _finite_vector("p_max_pa", self.p_max_pa, m)
        p_min = _finite_vector("p_min_pa", self.p_min_pa, m)
        if not np.all(p_min <= p_max):
            raise ConfigError(f"p_min_pa: expected p_min_pa <= p_max_pa element-wise, got "
                              f"p_min_pa={p_min.tolist()}, p_max_pa={p_max.tolist()}")
        set_(self, "p_max_pa", p_max)
        set_(self, "p_min_pa", p_min)

    @property
    def m(self) -> int:
        """Number of chambers."""
        return int(self.azimuths_rad.shape[0])

    @classmethod
    def evenly_spaced(cls, count: int, radius_m: float, area_m2, p_max_pa, p_min_pa=0.0,
                      start_azimuth_rad: float = 0.0) -> "ChamberLayout":
        """``count`` chambers at ``start + 2 pi j / count``, j = 0 .. count-1."""
        if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
            raise ConfigError(f"count: expected a positive integer, got {count!r}")
        start = float(start_azimuth_rad)
        if not math.isfinite(start):
            raise ConfigError(f"start_azimuth_rad: expected a finite angle, got {start!r}")
        az = start + 2.0 * math.pi * np.arange(count) / count
        return cls(radius_m, az, area_m2, p_max_pa, p_min_pa)

    @classmethod
    def four(cls, radius_m: float, area_m2, p_max_pa, p_min_pa=0.0,
             start_azimuth_rad: float = 0.0) -> "ChamberLayout":
        """Four chambers at 0, 90, 180, 270 deg (plus ``start_azimuth_rad``).

        With the default start, chambers (0, 2) are the antagonistic pair of ``Dx`` and
        (1, 3) the pair of ``Dy``.
        """
        return cls.evenly_spaced(4, radius_m, area_m2, p_max_pa, p_min_pa, start_azimuth_rad)

    @classmethod
    def three(cls, radius_m: float, area_m2, p_max_pa, p_min_pa=0.0,
              start_azimuth_rad: float = 0.0) -> "ChamberLayout":
        """Three chambers at 0, 120, 240 deg (plus ``start_azimuth_rad``)."""
        return cls.evenly_spaced(3, radius_m, area_m2, p_max_pa, p_min_pa, start_azimuth_rad)


def _snapped_trig(azimuths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = np.cos(azimuths)
    s = np.sin(azimuths)
    c[np.abs(c) < _SNAP] = 0.0
    s[np.abs(s) < _SNAP] = 0.0
    return c, s


def segment_pressure_matrix(layout: ChamberLayout, reference_radius_m: float,
                            extensible: bool) -> np.ndarray:
    """The constant (k, m) map from chamber pressures (Pa) to the segment's generalized forces.

    Rows are ``(Dx, Dy)`` or, when ``extensible``, ``(Dx, Dy, dL)``; column ``j`` is
    ``area_j * [-(r/d) cos psi_j, -(r/d) sin psi_j (, 1)]`` with ``r = layout.radius_m`` and
    ``d = reference_radius_m``. Trigonometric values below 1e-12 in magnitude are set to 0.
    """
    if not isinstance(layout, ChamberLayout):
        raise ConfigError(f"layout: expected a ChamberLayout, got {type(layout).__name__}")
    d = _positive_float("reference_radius_m", reference_radius_m)
    c, s = _snapped_trig(layout.azimuths_rad)
    ratio = layout.radius_m / d
    rows = [-ratio * c, -ratio * s]
    if extensible:
        rows.append(np.ones(layout.m))
    return np.vstack(rows) * layout.area_m2[None, :] + 0.0  # + 0.0 turns -0.0 into 0.0


def chamber_lengths(layout: ChamberLayout, q_segment, reference_radius_m: float,
                    rest_length_m: float = 0.0) -> np.ndarray:
    """Chamber lengths ``L_j`` (m,) for one segment's coordinates ``(Dx, Dy[, dL])``.

    ``rest_length_m`` is ``L0``; with the default 0 the result is the length change.
    """
    q = np.asarray(q_segment, dtype=float)
    if q.shape not in ((2,), (3,)):
        raise DimensionError(f"q_segment: expected shape (2,) or (3,), got shape {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"q_segment: expected finite values, got {q.tolist()}")
    d = _positive_float("reference_radius_m", reference_radius_m)
    c, s = _snapped_trig(layout.azimuths_rad)
    dl = q[2] if q.shape[0] == 3 else 0.0
    return float(rest_length_m) + dl - (layout.radius_m / d) * (q[0] * c + q[1] * s)


# --------------------------------------------------------------------------------------------
# blocks
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Chambers:
    """A chambered segment: coordinates ``(Dx, Dy)`` or, if ``extensible``, ``(Dx, Dy, dL)``;
    its actuator inputs are the chamber pressures (Pa) in layout order."""

    layout: ChamberLayout
    reference_radius_m: float
    extensible: bool = False

    def __post_init__(self):
        if not isinstance(self.layout, ChamberLayout):
            raise ConfigError(f"layout: expected a ChamberLayout, got "
                              f"{type(self.layout).__name__}")
        object.__setattr__(self, "reference_radius_m",
                           _positive_float("reference_radius_m", self.reference_radius_m))
        object.__setattr__(self, "extensible", bool(self.extensible))

    @property
    def size(self) -> int:
        return 3 if self.extensible else 2

    @property
    def n_inputs(self) -> int:
        return self.layout.m

    def matrix(self) -> np.ndarray:
        return segment_pressure_matrix(self.layout, self.reference_radius_m, self.extensible)

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.layout.p_min_pa, self.layout.p_max_pa


@dataclass(frozen=True, eq=False)
class Passive:
    """Coordinates without actuators: zero generalized force, no inputs. ``size`` (number of
    coordinates) is needed by :meth:`ActuatorMap.from_segments`, optional otherwise."""

    size: int | None = None

    def __post_init__(self):
        if self.size is not None and (isinstance(self.size, bool)
                                      or not isinstance(self.size, (int, np.integer))
                                      or self.size < 1):
            raise ConfigError(f"size: expected a positive integer or None, got {self.size!r}")

    @property
    def n_inputs(self) -> int:
        return 0


@dataclass(frozen=True, eq=False)
class Direct:
    """The inputs are the generalized forces of these coordinates themselves, each limited to
    ``[-tau_max, tau_max]`` (N m or the coordinate's force unit); the paper's simulation."""

    tau_max: np.ndarray

    def __post_init__(self):
        tau_max = _finite_vector("tau_max", self.tau_max)
        if tau_max.shape[0] == 0 or not np.all(tau_max > 0.0):
            raise ConfigError(f"tau_max: expected positive limits, got {tau_max.tolist()}")
        object.__setattr__(self, "tau_max", tau_max)

    @property
    def size(self) -> int:
        return int(self.tau_max.shape[0])

    @property
    def n_inputs(self) -> int:
        return self.size

    def matrix(self) -> np.ndarray:
        return np.eye(self.size)

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        return -self.tau_max, self.tau_max


Block = Union[Chambers, Passive, Direct]


@dataclass(frozen=True)
class BlockPlacement:
    """Where a block sits in an :class:`ActuatorMap`: ``coordinates`` (indices into ``q``, in
    the block's own order, e.g. ``(Dx, Dy, dL)``), ``actuators`` (indices into the input
    vector) and the block ``spec``."""

    coordinates: tuple[int, ...]
    actuators: tuple[int, ...]
    spec: Block
    is_box: bool


# --------------------------------------------------------------------------------------------
# general bounded least squares
# --------------------------------------------------------------------------------------------

class _BoundedSolver:
    """``min ||A p - tau||^2 + eta^2 ||(p - base)/s||^2`` subject to ``lower <= p <= upper``.

    Inputs pinned by ``lower == upper`` are eliminated. The problem is scaled by
    ``s = max |limit|`` and ``eta = regularization * (smallest nonzero singular value of the
    scaled A)``, so the regularisation changes the generalized force by a relative amount of
    order ``regularization**2`` while it picks, among the least-squares solutions, the one
    closest (Euclidean, in input units) to ``base``. Solved by BVLS (``lsq_linear``).
    """

    def __init__(self, A: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                 regularization: float):
        self.A = np.asarray(A, dtype=float)
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        k, m = self.A.shape
        self.free = self.upper > self.lower
        self.fixed_value = np.where(self.free, 0.0, self.lower)
        self.tau_fixed = self.A @ self.fixed_value
        af = self.A[:, self.free]
        mf = af.shape[1]
        self.mf = mf
        if mf == 0:
            return
        lim = np.concatenate([np.abs(self.lower[self.free]), np.abs(self.upper[self.free])])
        self.scale = float(lim.max()) if lim.max() > 0.0 else 1.0
        scaled = af * self.scale
        sv = np.linalg.svd(scaled, compute_uv=False)
        nonzero = sv[sv > sv.max() * 1e-13] if sv.size and sv.max() > 0.0 else sv[:0]
        self.eta = float(regularization) * (float(nonzero.min()) if nonzero.size else 1.0)
        self.M = np.vstack([scaled, self.eta * np.eye(mf)])
        self.lb = self.lower[self.free] / self.scale
        self.ub = self.upper[self.free] / self.scale
        self.k = k

    def solve(self, tau: np.ndarray, base: np.ndarray) -> np.ndarray:
        p = self.fixed_value.copy()
        if self.mf == 0:
            return p
        # imported here: scipy.optimize costs every node 0.3 s and 20 MB at start-up, and no
        # shipped scenario has a polytope map
        from scipy.optimize import lsq_linear

        rhs = np.concatenate([tau - self.tau_fixed, self.eta * base[self.free] / self.scale])
        res = lsq_linear(self.M, rhs, bounds=(self.lb, self.ub), method="bvls")
        x = np.clip(res.x, self.lb, self.ub)
        p[self.free] = x * self.scale
        return p


def bounded_inputs(A, lower, upper, tau, base=0.0, regularization: float = 1e-5) -> np.ndarray:
    """General solver: inputs ``p`` within ``[lower, upper]`` minimising ``||A p - tau||``,
    and among those (up to a regularisation of relative size ``regularization``) the one
    closest to ``base``. No structure assumed; used by :class:`ActuatorMap` for polytope
    blocks and usable as a reference for the fast paths."""
    A = np.asarray(A, dtype=float)
    if A.ndim != 2:
        raise DimensionError(f"A: expected a 2-D array, got shape {A.shape}")
    k, m = A.shape
    lower = _finite_vector("lower", lower, m, error=ValueError)
    upper = _finite_vector("upper", upper, m, error=ValueError)
    if not np.all(lower <= upper):
        raise ValueError("lower: expected lower <= upper element-wise")
    tau = _runtime_vector("tau", tau, k)
    if np.ndim(base) == 0:
        base = np.full(m, float(base))
    base = _runtime_vector("base", base, m)
    return _BoundedSolver(A, lower, upper, regularization).solve(tau, base)


# --------------------------------------------------------------------------------------------
# kernels of the per-tick paths
# --------------------------------------------------------------------------------------------

@kernel(allocates=False)
def clip_box(x, lo, hi, out):
    """``out = min(max(x, lo), hi)`` element-wise (``out`` may be ``x``); ``False`` and nothing
    written when ``x`` has a non-finite entry."""
    n = x.shape[0]
    for i in range(n):
        if not math.isfinite(x[i]):
            return False
    for i in range(n):
        v = x[i]
        if v < lo[i]:
            v = lo[i]
        if v > hi[i]:
            v = hi[i]
        out[i] = v
    return True


@kernel(allocates=False)
def structured_inputs(tau, base, tau_bounds, s_idx, s_coef, p_idx, p_val, zero_act,
                      in_bounds, clip_inputs, t, p):
    """The closed-form part of :meth:`ActuatorMap.inputs_for`: ``t`` (n,) the clipped
    ``tau``, and into ``p`` (m,) the inputs of single inputs (``p = t / coef``), antagonistic
    pairs (difference fixed by the force, common mode the mean of the base clipped to what
    the limits allow) and inputs acting on nothing (the base). With ``clip_inputs`` the whole
    ``p`` is clipped to ``in_bounds`` (rows lower, upper) at the end (every input is then
    written here). ``s_idx`` rows (coordinate, input), ``p_idx`` rows (coordinate, negative,
    positive input), ``p_val`` rows (c, lower/upper of the negative, of the positive input).

    Returns 0, or -1 when ``tau`` and -2 when ``base`` has a non-finite entry (then nothing
    is written)."""
    for i in range(base.shape[0]):
        if not math.isfinite(base[i]):
            return -2 if all_finite_1d(tau) else -1
    if not clip_box(tau, tau_bounds[0], tau_bounds[1], t):
        return -1
    for k in range(s_coef.shape[0]):
        p[s_idx[1, k]] = t[s_idx[0, k]] / s_coef[k]
    for k in range(p_idx.shape[1]):
        half = 0.5 * t[p_idx[0, k]] / p_val[0, k]           # (p_pos - p_neg) / 2
        neg = p_idx[1, k]
        pos = p_idx[2, k]
        mid = 0.5 * (base[neg] + base[pos])
        m_lo = max(p_val[1, k] + half, p_val[3, k] - half)
        m_hi = min(p_val[2, k] + half, p_val[4, k] - half)
        if mid < m_lo:
            mid = m_lo
        if mid > m_hi:
            mid = m_hi
        p[neg] = mid - half
        p[pos] = mid + half
    for k in range(zero_act.shape[0]):
        p[zero_act[k]] = base[zero_act[k]]
    if clip_inputs:
        clip_box(p, in_bounds[0], in_bounds[1], p)
    return 0


@kernel
def all_finite_1d(x):
    """Every entry of the vector ``x`` finite."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return False
    return True


# --------------------------------------------------------------------------------------------
# the arm-level map
# --------------------------------------------------------------------------------------------

def _pair_structure(mat: np.ndarray):
    """For a separable block matrix (each column at most one nonzero), classify the columns.

    Returns ``(singles, pairs, zero_cols)`` with local indices, or ``None`` when some
    coordinate is driven by a group that is neither a single input nor an equal-and-opposite
    antagonistic pair (such blocks still saturate by clipping but solve inputs generally).
    ``singles``: list of (row, col, coef); ``pairs``: list of (row, col_neg, col_pos, c>0).
    """
    singles, pairs, zero_cols = [], [], []
    for j in range(mat.shape[1]):
        if not np.any(mat[:, j] != 0.0):
            zero_cols.append(j)
    for i in range(mat.shape[0]):
        cols = np.flatnonzero(mat[i] != 0.0)
        if cols.size == 0:
            continue
        if cols.size == 1:
            singles.append((i, int(cols[0]), float(mat[i, cols[0]])))
            continue
        if cols.size == 2:
            a0, a1 = mat[i, cols[0]], mat[i, cols[1]]
            if a0 * a1 < 0.0 and abs(abs(a0) - abs(a1)) <= 1e-12 * max(abs(a0), abs(a1)):
                neg, pos = (cols[0], cols[1]) if a0 < 0.0 else (cols[1], cols[0])
                pairs.append((i, int(neg), int(pos), float(abs(a0) + abs(a1)) / 2.0))
                continue
        return None
    return singles, pairs, zero_cols


class ActuatorMap:
    """Actuator inputs <-> generalized forces for an arm of ``n`` coordinates.

    Built from blocks that partition the coordinates: ``Chambers`` (pressures in Pa),
    ``Passive`` (no inputs, zero force) or ``Direct`` (the inputs are the generalized forces,
    limited to +-tau_max). ``blocks`` is a sequence of ``(coordinate_indices, block)``; every
    coordinate 0..n-1 appears in exactly one block, in the block's own order (for chambers:
    ``(Dx, Dy)`` or ``(Dx, Dy, dL)``). Inputs are numbered block by block in the given order,
    within a block in layout / coordinate order; ``placements`` records both index sets.

    Attributes: ``n``, ``m``, ``A`` (n, m, read-only), ``input_lower``/``input_upper`` (m,),
    ``actuated`` (n,) bool (False for passive coordinates), ``is_box``, ``tau_lower`` /
    ``tau_upper`` (n,, only when ``is_box``), ``placements``; for maps made by
    :meth:`subset`, ``parent_coordinates`` / ``parent_actuators`` give the matching indices in
    the parent map (for a map built directly they are ``arange(n)`` / ``arange(m)``).

    A block is *box* when each of its inputs acts on at most one coordinate: direct blocks,
    passive blocks and inextensible chamber layouts with all chambers on the x and y axes
    (e.g. 4 chambers at 0/90/180/270 deg). Its feasible generalized forces are then a box and
    :meth:`saturate` is a clip with precomputed bounds. Other chamber blocks (extensible
    segments, 3-chamber layouts, rotated layouts) have polytope feasible sets and are solved
    by bounded least squares (:func:`bounded_inputs`). Blocks are independent (disjoint
    coordinates and inputs), so each is solved on its own.
    """

    def __init__(self, n: int, blocks: Sequence[tuple[Sequence[int], Block]], *,
                 regularization: float = 1e-5):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ConfigError(f"n: expected a positive integer, got {n!r}")
        n = int(n)
        reg = float(regularization)
        if not (math.isfinite(reg) and reg > 0.0):
            raise ConfigError(f"regularization: expected a positive float, got "
                              f"{regularization!r}")
        self._regularization = reg
        owner = np.full(n, -1)
        placements: list[BlockPlacement] = []
        cols: list[np.ndarray] = []
        lowers: list[np.ndarray] = []
        uppers: list[np.ndarray] = []
        m = 0
        for b, entry in enumerate(blocks):
            try:
                coords, spec = entry
            except (TypeError, ValueError):
                raise ConfigError(f"blocks[{b}]: expected a (coordinate_indices, block) pair, "
                                  f"got {entry!r}") from None
            if not isinstance(spec, (Chambers, Passive, Direct)):
                raise ConfigError(f"blocks[{b}]: expected Chambers, Passive or Direct, got "
                                  f"{type(spec).__name__}")
            coords = tuple(int(c) for c in coords)
            if len(coords) == 0:
                raise ConfigError(f"blocks[{b}]: expected at least one coordinate index")
            expected = spec.size  # None for a Passive block without a size
            if expected is not None and len(coords) != expected:
                raise ConfigError(f"blocks[{b}]: expected {expected} coordinate indices for "
                                  f"{type(spec).__name__}, got {len(coords)}")
            for c in coords:
                if not 0 <= c < n:
                    raise ConfigError(f"blocks[{b}]: coordinate index {c} outside 0..{n - 1}")
                if owner[c] >= 0:
                    raise ConfigError(f"blocks[{b}]: coordinate {c} already belongs to "
                                      f"blocks[{owner[c]}]")
                owner[c] = b
            k_in = spec.n_inputs
            acts = tuple(range(m, m + k_in))
            is_box = True
            if k_in:
                mat = spec.matrix()
                block_cols = np.zeros((n, k_in))
                block_cols[list(coords), :] = mat
                cols.append(block_cols)
                lo, hi = spec.limits()
                lowers.append(np.asarray(lo, dtype=float))
                uppers.append(np.asarray(hi, dtype=float))
                is_box = bool(np.all(np.count_nonzero(mat, axis=0) <= 1))
            placements.append(BlockPlacement(coords, acts, spec, is_box))
            m += k_in
        missing = np.flatnonzero(owner < 0)
        if missing.size:
            raise ConfigError(f"blocks: coordinates {missing.tolist()} belong to no block "
                              f"(add Passive blocks for unactuated coordinates)")
        self.n = n
        self.m = m
        A = np.hstack(cols) if cols else np.zeros((n, 0))
        A.setflags(write=False)
        self.A = A
        self.input_lower = np.concatenate(lowers) if lowers else np.zeros(0)
        self.input_upper = np.concatenate(uppers) if uppers else np.zeros(0)
        self.input_lower.setflags(write=False)
        self.input_upper.setflags(write=False)
        self.placements = tuple(placements)
        actuated = np.any(A != 0.0, axis=1)
        actuated.setflags(write=False)
        self.actuated = actuated
        self.parent_coordinates = np.arange(n)
        self.parent_actuators = np.arange(m)
        self._prepare()

    # ---- construction helpers ---------------------------------------------------------------

    @classmethod
    def from_segments(cls, blocks: Sequence[Block], *, regularization: float = 1e-5
                      ) -> "ActuatorMap":
        """Blocks laid out contiguously: block 0 takes coordinates ``0..size0-1``, and so on
        (``Passive`` needs its ``size``)."""
        placed = []
        start = 0
        for b, spec in enumerate(blocks):
            size = getattr(spec, "size", None)
            if size is None:
                raise ConfigError(f"blocks[{b}]: Passive needs a size in from_segments")
            placed.append((tuple(range(start, start + size)), spec))
            start += size
        return cls(start, placed, regularization=regularization)

    def subset(self, coordinate_indices: Sequence[int]) -> "ActuatorMap":
        """The map of a sub-arm: coordinates ``coordinate_indices`` of this map, in that order
        (new coordinate ``i`` is old ``coordinate_indices[i]``).

        Blocks with no selected coordinate are dropped with their inputs. A chamber block must
        be selected whole (its chambers act on all its coordinates); passive and direct blocks
        may be split per coordinate. The result's inputs are the kept inputs in this map's
        order; ``result.parent_actuators`` / ``result.parent_coordinates`` give their indices
        here, e.g. ``p_full[sub.parent_actuators] = sub.inputs_for(tau_sub)``.
        """
        idx = [int(i) for i in coordinate_indices]
        if len(idx) == 0:
            raise ConfigError("coordinate_indices: expected at least one index, got none")
        if len(set(idx)) != len(idx):
            raise ConfigError(f"coordinate_indices: expected unique indices, got {idx}")
        for i in idx:
            if not 0 <= i < self.n:
                raise ConfigError(f"coordinate_indices: index {i} outside 0..{self.n - 1}")
        new_pos = {old: new for new, old in enumerate(idx)}
        blocks = []
        parent_acts: list[int] = []
        for pl in self.placements:
            keep = [c for c in pl.coordinates if c in new_pos]
            if not keep:
                continue
            spec = pl.spec
            if isinstance(spec, Chambers):
                if len(keep) != len(pl.coordinates):
                    raise ConfigError(f"coordinate_indices: chamber block on coordinates "
                                      f"{list(pl.coordinates)} must be selected whole, got "
                                      f"{keep}")
                blocks.append((tuple(new_pos[c] for c in pl.coordinates), spec))
                parent_acts.extend(pl.actuators)
            elif isinstance(spec, Direct):
                local = [pl.coordinates.index(c) for c in keep]
                blocks.append((tuple(new_pos[c] for c in keep), Direct(spec.tau_max[local])))
                parent_acts.extend(pl.actuators[j] for j in local)
            else:
                blocks.append((tuple(new_pos[c] for c in keep), Passive(len(keep))))
        sub = ActuatorMap(len(idx), blocks, regularization=self._regularization)
        sub.parent_coordinates = self.parent_coordinates[np.asarray(idx)]
        sub.parent_actuators = self.parent_actuators[np.asarray(parent_acts, dtype=int)]
        sub.parent_coordinates.setflags(write=False)
        sub.parent_actuators.setflags(write=False)
        return sub

    # ---- precomputation --------------------------------------------------------------------

    def _prepare(self) -> None:
        n = self.n
        A = self.A
        lo_in, hi_in = self.input_lower, self.input_upper
        # Coordinate bounds of box blocks; polytope coordinates are unbounded here and are
        # overwritten by their solver.
        pos = np.where(A > 0.0, A, 0.0)
        neg = np.where(A < 0.0, A, 0.0)
        tau_lo = pos @ lo_in + neg @ hi_in if self.m else np.zeros(n)
        tau_hi = pos @ hi_in + neg @ lo_in if self.m else np.zeros(n)
        singles, pairs, zeros = [], [], []
        general = []  # (coords array, acts array, solver) solved by bounded least squares
        poly_coords = []
        for pl in self.placements:
            if not pl.actuators:
                continue
            coords = np.asarray(pl.coordinates)
            acts = np.asarray(pl.actuators)
            mat = A[np.ix_(coords, acts)]
            structure = _pair_structure(mat) if pl.is_box else None
            if not pl.is_box:
                poly_coords.extend(pl.coordinates)
                tau_lo[coords] = -np.inf
                tau_hi[coords] = np.inf
            if structure is None:
                solver = _BoundedSolver(mat, lo_in[acts], hi_in[acts], self._regularization)
                general.append((coords, acts, solver, pl.is_box))
                continue
            s, p, z = structure
            singles += [(coords[i], acts[j], a) for i, j, a in s]
            pairs += [(coords[i], acts[jn], acts[jp], c) for i, jn, jp, c in p]
            zeros += [acts[j] for j in z]
        # Everything the kernels read, packed into few read-only arrays (a numba call costs
        # per argument): bounds as rows (lower, upper), index and value tables as rows.
        self._tau_bounds = _frozen(np.vstack([tau_lo, tau_hi]))
        self._tau_lo, self._tau_hi = self._tau_bounds[0], self._tau_bounds[1]
        self.is_box = not poly_coords
        self._poly = [g for g in general if not g[3]]
        self._general_box = [g for g in general if g[3]]
        self._structured_only = not general

        def table(rows, width, dtype):
            return _frozen(np.asarray(rows, dtype=dtype).reshape(width, -1))

        self._s_idx = table([[s[0] for s in singles], [s[1] for s in singles]], 2, np.int64)
        self._s_coef = table([s[2] for s in singles], 1, float)[0]
        p_neg = [p[1] for p in pairs]
        p_pos = [p[2] for p in pairs]
        self._p_idx = table([[p[0] for p in pairs], p_neg, p_pos], 3, np.int64)
        self._p_val = table([[p[3] for p in pairs], lo_in[p_neg], hi_in[p_neg], lo_in[p_pos],
                             hi_in[p_pos]], 5, float)
        self._zero_act = table(zeros, 1, np.int64)[0]
        self._in_bounds = _frozen(np.vstack([lo_in, hi_in]).reshape(2, self.m))

    # ---- public API ----------------------------------------------------------------------

    @property
    def tau_lower(self) -> np.ndarray:
        """Lower generalized-force bounds (n,) of the box feasible set (only when is_box)."""
        if not self.is_box:
            raise ValueError("tau_lower: the feasible set is a polytope, not a box "
                             "(is_box is False); use saturate()")
        return self._tau_lo.copy()

    @property
    def tau_upper(self) -> np.ndarray:
        """Upper generalized-force bounds (n,) of the box feasible set (only when is_box)."""
        if not self.is_box:
            raise ValueError("tau_upper: the feasible set is a polytope, not a box "
                             "(is_box is False); use saturate()")
        return self._tau_hi.copy()

    def generalized_forces(self, p) -> np.ndarray:
        """``A p``: generalized forces (n,) of actuator inputs ``p`` (m,)."""
        return self.A @ _runtime_vector("p", p, self.m)

    def saturate(self, tau_q) -> np.ndarray:
        """The feasible generalized force (n,) closest (Euclidean) to ``tau_q``.

        Box blocks: a clip with precomputed bounds (passive coordinates give 0). Polytope
        blocks: ``A p*`` with ``p*`` from the bounded least-squares solver.
        """
        tau = np.asarray(tau_q, dtype=float)
        if tau.shape != (self.n,):
            raise DimensionError(f"tau_q: expected shape ({self.n},), got shape {tau.shape}")
        out = np.empty(self.n)
        if not clip_box(tau, self._tau_lo, self._tau_hi, out):
            raise ValueError(f"tau_q: expected finite values, got {tau.tolist()}")
        if self._poly:
            zero = np.zeros(self.m)
            for coords, acts, solver, _ in self._poly:
                out[coords] = solver.A @ solver.solve(tau[coords], zero[acts])
        return out

    def inputs_for(self, tau_q, base_pressure_pa=0.0) -> np.ndarray:
        """Actuator inputs (m,) within limits that best produce ``tau_q`` (n,).

        Exact where ``tau_q`` is feasible, least squares (the :meth:`saturate` point) on the
        boundary otherwise. Among exact solutions (co-contraction of antagonistic pairs) the
        one closest to ``base_pressure_pa`` (scalar or (m,), the pre-tension) is taken: for an
        antagonistic pair the difference is fixed by the force and the common mode is the
        base's mean, clipped to what the limits allow (closed form). Polytope blocks solve a
        bounded least-squares problem with a small regularisation toward the base. Direct
        inputs are the (clipped) forces themselves; the base is ignored there.
        """
        tau = np.asarray(tau_q, dtype=float)
        if tau.shape != (self.n,):
            raise DimensionError(f"tau_q: expected shape ({self.n},), got shape {tau.shape}")
        if np.ndim(base_pressure_pa) == 0:
            b = float(base_pressure_pa)
            if not math.isfinite(b):
                if not np.isfinite(tau).all():
                    raise ValueError(f"tau_q: expected finite values, got {tau.tolist()}")
                raise ValueError(f"base_pressure_pa: expected a finite value, got {b!r}")
            base = np.full(self.m, b)
        else:
            base = np.asarray(base_pressure_pa, dtype=float)
            if base.shape != (self.m,):
                raise DimensionError(f"base_pressure_pa: expected shape ({self.m},), got "
                                     f"shape {base.shape}")
        p = self._inputs(tau, base)
        if p is None:
            raise ValueError(f"tau_q: expected finite values, got {tau.tolist()}")
        return p

    def _inputs(self, tau: np.ndarray, base: np.ndarray) -> np.ndarray | None:
        """:meth:`inputs_for` on float arrays ``tau`` (n,) and ``base`` (m,) of checked
        shapes; ``None`` when ``tau`` is not finite (ValueError for a non-finite ``base``)."""
        t = np.empty(self.n)
        p = np.empty(self.m)
        code = structured_inputs(tau, base, self._tau_bounds, self._s_idx, self._s_coef,
                                 self._p_idx, self._p_val, self._zero_act, self._in_bounds,
                                 self._structured_only, t, p)
        if code == -1:
            return None
        if code < 0:
            raise ValueError(f"base_pressure_pa: expected finite values, got {base.tolist()}")
        if self._structured_only:
            return p
        for coords, acts, solver, _ in self._general_box:
            p[acts] = solver.solve(t[coords], base[acts])
        for coords, acts, solver, _ in self._poly:
            p[acts] = solver.solve(tau[coords], base[acts])
        clip_box(p, self.input_lower, self.input_upper, p)
        return p

    def __repr__(self) -> str:
        kinds = ", ".join(f"{type(pl.spec).__name__}{list(pl.coordinates)}"
                          for pl in self.placements)
        return f"ActuatorMap(n={self.n}, m={self.m}, is_box={self.is_box}, blocks=[{kinds}])"


def saturation_box(saturate) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lower, upper)`` (n,) read-only bounds when ``saturate`` is the :meth:`ActuatorMap.saturate`
    of a box map (it is then exactly :func:`clip_box` with these bounds, so a control law's
    kernel can clip inside its own call), else ``None`` (a polytope map or any other
    callable: the law calls it between two kernels)."""
    if getattr(saturate, "__func__", None) is ActuatorMap.saturate:
        owner = saturate.__self__
        if owner.is_box:
            return owner._tau_lo, owner._tau_hi
    return None
