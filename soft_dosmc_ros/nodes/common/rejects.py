"""Input rejects counted by reason (part of :mod:`soft_dosmc_ros.nodes.common`).

Every node checks its inputs at the boundary and drops what it cannot use; this module is the
one place that says *why*, with the same reason names on every node, so ``/diagnostics``
shows ``rejects.<input>.<reason>`` (a count, the key present once the first one was counted):

* ``non_finite`` - NaN or inf in a value the node reads;
* ``out_of_range`` - finite but larger in magnitude than :data:`MAX_ABS` (SI units: no
  angle, rate, force or position of this arm is anywhere near it; 1e300 would overflow the
  model's terms into inf or a meaningless huge but finite estimate). Pressure commands are
  the exception (:func:`check_command`): their consumers clamp them to the ceiling;
* ``wrong_length`` - an array whose length does not match the names (or the actuators);
* ``missing_name`` / ``duplicate_name`` - a ``JointState`` lacking one of the node's
  coordinates, or naming one twice (ambiguous); extra names and another order are fine;
* ``missing_field`` - an empty ``position``/``velocity``/``effort`` the node needs;
* ``stamp_not_advancing`` - a stamp at or before the last one used (zero, backward, repeated);
* ``stamp_future`` - a stamp more than :data:`FUTURE_TOLERANCE_S` ahead of the node's clock
  (checked only once that clock runs: under ``use_sim_time`` before the first ``/clock`` it
  reads 0). Accepted, such a stamp would make every later, correct one look old;
* ``bad_quaternion`` - a zero or non-finite orientation (a non-unit one is normalised);
* ``negative_time`` - a ``/clock`` message before the epoch (``sec < 0``), which rclpy's time
  source cannot hold (:meth:`SoftArmNode._guard_time_source`; any other clock, jumps back
  included, is applied);
* ``wrong_frame`` - a mocap pose whose header names a frame other than ik_node's
  ``mocap.frame_id``;
* ``stale`` - a pressure command that reached the VTEM driver after a silence longer than its
  watchdog, which the poll timer had not acted on (queued while the driver could not run):
  the driver latches instead of writing it, counted once per silence.

Nodes keep their older counters (``bad_state``, ``late``, ...) beside these.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from ...core.arrays import all_finite
from ..conversions import JointArrays, JointStateError, from_joint_state

#: largest magnitude accepted in any input value (SI units)
MAX_ABS = 1.0e6
#: how far (s) a stamp may lead the node's clock
FUTURE_TOLERANCE_S = 1.0
_FUTURE_NS = int(FUTURE_TOLERANCE_S * 1e9)


class InputRejected(ValueError):
    """An input the node cannot use; ``reason`` is one of the module's reason names."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class Rejects:
    """Counts per ``(input, reason)``; ``values()`` are the diagnostics keys."""

    def __init__(self) -> None:
        self._counts: dict[tuple[str, str], int] = {}

    def count(self, input_name: str, reason: str) -> None:
        key = (input_name, reason)
        self._counts[key] = self._counts.get(key, 0) + 1

    def total(self, input_name: Optional[str] = None) -> int:
        return sum(n for (name, _), n in self._counts.items()
                   if input_name is None or name == input_name)

    def values(self) -> dict[str, int]:
        return {f"rejects.{name}.{reason}": n for (name, reason), n in sorted(self._counts.items())}


def check_values(what: str, values: np.ndarray) -> None:
    """Raise :class:`InputRejected` unless every value of the 1-D ``values`` is finite and
    within ``MAX_ABS``.

    Every input of every node passes here, several times per tick, on arrays of a few values,
    where numpy's per-call cost is most of the work: both checks run on Python floats
    (:func:`~soft_dosmc_ros.core.arrays.all_finite`, then the largest magnitude)."""
    if not all_finite(values):
        raise InputRejected("non_finite", f"{what}: expected finite values, got {values.tolist()}")
    listed = values.tolist()
    if listed and max(map(abs, listed)) > MAX_ABS:
        raise InputRejected("out_of_range", f"{what}: expected |value| <= {MAX_ABS:g}, got "
                            f"{listed}")


def read_joint_state(msg, names: Sequence[str], need: Sequence[str],
                     optional: Sequence[str] = ()) -> JointArrays:
    """The fields of ``msg`` in the order of ``names``, checked: every field of ``need``
    present, every field of ``need`` and ``optional`` (when present) finite and in range.
    Raises :class:`InputRejected` with the reason otherwise."""
    try:
        arrays = from_joint_state(msg, names, (*need, *optional))
    except JointStateError as error:
        raise InputRejected(error.reason, str(error)) from None
    for field in need:
        if getattr(arrays, field) is None:
            raise InputRejected("missing_field", f"{field}: expected {len(names)} values, got none")
    for field in (*need, *optional):
        values = getattr(arrays, field)
        if values is not None:
            check_values(field, values)
    return arrays


def check_command(values, size: int) -> np.ndarray:
    """A pressure command (Pa) as a float array of ``size`` values, or :class:`InputRejected`
    (``wrong_length``, ``non_finite``). The range is not checked: every pressure consumer
    clamps to its own ceiling (the VTEM guard, the regulator model)."""
    command = np.asarray(values, dtype=float)
    if command.shape != (size,):
        raise InputRejected("wrong_length", f"expected {size} values (Pa), got {command.size}")
    if not np.isfinite(command).all():
        raise InputRejected("non_finite", f"expected finite values, got {command.tolist()}")
    return command


def check_stamp(stamp_ns: int, now_ns: int) -> None:
    """Raise ``stamp_future`` when ``stamp_ns`` leads a running clock (``now_ns > 0``) by
    more than ``FUTURE_TOLERANCE_S``."""
    if now_ns > 0 and stamp_ns - now_ns > _FUTURE_NS:
        raise InputRejected("stamp_future", f"stamp {stamp_ns * 1e-9:.3f} s is "
                            f"{(stamp_ns - now_ns) * 1e-9:.3g} s ahead of the clock")
