"""Build a control law by name from a gains mapping: the one place that knows the names."""
from __future__ import annotations

from typing import Any, Mapping

from .common import Saturator
from .dosmc import PARAMS as DOSMC_PARAMS, Dosmc, DosmcGains
from .gc_pid import PARAMS as GC_PID_PARAMS, GcPid, GcPidGains
from .ismc import PARAMS as ISMC_PARAMS, Ismc, IsmcGains

LAWS = ("dosmc", "dosmc_nosat", "gc_pid", "ismc")
#: law name -> (gains section in the parameter file, ParamSpec tuple)
GAIN_SECTIONS = {"dosmc": ("dosmc", DOSMC_PARAMS), "dosmc_nosat": ("dosmc", DOSMC_PARAMS),
                 "gc_pid": ("gc_pid", GC_PID_PARAMS), "ismc": ("ismc", ISMC_PARAMS)}


def make_gains(name: str, mapping: Mapping[str, Any] | None, n: int, *, model=None,
               dt: float | None = None):
    """Validated gains of law ``name`` (``dosmc_nosat`` shares the ``dosmc`` gains).
    ``model`` (the law's nominal ``Arm``) and ``dt`` (the control period) resolve the gain
    rules (``dosmc.kappa1: "auto"``, :func:`.dosmc.resolve_gain_rules`); without them a rule
    is refused, naming the parameter."""
    if name in ("dosmc", "dosmc_nosat"):
        return DosmcGains.from_mapping(mapping, n, model=model, dt=dt)
    if name == "gc_pid":
        return GcPidGains.from_mapping(mapping, n)
    if name == "ismc":
        return IsmcGains.from_mapping(mapping, n)
    raise ValueError(f"controller: expected one of {list(LAWS)}, got {name!r}")


def make_law(name: str, gains, saturate: Saturator):
    """A law object from validated gains (see :func:`make_gains`)."""
    if name == "dosmc":
        return Dosmc(gains, saturate, use_saturation_law=True)
    if name == "dosmc_nosat":
        return Dosmc(gains, saturate, use_saturation_law=False)
    if name == "gc_pid":
        return GcPid(gains, saturate)
    if name == "ismc":
        return Ismc(gains, saturate)
    raise ValueError(f"controller: expected one of {list(LAWS)}, got {name!r}")
