"""Errors of the digitizer link.  Each names the port and what to do about it."""
from __future__ import annotations

from ..errors import ReflectLabError


class LinkError(ReflectLabError):
    """Base class: the digitizer link failed."""


class NoDeviceError(LinkError):
    """The port cannot be opened, or nothing answers the handshake on it."""


class LinkTimeout(LinkError):
    """A request went unanswered through every retry."""


class Disconnected(LinkError):
    """The link went away (unplug, device silent too long) and did not come back in time."""


class ChecksumError(LinkError):
    """The whole-scan checksum failed on every attempt."""


class ProtocolError(LinkError):
    """The device speaks another protocol version or sent something malformed."""


class DeviceError(LinkError):
    """The device answered with an ERROR reply.

    Attributes
    ----------
    code : int
        The device's error code.
    code_name : str
        Its name (``BUSY``, ``NO_SCAN``, ...).
    text : str
        The device's own explanation.
    """

    def __init__(self, message: str, code: int, code_name: str, text: str) -> None:
        super().__init__(message)
        self.code = code
        self.code_name = code_name
        self.text = text
