"""Strict reading of nested configuration mappings (YAML files or ROS parameter dumps).

A ``Section`` wraps one mapping with its dotted path, hands out typed values, and at the end
refuses keys nobody asked for, so a typo in a YAML file is an error, not a silent default.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import ConfigError

_MISSING = object()


#: PyYAML's libyaml-based safe loader when PyYAML was built with it (same documents, same
#: Python objects: only the scanner/parser is C, the safe constructor is the same), else the
#: pure-Python one. Several times faster on the scenario files.
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def read_yaml(path: str | Path) -> dict:
    """Load a YAML file into a dict, with errors that name the file."""
    path = Path(path)
    try:
        with path.open("r", encoding="utf-8") as handle:
            data = yaml.load(handle, Loader=_SAFE_LOADER)  # noqa: S506 - a safe loader
    except FileNotFoundError as err:
        raise ConfigError(f"{path}: no such file") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return dict(data)


def ros_parameters(document: Mapping, node_name: str | None = None) -> dict:
    """Merge the ``/**`` section and (optionally) one node's section of a ROS parameter file.

    A mapping that is not a ROS parameter file (no ``ros__parameters`` anywhere) is returned
    unchanged, so the core accepts both shapes.
    """
    sections = [key for key, value in document.items()
                if isinstance(value, Mapping) and "ros__parameters" in value]
    if not sections:
        return dict(document)
    merged: dict = {}
    names = ["/**"] + ([node_name, "/" + node_name] if node_name else [])
    for name in names:
        if name in document:
            _deep_merge(merged, document[name]["ros__parameters"] or {})
    return merged


def _deep_merge(into: dict, update: Mapping) -> None:
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _deep_merge(into[key], value)
        elif isinstance(value, Mapping):
            into[key] = {}
            _deep_merge(into[key], value)
        else:
            into[key] = value


def nest_dotted(flat: Mapping[str, Any]) -> dict:
    """Turn ``{"arm.seg1.mass_kg": 0.3}`` (ROS parameter names) into nested mappings."""
    nested: dict = {}
    for name, value in flat.items():
        parts = name.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{name}: '{part}' is both a value and a group")
        node[parts[-1]] = value
    return nested


def flatten_dotted(nested: Mapping, prefix: str = "") -> dict:
    """Inverse of :func:`nest_dotted`: nested mappings to dotted names."""
    flat: dict = {}
    for key, value in nested.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_dotted(value, name + "."))
        else:
            flat[name] = value
    return flat


class Section:
    """Typed, strict access to one mapping. Call :meth:`finish` when done reading."""

    def __init__(self, data: Mapping | None, path: str = "") -> None:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ConfigError(f"{path or '<root>'}: expected a mapping, got {type(data).__name__}")
        self._data = dict(data)
        self._path = path
        self._used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self._path}.{name}" if self._path else name

    def has(self, name: str) -> bool:
        return name in self._data

    def _get(self, name: str, default: Any) -> Any:
        self._used.add(name)
        if name in self._data:
            return self._data[name]
        if default is _MISSING:
            raise ConfigError(f"{self.key(name)}: required key is missing")
        return default

    def section(self, name: str, *, optional: bool = False) -> "Section":
        value = self._get(name, {} if optional else _MISSING)
        return Section(value, self.key(name))

    def float(self, name: str, default: Any = _MISSING, *, min: float | None = None,
              max: float | None = None, positive: bool = False) -> float:
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{self.key(name)}: expected a float, got {value!r}")
        value = float(value)
        _check_range(self.key(name), value, min, max, positive)
        return value

    def int(self, name: str, default: Any = _MISSING, *, min: int | None = None,
            max: int | None = None) -> int:
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.key(name)}: expected an integer, got {value!r}")
        _check_range(self.key(name), value, min, max, False)
        return int(value)

    def bool(self, name: str, default: Any = _MISSING) -> bool:
        value = self._get(name, default)
        if not isinstance(value, bool):
            raise ConfigError(f"{self.key(name)}: expected true or false, got {value!r}")
        return value

    def str(self, name: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(name, default)
        if not isinstance(value, str):
            raise ConfigError(f"{self.key(name)}: expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(f"{self.key(name)}: expected one of {list(choices)}, got {value!r}")
        return value

    def str_list(self, name: str, default: Any = _MISSING) -> list[str]:
        value = self._get(name, default)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{self.key(name)}: expected a list of strings, got {value!r}")
        return list(value)

    def vector(self, name: str, default: Any = _MISSING, *, size: int | None = None,
               min: float | None = None, max: float | None = None,
               positive: bool = False, broadcast: bool = True) -> np.ndarray:
        """A float vector; a scalar is broadcast to ``size`` when ``broadcast`` is true."""
        value = self._get(name, default)
        key = self.key(name)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if size is None or not broadcast:
                raise ConfigError(f"{key}: expected a list of floats, got {value!r}")
            value = [float(value)] * size
        if not isinstance(value, (list, tuple, np.ndarray)) or any(
                isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer))
                for v in value):
            raise ConfigError(f"{key}: expected a list of floats, got {value!r}")
        array = np.asarray(value, dtype=float)
        if size is not None and array.shape != (size,):
            raise ConfigError(f"{key}: expected {size} values, got {array.size}")
        for item in array:
            _check_range(key, float(item), min, max, positive)
        return array

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        return self._get(name, default)

    def finish(self) -> None:
        unknown = sorted(set(self._data) - self._used)
        if unknown:
            names = ", ".join(self.key(k) for k in unknown)
            raise ConfigError(f"unknown key(s): {names}")


def _check_range(key: str, value: float, lo: float | None, hi: float | None, positive: bool) -> None:
    if not math.isfinite(value):
        raise ConfigError(f"{key}: expected a finite number, got {value!r}")
    if positive and not value > 0.0:
        raise ConfigError(f"{key}: expected a positive value, got {value!r}")
    if lo is not None and value < lo:
        raise ConfigError(f"{key}: expected a value >= {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{key}: expected a value <= {hi}, got {value!r}")
