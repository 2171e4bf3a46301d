"""One contract (drivers/sensor.py) over every camera and IMU: the live drivers on their fakes,
the replay fakes and the simulated source, all built the way the service builds them."""

from __future__ import annotations

import atexit
import functools
import itertools
import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from drivers.royale import ENV_VAR, PicoFlexxCamera
from drivers.sensor import Camera, Imu, SensorClosedError, SensorFinishedError, fresh_or_raise
from drivers.types import DepthFrame, ImuSample, SensorState
from drivers.xsens import XsensImu
from efrs_service.config import ReplaySource, RrfSource, SimulatedSource
from efrs_service.recording import RecordingReader
from efrs_service.sensing.factory import SensorPair, SensorSetupError, open_sensors
from fakes.replay import open_replay
from fakes.roypy_fake import make_roypy, write_fake_rrf
from fakes.xsens import MtiEmulator

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"


@contextmanager
def live_camera() -> Iterator[PicoFlexxCamera]:
    roypy = make_roypy("4.11")
    roypy.fake_bus.add_camera()
    try:
        yield PicoFlexxCamera(roypy_module=roypy)
    finally:
        roypy.fake_bus.shutdown()


@contextmanager
def live_imu() -> Iterator[XsensImu]:
    with MtiEmulator() as emulator:
        yield XsensImu(emulator.port)


@contextmanager
def from_factory(source, which: str) -> Iterator[Camera | Imu]:
    pair: SensorPair = open_sensors(source)
    partner = pair.imu if which == "camera" else pair.camera
    try:
        partner.connect()  # the fakes share one clock, which runs once both are connected
        yield getattr(pair, which)
    finally:
        pair.close()


