"""The frames of a Royale recording (.rrf) with an IMU beside them: a companion recording's, a level
stand-in, or none. One stream of DepthFrame and ImuSample in receipt order, as `efrs process` and the
rrf source play it.

Alignment is on the Unix clock, the one both recordings share when made on one machine at one time:
Royale stamps each frame with the host's time in us since 1970 (`DepthData.timeStamp`), and an EFRS
recording keeps its host's monotonic-to-Unix offset (`efrs.recording` metadata), so an IMU sample's Unix
time is its receipt plus that offset. Each frame is taken as received at its timestamp and put on the
companion's monotonic timeline, as if it had been recorded there; the IMU samples keep their own times.
Recordings from two machines are only as aligned as their clocks. A roypy without numeric timestamps
(Royale 3.x) cannot be aligned: frames then get times from the nominal frame rate, and a companion IMU
is refused.
"""

from __future__ import annotations

import datetime
import logging
from collections.abc import Iterable, Iterator
from pathlib import Path

from drivers.types import DepthFrame, ImuSample
from efrs_service.recording import RecordingError, RecordingReader

log = logging.getLogger(__name__)

LEVEL_RATE_HZ = 100.0  # the stand-in's rate: an MTi's usual one, so the sync treats it like one
_LEVEL_STEP_NS = int(1e9 / LEVEL_RATE_HZ)
_GRAVITY = 9.80665
# Companion samples kept from before the first frame: enough for the sync's interpolation and history,
# where a companion that started minutes earlier would otherwise hold the first frame back that long.
_LEAD_NS = 1_000_000_000
LEVEL_QUATERNION = (1.0, 0.0, 0.0, 0.0)


class RrfStreamError(ValueError):
    """The IMU beside a recording cannot be used; the message names the file."""


class CompanionImu:
    """The /efrs/imu channel of an EFRS recording, read as the frames need it."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RrfStreamError(f"{self.path}: companion IMU recording: no such file")
        try:
            self._reader = RecordingReader(self.path)
            times = [t for t, _ in self._reader.timeline(["imu"])]
        except RecordingError as exc:
            raise RrfStreamError(f"companion IMU recording: {exc}") from None
        if not times:
            raise RrfStreamError(f"{self.path}: companion IMU recording has no /efrs/imu samples")
        self.unix_offset_ns = self._reader.unix_offset_ns
        self.first_ns, self.last_ns = times[0], times[-1]
        self.count = len(times)

    def samples(self, start_ns: int | None = None) -> Iterator[ImuSample]:
        """Its samples in receipt order, from receipt time `start_ns` on."""
        try:
            yield from self._reader.imu_samples(start_ns)
        except RecordingError as exc:
            raise RrfStreamError(f"companion IMU recording: {exc}") from None

    def span(self) -> str:
        return f"{_unix(self.first_ns + self.unix_offset_ns)} to {_unix(self.last_ns + self.unix_offset_ns)}"


def level_sample(time_ns: int) -> ImuSample:
    """A level IMU at rest: identity orientation (its axes are ENU), gravity up, no rotation."""
    return ImuSample(time_ns, time_ns, LEVEL_QUATERNION, (0.0, 0.0, _GRAVITY), (0.0, 0.0, 0.0))


def rrf_stream(
    frames: Iterable[DepthFrame], *, name: str, fps: int | None, companion: CompanionImu | None = None,
    assume_level: bool = False,
) -> Iterator[DepthFrame | ImuSample]:
    """`frames` as played (their device times the SDK's timestamps, or 0) with the IMU items due before
    each, in receipt order; on equal times the IMU first, as it was available to the frame."""
    if companion is not None and assume_level:
        raise ValueError("a companion IMU and assume_level exclude each other")
    period_ns = int(1e9 / fps) if fps else 40_000_000
    imu: Iterator[ImuSample] = iter(())
    pending: ImuSample | None = None
    next_level: int | None = None
    first_host: int | None = None
    in_range = 0
    count = 0
    for count, played in enumerate(frames, start=1):
        stamped = played.device_time_ns > 0
        if companion is not None and not stamped:
            raise RrfStreamError(
                f"{name}: this roypy gives no numeric frame timestamps (Royale 3.x), so the frames cannot be "
                f"aligned with the companion IMU {companion.path}; use Royale >= 4, or no IMU / assume_level"
            )
        device_ns = played.device_time_ns if stamped else (count - 1) * period_ns
        host_ns = device_ns - companion.unix_offset_ns if companion is not None else device_ns
        if first_host is None:
            first_host = host_ns
            if companion is not None:
                if host_ns > companion.last_ns:
                    raise RrfStreamError(f"{name} starts at {_unix(device_ns)}, after its companion IMU "
                                         f"{companion.path} ends ({companion.span()}): are they from the same session?")  # fmt: skip
                imu = companion.samples(host_ns - _LEAD_NS)
        if companion is not None:
            in_range += companion.first_ns <= host_ns <= companion.last_ns
            while True:
                if pending is None:
                    pending = next(imu, None)
                if pending is None or pending.host_time_ns > host_ns:
                    break
                yield pending
                pending = None
        elif assume_level:
            next_level = host_ns if next_level is None else next_level
            while next_level <= host_ns:
                yield level_sample(next_level)
                next_level += _LEVEL_STEP_NS
        yield DepthFrame(device_ns, host_ns, played.points, played.confidence, count)
    if companion is not None and count and not in_range:
        raise RrfStreamError(f"{name}: none of its {count} frames falls within its companion IMU {companion.path} "
                             f"({companion.span()}): are they from the same session?")  # fmt: skip


def _unix(ns: int) -> str:
    return datetime.datetime.fromtimestamp(ns / 1e9, datetime.UTC).isoformat(timespec="milliseconds")
