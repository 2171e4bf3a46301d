"""DepthData and the small value types of the fake roypy."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Flavour:
    """What differs between the roypy builds the reference describes."""

    version: tuple[int, int, int, int]
    npoints_channels: int | None  # 6 (4.x: with noise), 5 (5.x: without), None: no npoints() at all (3.x)
    numpy_support: bool = True  # False: npoints() exists but raises, as a build without ROYALE_ACTIVATE_NUMPY
    lens_dict: bool = True  # getLensParameters() -> dict (>= 4); 3.21 wants an out-parameter
    python_event_listener: bool = False  # roypy.PythonEventListener (5.x)
    int_timestamp: bool = True  # DepthData.timeStamp as a Python int (>= 4)

    @property
    def replay_api(self) -> bool:
        """ICameraDevice.asReplay() exists (Royale >= 4; 3.21 has none)."""
        return self.version[0] >= 4


class _SwigPointer:
    """What a SWIG wrapper hands out for a type it has no typemap for."""

    def __init__(self, type_name: str) -> None:
        self._type_name = type_name

    def __repr__(self) -> str:
        return f"<Swig Object of type '{self._type_name}' at 0x{id(self):x}>"


class ExposurePair:
    """`royale::Pair<uint32_t, uint32_t>` as SWIG wraps it: `.first`/`.second` and indexing."""

    def __init__(self, first: int, second: int) -> None:
        self.first = first
        self.second = second

    def __getitem__(self, index: int) -> int:
        return (self.first, self.second)[index]

    def __len__(self) -> int:
        return 2


class DepthPoint:
    __slots__ = ("depthConfidence", "grayValue", "noise", "x", "y", "z")

    def __init__(self, x: float, y: float, z: float, noise: float, gray: int, conf: int) -> None:
        self.x, self.y, self.z, self.noise = x, y, z, noise
        self.grayValue, self.depthConfidence = gray, conf


class DepthData:
    """One frame as onNewData receives it. It is only valid until onNewData returns: the SDK frees the
    buffer then, so any later access is recorded as a violation and raises."""

    def __init__(
        self,
        *,
        flavour: Flavour,
        points: np.ndarray,
        confidence: np.ndarray,
        time_stamp_us: int,
        stream_id: int,
        exposure_times: list[int],
        on_violation: Callable[[str], None],
    ) -> None:
        self._flavour = flavour
        self._violation = on_violation
        self._valid = True
        h, w = confidence.shape
        self._h, self._w = h, w
        self._xyz = points.reshape(-1, 3)
        self._conf = confidence.reshape(-1)
        z = np.nan_to_num(self._xyz[:, 2].astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        self._noise = (0.005 + 0.002 * z * z).astype(np.float32)
        self._gray = np.clip(4000.0 / np.maximum(z * z, 0.05), 0, 65535).astype(np.uint16)
        self._ts = time_stamp_us if flavour.int_timestamp else _SwigPointer("std::chrono::microseconds *")
        self._stream_id = stream_id
        self._exposure_times = list(exposure_times)

    def _expire(self) -> None:
        self._valid = False

    def _check(self, what: str) -> None:
        if not self._valid:
            self._violation(f"DepthData.{what} used after onNewData returned (the SDK has freed the frame)")
            raise RuntimeError("DepthData accessed after onNewData returned")

    @property
    def version(self) -> int:
        self._check("version")
        return 1

    @property
    def timeStamp(self) -> object:
        self._check("timeStamp")
        return self._ts

    @property
    def streamId(self) -> int:
        self._check("streamId")
        return self._stream_id

    @property
    def width(self) -> int:
        self._check("width")
        return self._w

    @property
    def height(self) -> int:
        self._check("height")
        return self._h

    @property
    def exposureTimes(self) -> list[int]:
        self._check("exposureTimes")
        return list(self._exposure_times)

    def getNumPoints(self) -> int:
        self._check("getNumPoints")
        return self._h * self._w

    def getX(self, i: int) -> float:
        self._check("getX")
        return float(self._xyz[i, 0])

    def getY(self, i: int) -> float:
        self._check("getY")
        return float(self._xyz[i, 1])

    def getZ(self, i: int) -> float:
        self._check("getZ")
        return float(self._xyz[i, 2])

    def getNoise(self, i: int) -> float:
        self._check("getNoise")
        return float(self._noise[i])

    def getGrayValue(self, i: int) -> int:
        self._check("getGrayValue")
        return int(self._gray[i])

    def getDepthConfidence(self, i: int) -> int:
        self._check("getDepthConfidence")
        return int(self._conf[i])

    def points(self) -> list[DepthPoint]:
        self._check("points")
        return [
            DepthPoint(float(x), float(y), float(z), float(n), int(g), int(c))
            for (x, y, z), n, g, c in zip(self._xyz, self._noise, self._gray, self._conf, strict=True)
        ]

    def _npoints(self) -> np.ndarray:
        self._check("npoints")
        if not self._flavour.numpy_support:
            raise RuntimeError("Roypy was compiled without numpy support!")
        channels = [self._xyz[:, 0], self._xyz[:, 1], self._xyz[:, 2]]
        if self._flavour.npoints_channels == 6:
            channels.append(self._noise)
        channels += [self._gray, self._conf]
        out = np.empty((self._h * self._w, len(channels)), dtype=np.float64)
        for i, channel in enumerate(channels):
            out[:, i] = channel
        return out.reshape(self._h, self._w, len(channels))


class DepthDataWithNumpy(DepthData):
    """The 4.x/5.x wrapper: `npoints()` gives a new float64 (H, W, C) array."""

    def npoints(self) -> np.ndarray:
        return self._npoints()


def make_depth_data(
    flavour: Flavour,
    points: np.ndarray,
    confidence: np.ndarray,
    *,
    time_stamp_us: int | None = None,
    stream_id: int = 57082,
    exposure_times: list[int] | None = None,
    on_violation: Callable[[str], None] | None = None,
) -> DepthData:
    """A DepthData as the given wrapper build would hand it to onNewData."""
    cls = DepthDataWithNumpy if flavour.npoints_channels is not None else DepthData
    return cls(
        flavour=flavour,
        points=points,
        confidence=confidence,
        time_stamp_us=time.time_ns() // 1000 if time_stamp_us is None else time_stamp_us,
        stream_id=stream_id,
        exposure_times=[200, 500, 500] if exposure_times is None else exposure_times,
        on_violation=on_violation if on_violation is not None else _ignore,
    )


def _ignore(message: str) -> None:
    pass