@functools.cache
def _rrf_file() -> Path:
    """The bundled walk's first frames as a Royale recording of the roypy fake's own format."""
    reader = RecordingReader(BUNDLED)
    folder = tempfile.mkdtemp(prefix="efrs-contract-")
    atexit.register(shutil.rmtree, folder, True)
    path = Path(folder) / "walk.rrf"
    write_fake_rrf(path, ((f.points, f.confidence, (f.host_time_ns + reader.unix_offset_ns) // 1000)
                          for f in itertools.islice(reader.frames(), 12)))  # fmt: skip
    return path


@contextmanager
def from_rrf(which: str) -> Iterator[Camera | Imu]:
    """The rrf source as the factory builds it, on the roypy fake found as an installed roypy."""
    roypy, saved, folder = make_roypy("4.11"), sys.modules.get("roypy"), os.environ.pop(ENV_VAR, None)
    sys.modules["roypy"] = roypy
    try:
        with from_factory(RrfSource(path=_rrf_file(), imu=BUNDLED), which) as sensor:
            yield sensor
    finally:
        sys.modules.pop("roypy", None)
        if saved is not None:
            sys.modules["roypy"] = saved
        if folder is not None:
            os.environ[ENV_VAR] = folder
        roypy.fake_bus.shutdown()
        assert roypy.fake_bus.violations == []


REPLAY = ReplaySource(path=BUNDLED, timing="realtime")
SIMULATED = SimulatedSource(duration_s=3.0)
CAMERAS: dict[str, Callable] = {
    "pico_flexx_on_roypy_fake": live_camera,
    "replay": lambda: from_factory(REPLAY, "camera"),
    "simulated": lambda: from_factory(SIMULATED, "camera"),
    "rrf": lambda: from_rrf("camera"),
}
IMUS: dict[str, Callable] = {
    "xsens_on_mti_emulator": live_imu,
    "replay": lambda: from_factory(REPLAY, "imu"),
    "simulated": lambda: from_factory(SIMULATED, "imu"),
    "rrf_companion": lambda: from_rrf("imu"),
}


def _common_contract(sensor, item_type: type) -> None:
    assert not sensor.is_connected
    with pytest.raises(SensorClosedError):
        sensor.wait_next(0.05)
    sensor.close()  # before connect: harmless
    assert sensor.connect() is sensor
    assert sensor.connect() is sensor  # a second connect is a no-op
    assert sensor.is_connected
    first = sensor.wait_next(5.0)
    second = sensor.wait_next(5.0)
    assert isinstance(first, item_type) and isinstance(second, item_type)
    assert second.host_time_ns > first.host_time_ns
    assert sensor.read_latest(max_age_s=2.0).host_time_ns >= second.host_time_ns
    status = sensor.status
    assert status.state is SensorState.STREAMING and status.frames >= 2 and status.source
    sensor.close()
    sensor.close()
    assert not sensor.is_connected
    assert sensor.status.state is SensorState.CLOSED
    with pytest.raises(SensorClosedError):
        sensor.wait_next(0.05)
    with pytest.raises(TimeoutError, match=r"no (frame|IMU sample) yet \(state closed\)"):
        sensor.read_latest()  # every driver says it in the same words (drivers.sensor.fresh_or_raise)
    with sensor as again:  # the context manager connects and closes
        assert again is sensor and sensor.is_connected
        assert isinstance(sensor.wait_next(5.0), item_type)
    assert not sensor.is_connected


def test_read_latest_hands_on_nothing_stale() -> None:
    frame = DepthFrame(0, 1_000_000_000, np.zeros((2, 2, 3), np.float32), np.zeros((2, 2), np.uint8))
    assert fresh_or_raise(frame, 1_400_000_000, 0.5, "cam", "frame", SensorState.STREAMING) is frame
    assert fresh_or_raise(frame, 9_000_000_000, None, "cam", "frame", SensorState.STREAMING) is frame
    with pytest.raises(TimeoutError, match=r"cam: newest frame is 0\.600 s old \(max 0\.5 s; state streaming\)"):
        fresh_or_raise(frame, 1_600_000_000, 0.5, "cam", "frame", SensorState.STREAMING)
    with pytest.raises(TimeoutError, match=r"imu: no IMU sample yet \(state connecting\)"):
        fresh_or_raise(None, 0, 0.5, "imu", "IMU sample", SensorState.CONNECTING)


@pytest.mark.parametrize("make", CAMERAS.values(), ids=CAMERAS.keys())
def test_every_camera_meets_the_contract(make: Callable) -> None:
    with make() as camera:
        assert isinstance(camera, Camera)
        _common_contract(camera, DepthFrame)


@pytest.mark.parametrize("make", IMUS.values(), ids=IMUS.keys())
def test_every_imu_meets_the_contract(make: Callable) -> None:
    with make() as imu:
        assert isinstance(imu, Imu)
        _common_contract(imu, ImuSample)


@pytest.mark.parametrize("make", IMUS.values(), ids=IMUS.keys())
def test_imu_drain_hands_out_every_sample_once_in_order(make: Callable) -> None:
    with make() as imu, imu:
        assert imu.drain(0).samples == () or imu.drain(0).cursor > 0
        cursor, seen = 0, []
        for _ in range(4):
            imu.wait_next(5.0)
            imu.wait_next(5.0)
            batch = imu.drain(cursor)
            assert batch.missed == 0 and batch.cursor >= cursor
            assert len(batch.samples) == batch.cursor - cursor
            cursor = batch.cursor
            seen += batch.samples
        times = [s.host_time_ns for s in seen]
        assert len(seen) >= 8 and times == sorted(times) and len(set(times)) == len(times)
        assert imu.drain(cursor).samples == () or imu.drain(cursor).cursor > cursor


def test_a_finite_source_says_it_finished() -> None:
    pair = open_sensors(ReplaySource(path=BUNDLED, timing="fast"))
    with pair.camera, pair.imu, pytest.raises(SensorFinishedError):
        for _ in range(10_000):
            pair.camera.wait_next(5.0)
    pair.close()


def test_a_looping_replay_stays_monotonic_and_marks_each_lap() -> None:
    camera, imu = open_replay(BUNDLED, timing="fast", loop=True, frame_history=1024)  # keep every frame to check
    pair = SensorPair(camera, imu, "replay", clock=camera.clock)
    count = pair.clock.count("depth")
    with pair.camera, pair.imu:
        frames = []
        while len(frames) < count + 5:
            frames.append(pair.camera.wait_next(5.0))
            pair.imu.drain(0)
        delivered = pair.camera.history()
    pair.close()
    epochs = sorted({f.epoch for f in frames})
    assert epochs[0] == 0 and epochs[-1] >= 1
    for a, b in itertools.pairwise(frames):
        assert b.host_time_ns > a.host_time_ns and b.device_time_ns > a.device_time_ns
    # no hole at the seam: the next lap's first frame follows the last one by about one interval
    assert len(delivered) > count  # every frame delivered, where wait_next may have missed some in fast mode
    gaps = sorted(b.host_time_ns - a.host_time_ns for a, b in itertools.pairwise(delivered))
    assert gaps[-1] <= 1.5 * gaps[len(gaps) // 2], (gaps[-1], gaps[len(gaps) // 2])


def test_the_factory_builds_every_source_kind_or_says_why_not(tmp_path: Path) -> None:
    for source, kind in ((REPLAY, "replay"), (SIMULATED, "simulated")):
        pair = open_sensors(source)
        assert pair.kind == kind and isinstance(pair.camera, Camera) and isinstance(pair.imu, Imu)
        pair.close()
    with pytest.raises(SensorSetupError, match="no such file"):
        open_sensors(ReplaySource(path=tmp_path / "missing.mcap"))
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(SensorSetupError, match=r"bad\.mcap"):
        open_sensors(ReplaySource(path=tmp_path / "bad.mcap"))
