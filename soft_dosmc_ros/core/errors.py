"""Exceptions of the core. All derive from ``ValueError`` so callers may catch any of them."""


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range.

    The message names the dotted key, what was expected and what arrived.
    """


class DimensionError(ValueError):
    """An array argument has the wrong shape; the message names the argument and both shapes."""


class SimulationError(ValueError):
    """The simulated arm left the range where its model holds (a non-finite state, a segment
    shortened to zero length, a singular inertia); the message says when and how."""
