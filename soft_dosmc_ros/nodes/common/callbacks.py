"""Exception-safe callbacks (part of :mod:`soft_dosmc_ros.nodes.common`)."""
from __future__ import annotations

import traceback
from typing import Callable, Optional

import rclpy
import rclpy.logging


class CallbackStats:
    """Counts exceptions caught by :func:`guarded` wrappers (shared per node)."""

    def __init__(self) -> None:
        self.exceptions = 0
        self.last_error = ""
        self.by_name: dict[str, int] = {}

    def record(self, name: str, error: BaseException) -> int:
        self.exceptions += 1
        self.by_name[name] = self.by_name.get(name, 0) + 1
        self.last_error = f"{name}: {type(error).__name__}: {error}"
        return self.by_name[name]


def guarded(callback: Callable, *, logger=None, stats: Optional[CallbackStats] = None,
            name: Optional[str] = None, log_every: int = 100) -> Callable:
    """Wrap ``callback`` so an exception is logged and counted instead of escaping.

    An exception escaping an EventsExecutor callback hangs the process (it then ignores
    SIGTERM), so every subscription and timer of this package goes through this wrapper. The
    first failure is logged with its traceback, later ones every ``log_every`` occurrences.
    The wrapper exposes ``.exceptions`` (its own count) and ``.__wrapped__``.
    """
    label = name or getattr(callback, "__qualname__", repr(callback))
    log = logger if logger is not None else rclpy.logging.get_logger("guarded")

    def wrapper(*args, **kwargs):
        try:
            return callback(*args, **kwargs)
        except Exception as error:  # noqa: BLE001 - that is the point
            wrapper.exceptions += 1
            count = stats.record(label, error) if stats is not None else wrapper.exceptions
            if count == 1:
                log.error(f"exception in callback {label}: {type(error).__name__}: {error}\n"
                          + traceback.format_exc())
            elif count % log_every == 0:
                log.error(f"exception in callback {label} (x{count}): "
                          f"{type(error).__name__}: {error}")
            return None

    wrapper.exceptions = 0
    wrapper.__wrapped__ = callback
    wrapper.__name__ = getattr(callback, "__name__", "guarded")
    return wrapper
