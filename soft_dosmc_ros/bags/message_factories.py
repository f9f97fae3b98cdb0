"""Build rosbags message objects of the project's message types without rclpy.

Offline tools (simulation, replay, tests) use these to write bags with
:meth:`soft_dosmc_ros.bags.BagWriter.write_message`. Times are integer nanoseconds,
quaternions are ``(x, y, z, w)`` like ``geometry_msgs/Quaternion``, float sequences become
``float64`` numpy arrays (what rosbags' CDR serializer expects).

Every function takes an optional ``typestore``; the default is one shared
``Stores.ROS2_JAZZY`` store (its classes are all that is needed to build messages).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = [
    "MOCAP4R2_DEFINITIONS",
    "clock",
    "diagnostic_array",
    "diagnostic_status",
    "float64_multi_array",
    "header",
    "joint_state",
    "pose_stamped",
    "tf_message",
    "time_msg",
    "transform_stamped",
]

#: Message definitions of ``mocap4r2_msgs/msg/RigidBodies`` and its parts (mocap4r2, Jazzy), in
#: ``.msg`` syntax: what a bag must carry so that rosbags can decode the type without the package
#: (``BagWriter.register_types`` / ``rosbags.typesys.get_types_from_msg``).
MOCAP4R2_DEFINITIONS: dict[str, str] = {
    "mocap4r2_msgs/msg/Marker": "int64 index\ngeometry_msgs/Point translation\n",
    "mocap4r2_msgs/msg/RigidBody": (
        "string rigid_body_name\nmocap4r2_msgs/Marker[] markers\ngeometry_msgs/Pose pose\n"),
    "mocap4r2_msgs/msg/RigidBodies": (
        "std_msgs/Header header\nuint32 frame_number\nmocap4r2_msgs/RigidBody[] rigidbodies\n"),
}

_NS = 1_000_000_000


@lru_cache(maxsize=1)
def _jazzy() -> Typestore:
    return get_typestore(Stores.ROS2_JAZZY)


def _cls(name: str, typestore: Typestore | None) -> Any:
    store = typestore if typestore is not None else _jazzy()
    return store.types[name]


def _vec3(values: Sequence[float], what: str) -> tuple[float, float, float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (3,):
        msg = f"{what}: expected 3 values, got shape {np.shape(values)}"
        raise ValueError(msg)
    return float(arr[0]), float(arr[1]), float(arr[2])


def _quat(values: Sequence[float], what: str) -> tuple[float, float, float, float]:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (4,):
        msg = f"{what}: expected 4 values (x, y, z, w), got shape {np.shape(values)}"
        raise ValueError(msg)
    return float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3])


def time_msg(stamp_ns: int, *, typestore: Typestore | None = None) -> Any:
    """``builtin_interfaces/msg/Time`` from integer nanoseconds (non-negative)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        msg = f"stamp_ns: expected a non-negative integer, got {stamp_ns}"
        raise ValueError(msg)
    return _cls("builtin_interfaces/msg/Time", typestore)(
        sec=stamp_ns // _NS, nanosec=stamp_ns % _NS)


def header(stamp_ns: int, frame_id: str = "", *, typestore: Typestore | None = None) -> Any:
    """``std_msgs/msg/Header``."""
    return _cls("std_msgs/msg/Header", typestore)(
        stamp=time_msg(stamp_ns, typestore=typestore), frame_id=str(frame_id))


def pose_stamped(stamp_ns: int, frame_id: str, position: Sequence[float],
                 orientation_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0), *,
                 typestore: Typestore | None = None) -> Any:
    """``geometry_msgs/msg/PoseStamped`` (position in m)."""
    px, py, pz = _vec3(position, "position")
    qx, qy, qz, qw = _quat(orientation_xyzw, "orientation_xyzw")
    pose = _cls("geometry_msgs/msg/Pose", typestore)(
        position=_cls("geometry_msgs/msg/Point", typestore)(x=px, y=py, z=pz),
        orientation=_cls("geometry_msgs/msg/Quaternion", typestore)(x=qx, y=qy, z=qz, w=qw),
    )
    return _cls("geometry_msgs/msg/PoseStamped", typestore)(
        header=header(stamp_ns, frame_id, typestore=typestore), pose=pose)


