"""Summaries of a bag: topics, counts, rates and gaps (dropped frames).

A *gap* on a topic is an interval between consecutive receive times longer than
``GAP_FACTOR`` (1.5) times the topic's median interval, e.g. dropped mocap frames. Topics with
fewer than three messages have no median period worth the name and report no gaps.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from os import PathLike
from typing import Any, TextIO

import numpy as np

from .errors import BagError
from .reader import open_bag

__all__ = ["GAP_FACTOR", "bag_info", "bag_info_command", "format_bag_info", "gap_stats"]

GAP_FACTOR = 1.5


def gap_stats(recv_ns: np.ndarray, factor: float = GAP_FACTOR) -> dict[str, Any]:
    """Rate and gaps of one topic from its sorted receive times (ns).

    Returns ``count``, ``rate_hz`` (mean: (n - 1) / span, 0 if undefined),
    ``median_period_s``, ``gap_count``, ``longest_gap_s``, ``longest_gap_at_s`` (receive time
    of the message that ends the longest gap, s since the topic's first message) and
    ``missing_estimate`` (messages that would fit into the gaps at the median period).
    """
    t = np.asarray(recv_ns, dtype=np.int64)
    out: dict[str, Any] = {
        "count": int(t.size), "rate_hz": 0.0, "median_period_s": None, "gap_count": 0,
        "longest_gap_s": None, "longest_gap_at_s": None, "missing_estimate": 0,
    }
    if t.size >= 2:
        span = float(t[-1] - t[0]) * 1e-9
        out["rate_hz"] = (t.size - 1) / span if span > 0 else 0.0
    if t.size < 3:
        return out
    dt = np.diff(t).astype(np.float64) * 1e-9
    median = float(np.median(dt))
    out["median_period_s"] = median
    if median <= 0.0:
        return out
    gaps = dt > factor * median
    if gaps.any():
        idx = int(np.argmax(np.where(gaps, dt, -np.inf)))
        out["gap_count"] = int(gaps.sum())
        out["longest_gap_s"] = float(dt[idx])
        out["longest_gap_at_s"] = float(t[idx + 1] - t[0]) * 1e-9
        out["missing_estimate"] = int(np.sum(np.round(dt[gaps] / median) - 1))
    return out


def bag_info(path: str | PathLike[str]) -> dict[str, Any]:
    """Describe a bag (raises :class:`BagError` when it cannot be read).

    Keys: ``path``, ``storage``, ``ros_distro``, ``clean``, ``warnings``, ``message_count``,
    ``start_ns``, ``end_ns``, ``duration_s``, ``topics`` (list, sorted by name, of dicts with
    ``name``, ``type``, ``reliability`` and the :func:`gap_stats` keys).
    """
    with open_bag(path) as bag:
        stamps: dict[str, list[int]] = {name: [] for name in bag.topics}
        for msg in bag.messages():
            stamps[msg.topic].append(msg.recv_ns)
        topics = []
        for name, summary in bag.topics.items():
            entry = {"name": name, "type": summary.msgtype, "reliability": summary.reliability}
            entry.update(gap_stats(np.asarray(stamps[name], dtype=np.int64)))
            topics.append(entry)
        return {
            "path": str(bag.path),
            "storage": bag.storage,
            "ros_distro": bag.ros_distro,
            "clean": bag.clean,
            "warnings": list(bag.warnings),
            "message_count": sum(len(v) for v in stamps.values()),
            "start_ns": bag.start_ns,
            "end_ns": bag.end_ns,
            "duration_s": (bag.end_ns - bag.start_ns) * 1e-9,
            "topics": topics,
        }


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def format_bag_info(info: Mapping[str, Any]) -> str:
    """A human-readable report of :func:`bag_info`'s result."""
    lines = [
        f"bag:        {info['path']}",
        f"storage:    {info['storage']}   ros_distro: {info.get('ros_distro') or '-'}   "
        f"closed cleanly: {'yes' if info.get('clean', True) else 'no'}",
        f"messages:   {info['message_count']}",
        f"duration:   {info['duration_s']:.3f} s",
    ]
    lines.extend(f"warning:    {text}" for text in info.get("warnings", ()))
    header = ("topic", "type", "qos", "count", "rate Hz", "gaps", "longest s", "at s")
    rows = [header]
    for t in info["topics"]:
        rows.append((
            t["name"], t["type"], t.get("reliability") or "-", str(t["count"]),
            _fmt(t["rate_hz"], ".2f"), str(t["gap_count"]), _fmt(t["longest_gap_s"], ".4f"),
            _fmt(t["longest_gap_at_s"], ".3f"),
        ))
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    numeric = {3, 4, 5, 6, 7}
    lines.append("")
    for k, row in enumerate(rows):
        cells = [cell.rjust(widths[i]) if i in numeric else cell.ljust(widths[i])
                 for i, cell in enumerate(row)]
        lines.append("  ".join(cells).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def bag_info_command(path: str | PathLike[str], *, out: TextIO | None = None,
                     err: TextIO | None = None) -> int:
    """Print :func:`format_bag_info` of ``path``; 0 on success, 1 with ``error: ...`` on
    stderr when the bag cannot be read."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # they are part of the printed report
            info = bag_info(path)
    except BagError as exc:
        print(f"error: {exc}", file=err)
        return 1
    except OSError as exc:  # e.g. permission denied in a corner not translated yet
        print(f"error: bag {str(path)!r}: {exc}", file=err)
        return 1
    print(format_bag_info(info), file=out)
    return 0
