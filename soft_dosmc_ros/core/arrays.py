"""The argument checks of the per-tick Python calls (``Arm.terms``, the observer's and the
laws' ``step``), in one place.

A step is called 100-1000 times a second with float64 vectors of the right length; those pass
through :func:`is_f64_vector` (type, dtype, ``ndim`` and ``len``: no ``np.asarray`` call and no
shape tuple) and anything else goes through :func:`as_vector`, which converts it or raises a
:class:`~.errors.DimensionError` naming the argument. Finiteness is not checked on the way in:
every input flows into the step's result, which the kernel checks once; :func:`all_finite` is
the Python-level check where one is needed (a result, a pose, an output of a node).
"""
from __future__ import annotations

import math

import numpy as np

from .errors import DimensionError

_NDARRAY = np.ndarray
_F64 = np.dtype(np.float64)


#: above this many values :func:`all_finite` asks numpy (its per-call cost no longer dominates)
_PYTHON_FLOATS_MAX = 64


def all_finite(x: np.ndarray) -> bool:
    """Whether every value of the float array ``x`` is finite.

    A tick's arrays hold a few values, where numpy's per-call cost is most of the work, so
    they are checked as Python floats: a finite sum means every value is finite (a NaN or an
    inf makes any sum NaN or inf); a sum that is not finite (a non-finite value, or finite
    values summing past the float range) is judged value by value."""
    if x.size > _PYTHON_FLOATS_MAX:
        return bool(np.isfinite(x).all())
    values = x.ravel().tolist()
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def is_f64_vector(value, n: int) -> bool:
    """``value`` is a float64 ``numpy.ndarray`` of shape ``(n,)``."""
    return type(value) is _NDARRAY and value.dtype is _F64 and value.ndim == 1 and len(value) == n


def as_vector(name: str, value, n: int) -> np.ndarray:
    """A float vector of shape (n,), else DimensionError naming ``name``.

    A float64 array passes as it is (no ``np.asarray`` call), and the shape is checked by
    ``ndim`` and ``len`` (``.shape`` builds a tuple). The per-tick steps check only shapes on
    the way in (module doc); :func:`~.control.common.blame_nonfinite` names a non-finite
    input once the result is found non-finite.
    """
    arr = value if type(value) is _NDARRAY and value.dtype is _F64 else \
        np.asarray(value, dtype=float)
    if arr.ndim != 1 or len(arr) != n:
        raise DimensionError(f"{name}: expected shape ({n},), got {arr.shape}")
    return arr
