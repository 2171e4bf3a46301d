"""MTData2 (MID 0x36) payloads: `XDI(2) SIZE(1) payload` packets, decoded into one `MTData2Packet`.

XDI bits: `xdi & 0xFFF0` is the item, bits 2-3 the local frame (ENU/NED/NWU), bits 0-1 the precision
(float32, fixed 12.20, fixed 16.32, float64). Unknown identifiers are skipped by their size.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from drivers.xsens.errors import MTData2Error

FLOAT32, FP1220, FP1632, FLOAT64 = 0, 1, 2, 3
PRECISIONS = {"float32": FLOAT32, "fp1220": FP1220, "fp1632": FP1632, "float64": FLOAT64}
PRECISION_NAMES = {v: k for k, v in PRECISIONS.items()}
ENU, NED, NWU = 0x0, 0x4, 0x8
FRAMES = {"ENU": ENU, "NED": NED, "NWU": NWU}
FRAME_NAMES = {v: k for k, v in FRAMES.items()}
TYPE_MASK = 0xFFF0
_WIDTH = {FLOAT32: 4, FP1220: 4, FP1632: 6, FLOAT64: 8}

# Real-valued items: type -> (field name, element count).
REAL_ITEMS: dict[int, tuple[str, int]] = {
    0x0810: ("temperature", 1),
    0x2010: ("quaternion", 4),
    0x2020: ("rotation_matrix", 9),  # a..i, column-major R_LS
    0x2030: ("euler_angles", 3),  # roll, pitch, yaw in degrees
    0x4010: ("delta_v", 3),
    0x4020: ("acceleration", 3),
    0x4030: ("free_acceleration", 3),
    0x4040: ("acceleration_hr", 3),
    0x8020: ("rate_of_turn", 3),
    0x8030: ("delta_q", 4),
    0x8040: ("rate_of_turn_hr", 3),
    0xC020: ("magnetic_field", 3),
}
# Integer items (format bits always 0): xdi -> (field name, struct format).
INT_ITEMS: dict[int, tuple[str, str]] = {
    0x1020: ("packet_counter", ">H"),
    0x1060: ("sample_time_fine", ">I"),
    0x1070: ("sample_time_coarse", ">I"),
    0xE010: ("status_byte", ">B"),
    0xE020: ("status_word", ">I"),
}
XDI_UTC_TIME = 0x1010
_UTC = struct.Struct(">IHBBBBBB")
XDI_BY_NAME: dict[str, int] = {name: xdi for xdi, (name, _) in (REAL_ITEMS | INT_ITEMS).items()}
XDI_BY_NAME["utc_time"] = XDI_UTC_TIME
# Sent with every packet; SetOutputConfiguration reports them at 0xFFFF (LLD Table 16 notes 7, 10).
EVERY_PACKET_GROUPS = (0x1000, 0xE000)


def is_every_packet_item(xdi: int) -> bool:
    return xdi & 0xF800 in EVERY_PACKET_GROUPS


class UtcTime(NamedTuple):
    nanoseconds: int
    year: int
    month: int
    day: int
    hour: int
    minute: int
    second: int
    flags: int


@dataclass(slots=True)
class MTData2Packet:
    packet_counter: int | None = None
    sample_time_fine: int | None = None
    sample_time_coarse: int | None = None
    utc_time: UtcTime | None = None
    temperature: float | None = None
    quaternion: tuple[float, ...] | None = None
    rotation_matrix: tuple[float, ...] | None = None
    euler_angles: tuple[float, ...] | None = None
    delta_v: tuple[float, ...] | None = None
    acceleration: tuple[float, ...] | None = None
    free_acceleration: tuple[float, ...] | None = None
    acceleration_hr: tuple[float, ...] | None = None
    rate_of_turn: tuple[float, ...] | None = None
    delta_q: tuple[float, ...] | None = None
    rate_of_turn_hr: tuple[float, ...] | None = None
    magnetic_field: tuple[float, ...] | None = None
    status_byte: int | None = None
    status_word: int | None = None
    frames: dict[str, str] = field(default_factory=dict)  # real-valued field -> "ENU" | "NED" | "NWU"
    unknown: list[int] = field(default_factory=list)  # XDIs skipped


_2_20 = float(1 << 20)
_2_32 = float(1 << 32)


def _real_decoder(precision: int, count: int) -> Callable[[bytes, int], Any]:
    if precision in (FLOAT32, FLOAT64):
        s = struct.Struct(">" + ("f" if precision == FLOAT32 else "d") * count)
        unpack = s.unpack_from
        if count == 1:
            return lambda data, off: unpack(data, off)[0]
        return unpack
    if precision == FP1220:
        s = struct.Struct(">" + "i" * count)
        unpack = s.unpack_from

        def fp1220(data: bytes, off: int) -> Any:
            values = tuple(v / _2_20 for v in unpack(data, off))
            return values[0] if count == 1 else values

        return fp1220
    s = struct.Struct(">" + "Ih" * count)  # 32-bit fraction, then signed 16-bit integer part
    unpack = s.unpack_from

    def fp1632(data: bytes, off: int) -> Any:
        raw = unpack(data, off)
        values = tuple(raw[k + 1] + raw[k] / _2_32 for k in range(0, 2 * count, 2))
        return values[0] if count == 1 else values

    return fp1632


class _Spec(NamedTuple):
    name: str
    size: int
    decode: Callable[[bytes, int], Any]
    frame: str | None


def _build_specs() -> dict[int, _Spec]:
    specs: dict[int, _Spec] = {}
    for base, (name, count) in REAL_ITEMS.items():
        for frame_bits, frame_name in FRAME_NAMES.items():
            for precision in (FLOAT32, FP1220, FP1632, FLOAT64):
                dec = _real_decoder(precision, count)
                specs[base | frame_bits | precision] = _Spec(name, count * _WIDTH[precision], dec, frame_name)
    for xdi, (name, fmt) in INT_ITEMS.items():
        s = struct.Struct(fmt)
        specs[xdi] = _Spec(name, s.size, lambda data, off, u=s.unpack_from: u(data, off)[0], None)
    specs[XDI_UTC_TIME] = _Spec("utc_time", _UTC.size, lambda data, off: UtcTime(*_UTC.unpack_from(data, off)), None)
    return specs


_SPECS = _build_specs()


def decode_mtdata2(data: bytes) -> MTData2Packet:
    packet = MTData2Packet()
    specs = _SPECS
    n = len(data)
    i = 0
    while i < n:
        if i + 3 > n:
            raise MTData2Error(f"MTData2 ends inside a packet header at offset {i} of {n}")
        xdi = data[i] << 8 | data[i + 1]
        size = data[i + 2]
        j = i + 3
        if j + size > n:
            raise MTData2Error(f"MTData2 item 0x{xdi:04X} claims {size} bytes but only {n - j} remain")
        spec = specs.get(xdi)
        if spec is None:
            packet.unknown.append(xdi)
        elif size != spec.size:
            raise MTData2Error(f"MTData2 item 0x{xdi:04X} ({spec.name}) has {size} bytes, expected {spec.size}")
        else:
            setattr(packet, spec.name, spec.decode(data, j))
            if spec.frame is not None:
                packet.frames[spec.name] = spec.frame
        i = j + size
    return packet


def _encode_real(precision: int, values: tuple[float, ...]) -> bytes:
    if precision == FLOAT32:
        return struct.pack(">" + "f" * len(values), *values)
    if precision == FLOAT64:
        return struct.pack(">" + "d" * len(values), *values)
    out = bytearray()
    for v in values:
        if precision == FP1220:
            raw = round(v * _2_20)
            if not -(1 << 31) <= raw < 1 << 31:
                raise ValueError(f"{v} outside the fixed 12.20 range")
            out += struct.pack(">i", raw)
        else:
            raw = round(v * _2_32)
            integer = raw >> 32
            if not -32768 <= integer <= 32767:
                raise ValueError(f"{v} outside the fixed 16.32 range")
            out += struct.pack(">Ih", raw & 0xFFFFFFFF, integer)
    return bytes(out)


def encode_item(xdi: int, value: Any) -> bytes:
    """One `XDI SIZE payload` packet; `value` is what `decode_mtdata2` would give for that item."""
    spec = _SPECS.get(xdi)
    if spec is None:
        raise ValueError(f"no encoder for MTData2 item 0x{xdi:04X}")
    if xdi == XDI_UTC_TIME:
        payload = _UTC.pack(*value)
    elif xdi in INT_ITEMS:
        payload = struct.pack(INT_ITEMS[xdi][1], value)
    else:
        values = (value,) if isinstance(value, int | float) else tuple(value)
        if len(values) * _WIDTH[xdi & 0x3] != spec.size:
            raise ValueError(f"item 0x{xdi:04X} ({spec.name}) takes {spec.size // _WIDTH[xdi & 3]} values")
        payload = _encode_real(xdi & 0x3, values)
    return bytes((xdi >> 8, xdi & 0xFF, len(payload))) + payload


def encode_mtdata2(items: Iterable[tuple[int, Any]]) -> bytes:
    return b"".join(encode_item(xdi, value) for xdi, value in items)


def item_name(xdi: int) -> str:
    base = xdi & TYPE_MASK
    if xdi in INT_ITEMS:
        return INT_ITEMS[xdi][0]
    if xdi == XDI_UTC_TIME:
        return "utc_time"
    if base in REAL_ITEMS:
        frame = FRAME_NAMES.get(xdi & 0xC, "frame?")
        return f"{REAL_ITEMS[base][0]}[{PRECISION_NAMES[xdi & 3]},{frame}]"
    return f"0x{xdi:04X}"
