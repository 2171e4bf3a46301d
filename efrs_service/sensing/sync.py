"""Pairing each depth frame with the IMU orientation at the moment it was taken.

Two methods:
- `pair_latest`: the paper's (section II.A): the newest IMU sample received by the time the
  frame arrived.
- `pair_interpolated` (default): the orientation slerped from the IMU history at the frame's
  timestamp, carried from the camera's clock into the IMU's through each device's offset to
  the host clock (`ClockOffsetEstimator`).

Both only look at IMU samples received no later than the frame (host time), so replaying a
recording pairs exactly as the live service did. `None` means no usable IMU data: the
pipeline marks the Estimate invalid (stale IMU).
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import threading
from dataclasses import dataclass

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import SyncConfig
from efrs_service.sensing import quaternion as quat

log = logging.getLogger(__name__)

# A device clock that jumps by more than this against the host is taken as a reset.
# One serial or USB link delivers in device order and never this late: a device clock that steps
# back by more than a few sample periods restarted (a reboot behind the same port, a paused clock
# resumed), and a receipt this much later than the fastest one means the device clock fell behind.
# Either way the old history and offset would misplace every new sample; start them afresh.
_BACKWARDS_NS = 50_000_000
_UNUSABLE = (math.nan, math.nan, math.nan, math.nan)
_OFFSET_JUMP_NS = 100_000_000
# A smaller step of the offset (a replay paused for about 0.1 s, a clock nudged): the window's
# minimum would hold the old offset for the whole window and place every new sample too early by
# the step, so a sensor would read stale for seconds. Receipts all this much above the minimum for
# this long are no jitter (it reaches the minimum many times a second): the offset moved.
_STEP_NS = 20_000_000
_STEP_SUSTAINED_NS = 500_000_000


class ImuHistory:
    """Thread-safe ring of the most recent IMU samples, ordered by device time."""

    def __init__(self, capacity: int = 2048) -> None:
        if capacity < 2:
            raise ValueError(f"ImuHistory capacity must be >= 2, got {capacity}")
        self._capacity = capacity
        self._samples: list[ImuSample] = []
        self._times: list[int] = []
        self._lock = threading.Lock()

    def add(self, sample: ImuSample) -> None:
        with self._lock:
            if self._times and sample.device_time_ns <= self._times[-1]:
                if self._times[-1] - sample.device_time_ns > _BACKWARDS_NS:
                    log.warning("IMU device clock went back %.3f s; history cleared",
                                (self._times[-1] - sample.device_time_ns) / 1e9)
                    self._samples.clear()
                    self._times.clear()
                else:
                    return  # duplicate or reordered sample: the newer one already covers it
            self._samples.append(sample)
            self._times.append(sample.device_time_ns)
            # Trim in batches so add() stays O(1) amortised.
            if len(self._samples) > 2 * self._capacity:
                del self._samples[: -self._capacity]
                del self._times[: -self._capacity]

    def __len__(self) -> int:
        with self._lock:
            return len(self._samples)

    def clear(self) -> None:
        with self._lock:
            self._samples.clear()
            self._times.clear()

    def received_by(self, host_time_ns: int) -> list[ImuSample]:
        """The samples received no later than `host_time_ns`, oldest first."""
        with self._lock:
            samples = list(self._samples)
        # Receipt order equals device order for one serial link; scan from the end.
        end = len(samples)
        while end > 0 and samples[end - 1].host_time_ns > host_time_ns:
            end -= 1
        return samples[:end]

    def latest_received_by(self, host_time_ns: int) -> ImuSample | None:
        with self._lock:
            for sample in reversed(self._samples):
                if sample.host_time_ns <= host_time_ns:
                    return sample
        return None


class ClockOffsetEstimator:
    """Offset `host - device` of one sensor's clock, as the minimum over a sliding window.

    Each receipt is `host = device + offset + latency` with latency >= 0, so the minimum
    tracks the smallest transport latency; the window lets it follow drift.
    """

    def __init__(self, window_s: float = 10.0) -> None:
        if window_s <= 0:
            raise ValueError(f"clock window must be > 0 s, got {window_s}")
        self._window_ns = int(window_s * 1e9)
        self._candidates: collections.deque[tuple[int, int]] = collections.deque()  # (host, offset)
        # Since when every receipt lay > _STEP_NS above the minimum, and their smallest offset.
        self._above: tuple[int, int] | None = None
        self._lock = threading.Lock()

    def update(self, device_time_ns: int, host_time_ns: int) -> None:
        offset = host_time_ns - device_time_ns
        with self._lock:
            if self._candidates and offset - self._candidates[0][1] > _OFFSET_JUMP_NS:
                log.warning("device clock jumped by %.3f s against the host; offset estimate reset",
                            (offset - self._candidates[0][1]) / 1e9)
                self._candidates.clear()
                self._above = None
            elif self._candidates and offset - self._candidates[0][1] > _STEP_NS:
                since, smallest = self._above if self._above is not None else (host_time_ns, offset)
                self._above = (since, min(smallest, offset))
                if host_time_ns - since >= _STEP_SUSTAINED_NS:
                    log.warning("device clock stepped by %.3f s against the host; offset estimate reset",
                                (self._above[1] - self._candidates[0][1]) / 1e9)
                    self._candidates.clear()
                    self._candidates.append((host_time_ns, self._above[1]))
                    self._above = None
            else:
                self._above = None
            # Monotonic deque: a newer, smaller offset makes older larger ones irrelevant.
            while self._candidates and self._candidates[-1][1] >= offset:
                self._candidates.pop()
            self._candidates.append((host_time_ns, offset))
            while self._candidates[0][0] < host_time_ns - self._window_ns:
                self._candidates.popleft()

    @property
    def offset_ns(self) -> int | None:
        with self._lock:
            return self._candidates[0][1] if self._candidates else None

    def to_host(self, device_time_ns: int) -> int:
        offset = self.offset_ns
        if offset is None:
            raise RuntimeError("clock offset unknown: no timestamps seen yet")
        return device_time_ns + offset

    def to_device(self, host_time_ns: int) -> int:
        offset = self.offset_ns
        if offset is None:
            raise RuntimeError("clock offset unknown: no timestamps seen yet")
        return host_time_ns - offset


def pair_latest(frame: DepthFrame, history: ImuHistory, max_age_ns: int) -> ImuSample | None:
    """The paper's pairing: the newest IMU sample received by the frame's receipt, if it
    was received at most `max_age_ns` before the frame."""
    sample = history.latest_received_by(frame.host_time_ns)
    if sample is None or frame.host_time_ns - sample.host_time_ns > max_age_ns:
        return None
    return sample


def _lerp3(
    a: tuple[float, float, float] | None, b: tuple[float, float, float] | None, t: float
) -> tuple[float, float, float] | None:
    if a is None or b is None:
        return a if t < 0.5 else b
    return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2]))


def _device_time(sample: ImuSample) -> int:
    return sample.device_time_ns


def interpolate_at(samples: list[ImuSample], device_time_ns: int, max_age_ns: int) -> ImuSample | None:
    """The orientation at `device_time_ns` (IMU clock) from `samples` sorted by device time.

    Between two samples: slerp, unless they are more than `max_age_ns` apart (a dropout).
    After the last one by at most `max_age_ns`: extrapolated with its rate of turn (or the
    last two samples' slerp when the IMU gives no rate). Before the first: None.
    """
    if not samples:
        return None
    i = bisect.bisect_right(samples, device_time_ns, key=_device_time)  # no list of every time per frame
    if i == 0:
        return None
    a = samples[i - 1]
    if i < len(samples):
        b = samples[i]
        span = b.device_time_ns - a.device_time_ns
        if span > max_age_ns:
            return None
        t = (device_time_ns - a.device_time_ns) / span
        q = quat.slerp(a.quaternion, b.quaternion, t)
        return ImuSample(
            device_time_ns=device_time_ns,
            host_time_ns=a.host_time_ns + round(t * (b.host_time_ns - a.host_time_ns)),
            quaternion=q,
            acceleration=_lerp3(a.acceleration, b.acceleration, t),
            rate_of_turn=_lerp3(a.rate_of_turn, b.rate_of_turn, t),
        )
    ahead = device_time_ns - a.device_time_ns
    if ahead > max_age_ns:
        return None
    if ahead == 0:
        return a
    if a.rate_of_turn is not None:
        q = quat.integrate_body_rate(a.quaternion, a.rate_of_turn, ahead / 1e9)
    elif i >= 2:
        prev = samples[i - 2]
        t = (device_time_ns - prev.device_time_ns) / (a.device_time_ns - prev.device_time_ns)
        q = quat.slerp(prev.quaternion, a.quaternion, t)
    else:
        q = quat.normalise(a.quaternion)
    return ImuSample(
        device_time_ns=device_time_ns,
        host_time_ns=a.host_time_ns + ahead,
        quaternion=q,
        acceleration=a.acceleration,
        rate_of_turn=a.rate_of_turn,
    )


def pair_interpolated(
    frame: DepthFrame,
    history: ImuHistory,
    max_age_ns: int,
    camera_clock: ClockOffsetEstimator,
    imu_clock: ClockOffsetEstimator,
    camera_latency_ns: int = 0,
    imu_latency_ns: int = 0,
) -> ImuSample | None:
    """The orientation at the frame's exposure, from samples received by the frame's receipt.

    The frame's device time maps to the host time of its fastest possible receipt; less the
    camera's fixed latency that is the exposure in host time; plus the IMU's fixed latency,
    mapped back through the IMU clock's offset, it is the IMU device time to interpolate at.
    """
    if camera_clock.offset_ns is None or imu_clock.offset_ns is None:
        return None
    exposure_host = camera_clock.to_host(frame.device_time_ns) - camera_latency_ns
    target = imu_clock.to_device(exposure_host + imu_latency_ns)
    return interpolate_at(history.received_by(frame.host_time_ns), target, max_age_ns)


@dataclass
class SyncStats:
    frames: int = 0
    paired: int = 0
    stale: int = 0
    unusable: int = 0  # frames whose IMU samples held an orientation that cannot be interpolated


class Synchroniser:
    """Feeds IMU samples in from the IMU thread and pairs frames for the pipeline thread,
    by the method the configuration names."""

    def __init__(self, config: SyncConfig | None = None, history_capacity: int = 2048) -> None:
        self.config = config if config is not None else SyncConfig()
        self.history = ImuHistory(history_capacity)
        self.camera_clock = ClockOffsetEstimator(self.config.clock_window_s)
        self.imu_clock = ClockOffsetEstimator(self.config.clock_window_s)
        self.stats = SyncStats()
        self._max_age_ns = int(self.config.imu_max_age_ms * 1e6)
        self._camera_latency_ns = int(self.config.camera_latency_ms * 1e6)
        self._imu_latency_ns = int(self.config.imu_latency_ms * 1e6)

    def add_imu(self, sample: ImuSample) -> None:
        self.imu_clock.update(sample.device_time_ns, sample.host_time_ns)
        self.history.add(sample)

    def pair(self, frame: DepthFrame) -> ImuSample | None:
        self.camera_clock.update(frame.device_time_ns, frame.host_time_ns)
        if self.config.method == "latest":
            sample = pair_latest(frame, self.history, self._max_age_ns)
        else:
            try:
                sample = pair_interpolated(
                    frame, self.history, self._max_age_ns, self.camera_clock, self.imu_clock,
                    self._camera_latency_ns, self._imu_latency_ns,
                )
            except (ValueError, TypeError, IndexError, OverflowError):
                # A sample's quaternion cannot be interpolated (zero, non-finite, not four numbers):
                # the frame is paired with an orientation that says so, and the pipeline answers
                # bad_orientation for it, as for such a sample paired directly.
                sample = ImuSample(frame.device_time_ns, frame.host_time_ns, _UNUSABLE)
                self.stats.unusable += 1
        self.stats.frames += 1
        if sample is None:
            self.stats.stale += 1
        else:
            self.stats.paired += 1
        return sample
