"""One typed description per tunable parameter (gains, limits), shared by YAML loading,
ROS parameter declaration (description + range) and live validation.

A law module lists its parameters as ``ParamSpec`` entries; ``parse_params`` turns a mapping
into a validated dict, and the ROS layer turns each spec into a ``ParameterDescriptor``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import ConfigError


@dataclass(frozen=True)
class ParamSpec:
    """A parameter: ``kind`` is ``"float"``, ``"vector"`` (per coordinate, a scalar broadcasts),
    ``"bool"``, ``"int"`` or ``"str"``. ``low``/``high`` bound every element (inclusive) and
    ``positive`` demands ``> 0``."""

    name: str
    kind: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    positive: bool = False
    choices: tuple[str, ...] | None = None


def _check_number(key: str, value: Any, spec: ParamSpec) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f"{key}: expected a float, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{key}: expected a finite number, got {value!r}")
    if spec.positive and not value > 0.0:
        raise ConfigError(f"{key}: expected a positive value, got {value!r}")
    if spec.low is not None and value < spec.low:
        raise ConfigError(f"{key}: expected a value >= {spec.low}, got {value!r}")
    if spec.high is not None and value > spec.high:
        raise ConfigError(f"{key}: expected a value <= {spec.high}, got {value!r}")
    return value


def parse_value(spec: ParamSpec, value: Any, *, size: int | None = None, prefix: str = "") -> Any:
    """Validate one value against its spec; vectors become float arrays of length ``size``."""
    key = prefix + spec.name
    if spec.kind == "float":
        return _check_number(key, value, spec)
    if spec.kind == "vector":
        if isinstance(value, (int, float, np.floating)) and not isinstance(value, bool):
            if size is None:
                raise ConfigError(f"{key}: expected a list of floats, got {value!r}")
            value = [value] * size
        if not isinstance(value, (list, tuple, np.ndarray)):
            raise ConfigError(f"{key}: expected a list of floats, got {value!r}")
        if size is not None and len(value) != size:
            raise ConfigError(f"{key}: expected {size} values, got {len(value)}")
        return np.array([_check_number(key, v, spec) for v in value], dtype=float)
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        _check_number(key, value, spec)
        return int(value)
    if spec.kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        if spec.choices is not None and value not in spec.choices:
            raise ConfigError(f"{key}: expected one of {list(spec.choices)}, got {value!r}")
        return value
    raise ConfigError(f"{key}: unknown parameter kind {spec.kind!r}")


def parse_params(specs: Sequence[ParamSpec], values: Mapping[str, Any] | None, *,
                 size: int | None = None, prefix: str = "", strict: bool = True) -> dict:
    """Validate a mapping against ``specs``; missing entries take the default.

    Unknown keys are an error when ``strict``. ``prefix`` (e.g. ``"dosmc."``) is only used to
    name keys in messages.
    """
    values = dict(values or {})
    known = {spec.name for spec in specs}
    if strict:
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError("unknown key(s): " + ", ".join(prefix + k for k in unknown))
    out = {}
    for spec in specs:
        out[spec.name] = parse_value(spec, values.get(spec.name, spec.default), size=size,
                                     prefix=prefix)
    return out
