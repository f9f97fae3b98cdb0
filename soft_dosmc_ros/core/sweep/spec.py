"""The SPEC grammar of ``soft-dosmc sweep --vary KEY=SPEC``: how one parameter varies.

Random specs draw one value per sample; a grid spec enumerates its points::

    uniform(lo,hi)      lo <= x < hi, uniform                         lo < hi
    normal(mean,std)    Gaussian                                      std > 0
    loguniform(lo,hi)   log x uniform on [log lo, log hi)             0 < lo < hi
    rel(f)              the file's value times a factor uniform on
                        [1 - f, 1 + f)                                0 < f < 1
    grid(lo,hi,n)       n points evenly spaced, lo and hi included    lo < hi, n >= 2
    loggrid(lo,hi,n)    n points evenly spaced in log x (a gain over  0 < lo < hi, n >= 2
                        decades: loggrid(4,4096,6) is 4, 16, ..., 4096)
    choice(a,b,...)     one of the listed values, equally likely      at least one value

``choice`` takes numbers, ``true``/``false`` or words (``choice(rk4,semi_implicit_euler)``);
an integer stays an integer (``choice(0,1,2)`` for ``delay_steps``). Every other argument is a
finite number. :func:`parse_spec` refuses anything else with a ``ConfigError`` that quotes
the spec.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigError

RANDOM_KINDS = ("uniform", "normal", "loguniform", "rel", "choice")
GRID_KINDS = ("grid", "loggrid")
KINDS = RANDOM_KINDS + GRID_KINDS
_ARITY = {"uniform": 2, "normal": 2, "loguniform": 2, "rel": 1, "grid": 3, "loggrid": 3}
_CALL = re.compile(r"^\s*([A-Za-z_]+)\s*\((.*)\)\s*$", re.DOTALL)
_INT = re.compile(r"^[+-]?\d+$")


@dataclass(frozen=True)
class Spec:
    """One parsed SPEC: ``kind`` (one of :data:`KINDS`), its arguments, and the text it came
    from (kept for messages and for the sweep's record)."""

    kind: str
    args: tuple
    text: str

    @property
    def is_grid(self) -> bool:
        return self.kind in GRID_KINDS

    @property
    def relative(self) -> bool:
        """True when the value is a factor on the file's value (``rel``)."""
        return self.kind == "rel"

    def grid_points(self) -> list[float]:
        """The points of a ``grid`` or ``loggrid`` spec, lo and hi exact."""
        lo, hi, n = self.args
        if self.kind == "loggrid":
            points = [float(v) for v in np.geomspace(lo, hi, n)]
        else:
            points = [float(v) for v in np.linspace(lo, hi, n)]
        points[0], points[-1] = float(lo), float(hi)
        return points

    def draw(self, rng: np.random.Generator) -> Any:
        """One value of a random spec from ``rng`` (a ``rel`` spec gives the factor)."""
        kind, a = self.kind, self.args
        if kind == "uniform":
            return float(rng.uniform(a[0], a[1]))
        if kind == "normal":
            return float(rng.normal(a[0], a[1]))
        if kind == "loguniform":
            return float(math.exp(rng.uniform(math.log(a[0]), math.log(a[1]))))
        if kind == "rel":
            return float(rng.uniform(1.0 - a[0], 1.0 + a[0]))
        if kind == "choice":
            return a[int(rng.integers(len(a)))]
        raise ValueError(f"{self.text}: a grid spec is enumerated, not drawn")

    def probes(self) -> list:
        """The values the sweep tries on the scenario before any run: the ends of a range,
        the mean of a normal, every grid point and every choice."""
        kind, a = self.kind, self.args
        if kind in ("uniform", "loguniform"):
            return [float(a[0]), float(a[1])]
        if kind == "normal":
            return [float(a[0])]
        if kind == "rel":
            return [1.0 - a[0], 1.0 + a[0]]
        if self.is_grid:
            return self.grid_points()
        return list(a)


def _word(text: str) -> Any:
    """A ``choice`` argument: int, float, bool or a (possibly quoted) string."""
    text = text.strip()
    if _INT.match(text):
        return int(text)
    try:
        value = float(text)
    except ValueError:
        pass
    else:
        if not math.isfinite(value):
            raise ValueError(f"{text!r} is not a finite number")
        return value
    if text in ("true", "false"):
        return text == "true"
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        text = text[1:-1]
    if not text:
        raise ValueError("an empty value")
    return text


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{text.strip()!r} is not a finite number")
    return value


def parse_spec(text: Any, *, where: str = "spec") -> Spec:
    """Parse one SPEC (module doc). ``where`` names the key in the error, e.g.
    ``"--vary sim_plant_node.plant.scale.mass"``. Raises ConfigError."""
    if not isinstance(text, str):
        raise ConfigError(f"{where}: expected a spec string such as 'rel(0.2)', got {text!r}")
    match = _CALL.match(text)
    if match is None:
        raise ConfigError(f"{where}: expected KIND(ARGS) with KIND one of {list(KINDS)}, got "
                          f"{text!r}")
    kind, body = match.group(1), match.group(2)
    if kind not in KINDS:
        raise ConfigError(f"{where}: unknown spec kind {kind!r} in {text!r}; expected one of "
                          f"{list(KINDS)}")
    parts = [p for p in body.split(",")]
    if len(parts) == 1 and not parts[0].strip():
        parts = []
    try:
        if kind == "choice":
            if not parts:
                raise ValueError("choice needs at least one value")
            args = tuple(_word(p) for p in parts)
        else:
            if len(parts) != _ARITY[kind]:
                raise ValueError(f"{kind} takes {_ARITY[kind]} argument(s), got {len(parts)}")
            if kind in GRID_KINDS:
                if not _INT.match(parts[2].strip()):
                    raise ValueError(f"the point count {parts[2].strip()!r} is not an integer")
                args = (_number(parts[0]), _number(parts[1]), int(parts[2]))
            else:
                args = tuple(_number(p) for p in parts)
            _check_args(kind, args)
    except ValueError as err:
        raise ConfigError(f"{where}: invalid spec {text!r}: {err}") from None
    return Spec(kind, args, text.strip())


def _check_args(kind: str, args: tuple) -> None:
    if kind in ("uniform", "loguniform", *GRID_KINDS) and not args[0] < args[1]:
        raise ValueError(f"expected lo < hi, got lo={args[0]!r}, hi={args[1]!r}")
    if kind in ("loguniform", "loggrid") and not args[0] > 0.0:
        raise ValueError(f"expected 0 < lo, got lo={args[0]!r}")
    if kind == "normal" and not args[1] > 0.0:
        raise ValueError(f"expected std > 0, got {args[1]!r}")
    if kind == "rel" and not 0.0 < args[0] < 1.0:
        raise ValueError(f"expected 0 < f < 1, got {args[0]!r}")
    if kind in GRID_KINDS and args[2] < 2:
        raise ValueError(f"expected at least 2 points, got {args[2]}")
