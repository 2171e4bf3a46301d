"""Watchdog: unplug, hung stream, SDK events -> torn down and reopened with bounded backoff."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from drivers.royale import PicoFlexxCamera
from drivers.types import SensorState
from fakes.roypy_fake import make_roypy

FAST = {"watchdog_s": 0.4, "reconnect_backoff_s": 0.05, "max_reconnect_backoff_s": 0.2}


@pytest.fixture(params=["4.11", "5.12"])
def roypy(request):
    module = make_roypy(request.param)
    yield module
    module.fake_bus.shutdown()
    assert module.fake_bus.violations == []


@pytest.fixture
def camera(roypy):
    hw = roypy.fake_bus.add_camera()
    cam = PicoFlexxCamera(roypy_module=roypy, **FAST)
    cam.connect()
    cam.wait_next(2.0)
    yield cam, hw
    cam.close()


def wait_for(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_unplug_then_replug(camera, roypy):
    cam, hw = camera
    t0 = time.monotonic()
    hw.unplug()
    assert wait_for(lambda: cam.status.state is SensorState.RECONNECTING, 1.0)
    assert "unplugged" in cam.status.last_error or "SDK event" in cam.status.last_error
    with pytest.raises(TimeoutError):
        cam.read_latest()  # nothing from before the unplug is handed out as current
    created = hw.devices_created
    time.sleep(0.3)
    assert cam.status.state is SensorState.RECONNECTING
    assert "waiting for the camera to be listed" in cam.status.last_error
    assert hw.devices_created == created  # no open is tried while the camera is not listed
    cam.connect()  # while the watchdog is reconnecting: no second session, no second watchdog
    assert len([t for t in threading.enumerate() if t.name.startswith("royale-watchdog")]) == 1
    hw.replug()
    frame = cam.wait_next(3.0)
    assert time.monotonic() - t0 < 5.0
    assert frame.points.shape == (171, 224, 3)
    status = cam.status
    assert status.state is SensorState.STREAMING and status.reconnects == 1
    device = [d for d in hw.live_devices() if d.isConnected()]
    assert len(device) == 1
    # the new device object got the same configuration
    assert device[0].getCurrentUseCase() == "MODE_5_45FPS_500"
    assert device[0].getExposureMode() == roypy.ExposureMode_AUTOMATIC


def test_hung_stream_is_reopened_after_the_watchdog_time(camera):
    cam, hw = camera
    created = hw.devices_created
    hw.stall()
    t0 = time.monotonic()
    assert wait_for(lambda: cam.status.reconnects == 1, 3.0)
    elapsed = time.monotonic() - t0
    assert FAST["watchdog_s"] * 0.9 < elapsed < 2.5
    assert "no frame for" in cam.status.last_error
    assert hw.devices_created == created + 1
    assert cam.wait_next(2.0).points.shape == (171, 224, 3)


def test_set_use_case_survives_reconnect(camera):
    cam, hw = camera
    cam.set_use_case("MODE_9_25FPS_450")
    hw.unplug()
    hw.replug()
    assert wait_for(lambda: cam.status.reconnects == 1, 3.0)
    live = [d for d in hw.live_devices() if d.isConnected()]
    assert live[0].getCurrentUseCase() == "MODE_9_25FPS_450"


class _WaitLog(threading.Event):
    """The driver's stop event, noting each timeout the driver asks for and what had happened by then."""

    def __init__(self, devices_created) -> None:
        super().__init__()
        self._devices_created = devices_created
        self.requests: list[tuple[int, float]] = []

    def wait(self, timeout: float | None = None) -> bool:
        self.requests.append((self._devices_created(), timeout))
        return super().wait(timeout)


def test_backoff_is_bounded(roypy):
    hw = roypy.fake_bus.add_camera()
    cam = PicoFlexxCamera(roypy_module=roypy, **FAST)
    # The delays are checked as the driver requests them: wall-clock gaps on a shared machine
    # only bound them from below.
    cam._stop = waits = _WaitLog(lambda: hw.devices_created)
    try:
        cam.connect()
        cam.wait_next(2.0)
        bus = roypy.fake_bus
        hw.unplug()
        assert wait_for(lambda: cam.status.state is SensorState.RECONNECTING, 1.0)
        lists, created = bus.camera_list_calls, hw.devices_created
        time.sleep(1.0)
        probes = bus.camera_list_calls - lists
        # the camera list every min(0.1, 0.05) s: about 20 in a second; not a busy loop, not given up
        assert 10 <= probes <= 25
        assert hw.devices_created == created  # and nothing expensive while the camera is absent
        # Listed but failing to start: opens 0.05, 0.1, 0.2 and 0.2 s (the cap) apart, then streaming.
        hw.fail_next_starts(4)
        first_request = len(waits.requests)
        hw.replug()
        cam.wait_next(3.0)
        gaps = [b - a for a, b in itertools.pairwise(hw.device_created_at[created:])]
        assert len(gaps) == 4
        for gap, expected in zip(gaps, (0.05, 0.1, 0.2, 0.2), strict=True):
            assert gap >= expected * 0.9, gaps
        # A wait that follows a new device is the backoff after that device failed to start.
        backoffs, seen = [], created
        for devices, timeout in waits.requests[first_request:]:
            if devices != seen:
                backoffs.append(timeout)
                seen = devices
        assert backoffs == [0.05, 0.1, 0.2, 0.2]
        hw.unplug()
        assert wait_for(lambda: cam.status.state is SensorState.RECONNECTING, 1.0)
        t0 = time.monotonic()
        cam.close()
        assert time.monotonic() - t0 < 1.0  # prompt even while reconnecting
        assert cam.status.state is SensorState.CLOSED
        assert not [t for t in threading.enumerate() if t.name.startswith(("royale-", "roypy-fake"))]
    finally:
        cam.close()


def test_sdk_error_event_triggers_reopen():
    r5 = make_roypy("5.12")
    try:
        hw = r5.fake_bus.add_camera()
        with PicoFlexxCamera(roypy_module=r5, **FAST) as cam:
            cam.wait_next(2.0)
            # CAPTURE_STREAM + ERROR: "no frames until the next startCapture"; the camera stays connected
            hw.raise_event(r5.EventSeverity_ROYALE_ERROR, "stream stopped", r5.EventType_ROYALE_CAPTURE_STREAM)
            assert wait_for(lambda: cam.status.reconnects == 1, 2.0)
            assert cam.status.last_error.startswith("SDK event")
            assert "stream stopped" in cam.status.extra["last_event"]
            assert cam.wait_next(2.0).points.shape == (171, 224, 3)
            hw.raise_event(r5.EventSeverity_ROYALE_INFO, "raw frame stats", r5.EventType_ROYALE_RAW_FRAME_STATS)
            assert wait_for(lambda: "raw frame stats" in (cam.status.extra["last_event"] or ""), 1.0)
            time.sleep(0.1)
            assert cam.status.reconnects == 1  # an INFO event is no reason to reopen
        assert r5.fake_bus.violations == []
    finally:
        r5.fake_bus.shutdown()
