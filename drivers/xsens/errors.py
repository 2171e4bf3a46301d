"""Exceptions of the Xsens driver; each message names the port, the request and what came back."""

from __future__ import annotations


class XsensError(Exception):
    """Base class of every error raised by the Xsens driver and codec."""


class XbusFrameError(XsensError, ValueError):
    """Bytes that are not one well-formed Xbus frame."""


class MTData2Error(XsensError, ValueError):
    """An MTData2 payload that cannot be decoded (truncated packet, wrong size for a known item)."""


class XsensConnectionError(XsensError, ConnectionError):
    """The serial port cannot be opened, is busy, or was lost."""


class XsensTimeoutError(XsensError, TimeoutError):
    """The device did not answer a request in time."""


class XsensDeviceError(XsensError):
    """The device answered a request with an Error (0x42) message."""

    def __init__(self, message: str, code: int, request: str) -> None:
        super().__init__(message)
        self.code = code
        self.request = request


class XsensConfigurationError(XsensError):
    """The device accepted a request but reports a configuration other than the one asked for."""
