"""Exception hierarchy of the drivers layer (wire protocol, serial link, board driver).

Errors the user can fix (no device at the port, port busy, wrong firmware) are also
:class:`~rehabdata.errors.UserError`, so the CLI prints one line naming the port and exits 2.
The decoder never raises on bad input: it counts it (see :mod:`rehabdata.drivers.protocol`).
"""

from __future__ import annotations

from rehabdata.errors import RehabError, UserError


class DriverError(RehabError):
    """Base of every error raised by the drivers layer."""


class ProtocolError(DriverError):
    """A message cannot be encoded (a value does not fit its field)."""


class LinkError(DriverError):
    """The serial link failed (device vanished, write failed)."""

    def __init__(self, message: str, port: str = "") -> None:
        super().__init__(message)
        self.port = port


class NoDeviceError(LinkError, UserError):
    """Nothing is connected at the port (no such file, no listener)."""


class PortBusyError(LinkError, UserError):
    """The port exists but another process holds it."""


class HandshakeError(LinkError, UserError):
    """The device did not answer the handshake: not a rehabdata board, or not powered."""


class ProtocolVersionError(LinkError, UserError):
    """The board speaks a different protocol version."""


class BoardFaultError(DriverError):
    """A request to the board failed (zeroing refused, board fault latched)."""
