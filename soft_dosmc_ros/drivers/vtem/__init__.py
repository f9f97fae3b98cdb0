"""Festo VTEM motion terminal: register map, Modbus client, command guard, driver, emulator.

Layers (each importable and testable without ROS):

* :mod:`.registers` - constants and pure address / bit-packing functions;
* :mod:`.client` - :class:`VtemClient`, synchronous Modbus TCP (pymodbus);
* :mod:`.safety` - :class:`CommandGuard`, watchdog / validity / rate / clamp, time as argument;
* :mod:`.driver` - :class:`VtemDriver`, client + guard + channel map + reconnect;
* :mod:`.emulator` - Modbus TCP emulator of the terminal (``vtem_emulator`` executable).

Only the pure modules are imported eagerly, so that ``safety`` works without pymodbus and
``python -m soft_dosmc_ros.drivers.vtem.emulator`` does not import itself twice.
"""
from .errors import VtemDeviceError, VtemError
from .registers import (
    DEFAULT_CONVENTION,
    LITERAL_CONVENTION,
    OFFSET_CONVENTION,
    AddressConvention,
    SlotStatus,
)
from .safety import CommandGuard, GuardDecision, RearmResult

__all__ = [
    "AddressConvention", "CommandGuard", "DEFAULT_CONVENTION", "GuardDecision",
    "LITERAL_CONVENTION", "OFFSET_CONVENTION", "RearmResult", "SlotStatus", "VtemClient",
    "VtemDeviceError", "VtemDriver", "VtemError", "ChannelMap",
]


def __getattr__(name):
    # Lazy: these import pymodbus.
    if name == "VtemClient":
        from .client import VtemClient
        return VtemClient
    if name in ("VtemDriver", "ChannelMap"):
        from . import driver
        return getattr(driver, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
