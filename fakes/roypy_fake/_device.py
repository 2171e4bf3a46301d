"""ICameraDevice, CameraManager and the listener base classes of the fake roypy."""

from __future__ import annotations

import contextlib
import threading
import time
import weakref
from typing import Any

from fakes.roypy_fake import _status as st
from fakes.roypy_fake._data import DepthData, ExposurePair, Flavour, make_depth_data
from fakes.roypy_fake._hardware import FakeBus, FakeCameraHardware, FakeUseCase

_JOIN_S = 2.0
_callback_context = threading.local()  # which SDK callback, if any, this thread is inside


class IDepthDataListener:
    """SWIG director base: subclasses override onNewData and must call super().__init__()."""

    def __init__(self) -> None:
        self._director_ready = True

    def onNewData(self, data: DepthData) -> None:
        pass


class PythonEventListener:
    """Royale 5's subclassable event listener."""

    def __init__(self) -> None:
        self._director_ready = True

    def onEventPython(self, severity: int, description: str, type: int) -> None:
        pass


def _swig_arg_error(method: str, type_name: str) -> TypeError:
    return TypeError(f"in method 'ICameraDevice_{method}', argument 2 of type '{type_name}'")


class FakeCameraDevice:
    """What CameraManager.createCamera returns. The SDK keeps only a non-owning pointer to each
    registered listener, so this holds listeners by weak reference: a listener the application lets
    go of is a dangling pointer, recorded as a violation, and no more frames are delivered."""

    def __init__(self, hw: FakeCameraHardware, flavour: Flavour) -> None:
        self._hw = hw
        self._flavour = flavour
        self._bus: FakeBus = hw.bus
        self._lock = threading.RLock()
        self._initialized = False
        self._dead = False
        self._use_case: FakeUseCase = hw.use_cases[0]
        self._exposure_mode = st.EXPOSURE_MANUAL
        self._exposure_time = self._use_case.exposure_limits[1]
        self._listener: weakref.ref[Any] | None = None
        self._event_listener: weakref.ref[Any] | None = None
        self._capturing = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sequence = 0
        self._stalled = False
        self._dangling_reported = False
        self._pending_events: list[tuple[int, str, int]] = []
        hw._attach(self)

    # --- guards ---------------------------------------------------------------------------------
    def _enter(self, method: str, *, needs_init: bool = True, allowed_in_event: bool = False) -> None:
        inside = getattr(_callback_context, "kind", None)
        if inside == "data" or (inside == "event" and not allowed_in_event):
            self._bus.record_violation(
                f"ICameraDevice.{method} called from inside the {inside} callback (undefined behaviour)"
            )
        if self._dead or not self._hw.plugged:
            self._dead = True
            raise st.error(st.DISCONNECTED)
        if needs_init and not self._initialized:
            raise st.error(st.DEVICE_NOT_INITIALIZED)

    def _stream_check(self, stream_id: int) -> None:
        if stream_id != 0 and stream_id not in self._use_case.streams:
            raise st.error(st.INVALID_VALUE)

    # --- identity -------------------------------------------------------------------------------
    def initialize(self) -> int:
        self._enter("initialize", needs_init=False)
        with self._lock:
            if self._initialized:
                raise st.error(st.DEVICE_ALREADY_INITIALIZED)
            self._initialized = True
            self._set_use_case(self._hw.use_cases[0])
        return st.SUCCESS

    def getId(self) -> str:
        self._enter("getId", needs_init=False)
        return self._hw.camera_id

    def getCameraName(self) -> str:
        self._enter("getCameraName", needs_init=False)
        return self._hw.name

    def getCameraInfo(self) -> list[tuple[str, str]]:
        self._enter("getCameraInfo", needs_init=False)
        return [
            ("BRIDGE_TYPE", "Enclustra"),
            ("IMAGER", "M2450_A12_AIO"),
            ("PROCESSING_NAME", "Spectre"),
            ("PROCESSING_VERSION", "fake"),
        ]

    def getMaxSensorWidth(self) -> int:
        self._enter("getMaxSensorWidth")
        return self._hw.width

    def getMaxSensorHeight(self) -> int:
        self._enter("getMaxSensorHeight")
        return self._hw.height

    def getAccessLevel(self) -> int:
        self._enter("getAccessLevel", needs_init=False)
        return st.ACCESS_L1

    def isCalibrated(self) -> bool:
        self._enter("isCalibrated", needs_init=False)
        return True

    def isConnected(self) -> bool:
        # No status to raise: after an unplug this is simply False (and isCapturing stays True).
        return self._hw.plugged and not self._dead

    def isCapturing(self) -> bool:
        return self._capturing

    # --- use cases and exposure -----------------------------------------------------------------
    def getUseCases(self) -> list[str]:
        self._enter("getUseCases")
        return [uc.name for uc in self._hw.use_cases]

    def getCurrentUseCase(self) -> str:
        self._enter("getCurrentUseCase")
        return self._use_case.name

    def getNumberOfStreams(self, use_case: str) -> int:
        self._enter("getNumberOfStreams")
        return len(self._find_use_case(use_case).streams)

    def getStreams(self) -> list[int]:
        self._enter("getStreams")
        return list(self._use_case.streams)

    def _find_use_case(self, name: str) -> FakeUseCase:
        for uc in self._hw.use_cases:
            if uc.name == name:  # case-sensitive, as the SDK
                return uc
        raise st.error(st.USECASE_NOT_SUPPORTED)

    def setUseCase(self, name: str) -> int:
        self._enter("setUseCase")
        with self._lock:
            self._set_use_case(self._find_use_case(name))
        return st.SUCCESS

    def _set_use_case(self, uc: FakeUseCase) -> None:
        # A use case brings its own processing parameters: auto exposure is off again afterwards.
        self._use_case = uc
        self._exposure_mode = st.EXPOSURE_MANUAL
        self._exposure_time = uc.exposure_limits[1]

    def getFrameRate(self) -> int:
        self._enter("getFrameRate")
        return self._use_case.fps

    def getMaxFrameRate(self) -> int:
        self._enter("getMaxFrameRate")
        return self._use_case.fps

    def setExposureMode(self, mode: int, streamId: int = 0) -> int:
        self._enter("setExposureMode")
        self._stream_check(streamId)
        if mode not in (st.EXPOSURE_MANUAL, st.EXPOSURE_AUTOMATIC):
            raise st.error(st.INVALID_VALUE)
        self._exposure_mode = mode
        return st.SUCCESS

    def getExposureMode(self, streamId: int = 0) -> int:
        self._enter("getExposureMode")
        self._stream_check(streamId)
        return self._exposure_mode

    def getExposureLimits(self, streamId: int = 0) -> ExposurePair:
        self._enter("getExposureLimits")
        self._stream_check(streamId)
        return ExposurePair(*self._use_case.exposure_limits)

    def setExposureTime(self, exposureTime: int, streamId: int = 0) -> int:
        self._enter("setExposureTime")
        self._stream_check(streamId)
        if self._exposure_mode != st.EXPOSURE_MANUAL:
            raise st.error(st.EXPOSURE_MODE_INVALID)
        lo, hi = self._use_case.exposure_limits
        if not lo <= int(exposureTime) <= hi:
            raise st.error(st.INVALID_VALUE)
        self._exposure_time = int(exposureTime)
        return st.SUCCESS

    def getLensParameters(self, *args: object) -> dict[str, float]:
        self._enter("getLensParameters")
        if not self._flavour.lens_dict and not args:
            raise TypeError("ICameraDevice_getLensParameters() takes exactly 2 arguments (1 given)")
        if not self._flavour.lens_dict:
            raise TypeError(
                "in method 'ICameraDevice_getLensParameters', argument 2 of type 'royale::LensParameters &'"
            )
        if self._hw.lens is None:
            raise RuntimeError("Problem reading out lens parameters")
        return dict(self._hw.lens)

    # --- listeners and capture ------------------------------------------------------------------
    def registerDataListener(self, listener: object) -> int:
        self._enter("registerDataListener")
        if not isinstance(listener, IDepthDataListener) or not getattr(listener, "_director_ready", False):
            raise _swig_arg_error("registerDataListener", "royale::IDepthDataListener *")
        self._listener = weakref.ref(listener)
        return st.SUCCESS

    def unregisterDataListener(self) -> int:
        self._enter("unregisterDataListener")
        self._listener = None
        return st.SUCCESS

    def registerEventListener(self, listener: object) -> int:
        self._enter("registerEventListener", needs_init=False)
        if not isinstance(listener, PythonEventListener) or not getattr(listener, "_director_ready", False):
            raise _swig_arg_error("registerEventListener", "royale::IEventListener *")
        self._event_listener = weakref.ref(listener)
        return st.SUCCESS

    def unregisterEventListener(self) -> int:
        self._enter("unregisterEventListener", needs_init=False)
        self._event_listener = None
        return st.SUCCESS

    def startCapture(self) -> int:
        self._enter("startCapture")
        if self._hw._take_start_failure():
            raise st.error(st.DISCONNECTED)
        with self._lock:
            if self._listener is None:
                raise st.error(st.LOGIC_ERROR)
            if self._capturing:
                return st.SUCCESS
            self._stop.clear()
            self._capturing = True
            self._thread = threading.Thread(
                target=self._capture_loop, name=f"roypy-fake-capture-{self._hw.camera_id}", daemon=False
            )
            self._thread.start()
        return st.SUCCESS

    def stopCapture(self) -> int:
        self._enter_stop()
        self._halt()
        if self._dead:
            raise st.error(st.DISCONNECTED)
        return st.SUCCESS

    def _enter_stop(self) -> None:
        if getattr(_callback_context, "kind", None) == "data":
            self._bus.record_violation("ICameraDevice.stopCapture called from inside the data callback")

    def _halt(self) -> None:
        """Stop the capture thread; the SDK's stopCapture waits for a running onNewData to return."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(_JOIN_S)
            if thread.is_alive():
                self._bus.record_violation("capture thread did not stop: onNewData is blocking")
        with self._lock:
            if not self._dead:
                self._capturing = False

    def _hardware_lost(self) -> None:
        self._dead = True

    def __del__(self) -> None:
        # Destroying an ICameraDevice stops its capture; joining is not possible from a finaliser.
        with contextlib.suppress(Exception):
            self._stop.set()

    # --- Royale's processing thread -------------------------------------------------------------
    def _capture_loop(self) -> None:
        next_t = time.monotonic()
        while True:
            period = 1.0 / self._use_case.fps
            next_t += period
            now = time.monotonic()
            if next_t < now - period:
                next_t = now  # fell behind (slow consumer): drop, never burst
            if self._stop.wait(max(0.0, next_t - now)):
                return
            if self._dead or not self._hw.plugged:
                self._dead = True
                self._fire_event(st.SEVERITY_FATAL, "Device disconnected", st.EVENT_DEVICE_DISCONNECTED)
                return
            while self._pending_events:
                self._fire_event(*self._pending_events.pop(0))
            if self._stalled:
                continue
            try:
                frame = self._hw.next_frame()
            except ValueError as exc:
                self._bus.record_violation(f"frame source failed: {exc}")
                return
            if frame is None:
                continue
            listener = self._current_listener()
            if listener is not None:
                self._deliver(listener, frame)

    def _current_listener(self) -> IDepthDataListener | None:
        ref = self._listener
        listener = ref() if ref is not None else None
        if listener is None and ref is not None and not self._dangling_reported:
            self._dangling_reported = True
            self._bus.record_violation(
                "the registered IDepthDataListener was garbage-collected while registered "
                "(the SDK would call through a dangling pointer)"
            )
        return listener

    def _deliver(self, listener: IDepthDataListener, frame: tuple[Any, Any], time_stamp_us: int | None = None) -> None:
        points, confidence = frame
        uc = self._use_case
        stream = uc.streams[self._sequence % len(uc.streams)]
        self._sequence += 1
        data = make_depth_data(
            self._flavour,
            points,
            confidence,
            time_stamp_us=time_stamp_us,
            stream_id=stream,
            exposure_times=[200, self._exposure_time, self._exposure_time],
            on_violation=self._bus.record_violation,
        )
        _callback_context.kind = "data"
        try:
            listener.onNewData(data)
        except BaseException as exc:  # a Python exception escaping a SWIG director
            self._bus.record_violation(f"onNewData raised {type(exc).__name__}: {exc}")
        finally:
            _callback_context.kind = None
            data._expire()
        self._hw.frames_delivered += 1

    def _fire_event(self, severity: int, description: str, event_type: int) -> None:
        ref = self._event_listener
        listener = ref() if ref is not None else None
        if listener is None:
            return
        _callback_context.kind = "event"
        try:
            listener.onEventPython(severity, description, event_type)
        except BaseException as exc:
            self._bus.record_violation(f"onEventPython raised {type(exc).__name__}: {exc}")
        finally:
            _callback_context.kind = None


class LiveCameraDevice(FakeCameraDevice):
    """A camera of a Royale >= 4 wrapper, where asReplay() exists but only a recording can be cast to IReplay."""

    def asReplay(self) -> Any:
        # What SWIG's failed dynamic cast gives; pmd's sample tells a camera from a recording by it.
        raise SystemError("<built-in function ICameraDevice_asReplay> returned NULL without setting an exception")


class CameraManagerBase:
    """`roypy.CameraManager(activationCode="")`; each fake module binds its own bus and flavour."""

    _bus: FakeBus
    _flavour: Flavour

    def __init__(self, activationCode: str = "") -> None:
        self._bus.managers_created += 1
        self._activation = activationCode

    def getConnectedCameraList(self) -> list[str]:
        self._bus.camera_list_calls += 1
        return self._bus.plugged_ids()

    def createCamera(self, camera_id: str) -> FakeCameraDevice | None:
        hw = self._bus.cameras.get(camera_id)
        if hw is None:
            # Not a camera's id: perhaps a recording to play (the fake's own format, see _rrf_file).
            from fakes.roypy_fake._replay import make_replay_device

            return make_replay_device(camera_id, self._bus, self._flavour)
        if not hw.plugged:
            return None  # the SDK hands back a null device for an unknown id
        return (LiveCameraDevice if self._flavour.replay_api else FakeCameraDevice)(hw, self._flavour)

    @staticmethod
    def getAccessLevel(activationCode: str = "") -> int:
        return st.ACCESS_L1


def bind_manager(bus: FakeBus, flavour: Flavour) -> type[CameraManagerBase]:
    return type("CameraManager", (CameraManagerBase,), {"_bus": bus, "_flavour": flavour})
