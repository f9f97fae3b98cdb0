"""numpy <-> standard ROS message conversions used on the 100 Hz path.

Every function here is a thin, allocation-light translation: no validation beyond what is
needed to avoid silently wrong data (missing joint names, mismatched lengths, a zero
quaternion). Finite-value checks belong to the callers (see ARCHITECTURE.md, "Never let a NaN
reach a valve").

Conventions:

* arrays coming out are fresh ``float64`` numpy arrays (never views into a message, so a message
  can be reused or released by the middleware);
* stamps are ``builtin_interfaces/Time`` or integer nanoseconds (``stamp_to_ns``/``ns_to_stamp``);
* poses and transforms map to homogeneous ``(4, 4)`` matrices; quaternions are (x, y, z, w) in
  the messages, normalised on the way in.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseStamped, TransformStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

__all__ = [
    "JointArrays", "JointStateError", "JOINT_FIELDS", "joint_state", "from_joint_state",
    "pose_to_matrix",
    "matrix_to_pose",
    "transform_to_matrix", "quaternion_to_matrix", "matrix_to_quaternion", "float_array",
    "from_float_array", "stamp_to_ns", "ns_to_stamp",
]

_NS = 1_000_000_000


class JointStateError(ValueError):
    """A ``JointState`` that cannot be read; ``reason`` is ``missing_name``,
    ``duplicate_name`` or ``wrong_length`` (the reason names of ``common.rejects``)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class JointArrays(NamedTuple):
    """Fields of a ``JointState`` reordered to a requested name order; ``None`` when empty."""

    position: Optional[np.ndarray]
    velocity: Optional[np.ndarray]
    effort: Optional[np.ndarray]


# --------------------------------------------------------------------------------------------
# time


