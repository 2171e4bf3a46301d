"""The fake roypy behaves as the Royale documentation says, so driver tests against it mean something."""

from __future__ import annotations

import gc
import threading
import time

import numpy as np
import pytest

from fakes.roypy_fake import PICO_FLEXX_USE_CASES, make_roypy


@pytest.fixture
def roypy():
    module = make_roypy("4.11")
    yield module
    module.fake_bus.shutdown()


def _wait(predicate, timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


class Counter:
    """Built per test from the module's own listener base."""

    @staticmethod
    def make(roypy, body=None):
        class Listener(roypy.IDepthDataListener):
            def __init__(self):
                super().__init__()
                self.frames = 0
                self.kept = None

            def onNewData(self, data):
                self.frames += 1
                if body is not None:
                    body(self, data)

        return Listener()


def _open(roypy):
    hw = roypy.fake_bus.add_camera()
    cam = roypy.CameraManager().createCamera(hw.camera_id)
    cam.initialize()
    return hw, cam


def test_camera_list_ids_and_use_cases(roypy):
    manager = roypy.CameraManager()
    assert manager.getConnectedCameraList() == []
    hw = roypy.fake_bus.add_camera("0007-0307-0107-2314")
    assert manager.getConnectedCameraList() == ["0007-0307-0107-2314"]
    assert manager.createCamera("nope") is None
    cam = manager.createCamera(hw.camera_id)
    with pytest.raises(RuntimeError, match="The device seems to be uninitialized"):
        cam.getUseCases()
    assert cam.initialize() == 0
    with pytest.raises(RuntimeError, match="The camera was already initialized"):
        cam.initialize()
    assert cam.getCameraName() == "PICOFLEXX"
    assert (cam.getMaxSensorWidth(), cam.getMaxSensorHeight()) == (224, 171)
    assert cam.getUseCases() == [uc.name for uc in PICO_FLEXX_USE_CASES]
    assert cam.getCurrentUseCase() == "MODE_9_5FPS_2000"  # initialize() picks index 0
    with pytest.raises(RuntimeError, match="This use case is not supported"):
        cam.setUseCase("mode_5_45fps_500")  # case-sensitive
    assert cam.getNumberOfStreams("MODE_MIXED_30_5") == 2


def test_exposure_rules(roypy):
    _, cam = _open(roypy)
    assert cam.getExposureMode() == roypy.ExposureMode_MANUAL  # the C++ default
    cam.setExposureMode(roypy.ExposureMode_AUTOMATIC)
    with pytest.raises(RuntimeError, match="The current set exposure mode does not support this operation"):
        cam.setExposureTime(300)
    cam.setUseCase("MODE_5_45FPS_500")
    assert cam.getExposureMode() == roypy.ExposureMode_MANUAL  # a use case brings its own parameters
    limits = cam.getExposureLimits()
    assert (limits.first, limits.second) == (limits[0], limits[1]) == (27, 500)
    with pytest.raises(RuntimeError, match="The provided value is invalid"):
        cam.setExposureTime(600)
    assert cam.setExposureTime(400) == 0


def test_start_needs_a_listener_and_frames_flow(roypy):
    _, cam = _open(roypy)
    with pytest.raises(RuntimeError):
        cam.startCapture()
    shapes = []
    listener = Counter.make(roypy, lambda self, d: shapes.append(d.npoints().shape))
    cam.registerDataListener(listener)
    cam.setUseCase("MODE_5_45FPS_500")
    cam.startCapture()
    assert _wait(lambda: listener.frames >= 5)
    cam.stopCapture()
    assert not cam.isCapturing()
    assert shapes[0] == (171, 224, 6)
    assert roypy.fake_bus.violations == []
    assert not [t for t in threading.enumerate() if t.name.startswith("roypy-fake")]


def test_listener_must_call_base_init(roypy):
    _, cam = _open(roypy)

    class Sloppy(roypy.IDepthDataListener):
        def __init__(self):
            pass  # no super().__init__(): SWIG has no C++ object to register

    with pytest.raises(TypeError, match="IDepthDataListener"):
        cam.registerDataListener(Sloppy())


def test_garbage_collected_listener_is_a_violation(roypy):
    hw, cam = _open(roypy)
    cam.registerDataListener(Counter.make(roypy))  # nobody keeps it
    gc.collect()
    cam.startCapture()
    assert _wait(lambda: roypy.fake_bus.violations)
    cam.stopCapture()
    assert "garbage-collected while registered" in roypy.fake_bus.violations[0]
    assert hw.frames_delivered == 0


def test_keeping_depth_data_and_calling_back_are_violations(roypy):
    _, cam = _open(roypy)

    def misbehave(self, data):
        self.kept = data
        cam.getCurrentUseCase()

    listener = Counter.make(roypy, misbehave)
    cam.registerDataListener(listener)
    cam.startCapture()
    assert _wait(lambda: listener.frames >= 1)
    cam.stopCapture()
    with pytest.raises(RuntimeError, match="after onNewData returned"):
        _ = listener.kept.width
    found = roypy.fake_bus.violations
    assert any("called from inside the data callback" in v for v in found)
    assert any("used after onNewData returned" in v for v in found)


def test_unplug_replug(roypy):
    hw, cam = _open(roypy)
    listener = Counter.make(roypy)
    cam.registerDataListener(listener)
    cam.startCapture()
    assert _wait(lambda: listener.frames >= 1)
    hw.unplug()
    assert not cam.isConnected()
    assert cam.isCapturing()  # "connected but still capturing -> unplugged!"
    with pytest.raises(RuntimeError, match="Camera device is disconnected"):
        cam.getCurrentUseCase()
    with pytest.raises(RuntimeError, match="Camera device is disconnected"):
        cam.stopCapture()
    frames = listener.frames
    time.sleep(0.3)
    assert listener.frames == frames
    assert roypy.CameraManager().getConnectedCameraList() == []
    hw.replug()
    assert roypy.CameraManager().getConnectedCameraList() == [hw.camera_id]
    assert not cam.isConnected()  # the old device object stays dead


def test_royale5_disconnect_event(roypy):
    r5 = make_roypy("5.12")
    try:
        hw = r5.fake_bus.add_camera()
        cam = r5.CameraManager().createCamera(hw.camera_id)
        cam.initialize()
        events = []

        class Events(r5.PythonEventListener):
            def onEventPython(self, severity, description, type):
                events.append((severity, type))

        listener, ev = Counter.make(r5), Events()
        cam.registerDataListener(listener)
        cam.registerEventListener(ev)
        cam.startCapture()
        assert _wait(lambda: listener.frames >= 1)
        hw.unplug()
        assert _wait(lambda: events)
        assert events == [(r5.EventSeverity_ROYALE_FATAL, r5.EventType_ROYALE_DEVICE_DISCONNECTED)]
        assert not hasattr(roypy, "PythonEventListener")  # 4.x has no subclassable event listener
    finally:
        r5.fake_bus.shutdown()


def test_flavours_differ_as_documented():
    pts = np.zeros((2, 3, 3), np.float32)
    conf = np.full((2, 3), 255, np.uint8)
    from fakes.roypy_fake import depth_data

    assert depth_data("4.11", pts, conf).npoints().shape == (2, 3, 6)
    assert depth_data("5.12", pts, conf).npoints().shape == (2, 3, 5)
    assert not hasattr(depth_data("3.21", pts, conf), "npoints")
    with pytest.raises(RuntimeError, match="Roypy was compiled without numpy support!"):
        depth_data("4.11-nonumpy", pts, conf).npoints()
    assert isinstance(depth_data("4.11", pts, conf, time_stamp_us=5).timeStamp, int)
    with pytest.raises(TypeError):
        int(depth_data("3.21", pts, conf).timeStamp)
