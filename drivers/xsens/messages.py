"""Xbus message ids, host-message encoders and reply decoders (MTi 1-series; LLD §5)."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.xsens.errors import XbusFrameError
from drivers.xsens.framing import build_frame

REQ_DID, DEVICE_ID = 0x00, 0x01
REQ_CONFIGURATION, CONFIGURATION = 0x0C, 0x0D
RESTORE_FACTORY_DEF, RESTORE_FACTORY_DEF_ACK = 0x0E, 0x0F
GOTO_MEASUREMENT, GOTO_MEASUREMENT_ACK = 0x10, 0x11
REQ_FW_REV, FIRMWARE_REV = 0x12, 0x13
REQ_BAUDRATE, BAUDRATE_ACK = 0x18, 0x19  # SetBaudrate shares the MID (non-empty payload)
REQ_PRODUCT_CODE, PRODUCT_CODE = 0x1C, 0x1D
REQ_HARDWARE_VERSION, HARDWARE_VERSION = 0x1E, 0x1F
GOTO_CONFIG, GOTO_CONFIG_ACK = 0x30, 0x31
MTDATA2 = 0x36
WAKEUP, WAKEUP_ACK = 0x3E, 0x3F
RESET, RESET_ACK = 0x40, 0x41
ERROR = 0x42
WARNING = 0x43
REQ_OPTION_FLAGS, OPTION_FLAGS_ACK = 0x48, 0x49
OUTPUT_CONFIGURATION, OUTPUT_CONFIGURATION_ACK = 0xC0, 0xC1

MID_NAMES = {
    REQ_DID: "ReqDID", DEVICE_ID: "DeviceID", REQ_CONFIGURATION: "ReqConfiguration",
    CONFIGURATION: "Configuration", RESTORE_FACTORY_DEF: "RestoreFactoryDef",
    RESTORE_FACTORY_DEF_ACK: "RestoreFactoryDefAck", GOTO_MEASUREMENT: "GoToMeasurement",
    GOTO_MEASUREMENT_ACK: "GoToMeasurementAck", REQ_FW_REV: "ReqFWRev", FIRMWARE_REV: "FirmwareRev",
    REQ_BAUDRATE: "Req/SetBaudrate", BAUDRATE_ACK: "BaudrateAck", REQ_PRODUCT_CODE: "ReqProductCode",
    PRODUCT_CODE: "ProductCode", REQ_HARDWARE_VERSION: "ReqHardwareVersion",
    HARDWARE_VERSION: "HardwareVersion", GOTO_CONFIG: "GoToConfig", GOTO_CONFIG_ACK: "GoToConfigAck",
    MTDATA2: "MTData2", WAKEUP: "WakeUp", WAKEUP_ACK: "WakeUpAck", RESET: "Reset", RESET_ACK: "ResetAck",
    ERROR: "Error", WARNING: "Warning", REQ_OPTION_FLAGS: "Req/SetOptionFlags",
    OPTION_FLAGS_ACK: "OptionFlagsAck", OUTPUT_CONFIGURATION: "Req/SetOutputConfiguration",
    OUTPUT_CONFIGURATION_ACK: "OutputConfigurationAck",
}  # fmt: skip

ERROR_NAMES = {
    0x03: "XRV_INVALIDPERIOD (period not within valid range)",
    0x04: "XRV_INVALIDMSG (message invalid or not implemented)",
    0x1E: "XRV_TIMEROVERFLOW (output rate too high)",
    0x20: "XRV_BAUDRATEINVALID (baud rate not within valid range)",
    0x21: "XRV_INVALIDPARAM (parameter invalid or out of range)",
    0x28: "XRV_DEVICEERROR (device error; update firmware)",
    41: "XRV_DATAOVERFLOW (more data than the bus can carry; baud rate too low)",
    42: "XRV_BUFFEROVERFLOW (sample buffer full)",
    45: "XRV_POWER_DIP",
    46: "XRV_POWER_OVERCURRENT",
    47: "XRV_OVERHEATING",
    49: "XRV_INVALIDFILTERPROFILE",
    50: "XRV_INVALIDSTOREDSETTINGS",
    53: "XRV_OUTPUTCONFIGERROR (erroneous output configuration)",
}
XRV_INVALIDMSG, XRV_BAUDRATEINVALID, XRV_INVALIDPARAM, XRV_OUTPUTCONFIGERROR = 0x04, 0x20, 0x21, 53

# LLD Table 7. 0x0E: LLD says 3686400, the SDK 3500000; we follow the LLD. 921600 has two codes.
BAUD_CODES = {
    0x00: 460800, 0x01: 230400, 0x02: 115200, 0x03: 76800, 0x04: 57600, 0x05: 38400, 0x06: 28800,
    0x07: 19200, 0x08: 14400, 0x09: 9600, 0x0A: 921600, 0x0B: 4800, 0x0C: 2000000, 0x0D: 4000000,
    0x0E: 3686400, 0x80: 921600,
}  # fmt: skip
_CODE_FOR_BAUD = {bps: code for code, bps in BAUD_CODES.items() if code != 0x0A}  # 921600 -> 0x80, as the SDK

OPTION_DISABLE_AUTO_STORE = 0x01
OPTION_DISABLE_AUTO_MEASUREMENT = 0x02
CONFIGURATION_SIZE = 118
MAX_OUTPUT_ENTRIES = 32


def mid_name(mid: int) -> str:
    return MID_NAMES.get(mid, f"MID 0x{mid:02X}")


def error_name(code: int) -> str:
    return ERROR_NAMES.get(code, f"unknown error code {code}")


def baud_code(bps: int) -> int:
    try:
        return _CODE_FOR_BAUD[bps]
    except KeyError:
        raise ValueError(f"{bps} bps has no Xbus baud code; use one of {sorted(_CODE_FOR_BAUD)}") from None


def baud_from_code(code: int) -> int:
    try:
        return BAUD_CODES[code]
    except KeyError:
        raise XbusFrameError(f"baud code 0x{code:02X} is not defined") from None


# Host messages ---------------------------------------------------------------------------------


def goto_config() -> bytes:
    return build_frame(GOTO_CONFIG)


def goto_measurement() -> bytes:
    return build_frame(GOTO_MEASUREMENT)


def wakeup_ack() -> bytes:
    return build_frame(WAKEUP_ACK)


def reset() -> bytes:
    return build_frame(RESET)


def req_did() -> bytes:
    return build_frame(REQ_DID)


def req_product_code() -> bytes:
    return build_frame(REQ_PRODUCT_CODE)


def req_hardware_version() -> bytes:
    return build_frame(REQ_HARDWARE_VERSION)


def req_fw_rev() -> bytes:
    return build_frame(REQ_FW_REV)


def req_configuration() -> bytes:
    return build_frame(REQ_CONFIGURATION)


def req_baudrate() -> bytes:
    return build_frame(REQ_BAUDRATE)


def set_baudrate(bps: int) -> bytes:
    return build_frame(REQ_BAUDRATE, bytes((baud_code(bps),)))


def req_output_configuration() -> bytes:
    return build_frame(OUTPUT_CONFIGURATION)


def set_output_configuration(entries: Sequence[tuple[int, int]]) -> bytes:
    return build_frame(OUTPUT_CONFIGURATION, encode_output_configuration(entries))


def req_option_flags() -> bytes:
    return build_frame(REQ_OPTION_FLAGS)


def set_option_flags(set_flags: int, clear_flags: int) -> bytes:
    return build_frame(REQ_OPTION_FLAGS, struct.pack(">II", set_flags, clear_flags))


def restore_factory_defaults() -> bytes:
    return build_frame(RESTORE_FACTORY_DEF)


# Payloads both ways ----------------------------------------------------------------------------


def encode_output_configuration(entries: Sequence[tuple[int, int]]) -> bytes:
    if len(entries) > MAX_OUTPUT_ENTRIES:
        raise ValueError(f"{len(entries)} outputs; the device takes at most {MAX_OUTPUT_ENTRIES}")
    return b"".join(struct.pack(">HH", xdi, hz) for xdi, hz in entries)


def decode_output_configuration(data: bytes) -> list[tuple[int, int]]:
    if len(data) % 4:
        raise XbusFrameError(f"output configuration of {len(data)} bytes is not a list of 4-byte entries")
    return [struct.unpack_from(">HH", data, i) for i in range(0, len(data), 4)]


def decode_device_id(data: bytes) -> int:
    if len(data) == 4:
        return int.from_bytes(data, "big")
    if len(data) == 8:  # MTi-600 form: 4 zero bytes, then the id
        return int.from_bytes(data, "big")
    raise XbusFrameError(f"DeviceID of {len(data)} bytes (expected 4 or 8)")


def encode_device_id(device_id: int) -> bytes:
    return device_id.to_bytes(4 if device_id <= 0xFFFFFFFF else 8, "big")


def decode_product_code(data: bytes) -> str:
    try:
        return data.decode("ascii").rstrip(" \x00")
    except UnicodeDecodeError:
        raise XbusFrameError(f"ProductCode {data!r} is not ASCII") from None


@dataclass(frozen=True, slots=True)
class FirmwareRevision:
    major: int
    minor: int
    revision: int
    build: int = 0
    scm: int = 0

    def __str__(self) -> str:
        return f"{self.major}.{self.minor}.{self.revision} (build {self.build}, scm {self.scm})"

    def encode(self) -> bytes:
        return struct.pack(">BBBII", self.major, self.minor, self.revision, self.build, self.scm)

    @classmethod
    def decode(cls, data: bytes) -> FirmwareRevision:
        if len(data) == 11:
            return cls(*struct.unpack(">BBBII", data))
        if len(data) == 3:  # older devices
            return cls(data[0], data[1], data[2])
        raise XbusFrameError(f"FirmwareRev of {len(data)} bytes (expected 11 or 3)")


def decode_hardware_version(data: bytes) -> tuple[int, int]:
    if len(data) != 2:
        raise XbusFrameError(f"HardwareVersion of {len(data)} bytes (expected 2)")
    return data[0], data[1]


_CONFIGURATION = struct.Struct(">IHHHHI8s8s32x32xHIHHI8x")
assert _CONFIGURATION.size == CONFIGURATION_SIZE


@dataclass(frozen=True, slots=True)
class DeviceConfiguration:
    """The 118-byte Configuration message (LLD Table 13, MTi 1/10/100-series)."""

    master_device_id: int
    sampling_period: int
    output_skip_factor: int
    syncin_mode: int
    syncin_skip_factor: int
    syncin_offset: int
    date: bytes  # 8 ASCII bytes YYYYMMDD
    time: bytes  # 8 ASCII bytes HHMMSSHH
    number_of_devices: int
    device_id: int
    mtdata2_length: int
    output_mode: int
    output_settings: int

    def encode(self) -> bytes:
        return _CONFIGURATION.pack(
            self.master_device_id, self.sampling_period, self.output_skip_factor, self.syncin_mode,
            self.syncin_skip_factor, self.syncin_offset, self.date, self.time, self.number_of_devices,
            self.device_id, self.mtdata2_length, self.output_mode, self.output_settings,
        )  # fmt: skip

    @classmethod
    def decode(cls, data: bytes) -> DeviceConfiguration:
        if len(data) != CONFIGURATION_SIZE:
            raise XbusFrameError(f"Configuration of {len(data)} bytes (expected {CONFIGURATION_SIZE})")
        return cls(*_CONFIGURATION.unpack(data))


@dataclass(frozen=True, slots=True)
class DeviceErrorInfo:
    code: int
    extra: bytes = b""

    @property
    def name(self) -> str:
        return error_name(self.code)

    def __str__(self) -> str:
        return f"Error 0x{self.code:02X} {self.name}" + (f" extra {self.extra.hex(' ')}" if self.extra else "")


def decode_error(data: bytes) -> DeviceErrorInfo:
    if not data:
        raise XbusFrameError("Error message without an error code")
    return DeviceErrorInfo(data[0], bytes(data[1:]))


def encode_error(code: int, extra: bytes = b"") -> bytes:
    return build_frame(ERROR, bytes((code,)) + extra)
