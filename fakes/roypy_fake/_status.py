"""roypy's status codes, their messages and the other integer constants the wrapper exposes.

Codes are `royale::CameraStatus` (include/royale/Status.hpp). Messages marked "dll" are the strings
of Royale 4.11's royale.dll that roypy raises as RuntimeError text; the others are the header's
comments, as the exact dll wording of those is not known; "Status.cpp" ones are the texts of a public copy
of Royale's getStatusString. FILE_NOT_FOUND and CALIBRATION_DATA_ERROR are the statuses the reference names
for recordings (section 2.1); WRONG_DATA_FORMAT_FOUND, which the fake gives for a file it cannot read, is
the fake's choice: the reference does not say which status Royale gives for that.
"""

from __future__ import annotations

SUCCESS = 0
RUNTIME_ERROR = 1024
DISCONNECTED = 1026
INVALID_VALUE = 1027
TIMEOUT = 1028
LOGIC_ERROR = 2048
NOT_IMPLEMENTED = 2049
OUT_OF_BOUNDS = 2050
FILE_NOT_FOUND = 4097
DEVICE_IS_BUSY = 4100
WRONG_DATA_FORMAT_FOUND = 4101
USECASE_NOT_SUPPORTED = 5001
DEVICE_NOT_INITIALIZED = 5004
CALIBRATION_DATA_ERROR = 5005
INSUFFICIENT_PRIVILEGES = 5006
DEVICE_ALREADY_INITIALIZED = 5007
EXPOSURE_MODE_INVALID = 5008
UNKNOWN = 0x7FFFFF01

MESSAGES: dict[int, str] = {
    SUCCESS: "No error",  # dll
    RUNTIME_ERROR: "A runtime error happened",
    DISCONNECTED: "Camera device is disconnected",  # dll
    INVALID_VALUE: "The provided value is invalid",  # dll
    TIMEOUT: "The connection got a timeout",  # dll
    LOGIC_ERROR: "This does not make any sense here",
    NOT_IMPLEMENTED: "This feature is not implemented yet",
    OUT_OF_BOUNDS: "Setting/parameter is out of specified range",
    FILE_NOT_FOUND: "Specified file was not found",  # Status.cpp
    DEVICE_IS_BUSY: "Another action is in progress",  # dll
    WRONG_DATA_FORMAT_FOUND: (
        "A resource was expected to be in one data format, but was in a different (recognisable) format"
    ),  # Status.cpp
    USECASE_NOT_SUPPORTED: "This use case is not supported",  # dll
    DEVICE_NOT_INITIALIZED: "The device seems to be uninitialized",
    CALIBRATION_DATA_ERROR: "The calibration data is not readable",  # Status.cpp
    INSUFFICIENT_PRIVILEGES: "The camera access level does not allow to call this operation",  # dll
    DEVICE_ALREADY_INITIALIZED: "The camera was already initialized",
    EXPOSURE_MODE_INVALID: "The current set exposure mode does not support this operation",  # dll
    UNKNOWN: "Catch-all failure",
}

NAMES: dict[int, str] = {
    SUCCESS: "SUCCESS",
    RUNTIME_ERROR: "RUNTIME_ERROR",
    DISCONNECTED: "DISCONNECTED",
    INVALID_VALUE: "INVALID_VALUE",
    TIMEOUT: "TIMEOUT",
    LOGIC_ERROR: "LOGIC_ERROR",
    NOT_IMPLEMENTED: "NOT_IMPLEMENTED",
    OUT_OF_BOUNDS: "OUT_OF_BOUNDS",
    FILE_NOT_FOUND: "FILE_NOT_FOUND",
    DEVICE_IS_BUSY: "DEVICE_IS_BUSY",
    WRONG_DATA_FORMAT_FOUND: "WRONG_DATA_FORMAT_FOUND",
    USECASE_NOT_SUPPORTED: "USECASE_NOT_SUPPORTED",
    DEVICE_NOT_INITIALIZED: "DEVICE_NOT_INITIALIZED",
    CALIBRATION_DATA_ERROR: "CALIBRATION_DATA_ERROR",
    INSUFFICIENT_PRIVILEGES: "INSUFFICIENT_PRIVILEGES",
    DEVICE_ALREADY_INITIALIZED: "DEVICE_ALREADY_INITIALIZED",
    EXPOSURE_MODE_INVALID: "EXPOSURE_MODE_INVALID",
    UNKNOWN: "UNKNOWN",
}

EXPOSURE_MANUAL = 0
EXPOSURE_AUTOMATIC = 1

SEVERITY_INFO, SEVERITY_WARNING, SEVERITY_ERROR, SEVERITY_FATAL = 0, 1, 2, 3
EVENT_CAPTURE_STREAM, EVENT_DEVICE_DISCONNECTED, EVENT_OVER_TEMPERATURE, EVENT_RAW_FRAME_STATS = 0, 1, 2, 3

ACCESS_L1, ACCESS_L2, ACCESS_L3, ACCESS_L4 = 1, 2, 3, 4


def error(status: int) -> RuntimeError:
    """The exception roypy's CameraStatus typemap raises for a non-SUCCESS status."""
    return RuntimeError(MESSAGES.get(status, MESSAGES[UNKNOWN]))


def module_constants() -> dict[str, int]:
    """The flat SWIG names (`CameraStatus_DISCONNECTED`, `ExposureMode_AUTOMATIC`, ...)."""
    out = {f"CameraStatus_{name}": code for code, name in NAMES.items()}
    out |= {"ExposureMode_MANUAL": EXPOSURE_MANUAL, "ExposureMode_AUTOMATIC": EXPOSURE_AUTOMATIC}
    out |= {
        "EventSeverity_ROYALE_INFO": SEVERITY_INFO,
        "EventSeverity_ROYALE_WARNING": SEVERITY_WARNING,
        "EventSeverity_ROYALE_ERROR": SEVERITY_ERROR,
        "EventSeverity_ROYALE_FATAL": SEVERITY_FATAL,
        "EventType_ROYALE_CAPTURE_STREAM": EVENT_CAPTURE_STREAM,
        "EventType_ROYALE_DEVICE_DISCONNECTED": EVENT_DEVICE_DISCONNECTED,
        "EventType_ROYALE_OVER_TEMPERATURE": EVENT_OVER_TEMPERATURE,
        "EventType_ROYALE_RAW_FRAME_STATS": EVENT_RAW_FRAME_STATS,
    }
    out |= {f"CameraAccessLevel_L{i}": i for i in (1, 2, 3, 4)}
    return out
