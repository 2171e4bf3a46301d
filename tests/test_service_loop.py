"""The processing loop on hand-driven sensors and a fake clock: no wall time, no threads."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.sensor import ImuBatch, SensorClosedError, SensorFinishedError, batch_after
from drivers.types import DepthFrame, ImuSample, SensorState, SensorStatus
from efrs_service.config import PipelineConfig, ServiceConfig
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.step import PerceptionStep
from efrs_service.sensing.factory import SensorPair
from efrs_service.service.loop import ProcessingLoop, TokenBucket
from efrs_service.service.message import EstimateMessage, Reason
from efrs_service.simulation.walk import TerrainSegment, render_static

MS = 1_000_000
LEVEL_FRAME, LEVEL_IMU = render_static((TerrainSegment(Terrain.LEVEL_GROUND, 4.0),), 0.5, 30.0, noise=False, seed=1)


class FakeClock:
    def __init__(self, t_ns: int = 10_000 * MS) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns

    def advance(self, ms: float) -> None:
        self.t_ns += int(ms * MS)


class HandCamera:
    """A camera the test feeds; wait_next never blocks (the fake clock does not move by itself)."""

    def __init__(self) -> None:
        self.frames: list[DepthFrame] = []
        self.state = SensorState.STREAMING
        self.connected = True
        self.finished = False

    def push(self, frame: DepthFrame) -> None:
        self.frames.append(frame)

    def connect(self):
        return self

    def close(self) -> None:
        self.connected = False

    @property
    def is_connected(self) -> bool:
        return self.connected

    def read_latest(self, max_age_s: float | None = None) -> DepthFrame:
        if not self.frames:
            raise TimeoutError("no frame")
        return self.frames[-1]

    def wait_next(self, timeout_s: float) -> DepthFrame:
        if not self.connected:
            raise SensorClosedError("closed")
        if self.finished:
            raise SensorFinishedError("played out")
        raise TimeoutError("nothing new")

    @property
    def status(self) -> SensorStatus:
        return SensorStatus("hand:camera", self.state, len(self.frames), extra={"fps": 45.0})


class HandImu(HandCamera):
    def __init__(self) -> None:
        super().__init__()
        self.samples: list[ImuSample] = []

    def push(self, sample: ImuSample) -> None:  # type: ignore[override]
        self.samples.append(sample)

    def read_latest(self, max_age_s: float | None = None) -> ImuSample:  # type: ignore[override]
        if not self.samples:
            raise TimeoutError("no sample")
        return self.samples[-1]

    def drain(self, cursor: int = 0) -> ImuBatch:
        return batch_after(self.samples[-64:], len(self.samples), cursor)


def constant_classifier(image: np.ndarray) -> np.ndarray:
    p = np.full(NUM_CLASSES, 0.01, dtype=np.float32)
    p[Terrain.LEVEL_GROUND] = 0.96
    return p


class Rig:
    """A loop over hand-driven sensors: frames and IMU samples at chosen host times."""

    def __init__(self, **service: object) -> None:
        self.clock = FakeClock()
        self.camera, self.imu = HandCamera(), HandImu()
        config = PipelineConfig()
        self.step = PerceptionStep(config, Pipeline(config, classifier=constant_classifier))
        self.added: list[ImuSample] = []
        add = self.step.add_imu
        self.step.add_imu = lambda s: (self.added.append(s), add(s))  # type: ignore[method-assign]
        self.published: list[EstimateMessage] = []
        self.loop = ProcessingLoop(SensorPair(self.camera, self.imu, "hand"), self.step, ServiceConfig(**service),
                                   self.published.append, clock=self.clock)  # fmt: skip
        self._frame_seq = 0
        self._imu_seq = 0

    def frame(self, epoch: int = 0) -> DepthFrame:
        self._frame_seq += 1
        t = self.clock.t_ns
        frame = dataclasses.replace(LEVEL_FRAME, device_time_ns=t - 5 * MS, host_time_ns=t, sequence=self._frame_seq,
                                    epoch=epoch)  # fmt: skip
        self.camera.push(frame)
        return frame

    def imu_sample(self, epoch: int = 0) -> ImuSample:
        self._imu_seq += 1
        t = self.clock.t_ns
        sample = dataclasses.replace(LEVEL_IMU, device_time_ns=t - 1 * MS, host_time_ns=t,
                                     packet_counter=self._imu_seq, epoch=epoch)  # fmt: skip
        self.imu.push(sample)
        return sample

    def walk(self, ms: float, fps: float = 45.0, imu_hz: float = 100.0, run_every_ms: float | None = None) -> None:
        """`ms` of sensor traffic on the fake clock, the loop running every `run_every_ms` (default: each frame)."""
        step_ms = 0.5
        next_frame, next_imu = 0.0, 0.0
        next_run = 0.0
        every = run_every_ms if run_every_ms is not None else 1000.0 / fps
        t = 0.0
        while t < ms:
            if t >= next_imu:
                self.imu_sample()
                next_imu += 1000.0 / imu_hz
            if t >= next_frame:
                self.frame()
                next_frame += 1000.0 / fps
            if t >= next_run:
                self.loop.run_once(0.0)
                next_run += every
            self.clock.advance(step_ms)
            t += step_ms


def test_every_imu_sample_reaches_the_synchroniser_once_and_in_order_whatever_the_loop_timing() -> None:
    for run_every_ms in (1.0, 7.0, 22.2, 95.0):
        rig = Rig()
        rig.walk(600, run_every_ms=run_every_ms)
        rig.loop.run_once(0.0)
        assert rig.added == rig.imu.samples, run_every_ms
        assert rig.loop.stats.imu_samples == len(rig.imu.samples) and rig.loop.stats.imu_missed == 0


def test_the_newest_frame_is_taken_never_twice_and_the_ones_passed_over_are_counted() -> None:
    rig = Rig()
    rig.imu_sample()
    first = rig.frame()
    rig.clock.advance(5)
    rig.imu_sample()
    message = rig.loop.run_once(0.0)
    assert message is not None and message.valid and message.capture_host_ns == first.host_time_ns
    for _ in range(3):
        rig.clock.advance(22)
        rig.imu_sample()
        newest = rig.frame()
    message = rig.loop.run_once(0.0)
    assert message.capture_host_ns == newest.host_time_ns
    assert rig.loop.stats.skipped == 2 and rig.loop.stats.processed == 2
    assert rig.loop.run_once(0.0) is None  # nothing new, and not stale yet
    assert rig.loop.stats.processed == 2


def test_45_hz_is_sustained_with_no_frame_skipped_and_the_rate_cap_holds() -> None:
    rig = Rig(max_rate_hz=60.0)
    rig.walk(2000, fps=45.0)
    stats = rig.loop.stats
    assert stats.processed == len(rig.camera.frames) and stats.skipped == 0 and stats.rate_limited == 0
    capped = Rig(max_rate_hz=40.0)
    capped.walk(2000, fps=45.0)
    rate = capped.loop.stats.processed / 2.0
    assert 38.0 <= rate <= 41.0, rate
    assert capped.loop.stats.rate_limited == len(capped.camera.frames) - capped.loop.stats.processed


def test_token_bucket_absorbs_jitter_below_the_cap() -> None:
    bucket = TokenBucket(45.0)
    rng = np.random.default_rng(0)
    t, taken = 0, 0
    for _ in range(900):
        t += int((1e9 / 40.0) * (1 + rng.uniform(-0.3, 0.3)))
        taken += bucket.take(t)
    assert taken == 900


def test_a_stalled_camera_turns_the_message_invalid_within_100_ms() -> None:
    rig = Rig()
    rig.walk(200)
    assert rig.published[-1].valid
    last_capture = rig.camera.frames[-1].host_time_ns
    before = len(rig.published)
    message = None
    while message is None and rig.clock.t_ns - last_capture <= 100 * MS:
        rig.imu_sample()
        message = rig.loop.run_once(0.0)
        rig.clock.advance(1)
    assert message is not None and len(rig.published) == before + 1
    assert not message.valid and message.reason is Reason.CAMERA_STALE and message.mode is None
    # not at the first late frame (a 45 fps camera's period is 22 ms), and before max_age
    assert 3 * 22 <= (message.publish_host_ns - last_capture) / MS < 100
    # and again every half max_age while it lasts, so a subscriber hears it is still stale
    rig.clock.advance(50)
    again = rig.loop.run_once(0.0)
    assert again is not None and again.reason is Reason.CAMERA_STALE and again.seq > message.seq


@pytest.mark.parametrize(("state", "connected", "finished", "reason"), [
    (SensorState.RECONNECTING, True, False, Reason.CAMERA_DISCONNECTED),
    (SensorState.FAILED, False, False, Reason.CAMERA_DISCONNECTED),
    (SensorState.STALE, True, True, Reason.REPLAY_FINISHED),
])  # fmt: skip
def test_the_invalid_state_names_its_cause(state: SensorState, connected: bool, finished: bool, reason: Reason) -> None:
    rig = Rig()
    rig.walk(100)
    rig.camera.state, rig.camera.connected, rig.camera.finished = state, connected, finished
    rig.clock.advance(100)
    message = rig.loop.run_once(0.0)
    assert message is not None and not message.valid and message.reason is reason


def test_a_camera_its_driver_reports_lost_is_told_at_once_not_when_its_last_frame_ages() -> None:
    rig = Rig()
    rig.walk(100)
    rig.camera.state = SensorState.RECONNECTING
    rig.clock.advance(1)
    message = rig.loop.run_once(0.0)
    assert message is not None and message.reason is Reason.CAMERA_DISCONNECTED
    assert rig.loop.run_once(0.0) is None  # then the heartbeat, every half max_age
    rig.clock.advance(50)
    assert rig.loop.run_once(0.0).reason is Reason.CAMERA_DISCONNECTED


def test_before_any_frame_the_service_says_it_is_starting() -> None:
    rig = Rig()
    rig.clock.advance(101)
    message = rig.loop.run_once(0.0)
    assert message is not None and message.reason is Reason.STARTING and message.capture_host_ns is None


def test_a_stale_or_lost_imu_is_told_apart() -> None:
    rig = Rig()
    rig.walk(200)
    rig.clock.advance(60)  # the IMU falls silent: frames go on
    rig.frame()
    message = rig.loop.run_once(0.0)
    assert not message.valid and message.reason is Reason.IMU_STALE
    rig.imu.state = SensorState.RECONNECTING
    rig.clock.advance(20)
    rig.frame()
    assert rig.loop.run_once(0.0).reason is Reason.IMU_DISCONNECTED


def test_an_imu_its_driver_reports_lost_turns_the_next_frame_invalid_though_its_samples_are_young() -> None:
    rig = Rig()
    rig.walk(200)
    rig.imu.state = SensorState.RECONNECTING
    rig.clock.advance(5)  # the newest sample is 5-15 ms old: young enough to pair
    rig.frame()
    message = rig.loop.run_once(0.0)
    assert not message.valid and message.reason is Reason.IMU_DISCONNECTED and message.mode is None


def test_an_imu_that_falls_silent_is_told_between_frames_as_soon_as_its_samples_are_too_old() -> None:
    rig = Rig()
    rig.walk(200)
    newest = rig.imu.samples[-1].host_time_ns
    max_age = PipelineConfig().sync.imu_max_age_ms * MS
    rig.clock.t_ns = int(newest + 0.6 * max_age)  # the camera goes on
    rig.frame()
    assert rig.loop.run_once(0.0).valid  # its samples still young enough
    rig.clock.t_ns = int(newest + max_age)  # the camera is not overdue; the IMU not quite
    assert rig.loop.run_once(0.0) is None
    rig.clock.advance(1)
    message = rig.loop.run_once(0.0)
    assert message is not None and not message.valid and message.reason is Reason.IMU_STALE
    assert message.capture_host_ns is None  # no frame behind it
    assert rig.loop.run_once(0.0) is None  # told once; frames that come are invalid themselves
    rig.frame()
    assert rig.loop.run_once(0.0).reason is Reason.IMU_STALE


def test_when_both_sensors_stop_together_the_camera_is_the_one_told() -> None:
    rig = Rig()
    rig.walk(200)  # a paused replay: the last frame and the last sample within an IMU period
    last_frame = rig.camera.frames[-1].host_time_ns
    rig.clock.t_ns = last_frame + 79 * MS  # past the IMU's age, short of the camera's notice
    assert rig.loop.run_once(0.0) is None
    rig.clock.t_ns = last_frame + 91 * MS  # the camera's notice is due before max_age (100 ms)
    assert rig.loop.run_once(0.0).reason is Reason.CAMERA_STALE


def test_a_pipeline_exception_is_counted_published_as_internal_error_and_the_loop_goes_on() -> None:
    rig = Rig()
    rig.walk(100)
    real = rig.step.pipeline.classifier
    rig.step.pipeline.classifier = lambda image: (_ for _ in ()).throw(RuntimeError("boom"))
    rig.clock.advance(22)
    rig.imu_sample()
    rig.frame()
    message = rig.loop.run_once(0.0)
    assert not message.valid and message.reason is Reason.INTERNAL_ERROR and rig.loop.stats.errors == 1
    rig.step.pipeline.classifier = real
    rig.clock.advance(22)
    rig.imu_sample()
    rig.frame()
    assert rig.loop.run_once(0.0).valid


def test_a_new_epoch_resets_filter_and_synchroniser_so_no_decision_spans_the_seam() -> None:
    rig = Rig()
    rig.walk(300)
    assert rig.step.pipeline.filter.belief is not None
    resets: list[int] = []
    reset = rig.step.reset
    rig.step.reset = lambda: (resets.append(1), reset())  # type: ignore[method-assign]
    rig.clock.advance(10)
    rig.imu_sample(epoch=1)
    rig.clock.advance(10)
    old_lap = rig.frame(epoch=0)  # a frame of the lap already left behind
    assert rig.loop.run_once(0.0) is None and rig.loop.stats.seam_frames == 1
    assert resets == [1] and len(rig.step.synchroniser.history) == 1
    rig.imu_sample(epoch=1)
    rig.clock.advance(10)
    rig.frame(epoch=1)
    message = rig.loop.run_once(0.0)
    assert message.valid and message.capture_host_ns > old_lap.host_time_ns and resets == [1]


def _jittered_walk(rig: Rig, seconds: float, fps: float, jitter_ms: float, seed: int = 0) -> None:
    """Frames `fps` apart, each up to `jitter_ms` early or late; IMU at 100 Hz; the loop every 1 ms."""
    rng = np.random.default_rng(seed)
    period = 1000.0 / fps
    due = [k * period + rng.uniform(-jitter_ms, jitter_ms) for k in range(1, int(seconds * fps))]
    t, next_imu = 0.0, 0.0
    while due:
        if t >= next_imu:
            rig.imu_sample()
            next_imu += 10.0
        if t >= due[0]:
            due.pop(0)
            rig.frame()
        rig.loop.run_once(0.0)
        rig.clock.advance(1)
        t += 1.0


@pytest.mark.parametrize("fps", [15.0, 25.0, 45.0])
def test_a_slow_camera_with_jitter_is_never_called_stale_and_a_stalled_one_is_within_100_ms(fps: float) -> None:
    rig = Rig(max_rate_hz=60.0)
    _jittered_walk(rig, 10.0, fps, jitter_ms=10.0)
    assert rig.loop.stats.processed > 0.95 * 10 * fps
    spurious = [m.reason for m in rig.published if not m.valid]
    assert spurious == [], f"{len(spurious)} invalid messages from a healthy {fps:g} fps camera: {spurious[:5]}"
    # The same camera stalls: the loop still says so before the last frame is max_age old.
    last_capture = rig.camera.frames[-1].host_time_ns
    message = None
    while message is None and rig.clock.t_ns - last_capture <= 100 * MS:
        rig.imu_sample()
        message = rig.loop.run_once(0.0)
        rig.clock.advance(1)
    assert message is not None and message.reason is Reason.CAMERA_STALE
    assert (message.publish_host_ns - last_capture) / MS < 100


def test_a_camera_too_slow_for_max_age_is_said_once_in_the_log(caplog: pytest.LogCaptureFixture) -> None:
    for fps, warned in ((11.0, True), (15.0, False)):
        caplog.clear()
        rig = Rig(max_rate_hz=60.0)
        with caplog.at_level("WARNING", logger="efrs_service.service.loop"):
            _jittered_walk(rig, 3.0, fps, jitter_ms=0.0)
        said = [r for r in caplog.records if "max_age_ms" in r.getMessage()]
        assert len(said) == (1 if warned else 0), (fps, [r.getMessage() for r in said])
