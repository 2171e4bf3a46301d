"""Copy one Royale DepthData into a DepthFrame, inside onNewData (the SDK frees the data on return)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from drivers.types import DepthFrame

log = logging.getLogger(__name__)


class DepthConverter:
    """Remembers which access path the loaded wrapper offers, so the probe happens once."""

    def __init__(self) -> None:
        self._numpy: bool | None = None  # None: not probed yet
        self._timestamp_ok = True

    @property
    def uses_numpy(self) -> bool | None:
        return self._numpy

    def convert(self, data: Any, *, sequence: int, host_time_ns: int) -> DepthFrame:
        height, width = int(data.height), int(data.width)
        if height <= 0 or width <= 0:
            raise ValueError(f"DepthData has an empty size {width}x{height}")
        arrays = self._from_npoints(data, height, width) if self._numpy is not False else None
        if arrays is None:
            arrays = _per_point(data, height, width)
        points, confidence = arrays
        _mask_invalid(points, confidence)
        return DepthFrame(
            device_time_ns=self._device_time_ns(data),
            host_time_ns=host_time_ns,
            points=points,
            confidence=confidence,
            sequence=sequence,
        )

    def _from_npoints(self, data: Any, height: int, width: int) -> tuple[np.ndarray, np.ndarray] | None:
        npoints = getattr(data, "npoints", None)
        if npoints is None:
            self._note_fallback("this roypy has no DepthData.npoints() (Royale 3.x)")
            return None
        try:
            arr = npoints()
        except RuntimeError as exc:  # "Roypy was compiled without numpy support!"
            self._note_fallback(f"DepthData.npoints() failed: {exc}")
            return None
        self._numpy = True
        return _split_npoints(np.asarray(arr), height, width)

    def _note_fallback(self, why: str) -> None:
        if self._numpy is None:
            log.warning("%s; copying per point, which is too slow for the fast use cases", why)
        self._numpy = False

    def _device_time_ns(self, data: Any) -> int:
        # Royale >= 4 gives microseconds since 1970 as an int; 3.21 gives an opaque SWIG object.
        if self._timestamp_ok:
            try:
                return int(data.timeStamp) * 1000
            except (TypeError, ValueError, AttributeError):
                self._timestamp_ok = False
                log.warning("this roypy does not expose DepthData.timeStamp as a number: device_time_ns = 0")
        return 0


def _split_npoints(arr: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    if arr.ndim != 3 or arr.shape[:2] != (height, width) or arr.shape[2] not in (5, 6):
        raise ValueError(
            f"DepthData.npoints() gave shape {arr.shape}, expected ({height}, {width}, 6) [Royale 4] "
            "or (..., 5) [Royale 5]"
        )
    # 6 channels: x y z noise gray confidence (4.x); 5: x y z gray confidence (5.x). Confidence is last.
    conf = arr[..., arr.shape[2] - 1]
    lo, hi = conf.min(), conf.max()
    if arr.shape[2] == 5 and hi <= 1.0:
        # Royale 5's point cloud states confidence in [0, 1]; if npoints() follows it, rescale to 0..255.
        conf, hi = conf * 255.0, hi * 255.0
    if not (lo >= 0.0 and hi <= 255.0):  # also catches NaN, which would make the uint8 cast undefined
        conf = np.clip(np.nan_to_num(conf, nan=0.0), 0.0, 255.0)
    points = np.ascontiguousarray(arr[..., :3], dtype=np.float32)
    return points, conf.astype(np.uint8)


def _per_point(data: Any, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    n = int(data.getNumPoints())
    if n != height * width:
        raise ValueError(f"DepthData has {n} points for a {width}x{height} frame")
    gx, gy, gz, gc = data.getX, data.getY, data.getZ, data.getDepthConfidence
    xyz = np.fromiter((v for i in range(n) for v in (gx(i), gy(i), gz(i))), dtype=np.float32, count=3 * n)
    conf = np.fromiter((gc(i) for i in range(n)), dtype=np.uint8, count=n)
    return xyz.reshape(height, width, 3), conf.reshape(height, width)


def _mask_invalid(points: np.ndarray, confidence: np.ndarray) -> None:
    """Confidence 0 is the SDK's invalid mark; a non-finite point is invalid too. Invalid xyz reads 0."""
    if not np.isfinite(points).all():  # rare: the per-pixel test costs more than the whole copy
        finite = np.isfinite(points[..., 0]) & np.isfinite(points[..., 1]) & np.isfinite(points[..., 2])
        confidence[~finite] = 0
    points[confidence == 0] = 0.0
