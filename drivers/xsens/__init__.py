"""Xsens MTi driver: the Xbus codec (framing, messages, MTData2) and `XsensImu` over pyserial."""

from drivers.xsens.device import DEFAULT_OUTPUTS, SELECTABLE_OUTPUTS, XsensImu
from drivers.xsens.errors import (
    MTData2Error,
    XbusFrameError,
    XsensConfigurationError,
    XsensConnectionError,
    XsensDeviceError,
    XsensError,
    XsensTimeoutError,
)

__all__ = [
    "DEFAULT_OUTPUTS",
    "SELECTABLE_OUTPUTS",
    "MTData2Error",
    "XbusFrameError",
    "XsensConfigurationError",
    "XsensConnectionError",
    "XsensDeviceError",
    "XsensError",
    "XsensImu",
    "XsensTimeoutError",
]