def transform_stamped(stamp_ns: int, frame_id: str, child_frame_id: str,
                      translation: Sequence[float],
                      rotation_xyzw: Sequence[float] = (0.0, 0.0, 0.0, 1.0), *,
                      typestore: Typestore | None = None) -> Any:
    """``geometry_msgs/msg/TransformStamped`` (translation in m)."""
    tx, ty, tz = _vec3(translation, "translation")
    qx, qy, qz, qw = _quat(rotation_xyzw, "rotation_xyzw")
    transform = _cls("geometry_msgs/msg/Transform", typestore)(
        translation=_cls("geometry_msgs/msg/Vector3", typestore)(x=tx, y=ty, z=tz),
        rotation=_cls("geometry_msgs/msg/Quaternion", typestore)(x=qx, y=qy, z=qz, w=qw),
    )
    return _cls("geometry_msgs/msg/TransformStamped", typestore)(
        header=header(stamp_ns, frame_id, typestore=typestore),
        child_frame_id=str(child_frame_id), transform=transform)


def tf_message(transforms: Iterable[Any], *, typestore: Typestore | None = None) -> Any:
    """``tf2_msgs/msg/TFMessage`` from ``TransformStamped`` objects."""
    return _cls("tf2_msgs/msg/TFMessage", typestore)(transforms=list(transforms))


def _f64(values: Iterable[float] | None) -> np.ndarray:
    if values is None:
        return np.empty(0, dtype=np.float64)
    return np.ascontiguousarray(np.asarray(values, dtype=np.float64).reshape(-1))


def joint_state(stamp_ns: int, names: Sequence[str], position: Iterable[float] | None = None,
                velocity: Iterable[float] | None = None, effort: Iterable[float] | None = None,
                *, frame_id: str = "", typestore: Typestore | None = None) -> Any:
    """``sensor_msgs/msg/JointState``; each of position/velocity/effort is empty or len(names)."""
    names = [str(n) for n in names]
    arrays = {"position": _f64(position), "velocity": _f64(velocity), "effort": _f64(effort)}
    for key, arr in arrays.items():
        if arr.size not in (0, len(names)):
            msg = f"{key}: expected 0 or {len(names)} values (one per name), got {arr.size}"
            raise ValueError(msg)
    return _cls("sensor_msgs/msg/JointState", typestore)(
        header=header(stamp_ns, frame_id, typestore=typestore), name=names, **arrays)


def float64_multi_array(values: Iterable[float], *, label: str | None = None,
                        typestore: Typestore | None = None) -> Any:
    """``std_msgs/msg/Float64MultiArray``; ``label`` adds one layout dimension."""
    data = _f64(values)
    dims = []
    if label is not None:
        dims.append(_cls("std_msgs/msg/MultiArrayDimension", typestore)(
            label=str(label), size=data.size, stride=data.size))
    layout = _cls("std_msgs/msg/MultiArrayLayout", typestore)(dim=dims, data_offset=0)
    return _cls("std_msgs/msg/Float64MultiArray", typestore)(layout=layout, data=data)


_LEVELS = {"ok": 0, "warn": 1, "error": 2, "stale": 3}


def diagnostic_status(name: str, level: int | str = 0, message: str = "",
                      values: Mapping[str, object] | None = None, *, hardware_id: str = "",
                      typestore: Typestore | None = None) -> Any:
    """``diagnostic_msgs/msg/DiagnosticStatus``; ``level`` 0..3 or ``"ok"``/``"warn"``/... ."""
    if isinstance(level, str):
        if level.lower() not in _LEVELS:
            msg = f"level: expected one of {sorted(_LEVELS)} or 0..3, got {level!r}"
            raise ValueError(msg)
        level = _LEVELS[level.lower()]
    if int(level) not in _LEVELS.values():
        msg = f"level: expected 0..3, got {level!r}"
        raise ValueError(msg)
    key_value = _cls("diagnostic_msgs/msg/KeyValue", typestore)
    kvs = [key_value(key=str(k), value=str(v)) for k, v in (values or {}).items()]
    return _cls("diagnostic_msgs/msg/DiagnosticStatus", typestore)(
        level=int(level), name=str(name), message=str(message),
        hardware_id=str(hardware_id), values=kvs)


def diagnostic_array(stamp_ns: int, statuses: Iterable[Any], *,
                     typestore: Typestore | None = None) -> Any:
    """``diagnostic_msgs/msg/DiagnosticArray`` from ``DiagnosticStatus`` objects."""
    return _cls("diagnostic_msgs/msg/DiagnosticArray", typestore)(
        header=header(stamp_ns, typestore=typestore), status=list(statuses))


def clock(stamp_ns: int, *, typestore: Typestore | None = None) -> Any:
    """``rosgraph_msgs/msg/Clock``."""
    return _cls("rosgraph_msgs/msg/Clock", typestore)(clock=time_msg(stamp_ns,
                                                                     typestore=typestore))
