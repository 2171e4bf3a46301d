"""The processing loop: one thread owns the perception step, takes the newest frame, publishes.

- Every IMU sample reaches the synchroniser exactly once and in order (drained by cursor).
- The newest unprocessed frame is taken; frames it passes over are counted, never worked through.
- At most `max_rate_hz` frames a second (a token bucket on the frames' receipt times, so camera
  jitter does not cost frames when the camera runs below the limit).
- With no frame to process, an explicit invalid message goes out before the last frame is
  `max_age_ms` old, and again every half of that while it lasts, naming the cause.
- A new epoch (a looped replay's next lap) resets the filter and the synchroniser.
- A pipeline exception on one frame is logged, counted and published as `internal_error`.
- A sensor its driver reports lost, or an IMU silent for longer than `sync.imu_max_age_ms`, turns
  the messages invalid at once (`camera_disconnected`, `imu_disconnected`, `imu_stale`), without
  waiting for the next frame or for the last one to age; the camera's cause is told first.

Time comes from an injectable clock, so pacing and freshness are tested without wall time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.sensor import SensorClosedError, SensorFinishedError
from drivers.threads import join_bounded
from drivers.types import DepthFrame, ImuSample, SensorState, SensorStatus
from efrs_service.config import Matrix3, ServiceConfig
from efrs_service.perception.classes import CLASS_NAMES
from efrs_service.perception.estimate import Estimate, InvalidReason
from efrs_service.perception.pipeline import SideView
from efrs_service.perception.step import PerceptionStep
from efrs_service.sensing.factory import SensorPair
from efrs_service.service.message import (
    EstimateMessage,
    Reason,
    SensorsHealth,
    from_estimate,
    sensor_health,
    without_frame,
)

log = logging.getLogger(__name__)

Clock = Callable[[], int]  # monotonic nanoseconds
_DOWN = (SensorState.RECONNECTING, SensorState.FAILED, SensorState.CLOSED)
_MAX_WAIT_S = 0.02
_TIMINGS_KEPT = 512
_VIEW_POINTS = 2000
_STATUS_EVERY_NS = 50_000_000
_YIELD_S = 0.0001
_LATE_MARGIN_NS = 10_000_000  # the slowest camera's notice is due this far inside max_age
_CADENCE_FRAMES = 32
_CADENCE_MIN = 8  # frames before the period is trusted
# A frame up to J early and the next up to J late leave a gap of period + 2J: 1.6 periods allow
# J of 0.3 periods, up to the margin inside max_age (at 15 fps: 90 ms, J up to 11 ms).
_LATE_PERIODS = 1.6


@dataclass
class LoopStats:
    processed: int = 0
    skipped: int = 0  # frames the camera delivered that the loop passed over to take a newer one
    rate_limited: int = 0  # frames left out to stay under max_rate_hz
    seam_frames: int = 0  # frames of an epoch already left behind
    imu_samples: int = 0
    imu_missed: int = 0
    errors: int = 0
    published: int = 0
    resets: int = 0
    invalid: Counter[str] = field(default_factory=Counter)
    timings: deque[dict[str, float]] = field(default_factory=lambda: deque(maxlen=_TIMINGS_KEPT))
    loop_ms: deque[float] = field(default_factory=lambda: deque(maxlen=_TIMINGS_KEPT))


@dataclass(frozen=True)
class LiveView:
    """What the status page draws: the image the CNN saw and the side view around it."""

    seq: int
    capture_host_ns: int
    image_bits: bytes  # np.packbits of the (size, size) image, row 0 = lowest z
    image_size: int
    window: tuple[float, float, float]  # x_min, z_min, side (m)
    slab: np.ndarray  # (<= 2000, 2) x, z


class TokenBucket:
    """At most `rate_hz` on average, bursts of two, on the times it is asked at."""

    def __init__(self, rate_hz: float, burst: float = 2.0) -> None:
        self.period_ns = 1e9 / rate_hz
        self.burst = burst
        self._tokens = burst
        self._last_ns: int | None = None

    def take(self, t_ns: int) -> bool:
        if self._last_ns is not None:
            self._tokens = min(self.burst, self._tokens + max(0, t_ns - self._last_ns) / self.period_ns)
        self._last_ns = t_ns
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False

    def reset(self) -> None:
        self._tokens, self._last_ns = self.burst, None


def filter_confidence(step: PerceptionStep, estimate: Estimate) -> float | None:
    """The filter's belief in its class (the HMM's posterior), else the CNN's probability of it."""
    if not estimate.valid or estimate.filtered_class is None:
        return None
    index = CLASS_NAMES.index(estimate.filtered_class)
    belief = getattr(step.pipeline.filter, "belief", None)
    if belief is not None:
        return min(1.0, max(0.0, float(belief[index])))
    return float(estimate.probabilities[index]) if estimate.probabilities else None


