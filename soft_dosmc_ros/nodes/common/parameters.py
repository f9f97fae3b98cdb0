"""Declared parameter groups (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

import array
import threading
from typing import Any, Callable, Optional, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.node import Node

from ...core.errors import ConfigError
from ...core.params import ParamSpec, parse_value

_STRICT_HINT = "ROS 2 parameters are strictly typed"


def _plain(value: Any) -> Any:
    """rclpy parameter value -> plain Python (array.array -> list)."""
    if isinstance(value, array.array):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    return value


def _ros_typed(spec: ParamSpec, key: str, value: Any) -> Any:
    """Apply rclpy's strict typing to a value of ``spec`` (our parameters use dynamic typing so
    that the rejection reason can name the parameter); returns a plain value for parse_value."""
    value = _plain(value)
    if value is None:
        raise ConfigError(f"{key}: a value is required (cannot be unset)")
    if spec.kind in ("float", "vector"):
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a float, got {value!r}")
        if isinstance(value, int):
            raise ConfigError(f"{key}: expected a float, got the integer {value!r}; {_STRICT_HINT}, "
                              f"write {value}.0")
        if spec.kind == "vector" and isinstance(value, list):
            if any(isinstance(v, bool) for v in value) or not all(isinstance(v, (int, float))
                                                               for v in value):
                raise ConfigError(f"{key}: expected a list of floats, got {value!r}")
            if any(isinstance(v, int) for v in value):
                fixed = "[" + ", ".join(f"{float(v)!r}" for v in value) + "]"
                raise ConfigError(f"{key}: expected a list of floats, got the integers {value!r}; "
                                  f"{_STRICT_HINT}, write {fixed}")
            return value
        if spec.kind == "float" and isinstance(value, list):
            raise ConfigError(f"{key}: expected a float, got {value!r}")
    if spec.kind == "int" and isinstance(value, float):
        raise ConfigError(f"{key}: expected an integer, got the float {value!r}; {_STRICT_HINT}")
    return value


def _ros_default(spec: ParamSpec, size: Optional[int]) -> Any:
    """The declared default of a spec as a value rclpy can type (floats stay floats)."""
    default = spec.default
    if spec.kind == "float":
        return float(default)
    if spec.kind == "vector":
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            return [float(default)] * size if size else float(default)
        return [float(v) for v in default]
    if spec.kind == "int":
        return int(default)
    return default


def _descriptor(spec: ParamSpec) -> ParameterDescriptor:
    kinds = {"float": "float", "vector": "list of floats (a single float broadcasts)",
             "bool": "bool", "int": "integer", "str": "string"}
    text = spec.description
    extra = []
    if spec.positive:
        extra.append("> 0")
    if spec.low is not None:
        extra.append(f">= {spec.low}")
    if spec.high is not None:
        extra.append(f"<= {spec.high}")
    if spec.choices:
        extra.append("one of " + ", ".join(spec.choices))
    descriptor = ParameterDescriptor(
        description=f"{text} [{kinds.get(spec.kind, spec.kind)}{'; ' + ', '.join(extra) if extra else ''}]",
        dynamic_typing=True)
    if spec.kind == "float" and (spec.low is not None or spec.high is not None):
        big = 1.7976931348623157e308
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(spec.low) if spec.low is not None else (0.0 if spec.positive else -big),
            to_value=float(spec.high) if spec.high is not None else big, step=0.0)]
    if spec.kind == "int" and (spec.low is not None or spec.high is not None):
        descriptor.integer_range = [IntegerRange(
            from_value=int(spec.low) if spec.low is not None else -(2 ** 63),
            to_value=int(spec.high) if spec.high is not None else 2 ** 63 - 1, step=0)]
    if spec.choices:
        descriptor.additional_constraints = "one of: " + ", ".join(spec.choices)
    return descriptor


class _ParamGroup:
    """Validated values of one ``declare_specs`` prefix plus the pending live update."""

    def __init__(self, prefix: str, specs: Sequence[ParamSpec], size: Optional[int],
                 values: dict) -> None:
        self.prefix = prefix
        self.specs = {spec.name: spec for spec in specs}
        self.size = size
        self.values = values
        self.pending: Optional[dict] = None
        self.lock = threading.Lock()

    def full_name(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def local_name(self, full: str) -> Optional[str]:
        if self.prefix:
            head = self.prefix + "."
            if not full.startswith(head):
                return None
            full = full[len(head):]
        return full if full in self.specs else None

    def parse(self, local: str, value: Any) -> Any:
        spec = self.specs[local]
        key = self.full_name(local)
        prefix = self.prefix + "." if self.prefix else ""
        return parse_value(spec, _ros_typed(spec, key, value), size=self.size, prefix=prefix)


def reject_unknown_groups(node: Node, allowed: set) -> None:
    """Refuse a parameter file that sets groups this node does not read (typos, wrong
    section): a ``ConfigError`` naming the groups and the allowed ones."""
    extra = sorted({name.split(".")[0] for name in node.get_parameters_by_prefix("")} - allowed)
    if extra:
        raise ConfigError(f"unknown parameter group(s) for {node.get_name()}: "
                          + ", ".join(extra) + f" (expected {sorted(allowed)})")


def read_only_except(node_name: str, live_prefixes: tuple = (),
                     declared: Optional[Callable[[str], bool]] = None) -> Callable:
    """A set-parameters callback that rejects every change except ``use_sim_time`` and
    names starting with ``live_prefixes`` (those are validated elsewhere). rclpy also runs
    the callback when a parameter is declared: with ``declared`` (the node's
    ``has_parameter``) a name not declared yet passes, so the callback may be installed
    before the node's last declaration."""
    def callback(parameters) -> SetParametersResult:
        for p in parameters:
            if declared is not None and not declared(p.name):
                continue                      # being declared, not changed
            if p.name != "use_sim_time" and not (live_prefixes and p.name.startswith(live_prefixes)):
                return SetParametersResult(successful=False, reason=(
                    f"{p.name}: read at start-up only; restart {node_name} to change it"))
        return SetParametersResult(successful=True)
    return callback
