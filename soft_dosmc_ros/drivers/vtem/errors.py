"""Exceptions of the VTEM driver."""


class VtemError(RuntimeError):
    """A VTEM operation failed: Modbus/socket error, exception response, or a state timeout.

    The message names the operation, the Modbus (PDU) address and what was seen; the original
    pymodbus or socket exception, if any, is chained as ``__cause__``.
    """


class VtemDeviceError(VtemError):
    """The terminal answered a request with a Modbus exception reply: the link itself works."""
