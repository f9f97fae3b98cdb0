"""Exceptions of the core. Both derive from ``ValueError`` so callers may catch either."""


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range.

    The message names the dotted key, what was expected and what arrived.
    """


class DimensionError(ValueError):
    """An array argument has the wrong shape; the message names the argument and both shapes."""
