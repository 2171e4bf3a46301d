"""PicoFlexxCamera against the fake roypy: open sequence, streaming, use cases, exposure, close."""

from __future__ import annotations

import gc
import threading
import time

import numpy as np
import pytest

from drivers.royale import CameraNotFoundError, ExposureError, PicoFlexxCamera, RoyaleError, UseCaseError
from drivers.sensor import SensorClosedError
from drivers.types import DepthFrame, SensorState
from fakes.roypy_fake import FakeUseCase, make_roypy


@pytest.fixture
def roypy():
    module = make_roypy("4.11")
    yield module
    module.fake_bus.shutdown()


@pytest.fixture
def opened():
    """Cameras a test opens; closed (and the fake checked for API misuse) afterwards."""
    made: list[tuple[PicoFlexxCamera, object]] = []

    def open_(roypy, **kwargs) -> PicoFlexxCamera:
        cam = PicoFlexxCamera(roypy_module=roypy, **kwargs)
        made.append((cam, roypy))
        cam.connect()
        return cam

    yield open_
    for cam, roypy in made:
        cam.close()
        assert roypy.fake_bus.violations == []


def live_device(hw):
    devices = [d for d in hw.live_devices() if d.isConnected() and d.isCapturing()]
    assert len(devices) == 1, devices
    return devices[0]


def test_open_sequence_defaults(roypy, opened):
    hw = roypy.fake_bus.add_camera()
    cam = opened(roypy)
    device = live_device(hw)
    assert device.getCurrentUseCase() == "MODE_5_45FPS_500"  # the 45 fps mode by default
    assert device.getExposureMode() == roypy.ExposureMode_AUTOMATIC  # auto by default
    status = cam.status
    assert status.source == f"royale:{hw.camera_id}"
    assert status.extra["use_case"] == "MODE_5_45FPS_500"
    assert status.extra["fps_nominal"] == 45
    assert status.extra["lens"]["fx"] == pytest.approx(210.0)
    assert status.extra["camera_name"] == "PICOFLEXX"
    assert status.extra["royale_version"] == "4.11.0.0"
    assert status.extra["use_cases"] == device.getUseCases()
    assert cam.use_cases() == device.getUseCases()


def test_stream_delivers_depth_frames(roypy, opened):
    def source(i):
        points = np.zeros((171, 224, 3), np.float32)
        points[..., 0] = np.linspace(-1, 1, 224, dtype=np.float32)
        points[..., 2] = 1.0 + 0.001 * i
        conf = np.full((171, 224), 255, np.uint8)
        conf[::2, ::3] = 0  # invalid pixels keep junk xyz from the "SDK"
        return points, conf

    hw = roypy.fake_bus.add_camera(frame_source=source)
    cam = opened(roypy)
    first = cam.wait_next(2.0)
    second = cam.wait_next(1.0)
    assert isinstance(first, DepthFrame)
    assert second.sequence > first.sequence
    assert second.host_time_ns > first.host_time_ns
    assert abs(second.device_time_ns - time.time_ns()) < 5e9  # microseconds since 1970, kept as ns
    for frame in (first, second):
        assert frame.points.shape == (171, 224, 3) and frame.points.dtype == np.float32
        assert frame.confidence.shape == (171, 224) and frame.confidence.dtype == np.uint8
        invalid = frame.confidence == 0
        assert invalid[::2, ::3].all() and int(invalid.sum()) == invalid[::2, ::3].size
        assert not frame.points[invalid].any()
        assert (frame.points[~invalid][:, 2] >= 1.0).all()
    assert cam.read_latest().sequence >= second.sequence
    assert cam.status.state is SensorState.STREAMING
    time.sleep(0.3)
    status = cam.status
    assert status.frames >= 10
    assert 25 < status.extra["fps"] < 60
    assert status.extra["copy_path"] == "npoints"
    assert status.extra["dropped"] == 0
    assert hw.frames_delivered >= status.frames


def test_driver_keeps_its_listener_alive(roypy, opened):
    roypy.fake_bus.add_camera()
    cam = opened(roypy)
    cam.wait_next(2.0)
    gc.collect()
    before = cam.status.frames
    cam.wait_next(1.0)
    cam.wait_next(1.0)
    assert cam.status.frames >= before + 2
    assert roypy.fake_bus.violations == []  # no dangling listener, no call from the callback


