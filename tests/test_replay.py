"""Replay fakes: recordings delivered through the drivers' interface in three timing modes."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from drivers.types import DepthFrame, ImuSample, SensorState
from efrs_service.benchmarks.recording import synthetic_frame
from efrs_service.recording import RecordingError, RecordingReader, RecordingWriter
from fakes.replay import ReplayCamera, ReplayClock, ReplayFinished, ReplayImu, open_replay

N_FRAMES = 18  # 0.4 s at 45 fps
IMU_PERIOD_NS = 10_000_000


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("replay") / "walk.mcap"
    rng = np.random.default_rng(0)
    frames = [synthetic_frame(i, rng) for i in range(N_FRAMES)]
    t0 = frames[0].host_time_ns - 20_000_000
    with RecordingWriter(path, unix_offset_ns=1_700_000_000 * 10**9, source="test") as w:
        for i in range(45):
            w.write_imu(ImuSample(i * IMU_PERIOD_NS, t0 + i * IMU_PERIOD_NS + 1_000_000, (1.0, 0.0, 0.0, 0.0),
                                  packet_counter=i))
        for f in frames:
            w.write_depth(f)
    return path


def _recorded(path: Path) -> tuple[list[DepthFrame], list[ImuSample]]:
    r = RecordingReader(path)
    return list(r.frames()), list(r.imu_samples())


def _drain(source: ReplayCamera | ReplayImu, timeout_s: float = 5.0) -> list:
    got = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got.append(source.wait_next(0.5))
        except ReplayFinished:
            return got
        except TimeoutError:
            continue
    raise AssertionError("replay did not finish in time")


def test_fast_replay_delivers_everything_in_recorded_order(recording: Path) -> None:
    frames, imu = _recorded(recording)
    camera, sensor = open_replay(recording, timing="fast")
    with camera, sensor:
        deadline = time.monotonic() + 10
        while not camera.clock.finished and time.monotonic() < deadline:
            time.sleep(0.01)
        clock = camera.clock
        assert clock.finished
        # The two threads took turns exactly as the recording interleaves them.
        assert list(clock.delivered) == [(i, kind) for i, (_t, kind) in enumerate(clock.timeline)]
        got_frames, got_imu = camera.history(), sensor.history()
        status = camera.status
        with pytest.raises(ReplayFinished):
            camera.wait_next(1.0)
    assert status.source == f"replay:{recording}" and status.extra["fake"] is True
    assert status.state is SensorState.STALE and status.extra["finished"] is True
    assert status.frames == N_FRAMES
    offset = got_frames[0].host_time_ns - frames[0].host_time_ns
    for g, f in zip(got_frames, frames, strict=True):
        assert np.array_equal(g.points, f.points) and np.array_equal(g.confidence, f.confidence)
        assert g.device_time_ns == f.device_time_ns and g.host_time_ns - f.host_time_ns == offset
    assert [s.packet_counter for s in got_imu] == [s.packet_counter for s in imu]
    assert all(g.host_time_ns - s.host_time_ns == offset for g, s in zip(got_imu, imu, strict=True))
    assert camera.status.state is SensorState.CLOSED


def test_realtime_replay_is_paced_to_the_recording(recording: Path) -> None:
    frames, _ = _recorded(recording)
    span_s = (frames[-1].host_time_ns - frames[0].host_time_ns) / 1e9
    for speed in (1.0, 2.0):
        with ReplayCamera(recording, "realtime", speed=speed) as camera:
            t0 = time.monotonic()
            got = _drain(camera)
            elapsed = time.monotonic() - t0
            assert camera.status.frames == N_FRAMES
            assert len(got) >= N_FRAMES // 2  # a waiter may miss some, as with a live camera
            assert span_s / speed * 0.9 <= elapsed <= span_s / speed + 1.0
            if speed == 1.0:
                # Host times are shifted onto the live clock: a frame's age is real.
                lag = (time.monotonic_ns() - got[-1].host_time_ns) / 1e9
                assert -0.05 <= lag < 0.5
                time.sleep(0.15)
                with pytest.raises(TimeoutError, match="old"):
                    camera.read_latest(max_age_s=0.1)
                assert camera.read_latest(max_age_s=5.0).sequence == N_FRAMES - 1


def test_stepped_replay_moves_only_when_told(recording: Path) -> None:
    frames, imu = _recorded(recording)
    camera, sensor = open_replay(recording, timing="stepped")
    with camera, sensor:
        time.sleep(0.2)
        with pytest.raises(TimeoutError, match=r"no frame yet \(state streaming\)"):
            camera.read_latest()
        with pytest.raises(TimeoutError):
            sensor.read_latest()
        first = camera.step()
        assert first.sequence == frames[0].sequence
        # Every IMU sample recorded before the frame came first, and nothing after it.
        before = [s for s in imu if s.host_time_ns <= frames[0].host_time_ns]
        assert len(sensor.history()) == len(before)
        s = sensor.step()
        assert s.packet_counter == len(before)
        assert camera.read_latest().sequence == 0  # the camera did not move
        kinds = [camera.clock.step() for _ in range(5)]
        assert set(kinds) <= {"depth", "imu"}
        # In stepped mode ages are measured on the replay's clock, not the wall's.
        time.sleep(0.1)
        assert sensor.read_latest(max_age_s=0.05) is not None
        while True:
            try:
                camera.step()
            except ReplayFinished:
                break
        assert camera.status.frames == N_FRAMES
        with pytest.raises(ReplayFinished):
            camera.clock.step("depth")


def test_a_lone_source_skips_what_it_does_not_play(recording: Path) -> None:
    clock = ReplayClock(recording, "fast")
    camera = ReplayCamera(recording, clock=clock)
    with camera:
        clock.start()  # no IMU source will come: start without it
        _drain(camera)  # fast: a slow consumer misses frames, as with a live camera
        assert clock.finished and camera.status.frames == N_FRAMES
        assert camera.status.extra["skipped"] == 0
    with ReplayImu(recording, "fast") as sensor:
        _drain(sensor)
        assert sensor.status.frames == sensor.status.extra["recorded"] == 45
        assert len(sensor.history()) == 45


def test_bad_replay_arguments_are_refused(recording: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="timing must be one of"):
        ReplayCamera(recording, "slow")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="speed"):
        ReplayClock(recording, speed=0.0)
    junk = tmp_path / "junk.mcap"
    junk.write_text("no")
    with pytest.raises(RecordingError, match="is not an EFRS recording"):
        ReplayImu(junk)
    clock = ReplayClock(recording, "fast")
    with pytest.raises(ValueError, match="differs from the shared clock"):
        ReplayCamera(recording, "stepped", clock=clock)
    with pytest.raises(ValueError, match="replay clock plays"):
        ReplayCamera(junk, clock=clock)
    with ReplayCamera(recording, "realtime") as camera, pytest.raises(RuntimeError, match="needs timing='stepped'"):
        camera.step()
    with pytest.raises(RuntimeError, match="closed"):
        camera.wait_next(0.1)
    camera.close()  # idempotent
    imu_only = tmp_path / "imu_only.mcap"
    with RecordingWriter(imu_only) as w:
        w.write_imu(ImuSample(0, 0, (1.0, 0.0, 0.0, 0.0)))
    with pytest.raises(RecordingError, match="no frames to replay"):
        ReplayCamera(imu_only)


def test_a_looped_replay_keeps_a_bounded_record_of_what_it_delivered(recording: Path) -> None:
    from fakes.replay import DELIVERED_KEPT

    camera, sensor = open_replay(recording, timing="fast", loop=True)
    with camera, sensor:
        deadline = time.monotonic() + 20
        while camera.status.frames + sensor.status.frames < 2 * DELIVERED_KEPT and time.monotonic() < deadline:
            time.sleep(0.01)
        delivered = camera.status.frames + sensor.status.frames
        kept = len(camera.clock.delivered)
    assert delivered >= 2 * DELIVERED_KEPT, delivered
    assert kept <= DELIVERED_KEPT  # what a served replay holds stays put however long it runs