class ProcessingLoop:
    def __init__(
        self,
        sensors: SensorPair,
        step: PerceptionStep,
        config: ServiceConfig,
        publish: Callable[[EstimateMessage], None],
        *,
        clock: Clock = time.monotonic_ns,
        on_frame: Callable[[DepthFrame, tuple[ImuSample, ...], EstimateMessage], None] | None = None,
    ) -> None:
        self.sensors = sensors
        self.step = step
        self.config = config
        self._publish = publish
        self._clock = clock
        self._on_frame = on_frame
        self.stats = LoopStats()
        self.observe_duration: Callable[[float], None] | None = None  # a metrics histogram, in seconds
        self.view: LiveView | None = None
        self.last_message: EstimateMessage | None = None
        self.last_valid_ns: int | None = None  # when the last valid message went out (loop clock)
        self._bucket = TokenBucket(config.max_rate_hz)
        self._max_age_ns = int(config.max_age_ms * 1e6)
        # Say why before the REST side's own max_age check would have to: one wait early, so the
        # loop's named reason, not the generic 'stale', is what a poller sees first.
        self._stale_ns = max(self._max_age_ns // 2, self._max_age_ns - int(_MAX_WAIT_S * 1e9))
        # The last frames' receipt times (per frame: a skipped one counts), for the camera's period.
        self._cadence: deque[float] = deque(maxlen=_CADENCE_FRAMES)
        self._period_ns: float | None = None
        self._warned_period = False
        self._view_period_ns = int(1e9 / config.view_max_hz)
        self._last_view_ns: int | None = None
        self._imu_cursor = 0
        # Samples drained since the last processed frame, for on_frame (a recording keeps them all).
        self._imu_pending: deque[ImuSample] = deque(maxlen=8192)
        self._imu_newest_ns: int | None = None
        self._imu_max_age_ns = int(step.config.sync.imu_max_age_ms * 1e6)
        self._epoch = 0
        self._last_frame: DepthFrame | None = None  # the newest frame taken (processed or left out)
        self._last_invalid_ns: int | None = None
        self._finished = False
        self._started_ns = clock()
        self._seq = 0
        self._status_cache: tuple[int, SensorStatus, SensorStatus] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending_mount: Matrix3 | None = None

    def set_mount(self, camera_to_imu: Matrix3) -> None:
        """Use this mount rotation from the next frame on (a calibration's result; any thread)."""
        self._pending_mount = camera_to_imu

    def _apply_pending_mount(self) -> None:
        mount, self._pending_mount = self._pending_mount, None
        if mount is None:
            return
        pipeline = self.step.pipeline
        config = pipeline.config.with_mount(mount)
        pipeline.config = self.step.config = config

    # -- the thread ----------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="efrs-loop", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 3.0) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            join_bounded(thread, timeout_s, "processing loop")

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.run_once(_MAX_WAIT_S)
            except Exception:  # the loop must outlive anything one iteration does
                self.stats.errors += 1
                log.exception("processing loop iteration failed")
                self._stop.wait(_MAX_WAIT_S)

    # -- one iteration ---------------------------------------------------------------------

    def run_once(self, wait_s: float) -> EstimateMessage | None:
        """Process the newest new frame (waiting up to `wait_s` for one), or publish why there is
        none once that is due. Returns what was published, if anything."""
        self._drain_imu()
        # Wake for the invalid notice when it is due, not a wait later.
        wait_s = min(wait_s, max(0.0, (self._wake_due_ns() - self._clock()) / 1e9))
        frame = self._newest_new_frame(wait_s)
        if frame is not None:
            self._drain_imu()  # samples that came while waiting
            return self._process(frame)
        return self._maybe_publish_invalid()

    def _drain_imu(self) -> None:
        try:
            batch = self.sensors.imu.drain(self._imu_cursor)
        except SensorClosedError:
            return
        self._imu_cursor = batch.cursor
        self.stats.imu_missed += batch.missed
        for sample in batch.samples:
            if sample.epoch != self._epoch:
                self._new_epoch(sample.epoch)
            self.step.add_imu(sample)
        self.stats.imu_samples += len(batch.samples)
        if self._on_frame is not None:
            self._imu_pending.extend(batch.samples)
        if batch.samples:
            self._imu_newest_ns = batch.samples[-1].host_time_ns

    def _new_epoch(self, epoch: int) -> None:
        log.debug("stream epoch %d -> %d: filter and synchroniser reset", self._epoch, epoch)
        self._epoch = epoch
        self.step.reset()
        self._bucket.reset()
        self.stats.resets += 1

    def _is_new(self, frame: DepthFrame) -> bool:
        last = self._last_frame
        return last is None or (frame.epoch, frame.host_time_ns) > (last.epoch, last.host_time_ns)

    def _newest_new_frame(self, wait_s: float) -> DepthFrame | None:
        camera = self.sensors.camera
        try:
            frame = camera.read_latest()
        except TimeoutError:
            frame = None
        if frame is None or not self._is_new(frame):
            try:
                camera.wait_next(wait_s)
                frame = camera.read_latest()
            except (TimeoutError, SensorClosedError):
                if not camera.is_connected:
                    self._stop.wait(wait_s)  # wait_next does not wait on a sensor not yet connected
                return None
            except SensorFinishedError:
                self._finished = True
                return None
        if not self._is_new(frame):
            return None
        last = self._last_frame
        self._last_frame = frame
        if frame.epoch < self._epoch:
            self.stats.seam_frames += 1
            return None
        if frame.epoch > self._epoch:
            self._new_epoch(frame.epoch)
        elif last is not None and last.epoch == frame.epoch:
            passed_over = max(0, frame.sequence - last.sequence - 1)
            self.stats.skipped += passed_over
            self._track_period(frame.host_time_ns, passed_over)
        if not self._bucket.take(frame.host_time_ns):
            self.stats.rate_limited += 1
            return None
        return frame

    def _process(self, frame: DepthFrame) -> EstimateMessage:
        t0 = time.perf_counter_ns()
        if self._pending_mount is not None:
            self._apply_pending_mount()
        try:
            estimate = self.step.process(frame)
        except Exception as exc:
            self.stats.errors += 1
            if self.stats.errors <= 10 or self.stats.errors % 100 == 0:
                log.error("frame %d: pipeline failed (%d so far): %s", frame.sequence, self.stats.errors, exc,
                          exc_info=self.stats.errors <= 10)  # fmt: skip
            estimate = Estimate(frame.sequence, frame.device_time_ns, frame.host_time_ns, False)
            reason: Reason | None = Reason.INTERNAL_ERROR
        else:
            reason = self._imu_reason() if estimate.reason is InvalidReason.STALE_IMU else None
            self.stats.timings.append(estimate.timings_ms)
            if estimate.valid and (self._imu_down() or self._imu_silent()):
                # The IMU is gone or has gone quiet: its last samples may still be young enough to
                # pair with this frame, but the controller is told now, not a frame later.
                estimate = Estimate(frame.sequence, frame.device_time_ns, frame.host_time_ns, False,
                                    InvalidReason.STALE_IMU)  # fmt: skip
                reason = self._imu_reason()
        now = self._clock()
        confidence = filter_confidence(self.step, estimate)
        message = from_estimate(estimate, self._next_seq(), now, self.health(now), confidence, reason)
        self.stats.processed += 1
        self._last_invalid_ns = None
        self._finished = False
        self._emit(message)
        # Give the GIL up for a moment: the event loop, woken by the hand-over, sends the message
        # now instead of after this thread's bookkeeping (up to a switch interval, 0.5 ms).
        time.sleep(_YIELD_S)
        self._update_view(message, now)
        if self._on_frame is not None:
            imu = tuple(self._imu_pending)
            self._imu_pending.clear()
            self._on_frame(frame, imu, message)
        elapsed_ns = time.perf_counter_ns() - t0
        self.stats.loop_ms.append(elapsed_ns / 1e6)
        if self.observe_duration is not None:
            self.observe_duration(elapsed_ns / 1e9)
        return message

    def _imu_down(self) -> bool:
        imu = self.sensors.imu
        return not imu.is_connected or imu.status.state in _DOWN

    def _imu_reason(self) -> Reason:
        return Reason.IMU_DISCONNECTED if self._imu_down() else Reason.IMU_STALE

    def _camera_down(self) -> bool:
        camera = self.sensors.camera
        return not camera.is_connected or camera.status.state in _DOWN

    def _camera_reason(self) -> Reason:
        if self._finished:
            return Reason.REPLAY_FINISHED
        if self._camera_down():
            return Reason.CAMERA_DISCONNECTED
        if self._last_frame is None and self.stats.processed == 0:
            return Reason.STARTING
        return Reason.CAMERA_STALE

    def _imu_silent(self) -> bool:
        """No IMU sample for longer than a frame may be paired with (sync.imu_max_age_ms)."""
        return self._imu_newest_ns is not None and self._clock() - self._imu_newest_ns > self._imu_max_age_ns

    def _imu_notice_due_ns(self) -> int | None:
        """While messages are valid: when the IMU's silence is to be told, frame or no frame.
        Only once the camera has gone on for half that age after the IMU's last sample: when both
        stop together (a paused replay, a shared cable) the camera's silence is the one told."""
        newest, frame = self._imu_newest_ns, self._last_frame
        if newest is None or self.last_message is None or not self.last_message.valid or frame is None:
            return None
        if frame.host_time_ns - newest < self._imu_max_age_ns // 2:
            return None
        return newest + self._imu_max_age_ns + 1

    def _wake_due_ns(self) -> int:
        due, imu_due = self._notice_due_ns(), self._imu_notice_due_ns()
        return due if imu_due is None else min(due, imu_due)

    def _maybe_publish_invalid(self) -> EstimateMessage | None:
        now = self._clock()
        untold = self._last_invalid_ns is None
        if now < self._notice_due_ns() and not (untold and (self._finished or self._camera_down())):
            # The camera is neither overdue nor lost, so a silence to tell can only be the IMU's.
            imu_due = self._imu_notice_due_ns()
            if imu_due is None or now < imu_due:
                return None
            message = without_frame(self._next_seq(), now, self.health(now), self._imu_reason())
            self._emit(message)
            return message
        message = without_frame(self._next_seq(), now, self.health(now), self._camera_reason())
        self._last_invalid_ns = now
        self._emit(message)
        return message

    def _track_period(self, t_ns: int, passed_over: int) -> None:
        if self._cadence and not 0 < t_ns - self._cadence[-1] < self._max_age_ns * (passed_over + 1):
            self._cadence.clear()  # a stall, or time going back: measure afresh (the last period stands)
        if self._cadence and passed_over:
            step = (t_ns - self._cadence[-1]) / (passed_over + 1)
            self._cadence.extend(self._cadence[-1] + step * (k + 1) for k in range(min(passed_over, _CADENCE_FRAMES)))
        self._cadence.append(float(t_ns))
        n = len(self._cadence)
        if n > _CADENCE_MIN:
            self._period_ns = (self._cadence[-1] - self._cadence[0]) / (n - 1)
            if self._period_ns >= 0.8 * self._max_age_ns and not self._warned_period:
                self._warned_period = True  # once: a configuration's problem, not a frame's
                log.warning("camera frames come every %.0f ms, close to or over service.max_age_ms (%.0f ms): "
                            "messages will turn invalid between frames; raise max_age_ms or the camera's rate",
                            self._period_ns / 1e6, self._max_age_ns / 1e6)  # fmt: skip

    @property
    def camera_period_ns(self) -> float | None:
        """The camera's frame period, measured over its last frames (None until it has given some)."""
        return self._period_ns

    def _stale_after_ns(self) -> int:
        """How long after the last frame the loop says the camera is stale: a wait before max_age,
        but not within a late frame of a slow camera (1.6 periods: at 15 fps, frames 67 ms apart
        may come one 10 ms early and the next 10 ms late), and never later than a margin inside
        max_age, left for the wake-up and the hand-over on a busy machine. Until the period is
        known, that latest time."""
        latest = self._max_age_ns - _LATE_MARGIN_NS
        if self._period_ns is None:
            return latest
        return int(min(latest, max(self._stale_ns, _LATE_PERIODS * self._period_ns)))

    def _notice_due_ns(self) -> int:
        """When an invalid notice is due if no frame comes: before the last frame is max_age old,
        then a heartbeat every half of max_age."""
        if self._last_invalid_ns is not None:
            return self._last_invalid_ns + self._max_age_ns // 2
        since = self._last_frame.host_time_ns if self._last_frame is not None else self._started_ns
        return since + self._stale_after_ns()

    def _next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _emit(self, message: EstimateMessage) -> None:
        self.last_message = message
        if message.valid:
            self.last_valid_ns = message.publish_host_ns
        self.stats.published += 1
        if not message.valid and message.reason is not None:
            self.stats.invalid[message.reason.value] += 1
        self._publish(message)

    def health(self, now_ns: int) -> SensorsHealth:
        # A sensor's status is a locked copy of its counters: read it at most every 50 ms for the
        # messages (the loop's own decisions read it fresh).
        if self._status_cache is None or now_ns - self._status_cache[0] >= _STATUS_EVERY_NS:
            self._status_cache = (now_ns, self.sensors.camera.status, self.sensors.imu.status)
        _, camera, imu = self._status_cache
        frame_ns = self._last_frame.host_time_ns if self._last_frame is not None else None
        return SensorsHealth(
            camera=sensor_health(camera, frame_ns, now_ns), imu=sensor_health(imu, self._imu_newest_ns, now_ns)
        )

    def _update_view(self, message: EstimateMessage, now_ns: int) -> None:
        if self._last_view_ns is not None and now_ns - self._last_view_ns < self._view_period_ns:
            return
        view = self.step.pipeline.last_view
        if not isinstance(view, SideView) or message.capture_host_ns is None:
            return
        self._last_view_ns = now_ns
        slab = view.slab
        if slab.shape[0] > _VIEW_POINTS:
            slab = slab[:: -(-slab.shape[0] // _VIEW_POINTS)]
        geometry = self.step.config.geometry
        self.view = LiveView(
            seq=message.seq, capture_host_ns=message.capture_host_ns,
            image_bits=np.packbits(view.image.astype(bool)).tobytes(), image_size=int(view.image.shape[0]),
            window=(float(view.window.x_min), float(view.window.z_min), float(geometry.window_m)),
            slab=np.round(slab.astype(np.float64), 4),
        )  # fmt: skip