def test_configured_use_case_and_the_paper_rates(roypy, opened):
    hw = roypy.fake_bus.add_camera()
    cam = opened(roypy, use_case="MODE_9_25FPS_450")
    assert live_device(hw).getCurrentUseCase() == "MODE_9_25FPS_450"
    cam.wait_next(2.0)
    assert cam.status.extra["fps_nominal"] == 25


def test_use_case_not_offered_is_a_clear_error(roypy):
    hw = roypy.fake_bus.add_camera()
    cam = PicoFlexxCamera(roypy_module=roypy, use_case="MODE_5_60FPS")
    with pytest.raises(UseCaseError) as info:
        cam.connect()
    message = str(info.value)
    assert "'MODE_5_60FPS' is not offered" in message
    assert "MODE_9_5FPS_2000" in message and "Fast_Acquisition" in message
    assert cam.status.state is SensorState.FAILED
    assert "not offered" in cam.status.last_error
    assert not any(d.isCapturing() for d in hw.live_devices())
    cam.close()
    assert cam.status.state is SensorState.CLOSED


@pytest.mark.parametrize("name", ["mode_5_45fps_500", "MODE_MIXED_30_5"])
def test_wrong_case_or_mixed_mode_rejected(roypy, name):
    roypy.fake_bus.add_camera()
    cam = PicoFlexxCamera(roypy_module=roypy, use_case=name)
    with pytest.raises(UseCaseError, match=name):
        cam.connect()
    cam.close()


def test_camera_without_a_45fps_mode_keeps_its_default(roypy, opened):
    hw = roypy.fake_bus.add_camera(
        use_cases=(FakeUseCase("MODE_9_5FPS_2000", 5, (27, 2000)), FakeUseCase("MODE_9_15FPS_700", 15, (27, 700)))
    )
    opened(roypy)
    assert live_device(hw).getCurrentUseCase() == "MODE_9_5FPS_2000"


def test_exposure_reapplied_after_use_case_change(roypy, opened):
    hw = roypy.fake_bus.add_camera()
    cam = opened(roypy)
    cam.wait_next(2.0)
    cam.set_use_case("MODE_9_15FPS_700")
    device = live_device(hw)
    assert device.getCurrentUseCase() == "MODE_9_15FPS_700"
    assert device.getExposureMode() == roypy.ExposureMode_AUTOMATIC  # the fake reset it to MANUAL
    assert cam.status.extra["use_case"] == "MODE_9_15FPS_700"
    assert cam.status.extra["fps_nominal"] == 15
    cam.wait_next(2.0)
    with pytest.raises(UseCaseError, match="not offered"):
        cam.set_use_case("MODE_X")
    assert device.getCurrentUseCase() == "MODE_9_15FPS_700"


def test_manual_exposure_time(roypy, opened):
    hw = roypy.fake_bus.add_camera()
    cam = opened(roypy, use_case="MODE_5_35FPS_600", exposure=550)
    device = live_device(hw)
    assert device.getExposureMode() == roypy.ExposureMode_MANUAL
    assert cam.wait_next(2.0).points.shape == (171, 224, 3)
    assert device._exposure_time == 550
    cam.set_use_case("MODE_9_5FPS_2000")
    assert device._exposure_time == 550  # not the new use case's default 2000
    with pytest.raises(ExposureError, match=r"outside MODE_5_45FPS_500's limits 27\.\.500"):
        cam.set_use_case("MODE_5_45FPS_500")
    # back on the last working configuration, still streaming
    assert device.getCurrentUseCase() == "MODE_9_5FPS_2000" and device._exposure_time == 550
    assert cam.status.extra["use_case"] == "MODE_9_5FPS_2000"
    assert cam.wait_next(2.0).points.shape == (171, 224, 3)


def test_exposure_outside_limits_at_connect(roypy):
    roypy.fake_bus.add_camera()
    cam = PicoFlexxCamera(roypy_module=roypy, exposure=900)  # 45 fps allows at most 500 us
    with pytest.raises(ExposureError, match=r"27\.\.500"):
        cam.connect()
    cam.close()
    with pytest.raises(ExposureError, match="exposure must be"):
        PicoFlexxCamera(roypy_module=roypy, exposure="fast")