def stamp_to_ns(stamp: Time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return stamp.sec * _NS + stamp.nanosec


def ns_to_stamp(ns: int, out: Optional[Time] = None) -> Time:
    """Integer nanoseconds (>= 0) -> ``builtin_interfaces/Time`` (filled into ``out`` if given)."""
    ns = int(ns)
    if ns < 0:
        raise ValueError(f"ns_to_stamp: expected a non-negative time in ns, got {ns}")
    stamp = Time() if out is None else out
    stamp.sec, stamp.nanosec = divmod(ns, _NS)
    return stamp


def _as_stamp(stamp) -> Time:
    if isinstance(stamp, Time):
        return stamp
    if isinstance(stamp, (int, np.integer)):
        return ns_to_stamp(int(stamp))
    # rclpy.time.Time
    to_msg = getattr(stamp, "to_msg", None)
    if to_msg is not None:
        return to_msg()
    raise TypeError(f"stamp: expected builtin_interfaces/Time, rclpy Time or int ns, got "
                    f"{type(stamp).__name__}")


# --------------------------------------------------------------------------------------------
# JointState


def _float_list(name: str, values, size: int) -> list:
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.shape[0] != size:
        raise ValueError(f"joint_state: {name} has shape {array.shape}, expected ({size},)")
    return array.tolist()


def joint_state(names: Sequence[str], stamp, position=None, velocity=None, effort=None,
                frame_id: str = "") -> JointState:
    """Build a ``JointState``; each of position/velocity/effort is optional (left empty).

    ``stamp`` is a ``builtin_interfaces/Time``, an ``rclpy.time.Time`` or int nanoseconds.
    Pass ``names`` as a list you keep around to avoid re-building it every tick.
    """
    msg = JointState()
    msg.header.stamp = _as_stamp(stamp)
    if frame_id:
        msg.header.frame_id = frame_id
    msg.name = names if isinstance(names, list) else list(names)
    n = len(msg.name)
    if position is not None:
        msg.position = _float_list("position", position, n)
    if velocity is not None:
        msg.velocity = _float_list("velocity", velocity, n)
    if effort is not None:
        msg.effort = _float_list("effort", effort, n)
    return msg


#: the array fields of a ``JointState``, in message order
JOINT_FIELDS = ("position", "velocity", "effort")


#: (message names, requested names) -> the message index of each requested name, or None
#: when the message is in the requested order: a node reads the same few name lists at
#: every tick (the observer and the controller take 2 of ik_node's 4 coordinates)
_ORDERS: dict = {}
_ORDERS_MAX = 64


def _order(msg_names, names) -> Optional[tuple]:
    key = (tuple(msg_names), tuple(names))
    order = _ORDERS.get(key, False)
    if order is not False:
        return order
    if key[0] == key[1]:
        order = None
    else:
        index = {name: i for i, name in enumerate(key[0])}
        if len(index) != len(key[0]):
            repeated = sorted({name for name in key[0] if key[0].count(name) > 1})
            raise JointStateError("duplicate_name", "from_joint_state: joint name(s) "
                                  + ", ".join(repeated) + " given more than once")
        missing = [name for name in names if name not in index]
        if missing:
            raise JointStateError("missing_name", "from_joint_state: missing joint name(s) "
                                  + ", ".join(missing) + f" (message has {list(msg_names)})")
        order = tuple(index[name] for name in names)
    if len(_ORDERS) >= _ORDERS_MAX:
        _ORDERS.clear()
    _ORDERS[key] = order
    return order


def from_joint_state(msg: JointState, names: Sequence[str],
                     fields: Sequence[str] = JOINT_FIELDS) -> JointArrays:
    """Extract position/velocity/effort in the order of ``names``.

    Extra names in the message are ignored; missing or repeated ones, and a field whose length
    is not the number of names, raise :class:`JointStateError` (a ``ValueError``) naming them.
    Only the fields named in ``fields`` are converted (the others come back None, their length
    still checked): a node reads one or two of the three on the 100 Hz path. Where each name
    sits in a message is worked out once per pair of name lists.
    """
    msg_names = msg.name
    order = None if msg_names == names else _order(msg_names, names)
    size = len(msg_names)
    out = [None, None, None]
    for i, field in enumerate(JOINT_FIELDS):
        values = getattr(msg, field)
        if len(values) == 0:
            continue
        if len(values) != size:
            raise JointStateError("wrong_length", f"from_joint_state: {field} has {len(values)} "
                                  f"values for {size} names")
        if field in fields:
            out[i] = np.array(values if order is None else [values[j] for j in order],
                              dtype=float)
    return JointArrays(*out)


# --------------------------------------------------------------------------------------------
# rotations


def _rotation_rows(x: float, y: float, z: float, w: float) -> tuple:
    """The rows of the unit rotation matrix of a quaternion (normalised here), as floats."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not norm > 1e-12 or not math.isfinite(norm):
        raise ValueError(f"quaternion: expected a non-zero finite quaternion, got "
                         f"({x}, {y}, {z}, {w})")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return ((1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)),
            (2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)),
            (2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)))


def quaternion_to_matrix(x: float, y: float, z: float, w: float,
                         out: Optional[np.ndarray] = None) -> np.ndarray:
    """Unit rotation matrix of a quaternion (normalised here); ``out`` is a (3, 3) view or None."""
    rows = _rotation_rows(x, y, z, w)
    if out is None:
        return np.array(rows)
    out[...] = rows
    return out


def matrix_to_quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix, w >= 0 (numerically robust branch selection)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w = 0.25 * s
        x = (m[2, 1] - m[1, 2]) / s
        y = (m[0, 2] - m[2, 0]) / s
        z = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        w = (m[2, 1] - m[1, 2]) / s
        x = 0.25 * s
        y = (m[0, 1] + m[1, 0]) / s
        z = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        w = (m[0, 2] - m[2, 0]) / s
        x = (m[0, 1] + m[1, 0]) / s
        y = 0.25 * s
        z = (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        w = (m[1, 0] - m[0, 1]) / s
        x = (m[0, 2] + m[2, 0]) / s
        y = (m[1, 2] + m[2, 1]) / s
        z = 0.25 * s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    sign = -1.0 if w < 0.0 else 1.0
    return (sign * x / norm, sign * y / norm, sign * z / norm, sign * w / norm)


def _homogeneous(px, py, pz, q, out: Optional[np.ndarray]) -> np.ndarray:
    # built from Python floats in one array call: on the mocap path, per pose, element-wise
    # writes into a numpy view cost more than the arithmetic
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = _rotation_rows(q.x, q.y, q.z, q.w)
    values = [r00, r01, r02, float(px), r10, r11, r12, float(py), r20, r21, r22, float(pz),
              0.0, 0.0, 0.0, 1.0]
    if out is None:
        return np.array(values).reshape(4, 4)
    out[...] = np.reshape(values, (4, 4))
    return out


def pose_to_matrix(pose, out: Optional[np.ndarray] = None) -> np.ndarray:
    """``PoseStamped`` or ``Pose`` -> (4, 4) homogeneous matrix (quaternion normalised)."""
    if isinstance(pose, PoseStamped):
        pose = pose.pose
    p = pose.position
    return _homogeneous(p.x, p.y, p.z, pose.orientation, out)


def transform_to_matrix(transform, out: Optional[np.ndarray] = None) -> np.ndarray:
    """``TransformStamped`` or ``Transform`` -> (4, 4) homogeneous matrix."""
    if isinstance(transform, TransformStamped):
        transform = transform.transform
    t = transform.translation
    return _homogeneous(t.x, t.y, t.z, transform.rotation, out)


def matrix_to_pose(matrix: np.ndarray, out: Optional[Pose] = None) -> Pose:
    """(4, 4) homogeneous matrix -> ``Pose`` (filled into ``out`` if given)."""
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (4, 4):
        raise ValueError(f"matrix_to_pose: expected a (4, 4) matrix, got {matrix.shape}")
    pose = Pose() if out is None else out
    pose.position.x = float(matrix[0, 3])
    pose.position.y = float(matrix[1, 3])
    pose.position.z = float(matrix[2, 3])
    x, y, z, w = matrix_to_quaternion(matrix[:3, :3])
    q = pose.orientation
    q.x, q.y, q.z, q.w = x, y, z, w
    return pose


# --------------------------------------------------------------------------------------------
# Float64MultiArray


def float_array(values) -> Float64MultiArray:
    """1-D values -> ``Float64MultiArray`` (empty layout, as ros2_control forward controllers use)."""
    msg = Float64MultiArray()
    array = np.asarray(values, dtype=float)
    if array.ndim != 1:
        raise ValueError(f"float_array: expected a 1-D array, got shape {array.shape}")
    msg.data = array.tolist()
    return msg


def from_float_array(msg: Float64MultiArray) -> np.ndarray:
    """``Float64MultiArray`` -> fresh float64 array."""
    return np.array(msg.data, dtype=float)


def transform_stamped(stamp, parent: str, child: str, matrix: np.ndarray) -> TransformStamped:
    """One ``TransformStamped``: ``child`` in ``parent`` from a (4, 4) matrix."""
    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.child_frame_id = child
    t = msg.transform.translation
    t.x, t.y, t.z = (float(v) for v in matrix[:3, 3])
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = matrix_to_quaternion(matrix[:3, :3])
    return msg
