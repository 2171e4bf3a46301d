"""Byte layouts of the recording's messages (documented in docs/recording-format.md).

Depth ("zrp" codec): x, y, z quantised to integer millimetres, then
- z as uint16 mm, delta-coded along each row;
- x and y as the residual against a prediction `rint(z_mm * ray)` from a per-recording ray
  table (x/z and y/z per pixel), which is near zero for a camera whose points lie on fixed
  rays (any ToF camera) — the prediction only shrinks the numbers, so the codec stays
  lossless for the quantised frame whatever the table holds;
- all three as zigzag uint16 (arithmetic mod 2**16), low bytes of all planes before high
  bytes, then confidence uint8; the whole body zstd-compressed.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np
import zstandard

from drivers.types import DepthFrame, ImuSample

DEPTH_MAGIC = b"EFD1"
RAYS_MAGIC = b"EFR1"
DEPTH_HEADER = struct.Struct("<4sHHHHqqqII")  # magic, version, flags, w, h, dev, host, seq, rays_id, body
RAYS_HEADER = struct.Struct("<4sHHHHII")  # magic, version, flags, w, h, rays_id, body
FORMAT_VERSION = 1
MM = np.float32(1000.0)
_Z_MAX_M = 65.535
_XY_MAX_M = 32.767
ZSTD_LEVEL = 3


class CodecError(ValueError):
    """A message payload that does not decode."""


def quantise(frame: DepthFrame) -> DepthFrame:
    """The frame as a recording keeps it: xyz rounded to whole millimetres (float32 metres),
    invalid pixels (confidence 0) at 0. Reading back `write(quantise(f))` gives it bit for bit."""
    q = quantise_mm(frame)
    return DepthFrame(
        device_time_ns=frame.device_time_ns,
        host_time_ns=frame.host_time_ns,
        points=q.astype(np.float32) / MM,
        confidence=np.ascontiguousarray(frame.confidence, dtype=np.uint8),
        sequence=frame.sequence,
    )


def quantise_mm(frame: DepthFrame) -> np.ndarray:
    """int32 (H, W, 3) millimetres; raises ValueError naming what is out of range."""
    points = np.asarray(frame.points)
    conf = np.asarray(frame.confidence)
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"depth frame points must be (H, W, 3), got shape {points.shape}")
    if conf.shape != points.shape[:2]:
        raise ValueError(f"confidence shape {conf.shape} does not match points {points.shape[:2]}")
    valid = conf > 0
    pts = np.where(valid[..., None], points, 0.0).astype(np.float32)
    if not np.isfinite(pts).all():
        raise ValueError("depth frame has non-finite xyz at valid pixels (confidence > 0)")
    q = np.rint(pts * MM).astype(np.int32)
    z = q[..., 2]
    if z.min(initial=0) < 0 or z.max(initial=0) > 65535:
        raise ValueError(f"depth frame z must lie in [0, {_Z_MAX_M}] m at valid pixels")
    xy = q[..., :2]
    if xy.min(initial=0) < -32768 or xy.max(initial=0) > 32767:
        raise ValueError(f"depth frame x, y must lie in [-{_XY_MAX_M}, {_XY_MAX_M}] m at valid pixels")
    return q


def estimate_rays(frame: DepthFrame) -> np.ndarray:
    """float32 (2, H, W): x/z and y/z per pixel from one frame, a pinhole fit where it has no
    valid point. Any table decodes correctly; a good one makes the file small."""
    points = np.asarray(frame.points, dtype=np.float64)
    h, w = points.shape[:2]
    z = points[..., 2]
    valid = (np.asarray(frame.confidence) > 0) & (z > 0.05) & np.isfinite(points).all(axis=2)
    rows, cols = np.mgrid[0:h, 0:w]
    rays = np.empty((2, h, w), dtype=np.float64)
    # Nominal pico flexx optics (62 x 45 degrees) when the frame has too little to fit.
    focal = (w / 2) / math.tan(math.radians(31.0))
    for axis, grid, centre in ((0, cols, (w - 1) / 2), (1, rows, (h - 1) / 2)):
        if valid.sum() >= 100:
            ratio = points[..., axis][valid] / z[valid]
            slope, intercept = np.polyfit(grid[valid].astype(np.float64), ratio, 1)
            fit = slope * grid + intercept
        else:
            fit = (grid - centre) / focal
        rays[axis] = np.where(valid, points[..., axis] / np.where(valid, z, 1.0), fit)
    return rays.astype(np.float32)


def _zigzag(v: np.ndarray) -> np.ndarray:
    s = v.astype(np.uint16).view(np.int16).astype(np.int32)
    return ((s << 1) ^ (s >> 15)).astype(np.uint16)


def _unzigzag(u: np.ndarray) -> np.ndarray:
    u32 = u.astype(np.int32)
    return ((u32 >> 1) ^ -(u32 & 1)).astype(np.int32)


def _predict(z_mm: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    zf = z_mm.astype(np.float32)
    return (np.rint(zf * rays[0]).astype(np.int32), np.rint(zf * rays[1]).astype(np.int32))


def encode_depth(frame: DepthFrame, rays: np.ndarray, rays_id: int,
                 compressor: zstandard.ZstdCompressor) -> bytes:
    q = quantise_mm(frame)
    h, w = q.shape[:2]
    if rays.shape != (2, h, w):
        raise ValueError(f"ray table shape {rays.shape} does not match frame {(h, w)}")
    z = q[..., 2]
    dz = np.diff(z, axis=1, prepend=0)
    px, py = _predict(z, rays)
    planes = np.stack([_zigzag(dz), _zigzag(q[..., 0] - px), _zigzag(q[..., 1] - py)])
    shuffled = planes.view(np.uint8).reshape(3, h, w, 2).transpose(3, 0, 1, 2)
    conf = np.ascontiguousarray(frame.confidence, dtype=np.uint8)
    body = compressor.compress(shuffled.tobytes() + conf.tobytes())
    header = DEPTH_HEADER.pack(DEPTH_MAGIC, FORMAT_VERSION, 0, w, h, int(frame.device_time_ns),
                               int(frame.host_time_ns), int(frame.sequence), rays_id, len(body))
    return header + body


def depth_rays_id(data: bytes) -> int:
    if len(data) < DEPTH_HEADER.size or data[:4] != DEPTH_MAGIC:
        raise CodecError("depth message does not start with the EFD1 header")
    return DEPTH_HEADER.unpack_from(data)[8]


def decode_depth(data: bytes, rays: np.ndarray) -> DepthFrame:
    if len(data) < DEPTH_HEADER.size:
        raise CodecError(f"depth message of {len(data)} bytes is shorter than its header")
    magic, version, _flags, w, h, dev, host, seq, _rays_id, body_len = DEPTH_HEADER.unpack_from(data)
    if magic != DEPTH_MAGIC or version != FORMAT_VERSION:
        raise CodecError(f"depth message has magic {magic!r} version {version}, expected EFD1 v1")
    if len(data) != DEPTH_HEADER.size + body_len:
        raise CodecError(f"depth message body is {len(data) - DEPTH_HEADER.size} bytes, header says {body_len}")
    if rays.shape != (2, h, w):
        raise CodecError(f"depth message is {w}x{h} but its ray table is {rays.shape[2]}x{rays.shape[1]}")
    n = h * w
    try:
        raw = zstandard.ZstdDecompressor().decompress(data[DEPTH_HEADER.size:], max_output_size=7 * n)
    except zstandard.ZstdError as exc:
        raise CodecError(f"depth message body does not decompress: {exc}") from None
    if len(raw) != 7 * n:
        raise CodecError(f"depth body decompresses to {len(raw)} bytes, expected {7 * n}")
    buf = np.frombuffer(raw, dtype=np.uint8)
    planes = buf[: 6 * n].reshape(2, 3, h, w).transpose(1, 2, 3, 0).copy().view(np.uint16)[..., 0]
    conf = buf[6 * n:].reshape(h, w).copy()
    z = np.cumsum(_unzigzag(planes[0]), axis=1, dtype=np.int64) & 0xFFFF
    px, py = _predict(z, rays)
    x = ((_unzigzag(planes[1]) + px) & 0xFFFF).astype(np.uint16).view(np.int16)
    y = ((_unzigzag(planes[2]) + py) & 0xFFFF).astype(np.uint16).view(np.int16)
    points = np.stack([x, y, z.astype(np.int32)], axis=-1).astype(np.float32) / MM
    return DepthFrame(device_time_ns=dev, host_time_ns=host, points=points, confidence=conf, sequence=seq)


def encode_rays(rays: np.ndarray, rays_id: int) -> bytes:
    rays = np.ascontiguousarray(rays, dtype=np.float32)
    _, h, w = rays.shape
    body = zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(rays.astype("<f4").tobytes())
    return RAYS_HEADER.pack(RAYS_MAGIC, FORMAT_VERSION, 0, w, h, rays_id, len(body)) + body


def decode_rays(data: bytes) -> tuple[int, np.ndarray]:
    if len(data) < RAYS_HEADER.size:
        raise CodecError("ray table message is shorter than its header")
    magic, version, _flags, w, h, rays_id, body_len = RAYS_HEADER.unpack_from(data)
    if magic != RAYS_MAGIC or version != FORMAT_VERSION:
        raise CodecError(f"ray table message has magic {magic!r} version {version}, expected EFR1 v1")
    try:
        raw = zstandard.ZstdDecompressor().decompress(data[RAYS_HEADER.size:], max_output_size=8 * w * h)
    except zstandard.ZstdError as exc:
        raise CodecError(f"ray table does not decompress: {exc}") from None
    if len(raw) != 8 * w * h or len(data) != RAYS_HEADER.size + body_len:
        raise CodecError("ray table body has the wrong size")
    return rays_id, np.frombuffer(raw, dtype="<f4").reshape(2, h, w).astype(np.float32)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if hasattr(value, "value") and isinstance(value.value, str | int):  # Enum
        return value.value
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def dumps(value: Any) -> bytes:
    return json.dumps(value, default=_json_default, separators=(",", ":"), allow_nan=False).encode()


def encode_imu(sample: ImuSample) -> bytes:
    return dumps(
        {
            "device_time_ns": int(sample.device_time_ns),
            "host_time_ns": int(sample.host_time_ns),
            "quaternion": [float(c) for c in sample.quaternion],
            "acceleration": None if sample.acceleration is None else [float(c) for c in sample.acceleration],
            "rate_of_turn": None if sample.rate_of_turn is None else [float(c) for c in sample.rate_of_turn],
            "packet_counter": sample.packet_counter,
        }
    )


def decode_imu(data: bytes) -> ImuSample:
    try:
        d = json.loads(data)
        return ImuSample(
            device_time_ns=int(d["device_time_ns"]),
            host_time_ns=int(d["host_time_ns"]),
            quaternion=tuple(float(c) for c in d["quaternion"]),  # type: ignore[arg-type]
            acceleration=None if d.get("acceleration") is None else tuple(d["acceleration"]),
            rate_of_turn=None if d.get("rate_of_turn") is None else tuple(d["rate_of_turn"]),
            packet_counter=d.get("packet_counter"),
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise CodecError(f"IMU message is not a valid efrs.ImuSample JSON object: {exc}") from None