def test_camera_id_selection(roypy, opened):
    roypy.fake_bus.add_camera("0005-4804-0050-1916")
    second = roypy.fake_bus.add_camera("0007-0307-0107-2314")
    cam = opened(roypy, camera_id="0007-0307-0107-2314")
    assert cam.status.source == "royale:0007-0307-0107-2314"
    assert live_device(second).getId() == "0007-0307-0107-2314"
    missing = PicoFlexxCamera(roypy_module=roypy, camera_id="0000-0000-0000-0000")
    with pytest.raises(CameraNotFoundError, match="0005-4804-0050-1916"):
        missing.connect()
    missing.close()


def test_no_camera_connected(roypy):
    cam = PicoFlexxCamera(roypy_module=roypy)
    with pytest.raises(CameraNotFoundError, match="no pmd camera connected"):
        cam.connect()
    assert cam.status.state is SensorState.FAILED
    assert not [t for t in threading.enumerate() if t.name.startswith("royale-watchdog")]
    cam.close()


def test_lens_parameters_where_the_sdk_offers_them(opened):
    old = make_roypy("3.21")
    broken = make_roypy("4.11")
    try:
        old.fake_bus.add_camera()
        broken.fake_bus.add_camera(lens=None)  # "Problem reading out lens parameters"
        for module in (old, broken):
            cam = opened(module)
            assert cam.status.extra["lens"] is None
            assert cam.wait_next(2.0).points.shape == (171, 224, 3)
        slow = opened(old)
        frame = slow.wait_next(2.0)
        assert slow.status.extra["copy_path"] == "per-point"  # 3.21 has no npoints()
        assert frame.device_time_ns == 0  # and no integer timeStamp: no made-up device time
    finally:
        old.fake_bus.shutdown()
        broken.fake_bus.shutdown()


def test_royale5_wrapper(opened):
    r5 = make_roypy("5.12")
    try:
        r5.fake_bus.add_camera()
        cam = opened(r5)
        frame = cam.wait_next(2.0)
        assert frame.confidence.dtype == np.uint8 and (frame.confidence == 255).any()
        assert cam.status.extra["sdk_events"] is True
    finally:
        r5.fake_bus.shutdown()


def test_read_latest_and_wait_next_freshness(roypy, opened):
    hw = roypy.fake_bus.add_camera()
    cam = PicoFlexxCamera(roypy_module=roypy)
    with pytest.raises(TimeoutError, match=r"no frame yet \(state closed\)"):
        cam.read_latest()
    cam = opened(roypy, watchdog_s=5.0)
    cam.wait_next(2.0)
    hw.stall()
    time.sleep(0.25)
    with pytest.raises(TimeoutError, match="old"):
        cam.read_latest(max_age_s=0.1)
    assert isinstance(cam.read_latest(), DepthFrame)  # no max age: the newest, with its own timestamps
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match=r"no new frame within 0\.2"):
        cam.wait_next(0.2)
    assert time.monotonic() - t0 < 1.0


def test_close_is_idempotent_and_prompt(roypy):
    hw = roypy.fake_bus.add_camera()
    with PicoFlexxCamera(roypy_module=roypy) as cam:
        cam.wait_next(2.0)
    t0 = time.monotonic()
    cam.close()
    cam.close()
    assert time.monotonic() - t0 < 1.0
    assert cam.status.state is SensorState.CLOSED
    assert not any(d.isCapturing() for d in hw.live_devices())
    assert not [t for t in threading.enumerate() if t.name.startswith(("royale-", "roypy-fake"))]
    with pytest.raises(SensorClosedError, match="closed"):
        cam.wait_next(0.1)
    with pytest.raises(TimeoutError):
        cam.read_latest()
    with pytest.raises(RoyaleError, match="not connected"):
        cam.use_cases()
    PicoFlexxCamera(roypy_module=roypy).close()  # never connected


def test_reconnect_after_close(roypy, opened):
    roypy.fake_bus.add_camera()
    cam = opened(roypy)
    cam.wait_next(2.0)
    cam.close()
    cam.connect()
    assert cam.wait_next(2.0).points.shape == (171, 224, 3)
    assert cam.status.state is SensorState.STREAMING


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="watchdog_s"):
        PicoFlexxCamera(watchdog_s=0)
    with pytest.raises(ValueError, match="reconnect_backoff_s"):
        PicoFlexxCamera(reconnect_backoff_s=2.0, max_reconnect_backoff_s=1.0)
