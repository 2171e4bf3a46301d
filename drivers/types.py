"""Data types shared by every layer: what the drivers hand upwards."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

PICO_FLEXX_WIDTH = 224
PICO_FLEXX_HEIGHT = 171


@dataclass(frozen=True, slots=True)
class DepthFrame:
    """One depth frame in the Royale camera frame (x right, y down, z along the optical axis).

    `points` is float32 (H, W, 3) in metres; `confidence` is uint8 (H, W) where 0 marks an
    invalid pixel, whose xyz is 0.
    """

    device_time_ns: int
    host_time_ns: int  # time.monotonic_ns() at receipt
    points: np.ndarray
    confidence: np.ndarray
    sequence: int = 0
    # Counts restarts of the stream (a replay's laps): items of one epoch share one continuous
    # history, and a consumer that sees a new epoch starts its own state afresh.
    epoch: int = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.points.shape[0], self.points.shape[1]


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU sample as the Xsens MTi reports it.

    `quaternion` (w, x, y, z) rotates sensor-frame vectors into the local earth frame (ENU).
    """

    device_time_ns: int
    host_time_ns: int  # time.monotonic_ns() at receipt
    quaternion: tuple[float, float, float, float]
    acceleration: tuple[float, float, float] | None = None  # m/s^2, sensor frame
    rate_of_turn: tuple[float, float, float] | None = None  # rad/s, sensor frame
    packet_counter: int | None = None
    epoch: int = 0  # as DepthFrame.epoch


class SensorState(StrEnum):
    CONNECTING = "connecting"
    STREAMING = "streaming"
    STALE = "stale"
    RECONNECTING = "reconnecting"
    FAILED = "failed"
    CLOSED = "closed"


@dataclass(slots=True)
class SensorStatus:
    """What a driver says about itself; `source` names the real device or the fake behind it."""

    source: str
    state: SensorState = SensorState.CONNECTING
    frames: int = 0
    reconnects: int = 0
    last_error: str | None = None
    extra: dict[str, object] = field(default_factory=dict)
