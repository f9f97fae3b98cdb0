"""The identified values as a ROS 2 parameter-file overlay, and overlays applied offline.

A node given ``--params-file SCENARIO --params-file identified.yaml`` takes every parameter
the second file sets (ROS merges parameter files in order, later values win, by parameter
name). :func:`apply_overlay` does the same for the offline tools, on the nested mappings.
Only identified values are written: a refused parameter keeps the scenario's value.
"""
from __future__ import annotations

import copy
from collections.abc import Mapping

from ..config import flatten_dotted, nest_dotted


def overlay_document(identification, arm) -> dict:
    """The overlay mapping: ``/**`` ``arm.<segment>.stiffness|damping|chambers.area_m2`` and
    ``sim_plant_node`` ``plant.regulator.time_constant_s`` (the simulated plant's regulator,
    when the regulator lag was identified)."""
    flat: dict = {}
    for fit in identification.segments:
        seg = arm.segments[arm.segment_names.index(fit.segment)]
        for kind, nominal in (("stiffness", seg.stiffness), ("damping", seg.damping)):
            values = [fit.value(f"{seg.name}.{kind}[{i}]") for i in range(seg.k)]
            if any(v is not None for v in values):
                flat[f"arm.{seg.name}.{kind}"] = [float(nominal[i]) if v is None else float(v)
                                                 for i, v in enumerate(values)]
        scale = fit.value(f"{seg.name}.area_scale")
        if scale is not None and seg.chambers is not None:
            flat[f"arm.{seg.name}.chambers.area_m2"] = float(seg.chambers.area_m2 * scale)
    document = {"/**": {"ros__parameters": nest_dotted(flat)}} if flat else {}
    reg = identification.regulator
    if reg is not None and reg.estimate.refused is None:
        document["sim_plant_node"] = {"ros__parameters": nest_dotted(
            {"plant.regulator.time_constant_s": float(reg.estimate.value)})}
    return document


def apply_overlay(document: Mapping, overlay: Mapping) -> dict:
    """``document`` with every parameter that ``overlay`` sets replaced, section by section
    (``/**``, node names), as ROS applies a second ``--params-file``. A new mapping: neither
    argument is modified."""
    out = copy.deepcopy(dict(document))
    for section, body in overlay.items():
        params = dict((body or {}).get("ros__parameters") or {})
        base = dict(((out.get(section) or {}).get("ros__parameters")) or {})
        flat = flatten_dotted(base)
        flat.update(flatten_dotted(params))
        out[section] = {"ros__parameters": nest_dotted(flat)}
    return out
